//! WAL checkpoints off the commit path.
//!
//! SQLite's automatic checkpoint runs inside the commit that pushes the WAL past 1000 pages:
//! that commit copies every page written since the last checkpoint into the database file and
//! fsyncs it before the writer can acknowledge anything else. At 1000 sessions × 30 Hz, when
//! frames were committed into SQLite one group at a time (about 0.7 WAL pages per frame, mostly
//! sessions' index leaves: `store_bench --rate 30` restarted a WAL of 16,384 frames 13 times in
//! 301k frames), that was about 21 checkpoints a second and 27 % of the writer thread's CPU
//! (perf); the frame log (`log.rs`) has since cut the WAL traffic to a few pages per flushed
//! session, but a checkpoint inside a commit would still hold up the group behind it.
//!
//! Here the writer connection has no automatic checkpoint (its WAL hook only publishes the
//! WAL's length), and a checkpointer thread with its own connection runs PASSIVE checkpoints
//! (they never block the writer) at most every [`MIN_INTERVAL`] once the WAL holds
//! [`StoreOptions::wal_checkpoint_pages`] frames not yet copied: a page rewritten many times in that interval (a session's index leaf) is
//! copied once. A PASSIVE checkpoint cannot restart the WAL while commits keep coming (SQLite
//! rewinds the log only when a write transaction begins with every frame already copied), so
//! once the WAL reaches [`StoreOptions::wal_restart_pages`] the writer itself, between two groups and after
//! their acknowledgements, runs a PASSIVE checkpoint of the remainder (the pages since the
//! background run: short): its next transaction then starts the WAL from the beginning. The
//! WAL file therefore stays near `wal_restart_pages` pages.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rusqlite::Connection;
use rusqlite::wal::CheckpointMode;

use super::{StoreError, StoreOptions, schema};

/// Least time between two background checkpoints.
pub(super) const MIN_INTERVAL: Duration = Duration::from_millis(100);

/// What the writer and the checkpointer share.
#[derive(Debug)]
pub(super) struct WalState {
    start_pages: i64,
    restart_pages: i64,
    /// Frames in the WAL after the latest commit (from the writer's WAL hook).
    pub(super) pages: AtomicI64,
    /// Frames of the current WAL already copied into the database (0 after a restart).
    copied: AtomicI64,
    stop: AtomicBool,
    /// The thread is waiting for the WAL to grow (the only wait `nudge` cuts short).
    idle: AtomicBool,
    /// Background checkpoints run.
    pub(super) background: AtomicU64,
    /// Checkpoints the writer ran to restart the WAL.
    pub(super) catch_up: AtomicU64,
}

impl WalState {
    pub(super) fn new(opts: &StoreOptions) -> Self {
        WalState {
            start_pages: opts.wal_checkpoint_pages.max(1),
            restart_pages: opts.wal_restart_pages.max(1),
            pages: AtomicI64::new(0),
            copied: AtomicI64::new(0),
            stop: AtomicBool::new(false),
            idle: AtomicBool::new(false),
            background: AtomicU64::new(0),
            catch_up: AtomicU64::new(0),
        }
    }

    /// WAL frames not yet copied into the database.
    fn uncopied(&self) -> i64 {
        self.pages.load(Ordering::Relaxed) - self.copied.load(Ordering::Relaxed)
    }
}

/// The checkpointer thread; [`Checkpointer::stop`] joins it.
pub(super) struct Checkpointer {
    state: Arc<WalState>,
    thread: JoinHandle<()>,
}

impl Checkpointer {
    /// Installs the WAL hook on the writer connection and starts the thread on a connection
    /// of its own (same `synchronous`, so its checkpoints sync as the writer's would).
    pub(super) fn start(
        writer: &mut Connection,
        path: &Path,
        opts: &StoreOptions,
        state: Arc<WalState>,
    ) -> Result<Checkpointer, StoreError> {
        let conn = schema::open_checkpointer(path, opts)?;
        let hook = state.clone();
        // Replaces SQLite's automatic checkpoint (`wal_autocheckpoint`), which is a WAL hook.
        writer.wal_hook(Some(move |_: &mut rusqlite::hooks::Wal, pages| {
            let pages = i64::from(pages);
            if pages < hook.pages.swap(pages, Ordering::Relaxed) {
                // The WAL restarted from its beginning: nothing of it is copied yet.
                hook.copied.store(0, Ordering::Relaxed);
            }
            Ok(())
        }))?;
        let shared = state.clone();
        let thread = std::thread::Builder::new()
            .name("microswim-ckpt".into())
            .spawn(move || run(&conn, &shared))
            .map_err(|e| StoreError::Invalid(format!("cannot start the checkpointer: {e}")))?;
        Ok(Checkpointer { state, thread })
    }

    /// Wakes the thread if the WAL has grown enough for a background checkpoint.
    pub(super) fn nudge(&self) {
        if self.state.uncopied() >= self.state.start_pages
            && self.state.idle.swap(false, Ordering::Relaxed)
        {
            self.thread.thread().unpark();
        }
    }

    /// Stops and joins the thread.
    pub(super) fn stop(self) {
        self.state.stop.store(true, Ordering::Relaxed);
        self.thread.thread().unpark();
        let _ = self.thread.join();
    }
}

fn run(conn: &Connection, state: &WalState) {
    let mut last = Instant::now() - MIN_INTERVAL;
    while !state.stop.load(Ordering::Relaxed) {
        let since = last.elapsed();
        if since < MIN_INTERVAL {
            std::thread::park_timeout(MIN_INTERVAL - since);
            continue;
        }
        if state.uncopied() < state.start_pages {
            // Woken by `nudge`, or every second to look.
            state.idle.store(true, Ordering::Relaxed);
            if state.uncopied() < state.start_pages {
                std::thread::park_timeout(Duration::from_secs(1));
            }
            state.idle.store(false, Ordering::Relaxed);
            continue;
        }
        last = Instant::now();
        match conn.wal_checkpoint_v2(None::<&str>, CheckpointMode::PASSIVE) {
            Ok((_, copied)) => {
                state.background.fetch_add(1, Ordering::Relaxed);
                state.copied.store(i64::from(copied), Ordering::Relaxed);
            }
            // Another checkpoint (the writer's catch-up) holds the checkpoint lock.
            Err(e) if e.sqlite_error_code() == Some(rusqlite::ErrorCode::DatabaseBusy) => {}
            Err(e) => tracing::warn!(error = %e, "background WAL checkpoint failed"),
        }
    }
}

/// The writer's part: after a group is acknowledged, copy the WAL's remainder once it is
/// long enough, so the next transaction restarts it. Busy (the background thread is
/// checkpointing) means: try again after the next group.
pub(super) fn catch_up(conn: &Connection, state: &WalState) {
    if state.pages.load(Ordering::Relaxed) < state.restart_pages {
        return;
    }
    match conn.wal_checkpoint_v2(None::<&str>, CheckpointMode::PASSIVE) {
        // With everything copied the next write transaction rewinds the WAL, and the WAL hook
        // sees the length drop (resetting `copied`); if a reader prevents the rewind, the WAL
        // goes on growing from here and `copied` stays right.
        Ok((_, copied)) => {
            state.catch_up.fetch_add(1, Ordering::Relaxed);
            state.copied.store(i64::from(copied), Ordering::Relaxed);
        }
        Err(e) if e.sqlite_error_code() == Some(rusqlite::ErrorCode::DatabaseBusy) => {}
        Err(e) => tracing::warn!(error = %e, "WAL catch-up checkpoint failed"),
    }
}
