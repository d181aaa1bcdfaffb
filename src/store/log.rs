//! The frame log: where an appended frame is durable before it reaches SQLite.
//!
//! A frame written straight into SQLite dirtied its session's `(sid, seq)` index leaf in every
//! group commit (sessions interleave: each frame of a group is another session's leaf), so the
//! WAL took ≈ 0.7 whole 4-KiB pages per 200-byte frame, two `pwrite` calls each, plus the
//! checkpoint copies; with the savepoint and VDBE work that was the writer's ≈ 15 µs per frame
//! at 1000 sessions × 30 Hz. Here frames are compact records appended to a segment file (by
//! the caller's thread, one `write(2)` per call: `front.rs`; or by the writer, one `write(2)`
//! and one `fdatasync` per group with [`Synchronous::Full`]), acknowledged then; the writer
//! later moves each session's pending frames into SQLite in batches (`pending.rs`): a batch
//! of a session's frames becomes one row of `frame_chunks` holding their records exactly as
//! logged, where one row per frame cost 19 bound values, a table and an index
//! insert, and two heap strings freed, per frame.
//!
//! ## Files and records
//! Segments are `<database file>-frames-<n>` (n = 1, 2, …) beside the database. A record is
//! `len: u32 LE, crc32(payload): u32 LE, payload` with the payload
//! `sid: RowId, seq: u64, t, force, torque: f64, flags: u8 (x, y, vx, vy, output, reply, END),
//! [x, y, vx, vy: f64 if flagged],
//! [state: 6 × f64, nis: f64, health: u16-length string, [reply: u32-length string]]` (all
//! little-endian; f64 as raw bits, NaN kept).
//!
//! ## Recovery
//! [`recover`] runs when the store opens, before the writer starts: it reads every segment in
//! order and stores each record past its session's last stored seq (the flush that copied it
//! may have committed before the crash; flushes store a session's frames in seq order, so what
//! is stored is always a prefix), skipping records of sessions deleted since (session row ids
//! are never reused: `sid_counter`), in one transaction, then deletes the files.
//! A record cut short or failing its checksum ends its segment: only the tail of a write that
//! never completed can look like that, and such a write was never acknowledged (a failed write
//! is truncated away at once; if even that fails the log moves to a new segment). A `kill -9`
//! can also stop a `write(2)` of many records between pages, leaving some of an append call's
//! records whole: each segment opens with a marker record (session row id −1) and the last
//! record of every append call carries the `END` flag, so recovery keeps a call's frames only
//! if its last record is there (a batch is all or nothing; `segment_frames`).

use std::collections::hash_map::Entry;
use std::collections::{BTreeMap, HashMap};
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use rusqlite::{Connection, TransactionBehavior};

use super::types::RowId;
use super::{FrameOutput, FrameRecord, StoreError, Synchronous, query};
use crate::ids::Seq;

/// Where the log's bytes go.
enum Sink {
    /// A segment file being appended to.
    File {
        dir: PathBuf,
        stem: String,
        file: File,
    },
    /// In-memory stores: nothing to recover after a crash, so nothing is kept; `fail` lets
    /// tests make the next writes fail as a full disk would.
    Memory { fail: Arc<AtomicBool> },
}

/// The append side of the frame log (behind the front's lock: `front.rs`).
pub(super) struct FrameLog {
    sink: Sink,
    /// Number of the segment being appended to.
    active: u64,
    /// Bytes in it.
    len: u64,
    /// Bytes of its opening marker record (0 in memory).
    base: u64,
    sync: Synchronous,
    segment_bytes: u64,
    /// A failed write could be neither cut back nor left behind in its segment: nothing may
    /// follow it there (recovery stops at a torn record), so the next append must start a new
    /// segment first.
    torn: bool,
}

impl FrameLog {
    /// Starts segment `next` beside the database at `db` (after [`recover`]).
    pub(super) fn open(
        db: &Path,
        next: u64,
        sync: Synchronous,
        segment_bytes: u64,
    ) -> Result<FrameLog, StoreError> {
        let (dir, stem) = dir_and_stem(db)?;
        let file = create_segment(&dir, &stem, next, sync)?;
        let base = MARKER_LEN;
        Ok(FrameLog {
            sink: Sink::File { dir, stem, file },
            active: next,
            len: base,
            base,
            sync,
            segment_bytes: segment_bytes.max(4096),
            torn: false,
        })
    }

    /// A log that keeps nothing (in-memory stores); `fail` set makes writes fail.
    pub(super) fn memory(fail: Arc<AtomicBool>) -> FrameLog {
        FrameLog {
            sink: Sink::Memory { fail },
            active: 1,
            len: 0,
            base: 0,
            sync: Synchronous::Normal,
            segment_bytes: u64::MAX,
            torn: false,
        }
    }

    /// Number of the segment being appended to.
    pub(super) fn active(&self) -> u64 {
        self.active
    }

    /// Appends `buf` (whole records) and, with `synchronous = full`, syncs it. On an error
    /// nothing of `buf` remains in the log: the file is cut back to its previous length, or,
    /// if that fails too, the log goes on in a new segment (recovery stops reading a segment at
    /// a torn record).
    pub(super) fn append(&mut self, buf: &[u8]) -> std::io::Result<()> {
        if self.torn {
            self.rotate()
                .map_err(|e| std::io::Error::other(format!("after a torn write: {e}")))?;
        }
        match &mut self.sink {
            Sink::Memory { fail } => {
                if fail.load(Ordering::Relaxed) {
                    return Err(std::io::Error::other("injected write failure"));
                }
                self.len += buf.len() as u64;
                Ok(())
            }
            Sink::File { file, .. } => {
                let written = file.write_all(buf).and_then(|()| match self.sync {
                    Synchronous::Full => file.sync_data(),
                    Synchronous::Normal => Ok(()),
                });
                match written {
                    Ok(()) => {
                        self.len += buf.len() as u64;
                        Ok(())
                    }
                    Err(e) => {
                        let len = self.len;
                        let cut = file
                            .set_len(len)
                            .and_then(|()| file.seek(SeekFrom::Start(len)).map(|_| ()));
                        if cut.is_err() {
                            // Leave the torn tail behind in a segment of its own; until that
                            // works no write goes after it.
                            self.torn = true;
                            let _ = self.rotate();
                        }
                        Err(e)
                    }
                }
            }
        }
    }

    /// Whether the active segment is long enough to retire.
    pub(super) fn is_full(&self) -> bool {
        self.len >= self.segment_bytes
    }

    /// Starts the next segment; the retired one stays until its frames are all in SQLite
    /// ([`FrameLog::remove`]).
    pub(super) fn rotate(&mut self) -> Result<u64, StoreError> {
        let retired = self.active;
        if let Sink::File { dir, stem, file } = &mut self.sink {
            *file = create_segment(dir, stem, retired + 1, self.sync)?;
        }
        self.active = retired + 1;
        self.len = self.base;
        self.torn = false;
        Ok(retired)
    }

    /// Where the segments are, for deleting retired ones without the front's lock.
    pub(super) fn segments(&self) -> Segments {
        match &self.sink {
            Sink::File { dir, stem, .. } => Segments(Some((dir.clone(), stem.clone()))),
            Sink::Memory { .. } => Segments(None),
        }
    }

    /// Empties the active segment but for its marker (every frame of it is in SQLite).
    pub(super) fn clear(&mut self) {
        if self.len == self.base {
            return;
        }
        let base = self.base;
        if let Sink::File { file, .. } = &mut self.sink {
            let cleared = file
                .set_len(base)
                .and_then(|()| file.seek(SeekFrom::Start(base)).map(|_| ()));
            if let Err(e) = cleared {
                // Harmless (recovery re-inserts nothing new); try again next time.
                tracing::warn!(error = %e, "cannot clear the frame log");
                return;
            }
        }
        self.len = base;
    }

    /// Deletes the active segment at a clean shutdown (every frame is in SQLite).
    pub(super) fn remove_active(&mut self) {
        if let Sink::File { dir, stem, .. } = &self.sink {
            let _ = std::fs::remove_file(segment_path(dir, stem, self.active));
        }
    }
}

/// The segment files of a [`FrameLog`] (none in memory): the writer deletes retired segments
/// through this, outside the front's lock (unlinking an 8 MiB file frees its page cache, which
/// can take a millisecond that appenders would otherwise wait).
pub(super) struct Segments(Option<(PathBuf, String)>);

impl Segments {
    /// Deletes retired segments `ns` (every frame of them is in SQLite; appends only go to the
    /// active segment, which is newer).
    pub(super) fn remove(&self, ns: &[u64]) {
        let Some((dir, stem)) = &self.0 else {
            return;
        };
        for &n in ns {
            let path = segment_path(dir, stem, n);
            if let Err(e) = std::fs::remove_file(&path) {
                tracing::warn!(error = %e, path = %path.display(), "cannot delete a frame-log segment");
            }
        }
    }
}

fn dir_and_stem(db: &Path) -> Result<(PathBuf, String), StoreError> {
    let stem = db
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| StoreError::Invalid(format!("database path {}", db.display())))?;
    let dir = match db.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    Ok((dir, format!("{stem}-frames-")))
}

fn segment_path(dir: &Path, stem: &str, n: u64) -> PathBuf {
    dir.join(format!("{stem}{n}"))
}

fn create_segment(dir: &Path, stem: &str, n: u64, sync: Synchronous) -> Result<File, StoreError> {
    let path = segment_path(dir, stem, n);
    let io = |e: std::io::Error| StoreError::Invalid(format!("frame log {}: {e}", path.display()));
    let file = OpenOptions::new()
        .create(true)
        .truncate(true)
        .write(true)
        .open(&path)
        .map_err(io)?;
    let marker = marker();
    debug_assert_eq!(marker.len() as u64, MARKER_LEN);
    (&file).write_all(&marker).map_err(io)?;
    if sync == Synchronous::Full {
        // The marker, and the new file's directory entry, so that power loss cannot lose the
        // segment.
        file.sync_data().map_err(io)?;
        File::open(dir).and_then(|d| d.sync_all()).map_err(io)?;
    }
    Ok(file)
}

/// Row id of the marker record that opens every segment: session row ids start at 1.
const MARKER_SID: RowId = RowId(-1);

/// Length of the marker record: header 8, sid, seq, t, force, torque 40, flags 1.
const MARKER_LEN: u64 = 49;

/// The record that opens a segment whose append calls end with an [`END`] record (format 1;
/// a segment without it was written before there were such records: each record stands
/// alone). An older build that reads it finds a record of no session and skips it.
fn marker() -> Vec<u8> {
    let format = FrameRecord {
        seq: Seq(1),
        t: 0.0,
        force: 0.0,
        torque: 0.0,
        x: None,
        y: None,
        vx: None,
        vy: None,
        output: None,
    };
    let mut v = Vec::new();
    encode_record(&mut v, MARKER_SID, &format, true);
    v
}

/// The existing segments beside `db`, by number.
fn segments(db: &Path) -> Result<Vec<(u64, PathBuf)>, StoreError> {
    let (dir, stem) = dir_and_stem(db)?;
    let entries = std::fs::read_dir(&dir)
        .map_err(|e| StoreError::Invalid(format!("cannot list {}: {e}", dir.display())))?;
    let mut found: Vec<(u64, PathBuf)> = entries
        .filter_map(Result::ok)
        .filter_map(|e| {
            let name = e.file_name();
            let n = name.to_str()?.strip_prefix(&stem)?.parse().ok()?;
            Some((n, e.path()))
        })
        .collect();
    found.sort_unstable();
    Ok(found)
}

/// Puts every logged frame that is not in SQLite yet into it (see the module docs), deletes
/// the segments and returns (frames inserted, number for the next segment).
pub(super) fn recover(conn: &mut Connection, db: &Path) -> Result<(u64, u64), StoreError> {
    let found = segments(db)?;
    let Some(&(last, _)) = found.last() else {
        return Ok((0, 1));
    };
    let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
    let mut inserted = 0;
    // Per session row id: the next seq not yet stored (`None`: the session is gone), and the
    // records to store.
    let mut stored: HashMap<RowId, Option<Seq>> = HashMap::new();
    let mut recovered: BTreeMap<RowId, Vec<u8>> = BTreeMap::new();
    for (n, path) in &found {
        let mut bytes = Vec::new();
        File::open(path)
            .and_then(|mut f| f.read_to_end(&mut bytes))
            .map_err(|e| StoreError::Invalid(format!("frame log {}: {e}", path.display())))?;
        let (records, unfinished, torn) = segment_frames(&bytes);
        if torn > 0 || unfinished > 0 {
            tracing::warn!(
                segment = n,
                bytes = torn,
                frames = unfinished,
                "frame log: ignoring an unfinished write at the end of a segment"
            );
        }
        for (sid, f) in records {
            let next = match stored.entry(sid) {
                Entry::Occupied(e) => e.into_mut(),
                Entry::Vacant(e) => e.insert(query::stored_next_seq(&tx, sid)?),
            };
            let Some(next) = next else {
                continue; // its session was deleted
            };
            if f.seq < *next {
                continue; // flushed before the crash
            }
            if f.seq > *next {
                // Never written so (appends are checked to continue the seq); kept anyway.
                tracing::warn!(
                    sid = sid.0,
                    expected = next.0,
                    got = f.seq.0,
                    "frame log: a gap in a session's seq"
                );
            }
            *next = f.seq.next();
            encode(recovered.entry(sid).or_default(), sid, &f);
            inserted += 1;
        }
    }
    for (sid, records) in &recovered {
        query::insert_chunks(&tx, *sid, records)?;
    }
    tx.commit()?;
    for (_, path) in &found {
        std::fs::remove_file(path)
            .map_err(|e| StoreError::Invalid(format!("cannot delete {}: {e}", path.display())))?;
    }
    Ok((inserted, last + 1))
}

/// The frames a segment holds: those of every append call whose last record is there (a
/// call's frames are written with one `write(2)`, which a `kill -9` can cut between pages:
/// its records before the cut are whole, but the call was never acknowledged, and a batch is
/// all or nothing). Returns them, the frames of an unfinished call left out, and the length
/// of a torn tail. A segment without the opening marker predates [`END`]: each record counts.
fn segment_frames(bytes: &[u8]) -> (Vec<(RowId, FrameRecord)>, usize, usize) {
    let (records, torn) = decode_marked(bytes);
    let calls = records.first().is_some_and(|(sid, ..)| *sid == MARKER_SID);
    let mut out = Vec::with_capacity(records.len());
    let mut open = 0;
    for (sid, f, end) in records.into_iter().skip(usize::from(calls)) {
        out.push((sid, f));
        open = if end || !calls { 0 } else { open + 1 };
    }
    out.truncate(out.len() - open);
    (out, open, torn)
}

/// Decodes a segment: its whole records, and the length of a torn tail (0 if none).
#[cfg(test)]
fn decode_all(bytes: &[u8]) -> (Vec<(RowId, FrameRecord)>, usize) {
    let (records, torn) = decode_marked(bytes);
    (
        records.into_iter().map(|(sid, f, _)| (sid, f)).collect(),
        torn,
    )
}

/// [`decode_all`] with each record's [`END`] flag.
fn decode_marked(mut bytes: &[u8]) -> (Vec<Decoded>, usize) {
    let mut out = Vec::new();
    while !bytes.is_empty() {
        let Some((record, rest)) = decode_one(bytes) else {
            return (out, bytes.len());
        };
        out.push(record);
        bytes = rest;
    }
    (out, 0)
}

/// Decodes the records of a stored chunk (`frame_chunks.records`: records of session `sid`
/// back to back, as [`encode`] wrote them) onto `out`. `None` if any record is cut short,
/// fails its checksum or names another session: unlike the log's tail, a stored chunk was
/// written whole, so any of these is damage.
pub(super) fn decode_chunk(mut bytes: &[u8], sid: RowId, out: &mut Vec<FrameRecord>) -> Option<()> {
    while !bytes.is_empty() {
        let ((owner, f, _), rest) = decode_one(bytes)?;
        if owner != sid {
            return None;
        }
        out.push(f);
        bytes = rest;
    }
    Some(())
}

/// A run of whole records of one session, as stored in one row of `frame_chunks`.
pub(super) struct Chunk<'a> {
    pub(super) records: &'a [u8],
    pub(super) first_seq: Seq,
    pub(super) last_seq: Seq,
    pub(super) last_t: f64,
}

/// Cuts `records` (whole records of one session, in seq order, as [`encode`] wrote them) into
/// chunks of at most `max` records, reading each record's seq and t from its header. `None`
/// if a record's length runs past the end (never, for bytes [`encode`] wrote).
pub(super) fn chunks(records: &[u8], max: usize) -> Option<Vec<Chunk<'_>>> {
    let field = |rec: &[u8], at: usize| -> Option<u64> {
        Some(u64::from_le_bytes(rec.get(at..at + 8)?.try_into().ok()?))
    };
    let mut out = Vec::new();
    let mut rest = records;
    while !rest.is_empty() {
        let (mut len, mut n) = (0, 0);
        let (mut first_seq, mut last_seq, mut last_t) = (Seq::FIRST, Seq::FIRST, 0.0);
        while n < max.max(1) && len < rest.len() {
            let rec = &rest[len..];
            let size = 8 + u32::from_le_bytes(rec.get(0..4)?.try_into().ok()?) as usize;
            let rec = rec.get(..size)?;
            // After the length and checksum: sid at 8, seq at 16, t at 24.
            let seq = Seq(field(rec, 16)?);
            last_t = f64::from_bits(field(rec, 24)?);
            if n == 0 {
                first_seq = seq;
            }
            last_seq = seq;
            len += size;
            n += 1;
        }
        let (records, tail) = rest.split_at(len);
        out.push(Chunk {
            records,
            first_seq,
            last_seq,
            last_t,
        });
        rest = tail;
    }
    Some(out)
}

/// One decoded record: session row id, frame, and whether it ends its append call ([`END`]).
type Decoded = (RowId, FrameRecord, bool);

fn decode_one(bytes: &[u8]) -> Option<(Decoded, &[u8])> {
    let len = u32::from_le_bytes(bytes.get(0..4)?.try_into().ok()?) as usize;
    let crc = u32::from_le_bytes(bytes.get(4..8)?.try_into().ok()?);
    let payload = bytes.get(8..8usize.checked_add(len)?)?;
    if crc32(payload) != crc {
        return None;
    }
    let mut r = Reader(payload);
    let record = r.record()?;
    r.0.is_empty().then_some((record, &bytes[8 + len..]))
}

const X: u8 = 1;
const Y: u8 = 2;
const VX: u8 = 4;
const VY: u8 = 8;
const OUTPUT: u8 = 16;
const REPLY: u8 = 32;
/// The last record of one append call (see [`segment_frames`]).
const END: u8 = 64;

/// Appends the record of frame `f` of session row `sid` to `buf` (stored chunks; recovery).
pub(super) fn encode(buf: &mut Vec<u8>, sid: RowId, f: &FrameRecord) {
    encode_record(buf, sid, f, false);
}

/// Appends the records of one append call's `frames` to `buf`, the last marked [`END`]: the
/// log's unit of recovery.
pub(super) fn encode_batch(buf: &mut Vec<u8>, sid: RowId, frames: &[FrameRecord]) {
    for (i, f) in frames.iter().enumerate() {
        encode_record(buf, sid, f, i + 1 == frames.len());
    }
}

fn encode_record(buf: &mut Vec<u8>, sid: RowId, f: &FrameRecord, end: bool) {
    let start = buf.len();
    buf.extend_from_slice(&[0; 8]); // length and checksum, filled in below
    buf.extend_from_slice(&sid.0.to_le_bytes());
    buf.extend_from_slice(&f.seq.0.to_le_bytes());
    for v in [f.t, f.force, f.torque] {
        buf.extend_from_slice(&v.to_le_bytes());
    }
    let o = f.output.as_ref();
    let reply = o.and_then(|o| o.reply_json.as_deref());
    let flags = [
        (f.x.is_some(), X),
        (f.y.is_some(), Y),
        (f.vx.is_some(), VX),
        (f.vy.is_some(), VY),
        (o.is_some(), OUTPUT),
        (reply.is_some(), REPLY),
        (end, END),
    ]
    .iter()
    .filter(|(on, _)| *on)
    .fold(0, |a, (_, bit)| a | bit);
    buf.push(flags);
    for v in [f.x, f.y, f.vx, f.vy].into_iter().flatten() {
        buf.extend_from_slice(&v.to_le_bytes());
    }
    if let Some(o) = o {
        for v in o.state.iter().chain([&o.nis]) {
            buf.extend_from_slice(&v.to_le_bytes());
        }
        // Health is one of a few short words; a longer one is cut (not expected).
        let health = &o.health.as_bytes()[..o.health.len().min(u16::MAX as usize)];
        buf.extend_from_slice(&(health.len() as u16).to_le_bytes());
        buf.extend_from_slice(health);
        if let Some(reply) = reply {
            buf.extend_from_slice(&(reply.len() as u32).to_le_bytes());
            buf.extend_from_slice(reply.as_bytes());
        }
    }
    let payload = start + 8;
    let len = (buf.len() - payload) as u32;
    let crc = crc32(&buf[payload..]);
    buf[start..start + 4].copy_from_slice(&len.to_le_bytes());
    buf[start + 4..payload].copy_from_slice(&crc.to_le_bytes());
}

struct Reader<'a>(&'a [u8]);

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Option<&[u8]> {
        let (head, rest) = self.0.split_at_checked(n)?;
        self.0 = rest;
        Some(head)
    }
    fn u64(&mut self) -> Option<u64> {
        Some(u64::from_le_bytes(self.take(8)?.try_into().ok()?))
    }
    fn f64(&mut self) -> Option<f64> {
        self.u64().map(f64::from_bits)
    }
    fn text(&mut self, n: usize) -> Option<String> {
        String::from_utf8(self.take(n)?.to_vec()).ok()
    }
    fn record(&mut self) -> Option<Decoded> {
        let sid = RowId(self.u64()? as i64);
        let seq = Seq(self.u64()?);
        let (t, force, torque) = (self.f64()?, self.f64()?, self.f64()?);
        let flags = self.take(1)?[0];
        let mut opt = |bit: u8| {
            (flags & bit != 0)
                .then(|| self.f64())
                .map_or(Some(None), |v| v.map(Some))
        };
        let (x, y, vx, vy) = (opt(X)?, opt(Y)?, opt(VX)?, opt(VY)?);
        let output = if flags & OUTPUT != 0 {
            let mut state = [0.0; 6];
            for s in &mut state {
                *s = self.f64()?;
            }
            let nis = self.f64()?;
            let n = u16::from_le_bytes(self.take(2)?.try_into().ok()?) as usize;
            let health = self.text(n)?;
            let reply_json = if flags & REPLY != 0 {
                let n = u32::from_le_bytes(self.take(4)?.try_into().ok()?) as usize;
                Some(self.text(n)?)
            } else {
                None
            };
            Some(FrameOutput {
                state,
                nis,
                health,
                reply_json,
            })
        } else {
            None
        };
        let f = FrameRecord {
            seq,
            t,
            force,
            torque,
            x,
            y,
            vx,
            vy,
            output,
        };
        Some((sid, f, flags & END != 0))
    }
}

/// CRC-32 (IEEE 802.3, reflected, as zlib's `crc32`). `crc32fast` (SIMD carry-less multiply
/// where the CPU has it): the byte-at-a-time table took ≈ 0.4 µs of every 280-byte record on the
/// append path; the table version stays in the tests as the reference.
fn crc32(data: &[u8]) -> u32 {
    crc32fast::hash(data)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(seq: u64, output: bool, reply: bool) -> FrameRecord {
        FrameRecord {
            seq: Seq(seq),
            t: seq as f64 / 30.0,
            force: 3.4e-9,
            torque: -9.4e-13,
            x: Some(1e-3),
            y: seq.is_multiple_of(2).then_some(2e-3),
            vx: None,
            vy: Some(-0.0),
            output: output.then(|| FrameOutput {
                state: [1.0, f64::NAN, 3.0, f64::MIN_POSITIVE, -5.0, 6.0],
                nis: f64::INFINITY,
                health: "degraded".into(),
                reply_json: reply.then(|| r#"{"a":"é"}"#.into()),
            }),
        }
    }

    fn same(a: &FrameRecord, b: &FrameRecord) -> bool {
        // Bitwise, so that NaN and -0.0 count.
        let bits = |f: &FrameRecord| {
            let mut v = Vec::new();
            encode(&mut v, RowId(0), f);
            v
        };
        bits(a) == bits(b)
    }

    fn any_f64() -> impl proptest::strategy::Strategy<Value = f64> {
        proptest::num::f64::ANY
    }

    fn any_frame() -> impl proptest::strategy::Strategy<Value = FrameRecord> {
        use proptest::prelude::*;
        let output = (
            proptest::array::uniform6(any_f64()),
            any_f64(),
            "[a-z]{0,12}",
            proptest::option::of(".{0,80}"),
        )
            .prop_map(|(state, nis, health, reply_json)| FrameOutput {
                state,
                nis,
                health,
                reply_json,
            });
        (
            any::<u64>(),
            (any_f64(), any_f64(), any_f64()),
            proptest::array::uniform4(proptest::option::of(any_f64())),
            proptest::option::of(output),
        )
            .prop_map(
                |(seq, (t, force, torque), [x, y, vx, vy], output)| FrameRecord {
                    seq: Seq(seq),
                    t,
                    force,
                    torque,
                    x,
                    y,
                    vx,
                    vy,
                    output,
                },
            )
    }

    proptest::proptest! {
        /// Any frames round-trip bit for bit, and any cut of the byte stream decodes to the
        /// whole records before the cut and nothing else.
        #[test]
        fn any_records_round_trip_and_any_cut_keeps_the_whole_ones(
            frames in proptest::collection::vec((proptest::num::i64::ANY, any_frame()), 1..6),
            cut in 0.0..1.0f64,
        ) {
            let mut buf = Vec::new();
            let mut ends = Vec::new();
            for (sid, f) in &frames {
                encode(&mut buf, RowId(*sid), f);
                ends.push(buf.len());
            }
            let (back, torn) = decode_all(&buf);
            proptest::prop_assert_eq!(torn, 0);
            proptest::prop_assert_eq!(back.len(), frames.len());
            for ((sid, f), (osid, orig)) in back.iter().zip(&frames) {
                proptest::prop_assert_eq!(*sid, RowId(*osid));
                proptest::prop_assert!(same(f, orig));
            }
            let at = (cut * buf.len() as f64) as usize;
            let whole = ends.iter().filter(|&&e| e <= at).count();
            let (back, torn) = decode_all(&buf[..at]);
            proptest::prop_assert_eq!(back.len(), whole);
            proptest::prop_assert_eq!(torn, at - ends.get(whole.wrapping_sub(1)).copied().unwrap_or(0));
        }
    }

    proptest::proptest! {
        /// Any records of one session cut into chunks of at most `max`: the chunks are the
        /// records in order, each says its first and last seq and last t right, and decodes
        /// back (as that session's only) to exactly its frames.
        #[test]
        fn chunks_cover_the_records_and_describe_them(
            frames in proptest::collection::vec(any_frame(), 1..12),
            max in 1usize..5,
        ) {
            let mut buf = Vec::new();
            for f in &frames {
                encode(&mut buf, RowId(9), f);
            }
            let chunks = chunks(&buf, max).unwrap();
            let total: usize = chunks.iter().map(|c| c.records.len()).sum();
            proptest::prop_assert_eq!(total, buf.len());
            let mut at = 0;
            for c in &chunks {
                let mut back = Vec::new();
                proptest::prop_assert!(decode_chunk(c.records, RowId(9), &mut back).is_some());
                proptest::prop_assert!(decode_chunk(c.records, RowId(8), &mut Vec::new()).is_none());
                proptest::prop_assert!(!back.is_empty() && back.len() <= max);
                let mine = &frames[at..at + back.len()];
                proptest::prop_assert!(back.iter().zip(mine).all(|(a, b)| same(a, b)));
                proptest::prop_assert_eq!(c.first_seq, mine[0].seq);
                proptest::prop_assert_eq!(c.last_seq, mine[mine.len() - 1].seq);
                proptest::prop_assert_eq!(c.last_t.to_bits(), mine[mine.len() - 1].t.to_bits());
                at += back.len();
            }
            proptest::prop_assert_eq!(at, frames.len());
        }
    }

    /// The reference CRC-32: the textbook byte-at-a-time table.
    fn crc32_table(data: &[u8]) -> u32 {
        const TABLE: [u32; 256] = {
            let mut t = [0u32; 256];
            let mut i = 0;
            while i < 256 {
                let mut c = i as u32;
                let mut k = 0;
                while k < 8 {
                    c = if c & 1 != 0 {
                        0xEDB8_8320 ^ (c >> 1)
                    } else {
                        c >> 1
                    };
                    k += 1;
                }
                t[i] = c;
                i += 1;
            }
            t
        };
        !data.iter().fold(!0u32, |c, &b| {
            TABLE[((c ^ u32::from(b)) & 0xFF) as usize] ^ (c >> 8)
        })
    }

    #[test]
    fn the_marker_is_as_long_as_a_segment_expects() {
        assert_eq!(marker().len() as u64, MARKER_LEN);
        let (records, torn) = decode_marked(&marker());
        assert_eq!((records.len(), torn), (1, 0));
        assert!(records[0].0 == MARKER_SID && records[0].2);
    }

    proptest::proptest! {
        /// A segment cut anywhere (a `kill -9` inside a `write(2)`) yields exactly the frames of
        /// the append calls written whole before the cut: never part of a call.
        #[test]
        fn a_cut_segment_keeps_only_whole_append_calls(
            calls in proptest::collection::vec(proptest::collection::vec(any_frame(), 1..5), 1..6),
            cut in 0.0..1.0f64,
        ) {
            let mut buf = marker();
            let mut ends = Vec::new();
            for (k, frames) in calls.iter().enumerate() {
                encode_batch(&mut buf, RowId(k as i64 + 1), frames);
                ends.push(buf.len());
            }
            let at = MARKER_LEN as usize + (cut * (buf.len() - MARKER_LEN as usize) as f64) as usize;
            let (kept, _, _) = segment_frames(&buf[..at]);
            let whole = ends.iter().filter(|&&e| e <= at).count();
            let expected: Vec<(i64, &FrameRecord)> = calls[..whole]
                .iter()
                .enumerate()
                .flat_map(|(k, frames)| frames.iter().map(move |f| (k as i64 + 1, f)))
                .collect();
            proptest::prop_assert_eq!(kept.len(), expected.len());
            for ((sid, f), (esid, ef)) in kept.iter().zip(&expected) {
                proptest::prop_assert_eq!(*sid, RowId(*esid));
                proptest::prop_assert!(same(f, ef));
            }
            let (all, unfinished, _) = segment_frames(&buf);
            proptest::prop_assert_eq!((all.len(), unfinished), (calls.iter().map(Vec::len).sum(), 0));
        }
    }

    #[test]
    fn a_segment_without_the_marker_keeps_every_whole_record() {
        // As the build before END records wrote them: each record alone.
        let mut buf = Vec::new();
        for seq in 0..3 {
            encode(&mut buf, RowId(4), &frame(seq, true, true));
        }
        let (kept, unfinished, torn) = segment_frames(&buf[..buf.len() - 5]);
        assert_eq!((kept.len(), unfinished), (2, 0));
        assert!(torn > 0);
        // With the marker, the same unmarked records are one unfinished call.
        let mut marked = marker();
        marked.extend_from_slice(&buf);
        let (kept, unfinished, _) = segment_frames(&marked);
        assert_eq!((kept.len(), unfinished), (0, 3));
    }

    #[test]
    fn crc32_matches_the_standard_check_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(b""), 0);
        assert_eq!(crc32_table(b"123456789"), 0xCBF4_3926);
    }

    proptest::proptest! {
        /// The fast CRC is the textbook one on any bytes (any length: the SIMD path works in
        /// 64-byte blocks and finishes byte by byte).
        #[test]
        fn crc32_agrees_with_the_table_version(data in proptest::collection::vec(proptest::num::u8::ANY, 0..600)) {
            proptest::prop_assert_eq!(crc32(&data), crc32_table(&data));
        }
    }

    #[test]
    fn records_round_trip_bit_for_bit() {
        let frames = [
            frame(0, true, true),
            frame(1, true, false),
            frame(2, false, false),
        ];
        let mut buf = Vec::new();
        for (k, f) in frames.iter().enumerate() {
            encode(&mut buf, RowId(7 + k as i64), f);
        }
        let (back, torn) = decode_all(&buf);
        assert_eq!(torn, 0);
        assert_eq!(back.len(), 3);
        for (k, ((sid, f), orig)) in back.iter().zip(&frames).enumerate() {
            assert_eq!(*sid, RowId(7 + k as i64));
            assert!(same(f, orig), "{f:?} != {orig:?}");
        }
        assert!(back[0].1.output.as_ref().unwrap().state[1].is_nan());
    }

    #[test]
    fn a_torn_or_corrupt_tail_ends_the_segment() {
        let mut buf = Vec::new();
        encode(&mut buf, RowId(1), &frame(0, true, true));
        let whole = buf.len();
        encode(&mut buf, RowId(1), &frame(1, true, true));
        for cut in [whole + 3, whole + 8, buf.len() - 1] {
            let (back, torn) = decode_all(&buf[..cut]);
            assert_eq!((back.len(), torn), (1, cut - whole), "cut at {cut}");
        }
        let mut flipped = buf.clone();
        *flipped.last_mut().unwrap() ^= 1;
        let (back, torn) = decode_all(&flipped);
        assert_eq!((back.len(), torn), (1, buf.len() - whole));
    }
}
