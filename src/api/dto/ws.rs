//! The WebSocket protocol of `/v1/sessions/{id}/stream`: JSON text messages with a
//! rosbridge-style envelope `{"op": …, "seq": …, …payload}`.
//!
//! Client → server: `frame` (one frame, fields inline), `frames` (an atomic batch), `reset`.
//! Server → client: `estimate` (answers `frame` with the same `seq`), `estimates` (answers
//! `frames`), `reset` (acknowledges), `error` (a problem document; the session is unchanged
//! and the connection stays open), `dropped` (replies dropped because the client reads too
//! slowly; sent before the next reply that fits), `command` (unsolicited: the safety watchdog
//! zeroed the command because no frame arrived within the controller's `watchdog_secs`),
//! `overloaded` (answers `frame` or `frames` read later than `overload_deadline_ms` behind the
//! stream's clock: not stepped, not recorded, the session unchanged; see
//! [`crate::api::overload`]).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::config::InitialDto;
use super::frame::FrameDto;
use super::reply::{CommandDto, EstimateReply};
use crate::api::problem::Problem;

/// Client operations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum WsOp {
    /// One frame.
    Frame,
    /// A batch.
    Frames,
    /// Re-initialise the estimator.
    Reset,
}

/// Just the `seq` of a message that failed to parse (to echo it in the error).
#[derive(Debug, Deserialize)]
pub struct SeqOnly {
    /// Sequence number.
    #[serde(default)]
    pub seq: Option<u64>,
}

/// `{"op": "frame", "seq": n, "t": …, "x": …}`: a frame ([`FrameDto`]'s members) with `seq`.
#[derive(Debug, Clone, Serialize)]
pub struct WsFrame {
    /// Sequence number, echoed in the answer.
    pub seq: Option<u64>,
    /// The frame, inline.
    #[serde(flatten)]
    pub frame: FrameDto,
}

/// `FrameDto`'s schema plus `seq`, open to the envelope's `op` (which `WsClientMessage` adds).
impl utoipa::PartialSchema for WsFrame {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::RefOr;
        use utoipa::openapi::schema::Schema;
        let mut schema = <FrameDto as utoipa::PartialSchema>::schema();
        if let RefOr::T(Schema::Object(o)) = &mut schema {
            o.additional_properties = None;
            o.description = Some(
                "`{\"op\": \"frame\", \"seq\": n, \"t\": …, \"x\": …}`: a frame (`FrameDto`'s members) with `seq`."
                    .into(),
            );
            let seq = utoipa::openapi::schema::ObjectBuilder::new()
                .schema_type(utoipa::openapi::schema::SchemaType::from_iter([
                    utoipa::openapi::schema::Type::Integer,
                    utoipa::openapi::schema::Type::Null,
                ]))
                .format(Some(utoipa::openapi::schema::SchemaFormat::KnownFormat(
                    utoipa::openapi::schema::KnownFormat::Int64,
                )))
                .minimum(Some(0))
                .description(Some("Sequence number, echoed in the answer."));
            o.properties.insert("seq".into(), seq.into());
        }
        schema
    }
}

impl ToSchema for WsFrame {
    fn schemas(
        schemas: &mut Vec<(
            String,
            utoipa::openapi::RefOr<utoipa::openapi::schema::Schema>,
        )>,
    ) {
        <FrameDto as ToSchema>::schemas(schemas);
    }
}

/// `{"op": "frames", "seq": n, "frames": [...]}`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct WsFrames {
    /// Sequence number.
    pub seq: Option<u64>,
    /// The batch (atomic).
    pub frames: Vec<FrameDto>,
}

/// `{"op": "reset", "seq": n, "initial": {...}}`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct WsReset {
    /// Sequence number.
    pub seq: Option<u64>,
    /// New initial state (default: the session's).
    pub initial: Option<InitialDto>,
}

/// Messages a client sends.
#[derive(Debug, Clone, Serialize, ToSchema)]
#[serde(tag = "op", rename_all = "lowercase")]
pub enum WsClientMessage {
    /// One frame.
    Frame(WsFrame),
    /// A batch.
    Frames(WsFrames),
    /// Reset.
    Reset(WsReset),
}

/// `{"op": "estimate", "seq": n, "t": …, "estimate": …, "command": …, "diagnostics": …}`.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct WsEstimate {
    /// The `seq` of the frame.
    pub seq: Option<u64>,
    /// The reply, inline.
    #[serde(flatten)]
    pub reply: EstimateReply,
}

/// `{"op": "estimates", "seq": n, "results": [...]}`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct WsEstimates {
    /// The `seq` of the batch.
    pub seq: Option<u64>,
    /// One reply per frame.
    pub results: Vec<EstimateReply>,
}

/// `{"op": "error", "seq": n, "error": {problem}}`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct WsError {
    /// The `seq` of the refused message (null if it could not be read).
    pub seq: Option<u64>,
    /// What was wrong (RFC 9457 problem document).
    pub error: Problem,
}

/// `{"op": "dropped", "count": n, …}`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct WsDropped {
    /// Replies dropped since the previous notice.
    pub count: u64,
    /// `seq` of the first dropped reply.
    pub first_seq: Option<u64>,
    /// `seq` of the last dropped reply.
    pub last_seq: Option<u64>,
    /// Replies dropped on this connection so far.
    pub total: u64,
}

/// `{"op": "reset", "seq": n, "frames": n}`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct WsResetDone {
    /// The `seq` of the reset.
    pub seq: Option<u64>,
    /// Frames accepted by the session so far.
    pub frames: u64,
}

/// `{"op": "command", "command": {...}, "reason": "…"}`: the command changed without a frame
/// (the safety watchdog); apply it now.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct WsCommand {
    /// The command now in force (all tubes off, `source: "watchdog"`).
    pub command: CommandDto,
    /// Why it changed.
    pub reason: String,
    /// Frames accepted by the session so far.
    pub frames: u64,
}

/// `{"op": "overloaded", "seq": n, "frames": n, "lateness": s, "deadline": s, "command": {...}}`:
/// the answer to a `frame` or `frames` message that was read more than `deadline` late (the
/// server is behind; docs/api.md#overload). It is **not an acknowledgement**: the frames were
/// not stepped, not recorded and change nothing (`frames` is the session's count, as before);
/// resend them or skip them. `command` is the command in force, by the same safety rules as
/// for any interval without a new estimate: the last issued command, or all tubes off
/// (`source: "watchdog"`) once no frame was stepped for the controller's `watchdog_secs`.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct WsOverloaded {
    /// The `seq` of the frame or batch.
    pub seq: Option<u64>,
    /// Frames accepted by the session so far (unchanged by this message).
    pub frames: u64,
    /// How late the message was when the server read it, s.
    pub lateness: f64,
    /// The deadline it missed (`overload_deadline_ms`), s.
    pub deadline: f64,
    /// The command in force (not a new one).
    pub command: CommandDto,
}

/// Messages the server sends.
#[derive(Debug, Clone, Serialize, ToSchema)]
#[serde(tag = "op", rename_all = "lowercase")]
#[allow(clippy::large_enum_variant)] // built and serialised at once, never stored
pub enum WsServerMessage {
    /// Answer to `frame`.
    Estimate(WsEstimate),
    /// Answer to `frames`.
    Estimates(WsEstimates),
    /// Answer to `reset`.
    Reset(WsResetDone),
    /// A refused message; nothing changed.
    Error(WsError),
    /// Replies dropped for a slow reader.
    Dropped(WsDropped),
    /// The command changed without a frame (safety watchdog).
    Command(WsCommand),
    /// A `frame` or `frames` answered without a step: read too late (the server is behind).
    Overloaded(WsOverloaded),
}
