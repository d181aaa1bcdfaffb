//! The schema (one version: [`SCHEMA_VERSION`]) and connection settings.

use std::path::Path;
use std::time::Duration;

use rusqlite::{Connection, OpenFlags, TransactionBehavior};

use super::{StoreError, StoreOptions, Synchronous};

/// The schema this build writes and reads, as `PRAGMA user_version`. A file with any other
/// version is refused ([`StoreError::UnknownSchema`]); there are no migrations (nothing was
/// released before this schema).
pub const SCHEMA_VERSION: i64 = 1;

/// The whole schema, created in a fresh file. One `CREATE` per table; a new table or column
/// goes here (and, once a release has shipped, with a migration and a new version).
///
/// * `sessions`: a session's id, its configuration JSON (opaque to the store), when it was
///   created and when it was closed (deleted or expired from the service; the record stays).
///   `sid` is the row id the other tables and the frame log refer to.
/// * `sid_counter`: the next session row id. Row ids are never reused (not `max + 1`), so a
///   frame-log record of a deleted session can never be taken for a later session's.
/// * `events`: state changes between frames (new SDC weights, client resets), with the number
///   of frames before them (`at_seq`), so a replay re-applies them in place.
/// * `frame_chunks`: a session's frames, one row per flush of up to a few dozen frames:
///   `records` holds their frame-log records (`log.rs`) back to back in seq order, each with
///   its checksum; `first_seq`..=`last_seq` and `last_t` describe the chunk.
/// * `api_keys`: API keys (`crate::auth`): id, tenant, role and only the SHA-256 of the
///   secret; a revoked key stays with its revocation time. (A session's tenant is part of its
///   configuration JSON.)
pub(super) const SCHEMA: &str = "
CREATE TABLE sessions (
    sid           INTEGER PRIMARY KEY,
    id            TEXT    NOT NULL UNIQUE,
    config_json   TEXT    NOT NULL,
    created_at_ms INTEGER NOT NULL,
    closed_at_ms  INTEGER
) STRICT;

CREATE TABLE sid_counter (
    next INTEGER NOT NULL
) STRICT;
INSERT INTO sid_counter (next) VALUES (1);

CREATE TABLE events (
    eid          INTEGER PRIMARY KEY,
    sid          INTEGER NOT NULL REFERENCES sessions (sid),
    at_seq       INTEGER NOT NULL,
    kind         TEXT    NOT NULL,
    payload_json TEXT    NOT NULL,
    at_ms        INTEGER NOT NULL
) STRICT;
CREATE INDEX events_by_session ON events (sid, eid);

CREATE TABLE frame_chunks (
    sid       INTEGER NOT NULL REFERENCES sessions (sid),
    first_seq INTEGER NOT NULL,
    last_seq  INTEGER NOT NULL,
    last_t    REAL    NOT NULL,
    records   BLOB    NOT NULL,
    PRIMARY KEY (sid, first_seq)
) STRICT;

CREATE TABLE api_keys (
    id            TEXT    PRIMARY KEY,
    tenant        TEXT    NOT NULL,
    role          TEXT    NOT NULL CHECK (role IN ('admin', 'operator', 'viewer')),
    secret_sha256 BLOB    NOT NULL CHECK (length(secret_sha256) = 32),
    label         TEXT    NOT NULL DEFAULT '',
    created_at_ms INTEGER NOT NULL,
    revoked_at_ms INTEGER
) STRICT;
";

/// Opens the write connection (file, or private memory when `path` is `None`), sets WAL,
/// `synchronous`, `busy_timeout`, foreign keys, and creates or checks the schema.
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
    create_or_check(&mut conn)?;
    Ok(conn)
}

/// The checkpointer's connection: read-write, same `synchronous` as the writer (a checkpoint
/// syncs by the settings of the connection that runs it); the writer made the schema.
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

/// Creates the schema in a fresh file, or checks that the file has this build's. In an
/// immediate transaction, so that two processes opening a fresh file cannot both create it.
fn create_or_check(conn: &mut Connection) -> Result<(), StoreError> {
    let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
    let version: i64 = tx.query_row("PRAGMA user_version", [], |r| r.get(0))?;
    let objects: i64 = tx.query_row("SELECT count(*) FROM sqlite_schema", [], |r| r.get(0))?;
    match (version, objects) {
        (SCHEMA_VERSION, _) => Ok(()),
        (0, 0) => {
            tx.execute_batch(SCHEMA)?;
            tx.pragma_update(None, "user_version", SCHEMA_VERSION)?;
            Ok(tx.commit()?)
        }
        // Version 0 with tables: some other SQLite file, not a store.
        (found, _) => Err(StoreError::UnknownSchema {
            found,
            supported: SCHEMA_VERSION,
        }),
    }
}
