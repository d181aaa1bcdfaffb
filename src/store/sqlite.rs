//! The embedded SQLite store: the writer thread, the frame log in front of it and the reads
//! (the module docs of `store` describe it).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, SyncSender};
use std::thread::JoinHandle;

use rusqlite::Connection;

use super::types::Counters;
use super::writer::{self, Ack, Op, Write, Writer};
use super::{
    EventRecord, FrameRecord, RecordingSize, SessionRecord, SessionRow, StoreError, StoreOptions,
    StoreStats, Synchronous, checkpoint, front, log, pending, query, schema,
};

/// The embedded SQLite store: see the module docs. Dropping it flushes the queue and stops
/// the writer.
pub struct SqliteStore {
    tx: Option<SyncSender<Op>>,
    /// Direct appends to the frame log (`front.rs`).
    front: front::Shared,
    thread: Option<JoinHandle<()>>,
    /// Database file for read connections; `None` in memory (reads go through the writer).
    pub(super) path: Option<PathBuf>,
    pub(super) busy_timeout_ms: u64,
    counters: Arc<Counters>,
    /// WAL length and checkpoint counts (file stores).
    wal: Option<Arc<checkpoint::WalState>>,
    /// Frames the frame log held at open (put into SQLite then).
    recovered: u64,
    /// Makes the in-memory frame log's writes fail (tests).
    #[cfg_attr(not(test), allow(dead_code))]
    fail_log: Arc<AtomicBool>,
}

impl SqliteStore {
    /// Opens (creating if new) the database file at `path` with default options.
    pub fn open(path: impl AsRef<Path>) -> Result<SqliteStore, StoreError> {
        SqliteStore::open_with(path, StoreOptions::default())
    }

    /// Opens the database file at `path`.
    pub fn open_with(
        path: impl AsRef<Path>,
        opts: StoreOptions,
    ) -> Result<SqliteStore, StoreError> {
        let path = path.as_ref().to_path_buf();
        let mut conn = schema::open_writer(Some(&path), &opts)?;
        let (recovered, next_segment) = log::recover(&mut conn, &path)?;
        if recovered > 0 {
            tracing::info!(
                frames = recovered,
                "frame log: recovered frames not yet in the database"
            );
        }
        let frame_log = log::FrameLog::open(
            &path,
            next_segment,
            opts.synchronous,
            opts.log_segment_bytes,
        )?;
        let wal = Arc::new(checkpoint::WalState::new(&opts));
        let ckpt = checkpoint::Checkpointer::start(&mut conn, &path, &opts, wal.clone())?;
        let mut store = SqliteStore::start(conn, frame_log, Some(path), opts, Some((ckpt, wal)))?;
        store.recovered = recovered;
        Ok(store)
    }

    /// A private in-memory database (tests).
    pub fn in_memory() -> Result<SqliteStore, StoreError> {
        let opts = StoreOptions::default();
        let conn = schema::open_writer(None, &opts)?;
        let fail = Arc::new(AtomicBool::new(false));
        let mut store =
            SqliteStore::start(conn, log::FrameLog::memory(fail.clone()), None, opts, None)?;
        store.fail_log = fail;
        Ok(store)
    }

    fn start(
        conn: Connection,
        log: log::FrameLog,
        path: Option<PathBuf>,
        o: StoreOptions,
        wal: Option<(checkpoint::Checkpointer, Arc<checkpoint::WalState>)>,
    ) -> Result<SqliteStore, StoreError> {
        let (tx, rx) = mpsc::sync_channel(o.queue_capacity.max(1));
        let counters = Arc::new(Counters::default());
        let c = counters.clone();
        let wal_state = wal.as_ref().map(|(_, s)| s.clone());
        let seen = log.active();
        let segments = log.segments();
        let front = front::Front::new(log, o.synchronous == Synchronous::Normal);
        let w = Writer {
            conn,
            front: front.clone(),
            seen,
            segments,
            inbox: front::Inbox::default(),
            pending: pending::PendingFrames::new(o.flush_frames),
            max_frames: o.max_group_frames.max(1),
            idle: std::time::Duration::from_millis(o.flush_idle_ms.max(1)),
            retry_at: None,
            wal,
        };
        let thread = std::thread::Builder::new()
            .name("microswim-store".into())
            .spawn(move || writer::run(w, rx, &c))
            .map_err(|e| StoreError::Invalid(format!("cannot start the writer thread: {e}")))?;
        Ok(SqliteStore {
            tx: Some(tx),
            front,
            thread: Some(thread),
            path,
            busy_timeout_ms: o.busy_timeout_ms,
            counters,
            wal: wal_state,
            recovered: 0,
            fail_log: Arc::new(AtomicBool::new(false)),
        })
    }

    /// Performs a write [`super::Store`] validated. With `synchronous = normal` an open
    /// session's append is usually written to the frame log on the calling thread, and the
    /// `Ack` is ready at once (`front.rs`); otherwise the write is queued to the writer, and
    /// this blocks only while its queue is full.
    pub(super) fn write(&self, w: Write) -> Ack {
        let Write::Append { id, frames } = w else {
            return self.submit(w);
        };
        let appended = front::Front::lock(&self.front).append(&id, &frames, &self.counters);
        match appended {
            front::Appended::Done { result, nudge } => {
                if nudge && let Some(tx) = &self.tx {
                    // A full queue means the writer is busy and takes the inbox soon anyway.
                    let _ = tx.try_send(Op::Nudge);
                }
                Ack::ready(result)
            }
            front::Appended::Queue => self.send(Write::Append { id, frames }),
        }
    }

    /// All sessions, by id. Read on the writer's connection, with the frames still only in
    /// the frame log counted in: nothing is flushed for it, so listing does not hold up the
    /// writer behind a flush of every session.
    pub fn list_sessions(&self) -> Result<Vec<SessionRow>, StoreError> {
        let (tx, rx) = mpsc::sync_channel(1);
        match &self.tx {
            Some(w) if w.send(Op::List(tx)).is_ok() => rx.recv().map_err(|_| StoreError::Closed)?,
            _ => Err(StoreError::Closed),
        }
    }

    /// One session, if it exists.
    pub fn session(&self, id: &str) -> Result<Option<SessionRow>, StoreError> {
        let id = id.to_string();
        self.read(Some(&id.clone()), move |c| {
            Ok(query::sessions(c, Some(&id))?.pop())
        })
    }

    /// A session's frames in `seq` order (the replay order).
    pub fn frames(&self, id: &str) -> Result<Vec<FrameRecord>, StoreError> {
        let id = id.to_string();
        self.read(Some(&id.clone()), move |c| query::frames(c, &id))
    }

    /// A session's events in the order they happened.
    pub fn events(&self, id: &str) -> Result<Vec<EventRecord>, StoreError> {
        let id = id.to_string();
        self.read(Some(&id.clone()), move |c| query::events(c, &id))
    }

    /// A session's whole record (row, frames, events) read in one snapshot.
    pub fn record(&self, id: &str) -> Result<SessionRecord, StoreError> {
        let id = id.to_string();
        self.read(Some(&id.clone()), move |c| {
            let tx = c.unchecked_transaction()?;
            let row = query::sessions(&tx, Some(&id))?
                .pop()
                .ok_or_else(|| StoreError::UnknownSession(id.clone()))?;
            let frames = query::frames(&tx, &id)?;
            let events = query::events(&tx, &id)?;
            tx.finish()?;
            Ok(SessionRecord {
                row,
                frames,
                events,
            })
        })
    }

    /// Every recording's size (live ones included), after flushing the frame log into SQLite.
    pub fn recording_sizes(&self) -> Result<Vec<RecordingSize>, StoreError> {
        self.read(None, query::recording_sizes)
    }

    /// Writer counters since open.
    pub fn stats(&self) -> StoreStats {
        let c = &self.counters;
        StoreStats {
            background_checkpoints: self
                .wal
                .as_ref()
                .map_or(0, |w| w.background.load(Ordering::Relaxed)),
            catch_up_checkpoints: self
                .wal
                .as_ref()
                .map_or(0, |w| w.catch_up.load(Ordering::Relaxed)),
            flushed_frames: c.flushed.load(Ordering::Relaxed),
            recovered_frames: self.recovered,
            flush_failures: c.flush_failed.load(Ordering::Relaxed),
            pending_frames: c.pending.load(Ordering::Relaxed),
            ..c.writer_stats()
        }
    }

    /// Commits everything queued, checkpoints the WAL and stops the writer.
    pub fn close(mut self) -> Result<(), StoreError> {
        self.shutdown()
    }

    fn shutdown(&mut self) -> Result<(), StoreError> {
        writer::stop(&mut self.tx, &mut self.thread)
    }

    /// Queues a write to the writer thread (counted as in flight for its session, so that no
    /// direct append overtakes it).
    fn submit(&self, w: Write) -> Ack {
        front::Front::lock(&self.front).queued(w.id());
        self.send(w)
    }

    /// Queues a write already counted in flight.
    fn send(&self, w: Write) -> Ack {
        let (done, ack) = Ack::pair();
        match &self.tx {
            Some(tx) if tx.send(Op::Write(w, done)).is_ok() => ack,
            _ => Ack::ready(Err(StoreError::Closed)),
        }
    }

    /// Runs SQL on the writer's connection (in-memory stores; tests inject failures with it).
    #[cfg(test)]
    pub(crate) fn exec_on_writer(&self, sql: &'static str) -> Result<(), StoreError> {
        assert!(self.path.is_none());
        // Not `read`: this runs even when the flush before it fails (a test's trigger).
        let (tx, rx) = mpsc::sync_channel(1);
        let op = Op::Read(Box::new(move |c, _flushed| {
            let _ = tx.send(c.execute_batch(sql).map_err(StoreError::from));
        }));
        self.tx.as_ref().unwrap().send(op).unwrap();
        rx.recv().map_err(|_| StoreError::Closed)?
    }

    /// Stops the writer as a crash would: nothing pending is flushed, the frame log stays.
    #[cfg(test)]
    pub(crate) fn crash(mut self) {
        if let Some(tx) = self.tx.take() {
            let _ = tx.send(Op::Crash);
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }

    /// Makes the in-memory frame log's writes fail (`true`) as a full disk would, or work.
    #[cfg(test)]
    pub(crate) fn fail_log_writes(&self, fail: bool) {
        assert!(self.path.is_none());
        self.fail_log.store(fail, Ordering::Relaxed);
    }

    /// Runs `f` on a fresh read-only connection (concurrent with the writer under WAL), after
    /// the writer has flushed the frames of session `scope` (of every session: `None`) from
    /// the frame log, so that the read sees every acknowledged frame; or, for an in-memory
    /// store, on the writer's connection after it flushed everything.
    pub(super) fn read<T: Send + 'static>(
        &self,
        scope: Option<&str>,
        f: impl FnOnce(&Connection) -> Result<T, StoreError> + Send + 'static,
    ) -> Result<T, StoreError> {
        if let Some(path) = &self.path {
            let (tx, rx) = mpsc::sync_channel(1);
            match &self.tx {
                Some(w) if w.send(Op::Flush(scope.map(str::to_string), tx)).is_ok() => {
                    rx.recv().map_err(|_| StoreError::Closed)??;
                }
                _ => return Err(StoreError::Closed),
            }
            let conn = schema::open_reader(path, self.busy_timeout_ms)?;
            return f(&conn);
        }
        let (tx, rx) = mpsc::sync_channel(1);
        let op = Op::Read(Box::new(move |c, flushed| {
            let _ = tx.send(flushed.and_then(|()| f(c)));
        }));
        match &self.tx {
            Some(w) if w.send(op).is_ok() => rx.recv().map_err(|_| StoreError::Closed)?,
            _ => Err(StoreError::Closed),
        }
    }
}

impl std::fmt::Debug for SqliteStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SqliteStore")
            .field("path", &self.path)
            .field("stats", &self.stats())
            .finish_non_exhaustive()
    }
}

impl Drop for SqliteStore {
    fn drop(&mut self) {
        let _ = self.shutdown();
    }
}
