//! The global-map merger: keeps one map per map id, applies local meshes in map-sequence
//! order (buffering out-of-order arrivals, so the map does not depend on how many workers
//! ran or how fast), and serves the maps over HTTP ([`http`]). The merge strategy is the
//! paper's merge (`terrainmesh_geometry::merge::paper`) or, selectable, the paper's
//! "simple stacking" baseline; a map keeps the strategy it was made with across restarts.
//!
//! Delivery: each result is stored ([`store`], with a state folder) *before* it is applied;
//! after every change, and once a second for every map, the merger publishes the map's
//! `MapUpdate`, whose `durable_seq` (the next sequence number to apply) is the watermark
//! ingest forgets keyframes by. Results that wait behind a missing sequence number for
//! `repair_after` make it put a `RepairRequest` for the missing ones (again every
//! `repair_after` while the gap lasts). Duplicates are ignored (idempotent). A result that
//! cannot be stored is not applied: the watermark does not pass it, and ingest sends it
//! again.

pub mod auth;
pub mod http;
pub mod segment;
pub mod state;
pub mod store;
pub mod web;

use segment::Segment;
use state::{MapState, Received};
use std::collections::{BTreeMap, BTreeSet};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};
use store::{MergerStore, new_incarnation};
use terrainmesh_geometry::geodesy::GeodeticOrigin;
use terrainmesh_geometry::merge::{MergeKind, PaperMergeConfig};
use terrainmesh_proto::codec::{self, MapProgress, MeshResult};
use terrainmesh_proto::keys;
use terrainmesh_runtime::metrics::{MapLabel, ReasonLabel};
use terrainmesh_runtime::store::StoreError;
use terrainmesh_runtime::{Metrics, Shutdown};
use tokio::sync::{RwLock, oneshot};
use tracing::{error, info, warn};
use zenoh::qos::CongestionControl;

/// All maps, shared with the HTTP handlers.
pub type Maps = Arc<RwLock<BTreeMap<String, MapState>>>;

/// Deleted maps (when, the store keeps). Their ids are retired: results for them are
/// ignored, and ingest refuses their keyframes.
pub type Deleted = Arc<RwLock<BTreeSet<String>>>;

/// What the ground station asks of a map over HTTP.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapAction {
    /// Remove it for good and retire its id.
    Delete,
    /// Mark it finished: ingest refuses its keyframes until it is reopened.
    Finish,
    /// Take keyframes again.
    Reopen,
}

/// A [`MapAction`] asked over HTTP, carried out by the merger's loop (the one writer of
/// maps and store, so no result of the map is applied or stored meanwhile).
#[derive(Debug)]
pub struct MapRequest {
    pub map: String,
    pub action: MapAction,
    pub reply: oneshot::Sender<Result<MapAnswer, MapRequestError>>,
}

/// The map as the action found it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MapAnswer {
    pub keyframes: u64,
    pub version: u64,
}

/// Why an action was not carried out.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MapRequestError {
    #[error("no such map")]
    NotFound,
    #[error("deleted already")]
    AlreadyDeleted,
    /// The store could not record it; nothing changed.
    #[error("storage: {0}")]
    Storage(String),
}

fn unix_seconds_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

/// Carries out one request (the merger's loop calls it between results).
async fn carry_out(
    store: Option<&MergerStore>,
    maps: &Maps,
    deleted: &Deleted,
    config: &MergerConfig,
    map: &str,
    action: MapAction,
) -> Result<MapAnswer, MapRequestError> {
    let found = match maps.read().await.get(map) {
        Some(m) => MapAnswer {
            keyframes: m.keyframes() as u64,
            version: m.version,
        },
        None if deleted.read().await.contains(map) => {
            return Err(MapRequestError::AlreadyDeleted);
        }
        None => return Err(MapRequestError::NotFound),
    };
    let at = unix_seconds_now();
    let finished_at = (action == MapAction::Finish).then_some(at);
    if let Some(store) = store {
        let (s, m) = (store.clone(), map.to_owned());
        let stored = tokio::task::spawn_blocking(move || match action {
            MapAction::Delete => s.delete_map(&m, at),
            MapAction::Finish | MapAction::Reopen => s.set_finished(&m, finished_at),
        })
        .await
        .map_err(|e| e.to_string())
        .and_then(|r| r.map_err(|e| e.to_string()));
        if let Err(e) = stored {
            config.metrics.storage_error("merger_map_action");
            error!(
                map,
                ?action,
                "storing the change failed; the map is as it was: {e}"
            );
            return Err(MapRequestError::Storage(e));
        }
    }
    match action {
        MapAction::Delete => {
            maps.write().await.remove(map);
            deleted.write().await.insert(map.to_owned());
            let label = MapLabel {
                map: map.to_owned(),
            };
            config.metrics.map_version.remove(&label);
            config.metrics.map_heap_bytes.remove(&label);
        }
        MapAction::Finish | MapAction::Reopen => {
            if let Some(m) = maps.write().await.get_mut(map) {
                m.finished_at = finished_at;
            }
        }
    }
    info!(
        map,
        ?action,
        keyframes = found.keyframes,
        version = found.version,
        "map request carried out"
    );
    Ok(found)
}

/// Tells ingest (the map's update) and the event streams that `action` changed `map`.
async fn announce(
    session: &zenoh::Session,
    maps: &Maps,
    changes: &tokio::sync::watch::Sender<u64>,
    map: &str,
    action: MapAction,
) {
    let progress = match action {
        MapAction::Delete => Some(MapProgress::deleted(map)),
        MapAction::Finish | MapAction::Reopen => maps.read().await.get(map).map(|m| m.progress()),
    };
    if let Some(p) = progress {
        publish_progress(session, &p).await;
    }
    changes.send_modify(|c| *c += 1);
}

/// Maps idle for `after` (no keyframe since, or since the merger started) that are not
/// finished yet.
async fn idle_unfinished(maps: &Maps, after: Duration, started: Instant) -> Vec<String> {
    maps.read()
        .await
        .values()
        .filter(|m| m.finished_at.is_none() && m.pending.is_empty())
        .filter(|m| m.last_received.unwrap_or(started).elapsed() >= after)
        .map(|m| m.id.clone())
        .collect()
}

/// How long a map may go without keyframes and still be `live`.
pub const DEFAULT_MAP_IDLE_AFTER: Duration = Duration::from_secs(120);

/// Merger settings.
#[derive(Debug, Clone)]
pub struct MergerConfig {
    /// Where the HTTP API listens (port 0: any free port, see `bound`).
    pub http_addr: SocketAddr,
    /// Folder of the durable state (`merger.redb`), replayed at start.
    pub state_dir: Option<PathBuf>,
    /// How long results may wait behind a missing sequence number before the merger asks
    /// ingest for it (and again after each such interval).
    pub repair_after: Duration,
    /// Period of the map-update heartbeat.
    pub heartbeat: Duration,
    /// A map with no keyframe for this long is `idle` (else `live`) in `/maps`.
    pub map_idle_after: Duration,
    /// A map with no keyframe for this long is finished (`None`: only by a request).
    pub map_finish_after: Option<Duration>,
    /// Maps whose GLB would be larger get 413 (glTF's limit is 4 GiB).
    pub glb_limit_bytes: u64,
    /// With a store: every this many applied keyframes become one segment (snapshot) and
    /// their stored results are dropped.
    pub segment_keyframes: u64,
    /// The strategy of new maps.
    pub merge: MergeKind,
    /// `Access-Control-Allow-Origin` of the HTTP API (`*` or an origin), for browser
    /// viewers served from elsewhere; none by default.
    pub cors_allow_origin: Option<String>,
    /// How `/maps/{map}/tileset.json` cuts a map into tiles.
    pub tiles: terrainmesh_geometry::tiles::TileParams,
    /// Geodetic origins of maps' ENU frames set by configuration (otherwise a map takes
    /// its first keyframe's). A map that already has an origin keeps it.
    pub origins: BTreeMap<String, GeodeticOrigin>,
    pub paper: PaperMergeConfig,
    /// Bearer tokens the HTTP API requires ([`auth`]); none: open to whoever reaches it.
    pub http_tokens: Option<auth::HttpTokens>,
    /// Timeouts, head size and connection limits of the HTTP server.
    pub http_limits: terrainmesh_runtime::http::HttpLimits,
    /// Serve `/metrics`, `/healthz` and `/readyz` on this address instead of the API's
    /// (e.g. an internal interface for Prometheus; port 0: any free port).
    pub metrics_addr: Option<SocketAddr>,
    pub metrics: Metrics,
}

impl Default for MergerConfig {
    fn default() -> Self {
        Self {
            http_addr: SocketAddr::from(([127, 0, 0, 1], 0)),
            state_dir: None,
            repair_after: Duration::from_secs(1),
            heartbeat: Duration::from_secs(1),
            map_idle_after: DEFAULT_MAP_IDLE_AFTER,
            map_finish_after: None,
            glb_limit_bytes: state::GLB_LIMIT_BYTES,
            segment_keyframes: 256,
            merge: MergeKind::default(),
            origins: BTreeMap::new(),
            tiles: Default::default(),
            cors_allow_origin: None,
            paper: PaperMergeConfig::default(),
            http_tokens: None,
            http_limits: Default::default(),
            metrics_addr: None,
            metrics: Metrics::new(),
        }
    }
}

impl MergerConfig {
    /// An empty map of `kind` with its configured origin, if any.
    fn new_map(&self, id: &str, incarnation: u64, kind: MergeKind) -> MapState {
        let mut m = MapState::new(id, incarnation, kind.strategy(&self.paper));
        m.origin = self.origins.get(id).copied();
        m
    }
}

#[derive(Debug, thiserror::Error)]
pub enum MergerError {
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("http: {0}")]
    Http(#[from] std::io::Error),
    #[error(transparent)]
    Storage(#[from] terrainmesh_runtime::store::StoreError),
    #[error("storage thread: {0}")]
    Thread(String),
    #[error("configuration: {0}")]
    Config(String),
}

async fn publish_progress(session: &zenoh::Session, p: &MapProgress) {
    if let Err(e) = session
        .put(keys::map_updates(&p.map_id), codec::encode_map_update(p))
        .congestion_control(CongestionControl::Block)
        .await
    {
        // The heartbeat publishes it again within a second.
        warn!(map = %p.map_id, "publishing a map update: {e}");
    }
}

/// Applies one (stored) result; returns what happened and the map's progress. `live`: it
/// came from a worker now (not from the store at start).
async fn apply(
    maps: &Maps,
    config: &MergerConfig,
    r: MeshResult,
    incarnation: u64,
    live: bool,
) -> (Received, MapProgress) {
    let metrics = &config.metrics;
    let map_id = r.map_id().to_string();
    let mut maps = maps.write().await;
    let m = maps
        .entry(map_id.clone())
        .or_insert_with(|| config.new_map(&map_id, incarnation, config.merge));
    if live {
        m.last_received = Some(Instant::now());
    }
    let received = m.receive(r);
    let progress = m.progress();
    metrics
        .map_version
        .get_or_create(&MapLabel { map: map_id })
        .set(progress.version as i64);
    metrics
        .merge_pending
        .set(maps.values().map(|m| m.pending.len() as i64).sum());
    (received, progress)
}

/// Turns every full run of `segment_keyframes` applied results of each map into a segment
/// (up to 16 per map per call). A failure keeps the results (nothing is lost).
async fn compact(store: &MergerStore, maps: &Maps, config: &MergerConfig) {
    for _ in 0..16 {
        if !compact_once(store, maps, config).await {
            break;
        }
    }
}

/// One segment per map that has a full run; whether any was written.
async fn compact_once(store: &MergerStore, maps: &Maps, config: &MergerConfig) -> bool {
    let n = config.segment_keyframes.max(1);
    // A strategy with a state (the paper merge) is snapshotted where it is, so its
    // segment runs to the map's next_seq; stacking's segments are runs of `n`.
    type Work = (String, u64, u64, Vec<u8>, Option<Vec<u8>>);
    let work: Vec<Work> = {
        let maps = maps.read().await;
        maps.values()
            .filter(|m| m.next_seq >= m.compacted_to + n)
            .filter_map(|m| {
                let state = m.strategy.encode_state();
                let end = if state.is_some() {
                    m.next_seq
                } else {
                    m.compacted_to + n
                };
                let entries = m.entries(m.compacted_to, end)?;
                Some((
                    m.id.clone(),
                    m.compacted_to,
                    end,
                    segment::encode(m.compacted_to, m.origin.as_ref(), &entries),
                    state,
                ))
            })
            .collect()
    };
    let mut wrote = false;
    for (map, first, end, bytes, state) in work {
        let (s, m, b) = (store.clone(), map.clone(), bytes);
        let r =
            tokio::task::spawn_blocking(move || s.compact(&m, first, end, &b, state.as_deref()))
                .await
                .map_err(|e| e.to_string())
                .and_then(|r| r.map_err(|e| e.to_string()));
        match r {
            Ok(()) => {
                if let Some(m) = maps.write().await.get_mut(&map) {
                    m.compacted_to = end;
                }
                wrote = true;
            }
            Err(e) => {
                config.metrics.storage_error("merger_compact");
                error!(map, first, "compacting stored results into a segment: {e}");
            }
        }
    }
    wrote
}

/// Loads the stored maps into `maps` and the deleted ones into `deleted`.
async fn restore(
    store: &MergerStore,
    maps: &Maps,
    deleted: &Deleted,
    config: &MergerConfig,
) -> Result<(), MergerError> {
    let t = Instant::now();
    let s = store.clone();
    let (stored, tombstones) =
        tokio::task::spawn_blocking(move || Ok::<_, StoreError>((s.load()?, s.deleted()?)))
            .await
            .map_err(|e| MergerError::Thread(e.to_string()))??;
    *deleted.write().await = tombstones.into_keys().collect();
    let (mut n, mut from_segments) = (0, 0);
    for (map, sm) in stored {
        // A map keeps its strategy: a stored state is the paper merge's, segments without
        // one are stacking's, and a map with only results takes the configured one.
        let kind = match (&sm.state, sm.segments.is_empty()) {
            (Some(_), _) => MergeKind::Paper,
            (None, false) => MergeKind::Stacking,
            (None, true) => config.merge,
        };
        let mut m = config.new_map(&map, sm.incarnation, kind);
        m.finished_at = sm.finished_at;
        if let Some((at, bytes)) = &sm.state
            && let Err(e) = m.strategy.restore_state(bytes)
        {
            // Not restorable: the map cannot be rebuilt from segments (they hold records
            // only), so say so loudly; the results after it still apply.
            error!(map, at, "the stored merge state does not decode: {e}");
        }
        'segments: for (first, bytes) in &sm.segments {
            match segment::decode(bytes) {
                Ok(seg) if seg.first_seq == *first => {
                    let start = seg.first_seq;
                    if seg.origin.is_some() {
                        m.origin = seg.origin;
                    }
                    for (i, e) in seg.entries.into_iter().enumerate() {
                        if let Err(e) = m.restore_entry(start + i as u64, e) {
                            error!("{e}: the rest of the map comes from its results");
                            break 'segments;
                        }
                        from_segments += 1;
                    }
                }
                Ok(Segment {
                    first_seq: start, ..
                }) => {
                    error!(
                        map,
                        first, start, "a segment's key and content disagree; skipped"
                    );
                    break;
                }
                Err(e) => {
                    error!(map, first, "a stored segment does not decode: {e}");
                    break;
                }
            }
        }
        if let Some((at, _)) = &sm.state
            && *at != m.next_seq
        {
            error!(
                map,
                at,
                segments_end = m.next_seq,
                "the stored merge state and the segments disagree"
            );
        }
        maps.write().await.insert(map.clone(), m);
        for (seq, bytes) in sm.results {
            match codec::decode_mesh_result(&bytes) {
                Ok(r) => {
                    apply(maps, config, r, sm.incarnation, false).await;
                    n += 1;
                }
                Err(e) => warn!(
                    map,
                    seq, "skipping a stored result that does not decode: {e}"
                ),
            }
        }
    }
    let n = format!("{from_segments} keyframes from segments and {n}");
    info!(
        "restored {n} stored mesh results in {:.2} s",
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Runs the merger and its HTTP server until `shutdown`. `bound` receives the HTTP
/// address actually bound.
pub async fn run_with(
    config: MergerConfig,
    session: zenoh::Session,
    mut shutdown: Shutdown,
    bound: Option<oneshot::Sender<SocketAddr>>,
) -> Result<(), MergerError> {
    let maps: Maps = Arc::new(RwLock::new(BTreeMap::new()));
    let deleted: Deleted = Arc::new(RwLock::new(BTreeSet::new()));
    // The store must open before results are taken; one that fails (a full disk while a
    // crashed database is repaired) is retried until it opens or shutdown.
    let store = match &config.state_dir {
        Some(d) => loop {
            let d = d.clone();
            let opened = tokio::task::spawn_blocking(move || MergerStore::open(&d))
                .await
                .map_err(|e| MergerError::Thread(e.to_string()))?;
            let s = match opened {
                Ok(s) => s,
                Err(e) => {
                    config.metrics.storage_error("merger_open");
                    error!("opening the map store failed, retrying in 1 s: {e}");
                    tokio::select! {
                        _ = shutdown.wait() => return Ok(()),
                        _ = tokio::time::sleep(Duration::from_secs(1)) => continue,
                    }
                }
            };
            match restore(&s, &maps, &deleted, &config).await {
                Ok(()) => break Some(s),
                Err(e) => {
                    maps.write().await.clear();
                    config.metrics.storage_error("merger_open");
                    error!("reading the map store failed, retrying in 1 s: {e}");
                    tokio::select! {
                        _ = shutdown.wait() => return Ok(()),
                        _ = tokio::time::sleep(Duration::from_secs(1)) => {},
                    }
                }
            }
        },
        None => None,
    };
    let (requests_tx, mut requests) = tokio::sync::mpsc::channel::<MapRequest>(16);
    let started = Instant::now();
    let subscriber = session
        .declare_subscriber(keys::MESHES_ALL)
        .await
        .map_err(|e| MergerError::Zenoh(e.to_string()))?;
    let states = session
        .declare_queryable(keys::MAP_STATES_ALL)
        .await
        .map_err(|e| MergerError::Zenoh(e.to_string()))?;
    let ingest_status = session
        .declare_subscriber(keys::INGEST_STATUS)
        .await
        .map_err(|e| MergerError::Zenoh(e.to_string()))?;
    let ingest_seen = http::IngestSeen::default();
    let listener = tokio::net::TcpListener::bind(config.http_addr).await?;
    let addr = listener.local_addr()?;
    info!("merger HTTP on http://{addr}");
    if let Some(tx) = bound
        && tx.send(addr).is_err()
    {
        warn!("nobody waits for the merger's HTTP address");
    }
    let readiness = terrainmesh_runtime::http::Readiness::new(
        session.clone(),
        store.as_ref().map(|s| s.store()),
    );
    let (changes, changes_rx) = tokio::sync::watch::channel(0u64);
    if let Some(addr) = config.metrics_addr {
        let (bound, _task) = terrainmesh_runtime::http::spawn_service_http(
            addr,
            config.metrics.clone(),
            readiness.clone(),
            shutdown.clone(),
        )
        .await?;
        info!("merger metrics on http://{bound}/metrics");
    }
    let app = http::router(http::AppState {
        maps: maps.clone(),
        metrics: config.metrics.clone(),
        readiness: readiness.clone(),
        glb_limit_bytes: config.glb_limit_bytes,
        changes: changes_rx,
        shutdown: shutdown.clone(),
        tiles: config.tiles,
        ingest: ingest_seen.clone(),
        tokens: config.http_tokens.clone(),
        metrics_here: config.metrics_addr.is_none(),
        deleted: deleted.clone(),
        requests: requests_tx,
        map_idle_after: config.map_idle_after,
        cors_allow_origin: match &config.cors_allow_origin {
            Some(o) => Some(
                axum::http::HeaderValue::from_str(o)
                    .map_err(|e| MergerError::Config(format!("--cors-allow-origin {o:?}: {e}")))?,
            ),
            None => None,
        },
    });
    let server = tokio::spawn(terrainmesh_runtime::http::serve_router(
        listener,
        app,
        config.http_limits,
        config.metrics.clone(),
        shutdown.clone(),
    ));
    readiness.set_started();
    let mut heartbeat = tokio::time::interval(config.heartbeat);
    heartbeat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = shutdown.wait() => break,
            _ = heartbeat.tick() => {
                let (progress, repairs) = {
                    let mut maps = maps.write().await;
                    let now = Instant::now();
                    let progress: Vec<MapProgress> = maps.values().map(|m| m.progress()).collect();
                    for m in maps.values() {
                        config.metrics.map_heap_bytes
                            .get_or_create(&MapLabel { map: m.id.clone() })
                            .set(m.heap_bytes() as i64);
                    }
                    let repairs: Vec<(String, Vec<u64>)> = maps
                        .values_mut()
                        .filter_map(|m| {
                            let missing = m.missing(now, config.repair_after, 512);
                            (!missing.is_empty()).then(|| (m.id.clone(), missing))
                        })
                        .collect();
                    (progress, repairs)
                };
                for p in &progress {
                    publish_progress(&session, p).await;
                }
                // Deleted maps too, so an ingest that missed the deletion learns it.
                let gone: Vec<String> = deleted.read().await.iter().cloned().collect();
                for map in gone {
                    publish_progress(&session, &MapProgress::deleted(&map)).await;
                }
                if let Some(store) = &store {
                    compact(store, &maps, &config).await;
                }
                if let Some(after) = config.map_finish_after {
                    for map in idle_unfinished(&maps, after, started).await {
                        if carry_out(store.as_ref(), &maps, &deleted, &config, &map, MapAction::Finish).await.is_ok() {
                            info!(map, after_s = after.as_secs_f64(), "finished after its idle time");
                            announce(&session, &maps, &changes, &map, MapAction::Finish).await;
                        }
                    }
                }
                for (map, seqs) in repairs {
                    config.metrics.repairs_requested.inc_by(seqs.len() as u64);
                    info!(map, first = seqs[0], n = seqs.len(), "asking ingest for missing keyframes");
                    if let Err(e) = session
                        .put(keys::repair(&map), codec::encode_repair_request(&map, &seqs))
                        .congestion_control(CongestionControl::Block)
                        .await
                    {
                        warn!(map, "publishing a repair request: {e}");
                    }
                }
            }
            query = states.recv_async() => {
                let Ok(query) = query else { break };
                let mut progress: Vec<MapProgress> = maps.read().await.values().map(|m| m.progress()).collect();
                progress.extend(deleted.read().await.iter().map(|m| MapProgress::deleted(m)));
                for p in progress {
                    let key = keys::map_state(&p.map_id);
                    if query.key_expr().intersects(&zenoh::key_expr::KeyExpr::try_from(key.as_str()).map_err(|e| MergerError::Zenoh(e.to_string()))?)
                        && let Err(e) = query.reply(key, codec::encode_map_update(&p)).await
                    {
                        warn!("answering a map state query: {e}");
                    }
                }
            }
            Some(request) = requests.recv() => {
                let outcome = carry_out(store.as_ref(), &maps, &deleted, &config, &request.map, request.action).await;
                if outcome.is_ok() {
                    announce(&session, &maps, &changes, &request.map, request.action).await;
                }
                if request.reply.send(outcome).is_err() {
                    // The HTTP request went away; the change stands either way.
                    warn!(map = request.map, "nobody waits for the answer to its request");
                }
            }
            sample = ingest_status.recv_async() => {
                let Ok(sample) = sample else { break };
                match codec::decode_ingest_status(&sample.payload().to_bytes()) {
                    // A short section: the HTTP handlers read it the same way.
                    Ok(q) => *ingest_seen.lock().unwrap_or_else(|p| p.into_inner()) = Some((q, std::time::Instant::now())),
                    Err(e) => warn!("ignoring an undecodable ingest status: {e}"),
                }
            }
            sample = subscriber.recv_async() => {
                let Ok(sample) = sample else { break };
                let bytes = sample.payload().to_bytes();
                let r = match codec::decode_mesh_result(&bytes) {
                    Ok(r) => r,
                    Err(e) => {
                        config.metrics.merge_ignored.get_or_create(&ReasonLabel { reason: e.label().into() }).inc();
                        warn!("ignoring an undecodable mesh result on {}: {e}", sample.key_expr());
                        continue;
                    }
                };
                let (map, seq) = (r.map_id().to_string(), r.map_seq());
                if deleted.read().await.contains(&map) {
                    config.metrics.merge_ignored.get_or_create(&ReasonLabel { reason: "deleted".into() }).inc();
                    continue;
                }
                let (duplicate, incarnation) = {
                    let maps = maps.read().await;
                    match maps.get(&map) {
                        Some(m) => (m.is_duplicate(seq).then(|| m.progress()), None),
                        None => (None, Some(new_incarnation())),
                    }
                };
                if let Some(progress) = duplicate {
                    config.metrics.merge_ignored.get_or_create(&ReasonLabel { reason: "duplicate".into() }).inc();
                    // The sender may have missed the watermark: say it again.
                    publish_progress(&session, &progress).await;
                    continue;
                }
                if let Some(s) = &store {
                    let (s, m, b) = (s.clone(), map.clone(), bytes.to_vec());
                    let stored = tokio::task::spawn_blocking(move || s.put(&m, seq, &b, incarnation))
                        .await
                        .map_err(|e| e.to_string())
                        .and_then(|r| r.map_err(|e| e.to_string()));
                    if let Err(e) = stored {
                        config.metrics.storage_error("merger_result");
                        error!(map, seq, "storing a mesh result failed; not applied, ingest will send it again: {e}");
                        continue;
                    }
                }
                let (received, progress) = apply(&maps, &config, r, incarnation.unwrap_or(0), true).await;
                if let Received::Applied(n) = received {
                    tracing::debug!(map, seq, applied = n, "mesh result");
                    if n > 0 {
                        changes.send_modify(|c| *c += 1);
                        publish_progress(&session, &progress).await;
                    }
                }
            }
        }
    }
    match server.await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => error!("merger HTTP server: {e}"),
        Err(e) => error!("merger HTTP task: {e}"),
    }
    info!("merger stopped");
    Ok(())
}

/// Runs the merger (see [`run_with`]).
pub async fn run(
    config: MergerConfig,
    session: zenoh::Session,
    shutdown: Shutdown,
) -> Result<(), MergerError> {
    run_with(config, session, shutdown, None).await
}
