//! Schema, migrations (`PRAGMA user_version`) and connection settings.

use std::path::Path;
use std::time::Duration;

use rusqlite::{Connection, OpenFlags, TransactionBehavior};

use super::{StoreError, StoreOptions, Synchronous};

/// Migrations in order; migration `i` brings the schema from version `i` to `i + 1`.
/// Append only: never edit a released migration.
const MIGRATIONS: &[&str] = &[
    // v1: sessions and their frames. Frame inputs are the estimator-step arguments (force and
    // torque applied since the previous accepted frame); outputs are nullable as a group
    // (`has_output`); a NaN output value is stored as NULL.
    "CREATE TABLE sessions (
        sid           INTEGER PRIMARY KEY,
        id            TEXT    NOT NULL UNIQUE,
        config_json   TEXT    NOT NULL,
        created_at_ms INTEGER NOT NULL
    ) STRICT;
    CREATE TABLE frames (
        sid        INTEGER NOT NULL REFERENCES sessions (sid),
        seq        INTEGER NOT NULL,
        t          REAL    NOT NULL,
        force      REAL    NOT NULL,
        torque     REAL    NOT NULL,
        x          REAL,
        y          REAL,
        vx         REAL,
        vy         REAL,
        has_output INTEGER NOT NULL,
        est_x      REAL,
        est_vx     REAL,
        est_y      REAL,
        est_vy     REAL,
        est_phi    REAL,
        est_omega  REAL,
        nis        REAL,
        health     TEXT,
        reply_json TEXT,
        PRIMARY KEY (sid, seq)
    ) STRICT;",
    // v2: sessions can be closed (deleted or expired from the service, record kept), and
    // session events that change state between frames (new SDC weights, client resets) are
    // recorded with the number of frames before them, so a replay re-applies them in place.
    "ALTER TABLE sessions ADD COLUMN closed_at_ms INTEGER;
    CREATE TABLE events (
        eid          INTEGER PRIMARY KEY,
        sid          INTEGER NOT NULL REFERENCES sessions (sid),
        at_seq       INTEGER NOT NULL,
        kind         TEXT    NOT NULL,
        payload_json TEXT    NOT NULL,
        at_ms        INTEGER NOT NULL
    ) STRICT;
    CREATE INDEX events_by_session ON events (sid, eid);",
    // v3: session row ids are never reused (the next one is counted here, not max + 1), so a
    // frame-log record of a deleted session can never be taken for a later session's.
    "CREATE TABLE sid_counter (next INTEGER NOT NULL) STRICT;
    INSERT INTO sid_counter SELECT coalesce(max(sid), 0) + 1 FROM sessions;",
];

/// The schema version this build writes.
pub const SCHEMA_VERSION: i64 = MIGRATIONS.len() as i64;

/// Opens the write connection (file, or private memory when `path` is `None`), sets WAL,
/// `synchronous`, `busy_timeout`, foreign keys, and migrates.
pub(super) fn open_writer(
    path: Option<&Path>,
    opts: &StoreOptions,
) -> Result<Connection, StoreError> {
    let mut conn = match path {
        Some(p) => Connection::open(p)?,
        None => Connection::open_in_memory()?,
    };
    conn.busy_timeout(Duration::from_millis(opts.busy_timeout_ms))?;
    if path.is_some() {
        let mode: String = conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0))?;
        if !mode.eq_ignore_ascii_case("wal") {
            return Err(StoreError::Invalid(format!(
                "the database refused WAL mode (journal_mode = {mode})"
            )));
        }
    }
    // Page cache of the writer: 64 MiB (SQLite's default is 2 MiB). Flushes go round all
    // sessions, each touching its own index leaf; with 1000 sessions those leaves alone exceed
    // 2 MiB and were re-read from the OS. (A commit that splits a page scans this whole cache
    // while the database is under 1 GiB, README "Benchmarks": one reason flushes are batched.)
    conn.pragma_update(None, "cache_size", -65536)?;
    conn.pragma_update(None, "synchronous", synchronous(opts.synchronous))?;
    conn.pragma_update(None, "foreign_keys", true)?;
    migrate(&mut conn)?;
    Ok(conn)
}

/// The checkpointer's connection: read-write, same `synchronous` as the writer (a checkpoint
/// syncs by the settings of the connection that runs it), no migrations.
pub(super) fn open_checkpointer(
    path: &Path,
    opts: &StoreOptions,
) -> Result<Connection, StoreError> {
    let flags = OpenFlags::SQLITE_OPEN_READ_WRITE | OpenFlags::SQLITE_OPEN_NO_MUTEX;
    let conn = Connection::open_with_flags(path, flags)?;
    conn.busy_timeout(Duration::from_millis(opts.busy_timeout_ms))?;
    conn.pragma_update(None, "synchronous", synchronous(opts.synchronous))?;
    Ok(conn)
}

fn synchronous(s: Synchronous) -> &'static str {
    match s {
        Synchronous::Normal => "NORMAL",
        Synchronous::Full => "FULL",
    }
}

/// A read-only connection to an existing database file.
pub(super) fn open_reader(path: &Path, busy_timeout_ms: u64) -> Result<Connection, StoreError> {
    let flags = OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX;
    let conn = Connection::open_with_flags(path, flags)?;
    conn.busy_timeout(Duration::from_millis(busy_timeout_ms))?;
    Ok(conn)
}

/// Applies the missing migrations, each in its own immediate transaction (so two processes
/// opening a fresh file cannot both apply one). Idempotent.
fn migrate(conn: &mut Connection) -> Result<(), StoreError> {
    loop {
        let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
        let version: i64 = tx.query_row("PRAGMA user_version", [], |r| r.get(0))?;
        if version > SCHEMA_VERSION {
            return Err(StoreError::SchemaTooNew {
                found: version,
                supported: SCHEMA_VERSION,
            });
        }
        let Ok(next) = usize::try_from(version) else {
            return Err(StoreError::Invalid(format!(
                "user_version {version} is negative"
            )));
        };
        let Some(sql) = MIGRATIONS.get(next) else {
            return Ok(());
        };
        tx.execute_batch(sql)?;
        tx.pragma_update(None, "user_version", version + 1)?;
        tx.commit()?;
    }
}
