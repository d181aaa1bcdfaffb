//! The writer thread: group commit of everything queued and the acknowledgement handed back
//! to the caller. Queued frame appends go to the frame log (`log.rs`: one write for the
//! group's frames), every other write into one SQLite transaction with a savepoint per write
//! call. Between groups, and whenever appenders nudge it or its idle timer fires, the writer
//! takes the frames logged directly (`front.rs`) and flushes logged frames into SQLite
//! (`pending.rs`).

use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender};
use std::sync::{Arc, MutexGuard};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use rusqlite::{Connection, Transaction, TransactionBehavior};
use tokio::sync::oneshot;

use super::checkpoint::{self, Checkpointer, WalState};
use super::front::{Cache, Front, Inbox, Shared};
use super::log::Segments;
use super::pending::PendingFrames;
use super::types::{KnownSession, OpenSession, RowId};
use super::{Counters, EventRecord, FrameRecord, SessionRow, StoreError, query};
use crate::ids::Seq;

/// Completes one write's acknowledgement.
pub(super) type Done = oneshot::Sender<Result<(), StoreError>>;

/// A read run on the writer's connection (in-memory stores only), with the outcome of the
/// flush before it.
pub(super) type ReadFn = Box<dyn FnOnce(&Connection, Result<(), StoreError>) + Send>;

/// One write call.
pub(super) enum Write {
    Create {
        id: String,
        config_json: String,
        created_at_ms: i64,
    },
    Append {
        id: String,
        frames: Vec<FrameRecord>,
    },
    Delete {
        id: String,
    },
    Event {
        id: String,
        event: EventRecord,
    },
    Close {
        id: String,
        at_ms: i64,
    },
}

/// What the writer thread receives.
pub(super) enum Op {
    Write(Write, Done),
    /// In-memory stores: flush every logged frame, then run the read.
    Read(ReadFn),
    /// Flush the logged frames of one session (or of all) into SQLite before a read.
    Flush(Option<String>, SyncSender<Result<(), StoreError>>),
    /// Frames wait in the front's inbox: take them.
    Nudge,
    /// List every session, counting the frames still only in the log (nothing is flushed).
    List(SyncSender<Result<Vec<SessionRow>, StoreError>>),
    /// Stop at once, flushing nothing, as a killed process would (tests of recovery).
    #[cfg(test)]
    Crash,
}

/// Stops a writer thread: drops the queue's sender (the writer commits what is queued and
/// returns) and joins the thread. Idempotent.
pub(super) fn stop<T>(
    tx: &mut Option<SyncSender<T>>,
    thread: &mut Option<std::thread::JoinHandle<()>>,
) -> Result<(), StoreError> {
    drop(tx.take());
    match thread.take() {
        Some(t) => t.join().map_err(|_| StoreError::Closed),
        None => Ok(()),
    }
}

/// The acknowledgement of one write: resolves `Ok(())` once the write is committed, or with
/// the reason it is not stored. `.await` it in async code; [`Ack::wait`] blocks.
#[derive(Debug)]
#[must_use = "a write is acknowledged only when its Ack resolves Ok"]
pub struct Ack(AckState);

#[derive(Debug)]
enum AckState {
    /// Decided already (a direct append, a refusal): no channel, no allocation.
    Ready(Option<Result<(), StoreError>>),
    /// Waiting for the writer thread.
    Queued(oneshot::Receiver<Result<(), StoreError>>),
}

impl Ack {
    pub(super) fn pair() -> (Done, Ack) {
        let (tx, rx) = oneshot::channel();
        (tx, Ack(AckState::Queued(rx)))
    }

    pub(super) fn ready(result: Result<(), StoreError>) -> Ack {
        Ack(AckState::Ready(Some(result)))
    }

    /// Whether the outcome is known without the writer thread (a direct append).
    #[cfg(test)]
    pub(super) fn is_ready(&self) -> bool {
        matches!(self.0, AckState::Ready(_))
    }

    /// Blocks until the write is committed or failed. Not from inside an async runtime's
    /// worker (that panics, as `tokio`'s `blocking_recv` does): `.await` the `Ack` there.
    pub fn wait(self) -> Result<(), StoreError> {
        match self.0 {
            AckState::Ready(r) => r.unwrap_or(Err(StoreError::Closed)),
            AckState::Queued(rx) => rx.blocking_recv().unwrap_or(Err(StoreError::Closed)),
        }
    }
}

impl Future for Ack {
    type Output = Result<(), StoreError>;
    fn poll(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        match &mut self.0 {
            AckState::Ready(r) => Poll::Ready(r.take().unwrap_or(Err(StoreError::Closed))),
            AckState::Queued(rx) => Pin::new(rx)
                .poll(cx)
                .map(|r| r.unwrap_or(Err(StoreError::Closed))),
        }
    }
}

/// What the writer thread owns.
pub(super) struct Writer {
    pub(super) conn: Connection,
    /// The frame log, the open-session cache and the inbox of directly logged frames.
    pub(super) front: Shared,
    pub(super) pending: PendingFrames,
    pub(super) max_frames: usize,
    /// With frames pending, how long the queue must stay empty before they are all flushed.
    pub(super) idle: Duration,
    /// After a failed flush, no background flush before this (reads still try).
    pub(super) retry_at: Option<Instant>,
    pub(super) wal: Option<(Checkpointer, Arc<WalState>)>,
    /// The active log segment as of the last look at the front.
    pub(super) seen: u64,
    /// The inbox taken from the front (kept for its capacity).
    pub(super) inbox: Inbox,
    /// The log's segment files, deleted once retired and flushed.
    pub(super) segments: Segments,
}

/// The writer loop: returns when every `Store` handle is gone and the queue is drained.
pub(super) fn run(mut w: Writer, rx: Receiver<Op>, c: &Counters) {
    let front = w.front.clone();
    let mut carry = None;
    let mut group = Vec::new();
    // The queued appends of a group, as logged (kept for its capacity).
    let mut logged = Inbox::default();
    loop {
        // Frames may be logged directly at any time: wake up now and then to take them.
        let next = match carry.take() {
            Some(op) => Some(op),
            None => match rx.recv_timeout(w.idle) {
                Ok(op) => Some(op),
                Err(RecvTimeoutError::Timeout) => {
                    w.collect();
                    w.flush_idle(&rx, &mut carry, c);
                    continue;
                }
                Err(RecvTimeoutError::Disconnected) => None,
            },
        };
        let Some(first) = next else {
            break;
        };
        let (first, done) = match first {
            Op::Nudge => {
                w.collect();
                w.after_group(c);
                continue;
            }
            Op::List(reply) => {
                w.collect();
                let _ = reply.send(w.list());
                continue;
            }
            Op::Read(f) => {
                w.collect();
                let flushed = w.flush_all(c);
                f(&w.conn, flushed);
                continue;
            }
            Op::Flush(scope, reply) => {
                let r = match scope {
                    Some(id) => {
                        let sid = w.take(&front).open.get(&id).map(|e| e.row);
                        w.flush_id(sid, &id, c)
                    }
                    None => {
                        w.collect();
                        w.flush_all(c)
                    }
                };
                let _ = reply.send(r);
                continue;
            }
            Op::Write(first, done) => (first, done),
            #[cfg(test)]
            Op::Crash => {
                Front::lock(&front).stop_direct();
                if let Some((ckpt, _)) = w.wal.take() {
                    ckpt.stop();
                }
                return;
            }
        };
        let mut frames = first.frames();
        group.push((first, done));
        while frames < w.max_frames {
            match rx.try_recv() {
                Ok(Op::Write(next, done)) => {
                    frames += next.frames();
                    group.push((next, done));
                }
                Ok(Op::Nudge) => {}
                Ok(other) => {
                    carry = Some(other);
                    break;
                }
                Err(_) => break,
            }
        }
        // Runs of appends go to the log, runs of other writes to SQLite, in order; no direct
        // append interleaves (the front stays locked).
        let mut f = w.take(&front);
        while !group.is_empty() {
            let appends = matches!(group[0].0, Write::Append { .. });
            let end = group
                .iter()
                .position(|(x, _)| matches!(x, Write::Append { .. }) != appends)
                .unwrap_or(group.len());
            let mut run: Vec<_> = group.drain(..end).collect();
            if appends {
                w.append_run(&mut f, &mut run, &mut logged, c);
            } else {
                let deleted = commit_group(&mut w.conn, &mut f, &mut run, &w.pending, c);
                for sid in deleted {
                    let empty = w.pending.forget(sid, w.seen);
                    w.segments.remove(&empty);
                }
            }
        }
        drop(f);
        w.after_group(c);
    }
    Front::lock(&front).stop_direct();
    w.collect();
    let _ = w.flush_all(c);
    if let Some((ckpt, _)) = w.wal.take() {
        ckpt.stop();
    }
    let _ = w
        .conn
        .query_row("PRAGMA wal_checkpoint(TRUNCATE)", [], |_| Ok(()));
    if w.pending.len() == 0 {
        Front::lock(&front).log.remove_active();
    }
}

impl Writer {
    /// Locks the front and takes its inbox into the pending set (so that everything logged
    /// so far is pending), noticing retired segments; the caller keeps the lock.
    fn take<'a>(&mut self, front: &'a Shared) -> MutexGuard<'a, Front> {
        let mut f = Front::lock(front);
        let active = f.take_inbox(&mut self.inbox);
        self.absorb(active);
        f
    }

    /// Takes the front's inbox into the pending set, holding the lock only for the swap: the
    /// records are moved, and retired segments deleted, after it is released.
    fn collect(&mut self) {
        let active = Front::lock(&self.front).take_inbox(&mut self.inbox);
        self.absorb(active);
    }

    /// Moves the taken inbox into the pending set; `active`: the front's active segment when
    /// it was taken (every older one is retired, and deleted here once nothing in it is pending).
    fn absorb(&mut self, active: u64) {
        let pending = &mut self.pending;
        self.inbox.drain(|run, records| pending.push(run, records));
        if active != self.seen {
            let free: Vec<u64> = (self.seen..active)
                .filter(|&s| !self.pending.holds(s))
                .collect();
            self.segments.remove(&free);
            self.pending.retire_before(active);
            self.seen = active;
        }
    }

    /// Every session as stored, with the frames still pending counted in (the pending set is
    /// exactly what is logged and not in SQLite: the caller took the inbox).
    fn list(&self) -> Result<Vec<SessionRow>, StoreError> {
        let rows = query::sessions_by_sid(&self.conn, None)?;
        Ok(rows
            .into_iter()
            .map(|(sid, mut row)| {
                if let Some((next, t)) = self.pending.last(sid) {
                    row.frames = next.get();
                    row.last_t = Some(t);
                }
                row
            })
            .collect())
    }

    /// Validates a run of queued appends, writes their frames to the log in one write and
    /// acknowledges them.
    fn append_run(
        &mut self,
        f: &mut Front,
        run: &mut Vec<(Write, Done)>,
        logged: &mut Inbox,
        c: &Counters,
    ) {
        let all = logged.mark();
        let mut accepted = Vec::with_capacity(run.len());
        for (write, done) in run.drain(..) {
            let Write::Append { id, frames } = write else {
                unreachable!("a run of appends")
            };
            f.done(&id);
            match check_append(&self.conn, &f.open, &self.pending, &id, &frames) {
                Ok(open) => {
                    logged.add(open.row, open.next, &frames);
                    let next = open.next.after(frames.len() as u64);
                    f.open.insert(id, OpenSession { next, ..open });
                    accepted.push((done, frames.len()));
                }
                Err(e) => {
                    c.failed.fetch_add(1, Ordering::Relaxed);
                    let _ = done.send(Err(e));
                }
            }
        }
        if accepted.is_empty() {
            return;
        }
        match f.log.append(logged.since(all)) {
            Ok(()) => {
                c.groups.fetch_add(1, Ordering::Relaxed);
                logged.written(all, f.log.active());
                let pending = &mut self.pending;
                logged.drain(|run, records| pending.push(run, records));
                for (done, frames) in accepted {
                    c.writes.fetch_add(1, Ordering::Relaxed);
                    c.frames.fetch_add(frames as u64, Ordering::Relaxed);
                    let _ = done.send(Ok(()));
                }
            }
            Err(e) => {
                logged.truncate(all);
                // The cache counted these frames; it is rebuilt from the database and the
                // pending frames.
                f.open.clear();
                tracing::error!(error = %e, writes = accepted.len(), "frame log write failed");
                let e = Arc::new(e);
                for (done, ..) in accepted {
                    c.failed.fetch_add(1, Ordering::Relaxed);
                    let _ = done.send(Err(StoreError::Log(e.clone())));
                }
            }
        }
        f.rotate_if_full();
    }

    /// Between groups: take the inbox, run one flush round if one is due, keep the WAL short.
    fn after_group(&mut self, c: &Counters) {
        self.collect();
        if self.pending.has_due() && self.may_flush() {
            let _ = self.round(false, c);
        }
        self.clear_log_if_flushed();
        c.pending
            .store(self.pending.len() as u64, Ordering::Relaxed);
        if let Some((ckpt, state)) = &self.wal {
            checkpoint::catch_up(&self.conn, state);
            ckpt.nudge();
        }
    }

    /// The queue stayed empty: flush everything, a round at a time, as long as nothing new
    /// arrives (a new op is left in `carry`).
    fn flush_idle(&mut self, rx: &Receiver<Op>, carry: &mut Option<Op>, c: &Counters) {
        if self.pending.len() == 0 || !self.may_flush() {
            c.pending
                .store(self.pending.len() as u64, Ordering::Relaxed);
            return;
        }
        while self.pending.len() > 0 {
            if self.round(true, c).is_err() {
                return;
            }
            match rx.try_recv() {
                Ok(Op::Nudge) => {}
                Ok(op) => {
                    *carry = Some(op);
                    return;
                }
                Err(_) => {}
            }
        }
        self.after_group(c);
    }

    /// Flushes every pending frame (reads, shutdown; the caller took the inbox).
    fn flush_all(&mut self, c: &Counters) -> Result<(), StoreError> {
        while self.pending.len() > 0 {
            let r = self.round(true, c);
            c.pending
                .store(self.pending.len() as u64, Ordering::Relaxed);
            r?;
        }
        self.clear_log_if_flushed();
        Ok(())
    }

    /// Empties the log when every frame in it is in SQLite: checked under the lock with the
    /// inbox taken, so no frame logged meanwhile is lost with it.
    fn clear_log_if_flushed(&mut self) {
        if self.pending.len() > 0 {
            return;
        }
        let mut f = Front::lock(&self.front);
        let active = f.take_inbox(&mut self.inbox);
        // Nothing pending and nothing logged since the last look: the log holds nothing needed.
        if self.inbox.runs.is_empty() {
            f.log.clear();
        }
        drop(f);
        self.absorb(active);
    }

    /// Flushes session `id`'s pending frames (before a read of it; the caller took the
    /// inbox). `sid`: its row id if the cache knows it.
    fn flush_id(&mut self, sid: Option<RowId>, id: &str, c: &Counters) -> Result<(), StoreError> {
        let sid = match sid {
            Some(sid) => sid,
            None => match query::session_state(&self.conn, id)? {
                Some(known) => known.open.row,
                None => return Ok(()),
            },
        };
        let before = self.pending.len();
        let empty = self
            .pending
            .flush_session(&mut self.conn, sid, self.seen)
            .inspect_err(|_| {
                c.flush_failed.fetch_add(1, Ordering::Relaxed);
            })?;
        c.flushed
            .fetch_add((before - self.pending.len()) as u64, Ordering::Relaxed);
        self.segments.remove(&empty);
        Ok(())
    }

    /// Whether a background flush may run (not within a second of a failed one: a broken
    /// database is retried once a second, not after every group).
    fn may_flush(&self) -> bool {
        self.retry_at.is_none_or(|t| Instant::now() >= t)
    }

    /// One flush round (the front is not locked meanwhile: appends go on).
    fn round(&mut self, all: bool, c: &Counters) -> Result<(), StoreError> {
        let (empty, n) = match self.pending.flush_round(&mut self.conn, all, self.seen) {
            Ok(done) => {
                self.retry_at = None;
                done
            }
            Err(e) => {
                c.flush_failed.fetch_add(1, Ordering::Relaxed);
                self.retry_at = Some(Instant::now() + Duration::from_secs(1));
                tracing::error!(error = %e, "flush of logged frames failed; they stay in the log");
                return Err(e);
            }
        };
        c.flushed.fetch_add(n as u64, Ordering::Relaxed);
        self.segments.remove(&empty);
        Ok(())
    }
}

/// Checks an append against the session's state: open, and its frames continue the seq.
/// Returns the session's row id and next seq.
fn check_append(
    conn: &Connection,
    cache: &Cache,
    pending: &PendingFrames,
    id: &str,
    frames: &[FrameRecord],
) -> Result<OpenSession, StoreError> {
    let open = open_session(conn, cache, pending, id)?;
    check_seq(id, open.next, frames)?;
    Ok(open)
}

/// Checks that `frames` continue session `id` at seq `next`, contiguously.
pub(super) fn check_seq(id: &str, next: Seq, frames: &[FrameRecord]) -> Result<(), StoreError> {
    match (next.0..).zip(frames).find(|(k, f)| f.seq.0 != *k) {
        Some((expected, f)) => Err(StoreError::Seq {
            id: id.to_string(),
            expected: Seq(expected),
            got: f.seq,
        }),
        None => Ok(()),
    }
}

impl Write {
    pub(super) fn frames(&self) -> usize {
        match self {
            Write::Append { frames, .. } => frames.len().max(1),
            _ => 1,
        }
    }
}

/// Applies every write of the group inside one transaction, then acknowledges each. Returns
/// the row ids of the sessions it deleted.
fn commit_group(
    conn: &mut Connection,
    f: &mut Front,
    group: &mut Vec<(Write, Done)>,
    pending: &PendingFrames,
    c: &Counters,
) -> Vec<RowId> {
    for (w, _) in group.iter() {
        f.done(w.id());
    }
    let cache = &mut f.open;
    let mut results = Vec::with_capacity(group.len());
    let mut deleted = Vec::new();
    let outcome = match conn.transaction_with_behavior(TransactionBehavior::Immediate) {
        Err(e) => Err(e),
        Ok(mut tx) => {
            let mut fatal = None;
            for (w, done) in group.drain(..) {
                let r = match &fatal {
                    None => in_savepoint(&mut tx, &w, cache, pending, &mut deleted).unwrap_or_else(
                        |e| {
                            fatal = Some(e);
                            Ok(0)
                        },
                    ),
                    Some(_) => Ok(0),
                };
                results.push((done, r));
            }
            match fatal {
                Some(e) => Err(e), // dropping `tx` rolls back
                None => tx.commit(),
            }
        }
    };
    if let Err(e) = &outcome {
        cache.clear();
        deleted.clear();
        tracing::error!(error = %e, writes = group.len() + results.len(), "store group commit failed");
    } else {
        c.groups.fetch_add(1, Ordering::Relaxed);
    }
    let shared = outcome.err().map(Arc::new);
    // Writes not reached because the transaction could not begin.
    let unreached = group.drain(..).map(|(_, done)| (done, Ok(0)));
    for (done, r) in results.into_iter().chain(unreached) {
        let r = match (&shared, r) {
            (_, Err(own)) => Err(own),
            (Some(e), Ok(_)) => Err(StoreError::Commit(e.clone())),
            (None, Ok(n)) => {
                c.writes.fetch_add(1, Ordering::Relaxed);
                c.frames.fetch_add(n, Ordering::Relaxed);
                Ok(())
            }
        };
        if r.is_err() {
            c.failed.fetch_add(1, Ordering::Relaxed);
        }
        let _ = done.send(r);
    }
    deleted
}

/// One write in its own savepoint: on its own error the savepoint is rolled back and the
/// group goes on. The outer error (savepoint management failed) aborts the whole group.
/// The savepoint statements are prepared once (`Transaction::savepoint` parses its SQL on
/// every call: 2 % of the writer's time at 30,000 frames/s).
fn in_savepoint(
    tx: &mut Transaction<'_>,
    w: &Write,
    cache: &mut Cache,
    pending: &PendingFrames,
    deleted: &mut Vec<RowId>,
) -> Result<Result<u64, StoreError>, rusqlite::Error> {
    let run = |sql: &str| tx.prepare_cached(sql).and_then(|mut st| st.execute([]));
    run("SAVEPOINT w")?;
    match apply(tx, w, cache, pending) {
        Ok(applied) => {
            run("RELEASE w")?;
            deleted.extend(applied.deleted);
            match applied.open {
                Some(open) => cache.insert(w.id().to_string(), open),
                None => cache.remove(w.id()),
            };
            Ok(Ok(applied.frames))
        }
        Err(e) => {
            run("ROLLBACK TO w")?;
            run("RELEASE w")?;
            Ok(Err(e))
        }
    }
}

/// What the store knows of session `id` (the cache holds open sessions only; on a miss the
/// next seq counts the frames still pending in the log).
fn lookup(
    conn: &Connection,
    cache: &Cache,
    pending: &PendingFrames,
    id: &str,
) -> Result<Option<KnownSession>, StoreError> {
    match cache.get(id) {
        Some(&open) => Ok(Some(KnownSession {
            open,
            closed: false,
        })),
        None => Ok(query::session_state(conn, id)?.map(|mut known| {
            if let Some(next) = pending.next_seq(known.open.row) {
                known.open.next = next;
            }
            known
        })),
    }
}

/// Row id and next seq of an open session.
fn open_session(
    conn: &Connection,
    cache: &Cache,
    pending: &PendingFrames,
    id: &str,
) -> Result<OpenSession, StoreError> {
    match lookup(conn, cache, pending, id)? {
        None => Err(StoreError::UnknownSession(id.to_string())),
        Some(KnownSession { closed: true, .. }) => Err(StoreError::SessionClosed(id.to_string())),
        Some(KnownSession { open, .. }) => Ok(open),
    }
}

/// The result of one write.
struct Applied {
    /// Frames written.
    frames: u64,
    /// The session's cache entry after the write (`None`: not open any more).
    open: Option<OpenSession>,
    /// The row of a session the write deleted.
    deleted: Option<RowId>,
}

/// Performs one SQLite write (appends go to the log: [`Writer::append_run`]).
fn apply(
    conn: &Connection,
    w: &Write,
    cache: &Cache,
    pending: &PendingFrames,
) -> Result<Applied, StoreError> {
    match w {
        Write::Create {
            id,
            config_json,
            created_at_ms,
        } => {
            if lookup(conn, cache, pending, id)?.is_some() {
                return Err(StoreError::SessionExists(id.clone()));
            }
            let row = query::insert_session(conn, id, config_json, *created_at_ms)?;
            Ok(Applied {
                frames: 0,
                open: Some(OpenSession {
                    row,
                    next: Seq::FIRST,
                }),
                deleted: None,
            })
        }
        Write::Append { .. } => unreachable!("appends are logged, not applied"),
        Write::Delete { id } => {
            let known = lookup(conn, cache, pending, id)?
                .ok_or_else(|| StoreError::UnknownSession(id.clone()))?;
            query::delete_session(conn, known.open.row)?;
            Ok(Applied {
                frames: 0,
                open: None,
                deleted: Some(known.open.row),
            })
        }
        Write::Event { id, event } => {
            let open = open_session(conn, cache, pending, id)?;
            if event.at_seq != open.next {
                return Err(StoreError::Seq {
                    id: id.clone(),
                    expected: open.next,
                    got: event.at_seq,
                });
            }
            query::insert_event(conn, open.row, event)?;
            Ok(Applied {
                frames: 0,
                open: Some(open),
                deleted: None,
            })
        }
        Write::Close { id, at_ms } => {
            let known = lookup(conn, cache, pending, id)?
                .ok_or_else(|| StoreError::UnknownSession(id.clone()))?;
            query::close_session(conn, known.open.row, *at_ms)?;
            Ok(Applied {
                frames: 0,
                open: None,
                deleted: None,
            })
        }
    }
}

impl Write {
    pub(super) fn id(&self) -> &str {
        match self {
            Write::Create { id, .. }
            | Write::Append { id, .. }
            | Write::Delete { id }
            | Write::Event { id, .. }
            | Write::Close { id, .. } => id,
        }
    }
}
