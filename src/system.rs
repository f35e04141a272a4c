//! All services in one process: an in-process zenoh router on loopback (multicast scouting
//! off) and ingest, reconstruction workers and the merger (with HTTP), each with its own
//! zenoh session connected to the router over TCP.

use anyhow::{Context, Result};
use std::net::SocketAddr;
use std::path::PathBuf;
use terrainmesh_geometry::reconstruct::Method;
use terrainmesh_runtime::{Metrics, Shutdown, ShutdownTrigger, ZenohConfig, shutdown_pair};
use tokio::task::JoinHandle;

/// What to start.
#[derive(Debug, Clone)]
pub struct SystemConfig {
    /// Router endpoint to listen on (default: a free loopback port).
    pub router_endpoint: Option<String>,
    /// HTTP address of the merger (port 0: a free port).
    pub http_addr: SocketAddr,
    pub state_dir: Option<PathBuf>,
    pub workers: usize,
    /// Init-stage method of the workers.
    pub method: Method,
    /// Learned refinement (loaded once, shared by every worker of the process).
    pub refine: terrainmesh_reconstruct::RefineMode,
    /// The keypoint guard on the refinement (`None`: ship the network's mesh as it is).
    pub guard: Option<terrainmesh_geometry::guard::RefineGuard>,
    /// The 2D segmenter of the vertices' class scores (loaded once, shared).
    pub segment: terrainmesh_reconstruct::SegmentMode,
    /// How the segmenter labels the workers' meshes (Geo Refine sampling or Sem Refine).
    pub semantics: terrainmesh_reconstruct::pipeline::Semantics,
    pub backend: terrainmesh_refine::BackendConfig,
    pub ingest: terrainmesh_ingest::IngestConfig,
    /// Maps whose GLB would be larger get 413 from the merger (default: glTF's 4 GiB).
    pub glb_limit_bytes: u64,
    /// The merge strategy of new maps.
    pub merge: terrainmesh_geometry::merge::MergeKind,
    pub paper: terrainmesh_geometry::merge::PaperMergeConfig,
    /// How the merger cuts maps into 3D Tiles.
    pub tiles: terrainmesh_geometry::tiles::TileParams,
    /// `Access-Control-Allow-Origin` of the merger's HTTP API.
    pub cors_allow_origin: Option<String>,
    /// A map with no keyframe for this long is `idle` (else `live`).
    pub map_idle_after: std::time::Duration,
    /// A map with no keyframe for this long is finished (`None`: only when asked).
    pub map_finish_after: Option<std::time::Duration>,
    /// Configured geodetic origins of maps (others take their first keyframe's).
    pub origins: std::collections::BTreeMap<String, terrainmesh_geometry::geodesy::GeodeticOrigin>,
    /// A folder written by `terrainmesh deploy acl`: the router uses its `router.json5`
    /// (TLS, passwords, access control) and every service its own role's file, so the
    /// in-process system is held to the same policy as a split deployment.
    pub security: Option<PathBuf>,
    /// Bearer tokens the merger's HTTP API requires (none: open).
    pub http_tokens: Option<terrainmesh_merger::auth::HttpTokens>,
    pub http_limits: terrainmesh_runtime::http::HttpLimits,
    pub metrics: Metrics,
}

impl Default for SystemConfig {
    fn default() -> Self {
        let metrics = Metrics::new();
        Self {
            router_endpoint: None,
            http_addr: SocketAddr::from(([127, 0, 0, 1], 0)),
            state_dir: None,
            workers: 2,
            method: Method::Init { grid_n: 32 },
            refine: terrainmesh_reconstruct::RefineMode::DefaultModel,
            guard: Some(Default::default()),
            segment: terrainmesh_reconstruct::SegmentMode::DefaultModel,
            semantics: Default::default(),
            backend: Default::default(),
            ingest: terrainmesh_ingest::IngestConfig {
                metrics: metrics.clone(),
                ..Default::default()
            },
            glb_limit_bytes: terrainmesh_merger::state::GLB_LIMIT_BYTES,
            merge: Default::default(),
            paper: Default::default(),
            origins: Default::default(),
            tiles: Default::default(),
            cors_allow_origin: None,
            map_idle_after: terrainmesh_merger::DEFAULT_MAP_IDLE_AFTER,
            map_finish_after: None,
            security: None,
            http_tokens: None,
            http_limits: Default::default(),
            metrics,
        }
    }
}

/// A started system.
#[derive(Debug)]
pub struct System {
    /// Endpoint the router listens on (drones and more workers connect here).
    pub router_endpoint: String,
    /// Where the HTTP API listens.
    pub http_addr: SocketAddr,
    pub metrics: Metrics,
    trigger: ShutdownTrigger,
    shutdown: Shutdown,
    tasks: Vec<JoinHandle<()>>,
    router: zenoh::Session,
}

/// The in-process services connect to the router's endpoint, so port 0 ("any free port")
/// must become a concrete port first: one the operating system hands out on that address.
fn concrete_endpoint(endpoint: &str) -> Result<String> {
    let Some((prefix, port)) = endpoint.rsplit_once(':') else {
        return Ok(endpoint.to_owned());
    };
    let Some((protocol, host)) = ["tcp/", "tls/"]
        .iter()
        .find_map(|p| Some((p, prefix.strip_prefix(p)?)))
    else {
        return Ok(endpoint.to_owned());
    };
    if port != "0" {
        return Ok(endpoint.to_owned());
    }
    let bound = std::net::TcpListener::bind((host.trim_matches(['[', ']']), 0))
        .with_context(|| format!("finding a free port for {endpoint}"))?;
    Ok(format!("{protocol}{host}:{}", bound.local_addr()?.port()))
}

/// Where in-process services reach a router listening on `endpoint`: a wildcard address
/// (`0.0.0.0`, `[::]`) is reached over loopback, which the router certificate names.
fn loopback_of(endpoint: &str) -> String {
    endpoint
        .replacen("/0.0.0.0:", "/127.0.0.1:", 1)
        .replacen("/[::]:", "/[::1]:", 1)
}

impl System {
    /// Starts the router and every service; returns once HTTP is bound.
    pub async fn start(config: SystemConfig) -> Result<Self> {
        let (mode, segment, backend) = (
            config.refine.clone(),
            config.segment.clone(),
            config.backend.clone(),
        );
        let (refine, segment) = tokio::task::spawn_blocking(move || {
            Ok::<_, terrainmesh_reconstruct::ReconstructError>((
                mode.loaded(&backend)?,
                segment.loaded(&backend)?,
            ))
        })
        .await??;
        let default_endpoint = match config.security {
            Some(_) => "tls/127.0.0.1:0",
            None => "tcp/127.0.0.1:0",
        };
        let endpoint = concrete_endpoint(
            config
                .router_endpoint
                .as_deref()
                .unwrap_or(default_endpoint),
        )?;
        let file = |name: &str| -> Result<Option<PathBuf>> {
            let Some(dir) = &config.security else {
                return Ok(None);
            };
            let path = dir.join(format!("{name}.json5"));
            anyhow::ensure!(
                path.is_file(),
                "{} is missing: run `terrainmesh deploy acl` for this folder",
                path.display()
            );
            Ok(Some(path))
        };
        let router = crate::deploy::router_config_as_found(ZenohConfig::router_from(
            Some(&endpoint),
            file("router")?,
        ))?
        .open()
        .await
        .context("starting the zenoh router")?;
        let (trigger, shutdown) = shutdown_pair();
        let mut tasks = Vec::new();
        let local = loopback_of(&endpoint);
        let client = |role: &str| -> Result<ZenohConfig> {
            Ok(ZenohConfig::client_from(Some(&local), file(role)?))
        };
        // Merger first, so no mesh result is published before it subscribes.
        let (tx, rx) = tokio::sync::oneshot::channel();
        let merger_session = client("merger")?.open().await?;
        let merger_config = terrainmesh_merger::MergerConfig {
            http_addr: config.http_addr,
            state_dir: config.state_dir.clone(),
            metrics: config.metrics.clone(),
            glb_limit_bytes: config.glb_limit_bytes,
            merge: config.merge,
            paper: config.paper,
            origins: config.origins.clone(),
            tiles: config.tiles,
            cors_allow_origin: config.cors_allow_origin.clone(),
            map_idle_after: config.map_idle_after,
            map_finish_after: config.map_finish_after,
            http_tokens: config.http_tokens.clone(),
            http_limits: config.http_limits,
            ..Default::default()
        };
        let sd = shutdown.clone();
        tasks.push(tokio::spawn(async move {
            if let Err(e) =
                terrainmesh_merger::run_with(merger_config, merger_session.clone(), sd, Some(tx))
                    .await
            {
                tracing::error!("merger: {e}");
            }
            let _ = merger_session.close().await;
        }));
        let http_addr = rx
            .await
            .context("the merger did not start its HTTP server")?;
        let worker = client("worker")?;
        for i in 0..config.workers {
            let session = worker.open().await?;
            let wc = terrainmesh_reconstruct::ReconstructConfig {
                worker_id: Some(format!("worker-{i}")),
                method: config.method,
                refine: refine.clone(),
                segment: segment.clone(),
                semantics: config.semantics,
                backend: config.backend.clone(),
                guard: config.guard,
                concurrency: 1,
                metrics: config.metrics.clone(),
                started: Default::default(),
            };
            let sd = shutdown.clone();
            tasks.push(tokio::spawn(async move {
                if let Err(e) = terrainmesh_reconstruct::run(wc, session.clone(), sd).await {
                    tracing::error!("worker: {e}");
                }
                let _ = session.close().await;
            }));
        }
        let session = client("ingest")?.open().await?;
        let mut ic = config.ingest.clone();
        if ic.state_dir.is_none() {
            ic.state_dir = config.state_dir.clone();
        }
        let sd = shutdown.clone();
        tasks.push(tokio::spawn(async move {
            if let Err(e) = terrainmesh_ingest::run(ic, session.clone(), sd).await {
                tracing::error!("ingest: {e}");
            }
            let _ = session.close().await;
        }));
        Ok(Self {
            router_endpoint: endpoint,
            http_addr,
            metrics: config.metrics,
            trigger,
            shutdown,
            tasks,
            router,
        })
    }

    /// A shutdown signal that fires when the system stops.
    pub fn shutdown_signal(&self) -> Shutdown {
        self.shutdown.clone()
    }

    /// Stops every service and the router.
    pub async fn stop(self) {
        self.trigger.trigger();
        for t in self.tasks {
            let _ = t.await;
        }
        let _ = self.router.close().await;
    }
}

#[cfg(test)]
mod tests {
    use super::{concrete_endpoint, loopback_of};

    #[test]
    fn wildcard_listeners_are_reached_over_loopback() {
        assert_eq!(loopback_of("tls/0.0.0.0:7447"), "tls/127.0.0.1:7447");
        assert_eq!(loopback_of("tcp/[::]:7447"), "tcp/[::1]:7447");
        assert_eq!(loopback_of("tcp/10.0.0.2:7447"), "tcp/10.0.0.2:7447");
    }

    #[test]
    fn port_zero_becomes_a_port_that_can_be_bound() {
        let endpoint = concrete_endpoint("tcp/127.0.0.1:0").expect("endpoint");
        let port: u16 = endpoint
            .strip_prefix("tcp/127.0.0.1:")
            .and_then(|p| p.parse().ok())
            .expect("a tcp/127.0.0.1:PORT endpoint");
        assert_ne!(port, 0);
        std::net::TcpListener::bind(("127.0.0.1", port)).expect("the port is free");
        assert_eq!(
            concrete_endpoint("tcp/127.0.0.1:7447").expect("endpoint"),
            "tcp/127.0.0.1:7447"
        );
        assert_eq!(
            concrete_endpoint("udp/127.0.0.1:0").expect("endpoint"),
            "udp/127.0.0.1:0"
        );
        assert!(
            concrete_endpoint("tls/127.0.0.1:0")
                .expect("endpoint")
                .starts_with("tls/127.0.0.1:")
        );
        assert!(
            concrete_endpoint("tcp/[::1]:0")
                .expect("endpoint")
                .starts_with("tcp/[::1]:")
        );
    }
}
