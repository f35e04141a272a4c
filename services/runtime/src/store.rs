//! Durable state of a service: one [redb](https://docs.rs/redb) database file, written in
//! transactions that are on disk (fsync) when they commit.
//!
//! A failed write is an error for the caller (ingest answers `ERROR_CODE_INTERNAL`, the
//! merger does not advance its watermark), never a log line. After an I/O error redb refuses
//! further use of the open database, so [`Store`] drops it and opens the file again on the
//! next operation: once space returns the service carries on without a restart.
//!
//! Fault injection (for the process-level fault tests, where no small file system can be
//! mounted): when the environment variable `TERRAINMESH_FAULT_DISK_FULL` names a file and
//! that file exists, every write, resize and sync of the database fails with
//! `StorageFull`, as on a full disk; removing the file "frees the space".

use redb::backends::FileBackend;
use redb::{BackendError, Database, ReadTransaction, StorageBackend, WriteTransaction};
use std::ops::Bound;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

/// redb's page cache per database.
const CACHE_BYTES: usize = 16 << 20;

/// The environment variable of the disk-full fault switch (module docs).
pub const FAULT_DISK_FULL_ENV: &str = "TERRAINMESH_FAULT_DISK_FULL";

/// A storage error, with the database file it concerns.
#[derive(Debug, thiserror::Error)]
#[error("storage {path}: {message}")]
pub struct StoreError {
    pub path: String,
    pub message: String,
}

/// When the database's writes fail on purpose (module docs).
#[derive(Debug, Clone, Default)]
pub enum FaultSwitch {
    /// Never (production).
    #[default]
    Off,
    /// While the flag is set (in-process tests).
    Flag(Arc<AtomicBool>),
    /// While this file exists (process-level tests, via [`FAULT_DISK_FULL_ENV`]).
    File(PathBuf),
}

impl FaultSwitch {
    /// The switch named by [`FAULT_DISK_FULL_ENV`], or `Off`.
    pub fn from_env() -> Self {
        match std::env::var_os(FAULT_DISK_FULL_ENV) {
            Some(p) if !p.is_empty() => FaultSwitch::File(p.into()),
            _ => FaultSwitch::Off,
        }
    }

    fn full(&self) -> bool {
        match self {
            FaultSwitch::Off => false,
            FaultSwitch::Flag(f) => f.load(Ordering::SeqCst),
            FaultSwitch::File(p) => p.exists(),
        }
    }
}

/// redb's file backend, with writes failing while the fault switch is on.
#[derive(Debug)]
struct Backend {
    inner: FileBackend,
    faults: FaultSwitch,
}

impl Backend {
    fn check(&self) -> Result<(), BackendError> {
        if self.faults.full() {
            return Err(BackendError::Io(std::io::Error::new(
                std::io::ErrorKind::StorageFull,
                "No space left on device (injected)",
            )));
        }
        Ok(())
    }
}

impl StorageBackend for Backend {
    fn len(&self) -> Result<u64, BackendError> {
        self.inner.len()
    }
    fn read(&self, offset: u64, out: &mut [u8]) -> Result<(), BackendError> {
        self.inner.read(offset, out)
    }
    fn set_len(&self, len: u64) -> Result<(), BackendError> {
        self.check()?;
        self.inner.set_len(len)
    }
    fn sync_data(&self) -> Result<(), BackendError> {
        self.check()?;
        self.inner.sync_data()
    }
    fn write(&self, offset: u64, data: &[u8]) -> Result<(), BackendError> {
        self.check()?;
        self.inner.write(offset, data)
    }
    fn close(&self) -> Result<(), BackendError> {
        self.inner.close()
    }
    fn try_lock_range(&self, start: Bound<u64>, end: Bound<u64>) -> Result<bool, BackendError> {
        self.inner.try_lock_range(start, end)
    }
    fn try_lock_shared_range(
        &self,
        start: Bound<u64>,
        end: Bound<u64>,
    ) -> Result<bool, BackendError> {
        self.inner.try_lock_shared_range(start, end)
    }
    fn lock_range(&self, start: Bound<u64>, end: Bound<u64>) -> Result<(), BackendError> {
        self.inner.lock_range(start, end)
    }
    fn lock_shared_range(&self, start: Bound<u64>, end: Bound<u64>) -> Result<(), BackendError> {
        self.inner.lock_shared_range(start, end)
    }
    fn unlock_range(&self, start: Bound<u64>, end: Bound<u64>) -> Result<(), BackendError> {
        self.inner.unlock_range(start, end)
    }
    fn query_lock_range(&self, start: Bound<u64>, end: Bound<u64>) -> Result<bool, BackendError> {
        self.inner.query_lock_range(start, end)
    }
}

/// One service's database (module docs). Operations are blocking: call them from
/// `spawn_blocking` or a thread of their own, never under a lock that async code waits on.
#[derive(Debug)]
pub struct Store {
    path: PathBuf,
    faults: FaultSwitch,
    db: Mutex<Option<Database>>,
}

impl Store {
    /// Opens (or creates) the database at `path`, creating its folder; faults from the
    /// environment ([`FaultSwitch::from_env`]).
    pub fn open(path: &Path) -> Result<Self, StoreError> {
        Self::open_with(path, FaultSwitch::from_env())
    }

    /// Opens with an explicit fault switch.
    pub fn open_with(path: &Path, faults: FaultSwitch) -> Result<Self, StoreError> {
        let store = Self {
            path: path.to_path_buf(),
            faults,
            db: Mutex::new(None),
        };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| store.error(e))?;
        }
        let db = store.open_db()?;
        *store.lock() = Some(db);
        Ok(store)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn error(&self, e: impl std::fmt::Display) -> StoreError {
        StoreError {
            path: self.path.display().to_string(),
            message: e.to_string(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Option<Database>> {
        // Every operation either completes or drops the database (reopened next time),
        // so a poisoned lock holds nothing half-done.
        self.db.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn open_db(&self) -> Result<Database, StoreError> {
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&self.path)
            .map_err(|e| self.error(e))?;
        let backend = Backend {
            inner: FileBackend::new(file),
            faults: self.faults.clone(),
        };
        // A small page cache: the services read their state once, at start (redb's
        // default would keep up to 1 GiB of written pages in memory).
        Database::builder()
            .set_cache_size(CACHE_BYTES)
            .create_with_backend(backend)
            .map_err(|e| self.error(e))
    }

    /// Runs `f` on the open database (opening it again after an earlier failure); an error
    /// drops the database so the next call starts from what is on disk.
    fn with_db<R>(
        &self,
        f: impl FnOnce(&Database) -> Result<R, StoreError>,
    ) -> Result<R, StoreError> {
        let mut guard = self.lock();
        if guard.is_none() {
            *guard = Some(self.open_db()?);
        }
        let Some(db) = guard.as_ref() else {
            return Err(self.error("the database is not open"));
        };
        let result = f(db);
        if result.is_err() {
            *guard = None;
        }
        result
    }

    /// One write transaction: `f` writes, then it commits (durably). Nothing of it is
    /// visible or on disk unless this returns `Ok`.
    pub fn write<R>(
        &self,
        f: impl FnOnce(&WriteTransaction) -> Result<R, StoreError>,
    ) -> Result<R, StoreError> {
        self.with_db(|db| {
            let txn = db.begin_write().map_err(|e| self.error(e))?;
            let r = f(&txn)?;
            txn.commit().map_err(|e| self.error(e))?;
            Ok(r)
        })
    }

    /// One read transaction.
    pub fn read<R>(
        &self,
        f: impl FnOnce(&ReadTransaction) -> Result<R, StoreError>,
    ) -> Result<R, StoreError> {
        use redb::ReadableDatabase;
        self.with_db(|db| {
            let txn = db.begin_read().map_err(|e| self.error(e))?;
            f(&txn)
        })
    }

    /// Whether a write commits now (an empty transaction): what `/readyz` reports.
    pub fn writable(&self) -> bool {
        self.write(|_| Ok(())).is_ok()
    }
}

/// Converts any displayable error into a [`StoreError`] for `store` (inside transactions).
pub fn fail(store: &Store, e: impl std::fmt::Display) -> StoreError {
    store.error(e)
}

#[cfg(test)]
mod tests {
    use super::*;
    use redb::{ReadableTable, TableDefinition};

    const T: TableDefinition<u64, &[u8]> = TableDefinition::new("t");

    #[test]
    fn a_failed_write_is_an_error_and_the_store_recovers_when_space_returns() {
        let dir = std::env::temp_dir().join(format!("tm-store-{}", std::process::id()));
        let _removed = std::fs::remove_dir_all(&dir);
        let full = Arc::new(AtomicBool::new(false));
        let store =
            Store::open_with(&dir.join("db.redb"), FaultSwitch::Flag(full.clone())).expect("open");
        let put = |k: u64| {
            store.write(|t| {
                let mut table = t.open_table(T).map_err(|e| fail(&store, e))?;
                table
                    .insert(k, &b"payload"[..])
                    .map_err(|e| fail(&store, e))?;
                Ok(())
            })
        };
        put(1).expect("write");
        full.store(true, Ordering::SeqCst);
        assert!(put(2).is_err(), "a write on a full disk must fail");
        assert!(!store.writable());
        full.store(false, Ordering::SeqCst);
        put(3).expect("write after space returned");
        let keys: Vec<u64> = store
            .read(|t| {
                let table = t.open_table(T).map_err(|e| fail(&store, e))?;
                let mut out = Vec::new();
                for e in table.iter().map_err(|e| fail(&store, e))? {
                    out.push(e.map_err(|e| fail(&store, e))?.0.value());
                }
                Ok(out)
            })
            .expect("read");
        assert_eq!(keys, vec![1, 3], "the failed write left nothing behind");
        drop(store);
        let _removed = std::fs::remove_dir_all(&dir);
    }
}
