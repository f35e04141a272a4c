//! Domain types of the streaming pipeline: keyframes and local meshes (no wire format here;
//! `terrainmesh-proto` converts).

use crate::{Image, Intrinsics, Pose, SparsePoint, TriMesh};

/// Identity of a keyframe: which map, which drone, the drone's own sequence number.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct KeyframeId {
    pub map_id: String,
    pub drone_id: String,
    pub drone_seq: u64,
}

/// The keyframe image as it travelled.
#[derive(Debug, Clone, PartialEq)]
pub enum ImageData {
    Png(Vec<u8>),
    Jpeg(Vec<u8>),
    /// Decoded 8-bit RGB.
    Rgb8(Image<u8>),
}

/// A drone keyframe (validated).
#[derive(Debug, Clone, PartialEq)]
pub struct Keyframe {
    pub id: KeyframeId,
    /// Capture time, nanoseconds since the Unix epoch.
    pub capture_time_ns: u64,
    pub intrinsics: Intrinsics,
    pub world_from_camera: Pose,
    pub image: ImageData,
    pub keypoints: Vec<SparsePoint>,
    /// Optional per-keypoint depth standard deviation, metres.
    pub sigma_m: Option<Vec<f64>>,
    /// The drone's boot id ("" when it sends none): keyframes of a new session never
    /// collide with an old session's `drone_seq`.
    pub drone_session: String,
    /// Where the ENU frame of `world_from_camera` sits on the globe (None: the map's frame).
    pub geodetic_origin: Option<crate::geodesy::GeodeticOrigin>,
}

/// Wall time of one pipeline stage.
#[derive(Debug, Clone, PartialEq)]
pub struct StageTiming {
    pub stage: String,
    pub duration_ms: f64,
}

/// A reconstructed keyframe mesh in its camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalMesh {
    pub id: KeyframeId,
    /// Per-map sequence number assigned by ingest.
    pub map_seq: u64,
    pub capture_time_ns: u64,
    pub world_from_camera: Pose,
    /// The keyframe's camera (the merge projects the map into its image).
    pub intrinsics: Intrinsics,
    /// Vertices per grid side (0 for meshes that are not grids).
    pub grid_n: u32,
    /// Camera-frame mesh, metres, faces wound away from the camera; optional per-vertex
    /// colours and class scores.
    pub mesh_camera_m: TriMesh,
    pub timings: Vec<StageTiming>,
    pub method: String,
    pub worker_id: String,
    /// The refinement model that moved the vertices (empty when none did).
    pub model_id: String,
    /// The 2D segmenter the class scores come from (empty when the mesh has none).
    pub segmenter_id: String,
    /// The keyframe's geodetic origin (None: the pose is in the map's frame).
    pub geodetic_origin: Option<crate::geodesy::GeodeticOrigin>,
}
