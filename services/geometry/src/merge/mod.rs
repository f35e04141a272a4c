//! Global map merging strategies.
//!
//! A local mesh arrives in its camera frame with faces wound away from the camera; in the
//! map it is moved to the world frame (`V R^T + 1 p^T`, paper section III) and its winding
//! reversed so its normals face the camera that saw it (up, for a nadir drone).

use crate::{Intrinsics, Pose, TriMesh, classes};
use nalgebra::Vector3;
use std::sync::Arc;

pub mod paper;

pub use paper::{PaperMerge, PaperMergeConfig};

/// One keyframe's local mesh as a merge strategy sees it.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// Camera frame, metres, faces wound away from the camera.
    pub mesh_camera_m: &'a TriMesh,
    pub world_from_camera: &'a Pose,
    pub intrinsics: &'a Intrinsics,
}

/// What merging one keyframe did to the map.
#[derive(Debug, Clone, PartialEq)]
pub enum MergeOutcome {
    /// Stacking: the mesh became this part of the map.
    Part(Arc<MapPart>),
    /// The paper merge took part of the mesh in.
    Merged {
        /// Fraction of the image the global mesh covered before.
        coverage: f64,
        added_vertices: u32,
        /// Kept local faces plus stitch faces.
        added_faces: u32,
        stitched_faces: u32,
        removed_local_faces: u32,
        /// Global vertices CPD moved.
        moved_vertices: u32,
        /// Boundary edges the stitch could not constrain (they crossed another).
        skipped_constraints: u32,
        /// Removed local faces restored because the stitch left them open.
        restored_local_faces: u32,
        /// Pits of the map near the keyframe lifted to their lowest neighbour's height.
        lifted_pits: u32,
        /// New faces left out as islands: pieces no stitch joined to the map.
        dropped_island_faces: u32,
    },
    /// The global mesh already covered the keyframe (nothing added).
    Duplicate { coverage: f64, moved_vertices: u32 },
    /// Nothing of the mesh could be used.
    Rejected { reason: String },
}

impl MergeOutcome {
    /// The part the mesh became, for strategies that keep parts per keyframe.
    pub fn part(&self) -> Option<Arc<MapPart>> {
        match self {
            MergeOutcome::Part(p) => Some(p.clone()),
            _ => None,
        }
    }
}

/// Which strategy a map uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MergeKind {
    /// Every local mesh side by side (the paper's baseline).
    Stacking,
    /// The paper's merge ([`PaperMerge`]).
    #[default]
    Paper,
}

impl MergeKind {
    /// A fresh strategy of this kind.
    pub fn strategy(self, paper: &PaperMergeConfig) -> Box<dyn MergeStrategy> {
        match self {
            MergeKind::Stacking => Box::new(SimpleStacking::default()),
            MergeKind::Paper => Box::new(PaperMerge::new(*paper)),
        }
    }
}

impl std::str::FromStr for MergeKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "stacking" => Ok(MergeKind::Stacking),
            "paper" | "merge" => Ok(MergeKind::Paper),
            other => Err(format!(
                "unknown merge strategy `{other}` (stacking or paper)"
            )),
        }
    }
}

/// A local mesh in the world frame, normals facing the camera.
pub fn to_world(local_camera_m: &TriMesh, world_from_camera: &Pose) -> TriMesh {
    let mut m = local_camera_m.transformed(world_from_camera);
    for f in &mut m.faces {
        f.swap(1, 2);
    }
    m
}

/// One immutable piece of a merged map, shared (`Arc`) between the map, its keyframe
/// record and any snapshot being encoded. Positions are stored as f32 (what the GLB holds;
/// 0.1 mm at 1 km from the origin) and faces are shared between parts of the same topology
/// (every 32 x 32 grid keyframe), so a grid keyframe costs about 15 KiB.
#[derive(Debug, Clone, PartialEq)]
pub struct MapPart {
    /// World frame (local ENU), metres.
    pub positions_m: Vec<[f32; 3]>,
    /// Vertex indices into this part's positions.
    pub faces: Arc<Vec<[u32; 3]>>,
    pub colors: Option<Vec<[u8; 3]>>,
    pub class_scores: Option<Vec<[f32; classes::COUNT]>>,
}

impl MapPart {
    /// A part from a world-frame mesh (faces not yet shared; [`MergeStrategy::restore_part`]
    /// shares them).
    pub fn from_world(mesh: &TriMesh) -> Self {
        Self {
            positions_m: mesh
                .vertices
                .iter()
                .map(|v| [v.x as f32, v.y as f32, v.z as f32])
                .collect(),
            faces: Arc::new(mesh.faces.clone()),
            colors: mesh.colors.clone(),
            class_scores: mesh.class_scores.clone(),
        }
    }

    /// The part as a mesh (f64 positions of the stored f32 ones).
    pub fn to_mesh(&self) -> TriMesh {
        TriMesh {
            vertices: self
                .positions_m
                .iter()
                .map(|p| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64))
                .collect(),
            faces: self.faces.as_ref().clone(),
            colors: self.colors.clone(),
            uvs: None,
            class_scores: self.class_scores.clone(),
        }
    }

    /// Heap bytes this part holds on its own (shared faces not counted).
    pub fn own_heap_bytes(&self) -> usize {
        self.positions_m.len() * 12
            + self.colors.as_ref().map_or(0, |c| c.len() * 3)
            + self
                .class_scores
                .as_ref()
                .map_or(0, |c| c.len() * 4 * classes::COUNT)
    }
}

/// The parts of a map as one mesh (attributes kept only when every part has them).
pub fn concat_parts(parts: &[Arc<MapPart>]) -> TriMesh {
    let mut out = TriMesh::default();
    let all_colors = parts.iter().all(|p| p.colors.is_some());
    let all_scores = parts.iter().all(|p| p.class_scores.is_some());
    let mut colors = Vec::new();
    let mut scores = Vec::new();
    for p in parts {
        let base = out.vertices.len() as u32;
        out.vertices.extend(
            p.positions_m
                .iter()
                .map(|q| Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)),
        );
        out.faces
            .extend(p.faces.iter().map(|f| f.map(|i| i + base)));
        if all_colors && let Some(c) = &p.colors {
            colors.extend_from_slice(c);
        }
        if all_scores && let Some(c) = &p.class_scores {
            scores.extend_from_slice(c);
        }
    }
    if all_colors && !parts.is_empty() {
        out.colors = Some(colors);
    }
    if all_scores && !parts.is_empty() {
        out.class_scores = Some(scores);
    }
    out
}

/// How a map grows by one local mesh at a time. Meshes are added in map-sequence order, so
/// the result depends only on the sequence of meshes. The merged map is a list of
/// immutable parts, so a snapshot (for encoding a GLB) is a copy of `Arc`s, never of
/// vertices.
pub trait MergeStrategy: Send + Sync + std::fmt::Debug {
    /// Short name for logs and `/maps`.
    fn name(&self) -> &'static str;
    /// Merges one keyframe's local mesh.
    fn add(&mut self, obs: &Observation) -> MergeOutcome;
    /// Puts back a part this strategy made before (restoring stored per-keyframe parts);
    /// an error for strategies that do not keep parts per keyframe.
    fn restore_part(&mut self, part: MapPart) -> Result<Arc<MapPart>, String> {
        drop(part);
        Err(format!(
            "the {} merge keeps no per-keyframe parts",
            self.name()
        ))
    }
    /// The whole state as bytes, for strategies whose map is not a list of per-keyframe
    /// parts (`None`: the parts are the state).
    fn encode_state(&self) -> Option<Vec<u8>> {
        None
    }
    /// Replaces the map by a state [`MergeStrategy::encode_state`] made.
    fn restore_state(&mut self, _bytes: &[u8]) -> Result<(), String> {
        Err(format!("the {} merge has no state snapshot", self.name()))
    }
    /// The merged map's parts (shared, cheap to clone).
    fn parts(&self) -> Vec<Arc<MapPart>>;
    fn vertex_count(&self) -> usize;
    fn face_count(&self) -> usize;
    /// World-frame bounds (min, max), metres; `None` while empty.
    fn bounds(&self) -> Option<([f32; 3], [f32; 3])>;
    /// Heap bytes held by the map (parts and shared faces, each counted once).
    fn heap_bytes(&self) -> usize;
}

/// The paper's "simple stacking" baseline: every local mesh is kept side by side.
#[derive(Debug, Default, Clone)]
pub struct SimpleStacking {
    parts: Vec<Arc<MapPart>>,
    vertices: usize,
    faces: usize,
    bounds: Option<([f32; 3], [f32; 3])>,
    /// Distinct face lists (shared between parts of the same topology).
    topologies: Vec<Arc<Vec<[u32; 3]>>>,
}

impl MergeStrategy for SimpleStacking {
    fn name(&self) -> &'static str {
        "stacking"
    }

    fn add(&mut self, obs: &Observation) -> MergeOutcome {
        let world = to_world(obs.mesh_camera_m, obs.world_from_camera);
        MergeOutcome::Part(self.insert_part(MapPart::from_world(&world)))
    }

    fn restore_part(&mut self, part: MapPart) -> Result<Arc<MapPart>, String> {
        Ok(self.insert_part(part))
    }

    fn parts(&self) -> Vec<Arc<MapPart>> {
        self.parts.clone()
    }

    fn vertex_count(&self) -> usize {
        self.vertices
    }

    fn face_count(&self) -> usize {
        self.faces
    }

    fn bounds(&self) -> Option<([f32; 3], [f32; 3])> {
        self.bounds
    }

    fn heap_bytes(&self) -> usize {
        self.parts
            .iter()
            .map(|p| p.own_heap_bytes() + std::mem::size_of::<MapPart>() + 16)
            .sum::<usize>()
            + self.topologies.iter().map(|t| t.len() * 12).sum::<usize>()
            + self.parts.capacity() * std::mem::size_of::<Arc<MapPart>>()
    }
}

impl SimpleStacking {
    fn insert_part(&mut self, mut part: MapPart) -> Arc<MapPart> {
        match self
            .topologies
            .iter()
            .find(|t| Arc::ptr_eq(t, &part.faces) || t.as_slice() == part.faces.as_slice())
        {
            Some(t) => part.faces = t.clone(),
            None => self.topologies.push(part.faces.clone()),
        }
        for p in &part.positions_m {
            let (lo, hi) = self.bounds.get_or_insert((*p, *p));
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        self.vertices += part.positions_m.len();
        self.faces += part.faces.len();
        let part = Arc::new(part);
        self.parts.push(part.clone());
        part
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stacking_concatenates_and_world_meshes_face_the_camera() {
        // A nadir camera 100 m up looking down at a local triangle.
        let pose = Pose::from_axes(
            Vector3::new(5.0, 6.0, 100.0),
            nalgebra::Matrix3::from_columns(&[
                Vector3::new(0.0, -1.0, 0.0),
                Vector3::new(-1.0, 0.0, 0.0),
                Vector3::new(0.0, 0.0, -1.0),
            ]),
        );
        let local = TriMesh::new(
            vec![
                Vector3::new(0.0, 0.0, 100.0),
                Vector3::new(1.0, 0.0, 100.0),
                Vector3::new(1.0, 1.0, 100.0),
            ],
            vec![[0, 1, 2]],
        );
        // Local winding: normal away from the camera (+z camera).
        let [a, b, c] = local.faces[0].map(|i| local.vertices[i as usize]);
        assert!((b - a).cross(&(c - a)).z > 0.0);
        let w = to_world(&local, &pose);
        let [a, b, c] = w.faces[0].map(|i| w.vertices[i as usize]);
        assert!(
            (b - a).cross(&(c - a)).z > 0.0,
            "world normal must point up"
        );
        assert!(w.vertices.iter().all(|v| v.z.abs() < 1e-9));
        let mut s = SimpleStacking::default();
        let k = Intrinsics::square(64, 64.0);
        let obs = Observation {
            mesh_camera_m: &local,
            world_from_camera: &pose,
            intrinsics: &k,
        };
        let a = s.add(&obs).part().expect("part");
        let b = s.add(&obs).part().expect("part");
        assert!(Arc::ptr_eq(&a.faces, &b.faces), "one topology, shared");
        assert_eq!((s.vertex_count(), s.face_count()), (6, 2));
        let merged = concat_parts(&s.parts());
        assert_eq!(merged.vertices.len(), 6);
        assert_eq!(merged.faces[1], [3, 4, 5].map(|i| w.faces[0][i - 3] + 3));
        assert_eq!(a.to_mesh().faces, w.faces);
    }
}
