//! The paper's merge (TerrainMesh section V-D, Fig. 4-5): one global mesh per map that
//! grows only where keyframes see new ground.
//!
//! For each local mesh, in map order:
//! 1. **Coverage.** The global faces near the keyframe (a uniform grid over world x-y
//!    indexes every face by the cell of its centroid) are projected into its camera and
//!    rasterized (front-facing faces only, z-buffered, at most
//!    [`PaperMergeConfig::coverage_raster_px`] pixels on a side). If they cover at least
//!    [`PaperMergeConfig::duplicate_coverage`] of the image, the keyframe is a duplicate.
//! 2. **Refinement.** The visible global vertices (the source) are registered to points
//!    sampled on the local faces that the global projection covers (the target) by
//!    non-rigid CPD ([`crate::cpd`]); the field moves every global vertex near the
//!    keyframe. With [`PaperMergeConfig::fuse`] (beyond the paper), each visible global
//!    vertex then also takes the local surface's point on its ray (where the depths agree
//!    within [`PaperMergeConfig::fusion_gate_depth_frac`]) into an uncertainty-weighted
//!    running mean: an observation weighs `1 / ((r0 + r^2) (z / 100 m)^2)`, where `r` is
//!    its distance from the image centre (0 centre, 1 corner) and `z` its depth, since a
//!    local mesh is best near the centre of its image and errors grow with depth. A
//!    vertex first placed by the border of one image moves most of the way to the surface
//!    a later keyframe sees near its centre, so the map improves as drones fly over it
//!    again; duplicates refine the map too. The vertex's class scores take the local
//!    surface's scores at that point (perspective-correct barycentric mix of its face's
//!    vertices) into the same running mean, so a place seen again gets the views'
//!    consensus, not only its first observer's classes. Without it, CPD's move is all
//!    (the paper) and duplicates change nothing.
//! 3. **Cut.** Local faces whose projection overlaps the (deformed) global projection by
//!    more than [`OVERLAP_EPS_PX2`] are removed, so the two meshes no longer intersect
//!    in the image plane.
//! 4. **Stitch.** The boundary vertices and edges of both meshes (in the image plane) go
//!    into spade's constrained Delaunay triangulation, the boundary edges as constraints.
//!    A triangle of it becomes a new face when it lies in the region of the removed local
//!    faces, outside both meshes, overlaps neither, keeps the mesh an oriented manifold,
//!    and has no edge longer than [`PaperMergeConfig::max_stitch_edge_depth_frac`] of the
//!    keyframe's median depth (no curtains across depth jumps). Its vertices already have
//!    3D positions (global vertices, or local ones lifted by their depths and the pose).
//! 5. **Fill** (beyond the paper; [`PaperMergeConfig::fill_holes`]). The stitch refuses
//!    triangles (too long an edge, a non-manifold edge, a bowtie), and a global face can
//!    cover a local one in this view yet lie elsewhere in the world (a roof's curtain seen
//!    from the other side): both leave the map with holes, seen from above, where the
//!    keyframe saw ground. The map near the keyframe (global faces, kept local faces,
//!    stitch faces) and the removed local faces are rasterized top-down on world x-y cells
//!    of [`PaperMergeConfig::fill_cell_depth_frac`] of the median depth; a removed face
//!    with at least [`PaperMergeConfig::fill_min_lost_frac`] of its cells open is restored
//!    to the kept faces and the stitch is redone, at most [`MAX_FILL_ROUNDS`] times. A
//!    restored face may overlap the global mesh in the image (a double layer: up to about
//!    3 % of an image more on the held-out flights, docs/RESULTS.md, "The global map") in exchange
//!    for the ground it keeps.
//!    **Islands** (5b, beyond the paper). The new faces (kept local faces and the stitch,
//!    joined where they share a local vertex) fall into pieces; a piece that no stitch
//!    face joins to the map and that holds fewer than
//!    [`PaperMergeConfig::island_max_local_frac`] of the keyframe's faces is not added
//!    ([`drop_islands`]). Such scraps are what the cut and the fill leave of a keyframe's
//!    border where the map already lies: in the map of a 150 m, 15° tuning flight they were
//!    3 % of the faces and held two thirds of its vertices more than 2 m outside the true
//!    surface's height range (the image border's extrapolated depths, metres under the
//!    ground or under the map). A keyframe's main piece is never one (a new strip starts a
//!    piece of its own), nor is anything of the first keyframe. A scrap the fill restored
//!    goes too: it is where most of those vertices were, and later keyframes cover the
//!    place again.
//! 6. **Close and zip** (beyond the paper; with the fill). Holes of the map near the
//!    keyframe that remain are closed ([`PaperMerge::close_small_loops`]): the map's
//!    boundary near the keyframe is split into loops ([`boundary_loops`]: at a vertex two
//!    loops touch, the walk takes the tightest turn), and a loop that winds against the
//!    side its faces show from above (clockwise along faces that face up, or
//!    counter-clockwise along a fold that faces down: a hole, not an island's outline),
//!    up to the square of [`PaperMergeConfig::close_loop_depth_frac`] of the median depth
//!    in area, is triangulated between its own vertices: from above when it is simple
//!    there, else by the least-area patch ([`least_area_patch`], a loop beside a fin that
//!    crosses itself from above). Then cracks are zipped from their tips
//!    ([`PaperMerge::zip_cracks`]): an ear of the boundary that opens towards the hole,
//!    with a tip angle of at most [`ZIP_MAX_TIP_DEG`] and a gap of at most
//!    [`PaperMergeConfig::zip_gap_depth_frac`] of the depth, gets a face, narrowest first.
//!    Both look as far beyond the keyframe's bounds as the candidate faces hold every face
//!    of the map, and never repeat a face or a directed edge, so the map stays an oriented
//!    manifold.
//! 7. **Pits** (beyond the paper). A vertex near the keyframe below all its neighbours,
//!    more than [`PaperMergeConfig::pit_depth_frac`] of the depth under their median
//!    height, in faces [`PaperMergeConfig::pit_min_slope_deg`] steep on average, is lifted
//!    to its lowest neighbour ([`PaperMerge::lift_pits`]): terrain seen from above has bumps
//!    (trees, roofs) but hardly any one-vertex pits, while a grid border extrapolated past
//!    what its keyframe saw, or a keypoint with a wrong depth, leaves a funnel metres under
//!    the ground. Bumps are left alone: lowering them on the tuning flights cost l2 and
//!    Chamfer (they are mostly real), and so did lifting pits to the median instead of
//!    the lowest neighbour (a real dip between roofs). Only z changes.
//!
//! Everything is deterministic: candidate faces are processed in id order, the target
//! sample is seeded by the map's size, and no hash map is iterated for output.

use super::{MapPart, MergeOutcome, MergeStrategy, Observation};
use crate::cpd::{self, CpdParams};
use crate::mesh_check::{
    DisjointSets, Pixel, cross2, inside_triangle, intersection_area, triangle_bounds,
};
use crate::raster::{NO_FACE, Raster, rasterize_projected};
use crate::{TriMesh, classes};
use nalgebra::Vector3;
use rand::SeedableRng;
use spade::{ConstrainedDelaunayTriangulation, HasPosition, Point2, Triangulation};
use std::hash::{BuildHasherDefault, Hasher};

/// Hash maps of small integer keys with a fast, fixed (unseeded) hash: the merge hashes
/// edge and vertex ids millions of times a second, and SipHash cost a tenth of its time.
/// No map is iterated for output, so the hash does not affect the result.
pub(crate) type HashMap<K, V> = std::collections::HashMap<K, V, BuildHasherDefault<FastHasher>>;
pub(crate) type HashSet<K> = std::collections::HashSet<K, BuildHasherDefault<FastHasher>>;

/// The multiply-rotate hash of rustc's `FxHasher`.
#[derive(Debug, Default, Clone, Copy)]
pub(crate) struct FastHasher(u64);

impl Hasher for FastHasher {
    fn write(&mut self, bytes: &[u8]) {
        for chunk in bytes.chunks(8) {
            let mut b = [0u8; 8];
            b[..chunk.len()].copy_from_slice(chunk);
            self.add(u64::from_le_bytes(b));
        }
    }
    fn write_u8(&mut self, i: u8) {
        self.add(i as u64);
    }
    fn write_u32(&mut self, i: u32) {
        self.add(i as u64);
    }
    fn write_u64(&mut self, i: u64) {
        self.add(i);
    }
    fn write_usize(&mut self, i: usize) {
        self.add(i as u64);
    }
    fn write_i32(&mut self, i: i32) {
        self.add(i as u32 as u64);
    }
    fn finish(&self) -> u64 {
        self.0
    }
}

impl FastHasher {
    fn add(&mut self, x: u64) {
        self.0 = (self.0.rotate_left(5) ^ x).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}
use std::sync::{Arc, Mutex};

/// Two projected faces overlap when their intersection is larger than this, pixels^2.
pub const OVERLAP_EPS_PX2: f64 = 1e-3;

/// World-frame (min, max), metres.
type Bounds = ([f32; 3], [f32; 3]);

/// Tuning of the paper merge. Depth-relative lengths scale with the keyframe's median
/// depth, so the merge behaves the same at every altitude.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct PaperMergeConfig {
    /// A keyframe whose image the global mesh covers at least this much is a duplicate.
    /// The paper's example is 70 %; 85 % maps more of what drones see when keyframes are
    /// sparse (a duplicate's uncovered rest is never added), and gave lower Chamfer on
    /// three of the four evaluation flights (docs/RESULTS.md, "The global map").
    pub duplicate_coverage: f64,
    /// Longest side of the coverage raster, pixels.
    pub coverage_raster_px: u32,
    /// CPD's regularisation, outlier weight, tolerance and iterations (its `beta` and
    /// initial `sigma^2` come from the depth-relative fields below).
    pub cpd: CpdParams,
    /// CPD kernel width as a fraction of the median depth (8 m at 100 m).
    pub cpd_beta_depth_frac: f64,
    /// Initial CPD `sigma` as a fraction of the median depth (3 m at 100 m): the meshes
    /// are already aligned by the poses, so EM starts near the answer.
    pub cpd_sigma_depth_frac: f64,
    /// At most this many visible global vertices are CPD's source (evenly subsampled;
    /// the field then moves every vertex).
    pub cpd_source_points: usize,
    /// Points sampled on the overlapped local faces as CPD's target.
    pub cpd_target_points: usize,
    /// Fuse repeated observations (weighted running mean); see the module docs.
    pub fuse: bool,
    /// `r0` of the observation weight (the centre weighs `1 / r0` times a corner... about).
    pub fusion_r0: f64,
    /// Observations whose depth differs from the vertex's by more than this fraction are
    /// another surface (not fused).
    pub fusion_gate_depth_frac: f64,
    /// Side of the spatial index's cells, metres.
    pub cell_m: f64,
    /// New stitch faces with a 3D edge longer than this fraction of the median depth are
    /// not made.
    pub max_stitch_edge_depth_frac: f64,
    /// Restore removed local faces the stitch leaves open and redo it (step 5 of the
    /// module docs).
    pub fill_holes: bool,
    /// A removed local face is restored when at least this fraction of the world x-y
    /// cells under it is open from above.
    pub fill_min_lost_frac: f64,
    /// Side of those cells as a fraction of the keyframe's median depth (0.9 m at 90 m).
    pub fill_cell_depth_frac: f64,
    /// With `fill_holes`: the map's holes near the keyframe enclosing at most the square of
    /// this fraction of the median depth are closed (0 leaves them; 13.5 m, 182 m^2, at
    /// 90 m).
    pub close_loop_depth_frac: f64,
    /// With `fill_holes`: cracks of the map near a keyframe are zipped from their tips with
    /// faces across gaps of at most this fraction of the median depth (3D; 0 leaves them;
    /// 9 m at 90 m).
    pub zip_gap_depth_frac: f64,
    /// Pits (step 7 of the module docs): a vertex of the map near the keyframe that lies
    /// below every neighbour, by more than this fraction of the median depth under their
    /// median height (0 leaves them; 4.5 m at 90 m)...
    pub pit_depth_frac: f64,
    /// ...with faces this steep on average, degrees, is lifted to its lowest neighbour.
    pub pit_min_slope_deg: f64,
    /// Islands (step 5b of the module docs): a piece of a keyframe's new faces that no
    /// stitch joins to the map and that holds fewer than this fraction of the keyframe's
    /// front-facing faces is not added (0 keeps every piece).
    pub island_max_local_frac: f64,
}

impl Default for PaperMergeConfig {
    fn default() -> Self {
        Self {
            duplicate_coverage: 0.85,
            coverage_raster_px: 128,
            cpd: CpdParams {
                beta_m: 8.0,
                lambda: 2.0,
                w: 0.1,
                tolerance_m2: 1e-4,
                max_iterations: 40,
                sigma2_init_m2: None,
            },
            cpd_beta_depth_frac: 0.08,
            cpd_sigma_depth_frac: 0.03,
            cpd_source_points: 64,
            cpd_target_points: 128,
            fuse: true,
            fusion_r0: 0.05,
            fusion_gate_depth_frac: 0.1,
            cell_m: 16.0,
            max_stitch_edge_depth_frac: 0.15,
            fill_holes: true,
            fill_min_lost_frac: 0.25,
            fill_cell_depth_frac: 0.01,
            close_loop_depth_frac: 0.15,
            zip_gap_depth_frac: 0.1,
            pit_depth_frac: 0.05,
            pit_min_slope_deg: 45.0,
            island_max_local_frac: 0.1,
        }
    }
}

/// The global mesh and its spatial index.
#[derive(Debug)]
pub struct PaperMerge {
    config: PaperMergeConfig,
    /// World frame, metres.
    vertices: Vec<Vector3<f64>>,
    /// Sum of the weights of the observations fused into each vertex.
    weight: Vec<f32>,
    /// Total distance each vertex has moved since it was added, metres (bounds how far a
    /// face may be from its index cell).
    drift_m: Vec<f32>,
    colors: Vec<[u8; 3]>,
    /// Whether every merged mesh had colours (else the map has none).
    colors_complete: bool,
    class_scores: Vec<[f32; classes::COUNT]>,
    scores_complete: bool,
    faces: Vec<[u32; 3]>,
    /// The index cell of each face (its centroid's cell when it was added).
    face_cell: Vec<[i32; 2]>,
    grid: HashMap<[i32; 2], Vec<u32>>,
    /// Largest x-y extent of any face, metres.
    max_face_extent_m: f64,
    max_drift_m: f64,
    /// The map as one part, built on demand, dropped on every change.
    snapshot: Mutex<Option<Arc<MapPart>>>,
    /// The vertices' bounds ([`MergeStrategy::bounds`]), computed on demand, dropped on
    /// every change (vertices move both ways: fusion, CPD, lifted pits).
    exact_bounds: Mutex<Option<Option<Bounds>>>,
}

/// Where a stitch vertex comes from (ordered: global vertices first, then by id).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
enum Source {
    Global(u32),
    Local(u32),
}

#[derive(Debug, Clone, Copy)]
struct StitchVertex {
    position: Point2<f64>,
    source: Source,
}

impl HasPosition for StitchVertex {
    type Scalar = f64;
    fn position(&self) -> Point2<f64> {
        self.position
    }
}

/// Bucket side for an image of `image_px` pixels: 1/32 of its longer side, at least 4.
fn bucket_size(image_px: [f64; 2]) -> f64 {
    (image_px[0].max(image_px[1]) / 32.0).max(4.0)
}

/// Buckets of projected triangles over the image plane, for overlap queries.
struct Buckets {
    size_px: f64,
    cols: i64,
    rows: i64,
    origin: Pixel,
    cells: Vec<Vec<u32>>,
}

impl Buckets {
    /// Buckets over the view of an image of `image_px` pixels (and one image beyond each
    /// side), holding `tris` by index.
    fn over_view(image_px: [f64; 2], tris: &[[Pixel; 3]]) -> Self {
        let [w, h] = image_px;
        Self::holding([-w, -h], [2.0 * w, 2.0 * h], bucket_size(image_px), tris)
    }

    /// Buckets over `lo..hi` holding `tris` by index.
    fn holding(lo: Pixel, hi: Pixel, size_px: f64, tris: &[[Pixel; 3]]) -> Self {
        let mut b = Self::new(lo, hi, size_px);
        for (i, t) in tris.iter().enumerate() {
            b.insert(i as u32, t);
        }
        b
    }

    fn new(lo: Pixel, hi: Pixel, size_px: f64) -> Self {
        let cols = (((hi[0] - lo[0]) / size_px).ceil() as i64).clamp(1, 4096);
        let rows = (((hi[1] - lo[1]) / size_px).ceil() as i64).clamp(1, 4096);
        Self {
            size_px,
            cols,
            rows,
            origin: lo,
            cells: vec![Vec::new(); (cols * rows) as usize],
        }
    }

    fn range(&self, t: &[Pixel; 3]) -> Option<(i64, i64, i64, i64)> {
        let (lo, hi) = triangle_bounds(t);
        let c0 = ((lo[0] - self.origin[0]) / self.size_px).floor() as i64;
        let c1 = ((hi[0] - self.origin[0]) / self.size_px).floor() as i64;
        let r0 = ((lo[1] - self.origin[1]) / self.size_px).floor() as i64;
        let r1 = ((hi[1] - self.origin[1]) / self.size_px).floor() as i64;
        if c1 < 0 || r1 < 0 || c0 >= self.cols || r0 >= self.rows {
            return None;
        }
        Some((
            c0.max(0),
            c1.min(self.cols - 1),
            r0.max(0),
            r1.min(self.rows - 1),
        ))
    }

    fn insert(&mut self, id: u32, t: &[Pixel; 3]) {
        if let Some((c0, c1, r0, r1)) = self.range(t) {
            for r in r0..=r1 {
                for c in c0..=c1 {
                    self.cells[(r * self.cols + c) as usize].push(id);
                }
            }
        }
    }

    /// Ids whose bucket ranges meet `t`'s (sorted, deduplicated).
    fn near(&self, t: &[Pixel; 3], out: &mut Vec<u32>) {
        out.clear();
        if let Some((c0, c1, r0, r1)) = self.range(t) {
            for r in r0..=r1 {
                for c in c0..=c1 {
                    out.extend_from_slice(&self.cells[(r * self.cols + c) as usize]);
                }
            }
        }
        out.sort_unstable();
        out.dedup();
    }
}

fn overlaps_any(t: &[Pixel; 3], tris: &[[Pixel; 3]], b: &Buckets, scratch: &mut Vec<u32>) -> bool {
    b.near(t, scratch);
    scratch
        .iter()
        .any(|&i| intersection_area(*t, tris[i as usize]) > OVERLAP_EPS_PX2)
}

fn inside_any(p: Pixel, tris: &[[Pixel; 3]], b: &Buckets, scratch: &mut Vec<u32>) -> bool {
    b.near(&[p, p, p], scratch);
    scratch
        .iter()
        .any(|&i| inside_triangle(p, tris[i as usize]))
}

fn edge_key(a: u32, b: u32) -> [u32; 2] {
    [a.min(b), a.max(b)]
}

impl PaperMerge {
    pub fn new(config: PaperMergeConfig) -> Self {
        Self {
            config,
            vertices: Vec::new(),
            weight: Vec::new(),
            drift_m: Vec::new(),
            colors: Vec::new(),
            colors_complete: true,
            class_scores: Vec::new(),
            scores_complete: true,
            faces: Vec::new(),
            face_cell: Vec::new(),
            grid: HashMap::default(),
            max_face_extent_m: 0.0,
            max_drift_m: 0.0,
            snapshot: Mutex::new(None),
            exact_bounds: Mutex::new(None),
        }
    }

    /// The global mesh (world frame; attributes only when every merged mesh had them).
    pub fn mesh(&self) -> TriMesh {
        TriMesh {
            vertices: self.vertices.clone(),
            faces: self.faces.clone(),
            colors: (self.colors_complete && !self.vertices.is_empty())
                .then(|| self.colors.clone()),
            uvs: None,
            class_scores: (self.scores_complete && !self.vertices.is_empty())
                .then(|| self.class_scores.clone()),
        }
    }

    fn cell_of(&self, p: &Vector3<f64>) -> [i32; 2] {
        [
            (p.x / self.config.cell_m).floor() as i32,
            (p.y / self.config.cell_m).floor() as i32,
        ]
    }

    fn index_face(&mut self, fi: u32) {
        let f = self.faces[fi as usize];
        let [a, b, c] = f.map(|i| self.vertices[i as usize]);
        let centroid = (a + b + c) / 3.0;
        let extent = (a.x.max(b.x).max(c.x) - a.x.min(b.x).min(c.x))
            .max(a.y.max(b.y).max(c.y) - a.y.min(b.y).min(c.y));
        self.max_face_extent_m = self.max_face_extent_m.max(extent);
        let cell = self.cell_of(&centroid);
        self.face_cell.push(cell);
        self.grid.entry(cell).or_default().push(fi);
    }

    /// Faces whose centroid cell meets the x-y box `lo..hi` (sorted by id).
    fn faces_in(&self, lo: [f64; 2], hi: [f64; 2]) -> Vec<u32> {
        let c0 = [
            (lo[0] / self.config.cell_m).floor() as i64,
            (lo[1] / self.config.cell_m).floor() as i64,
        ];
        let c1 = [
            (hi[0] / self.config.cell_m).floor() as i64,
            (hi[1] / self.config.cell_m).floor() as i64,
        ];
        let span = (c1[0] - c0[0] + 1).max(0) as u64 * (c1[1] - c0[1] + 1).max(0) as u64;
        let mut out = Vec::new();
        if span > self.grid.len() as u64 {
            for (cell, faces) in &self.grid {
                let (x, y) = (cell[0] as i64, cell[1] as i64);
                if x >= c0[0] && x <= c1[0] && y >= c0[1] && y <= c1[1] {
                    out.extend_from_slice(faces);
                }
            }
        } else {
            for x in c0[0]..=c1[0] {
                for y in c0[1]..=c1[1] {
                    if let Some(f) = self.grid.get(&[x as i32, y as i32]) {
                        out.extend_from_slice(f);
                    }
                }
            }
        }
        out.sort_unstable();
        out
    }

    fn merge(&mut self, obs: &Observation) -> MergeOutcome {
        let cfg = self.config;
        let k = obs.intrinsics;
        let pose = obs.world_from_camera;
        let local = obs.mesh_camera_m;
        let (w_px, h_px) = (k.width as f64, k.height as f64);
        let project = |c: &Vector3<f64>| -> Option<[f64; 3]> {
            (c.z > crate::raster::NEAR_PLANE_M && c.x.is_finite() && c.y.is_finite())
                .then(|| [k.cx + k.fx * c.x / c.z, k.cy + k.fy * c.y / c.z, c.z])
        };
        // The local mesh in the world and in its image, faces wound to face the camera
        // (front-facing: negative cross2 in image coordinates).
        let local_world: Vec<Vector3<f64>> = local
            .vertices
            .iter()
            .map(|v| pose.world_from_camera(v))
            .collect();
        let local_px: Vec<Option<[f64; 3]>> = local.vertices.iter().map(project).collect();
        let weigh = |p: &[f64; 3]| observation_weight(&cfg, [w_px, h_px], p);
        let local_weight: Vec<f32> = local_px
            .iter()
            .map(|p| p.as_ref().map_or(0.0, |p| weigh(p) as f32))
            .collect();
        let mut local_faces: Vec<[u32; 3]> = Vec::new();
        let mut local_tris: Vec<[Pixel; 3]> = Vec::new();
        for f in &local.faces {
            let f = [f[0], f[2], f[1]];
            let p = f.map(|i| local_px.get(i as usize).copied().flatten());
            if let [Some(a), Some(b), Some(c)] = p {
                let t = [[a[0], a[1]], [b[0], b[1]], [c[0], c[1]]];
                if cross2(t[0], t[1], t[2]) < -1e-9 {
                    local_faces.push(f);
                    local_tris.push(t);
                }
            }
        }
        if local_faces.is_empty() {
            return MergeOutcome::Rejected {
                reason: "no face of the local mesh is in front of its camera".into(),
            };
        }
        let mut depths: Vec<f64> = local_px.iter().flatten().map(|p| p[2]).collect();
        depths.sort_by(f64::total_cmp);
        let depth_m = depths[depths.len() / 2];

        // 1. Coverage: the global faces near the keyframe, projected.
        let Some((lo, hi)) = bounds_xy(&local_world) else {
            return MergeOutcome::Rejected {
                reason: "the local mesh has no vertices".into(),
            };
        };
        let margin = 2.0 * self.max_face_extent_m + self.max_drift_m + self.config.cell_m;
        let extent_before_m = self.max_face_extent_m;
        let candidates = self.faces_in(
            [lo[0] - margin, lo[1] - margin],
            [hi[0] + margin, hi[1] + margin],
        );
        // Candidate vertices (slots in first-seen order of sorted faces).
        let mut slot_of: HashMap<u32, u32> = HashMap::default();
        let mut slot_vertex: Vec<u32> = Vec::new();
        for &fi in &candidates {
            for &v in &self.faces[fi as usize] {
                slot_of.entry(v).or_insert_with(|| {
                    slot_vertex.push(v);
                    (slot_vertex.len() - 1) as u32
                });
            }
        }
        let project_slots = |vertices: &[Vector3<f64>]| -> Vec<Option<[f64; 3]>> {
            slot_vertex
                .iter()
                .map(|&v| project(&pose.camera_from_world(&vertices[v as usize])))
                .collect()
        };
        let mut slot_px = project_slots(&self.vertices);
        let front = |faces: &[[u32; 3]], slot_px: &[Option<[f64; 3]>]| {
            front_faces(faces, &candidates, &slot_of, slot_px, [w_px, h_px])
        };
        let front_before = front(&self.faces, &slot_px);
        let scale = (cfg.coverage_raster_px as f64 / w_px.max(h_px)).min(1.0);
        let (rw, rh) = (
            ((w_px * scale).ceil() as u32).max(1),
            ((h_px * scale).ceil() as u32).max(1),
        );
        let mut raster = Raster::new(rw, rh);
        let scaled: Vec<[f64; 3]> = slot_px
            .iter()
            .map(|p| match p {
                Some(p) => [p[0] * scale, p[1] * scale, 1.0 / p[2]],
                None => [f64::NAN; 3],
            })
            .collect();
        let raster_faces: Vec<[u32; 3]> = front_before.iter().map(|f| f.2).collect();
        rasterize_projected(&scaled, &raster_faces, 0, &mut raster);
        let coverage = raster.coverage();
        let duplicate = coverage >= cfg.duplicate_coverage;

        // 2. Refinement by CPD.
        let mut moved_vertices = 0u32;
        if !raster_faces.is_empty() && (!duplicate || cfg.fuse) {
            moved_vertices = self.refine(
                &raster,
                scale,
                &slot_px,
                &slot_vertex,
                depth_m,
                &local_world,
                &local_tris,
                &local_faces,
                &local_px,
                obs,
            );
            if moved_vertices > 0 {
                slot_px = project_slots(&self.vertices);
            }
        }
        if duplicate {
            if moved_vertices > 0 {
                self.invalidate();
            }
            return MergeOutcome::Duplicate {
                coverage,
                moved_vertices,
            };
        }

        // 3. Cut: local faces overlapping the (deformed) global projection go.
        let front_now = front(&self.faces, &slot_px);
        let global_tris: Vec<[Pixel; 3]> = front_now.iter().map(|f| f.1).collect();
        let global_buckets = Buckets::over_view([w_px, h_px], &global_tris);
        let mut scratch = Vec::new();
        let mut kept = Vec::new();
        let mut removed = Vec::new();
        for (i, t) in local_tris.iter().enumerate() {
            if overlaps_any(t, &global_tris, &global_buckets, &mut scratch) {
                removed.push(i);
            } else {
                kept.push(i);
            }
        }
        // 4. Stitch in the image plane, then 5. fill what is still open from above. The
        // cut may leave a local vertex with two separate fans of kept faces (a bowtie):
        // those faces go too, and the stitch fills the gap.
        let mut new_faces: Vec<[Source; 3]> = Vec::new();
        let mut skipped_constraints;
        let mut restored = 0u32;
        let mut round = 0;
        let mut above: Option<MapFromAbove> = None;
        let mut global_edges: Option<GlobalEdges> = None;
        loop {
            drop_bowties(&local_faces, &mut kept, &mut removed);
            removed.sort_unstable();
            kept.sort_unstable();
            new_faces.clear();
            skipped_constraints = 0;
            if !removed.is_empty() && !kept.is_empty() && !global_tris.is_empty() {
                let global = global_edges
                    .get_or_insert_with(|| GlobalEdges::new(&self.faces, &candidates, &front_now));
                let (faces, skipped) = self.stitch(
                    global,
                    &candidates,
                    &slot_px,
                    &slot_of,
                    &local_faces,
                    &local_tris,
                    &local_px,
                    &local_world,
                    &kept,
                    &removed,
                    &global_tris,
                    &global_buckets,
                    depth_m,
                    [w_px, h_px],
                );
                new_faces = faces;
                skipped_constraints = skipped;
            }
            if !cfg.fill_holes || round == MAX_FILL_ROUNDS || removed.is_empty() {
                break;
            }

            let lost = above
                .get_or_insert_with(|| {
                    MapFromAbove::new(
                        &self.vertices,
                        &self.faces,
                        &candidates,
                        &slot_vertex,
                        &slot_of,
                        &local_world,
                        cfg.fill_cell_depth_frac * depth_m,
                    )
                })
                .lost(
                    cfg.fill_min_lost_frac,
                    &slot_of,
                    &local_faces,
                    &kept,
                    &removed,
                    &new_faces,
                );
            if lost.is_empty() {
                break;
            }
            restored += lost.len() as u32;
            let mut restore = vec![false; removed.len()];
            for &j in &lost {
                restore[j] = true;
            }
            kept.extend(lost.iter().map(|&j| removed[j]));
            let mut j = 0;
            removed.retain(|_| {
                j += 1;
                !restore[j - 1]
            });
            round += 1;
        }

        // 5b. Islands: pieces of the new faces that nothing joins to the map.
        let dropped_islands = if cfg.island_max_local_frac > 0.0 && !self.faces.is_empty() {
            let max_faces = cfg.island_max_local_frac * local_faces.len() as f64;
            drop_islands(
                local.vertices.len(),
                &local_faces,
                &mut kept,
                &mut new_faces,
                max_faces,
            )
        } else {
            0
        };

        // Append the kept local faces and the stitch.
        let mut local_to_global: HashMap<u32, u32> = HashMap::default();
        let colors_ok = local
            .colors
            .as_ref()
            .is_some_and(|c| c.len() == local.vertices.len());
        let scores_ok = local
            .class_scores
            .as_ref()
            .is_some_and(|c| c.len() == local.vertices.len());
        if self.vertices.is_empty() {
            self.colors_complete = colors_ok;
            self.scores_complete = scores_ok;
        } else {
            self.colors_complete &= colors_ok;
            self.scores_complete &= scores_ok;
        }
        let first_new_face = self.faces.len() as u32;
        let mut map_local = |this: &mut Self, l: u32| -> u32 {
            *local_to_global.entry(l).or_insert_with(|| {
                let p = local_world[l as usize];
                this.vertices.push(p);
                this.weight.push(local_weight[l as usize]);
                this.drift_m.push(0.0);
                this.colors.push(
                    local
                        .colors
                        .as_ref()
                        .filter(|_| colors_ok)
                        .map_or([0; 3], |c| c[l as usize]),
                );
                this.class_scores.push(
                    local
                        .class_scores
                        .as_ref()
                        .filter(|_| scores_ok)
                        .map_or([0.0; classes::COUNT], |c| c[l as usize]),
                );
                (this.vertices.len() - 1) as u32
            })
        };
        for &i in &kept {
            let f = local_faces[i].map(|l| map_local(self, l));
            self.faces.push(f);
        }
        let stitched = new_faces.len() as u32;
        for f in &new_faces {
            let g = f.map(|s| match s {
                Source::Global(v) => v,
                Source::Local(l) => map_local(self, l),
            });
            self.faces.push(g);
        }
        for fi in first_new_face..self.faces.len() as u32 {
            self.index_face(fi);
        }
        // Every face with a vertex this far beyond the keyframe's bounds is near (the
        // candidates and this keyframe's faces): its centroid (when indexed) was within its
        // extent and its vertices' drift of the vertex, so its index cell meets the
        // candidates' box. The close, the zip and the pits work inside that box.
        let reach = (margin - extent_before_m - self.max_drift_m).max(0.0);
        let (near_lo, near_hi) = (
            [lo[0] - reach, lo[1] - reach],
            [hi[0] + reach, hi[1] + reach],
        );
        let mut near: Vec<u32> = if cfg.fill_holes || cfg.pit_depth_frac > 0.0 {
            candidates
                .iter()
                .copied()
                .chain(first_new_face..self.faces.len() as u32)
                .collect()
        } else {
            Vec::new()
        };
        let closed = if cfg.fill_holes {
            let first_closing_face = self.faces.len() as u32;
            let mut edges = NearEdges::new(&self.vertices, &self.faces, &near);
            let mut closed = 0;
            if cfg.close_loop_depth_frac > 0.0 {
                let max_area_m2 = (cfg.close_loop_depth_frac * depth_m).powi(2);
                closed += self.close_small_loops(&mut edges, near_lo, near_hi, max_area_m2);
            }
            if cfg.zip_gap_depth_frac > 0.0 {
                let max_gap_m = cfg.zip_gap_depth_frac * depth_m;
                closed += self.zip_cracks(&mut edges, near_lo, near_hi, max_gap_m);
            }
            for fi in first_closing_face..self.faces.len() as u32 {
                self.index_face(fi);
            }
            near.extend(first_closing_face..self.faces.len() as u32);
            closed
        } else {
            0
        };
        let lifted = if cfg.pit_depth_frac > 0.0 {
            self.lift_pits(&near, near_lo, near_hi, cfg.pit_depth_frac * depth_m)
        } else {
            0
        };
        self.invalidate();
        MergeOutcome::Merged {
            coverage,
            added_vertices: local_to_global.len() as u32,
            added_faces: kept.len() as u32 + stitched + closed,
            stitched_faces: stitched + closed,
            removed_local_faces: removed.len() as u32,
            moved_vertices,
            skipped_constraints,
            restored_local_faces: restored,
            lifted_pits: lifted,
            dropped_island_faces: dropped_islands,
        }
    }

    /// Lifts the pits of the map near a keyframe (step 7 of the module docs): every vertex
    /// with x-y in `lo..hi` (where `near` holds all its faces) that lies below all its
    /// neighbours, more than `min_depth_m` under their median height, with faces
    /// [`PaperMergeConfig::pit_min_slope_deg`] steep on average, gets its lowest
    /// neighbour's height. All are judged on the heights before any lift (one pass); a
    /// vertex on the map's outline is judged on its half ring (a border flap hanging
    /// down). Returns how many moved.
    fn lift_pits(&mut self, near: &[u32], lo: [f64; 2], hi: [f64; 2], min_depth_m: f64) -> u32 {
        let min_slope = self.config.pit_min_slope_deg.to_radians();
        // Per judged vertex: its neighbours and the slopes of its faces.
        let mut rings: HashMap<u32, (Vec<u32>, Vec<f64>)> = HashMap::default();
        let mut order: Vec<u32> = Vec::new();
        for &fi in near {
            let f = self.faces[fi as usize];
            let [a, b, c] = f.map(|i| self.vertices[i as usize]);
            let n = (b - a).cross(&(c - a));
            let len = n.norm();
            if !(len > 1e-12) {
                continue;
            }
            let slope = (n.z.abs() / len).clamp(0.0, 1.0).acos();
            for k in 0..3 {
                let v = f[k];
                if !within(vertex_xy(&self.vertices, v), lo, hi) {
                    continue;
                }
                let ring = rings.entry(v).or_insert_with(|| {
                    order.push(v);
                    (Vec::new(), Vec::new())
                });
                ring.1.push(slope);
                for u in [f[(k + 1) % 3], f[(k + 2) % 3]] {
                    if !ring.0.contains(&u) {
                        ring.0.push(u);
                    }
                }
            }
        }
        order.sort_unstable();
        let mut lifts: Vec<(u32, f64)> = Vec::new();
        let mut heights: Vec<f64> = Vec::new();
        for &v in &order {
            let (neighbours, slopes) = &rings[&v];
            if neighbours.len() < 3 {
                continue;
            }
            let mean_slope = slopes.iter().sum::<f64>() / slopes.len() as f64;
            if !(mean_slope > min_slope) {
                continue;
            }
            heights.clear();
            heights.extend(neighbours.iter().map(|&u| self.vertices[u as usize].z));
            heights.sort_by(f64::total_cmp);
            let n = heights.len();
            let median = if n % 2 == 1 {
                heights[n / 2]
            } else {
                0.5 * (heights[n / 2 - 1] + heights[n / 2])
            };
            let z = self.vertices[v as usize].z;
            if z < heights[0] && median - z > min_depth_m {
                lifts.push((v, heights[0]));
            }
        }
        for &(v, z) in &lifts {
            let step = Vector3::new(0.0, 0.0, z - self.vertices[v as usize].z);
            self.move_vertex(v as usize, step);
        }
        lifts.len() as u32
    }

    /// Closes the map's small holes near a keyframe (step 6 of the module docs): the
    /// boundary loops of `edges` ([`boundary_loops`]) that lie inside `lo..hi` (where
    /// `edges` holds every face with a vertex there, so an edge used once is the map's
    /// boundary), wind against the side their faces show from above (by the length of
    /// their edges along faces that face up and down) and enclose at most `max_area_m2`
    /// in x-y are triangulated: from above (spade's constrained Delaunay triangulation
    /// of the loop, triangles inside it) when the loop is simple there, else by
    /// [`least_area_patch`]; each new face runs against the loop's edges. A loop whose
    /// faces would repeat an existing face or directed edge is left open. Returns the
    /// faces added.
    fn close_small_loops(
        &mut self,
        edges: &mut NearEdges,
        lo: [f64; 2],
        hi: [f64; 2],
        max_area_m2: f64,
    ) -> u32 {
        let vertices = &self.vertices;
        let xy_of = |v: u32| vertex_xy(vertices, v);
        let mut loops = boundary_loops(edges.open_boundary(), xy_of);
        loops.retain(|l| l.ring.iter().all(|&v| within(xy_of(v), lo, hi)));
        let mut added = 0u32;
        for BoundaryLoop { ring, up } in loops {
            let mut xy: Vec<[f64; 2]> = ring.iter().map(|&v| xy_of(v)).collect();
            let n = xy.len();
            let length = |i: usize| {
                let (a, b) = (xy[i], xy[(i + 1) % n]);
                (b[0] - a[0]).hypot(b[1] - a[1])
            };
            // The side its faces show from above, by the length of their loop edges: the
            // loop is a hole where it winds against them (clockwise along faces that face
            // up, counter-clockwise along a fold that faces down), not an island's outline.
            let facing_up: f64 = (0..n)
                .map(|i| if up[i] { length(i) } else { -length(i) })
                .sum();
            let twice_area: f64 = (0..n)
                .map(|i| xy[i][0] * xy[(i + 1) % n][1] - xy[(i + 1) % n][0] * xy[i][1])
                .sum();
            let hole = winds_against(&xy, if facing_up >= 0.0 { 1 } else { -1 });
            if !(hole && 0.5 * twice_area.abs() <= max_area_m2) {
                continue;
            }
            if twice_area > 0.0 {
                // Mirrored, the loop winds clockwise and the faces still run against it.
                for p in &mut xy {
                    p[1] = -p[1];
                }
            }
            let faces = triangulate_hole(&ring, &xy).or_else(|| {
                let points: Vec<Vector3<f64>> =
                    ring.iter().map(|&v| self.vertices[v as usize]).collect();
                least_area_patch(&ring, &points, |a, b| {
                    edges.uses.contains_key(&edge_key(a, b))
                })
            });
            let Some(faces) = faces else {
                continue;
            };
            if !faces.iter().all(|f| edges.admits(f)) {
                continue;
            }
            for f in faces {
                edges.add(f);
                self.faces.push(f);
                added += 1;
            }
        }
        added
    }

    /// Zips the map's cracks near a keyframe (step 6 of the module docs, after the loops):
    /// along boundary edges inside `lo..hi` (where `edges` holds every face with a vertex
    /// there), an ear `a -> b -> c` that turns towards the open side, whose faces show the
    /// same side from above and whose gap `a - c` is at most `max_gap_m` (3D) gets the face
    /// `[c, b, a]`, narrowest gap first, again from its neighbours, until no ear is left: a
    /// thin crack between two meshes closes from its tip, a wide gap stays. Only boundary
    /// vertices with one edge in and one out are ears; the gap edge may not be an edge of
    /// the map already unless it is that crack's last boundary edge (the face then closes
    /// the crack). Returns the faces added.
    fn zip_cracks(
        &mut self,
        edges: &mut NearEdges,
        lo: [f64; 2],
        hi: [f64; 2],
        max_gap_m: f64,
    ) -> u32 {
        let vertices = &self.vertices;
        let xy_of = |v: u32| vertex_xy(vertices, v);
        let inside = |v: u32| within(xy_of(v), lo, hi);
        // Boundary edges out of and into each vertex, with whether their face faces up.
        let mut out: HashMap<u32, Vec<(u32, bool)>> = HashMap::default();
        let mut into: HashMap<u32, Vec<(u32, bool)>> = HashMap::default();
        for (a, b, up) in edges.open_boundary() {
            if inside(a) && inside(b) {
                out.entry(a).or_default().push((b, up));
                into.entry(b).or_default().push((a, up));
            }
        }
        let gap = |a: u32, c: u32| (self.vertices[c as usize] - self.vertices[a as usize]).norm();
        // The ear at b, if b is one: (a, c, up, gap).
        let ear = |b: u32,
                   out: &HashMap<u32, Vec<(u32, bool)>>,
                   into: &HashMap<u32, Vec<(u32, bool)>>|
         -> Option<(u32, u32, bool, f64)> {
            let (&[(a, up_in)], &[(c, up_out)]) =
                (into.get(&b)?.as_slice(), out.get(&b)?.as_slice())
            else {
                return None;
            };
            let turn = cross2(xy_of(a), xy_of(b), xy_of(c));
            let open_side = if up_in { turn < 0.0 } else { turn > 0.0 };
            let g = gap(a, c);
            let (pb, ba, bc) = (
                self.vertices[b as usize],
                self.vertices[a as usize],
                self.vertices[c as usize],
            );
            let tip = (ba - pb).angle(&(bc - pb));
            (a != c
                && up_in == up_out
                && open_side
                && g <= max_gap_m
                && tip <= ZIP_MAX_TIP_DEG.to_radians())
            .then_some((a, c, up_in, g))
        };
        let mut added = 0u32;
        let mut candidates: Vec<u32> = out.keys().copied().collect();
        for _round in 0..MAX_ZIP_ROUNDS {
            let mut ears: Vec<(f64, u32)> = candidates
                .iter()
                .filter_map(|&b| ear(b, &out, &into).map(|(_, _, _, g)| (g, b)))
                .collect();
            if ears.is_empty() {
                break;
            }
            ears.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
            candidates.clear();
            for (_, b) in ears {
                // Earlier zips may have changed this ear.
                let Some((a, c, up, _)) = ear(b, &out, &into) else {
                    continue;
                };
                let face = [c, b, a];
                // The gap edge closes the crack when it is its last boundary edge (c -> a).
                let closes = edges.uses.contains_key(&edge_key(a, c));
                if !edges.admits(&face) || (closes && edges.uses[&edge_key(a, c)] != 1) {
                    continue;
                }
                edges.add(face);
                let drop = |m: &mut HashMap<u32, Vec<(u32, bool)>>, k: u32, v: u32| {
                    if let Some(list) = m.get_mut(&k) {
                        list.retain(|&(w, _)| w != v);
                    }
                };
                drop(&mut out, a, b);
                drop(&mut into, b, a);
                drop(&mut out, b, c);
                drop(&mut into, c, b);
                if closes {
                    drop(&mut out, c, a);
                    drop(&mut into, a, c);
                } else {
                    out.entry(a).or_default().push((c, up));
                    into.entry(c).or_default().push((a, up));
                }
                self.faces.push(face);
                added += 1;
                candidates.extend([a, c]);
            }
            candidates.sort_unstable();
            candidates.dedup();
        }
        added
    }

    /// CPD from the visible global vertices to samples of the overlapped local faces, then
    /// the field applied to every candidate vertex. Returns how many moved.
    #[allow(clippy::too_many_arguments)]
    fn refine(
        &mut self,
        raster: &Raster,
        scale: f64,
        slot_px: &[Option<[f64; 3]>],
        slot_vertex: &[u32],
        depth_m: f64,
        local_world: &[Vector3<f64>],
        local_tris: &[[Pixel; 3]],
        local_faces: &[[u32; 3]],
        local_px: &[Option<[f64; 3]>],
        obs: &Observation,
    ) -> u32 {
        let cfg = self.config;
        let (rw, rh) = (raster.width as i64, raster.height as i64);
        let covered_depth = |p: Pixel| -> Option<f32> {
            let (c, r) = ((p[0] * scale).floor() as i64, (p[1] * scale).floor() as i64);
            if c < 0 || r < 0 || c >= rw || r >= rh {
                return None;
            }
            let i = (r * rw + c) as usize;
            (raster.face[i] != NO_FACE).then_some(raster.depth_m[i])
        };
        // Source: global vertices in the image, not hidden behind other global faces.
        let mut visible: Vec<u32> = Vec::new();
        for (s, p) in slot_px.iter().enumerate() {
            if let Some(p) = p
                && let Some(d) = covered_depth([p[0], p[1]])
                && p[2] <= d as f64 * 1.02 + 0.05
            {
                visible.push(s as u32);
            }
        }
        // Target: points on the local faces that the global projection covers.
        let overlapped: Vec<usize> = local_tris
            .iter()
            .enumerate()
            .filter(|(_, t)| {
                let c = [
                    (t[0][0] + t[1][0] + t[2][0]) / 3.0,
                    (t[0][1] + t[1][1] + t[2][1]) / 3.0,
                ];
                covered_depth(c).is_some()
            })
            .map(|(i, _)| i)
            .collect();
        if visible.len() < 4 || overlapped.is_empty() {
            return 0;
        }
        let mut overlap_mesh = TriMesh::new(
            local_world.to_vec(),
            overlapped.iter().map(|&i| local_faces[i]).collect(),
        );
        overlap_mesh.vertices.shrink_to_fit();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
            0x7e44a1 ^ (self.vertices.len() as u64) << 20 ^ self.faces.len() as u64,
        );
        let Ok(samples) = overlap_mesh.sample_surface(cfg.cpd_target_points, &mut rng) else {
            return 0;
        };
        let target: Vec<Vector3<f64>> = samples
            .iter()
            .map(|p| Vector3::new(p[0], p[1], p[2]))
            .collect();
        let stride = visible.len().div_ceil(cfg.cpd_source_points.max(1));
        let source: Vec<Vector3<f64>> = visible
            .iter()
            .step_by(stride.max(1))
            .map(|&s| self.vertices[slot_vertex[s as usize] as usize])
            .collect();
        let params = CpdParams {
            beta_m: cfg.cpd_beta_depth_frac * depth_m,
            sigma2_init_m2: Some((cfg.cpd_sigma_depth_frac * depth_m).powi(2)),
            ..cfg.cpd
        };
        let Ok(field) = cpd::register(&source, &target, &params) else {
            return 0;
        };
        // The paper moves every vertex by the field; with fusion, a vertex moves by the
        // share of this keyframe in its weight (the field is this keyframe's observation).
        let mut moved = vec![false; slot_vertex.len()];
        let size = [obs.intrinsics.width as f64, obs.intrinsics.height as f64];
        for (s, &v) in slot_vertex.iter().enumerate() {
            let mut step = field.displacement(&self.vertices[v as usize]);
            if cfg.fuse {
                let share = match slot_px[s] {
                    Some(p) => {
                        let w = observation_weight(&cfg, size, &p);
                        w / (w + self.weight[v as usize] as f64)
                    }
                    None => 0.0,
                };
                step *= share;
            }
            moved[s] = self.move_vertex(v as usize, step);
        }
        if cfg.fuse {
            // The local surface's point on each visible vertex's ray, fused by weight.
            let (k, pose) = (obs.intrinsics, obs.world_from_camera);
            // Over the image only: a vertex projecting outside it is not fused.
            let buckets = Buckets::holding([0.0, 0.0], size, bucket_size(size), local_tris);
            let mut scratch = Vec::new();
            // Class scores are fused with the same weights, where the map and this
            // keyframe both have them.
            let local_scores =
                obs.mesh_camera_m.class_scores.as_deref().filter(|c| {
                    self.scores_complete && c.len() == obs.mesh_camera_m.vertices.len()
                });
            for &s in &visible {
                let v = slot_vertex[s as usize] as usize;
                let c = pose.camera_from_world(&self.vertices[v]);
                if !(c.z > crate::raster::NEAR_PLANE_M) {
                    continue;
                }
                let p = [k.cx + k.fx * c.x / c.z, k.cy + k.fy * c.y / c.z];
                buckets.near(&[p, p, p], &mut scratch);
                let Some((face, z)) = scratch.iter().find_map(|&i| {
                    let t = local_tris[i as usize];
                    let f = local_faces[i as usize];
                    let z = f.map(|l| local_px[l as usize].map_or(f64::NAN, |q| q[2]));
                    crate::mesh_check::depth_in_triangle(t, z, p).map(|d| (i as usize, d))
                }) else {
                    continue;
                };
                if !((z - c.z).abs() < cfg.fusion_gate_depth_frac * c.z) {
                    continue;
                }
                let w = observation_weight(&cfg, size, &[p[0], p[1], z]);
                let total = self.weight[v] as f64 + w;
                let target = pose.world_from_camera(&k.unproject(p[0], p[1], z));
                let step = (target - self.vertices[v]) * (w / total);
                moved[s as usize] |= self.move_vertex(v, step);
                self.weight[v] = total as f32;
                if let Some(scores) = local_scores {
                    let f = local_faces[face];
                    let zs = f.map(|l| local_px[l as usize].map_or(f64::NAN, |q| q[2]));
                    if let Some(b) = perspective_barycentric(local_tris[face], zs, p) {
                        let share = (w / total) as f32;
                        let old = self.class_scores[v];
                        self.class_scores[v] = std::array::from_fn(|c| {
                            let seen: f64 =
                                (0..3).map(|j| b[j] * scores[f[j] as usize][c] as f64).sum();
                            old[c] * (1.0 - share) + seen as f32 * share
                        });
                    }
                }
            }
        }
        moved.iter().filter(|m| **m).count() as u32
    }

    /// Moves a vertex by `step` (keeping its drift bound); whether it moved.
    fn move_vertex(&mut self, v: usize, step: Vector3<f64>) -> bool {
        let len = step.norm();
        if !(len > 1e-9) || !len.is_finite() {
            return false;
        }
        self.vertices[v] += step;
        self.drift_m[v] += len as f32;
        self.max_drift_m = self.max_drift_m.max(self.drift_m[v] as f64);
        true
    }

    #[allow(clippy::too_many_arguments)]
    fn stitch(
        &self,
        global: &GlobalEdges,
        candidates: &[u32],
        slot_px: &[Option<[f64; 3]>],
        slot_of: &HashMap<u32, u32>,
        local_faces: &[[u32; 3]],
        local_tris: &[[Pixel; 3]],
        local_px: &[Option<[f64; 3]>],
        local_world: &[Vector3<f64>],
        kept: &[usize],
        removed: &[usize],
        global_tris: &[[Pixel; 3]],
        global_buckets: &Buckets,
        depth_m: f64,
        image_px: [f64; 2],
    ) -> (Vec<[Source; 3]>, u32) {
        let (w_px, h_px) = (image_px[0], image_px[1]);
        // Directed and undirected edges of the kept local faces (the global candidates'
        // are in `global`); new stitch faces join `directed`.
        let mut directed: HashSet<(Source, Source)> = HashSet::default();
        let mut undirected_local: HashMap<[u32; 2], u32> = HashMap::default();
        for &i in kept {
            let f = local_faces[i];
            for e in 0..3 {
                let (a, b) = (f[e], f[(e + 1) % 3]);
                directed.insert((Source::Local(a), Source::Local(b)));
                *undirected_local.entry(edge_key(a, b)).or_default() += 1;
            }
        }
        let mut local_boundary: Vec<[u32; 2]> = Vec::new();
        for &i in kept {
            let f = local_faces[i];
            for e in 0..3 {
                let (a, b) = (f[e], f[(e + 1) % 3]);
                if undirected_local[&edge_key(a, b)] == 1 {
                    local_boundary.push([a, b]);
                }
            }
        }
        // Only the global boundary near the image matters.
        let pad = 0.25 * w_px.max(h_px);
        let near_image =
            |p: Pixel| p[0] > -pad && p[0] < w_px + pad && p[1] > -pad && p[1] < h_px + pad;
        let gpx = |v: u32| -> Pixel {
            let p = slot_px[slot_of[&v] as usize].unwrap_or([f64::NAN; 3]);
            [p[0], p[1]]
        };
        let lpx = |l: u32| -> Pixel {
            let p = local_px[l as usize].unwrap_or([f64::NAN; 3]);
            [p[0], p[1]]
        };
        let global_boundary: Vec<[u32; 2]> = global
            .boundary
            .iter()
            .copied()
            .filter(|e| near_image(gpx(e[0])) || near_image(gpx(e[1])))
            .collect();

        let mut cdt = ConstrainedDelaunayTriangulation::<StitchVertex>::new();
        let mut handle_of: HashMap<(bool, u32), spade::handles::FixedVertexHandle> =
            HashMap::default();
        let mut conflicted: Vec<bool> = Vec::new();
        let mut insert = |cdt: &mut ConstrainedDelaunayTriangulation<StitchVertex>,
                          conflicted: &mut Vec<bool>,
                          source: Source,
                          p: Pixel| {
            let key = match source {
                Source::Global(v) => (true, v),
                Source::Local(l) => (false, l),
            };
            if let Some(h) = handle_of.get(&key) {
                return Some(*h);
            }
            let before = cdt.num_vertices();
            let h = cdt
                .insert(StitchVertex {
                    position: Point2::new(p[0], p[1]),
                    source,
                })
                .ok()?;
            if cdt.num_vertices() == before {
                // Same position as a vertex of another source: faces using it are unusable.
                if conflicted.len() <= h.index() {
                    conflicted.resize(h.index() + 1, false);
                }
                conflicted[h.index()] = true;
            }
            handle_of.insert(key, h);
            Some(h)
        };
        let mut edges: Vec<(
            spade::handles::FixedVertexHandle,
            spade::handles::FixedVertexHandle,
        )> = Vec::new();
        for e in &global_boundary {
            let a = insert(&mut cdt, &mut conflicted, Source::Global(e[0]), gpx(e[0]));
            let b = insert(&mut cdt, &mut conflicted, Source::Global(e[1]), gpx(e[1]));
            if let (Some(a), Some(b)) = (a, b) {
                edges.push((a, b));
            }
        }
        for e in &local_boundary {
            let a = insert(&mut cdt, &mut conflicted, Source::Local(e[0]), lpx(e[0]));
            let b = insert(&mut cdt, &mut conflicted, Source::Local(e[1]), lpx(e[1]));
            if let (Some(a), Some(b)) = (a, b) {
                edges.push((a, b));
            }
        }
        let mut skipped = 0u32;
        for (a, b) in edges {
            if a != b && cdt.try_add_constraint(a, b).is_empty() && !cdt.exists_constraint(a, b) {
                skipped += 1;
            }
        }
        // Region tests.
        let kept_tris: Vec<[Pixel; 3]> = kept.iter().map(|&i| local_tris[i]).collect();
        let removed_tris: Vec<[Pixel; 3]> = removed.iter().map(|&i| local_tris[i]).collect();
        let kept_buckets = Buckets::over_view([w_px, h_px], &kept_tris);
        let removed_buckets = Buckets::over_view([w_px, h_px], &removed_tris);
        let world_of = |s: Source| -> Vector3<f64> {
            match s {
                Source::Global(v) => self.vertices[v as usize],
                Source::Local(l) => local_world[l as usize],
            }
        };
        let max_edge_m = self.config.max_stitch_edge_depth_frac * depth_m;
        let mut out = Vec::new();
        let mut scratch = Vec::new();
        let mut undirected_new: HashMap<(Source, Source), u32> = HashMap::default();
        let ukey = |a: Source, b: Source| (a.min(b), a.max(b));
        let existing_count = |a: Source, b: Source| -> u32 {
            match (a, b) {
                (Source::Global(x), Source::Global(y)) => {
                    global.undirected.get(&edge_key(x, y)).copied().unwrap_or(0)
                }
                (Source::Local(x), Source::Local(y)) => {
                    undirected_local.get(&edge_key(x, y)).copied().unwrap_or(0)
                }
                _ => 0,
            }
        };
        let mut faces: Vec<_> = cdt.inner_faces().collect();
        faces.sort_by_key(|f| f.fix().index());
        for face in faces {
            let vs = face.vertices();
            if vs
                .iter()
                .any(|v| conflicted.get(v.fix().index()).copied().unwrap_or(false))
            {
                continue;
            }
            // spade's counter-clockwise (x right, y up) is clockwise on screen: reverse it
            // to face the camera.
            let src = [
                vs[0].data().source,
                vs[2].data().source,
                vs[1].data().source,
            ];
            let t = [
                [vs[0].position().x, vs[0].position().y],
                [vs[2].position().x, vs[2].position().y],
                [vs[1].position().x, vs[1].position().y],
            ];
            if !(cross2(t[0], t[1], t[2]) < -1e-9) {
                continue;
            }
            let centroid = [
                (t[0][0] + t[1][0] + t[2][0]) / 3.0,
                (t[0][1] + t[1][1] + t[2][1]) / 3.0,
            ];
            if !inside_any(centroid, &removed_tris, &removed_buckets, &mut scratch)
                || overlaps_any(&t, global_tris, global_buckets, &mut scratch)
                || overlaps_any(&t, &kept_tris, &kept_buckets, &mut scratch)
            {
                continue;
            }
            let p = src.map(world_of);
            if (0..3).any(|e| (p[e] - p[(e + 1) % 3]).norm() > max_edge_m) {
                continue;
            }
            // Orientation and manifoldness: no directed edge twice, at most two faces an edge.
            let ok = (0..3).all(|e| {
                let (a, b) = (src[e], src[(e + 1) % 3]);
                let global_edge = match (a, b) {
                    (Source::Global(x), Source::Global(y)) => global.directed.contains(&(x, y)),
                    _ => false,
                };
                !global_edge
                    && !directed.contains(&(a, b))
                    && existing_count(a, b) + undirected_new.get(&ukey(a, b)).copied().unwrap_or(0)
                        < 2
            });
            if !ok {
                continue;
            }
            for e in 0..3 {
                let (a, b) = (src[e], src[(e + 1) % 3]);
                directed.insert((a, b));
                *undirected_new.entry(ukey(a, b)).or_default() += 1;
            }
            out.push(src);
        }
        // A stitch face that touches a vertex only at its corner would glue two fans at it
        // (a bowtie): drop the new faces at such vertices until every vertex is manifold.
        let mut incident: HashMap<Source, Vec<[Source; 3]>> = HashMap::default();
        for f in &out {
            for v in f {
                incident.entry(*v).or_default();
            }
        }
        let existing_faces = candidates
            .iter()
            .map(|&fi| self.faces[fi as usize].map(Source::Global))
            .chain(kept.iter().map(|&i| local_faces[i].map(Source::Local)));
        for f in existing_faces {
            for v in &f {
                if let Some(list) = incident.get_mut(v) {
                    list.push(f);
                }
            }
        }
        loop {
            let mut bad: Vec<Source> = Vec::new();
            let mut touched: Vec<Source> = out.iter().flatten().copied().collect();
            touched.sort_unstable();
            touched.dedup();
            for v in touched {
                let fan: Vec<[Source; 3]> = incident[&v]
                    .iter()
                    .copied()
                    .chain(out.iter().copied().filter(|f| f.contains(&v)))
                    .collect();
                if !single_fan(v, &fan) {
                    bad.push(v);
                }
            }
            if bad.is_empty() {
                break;
            }
            out.retain(|f| !f.iter().any(|v| bad.contains(v)));
        }
        (out, skipped)
    }

    fn invalidate(&mut self) {
        *self.snapshot.lock().unwrap_or_else(|p| p.into_inner()) = None;
        *self.exact_bounds.lock().unwrap_or_else(|p| p.into_inner()) = None;
    }
}

/// The global candidates' edges for the stitch, the same in every fill round of a
/// keyframe (only the kept local faces change): every directed edge, how often each edge
/// is used, and the boundary edges in this view (edges of one front-facing face only: the
/// mesh's boundary, and silhouettes where the neighbour faces away; the latter are
/// constraints but no stitch face attaches to them), in a deterministic order.
struct GlobalEdges {
    directed: HashSet<(u32, u32)>,
    undirected: HashMap<[u32; 2], u32>,
    boundary: Vec<[u32; 2]>,
}

impl GlobalEdges {
    fn new(faces: &[[u32; 3]], candidates: &[u32], front: &[(u32, [Pixel; 3], [u32; 3])]) -> Self {
        let mut directed = HashSet::default();
        let mut undirected: HashMap<[u32; 2], u32> = HashMap::default();
        for &fi in candidates {
            let f = faces[fi as usize];
            for e in 0..3 {
                let (a, b) = (f[e], f[(e + 1) % 3]);
                directed.insert((a, b));
                *undirected.entry(edge_key(a, b)).or_default() += 1;
            }
        }
        let mut undirected_front: HashMap<[u32; 2], u32> = HashMap::default();
        for &(fi, _, _) in front {
            let f = faces[fi as usize];
            for e in 0..3 {
                *undirected_front
                    .entry(edge_key(f[e], f[(e + 1) % 3]))
                    .or_default() += 1;
            }
        }
        let mut boundary = Vec::new();
        for &(fi, _, _) in front {
            let f = faces[fi as usize];
            for e in 0..3 {
                let (a, b) = (f[e], f[(e + 1) % 3]);
                if undirected_front[&edge_key(a, b)] == 1 {
                    boundary.push([a, b]);
                }
            }
        }
        Self {
            directed,
            undirected,
            boundary,
        }
    }
}

/// The map's faces near a keyframe as edges, for closing its holes: how often each edge
/// is used, every directed edge and face (by its sorted vertices), and the boundary edges
/// (used once when made) in their face's direction with whether that face faces up from
/// above (counter-clockwise in x-y). [`NearEdges::add`] keeps the counts; an edge of
/// `boundary` is still boundary while `uses` says 1.
struct NearEdges {
    uses: HashMap<[u32; 2], u32>,
    directed: HashSet<(u32, u32)>,
    faces: HashSet<[u32; 3]>,
    boundary: Vec<(u32, u32, bool)>,
}

impl NearEdges {
    fn new(vertices: &[Vector3<f64>], faces: &[[u32; 3]], near: &[u32]) -> Self {
        let mut edges = Self {
            uses: HashMap::default(),
            directed: HashSet::default(),
            faces: HashSet::default(),
            boundary: Vec::new(),
        };
        for &fi in near {
            edges.add(faces[fi as usize]);
        }
        for &fi in near {
            let f = faces[fi as usize];
            let [a, b, c] = f.map(|i| vertex_xy(vertices, i));
            let up = cross2(a, b, c) > 0.0;
            for e in 0..3 {
                let (a, b) = (f[e], f[(e + 1) % 3]);
                if edges.uses[&edge_key(a, b)] == 1 {
                    edges.boundary.push((a, b, up));
                }
            }
        }
        edges
    }

    /// The boundary edges still used by one face only, in `boundary`'s order.
    fn open_boundary(&self) -> impl Iterator<Item = (u32, u32, bool)> + '_ {
        self.boundary
            .iter()
            .copied()
            .filter(|&(a, b, _)| self.uses[&edge_key(a, b)] == 1)
    }

    /// Whether `face` keeps the map an oriented manifold: not a face it has, and none of
    /// its directed edges already used.
    fn admits(&self, face: &[u32; 3]) -> bool {
        let mut sorted = *face;
        sorted.sort_unstable();
        !self.faces.contains(&sorted)
            && (0..3).all(|e| !self.directed.contains(&(face[e], face[(e + 1) % 3])))
    }

    fn add(&mut self, face: [u32; 3]) {
        for e in 0..3 {
            let (a, b) = (face[e], face[(e + 1) % 3]);
            *self.uses.entry(edge_key(a, b)).or_default() += 1;
            self.directed.insert((a, b));
        }
        let mut sorted = face;
        sorted.sort_unstable();
        self.faces.insert(sorted);
    }
}

/// Restoring removed local faces and redoing the stitch is tried at most this often per
/// keyframe.
pub const MAX_FILL_ROUNDS: usize = 2;

/// Removes the kept local faces around any vertex whose kept faces form more than one fan
/// (a bowtie), until none is left.
fn drop_bowties(local_faces: &[[u32; 3]], kept: &mut Vec<usize>, removed: &mut Vec<usize>) {
    loop {
        let mut fans: HashMap<u32, Vec<[Source; 3]>> = HashMap::default();
        for &i in kept.iter() {
            let f = local_faces[i];
            for v in f {
                fans.entry(v).or_default().push(f.map(Source::Local));
            }
        }
        let bad: HashSet<u32> = fans
            .iter()
            .filter(|(v, fan)| !single_fan(Source::Local(**v), fan))
            .map(|(v, _)| *v)
            .collect();
        if bad.is_empty() {
            return;
        }
        let (gone, stay): (Vec<usize>, Vec<usize>) = kept
            .iter()
            .partition(|&&i| local_faces[i].iter().any(|v| bad.contains(v)));
        *kept = stay;
        removed.extend(gone);
    }
}

/// Drops the pieces of a keyframe's new faces (its `kept` local faces and the stitch's
/// `new_faces`, joined where they share a local vertex) that share no vertex with the map
/// and hold fewer than `max_faces` faces. Returns how many faces went.
fn drop_islands(
    local_vertices: usize,
    local_faces: &[[u32; 3]],
    kept: &mut Vec<usize>,
    new_faces: &mut Vec<[Source; 3]>,
    max_faces: f64,
) -> u32 {
    // Over the local vertices and one more node, the map, which every stitch face with a
    // global vertex joins.
    let map = local_vertices as u32;
    let mut sets = DisjointSets::new(local_vertices + 1);
    let stitch_nodes = |f: &[Source; 3]| {
        f.map(|s| match s {
            Source::Local(l) => l,
            Source::Global(_) => map,
        })
    };
    let faces = kept
        .iter()
        .map(|&i| local_faces[i])
        .chain(new_faces.iter().map(stitch_nodes));
    for [a, b, c] in faces.clone() {
        sets.join(a, b);
        sets.join(a, c);
    }
    // The piece of each new face (a stitch face of global vertices only is the map's), and
    // the faces per piece.
    let piece: Vec<u32> = faces.map(|f| sets.root(f[0])).collect();
    let (kept_piece, stitch_piece) = piece.split_at(kept.len());
    let map_piece = sets.root(map);
    let mut faces_of: HashMap<u32, usize> = HashMap::default();
    for &r in &piece {
        *faces_of.entry(r).or_default() += 1;
    }
    let island =
        |r: &u32| *r != map_piece && faces_of.get(r).is_some_and(|&n| (n as f64) < max_faces);
    let before = kept.len() + new_faces.len();
    let mut j = 0;
    kept.retain(|_| {
        j += 1;
        !island(&kept_piece[j - 1])
    });
    let mut j = 0;
    new_faces.retain(|_| {
        j += 1;
        !island(&stitch_piece[j - 1])
    });
    (before - kept.len() - new_faces.len()) as u32
}

/// The map near a keyframe seen from above, for the fill: vertices are the candidate
/// global vertices (by slot) then the local ones, in the world; faces are the candidate
/// global faces, then (per round) the kept local faces and the stitch. Built once per
/// keyframe: the global part does not change between rounds.
struct MapFromAbove {
    mesh: TriMesh,
    global_faces: usize,
    slots: u32,
    /// Over the local mesh, cells of the fill's size (`None`: no finite vertex or too many
    /// cells, and nothing is restored).
    grid: Option<crate::map_quality::TopDownGrid>,
}

impl MapFromAbove {
    fn new(
        global_vertices: &[Vector3<f64>],
        global_faces: &[[u32; 3]],
        candidates: &[u32],
        slot_vertex: &[u32],
        slot_of: &HashMap<u32, u32>,
        local_world: &[Vector3<f64>],
        cell_m: f64,
    ) -> Self {
        let faces: Vec<[u32; 3]> = candidates
            .iter()
            .filter_map(
                |&fi| match global_faces[fi as usize].map(|v| slot_of.get(&v).copied()) {
                    [Some(a), Some(b), Some(c)] => Some([a, b, c]),
                    _ => None,
                },
            )
            .collect();
        let vertices = slot_vertex
            .iter()
            .map(|&v| global_vertices[v as usize])
            .chain(local_world.iter().copied())
            .collect();
        Self {
            global_faces: faces.len(),
            mesh: TriMesh::new(vertices, faces),
            slots: slot_vertex.len() as u32,
            grid: crate::map_quality::TopDownGrid::over_points(local_world, cell_m).ok(),
        }
    }

    /// Indices into `removed` of the local faces the map would leave open from above: at
    /// least `min_lost_frac` of the grid's cells under the face (and one) are covered by no
    /// face of the map (every candidate global face, the kept local faces and the stitch
    /// faces).
    fn lost(
        &mut self,
        min_lost_frac: f64,
        slot_of: &HashMap<u32, u32>,
        local_faces: &[[u32; 3]],
        kept: &[usize],
        removed: &[usize],
        stitch: &[[Source; 3]],
    ) -> Vec<usize> {
        use crate::map_quality::{for_each_cell_of_face, top_down_coverage};
        let Some(grid) = self.grid else {
            return Vec::new();
        };
        let slots = self.slots;
        let local = |f: [u32; 3]| f.map(|l| slots + l);
        let faces = &mut self.mesh.faces;
        faces.truncate(self.global_faces);
        faces.extend(kept.iter().map(|&i| local(local_faces[i])));
        faces.extend(stitch.iter().filter_map(|f| {
            match f.map(|s| match s {
                Source::Global(v) => slot_of.get(&v).copied(),
                Source::Local(l) => Some(slots + l),
            }) {
                [Some(a), Some(b), Some(c)] => Some([a, b, c]),
                _ => None,
            }
        }));
        let covered = top_down_coverage(&self.mesh, &grid);
        (0..removed.len())
            .filter(|&j| {
                let (mut cells, mut open) = (0usize, 0usize);
                let face = local(local_faces[removed[j]]);
                for_each_cell_of_face(&self.mesh, &face, &grid, |i| {
                    cells += 1;
                    open += !covered[i] as usize;
                });
                open > 0 && open as f64 >= min_lost_frac * cells as f64
            })
            .collect()
    }
}

/// [`PaperMerge::zip_cracks`] zips ears whose angle at the tip (3D) is at most this: a
/// crack's tip, not a slightly concave stretch of the map's outline. Chosen on the tuning
/// flight (scene 7001, 90 m, every 2: 60, 90, 120, 150 and 180 degrees; docs/RESULTS.md, "Holes and
/// fins from above").
pub const ZIP_MAX_TIP_DEG: f64 = 120.0;

/// [`PaperMerge::zip_cracks`] looks for new ears at most this often per keyframe.
pub const MAX_ZIP_ROUNDS: usize = 64;

/// Loops of more vertices than this are not closed.
pub const MAX_CLOSED_LOOP_VERTICES: usize = 256;

/// A cycle of the map's boundary: `ring[i] -> ring[i + 1]` (and the last back to the
/// first) are boundary edges in their face's direction, `up[i]` whether that face faces
/// up from above.
#[derive(Debug, Clone, PartialEq)]
struct BoundaryLoop {
    ring: Vec<u32>,
    up: Vec<bool>,
}

/// The map's boundary loops from its boundary edges (`(a, b, up)` for every edge `a -> b`
/// used by one face, `up` when that face faces up from above), as simple
/// cycles of vertices in their edges' direction: a hole winds clockwise from above, the
/// outline counter-clockwise. At a vertex with several outgoing boundary edges (a pinch:
/// two holes, or a hole and the outline, touch there) the walk takes the tightest turn
/// towards the open side (the smallest counter-clockwise angle from the edge it came in
/// by, in x-y), so it follows one hole; a walk that comes back to a vertex it passed
/// splits off that cycle. Cycles of at least 3 and at most [`MAX_CLOSED_LOOP_VERTICES`]
/// vertices are returned. Deterministic: walks start from the smallest vertex and edge.
fn boundary_loops(
    edges: impl IntoIterator<Item = (u32, u32, bool)>,
    xy_of: impl Fn(u32) -> [f64; 2],
) -> Vec<BoundaryLoop> {
    // Outgoing edges per vertex, both sorted.
    let mut sorted: Vec<(u32, u32, bool)> = edges.into_iter().collect();
    sorted.sort_unstable();
    let mut outgoing: Vec<(u32, Vec<(u32, bool)>)> = Vec::new();
    for (a, b, up) in sorted {
        match outgoing.last_mut() {
            Some((last, out)) if *last == a => out.push((b, up)),
            _ => outgoing.push((a, vec![(b, up)])),
        }
    }
    let index: HashMap<u32, usize> = outgoing
        .iter()
        .enumerate()
        .map(|(i, (a, _))| (*a, i))
        .collect();
    let mut used: Vec<Vec<bool>> = outgoing.iter().map(|(_, o)| vec![false; o.len()]).collect();
    // The unused edge out of `v` turning least counter-clockwise from the way back to
    // `from`, marked used: (its end, up).
    let take = |v: u32, from: Option<u32>, used: &mut Vec<Vec<bool>>| -> Option<(u32, bool)> {
        let i = *index.get(&v)?;
        let p = xy_of(v);
        let back = from.map(|u| {
            let q = xy_of(u);
            [q[0] - p[0], q[1] - p[1]]
        });
        let mut best: Option<(f64, usize)> = None;
        for (j, &(w, _)) in outgoing[i].1.iter().enumerate() {
            if used[i][j] {
                continue;
            }
            let angle = match back {
                None => 0.0,
                Some(b) => {
                    let q = xy_of(w);
                    let d = [q[0] - p[0], q[1] - p[1]];
                    let a = (b[0] * d[1] - b[1] * d[0]).atan2(b[0] * d[0] + b[1] * d[1]);
                    if a <= 0.0 {
                        a + std::f64::consts::TAU
                    } else {
                        a
                    }
                }
            };
            if best.is_none_or(|(ba, _)| angle < ba) {
                best = Some((angle, j));
            }
        }
        let (_, j) = best?;
        used[i][j] = true;
        Some(outgoing[i].1[j])
    };
    let mut loops = Vec::new();
    let starts: Vec<u32> = outgoing.iter().map(|(a, _)| *a).collect();
    for start in starts {
        // path[k] -> path[k + 1] is an edge whose face faces up when up[k].
        while let Some((first, first_up)) = take(start, None, &mut used) {
            let mut path = vec![start, first];
            let mut up = vec![first_up];
            let mut at: HashMap<u32, usize> = HashMap::default();
            at.insert(start, 0);
            at.insert(first, 1);
            while path.len() >= 2 {
                let v = path[path.len() - 1];
                let from = path[path.len() - 2];
                let Some((w, w_up)) = take(v, Some(from), &mut used) else {
                    break; // an open chain (the boundary leaves the faces given)
                };
                up.push(w_up);
                if let Some(&k) = at.get(&w) {
                    // path[k..] and the edge back to w form a cycle.
                    let cycle = path.split_off(k);
                    let cycle_up = up.split_off(k);
                    for v in &cycle {
                        at.remove(v);
                    }
                    if (3..=MAX_CLOSED_LOOP_VERTICES).contains(&cycle.len()) {
                        loops.push(BoundaryLoop {
                            ring: cycle,
                            up: cycle_up,
                        });
                    }
                    path.push(w);
                    at.insert(w, path.len() - 1);
                    if path.len() == 1 {
                        break;
                    }
                } else {
                    at.insert(w, path.len());
                    path.push(w);
                }
            }
        }
    }
    loops
}

/// Triangles of a hole's loop (`ring`: map vertices in the loop's clockwise order from
/// above, `xy` their positions): spade's constrained Delaunay triangulation with the loop's
/// edges as constraints, the triangles whose centroid lies inside the loop, each wound
/// counter-clockwise from above (facing up, against the loop's clockwise edges). `None`
/// when two vertices share a position or a loop edge cannot be a constraint (the loop
/// crosses itself) or the triangles do not cover the loop (faces != vertices - 2).
fn triangulate_hole(ring: &[u32], xy: &[[f64; 2]]) -> Option<Vec<[u32; 3]>> {
    let mut cdt = ConstrainedDelaunayTriangulation::<StitchVertex>::new();
    let mut handles = Vec::with_capacity(ring.len());
    for (&id, p) in ring.iter().zip(xy) {
        let h = cdt
            .insert(StitchVertex {
                position: Point2::new(p[0], p[1]),
                source: Source::Global(id),
            })
            .ok()?;
        handles.push(h);
    }
    if cdt.num_vertices() != ring.len() {
        return None;
    }
    let n = ring.len();
    for i in 0..n {
        let (a, b) = (handles[i], handles[(i + 1) % n]);
        if !cdt.exists_constraint(a, b) && cdt.try_add_constraint(a, b).is_empty() {
            return None;
        }
        if !cdt.exists_constraint(a, b) {
            return None;
        }
    }
    let inside = |p: [f64; 2]| {
        let mut c = false;
        for i in 0..n {
            let (a, b) = (xy[i], xy[(i + 1) % n]);
            if (a[1] > p[1]) != (b[1] > p[1])
                && p[0] < a[0] + (p[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0])
            {
                c = !c;
            }
        }
        c
    };
    let mut out = Vec::new();
    for face in cdt.inner_faces() {
        let vs = face.vertices();
        let pos = vs.map(|v| [v.position().x, v.position().y]);
        let centroid = [
            (pos[0][0] + pos[1][0] + pos[2][0]) / 3.0,
            (pos[0][1] + pos[1][1] + pos[2][1]) / 3.0,
        ];
        if inside(centroid) {
            // spade's faces are counter-clockwise in x-y.
            out.push(vs.map(|v| match v.data().source {
                Source::Global(id) | Source::Local(id) => id,
            }));
        }
    }
    (out.len() == n - 2).then_some(out)
}

/// Whether the closed polygon `xy` winds against `side` (+1: faces on its left, as along
/// faces that face up; -1: on its right) around some point: a winding number of the
/// other sign at a sample point (a 16 x 16 lattice over its bounds, and a point just off
/// each edge's midpoint on the side away from its faces). A simple polygon winds against
/// its faces exactly when it runs the other way round (clockwise for faces that face up);
/// a loop that crosses itself from above (beside a fin) may hold such a part while its
/// net area says otherwise.
fn winds_against(xy: &[[f64; 2]], side: i32) -> bool {
    let n = xy.len();
    let winding = |p: [f64; 2]| {
        let mut w = 0i32;
        for i in 0..n {
            let (a, b) = (xy[i], xy[(i + 1) % n]);
            let left = cross2(a, b, p);
            if a[1] <= p[1] {
                if b[1] > p[1] && left > 0.0 {
                    w += 1;
                }
            } else if b[1] <= p[1] && left < 0.0 {
                w -= 1;
            }
        }
        w
    };
    let against = |p: [f64; 2]| winding(p) * side < 0;
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in xy {
        lo = [lo[0].min(p[0]), lo[1].min(p[1])];
        hi = [hi[0].max(p[0]), hi[1].max(p[1])];
    }
    const SAMPLES: usize = 16;
    let lattice = (0..SAMPLES * SAMPLES).any(|k| {
        let (i, j) = ((k % SAMPLES) as f64 + 0.5, (k / SAMPLES) as f64 + 0.5);
        let s = SAMPLES as f64;
        against([
            lo[0] + (hi[0] - lo[0]) * i / s,
            lo[1] + (hi[1] - lo[1]) * j / s,
        ])
    });
    lattice
        || (0..n).any(|i| {
            let (a, b) = (xy[i], xy[(i + 1) % n]);
            // Away from the faces: right of a -> b when they are on its left.
            let off = 1e-3 * side as f64;
            against([
                0.5 * (a[0] + b[0]) + off * (b[1] - a[1]),
                0.5 * (a[1] + b[1]) - off * (b[0] - a[0]),
            ])
        })
}

/// Loops of more vertices than this are patched by [`least_area_patch`] only from above.
pub const MAX_PATCHED_LOOP_VERTICES: usize = 64;

/// Triangles closing a loop that crosses itself from above (`ring`: map vertices in the
/// loop's edge order, `points` their positions): the triangulation of the polygon with
/// the least total 3D area (dynamic programming over its diagonals, as in Liepa's hole
/// filling), each face `[ring[j], ring[k], ring[i]]` for `i < k < j`, so the faces run
/// against the loop's edges and the patch is a disk whatever its shape. A diagonal the
/// mesh already has (`is_edge`) is not used (it would be a third face on that edge).
/// `None` for fewer than 3 or more than [`MAX_PATCHED_LOOP_VERTICES`] vertices, or when
/// no triangulation avoids the existing edges.
fn least_area_patch(
    ring: &[u32],
    points: &[Vector3<f64>],
    is_edge: impl Fn(u32, u32) -> bool,
) -> Option<Vec<[u32; 3]>> {
    let n = ring.len();
    if !(3..=MAX_PATCHED_LOOP_VERTICES).contains(&n) {
        return None;
    }
    let area = |i: usize, k: usize, j: usize| {
        0.5 * (points[k] - points[i])
            .cross(&(points[j] - points[i]))
            .norm()
    };
    // A diagonal (i, j) may be used unless the mesh has it; loop edges are given.
    let usable =
        |i: usize, j: usize| j == i + 1 || (i == 0 && j == n - 1) || !is_edge(ring[i], ring[j]);
    // best[i][j]: least area of the polygon i..=j closed by the diagonal (i, j); split
    // holds its apex.
    let mut best = vec![vec![f64::INFINITY; n]; n];
    let mut split = vec![vec![usize::MAX; n]; n];
    for i in 0..n - 1 {
        best[i][i + 1] = 0.0;
    }
    for len in 2..n {
        for i in 0..n - len {
            let j = i + len;
            if !usable(i, j) {
                continue;
            }
            for k in i + 1..j {
                let w = best[i][k] + best[k][j] + area(i, k, j);
                if w < best[i][j] {
                    best[i][j] = w;
                    split[i][j] = k;
                }
            }
        }
    }
    if !best[0][n - 1].is_finite() {
        return None;
    }
    let mut faces = Vec::with_capacity(n - 2);
    let mut stack = vec![(0, n - 1)];
    while let Some((i, j)) = stack.pop() {
        if j <= i + 1 {
            continue;
        }
        let k = split[i][j];
        faces.push([ring[j], ring[k], ring[i]]);
        stack.push((i, k));
        stack.push((k, j));
    }
    Some(faces)
}

/// Perspective-correct barycentric weights of image point `p` in a projected triangle
/// with per-vertex depths `z` (the weights of a surface point, not of the image point);
/// `None` for a degenerate triangle or non-finite depths.
fn perspective_barycentric(t: [Pixel; 3], z: [f64; 3], p: Pixel) -> Option<[f64; 3]> {
    let area = cross2(t[0], t[1], t[2]);
    if area == 0.0 {
        return None;
    }
    let b0 = cross2(t[1], t[2], p) / area;
    let b1 = cross2(t[2], t[0], p) / area;
    let b = [b0, b1, 1.0 - b0 - b1];
    let q: [f64; 3] = std::array::from_fn(|j| b[j].clamp(0.0, 1.0) / z[j]);
    let sum = q[0] + q[1] + q[2];
    (sum.is_finite() && sum > 0.0).then(|| q.map(|v| v / sum))
}

/// The fusion weight of an observation at pixel `(u, v)` and depth `z` (`p`) of an image
/// of `size` pixels: see the module docs.
fn observation_weight(cfg: &PaperMergeConfig, size: [f64; 2], p: &[f64; 3]) -> f64 {
    let x = (p[0] - 0.5 * size[0]) / (0.5 * size[0]);
    let y = (p[1] - 0.5 * size[1]) / (0.5 * size[1]);
    let r2 = 0.5 * (x * x + y * y);
    let z = p[2] / 100.0;
    1.0 / ((cfg.fusion_r0 + r2) * z * z).max(1e-12)
}

/// Whether the faces around vertex `v` form one fan (their opposite edges make one path
/// or one cycle).
fn single_fan(v: Source, faces: &[[Source; 3]]) -> bool {
    let links: Vec<[Source; 2]> = faces
        .iter()
        .filter_map(|f| {
            let k = f.iter().position(|x| *x == v)?;
            Some([f[(k + 1) % 3], f[(k + 2) % 3]])
        })
        .collect();
    crate::mesh_check::is_single_fan(&links)
}

/// The candidate faces that face the camera with every vertex in front of it and some
/// of them near the image: (face id, projected triangle, vertex slots).
fn front_faces(
    faces: &[[u32; 3]],
    candidates: &[u32],
    slot_of: &HashMap<u32, u32>,
    slot_px: &[Option<[f64; 3]>],
    image_px: [f64; 2],
) -> Vec<(u32, [Pixel; 3], [u32; 3])> {
    let [w, h] = image_px;
    let mut out = Vec::new();
    for &fi in candidates {
        let s = faces[fi as usize].map(|v| slot_of[&v]);
        if let [Some(a), Some(b), Some(c)] = s.map(|i| slot_px[i as usize]) {
            let t = [[a[0], a[1]], [b[0], b[1]], [c[0], c[1]]];
            let in_view = t.iter().any(|p| p[0] > -w && p[0] < 2.0 * w)
                && t.iter().any(|p| p[1] > -h && p[1] < 2.0 * h);
            if in_view && cross2(t[0], t[1], t[2]) < -1e-9 {
                out.push((fi, t, s));
            }
        }
    }
    out
}

/// Vertex `v`'s x-y.
fn vertex_xy(vertices: &[Vector3<f64>], v: u32) -> [f64; 2] {
    let p = vertices[v as usize];
    [p.x, p.y]
}

/// Whether x-y point `p` lies in the box `lo..hi` (edges included).
fn within(p: [f64; 2], lo: [f64; 2], hi: [f64; 2]) -> bool {
    p[0] >= lo[0] && p[0] <= hi[0] && p[1] >= lo[1] && p[1] <= hi[1]
}

fn bounds_xy(points: &[Vector3<f64>]) -> Option<([f64; 2], [f64; 2])> {
    let first = points.first()?;
    let mut lo = [first.x, first.y];
    let mut hi = lo;
    for p in points {
        lo = [lo[0].min(p.x), lo[1].min(p.y)];
        hi = [hi[0].max(p.x), hi[1].max(p.y)];
    }
    Some((lo, hi))
}

impl MergeStrategy for PaperMerge {
    fn name(&self) -> &'static str {
        "paper"
    }

    fn add(&mut self, obs: &Observation) -> MergeOutcome {
        self.merge(obs)
    }

    fn parts(&self) -> Vec<Arc<MapPart>> {
        if self.faces.is_empty() {
            return Vec::new();
        }
        let mut snap = self.snapshot.lock().unwrap_or_else(|p| p.into_inner());
        let part = snap.get_or_insert_with(|| {
            let complete = |c: bool| c && !self.vertices.is_empty();
            Arc::new(MapPart {
                positions_m: self
                    .vertices
                    .iter()
                    .map(|v| [v.x as f32, v.y as f32, v.z as f32])
                    .collect(),
                faces: Arc::new(self.faces.clone()),
                colors: complete(self.colors_complete).then(|| self.colors.clone()),
                class_scores: complete(self.scores_complete).then(|| self.class_scores.clone()),
            })
        });
        vec![part.clone()]
    }

    fn vertex_count(&self) -> usize {
        self.vertices.len()
    }

    fn face_count(&self) -> usize {
        self.faces.len()
    }

    fn bounds(&self) -> Option<([f32; 3], [f32; 3])> {
        let mut exact = self.exact_bounds.lock().unwrap_or_else(|p| p.into_inner());
        *exact.get_or_insert_with(|| {
            let mut it = self
                .vertices
                .iter()
                .map(|v| [v.x as f32, v.y as f32, v.z as f32]);
            let first = it.next()?;
            Some(it.fold((first, first), |(lo, hi), q| {
                (
                    std::array::from_fn(|k| lo[k].min(q[k])),
                    std::array::from_fn(|k| hi[k].max(q[k])),
                )
            }))
        })
    }

    fn heap_bytes(&self) -> usize {
        let per_vertex = 24 + 4 + 4 + 3 + 4 * classes::COUNT;
        let per_face = 12 + 8 + 4;
        self.vertices.capacity() * per_vertex
            + self.faces.capacity() * per_face
            + self.grid.len() * 48
            + self
                .snapshot
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .as_ref()
                .map_or(0, |p| p.own_heap_bytes() + p.faces.len() * 12)
    }

    fn encode_state(&self) -> Option<Vec<u8>> {
        Some(self.encode())
    }

    fn restore_state(&mut self, bytes: &[u8]) -> Result<(), String> {
        self.decode(bytes)
    }
}

const STATE_MAGIC: &[u8; 4] = b"TMPM";
const STATE_VERSION: u32 = 1;

impl PaperMerge {
    /// The global mesh, exactly (f64 positions, fusion weights, index cells), in a
    /// little-endian binary format: `"TMPM"`, u32 version, u8 colors_complete, u8
    /// scores_complete, f64 max_face_extent, f64 max_drift, u8 has_bounds + 6 x f32 (min,
    /// max of the vertices; ignored when read), u32 vertices, each 3 x f64 +
    /// f32 fusion weight + f32 drift + 3 x u8 colour + 5 x f32 scores, u32 faces, each 3 x
    /// u32 + 2 x i32 cell.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(64 + self.vertices.len() * 63 + self.faces.len() * 20);
        out.extend_from_slice(STATE_MAGIC);
        out.extend_from_slice(&STATE_VERSION.to_le_bytes());
        out.push(self.colors_complete as u8);
        out.push(self.scores_complete as u8);
        out.extend_from_slice(&self.max_face_extent_m.to_le_bytes());
        out.extend_from_slice(&self.max_drift_m.to_le_bytes());
        match self.bounds() {
            None => out.push(0),
            Some((lo, hi)) => {
                out.push(1);
                for x in lo.iter().chain(&hi) {
                    out.extend_from_slice(&x.to_le_bytes());
                }
            }
        }
        out.extend_from_slice(&(self.vertices.len() as u32).to_le_bytes());
        for i in 0..self.vertices.len() {
            for x in self.vertices[i].iter() {
                out.extend_from_slice(&x.to_le_bytes());
            }
            out.extend_from_slice(&self.weight[i].to_le_bytes());
            out.extend_from_slice(&self.drift_m[i].to_le_bytes());
            out.extend_from_slice(&self.colors[i]);
            for s in &self.class_scores[i] {
                out.extend_from_slice(&s.to_le_bytes());
            }
        }
        out.extend_from_slice(&(self.faces.len() as u32).to_le_bytes());
        for (f, c) in self.faces.iter().zip(&self.face_cell) {
            for i in f {
                out.extend_from_slice(&i.to_le_bytes());
            }
            for x in c {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
        out
    }

    /// Replaces the global mesh by one [`PaperMerge::encode`] made.
    pub fn decode(&mut self, bytes: &[u8]) -> Result<(), String> {
        let mut r = Reader { bytes, at: 0 };
        if r.take(4)? != STATE_MAGIC {
            return Err("not a paper-merge state".into());
        }
        let version = r.u32()?;
        if version != STATE_VERSION {
            return Err(format!(
                "paper-merge state version {version} is not {STATE_VERSION}"
            ));
        }
        let mut m = PaperMerge::new(self.config);
        m.colors_complete = r.take(1)?[0] != 0;
        m.scores_complete = r.take(1)?[0] != 0;
        m.max_face_extent_m = r.f64()?;
        m.max_drift_m = r.f64()?;
        if r.take(1)?[0] != 0 {
            // The vertices' bounds: derived from the vertices on demand, not kept.
            for _ in 0..6 {
                r.u32()?;
            }
        }
        let nv = r.u32()? as usize;
        if nv.saturating_mul(63) > bytes.len() {
            return Err(format!("{nv} vertices do not fit in {} bytes", bytes.len()));
        }
        for _ in 0..nv {
            let p = Vector3::new(r.f64()?, r.f64()?, r.f64()?);
            m.vertices.push(p);
            m.weight.push(f32::from_bits(r.u32()?));
            m.drift_m.push(f32::from_bits(r.u32()?));
            let c = r.take(3)?;
            m.colors.push([c[0], c[1], c[2]]);
            let mut s = [0.0f32; classes::COUNT];
            for x in &mut s {
                *x = f32::from_bits(r.u32()?);
            }
            m.class_scores.push(s);
        }
        let nf = r.u32()? as usize;
        if nf.saturating_mul(20) > bytes.len() {
            return Err(format!("{nf} faces do not fit in {} bytes", bytes.len()));
        }
        for fi in 0..nf {
            let f = [r.u32()?, r.u32()?, r.u32()?];
            if f.iter().any(|i| *i as usize >= nv) {
                return Err(format!("face {fi} refers to a vertex beyond {nv}"));
            }
            let cell = [r.u32()? as i32, r.u32()? as i32];
            m.faces.push(f);
            m.face_cell.push(cell);
            m.grid.entry(cell).or_default().push(fi as u32);
        }
        if r.at != bytes.len() {
            return Err(format!("{} bytes after the state", bytes.len() - r.at));
        }
        *self = m;
        Ok(())
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self.at.checked_add(n).filter(|e| *e <= self.bytes.len());
        let Some(end) = end else {
            return Err(format!(
                "paper-merge state ends at byte {}",
                self.bytes.len()
            ));
        };
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u32(&mut self) -> Result<u32, String> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn f64(&mut self) -> Result<f64, String> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(f64::from_le_bytes(a))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh_check::{check_topology, image_overlap};
    use crate::{Intrinsics, Pose};
    use nalgebra::Matrix3;

    fn height(x: f64, y: f64) -> f64 {
        3.0 * (x / 17.0).sin() + 2.0 * (y / 11.0).cos() + 0.05 * x
    }

    /// A nadir camera at (x, y, altitude), image up = north, yawed by `yaw` radians.
    fn camera(x: f64, y: f64, altitude_m: f64, yaw: f64) -> Pose {
        let (c, s) = (yaw.cos(), yaw.sin());
        let right = Vector3::new(c, s, 0.0);
        let down = Vector3::new(s, -c, 0.0);
        Pose::from_axes(
            Vector3::new(x, y, altitude_m),
            Matrix3::from_columns(&[right, down, Vector3::new(0.0, 0.0, -1.0)]),
        )
    }

    /// A 32 x 32 grid mesh of the height field seen by `pose` (what initialization gives
    /// with dense exact depths): each vertex on its pixel's ray, at the surface.
    pub(crate) fn local_grid(
        k: &Intrinsics,
        pose: &Pose,
        n: usize,
        noise_m: f64,
        seed: f64,
    ) -> TriMesh {
        let mut vertices = Vec::new();
        for r in 0..n {
            for c in 0..n {
                let u = c as f64 / (n - 1) as f64 * k.width as f64;
                let v = r as f64 / (n - 1) as f64 * k.height as f64;
                let ray_c = k.ray(u, v);
                let ray_w =
                    pose.world_from_camera(&ray_c) - pose.world_from_camera(&Vector3::zeros());
                let o = pose.translation_m;
                let mut t = 1.0;
                for _ in 0..30 {
                    let p = o + ray_w * t;
                    // Solve o.z + t ray.z = height(p.x, p.y) for t by fixed point.
                    t = (height(p.x, p.y) - o.z) / ray_w.z;
                }
                let wobble = noise_m * ((r * 7 + c * 13) as f64 + seed).sin();
                vertices.push(ray_c * (t + wobble));
            }
        }
        let grid = crate::GridMesh::new(n, k.width, k.height).expect("grid");
        let mut m = TriMesh::new(vertices, grid.faces);
        m.colors = Some(vec![[100, 150, 200]; n * n]);
        m
    }

    fn flight() -> Vec<Pose> {
        // Two overlapping strips of 8 keyframes at 60 m, 18 m apart along track.
        let mut poses = Vec::new();
        for strip in 0..2 {
            for i in 0..8 {
                poses.push(camera(
                    i as f64 * 18.0,
                    strip as f64 * 30.0,
                    60.0,
                    0.1 * strip as f64,
                ));
            }
        }
        poses
    }

    /// Merges the keyframes; checks after each that the map has no double layer in the
    /// image plane of the keyframe just merged (the merge's own guarantee), except where
    /// the fill restored faces (they may overlap the map in this view to keep ground it
    /// leaves open from above): then at most 1 % of the image. `own_view_check` false
    /// skips the check.
    fn merge_flight_checked(
        m: &mut PaperMerge,
        k: &Intrinsics,
        poses: &[Pose],
        own_view_check: bool,
    ) -> Vec<MergeOutcome> {
        let tolerance_px2 = if !own_view_check {
            f64::INFINITY
        } else if m.config.fill_holes {
            1e-2 * (k.width * k.height) as f64
        } else {
            0.0
        };
        poses
            .iter()
            .enumerate()
            .map(|(i, pose)| {
                let local = local_grid(k, pose, 32, 0.2, 0.0);
                let first_new = m.face_count() as u32;
                let out = m.add(&Observation {
                    mesh_camera_m: &local,
                    world_from_camera: pose,
                    intrinsics: k,
                });
                if matches!(out, MergeOutcome::Merged { .. }) {
                    let mut r = image_overlap(&m.mesh(), k, pose, OVERLAP_EPS_PX2, None);
                    r.overlapping_pairs.retain(|p| p.1 >= first_new);
                    let area: f64 = r.overlapping_pairs.iter().map(|p| p.2).sum();
                    assert!(
                        area <= tolerance_px2,
                        "keyframe {i}: {} px^2 overlap in its own view: {:?}",
                        r.overlap_area_px,
                        &r.overlapping_pairs[..r.overlapping_pairs.len().min(5)]
                    );
                }
                out
            })
            .collect()
    }

    /// The synthetic flight merged with `config` (`check_views`: as [`merge_flight_checked`]):
    /// its interior holes from above on 0.25 m cells inside the footprint (the union of
    /// the keyframes' local meshes, as the flight makes them) and the outcomes; the map
    /// must be a valid oriented manifold.
    fn flight_holes_from_above(
        config: PaperMergeConfig,
        check_views: bool,
    ) -> (crate::map_quality::HoleReport, Vec<MergeOutcome>) {
        use crate::map_quality::{TopDownGrid, holes, top_down_coverage};
        let k = Intrinsics::square(256, 256.0);
        let poses = flight();
        let mut footprint = TriMesh::default();
        for p in &poses {
            let part = local_grid(&k, p, 32, 0.2, 0.0).transformed(p);
            let base = footprint.vertices.len() as u32;
            footprint.vertices.extend_from_slice(&part.vertices);
            footprint
                .faces
                .extend(part.faces.iter().map(|f| f.map(|i| i + base)));
        }
        let grid = TopDownGrid::over_meshes(&[&footprint], 0.25).expect("grid");
        let seen = top_down_coverage(&footprint, &grid);
        let mut m = PaperMerge::new(config);
        let outcomes = merge_flight_checked(&mut m, &k, &poses, check_views);
        let mesh = m.mesh();
        let topo = check_topology(&mesh);
        assert!(topo.is_valid(), "fill {}: {topo:?}", config.fill_holes);
        (
            holes(&grid, &top_down_coverage(&mesh, &grid), &seen).0,
            outcomes,
        )
    }

    /// A new map with `config` after merging one keyframe.
    fn merge_one(
        config: PaperMergeConfig,
        local: &TriMesh,
        pose: &Pose,
        k: &Intrinsics,
    ) -> (PaperMerge, MergeOutcome) {
        let mut m = PaperMerge::new(config);
        let out = m.add(&Observation {
            mesh_camera_m: local,
            world_from_camera: pose,
            intrinsics: k,
        });
        (m, out)
    }

    fn merge_flight(m: &mut PaperMerge, k: &Intrinsics, poses: &[Pose]) -> Vec<MergeOutcome> {
        merge_flight_checked(m, k, poses, true)
    }

    #[test]
    fn a_flight_merges_into_one_valid_layer() {
        let k = Intrinsics::square(256, 256.0);
        let poses = flight();
        let mut m = PaperMerge::new(PaperMergeConfig::default());
        let outcomes = merge_flight(&mut m, &k, &poses);
        let merged = outcomes
            .iter()
            .filter(|o| matches!(o, MergeOutcome::Merged { .. }))
            .count();
        assert!(merged >= 8, "{outcomes:?}");
        let stitched: u32 = outcomes
            .iter()
            .map(|o| match o {
                MergeOutcome::Merged { stitched_faces, .. } => *stitched_faces,
                _ => 0,
            })
            .sum();
        assert!(stitched > 0, "the stitch made no faces: {outcomes:?}");
        let mesh = m.mesh();
        let topo = check_topology(&mesh);
        assert!(topo.is_valid(), "{topo:?}");
        // Fewer vertices than stacking's 16 x 1024.
        assert!(
            mesh.vertices.len() < poses.len() * 1024 * 2 / 3,
            "{}",
            mesh.vertices.len()
        );
        // In the other contributing views, seams leave slivers (parallax: faces that do not
        // overlap where they were stitched can overlap slightly from elsewhere, and CPD
        // moves vertices later), and the fill's restored faces overlap a little: bounded
        // far below stacking's double layer.
        let mut stacking = crate::merge::SimpleStacking::default();
        for pose in &poses {
            let local = local_grid(&k, pose, 32, 0.2, 0.0);
            stacking.add(&Observation {
                mesh_camera_m: &local,
                world_from_camera: pose,
                intrinsics: &k,
            });
        }
        let stacked = crate::merge::concat_parts(&stacking.parts());
        let image_px2 = (k.width * k.height) as f64;
        for (i, pose) in poses.iter().enumerate() {
            let merged = image_overlap(&mesh, &k, pose, 0.05, None).overlap_area_px;
            let layered = image_overlap(&stacked, &k, pose, 0.05, None).overlap_area_px;
            assert!(
                merged < 1e-2 * image_px2 && merged * 100.0 < layered,
                "keyframe {i}: {merged} px^2 of double layer (stacking {layered})"
            );
        }
        // Flying the same keyframes again adds nothing.
        let (v, f) = (m.vertex_count(), m.face_count());
        let again = merge_flight(&mut m, &k, &poses);
        assert!(
            again
                .iter()
                .all(|o| matches!(o, MergeOutcome::Duplicate { .. })),
            "{again:?}"
        );
        assert_eq!((m.vertex_count(), m.face_count()), (v, f));
    }

    #[test]
    fn the_paper_merge_alone_leaves_no_double_layer_in_the_merged_view() {
        let k = Intrinsics::square(256, 256.0);
        let mut m = PaperMerge::new(PaperMergeConfig {
            fill_holes: false,
            ..Default::default()
        });
        let outcomes = merge_flight(&mut m, &k, &flight());
        assert!(check_topology(&m.mesh()).is_valid());
        assert!(outcomes.iter().all(|o| !matches!(
            o,
            MergeOutcome::Merged {
                restored_local_faces: 1..,
                ..
            }
        )));
    }

    /// The stitch is made to refuse most of its triangles (no edge may pass 2 % of the
    /// depth): without the fill the map has interior holes from above where the
    /// keyframes saw ground (207 m^2, the largest 44 m^2); the fill, the close and the zip
    /// close most of it (10 m^2 left in slivers of at most 1.5 m^2; not all: a face with
    /// under a quarter of it open stays removed, and a gap wider than the stitch allows
    /// here stays open) and the map stays a valid oriented manifold. Islands are kept
    /// here: with the stitch refusing this much, restored faces that nothing joins to the
    /// map are most of what the fill adds (with the default, 20 m^2 stay open, the
    /// largest hole 5.6 m^2).
    #[test]
    fn the_fill_closes_most_of_the_holes_the_stitch_leaves() {
        let holes_of = |fill_holes: bool| {
            // Restored faces overlap the map in their view far more than in a normal
            // flight here: only the holes and the topology are checked.
            let (holes, outcomes) = flight_holes_from_above(
                PaperMergeConfig {
                    fill_holes,
                    max_stitch_edge_depth_frac: 0.02,
                    island_max_local_frac: 0.0,
                    ..Default::default()
                },
                false,
            );
            let restored: u32 = outcomes
                .iter()
                .map(|o| match o {
                    MergeOutcome::Merged {
                        restored_local_faces,
                        ..
                    } => *restored_local_faces,
                    _ => 0,
                })
                .sum();
            (holes, restored)
        };
        let (open, restored_open) = holes_of(false);
        assert!(open.interior_holes > 0, "{open:?}");
        assert_eq!(restored_open, 0);
        let (filled, restored) = holes_of(true);
        assert!(restored > 0);
        assert!(
            filled.interior_hole_area_m2 <= 0.2 * open.interior_hole_area_m2
                && filled.largest_interior_hole_m2 <= 2.0
                && open.largest_interior_hole_m2 > 10.0
                && filled.uncovered_edge_area_m2 <= 0.2 * open.uncovered_edge_area_m2,
            "with the fill {filled:?}, without {open:?}"
        );
    }

    /// Two overlapping strips of noisy keyframes (the synthetic flight) merged with the
    /// default settings leave no interior hole from above (0.25 m cells, inside the union
    /// of the keyframes' local meshes) and a valid oriented manifold; without the fill,
    /// the close and the zip (`fill_holes: false`, the paper's merge) the same flight has
    /// holes.
    #[test]
    fn overlapping_strips_merge_without_holes() {
        let holes_of = |fill_holes: bool| {
            let config = PaperMergeConfig {
                fill_holes,
                ..Default::default()
            };
            flight_holes_from_above(config, true).0
        };
        let paper = holes_of(false);
        let shipped = holes_of(true);
        assert!(paper.interior_holes > 0, "{paper:?}");
        assert_eq!(shipped.interior_holes, 0, "{shipped:?}");
    }

    /// A keyframe whose local mesh lacks one grid square (two faces) inside: the close
    /// step triangulates the hole from above with the loop's own four vertices, wound
    /// like the map, so the map is closed and still a valid oriented manifold; with the
    /// close off the hole stays.
    #[test]
    fn a_small_hole_inside_the_map_is_closed_from_above() {
        let k = Intrinsics::square(256, 256.0);
        let pose = camera(0.0, 0.0, 60.0, 0.0);
        let mut local = local_grid(&k, &pose, 32, 0.2, 0.0);
        // The square at row 15, column 15: faces 2 * (15 * 31 + 15) and the next.
        let square = 2 * (15 * 31 + 15);
        local.faces.drain(square..square + 2);
        let boundary = |m: &PaperMerge| check_topology(&m.mesh()).boundary_edges;
        let mut closed = PaperMerge::new(PaperMergeConfig::default());
        let out = closed.add(&Observation {
            mesh_camera_m: &local,
            world_from_camera: &pose,
            intrinsics: &k,
        });
        let mut open = PaperMerge::new(PaperMergeConfig {
            close_loop_depth_frac: 0.0,
            zip_gap_depth_frac: 0.0,
            ..Default::default()
        });
        open.add(&Observation {
            mesh_camera_m: &local,
            world_from_camera: &pose,
            intrinsics: &k,
        });
        assert!(
            matches!(
                out,
                MergeOutcome::Merged {
                    stitched_faces: 2,
                    ..
                }
            ),
            "{out:?}"
        );
        assert_eq!(closed.face_count(), 31 * 31 * 2);
        assert_eq!(open.face_count(), 31 * 31 * 2 - 2);
        // The outline of the grid is all that is left open.
        assert_eq!(boundary(&closed), 4 * 31);
        assert_eq!(boundary(&open), 4 * 31 + 4);
        assert!(check_topology(&closed.mesh()).is_valid());
    }

    /// A slot one grid square wide and eight long cut into a keyframe's mesh: with the
    /// loop close off, the zip closes it from its ends (16 faces, the ears at its corners
    /// are right angles), so only the grid's outline stays open and the map is a valid
    /// oriented manifold; with the zip off too, the slot's 18 edges stay open. The outline's
    /// own corners and gentle notches are not zipped (no face is added outside the slot).
    #[test]
    fn a_crack_in_the_map_is_zipped_from_its_tips() {
        let k = Intrinsics::square(256, 256.0);
        let pose = camera(0.0, 0.0, 60.0, 0.0);
        let mut local = local_grid(&k, &pose, 32, 0.2, 0.0);
        // Row 15, columns 10..18: faces 2 * (15 * 31 + c) and the next.
        let first = 2 * (15 * 31 + 10);
        local.faces.drain(first..first + 16);
        let boundary = |m: &PaperMerge| check_topology(&m.mesh()).boundary_edges;
        let merged = |zip_gap_depth_frac: f64| {
            let config = PaperMergeConfig {
                close_loop_depth_frac: 0.0,
                zip_gap_depth_frac,
                ..Default::default()
            };
            merge_one(config, &local, &pose, &k)
        };
        let (zipped, out) = merged(0.1);
        let (open, _) = merged(0.0);
        assert!(
            matches!(
                out,
                MergeOutcome::Merged {
                    stitched_faces: 16,
                    ..
                }
            ),
            "{out:?}"
        );
        assert_eq!(zipped.face_count(), 31 * 31 * 2);
        assert_eq!(boundary(&zipped), 4 * 31);
        assert_eq!(boundary(&open), 4 * 31 + 18);
        assert!(check_topology(&zipped.mesh()).is_valid());
        // Gaps wider than the limit stay: 0.1 % of 60 m is 6 cm, less than a square.
        let (narrow, _) = merged(0.001);
        assert_eq!(boundary(&narrow), 4 * 31 + 18);
    }

    /// A keyframe whose grid has a funnel (one vertex 20 m down its ray, 4 grid squares
    /// wide at 60 m, the map's lowest point) and a spire (one vertex 8 m up): the merge
    /// lifts the funnel's vertex to its lowest neighbour's height (within 1 m of the
    /// surface) and leaves the spire (a tree or a mast could be one); a 1 m dip (under the
    /// 3 m limit at 60 m) stays, and with `pit_depth_frac` 0 nothing moves. Faces and
    /// topology are unchanged, and the map's bounds follow the lift.
    #[test]
    fn pits_are_lifted_and_spires_left() {
        let k = Intrinsics::square(256, 256.0);
        let pose = camera(0.0, 0.0, 60.0, 0.0);
        let surface = local_grid(&k, &pose, 32, 0.0, 0.0);
        let mut local = surface.clone();
        let id = |r: usize, c: usize| r * 32 + c;
        let surface_z = |v: usize| pose.world_from_camera(&surface.vertices[v]).z;
        // Moves a vertex along its ray (camera frame) by `dz_m` in world height.
        let push = |m: &mut TriMesh, v: usize, dz_m: f64| {
            let p = m.vertices[v];
            let below_camera_m = 60.0 - pose.world_from_camera(&p).z;
            m.vertices[v] = p * (1.0 - dz_m / below_camera_m);
        };
        push(&mut local, id(16, 16), -20.0);
        push(&mut local, id(8, 8), 8.0);
        push(&mut local, id(24, 24), -1.0);
        let world = |m: &PaperMerge, local_id: usize| {
            let p = pose.world_from_camera(&local.vertices[local_id]);
            m.mesh()
                .vertices
                .iter()
                .copied()
                .min_by(|a, b| {
                    let d = |q: &Vector3<f64>| (q.x - p.x).powi(2) + (q.y - p.y).powi(2);
                    d(a).total_cmp(&d(b))
                })
                .expect("a vertex")
        };
        let merged = |pit_depth_frac: f64| {
            let config = PaperMergeConfig {
                pit_depth_frac,
                ..Default::default()
            };
            merge_one(config, &local, &pose, &k)
        };
        let (lifted, out) = merged(0.05);
        let (left, _) = merged(0.0);
        assert!(
            matches!(out, MergeOutcome::Merged { lifted_pits: 1, .. }),
            "{out:?}"
        );
        let funnel = world(&lifted, id(16, 16));
        let ground_z = surface_z(id(16, 16));
        let lowest = [(15, 16), (17, 16), (16, 15), (16, 17), (15, 15), (17, 17)]
            .map(|(r, c)| surface_z(id(r, c)))
            .into_iter()
            .fold(f64::INFINITY, f64::min);
        assert!((funnel.z - lowest).abs() < 1e-6, "{funnel:?} vs {lowest}");
        assert!(
            (funnel.z - ground_z).abs() < 1.0,
            "{funnel:?} vs {ground_z}"
        );
        let raw = world(&left, id(16, 16));
        assert!((raw.z - (ground_z - 20.0)).abs() < 1e-6, "{raw:?}");
        for (v, dz) in [(id(8, 8), 8.0), (id(24, 24), -1.0)] {
            let p = world(&lifted, v);
            assert!(
                (p.z - surface_z(v) - dz).abs() < 1e-6,
                "vertex {v}: {p:?} should stay {dz} m off the surface"
            );
        }
        assert_eq!(lifted.mesh().faces, left.mesh().faces);
        assert!(check_topology(&lifted.mesh()).is_valid());
        // The map's bounds are its vertices' now, not the funnel's depth before the lift.
        let lowest_z = |m: &PaperMerge| {
            m.mesh()
                .vertices
                .iter()
                .map(|v| v.z as f32)
                .fold(f32::INFINITY, f32::min)
        };
        let (lo, _) = lifted.bounds().expect("bounds");
        assert_eq!(lo[2], lowest_z(&lifted));
        assert_eq!(left.bounds().expect("bounds").0[2], lowest_z(&left));
        assert!(lo[2] > lowest_z(&left) + 10.0, "{lo:?}");
    }

    /// Pieces of the map that share no vertex (union-find over the faces), largest first:
    /// their face counts.
    fn pieces(m: &TriMesh) -> Vec<usize> {
        let mut sets = DisjointSets::new(m.vertices.len());
        for &[a, b, c] in &m.faces {
            sets.join(a, b);
            sets.join(a, c);
        }
        let mut count: HashMap<u32, usize> = HashMap::default();
        for f in &m.faces {
            *count.entry(sets.root(f[0])).or_default() += 1;
        }
        let mut sizes: Vec<usize> = count.into_values().collect();
        sizes.sort_unstable_by(|a, b| b.cmp(a));
        sizes
    }

    /// A second keyframe half over the map whose mesh has a 3 x 3 cell block (18 faces)
    /// cut loose at its far corner (a flap the stitch cannot reach): the block is not
    /// added, the rest is; with `island_max_local_frac` 0
    /// the block stays, one more piece. A first keyframe is never an island, nor is the
    /// bulk of a keyframe away from the map (a new strip).
    #[test]
    fn pieces_no_stitch_joins_to_the_map_are_left_out() {
        let k = Intrinsics::square(256, 256.0);
        let (a, b) = (camera(0.0, 0.0, 60.0, 0.0), camera(30.0, 0.0, 60.0, 0.0));
        let block = |v: u32| v / 32 <= 3 && v % 32 >= 28;
        let cut_loose = |pose: &Pose| {
            let mut m = local_grid(&k, pose, 32, 0.0, 0.0);
            m.faces
                .retain(|f| f.iter().all(|&v| block(v)) || f.iter().all(|&v| !block(v)));
            m
        };
        let merged = |island_max_local_frac: f64, second: &Pose| {
            let config = PaperMergeConfig {
                island_max_local_frac,
                ..Default::default()
            };
            let (mut m, first) = merge_one(config, &cut_loose(&a), &a, &k);
            let out = m.add(&Observation {
                mesh_camera_m: &cut_loose(second),
                world_from_camera: second,
                intrinsics: &k,
            });
            (m, first, out)
        };
        // Whether the map holds the second keyframe's block (a vertex where it put one).
        let holds_block = |m: &PaperMerge, pose: &Pose| {
            let local = cut_loose(pose);
            let map = m.mesh();
            (0..local.vertices.len() as u32)
                .filter(|&v| block(v))
                .all(|v| {
                    let p = pose.world_from_camera(&local.vertices[v as usize]);
                    map.vertices.iter().any(|q| (q - p).norm() < 1e-9)
                })
        };
        let dropped_faces = |o: &MergeOutcome| match o {
            MergeOutcome::Merged {
                dropped_island_faces,
                ..
            } => Some(*dropped_island_faces),
            _ => None,
        };
        let (dropped, first, out) = merged(0.1, &b);
        // The first keyframe keeps its block: there is no map to join it to yet.
        assert_eq!(dropped_faces(&first), Some(0), "{first:?}");
        // The block and any scrap the cut leaves go; a stitch joins the rest.
        assert!(dropped_faces(&out).is_some_and(|d| d >= 18), "{out:?}");
        assert!(
            matches!(out, MergeOutcome::Merged { stitched_faces: s, .. } if s > 0),
            "{out:?}"
        );
        assert!(!holds_block(&dropped, &b));
        assert!(check_topology(&dropped.mesh()).is_valid());
        let (kept, _, out) = merged(0.0, &b);
        assert_eq!(dropped_faces(&out), Some(0), "{out:?}");
        assert!(holds_block(&kept, &b));
        assert!(pieces(&kept.mesh()).contains(&18));
        // A keyframe 500 m away is a new strip: its main piece stays (it is most of its
        // faces); its block is an island.
        let far = camera(500.0, 0.0, 60.0, 0.0);
        let (m, _, out) = merged(0.1, &far);
        assert_eq!(dropped_faces(&out), Some(18), "{out:?}");
        let main = cut_loose(&far).faces.len() - 18;
        assert_eq!(pieces(&m.mesh()), [main, main, 18]);
    }

    /// Two square holes of a map that touch at one vertex (a pinch: two boundary edges
    /// leave it) come back as two loops of four, each in its edges' order, whichever edge
    /// the walk starts from; the outline comes back whole.
    #[test]
    fn boundary_loops_split_at_pinch_vertices() {
        // A 4 x 3 lattice of points (id = 4 * row + column, x = column, y = row) with the
        // squares (0, 0) and (1, 1) missing: holes 0 -> 4 -> 5 -> 1 and 5 -> 9 -> 10 -> 6
        // (clockwise from above, faces on their left), meeting at vertex 5.
        let xy = |v: u32| [(v % 4) as f64, (v / 4) as f64];
        let edges = [
            (0, 4),
            (4, 5),
            (5, 1),
            (1, 0),
            (5, 9),
            (9, 10),
            (10, 6),
            (6, 5),
        ];
        let loops = boundary_loops(edges.map(|(a, b)| (a, b, true)), xy);
        let mut rings: Vec<Vec<u32>> = loops.iter().map(|l| l.ring.clone()).collect();
        for r in &mut rings {
            // Start each at its smallest vertex, keeping its order.
            let i = (0..r.len())
                .min_by_key(|&i| r[i])
                .expect("a loop has vertices");
            r.rotate_left(i);
        }
        rings.sort();
        assert_eq!(rings, vec![vec![0, 4, 5, 1], vec![5, 9, 10, 6]]);
        assert!(loops.iter().all(|l| l.up.iter().all(|&u| u)));
    }

    /// Holes are told by winding: a clockwise square along faces that face up (+1) is a
    /// hole and a counter-clockwise one (an island's outline) is not; along faces that
    /// face down (-1) it is the other way round; a figure eight with one clockwise lobe
    /// is a hole although its net area is zero.
    #[test]
    fn loops_that_wind_against_their_faces_are_holes() {
        let ccw = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
        let cw: Vec<[f64; 2]> = ccw.iter().rev().copied().collect();
        assert!(winds_against(&cw, 1));
        assert!(!winds_against(&ccw, 1));
        assert!(winds_against(&ccw, -1));
        assert!(!winds_against(&cw, -1));
        // Lobe x 0..1 counter-clockwise, lobe x 1..2 clockwise, crossing at (1, 0.5).
        let eight = [[0.0, 0.0], [2.0, 1.0], [2.0, 0.0], [0.0, 1.0]];
        let twice_area: f64 = (0..4)
            .map(|i| eight[i][0] * eight[(i + 1) % 4][1] - eight[(i + 1) % 4][0] * eight[i][1])
            .sum();
        assert!(twice_area.abs() < 1e-12, "{twice_area}");
        assert!(winds_against(&eight, 1));
        assert!(winds_against(&eight, -1));
    }

    /// A loop that crosses itself from above (a square folded along a diagonal, like the
    /// rim of a hole beside a fin) is closed by the least-area patch: n - 2 faces, each
    /// against the loop's edges (every loop edge appears reversed exactly once), of the
    /// smaller of the two diagonals' areas; a diagonal the map already has is avoided, and
    /// with both diagonals taken there is no patch.
    #[test]
    fn a_self_crossing_loop_gets_the_least_area_patch() {
        // A skew bowtie from above, its corners at different heights.
        let points = [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(2.0, 2.0, 0.5),
            Vector3::new(2.0, 0.0, 0.0),
            Vector3::new(0.0, 2.0, 3.0),
        ];
        let ring = [10, 11, 12, 13];
        let xy: Vec<[f64; 2]> = points.iter().map(|p| [p.x, p.y]).collect();
        assert!(triangulate_hole(&ring, &xy).is_none());
        let patch = least_area_patch(&ring, &points, |_, _| false).expect("a patch");
        assert_eq!(patch.len(), 2);
        let area = |f: &[u32; 3]| {
            let [a, b, c] = f.map(|v| points[(v - 10) as usize]);
            0.5 * (b - a).cross(&(c - a)).norm()
        };
        let total: f64 = patch.iter().map(area).sum();
        let by = |d: [[u32; 3]; 2]| d.iter().map(area).sum::<f64>();
        let via_02 = by([[12, 11, 10], [13, 12, 10]]);
        let via_13 = by([[13, 11, 10], [13, 12, 11]]);
        assert!(
            (total - via_02.min(via_13)).abs() < 1e-12,
            "{total} {via_02} {via_13}"
        );
        let mut reversed: Vec<(u32, u32)> = patch
            .iter()
            .flat_map(|f| (0..3).map(move |e| (f[(e + 1) % 3], f[e])))
            .collect();
        reversed.sort_unstable();
        for i in 0..4 {
            let loop_edge = (ring[i], ring[(i + 1) % 4]);
            assert_eq!(
                reversed.iter().filter(|&&e| e == loop_edge).count(),
                1,
                "{patch:?}"
            );
        }
        // The map has the short diagonal already: the patch takes the other one.
        let has_02 = |a: u32, b: u32| edge_key(a, b) == [10, 12];
        let other = least_area_patch(&ring, &points, has_02).expect("a patch");
        assert!(
            other.iter().all(|f| !(f.contains(&10) && f.contains(&12))),
            "{other:?}"
        );
        let both = |a: u32, b: u32| edge_key(a, b) == [10, 12] || edge_key(a, b) == [11, 13];
        assert!(least_area_patch(&ring, &points, both).is_none());
    }

    #[test]
    fn holes_are_triangulated_inside_their_loop_or_not_at_all() {
        // A clockwise L-shaped loop (6 vertices): 4 triangles, all inside, all
        // counter-clockwise from above.
        let xy = [
            [0.0, 0.0],
            [0.0, 2.0],
            [1.0, 2.0],
            [1.0, 1.0],
            [2.0, 1.0],
            [2.0, 0.0],
        ];
        let ring: Vec<u32> = (10..16).collect();
        let faces = triangulate_hole(&ring, &xy).expect("a simple loop");
        assert_eq!(faces.len(), 4);
        let at = |v: u32| xy[(v - 10) as usize];
        let mut area = 0.0;
        for f in &faces {
            let twice = cross2(at(f[0]), at(f[1]), at(f[2]));
            assert!(twice > 0.0, "{f:?}");
            area += 0.5 * twice;
        }
        assert!((area - 3.0).abs() < 1e-12, "{area}");
        // A bowtie crosses itself: left open.
        let bowtie = [[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]];
        assert!(triangulate_hole(&[0, 1, 2, 3], &bowtie).is_none());
    }

    /// Flying the area again with independent noise: fusion brings the map closer to the
    /// true surface; the paper's merge (no fusion) leaves duplicates out.
    #[test]
    fn fusion_improves_the_map_on_repeated_flights() {
        let k = Intrinsics::square(256, 256.0);
        let poses = flight();
        let error = |m: &PaperMerge| {
            let mesh = m.mesh();
            mesh.vertices
                .iter()
                .map(|v| (v.z - height(v.x, v.y)).abs())
                .sum::<f64>()
                / mesh.vertices.len() as f64
        };
        let fly = |m: &mut PaperMerge, pass: usize| {
            for (i, pose) in poses.iter().enumerate() {
                let local = local_grid(&k, pose, 32, 1.0, (pass * 100 + i) as f64 * 0.7);
                m.add(&Observation {
                    mesh_camera_m: &local,
                    world_from_camera: pose,
                    intrinsics: &k,
                });
            }
        };
        let mut fused = PaperMerge::new(PaperMergeConfig::default());
        let mut paper = PaperMerge::new(PaperMergeConfig {
            fuse: false,
            ..Default::default()
        });
        fly(&mut fused, 0);
        fly(&mut paper, 0);
        let (first_fused, first_paper) = (error(&fused), error(&paper));
        for pass in 1..4 {
            fly(&mut fused, pass);
            fly(&mut paper, pass);
        }
        let (fused_after, paper_after) = (error(&fused), error(&paper));
        assert!(
            fused_after < 0.8 * first_fused,
            "fusion: {first_fused:.3} m -> {fused_after:.3} m"
        );
        assert!(fused_after < paper_after, "{fused_after} vs {paper_after}");
        // Without fusion, the duplicates change nothing.
        assert!((paper_after - first_paper).abs() < 0.05 * first_paper);
        assert!(check_topology(&fused.mesh()).is_valid());
    }

    /// Fusion mixes the class scores of re-observations into a vertex's scores with the
    /// same weights as its position: a map first seen as ground and then three times as
    /// vegetation leans to vegetation where the flights overlap, every vertex's scores
    /// stay a distribution; without fusion the first observer's scores stay.
    #[test]
    fn fusion_mixes_the_class_scores_of_re_observations() {
        let k = Intrinsics::square(256, 256.0);
        let poses = flight();
        let fly = |m: &mut PaperMerge, pass: usize, class: u8| {
            for (i, pose) in poses.iter().enumerate() {
                let mut local = local_grid(&k, pose, 32, 1.0, (pass * 100 + i) as f64 * 0.7);
                local.class_scores =
                    Some(vec![crate::semantics::one_hot(class); local.vertices.len()]);
                m.add(&Observation {
                    mesh_camera_m: &local,
                    world_from_camera: pose,
                    intrinsics: &k,
                });
            }
        };
        let (ground, vegetation) = (1u8, 2u8);
        let mut fused = PaperMerge::new(PaperMergeConfig::default());
        let mut paper = PaperMerge::new(PaperMergeConfig {
            fuse: false,
            ..Default::default()
        });
        for m in [&mut fused, &mut paper] {
            fly(m, 0, ground);
            for pass in 1..4 {
                fly(m, pass, vegetation);
            }
        }
        let scores = |m: &PaperMerge| m.mesh().class_scores.expect("scores");
        for s in scores(&fused) {
            let sum: f32 = s.iter().sum();
            assert!(
                (sum - 1.0).abs() < 1e-4 && s.iter().all(|&v| v >= 0.0),
                "{s:?}"
            );
        }
        let leaning = |m: &PaperMerge| {
            let s = scores(m);
            s.iter()
                .filter(|p| p[vegetation as usize] > p[ground as usize])
                .count() as f64
                / s.len() as f64
        };
        // Vertices first placed by pass 0 and seen again: most now lean to vegetation.
        let mixed = scores(&fused)
            .iter()
            .filter(|p| p[ground as usize] > 0.0 && p[vegetation as usize] > 0.0)
            .count();
        println!(
            "fused: {mixed} of {} vertices mix both, {:.2} lean to vegetation; without fusion {:.2}",
            scores(&fused).len(),
            leaning(&fused),
            leaning(&paper)
        );
        assert!(mixed > 0, "no vertex mixes the two observations");
        assert!(
            leaning(&fused) > 0.5,
            "only {:.2} of the fused map leans to the three later passes",
            leaning(&fused)
        );
        // Without fusion the first flight's vertices keep ground, unmixed.
        assert!(
            scores(&paper)
                .iter()
                .all(|p| *p == crate::semantics::one_hot(ground)
                    || *p == crate::semantics::one_hot(vegetation))
        );
        assert!(leaning(&paper) < leaning(&fused));
    }

    #[test]
    fn the_state_round_trips_exactly() {
        let k = Intrinsics::square(256, 256.0);
        let poses = flight();
        let mut a = PaperMerge::new(PaperMergeConfig::default());
        merge_flight(&mut a, &k, &poses[..9]);
        let mut b = PaperMerge::new(PaperMergeConfig::default());
        b.decode(&a.encode()).expect("decode");
        assert_eq!(a.encode(), b.encode());
        // Both continue identically.
        merge_flight(&mut a, &k, &poses[9..]);
        merge_flight(&mut b, &k, &poses[9..]);
        assert_eq!(a.encode(), b.encode());
        assert!(b.decode(&a.encode()[..100]).is_err());
    }
}
