//! The merger's durable state (a [`Store`], `merger.redb`): every applied mesh result and
//! each map's incarnation. A result is stored *before* it is applied, so the watermark the
//! merger publishes never runs ahead of the disk.
//!
//! Tables: `results` (map, map_seq) -> encoded `MeshResult` (the tail); `segments` (map,
//! first map_seq) -> a [`crate::segment`] snapshot of a run of applied keyframes, which
//! replaces their results in one transaction; `states` map -> a u64 map_seq (little-endian)
//! followed by the merge strategy's state after every keyframe below it (the paper merge's
//! global mesh, written with each of its segments); `maps` map -> incarnation; `deleted`
//! map -> when it was deleted (Unix seconds): a deleted map's id is retired, its results
//! are ignored and its data is gone; `finished` map -> when it was finished (Unix seconds).

use redb::{ReadableTable, TableDefinition};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use terrainmesh_runtime::store::{Store, StoreError, fail};

const RESULTS: TableDefinition<(&str, u64), &[u8]> = TableDefinition::new("results");
const MAPS: TableDefinition<&str, u64> = TableDefinition::new("maps");
const SEGMENTS: TableDefinition<(&str, u64), &[u8]> = TableDefinition::new("segments");
const STATES: TableDefinition<&str, &[u8]> = TableDefinition::new("states");
const DELETED: TableDefinition<&str, u64> = TableDefinition::new("deleted");
const FINISHED: TableDefinition<&str, u64> = TableDefinition::new("finished");

/// One stored map: its incarnation, its segments and its results, in sequence order.
#[derive(Debug, Default)]
pub struct StoredMap {
    pub incarnation: u64,
    pub segments: Vec<(u64, Vec<u8>)>,
    pub results: Vec<(u64, Vec<u8>)>,
    /// The strategy's state and the map_seq it is at (every seq below is in it).
    pub state: Option<(u64, Vec<u8>)>,
    /// When the map was finished (Unix seconds), if it is.
    pub finished_at: Option<u64>,
}

/// The merger's store (module docs). Blocking: call from `spawn_blocking`.
#[derive(Debug, Clone)]
pub struct MergerStore {
    store: Arc<Store>,
}

impl MergerStore {
    pub fn open(dir: &Path) -> Result<Self, StoreError> {
        Ok(Self {
            store: Arc::new(Store::open(&dir.join("merger.redb"))?),
        })
    }

    pub fn store(&self) -> Arc<Store> {
        self.store.clone()
    }

    /// Stores one result (and the map's incarnation when the map is new) in one transaction.
    pub fn put(
        &self,
        map: &str,
        seq: u64,
        bytes: &[u8],
        new_map_incarnation: Option<u64>,
    ) -> Result<(), StoreError> {
        let s = &*self.store;
        s.write(|t| {
            if let Some(inc) = new_map_incarnation {
                t.open_table(MAPS)
                    .map_err(|e| fail(s, e))?
                    .insert(map, inc)
                    .map_err(|e| fail(s, e))?;
            }
            t.open_table(RESULTS)
                .map_err(|e| fail(s, e))?
                .insert((map, seq), bytes)
                .map_err(|e| fail(s, e))?;
            Ok(())
        })
    }

    /// Replaces the results `first..end` of a map by one segment (and, for strategies
    /// with one, the strategy's state at `end`), in one transaction.
    pub fn compact(
        &self,
        map: &str,
        first: u64,
        end: u64,
        segment: &[u8],
        state: Option<&[u8]>,
    ) -> Result<(), StoreError> {
        let s = &*self.store;
        s.write(|t| {
            if let Some(state) = state {
                let mut value = Vec::with_capacity(8 + state.len());
                value.extend_from_slice(&end.to_le_bytes());
                value.extend_from_slice(state);
                t.open_table(STATES)
                    .map_err(|e| fail(s, e))?
                    .insert(map, value.as_slice())
                    .map_err(|e| fail(s, e))?;
            }
            t.open_table(SEGMENTS)
                .map_err(|e| fail(s, e))?
                .insert((map, first), segment)
                .map_err(|e| fail(s, e))?;
            let mut results = t.open_table(RESULTS).map_err(|e| fail(s, e))?;
            for seq in first..end {
                results.remove((map, seq)).map_err(|e| fail(s, e))?;
            }
            Ok(())
        })
    }

    /// Deletes everything stored of `map` and retires its id, in one transaction.
    pub fn delete_map(&self, map: &str, deleted_at_unix_s: u64) -> Result<(), StoreError> {
        let s = &*self.store;
        s.write(|t| {
            t.open_table(MAPS)
                .map_err(|e| fail(s, e))?
                .remove(map)
                .map_err(|e| fail(s, e))?;
            t.open_table(STATES)
                .map_err(|e| fail(s, e))?
                .remove(map)
                .map_err(|e| fail(s, e))?;
            for table in [RESULTS, SEGMENTS] {
                t.open_table(table)
                    .map_err(|e| fail(s, e))?
                    .retain_in((map, 0)..=(map, u64::MAX), |_, _| false)
                    .map_err(|e| fail(s, e))?;
            }
            t.open_table(FINISHED)
                .map_err(|e| fail(s, e))?
                .remove(map)
                .map_err(|e| fail(s, e))?;
            t.open_table(DELETED)
                .map_err(|e| fail(s, e))?
                .insert(map, deleted_at_unix_s)
                .map_err(|e| fail(s, e))?;
            Ok(())
        })
    }

    /// Marks `map` finished at this time (Unix seconds), or reopened (`None`).
    pub fn set_finished(
        &self,
        map: &str,
        finished_at_unix_s: Option<u64>,
    ) -> Result<(), StoreError> {
        let s = &*self.store;
        s.write(|t| {
            let mut finished = t.open_table(FINISHED).map_err(|e| fail(s, e))?;
            match finished_at_unix_s {
                Some(at) => finished.insert(map, at).map_err(|e| fail(s, e))?,
                None => finished.remove(map).map_err(|e| fail(s, e))?,
            };
            Ok(())
        })
    }

    /// The deleted maps: id -> when (Unix seconds).
    pub fn deleted(&self) -> Result<BTreeMap<String, u64>, StoreError> {
        let s = &*self.store;
        s.read(|t| {
            let mut out = BTreeMap::new();
            let Ok(deleted) = t.open_table(DELETED) else {
                return Ok(out);
            };
            for e in deleted.iter().map_err(|e| fail(s, e))? {
                let (k, v) = e.map_err(|e| fail(s, e))?;
                out.insert(k.value().to_string(), v.value());
            }
            Ok(out)
        })
    }

    /// Every stored map.
    pub fn load(&self) -> Result<BTreeMap<String, StoredMap>, StoreError> {
        let s = &*self.store;
        s.read(|t| {
            let mut out: BTreeMap<String, StoredMap> = BTreeMap::new();
            // Tables that were never written do not exist yet: nothing stored.
            let Ok(maps) = t.open_table(MAPS) else {
                return Ok(out);
            };
            for e in maps.iter().map_err(|e| fail(s, e))? {
                let (k, v) = e.map_err(|e| fail(s, e))?;
                out.entry(k.value().to_string()).or_default().incarnation = v.value();
            }
            if let Ok(segments) = t.open_table(SEGMENTS) {
                for e in segments.iter().map_err(|e| fail(s, e))? {
                    let (k, v) = e.map_err(|e| fail(s, e))?;
                    let (map, first) = k.value();
                    out.entry(map.to_string())
                        .or_default()
                        .segments
                        .push((first, v.value().to_vec()));
                }
            }
            if let Ok(finished) = t.open_table(FINISHED) {
                for e in finished.iter().map_err(|e| fail(s, e))? {
                    let (k, v) = e.map_err(|e| fail(s, e))?;
                    if let Some(m) = out.get_mut(k.value()) {
                        m.finished_at = Some(v.value());
                    }
                }
            }
            if let Ok(states) = t.open_table(STATES) {
                for e in states.iter().map_err(|e| fail(s, e))? {
                    let (k, v) = e.map_err(|e| fail(s, e))?;
                    let v = v.value();
                    if v.len() >= 8 {
                        let mut seq = [0u8; 8];
                        seq.copy_from_slice(&v[..8]);
                        out.entry(k.value().to_string()).or_default().state =
                            Some((u64::from_le_bytes(seq), v[8..].to_vec()));
                    }
                }
            }
            let results = t.open_table(RESULTS).map_err(|e| fail(s, e))?;
            for e in results.iter().map_err(|e| fail(s, e))? {
                let (k, v) = e.map_err(|e| fail(s, e))?;
                let (map, seq) = k.value();
                out.entry(map.to_string())
                    .or_default()
                    .results
                    .push((seq, v.value().to_vec()));
            }
            Ok(out)
        })
    }
}

/// A fresh random incarnation id (the process's random hasher keys, and the clock).
pub fn new_incarnation() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0),
    );
    h.write_u32(std::process::id());
    h.finish()
}
