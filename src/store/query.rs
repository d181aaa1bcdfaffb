//! SQL for single rows: lookups, inserts, deletes and the row ↔ record mapping.

use rusqlite::{Connection, OptionalExtension, Row, params};

use super::{EventRecord, FrameOutput, FrameRecord, SessionRow, StoreError};

/// Row id, next seq (= frame count, seqs being contiguous from 0) and closed flag of a session.
pub(super) fn session_state(
    conn: &Connection,
    id: &str,
) -> Result<Option<(i64, u64, bool)>, StoreError> {
    let mut st = conn.prepare_cached(
        "SELECT s.sid, (SELECT max(f.seq) FROM frames f WHERE f.sid = s.sid),
             s.closed_at_ms IS NOT NULL
         FROM sessions s WHERE s.id = ?1",
    )?;
    let row = st
        .query_row([id], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, Option<u64>>(1)?,
                r.get::<_, bool>(2)?,
            ))
        })
        .optional()?;
    Ok(row.map(|(sid, max, closed)| (sid, max.map_or(0, |m| m + 1), closed)))
}

pub(super) fn close_session(conn: &Connection, sid: i64, at_ms: i64) -> Result<(), StoreError> {
    conn.prepare_cached(
        "UPDATE sessions SET closed_at_ms = ?2 WHERE sid = ?1 AND closed_at_ms IS NULL",
    )?
    .execute(params![sid, at_ms])?;
    Ok(())
}

pub(super) fn insert_event(conn: &Connection, sid: i64, e: &EventRecord) -> Result<(), StoreError> {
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

fn sid_of(conn: &Connection, id: &str) -> Result<i64, StoreError> {
    conn.query_row("SELECT sid FROM sessions WHERE id = ?1", [id], |r| r.get(0))
        .optional()?
        .ok_or_else(|| StoreError::UnknownSession(id.to_string()))
}

pub(super) fn insert_session(
    conn: &Connection,
    id: &str,
    config_json: &str,
    created_at_ms: i64,
) -> Result<i64, StoreError> {
    conn.prepare_cached(
        "INSERT INTO sessions (sid, id, config_json, created_at_ms)
         SELECT next, ?1, ?2, ?3 FROM sid_counter",
    )?
    .execute(params![id, config_json, created_at_ms])?;
    conn.prepare_cached("UPDATE sid_counter SET next = next + 1")?
        .execute([])?;
    Ok(conn.last_insert_rowid())
}

pub(super) fn delete_session(conn: &Connection, sid: i64) -> Result<(), StoreError> {
    conn.prepare_cached("DELETE FROM frames WHERE sid = ?1")?
        .execute([sid])?;
    conn.prepare_cached("DELETE FROM events WHERE sid = ?1")?
        .execute([sid])?;
    conn.prepare_cached("DELETE FROM sessions WHERE sid = ?1")?
        .execute([sid])?;
    Ok(())
}

pub(super) fn insert_frame(conn: &Connection, sid: i64, f: &FrameRecord) -> Result<(), StoreError> {
    let mut st = conn.prepare_cached(
        "INSERT INTO frames (sid, seq, t, force, torque, x, y, vx, vy, has_output,
             est_x, est_vx, est_y, est_vy, est_phi, est_omega, nis, health, reply_json)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10,
             ?11, ?12, ?13, ?14, ?15, ?16, ?17, ?18, ?19)",
    )?;
    execute_frame(&mut st, sid, f)?;
    Ok(())
}

/// Recovery of the frame log: inserts the frame unless it is in the table already (a flush
/// committed it before the crash) or its session has been deleted. Returns rows inserted.
pub(super) fn recover_frame(
    conn: &Connection,
    sid: i64,
    f: &FrameRecord,
) -> Result<usize, StoreError> {
    let mut st = conn.prepare_cached(
        "INSERT OR IGNORE INTO frames (sid, seq, t, force, torque, x, y, vx, vy, has_output,
             est_x, est_vx, est_y, est_vy, est_phi, est_omega, nis, health, reply_json)
         SELECT ?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10,
             ?11, ?12, ?13, ?14, ?15, ?16, ?17, ?18, ?19
         WHERE EXISTS (SELECT 1 FROM sessions WHERE sid = ?1)",
    )?;
    Ok(execute_frame(&mut st, sid, f)?)
}

/// Runs a statement whose parameters ?1..?19 are a frame's columns in table order.
fn execute_frame(
    st: &mut rusqlite::Statement<'_>,
    sid: i64,
    f: &FrameRecord,
) -> rusqlite::Result<usize> {
    let o = f.output.as_ref();
    let s = |i: usize| o.map(|o| o.state[i]);
    st.execute(params![
        sid,
        f.seq,
        f.t,
        f.force,
        f.torque,
        f.x,
        f.y,
        f.vx,
        f.vy,
        o.is_some(),
        s(0),
        s(1),
        s(2),
        s(3),
        s(4),
        s(5),
        o.map(|o| o.nis),
        o.map(|o| o.health.as_str()),
        o.and_then(|o| o.reply_json.as_deref()),
    ])
}

fn frame_row(r: &Row<'_>) -> rusqlite::Result<FrameRecord> {
    let nan = |i: usize| r.get::<_, Option<f64>>(i).map(|v| v.unwrap_or(f64::NAN));
    let output = if r.get::<_, bool>(8)? {
        Some(FrameOutput {
            state: [nan(9)?, nan(10)?, nan(11)?, nan(12)?, nan(13)?, nan(14)?],
            nis: nan(15)?,
            health: r.get::<_, Option<String>>(16)?.unwrap_or_default(),
            reply_json: r.get(17)?,
        })
    } else {
        None
    };
    Ok(FrameRecord {
        seq: r.get(0)?,
        t: r.get(1)?,
        force: r.get(2)?,
        torque: r.get(3)?,
        x: r.get(4)?,
        y: r.get(5)?,
        vx: r.get(6)?,
        vy: r.get(7)?,
        output,
    })
}

/// A session's frames in seq order.
pub(super) fn frames(conn: &Connection, id: &str) -> Result<Vec<FrameRecord>, StoreError> {
    let sid = sid_of(conn, id)?;
    let mut st = conn.prepare_cached(
        "SELECT seq, t, force, torque, x, y, vx, vy, has_output,
             est_x, est_vx, est_y, est_vy, est_phi, est_omega, nis, health, reply_json
         FROM frames WHERE sid = ?1 ORDER BY seq",
    )?;
    let rows = st.query_map([sid], frame_row)?;
    Ok(rows.collect::<Result<_, _>>()?)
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
) -> Result<Vec<(i64, SessionRow)>, StoreError> {
    let mut st = conn.prepare_cached(
        "SELECT s.sid, s.id, s.config_json, s.created_at_ms,
             (SELECT max(f.seq) FROM frames f WHERE f.sid = s.sid),
             (SELECT f.t FROM frames f WHERE f.sid = s.sid ORDER BY f.seq DESC LIMIT 1),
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
