//! Keyframe ingest: accepts keyframes from any number of drones, validates them, answers
//! each with an acknowledgement (its per-map sequence number) or a specific rejection, and
//! hands each accepted keyframe to exactly one live reconstruction worker.
//!
//! Dispatch: zenoh has no queue groups, so workers announce themselves with liveliness
//! tokens and ingest sends each job as a query to one worker's own queryable, choosing the
//! live worker with the fewest outstanding jobs (ties: smallest id), at most
//! `max_in_flight_per_worker` each. A job whose worker leaves, times out or fails goes back
//! to the front of the queue and is sent again (up to `max_attempts`); after that ingest
//! publishes a `MeshFailure` so the merger does not wait for it.
//!
//! Back-pressure: the queue holds at most `queue_capacity` accepted keyframes waiting for a
//! worker. When it is full, new keyframes are rejected with `ERROR_CODE_OVERLOADED` (the
//! drone keeps them and retries); keyframes already accepted are never dropped.
//!
//! A keyframe sent again with the same (map, drone, drone_seq) is acknowledged with the
//! sequence number it already has (a drone retrying after a lost reply creates no
//! duplicate).
//!
//! Durability: with a state folder, ingest writes every accepted keyframe to
//! `STATE/ingest/{map}/pending/{map_seq}.pb` and appends `drone drone_seq map_seq` to
//! `STATE/ingest/{map}/accepted.log` *before* it acknowledges; the pending file is removed
//! once its result is published. At start the log restores the sequence counters and the
//! duplicate table, and pending keyframes go back into the queue, so a restart loses
//! nothing that was acknowledged.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use terrainmesh_geometry::keyframe::{Keyframe, KeyframeId};
use terrainmesh_proto::codec::{self, MeshResult, ReconstructJob, WireError};
use terrainmesh_proto::{ErrorCode, keys};
use terrainmesh_runtime::{Metrics, Shutdown};
use tokio::sync::{Notify, watch};
use tracing::{Instrument, debug, info, warn};

/// Ingest settings.
#[derive(Debug, Clone)]
pub struct IngestConfig {
    pub queue_capacity: usize,
    pub dispatch_timeout: Duration,
    pub max_attempts: u32,
    pub max_in_flight_per_worker: usize,
    /// Where accepted keyframes are kept until their result is published.
    pub state_dir: Option<std::path::PathBuf>,
    pub metrics: Metrics,
}

impl Default for IngestConfig {
    fn default() -> Self {
        Self {
            queue_capacity: 256,
            dispatch_timeout: Duration::from_secs(30),
            max_attempts: 4,
            max_in_flight_per_worker: 2,
            state_dir: None,
            metrics: Metrics::new(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("zenoh: {0}")]
    Zenoh(String),
}

fn z(e: impl std::fmt::Display) -> IngestError {
    IngestError::Zenoh(e.to_string())
}

#[derive(Debug)]
struct Worker {
    outstanding: usize,
    /// Flips to true when the worker's token disappears.
    gone: watch::Sender<bool>,
}

#[derive(Debug, Default)]
struct MapCounter {
    next_seq: u64,
    seen: HashMap<(String, u64), u64>,
}

#[derive(Debug, Default)]
struct State {
    maps: HashMap<String, MapCounter>,
    queue: VecDeque<ReconstructJob>,
    workers: BTreeMap<String, Worker>,
}

struct Shared {
    config: IngestConfig,
    journal: Option<Journal>,
    state: Mutex<State>,
    wake: Notify,
    session: zenoh::Session,
}

/// The on-disk journal of accepted keyframes (module docs).
#[derive(Debug, Clone)]
struct Journal {
    root: std::path::PathBuf,
}

impl Journal {
    fn map_dir(&self, map: &str) -> std::path::PathBuf {
        self.root.join("ingest").join(map)
    }

    fn pending(&self, map: &str, seq: u64) -> std::path::PathBuf {
        self.map_dir(map)
            .join("pending")
            .join(format!("{seq:010}.pb"))
    }

    fn accept(&self, job: &ReconstructJob) -> std::io::Result<()> {
        use std::io::Write;
        let id = &job.keyframe.id;
        let dir = self.map_dir(&id.map_id);
        std::fs::create_dir_all(dir.join("pending"))?;
        let path = self.pending(&id.map_id, job.map_seq);
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, codec::encode_request(job))?;
        std::fs::rename(&tmp, &path)?;
        let mut log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(dir.join("accepted.log"))?;
        writeln!(log, "{} {} {}", id.drone_id, id.drone_seq, job.map_seq)?;
        log.sync_data()
    }

    fn done(&self, map: &str, seq: u64) {
        if let Err(e) = std::fs::remove_file(self.pending(map, seq))
            && e.kind() != std::io::ErrorKind::NotFound
        {
            warn!(
                map,
                seq, "removing a finished keyframe from the journal: {e}"
            );
        }
    }

    /// Counters, duplicate tables and the keyframes still pending.
    fn load(&self) -> (HashMap<String, MapCounter>, Vec<ReconstructJob>) {
        let mut maps = HashMap::new();
        let mut jobs = Vec::new();
        let Ok(entries) = std::fs::read_dir(self.root.join("ingest")) else {
            return (maps, jobs);
        };
        for e in entries.flatten() {
            let Some(map) = e.file_name().to_str().map(str::to_string) else {
                continue;
            };
            let mut counter = MapCounter::default();
            if let Ok(text) = std::fs::read_to_string(e.path().join("accepted.log")) {
                for line in text.lines() {
                    let f: Vec<&str> = line.split_whitespace().collect();
                    if let [drone, dseq, seq] = f[..]
                        && let (Ok(dseq), Ok(seq)) = (dseq.parse::<u64>(), seq.parse::<u64>())
                    {
                        counter.seen.insert((drone.to_string(), dseq), seq);
                        counter.next_seq = counter.next_seq.max(seq + 1);
                    }
                }
            }
            let files: Vec<_> = std::fs::read_dir(e.path().join("pending"))
                .into_iter()
                .flatten()
                .flatten()
                .map(|f| f.path())
                .filter(|p| p.extension().and_then(|x| x.to_str()) == Some("pb"))
                .collect::<std::collections::BTreeSet<_>>()
                .into_iter()
                .collect();
            for f in files {
                match std::fs::read(&f)
                    .map_err(|e| e.to_string())
                    .and_then(|b| codec::decode_request(&b).map_err(|e| e.to_string()))
                {
                    Ok(mut job) => {
                        job.attempt = 0;
                        counter.next_seq = counter.next_seq.max(job.map_seq + 1);
                        jobs.push(job);
                    }
                    Err(err) => warn!("journal file {} unreadable: {err}", f.display()),
                }
            }
            maps.insert(map, counter);
        }
        (maps, jobs)
    }
}

impl Shared {
    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        // A panic elsewhere never leaves the state half-updated (every update is one
        // short critical section), so a poisoned lock is safe to keep using.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn publish_depths(&self, st: &State) {
        let m = &self.config.metrics;
        m.dispatch_queue_depth.set(st.queue.len() as i64);
        m.dispatch_in_flight
            .set(st.workers.values().map(|w| w.outstanding as i64).sum());
        m.workers_live.set(st.workers.len() as i64);
    }

    /// Validates and enqueues one keyframe; returns its map sequence number.
    fn accept(&self, key: &str, payload: Option<&[u8]>) -> (KeyframeId, Result<u64, WireError>) {
        let unknown = KeyframeId {
            map_id: String::new(),
            drone_id: String::new(),
            drone_seq: 0,
        };
        let Some(payload) = payload else {
            return (
                unknown,
                Err(WireError::new(
                    ErrorCode::Malformed,
                    "the query has no payload: send a Keyframe",
                )),
            );
        };
        let kf: Keyframe = match codec::decode_keyframe(payload) {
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
        let mut st = self.lock();
        if let Some(seq) = st
            .maps
            .get(&id.map_id)
            .and_then(|m| m.seen.get(&(id.drone_id.clone(), id.drone_seq)))
        {
            return (id, Ok(*seq));
        }
        if st.queue.len() >= self.config.queue_capacity {
            return (
                id,
                Err(WireError::new(
                    ErrorCode::Overloaded,
                    format!(
                        "{} keyframes are waiting for a worker (the limit): retry later",
                        st.queue.len()
                    ),
                )),
            );
        }
        let counter = st.maps.entry(id.map_id.clone()).or_default();
        let seq = counter.next_seq;
        let job = ReconstructJob {
            keyframe: kf,
            map_seq: seq,
            attempt: 0,
        };
        if let Some(j) = &self.journal
            && let Err(e) = j.accept(&job)
        {
            return (
                id,
                Err(WireError::new(
                    ErrorCode::Internal,
                    format!("could not store the keyframe: {e}"),
                )),
            );
        }
        counter.next_seq += 1;
        counter
            .seen
            .insert((id.drone_id.clone(), id.drone_seq), seq);
        st.queue.push_back(job);
        self.publish_depths(&st);
        (id, Ok(seq))
    }

    /// Takes queued jobs for workers with spare capacity.
    fn take_assignments(&self) -> Vec<(ReconstructJob, String, watch::Receiver<bool>)> {
        let mut st = self.lock();
        let mut out = Vec::new();
        while !st.queue.is_empty() {
            let limit = self.config.max_in_flight_per_worker;
            let Some((id, _)) = st
                .workers
                .iter()
                .filter(|(_, w)| w.outstanding < limit)
                .min_by_key(|(id, w)| (w.outstanding, (*id).clone()))
                .map(|(id, w)| (id.clone(), w.outstanding))
            else {
                break;
            };
            let Some(mut job) = st.queue.pop_front() else {
                break;
            };
            job.attempt += 1;
            let Some(w) = st.workers.get_mut(&id) else {
                break;
            };
            w.outstanding += 1;
            out.push((job, id, w.gone.subscribe()));
        }
        self.publish_depths(&st);
        out
    }

    fn finish(
        &self,
        worker: &str,
        job: ReconstructJob,
        result: Result<(), String>,
    ) -> Option<ReconstructJob> {
        let mut st = self.lock();
        if let Some(w) = st.workers.get_mut(worker) {
            w.outstanding = w.outstanding.saturating_sub(1);
        }
        let retry = match result {
            Ok(()) => {
                if let Some(j) = &self.journal {
                    j.done(&job.keyframe.id.map_id, job.map_seq);
                }
                None
            }
            Err(reason) => {
                self.config.metrics.dispatch_retries.inc();
                warn!(map = %job.keyframe.id.map_id, map_seq = job.map_seq, worker, attempt = job.attempt, "dispatch failed: {reason}");
                if job.attempt < self.config.max_attempts {
                    st.queue.push_front(job);
                    None
                } else {
                    Some(job)
                }
            }
        };
        self.publish_depths(&st);
        retry
    }
}

/// Sends one job to one worker and waits for its answer.
async fn dispatch(
    shared: Arc<Shared>,
    job: ReconstructJob,
    worker: String,
    mut gone: watch::Receiver<bool>,
) {
    let span = tracing::info_span!("dispatch", map = %job.keyframe.id.map_id, map_seq = job.map_seq, worker = %worker, attempt = job.attempt);
    let result = async {
        let replies = shared
            .session
            .get(keys::worker_queue(&worker))
            .payload(codec::encode_request(&job))
            .timeout(shared.config.dispatch_timeout)
            .await
            .map_err(|e| format!("query: {e}"))?;
        let answer = async {
            match replies.recv_async().await {
                Ok(reply) => match reply.result() {
                    Ok(sample) => codec::decode_reconstruct_reply(&sample.payload().to_bytes())
                        .map_err(|e| e.to_string())
                        .and_then(|r| r),
                    Err(e) => Err(format!(
                        "worker error: {}",
                        String::from_utf8_lossy(&e.payload().to_bytes())
                    )),
                },
                Err(_) => Err("no reply (worker gone or timed out)".to_string()),
            }
        };
        tokio::select! {
            r = answer => r,
            _ = gone.wait_for(|g| *g) => Err("worker left".to_string()),
        }
    }
    .instrument(span)
    .await;
    if let Some(failed) = shared.finish(&worker, job, result) {
        let r = MeshResult::Failure {
            map_id: failed.keyframe.id.map_id.clone(),
            map_seq: failed.map_seq,
            code: ErrorCode::ReconstructionFailed,
            reason: format!("no worker reconstructed it in {} attempts", failed.attempt),
        };
        match shared
            .session
            .put(
                keys::mesh(&failed.keyframe.id.map_id, failed.map_seq),
                codec::encode_mesh_result(&r),
            )
            .await
        {
            Ok(()) => {
                if let Some(j) = &shared.journal {
                    j.done(&failed.keyframe.id.map_id, failed.map_seq);
                }
            }
            Err(e) => warn!("publishing a mesh failure: {e}"),
        }
    }
    shared.wake.notify_one();
}

/// Runs ingest until `shutdown`.
pub async fn run(
    config: IngestConfig,
    session: zenoh::Session,
    mut shutdown: Shutdown,
) -> Result<(), IngestError> {
    let journal = config
        .state_dir
        .as_ref()
        .map(|d| Journal { root: d.clone() });
    let mut state = State::default();
    if let Some(j) = &journal {
        let (maps, jobs) = j.load();
        info!(
            "journal: {} maps, {} accepted keyframes still pending",
            maps.len(),
            jobs.len()
        );
        state.maps = maps;
        state.queue.extend(jobs);
    }
    let shared = Arc::new(Shared {
        config,
        journal,
        state: Mutex::new(state),
        wake: Notify::new(),
        session: session.clone(),
    });
    let queryable = session
        .declare_queryable(keys::KEYFRAMES_ALL)
        .await
        .map_err(z)?;
    let workers = session
        .liveliness()
        .declare_subscriber(keys::WORKERS_ALL)
        .history(true)
        .await
        .map_err(z)?;
    info!("ingest ready on {}", keys::KEYFRAMES_ALL);
    // Dispatcher.
    let dispatcher = {
        let shared = shared.clone();
        let mut shutdown = shutdown.clone();
        tokio::spawn(async move {
            loop {
                for (job, worker, gone) in shared.take_assignments() {
                    tokio::spawn(dispatch(shared.clone(), job, worker, gone));
                }
                tokio::select! {
                    _ = shutdown.wait() => break,
                    _ = shared.wake.notified() => {},
                    _ = tokio::time::sleep(Duration::from_millis(500)) => {},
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
                let mut st = shared.lock();
                match sample.kind() {
                    zenoh::sample::SampleKind::Put => {
                        st.workers.entry(id.to_string()).or_insert_with(|| {
                            info!(worker = id, "worker joined");
                            Worker { outstanding: 0, gone: watch::channel(false).0 }
                        });
                    }
                    zenoh::sample::SampleKind::Delete => {
                        if let Some(w) = st.workers.remove(id) {
                            info!(worker = id, outstanding = w.outstanding, "worker left");
                            let _ = w.gone.send(true);
                        }
                    }
                }
                shared.publish_depths(&st);
                drop(st);
                shared.wake.notify_one();
            }
            query = queryable.recv_async() => {
                let Ok(query) = query else { break };
                let payload = query.payload().map(|p| p.to_bytes().to_vec());
                let key = query.key_expr().as_str().to_string();
                let (id, result) = shared.accept(&key, payload.as_deref());
                let span = tracing::info_span!("keyframe", map = %id.map_id, drone = %id.drone_id, drone_seq = id.drone_seq);
                let _e = span.enter();
                match &result {
                    Ok(seq) => {
                        shared.config.metrics.keyframes_accepted.inc();
                        debug!(map_seq = seq, "accepted");
                    }
                    Err(e) => {
                        shared.config.metrics.reject(e.label());
                        info!(code = e.label(), "rejected: {}", e.reason);
                    }
                }
                let reply = codec::encode_keyframe_reply(&id, &result);
                if let Err(e) = query.reply(query.key_expr().clone(), reply).await {
                    warn!("reply to drone failed: {e}");
                }
                shared.wake.notify_one();
            }
        }
    }
    dispatcher.abort();
    info!("ingest stopped");
    Ok(())
}
