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

#[derive(Debug, Clone)]
struct ServiceState {
    metrics: Metrics,
    readiness: Readiness,
}

async fn render_metrics(State(s): State<ServiceState>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        s.metrics.render(),
    )
        .into_response()
}

async fn readyz(State(s): State<ServiceState>) -> Response {
    let problems = s.readiness.problems().await;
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

/// `/metrics`, `/healthz` and `/readyz`, to merge into a service's own router.
pub fn service_routes<S: Clone + Send + Sync + 'static>(
    metrics: Metrics,
    readiness: Readiness,
) -> Router<S> {
    Router::new()
        .route("/metrics", get(render_metrics))
        .route("/healthz", get(|| async { "ok" }))
        .route("/readyz", get(readyz))
        .with_state(ServiceState { metrics, readiness })
}

/// Serves [`service_routes`] on an already bound listener until `shutdown`.
pub async fn serve(
    listener: tokio::net::TcpListener,
    metrics: Metrics,
    readiness: Readiness,
    mut shutdown: crate::Shutdown,
) -> std::io::Result<()> {
    let app: Router = service_routes(metrics, readiness);
    axum::serve(listener, app)
        .with_graceful_shutdown(async move { shutdown.wait().await })
        .await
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
