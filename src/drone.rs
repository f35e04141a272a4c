//! The drone side: publishing keyframes to ingest and reading its answers.

use anyhow::{Context, Result, anyhow};
use std::time::Duration;
use terrainmesh_dataset::layout::Sequence;
use terrainmesh_geometry::keyframe::{ImageData, Keyframe, KeyframeId};
use terrainmesh_proto::codec::{self, WireError};
use terrainmesh_proto::keys;

/// A drone's connection to terrainmesh.
#[derive(Debug, Clone)]
pub struct Drone {
    pub session: zenoh::Session,
    pub map_id: String,
    pub drone_id: String,
    pub timeout: Duration,
}

impl Drone {
    pub fn new(session: zenoh::Session, map_id: &str, drone_id: &str) -> Self {
        Self {
            session,
            map_id: map_id.into(),
            drone_id: drone_id.into(),
            timeout: Duration::from_secs(10),
        }
    }

    /// Sends raw payload bytes on this drone's keyframe key; returns ingest's verdict.
    pub async fn send_bytes(&self, payload: Vec<u8>) -> Result<Result<u64, WireError>> {
        let replies = self
            .session
            .get(keys::keyframe(&self.map_id, &self.drone_id))
            .payload(payload)
            .timeout(self.timeout)
            .await
            .map_err(|e| anyhow!("query: {e}"))?;
        let reply = replies
            .recv_async()
            .await
            .map_err(|_| anyhow!("no answer from ingest within {:?}", self.timeout))?;
        let sample = reply.result().map_err(|e| {
            anyhow!(
                "ingest error: {}",
                String::from_utf8_lossy(&e.payload().to_bytes())
            )
        })?;
        Ok(codec::decode_keyframe_reply(&sample.payload().to_bytes())?)
    }

    /// Sends one keyframe.
    pub async fn send(&self, kf: &Keyframe) -> Result<Result<u64, WireError>> {
        self.send_bytes(codec::encode_keyframe(kf)).await
    }
}

/// Keyframe `i` of a sequence as a drone would send it (PNG image, `points` keypoints).
pub fn keyframe_from_sequence(
    seq: &Sequence,
    i: usize,
    points: usize,
    map_id: &str,
    drone_id: &str,
) -> Result<Keyframe> {
    let rgb = seq.rgb(i)?;
    let sparse = seq
        .sparse(i, points)
        .with_context(|| format!("frame {} has no Pcds_{points}", seq.frames[i].name))?;
    Ok(Keyframe {
        id: KeyframeId {
            map_id: map_id.into(),
            drone_id: drone_id.into(),
            drone_seq: i as u64,
        },
        capture_time_ns: i as u64 * 1_000_000_000,
        intrinsics: seq.intrinsics,
        world_from_camera: seq.frames[i].world_from_camera,
        image: ImageData::Png(codec::encode_png(&rgb)?),
        keypoints: terrainmesh_dataset::io::sparse_points(&sparse),
        sigma_m: None,
    })
}

/// Keyframe from a rendered frame (the demo's on-the-fly flights).
pub fn keyframe_from_frame(
    frame: &terrainmesh_dataset::layout::FrameData,
    k: terrainmesh_geometry::Intrinsics,
    drone_seq: u64,
    map_id: &str,
    drone_id: &str,
) -> Result<Keyframe> {
    let sparse = frame
        .sparse
        .first()
        .map(|(_, s)| s)
        .ok_or_else(|| anyhow!("frame without sparse depth"))?;
    Ok(Keyframe {
        id: KeyframeId {
            map_id: map_id.into(),
            drone_id: drone_id.into(),
            drone_seq,
        },
        capture_time_ns: drone_seq * 1_000_000_000,
        intrinsics: k,
        world_from_camera: frame.world_from_camera,
        image: ImageData::Png(codec::encode_png(&frame.rgb)?),
        keypoints: terrainmesh_dataset::io::sparse_points(sparse),
        sigma_m: None,
    })
}

/// A keyframe for running the pipeline in this process (`eval`, tests): decoded RGB,
/// identity pose, placeholder ids.
pub fn local_keyframe(
    intrinsics: terrainmesh_geometry::Intrinsics,
    rgb: terrainmesh_geometry::Image<u8>,
    keypoints: Vec<terrainmesh_geometry::SparsePoint>,
    sigma_m: Option<Vec<f64>>,
) -> Keyframe {
    Keyframe {
        id: KeyframeId {
            map_id: "local".into(),
            drone_id: "local".into(),
            drone_seq: 0,
        },
        capture_time_ns: 0,
        intrinsics,
        world_from_camera: terrainmesh_geometry::Pose::identity(),
        image: ImageData::Rgb8(rgb),
        keypoints,
        sigma_m,
    }
}
