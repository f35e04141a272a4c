//! The merger's HTTP API (axum):
//!
//! | route | answer |
//! |---|---|
//! | `GET /maps` | JSON list: id, version, keyframes, vertices, faces, bounds, pending, failed, strategy |
//! | `GET /maps/{map}/mesh.glb` | the merged map (GLB), encoded off the async runtime and outside the map lock, once per version for concurrent downloads (shared bytes, not kept between downloads); `ETag` from map id, incarnation and version, `If-None-Match` gives 304; unknown map 404 with a JSON error; a map too large for one GLB (4 GiB) 413 naming the tiled endpoint |
//! | `GET /maps/{map}/preview.png` | a 1024-pixel top-down picture of the merged map (north up) |
//! | `GET /maps/{map}/frames` | JSON list of applied keyframes: map_seq, drone, drone_seq, worker, method, refinement model id, what the merge did (`merge`: stacked, merged, duplicate or rejected; `duplicate`; `coverage`; `added_faces`), part sizes (stacking), or the failure |
//! | `GET /maps/{map}/frames/{seq}/mesh.glb` | one keyframe's world-frame local mesh (stacking maps only: the paper merge keeps one global mesh) |
//! | `GET /healthz` | `ok` (the process is alive) |
//! | `GET /readyz` | `ready`, or 503 with what is not (zenoh router, storage writes) |
//! | `GET /metrics` | Prometheus text |

use crate::Maps;
use crate::state::FrameOutcome;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde_json::json;
use std::sync::Arc;
use terrainmesh_geometry::gltf::parts_to_glb;
use terrainmesh_runtime::Metrics;
use terrainmesh_runtime::http::Readiness;

#[derive(Clone, Debug)]
pub struct AppState {
    pub maps: Maps,
    pub metrics: Metrics,
    pub readiness: Readiness,
    /// Maps whose GLB would be larger get 413.
    pub glb_limit_bytes: u64,
}

fn error(status: StatusCode, message: String) -> Response {
    (status, Json(json!({"error": message}))).into_response()
}

fn glb_response(bytes: impl IntoResponse, etag: Option<String>) -> Response {
    let mut h = HeaderMap::new();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("model/gltf-binary"),
    );
    if let Some(tag) = etag.and_then(|t| HeaderValue::from_str(&t).ok()) {
        h.insert(header::ETAG, tag);
    }
    (StatusCode::OK, h, bytes).into_response()
}

async fn list(State(s): State<AppState>) -> Response {
    let maps = s.maps.read().await;
    let list: Vec<_> = maps
        .values()
        .map(|m| {
            let progress = m.progress();
            let bounds = m
                .strategy
                .bounds()
                .map(|(lo, hi)| json!({"min_m": lo, "max_m": hi}));
            json!({
                "id": m.id,
                "version": m.version,
                "keyframes": m.keyframes(),
                "vertices": progress.vertices,
                "faces": progress.faces,
                "bounds": bounds,
                "pending": m.pending.len(),
                "failed": m.frames.len() - m.keyframes(),
                "incarnation": format!("{:016x}", m.incarnation),
                "next_seq": m.next_seq,
                "strategy": m.strategy.name(),
                "frame": "local ENU (x east, y north, z up), metres",
            })
        })
        .collect();
    Json(json!(list)).into_response()
}

/// `Arc<Vec<u8>>` as a response body without copying the cached bytes.
struct SharedBytes(Arc<Vec<u8>>);

impl AsRef<[u8]> for SharedBytes {
    fn as_ref(&self) -> &[u8] {
        &self.0
    }
}

async fn map_glb(
    State(s): State<AppState>,
    Path(map): Path<String>,
    headers: HeaderMap,
) -> Response {
    let (etag, version, snapshot) = {
        let maps = s.maps.read().await;
        let Some(m) = maps.get(&map) else {
            return error(StatusCode::NOT_FOUND, format!("no map `{map}`"));
        };
        let etag = m.etag();
        if headers
            .get(header::IF_NONE_MATCH)
            .and_then(|v| v.to_str().ok())
            == Some(etag.as_str())
        {
            return (StatusCode::NOT_MODIFIED, [(header::ETAG, etag)]).into_response();
        }
        if let Some(bytes) = m.cached_glb() {
            return glb_response(
                axum::body::Body::from(bytes::Bytes::from_owner(SharedBytes(bytes))),
                Some(etag),
            );
        }
        let size = m.glb_bytes_estimate();
        if size > s.glb_limit_bytes {
            return error(
                StatusCode::PAYLOAD_TOO_LARGE,
                format!(
                    "map `{map}` is about {} MiB, more than one GLB may hold here ({} MiB): \
                     download it by tiles from /maps/{map}/tileset.json",
                    size >> 20,
                    s.glb_limit_bytes >> 20
                ),
            );
        }
        // A snapshot is a copy of `Arc`s; the encoding runs without the lock.
        (etag, m.version, m.parts())
    };
    let name = map.clone();
    let encoded = tokio::task::spawn_blocking(move || {
        terrainmesh_geometry::gltf::parts_to_glb(&snapshot, &name)
    })
    .await
    .map_err(|e| e.to_string())
    .and_then(|r| r.map_err(|e| e.to_string()));
    match encoded {
        Ok(bytes) => {
            let bytes = Arc::new(bytes);
            if let Some(m) = s.maps.read().await.get(&map) {
                m.cache_glb(version, &bytes);
            }
            glb_response(
                axum::body::Body::from(bytes::Bytes::from_owner(SharedBytes(bytes))),
                Some(etag),
            )
        }
        Err(e) => error(
            StatusCode::NOT_FOUND,
            format!("map `{map}` has no mesh yet: {e}"),
        ),
    }
}

async fn frame_glb(State(s): State<AppState>, Path((map, seq)): Path<(String, u64)>) -> Response {
    let maps = s.maps.read().await;
    let Some(m) = maps.get(&map) else {
        return error(StatusCode::NOT_FOUND, format!("no map `{map}`"));
    };
    match m.frames.get(&seq) {
        Some(crate::state::Applied::Mesh(f)) => match &f.part {
            Some(part) => match parts_to_glb(std::slice::from_ref(part), &format!("{map}-{seq}")) {
                Ok(b) => glb_response(b, None),
                Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
            },
            None => error(
                StatusCode::NOT_FOUND,
                format!(
                    "keyframe {seq} of `{map}` was {} into the map's one mesh ({} merge): no separate mesh is kept",
                    f.outcome.name(),
                    m.strategy.name()
                ),
            ),
        },
        Some(crate::state::Applied::Failed { reason }) => error(
            StatusCode::NOT_FOUND,
            format!("keyframe {seq} of `{map}` failed: {reason}"),
        ),
        None => error(
            StatusCode::NOT_FOUND,
            format!("map `{map}` has no keyframe {seq} (yet)"),
        ),
    }
}

async fn frames(State(s): State<AppState>, Path(map): Path<String>) -> Response {
    let maps = s.maps.read().await;
    let Some(m) = maps.get(&map) else {
        return error(StatusCode::NOT_FOUND, format!("no map `{map}`"));
    };
    let list: Vec<_> = m
        .frames
        .iter()
        .map(|(seq, f)| match f {
            crate::state::Applied::Mesh(r) => {
                let (coverage, added_faces, rejected) = match &r.outcome {
                    FrameOutcome::Stacked => (None, r.part.as_ref().map(|p| p.faces.len() as u32), None),
                    FrameOutcome::Merged { coverage, added_faces } => (Some(*coverage), Some(*added_faces), None),
                    FrameOutcome::Duplicate { coverage } => (Some(*coverage), Some(0), None),
                    FrameOutcome::Rejected { reason } => (None, Some(0), Some(reason.clone())),
                };
                json!({
                    "map_seq": seq, "drone_id": r.drone_id, "drone_seq": r.drone_seq, "worker_id": r.worker_id,
                    "method": r.method, "model_id": r.model_id,
                    "merge": r.outcome.name(),
                    "duplicate": matches!(r.outcome, FrameOutcome::Duplicate { .. }),
                    "coverage": coverage, "added_faces": added_faces, "rejected": rejected,
                    "vertices": r.part.as_ref().map_or(0, |p| p.positions_m.len()),
                    "faces": r.part.as_ref().map_or(0, |p| p.faces.len()),
                })
            }
            crate::state::Applied::Failed { reason } => json!({"map_seq": seq, "failed": reason}),
        })
        .collect();
    Json(json!(list)).into_response()
}

/// A top-down picture of the merged map: a virtual nadir camera far above the map's
/// centre (nearly orthographic), image `size` pixels on the longer side.
pub fn preview_png(mesh: &terrainmesh_geometry::TriMesh, size: u32) -> Result<Vec<u8>, String> {
    use nalgebra::{Matrix3, Vector3};
    let (lo, hi) = mesh.bounds().ok_or("the map is empty")?;
    let span = (hi.x - lo.x).max(hi.y - lo.y).max(1.0);
    let altitude = 20.0 * span;
    let f = size as f64 * altitude / (span * 1.05);
    let k = terrainmesh_geometry::Intrinsics::square(size, f);
    let centre = Vector3::new((lo.x + hi.x) / 2.0, (lo.y + hi.y) / 2.0, hi.z + altitude);
    // Image up = north: camera x = east, y = south, z = down.
    let pose = terrainmesh_geometry::Pose::from_axes(
        centre,
        Matrix3::from_columns(&[Vector3::x(), -Vector3::y(), -Vector3::z()]),
    );
    let rot = pose.camera_from_world_matrix();
    let cam: Vec<_> = mesh
        .vertices
        .iter()
        .map(|p| rot * (p - pose.translation_m))
        .collect();
    let mut raster = terrainmesh_geometry::raster::Raster::new(size, size);
    terrainmesh_geometry::raster::rasterize_into(&k, &cam, &mesh.faces, &mut raster);
    let gray = vec![[160u8, 160, 160]; mesh.vertices.len()];
    let colors = mesh.colors.as_deref().unwrap_or(&gray);
    let img = raster.color_image(&mesh.faces, colors, [255, 255, 255]);
    terrainmesh_proto::codec::encode_png(&img).map_err(|e| e.to_string())
}

async fn preview(State(s): State<AppState>, Path(map): Path<String>) -> Response {
    let snapshot = {
        let maps = s.maps.read().await;
        let Some(m) = maps.get(&map) else {
            return error(StatusCode::NOT_FOUND, format!("no map `{map}`"));
        };
        m.parts()
    };
    let png = tokio::task::spawn_blocking(move || {
        preview_png(&terrainmesh_geometry::merge::concat_parts(&snapshot), 1024)
    })
    .await
    .map_err(|e| e.to_string())
    .and_then(|r| r);
    match png {
        Ok(png) => ([(header::CONTENT_TYPE, "image/png")], png).into_response(),
        Err(e) => error(StatusCode::NOT_FOUND, format!("map `{map}`: {e}")),
    }
}

pub fn router(state: AppState) -> Router {
    let service =
        terrainmesh_runtime::http::service_routes(state.metrics.clone(), state.readiness.clone());
    Router::new()
        .route("/maps", get(list))
        .route("/maps/{map}/mesh.glb", get(map_glb))
        .route("/maps/{map}/frames", get(frames))
        .route("/maps/{map}/preview.png", get(preview))
        .route("/maps/{map}/frames/{seq}/mesh.glb", get(frame_glb))
        .with_state(state)
        .merge(service)
}
