//! Pure geometry for terrainmesh.
//!
//! Everything in this crate is synchronous, deterministic and free of I/O frameworks
//! (no tokio, zenoh or prost): the camera model, the fixed-topology grid mesh, the
//! closed-form mesh initialization of the TerrainMesh paper (eq. 11-14), the SD-tri
//! baseline, a perspective-correct rasterizer, the Euclidean distance transform and
//! the evaluation metrics.
//!
//! Conventions (see `../shared/REFERENCE.md`):
//! - Camera frame: x right, y down, z forward, metres.
//! - Continuous pixel coordinates: `u = cx + fx * X / Z`; the centre of pixel
//!   (row r, col c) is at `(c + 0.5, r + 0.5)`.
//! - Poses are `world_from_camera`: `p_world = R * p_camera + t`.

pub mod camera;
pub mod cpd;
pub mod edt;
pub mod error;
pub mod export;
pub mod geodesy;
pub mod geotiff;
pub mod gltf;
pub mod grid;
pub mod guard;
pub mod image;
pub mod init;
pub mod keyframe;
pub mod keypoint_correction;
pub mod map_quality;
pub mod merge;
pub mod mesh;
pub mod mesh_check;
pub mod metrics;
pub mod raster;
pub mod reconstruct;
pub mod refine_input;
pub mod sdtri;
pub mod semantics;
pub mod tiles;

pub use camera::{Intrinsics, Pose};
pub use error::GeometryError;
pub use grid::GridMesh;
pub use image::{DepthImage, Image};
pub use init::InitSolver;
pub use mesh::TriMesh;

/// One sparse depth measurement: a tracked keypoint with its SLAM/VIO depth.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SparsePoint {
    /// Continuous pixel column coordinate (pixel centres at `c + 0.5`).
    pub u: f64,
    /// Continuous pixel row coordinate (pixel centres at `r + 0.5`).
    pub v: f64,
    /// Depth along the optical axis (camera z), metres.
    pub depth_m: f64,
}

impl SparsePoint {
    /// The point at the centre of pixel (`row`, `col`).
    pub fn at_pixel(row: usize, col: usize, depth_m: f64) -> Self {
        Self {
            u: col as f64 + 0.5,
            v: row as f64 + 0.5,
            depth_m,
        }
    }
}

/// The semantic classes of TerrainMesh (REFERENCE.md, Semantics).
pub mod classes {
    /// Number of classes including `UNKNOWN`.
    pub const COUNT: usize = 5;
    pub const UNKNOWN: u8 = 0;
    pub const GROUND: u8 = 1;
    pub const VEGETATION: u8 = 2;
    pub const BUILDING: u8 = 3;
    pub const ROAD: u8 = 4;
    /// Class names, indexed by class id.
    pub const NAMES: [&str; COUNT] = ["unknown", "ground", "vegetation", "building", "road"];
    /// Display colours, indexed by class id (the authors' palette).
    pub const COLORS: [[u8; 3]; COUNT] = [
        [0, 0, 0],
        [85, 107, 47],
        [0, 255, 0],
        [255, 165, 0],
        [201, 201, 201],
    ];
}
