//! What every service serves over HTTP: `/metrics` (Prometheus text), `/healthz` (the
//! process is alive: always `ok`) and `/readyz` (200 `ready`, or 503 with a JSON list of
//! what is not: zenoh has no router, the store does not take writes, the service has not
//! finished starting, e.g. its model is still loading).

use crate::Metrics;
use crate::store::Store;
use axum::Router;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// What `/readyz` checks.
#[derive(Debug, Clone)]
pub struct Readiness {
    /// The service's zenoh session (ready: connected to at least one router, or a router
    /// or peer itself).
    pub session: zenoh::Session,
    /// The service's durable store, if it has one (ready: an empty transaction commits).
    pub store: Arc<std::sync::Mutex<Option<Arc<Store>>>>,
    /// Set by the service once it has started (model loaded, subscriptions declared).
    pub started: Arc<AtomicBool>,
    /// Whether the session must reach a router to be useful (client mode).
    pub needs_router: bool,
}

impl Readiness {
    pub fn new(session: zenoh::Session, store: Option<Arc<Store>>) -> Self {
        Self {
            session,
            store: Arc::new(std::sync::Mutex::new(store)),
            started: Arc::new(AtomicBool::new(false)),
            needs_router: true,
        }
    }

    /// Names the store to check (once the service has opened it).
    pub fn set_store(&self, store: Option<Arc<Store>>) {
        *self.store.lock().unwrap_or_else(|p| p.into_inner()) = store;
    }

    /// Marks the service started.
    pub fn set_started(&self) {
        self.started.store(true, Ordering::SeqCst);
    }

    /// What is not ready (empty: ready).
    pub async fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        if !self.started.load(Ordering::SeqCst) {
            out.push("starting".to_string());
        }
        let info = self.session.info();
        if self.needs_router && info.routers_zid().await.next().is_none() {
            out.push("zenoh: not connected to a router".to_string());
        }
        let store = self.store.lock().unwrap_or_else(|p| p.into_inner()).clone();
        if let Some(store) = &store {
            let s = store.clone();
            let writable = tokio::task::spawn_blocking(move || s.writable())
                .await
                .unwrap_or(false);
            if !writable {
                out.push(format!("storage {}: writes fail", store.path().display()));
            }
        }
        out
    }
}

async fn render_metrics(State(metrics): State<Metrics>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        metrics.render(),
    )
        .into_response()
}

async fn readyz(State(readiness): State<Readiness>) -> Response {
    let problems = readiness.problems().await;
    if problems.is_empty() {
        (StatusCode::OK, "ready").into_response()
    } else {
        (
            StatusCode::SERVICE_UNAVAILABLE,
            axum::Json(serde_json::json!({ "not_ready": problems })),
        )
            .into_response()
    }
}

/// `/healthz` and `/readyz` (a service whose `/metrics` is on another address).
pub fn health_routes<S: Clone + Send + Sync + 'static>(readiness: Readiness) -> Router<S> {
    Router::new()
        .route("/healthz", get(|| async { "ok" }))
        .route("/readyz", get(readyz))
        .with_state(readiness)
}

/// `/metrics`, `/healthz` and `/readyz`, to merge into a service's own router.
pub fn service_routes<S: Clone + Send + Sync + 'static>(
    metrics: Metrics,
    readiness: Readiness,
) -> Router<S> {
    Router::new()
        .route("/metrics", get(render_metrics))
        .with_state(metrics)
        .merge(health_routes(readiness))
}

/// Limits of every terrainmesh HTTP server: a slow or hostile client holds at most one
/// connection slot, for a bounded time, with bounded buffers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HttpLimits {
    /// A request head not complete this long after the connection opened or its previous
    /// response ended closes the connection (slow-loris).
    pub header_read_timeout: std::time::Duration,
    /// Largest request head (request line and headers), bytes; larger get 431.
    pub max_header_bytes: usize,
    /// Most header fields in a request; more get 431.
    pub max_headers: usize,
    /// Connections served at once; more are closed as they arrive (and counted).
    pub max_connections: usize,
    /// A handler that has not produced its response head after this long gets 503 (a
    /// streamed body, such as a GLB download or an event stream, is not cut).
    pub handler_timeout: std::time::Duration,
}

impl Default for HttpLimits {
    fn default() -> Self {
        Self {
            header_read_timeout: std::time::Duration::from_secs(10),
            max_header_bytes: 16 * 1024,
            max_headers: 64,
            max_connections: 1024,
            handler_timeout: std::time::Duration::from_secs(120),
        }
    }
}

/// Serves `app` on an already bound listener until `shutdown` with [`HttpLimits`]
/// (hyper HTTP/1.1 with a timer, so the head timeout applies). On shutdown it stops
/// accepting, lets every connection finish its response, and returns once all are closed.
pub async fn serve_router(
    listener: tokio::net::TcpListener,
    app: Router,
    limits: HttpLimits,
    metrics: Metrics,
    mut shutdown: crate::Shutdown,
) -> std::io::Result<()> {
    use hyper_util::rt::{TokioIo, TokioTimer};
    let timeouts = metrics.clone();
    let app = app.layer(axum::middleware::from_fn(
        move |req: axum::extract::Request, next: axum::middleware::Next| {
            let timeouts = timeouts.clone();
            async move {
                match tokio::time::timeout(limits.handler_timeout, next.run(req)).await {
                    Ok(r) => r,
                    Err(_) => {
                        timeouts.http_refuse("timeout");
                        (
                            StatusCode::SERVICE_UNAVAILABLE,
                            axum::Json(serde_json::json!({
                                "error": format!("no answer within {:?}", limits.handler_timeout)
                            })),
                        )
                            .into_response()
                    }
                }
            }
        },
    ));
    let slots = Arc::new(tokio::sync::Semaphore::new(limits.max_connections.max(1)));
    let mut connections = tokio::task::JoinSet::new();
    loop {
        tokio::select! {
            _ = shutdown.wait() => break,
            Some(done) = connections.join_next(), if !connections.is_empty() => {
                if let Err(e) = done {
                    tracing::error!("HTTP connection task: {e}");
                }
            }
            accepted = listener.accept() => {
                let (stream, peer) = match accepted {
                    Ok(x) => x,
                    Err(e) => {
                        // Out of file descriptors and the like: back off, keep serving.
                        tracing::warn!("HTTP accept: {e}");
                        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
                        continue;
                    }
                };
                let Ok(slot) = slots.clone().try_acquire_owned() else {
                    metrics.http_refuse("connections");
                    tracing::warn!("HTTP: {peer} refused, {} connections open", limits.max_connections);
                    drop(stream);
                    continue;
                };
                let service = hyper_util::service::TowerToHyperService::new(app.clone());
                let mut stop = shutdown.clone();
                connections.spawn(async move {
                    let _slot = slot;
                    let mut builder = hyper::server::conn::http1::Builder::new();
                    builder
                        .timer(TokioTimer::new())
                        .header_read_timeout(limits.header_read_timeout)
                        .max_headers(limits.max_headers)
                        // hyper's read buffer must hold at least 8 KiB.
                        .max_buf_size(limits.max_header_bytes.max(8192));
                    let conn = builder.serve_connection(TokioIo::new(stream), service);
                    let mut conn = std::pin::pin!(conn);
                    let result = tokio::select! {
                        r = conn.as_mut() => r,
                        _ = stop.wait() => {
                            conn.as_mut().graceful_shutdown();
                            conn.await
                        }
                    };
                    if let Err(e) = result {
                        tracing::debug!("HTTP connection from {peer}: {e}");
                    }
                });
            }
        }
    }
    drop(listener);
    while let Some(done) = connections.join_next().await {
        if let Err(e) = done {
            tracing::error!("HTTP connection task: {e}");
        }
    }
    Ok(())
}

/// Serves [`service_routes`] on an already bound listener until `shutdown`.
pub async fn serve(
    listener: tokio::net::TcpListener,
    metrics: Metrics,
    readiness: Readiness,
    shutdown: crate::Shutdown,
) -> std::io::Result<()> {
    let app: Router = service_routes(metrics.clone(), readiness);
    serve_router(listener, app, HttpLimits::default(), metrics, shutdown).await
}

/// Binds `addr` (port 0: any free port) and serves in the background; returns the bound
/// address. For the `--metrics-addr` of ingest and workers.
pub async fn spawn_service_http(
    addr: SocketAddr,
    metrics: Metrics,
    readiness: Readiness,
    shutdown: crate::Shutdown,
) -> std::io::Result<(SocketAddr, tokio::task::JoinHandle<std::io::Result<()>>)> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let bound = listener.local_addr()?;
    Ok((
        bound,
        tokio::spawn(serve(listener, metrics, readiness, shutdown)),
    ))
}
