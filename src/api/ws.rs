//! `GET /v1/sessions/{id}/stream`: the WebSocket stream of a session (protocol in
//! [`super::dto::ws`]).
//!
//! Each connection is one task and one loop over the socket (no split, no channel): it
//! writes queued messages as far as the socket accepts them, watches for close requests,
//! the ping timer and incoming messages. An incoming frame is parsed, the session stepped
//! (sync, under the session lock) and the reply queued; the loop never waits for the client
//! to read. The queue holds at most `ws_queue_depth` messages: beyond that replies are
//! dropped, counted, and a `dropped` notice is queued as soon as there is room, so a slow
//! reader costs bounded memory. The server pings every `ws_ping_interval_secs`.
//!
//! Overload: a `frame` or `frames` message read more than `overload_deadline_ms` behind the
//! stream's clock (its newest `t` mapped onto the server's monotonic clock by the stream's
//! [`StreamClock`]) is answered `overloaded` at once, without a step or a record, so that a
//! backlog in the sockets drains at the cost of parsing instead of stepping (rules and
//! reasons in [`super::overload`]).
//!
//! Binary frames: a client that offers the subprotocol `microswim.bin.v3` in the upgrade may
//! send frames as binary messages ([`super::dto::binary`]); the `estimate` or `overloaded`
//! answering one is binary too, every other message JSON text. A binary frame is validated and
//! stepped by the same code as a JSON `frame` ([`Handler::single`]).
//!
//! Close codes: 1000 session deleted/expired, 1001 server shutting down, 1003 binary message
//! on a JSON session, 1008 no traffic (not even a pong) for three ping intervals, 1009
//! message larger than `max_ws_message_bytes`, 1012 the session moved to another replica
//! (reconnect). Malformed or refused messages are answered with an `error` message and the
//! connection stays open.

use std::sync::Arc;
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{CloseFrame, Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, Query, State};
use axum::response::{IntoResponse, Response};
use futures_util::{SinkExt, StreamExt};
use tokio::sync::oneshot;
use tokio::time::Instant;

use super::auth::{Caller, StreamQuery};
use super::dto::binary::{self, ReplyEncoder};
use super::dto::frame::FrameMessage;
use super::dto::ws::{
    SeqOnly, WsCommand, WsError, WsEstimate, WsEstimates, WsOp, WsOverloaded, WsResetDone,
    WsServerMessage,
};
use super::dto::{EstimateReply, Frames};
use super::overload::StreamClock;
use super::problem::{ApiError, Problem, ProblemType, parse_json};
use super::routes::lookup;
use crate::app::AppState;
use crate::session::{FrameInput, Pending, Session, StepOutput, StreamGuard};

/// WebSocket close codes used by the stream.
pub mod close_code {
    /// Session deleted or expired.
    pub const NORMAL: u16 = 1000;
    /// Server shutting down.
    pub const GOING_AWAY: u16 = 1001;
    /// A binary message on a session that did not negotiate `microswim.bin.v3`.
    pub const UNSUPPORTED_DATA: u16 = 1003;
    /// Keepalive timeout.
    pub const POLICY: u16 = 1008;
    /// Message larger than `max_ws_message_bytes`.
    pub const TOO_BIG: u16 = 1009;
    /// The session moved to another replica (PostgreSQL store): reconnect, through the proxy.
    pub const MOVED: u16 = 1012;
}

/// The close frame for a session whose `closed` token fired: moved (fenced) or gone.
pub(super) fn session_ended(session: &Session) -> (u16, &'static str) {
    if session.is_fenced() {
        (
            close_code::MOVED,
            "session moved to another replica; reconnect",
        )
    } else {
        (close_code::NORMAL, "session deleted or expired")
    }
}

/// The session `caller` may see and the upgrade of a stream or watch request, or the answer to
/// give instead: 404 unknown session, 503 shutting down, 400/426 not a valid upgrade (the
/// rejection is rewritten into a problem document by `problem_responses`).
pub(super) async fn upgrade_of(
    app: &AppState,
    caller: &crate::auth::Principal,
    id: &str,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<(Arc<Session>, WebSocketUpgrade), Response> {
    let session = lookup(app, caller, id)
        .await
        .map_err(IntoResponse::into_response)?;
    if app.shutdown.is_cancelled() {
        return Err(ApiError::new(
            ProblemType::ShuttingDown,
            "the service is shutting down",
            "",
        )
        .into_response());
    }
    let ws = ws.map_err(IntoResponse::into_response)?;
    Ok((session, ws))
}

/// How long a closing connection waits for the client's close reply.
const CLOSE_LINGER: Duration = Duration::from_secs(2);

/// Stream frames and receive estimates over a WebSocket.
///
/// Upgrade to a WebSocket carrying JSON text messages (schemas `WsClientMessage` and
/// `WsServerMessage`): send `{"op": "frame", "seq": 1, "t": 0.0, "x": 0.0036, "y": 0.0017}`,
/// receive `{"op": "estimate", "seq": 1, "t": …, "estimate": …, "command": …,
/// "diagnostics": …}`. One stream per session at a time. A client that offers the subprotocol
/// `microswim.bin.v3` (`Sec-WebSocket-Protocol`, echoed in the 101 answer) may send frames as
/// 80-byte binary messages and gets their `estimate` and `overloaded` answers as binary
/// messages; every other message stays JSON text (layout: docs/api.md, "Binary frames").
#[utoipa::path(
    get, path = "/v1/sessions/{id}/stream", tag = "stream",
    params(("id" = String, Path, description = "Session id (UUID)"), StreamQuery),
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
    Caller(caller): Caller,
    Path(id): Path<String>,
    Query(q): Query<StreamQuery>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let (session, ws) = match upgrade_of(&app, &caller, &id, ws).await {
        Ok(both) => both,
        Err(answer) => return Ok(answer),
    };
    let guard = session.attach_stream().ok_or_else(|| {
        ApiError::new(
            ProblemType::StreamBusy,
            "the session already has a stream attached; close it first",
            "id",
        )
    })?;
    let max = app.config.max_ws_message_bytes;
    // Binary frames when the client offers the subprotocol; JSON otherwise.
    let ws = ws.protocols([binary::SUBPROTOCOL]);
    let binary = ws.selected_protocol().is_some();
    let ws = ws
        .max_message_size(max)
        .max_frame_size(max)
        // tungstenite zero-fills the free read buffer before every read: 4 KiB (frames are
        // ~200 B; larger messages take more reads) instead of `max` (8 KiB by default).
        .read_buffer_size(max.clamp(1024, 4096))
        .write_buffer_size(0);
    let tracker = app.tracker.clone();
    // The connection's logs carry the upgrade request's span (method, path, request id).
    // The span is entered around those logs only, not around every poll of the connection
    // (`Instrumented` entered and left it per message: about 1 % of the server's CPU under
    // 1000 streams x 30 Hz).
    let span = tracing::Span::current();
    Ok(ws.on_upgrade(move |socket| {
        tracker.track_future(run(socket, guard, app, q.covariance, binary, span))
    }))
}

/// One connection, until either side closes it.
async fn run(
    mut socket: WebSocket,
    guard: StreamGuard,
    app: AppState,
    covariance: bool,
    binary: bool,
    span: tracing::Span,
) {
    let session = Arc::clone(guard.session());
    app.metrics.ws_connections.inc();
    span.in_scope(|| tracing::info!(session = %session.id(), binary, "stream opened"));
    let (mut close_tx, mut close_rx) = oneshot::channel();
    // Shutdown and session deletion are watched by a small task of their own, so that the
    // per-message loop never polls a cancellation token (each poll takes the token's lock).
    let watcher = {
        let shutdown = app.shutdown.clone();
        let deleted = session.closed().clone();
        let ended = Arc::clone(&session);
        tokio::spawn(async move {
            let frame = tokio::select! {
                () = shutdown.cancelled() => close_frame(close_code::GOING_AWAY, "server shutting down"),
                () = deleted.cancelled() => {
                    let (code, why) = session_ended(&ended);
                    close_frame(code, why)
                }
                () = close_tx.closed() => return,
            };
            let _ = close_tx.send(frame);
        })
    };
    let mut handler = Handler {
        app: &app,
        session: &session,
        covariance,
        opened: Instant::now(),
        deadline: app.config.overload_deadline().map(|d| d.as_secs_f64()),
        clock: StreamClock::new(),
    };
    // The binary answers' encoder, on a session that negotiated `microswim.bin.v3`.
    let mut encoder = binary.then(ReplyEncoder::new);
    let mut out = Outbox::new(app.config.ws_queue_depth);
    let every = app.config.ws_ping_interval();
    let mut ping = tokio::time::interval_at(Instant::now() + every, every);
    ping.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let idle_limit = 3 * every;
    let mut last_rx = Instant::now();
    let linger = tokio::time::sleep(Duration::from_secs(365 * 24 * 3600));
    tokio::pin!(linger);
    let mut closing = false;
    let command_changed = session.command_changed();
    tokio::pin!(command_changed);
    loop {
        let event = std::future::poll_fn(|cx| {
            out.poll_event(
                cx,
                &mut socket,
                &mut close_rx,
                &mut ping,
                closing.then_some(linger.as_mut()),
                &Committer {
                    session: &session,
                    metrics: &app.metrics,
                },
                command_changed.as_mut(),
            )
        })
        .await;
        let close = match event {
            Event::Incoming(Message::Text(text)) => {
                last_rx = Instant::now();
                if !closing {
                    let idle_seen = std::mem::take(&mut out.read_idle);
                    let (reply, seq, pending) = handler.handle(text.as_str(), last_rx, idle_seen);
                    out.submit(reply, seq, pending, &app.metrics);
                }
                None
            }
            Event::CommandChanged => {
                command_changed.set(session.command_changed());
                if !closing {
                    let c = session.current_command();
                    let msg = encode(&WsServerMessage::Command(WsCommand {
                        command: crate::api::dto::reply::CommandDto::new(&c),
                        reason: format!(
                            "no frame for {:.3} s (watchdog_secs): all tubes off until the next frame",
                            session.since_last_frame_secs().unwrap_or(0.0)
                        ),
                        frames: session.snapshot().frames,
                    }));
                    out.push(msg, None, &app.metrics);
                }
                None
            }
            Event::Incoming(Message::Ping(_) | Message::Pong(_)) => {
                last_rx = Instant::now();
                None
            }
            Event::Incoming(Message::Binary(bytes)) => match encoder.as_mut() {
                Some(encoder) => {
                    last_rx = Instant::now();
                    if !closing {
                        let idle_seen = std::mem::take(&mut out.read_idle);
                        let (reply, seq, pending) =
                            handler.handle_binary(encoder, &bytes, last_rx, idle_seen);
                        out.submit(reply, seq, pending, &app.metrics);
                    }
                    None
                }
                None => close_frame(
                    close_code::UNSUPPORTED_DATA,
                    "binary messages need the subprotocol microswim.bin.v3; send JSON text",
                ),
            },
            Event::Incoming(Message::Close(_)) | Event::Ended | Event::WriteFailed => break,
            Event::ReadFailed(e) => {
                if is_too_big(e) && !closing {
                    // The frame codec is mid-frame: stop reading, send the close frame, give
                    // the client a moment to read it before the socket drops.
                    out.close_now(close_frame(close_code::TOO_BIG, "message too big"));
                    let _ = tokio::time::timeout(
                        CLOSE_LINGER,
                        std::future::poll_fn(|cx| out.poll_drain(cx, &mut socket)),
                    )
                    .await;
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                break;
            }
            Event::CloseRequested(frame) => frame,
            Event::Tick if last_rx.elapsed() > idle_limit => {
                close_frame(close_code::POLICY, "keepalive timeout")
            }
            Event::Tick => {
                out.push_control(Message::Ping(Bytes::from_static(b"keepalive")));
                None
            }
            Event::LingerOver => break,
        };
        if let Some(frame) = close
            && !closing
        {
            out.close_now(Some(frame));
            closing = true;
            linger.as_mut().reset(Instant::now() + CLOSE_LINGER);
        }
    }
    watcher.abort();
    drop(guard);
    app.metrics.ws_connections.dec();
    span.in_scope(|| {
        tracing::info!(session = %session.id(), dropped = out.drops.total, "stream closed");
    });
}

/// What woke the connection loop.
enum Event {
    Incoming(Message),
    CommandChanged,
    ReadFailed(axum::Error),
    Ended,
    WriteFailed,
    CloseRequested(Option<CloseFrame>),
    Tick,
    LingerOver,
}

/// Settles answers whose store writes complete.
struct Committer<'a> {
    session: &'a Arc<Session>,
    metrics: &'a crate::metrics::Metrics,
}

/// Outbound queue of one connection (bounded; drops with notices beyond `depth`).
///
/// Answers whose store write is still in flight wait in `awaiting`, in order; each is
/// released to `queue` when its write commits (or replaced by an error when it fails), so
/// the client never sees an estimate that is not recorded, and answers keep their order.
/// While `depth` answers are awaiting, the socket is not read (back-pressure on the client).
struct Outbox {
    awaiting: std::collections::VecDeque<(Pending, Message, Option<u64>)>,
    queue: std::collections::VecDeque<Message>,
    /// Committed steps to show the observers once this poll has written the answers.
    released: Vec<Arc<crate::session::ObservedStep>>,
    depth: usize,
    unflushed: bool,
    watch_done: bool,
    /// The socket had nothing to read at some poll since the last message was taken (nothing
    /// was queued at the server for this stream).
    read_idle: bool,
    drops: Drops,
}

impl Outbox {
    fn new(depth: usize) -> Self {
        Outbox {
            awaiting: std::collections::VecDeque::new(),
            queue: std::collections::VecDeque::new(),
            released: Vec::new(),
            depth: depth.max(1),
            unflushed: false,
            watch_done: false,
            read_idle: false,
            drops: Drops::default(),
        }
    }

    /// Queues an answer, after its store write when it has one in flight.
    fn submit(
        &mut self,
        msg: Message,
        seq: Option<u64>,
        mut pending: Pending,
        metrics: &crate::metrics::Metrics,
    ) {
        if pending.is_none() && self.awaiting.is_empty() {
            self.push(msg, seq, metrics);
            self.released.append(&mut pending.take_observed());
        } else {
            self.awaiting.push_back((pending, msg, seq));
        }
    }

    /// Releases the answers whose writes completed, in order.
    fn poll_awaiting(&mut self, cx: &mut std::task::Context<'_>, c: &Committer<'_>) {
        while let Some((pending, _, _)) = self.awaiting.front_mut() {
            let std::task::Poll::Ready(result) = pending.poll_committed(cx) else {
                break;
            };
            let Some((mut pending, msg, seq)) = self.awaiting.pop_front() else {
                break;
            };
            match result {
                Ok(()) => {
                    self.push(msg, seq, c.metrics);
                    self.released.append(&mut pending.take_observed());
                }
                Err(e) => {
                    let refused = Pending::failed(c.session, &e);
                    self.push(error_message(seq, refused.into()), seq, c.metrics);
                }
            }
        }
    }

    /// Queues a reply; a full queue drops it (the notice follows when there is room).
    fn push(&mut self, msg: Message, seq: Option<u64>, metrics: &crate::metrics::Metrics) {
        self.notice_if_room();
        if self.drops.pending > 0 || self.queue.len() >= self.depth {
            self.drops.add(seq);
            metrics.ws_dropped.inc();
        } else {
            self.queue.push_back(msg);
        }
    }

    /// Queues a control message unless the queue is full.
    fn push_control(&mut self, msg: Message) {
        if self.queue.len() < self.depth {
            self.queue.push_back(msg);
        }
    }

    /// Replaces everything queued by a close frame (answers still awaiting their store
    /// writes are not sent; their frames are recorded nonetheless when the writes commit).
    fn close_now(&mut self, frame: Option<CloseFrame>) {
        self.awaiting.clear();
        self.queue.clear();
        self.queue.push_back(Message::Close(frame));
    }

    fn notice_if_room(&mut self) {
        if self.drops.pending > 0 && self.queue.len() < self.depth {
            self.queue.push_back(self.drops.notice());
            self.drops.clear();
        }
    }

    /// Writes as much of the queue as the socket takes; `Err` when the socket failed.
    fn poll_write(
        &mut self,
        cx: &mut std::task::Context<'_>,
        ws: &mut WebSocket,
    ) -> Result<(), axum::Error> {
        use std::task::Poll;
        while !self.queue.is_empty() {
            match ws.poll_ready_unpin(cx) {
                Poll::Ready(Ok(())) => {
                    if let Some(m) = self.queue.pop_front() {
                        ws.start_send_unpin(m)?;
                        self.unflushed = true;
                    }
                    self.notice_if_room();
                }
                Poll::Ready(Err(e)) => return Err(e),
                Poll::Pending => break,
            }
        }
        if self.unflushed {
            match ws.poll_flush_unpin(cx) {
                Poll::Ready(Ok(())) => self.unflushed = false,
                Poll::Ready(Err(e)) => return Err(e),
                Poll::Pending => {}
            }
        }
        Ok(())
    }

    /// Ready once everything queued is written (or the socket failed).
    fn poll_drain(
        &mut self,
        cx: &mut std::task::Context<'_>,
        ws: &mut WebSocket,
    ) -> std::task::Poll<()> {
        match self.poll_write(cx, ws) {
            Err(_) => std::task::Poll::Ready(()),
            Ok(()) if self.queue.is_empty() && !self.unflushed => std::task::Poll::Ready(()),
            Ok(()) => std::task::Poll::Pending,
        }
    }

    /// Makes write progress, then reports the first event: a close request, the linger
    /// deadline (while closing) or a ping tick or a watchdog command (otherwise), an incoming
    /// message (unless `depth` answers are awaiting their store writes).
    #[allow(clippy::too_many_arguments)]
    fn poll_event(
        &mut self,
        cx: &mut std::task::Context<'_>,
        ws: &mut WebSocket,
        close_rx: &mut oneshot::Receiver<Option<CloseFrame>>,
        ping: &mut tokio::time::Interval,
        linger: Option<std::pin::Pin<&mut tokio::time::Sleep>>,
        committer: &Committer<'_>,
        command_changed: std::pin::Pin<&mut tokio::sync::futures::Notified<'_>>,
    ) -> std::task::Poll<Event> {
        use std::future::Future;
        use std::task::Poll;
        if !self.awaiting.is_empty() {
            self.poll_awaiting(cx, committer);
        }
        let written = self.poll_write(cx, ws);
        if !self.released.is_empty() {
            // After the answers went to the socket: observers' wake-ups cannot delay them.
            committer
                .session
                .publish(std::mem::take(&mut self.released));
        }
        if written.is_err() {
            return Poll::Ready(Event::WriteFailed);
        }
        match linger {
            Some(linger) => {
                if linger.poll(cx).is_ready() {
                    return Poll::Ready(Event::LingerOver);
                }
            }
            None => {
                // A oneshot must not be polled after it completed: remember that it did.
                if !self.watch_done
                    && let Poll::Ready(r) = std::pin::Pin::new(close_rx).poll(cx)
                {
                    self.watch_done = true;
                    if let Ok(frame) = r {
                        return Poll::Ready(Event::CloseRequested(frame));
                    }
                }
                if ping.poll_tick(cx).is_ready() {
                    return Poll::Ready(Event::Tick);
                }
                if command_changed.poll(cx).is_ready() {
                    return Poll::Ready(Event::CommandChanged);
                }
            }
        }
        if self.awaiting.len() >= self.depth {
            return Poll::Pending;
        }
        match ws.poll_next_unpin(cx) {
            Poll::Ready(Some(Ok(m))) => Poll::Ready(Event::Incoming(m)),
            Poll::Ready(Some(Err(e))) => Poll::Ready(Event::ReadFailed(e)),
            Poll::Ready(None) => Poll::Ready(Event::Ended),
            Poll::Pending => {
                self.read_idle = true;
                Poll::Pending
            }
        }
    }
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

/// Serialises a server message (one allocation sized for a typical reply).
fn encode(m: &WsServerMessage) -> Message {
    let mut buf = Vec::with_capacity(2048);
    let text = match serde_json::to_writer(&mut buf, m) {
        Ok(()) => String::from_utf8(buf).unwrap_or_default(),
        Err(_) => String::new(),
    };
    Message::Text(Utf8Bytes::from(text))
}

fn close_frame(code: u16, reason: &'static str) -> Option<CloseFrame> {
    Some(CloseFrame {
        code,
        reason: Utf8Bytes::from_static(reason),
    })
}

/// Executes client messages against the session.
struct Handler<'a> {
    app: &'a AppState,
    session: &'a Arc<Session>,
    covariance: bool,
    /// The origin of the arrival times given to `clock`.
    opened: Instant,
    /// `overload_deadline_ms` in s; `None`: every frame is stepped, however late.
    deadline: Option<f64>,
    /// The stream's clock (lateness of its frames).
    clock: StreamClock,
}

/// What a single frame came to, before its answer is encoded (as JSON or binary).
#[allow(clippy::large_enum_variant)] // built and encoded at once, never stored
enum Single {
    /// Stepped.
    Stepped(StepOutput),
    /// Read too late: answered `overloaded`, not stepped.
    Shed(WsOverloaded),
}

impl Handler<'_> {
    /// Parses and executes one message read at `arrival`; returns the answer, the `seq` it
    /// answers and the store write that must commit before the answer may be sent.
    fn handle(
        &mut self,
        text: &str,
        arrival: Instant,
        idle_seen: bool,
    ) -> (Message, Option<u64>, Pending) {
        let req: FrameMessage = match parse_json(text.as_bytes()) {
            Ok(r) => r,
            Err(e) => {
                let seq = serde_json::from_str::<SeqOnly>(text)
                    .ok()
                    .and_then(|s| s.seq);
                return (error_message(seq, e), seq, Pending::none());
            }
        };
        let seq = req.seq;
        let arrival = self.arrived(arrival, idle_seen);
        let (answer, pending) = self.execute(req, arrival).unwrap_or_else(|e| {
            let error = WsServerMessage::Error(WsError {
                seq,
                error: *e.problem,
            });
            (error, Pending::none())
        });
        (encode(&answer), seq, pending)
    }

    /// Reads one binary frame (`microswim.bin.v3`) at `arrival` and executes it as
    /// [`Handler::handle`] does a JSON `frame`: the same validation, overload rule and step.
    /// The answer is a binary `estimate` or `overloaded`, or a JSON `error`.
    fn handle_binary(
        &mut self,
        encoder: &mut ReplyEncoder,
        bytes: &[u8],
        arrival: Instant,
        idle_seen: bool,
    ) -> (Message, Option<u64>, Pending) {
        let (seq, frame) = match binary::decode_frame(bytes) {
            Ok(read) => read,
            Err(e) => {
                let seq = binary::frame_seq(bytes);
                return (error_message(seq, e.into()), seq, Pending::none());
            }
        };
        let arrival = self.arrived(arrival, idle_seen);
        match frame.validate().and_then(|f| self.single(seq, &f, arrival)) {
            Ok((Single::Stepped(out), pending)) => {
                let reply = EstimateReply::new(&out, self.covariance);
                (Message::Binary(encoder.estimate(seq, &reply)), seq, pending)
            }
            Ok((Single::Shed(o), pending)) => {
                (Message::Binary(encoder.overloaded(&o)), seq, pending)
            }
            Err(e) => (error_message(seq, e), seq, Pending::none()),
        }
    }

    /// The arrival time on the stream's clock (s since the stream opened), after telling the
    /// clock whether the stream paused (`idle_seen`: its socket was found empty since the
    /// last message).
    fn arrived(&mut self, arrival: Instant, idle_seen: bool) -> f64 {
        let arrival = arrival.saturating_duration_since(self.opened).as_secs_f64();
        if let Some(deadline) = self.deadline {
            let nothing_waited = idle_seen && !self.app.overload.server_behind(deadline);
            self.clock.note_pause(arrival, nothing_waited, deadline);
        }
        arrival
    }

    /// The `overloaded` answer to a message of `n` frames whose lateness is `lateness`, if
    /// that is past the deadline (counted; nothing else is touched).
    fn overloaded(&self, seq: Option<u64>, n: usize, lateness: f64) -> Option<WsOverloaded> {
        let deadline = self.deadline?;
        if lateness <= deadline {
            return None;
        }
        self.app.metrics.observe_overloaded(n as u64);
        let (command, frames) = self.session.in_force();
        Some(WsOverloaded {
            seq,
            frames,
            lateness,
            deadline,
            command: crate::api::dto::reply::CommandDto::new(&command),
        })
    }

    /// One validated frame, JSON or binary: answered `overloaded` if read too late, else
    /// stepped (the stream's clock then takes its time).
    fn single(
        &mut self,
        seq: Option<u64>,
        f: &FrameInput,
        arrival: f64,
    ) -> Result<(Single, Pending), ApiError> {
        if let Some(shed) = self.overloaded(seq, 1, self.clock.lateness(arrival, f.t)) {
            return Ok((Single::Shed(shed), Pending::none()));
        }
        let (out, pending) = self.session.step(f, &self.app.metrics)?;
        self.clock.commit(arrival, f.t);
        Ok((Single::Stepped(out), pending))
    }

    fn execute(
        &mut self,
        mut req: FrameMessage,
        arrival: f64,
    ) -> Result<(WsServerMessage, Pending), ApiError> {
        let app = self.app;
        let seq = req.seq;
        let op = req.op.ok_or_else(|| {
            ApiError::new(
                ProblemType::InvalidField,
                "missing field `op` (`frame`, `frames` or `reset`)",
                "op",
            )
        })?;
        let initial = req.initial.take();
        let unexpected = |field: &str, op: &str| {
            ApiError::new(
                ProblemType::InvalidField,
                format!("`{field}` is not a member of op `{op}`"),
                field,
            )
        };
        match op {
            WsOp::Frame | WsOp::Frames if initial.is_some() => Err(unexpected("initial", "frame")),
            WsOp::Frame if req.frames.is_some() => Err(unexpected("frames", "frame")),
            WsOp::Frames if req.frames.is_none() => Err(ApiError::new(
                ProblemType::InvalidField,
                "op `frames` needs `frames`",
                "frames",
            )),
            WsOp::Frame | WsOp::Frames => match req.into_frames(app.config.max_batch_frames)? {
                Frames::Single(f) => {
                    let (answer, pending) = self.single(seq, &f, arrival)?;
                    let reply = match answer {
                        Single::Stepped(out) => WsServerMessage::Estimate(WsEstimate {
                            seq,
                            reply: EstimateReply::new(&out, self.covariance),
                        }),
                        Single::Shed(o) => WsServerMessage::Overloaded(o),
                    };
                    Ok((reply, pending))
                }
                Frames::Batch(frames) => {
                    // A batch is one message, answered as a whole: its newest time counts.
                    let newest = frames.iter().map(|f| f.t).fold(f64::NEG_INFINITY, f64::max);
                    let lateness = self.clock.lateness(arrival, newest);
                    if let Some(shed) = self.overloaded(seq, frames.len(), lateness) {
                        return Ok((WsServerMessage::Overloaded(shed), Pending::none()));
                    }
                    let mut out = Vec::with_capacity(frames.len());
                    let pending = self.session.step_batch(&frames, &app.metrics, &mut out)?;
                    self.clock.commit(arrival, newest);
                    let reply = WsServerMessage::Estimates(WsEstimates {
                        seq,
                        results: out
                            .iter()
                            .map(|o| EstimateReply::new(o, self.covariance))
                            .collect(),
                    });
                    Ok((reply, pending))
                }
            },
            WsOp::Reset => {
                if !req.has_no_frame() {
                    return Err(unexpected("t", "reset"));
                }
                let initial = initial.as_ref().map(|i| i.resolve()).transpose()?;
                let pending = self.session.reset(initial.as_ref())?;
                // The client may restart its time with the estimator.
                self.clock.restart();
                app.metrics
                    .resets
                    .with_label_values(&[crate::metrics::reset_reason::CLIENT])
                    .inc();
                let reply = WsServerMessage::Reset(WsResetDone {
                    seq,
                    frames: self.session.snapshot().frames,
                });
                Ok((reply, pending))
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
