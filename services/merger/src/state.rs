//! Per-map state: mesh results applied in map-sequence order.

use std::collections::BTreeMap;
use terrainmesh_geometry::merge::{MergeStrategy, SimpleStacking, to_world};
use terrainmesh_geometry::{TriMesh, gltf};
use terrainmesh_proto::codec::MeshResult;

/// One applied keyframe.
#[derive(Debug, Clone)]
pub struct FrameRecord {
    pub drone_id: String,
    pub drone_seq: u64,
    pub worker_id: String,
    pub method: String,
    /// Refinement model id ("" when the mesh was not refined).
    pub model_id: String,
    /// World-frame local mesh (what went into the map).
    pub mesh_world_m: TriMesh,
}

/// What became of one map sequence number.
#[derive(Debug, Clone)]
pub enum Applied {
    Mesh(FrameRecord),
    Failed { reason: String },
}

/// One map.
#[derive(Debug)]
pub struct MapState {
    pub id: String,
    /// Next map sequence number to apply.
    pub next_seq: u64,
    /// Results that arrived before an earlier sequence number.
    pub pending: BTreeMap<u64, MeshResult>,
    pub frames: BTreeMap<u64, Applied>,
    pub strategy: Box<dyn MergeStrategy>,
    /// Increases by one per applied keyframe with a mesh.
    pub version: u64,
    glb_cache: Option<(u64, Vec<u8>)>,
}

/// What `receive` did with a result.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Received {
    /// Applied this many sequence numbers (0: buffered for later).
    Applied(usize),
    /// Already applied or already buffered.
    Duplicate,
}

impl MapState {
    pub fn new(id: &str) -> Self {
        Self {
            id: id.to_string(),
            next_seq: 0,
            pending: BTreeMap::new(),
            frames: BTreeMap::new(),
            strategy: Box::new(SimpleStacking::default()),
            version: 0,
            glb_cache: None,
        }
    }

    /// Takes one result; applies every result that is now in order.
    pub fn receive(&mut self, r: MeshResult) -> Received {
        let seq = r.map_seq();
        if seq < self.next_seq || self.pending.contains_key(&seq) {
            return Received::Duplicate;
        }
        self.pending.insert(seq, r);
        let mut applied = 0;
        while let Some(r) = self.pending.remove(&self.next_seq) {
            let entry = match r {
                MeshResult::Mesh(m) => {
                    let world = to_world(&m.mesh_camera_m, &m.world_from_camera);
                    self.strategy.add(&world);
                    self.version += 1;
                    Applied::Mesh(FrameRecord {
                        drone_id: m.id.drone_id.clone(),
                        drone_seq: m.id.drone_seq,
                        worker_id: m.worker_id.clone(),
                        method: m.method.clone(),
                        model_id: m.model_id.clone(),
                        mesh_world_m: world,
                    })
                }
                MeshResult::Failure { reason, .. } => Applied::Failed { reason },
            };
            self.frames.insert(self.next_seq, entry);
            self.next_seq += 1;
            applied += 1;
        }
        Received::Applied(applied)
    }

    pub fn mesh(&self) -> &TriMesh {
        self.strategy.mesh()
    }

    /// Keyframes whose mesh is in the map.
    pub fn keyframes(&self) -> usize {
        self.frames
            .values()
            .filter(|f| matches!(f, Applied::Mesh(_)))
            .count()
    }

    /// The merged map as GLB, cached per version.
    pub fn glb(&mut self) -> Result<Vec<u8>, terrainmesh_geometry::GeometryError> {
        if let Some((v, bytes)) = &self.glb_cache
            && *v == self.version
        {
            return Ok(bytes.clone());
        }
        let bytes = gltf::mesh_to_glb(self.strategy.mesh(), &self.id)?;
        self.glb_cache = Some((self.version, bytes.clone()));
        Ok(bytes)
    }
}
