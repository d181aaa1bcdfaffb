//! `GET /v1/sessions/{id}/watch`: read-only observers of a session (dashboards, loggers).
//!
//! Any number of observers may watch one session while its producer streams into it. Each
//! accepted step and each watchdog command reaches every observer through the session's
//! bounded ring ([`crate::session::WATCH_QUEUE`] messages): the producer never waits for an
//! observer, and an observer that falls behind loses the oldest messages and is told how many
//! (`{"op": "missed", "count": n}`, counted in `microswim_watch_missed_total`). Observers'
//! messages are ignored; a viewer key may watch. Close codes as for the stream: 1000 session
//! deleted or expired, 1001 shutting down, 1008 keepalive timeout.

use std::sync::Arc;

use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{CloseFrame, Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, Query, State};
use axum::response::Response;
use serde::Serialize;
use tokio::sync::broadcast::error::RecvError;
use utoipa::ToSchema;

use super::auth::{Caller, StreamQuery};
use super::dto::EstimateReply;
use super::dto::reply::CommandDto;
use super::problem::{ApiError, Problem};
use super::ws::close_code;
use crate::app::AppState;
use crate::session::{Observed, ObservedStep, Session};

/// A frame's readings as received.
#[derive(Debug, Clone, Copy, Serialize, ToSchema)]
pub struct MeasurementDto {
    /// x, m.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub x: Option<f64>,
    /// y, m.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub y: Option<f64>,
    /// ẋ, m/s.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vx: Option<f64>,
    /// ẏ, m/s.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vy: Option<f64>,
}

/// What an observer receives.
#[derive(Debug, Clone, Serialize, ToSchema)]
#[serde(tag = "op", rename_all = "lowercase")]
pub enum WatchMessage {
    /// An accepted frame: `frame` is the session's frame count with it.
    Estimate {
        /// Frames accepted by the session so far, this one included.
        frame: u64,
        /// The frame's readings as received (m, m/s; absent when not in the frame).
        measurement: MeasurementDto,
        /// The reply the producer got.
        #[serde(flatten)]
        reply: Box<EstimateReply>,
    },
    /// The watchdog zeroed the command (no frame in time).
    Command {
        /// The command now in force.
        command: CommandDto,
    },
    /// This observer fell behind and lost `count` messages (the oldest).
    Missed {
        /// Messages lost since the previous notice.
        count: u64,
    },
}

/// Watch a session read-only: every estimate and command, for any number of observers.
///
/// Upgrade to a WebSocket; the server sends `WatchMessage`s and ignores what the client
/// sends. A slow observer loses the oldest messages and gets `{"op": "missed", "count": n}`;
/// the producer is never slowed. Browsers: a ticket from `POST …/stream-ticket` as
/// `?ticket=`.
#[utoipa::path(
    get, path = "/v1/sessions/{id}/watch", tag = "stream",
    params(("id" = String, Path, description = "Session id (UUID)"), StreamQuery),
    responses(
        (status = 101, description = "Switching Protocols: `WatchMessage`s follow"),
        (status = 400, description = "Not a valid WebSocket upgrade request", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown session", body = Problem, content_type = "application/problem+json"),
        (status = 426, description = "Upgrade required", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Shutting down", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn watch(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
    Query(q): Query<StreamQuery>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let (session, ws) = match super::ws::upgrade_of(&app, &caller, &id, ws).await {
        Ok(both) => both,
        Err(answer) => return Ok(answer),
    };
    // Subscribed before the upgrade completes: nothing after this answer is missed.
    let rx = session.watch();
    let tracker = app.tracker.clone();
    Ok(ws
        .max_message_size(app.config.max_ws_message_bytes)
        .on_upgrade(move |socket| {
            tracker.track_future(observe(socket, session, app, rx, q.covariance))
        }))
}

fn text(m: &WatchMessage) -> Message {
    Message::Text(Utf8Bytes::from(
        serde_json::to_string(m).unwrap_or_default(),
    ))
}

/// A step's message, encoded once per variant for all observers of the session.
fn step_text(o: &ObservedStep, covariance: bool) -> Message {
    let bytes = o.encoded[usize::from(covariance)].get_or_init(|| {
        let m = WatchMessage::Estimate {
            frame: o.out.frame,
            measurement: MeasurementDto {
                x: o.z.x,
                y: o.z.y,
                vx: o.z.vx,
                vy: o.z.vy,
            },
            reply: Box::new(EstimateReply::new(&o.out, covariance)),
        };
        serde_json::to_vec(&m).unwrap_or_default().into()
    });
    // Valid UTF-8 by construction (serde_json's output); the check is a linear scan.
    Message::Text(Utf8Bytes::try_from(bytes.clone()).unwrap_or_default())
}

fn close(code: u16, reason: &'static str) -> Message {
    Message::Close(Some(CloseFrame {
        code,
        reason: Utf8Bytes::from_static(reason),
    }))
}

async fn observe(
    mut socket: WebSocket,
    session: Arc<Session>,
    app: AppState,
    mut rx: tokio::sync::broadcast::Receiver<Observed>,
    covariance: bool,
) {
    app.metrics.watchers.inc();
    let every = app.config.ws_ping_interval();
    let mut ping = tokio::time::interval_at(tokio::time::Instant::now() + every, every);
    let mut last_rx = tokio::time::Instant::now();
    let (deleted, shutdown) = (session.closed().clone(), app.shutdown.clone());
    loop {
        let out = tokio::select! {
            r = rx.recv() => match r {
                Ok(Observed::Step(o)) => step_text(&o, covariance),
                Ok(Observed::Command(c)) => text(&WatchMessage::Command {
                    command: CommandDto::new(&c),
                }),
                Err(RecvError::Lagged(n)) => {
                    app.metrics.watch_missed.inc_by(n);
                    text(&WatchMessage::Missed { count: n })
                }
                Err(RecvError::Closed) => close(close_code::NORMAL, "session deleted or expired"),
            },
            m = socket.recv() => match m {
                Some(Ok(Message::Close(_)) | Err(_)) | None => break,
                Some(Ok(_)) => {
                    last_rx = tokio::time::Instant::now();
                    continue;
                }
            },
            _ = ping.tick() => {
                if last_rx.elapsed() > 3 * every {
                    close(close_code::POLICY, "keepalive timeout")
                } else {
                    Message::Ping(axum::body::Bytes::from_static(b"keepalive"))
                }
            }
            () = deleted.cancelled() => {
                let (code, why) = super::ws::session_ended(&session);
                close(code, why)
            }
            () = shutdown.cancelled() => close(close_code::GOING_AWAY, "server shutting down"),
        };
        let closing = matches!(out, Message::Close(_));
        if socket.send(out).await.is_err() || closing {
            break;
        }
    }
    app.metrics.watchers.dec();
}
