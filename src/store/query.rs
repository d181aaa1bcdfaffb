//! SQL for single rows: lookups, inserts, deletes and the row ↔ record mapping.

use rusqlite::{Connection, OptionalExtension, params};

use super::log as frame_log;
use super::types::{KnownSession, OpenSession, RowId};
use super::{EventRecord, FrameRecord, SessionRow, StoreError};
use crate::ids::Seq;

/// Frames at most in one row of `frame_chunks`. Flushes store about
/// [`StoreOptions::flush_frames`](super::StoreOptions::flush_frames) a row; longer runs
/// (recovery, a session whose flushes failed for a while) are cut.
pub(super) const CHUNK_FRAMES: usize = 1024;

/// Row id, next seq (= frame count, seqs being contiguous from 0) and closed flag of a session.
pub(super) fn session_state(
    conn: &Connection,
    id: &str,
) -> Result<Option<KnownSession>, StoreError> {
    let mut st = conn.prepare_cached(
        "SELECT s.sid,
             (SELECT c.last_seq FROM frame_chunks c WHERE c.sid = s.sid
              ORDER BY c.first_seq DESC LIMIT 1),
             s.closed_at_ms IS NOT NULL
         FROM sessions s WHERE s.id = ?1",
    )?;
    let row = st
        .query_row([id], |r| {
            Ok((
                r.get::<_, RowId>(0)?,
                r.get::<_, Option<u64>>(1)?,
                r.get::<_, bool>(2)?,
            ))
        })
        .optional()?;
    Ok(row.map(|(row, max, closed)| KnownSession {
        open: OpenSession {
            row,
            next: Seq(max.map_or(0, |m| m + 1)),
        },
        closed,
    }))
}

pub(super) fn close_session(conn: &Connection, sid: RowId, at_ms: i64) -> Result<(), StoreError> {
    conn.prepare_cached(
        "UPDATE sessions SET closed_at_ms = ?2 WHERE sid = ?1 AND closed_at_ms IS NULL",
    )?
    .execute(params![sid, at_ms])?;
    Ok(())
}

pub(super) fn insert_event(
    conn: &Connection,
    sid: RowId,
    e: &EventRecord,
) -> Result<(), StoreError> {
    conn.prepare_cached(
        "INSERT INTO events (sid, at_seq, kind, payload_json, at_ms) VALUES (?1, ?2, ?3, ?4, ?5)",
    )?
    .execute(params![sid, e.at_seq, e.kind, e.payload_json, e.at_ms])?;
    Ok(())
}

/// A session's events in the order they happened.
pub(super) fn events(conn: &Connection, id: &str) -> Result<Vec<EventRecord>, StoreError> {
    let sid = sid_of(conn, id)?;
    let mut st = conn.prepare_cached(
        "SELECT at_seq, kind, payload_json, at_ms FROM events WHERE sid = ?1 ORDER BY eid",
    )?;
    let rows = st.query_map([sid], |r| {
        Ok(EventRecord {
            at_seq: r.get(0)?,
            kind: r.get(1)?,
            payload_json: r.get(2)?,
            at_ms: r.get(3)?,
        })
    })?;
    Ok(rows.collect::<Result<_, _>>()?)
}

fn sid_of(conn: &Connection, id: &str) -> Result<RowId, StoreError> {
    conn.query_row("SELECT sid FROM sessions WHERE id = ?1", [id], |r| r.get(0))
        .optional()?
        .ok_or_else(|| StoreError::UnknownSession(id.to_string()))
}

pub(super) fn insert_session(
    conn: &Connection,
    id: &str,
    config_json: &str,
    created_at_ms: i64,
) -> Result<RowId, StoreError> {
    conn.prepare_cached(
        "INSERT INTO sessions (sid, id, config_json, created_at_ms)
         SELECT next, ?1, ?2, ?3 FROM sid_counter",
    )?
    .execute(params![id, config_json, created_at_ms])?;
    conn.prepare_cached("UPDATE sid_counter SET next = next + 1")?
        .execute([])?;
    Ok(RowId(conn.last_insert_rowid()))
}

pub(super) fn delete_session(conn: &Connection, sid: RowId) -> Result<(), StoreError> {
    conn.prepare_cached("DELETE FROM frame_chunks WHERE sid = ?1")?
        .execute([sid])?;
    conn.prepare_cached("DELETE FROM events WHERE sid = ?1")?
        .execute([sid])?;
    conn.prepare_cached("DELETE FROM sessions WHERE sid = ?1")?
        .execute([sid])?;
    Ok(())
}

/// Every recording's size: the bytes of its frames' records, events' payloads and
/// configuration, with its closing time.
pub(super) fn recording_sizes(
    conn: &Connection,
) -> Result<Vec<super::retention::RecordingSize>, StoreError> {
    let mut st = conn.prepare_cached(
        "SELECT s.id, s.closed_at_ms, length(s.config_json)
             + COALESCE((SELECT SUM(length(c.records)) FROM frame_chunks c WHERE c.sid = s.sid), 0)
             + COALESCE((SELECT SUM(length(e.payload_json)) FROM events e WHERE e.sid = s.sid), 0)
         FROM sessions s ORDER BY s.sid",
    )?;
    let rows = st.query_map([], |r| {
        Ok(super::retention::RecordingSize {
            id: r.get(0)?,
            closed_at_ms: r.get(1)?,
            bytes: r.get::<_, i64>(2)?.max(0) as u64,
        })
    })?;
    Ok(rows.collect::<Result<_, _>>()?)
}

/// Stores `records` (whole frame-log records of session `sid`, in seq order, continuing what
/// is stored) as rows of `frame_chunks`, at most [`CHUNK_FRAMES`] frames a row.
pub(super) fn insert_chunks(
    conn: &Connection,
    sid: RowId,
    records: &[u8],
) -> Result<(), StoreError> {
    let chunks = frame_log::chunks(records, CHUNK_FRAMES).ok_or_else(|| {
        StoreError::Invalid(format!("malformed frame records of session row {sid}"))
    })?;
    let mut st = conn.prepare_cached(
        "INSERT INTO frame_chunks (sid, first_seq, last_seq, last_t, records)
         VALUES (?1, ?2, ?3, ?4, ?5)",
    )?;
    for c in chunks {
        st.execute(params![sid, c.first_seq, c.last_seq, c.last_t, c.records])?;
    }
    Ok(())
}

/// The next seq not yet stored of session row `sid` (0 if none is), or `None` if the session
/// does not exist (deleted).
pub(super) fn stored_next_seq(conn: &Connection, sid: RowId) -> Result<Option<Seq>, StoreError> {
    let mut st = conn.prepare_cached(
        "SELECT (SELECT c.last_seq FROM frame_chunks c WHERE c.sid = s.sid
                 ORDER BY c.first_seq DESC LIMIT 1)
         FROM sessions s WHERE s.sid = ?1",
    )?;
    let last = st
        .query_row([sid], |r| r.get::<_, Option<u64>>(0))
        .optional()?;
    Ok(last.map(|l| Seq(l.map_or(0, |l| l + 1))))
}

/// A session's frames in seq order.
pub(super) fn frames(conn: &Connection, id: &str) -> Result<Vec<FrameRecord>, StoreError> {
    let sid = sid_of(conn, id)?;
    let mut st = conn.prepare_cached(
        "SELECT first_seq, records FROM frame_chunks WHERE sid = ?1 ORDER BY first_seq",
    )?;
    let mut rows = st.query([sid])?;
    let mut out = Vec::new();
    while let Some(r) = rows.next()? {
        let first: u64 = r.get(0)?;
        let records = r.get_ref(1)?.as_blob().map_err(rusqlite::Error::from)?;
        frame_log::decode_chunk(records, sid, &mut out).ok_or_else(|| {
            StoreError::Invalid(format!(
                "the stored frames of session `{id}` from seq {first} are damaged"
            ))
        })?;
    }
    Ok(out)
}

/// Every session (or the one with `id`), ordered by id.
pub(super) fn sessions(conn: &Connection, id: Option<&str>) -> Result<Vec<SessionRow>, StoreError> {
    Ok(sessions_by_sid(conn, id)?
        .into_iter()
        .map(|(_, row)| row)
        .collect())
}

/// [`sessions`] with each session's row id.
pub(super) fn sessions_by_sid(
    conn: &Connection,
    id: Option<&str>,
) -> Result<Vec<(RowId, SessionRow)>, StoreError> {
    let mut st = conn.prepare_cached(
        "SELECT s.sid, s.id, s.config_json, s.created_at_ms,
             (SELECT c.last_seq FROM frame_chunks c WHERE c.sid = s.sid
              ORDER BY c.first_seq DESC LIMIT 1),
             (SELECT c.last_t FROM frame_chunks c WHERE c.sid = s.sid
              ORDER BY c.first_seq DESC LIMIT 1),
             s.closed_at_ms,
             (SELECT count(*) FROM events e WHERE e.sid = s.sid)
         FROM sessions s WHERE ?1 IS NULL OR s.id = ?1 ORDER BY s.id",
    )?;
    let rows = st.query_map([id], |r| {
        Ok((
            r.get(0)?,
            SessionRow {
                id: r.get(1)?,
                config_json: r.get(2)?,
                created_at_ms: r.get(3)?,
                frames: r.get::<_, Option<u64>>(4)?.map_or(0, |m| m + 1),
                last_t: r.get(5)?,
                closed_at_ms: r.get(6)?,
                events: r.get(7)?,
            },
        ))
    })?;
    Ok(rows.collect::<Result<_, _>>()?)
}
