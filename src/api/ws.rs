//! `GET /v1/sessions/{id}/stream`: the WebSocket stream of a session (protocol in
//! [`super::dto::ws`]).
//!
//! Each connection runs a reader and a writer joined in one task. The reader parses a
//! message, steps the session (sync, under the session lock) and queues the reply with
//! `try_send` on a bounded channel; it never waits for the client to read. When the queue is
//! full the reply is dropped, counted, and a `dropped` notice is queued as soon as there is
//! room, so a slow reader costs at most `ws_queue_depth` messages of memory. The writer sends
//! queued messages, pings every `ws_ping_interval_secs` and closes the socket when asked.
//!
//! Close codes: 1000 session deleted/expired, 1001 server shutting down, 1003 binary message,
//! 1008 no traffic (not even a pong) for three ping intervals, 1009 message larger than
//! `max_ws_message_bytes`. Malformed or refused messages are answered with an `error`
//! message and the connection stays open.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{CloseFrame, Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, Query, State};
use axum::response::{IntoResponse, Response};
use futures_util::stream::{SplitSink, SplitStream};
use futures_util::{SinkExt, StreamExt};
use tokio::sync::{mpsc, watch};
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use super::dto::frame::FrameOrBatch;
use super::dto::ws::{
    SeqOnly, WsError, WsEstimate, WsEstimates, WsOp, WsRequest, WsResetDone, WsServerMessage,
};
use super::dto::{EstimateReply, Frames};
use super::problem::{ApiError, Problem, ProblemType, parse_json};
use super::routes::{CovarianceQuery, batch_problem, frame_problem, lookup};
use crate::api::dto::config::estimate_config_error;
use crate::app::AppState;
use crate::session::{Session, StreamGuard, now_ms};

/// WebSocket close codes used by the stream.
pub mod close_code {
    /// Session deleted or expired.
    pub const NORMAL: u16 = 1000;
    /// Server shutting down.
    pub const GOING_AWAY: u16 = 1001;
    /// Binary messages are not part of the protocol.
    pub const UNSUPPORTED_DATA: u16 = 1003;
    /// Keepalive timeout.
    pub const POLICY: u16 = 1008;
    /// Message larger than `max_ws_message_bytes`.
    pub const TOO_BIG: u16 = 1009;
}

/// How long a closing connection waits for the client's close reply.
const CLOSE_LINGER: Duration = Duration::from_secs(2);

/// Stream frames and receive estimates over a WebSocket.
///
/// Upgrade to a WebSocket carrying JSON text messages (schemas `WsClientMessage` and
/// `WsServerMessage`): send `{"op": "frame", "seq": 1, "t": 0.0, "x": 0.0036, "y": 0.0017}`,
/// receive `{"op": "estimate", "seq": 1, "t": …, "estimate": …, "command": …,
/// "diagnostics": …}`. One stream per session at a time.
#[utoipa::path(
    get, path = "/v1/sessions/{id}/stream", tag = "stream",
    params(("id" = String, Path, description = "Session id (UUID)"), CovarianceQuery),
    responses(
        (status = 101, description = "Switching Protocols: the WebSocket stream begins"),
        (status = 400, description = "Not a valid WebSocket upgrade request", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown session", body = Problem, content_type = "application/problem+json"),
        (status = 405, description = "Not a GET", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The session already has a stream", body = Problem, content_type = "application/problem+json"),
        (status = 426, description = "Upgrade required", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Shutting down", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn stream(
    State(app): State<AppState>,
    Path(id): Path<String>,
    Query(q): Query<CovarianceQuery>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let session = lookup(&app, &id)?;
    if app.shutdown.is_cancelled() {
        return Err(ApiError::new(
            ProblemType::ShuttingDown,
            "the service is shutting down",
            "",
        ));
    }
    let ws = match ws {
        Ok(ws) => ws,
        // Rewritten into a problem document by `problem_responses`.
        Err(rejection) => return Ok(rejection.into_response()),
    };
    let guard = session.attach_stream().ok_or_else(|| {
        ApiError::new(
            ProblemType::StreamBusy,
            "the session already has a stream attached; close it first",
            "id",
        )
    })?;
    let max = app.config.max_ws_message_bytes;
    let ws = ws
        .max_message_size(max)
        .max_frame_size(max)
        .read_buffer_size(max.clamp(4096, 64 * 1024))
        .write_buffer_size(0);
    let tracker = app.tracker.clone();
    Ok(ws.on_upgrade(move |socket| tracker.track_future(run(socket, guard, app, q.covariance))))
}

/// One connection, until either side closes it.
async fn run(socket: WebSocket, guard: StreamGuard, app: AppState, covariance: bool) {
    let session = Arc::clone(guard.session());
    app.metrics.ws_connections.inc();
    tracing::info!(session = %session.id(), "stream opened");
    let (sink, stream) = socket.split();
    let (tx, rx) = mpsc::channel(app.config.ws_queue_depth);
    let (close_tx, close_rx) = watch::channel(None);
    let writer_done = CancellationToken::new();
    let last_rx = AtomicU64::new(now_ms());
    let reader = Reader {
        app: &app,
        session: &session,
        covariance,
        tx,
        close_tx,
        last_rx: &last_rx,
        writer_done: &writer_done,
        drops: Drops::default(),
    };
    let writer = write_loop(
        sink,
        rx,
        close_rx,
        app.config.ws_ping_interval(),
        &last_rx,
        &writer_done,
    );
    let ((), dropped) = tokio::join!(writer, reader.run(stream));
    drop(guard);
    app.metrics.ws_connections.dec();
    tracing::info!(session = %session.id(), dropped, "stream closed");
}

/// Reply drops since the last notice.
#[derive(Debug, Default)]
struct Drops {
    pending: u64,
    first: Option<u64>,
    last: Option<u64>,
    total: u64,
}

impl Drops {
    fn add(&mut self, seq: Option<u64>) {
        if self.pending == 0 {
            self.first = seq;
        }
        self.pending += 1;
        self.total += 1;
        self.last = seq;
    }

    fn notice(&self) -> Message {
        encode(&WsServerMessage::Dropped(super::dto::ws::WsDropped {
            count: self.pending,
            first_seq: self.first,
            last_seq: self.last,
            total: self.total,
        }))
    }

    fn clear(&mut self) {
        self.pending = 0;
        self.first = None;
        self.last = None;
    }
}

fn encode(m: &WsServerMessage) -> Message {
    Message::Text(Utf8Bytes::from(
        serde_json::to_string(m).unwrap_or_default(),
    ))
}

fn close_frame(code: u16, reason: &'static str) -> Option<CloseFrame> {
    Some(CloseFrame {
        code,
        reason: Utf8Bytes::from_static(reason),
    })
}

struct Reader<'a> {
    app: &'a AppState,
    session: &'a Arc<Session>,
    covariance: bool,
    tx: mpsc::Sender<Message>,
    close_tx: watch::Sender<Option<CloseFrame>>,
    last_rx: &'a AtomicU64,
    writer_done: &'a CancellationToken,
    drops: Drops,
}

impl Reader<'_> {
    /// Reads until the connection ends; returns the number of dropped replies.
    async fn run(mut self, mut stream: SplitStream<WebSocket>) -> u64 {
        let mut deadline: Option<Instant> = None;
        loop {
            let closing = deadline.is_some();
            let far = Instant::now() + Duration::from_secs(3600);
            let msg = tokio::select! {
                biased;
                _ = self.app.shutdown.cancelled(), if !closing => {
                    deadline = Some(self.close(close_code::GOING_AWAY, "server shutting down"));
                    continue;
                }
                _ = self.session.closed().cancelled(), if !closing => {
                    deadline = Some(self.close(close_code::NORMAL, "session deleted or expired"));
                    continue;
                }
                _ = self.writer_done.cancelled(), if !closing => {
                    deadline = Some(Instant::now() + CLOSE_LINGER);
                    continue;
                }
                _ = tokio::time::sleep_until(deadline.unwrap_or(far)), if closing => break,
                permit = self.tx.reserve(), if self.drops.pending > 0 && !closing => {
                    if let Ok(p) = permit {
                        p.send(self.drops.notice());
                        self.drops.clear();
                    }
                    continue;
                }
                m = stream.next() => m,
            };
            match msg {
                None | Some(Ok(Message::Close(_))) => break,
                Some(Err(e)) => {
                    if is_too_big(e) && !closing {
                        self.close(close_code::TOO_BIG, "message too big");
                        // The frame codec is mid-frame: stop reading, let the writer send the
                        // close frame, then give the client a moment to read it.
                        let _ =
                            tokio::time::timeout(CLOSE_LINGER, self.writer_done.cancelled()).await;
                        tokio::time::sleep(Duration::from_millis(50)).await;
                    }
                    break;
                }
                Some(Ok(Message::Text(text))) => {
                    self.last_rx.store(now_ms(), Ordering::Relaxed);
                    if !closing {
                        let (reply, seq) = self.handle(text.as_str());
                        self.enqueue(reply, seq);
                    }
                }
                Some(Ok(Message::Binary(_))) => {
                    if !closing {
                        deadline = Some(self.close(
                            close_code::UNSUPPORTED_DATA,
                            "binary messages are not supported; send JSON text",
                        ));
                    }
                }
                Some(Ok(Message::Ping(_) | Message::Pong(_))) => {
                    self.last_rx.store(now_ms(), Ordering::Relaxed);
                }
            }
        }
        self.drops.total
    }

    /// Asks the writer to close with `code`; returns the linger deadline.
    fn close(&self, code: u16, reason: &'static str) -> Instant {
        let _ = self.close_tx.send(close_frame(code, reason));
        Instant::now() + CLOSE_LINGER
    }

    /// Queues `msg` without waiting; a full queue drops it (and queues a notice later).
    fn enqueue(&mut self, msg: Message, seq: Option<u64>) {
        if self.drops.pending > 0 {
            match self.tx.try_send(self.drops.notice()) {
                Ok(()) => self.drops.clear(),
                Err(_) => {
                    self.drops.add(seq);
                    self.app.metrics.ws_dropped.inc();
                    return;
                }
            }
        }
        if let Err(mpsc::error::TrySendError::Full(_)) = self.tx.try_send(msg) {
            self.drops.add(seq);
            self.app.metrics.ws_dropped.inc();
        }
    }

    /// Parses and executes one message; returns the answer and the `seq` it answers.
    fn handle(&self, text: &str) -> (Message, Option<u64>) {
        let req: WsRequest = match parse_json(text.as_bytes()) {
            Ok(r) => r,
            Err(e) => {
                let seq = serde_json::from_str::<SeqOnly>(text)
                    .ok()
                    .and_then(|s| s.seq);
                return (error_message(seq, e), seq);
            }
        };
        let seq = req.seq;
        let answer = self.execute(req).unwrap_or_else(|e| {
            WsServerMessage::Error(WsError {
                seq,
                error: *e.problem,
            })
        });
        (encode(&answer), seq)
    }

    fn execute(&self, req: WsRequest) -> Result<WsServerMessage, ApiError> {
        let app = self.app;
        let seq = req.seq;
        let body = FrameOrBatch {
            t: req.t,
            x: req.x,
            y: req.y,
            vx: req.vx,
            vy: req.vy,
            applied: req.applied,
            frames: req.frames,
        };
        let unexpected = |field: &str, op: &str| {
            ApiError::new(
                ProblemType::InvalidField,
                format!("`{field}` is not a member of op `{op}`"),
                field,
            )
        };
        match req.op {
            WsOp::Frame | WsOp::Frames if req.initial.is_some() => {
                Err(unexpected("initial", "frame"))
            }
            WsOp::Frame if body.frames.is_some() => Err(unexpected("frames", "frame")),
            WsOp::Frames if body.frames.is_none() => Err(ApiError::new(
                ProblemType::InvalidField,
                "op `frames` needs `frames`",
                "frames",
            )),
            WsOp::Frame | WsOp::Frames => match body.into_frames(app.config.max_batch_frames)? {
                Frames::Single(f) => {
                    let out = self
                        .session
                        .step(&f, &app.metrics)
                        .map_err(|e| frame_problem(&e))?;
                    Ok(WsServerMessage::Estimate(WsEstimate {
                        seq,
                        reply: EstimateReply::new(&out, self.covariance),
                    }))
                }
                Frames::Batch(frames) => {
                    let mut out = Vec::with_capacity(frames.len());
                    self.session
                        .step_batch(&frames, &app.metrics, &mut out)
                        .map_err(|e| batch_problem(&e))?;
                    Ok(WsServerMessage::Estimates(WsEstimates {
                        seq,
                        results: out
                            .iter()
                            .map(|o| EstimateReply::new(o, self.covariance))
                            .collect(),
                    }))
                }
            },
            WsOp::Reset => {
                if body != FrameOrBatch::default() {
                    return Err(unexpected("t", "reset"));
                }
                let initial = req.initial.as_ref().map(|i| i.resolve()).transpose()?;
                self.session
                    .reset(initial.as_ref())
                    .map_err(|e| estimate_config_error(&e))?;
                app.metrics
                    .resets
                    .with_label_values(&[crate::metrics::reset_reason::CLIENT])
                    .inc();
                Ok(WsServerMessage::Reset(WsResetDone {
                    seq,
                    frames: self.session.snapshot().frames,
                }))
            }
        }
    }
}

fn error_message(seq: Option<u64>, e: ApiError) -> Message {
    encode(&WsServerMessage::Error(WsError {
        seq,
        error: *e.problem,
    }))
}

fn is_too_big(e: axum::Error) -> bool {
    matches!(
        e.into_inner().downcast::<tungstenite::Error>().map(|b| *b),
        Ok(tungstenite::Error::Capacity(_))
    )
}

/// What the writer does next.
enum Next {
    Send(Message),
    Close(Option<CloseFrame>),
    Stop,
}

fn close_requested(
    changed: Result<(), watch::error::RecvError>,
    rx: &mut watch::Receiver<Option<CloseFrame>>,
) -> Next {
    match changed {
        Ok(()) => Next::Close(rx.borrow_and_update().clone()),
        Err(_) => Next::Stop,
    }
}

async fn write_loop(
    mut sink: SplitSink<WebSocket, Message>,
    mut rx: mpsc::Receiver<Message>,
    mut close_rx: watch::Receiver<Option<CloseFrame>>,
    ping_every: Duration,
    last_rx: &AtomicU64,
    done: &CancellationToken,
) {
    let mut ping = tokio::time::interval_at(Instant::now() + ping_every, ping_every);
    ping.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let idle_limit_ms = (3 * ping_every).as_millis() as u64;
    loop {
        let next = tokio::select! {
            biased;
            changed = close_rx.changed() => close_requested(changed, &mut close_rx),
            m = rx.recv() => m.map_or(Next::Stop, Next::Send),
            _ = ping.tick() => {
                if now_ms().saturating_sub(last_rx.load(Ordering::Relaxed)) > idle_limit_ms {
                    Next::Close(close_frame(close_code::POLICY, "keepalive timeout"))
                } else {
                    Next::Send(Message::Ping(Bytes::from_static(b"keepalive")))
                }
            }
        };
        match next {
            Next::Send(m) => {
                // A blocked send (slow reader) must not delay a close request.
                let interrupted = tokio::select! {
                    biased;
                    changed = close_rx.changed() => Some(close_requested(changed, &mut close_rx)),
                    r = sink.send(m) => r.err().map(|e| {
                        tracing::debug!(error = %e, "stream send failed");
                        Next::Stop
                    }),
                };
                match interrupted {
                    None => {}
                    Some(Next::Close(frame)) => {
                        let _ =
                            tokio::time::timeout(CLOSE_LINGER, sink.send(Message::Close(frame)))
                                .await;
                        break;
                    }
                    Some(_) => break,
                }
            }
            Next::Close(frame) => {
                let _ = tokio::time::timeout(CLOSE_LINGER, sink.send(Message::Close(frame))).await;
                break;
            }
            Next::Stop => break,
        }
    }
    done.cancel();
}
