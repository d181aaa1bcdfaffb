//! The append front: frame appends written to the frame log by the caller's own thread.
//!
//! Handing every frame to the writer thread and waiting for its acknowledgement cost two
//! thread wake-ups per frame (the writer's, then the caller's task woken from outside its
//! runtime): at 1000 sessions × 30 Hz that hop, not SQLite, was most of what the store added
//! to a frame. With `synchronous = normal` an append to a session the writer has vouched for
//! (its row id and next seq are in [`Front::open`]) is instead validated, encoded and written
//! to the log here, under one short lock, and acknowledged at once; the writer takes the
//! logged frames from the inbox in bulk (nudged every [`NUDGE_FRAMES`] frames, or on its own
//! idle timer) and moves them into SQLite as before. Once [`INBOX_CAP`] frames wait for the
//! writer, appends are queued to it again (back-pressure).
//!
//! Order. The store's per-session order is the order of the calls (the session layer makes
//! them under the session's lock). A write queued to the writer for session `id` bumps
//! `inflight[id]`, and the writer lowers it once that write is done; while any write of `id`
//! is queued its appends are queued too, so the two paths never overtake each other. Other
//! sessions' frames may go first, as they could before.
//!
//! The write runs on the caller's thread, in the service a tokio worker: one `write(2)` of
//! ≈ 200 bytes into the page cache (a few µs), under a lock the writer holds only to take the
//! inbox and while it applies its (rare) queued writes, never during a flush. Should the kernel
//! throttle writers on a slow disk, that worker waits too, as every frame waited for the
//! writer thread before.
//!
//! With `synchronous = full` every append is queued: the writer's group commit shares one
//! `fdatasync` among the group, which a caller cannot do alone.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};

use super::log::{self as frame_log, FrameLog};
use super::types::{OpenSession, RowId};
use super::writer::check_seq;
use super::{Counters, FrameRecord, StoreError};
use crate::ids::Seq;

/// Inbox size (frames) at which an appender wakes the writer.
pub(super) const NUDGE_FRAMES: usize = 256;

/// Inbox size (frames) beyond which appends are queued to the writer again: when it falls
/// behind (a slow disk, a long flush), appenders wait for it as they did before, instead of
/// growing the log and the pending set without bound.
pub(super) const INBOX_CAP: usize = 1024;

/// Per session id: what the writer knows of an open session.
pub(super) type Cache = HashMap<String, OpenSession>;

/// Frames logged by callers and not yet taken by the writer: their records as written to the
/// log (the writer stores them as they are), one [`Run`] per append call.
#[derive(Default)]
pub(super) struct Inbox {
    /// The records, back to back.
    pub(super) bytes: Vec<u8>,
    pub(super) runs: Vec<Run>,
}

/// One logged append call in an [`Inbox`].
pub(super) struct Run {
    /// Session row id.
    pub(super) sid: RowId,
    /// Log segment written to (set by [`Inbox::written`]).
    pub(super) segment: u64,
    /// End of its records in [`Inbox::bytes`] (they start where the previous run ends).
    pub(super) end: usize,
    pub(super) frames: usize,
    /// Seq after its last frame.
    pub(super) next_seq: Seq,
    /// Time of its last frame.
    pub(super) last_t: f64,
}

impl Inbox {
    /// Encodes one append call of session row `sid` at the end: `frames` continue it at seq
    /// `next` (checked by the caller). Nothing for no frames.
    pub(super) fn add(&mut self, sid: RowId, next: Seq, frames: &[FrameRecord]) {
        let Some(last) = frames.last() else {
            return;
        };
        frame_log::encode_batch(&mut self.bytes, sid, frames);
        self.runs.push(Run {
            sid,
            segment: 0,
            end: self.bytes.len(),
            frames: frames.len(),
            next_seq: next.after(frames.len() as u64),
            last_t: last.t,
        });
    }

    /// (Runs, bytes) so far: where [`Inbox::truncate`] goes back to.
    pub(super) fn mark(&self) -> (usize, usize) {
        (self.runs.len(), self.bytes.len())
    }

    /// Drops what was added since `mark` (its write failed).
    pub(super) fn truncate(&mut self, (runs, bytes): (usize, usize)) {
        self.runs.truncate(runs);
        self.bytes.truncate(bytes);
    }

    /// The bytes added since `mark`.
    pub(super) fn since(&self, (_, bytes): (usize, usize)) -> &[u8] {
        &self.bytes[bytes..]
    }

    /// Records that the runs added since `mark` are in log segment `segment`.
    pub(super) fn written(&mut self, (runs, _): (usize, usize), segment: u64) {
        for run in &mut self.runs[runs..] {
            run.segment = segment;
        }
    }

    /// Hands every run to `f` with its records, and empties the inbox (keeping its capacity).
    pub(super) fn drain(&mut self, mut f: impl FnMut(&Run, &[u8])) {
        let mut start = 0;
        for run in &self.runs {
            f(run, &self.bytes[start..run.end]);
            start = run.end;
        }
        self.runs.clear();
        self.bytes.clear();
    }
}

/// What callers and the writer share, behind [`Shared`].
pub(super) struct Front {
    /// The frame log (its only owner: the writer appends through it too).
    pub(super) log: FrameLog,
    /// Open sessions whose row id and next seq are known: the writer inserts a session when it
    /// creates it or takes a queued append of it, and removes it on close, delete, or any
    /// failure that leaves the seq uncertain; a direct append advances its next seq.
    pub(super) open: Cache,
    /// Writes queued to the writer thread and not yet done, per session id.
    inflight: HashMap<String, u32>,
    inbox: Inbox,
    inbox_frames: usize,
    /// A nudge was sent and the inbox has not been taken since.
    nudged: bool,
    /// Appends may be written here (`synchronous = normal`, writer running).
    direct: bool,
}

/// The front as shared between the `Store` handle and the writer thread.
pub(super) type Shared = Arc<Mutex<Front>>;

/// What [`Front::append`] did.
pub(super) enum Appended {
    /// Logged (or refused) here; `nudge`: wake the writer.
    Done {
        result: Result<(), StoreError>,
        nudge: bool,
    },
    /// Not eligible: queue it to the writer (already counted in `inflight`).
    Queue,
}

impl Front {
    pub(super) fn new(log: FrameLog, direct: bool) -> Shared {
        Arc::new(Mutex::new(Front {
            log,
            open: Cache::new(),
            inflight: HashMap::new(),
            inbox: Inbox::default(),
            inbox_frames: 0,
            nudged: false,
            direct,
        }))
    }

    /// Locks the front (a panic elsewhere while holding it leaves nothing half-done that
    /// matters here: every field is updated after the fallible step).
    pub(super) fn lock(shared: &Shared) -> MutexGuard<'_, Front> {
        shared.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Appends `frames` of session `id` (validated by the caller) to the log if the session
    /// is eligible, else counts the write as queued for the caller to send. (By reference: the
    /// caller drops the frames after the lock is released.)
    pub(super) fn append(&mut self, id: &str, frames: &[FrameRecord], c: &Counters) -> Appended {
        let eligible =
            self.direct && self.inbox_frames < INBOX_CAP && !self.inflight.contains_key(id);
        let Some(entry) = self.open.get_mut(id).filter(|_| eligible) else {
            self.queued(id);
            return Appended::Queue;
        };
        let OpenSession { row, next } = *entry;
        // Encoded straight into the inbox: the writer stores the very bytes logged.
        let mark = self.inbox.mark();
        let result = check_seq(id, next, frames).and_then(|()| {
            self.inbox.add(row, next, frames);
            self.log.append(self.inbox.since(mark)).map_err(|e| {
                tracing::error!(error = %e, "frame log write failed");
                StoreError::Log(Arc::new(e))
            })
        });
        match &result {
            Ok(()) => {
                let n = frames.len();
                entry.next = next.after(n as u64);
                c.groups.fetch_add(1, Ordering::Relaxed);
                c.writes.fetch_add(1, Ordering::Relaxed);
                c.frames.fetch_add(n as u64, Ordering::Relaxed);
                self.inbox.written(mark, self.log.active());
                self.inbox_frames += n;
                self.rotate_if_full();
            }
            Err(_) => {
                self.inbox.truncate(mark);
                c.failed.fetch_add(1, Ordering::Relaxed);
            }
        }
        let nudge = !self.nudged && self.inbox_frames >= NUDGE_FRAMES;
        self.nudged |= nudge;
        Appended::Done { result, nudge }
    }

    /// Retires a full segment (the writer notices the new active segment when it takes the
    /// inbox: [`Front::take_inbox`]).
    pub(super) fn rotate_if_full(&mut self) {
        if self.log.is_full()
            && let Err(e) = self.log.rotate()
        {
            tracing::error!(error = %e, "cannot start a new frame-log segment");
        }
    }

    /// Counts a write of session `id` queued to the writer.
    pub(super) fn queued(&mut self, id: &str) {
        if !self.direct {
            return;
        }
        match self.inflight.get_mut(id) {
            Some(n) => *n += 1,
            None => {
                self.inflight.insert(id.to_string(), 1);
            }
        }
    }

    /// The writer has done a queued write of session `id`.
    pub(super) fn done(&mut self, id: &str) {
        if let Some(n) = self.inflight.get_mut(id) {
            *n -= 1;
            if *n == 0 {
                self.inflight.remove(id);
            }
        }
    }

    /// Moves the logged frames out (the writer's, into its pending set; `into` is empty) and
    /// returns the active segment as of now: every older one is retired.
    pub(super) fn take_inbox(&mut self, into: &mut Inbox) -> u64 {
        std::mem::swap(&mut self.inbox, into);
        self.inbox_frames = 0;
        self.nudged = false;
        self.log.active()
    }

    /// No more direct appends (the writer is stopping): queue everything, which then fails
    /// with [`StoreError::Closed`].
    pub(super) fn stop_direct(&mut self) {
        self.direct = false;
    }
}
