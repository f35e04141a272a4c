//! The global-map merger: keeps one map per map id, applies local meshes in map-sequence
//! order (buffering out-of-order arrivals, so the map does not depend on how many workers
//! ran or how fast), and serves the maps over HTTP ([`http`]). Today's merge strategy is
//! the paper's "simple stacking" baseline. With a state folder every received mesh result
//! is stored and replayed at start.

pub mod http;
pub mod state;

use state::{MapState, Received};
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use terrainmesh_proto::codec::{self, MeshResult};
use terrainmesh_proto::keys;
use terrainmesh_runtime::metrics::{MapLabel, ReasonLabel};
use terrainmesh_runtime::{Metrics, Shutdown};
use tokio::sync::{RwLock, oneshot};
use tracing::{info, warn};

/// All maps, shared with the HTTP handlers.
pub type Maps = Arc<RwLock<BTreeMap<String, MapState>>>;

/// Merger settings.
#[derive(Debug, Clone)]
pub struct MergerConfig {
    /// Where the HTTP API listens (port 0: any free port, see `bound`).
    pub http_addr: SocketAddr,
    /// Folder that keeps every received mesh result (replayed at start).
    pub state_dir: Option<PathBuf>,
    pub metrics: Metrics,
}

#[derive(Debug, thiserror::Error)]
pub enum MergerError {
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("http: {0}")]
    Http(#[from] std::io::Error),
}

/// Applies one result and publishes the map update.
async fn apply(
    maps: &Maps,
    metrics: &Metrics,
    session: &zenoh::Session,
    r: MeshResult,
) -> Received {
    let map_id = r.map_id().to_string();
    let (received, update) = {
        let mut maps = maps.write().await;
        let m = maps
            .entry(map_id.clone())
            .or_insert_with(|| MapState::new(&map_id));
        let rec = m.receive(r);
        metrics
            .merge_pending
            .set(maps.values().map(|m| m.pending.len() as i64).sum());
        let m = maps.get(&map_id);
        let update = m.map(|m| {
            metrics
                .map_version
                .get_or_create(&MapLabel {
                    map: map_id.clone(),
                })
                .set(m.version as i64);
            codec::encode_map_update(
                &map_id,
                m.version,
                m.keyframes() as u64,
                m.mesh().vertices.len() as u64,
                m.mesh().faces.len() as u64,
            )
        });
        (rec, update)
    };
    if let (Received::Applied(n), Some(update)) = (received, update)
        && n > 0
        && let Err(e) = session.put(keys::map_updates(&map_id), update).await
    {
        warn!("publishing a map update: {e}");
    }
    received
}

fn store(dir: &std::path::Path, r: &MeshResult, bytes: &[u8]) -> std::io::Result<()> {
    let d = dir.join(r.map_id());
    std::fs::create_dir_all(&d)?;
    let tmp = d.join(format!("{:010}.pb.tmp", r.map_seq()));
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(tmp, d.join(format!("{:010}.pb", r.map_seq())))
}

fn load(dir: &std::path::Path) -> Vec<MeshResult> {
    let mut out = Vec::new();
    let files = terrainmesh_runtime::files_in_subdirs(dir, None, "pb");
    for f in files {
        match std::fs::read(&f)
            .map_err(|e| e.to_string())
            .and_then(|b| codec::decode_mesh_result(&b).map_err(|e| e.to_string()))
        {
            Ok(r) => out.push(r),
            Err(e) => warn!("skipping stored result {}: {e}", f.display()),
        }
    }
    out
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
    if let Some(dir) = &config.state_dir {
        let stored = load(dir);
        info!(
            "replaying {} stored mesh results from {}",
            stored.len(),
            dir.display()
        );
        for r in stored {
            apply(&maps, &config.metrics, &session, r).await;
        }
    }
    let subscriber = session
        .declare_subscriber(keys::MESHES_ALL)
        .await
        .map_err(|e| MergerError::Zenoh(e.to_string()))?;
    let listener = tokio::net::TcpListener::bind(config.http_addr).await?;
    let addr = listener.local_addr()?;
    info!("merger HTTP on http://{addr}");
    if let Some(tx) = bound {
        let _ = tx.send(addr);
    }
    let app = http::router(http::AppState {
        maps: maps.clone(),
        metrics: config.metrics.clone(),
    });
    let mut http_shutdown = shutdown.clone();
    let server = tokio::spawn(async move {
        axum::serve(listener, app)
            .with_graceful_shutdown(async move { http_shutdown.wait().await })
            .await
    });
    loop {
        tokio::select! {
            _ = shutdown.wait() => break,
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
                let stored = config.state_dir.as_ref().map(|d| store(d, &r, &bytes));
                match apply(&maps, &config.metrics, &session, r).await {
                    Received::Duplicate => {
                        config.metrics.merge_ignored.get_or_create(&ReasonLabel { reason: "duplicate".into() }).inc();
                    }
                    Received::Applied(n) => tracing::debug!(map, seq, applied = n, "mesh result"),
                }
                if let Some(Err(e)) = stored {
                    warn!("storing mesh result {map}/{seq}: {e}");
                }
            }
        }
    }
    let _ = server.await;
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
