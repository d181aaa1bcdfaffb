//! Exports of a session's record.
//!
//! **CSV** (`shared/data` ultrasound format, written by [`UltrasoundRun::to_csv`]): one row per
//! distinct time, in time order (a late frame goes where its time puts it). Frames whose times
//! print the same at the format's 1 µs resolution (the two axes of one frame arriving
//! separately) are merged into one row; the later-arriving value of an axis wins. The format's
//! `F, tau` are the input applied *from this row until the next*, while the store keeps the
//! estimator's convention, the input applied *since the previous frame*: row `i` therefore
//! carries the stored input of row `i + 1`, and the last row repeats its own (zero-order hold:
//! the next input is not known yet). The first frame's stored input (applied before the
//! recording started) does not appear. `vx`/`vy` without their position, and the outputs, are
//! not part of the format: the NDJSON export has everything.
//!
//! **NDJSON**: line 1 `{"type":"session","id":…,"created_at_ms":…,"frames":N,"config":{…}}`,
//! then one `{"type":"frame","seq":…,"t":…,"force":…,"torque":…,"x":…,"y":…,"vx":…,"vy":…,
//! "output":{"state":[…],"nis":…,"health":…,"reply":{…}}}` per frame in seq order; absent
//! values and NaN are `null`; `config` and `reply` are the stored JSON documents verbatim;
//! numbers are printed exactly (shortest round-trip form). Session events appear in place: an
//! `{"type":"event","at_seq":n,"event":"rho","at_ms":…,"payload":{…}}` line comes after the
//! frame `n - 1` and before frame `n`.

use serde::Serialize;
use serde_json::value::RawValue;

use super::{EventRecord, FrameRecord, SessionRow, StoreError};
use crate::data::{RunHeader, UltrasoundFrame, UltrasoundRun};
use crate::ids::Seq;

/// The CSV text (see the module docs).
pub(super) fn csv(header: RunHeader, frames: &[FrameRecord]) -> String {
    run(header, frames).to_csv()
}

/// The frames as a `shared/data` run (see the module docs).
pub(super) fn run(header: RunHeader, frames: &[FrameRecord]) -> UltrasoundRun {
    let mut order: Vec<&FrameRecord> = frames.iter().collect();
    // Stable: equal times stay in arrival order.
    order.sort_by(|a, b| a.t.total_cmp(&b.t));
    // (row, stored input applied since the previous row)
    let mut rows: Vec<(UltrasoundFrame, (f64, f64))> = Vec::with_capacity(order.len());
    let mut last_key = String::new();
    for f in order {
        let key = format!("{:.6}", f.t);
        match rows.last_mut() {
            Some((row, _)) if key == last_key => {
                if f.x.is_some() {
                    row.x = f.x;
                    row.vx = f.vx;
                }
                if f.y.is_some() {
                    row.y = f.y;
                    row.vy = f.vy;
                }
            }
            _ => rows.push((
                UltrasoundFrame {
                    t: f.t,
                    x: f.x,
                    y: f.y,
                    vx: f.vx.filter(|_| f.x.is_some()),
                    vy: f.vy.filter(|_| f.y.is_some()),
                    force: f.force,
                    torque: f.torque,
                    truth: None,
                },
                (f.force, f.torque),
            )),
        }
        last_key = key;
    }
    let next: Vec<(f64, f64)> = rows.iter().skip(1).map(|r| r.1).collect();
    let frames = rows
        .into_iter()
        .enumerate()
        .map(|(i, (mut row, own))| {
            (row.force, row.torque) = next.get(i).copied().unwrap_or(own);
            row
        })
        .collect();
    UltrasoundRun { header, frames }
}

#[derive(Serialize)]
struct SessionLine<'a> {
    #[serde(rename = "type")]
    kind: &'static str,
    id: &'a str,
    created_at_ms: i64,
    frames: u64,
    config: Box<RawValue>,
    closed_at_ms: Option<i64>,
}

#[derive(Serialize)]
struct OutputLine<'a> {
    state: &'a [f64; 6],
    nis: f64,
    health: &'a str,
    reply: Option<Box<RawValue>>,
}

#[derive(Serialize)]
struct FrameLine<'a> {
    #[serde(rename = "type")]
    kind: &'static str,
    seq: Seq,
    t: f64,
    force: f64,
    torque: f64,
    x: Option<f64>,
    y: Option<f64>,
    vx: Option<f64>,
    vy: Option<f64>,
    output: Option<OutputLine<'a>>,
}

/// A stored JSON document, embedded verbatim but for whitespace outside strings (removed, so
/// a pretty-printed document stays on one line); numbers keep their exact text.
fn raw(what: &str, text: &str) -> Result<Box<RawValue>, StoreError> {
    let mut out = String::with_capacity(text.len());
    let (mut in_string, mut escaped) = (false, false);
    for c in text.chars() {
        if in_string {
            (in_string, escaped) = (escaped || c != '"', !escaped && c == '\\');
        } else if matches!(c, ' ' | '\t' | '\n' | '\r') {
            continue;
        } else {
            in_string = c == '"';
        }
        out.push(c);
    }
    RawValue::from_string(out).map_err(|e| StoreError::Invalid(format!("stored {what}: {e}")))
}

fn line(s: &mut String, v: &impl Serialize) -> Result<(), StoreError> {
    let text = serde_json::to_string(v).map_err(|e| StoreError::Invalid(e.to_string()))?;
    s.push_str(&text);
    s.push('\n');
    Ok(())
}

#[derive(Serialize)]
struct EventLine<'a> {
    #[serde(rename = "type")]
    kind: &'static str,
    at_seq: Seq,
    event: &'a str,
    at_ms: i64,
    payload: Box<RawValue>,
}

/// The NDJSON text (see the module docs).
pub(super) fn ndjson(
    session: &SessionRow,
    frames: &[FrameRecord],
    events: &[EventRecord],
) -> Result<String, StoreError> {
    let mut events = events.iter().peekable();
    let mut event_lines = |s: &mut String, before: Seq| -> Result<(), StoreError> {
        while let Some(e) = events.next_if(|e| e.at_seq <= before) {
            line(
                s,
                &EventLine {
                    kind: "event",
                    at_seq: e.at_seq,
                    event: &e.kind,
                    at_ms: e.at_ms,
                    payload: raw("event payload", &e.payload_json)?,
                },
            )?;
        }
        Ok(())
    };
    let mut s = String::with_capacity(256 * (frames.len() + 1));
    line(
        &mut s,
        &SessionLine {
            kind: "session",
            id: &session.id,
            created_at_ms: session.created_at_ms,
            frames: frames.len() as u64,
            config: raw("config", &session.config_json)?,
            closed_at_ms: session.closed_at_ms,
        },
    )?;
    for f in frames {
        event_lines(&mut s, f.seq)?;
        let output = match &f.output {
            None => None,
            Some(o) => Some(OutputLine {
                state: &o.state,
                nis: o.nis,
                health: &o.health,
                reply: match &o.reply_json {
                    Some(r) => Some(raw("reply", r)?),
                    None => None,
                },
            }),
        };
        line(
            &mut s,
            &FrameLine {
                kind: "frame",
                seq: f.seq,
                t: f.t,
                force: f.force,
                torque: f.torque,
                x: f.x,
                y: f.y,
                vx: f.vx,
                vy: f.vy,
                output,
            },
        )?;
    }
    event_lines(&mut s, Seq::END)?;
    Ok(s)
}
