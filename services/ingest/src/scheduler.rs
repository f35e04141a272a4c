//! Ingest's scheduler, without zenoh or storage: the retry table, the per-map counters,
//! every accepted keyframe until the merger has durably applied it, the dispatch queue,
//! the live workers and which job each holds.
//!
//! A retained keyframe is in one of four states:
//!
//! | state | next |
//! |---|---|
//! | `Queued` | sent to a worker (`InFlight`) |
//! | `InFlight` | its worker published the result: `Published`; the worker failed, timed out or left: `Queued` again (or `Failed` once its budget is spent) |
//! | `Published` | the merger's watermark passes it: forgotten; not acknowledged within `ack_timeout`, or the merger asks for it (repair): `Queued` again |
//! | `Failed` | no worker could reconstruct it: ingest publishes a `MeshFailure`, again after every `ack_timeout` until the watermark passes it |
//!
//! Attempts are spent wisely: a worker that failed a job does not get it back while another
//! worker is live, and a worker that *left* (died) while holding it costs the keyframe only
//! its separate, larger `max_worker_losses` budget, not `max_attempts`.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::time::{Duration, Instant};
use terrainmesh_proto::ErrorCode;
use terrainmesh_proto::codec::{ReconstructJob, WireError};
use tokio::sync::watch;

/// What identifies a retry: the same ids with the same content.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct DedupKey {
    pub map_id: String,
    pub drone_id: String,
    pub drone_session: String,
    pub drone_seq: u64,
}

/// Per-map sequence counter and retry table (key -> (map_seq, sha256 of the keyframe)).
///
/// The table is bounded: it remembers the map's latest [`Limits::retry_window`]
/// keyframes. An older entry is forgotten, and for its drone and `drone_session` the
/// highest forgotten `drone_seq` is kept instead (at most [`MAX_FORGOTTEN_SESSIONS`] per
/// map, the oldest dropped), so a keyframe that old is refused as stale rather than
/// accepted a second time.
#[derive(Debug, Default, Clone)]
pub struct MapCounter {
    pub next_seq: u64,
    pub seen: HashMap<DedupKey, (u64, [u8; 32])>,
    /// The keys of `seen` by their map_seq (oldest first).
    pub by_seq: BTreeMap<u64, DedupKey>,
    /// (drone, drone_session) -> (highest forgotten drone_seq, its map_seq).
    pub forgotten: HashMap<(String, String), (u64, u64)>,
}

/// Drone sessions whose forgotten high-water mark a map keeps.
pub const MAX_FORGOTTEN_SESSIONS: usize = 4096;

/// What admitting one more keyframe into a map makes the retry table forget (the
/// journal removes the same in the same transaction).
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Evictions {
    /// Entries leaving the table: key, map_seq.
    pub seen: Vec<(DedupKey, u64)>,
    /// (drone, drone_session) marks dropped to keep the forgotten list bounded.
    pub sessions_dropped: Vec<(String, String)>,
}

impl MapCounter {
    /// Remembers an accepted keyframe.
    pub fn remember(&mut self, key: DedupKey, map_seq: u64, digest: [u8; 32]) {
        self.by_seq.insert(map_seq, key.clone());
        self.seen.insert(key, (map_seq, digest));
    }

    /// What admitting one more keyframe forgets under a window of `window` entries.
    pub fn evictions(&self, window: usize) -> Evictions {
        let over = (self.seen.len() + 1).saturating_sub(window.max(1));
        let seen: Vec<(DedupKey, u64)> = self
            .by_seq
            .iter()
            .take(over)
            .map(|(&seq, k)| (k.clone(), seq))
            .collect();
        let mut marks: HashMap<(String, String), (u64, u64)> = HashMap::new();
        for (k, seq) in &seen {
            let id = (k.drone_id.clone(), k.drone_session.clone());
            if !self.forgotten.contains_key(&id) {
                let e = marks.entry(id).or_insert((k.drone_seq, *seq));
                e.0 = e.0.max(k.drone_seq);
            }
        }
        let total = self.forgotten.len() + marks.len();
        let mut sessions_dropped = Vec::new();
        if total > MAX_FORGOTTEN_SESSIONS {
            // The sessions forgotten longest ago (smallest map_seq) go first.
            let mut all: Vec<(&(String, String), u64)> =
                self.forgotten.iter().map(|(k, v)| (k, v.1)).collect();
            all.sort_by_key(|x| x.1);
            sessions_dropped = all
                .into_iter()
                .take(total - MAX_FORGOTTEN_SESSIONS)
                .map(|(k, _)| k.clone())
                .collect();
        }
        Evictions {
            seen,
            sessions_dropped,
        }
    }

    /// Applies [`Self::evictions`].
    pub fn evict(&mut self, e: &Evictions) {
        for (k, seq) in &e.seen {
            self.seen.remove(k);
            self.by_seq.remove(seq);
            let mark = self
                .forgotten
                .entry((k.drone_id.clone(), k.drone_session.clone()))
                .or_insert((k.drone_seq, *seq));
            if k.drone_seq >= mark.0 {
                *mark = (k.drone_seq, *seq);
            }
        }
        for id in &e.sessions_dropped {
            self.forgotten.remove(id);
        }
    }
}

/// Scheduler limits.
#[derive(Debug, Clone)]
pub struct Limits {
    /// Keyframes waiting for a worker before new ones are OVERLOADED.
    pub queue_capacity: usize,
    /// Keyframes not yet durably in the map before new ones are OVERLOADED.
    pub retained_capacity: usize,
    /// Failures (error reply, timeout) before a keyframe is given up.
    pub max_attempts: u32,
    /// Worker deaths while holding the keyframe before it is given up.
    pub max_worker_losses: u32,
    pub max_in_flight_per_worker: usize,
    /// A published result not acknowledged by the merger's watermark within this is sent
    /// again.
    pub ack_timeout: Duration,
    /// A repair request for a result published less than this ago is ignored (it may still
    /// be on its way).
    pub repair_grace: Duration,
    /// Keyframes per map the retry table remembers (see [`MapCounter`]).
    pub retry_window: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            queue_capacity: 256,
            retained_capacity: 1024,
            max_attempts: 4,
            max_worker_losses: 8,
            max_in_flight_per_worker: 2,
            ack_timeout: Duration::from_secs(10),
            repair_grace: Duration::from_millis(500),
            // Nine hours of one drone at 2 Hz; about 12 MiB of table per map when full.
            retry_window: 65_536,
        }
    }
}

/// Where a retained keyframe is (module docs).
#[derive(Debug, Clone, PartialEq)]
pub enum JobState {
    Queued,
    InFlight { worker: String },
    Published { at: Instant },
    Failed { reason: String, at: Instant },
}

/// One retained keyframe.
#[derive(Debug, Clone)]
pub struct Retained {
    pub job: ReconstructJob,
    pub state: JobState,
    pub failures: u32,
    pub losses: u32,
    /// The worker that failed it last (not chosen again while another is live).
    pub avoid: Option<String>,
}

impl Retained {
    /// A keyframe waiting for its first dispatch.
    fn queued(job: ReconstructJob) -> Self {
        Self {
            job,
            state: JobState::Queued,
            failures: 0,
            losses: 0,
            avoid: None,
        }
    }
}

#[derive(Debug)]
struct Worker {
    outstanding: usize,
    /// Flips to true when the worker's token disappears.
    gone: watch::Sender<bool>,
}

/// How a dispatch ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// The worker published the result (a mesh or a final failure).
    Published,
    /// The worker answered with an error or did not answer in time.
    Failed(String),
    /// The worker left (its liveliness token disappeared) while holding the job.
    WorkerLost(String),
}

/// A keyframe no worker could reconstruct: publish its `MeshFailure`.
#[derive(Debug, Clone, PartialEq)]
pub struct GiveUp {
    pub map_id: String,
    pub map_seq: u64,
    pub reason: String,
}

/// One job handed to one worker.
#[derive(Debug)]
pub struct Assignment {
    pub job: ReconstructJob,
    pub worker: String,
    pub gone: watch::Receiver<bool>,
}

/// The scheduler (module docs).
#[derive(Debug, Default)]
pub struct Scheduler {
    pub limits: Limits,
    pub maps: HashMap<String, MapCounter>,
    retained: BTreeMap<(String, u64), Retained>,
    queue: VecDeque<(String, u64)>,
    workers: BTreeMap<String, Worker>,
    /// Maps the ground station deleted: their keyframes are refused.
    deleted: std::collections::BTreeSet<String>,
    /// Maps the merger says are finished: refused until reopened (learned from the
    /// merger's updates, not journaled: the merger keeps it).
    finished: std::collections::BTreeSet<String>,
}

/// How a keyframe's ids relate to what was accepted before.
#[derive(Debug, Clone, PartialEq)]
pub enum Admission {
    /// New: it would get this sequence number.
    New { map_seq: u64 },
    /// A retry of an accepted keyframe (same ids, same content): its sequence number.
    Retry { map_seq: u64 },
}

impl Scheduler {
    pub fn new(limits: Limits) -> Self {
        Self {
            limits,
            ..Default::default()
        }
    }

    /// Restores the journal's counters and keyframes (all queued).
    pub fn restore(&mut self, maps: HashMap<String, MapCounter>, jobs: Vec<ReconstructJob>) {
        self.maps = maps;
        for mut job in jobs {
            job.attempt = 0;
            let key = (job.keyframe.id.map_id.clone(), job.map_seq);
            let c = self.maps.entry(key.0.clone()).or_default();
            c.next_seq = c.next_seq.max(job.map_seq + 1);
            self.queue.push_back(key.clone());
            self.retained.insert(key, Retained::queued(job));
        }
    }

    /// Whether `map_id` was deleted.
    pub fn is_deleted(&self, map_id: &str) -> bool {
        self.deleted.contains(map_id)
    }

    /// What the merger says of whether `map_id` is finished.
    pub fn set_finished(&mut self, map_id: &str, finished: bool) {
        if finished {
            if !self.finished.contains(map_id) {
                self.finished.insert(map_id.to_owned());
            }
        } else {
            self.finished.remove(map_id);
        }
    }

    /// Maps deleted before (from the journal).
    pub fn restore_deleted(&mut self, deleted: std::collections::BTreeSet<String>) {
        self.deleted = deleted;
    }

    /// The map was deleted: forgets its keyframes (queued, at workers, awaiting the
    /// merge), its retry table and counter, and refuses its keyframes from now on. Returns
    /// how many keyframes it forgot. A worker's late answer for one of them finds nothing.
    pub fn delete_map(&mut self, map_id: &str) -> usize {
        self.deleted.insert(map_id.to_owned());
        self.maps.remove(map_id);
        self.queue.retain(|(m, _)| m != map_id);
        let before = self.retained.len();
        self.retained.retain(|(m, _), _| m != map_id);
        before - self.retained.len()
    }

    /// Decides whether a keyframe is new, a retry, a conflicting duplicate, or must wait.
    pub fn admission(&self, key: &DedupKey, digest: &[u8; 32]) -> Result<Admission, WireError> {
        if self.deleted.contains(&key.map_id) {
            return Err(WireError::new(
                ErrorCode::MapDeleted,
                format!(
                    "map `{}` was deleted by the ground station and its id is retired: send \
                     to another map",
                    key.map_id
                ),
            ));
        }
        let counter = self.maps.get(&key.map_id);
        if let Some((seq, d)) = counter.and_then(|c| c.seen.get(key)) {
            // A retry of an accepted keyframe gets its answer even once the map is finished.
            if d == digest {
                return Ok(Admission::Retry { map_seq: *seq });
            }
            return Err(WireError::new(
                ErrorCode::Duplicate,
                format!(
                    "drone `{}` drone_seq {} (session {:?}) was already accepted as map_seq {seq} \
                     with other content: a drone that restarts its counter must send a new \
                     `drone_session`",
                    key.drone_id, key.drone_seq, key.drone_session
                ),
            ));
        }
        if self.finished.contains(&key.map_id) {
            return Err(WireError::new(
                ErrorCode::MapFinished,
                format!(
                    "map `{}` is finished (the ground station closed it): it takes keyframes \
                     again once reopened (POST /maps/{}/reopen)",
                    key.map_id, key.map_id
                ),
            ));
        }
        let mark = counter.and_then(|c| {
            c.forgotten
                .get(&(key.drone_id.clone(), key.drone_session.clone()))
        });
        if let Some((forgotten_seq, _)) = mark
            && key.drone_seq <= *forgotten_seq
        {
            return Err(WireError::new(
                ErrorCode::Duplicate,
                format!(
                    "drone `{}` drone_seq {} (session {:?}) is older than the {} keyframes of \
                     map `{}` ingest remembers (it may be in the map already): not taken again",
                    key.drone_id,
                    key.drone_seq,
                    key.drone_session,
                    self.limits.retry_window,
                    key.map_id
                ),
            ));
        }
        if self.queue.len() >= self.limits.queue_capacity {
            return Err(WireError::new(
                ErrorCode::Overloaded,
                format!(
                    "{} keyframes are waiting for a worker (the limit): retry later",
                    self.queue.len()
                ),
            ));
        }
        if self.retained.len() >= self.limits.retained_capacity {
            return Err(WireError::new(
                ErrorCode::Overloaded,
                format!(
                    "{} accepted keyframes are not yet in their maps (the limit): retry later",
                    self.retained.len()
                ),
            ));
        }
        Ok(Admission::New {
            map_seq: counter.map(|c| c.next_seq).unwrap_or(0),
        })
    }

    /// What admitting one more keyframe into `map_id` makes the retry table forget (pass
    /// it to the journal, then to [`Self::admit`]).
    pub fn evictions(&self, map_id: &str) -> Evictions {
        self.maps
            .get(map_id)
            .map(|c| c.evictions(self.limits.retry_window))
            .unwrap_or_default()
    }

    /// Takes a keyframe that was journaled under `job.map_seq` (from [`Self::admission`]),
    /// forgetting `evicted` (from [`Self::evictions`]).
    pub fn admit(
        &mut self,
        job: ReconstructJob,
        key: DedupKey,
        digest: [u8; 32],
        evicted: &Evictions,
    ) {
        let map_seq = job.map_seq;
        let c = self.maps.entry(key.map_id.clone()).or_default();
        c.next_seq = c.next_seq.max(map_seq + 1);
        let k = (key.map_id.clone(), map_seq);
        c.evict(evicted);
        c.remember(key, map_seq, digest);
        self.queue.push_back(k.clone());
        self.retained.insert(k, Retained::queued(job));
    }

    pub fn worker_joined(&mut self, id: &str) -> bool {
        if self.workers.contains_key(id) {
            return false;
        }
        self.workers.insert(
            id.to_string(),
            Worker {
                outstanding: 0,
                gone: watch::channel(false).0,
            },
        );
        true
    }

    /// Removes a worker; its dispatches see `gone` and end as [`Outcome::WorkerLost`].
    pub fn worker_left(&mut self, id: &str) -> Option<usize> {
        let w = self.workers.remove(id)?;
        // Nobody listening (no job in flight) is fine: the flag is only a wake-up.
        let _no_listener_is_fine = w.gone.send(true);
        Some(w.outstanding)
    }

    /// Hands queued jobs to workers with spare capacity: the least loaded worker (ties:
    /// smallest id), not the one that failed the job last while another is live.
    pub fn assignments(&mut self) -> Vec<Assignment> {
        let mut out = Vec::new();
        let limit = self.limits.max_in_flight_per_worker;
        let mut skipped = VecDeque::new();
        while let Some(key) = self.queue.pop_front() {
            let Some(r) = self.retained.get_mut(&key) else {
                continue; // forgotten (acknowledged) while queued
            };
            if r.state != JobState::Queued {
                continue;
            }
            let free = |avoid: Option<&String>| {
                self.workers
                    .iter()
                    .filter(|(id, w)| w.outstanding < limit && Some(*id) != avoid)
                    .min_by_key(|(id, w)| (w.outstanding, (*id).clone()))
                    .map(|(id, _)| id.clone())
            };
            let others_live = self.workers.keys().any(|id| Some(id) != r.avoid.as_ref());
            let choice = if others_live {
                free(r.avoid.as_ref())
            } else {
                free(None)
            };
            let Some(worker) = choice else {
                if self.workers.values().all(|w| w.outstanding >= limit) {
                    self.queue.push_front(key);
                    break;
                }
                // Only the worker to avoid has room: let this one wait, try the next.
                skipped.push_back(key);
                continue;
            };
            let Some(w) = self.workers.get_mut(&worker) else {
                skipped.push_back(key);
                continue;
            };
            w.outstanding += 1;
            r.state = JobState::InFlight {
                worker: worker.clone(),
            };
            let mut job = r.job.clone();
            job.attempt = r.failures + r.losses + 1;
            out.push(Assignment {
                job,
                worker,
                gone: w.gone.subscribe(),
            });
        }
        while let Some(k) = skipped.pop_back() {
            self.queue.push_front(k);
        }
        out
    }

    /// Records how a dispatch ended; returns the keyframe to give up on, if any.
    pub fn finished(
        &mut self,
        worker: &str,
        map_id: &str,
        map_seq: u64,
        outcome: Outcome,
        now: Instant,
    ) -> Option<GiveUp> {
        if let Some(w) = self.workers.get_mut(worker) {
            w.outstanding = w.outstanding.saturating_sub(1);
        }
        let key = (map_id.to_string(), map_seq);
        let r = self.retained.get_mut(&key)?;
        if r.state
            != (JobState::InFlight {
                worker: worker.to_string(),
            })
        {
            return None; // acknowledged meanwhile, or taken over by a redelivery
        }
        let reason = match outcome {
            Outcome::Published => {
                r.state = JobState::Published { at: now };
                return None;
            }
            Outcome::Failed(reason) => {
                r.failures += 1;
                r.avoid = Some(worker.to_string());
                reason
            }
            Outcome::WorkerLost(reason) => {
                r.losses += 1;
                reason
            }
        };
        if r.failures >= self.limits.max_attempts || r.losses >= self.limits.max_worker_losses {
            let reason = format!(
                "no worker reconstructed it: {} failures, {} worker deaths; last: {reason}",
                r.failures, r.losses
            );
            r.state = JobState::Failed {
                reason: reason.clone(),
                at: now,
            };
            return Some(GiveUp {
                map_id: map_id.to_string(),
                map_seq,
                reason,
            });
        }
        r.state = JobState::Queued;
        self.queue.push_front(key);
        None
    }

    /// The merger durably applied every `map_seq < durable_seq`: forgets those keyframes;
    /// returns their sequence numbers (to remove from the journal).
    pub fn acknowledged(&mut self, map_id: &str, durable_seq: u64) -> Vec<u64> {
        let keys: Vec<(String, u64)> = self
            .retained
            .range((map_id.to_string(), 0)..(map_id.to_string(), durable_seq))
            .map(|(k, _)| k.clone())
            .collect();
        for k in &keys {
            self.retained.remove(k);
        }
        keys.into_iter().map(|(_, s)| s).collect()
    }

    /// The merger asks for these sequence numbers: published ones (past the grace period)
    /// are queued again at the front; failed ones are returned to publish again.
    pub fn repair(&mut self, map_id: &str, seqs: &[u64], now: Instant) -> (usize, Vec<GiveUp>) {
        let mut requeued = 0;
        let mut failures = Vec::new();
        for &seq in seqs.iter().rev() {
            let key = (map_id.to_string(), seq);
            let Some(r) = self.retained.get_mut(&key) else {
                continue;
            };
            match &r.state {
                JobState::Published { at }
                    if now.duration_since(*at) >= self.limits.repair_grace =>
                {
                    r.state = JobState::Queued;
                    self.queue.push_front(key);
                    requeued += 1;
                }
                JobState::Failed { reason, at }
                    if now.duration_since(*at) >= self.limits.repair_grace =>
                {
                    failures.push(GiveUp {
                        map_id: map_id.to_string(),
                        map_seq: seq,
                        reason: reason.clone(),
                    });
                    r.state = JobState::Failed {
                        reason: reason.clone(),
                        at: now,
                    };
                }
                _ => {}
            }
        }
        (requeued, failures)
    }

    /// Results not acknowledged within `ack_timeout`: published ones are queued again
    /// (count returned), failed ones returned to publish again.
    pub fn expire(&mut self, now: Instant) -> (usize, Vec<GiveUp>) {
        let timeout = self.limits.ack_timeout;
        let mut requeued = Vec::new();
        let mut failures = Vec::new();
        for (key, r) in self.retained.iter_mut() {
            match &r.state {
                JobState::Published { at } if now.duration_since(*at) >= timeout => {
                    r.state = JobState::Queued;
                    requeued.push(key.clone());
                }
                JobState::Failed { reason, at } if now.duration_since(*at) >= timeout => {
                    failures.push(GiveUp {
                        map_id: key.0.clone(),
                        map_seq: key.1,
                        reason: reason.clone(),
                    });
                    r.state = JobState::Failed {
                        reason: reason.clone(),
                        at: now,
                    };
                }
                _ => {}
            }
        }
        let n = requeued.len();
        // Oldest first, ahead of new work: the map is waiting for them.
        for k in requeued.into_iter().rev() {
            self.queue.push_front(k);
        }
        (n, failures)
    }

    /// Ingest's queues in total and per map (maps with retained keyframes, by id).
    pub fn queues(&self) -> terrainmesh_proto::codec::IngestQueues {
        use terrainmesh_proto::codec::MapQueueDepth;
        let mut maps: BTreeMap<&str, MapQueueDepth> = BTreeMap::new();
        for ((map_id, _), r) in &self.retained {
            let m = maps.entry(map_id).or_insert_with(|| MapQueueDepth {
                map_id: map_id.clone(),
                ..Default::default()
            });
            match r.state {
                JobState::Queued => m.queued += 1,
                JobState::InFlight { .. } => m.in_flight += 1,
                JobState::Published { .. } | JobState::Failed { .. } => m.awaiting_merge += 1,
            }
        }
        terrainmesh_proto::codec::IngestQueues {
            queued: self.queue.len() as u64,
            in_flight: self.in_flight() as u64,
            retained: self.retained.len() as u64,
            workers_live: self.workers.len() as u32,
            queue_capacity: self.limits.queue_capacity as u64,
            retained_capacity: self.limits.retained_capacity as u64,
            maps: maps.into_values().collect(),
        }
    }

    pub fn queue_len(&self) -> usize {
        self.queue.len()
    }

    pub fn retained_len(&self) -> usize {
        self.retained.len()
    }

    pub fn in_flight(&self) -> usize {
        self.workers.values().map(|w| w.outstanding).sum()
    }

    pub fn workers_live(&self) -> usize {
        self.workers.len()
    }

    /// A retained keyframe's state (tests, diagnostics).
    pub fn state_of(&self, map_id: &str, map_seq: u64) -> Option<&Retained> {
        self.retained.get(&(map_id.to_string(), map_seq))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use terrainmesh_geometry::keyframe::{ImageData, Keyframe, KeyframeId};
    use terrainmesh_geometry::{Image, Intrinsics, Pose, SparsePoint};

    /// A tiny keyframe job of map `m`, drone `d`, at `seq` (also the journal's tests).
    pub(crate) fn job(seq: u64) -> (ReconstructJob, DedupKey) {
        let kf = Keyframe {
            id: KeyframeId {
                map_id: "m".into(),
                drone_id: "d".into(),
                drone_seq: seq,
            },
            capture_time_ns: 0,
            intrinsics: Intrinsics::square(4, 4.0),
            world_from_camera: Pose::identity(),
            image: ImageData::Rgb8(Image::filled(4, 4, 3, 9)),
            keypoints: vec![SparsePoint {
                u: 1.0,
                v: 1.0,
                depth_m: 5.0,
            }],
            sigma_m: None,
            drone_session: String::new(),
            geodetic_origin: None,
        };
        let key = DedupKey {
            map_id: "m".into(),
            drone_id: "d".into(),
            drone_session: String::new(),
            drone_seq: seq,
        };
        (
            ReconstructJob {
                keyframe: kf,
                map_seq: seq,
                attempt: 0,
            },
            key,
        )
    }

    fn admitted(n: u64) -> Scheduler {
        let mut s = Scheduler::new(Limits::default());
        for i in 0..n {
            let (j, k) = job(i);
            assert_eq!(
                s.admission(&k, &[i as u8; 32]).expect("admit"),
                Admission::New { map_seq: i }
            );
            let e = s.evictions("m");
            s.admit(j, k, [i as u8; 32], &e);
        }
        s
    }

    #[test]
    fn the_retry_table_is_bounded_and_refuses_what_it_forgot() {
        let mut s = Scheduler::new(Limits {
            retry_window: 4,
            ..Limits::default()
        });
        for i in 0..10u64 {
            let (j, k) = job(i);
            assert_eq!(
                s.admission(&k, &[i as u8; 32]).expect("new"),
                Admission::New { map_seq: i }
            );
            let e = s.evictions("m");
            assert_eq!(e.seen.len(), usize::from(i >= 4), "at {i}");
            s.admit(j, k, [i as u8; 32], &e);
            let c = &s.maps["m"];
            assert!(c.seen.len() <= 4 && c.seen.len() == c.by_seq.len());
        }
        // The latest four are still recognised as retries.
        for i in 6..10u64 {
            assert_eq!(
                s.admission(&job(i).1, &[i as u8; 32]).expect("retry"),
                Admission::Retry { map_seq: i }
            );
        }
        // Older ones are refused as stale, whatever their content, not taken twice.
        for i in [0u64, 3, 5] {
            let e = s.admission(&job(i).1, &[i as u8; 32]).expect_err("stale");
            assert_eq!(e.code, ErrorCode::Duplicate);
            assert!(
                e.reason.contains("older than the 4 keyframes"),
                "{}",
                e.reason
            );
        }
        assert_eq!(s.maps["m"].forgotten[&("d".into(), String::new())], (5, 5));
        // The same drone after a reboot (a new session) starts again at drone_seq 0.
        let mut k = job(0).1;
        k.drone_session = "boot-2".into();
        assert_eq!(
            s.admission(&k, &[0; 32]).expect("new session"),
            Admission::New { map_seq: 10 }
        );
    }

    #[test]
    fn forgotten_sessions_are_bounded_too() {
        let mut s = Scheduler::new(Limits {
            retry_window: 1,
            ..Limits::default()
        });
        let n = MAX_FORGOTTEN_SESSIONS as u64 + 500;
        for i in 0..n {
            let (mut j, mut k) = job(i);
            k.drone_session = format!("boot-{i}");
            j.keyframe.drone_session = k.drone_session.clone();
            let e = s.evictions("m");
            s.admit(j, k, [0; 32], &e);
        }
        let c = &s.maps["m"];
        assert_eq!(c.seen.len(), 1);
        assert_eq!(c.forgotten.len(), MAX_FORGOTTEN_SESSIONS);
        // The sessions dropped are the oldest: the most recent forgotten one is kept.
        assert!(
            c.forgotten
                .contains_key(&("d".into(), format!("boot-{}", n - 2)))
        );
        assert!(!c.forgotten.contains_key(&("d".into(), "boot-0".into())));
    }

    #[test]
    fn retries_are_recognised_by_content_and_conflicts_rejected() {
        let s = admitted(2);
        let (_, k) = job(1);
        assert_eq!(
            s.admission(&k, &[1; 32]).expect("retry"),
            Admission::Retry { map_seq: 1 }
        );
        let e = s.admission(&k, &[7; 32]).expect_err("other content");
        assert_eq!(e.code, ErrorCode::Duplicate);
        assert!(e.reason.contains("drone_session"), "{}", e.reason);
        let rebooted = DedupKey {
            drone_session: "boot-2".into(),
            ..k
        };
        assert_eq!(
            s.admission(&rebooted, &[7; 32]).expect("new session"),
            Admission::New { map_seq: 2 }
        );
    }

    #[test]
    fn a_keyframe_is_kept_until_the_watermark_passes_it_and_redelivered_after_the_ack_timeout() {
        let mut s = admitted(3);
        s.worker_joined("w1");
        let t0 = Instant::now();
        let a = s.assignments();
        assert_eq!(a.len(), 2, "two in flight per worker");
        for x in &a {
            assert!(
                s.finished("w1", "m", x.job.map_seq, Outcome::Published, t0)
                    .is_none()
            );
        }
        assert_eq!(s.assignments().len(), 1);
        assert!(s.finished("w1", "m", 2, Outcome::Published, t0).is_none());
        assert_eq!(s.retained_len(), 3, "published is not acknowledged");
        assert_eq!(s.acknowledged("m", 1), vec![0]);
        // Seq 1 and 2 were never acknowledged (their results were lost): after the ack
        // timeout they are sent again.
        let (n, f) = s.expire(t0 + s.limits.ack_timeout);
        assert_eq!((n, f.len()), (2, 0));
        let again: Vec<u64> = s.assignments().iter().map(|a| a.job.map_seq).collect();
        assert_eq!(again, vec![1, 2]);
        assert_eq!(s.acknowledged("m", 3), vec![1, 2]);
        assert_eq!(s.retained_len(), 0);
    }

    #[test]
    fn queues_count_each_retained_keyframe_once_where_it_is() {
        let mut s = admitted(5);
        s.worker_joined("w1");
        let t0 = Instant::now();
        let a = s.assignments();
        assert_eq!(a.len(), 2);
        s.finished("w1", "m", a[0].job.map_seq, Outcome::Published, t0);
        let q = s.queues();
        assert_eq!(
            (q.queued, q.in_flight, q.retained, q.workers_live),
            (3, 1, 5, 1)
        );
        assert_eq!(q.maps.len(), 1);
        let m = &q.maps[0];
        assert_eq!(m.map_id, "m");
        assert_eq!((m.queued, m.in_flight, m.awaiting_merge), (3, 1, 1));
        assert_eq!(m.queued + m.in_flight + m.awaiting_merge, q.retained);
        assert_eq!(q.queue_capacity, s.limits.queue_capacity as u64);
        // Everything published, then the merger's watermark past it: nothing retained.
        s.finished("w1", "m", a[1].job.map_seq, Outcome::Published, t0);
        loop {
            let more = s.assignments();
            if more.is_empty() {
                break;
            }
            for x in more {
                s.finished("w1", "m", x.job.map_seq, Outcome::Published, t0);
            }
        }
        let q = s.queues();
        assert_eq!((q.queued, q.in_flight, q.maps[0].awaiting_merge), (0, 0, 5));
        s.acknowledged("m", 5);
        let q = s.queues();
        assert_eq!((q.queued, q.retained), (0, 0), "{q:?}");
        assert!(q.maps.is_empty());
    }

    #[test]
    fn a_repair_request_resends_a_published_result_at_once() {
        let mut s = admitted(2);
        s.worker_joined("w1");
        let t0 = Instant::now();
        for a in s.assignments() {
            s.finished("w1", "m", a.job.map_seq, Outcome::Published, t0);
        }
        assert_eq!(s.repair("m", &[0], t0).0, 0, "within the grace period");
        let t1 = t0 + s.limits.repair_grace;
        assert_eq!(s.repair("m", &[0, 5], t1).0, 1, "unknown seq 5 ignored");
        let a = s.assignments();
        assert_eq!(a.len(), 1);
        assert_eq!(a[0].job.map_seq, 0);
    }

    #[test]
    fn two_worker_deaths_on_one_keyframe_spend_no_attempts_and_the_job_avoids_a_failing_worker() {
        let mut s = admitted(1);
        let t = Instant::now();
        s.worker_joined("a");
        s.worker_joined("b");
        s.worker_joined("c");
        let x = s.assignments().remove(0);
        assert_eq!(x.worker, "a");
        s.worker_left("a");
        assert!(x.gone.has_changed().unwrap_or(true));
        assert!(
            s.finished("a", "m", 0, Outcome::WorkerLost("left".into()), t)
                .is_none()
        );
        let y = s.assignments().remove(0);
        assert_eq!(y.worker, "b");
        s.worker_left("b");
        assert!(
            s.finished("b", "m", 0, Outcome::WorkerLost("left".into()), t)
                .is_none()
        );
        let z = s.assignments().remove(0);
        assert_eq!((z.worker.as_str(), z.job.attempt), ("c", 3));
        let r = s.state_of("m", 0).expect("retained");
        assert_eq!((r.failures, r.losses), (0, 2));
        // A worker that fails the job does not get it back while another is live.
        s.worker_joined("d");
        assert!(
            s.finished("c", "m", 0, Outcome::Failed("timeout".into()), t)
                .is_none()
        );
        let next = s.assignments().remove(0);
        assert_eq!(next.worker, "d", "c failed it last");
        assert!(s.finished("d", "m", 0, Outcome::Published, t).is_none());
    }

    #[test]
    fn a_keyframe_that_fails_everywhere_is_given_up_and_its_failure_repeated_until_acknowledged() {
        let mut s = admitted(1);
        let t = Instant::now();
        s.worker_joined("w");
        let mut give_up = None;
        for _ in 0..s.limits.max_attempts {
            let a = s.assignments().remove(0);
            assert_eq!(a.worker, "w", "the only worker is used again");
            give_up = s.finished("w", "m", 0, Outcome::Failed("boom".into()), t);
        }
        let g = give_up.expect("given up");
        assert_eq!(g.map_seq, 0);
        assert!(s.assignments().is_empty());
        let (_, again) = s.expire(t + s.limits.ack_timeout);
        assert_eq!(
            again.len(),
            1,
            "the failure is published again until acknowledged"
        );
        assert_eq!(s.acknowledged("m", 1), vec![0]);
    }

    #[test]
    fn overloaded_when_the_queue_or_the_retained_set_is_full() {
        let mut s = admitted(0);
        s.limits.queue_capacity = 2;
        s.limits.retained_capacity = 3;
        for i in 0..2 {
            let (j, k) = job(i);
            let e = s.evictions("m");
            s.admit(j, k, [0; 32], &e);
        }
        let (_, k) = job(2);
        assert_eq!(
            s.admission(&k, &[0; 32]).expect_err("queue").code,
            ErrorCode::Overloaded
        );
        s.worker_joined("w");
        for a in s.assignments() {
            s.finished("w", "m", a.job.map_seq, Outcome::Published, Instant::now());
        }
        let (j, k) = job(2);
        let e = s.evictions("m");
        s.admit(j, k, [0; 32], &e);
        let (_, k) = job(3);
        assert_eq!(
            s.admission(&k, &[0; 32]).expect_err("retained").code,
            ErrorCode::Overloaded
        );
    }
}
