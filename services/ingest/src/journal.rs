//! Ingest's durable journal (a [`Store`]): every accepted keyframe with its sequence
//! number, the retry table, and the per-map counters, written in one transaction *before*
//! the drone is acknowledged. A keyframe leaves the journal only once the merger reports it
//! durably applied (its watermark passed it).
//!
//! Tables: `jobs` (map, map_seq) -> encoded `ReconstructRequest`; `seen` (map, drone,
//! drone_session, drone_seq) -> (map_seq, sha256 of the keyframe bytes); `next_seq` map ->
//! the next sequence number.

use crate::scheduler::{DedupKey, MapCounter};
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

/// What the journal holds at start.
#[derive(Debug, Default)]
pub struct Loaded {
    pub maps: HashMap<String, MapCounter>,
    /// Accepted keyframes not yet durably in their map, in (map, map_seq) order.
    pub jobs: Vec<ReconstructJob>,
    /// Stored jobs that did not decode (left in place, reported).
    pub unreadable: usize,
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

    /// Records one accepted keyframe (job, retry entry, counter) in one transaction.
    pub fn accept(
        &self,
        job: &ReconstructJob,
        key: &DedupKey,
        digest: [u8; 32],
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

    /// Everything the journal holds.
    pub fn load(&self) -> Result<Loaded, StoreError> {
        let s = &*self.store;
        s.read(|t| {
            let mut out = Loaded::default();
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
                out.maps.entry(map.to_string()).or_default().seen.insert(
                    DedupKey {
                        map_id: map.to_string(),
                        drone_id: drone.to_string(),
                        drone_session: session.to_string(),
                        drone_seq: dseq,
                    },
                    (seq, digest),
                );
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
