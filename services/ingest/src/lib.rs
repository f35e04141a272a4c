//! Keyframe ingest: accepts keyframes from any number of drones, validates them, answers
//! each with an acknowledgement (its per-map sequence number) or a specific rejection, and
//! holds every accepted keyframe until the merger reports it durably applied.
//!
//! The promise: a keyframe acknowledged to a drone is in the journal ([`journal`]) before the
//! reply leaves, and leaves the journal only when the merger's watermark (`MapUpdate.
//! durable_seq`, published after each change and every second) passes it. In between the
//! [`scheduler`] sends it to a worker, again after a worker failure, timeout or death, again
//! when its result is not acknowledged within `ack_timeout` (lost on the way, or the merger
//! was down), and at once when the merger asks for it (`RepairRequest`: a gap in its map).
//! Results are idempotent (the merger applies each sequence number once), so sending one
//! twice is harmless.
//!
//! Dispatch: zenoh has no queue groups, so workers announce themselves with liveliness
//! tokens and ingest sends each job as a query to one worker's own queryable.
//!
//! Back-pressure: `ERROR_CODE_OVERLOADED` when `queue_capacity` keyframes wait for a worker
//! or `retained_capacity` are not yet in their maps; the drone retries. Keyframes already
//! accepted are never dropped.
//!
//! Retries: a keyframe sent again with the same (map, drone, drone_session, drone_seq) and
//! the same bytes (sha256) gets the sequence number it already has; the same ids with
//! other bytes get `ERROR_CODE_DUPLICATE`. Storage errors: `ERROR_CODE_INTERNAL`, and
//! nothing is acknowledged.
//!
//! Limits (before anything reaches a worker): a drone over its rate ([`limits`]) gets
//! `ERROR_CODE_RATE_LIMITED` before its payload is read; a payload above
//! `keyframe_limits.max_payload_bytes` gets `ERROR_CODE_TOO_LARGE` before it is decoded,
//! and so do images whose intrinsics or header promise more than `max_pixels` and more
//! than `max_keypoints` keypoints; with `verify_images` every PNG/JPEG is decoded once
//! (within the pixel limit) so that a truncated or corrupted image is
//! `ERROR_CODE_BAD_IMAGE` at ingest.

pub mod journal;
pub mod limits;
pub mod scheduler;

use journal::Journal;
use scheduler::{Admission, Assignment, DedupKey, GiveUp, Limits, Outcome, Scheduler};
use sha2::Digest;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use terrainmesh_geometry::keyframe::{Keyframe, KeyframeId};
use terrainmesh_proto::codec::{self, MeshResult, ReconstructJob, WireError};
use terrainmesh_proto::{ErrorCode, keys};
use terrainmesh_runtime::metrics::ReasonLabel;
use terrainmesh_runtime::{Metrics, Shutdown};
use tokio::sync::Notify;
use tracing::{Instrument, debug, error, info, warn};
use zenoh::qos::CongestionControl;

/// Ingest settings.
#[derive(Debug, Clone)]
pub struct IngestConfig {
    pub limits: Limits,
    /// How long a worker may take to answer one job.
    pub dispatch_timeout: Duration,
    /// After a failed dispatch, how long to wait for news that the worker died (then the
    /// failure is a death: it spends no attempt, and the retry goes elsewhere).
    pub death_grace: Duration,
    /// Folder of the journal (`ingest.redb`); `None` keeps it in memory only.
    pub state_dir: Option<std::path::PathBuf>,
    /// How long to wait at start for the merger's watermarks before re-dispatching the
    /// journal (keyframes it already applied are not redone).
    pub merger_state_wait: Duration,
    /// Payload, pixel and keypoint limits of a keyframe.
    pub keyframe_limits: codec::KeyframeLimits,
    /// Decode every PNG/JPEG once at ingest (a broken image never reaches a worker).
    pub verify_images: bool,
    /// Per-drone rate limit (`None`: unlimited).
    pub rate_limit: Option<limits::RateLimit>,
    pub metrics: Metrics,
}

impl Default for IngestConfig {
    fn default() -> Self {
        Self {
            limits: Limits::default(),
            dispatch_timeout: Duration::from_secs(30),
            death_grace: Duration::from_millis(500),
            state_dir: None,
            merger_state_wait: Duration::from_secs(2),
            keyframe_limits: codec::KeyframeLimits::default(),
            verify_images: true,
            rate_limit: None,
            metrics: Metrics::new(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error(transparent)]
    Storage(#[from] terrainmesh_runtime::store::StoreError),
    #[error("storage thread: {0}")]
    Thread(String),
}

fn z(e: impl std::fmt::Display) -> IngestError {
    IngestError::Zenoh(e.to_string())
}

/// Checks, journals and answers one keyframe query (exactly one reply).
async fn answer_keyframe(shared: &Arc<Shared>, query: zenoh::query::Query) {
    let key = query.key_expr().as_str().to_string();
    let too_large = query
        .payload()
        .map(|p| shared.config.keyframe_limits.check_payload(p.len()));
    let (id, result) = match too_large {
        // Not copied, not decoded.
        Some(Err(e)) => (unknown_id(), Err(e)),
        _ => {
            let payload = query.payload().map(|p| p.to_bytes().to_vec());
            shared.accept(&key, payload.as_deref()).await
        }
    };
    let span = tracing::info_span!("keyframe", map = %id.map_id, drone = %id.drone_id, drone_seq = id.drone_seq);
    span.in_scope(|| match &result {
        Ok(seq) => {
            shared.config.metrics.keyframes_accepted.inc();
            debug!(map_seq = seq, "accepted");
        }
        Err(e) => {
            shared.config.metrics.reject(e.label());
            info!(code = e.label(), "rejected: {}", e.reason);
        }
    });
    let reply = codec::encode_keyframe_reply(&id, &result);
    if let Err(e) = query.reply(query.key_expr().clone(), reply).await {
        // The keyframe is journaled; the drone retries and gets the same seq.
        span.in_scope(|| warn!("reply to drone failed: {e}"));
    }
    shared.wake.notify_one();
}

/// The ids of a reply to a keyframe that could not be read.
fn unknown_id() -> KeyframeId {
    KeyframeId {
        map_id: String::new(),
        drone_id: String::new(),
        drone_seq: 0,
    }
}

struct Shared {
    config: IngestConfig,
    journal: Option<Journal>,
    /// Short critical sections only; never held across an await or a disk write.
    scheduler: Mutex<Scheduler>,
    /// Journal removals that failed, retried with the next acknowledgement.
    forget_backlog: Mutex<Vec<(String, Vec<u64>)>>,
    wake: Notify,
    session: zenoh::Session,
    /// Short critical sections only.
    rate: Option<Mutex<limits::RateLimiter>>,
    /// Held from the admission decision through the journal write and `admit`, so two
    /// keyframes never get the same sequence number; decoding and the image check run
    /// before it, concurrently.
    admitting: tokio::sync::Mutex<()>,
}

impl Shared {
    fn lock(&self) -> std::sync::MutexGuard<'_, Scheduler> {
        // Every update is one short critical section that cannot leave the scheduler
        // half-updated, so a poisoned lock (a panic elsewhere) is safe to keep using.
        self.scheduler.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn publish_depths(&self, s: &Scheduler) {
        let m = &self.config.metrics;
        m.dispatch_queue_depth.set(s.queue_len() as i64);
        m.dispatch_in_flight.set(s.in_flight() as i64);
        m.workers_live.set(s.workers_live() as i64);
        m.retained_keyframes.set(s.retained_len() as i64);
    }

    /// Validates, journals and enqueues one keyframe; returns its map sequence number.
    async fn accept(
        &self,
        key: &str,
        payload: Option<&[u8]>,
    ) -> (KeyframeId, Result<u64, WireError>) {
        let unknown = unknown_id();
        if let Some(rate) = &self.rate {
            // A short section that cannot leave the buckets half-updated.
            let taken = rate
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .take(key, Instant::now());
            if let Err(e) = taken {
                return (unknown, Err(e));
            }
        }
        let Some(payload) = payload else {
            return (
                unknown,
                Err(WireError::new(
                    ErrorCode::Malformed,
                    "the query has no payload: send a Keyframe",
                )),
            );
        };
        let kf: Keyframe =
            match codec::decode_keyframe_within(payload, &self.config.keyframe_limits) {
                Ok(k) => k,
                Err(e) => return (unknown, Err(e)),
            };
        let id = kf.id.clone();
        let expected = keys::keyframe(&id.map_id, &id.drone_id);
        if key != expected {
            return (
                id,
                Err(WireError::new(
                    ErrorCode::BadId,
                    format!("sent on `{key}` but the keyframe says `{expected}`"),
                )),
            );
        }
        let digest: [u8; 32] = sha2::Sha256::digest(payload).into();
        let dedup = DedupKey {
            map_id: id.map_id.clone(),
            drone_id: id.drone_id.clone(),
            drone_session: kf.drone_session.clone(),
            drone_seq: id.drone_seq,
        };
        // A retry, a conflict or a full queue is answered before the image is checked.
        let first = self.lock().admission(&dedup, &digest);
        match first {
            Ok(Admission::Retry { map_seq }) => return (id, Ok(map_seq)),
            Ok(Admission::New { .. }) => {}
            Err(e) => return (id, Err(e)),
        }
        // New content only (a retry was verified when first accepted): decode the pixels
        // off the async runtime.
        let kf = if self.config.verify_images {
            let limits = self.config.keyframe_limits;
            let verified = tokio::task::spawn_blocking(move || {
                codec::verify_image(&kf.image, &limits).map(|()| kf)
            })
            .await;
            match verified {
                Ok(Ok(kf)) => kf,
                Ok(Err(e)) => return (id, Err(e)),
                Err(e) => {
                    return (
                        id,
                        Err(WireError::new(
                            ErrorCode::Internal,
                            format!("verifying the image failed (retry later): {e}"),
                        )),
                    );
                }
            }
        } else {
            kf
        };
        // From here to `admit`, one keyframe at a time: the decision is taken again (a
        // copy of this keyframe may have been admitted meanwhile) and the sequence number
        // read here is still free after the journal write below.
        let _admitting = self.admitting.lock().await;
        let (map_seq, evicted) = {
            let s = self.lock();
            match s.admission(&dedup, &digest) {
                Ok(Admission::Retry { map_seq }) => return (id, Ok(map_seq)),
                Ok(Admission::New { map_seq }) => (map_seq, s.evictions(&id.map_id)),
                Err(e) => return (id, Err(e)),
            }
        };
        let job = ReconstructJob {
            keyframe: kf,
            map_seq,
            attempt: 0,
        };
        if let Some(j) = &self.journal {
            let (j, job, dedup, ev) = (j.clone(), job.clone(), dedup.clone(), evicted.clone());
            let stored = tokio::task::spawn_blocking(move || j.accept(&job, &dedup, digest, &ev))
                .await
                .map_err(|e| e.to_string())
                .and_then(|r| r.map_err(|e| e.to_string()));
            if let Err(e) = stored {
                self.config.metrics.storage_error("ingest_accept");
                error!(map = %id.map_id, map_seq, "journal write failed, keyframe not accepted: {e}");
                return (
                    id,
                    Err(WireError::new(
                        ErrorCode::Internal,
                        format!("could not store the keyframe (retry later): {e}"),
                    )),
                );
            }
        }
        let mut s = self.lock();
        s.admit(job, dedup, digest, &evicted);
        self.publish_depths(&s);
        (id, Ok(map_seq))
    }

    /// What the merger says of a map (its update or its state): deleted, or finished or
    /// not, and its durable watermark.
    async fn map_update(self: &Arc<Self>, p: &codec::MapProgress) {
        if p.deleted {
            self.map_deleted(&p.map_id).await;
        } else {
            self.lock().set_finished(&p.map_id, p.finished);
            self.acknowledged(&p.map_id, p.durable_seq);
        }
    }

    /// The merger says `map` was deleted: forget it durably (the journal first), then in
    /// the scheduler, which refuses its keyframes from then on. A journal write that fails
    /// changes nothing; the merger says it again within a second.
    async fn map_deleted(self: &Arc<Self>, map: &str) {
        if self.lock().is_deleted(map) {
            return;
        }
        // No keyframe is between its admission and `admit` meanwhile.
        let _admitting = self.admitting.lock().await;
        if let Some(j) = &self.journal {
            let (j, m) = (j.clone(), map.to_owned());
            let stored = tokio::task::spawn_blocking(move || j.delete_map(&m))
                .await
                .map_err(|e| e.to_string())
                .and_then(|r| r.map_err(|e| e.to_string()));
            if let Err(e) = stored {
                self.config.metrics.storage_error("ingest_delete");
                error!(
                    map,
                    "recording the map's deletion failed (retried when the merger says it again): {e}"
                );
                return;
            }
        }
        let forgot = {
            let mut s = self.lock();
            let n = s.delete_map(map);
            self.publish_depths(&s);
            n
        };
        info!(
            map,
            forgot, "map deleted by the ground station: its keyframes are forgotten and refused"
        );
    }

    /// The merger's watermark for a map: forget what it has durably applied.
    fn acknowledged(self: &Arc<Self>, map_id: &str, durable_seq: u64) {
        let seqs = {
            let mut s = self.lock();
            let seqs = s.acknowledged(map_id, durable_seq);
            self.publish_depths(&s);
            seqs
        };
        let Some(journal) = self.journal.clone() else {
            return;
        };
        let mut batch = std::mem::take(
            &mut *self
                .forget_backlog
                .lock()
                .unwrap_or_else(|p| p.into_inner()),
        );
        if !seqs.is_empty() {
            batch.push((map_id.to_string(), seqs));
        }
        if batch.is_empty() {
            return;
        }
        let shared = self.clone();
        tokio::task::spawn_blocking(move || {
            let mut failed = Vec::new();
            for (map, seqs) in batch {
                if let Err(e) = journal.forget(&map, &seqs) {
                    // Still retained on disk only: after a restart these are sent again
                    // and applied idempotently. Retried with the next acknowledgement.
                    shared.config.metrics.storage_error("ingest_forget");
                    error!(
                        map,
                        n = seqs.len(),
                        "removing acknowledged keyframes from the journal: {e}"
                    );
                    failed.push((map, seqs));
                }
            }
            shared
                .forget_backlog
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .extend(failed);
        });
    }
}

/// Publishes a keyframe's final failure so the merger does not wait for it.
/// How often ingest publishes its queues on [`keys::INGEST_STATUS`].
const INGEST_STATUS_PERIOD: Duration = Duration::from_millis(500);

/// Ingest's queues for ground stations: informational (the next one follows within
/// [`INGEST_STATUS_PERIOD`]), so a failed put is logged, not retried.
async fn publish_status(session: &zenoh::Session, q: &terrainmesh_proto::codec::IngestQueues) {
    if let Err(e) = session
        .put(keys::INGEST_STATUS, codec::encode_ingest_status(q))
        .await
    {
        warn!("publishing ingest's status: {e}");
    }
}

async fn publish_give_up(shared: &Shared, g: &GiveUp) {
    let r = MeshResult::Failure {
        map_id: g.map_id.clone(),
        map_seq: g.map_seq,
        code: ErrorCode::ReconstructionFailed,
        reason: g.reason.clone(),
    };
    if let Err(e) = shared
        .session
        .put(
            keys::mesh(&g.map_id, g.map_seq),
            codec::encode_mesh_result(&r),
        )
        .congestion_control(CongestionControl::Block)
        .await
    {
        // Retained as Failed: published again after the ack timeout.
        warn!(map = %g.map_id, map_seq = g.map_seq, "publishing a mesh failure: {e}");
    }
}

/// Sends one job to one worker and waits for its answer.
async fn dispatch(shared: Arc<Shared>, a: Assignment) {
    let Assignment {
        job,
        worker,
        mut gone,
    } = a;
    let span = tracing::info_span!("dispatch", map = %job.keyframe.id.map_id, map_seq = job.map_seq, worker = %worker, attempt = job.attempt);
    let outcome = async {
        let replies = match shared
            .session
            .get(keys::worker_queue(&worker))
            .payload(codec::encode_request(&job))
            .timeout(shared.config.dispatch_timeout)
            .await
        {
            Ok(r) => r,
            Err(e) => return Outcome::Failed(format!("query: {e}")),
        };
        let answer = async {
            match replies.recv_async().await {
                Ok(reply) => match reply.result() {
                    Ok(sample) => {
                        match codec::decode_reconstruct_reply(&sample.payload().to_bytes()) {
                            Ok(Ok(())) => Outcome::Published,
                            Ok(Err(reason)) => Outcome::Failed(reason),
                            Err(e) => Outcome::Failed(e.to_string()),
                        }
                    }
                    Err(e) => Outcome::Failed(format!(
                        "worker error: {}",
                        String::from_utf8_lossy(&e.payload().to_bytes())
                    )),
                },
                Err(_) => Outcome::Failed("no reply within the dispatch timeout".to_string()),
            }
        };
        let outcome = tokio::select! {
            r = answer => r,
            _ = gone.wait_for(|g| *g) => return Outcome::WorkerLost("the worker left".to_string()),
        };
        // A worker that dies fails its queries at once, a moment before the news of its
        // departure (its liveliness token) arrives: wait briefly for that news, so a death
        // is counted as a death (which does not spend the keyframe's attempts) and the
        // retry does not go to the dead worker.
        if let Outcome::Failed(reason) = &outcome
            && tokio::time::timeout(shared.config.death_grace, gone.wait_for(|g| *g))
                .await
                .is_ok_and(|r| r.is_ok())
        {
            return Outcome::WorkerLost(format!("the worker left ({reason})"));
        }
        outcome
    }
    .instrument(span)
    .await;
    let (map, seq) = (job.keyframe.id.map_id.clone(), job.map_seq);
    if let Outcome::Failed(reason) | Outcome::WorkerLost(reason) = &outcome {
        shared.config.metrics.dispatch_retries.inc();
        warn!(
            map,
            map_seq = seq,
            worker,
            attempt = job.attempt,
            "dispatch failed: {reason}"
        );
    }
    let give_up = {
        let mut s = shared.lock();
        let g = s.finished(&worker, &map, seq, outcome, Instant::now());
        shared.publish_depths(&s);
        g
    };
    if let Some(g) = give_up {
        publish_give_up(&shared, &g).await;
    }
    shared.wake.notify_one();
}

/// Asks the merger for every map's watermark (up to `wait`).
async fn merger_watermarks(session: &zenoh::Session, wait: Duration) -> Vec<codec::MapProgress> {
    let mut out = Vec::new();
    let replies = match session.get(keys::MAP_STATES_ALL).timeout(wait).await {
        Ok(r) => r,
        Err(e) => {
            warn!("asking the merger for its watermarks: {e}");
            return out;
        }
    };
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result()
            && let Ok(p) = codec::decode_map_update(&sample.payload().to_bytes())
        {
            out.push(p);
        }
    }
    out
}

/// Runs ingest until `shutdown`.
pub async fn run(
    config: IngestConfig,
    session: zenoh::Session,
    shutdown: Shutdown,
) -> Result<(), IngestError> {
    run_with(config, session, shutdown, None).await
}

/// [`run`], setting `ready` once ingest takes keyframes.
pub async fn run_with(
    config: IngestConfig,
    session: zenoh::Session,
    mut shutdown: Shutdown,
    ready: Option<terrainmesh_runtime::http::Readiness>,
) -> Result<(), IngestError> {
    // The journal must open before anything is accepted; a store that fails (a full disk
    // while a crashed database is repaired) is retried until it opens or shutdown.
    let mut scheduler = Scheduler::new(config.limits.clone());
    let journal = match &config.state_dir {
        Some(d) => {
            if d.join("ingest").is_dir() {
                warn!(
                    "{} holds a journal of the old file format (before ingest.redb); it is not read",
                    d.join("ingest").display()
                );
            }
            let (journal, loaded) = loop {
                let d = d.clone();
                let opened = tokio::task::spawn_blocking(move || {
                    let j = Journal::open(&d)?;
                    let loaded = j.load()?;
                    Ok::<_, terrainmesh_runtime::store::StoreError>((j, loaded))
                })
                .await
                .map_err(|e| IngestError::Thread(e.to_string()))?;
                match opened {
                    Ok(x) => break x,
                    Err(e) => {
                        config.metrics.storage_error("ingest_open");
                        error!("opening the journal failed, retrying in 1 s: {e}");
                        tokio::select! {
                            _ = shutdown.wait() => return Ok(()),
                            _ = tokio::time::sleep(Duration::from_secs(1)) => {},
                        }
                    }
                }
            };
            info!(
                "journal: {} maps, {} accepted keyframes not yet acknowledged by the merger{}",
                loaded.maps.len(),
                loaded.jobs.len(),
                if loaded.unreadable > 0 {
                    format!(", {} unreadable entries", loaded.unreadable)
                } else {
                    String::new()
                }
            );
            scheduler.restore(loaded.maps, loaded.jobs);
            scheduler.restore_deleted(loaded.deleted);
            Some(journal)
        }
        None => None,
    };
    let rate = config
        .rate_limit
        .map(|l| Mutex::new(limits::RateLimiter::new(l)));
    let shared = Arc::new(Shared {
        config,
        journal,
        scheduler: Mutex::new(scheduler),
        forget_backlog: Mutex::new(Vec::new()),
        wake: Notify::new(),
        rate,
        session: session.clone(),
        admitting: tokio::sync::Mutex::new(()),
    });
    // Keyframes checked at once (decode and image check in parallel; admission one by one).
    let checking = Arc::new(tokio::sync::Semaphore::new(
        std::thread::available_parallelism().map_or(2, |n| n.get().max(2)),
    ));
    let mut answering = tokio::task::JoinSet::new();
    if shared.lock().retained_len() > 0 {
        for p in merger_watermarks(&session, shared.config.merger_state_wait).await {
            shared.map_update(&p).await;
        }
    }
    let queryable = session
        .declare_queryable(keys::KEYFRAMES_ALL)
        .await
        .map_err(z)?;
    // Declared after the queryable, so a drone that sees it knows its query was routable.
    let alive = session
        .liveliness()
        .declare_token(keys::INGEST_ALIVE)
        .await
        .map_err(z)?;
    let workers = session
        .liveliness()
        .declare_subscriber(keys::WORKERS_ALL)
        .history(true)
        .await
        .map_err(z)?;
    let updates = session
        .declare_subscriber(keys::MAP_UPDATES_ALL)
        .await
        .map_err(z)?;
    let repairs = session
        .declare_subscriber(keys::REPAIRS_ALL)
        .await
        .map_err(z)?;
    if let Some(r) = &ready {
        r.set_store(shared.journal.as_ref().map(|j| j.store()));
        r.set_started();
    }
    info!("ingest ready on {}", keys::KEYFRAMES_ALL);
    // Dispatcher and redelivery clock.
    let dispatcher = {
        let shared = shared.clone();
        let mut shutdown = shutdown.clone();
        tokio::spawn(async move {
            let mut status_published: Option<Instant> = None;
            loop {
                let (assignments, failures, status) = {
                    let mut s = shared.lock();
                    let (requeued, failures) = s.expire(Instant::now());
                    if requeued > 0 {
                        shared
                            .config
                            .metrics
                            .redeliveries
                            .get_or_create(&ReasonLabel {
                                reason: "ack_timeout".into(),
                            })
                            .inc_by(requeued as u64);
                        info!(requeued, "results not acknowledged in time: sending again");
                    }
                    let a = s.assignments();
                    shared.publish_depths(&s);
                    let due = status_published.is_none_or(|t| t.elapsed() >= INGEST_STATUS_PERIOD);
                    (a, failures, due.then(|| s.queues()))
                };
                if let Some(q) = status {
                    status_published = Some(Instant::now());
                    publish_status(&shared.session, &q).await;
                }
                for g in &failures {
                    publish_give_up(&shared, g).await;
                }
                for a in assignments {
                    tokio::spawn(dispatch(shared.clone(), a));
                }
                tokio::select! {
                    _ = shutdown.wait() => break,
                    _ = shared.wake.notified() => {},
                    _ = tokio::time::sleep(Duration::from_millis(250)) => {},
                }
            }
        })
    };
    loop {
        tokio::select! {
            _ = shutdown.wait() => break,
            sample = workers.recv_async() => {
                let Ok(sample) = sample else { break };
                let key = sample.key_expr().as_str().to_string();
                let Some(id) = keys::worker_id_of_token(&key) else { continue };
                let mut s = shared.lock();
                match sample.kind() {
                    zenoh::sample::SampleKind::Put => {
                        if s.worker_joined(id) {
                            info!(worker = id, "worker joined");
                        }
                    }
                    zenoh::sample::SampleKind::Delete => {
                        if let Some(outstanding) = s.worker_left(id) {
                            info!(worker = id, outstanding, "worker left");
                        }
                    }
                }
                shared.publish_depths(&s);
                drop(s);
                shared.wake.notify_one();
            }
            sample = updates.recv_async() => {
                let Ok(sample) = sample else { break };
                match codec::decode_map_update(&sample.payload().to_bytes()) {
                    Ok(p) => shared.map_update(&p).await,
                    Err(e) => warn!("ignoring an undecodable map update on {}: {e}", sample.key_expr()),
                }
            }
            sample = repairs.recv_async() => {
                let Ok(sample) = sample else { break };
                match codec::decode_repair_request(&sample.payload().to_bytes()) {
                    Ok((map, seqs)) => {
                        let (requeued, failures) = shared.lock().repair(&map, &seqs, Instant::now());
                        if requeued + failures.len() > 0 {
                            info!(map, requeued, failures = failures.len(), "merger asked for missing keyframes");
                            shared.config.metrics.redeliveries
                                .get_or_create(&ReasonLabel { reason: "repair".into() })
                                .inc_by((requeued + failures.len()) as u64);
                        }
                        for g in &failures {
                            publish_give_up(&shared, g).await;
                        }
                        shared.wake.notify_one();
                    }
                    Err(e) => warn!("ignoring an undecodable repair request on {}: {e}", sample.key_expr()),
                }
            }
            Some(done) = answering.join_next(), if !answering.is_empty() => {
                if let Err(e) = done {
                    error!("answering a keyframe: {e}");
                }
            }
            query = queryable.recv_async() => {
                let Ok(query) = query else { break };
                // Waits only while every slot is checking a keyframe (back-pressure).
                let Ok(slot) = checking.clone().acquire_owned().await else { break };
                let shared = shared.clone();
                answering.spawn(async move {
                    let _slot = slot;
                    answer_keyframe(&shared, query).await;
                });
            }
        }
    }
    // Drones asking from now on hear that no ingest is up, not that they were refused.
    if let Err(e) = alive.undeclare().await {
        warn!("undeclaring ingest's liveliness token: {e}");
    }
    // Keyframes being checked or journaled get their answer before ingest stops.
    while let Some(done) = answering.join_next().await {
        if let Err(e) = done {
            error!("answering a keyframe: {e}");
        }
    }
    dispatcher.abort();
    info!("ingest stopped");
    Ok(())
}
