//! The writer thread: group commit of everything queued, one savepoint per write call, and
//! the acknowledgement handed back to the caller.

use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::sync::mpsc::Receiver;
use std::task::{Context, Poll};

use rusqlite::{Connection, Transaction, TransactionBehavior};
use tokio::sync::oneshot;

use super::checkpoint::{self, Checkpointer, WalState};
use super::{Counters, EventRecord, FrameRecord, StoreError, query};

/// Completes one write's acknowledgement.
pub(super) type Done = oneshot::Sender<Result<(), StoreError>>;

/// A read run on the writer's connection (in-memory stores only).
pub(super) type ReadFn = Box<dyn FnOnce(&Connection) + Send>;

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
    Read(ReadFn),
}

/// The acknowledgement of one write: resolves `Ok(())` once the write is committed, or with
/// the reason it is not stored. `.await` it in async code; [`Ack::wait`] blocks.
#[derive(Debug)]
#[must_use = "a write is acknowledged only when its Ack resolves Ok"]
pub struct Ack(oneshot::Receiver<Result<(), StoreError>>);

impl Ack {
    pub(super) fn pair() -> (Done, Ack) {
        let (tx, rx) = oneshot::channel();
        (tx, Ack(rx))
    }

    pub(super) fn ready(result: Result<(), StoreError>) -> Ack {
        let (tx, ack) = Ack::pair();
        let _ = tx.send(result);
        ack
    }

    /// Blocks until the write is committed or failed. Not from inside an async runtime's
    /// worker (that panics, as `tokio`'s `blocking_recv` does): `.await` the `Ack` there.
    pub fn wait(self) -> Result<(), StoreError> {
        self.0.blocking_recv().unwrap_or(Err(StoreError::Closed))
    }
}

impl Future for Ack {
    type Output = Result<(), StoreError>;
    fn poll(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        Pin::new(&mut self.0)
            .poll(cx)
            .map(|r| r.unwrap_or(Err(StoreError::Closed)))
    }
}

/// Per session id: (row id, next seq). Valid while this thread is the only writer; cleared
/// whenever a group transaction fails.
type Cache = HashMap<String, (i64, u64)>;

/// The writer loop: returns when every `Store` handle is gone and the queue is drained.
pub(super) fn run(
    mut conn: Connection,
    rx: Receiver<Op>,
    max_frames: usize,
    c: &Counters,
    wal: Option<(Checkpointer, Arc<WalState>)>,
) {
    let mut cache = Cache::new();
    let mut carry = None;
    let mut group = Vec::new();
    loop {
        let Some(first) = carry.take().or_else(|| rx.recv().ok()) else {
            break;
        };
        let (w, done) = match first {
            Op::Read(f) => {
                f(&conn);
                continue;
            }
            Op::Write(w, done) => (w, done),
        };
        let mut frames = w.frames();
        group.push((w, done));
        while frames < max_frames {
            match rx.try_recv() {
                Ok(Op::Write(w, done)) => {
                    frames += w.frames();
                    group.push((w, done));
                }
                Ok(read) => {
                    carry = Some(read);
                    break;
                }
                Err(_) => break,
            }
        }
        commit_group(&mut conn, &mut group, &mut cache, c);
        if let Some((ckpt, state)) = &wal {
            checkpoint::catch_up(&conn, state);
            ckpt.nudge();
        }
    }
    if let Some((ckpt, _)) = wal {
        ckpt.stop();
    }
    let _ = conn.query_row("PRAGMA wal_checkpoint(TRUNCATE)", [], |_| Ok(()));
}

impl Write {
    fn frames(&self) -> usize {
        match self {
            Write::Append { frames, .. } => frames.len().max(1),
            _ => 1,
        }
    }
}

/// Applies every write of the group inside one transaction, then acknowledges each.
fn commit_group(
    conn: &mut Connection,
    group: &mut Vec<(Write, Done)>,
    cache: &mut Cache,
    c: &Counters,
) {
    let mut results = Vec::with_capacity(group.len());
    let outcome = match conn.transaction_with_behavior(TransactionBehavior::Immediate) {
        Err(e) => Err(e),
        Ok(mut tx) => {
            let mut fatal = None;
            for (w, done) in group.drain(..) {
                let r = match &fatal {
                    None => in_savepoint(&mut tx, &w, cache).unwrap_or_else(|e| {
                        fatal = Some(e);
                        Ok(0)
                    }),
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
}

/// One write in its own savepoint: on its own error the savepoint is rolled back and the
/// group goes on. The outer error (savepoint management failed) aborts the whole group.
/// The savepoint statements are prepared once (`Transaction::savepoint` parses its SQL on
/// every call: 2 % of the writer's time at 30,000 frames/s).
fn in_savepoint(
    tx: &mut Transaction<'_>,
    w: &Write,
    cache: &mut Cache,
) -> Result<Result<u64, StoreError>, rusqlite::Error> {
    let run = |sql: &str| tx.prepare_cached(sql).and_then(|mut st| st.execute([]));
    run("SAVEPOINT w")?;
    match apply(tx, w, cache) {
        Ok((n, update)) => {
            run("RELEASE w")?;
            match update {
                Some(entry) => cache.insert(w.id().to_string(), entry),
                None => cache.remove(w.id()),
            };
            Ok(Ok(n))
        }
        Err(e) => {
            run("ROLLBACK TO w")?;
            run("RELEASE w")?;
            Ok(Err(e))
        }
    }
}

/// Row id, next seq and closed flag of a session (the cache holds open sessions only).
fn lookup(
    conn: &Connection,
    cache: &Cache,
    id: &str,
) -> Result<Option<(i64, u64, bool)>, StoreError> {
    match cache.get(id) {
        Some(&(sid, next)) => Ok(Some((sid, next, false))),
        None => query::session_state(conn, id),
    }
}

/// Row id and next seq of an open session.
fn open_session(conn: &Connection, cache: &Cache, id: &str) -> Result<(i64, u64), StoreError> {
    match lookup(conn, cache, id)? {
        None => Err(StoreError::UnknownSession(id.to_string())),
        Some((_, _, true)) => Err(StoreError::SessionClosed(id.to_string())),
        Some((sid, next, false)) => Ok((sid, next)),
    }
}

/// Performs one write; returns the frames written and the new cache entry (`None`: remove).
fn apply(
    conn: &Connection,
    w: &Write,
    cache: &Cache,
) -> Result<(u64, Option<(i64, u64)>), StoreError> {
    match w {
        Write::Create {
            id,
            config_json,
            created_at_ms,
        } => {
            if lookup(conn, cache, id)?.is_some() {
                return Err(StoreError::SessionExists(id.clone()));
            }
            let sid = query::insert_session(conn, id, config_json, *created_at_ms)?;
            Ok((0, Some((sid, 0))))
        }
        Write::Append { id, frames } => {
            let (sid, next) = open_session(conn, cache, id)?;
            for (k, f) in (next..).zip(frames) {
                if f.seq != k {
                    return Err(StoreError::Seq {
                        id: id.clone(),
                        expected: k,
                        got: f.seq,
                    });
                }
            }
            for f in frames {
                query::insert_frame(conn, sid, f)?;
            }
            let n = frames.len() as u64;
            Ok((n, Some((sid, next + n))))
        }
        Write::Delete { id } => {
            let (sid, _, _) =
                lookup(conn, cache, id)?.ok_or_else(|| StoreError::UnknownSession(id.clone()))?;
            query::delete_session(conn, sid)?;
            Ok((0, None))
        }
        Write::Event { id, event } => {
            let (sid, next) = open_session(conn, cache, id)?;
            if event.at_seq != next {
                return Err(StoreError::Seq {
                    id: id.clone(),
                    expected: next,
                    got: event.at_seq,
                });
            }
            query::insert_event(conn, sid, event)?;
            Ok((0, Some((sid, next))))
        }
        Write::Close { id, at_ms } => {
            let (sid, _, _) =
                lookup(conn, cache, id)?.ok_or_else(|| StoreError::UnknownSession(id.clone()))?;
            query::close_session(conn, sid, *at_ms)?;
            Ok((0, None))
        }
    }
}

impl Write {
    fn id(&self) -> &str {
        match self {
            Write::Create { id, .. }
            | Write::Append { id, .. }
            | Write::Delete { id }
            | Write::Event { id, .. }
            | Write::Close { id, .. } => id,
        }
    }
}
