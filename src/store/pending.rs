//! Frames durable in the frame log (`log.rs`) and not yet in SQLite, by session, and the
//! flushes that move them there.
//!
//! A session's frames are flushed together, as one row of `frame_chunks` holding their records
//! as logged, once it has [`StoreOptions::flush_frames`] of them, when the log
//! segment they are in is retired, when the writer is idle, before a read of the session (reads
//! see every acknowledged frame), and at shutdown. A flush round is one transaction of at most
//! [`ROUND_FRAMES`] frames, so a group commit queued behind it waits about a millisecond.
//!
//! [`StoreOptions::flush_frames`]: super::StoreOptions::flush_frames

use std::collections::{BTreeMap, HashMap, VecDeque};

use rusqlite::{Connection, TransactionBehavior};

use super::front::Run;
use super::types::RowId;
use super::{StoreError, query};
use crate::ids::Seq;

/// Frames at most in one flush transaction.
pub(super) const ROUND_FRAMES: usize = 512;

/// The pending frames of one session.
struct SessionFrames {
    /// Their frame-log records, back to back in seq order (stored as they are).
    records: Vec<u8>,
    /// (log segment, frames in it), in log order.
    segments: Vec<(u64, usize)>,
    frames: usize,
    next_seq: Seq,
    last_t: f64,
}

/// The writer's pending frames.
pub(super) struct PendingFrames {
    /// Per session row id: its pending frames.
    by_sid: HashMap<RowId, SessionFrames>,
    /// Sessions due for a flush (may repeat, or name a session flushed meanwhile).
    due: VecDeque<RowId>,
    /// PendingFrames frames per log segment.
    per_segment: BTreeMap<u64, usize>,
    total: usize,
    threshold: usize,
    /// Emptied entries kept for their capacity: a session's records grow to about
    /// `threshold` records between flushes, and growing a fresh buffer there by doubling cost
    /// more than the rest of taking the frames in (and it is done under the front's lock).
    spare: Vec<SessionFrames>,
}

/// Emptied [`SessionFrames`] kept at most (each holds about `threshold` records' bytes).
const SPARE: usize = 256;

impl PendingFrames {
    pub(super) fn new(threshold: usize) -> Self {
        PendingFrames {
            by_sid: HashMap::new(),
            due: VecDeque::new(),
            per_segment: BTreeMap::new(),
            total: 0,
            threshold: threshold.max(1),
            spare: Vec::new(),
        }
    }

    /// Frames pending in all.
    pub(super) fn len(&self) -> usize {
        self.total
    }

    /// Whether a flush is due (some session reached the threshold or sits in a retired
    /// segment).
    pub(super) fn has_due(&self) -> bool {
        !self.due.is_empty()
    }

    /// The next seq of session `sid` if it has pending frames.
    pub(super) fn next_seq(&self, sid: RowId) -> Option<Seq> {
        self.last(sid).map(|(next, _)| next)
    }

    /// (Seq after the last, time of the last) of session `sid`'s pending frames, if any.
    pub(super) fn last(&self, sid: RowId) -> Option<(Seq, f64)> {
        self.by_sid.get(&sid).map(|s| (s.next_seq, s.last_t))
    }

    /// Adds the frames of one append call just written to the log, with their records.
    pub(super) fn push(&mut self, run: &Run, records: &[u8]) {
        let (sid, segment, n) = (run.sid, run.segment, run.frames);
        if n == 0 {
            return;
        }
        let (spare, threshold) = (&mut self.spare, self.threshold);
        let s = self.by_sid.entry(sid).or_insert_with(|| {
            spare.pop().unwrap_or_else(|| SessionFrames {
                // Room for a flush's worth of records like these, and some.
                records: Vec::with_capacity(records.len() / n * (threshold + threshold / 4)),
                segments: Vec::with_capacity(2),
                frames: 0,
                next_seq: Seq::FIRST,
                last_t: 0.0,
            })
        });
        let before = s.frames;
        s.records.extend_from_slice(records);
        match s.segments.last_mut() {
            Some((seg, k)) if *seg == segment => *k += n,
            _ => s.segments.push((segment, n)),
        }
        s.frames += n;
        s.next_seq = run.next_seq;
        s.last_t = run.last_t;
        if before < self.threshold && s.frames >= self.threshold {
            self.due.push_back(sid);
        }
        *self.per_segment.entry(segment).or_default() += n;
        self.total += n;
    }

    /// Forgets a deleted session's frames; returns retired segments left with none.
    pub(super) fn forget(&mut self, sid: RowId, active: u64) -> Vec<u64> {
        match self.by_sid.remove(&sid) {
            Some(s) => {
                let empty = self.release(&s, active);
                self.keep(s);
                empty
            }
            None => Vec::new(),
        }
    }

    /// Marks every session with frames in segments before the active one as due.
    pub(super) fn retire_before(&mut self, active: u64) {
        let due = self
            .by_sid
            .iter()
            .filter(|(_, s)| s.segments.first().is_some_and(|(seg, _)| *seg < active))
            .map(|(&sid, _)| sid);
        self.due.extend(due);
    }

    /// Flushes due sessions (`all`: any session) in one transaction of at most
    /// [`ROUND_FRAMES`] frames (a session is never split); returns the retired segments left
    /// empty, for the caller to delete. On an error nothing is removed: the frames stay
    /// pending (and durable in the log) for the next round.
    pub(super) fn flush_round(
        &mut self,
        conn: &mut Connection,
        all: bool,
        active: u64,
    ) -> Result<(Vec<u64>, usize), StoreError> {
        let mut picked = Vec::new();
        let mut frames = 0;
        if !all {
            while let Some(sid) = self.due.pop_front() {
                if let Some(s) = self.by_sid.get(&sid) {
                    frames += s.frames;
                    picked.push(sid);
                }
                if frames >= ROUND_FRAMES {
                    break;
                }
            }
        } else {
            for (&sid, s) in &self.by_sid {
                if frames >= ROUND_FRAMES {
                    break;
                }
                frames += s.frames;
                picked.push(sid);
            }
        }
        self.flush_sids(conn, &picked, active).map(|e| (e, frames))
    }

    /// Flushes session `sid` (before a read of it).
    pub(super) fn flush_session(
        &mut self,
        conn: &mut Connection,
        sid: RowId,
        active: u64,
    ) -> Result<Vec<u64>, StoreError> {
        self.flush_sids(conn, &[sid], active)
    }

    fn flush_sids(
        &mut self,
        conn: &mut Connection,
        sids: &[RowId],
        active: u64,
    ) -> Result<Vec<u64>, StoreError> {
        if sids.iter().all(|s| !self.by_sid.contains_key(s)) {
            return Ok(Vec::new());
        }
        let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
        for sid in sids {
            if let Some(s) = self.by_sid.get(sid) {
                query::insert_chunks(&tx, *sid, &s.records).inspect_err(|e| {
                    // The frames were validated and their seq checked before they were logged:
                    // only a database failure gets here. They stay pending.
                    tracing::error!(error = %e, sid = sid.0, frames = s.frames, "flushing logged frames failed");
                })?;
            }
        }
        tx.commit()?;
        let mut empty = Vec::new();
        for sid in sids {
            if let Some(s) = self.by_sid.remove(sid) {
                empty.extend(self.release(&s, active));
                self.keep(s);
            }
        }
        Ok(empty)
    }

    fn release(&mut self, s: &SessionFrames, active: u64) -> Vec<u64> {
        let mut empty = Vec::new();
        for &(segment, k) in &s.segments {
            if let Some(n) = self.per_segment.get_mut(&segment) {
                *n -= k;
                if *n == 0 {
                    self.per_segment.remove(&segment);
                    if segment < active {
                        empty.push(segment);
                    }
                }
            }
        }
        self.total -= s.frames;
        empty
    }

    /// Keeps an emptied entry for reuse (unless enough are kept, or it grew unusually large).
    fn keep(&mut self, mut s: SessionFrames) {
        if self.spare.len() < SPARE && s.records.capacity() <= 1 << 20 {
            s.records.clear();
            s.segments.clear();
            s.frames = 0;
            self.spare.push(s);
        }
    }

    /// Whether log segment `segment` still holds pending frames.
    pub(super) fn holds(&self, segment: u64) -> bool {
        self.per_segment.contains_key(&segment)
    }
}
