//! The store's records, options and errors.

use std::sync::Arc;
use std::sync::atomic::AtomicU64;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::estimate::robust::Tracked;
use crate::estimate::{AppliedInput, Measurement};
use crate::ids::{ReplicaId, Seq};

/// A store failure.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// SQLite reported an error.
    #[error("database: {0}")]
    Db(#[from] rusqlite::Error),
    /// The group transaction this write belonged to failed to commit; nothing of it is stored.
    #[error("commit failed: {0}")]
    Commit(Arc<rusqlite::Error>),
    /// PostgreSQL reported an error (or the connection failed); nothing of the write is
    /// stored.
    #[error("PostgreSQL: {0}")]
    Postgres(Arc<postgres::Error>),
    /// Writing the frame log failed (disk full, I/O error); the frames are not stored.
    #[error("frame log write failed: {0}")]
    Log(Arc<std::io::Error>),
    /// No session with this id.
    #[error("unknown session `{0}`")]
    UnknownSession(String),
    /// A session with this id already exists.
    #[error("session `{0}` already exists")]
    SessionExists(String),
    /// The session is closed: its record can be read, exported and deleted, not extended.
    #[error("session `{0}` is closed")]
    SessionClosed(String),
    /// The frames do not continue the session's sequence.
    #[error("session `{id}`: expected seq {expected}, got {got}")]
    Seq {
        /// Session id.
        id: String,
        /// The next sequence number the store expects.
        expected: Seq,
        /// The one supplied.
        got: Seq,
    },
    /// An argument is invalid (non-finite input, malformed JSON, empty id, …).
    #[error("invalid: {0}")]
    Invalid(String),
    /// The file's schema is not this build's (`PRAGMA user_version` another number, or 0 with
    /// tables in it: not a store); it is left untouched.
    #[error(
        "database schema version {found} is not this build's {supported} (written by another build, or not a microswim store)"
    )]
    UnknownSchema {
        /// `user_version` found in the file.
        found: i64,
        /// The only version this build reads and writes.
        supported: i64,
    },
    /// The writer thread has stopped.
    #[error("the store writer has stopped")]
    Closed,
    /// Another replica holds the session's lease (PostgreSQL): this replica's copy is stale
    /// and must not write; nothing of the write is stored.
    #[error("session `{id}` is owned by replica `{owner}`")]
    NotOwner {
        /// Session id.
        id: String,
        /// The replica holding it.
        owner: String,
    },
}

/// The replica a store writes for and the length of the session leases it takes
/// (PostgreSQL; the SQLite store belongs to one process and keeps no leases).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ownership {
    /// This replica.
    pub replica: ReplicaId,
    /// How long a lease lasts after it is taken or renewed.
    pub lease: Duration,
}

impl Ownership {
    /// The default lease length (renewed every quarter of it while the session is used).
    pub const DEFAULT_LEASE: Duration = Duration::from_secs(2);

    /// A replica of its own, named `tool-<uuid>` (tools and tests that create no sessions
    /// other processes serve).
    pub fn anonymous() -> Ownership {
        Ownership {
            replica: format!("tool-{}", uuid::Uuid::new_v4())
                .parse()
                .expect("a valid replica id"),
            lease: Self::DEFAULT_LEASE,
        }
    }

    /// The lease in seconds (the SQL interval).
    pub fn lease_secs(&self) -> f64 {
        self.lease.as_secs_f64()
    }
}

impl From<postgres::Error> for StoreError {
    fn from(e: postgres::Error) -> Self {
        StoreError::Postgres(Arc::new(e))
    }
}

/// `PRAGMA synchronous` of the write connection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Synchronous {
    /// Survives a crash of the process (`kill -9`); not power loss. Default.
    #[default]
    Normal,
    /// fsync at every group commit: also survives power loss and kernel crashes.
    Full,
}

/// Store settings (embeddable in the service configuration).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StoreOptions {
    /// Durability level (default `normal`).
    pub synchronous: Synchronous,
    /// Writes queued for the writer before `append_frames` blocks (default 4096).
    pub queue_capacity: usize,
    /// Frames at most in one group commit (default 8192).
    pub max_group_frames: usize,
    /// How long SQLite waits for a lock, ms (default 5000).
    pub busy_timeout_ms: u64,
    /// WAL frames not yet in the database from which the background thread checkpoints
    /// (default 1000, SQLite's own automatic-checkpoint length).
    pub wal_checkpoint_pages: i64,
    /// WAL length (frames) at which the writer copies the rest and restarts the WAL from its
    /// beginning (default 16384: a WAL file of about 64 MiB).
    pub wal_restart_pages: i64,
    /// Frames a session collects in the frame log before they are flushed into SQLite
    /// together (default 32; the frames are durable in the log meanwhile).
    pub flush_frames: usize,
    /// Length at which a frame-log segment is retired and a new one started, bytes
    /// (default 8 MiB, ≈ 27,000 frames; a retired segment is deleted once flushed).
    pub log_segment_bytes: u64,
    /// With frames in the log, how long the writer's queue must stay empty before it flushes
    /// them all, ms (default 200).
    pub flush_idle_ms: u64,
}

impl Default for StoreOptions {
    fn default() -> Self {
        StoreOptions {
            synchronous: Synchronous::Normal,
            queue_capacity: 4096,
            max_group_frames: 8192,
            busy_timeout_ms: 5000,
            wal_checkpoint_pages: 1000,
            wal_restart_pages: 16384,
            flush_frames: 32,
            log_segment_bytes: 8 << 20,
            flush_idle_ms: 200,
        }
    }
}

/// The output of one frame, as the session layer computed it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameOutput {
    /// Estimated [x, ẋ, y, ẏ, φ, φ̇] (m, m/s, rad unwrapped, rad/s). NaN is stored as NULL
    /// and read back as NaN.
    pub state: [f64; 6],
    /// NIS of the frame.
    pub nis: f64,
    /// Health after the frame (`ok`, `degraded`, `lost`, `diverged`).
    pub health: String,
    /// The reply as JSON text (commands, covariance, …), opaque to the store; must be valid
    /// JSON (the NDJSON export embeds it).
    pub reply_json: Option<String>,
}

impl FrameOutput {
    /// The output of a robust-estimator step, with an optional reply body.
    pub fn from_tracked(tracked: &Tracked, reply_json: Option<String>) -> Self {
        FrameOutput {
            state: std::array::from_fn(|i| tracked.estimate.state[i]),
            nis: tracked.estimate.nis,
            health: tracked.health.as_str().to_string(),
            reply_json,
        }
    }
}

/// One accepted frame: the inputs of the estimator step and its output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    /// Position in the session's arrival order, from 0, contiguous.
    pub seq: Seq,
    /// Frame time, s.
    pub t: f64,
    /// Thrust applied since the previous accepted frame, N.
    pub force: f64,
    /// Torque applied since the previous accepted frame, N·m.
    pub torque: f64,
    /// Measured x, m.
    pub x: Option<f64>,
    /// Measured y, m.
    pub y: Option<f64>,
    /// Finite-difference ẋ, m/s.
    pub vx: Option<f64>,
    /// Finite-difference ẏ, m/s.
    pub vy: Option<f64>,
    /// What the session computed for this frame.
    pub output: Option<FrameOutput>,
}

impl FrameRecord {
    /// A record of the step `step(t, u, z)`.
    pub fn new(
        seq: impl Into<Seq>,
        t: f64,
        u: AppliedInput,
        z: &Measurement,
        output: Option<FrameOutput>,
    ) -> Self {
        FrameRecord {
            seq: seq.into(),
            t,
            force: u.force,
            torque: u.torque,
            x: z.x,
            y: z.y,
            vx: z.vx,
            vy: z.vy,
            output,
        }
    }

    /// The applied input, for replay.
    pub fn input(&self) -> AppliedInput {
        AppliedInput {
            force: self.force,
            torque: self.torque,
        }
    }

    /// The measurement, for replay.
    pub fn measurement(&self) -> Measurement {
        Measurement {
            x: self.x,
            y: self.y,
            vx: self.vx,
            vy: self.vy,
        }
    }

    pub(super) fn validate(&self) -> Result<(), StoreError> {
        let inputs = [Some(self.t), Some(self.force), Some(self.torque)];
        let meas = [self.x, self.y, self.vx, self.vy];
        if !inputs.iter().chain(&meas).flatten().all(|v| v.is_finite()) {
            return Err(StoreError::Invalid(format!(
                "frame {}: inputs must be finite",
                self.seq
            )));
        }
        if let Some(json) = self.output.as_ref().and_then(|o| o.reply_json.as_deref()) {
            check_json(json)
                .map_err(|e| StoreError::Invalid(format!("frame {}: {e}", self.seq)))?;
        }
        Ok(())
    }
}

/// A session's row id in the file (`sessions.sid`): never reused, internal to the store
/// (the API names sessions by their [`crate::ids::SessionId`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub(crate) struct RowId(pub(crate) i64);

impl std::fmt::Display for RowId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

/// What the writer knows of an open session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct OpenSession {
    /// Its row.
    pub(crate) row: RowId,
    /// The `seq` its next frame must have.
    pub(crate) next: Seq,
}

/// What the store knows of a session by id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct KnownSession {
    /// Its row and next seq.
    pub(crate) open: OpenSession,
    /// Closed: readable, not extendable.
    pub(crate) closed: bool,
}

impl rusqlite::ToSql for RowId {
    fn to_sql(&self) -> rusqlite::Result<rusqlite::types::ToSqlOutput<'_>> {
        self.0.to_sql()
    }
}

impl rusqlite::types::FromSql for RowId {
    fn column_result(v: rusqlite::types::ValueRef<'_>) -> rusqlite::types::FromSqlResult<Self> {
        i64::column_result(v).map(RowId)
    }
}

impl rusqlite::ToSql for Seq {
    fn to_sql(&self) -> rusqlite::Result<rusqlite::types::ToSqlOutput<'_>> {
        self.0.to_sql()
    }
}

impl rusqlite::types::FromSql for Seq {
    fn column_result(v: rusqlite::types::ValueRef<'_>) -> rusqlite::types::FromSqlResult<Self> {
        u64::column_result(v).map(Seq)
    }
}

/// A stored session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionRow {
    /// Session id.
    pub id: String,
    /// Configuration JSON, as given to [`super::Store::create_session`].
    pub config_json: String,
    /// Creation time, ms since the Unix epoch (as given).
    pub created_at_ms: i64,
    /// Frames stored; also the next `seq` to append ([`SessionRow::next_seq`]).
    pub frames: u64,
    /// Time of the last frame in arrival order, s.
    pub last_t: Option<f64>,
    /// When the session was closed (deleted or expired from the service; the record stays),
    /// ms since the Unix epoch; `None` while it is live.
    pub closed_at_ms: Option<i64>,
    /// Events recorded.
    pub events: u64,
}

impl SessionRow {
    /// The `seq` the next appended frame must have.
    pub fn next_seq(&self) -> Seq {
        Seq(self.frames)
    }
}

/// A session event between frames: something that changed the session's state outside a
/// frame step (new SDC weights, a client reset). Replay re-applies it after `at_seq` frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EventRecord {
    /// Frames of the session before the event (the next frame's `seq`).
    pub at_seq: Seq,
    /// What happened (`rho`, `reset`, …; the session layer's vocabulary).
    pub kind: String,
    /// Its arguments as JSON text (must be valid JSON).
    pub payload_json: String,
    /// When, ms since the Unix epoch.
    pub at_ms: i64,
}

/// A session's whole record, read in one snapshot.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionRecord {
    /// The session.
    pub row: SessionRow,
    /// Its frames in seq order.
    pub frames: Vec<FrameRecord>,
    /// Its events in order.
    pub events: Vec<EventRecord>,
}

/// Counters of the writer since open (for metrics).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct StoreStats {
    /// Group commits: frame-log writes and SQLite transactions.
    pub groups: u64,
    /// Write calls acknowledged `Ok`.
    pub writes: u64,
    /// Frames acknowledged `Ok`.
    pub frames: u64,
    /// Write calls failed.
    pub failed: u64,
    /// WAL checkpoints run by the background checkpointer.
    pub background_checkpoints: u64,
    /// WAL checkpoints the writer ran between groups to let the WAL restart.
    pub catch_up_checkpoints: u64,
    /// Frames moved from the frame log into SQLite.
    pub flushed_frames: u64,
    /// Frames found in the frame log at open and put into SQLite (left by a crash).
    pub recovered_frames: u64,
    /// Flush transactions that failed (their frames stay in the log and are retried).
    pub flush_failures: u64,
    /// Acknowledged frames in the frame log not yet in SQLite (after the latest group).
    pub pending_frames: u64,
}

#[derive(Debug, Default)]
pub(super) struct Counters {
    pub(super) groups: AtomicU64,
    pub(super) writes: AtomicU64,
    pub(super) frames: AtomicU64,
    pub(super) failed: AtomicU64,
    pub(super) flushed: AtomicU64,
    pub(super) flush_failed: AtomicU64,
    pub(super) pending: AtomicU64,
}

impl Counters {
    /// The writer counters every backend keeps; backend-specific fields stay 0.
    pub(super) fn writer_stats(&self) -> StoreStats {
        let load = |a: &AtomicU64| a.load(std::sync::atomic::Ordering::Relaxed);
        StoreStats {
            groups: load(&self.groups),
            writes: load(&self.writes),
            frames: load(&self.frames),
            failed: load(&self.failed),
            ..StoreStats::default()
        }
    }
}

pub(super) fn check_json(text: &str) -> Result<(), StoreError> {
    serde_json::from_str::<serde::de::IgnoredAny>(text)
        .map(|_| ())
        .map_err(|e| StoreError::Invalid(format!("not JSON: {e}")))
}

/// Milliseconds since the Unix epoch now (for `created_at_ms`).
pub fn unix_ms_now() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_millis()).unwrap_or(i64::MAX))
}

pub(super) fn check_id(id: &str) -> Result<(), StoreError> {
    if id.is_empty() || id.len() > 256 {
        return Err(StoreError::Invalid("session id must be 1–256 bytes".into()));
    }
    Ok(())
}
