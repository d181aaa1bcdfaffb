//! Frames durable in the frame log (`log.rs`) and not yet in SQLite, by session, and the
//! flushes that move them there.
//!
//! A session's frames are flushed together once it has [`StoreOptions::flush_frames`] of them
//! (one index-leaf write for the batch instead of one per frame), when the log segment they
//! are in is retired, when the writer is idle, before a read of the session (reads see every
//! acknowledged frame), and at shutdown. A flush round is one transaction of at most
//! [`ROUND_FRAMES`] frames, so a group commit queued behind it waits about a millisecond.
//!
//! [`StoreOptions::flush_frames`]: super::StoreOptions::flush_frames

use std::collections::{BTreeMap, HashMap, VecDeque};

use rusqlite::{Connection, TransactionBehavior};

use super::{FrameRecord, StoreError, query};

/// Frames at most in one flush transaction.
pub(super) const ROUND_FRAMES: usize = 512;

/// The writer's pending frames.
pub(super) struct Pending {
    /// Per session row id: its pending frames in seq order, each with its log segment.
    by_sid: HashMap<i64, Vec<(u64, FrameRecord)>>,
    /// Sessions due for a flush (may repeat, or name a session flushed meanwhile).
    due: VecDeque<i64>,
    /// Pending frames per log segment.
    per_segment: BTreeMap<u64, usize>,
    total: usize,
    threshold: usize,
}

impl Pending {
    pub(super) fn new(threshold: usize) -> Self {
        Pending {
            by_sid: HashMap::new(),
            due: VecDeque::new(),
            per_segment: BTreeMap::new(),
            total: 0,
            threshold: threshold.max(1),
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
    pub(super) fn next_seq(&self, sid: i64) -> Option<u64> {
        self.last(sid).map(|f| f.seq + 1)
    }

    /// The last pending frame of session `sid` (its latest, in seq order).
    pub(super) fn last(&self, sid: i64) -> Option<&FrameRecord> {
        self.by_sid.get(&sid)?.last().map(|(_, f)| f)
    }

    /// Adds frames just written to log segment `segment`.
    pub(super) fn push(&mut self, sid: i64, segment: u64, frames: Vec<FrameRecord>) {
        let n = frames.len();
        let list = self.by_sid.entry(sid).or_default();
        let before = list.len();
        list.extend(frames.into_iter().map(|f| (segment, f)));
        if before < self.threshold && list.len() >= self.threshold {
            self.due.push_back(sid);
        }
        *self.per_segment.entry(segment).or_default() += n;
        self.total += n;
    }

    /// Forgets a deleted session's frames; returns retired segments left with none.
    pub(super) fn forget(&mut self, sid: i64, active: u64) -> Vec<u64> {
        match self.by_sid.remove(&sid) {
            Some(list) => self.release(&list, active),
            None => Vec::new(),
        }
    }

    /// Marks every session with frames in segments before the active one as due.
    pub(super) fn retire_before(&mut self, active: u64) {
        let due = self
            .by_sid
            .iter()
            .filter(|(_, list)| list.first().is_some_and(|(s, _)| *s < active))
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
                if let Some(list) = self.by_sid.get(&sid) {
                    frames += list.len();
                    picked.push(sid);
                }
                if frames >= ROUND_FRAMES {
                    break;
                }
            }
        } else {
            for (&sid, list) in &self.by_sid {
                if frames >= ROUND_FRAMES {
                    break;
                }
                frames += list.len();
                picked.push(sid);
            }
        }
        self.flush_sids(conn, &picked, active).map(|e| (e, frames))
    }

    /// Flushes session `sid` (before a read of it).
    pub(super) fn flush_session(
        &mut self,
        conn: &mut Connection,
        sid: i64,
        active: u64,
    ) -> Result<Vec<u64>, StoreError> {
        self.flush_sids(conn, &[sid], active)
    }

    fn flush_sids(
        &mut self,
        conn: &mut Connection,
        sids: &[i64],
        active: u64,
    ) -> Result<Vec<u64>, StoreError> {
        if sids.iter().all(|s| !self.by_sid.contains_key(s)) {
            return Ok(Vec::new());
        }
        let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
        for sid in sids {
            for (_, f) in self.by_sid.get(sid).into_iter().flatten() {
                query::insert_frame(&tx, *sid, f).inspect_err(|e| {
                    // The frame was validated and its seq checked before it was logged:
                    // only a database failure gets here. It stays pending.
                    tracing::error!(error = %e, sid, seq = f.seq, "flushing a logged frame failed");
                })?;
            }
        }
        tx.commit()?;
        let mut empty = Vec::new();
        for sid in sids {
            if let Some(list) = self.by_sid.remove(sid) {
                empty.extend(self.release(&list, active));
            }
        }
        Ok(empty)
    }

    fn release(&mut self, list: &[(u64, FrameRecord)], active: u64) -> Vec<u64> {
        let mut empty = Vec::new();
        for (segment, _) in list {
            if let Some(n) = self.per_segment.get_mut(segment) {
                *n -= 1;
                if *n == 0 {
                    self.per_segment.remove(segment);
                    if *segment < active {
                        empty.push(*segment);
                    }
                }
            }
        }
        self.total -= list.len();
        empty
    }

    /// Whether log segment `segment` still holds pending frames.
    pub(super) fn holds(&self, segment: u64) -> bool {
        self.per_segment.contains_key(&segment)
    }
}
