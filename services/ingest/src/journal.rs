//! Ingest's durable journal (a [`Store`]): every accepted keyframe with its sequence
//! number, the retry table, and the per-map counters, written in one transaction *before*
//! the drone is acknowledged. A keyframe leaves the journal only once the merger reports it
//! durably applied (its watermark passed it).
//!
//! Tables: `jobs` (map, map_seq) -> encoded `ReconstructRequest`; `seen` (map, drone,
//! drone_session, drone_seq) -> (map_seq, sha256 of the keyframe bytes), bounded to each
//! map's retry window; `forgotten` (map, drone, drone_session) -> (highest drone_seq that
//! left the window, its map_seq); `next_seq` map -> the next sequence number; `deleted` map
//! -> () for maps the ground station deleted (their ids are retired).

use crate::scheduler::{DedupKey, Evictions, MapCounter};
use redb::{ReadableTable, TableDefinition};
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;
use terrainmesh_proto::codec::{self, ReconstructJob};
use terrainmesh_runtime::store::{Store, StoreError, fail};
use tracing::warn;

const JOBS: TableDefinition<(&str, u64), &[u8]> = TableDefinition::new("jobs");
/// (map, drone, drone_session, drone_seq).
type SeenKey<'a> = (&'a str, &'a str, &'a str, u64);
/// (map_seq, sha256 of the keyframe bytes).
type SeenValue = (u64, [u8; 32]);
const SEEN: TableDefinition<SeenKey, SeenValue> = TableDefinition::new("seen");
const NEXT_SEQ: TableDefinition<&str, u64> = TableDefinition::new("next_seq");
/// (map, drone, drone_session) -> (highest forgotten drone_seq, its map_seq).
const FORGOTTEN: TableDefinition<(&str, &str, &str), (u64, u64)> =
    TableDefinition::new("forgotten");
const DELETED: TableDefinition<&str, ()> = TableDefinition::new("deleted");

/// What the journal holds at start.
#[derive(Debug, Default)]
pub struct Loaded {
    pub maps: HashMap<String, MapCounter>,
    /// Accepted keyframes not yet durably in their map, in (map, map_seq) order.
    pub jobs: Vec<ReconstructJob>,
    /// Stored jobs that did not decode (left in place, reported).
    pub unreadable: usize,
    /// Maps that were deleted.
    pub deleted: std::collections::BTreeSet<String>,
}

/// The journal (module docs). Blocking: call from `spawn_blocking`.
#[derive(Debug, Clone)]
pub struct Journal {
    store: Arc<Store>,
}

impl Journal {
    /// Opens `DIR/ingest.redb`.
    pub fn open(dir: &Path) -> Result<Self, StoreError> {
        Ok(Self {
            store: Arc::new(Store::open(&dir.join("ingest.redb"))?),
        })
    }

    pub fn store(&self) -> Arc<Store> {
        self.store.clone()
    }

    /// Records one accepted keyframe (job, retry entry, counter) and what the retry table
    /// forgets for it, in one transaction.
    pub fn accept(
        &self,
        job: &ReconstructJob,
        key: &DedupKey,
        digest: [u8; 32],
        evicted: &Evictions,
    ) -> Result<(), StoreError> {
        let s = &*self.store;
        let bytes = codec::encode_request(job);
        s.write(|t| {
            let map = key.map_id.as_str();
            t.open_table(JOBS)
                .map_err(|e| fail(s, e))?
                .insert((map, job.map_seq), bytes.as_slice())
                .map_err(|e| fail(s, e))?;
            t.open_table(SEEN)
                .map_err(|e| fail(s, e))?
                .insert(
                    (
                        map,
                        key.drone_id.as_str(),
                        key.drone_session.as_str(),
                        key.drone_seq,
                    ),
                    (job.map_seq, digest),
                )
                .map_err(|e| fail(s, e))?;
            t.open_table(NEXT_SEQ)
                .map_err(|e| fail(s, e))?
                .insert(map, job.map_seq + 1)
                .map_err(|e| fail(s, e))?;
            if evicted.seen.is_empty() && evicted.sessions_dropped.is_empty() {
                return Ok(());
            }
            let mut seen = t.open_table(SEEN).map_err(|e| fail(s, e))?;
            let mut forgotten = t.open_table(FORGOTTEN).map_err(|e| fail(s, e))?;
            for (k, map_seq) in &evicted.seen {
                let (drone, session) = (k.drone_id.as_str(), k.drone_session.as_str());
                seen.remove((map, drone, session, k.drone_seq))
                    .map_err(|e| fail(s, e))?;
                let before = forgotten
                    .get((map, drone, session))
                    .map_err(|e| fail(s, e))?
                    .map(|v| v.value());
                if before.is_none_or(|(dseq, _)| k.drone_seq >= dseq) {
                    forgotten
                        .insert((map, drone, session), (k.drone_seq, *map_seq))
                        .map_err(|e| fail(s, e))?;
                }
            }
            for (drone, session) in &evicted.sessions_dropped {
                forgotten
                    .remove((map, drone.as_str(), session.as_str()))
                    .map_err(|e| fail(s, e))?;
            }
            Ok(())
        })
    }

    /// Forgets keyframes the merger has durably applied.
    pub fn forget(&self, map: &str, seqs: &[u64]) -> Result<(), StoreError> {
        if seqs.is_empty() {
            return Ok(());
        }
        let s = &*self.store;
        s.write(|t| {
            let mut jobs = t.open_table(JOBS).map_err(|e| fail(s, e))?;
            for &seq in seqs {
                jobs.remove((map, seq)).map_err(|e| fail(s, e))?;
            }
            Ok(())
        })
    }

    /// Forgets everything of a deleted map (its keyframes, retry table and counter) and
    /// records the deletion, in one transaction.
    pub fn delete_map(&self, map: &str) -> Result<(), StoreError> {
        let s = &*self.store;
        s.write(|t| {
            t.open_table(JOBS)
                .map_err(|e| fail(s, e))?
                .retain_in((map, 0)..=(map, u64::MAX), |_, _| false)
                .map_err(|e| fail(s, e))?;
            t.open_table(SEEN)
                .map_err(|e| fail(s, e))?
                .retain(|k, _| k.0 != map)
                .map_err(|e| fail(s, e))?;
            t.open_table(FORGOTTEN)
                .map_err(|e| fail(s, e))?
                .retain(|k, _| k.0 != map)
                .map_err(|e| fail(s, e))?;
            t.open_table(NEXT_SEQ)
                .map_err(|e| fail(s, e))?
                .remove(map)
                .map_err(|e| fail(s, e))?;
            t.open_table(DELETED)
                .map_err(|e| fail(s, e))?
                .insert(map, ())
                .map_err(|e| fail(s, e))?;
            Ok(())
        })
    }

    /// Everything the journal holds.
    pub fn load(&self) -> Result<Loaded, StoreError> {
        let s = &*self.store;
        s.read(|t| {
            let mut out = Loaded::default();
            if let Ok(deleted) = t.open_table(DELETED) {
                for e in deleted.iter().map_err(|e| fail(s, e))? {
                    let (k, _) = e.map_err(|e| fail(s, e))?;
                    out.deleted.insert(k.value().to_string());
                }
            }
            // A table that was never written does not exist yet: nothing to load.
            let Ok(next) = t.open_table(NEXT_SEQ) else {
                return Ok(out);
            };
            for e in next.iter().map_err(|e| fail(s, e))? {
                let (k, v) = e.map_err(|e| fail(s, e))?;
                out.maps.entry(k.value().to_string()).or_default().next_seq = v.value();
            }
            let seen = t.open_table(SEEN).map_err(|e| fail(s, e))?;
            for e in seen.iter().map_err(|e| fail(s, e))? {
                let (k, v) = e.map_err(|e| fail(s, e))?;
                let (map, drone, session, dseq) = k.value();
                let (seq, digest) = v.value();
                out.maps.entry(map.to_string()).or_default().remember(
                    DedupKey {
                        map_id: map.to_string(),
                        drone_id: drone.to_string(),
                        drone_session: session.to_string(),
                        drone_seq: dseq,
                    },
                    seq,
                    digest,
                );
            }
            // Written only once something left a window (journals of older versions lack it).
            if let Ok(forgotten) = t.open_table(FORGOTTEN) {
                for e in forgotten.iter().map_err(|e| fail(s, e))? {
                    let (k, v) = e.map_err(|e| fail(s, e))?;
                    let (map, drone, session) = k.value();
                    out.maps
                        .entry(map.to_string())
                        .or_default()
                        .forgotten
                        .insert((drone.to_string(), session.to_string()), v.value());
                }
            }
            let jobs = t.open_table(JOBS).map_err(|e| fail(s, e))?;
            for e in jobs.iter().map_err(|e| fail(s, e))? {
                let (k, v) = e.map_err(|e| fail(s, e))?;
                let (map, seq) = k.value();
                match codec::decode_request(v.value()) {
                    Ok(job) => out.jobs.push(job),
                    Err(err) => {
                        out.unreadable += 1;
                        warn!(map, seq, "journal entry does not decode: {err}");
                    }
                }
            }
            Ok(out)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scheduler::Scheduler;
    use crate::scheduler::tests::job;

    #[test]
    fn the_bounded_retry_table_survives_a_restart() {
        let dir = std::env::temp_dir().join(format!("tm-journal-window-{}", std::process::id()));
        let _fresh = std::fs::remove_dir_all(&dir); // absent is fine
        std::fs::create_dir_all(&dir).expect("dir");
        let journal = Journal::open(&dir).expect("open");
        let limits = crate::scheduler::Limits {
            retry_window: 3,
            ..Default::default()
        };
        let mut live = Scheduler::new(limits.clone());
        for i in 0..8 {
            let (j, k) = job(i);
            let e = live.evictions("m");
            journal.accept(&j, &k, [i as u8; 32], &e).expect("accept");
            live.admit(j, k, [i as u8; 32], &e);
        }
        drop(journal);
        let loaded = Journal::open(&dir).expect("reopen").load().expect("load");
        let (a, b) = (&loaded.maps["m"], &live.maps["m"]);
        assert_eq!(a.seen, b.seen);
        assert_eq!(a.by_seq, b.by_seq);
        assert_eq!(a.forgotten, b.forgotten);
        assert_eq!(a.seen.len(), 3);
        let mut restored = Scheduler::new(limits);
        restored.restore(loaded.maps, loaded.jobs);
        assert!(
            restored.admission(&job(4).1, &[4; 32]).is_err(),
            "stale after restart"
        );
        assert!(
            restored.admission(&job(7).1, &[7; 32]).is_ok(),
            "a retry after restart"
        );
        let _cleanup = std::fs::remove_dir_all(&dir); // best effort
    }
}
