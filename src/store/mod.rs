//! Durable session store: each session's configuration and every accepted frame, with its
//! inputs and outputs, in one of two backends behind one type, [`Store`]:
//! * [`SqliteStore`] (`sqlite.rs`, the default): an embedded SQLite file (rusqlite, SQLite
//!   compiled in) with its frame log; one process per file. Described below.
//! * [`PgStore`] (`pg.rs`): a PostgreSQL database (`db_url`), which several replicas can share;
//!   the same records, acknowledgement contract and errors, with versioned migrations
//!   ([`POSTGRES_MIGRATIONS`]). Its module docs say how it commits.
//!
//! The store contract tests (`tests/mod.rs`, `on_both_backends!`) run on both.
//!
//! ## What is stored
//! The schema is one SQL text, `SCHEMA` in `schema.rs` (version [`SCHEMA_VERSION`]; a file with
//! another `user_version` is refused):
//! * `sessions`: the session id, its configuration as JSON text (opaque here: whatever the
//!   session layer needs to rebuild its estimator and controller), the creation time and, once
//!   closed, the closing time; `sid_counter` hands out row ids, never reused.
//! * `frame_chunks`: per session, its accepted frames in arrival order `seq = 0, 1, 2, …`
//!   (contiguous, checked), a few dozen frames a row, each frame as its checksummed frame-log
//!   record (`log.rs`): the inputs exactly as passed to
//!   [`crate::estimate::robust::RobustEstimator::step`] — time `t`, the generalised force
//!   **applied since the previous accepted frame** (the [`crate::estimate::AppliedInput`]
//!   convention, N and N·m), and the measurement `x, y, vx, vy` (each optional, as received,
//!   before stale filtering) — plus the output [`FrameOutput`]: the estimated state, NIS,
//!   health and the reply as opaque JSON (commands etc.).
//! * `events`: state changes between frames (new ρ, client resets) with the frame count they
//!   happened at.
//!
//! ## Resume by deterministic replay
//! The estimators are deterministic, so the configuration and the accepted inputs, replayed in
//! `seq` order (arrival order: late frames stay where they arrived), rebuild exactly the state
//! the process had when it died; the session layer's engine, [`crate::session::replay`], does
//! it and reports the deviation from the recorded outputs (zero for the same build). Refused frames are not stored: they changed no
//! state (only the wrapper's `too_late` counter, which is therefore not restored).
//!
//! ## Durability
//! A write counts as done only when its [`Ack`] resolves `Ok`: the store has then committed it.
//! One dedicated writer thread owns the write connection and commits everything queued
//! together (group commit); each call is atomic, so a batch of frames is all-or-nothing.
//! Frames are committed to the frame log (`log.rs`: append-only records beside the database)
//! and moved into SQLite later, a session's frames in batches (`pending.rs`); every read first
//! flushes what it reads, and opening the store puts whatever a crash left in the log into
//! SQLite. With `synchronous = normal` an open session's append is written to the log by the
//! calling thread itself and acknowledged at once (`front.rs`), without a round trip through
//! the writer thread; with `full` the writer writes each group's frames in one `write(2)` and
//! one `fdatasync`. Other writes are one SQLite transaction per group
//! (a savepoint per call). The database runs in WAL mode with `synchronous=NORMAL` by default:
//! a commit is in the log or WAL through `write(2)` before it is acknowledged, so it survives
//! `kill -9` or a crash of the process (the requirement); the most recent commits can be lost
//! on power loss or a kernel crash. [`Synchronous::Full`] fsyncs the log and the WAL at each
//! group commit and also survives power loss. One process per database file (SQLite allows
//! one writer).
//!
//! ## Exports
//! [`Store::export_csv`] writes the `shared/data` ultrasound format (inputs only; F/τ shifted
//! to "applied from this frame on"); [`Store::export_ndjson`] writes everything, losslessly.
//!
//! ## Use from the session layer
//! * Startup: [`Store::open_with`]; for each [`Store::list_sessions`] row rebuild the session
//!   from `config_json` and its [`Store::record`] with [`crate::session::replay::replay`]
//!   (expect [`crate::session::replay::ReplaySummary::is_exact`]); the next `seq` is
//!   [`SessionRow::next_seq`].
//! * Create: `create_session(id, config, unix_ms_now()).await` before answering.
//! * Each accepted frame, before replying: `append_frames(id, [FrameRecord::new(seq, t, u, &z,
//!   Some(FrameOutput::from_tracked(&tracked, Some(reply))))]).await`. On an error the frame is
//!   not stored: restore the estimator from a clone taken before the step and reply with an
//!   error. Frames the estimator refused are not appended.
//! * State changes between frames (new ρ, client reset): `append_event(id, EventRecord {
//!   at_seq: frames so far, .. })`; replay re-applies them after `at_seq` frames.
//! * Session ends (deleted or expired in the service): `close_session`; the record stays.
//! * Purge: `delete_session(id).await`; [`Store::purge`] deletes the closed recordings a
//!   [`RetentionPolicy`] selects (the service runs it periodically). Reads and exports
//!   block: call them from `spawn_blocking`. [`Ack::wait`] is for sync code only.
//!   `append_frames` blocks only while the writer's queue ([`StoreOptions::queue_capacity`])
//!   is full.

mod checkpoint;
mod export;
mod front;
mod keys;
mod log;
mod pending;
mod pg;
mod query;
mod retention;
mod schema;
mod sqlite;
#[cfg(test)]
mod tests;
mod types;
mod writer;

use std::path::Path;

use crate::auth::{KeyId, KeyRecord};
use crate::data::RunHeader;

pub use keys::KeyFile;
pub use pg::{JobRow, LeaseGrant, MIGRATIONS as POSTGRES_MIGRATIONS, PgStore};
pub use retention::{PurgePlan, PurgeReason, RecordingSize, RetentionPolicy};
pub use schema::SCHEMA_VERSION;
pub use sqlite::SqliteStore;
use types::{Counters, check_id, check_json};
pub use types::{
    EventRecord, FrameOutput, FrameRecord, Ownership, SessionRecord, SessionRow, StoreError,
    StoreOptions, StoreStats, Synchronous, unix_ms_now,
};
pub use writer::Ack;
use writer::Write;

/// Where the durable store lives: an embedded SQLite file (one process) or a PostgreSQL
/// database (shared by replicas).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StoreLocation {
    /// The SQLite file (its frame log beside it).
    Sqlite(std::path::PathBuf),
    /// A `postgres://` URL (libpq key-value syntax also accepted).
    Postgres(String),
}

impl std::fmt::Display for StoreLocation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StoreLocation::Sqlite(p) => write!(f, "SQLite {}", p.display()),
            StoreLocation::Postgres(url) => write!(f, "PostgreSQL {}", redact(url)),
        }
    }
}

/// `url` without its password (for logs).
fn redact(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(scheme), Some(at)) if at > scheme => {
            let auth = &url[scheme + 3..at];
            match auth.find(':') {
                Some(colon) => format!("{}:***{}", &url[..scheme + 3 + colon], &url[at..]),
                None => url.to_string(),
            }
        }
        _ => url.to_string(),
    }
}

/// The durable store, whichever backend holds it: the records, the acknowledgement contract
/// and the errors are the same (module docs); the session layer does not know which it has.
/// Share it as `Arc<Store>`; dropping it commits what is queued and stops its writer.
#[derive(Debug)]
pub enum Store {
    /// The embedded SQLite file (default).
    Sqlite(SqliteStore),
    /// PostgreSQL.
    Postgres(PgStore),
}

/// Calls the same method on whichever backend this is.
macro_rules! each {
    ($self:expr, $s:ident => $e:expr) => {
        match $self {
            Store::Sqlite($s) => $e,
            Store::Postgres($s) => $e,
        }
    };
}

impl Store {
    /// Opens the store at `location`, writing for `owner` (PostgreSQL; SQLite has no leases).
    pub fn open_at(
        location: &StoreLocation,
        opts: StoreOptions,
        owner: Ownership,
    ) -> Result<Store, StoreError> {
        match location {
            StoreLocation::Sqlite(path) => SqliteStore::open_with(path, opts).map(Store::Sqlite),
            StoreLocation::Postgres(url) => {
                PgStore::connect_as(url, opts, owner).map(Store::Postgres)
            }
        }
    }

    /// Opens (creating if new) the SQLite file at `path` with default options.
    pub fn open(path: impl AsRef<Path>) -> Result<Store, StoreError> {
        SqliteStore::open(path).map(Store::Sqlite)
    }

    /// Opens the SQLite file at `path`.
    pub fn open_with(path: impl AsRef<Path>, opts: StoreOptions) -> Result<Store, StoreError> {
        SqliteStore::open_with(path, opts).map(Store::Sqlite)
    }

    /// A private in-memory SQLite database (tests).
    pub fn in_memory() -> Result<Store, StoreError> {
        SqliteStore::in_memory().map(Store::Sqlite)
    }

    /// The PostgreSQL store, whose sessions are leased to one replica at a time; `None` for
    /// SQLite (one process owns everything in its file).
    pub fn postgres(&self) -> Option<&PgStore> {
        match self {
            Store::Sqlite(_) => None,
            Store::Postgres(s) => Some(s),
        }
    }

    /// Which backend (for logs and metrics labels).
    pub fn backend(&self) -> &'static str {
        match self {
            Store::Sqlite(_) => "sqlite",
            Store::Postgres(_) => "postgres",
        }
    }

    /// Records a new session. Fails with [`StoreError::SessionExists`] for a used id.
    pub fn create_session(&self, id: &str, config_json: &str, created_at_ms: i64) -> Ack {
        if let Err(e) = check_id(id).and_then(|()| check_json(config_json)) {
            return Ack::ready(Err(e));
        }
        self.write(Write::Create {
            id: id.to_string(),
            config_json: config_json.to_string(),
            created_at_ms,
        })
    }

    /// Appends accepted frames atomically (all or none). `frames[0].seq` must be the session's
    /// frame count and the seqs contiguous; the session must be open. Calls for one session
    /// must not race one another (their order is the store's order). On SQLite with
    /// `synchronous = normal` the `Ack` is usually ready at once (the frame log).
    pub fn append_frames(&self, id: &str, frames: impl Into<Vec<FrameRecord>>) -> Ack {
        let frames = frames.into();
        if let Err(e) = check_id(id).and_then(|()| frames.iter().try_for_each(|f| f.validate())) {
            return Ack::ready(Err(e));
        }
        self.write(Write::Append {
            id: id.to_string(),
            frames,
        })
    }

    /// Deletes a session, its frames and events (the id can then be reused).
    pub fn delete_session(&self, id: &str) -> Ack {
        self.write(Write::Delete { id: id.to_string() })
    }

    /// Records an event of an open session; `event.at_seq` must be its frame count (the
    /// event happened after every frame stored so far and before the next).
    pub fn append_event(&self, id: &str, event: EventRecord) -> Ack {
        if let Err(e) = check_id(id).and_then(|()| check_json(&event.payload_json)) {
            return Ack::ready(Err(e));
        }
        self.write(Write::Event {
            id: id.to_string(),
            event,
        })
    }

    /// Closes a session: its record stays (readable, exportable, deletable) but takes no more
    /// frames or events, and [`Store::list_sessions`] reports `closed_at_ms`. Idempotent.
    pub fn close_session(&self, id: &str, at_ms: i64) -> Ack {
        self.write(Write::Close {
            id: id.to_string(),
            at_ms,
        })
    }

    /// Hands a validated write to the backend.
    fn write(&self, w: Write) -> Ack {
        each!(self, s => s.write(w))
    }

    /// All sessions, by id, counting every acknowledged frame.
    pub fn list_sessions(&self) -> Result<Vec<SessionRow>, StoreError> {
        each!(self, s => s.list_sessions())
    }

    /// One session, if it exists.
    pub fn session(&self, id: &str) -> Result<Option<SessionRow>, StoreError> {
        each!(self, s => s.session(id))
    }

    /// A session's frames in `seq` order (the replay order).
    pub fn frames(&self, id: &str) -> Result<Vec<FrameRecord>, StoreError> {
        each!(self, s => s.frames(id))
    }

    /// A session's events in the order they happened.
    pub fn events(&self, id: &str) -> Result<Vec<EventRecord>, StoreError> {
        each!(self, s => s.events(id))
    }

    /// A session's whole record (row, frames, events) read in one snapshot.
    pub fn record(&self, id: &str) -> Result<SessionRecord, StoreError> {
        each!(self, s => s.record(id))
    }

    /// The session's record in the `shared/data` ultrasound CSV format: one row per distinct
    /// time in time order (late frames sorted in; the two axes of one time, arriving as two
    /// frames, merged), `F, tau` = the input applied from the row until the next (the stored
    /// input of the next row; the last row repeats its own), no truth columns.
    pub fn export_csv(&self, id: &str, header: &RunHeader) -> Result<String, StoreError> {
        Ok(export::csv(header.clone(), &self.frames(id)?))
    }

    /// The session's record as NDJSON: a `session` line, then one `frame` line per frame.
    pub fn export_ndjson(&self, id: &str) -> Result<String, StoreError> {
        let r = self.record(id)?;
        export::ndjson(&r.row, &r.frames, &r.events)
    }

    /// Every recording's size (live ones included).
    pub fn recording_sizes(&self) -> Result<Vec<RecordingSize>, StoreError> {
        each!(self, s => s.recording_sizes())
    }

    /// Deletes the closed recordings `policy` selects at `now_ms` ([`retention::plan`]) and
    /// says which went. A recording that could not be deleted is left out of the answer's
    /// `delete`; the error of the first such is returned beside the plan.
    pub fn purge(
        &self,
        policy: &RetentionPolicy,
        now_ms: i64,
    ) -> Result<(PurgePlan, Option<StoreError>), StoreError> {
        let mut plan = retention::plan(&self.recording_sizes()?, policy, now_ms);
        let mut first_error = None;
        plan.delete
            .retain(|(r, _)| match self.delete_session(&r.id).wait() {
                Ok(()) => true,
                Err(e) => {
                    plan.bytes_after += r.bytes;
                    first_error.get_or_insert(e);
                    false
                }
            });
        Ok((plan, first_error))
    }

    /// Writer counters since open.
    pub fn stats(&self) -> StoreStats {
        each!(self, s => s.stats())
    }

    /// Every key record, revoked ones included, by id.
    pub fn keys(&self) -> Result<Vec<KeyRecord>, StoreError> {
        each!(self, s => s.keys())
    }

    /// Adds a key. Fails with [`StoreError::Invalid`] if its id exists.
    pub fn insert_key(&self, record: &KeyRecord) -> Result<(), StoreError> {
        each!(self, s => s.insert_key(record))
    }

    /// Revokes a key at `at_ms` (a revoked key stays listed). `Ok(None)` when no key has that
    /// id; revoking twice keeps the first time.
    pub fn revoke_key(&self, id: &KeyId, at_ms: i64) -> Result<Option<KeyRecord>, StoreError> {
        each!(self, s => s.revoke_key(id, at_ms))
    }

    /// Commits everything queued and stops the writer.
    pub fn close(self) -> Result<(), StoreError> {
        each!(self, s => s.close())
    }

    #[cfg(test)]
    fn sqlite(&self) -> &SqliteStore {
        match self {
            Store::Sqlite(s) => s,
            Store::Postgres(_) => panic!("a SQLite-only test hook on a PostgreSQL store"),
        }
    }

    /// Runs SQL on the writer's connection (in-memory SQLite; tests inject failures with it).
    #[cfg(test)]
    pub(crate) fn exec_on_writer(&self, sql: &'static str) -> Result<(), StoreError> {
        self.sqlite().exec_on_writer(sql)
    }

    /// Stops the writer as a crash would (SQLite: nothing pending flushed, the log stays).
    #[cfg(test)]
    pub(crate) fn crash(self) {
        match self {
            Store::Sqlite(s) => s.crash(),
            Store::Postgres(_) => panic!("a SQLite-only test hook on a PostgreSQL store"),
        }
    }

    /// Makes the in-memory frame log's writes fail (`true`) as a full disk would, or work.
    #[cfg(test)]
    pub(crate) fn fail_log_writes(&self, fail: bool) {
        self.sqlite().fail_log_writes(fail);
    }
}
