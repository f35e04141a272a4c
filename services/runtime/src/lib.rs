//! What every terrainmesh service shares: zenoh session configuration, cooperative
//! shutdown, and the Prometheus metrics registry.

pub mod http;
pub mod metrics;
pub mod store;

use tokio::sync::watch;

pub use metrics::Metrics;

/// Errors of the runtime helpers.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("no free TCP port on loopback: {0}")]
    Port(#[from] std::io::Error),
}

/// The router endpoint services and drones use when none is given.
pub const DEFAULT_ROUTER_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// For the service binaries: a client session to the router named by the first command
/// line argument (default [`DEFAULT_ROUTER_ENDPOINT`]).
pub async fn client_session_from_args() -> Result<zenoh::Session, RuntimeError> {
    let connect = std::env::args()
        .nth(1)
        .unwrap_or_else(|| DEFAULT_ROUTER_ENDPOINT.into());
    ZenohConfig::client(&connect).open().await
}

/// How a service joins the zenoh network.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct ZenohConfig {
    /// `peer`, `client` or `router`.
    pub mode: String,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// A zenoh configuration file (zenoh's own JSON5 format: TLS, authentication, access
    /// control, ...) to start from; mode and the endpoints above override its own.
    #[serde(default)]
    pub file: Option<std::path::PathBuf>,
    /// Settings applied last, as zenoh's `insert_json5` takes them: (key, JSON5 value).
    #[serde(default)]
    pub overrides: Vec<(String, String)>,
}

impl ZenohConfig {
    /// A router listening on `endpoint` (multicast scouting off).
    pub fn router(endpoint: &str) -> Self {
        Self {
            mode: "router".into(),
            listen: vec![endpoint.into()],
            connect: vec![],
            file: None,
            overrides: Vec::new(),
        }
    }

    /// A client of the router at `endpoint` (multicast scouting off).
    pub fn client(endpoint: &str) -> Self {
        Self {
            mode: "client".into(),
            listen: vec![],
            connect: vec![endpoint.into()],
            file: None,
            overrides: Vec::new(),
        }
    }

    /// Starts from this zenoh configuration file (`None`: zenoh's defaults).
    pub fn with_file(mut self, file: Option<std::path::PathBuf>) -> Self {
        self.file = file;
        self
    }

    /// Sets `key` to `json5_value` after everything else.
    pub fn with_override(mut self, key: &str, json5_value: String) -> Self {
        self.overrides.push((key.to_owned(), json5_value));
        self
    }

    /// The zenoh configuration: the file's (if any), then mode and endpoints, multicast
    /// scouting disabled (terrainmesh never discovers peers by multicast; endpoints are
    /// explicit).
    pub fn to_zenoh(&self) -> Result<zenoh::Config, RuntimeError> {
        let z = |e: Box<dyn std::error::Error + Send + Sync>| RuntimeError::Zenoh(e.to_string());
        let mut c = match &self.file {
            Some(path) => zenoh::Config::from_file(path).map_err(|e| {
                RuntimeError::Zenoh(format!("zenoh configuration {}: {e}", path.display()))
            })?,
            None => zenoh::Config::default(),
        };
        let json = |v: &Vec<String>| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
        c.insert_json5("mode", &format!("\"{}\"", self.mode))
            .map_err(z)?;
        c.insert_json5("scouting/multicast/enabled", "false")
            .map_err(z)?;
        // Endpoints given here replace the file's; none keeps the file's.
        if !self.listen.is_empty() || self.file.is_none() {
            c.insert_json5("listen/endpoints", &json(&self.listen))
                .map_err(z)?;
        }
        if !self.connect.is_empty() || self.file.is_none() {
            c.insert_json5("connect/endpoints", &json(&self.connect))
                .map_err(z)?;
        }
        // Keep retrying a router that is not up yet instead of failing at start, unless the
        // file says otherwise (it changed zenoh's default).
        let timeout_key = "connect/timeout_ms";
        let default_timeout = zenoh::Config::default().get_json(timeout_key).ok();
        if self.file.is_none() || c.get_json(timeout_key).ok() == default_timeout {
            c.insert_json5(timeout_key, "-1").map_err(z)?;
        }
        for (key, value) in &self.overrides {
            c.insert_json5(key, value)
                .map_err(|e| RuntimeError::Zenoh(format!("setting {key} to {value}: {e}")))?;
        }
        Ok(c)
    }

    /// A router: `listen` when given; otherwise the file's endpoints, or the default one.
    pub fn router_from(listen: Option<&str>, file: Option<std::path::PathBuf>) -> Self {
        let mut c = Self::router(listen.unwrap_or(DEFAULT_ROUTER_ENDPOINT));
        if listen.is_none() && file.is_some() {
            c.listen.clear();
        }
        c.with_file(file)
    }

    /// A client: `connect` when given; otherwise the file's endpoints, or the default one.
    pub fn client_from(connect: Option<&str>, file: Option<std::path::PathBuf>) -> Self {
        let mut c = Self::client(connect.unwrap_or(DEFAULT_ROUTER_ENDPOINT));
        if connect.is_none() && file.is_some() {
            c.connect.clear();
        }
        c.with_file(file)
    }

    /// Opens a session.
    pub async fn open(&self) -> Result<zenoh::Session, RuntimeError> {
        zenoh::open(self.to_zenoh()?)
            .await
            .map_err(|e| RuntimeError::Zenoh(e.to_string()))
    }
}

/// A free TCP port on 127.0.0.1 (the OS picks it: bind port 0, read it, release it).
pub fn free_loopback_port() -> Result<u16, RuntimeError> {
    let l = std::net::TcpListener::bind("127.0.0.1:0")?;
    Ok(l.local_addr()?.port())
}

/// The sending half of a shutdown signal.
#[derive(Debug, Clone)]
pub struct ShutdownTrigger(watch::Sender<bool>);

/// A cloneable shutdown signal that services select on.
#[derive(Debug, Clone)]
pub struct Shutdown(watch::Receiver<bool>);

/// A new trigger and its signal.
pub fn shutdown_pair() -> (ShutdownTrigger, Shutdown) {
    let (tx, rx) = watch::channel(false);
    (ShutdownTrigger(tx), Shutdown(rx))
}

impl ShutdownTrigger {
    pub fn trigger(&self) {
        let _ = self.0.send(true);
    }
}

impl Shutdown {
    /// Resolves once shutdown was triggered (or its trigger dropped).
    pub async fn wait(&mut self) {
        while !*self.0.borrow() {
            if self.0.changed().await.is_err() {
                return;
            }
        }
    }
}

/// Logging for the service binaries: `RUST_LOG` filter, default `info`.
pub fn init_tracing() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
}

/// Resolves on Ctrl-C (SIGINT) or SIGTERM (what `docker stop` and systemd send).
pub async fn termination() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    r = tokio::signal::ctrl_c() => if let Err(e) = r {
                        tracing::error!("waiting for Ctrl-C: {e}");
                    },
                    _ = term.recv() => {},
                }
                return;
            }
            Err(e) => tracing::error!("cannot wait for SIGTERM: {e}"),
        }
    }
    if let Err(e) = tokio::signal::ctrl_c().await {
        tracing::error!("waiting for Ctrl-C: {e}");
    }
}

/// A shutdown signal triggered by Ctrl-C or SIGTERM (needs a tokio runtime).
pub fn ctrl_c_shutdown() -> Shutdown {
    let (trigger, shutdown) = shutdown_pair();
    tokio::spawn(async move {
        termination().await;
        tracing::info!("termination signal: draining");
        trigger.trigger();
    });
    shutdown
}

/// Files with extension `ext` in the sub-folders of `dir` (one level), sorted by path.
pub fn files_in_subdirs(
    dir: &std::path::Path,
    sub: Option<&str>,
    ext: &str,
) -> Vec<std::path::PathBuf> {
    let mut out: Vec<std::path::PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.path().is_dir())
        .flat_map(|e| {
            let d = match sub {
                Some(s) => e.path().join(s),
                None => e.path(),
            };
            std::fs::read_dir(d)
                .into_iter()
                .flatten()
                .flatten()
                .map(|f| f.path())
        })
        .filter(|p| p.extension().and_then(|x| x.to_str()) == Some(ext))
        .collect();
    out.sort();
    out
}
