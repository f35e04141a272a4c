//! The reconstruction worker: stateless, run as many as needed. It announces itself with a
//! liveliness token, serves reconstruction requests on its own queryable, runs the stage
//! pipeline, publishes the `LocalMesh` (or a `MeshFailure` for a keyframe that cannot be
//! reconstructed) with blocking congestion control (never dropped under load), then
//! answers the request.
//!
//! Shutdown drains: the worker stops taking jobs (undeclares its queryable), finishes the
//! ones it holds, and only then drops its liveliness token.

pub mod pipeline;

use pipeline::{Pipeline, PipelineOutput, Semantics};
use std::path::PathBuf;
use std::sync::Arc;
use terrainmesh_geometry::guard::RefineGuard;
use terrainmesh_geometry::keyframe::LocalMesh;
use terrainmesh_geometry::reconstruct::Method;
use terrainmesh_proto::codec::{self, MeshResult};
use terrainmesh_proto::{ErrorCode, keys};
use terrainmesh_refine::{BackendConfig, OnnxModel, Refiner, Segmenter};
use terrainmesh_runtime::{Metrics, Shutdown};
use tokio::sync::Semaphore;
use tracing::{Instrument, info, warn};

/// Which learned model (refinement or segmenter) the worker runs.
#[derive(Debug, Default)]
pub enum ModelMode<M> {
    /// None: the refinement mode publishes the initialized mesh; the segment mode, meshes
    /// without class scores.
    Off,
    /// The committed model (`terrainmesh_refine::DEFAULT_MODEL_ONNX`,
    /// `terrainmesh_refine::segment::DEFAULT_SEGMENTER_ONNX`).
    #[default]
    DefaultModel,
    /// An ONNX file following the model's contract.
    File(PathBuf),
    /// A model already loaded (shared by the workers of one process).
    Loaded(Arc<M>),
}

impl<M> Clone for ModelMode<M> {
    fn clone(&self) -> Self {
        match self {
            Self::Off => Self::Off,
            Self::DefaultModel => Self::DefaultModel,
            Self::File(p) => Self::File(p.clone()),
            Self::Loaded(m) => Self::Loaded(m.clone()),
        }
    }
}

/// Which learned refinement model the worker runs after initialization.
pub type RefineMode = ModelMode<Refiner>;
/// Which 2D segmenter gives the worker's meshes their class scores.
pub type SegmentMode = ModelMode<Segmenter>;

impl<M: OnnxModel> ModelMode<M> {
    /// Loads the model (validating its contract), or `None` for [`ModelMode::Off`].
    pub fn load(&self, backend: &BackendConfig) -> Result<Option<Arc<M>>, ReconstructError> {
        let model = |e: terrainmesh_refine::RefineError| ReconstructError::Model(e.to_string());
        Ok(match self {
            ModelMode::Off => None,
            ModelMode::DefaultModel => {
                Some(Arc::new(M::default_model(backend.clone()).map_err(model)?))
            }
            ModelMode::File(p) => Some(Arc::new(M::from_file(p, backend.clone()).map_err(model)?)),
            ModelMode::Loaded(r) => Some(r.clone()),
        })
    }

    /// The loaded form of this mode (shared by the workers of one process).
    pub fn loaded(&self, backend: &BackendConfig) -> Result<Self, ReconstructError> {
        Ok(match self.load(backend)? {
            Some(m) => ModelMode::Loaded(m),
            None => ModelMode::Off,
        })
    }
}

/// Worker settings.
#[derive(Debug, Clone)]
pub struct ReconstructConfig {
    /// Stable id (default: the zenoh session id).
    pub worker_id: Option<String>,
    /// Mesh method of the pipeline's init stage when no model refines. A refining
    /// worker runs the initialization its model was trained on (the model's
    /// `terrainmesh.init`, [`terrainmesh_refine::ModelContract::init_method`]).
    pub method: Method,
    /// Learned refinement after the init stage (on by default, with the committed model).
    pub refine: RefineMode,
    /// The keypoint guard on the refinement (on by default; `None` ships every
    /// refinement as the network made it).
    pub guard: Option<RefineGuard>,
    /// The 2D segmenter whose classes every vertex gets (on by default, the committed
    /// one).
    pub segment: SegmentMode,
    /// How the segmenter labels the mesh (default [`Semantics::default`]); Sem Refine
    /// needs a segmenter with the stage, checked when the worker starts.
    pub semantics: Semantics,
    pub backend: BackendConfig,
    /// Keyframes reconstructed at once (each on a blocking thread).
    pub concurrency: usize,
    pub metrics: Metrics,
    /// Set once the model is loaded and the worker takes jobs (`/readyz`).
    pub started: Arc<std::sync::atomic::AtomicBool>,
}

impl Default for ReconstructConfig {
    fn default() -> Self {
        Self {
            worker_id: None,
            method: Method::Init { grid_n: 32 },
            refine: RefineMode::DefaultModel,
            guard: Some(RefineGuard::default()),
            segment: SegmentMode::DefaultModel,
            semantics: Semantics::default(),
            backend: BackendConfig::default(),
            concurrency: 1,
            metrics: Metrics::new(),
            started: Default::default(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ReconstructError {
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("refinement model: {0}")]
    Model(String),
}

fn z(e: impl std::fmt::Display) -> ReconstructError {
    ReconstructError::Zenoh(e.to_string())
}

/// Runs the worker until `shutdown`.
pub async fn run(
    config: ReconstructConfig,
    session: zenoh::Session,
    mut shutdown: Shutdown,
) -> Result<(), ReconstructError> {
    let worker_id = config
        .worker_id
        .clone()
        .unwrap_or_else(|| session.zid().to_string());
    // Load (and check) the model before announcing the worker, so a bad model never
    // takes work.
    let (mode, segment, backend) = (
        config.refine.clone(),
        config.segment.clone(),
        config.backend.clone(),
    );
    let (refiner, segmenter) =
        tokio::task::spawn_blocking(move || Ok((mode.load(&backend)?, segment.load(&backend)?)))
            .await
            .map_err(|e| ReconstructError::Model(format!("loading thread: {e}")))?
            .map_err(|e: ReconstructError| e)?;
    let init_method = refiner
        .as_ref()
        .map_or(config.method, |r| r.contract().init_method());
    let pipeline = match &refiner {
        Some(r) => Pipeline::refining(r.clone(), config.guard),
        None => Pipeline::standard(config.method),
    };
    let pipeline = Arc::new(match &segmenter {
        Some(s) => pipeline
            .with_segmentation(s.clone(), config.semantics)
            .map_err(|e| ReconstructError::Model(e.to_string()))?,
        None => pipeline,
    });
    let model_id = refiner.as_ref().map(|r| r.model_id().to_string());
    let segmenter_id = segmenter.as_ref().map(|s| s.model_id().to_string());
    let queryable = session
        .declare_queryable(keys::worker_queue(&worker_id))
        .await
        .map_err(z)?;
    let token = session
        .liveliness()
        .declare_token(keys::worker_token(&worker_id))
        .await
        .map_err(z)?;
    config
        .started
        .store(true, std::sync::atomic::Ordering::SeqCst);
    info!(worker = %worker_id, method = %init_method.name(), model = model_id.as_deref().unwrap_or("none"), segmenter = segmenter_id.as_deref().unwrap_or("none"), "reconstruction worker ready");
    let permits = Arc::new(Semaphore::new(config.concurrency.max(1)));
    let mut running = tokio::task::JoinSet::new();
    loop {
        // Reap finished jobs as we go (their results are logged inside).
        while running.try_join_next().is_some() {}
        let query = tokio::select! {
            _ = shutdown.wait() => break,
            q = queryable.recv_async() => match q {
                Ok(q) => q,
                Err(_) => break,
            },
        };
        let Ok(permit) = permits.clone().acquire_owned().await else {
            break;
        };
        let (session, pipeline, metrics, worker_id) = (
            session.clone(),
            pipeline.clone(),
            config.metrics.clone(),
            worker_id.clone(),
        );
        running.spawn(async move {
            let _permit = permit;
            let result = handle(
                &session,
                &pipeline,
                &metrics,
                &worker_id,
                query.payload().map(|p| p.to_bytes().to_vec()),
            )
            .await;
            let reply = codec::encode_reconstruct_reply(&worker_id, &result);
            if let Err(e) = query.reply(query.key_expr().clone(), reply).await {
                warn!(worker = %worker_id, "reply failed: {e}");
            }
        });
    }
    if let Err(e) = queryable.undeclare().await {
        warn!(worker = %worker_id, "undeclaring the work queryable: {e}");
    }
    let held = running.len();
    if held > 0 {
        info!(worker = %worker_id, held, "draining: finishing the jobs in hand");
    }
    while let Some(r) = running.join_next().await {
        if let Err(e) = r {
            warn!(worker = %worker_id, "a job task ended abnormally: {e}");
        }
    }
    if let Err(e) = token.undeclare().await {
        warn!(worker = %worker_id, "undeclaring the liveliness token: {e}");
    }
    info!(worker = %worker_id, "reconstruction worker stopped");
    Ok(())
}

/// One request: decode, reconstruct, publish. `Ok` once a result (mesh or final failure)
/// was published; `Err` when ingest should try again elsewhere.
async fn handle(
    session: &zenoh::Session,
    pipeline: &Arc<Pipeline>,
    metrics: &Metrics,
    worker_id: &str,
    payload: Option<Vec<u8>>,
) -> Result<(), String> {
    let payload = payload.ok_or("request without payload")?;
    let job = codec::decode_request(&payload).map_err(|e| e.to_string())?;
    let kf = job.keyframe;
    let span = tracing::info_span!("keyframe", map = %kf.id.map_id, drone = %kf.id.drone_id, drone_seq = kf.id.drone_seq, map_seq = job.map_seq, worker = %worker_id);
    async move {
        let t = std::time::Instant::now();
        let p = pipeline.clone();
        let kf2 = kf.clone();
        let out = tokio::task::spawn_blocking(move || p.run(&kf2))
            .await
            .map_err(|e| format!("worker thread: {e}"))?;
        let result = match out {
            Ok(PipelineOutput {
                mesh,
                grid_n,
                method,
                model_id,
                guard,
                class_logits: _,
                segmenter_id,
                semantics: _,
                timings,
            }) => {
                if let Some(d) = guard {
                    let reason = if d.accepted { "accepted" } else { "fallback" };
                    metrics
                        .refine_outcomes
                        .get_or_create(&terrainmesh_runtime::metrics::ReasonLabel {
                            reason: reason.into(),
                        })
                        .inc();
                    metrics
                        .refine_anchored_vertices
                        .inc_by(d.anchored_vertices as u64);
                    metrics
                        .refine_despiked_vertices
                        .inc_by(d.despiked_vertices as u64);
                    if let Some(e) = &d.correction_error {
                        tracing::warn!(error = %e, "keypoint correction failed: the refined mesh ships uncorrected");
                    }
                    if d.accepted {
                        metrics
                            .refine_corrections
                            .get_or_create(&terrainmesh_runtime::metrics::ReasonLabel {
                                reason: d.correction_reason().into(),
                            })
                            .inc();
                    }
                }
                metrics
                    .reconstruction_seconds
                    .observe(t.elapsed().as_secs_f64());
                metrics
                    .reconstructed
                    .get_or_create(&terrainmesh_runtime::metrics::WorkerLabel {
                        worker: worker_id.to_string(),
                    })
                    .inc();
                MeshResult::Mesh(Box::new(LocalMesh {
                    id: kf.id.clone(),
                    map_seq: job.map_seq,
                    capture_time_ns: kf.capture_time_ns,
                    world_from_camera: kf.world_from_camera,
                    intrinsics: kf.intrinsics,
                    grid_n,
                    mesh_camera_m: mesh,
                    timings,
                    method,
                    worker_id: worker_id.to_string(),
                    model_id,
                    segmenter_id,
                    geodetic_origin: kf.geodetic_origin,
                }))
            }
            Err(e) => {
                metrics.reconstruction_failures.inc();
                warn!("reconstruction failed: {e}");
                MeshResult::Failure {
                    map_id: kf.id.map_id.clone(),
                    map_seq: job.map_seq,
                    code: ErrorCode::ReconstructionFailed,
                    reason: e.to_string(),
                }
            }
        };
        session
            .put(
                keys::mesh(&kf.id.map_id, job.map_seq),
                codec::encode_mesh_result(&result),
            )
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .await
            .map_err(|e| format!("publishing the mesh: {e}"))?;
        tracing::debug!(
            ms = t.elapsed().as_secs_f64() * 1e3,
            "keyframe reconstructed"
        );
        Ok(())
    }
    .instrument(span)
    .await
}
