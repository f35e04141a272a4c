//! Per-map state: mesh results applied in map-sequence order, the durable watermark and
//! gap detection, and the per-version GLB cache. No zenoh, no storage.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant};
use terrainmesh_geometry::geodesy::GeodeticOrigin;
use terrainmesh_geometry::gltf::GlbColor;
use terrainmesh_geometry::merge::{MapPart, MergeOutcome, MergeStrategy, Observation};
use terrainmesh_geometry::tiles::TileTree;
use terrainmesh_geometry::{Intrinsics, Pose};
use terrainmesh_proto::codec::{MapProgress, MeshResult};

/// The version of a GLB variant and its bytes while downloads hold them.
type GlbSlot = Option<(u64, Weak<Vec<u8>>)>;

/// One applied keyframe. Its world mesh is not copied: it shares the map's part.
#[derive(Debug, Clone)]
pub struct FrameRecord {
    pub drone_id: String,
    pub drone_seq: u64,
    pub worker_id: String,
    pub method: String,
    /// Refinement model id ("" when the mesh was not refined).
    pub model_id: String,
    /// The segmenter of the class scores ("" when the mesh had none).
    pub segmenter_id: String,
    /// The part the keyframe became in the map (stacking; `None` for the paper merge,
    /// whose map is one mesh).
    pub part: Option<Arc<MapPart>>,
    pub outcome: FrameOutcome,
    /// Where the camera was, in the map's frame (None for keyframes restored from
    /// segments written before version 3, which did not keep it).
    pub camera: Option<Box<FrameCamera>>,
    /// When its result reached this merger from a worker (not kept: `None` for keyframes
    /// restored at start).
    pub received_at: Option<Instant>,
}

/// A keyframe's camera as the map saw it: pose in the map's ENU frame (after moving it
/// from the keyframe's own geodetic origin, if it had another), intrinsics, capture time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameCamera {
    pub world_from_camera: Pose,
    pub intrinsics: Intrinsics,
    pub capture_time_ns: u64,
}

/// What merging did with a keyframe's mesh (listed in `/maps/{map}/frames`).
#[derive(Debug, Clone, PartialEq)]
pub enum FrameOutcome {
    /// Kept whole, beside the others (stacking).
    Stacked,
    /// Merged in: `added_faces` new faces (kept local ones and the stitch).
    Merged { coverage: f32, added_faces: u32 },
    /// The map already covered `coverage` of its image: nothing added.
    Duplicate { coverage: f32 },
    /// Nothing of it could be used.
    Rejected { reason: String },
}

impl FrameOutcome {
    pub fn name(&self) -> &'static str {
        match self {
            FrameOutcome::Stacked => "stacked",
            FrameOutcome::Merged { .. } => "merged",
            FrameOutcome::Duplicate { .. } => "duplicate",
            FrameOutcome::Rejected { .. } => "rejected",
        }
    }
}

/// What became of one map sequence number.
#[derive(Debug, Clone)]
pub enum Applied {
    Mesh(FrameRecord),
    Failed { reason: String },
}

/// The largest GLB a map may have (glTF's binary chunk lengths are u32).
pub const GLB_LIMIT_BYTES: u64 = u32::MAX as u64;

/// Areas of one version of a map (computed once per version, off the async runtime).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AreaStats {
    /// Surface area per class (`None` unless every keyframe has class scores).
    pub class_m2: Option<[f64; terrainmesh_geometry::classes::COUNT]>,
    /// The ground the map covers seen from above ([`covered_area_m2`]) and the cell size
    /// counted with (`None` for a map without faces).
    ///
    /// [`covered_area_m2`]: terrainmesh_geometry::map_quality::covered_area_m2
    pub covered_m2: Option<(f64, f64)>,
}

/// Top-down cell of the covered area, metres (coarser for very large maps).
pub const COVERED_AREA_CELL_M: f64 = 0.25;

/// One map.
#[derive(Debug)]
pub struct MapState {
    pub id: String,
    /// Random id of this map's stored state (part of every ETag).
    pub incarnation: u64,
    /// Next map sequence number to apply: every seq below it is applied (and, with a
    /// store, stored): the durable watermark.
    pub next_seq: u64,
    /// Results that arrived before an earlier sequence number.
    pub pending: BTreeMap<u64, MeshResult>,
    pub frames: BTreeMap<u64, Applied>,
    pub strategy: Box<dyn MergeStrategy>,
    /// Where the map's ENU frame sits on the globe: configured, or the first keyframe's
    /// that had one; kept in every segment.
    pub origin: Option<GeodeticOrigin>,
    /// Keyframes moved into the map's frame from another geodetic origin.
    pub reframed: u64,
    /// Increases by one per applied keyframe with a mesh.
    pub version: u64,
    /// Sequence numbers below this are stored as segments (snapshots), not as results.
    pub compacted_to: u64,
    /// When the current gap (pending results behind a missing `next_seq`) was last asked
    /// for (or first seen).
    gap_asked: Option<Instant>,
    /// When the last result arrived from a worker (not from the store at start).
    pub last_received: Option<Instant>,
    /// Finished (Unix seconds) by the ground station or after its idle time: ingest
    /// refuses its keyframes until it is reopened.
    pub finished_at: Option<u64>,
    /// The GLB of a version while any download of it is in flight (weak: shared by
    /// concurrent downloads, freed when the last one ends, never held between them).
    /// Per colour variant (rgb, semantic, elevation): the version and the bytes of the GLB
    /// downloads of it in flight share.
    glb_cache: Mutex<[GlbSlot; 3]>,
    /// Area per class of one version (`None` inside when the map has no class scores).
    area_cache: Mutex<Option<(u64, AreaStats)>>,
    /// The tile tree of the latest version anyone asked for (held: a viewer asks for its
    /// tiles one by one after the tileset; about one more copy of the map's mesh).
    tiles_cache: Mutex<Option<TilesCache>>,
    /// Held while a tile tree is built, so concurrent requests do not build it twice.
    pub tiles_build: Arc<tokio::sync::Mutex<()>>,
}

/// A built tile tree: its version, when it was built and how long that took.
#[derive(Debug, Clone)]
struct TilesCache {
    version: u64,
    tree: Arc<TileTree>,
    built: Instant,
    took: Duration,
}

/// A kept tile tree as [`MapState::cached_tiles`] gives it.
#[derive(Debug, Clone)]
pub struct CachedTiles {
    pub version: u64,
    pub tree: Arc<TileTree>,
    /// The current version, or built recently enough to serve while the map moves on
    /// (younger than twice its build time, at least 2 s): large maps are rebuilt at most
    /// half the time, not once per keyframe.
    pub usable: bool,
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
    /// A new, empty map merged by `strategy`.
    pub fn new(id: &str, incarnation: u64, strategy: Box<dyn MergeStrategy>) -> Self {
        Self {
            id: id.to_string(),
            incarnation,
            next_seq: 0,
            pending: BTreeMap::new(),
            frames: BTreeMap::new(),
            strategy,
            origin: None,
            reframed: 0,
            version: 0,
            compacted_to: 0,
            gap_asked: None,
            last_received: None,
            finished_at: None,
            glb_cache: Mutex::new([None, None, None]),
            area_cache: Mutex::new(None),
            tiles_cache: Mutex::new(None),
            tiles_build: Arc::new(tokio::sync::Mutex::new(())),
        }
    }

    /// `finished` when it is; else `live` while keyframes arrive (one within
    /// `idle_after`, or results wait to be applied), `idle` otherwise (also after a restart
    /// until the next one); and the age of the last one in seconds, if one came since the
    /// start.
    pub fn activity(&self, idle_after: Duration) -> (&'static str, Option<f64>) {
        let age = self.last_received.map(|t| t.elapsed().as_secs_f64());
        let live = !self.pending.is_empty() || age.is_some_and(|a| a < idle_after.as_secs_f64());
        let state = match (self.finished_at, live) {
            (Some(_), _) => "finished",
            (None, true) => "live",
            (None, false) => "idle",
        };
        (state, age)
    }

    /// Puts back one entry of a stored segment at `seq` (must be the next to apply).
    pub fn restore_entry(&mut self, seq: u64, entry: crate::segment::Entry) -> Result<(), String> {
        if seq != self.next_seq {
            return Err(format!(
                "segment entry {seq} does not follow {} in map `{}`",
                self.next_seq, self.id
            ));
        }
        let applied = match entry {
            crate::segment::Entry::Mesh { mut record, part } => {
                record.part = match part {
                    Some(p) => Some(self.strategy.restore_part(p)?),
                    None => None,
                };
                self.version += 1;
                Applied::Mesh(*record)
            }
            crate::segment::Entry::Failed { reason } => Applied::Failed { reason },
        };
        self.frames.insert(seq, applied);
        self.next_seq += 1;
        self.compacted_to = self.next_seq;
        Ok(())
    }

    /// The applied entries `from..to` (for a segment), if all are applied.
    pub fn entries(&self, from: u64, to: u64) -> Option<Vec<&Applied>> {
        (from..to).map(|s| self.frames.get(&s)).collect()
    }

    /// Whether `r` would be a duplicate (already applied or buffered).
    pub fn is_duplicate(&self, seq: u64) -> bool {
        seq < self.next_seq || self.pending.contains_key(&seq)
    }

    /// Takes one result; applies every result that is now in order.
    pub fn receive(&mut self, r: MeshResult) -> Received {
        let seq = r.map_seq();
        if self.is_duplicate(seq) {
            return Received::Duplicate;
        }
        self.pending.insert(seq, r);
        let mut applied = 0;
        while let Some(r) = self.pending.remove(&self.next_seq) {
            let entry = match r {
                MeshResult::Mesh(m) => {
                    let world_from_camera =
                        self.map_frame_pose(&m.world_from_camera, m.geodetic_origin.as_ref());
                    let _span = tracing::debug_span!(
                        "merge",
                        map = %self.id,
                        seq = self.next_seq,
                        strategy = self.strategy.name()
                    )
                    .entered();
                    let outcome = self.strategy.add(&Observation {
                        mesh_camera_m: &m.mesh_camera_m,
                        world_from_camera: &world_from_camera,
                        intrinsics: &m.intrinsics,
                    });
                    // What the merge did (coverage; cut, stitch, fill, islands and pits
                    // counts), for the log; a stacked part is a whole mesh.
                    if !matches!(outcome, MergeOutcome::Part(_)) {
                        tracing::debug!(?outcome, "merge outcome");
                    }
                    let part = outcome.part();
                    let outcome = match outcome {
                        MergeOutcome::Part(_) => FrameOutcome::Stacked,
                        MergeOutcome::Merged {
                            coverage,
                            added_faces,
                            ..
                        } => FrameOutcome::Merged {
                            coverage: coverage as f32,
                            added_faces,
                        },
                        MergeOutcome::Duplicate { coverage, .. } => FrameOutcome::Duplicate {
                            coverage: coverage as f32,
                        },
                        MergeOutcome::Rejected { reason } => FrameOutcome::Rejected { reason },
                    };
                    self.version += 1;
                    Applied::Mesh(FrameRecord {
                        drone_id: m.id.drone_id.clone(),
                        drone_seq: m.id.drone_seq,
                        worker_id: m.worker_id.clone(),
                        method: m.method.clone(),
                        model_id: m.model_id.clone(),
                        segmenter_id: m.segmenter_id.clone(),
                        part,
                        outcome,
                        camera: Some(Box::new(FrameCamera {
                            world_from_camera,
                            intrinsics: m.intrinsics,
                            capture_time_ns: m.capture_time_ns,
                        })),
                        // Set by live results only (the store's at start leave it `None`).
                        received_at: self.last_received,
                    })
                }
                MeshResult::Failure { reason, .. } => Applied::Failed { reason },
            };
            self.frames.insert(self.next_seq, entry);
            self.next_seq += 1;
            applied += 1;
        }
        if applied > 0 {
            self.gap_asked = None;
        }
        Received::Applied(applied)
    }

    /// A keyframe's pose in the map's frame. A keyframe with a geodetic origin gives the
    /// map its origin if it has none; one with another origin is moved into the map's
    /// frame exactly (rigid ENU to ENU through ECEF); one without is in the map's frame.
    fn map_frame_pose(&mut self, pose: &Pose, origin: Option<&GeodeticOrigin>) -> Pose {
        let Some(kf_origin) = origin else {
            return *pose;
        };
        let map_origin = *self.origin.get_or_insert(*kf_origin);
        if map_origin == *kf_origin {
            return *pose;
        }
        self.reframed += 1;
        let (r, t) = map_origin.enu_from_other_enu(kf_origin);
        let rotation =
            nalgebra::UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix(&r));
        Pose {
            translation_m: r * pose.translation_m + t,
            rotation: rotation * pose.rotation,
        }
    }

    /// The missing sequence numbers to ask for, if results wait behind a gap that has
    /// lasted `after` since it was seen or last asked for (at most `limit`).
    pub fn missing(&mut self, now: Instant, after: Duration, limit: usize) -> Vec<u64> {
        let Some((&last, _)) = self.pending.last_key_value() else {
            self.gap_asked = None;
            return Vec::new();
        };
        let since = *self.gap_asked.get_or_insert(now);
        if now.duration_since(since) < after {
            return Vec::new();
        }
        self.gap_asked = Some(now);
        (self.next_seq..last)
            .filter(|s| !self.pending.contains_key(s))
            .take(limit)
            .collect()
    }

    /// The map's parts (a snapshot: `Arc`s only).
    pub fn parts(&self) -> Vec<Arc<MapPart>> {
        self.strategy.parts()
    }

    /// Heap bytes of the map's geometry and records (an estimate: parts, shared faces,
    /// frame records; not the allocator's overhead).
    pub fn heap_bytes(&self) -> usize {
        self.strategy.heap_bytes()
            + self.frames.len() * (std::mem::size_of::<Applied>() + 64)
            + self
                .frames
                .values()
                .map(|f| match f {
                    Applied::Mesh(r) => {
                        r.drone_id.len()
                            + r.worker_id.len()
                            + r.method.len()
                            + r.model_id.len()
                            + r.segmenter_id.len()
                    }
                    Applied::Failed { reason } => reason.len(),
                })
                .sum::<usize>()
    }

    /// Keyframes whose mesh is in the map (one version per applied mesh).
    pub fn keyframes(&self) -> usize {
        self.version as usize
    }

    /// What the merger publishes of this map.
    pub fn progress(&self) -> MapProgress {
        MapProgress {
            map_id: self.id.clone(),
            version: self.version,
            keyframes: self.keyframes() as u64,
            vertices: self.strategy.vertex_count() as u64,
            faces: self.strategy.face_count() as u64,
            durable_seq: self.next_seq,
            incarnation: self.incarnation,
            deleted: false,
            finished: self.finished_at.is_some(),
        }
    }

    /// The ETag of the current version: map id, incarnation and version.
    pub fn etag(&self) -> String {
        self.etag_at(self.version)
    }

    /// The ETag of `version` of this map.
    pub fn etag_at(&self, version: u64) -> String {
        format!("\"{}-{:016x}-{}\"", self.id, self.incarnation, version)
    }

    /// The ETag of the current version's GLB with `color` (rgb: [`MapState::etag`]; the
    /// other variants add their name, so a cache never answers one with another).
    pub fn glb_etag(&self, color: GlbColor) -> String {
        match color {
            GlbColor::Rgb => self.etag(),
            other => format!(
                "\"{}-{:016x}-{}-{}\"",
                self.id,
                self.incarnation,
                self.version,
                other.name()
            ),
        }
    }

    /// An upper bound of the GLB size of the merged mesh, bytes.
    pub fn glb_bytes_estimate(&self) -> u64 {
        // Position, normal, RGBA colour and a 4-byte feature id per vertex; three u32 per
        // face; the class table.
        8192 + self.strategy.vertex_count() as u64 * 32 + self.strategy.face_count() as u64 * 12
    }

    fn variant(color: GlbColor) -> usize {
        match color {
            GlbColor::Rgb => 0,
            GlbColor::Semantic => 1,
            GlbColor::Elevation => 2,
        }
    }

    /// The GLB of this version with `color`, if a download of it is still in flight.
    pub fn cached_glb(&self, color: GlbColor) -> Option<Arc<Vec<u8>>> {
        let c = self.glb_cache.lock().unwrap_or_else(|p| p.into_inner());
        c[Self::variant(color)]
            .as_ref()
            .filter(|(v, _)| *v == self.version)
            .and_then(|(_, b)| b.upgrade())
    }

    /// The areas of the current version, if computed.
    pub fn cached_areas(&self) -> Option<AreaStats> {
        let c = self.area_cache.lock().unwrap_or_else(|p| p.into_inner());
        c.as_ref()
            .filter(|(v, _)| *v == self.version)
            .map(|(_, a)| *a)
    }

    /// Keeps the areas computed for `version`.
    pub fn cache_areas(&self, version: u64, areas: AreaStats) {
        let mut c = self.area_cache.lock().unwrap_or_else(|p| p.into_inner());
        if c.as_ref().is_none_or(|(v, _)| *v <= version) {
            *c = Some((version, areas));
        }
    }

    /// The kept tile tree, if one was built.
    pub fn cached_tiles(&self) -> Option<CachedTiles> {
        let c = self.tiles_cache.lock().unwrap_or_else(|p| p.into_inner());
        c.as_ref().map(|c| CachedTiles {
            version: c.version,
            tree: c.tree.clone(),
            usable: c.version == self.version
                || c.built.elapsed() < (2 * c.took).max(Duration::from_secs(2)),
        })
    }

    /// Keeps the tile tree built for `version` in `took` (a newer one already kept wins).
    pub fn cache_tiles(&self, version: u64, tree: &Arc<TileTree>, took: Duration) {
        let mut c = self.tiles_cache.lock().unwrap_or_else(|p| p.into_inner());
        if c.as_ref().is_none_or(|c| c.version < version) {
            *c = Some(TilesCache {
                version,
                tree: tree.clone(),
                built: Instant::now(),
                took,
            });
        }
    }

    /// Shares the GLB encoded for `version` with concurrent downloads (ignored if the map
    /// moved on).
    pub fn cache_glb(&self, version: u64, color: GlbColor, bytes: &Arc<Vec<u8>>) {
        if version == self.version {
            self.glb_cache.lock().unwrap_or_else(|p| p.into_inner())[Self::variant(color)] =
                Some((version, Arc::downgrade(bytes)));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use terrainmesh_geometry::merge::SimpleStacking;
    use terrainmesh_proto::ErrorCode;

    fn failure(seq: u64) -> MeshResult {
        MeshResult::Failure {
            map_id: "m".into(),
            map_seq: seq,
            code: ErrorCode::ReconstructionFailed,
            reason: "test".into(),
        }
    }

    #[test]
    fn a_gap_is_asked_for_after_a_while_and_again_until_filled() {
        let mut m = MapState::new("m", 1, Box::new(SimpleStacking::default()));
        let t0 = Instant::now();
        assert_eq!(m.receive(failure(0)), Received::Applied(1));
        assert_eq!(m.receive(failure(3)), Received::Applied(0));
        assert_eq!(m.receive(failure(5)), Received::Applied(0));
        let after = Duration::from_secs(1);
        assert!(m.missing(t0, after, 100).is_empty(), "just seen");
        assert_eq!(m.missing(t0 + after, after, 100), vec![1, 2, 4]);
        assert!(m.missing(t0 + after, after, 100).is_empty(), "just asked");
        assert_eq!(m.missing(t0 + 2 * after, after, 2), vec![1, 2]);
        assert_eq!(m.receive(failure(1)), Received::Applied(1));
        assert_eq!(m.receive(failure(2)), Received::Applied(2));
        assert_eq!(m.receive(failure(3)), Received::Duplicate);
        assert_eq!(m.progress().durable_seq, 4);
        assert_eq!(m.receive(failure(4)), Received::Applied(2));
        assert!(m.missing(t0 + 9 * after, after, 100).is_empty());
        assert_eq!(m.progress().durable_seq, 6);
    }

    #[test]
    fn etags_differ_between_incarnations_of_one_map() {
        let stacking = || Box::new(SimpleStacking::default());
        let (a, b) = (
            MapState::new("m", 1, stacking()),
            MapState::new("m", 2, stacking()),
        );
        assert_eq!(a.version, b.version);
        assert_ne!(a.etag(), b.etag());
    }
}
