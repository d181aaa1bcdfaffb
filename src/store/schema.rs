//! Schema, migrations (`PRAGMA user_version`) and connection settings.

use std::path::Path;
use std::time::Duration;

use rusqlite::{Connection, OpenFlags, Transaction, TransactionBehavior};

use super::log as frame_log;
use super::{FrameOutput, FrameRecord, StoreError, StoreOptions, Synchronous, query};

/// Migrations in order; migration `i` brings the schema from version `i` to `i + 1`.
/// Append only: never edit a released migration.
pub(super) const MIGRATIONS: &[&str] = &[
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
    // v4: a session's frames are stored in chunks, one row per flush of up to a few dozen
    // frames: `records` holds their frame-log records (`log.rs`) back to back, in seq order,
    // each with its checksum; `first_seq`..=`last_seq` and `last_t` describe the chunk. A row
    // per frame cost the writer 19 bound values and an insert into both the table and its
    // (sid, seq) index per frame. [`convert_v3_frames`] moves the v3 rows over, then `frames`
    // is dropped.
    "CREATE TABLE frame_chunks (
        sid       INTEGER NOT NULL REFERENCES sessions (sid),
        first_seq INTEGER NOT NULL,
        last_seq  INTEGER NOT NULL,
        last_t    REAL    NOT NULL,
        records   BLOB    NOT NULL,
        PRIMARY KEY (sid, first_seq)
    ) STRICT;",
    // v5: API keys (`crate::auth`): only the SHA-256 of each secret is kept.
    "CREATE TABLE api_keys (
        id            TEXT    PRIMARY KEY,
        tenant        TEXT    NOT NULL,
        role          TEXT    NOT NULL CHECK (role IN ('admin', 'operator', 'viewer')),
        secret_sha256 BLOB    NOT NULL CHECK (length(secret_sha256) = 32),
        label         TEXT    NOT NULL DEFAULT '',
        created_at_ms INTEGER NOT NULL,
        revoked_at_ms INTEGER
    ) STRICT;",
];

/// Work in Rust that belongs to a migration, run after its SQL in the same transaction:
/// (version the migration brings the schema to, the step).
const MIGRATION_STEPS: &[(i64, MigrationStep)] = &[(4, convert_v3_frames)];

type MigrationStep = fn(&Transaction<'_>) -> Result<(), StoreError>;

/// v4: re-stores every v3 `frames` row as chunk records, then drops the table.
fn convert_v3_frames(tx: &Transaction<'_>) -> Result<(), StoreError> {
    let mut st = tx.prepare(
        "SELECT sid, seq, t, force, torque, x, y, vx, vy, has_output,
             est_x, est_vx, est_y, est_vy, est_phi, est_omega, nis, health, reply_json
         FROM frames ORDER BY sid, seq",
    )?;
    let mut rows = st.query([])?;
    let mut current: Option<i64> = None;
    let mut records = Vec::new();
    while let Some(r) = rows.next()? {
        let sid: i64 = r.get(0)?;
        if let Some(previous) = current.filter(|&c| c != sid) {
            query::insert_chunks(tx, previous, &records)?;
            records.clear();
        }
        current = Some(sid);
        frame_log::encode(&mut records, sid, &v3_frame(r)?);
    }
    if let Some(sid) = current {
        query::insert_chunks(tx, sid, &records)?;
    }
    drop(rows);
    drop(st);
    tx.execute_batch("DROP TABLE frames")?;
    Ok(())
}

/// A v3 `frames` row (columns from `sid`, in table order) as a record; NULL outputs were NaN.
fn v3_frame(r: &rusqlite::Row<'_>) -> rusqlite::Result<FrameRecord> {
    let nan = |i: usize| r.get::<_, Option<f64>>(i).map(|v| v.unwrap_or(f64::NAN));
    let output = if r.get::<_, bool>(9)? {
        Some(FrameOutput {
            state: [nan(10)?, nan(11)?, nan(12)?, nan(13)?, nan(14)?, nan(15)?],
            nis: nan(16)?,
            health: r.get::<_, Option<String>>(17)?.unwrap_or_default(),
            reply_json: r.get(18)?,
        })
    } else {
        None
    };
    Ok(FrameRecord {
        seq: r.get(1)?,
        t: r.get(2)?,
        force: r.get(3)?,
        torque: r.get(4)?,
        x: r.get(5)?,
        y: r.get(6)?,
        vx: r.get(7)?,
        vy: r.get(8)?,
        output,
    })
}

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
    // while the database is under 1 GiB, docs/benchmarks.md: one reason flushes are batched.)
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

/// A read-write connection for the `api_keys` table (rare, single statements; no
/// migrations: the writer's connection made the schema).
pub(super) fn open_keys(path: &Path, busy_timeout_ms: u64) -> Result<Connection, StoreError> {
    let flags = OpenFlags::SQLITE_OPEN_READ_WRITE | OpenFlags::SQLITE_OPEN_NO_MUTEX;
    let conn = Connection::open_with_flags(path, flags)?;
    conn.busy_timeout(Duration::from_millis(busy_timeout_ms))?;
    Ok(conn)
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
        for (_, step) in MIGRATION_STEPS.iter().filter(|(v, _)| *v == version + 1) {
            step(&tx)?;
        }
        tx.pragma_update(None, "user_version", version + 1)?;
        tx.commit()?;
    }
}
