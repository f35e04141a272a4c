//! Prometheus metrics of all services (one registry per process).

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;
use std::sync::{Arc, Mutex};

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ReasonLabel {
    pub reason: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct MapLabel {
    pub map: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct WorkerLabel {
    pub worker: String,
}

/// Every metric terrainmesh exports. Cheap to clone (shared handles).
#[derive(Clone, Debug)]
pub struct Metrics {
    registry: Arc<Mutex<Registry>>,
    /// Keyframes accepted by ingest.
    pub keyframes_accepted: Counter,
    /// Keyframes rejected by ingest, by reason (error code label).
    pub keyframes_rejected: Family<ReasonLabel, Counter>,
    /// Keyframes waiting for a worker.
    pub dispatch_queue_depth: Gauge,
    /// Keyframes sent to a worker and not answered yet.
    pub dispatch_in_flight: Gauge,
    /// Dispatches retried (worker gone, timed out or failed).
    pub dispatch_retries: Counter,
    /// Live reconstruction workers seen by ingest.
    pub workers_live: Gauge,
    /// Keyframes reconstructed, by worker.
    pub reconstructed: Family<WorkerLabel, Counter>,
    /// Reconstruction failures in workers.
    pub reconstruction_failures: Counter,
    /// Per-keyframe reconstruction time in the worker, seconds.
    pub reconstruction_seconds: Histogram,
    /// Refinement outcomes in workers: `accepted`, or `fallback` when the guard kept
    /// the initialized mesh because the refined one contradicted the keypoints.
    pub refine_outcomes: Family<ReasonLabel, Counter>,
    /// Vertices the guard's anchoring put back at their initialized position (init
    /// already fitted their keypoints), summed over keyframes.
    pub refine_anchored_vertices: Counter,
    /// Vertices the guard's despiking moved to their neighbours' mean (the refinement
    /// dragged them far across the image), summed over keyframes.
    pub refine_despiked_vertices: Counter,
    /// The guard's keypoint correction per refined keyframe (reason label): `applied`,
    /// `not_run` (too few keypoints on the mesh) or `solver_error` (the mesh shipped
    /// uncorrected).
    pub refine_corrections: Family<ReasonLabel, Counter>,
    /// Mesh results received by the merger but not yet applied (waiting for a gap).
    pub merge_pending: Gauge,
    /// Map versions.
    pub map_version: Family<MapLabel, Gauge>,
    /// Mesh results the merger ignored (duplicates or undecodable).
    pub merge_ignored: Family<ReasonLabel, Counter>,
    /// Storage operations that failed, by operation (nothing failed is acknowledged).
    pub storage_errors: Family<ReasonLabel, Counter>,
    /// Accepted keyframes ingest still holds: not yet durably in their map.
    pub retained_keyframes: Gauge,
    /// Results sent again because the merger had not acknowledged them in time, or
    /// asked for them (reason label `ack_timeout` or `repair`).
    pub redeliveries: Family<ReasonLabel, Counter>,
    /// Sequence numbers the merger asked ingest to send again (gaps in a map).
    pub repairs_requested: Counter,
    /// Heap bytes of each map's geometry and records in the merger (updated every second).
    pub map_heap_bytes: Family<MapLabel, Gauge>,
    /// HTTP requests refused before any handler ran, by reason (`no_token`,
    /// `invalid_token`, `forbidden_map`, `too_large`, `timeout`, `connections`).
    pub http_refused: Family<ReasonLabel, Counter>,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    pub fn new() -> Self {
        let mut r = Registry::with_prefix("terrainmesh");
        let m = Self {
            registry: Arc::new(Mutex::new(Registry::default())),
            keyframes_accepted: Counter::default(),
            keyframes_rejected: Family::default(),
            dispatch_queue_depth: Gauge::default(),
            dispatch_in_flight: Gauge::default(),
            dispatch_retries: Counter::default(),
            workers_live: Gauge::default(),
            reconstructed: Family::default(),
            reconstruction_failures: Counter::default(),
            reconstruction_seconds: Histogram::new([
                0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
            ]),
            refine_outcomes: Family::default(),
            refine_anchored_vertices: Counter::default(),
            refine_despiked_vertices: Counter::default(),
            refine_corrections: Family::default(),
            merge_pending: Gauge::default(),
            map_version: Family::default(),
            merge_ignored: Family::default(),
            storage_errors: Family::default(),
            retained_keyframes: Gauge::default(),
            redeliveries: Family::default(),
            repairs_requested: Counter::default(),
            map_heap_bytes: Family::default(),
            http_refused: Family::default(),
        };
        r.register(
            "keyframes_accepted",
            "Keyframes accepted by ingest",
            m.keyframes_accepted.clone(),
        );
        r.register(
            "keyframes_rejected",
            "Keyframes rejected by ingest, by reason",
            m.keyframes_rejected.clone(),
        );
        r.register(
            "dispatch_queue_depth",
            "Keyframes waiting for a reconstruction worker",
            m.dispatch_queue_depth.clone(),
        );
        r.register(
            "dispatch_in_flight",
            "Keyframes dispatched and not answered yet",
            m.dispatch_in_flight.clone(),
        );
        r.register(
            "dispatch_retries",
            "Dispatches retried after a worker failed, timed out or left",
            m.dispatch_retries.clone(),
        );
        r.register(
            "workers_live",
            "Live reconstruction workers",
            m.workers_live.clone(),
        );
        r.register(
            "reconstructed",
            "Keyframes reconstructed, by worker",
            m.reconstructed.clone(),
        );
        r.register(
            "reconstruction_failures",
            "Keyframes a worker failed to reconstruct",
            m.reconstruction_failures.clone(),
        );
        r.register(
            "reconstruction_seconds",
            "Per-keyframe reconstruction time in the worker",
            m.reconstruction_seconds.clone(),
        );
        r.register(
            "refine_outcomes",
            "Refinements accepted, or replaced by the initialized mesh by the keypoint guard (reason label)",
            m.refine_outcomes.clone(),
        );
        r.register(
            "refine_anchored_vertices",
            "Refined vertices put back at init because init already fitted their keypoints",
            m.refine_anchored_vertices.clone(),
        );
        r.register(
            "refine_despiked_vertices",
            "Refined vertices moved to their neighbours' mean because the refinement dragged them far across the image",
            m.refine_despiked_vertices.clone(),
        );
        r.register(
            "refine_corrections",
            "Refined keyframes by what the keypoint correction did: applied, not_run or solver_error (reason label)",
            m.refine_corrections.clone(),
        );
        r.register(
            "merge_pending",
            "Mesh results buffered until earlier map sequence numbers arrive",
            m.merge_pending.clone(),
        );
        r.register("map_version", "Version of each map", m.map_version.clone());
        r.register(
            "merge_ignored",
            "Mesh results the merger ignored, by reason",
            m.merge_ignored.clone(),
        );
        r.register(
            "storage_errors",
            "Storage operations that failed, by operation",
            m.storage_errors.clone(),
        );
        r.register(
            "retained_keyframes",
            "Accepted keyframes ingest holds until the merger has durably applied them",
            m.retained_keyframes.clone(),
        );
        r.register(
            "redeliveries",
            "Keyframes dispatched again because their result was not acknowledged (reason label)",
            m.redeliveries.clone(),
        );
        r.register(
            "repairs_requested",
            "Map sequence numbers the merger asked to be sent again",
            m.repairs_requested.clone(),
        );
        r.register(
            "map_heap_bytes",
            "Heap bytes of each map's geometry and frame records in the merger",
            m.map_heap_bytes.clone(),
        );
        r.register(
            "http_refused",
            "HTTP requests refused before any handler ran, by reason",
            m.http_refused.clone(),
        );
        Self {
            registry: Arc::new(Mutex::new(r)),
            ..m
        }
    }

    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        let mut out = String::new();
        if let Ok(r) = self.registry.lock() {
            let _ = prometheus_client::encoding::text::encode(&mut out, &r);
        }
        out
    }

    /// Counts a failed storage operation.
    pub fn storage_error(&self, operation: &str) {
        self.storage_errors
            .get_or_create(&ReasonLabel {
                reason: operation.into(),
            })
            .inc();
    }

    /// Counts an HTTP request refused for `reason`.
    pub fn http_refuse(&self, reason: &str) {
        self.http_refused
            .get_or_create(&ReasonLabel {
                reason: reason.into(),
            })
            .inc();
    }

    pub fn reject(&self, reason: &str) {
        self.keyframes_rejected
            .get_or_create(&ReasonLabel {
                reason: reason.into(),
            })
            .inc();
    }
}
