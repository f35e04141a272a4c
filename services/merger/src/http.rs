//! The merger's HTTP API (axum):
//!
//! | route | answer |
//! |---|---|
//! | `GET /maps` | JSON list: id, version, keyframes, vertices, faces, bounds, pending, failed, strategy |
//! | `GET /maps/{map}/mesh.glb[?color=rgb\|semantic\|elevation]` | the merged map (GLB; `COLOR_0` shows the image colours (default), the class colours or an elevation ramp; with class scores on every vertex, `_FEATURE_ID_0` + `EXT_mesh_features` class ids and the `EXT_structural_metadata` class table), encoded off the async runtime and outside the map lock, once per version and colour for concurrent downloads (shared bytes, not kept between downloads); `ETag` from map id, incarnation, version and colour (rgb: without it), `If-None-Match` gives 304; unknown map 404 with a JSON error; an unknown colour 400; `semantic` on a map with keyframes without class scores 409; a map too large for one GLB (4 GiB) 413 naming the tiled endpoint |
//! | `GET /maps/{map}/preview.png[?color=rgb\|semantic\|elevation]` | a 1024-pixel top-down picture of the merged map (north up), in image, class or elevation colours |
//! | `GET /maps/{map}/dsm.tif[?crs=utm\|EPSG\|local&cell_m=M]` | the map's upper surface as a cloud-optimized float32 GeoTIFF in the UTM zone of its origin (default), a projected EPSG CRS in metres or its local frame ([`terrainmesh_geometry::export`], [`terrainmesh_geometry::geotiff`]); WGS84 ellipsoidal heights; named `{map}-v{version}-dsm-{crs}.tif`; a CRS it cannot give or a bad cell size 400 |
//! | `GET /maps/{map}/mesh.obj`, `GET /maps/{map}/mesh.ply`, `GET /maps/{map}/points.laz` (`?crs=` as for the DSM) | the mesh in that CRS: OBJ with vertex colours, binary PLY with double coordinates, colours and classes; its vertices as LAZ (LAS 1.4 point format 7 with the CRS's WKT; ASPRS classes); named `{map}-v{version}-{crs}.obj` / `.ply` / `.laz`; 413 above the GLB limit |
//! | `GET /maps/{map}/frames` | JSON list of applied keyframes: map_seq, drone, drone_seq, worker, method, refinement model id, segmenter id, what the merge did (`merge`: stacked, merged, duplicate or rejected; `duplicate`; `coverage`; `added_faces`), part sizes (stacking), or the failure |
//! | `GET /maps/{map}/frames/{seq}/mesh.glb` | one keyframe's world-frame local mesh (stacking maps only: the paper merge keeps one global mesh) |
//! | `GET /maps/{map}` | one map's summary (as in `/maps`), with its geodetic origin, `ecef_from_enu` and geographic bounds when georeferenced, and `class_area_m2` (surface area per class, each face counted for the class of its vertices' mean scores; `null` unless every keyframe has class scores) |
//! | `DELETE /maps/{map}` | removes the map for good (the merger's loop, one store transaction, a tombstone); ingest forgets and refuses it (admin tokens) |
//! | `POST /maps/{map}/finish`, `POST /maps/{map}/reopen` | finished maps are refused by ingest until reopened (stored; admin tokens) |
//! | `GET /maps/{map}/events` | server-sent events: `map` events with the summary, on every change (at most 5 a second) and every 2 s |
//! | `GET /maps/{map}/tileset.json` | 3D Tiles 1.1 tileset of the map (quadtree, levels of detail, ENU-to-ECEF root transform when georeferenced); `ETag` as the GLB's |
//! | `GET /maps/{map}/tiles/{level}/{x}/{y}.glb` | one tile's GLB (the tileset names them with `?v=` its content hash) |
//! | `GET /`, `GET /maps/{map}/view`, `GET /static/*` | the map list and the live viewer (three.js, vendored) |
//! | `GET /healthz` | `ok` (the process is alive) |
//! | `GET /readyz` | `ready`, or 503 with what is not (zenoh router, storage writes) |
//! | `GET /metrics` | Prometheus text |

use crate::Maps;
use crate::state::FrameOutcome;
use axum::extract::{FromRequestParts, Path, Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde_json::json;
use std::sync::Arc;
use terrainmesh_geometry::gltf::{GlbColor, parts_to_glb};
use terrainmesh_geometry::tiles::{TileKey, TileParams, TileTree};
use terrainmesh_runtime::http::Readiness;
use terrainmesh_runtime::{Metrics, Shutdown};
use tokio::sync::watch;

#[derive(Clone, Debug)]
pub struct AppState {
    pub maps: Maps,
    pub metrics: Metrics,
    pub readiness: Readiness,
    /// Maps whose GLB would be larger get 413.
    pub glb_limit_bytes: u64,
    /// Bumped by the merger after every change of any map (event streams wait on it).
    pub changes: watch::Receiver<u64>,
    /// Ends the event streams, so a graceful shutdown does not wait for viewers.
    pub shutdown: Shutdown,
    pub tiles: TileParams,
    /// `Access-Control-Allow-Origin` on every answer (a browser viewer served elsewhere,
    /// e.g. CesiumJS); none by default.
    pub cors_allow_origin: Option<HeaderValue>,
    /// Ingest's latest queues and when they arrived (`None` until ingest is heard).
    pub ingest: IngestSeen,
    /// Bearer tokens required for map data ([`crate::auth`]); none: open.
    pub tokens: Option<crate::auth::HttpTokens>,
    /// Serve `/metrics` here (false: the merger serves it on its own metrics address).
    pub metrics_here: bool,
    /// Deleted maps (their ids are retired), kept by the merger's loop.
    pub deleted: crate::Deleted,
    /// Deletions, finishes and reopens go to the merger's loop, which owns the store.
    pub requests: tokio::sync::mpsc::Sender<crate::MapRequest>,
    /// A map with no keyframe for this long is `idle`.
    pub map_idle_after: std::time::Duration,
}

/// Ingest's latest `IngestStatus` and its arrival time, written by the merger's loop.
pub type IngestSeen =
    Arc<std::sync::Mutex<Option<(terrainmesh_proto::codec::IngestQueues, std::time::Instant)>>>;

/// Older than this, ingest's status is reported as stale (it publishes twice a second).
const INGEST_STALE_S: f64 = 3.0;

/// Ingest's queues as a map's summary shows them: totals, this map's share, and the age of
/// the status (`null` when ingest has never been heard).
fn ingest_json(seen: &IngestSeen, map: &str) -> serde_json::Value {
    // A short section that cannot leave the value half-written: a poisoned lock is safe.
    let guard = seen.lock().unwrap_or_else(|p| p.into_inner());
    let Some((q, at)) = guard.as_ref() else {
        return serde_json::Value::Null;
    };
    let age_s = at.elapsed().as_secs_f64();
    let mine = q.maps.iter().find(|m| m.map_id == map);
    json!({
        "queued": q.queued,
        "in_flight": q.in_flight,
        "retained": q.retained,
        "workers_live": q.workers_live,
        "queue_capacity": q.queue_capacity,
        "retained_capacity": q.retained_capacity,
        "map": {
            "queued": mine.map_or(0, |m| m.queued),
            "in_flight": mine.map_or(0, |m| m.in_flight),
            "awaiting_merge": mine.map_or(0, |m| m.awaiting_merge),
        },
        "age_s": age_s,
        "stale": age_s > INGEST_STALE_S,
    })
}

fn error(status: StatusCode, message: String) -> Response {
    (status, Json(json!({"error": message}))).into_response()
}

/// An axum extractor whose rejection (a path segment that is not a number, a bad query
/// string, ...) is answered as every other error here: JSON with a reason.
macro_rules! json_rejecting {
    ($(#[$doc:meta])* $name:ident wraps $inner:ident) => {
        $(#[$doc])*
        #[derive(Debug)]
        pub struct $name<T>(pub T);

        impl<S, T> FromRequestParts<S> for $name<T>
        where
            T: serde::de::DeserializeOwned + Send,
            S: Send + Sync,
        {
            type Rejection = Response;

            async fn from_request_parts(
                parts: &mut axum::http::request::Parts,
                state: &S,
            ) -> Result<Self, Self::Rejection> {
                match $inner::<T>::from_request_parts(parts, state).await {
                    Ok($inner(v)) => Ok(Self(v)),
                    Err(e) => Err(error(e.status(), e.body_text())),
                }
            }
        }
    };
}

json_rejecting!(
    /// axum's `Path`, rejections as JSON.
    JsonPath wraps Path
);
json_rejecting!(
    /// axum's `Query`, rejections as JSON.
    JsonQuery wraps Query
);

/// Whether `If-None-Match` says the client holds `etag` (RFC 9110 13.1.2: `*` matches any
/// current representation; a list matches if any member does; weak comparison, so
/// `W/"x"` matches `"x"`).
pub fn none_match(headers: &HeaderMap, etag: &str) -> bool {
    let opaque = |t: &str| t.trim().trim_start_matches("W/").to_owned();
    let ours = opaque(etag);
    headers
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|t| t.trim() == "*" || opaque(t) == ours)
}

async fn no_route(uri: axum::http::Uri) -> Response {
    error(
        StatusCode::NOT_FOUND,
        format!(
            "no such resource `{}` (see GET / and GET /maps)",
            uri.path()
        ),
    )
}

async fn read_only() -> Response {
    error(
        StatusCode::METHOD_NOT_ALLOWED,
        "GET (and HEAD) only here; DELETE /maps/{map} removes a map, POST /maps/{map}/finish and /reopen close and reopen it".to_owned(),
    )
}

fn glb_response(bytes: impl IntoResponse, etag: Option<String>) -> Response {
    glb_response_named(bytes, etag, None)
}

/// A GLB answer; `name` becomes its `Content-Disposition` file name.
fn glb_response_named(
    bytes: impl IntoResponse,
    etag: Option<String>,
    name: Option<String>,
) -> Response {
    let mut h = HeaderMap::new();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("model/gltf-binary"),
    );
    if let Some(name) = name {
        h.insert(header::CONTENT_DISPOSITION, attachment(&name));
    }
    if let Some(tag) = etag.and_then(|t| HeaderValue::from_str(&t).ok()) {
        h.insert(header::ETAG, tag);
    }
    (StatusCode::OK, h, bytes).into_response()
}

/// What `/maps`, `/maps/{map}` and the event stream say of a map.
fn summary(m: &crate::state::MapState, idle_after: std::time::Duration) -> serde_json::Value {
    let progress = m.progress();
    let bounds = m.strategy.bounds();
    let (state, age_s) = m.activity(idle_after);
    let mut j = json!({
        "id": m.id,
        "state": state,
        "last_keyframe_age_s": age_s,
        "finished_at_unix_s": m.finished_at,
        "version": m.version,
        "keyframes": m.keyframes(),
        "vertices": progress.vertices,
        "faces": progress.faces,
        "bounds": bounds.map(|(lo, hi)| json!({"min_m": lo, "max_m": hi})),
        "pending": m.pending.len(),
        "failed": m.frames.len() - m.keyframes(),
        "incarnation": format!("{:016x}", m.incarnation),
        "next_seq": m.next_seq,
        "strategy": m.strategy.name(),
        "frame": "local ENU (x east, y north, z up), metres",
        "geodetic_origin": m.origin.map(|o| json!({
            "latitude_deg": o.latitude_deg, "longitude_deg": o.longitude_deg, "height_m": o.height_m,
        })),
        "reframed_keyframes": m.reframed,
    });
    if let Some(o) = &m.origin {
        j["ecef_from_enu"] = json!(terrainmesh_geometry::geodesy::column_major(
            &o.ecef_from_enu()
        ));
        if let Some((lo, hi)) = bounds {
            // The corners of the map's x-y extent at its lowest height, on the globe.
            let (lo, hi) = (lo.map(f64::from), hi.map(f64::from));
            let corners: Vec<_> = [
                (lo[0], lo[1]),
                (hi[0], lo[1]),
                (hi[0], hi[1]),
                (lo[0], hi[1]),
            ]
            .iter()
            .map(|&(x, y)| o.enu_to_geodetic(&nalgebra::Vector3::new(x, y, lo[2])))
            .collect();
            j["bounds_geodetic"] = json!(corners);
        }
    }
    j
}

async fn list(
    State(s): State<AppState>,
    access: Option<axum::Extension<crate::auth::Access>>,
) -> Response {
    let maps = s.maps.read().await;
    let list: Vec<_> = maps
        .values()
        .filter(|m| access.as_ref().is_none_or(|a| a.allows(&m.id)))
        .map(|m| summary(m, s.map_idle_after))
        .collect();
    Json(json!(list)).into_response()
}

/// `DELETE /maps/{map}` (with tokens: an admin token, [`crate::auth`]): the merger's loop
/// removes the map from memory and from its store in one transaction and retires the id;
/// ingest hears it and forgets the map's keyframes. 200 with what was removed; 404 for a
/// map that does not exist or is already deleted; 500 when the store could not record it
/// (nothing was removed).
async fn delete_map(State(s): State<AppState>, JsonPath(map): JsonPath<String>) -> Response {
    map_request(&s, map, crate::MapAction::Delete).await
}

/// `POST /maps/{map}/finish` (admin): the map is finished (stored); ingest refuses its
/// keyframes (`MAP_FINISHED`) from its next update on. Keyframes accepted before still go
/// into the map.
async fn finish_map(State(s): State<AppState>, JsonPath(map): JsonPath<String>) -> Response {
    map_request(&s, map, crate::MapAction::Finish).await
}

/// `POST /maps/{map}/reopen` (admin): a finished map takes keyframes again.
async fn reopen_map(State(s): State<AppState>, JsonPath(map): JsonPath<String>) -> Response {
    map_request(&s, map, crate::MapAction::Reopen).await
}

/// Hands `action` to the merger's loop and says how it went.
async fn map_request(s: &AppState, map: String, action: crate::MapAction) -> Response {
    let (reply, answer) = tokio::sync::oneshot::channel();
    let asked = s
        .requests
        .send(crate::MapRequest {
            map: map.clone(),
            action,
            reply,
        })
        .await;
    if asked.is_err() {
        return error(
            StatusCode::SERVICE_UNAVAILABLE,
            "the merger is stopping: try again".to_owned(),
        );
    }
    let done = match action {
        crate::MapAction::Delete => "deleted",
        crate::MapAction::Finish => "finished",
        crate::MapAction::Reopen => "reopened",
    };
    match tokio::time::timeout(std::time::Duration::from_secs(60), answer).await {
        Ok(Ok(Ok(d))) => (
            StatusCode::OK,
            Json(json!({
                done: map,
                "keyframes": d.keyframes,
                "version": d.version,
            })),
        )
            .into_response(),
        Ok(Ok(Err(crate::MapRequestError::NotFound))) => {
            error(StatusCode::NOT_FOUND, format!("no map `{map}`"))
        }
        Ok(Ok(Err(crate::MapRequestError::AlreadyDeleted))) => error(
            StatusCode::NOT_FOUND,
            format!("map `{map}` was deleted already"),
        ),
        Ok(Ok(Err(crate::MapRequestError::Storage(e)))) => error(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("map `{map}` could not be {done} (storing it failed; nothing changed): {e}"),
        ),
        Ok(Err(_)) | Err(_) => error(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("the merger did not answer (map `{map}` {done}?): ask again"),
        ),
    }
}

/// 404 for a map that is not there, saying so when it was deleted.
async fn no_map(s: &AppState, map: &str) -> Response {
    if s.deleted.read().await.contains(map) {
        error(StatusCode::NOT_FOUND, format!("map `{map}` was deleted"))
    } else {
        error(StatusCode::NOT_FOUND, format!("no map `{map}`"))
    }
}

async fn map_summary(State(s): State<AppState>, JsonPath(map): JsonPath<String>) -> Response {
    let (mut j, areas, version, snapshot) = match s.maps.read().await.get(&map) {
        Some(m) => {
            let mut j = summary(m, s.map_idle_after);
            j["ingest"] = ingest_json(&s.ingest, &map);
            let areas = m.cached_areas();
            let snapshot = areas.is_none().then(|| m.parts());
            (j, areas, m.version, snapshot)
        }
        None => return no_map(&s, &map).await,
    };
    // Computed once per version, off the async runtime and outside the map lock.
    let areas = match (areas, snapshot) {
        (Some(a), _) => a,
        (None, Some(parts)) => {
            match tokio::task::spawn_blocking(move || crate::state::AreaStats {
                class_m2: terrainmesh_geometry::semantics::class_areas_m2(&parts),
                covered_m2: terrainmesh_geometry::map_quality::covered_area_m2(
                    &terrainmesh_geometry::merge::concat_parts(&parts),
                    crate::state::COVERED_AREA_CELL_M,
                ),
            })
            .await
            {
                Ok(a) => {
                    if let Some(m) = s.maps.read().await.get(&map) {
                        m.cache_areas(version, a);
                    }
                    a
                }
                Err(e) => {
                    return error(
                        StatusCode::INTERNAL_SERVER_ERROR,
                        format!("the map's areas: {e}"),
                    );
                }
            }
        }
        (None, None) => crate::state::AreaStats {
            class_m2: None,
            covered_m2: None,
        },
    };
    j["covered_area_m2"] = json!(areas.covered_m2.map(|(a, _)| a));
    j["covered_area_cell_m"] = json!(areas.covered_m2.map(|(_, c)| c));
    j["class_area_m2"] = match areas.class_m2 {
        Some(a) => json!(
            terrainmesh_geometry::classes::NAMES
                .iter()
                .zip(a)
                .map(|(n, v)| (n.to_string(), json!(v)))
                .collect::<serde_json::Map<_, _>>()
        ),
        None => serde_json::Value::Null,
    };
    Json(j).into_response()
}

/// Server-sent `map` events with the map's summary: one at once, then after changes (at
/// most every 200 ms) and every 2 s; the stream ends at shutdown.
async fn events(State(s): State<AppState>, JsonPath(map): JsonPath<String>) -> Response {
    if !s.maps.read().await.contains_key(&map) {
        return error(StatusCode::NOT_FOUND, format!("no map `{map}`"));
    }
    struct Stream {
        s: AppState,
        map: String,
        first: bool,
        ended: bool,
    }
    let stream = futures_util::stream::unfold(
        Stream {
            s,
            map,
            first: true,
            ended: false,
        },
        |mut st| async move {
            if st.ended {
                return None;
            }
            if !st.first {
                let mut shutdown = st.s.shutdown.clone();
                tokio::select! {
                    _ = shutdown.wait() => return None,
                    _ = st.s.changes.changed() => {
                        tokio::time::sleep(std::time::Duration::from_millis(200)).await;
                        st.s.changes.mark_unchanged();
                    }
                    _ = tokio::time::sleep(std::time::Duration::from_secs(2)) => {}
                }
            }
            st.first = false;
            let data = st.s.maps.read().await.get(&st.map).map(|m| {
                let mut j = summary(m, st.s.map_idle_after);
                j["ingest"] = ingest_json(&st.s.ingest, &st.map);
                j.to_string()
            });
            let event = match data {
                Some(data) => Event::default().event("map").data(data),
                // Deleted (or gone): say so once and end the stream.
                None => {
                    st.ended = true;
                    Event::default()
                        .event("deleted")
                        .data(json!({ "deleted": st.map }).to_string())
                }
            };
            Some((Ok::<_, std::convert::Infallible>(event), st))
        },
    );
    Sse::new(stream)
        .keep_alive(KeepAlive::default())
        .into_response()
}

/// The tile tree to serve and the ETag of its version: the kept one when it is current or
/// young enough ([`crate::state::CachedTiles::usable`]) or while another request builds a
/// newer one; otherwise built now, off the async runtime, one build per map at a time.
async fn tile_tree(
    s: &AppState,
    map: &str,
) -> Result<
    (
        Arc<TileTree>,
        String,
        Option<terrainmesh_geometry::geodesy::GeodeticOrigin>,
    ),
    Response,
> {
    let not_found = || error(StatusCode::NOT_FOUND, format!("no map `{map}`"));
    let build_lock = {
        let maps = s.maps.read().await;
        let m = maps.get(map).ok_or_else(not_found)?;
        match m.cached_tiles() {
            Some(c) if c.usable => return Ok((c.tree, m.etag_at(c.version), m.origin)),
            Some(c) if m.tiles_build.try_lock().is_err() => {
                return Ok((c.tree, m.etag_at(c.version), m.origin));
            }
            _ => m.tiles_build.clone(),
        }
    };
    let _building = build_lock.lock().await;
    // Another request may have built it meanwhile.
    let (version, etag, origin, snapshot) = {
        let maps = s.maps.read().await;
        let m = maps.get(map).ok_or_else(not_found)?;
        if let Some(c) = m.cached_tiles().filter(|c| c.usable) {
            return Ok((c.tree, m.etag_at(c.version), m.origin));
        }
        (m.version, m.etag(), m.origin, m.parts())
    };
    let params = s.tiles;
    let started = std::time::Instant::now();
    let tree = tokio::task::spawn_blocking(move || {
        Arc::new(TileTree::build(
            &terrainmesh_geometry::merge::concat_parts(&snapshot),
            &params,
        ))
    })
    .await
    .map_err(|e| error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
    if let Some(m) = s.maps.read().await.get(map) {
        m.cache_tiles(version, &tree, started.elapsed());
    }
    Ok((tree, etag, origin))
}

async fn tileset(
    State(s): State<AppState>,
    JsonPath(map): JsonPath<String>,
    headers: HeaderMap,
) -> Response {
    let (tree, etag, origin) = match tile_tree(&s, &map).await {
        Ok(t) => t,
        Err(r) => return r,
    };
    if none_match(&headers, &etag) {
        return (StatusCode::NOT_MODIFIED, [(header::ETAG, etag)]).into_response();
    }
    let uri = |t: &terrainmesh_geometry::tiles::Tile| {
        format!(
            "tiles/{}/{}/{}.glb?v={:016x}",
            t.key.level, t.key.x, t.key.y, t.content_hash
        )
    };
    match tree.tileset_json(origin.as_ref(), uri) {
        Some(j) => (StatusCode::OK, [(header::ETAG, etag)], Json(j)).into_response(),
        None => error(
            StatusCode::NOT_FOUND,
            format!("map `{map}` has no mesh yet"),
        ),
    }
}

async fn tile(
    State(s): State<AppState>,
    JsonPath((map, level, x, file)): JsonPath<(String, u32, u32, String)>,
) -> Response {
    let Some(y) = file
        .strip_suffix(".glb")
        .and_then(|y| y.parse::<u32>().ok())
    else {
        return error(
            StatusCode::NOT_FOUND,
            format!("`{file}` is not a tile: tiles are named {{y}}.glb"),
        );
    };
    let (tree, _, origin) = match tile_tree(&s, &map).await {
        Ok(t) => t,
        Err(r) => return r,
    };
    let key = TileKey { level, x, y };
    let Some(t) = tree.get(&key) else {
        return error(
            StatusCode::NOT_FOUND,
            format!("map `{map}` has no tile {level}/{x}/{y} now (see its tileset.json)"),
        );
    };
    let etag = format!("\"{map}-{:016x}\"", t.content_hash);
    let name = format!("{map}-{level}-{x}-{y}");
    let tree2 = tree.clone();
    let encoded = tokio::task::spawn_blocking(move || {
        let t = tree2.get(&key).map(|t| &t.content);
        let extras = terrainmesh_geometry::gltf::georeference_extras(origin.as_ref());
        t.map(|c| terrainmesh_geometry::gltf::mesh_to_glb_with(c, &name, Some(&extras)))
    })
    .await;
    match encoded {
        Ok(Some(Ok(bytes))) => glb_response(bytes, Some(etag)),
        Ok(Some(Err(e))) => error(StatusCode::NOT_FOUND, format!("tile {level}/{x}/{y}: {e}")),
        Ok(None) => error(StatusCode::NOT_FOUND, format!("no tile {level}/{x}/{y}")),
        Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}

async fn index_page() -> Response {
    axum::response::Html(crate::web::INDEX_HTML).into_response()
}

async fn view_page(State(s): State<AppState>, JsonPath(map): JsonPath<String>) -> Response {
    if !s.maps.read().await.contains_key(&map) {
        return error(StatusCode::NOT_FOUND, format!("no map `{map}`"));
    }
    axum::response::Html(crate::web::VIEW_HTML).into_response()
}

async fn static_file(JsonPath(path): JsonPath<String>) -> Response {
    match crate::web::asset(&path) {
        Some(a) => (
            [
                (header::CONTENT_TYPE, a.content_type),
                (header::CACHE_CONTROL, "public, max-age=3600"),
            ],
            a.bytes,
        )
            .into_response(),
        None => error(StatusCode::NOT_FOUND, format!("no file `{path}`")),
    }
}

/// `Arc<Vec<u8>>` as a response body without copying the cached bytes.
struct SharedBytes(Arc<Vec<u8>>);

impl AsRef<[u8]> for SharedBytes {
    fn as_ref(&self) -> &[u8] {
        &self.0
    }
}

/// `?color=` of the map GLB.
#[derive(Debug, serde::Deserialize)]
struct GlbQuery {
    color: Option<String>,
}

async fn map_glb(
    State(s): State<AppState>,
    JsonPath(map): JsonPath<String>,
    Query(q): Query<GlbQuery>,
    headers: HeaderMap,
) -> Response {
    let color = match q.color.as_deref().map(str::parse::<GlbColor>) {
        None => GlbColor::Rgb,
        Some(Ok(c)) => c,
        Some(Err(e)) => return error(StatusCode::BAD_REQUEST, e),
    };
    let (etag, version, origin, snapshot) = {
        let maps = s.maps.read().await;
        let Some(m) = maps.get(&map) else {
            return error(StatusCode::NOT_FOUND, format!("no map `{map}`"));
        };
        let etag = m.glb_etag(color);
        if none_match(&headers, &etag) {
            return (StatusCode::NOT_MODIFIED, [(header::ETAG, etag)]).into_response();
        }
        if let Some(bytes) = m.cached_glb(color) {
            return glb_response_named(
                axum::body::Body::from(bytes::Bytes::from_owner(SharedBytes(bytes))),
                Some(etag),
                Some(glb_file_name(&map, m.version, color)),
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
        (etag, m.version, m.origin, m.parts())
    };
    if color == GlbColor::Semantic
        && !snapshot.is_empty()
        && !terrainmesh_geometry::gltf::parts_have_classes(&snapshot)
    {
        return error(
            StatusCode::CONFLICT,
            format!(
                "map `{map}` has keyframes without class scores (reconstructed without a \
                 segmenter): no semantic colours; try ?color=rgb or ?color=elevation"
            ),
        );
    }
    let name = map.clone();
    let encoded = tokio::task::spawn_blocking(move || {
        let extras = terrainmesh_geometry::gltf::georeference_extras(origin.as_ref());
        terrainmesh_geometry::gltf::parts_to_glb_colored(&snapshot, &name, Some(&extras), color)
    })
    .await
    .map_err(|e| e.to_string())
    .and_then(|r| r.map_err(|e| e.to_string()));
    match encoded {
        Ok(bytes) => {
            let bytes = Arc::new(bytes);
            if let Some(m) = s.maps.read().await.get(&map) {
                m.cache_glb(version, color, &bytes);
            }
            glb_response_named(
                axum::body::Body::from(bytes::Bytes::from_owner(SharedBytes(bytes))),
                Some(etag),
                Some(glb_file_name(&map, version, color)),
            )
        }
        Err(e) => error(
            StatusCode::NOT_FOUND,
            format!("map `{map}` has no mesh yet: {e}"),
        ),
    }
}

async fn frame_glb(
    State(s): State<AppState>,
    JsonPath((map, seq)): JsonPath<(String, u64)>,
) -> Response {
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

#[derive(Debug, serde::Deserialize)]
struct FramesQuery {
    /// Only keyframes from this map_seq on.
    since: Option<u64>,
}

/// A keyframe's camera in `/frames`: ENU pose (and, georeferenced, the camera's WGS84
/// position), intrinsics, capture time.
fn camera_json(
    c: &crate::state::FrameCamera,
    origin: Option<&terrainmesh_geometry::geodesy::GeodeticOrigin>,
) -> serde_json::Value {
    let p = &c.world_from_camera;
    let q = p.rotation.quaternion();
    let k = &c.intrinsics;
    let mut j = json!({
        "position_m": [p.translation_m.x, p.translation_m.y, p.translation_m.z],
        "rotation_xyzw": [q.i, q.j, q.k, q.w],
        "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height},
        "capture_time_ns": c.capture_time_ns,
    });
    if let Some(o) = origin {
        j["position_geodetic"] = json!(o.enu_to_geodetic(&p.translation_m));
    }
    j
}

async fn frames(
    State(s): State<AppState>,
    JsonPath(map): JsonPath<String>,
    JsonQuery(q): JsonQuery<FramesQuery>,
) -> Response {
    let maps = s.maps.read().await;
    let Some(m) = maps.get(&map) else {
        return error(StatusCode::NOT_FOUND, format!("no map `{map}`"));
    };
    let list: Vec<_> = m
        .frames
        .range(q.since.unwrap_or(0)..)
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
                    "method": r.method, "model_id": r.model_id, "segmenter_id": r.segmenter_id,
                    "merge": r.outcome.name(),
                    "duplicate": matches!(r.outcome, FrameOutcome::Duplicate { .. }),
                    "coverage": coverage, "added_faces": added_faces, "rejected": rejected,
                    "vertices": r.part.as_ref().map_or(0, |p| p.positions_m.len()),
                    "faces": r.part.as_ref().map_or(0, |p| p.faces.len()),
                    "camera": r.camera.as_ref().map(|c| camera_json(c, m.origin.as_ref())),
                    "received_age_s": r.received_at.map(|t| t.elapsed().as_secs_f64()),
                })
            }
            crate::state::Applied::Failed { reason } => json!({"map_seq": seq, "failed": reason}),
        })
        .collect();
    Json(json!(list)).into_response()
}

/// A top-down picture of the merged map: a virtual nadir camera far above the map's
/// centre (nearly orthographic), image `size` pixels on the longer side.
pub fn preview_png(
    mesh: &terrainmesh_geometry::TriMesh,
    size: u32,
    color: GlbColor,
) -> Result<Vec<u8>, String> {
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
    let img = match color {
        GlbColor::Rgb => {
            let gray = vec![[160u8, 160, 160]; mesh.vertices.len()];
            let colors = mesh.colors.as_deref().unwrap_or(&gray);
            raster.color_image(&mesh.faces, colors, [255, 255, 255])
        }
        GlbColor::Semantic => {
            let scores = mesh
                .class_scores
                .as_deref()
                .ok_or("the map's keyframes do not all have class scores")?;
            // Per-pixel argmax of the interpolated scores: class borders stay sharp.
            let labels = raster.label_image(&mesh.faces, scores);
            let mut data = Vec::with_capacity(labels.data.len() * 3);
            for (&l, &face) in labels.data.iter().zip(&raster.face) {
                data.extend_from_slice(&if face == terrainmesh_geometry::raster::NO_FACE {
                    [255, 255, 255]
                } else {
                    terrainmesh_geometry::classes::COLORS[l as usize]
                });
            }
            terrainmesh_geometry::Image {
                width: size,
                height: size,
                channels: 3,
                data,
            }
        }
        GlbColor::Elevation => {
            let (zl, zh) = (lo.z as f32, (hi.z as f32).max(lo.z as f32 + 1e-6));
            let colors: Vec<[u8; 3]> = mesh
                .vertices
                .iter()
                .map(|v| terrainmesh_geometry::gltf::elevation_color((v.z as f32 - zl) / (zh - zl)))
                .collect();
            raster.color_image(&mesh.faces, &colors, [255, 255, 255])
        }
    };
    terrainmesh_proto::codec::encode_png(&img).map_err(|e| e.to_string())
}

async fn preview(
    State(s): State<AppState>,
    JsonPath(map): JsonPath<String>,
    Query(q): Query<GlbQuery>,
) -> Response {
    let color = match q.color.as_deref().map(str::parse::<GlbColor>) {
        None => GlbColor::Rgb,
        Some(Ok(c)) => c,
        Some(Err(e)) => return error(StatusCode::BAD_REQUEST, e),
    };
    let snapshot = {
        let maps = s.maps.read().await;
        let Some(m) = maps.get(&map) else {
            return error(StatusCode::NOT_FOUND, format!("no map `{map}`"));
        };
        m.parts()
    };
    let png = tokio::task::spawn_blocking(move || {
        preview_png(
            &terrainmesh_geometry::merge::concat_parts(&snapshot),
            1024,
            color,
        )
    })
    .await
    .map_err(|e| e.to_string())
    .and_then(|r| r);
    match png {
        Ok(png) => ([(header::CONTENT_TYPE, "image/png")], png).into_response(),
        Err(e) => error(StatusCode::NOT_FOUND, format!("map `{map}`: {e}")),
    }
}

/// `{map}-v{version}.glb`, with the colouring when it is not the images'.
fn glb_file_name(map: &str, version: u64, color: GlbColor) -> String {
    let stem = format!("{}-v{version}", file_stem(map));
    match color {
        GlbColor::Rgb => format!("{stem}.glb"),
        other => format!("{stem}-{}.glb", other.name()),
    }
}

/// What `/maps/{map}/dsm.tif`, `mesh.obj` and `mesh.ply` take.
#[derive(Debug, serde::Deserialize)]
struct ExportQuery {
    /// `utm` (the default for a georeferenced map: the UTM zone of its origin), an EPSG
    /// code (`32631` or `EPSG:32631`), or `local` (the map's ENU frame; the only choice for
    /// a map without a geodetic origin, and its default).
    crs: Option<String>,
    /// DSM pixel size, metres (default [`DEFAULT_DSM_CELL_M`]).
    cell_m: Option<f64>,
}

/// The DSM's default pixel size, metres.
pub const DEFAULT_DSM_CELL_M: f64 = 0.5;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ExportFormat {
    Dsm,
    Obj,
    Ply,
    Laz,
}

/// The CRS an export asks for (see [`ExportQuery::crs`]).
fn export_crs(
    crs: Option<&str>,
    origin: Option<&terrainmesh_geometry::geodesy::GeodeticOrigin>,
) -> Result<terrainmesh_geometry::export::ExportCrs, String> {
    use terrainmesh_geometry::export::{ExportCrs, ProjectedCrs};
    let wanted = crs
        .map(str::trim)
        .unwrap_or(if origin.is_some() { "utm" } else { "local" });
    if wanted.eq_ignore_ascii_case("local") {
        return Ok(ExportCrs::Local);
    }
    let Some(o) = origin else {
        return Err(format!(
            "the map has no geodetic origin (its keyframes carried none), so it has no place              on the globe: `crs={wanted}` is not possible; use crs=local (its ENU frame, metres)"
        ));
    };
    let crs = if wanted.eq_ignore_ascii_case("utm") {
        ProjectedCrs::utm_for(o.latitude_deg, o.longitude_deg)
    } else {
        let code = wanted
            .strip_prefix("EPSG:")
            .or_else(|| wanted.strip_prefix("epsg:"))
            .unwrap_or(wanted);
        let code: u32 = code.parse().map_err(|_| {
            format!("crs `{wanted}`: give `utm`, `local` or an EPSG code such as 32631")
        })?;
        ProjectedCrs::from_epsg(code)
    };
    crs.map(|c| ExportCrs::Projected(Box::new(c)))
        .map_err(|e| e.to_string())
}

/// A file name part from a map id: letters, digits, `-`, `_` and `.` (others become `_`).
fn file_stem(map: &str) -> String {
    map.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "-_.".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// `Content-Disposition` naming the map, its version and what the file holds.
fn attachment(name: &str) -> HeaderValue {
    HeaderValue::from_str(&format!("attachment; filename=\"{name}\""))
        .unwrap_or_else(|_| HeaderValue::from_static("attachment"))
}

async fn export_dsm(s: State<AppState>, map: JsonPath<String>, q: Query<ExportQuery>) -> Response {
    map_export(s, map, q, ExportFormat::Dsm).await
}

async fn export_obj(s: State<AppState>, map: JsonPath<String>, q: Query<ExportQuery>) -> Response {
    map_export(s, map, q, ExportFormat::Obj).await
}

async fn export_ply(s: State<AppState>, map: JsonPath<String>, q: Query<ExportQuery>) -> Response {
    map_export(s, map, q, ExportFormat::Ply).await
}

async fn export_laz(s: State<AppState>, map: JsonPath<String>, q: Query<ExportQuery>) -> Response {
    map_export(s, map, q, ExportFormat::Laz).await
}

/// The map in real coordinates ([`terrainmesh_geometry::export`]): a DSM GeoTIFF, OBJ or
/// PLY, built off the async runtime from a snapshot taken under the lock.
async fn map_export(
    State(s): State<AppState>,
    JsonPath(map): JsonPath<String>,
    Query(q): Query<ExportQuery>,
    format: ExportFormat,
) -> Response {
    let (version, origin, snapshot) = {
        let maps = s.maps.read().await;
        let Some(m) = maps.get(&map) else {
            return error(StatusCode::NOT_FOUND, format!("no map `{map}`"));
        };
        if format != ExportFormat::Dsm && m.glb_bytes_estimate() > s.glb_limit_bytes {
            return error(
                StatusCode::PAYLOAD_TOO_LARGE,
                format!(
                    "map `{map}` is larger than one download may be here ({} MiB): \
                     download it by tiles from /maps/{map}/tileset.json",
                    s.glb_limit_bytes >> 20
                ),
            );
        }
        (m.version, m.origin, m.parts())
    };
    if snapshot.iter().all(|p| p.faces.is_empty()) {
        return error(
            StatusCode::NOT_FOUND,
            format!("map `{map}` has no mesh yet"),
        );
    }
    let crs = match export_crs(q.crs.as_deref(), origin.as_ref()) {
        Ok(c) => c,
        Err(e) => return error(StatusCode::BAD_REQUEST, format!("map `{map}`: {e}")),
    };
    let cell_m = q.cell_m.unwrap_or(DEFAULT_DSM_CELL_M);
    let label = crs.label();
    let stem = format!("{}-v{version}", file_stem(&map));
    let described = match (&crs, origin.as_ref()) {
        (terrainmesh_geometry::export::ExportCrs::Projected(c), Some(o)) => format!(
            "terrainmesh map {map} version {version}; EPSG:{} ({}); heights: WGS84 \
             ellipsoidal, metres; map origin {:.8} {:.8} {:.3} m",
            c.epsg(),
            c.proj4(),
            o.latitude_deg,
            o.longitude_deg,
            o.height_m
        ),
        _ => format!(
            "terrainmesh map {map} version {version}; the map's local ENU frame, metres \
             (x east, y north, z up)"
        ),
    };
    let built = tokio::task::spawn_blocking(move || {
        let mesh = terrainmesh_geometry::export::export_mesh(&snapshot, origin.as_ref(), &crs)
            .map_err(|e| (StatusCode::BAD_REQUEST, e.to_string()))?;
        let bad = |e: terrainmesh_geometry::GeometryError| (StatusCode::BAD_REQUEST, e.to_string());
        Ok::<_, (StatusCode, String)>(match format {
            ExportFormat::Dsm => {
                let dsm = terrainmesh_geometry::export::Dsm::of_mesh(&mesh, cell_m).map_err(bad)?;
                let epsg = match &crs {
                    terrainmesh_geometry::export::ExportCrs::Projected(c) => Some(c.epsg()),
                    terrainmesh_geometry::export::ExportCrs::Local => None,
                };
                let tif = terrainmesh_geometry::geotiff::encode_dsm(&dsm, epsg, &described)
                    .map_err(|e| (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
                (tif, "image/tiff", format!("{stem}-dsm-{label}.tif"))
            }
            ExportFormat::Obj => (
                mesh.to_obj(&described).into_bytes(),
                "model/obj",
                format!("{stem}-{label}.obj"),
            ),
            ExportFormat::Ply => (
                mesh.to_ply(&described),
                "application/octet-stream",
                format!("{stem}-{label}.ply"),
            ),
            ExportFormat::Laz => {
                let wkt = match &crs {
                    terrainmesh_geometry::export::ExportCrs::Projected(c) => Some(c.wkt()),
                    terrainmesh_geometry::export::ExportCrs::Local => None,
                };
                let laz = mesh
                    .to_laz(wkt, "terrainmesh")
                    .map_err(|e| (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?;
                (laz, "application/vnd.laszip", format!("{stem}-{label}.laz"))
            }
        })
    })
    .await;
    match built {
        Ok(Ok((bytes, content_type, name))) => (
            [
                (header::CONTENT_TYPE, HeaderValue::from_static(content_type)),
                (header::CONTENT_DISPOSITION, attachment(&name)),
            ],
            bytes,
        )
            .into_response(),
        Ok(Err((status, e))) => error(status, format!("map `{map}`: {e}")),
        Err(e) => error(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("map `{map}`: the export task failed: {e}"),
        ),
    }
}

pub fn router(state: AppState) -> Router {
    let service = if state.metrics_here {
        terrainmesh_runtime::http::service_routes(state.metrics.clone(), state.readiness.clone())
    } else {
        terrainmesh_runtime::http::health_routes(state.readiness.clone())
    };
    let cors = state.cors_allow_origin.clone();
    let auth = state.tokens.clone().map(|tokens| crate::auth::AuthState {
        tokens,
        metrics: state.metrics.clone(),
    });
    let metrics = state.metrics.clone();
    let routes = Router::new()
        .route("/", get(index_page))
        .route("/maps", get(list))
        .route("/maps/{map}", get(map_summary).delete(delete_map))
        .route("/maps/{map}/finish", axum::routing::post(finish_map))
        .route("/maps/{map}/reopen", axum::routing::post(reopen_map))
        .route("/maps/{map}/view", get(view_page))
        .route("/maps/{map}/events", get(events))
        .route("/maps/{map}/tileset.json", get(tileset))
        .route("/maps/{map}/tiles/{level}/{x}/{file}", get(tile))
        .route("/static/{*path}", get(static_file))
        .route("/maps/{map}/mesh.glb", get(map_glb))
        .route("/maps/{map}/frames", get(frames))
        .route("/maps/{map}/preview.png", get(preview))
        .route("/maps/{map}/dsm.tif", get(export_dsm))
        .route("/maps/{map}/mesh.obj", get(export_obj))
        .route("/maps/{map}/mesh.ply", get(export_ply))
        .route("/maps/{map}/points.laz", get(export_laz))
        .route("/maps/{map}/frames/{seq}/mesh.glb", get(frame_glb))
        .with_state(state)
        .merge(service)
        .fallback(no_route)
        .method_not_allowed_fallback(read_only);
    let routes = match auth {
        Some(a) => routes.layer(axum::middleware::from_fn_with_state(
            a,
            crate::auth::require_token,
        )),
        None => routes,
    };
    let routes = routes.layer(axum::middleware::from_fn_with_state(
        metrics,
        crate::auth::guard_request,
    ));
    match cors {
        Some(origin) => {
            let preflight_origin = origin.clone();
            routes
                .layer(axum::middleware::map_response(move |mut r: Response| {
                    let origin = origin.clone();
                    async move {
                        let h = r.headers_mut();
                        h.insert(header::ACCESS_CONTROL_ALLOW_ORIGIN, origin);
                        h.insert(
                            header::ACCESS_CONTROL_EXPOSE_HEADERS,
                            HeaderValue::from_static("ETag"),
                        );
                        r
                    }
                }))
                // A browser asks before sending `Authorization` cross-origin (a CORS
                // preflight, OPTIONS without credentials): answered before any token check.
                .layer(axum::middleware::from_fn(
                    move |req: axum::extract::Request, next: axum::middleware::Next| {
                        let origin = preflight_origin.clone();
                        async move {
                            if req.method() != axum::http::Method::OPTIONS {
                                return next.run(req).await;
                            }
                            let mut h = HeaderMap::new();
                            h.insert(header::ACCESS_CONTROL_ALLOW_ORIGIN, origin);
                            h.insert(
                                header::ACCESS_CONTROL_ALLOW_METHODS,
                                HeaderValue::from_static("GET, HEAD"),
                            );
                            h.insert(
                                header::ACCESS_CONTROL_ALLOW_HEADERS,
                                HeaderValue::from_static("Authorization, If-None-Match"),
                            );
                            h.insert(
                                header::ACCESS_CONTROL_MAX_AGE,
                                HeaderValue::from_static("600"),
                            );
                            (StatusCode::NO_CONTENT, h).into_response()
                        }
                    },
                ))
        }
        None => routes,
    }
}
