//! Wire types (serde + OpenAPI schemas) and their conversions to and from the core.
//! SI units throughout; nalgebra types never appear on the wire.

pub mod binary;
pub mod config;
pub mod control;
pub mod frame;
pub mod reply;
pub mod ws;

use crate::ids::SessionId;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

pub use config::{EstimatorRequest, InitialDto, SwimmerParamsDto, SwimmerRequest};
pub use frame::{FrameDto, FrameMessage, Frames, MeasurementRequest};
pub use reply::{BatchReply, EstimateReply};

use crate::api::problem::ApiError;
use crate::estimate::limits::PhysicalLimits;
use crate::estimate::robust::RobustConfig;
use crate::session::{Session, SessionSpec};

/// Body of `POST /v1/sessions`; every member is optional.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct CreateSession {
    /// Swimmer preset and overrides (default: the `default` preset).
    pub swimmer: SwimmerRequest,
    /// Estimator (default `{"kind": "ekf"}`).
    pub estimator: EstimatorRequest,
    /// Initial state and heading prior.
    pub initial: InitialDto,
    /// Robust wrapper (late frames, divergence reset, frozen-tracker detection).
    pub robust: RobustConfig,
    /// Tracking controller (reference trajectory, gains, input switch); null/absent: none,
    /// every command is "all tubes off".
    pub controller: Option<control::ControllerDto>,
    /// Physical bounds: the workspace (initial state inside it, readings outside it gated),
    /// largest speed and yaw rate, largest applied force, torque and amplitude (derived from
    /// the tubes when absent). Values beyond them are refused with 422 `implausible-value`.
    pub limits: PhysicalLimits,
}

impl CreateSession {
    /// The validated session configuration.
    pub fn resolve(&self) -> Result<SessionSpec, ApiError> {
        let (preset, params) = self.swimmer.resolve()?;
        let estimator = self.estimator.resolve()?;
        let initial = self.initial.resolve()?;
        let robust = self.robust;
        robust.validate()?;
        let controller = self
            .controller
            .as_ref()
            .map(|c| c.resolve(&params))
            .transpose()?;
        Ok(SessionSpec {
            preset,
            params,
            estimator,
            initial,
            robust,
            controller,
            limits: self.limits,
        })
    }
}

/// A session: its configuration, progress and latest reply.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct SessionDto {
    /// Session id.
    #[schema(value_type = uuid::Uuid)]
    pub id: SessionId,
    /// Swimmer parameters in use.
    pub swimmer: SwimmerParamsDto,
    /// Estimator settings in use.
    pub estimator: crate::estimate::EstimatorConfig,
    /// Initial state the estimator starts from (and resets to).
    pub initial: InitialDto,
    /// Robust wrapper settings in use.
    pub robust: RobustConfig,
    /// Controller settings (null: none).
    pub controller: Option<control::ControllerDto>,
    /// Counters of the robust wrapper since creation or the last reset.
    pub robust_counters: RobustCountersDto,
    /// Frames accepted so far.
    pub frames: u64,
    /// Client resets so far.
    pub resets: u64,
    /// CARE fallbacks so far.
    pub care_fallbacks: u64,
    /// A WebSocket stream is attached.
    pub streaming: bool,
    /// Seconds since creation.
    pub age_secs: f64,
    /// Seconds since the last request.
    pub idle_secs: f64,
    /// Physical-consistency warnings about the parameters (e.g. the thesis preset).
    pub warnings: Vec<String>,
    /// The latest reply (null before the first frame and after a reset).
    pub latest: Option<EstimateReply>,
    /// The command to apply now: the latest reply's, or all tubes off with `source:
    /// "watchdog"` once no frame arrived for the controller's `watchdog_secs`.
    pub command: reply::CommandDto,
    /// Seconds since the last accepted frame (null before the first).
    pub since_last_frame_secs: Option<f64>,
    /// Frames are recorded in the durable store (`/v1/recordings/{id}`).
    pub recorded: bool,
}

impl SessionDto {
    /// Describes `s`.
    pub fn new(s: &Session) -> Self {
        let spec = s.spec();
        let snap = s.snapshot();
        SessionDto {
            id: s.id(),
            swimmer: SwimmerParamsDto::new(spec.preset, &spec.params),
            estimator: s.estimator_config(),
            initial: spec.initial.into(),
            robust: spec.robust,
            controller: spec.controller.as_ref().map(control::ControllerDto::new),
            robust_counters: RobustCountersDto {
                late_accepted: snap.robust.late_accepted,
                too_late: snap.robust.too_late,
                resets: snap.robust.resets,
                stale_readings: snap.robust.stale_readings,
            },
            frames: snap.frames,
            resets: snap.resets,
            care_fallbacks: snap.care_fallbacks,
            streaming: s.is_streaming(),
            age_secs: s.age_secs(),
            idle_secs: s.idle_secs(),
            warnings: spec.params.consistency_warnings(),
            latest: snap.last.as_ref().map(|o| EstimateReply::new(o, false)),
            command: reply::CommandDto::new(&s.current_command()),
            since_last_frame_secs: s.since_last_frame_secs(),
            recorded: s.store().is_some(),
        }
    }
}

/// Counters of the robust wrapper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
pub struct RobustCountersDto {
    /// Late frames inserted into the rewind window.
    pub late_accepted: u64,
    /// Late frames refused as older than the window.
    pub too_late: u64,
    /// Divergence resets.
    pub resets: u64,
    /// Readings ignored as a frozen tracker.
    pub stale_readings: u64,
}

/// One line of the session list.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct SessionSummary {
    /// Session id.
    #[schema(value_type = uuid::Uuid)]
    pub id: SessionId,
    /// Estimator kind.
    pub kind: crate::estimate::EstimatorKind,
    /// Frames accepted.
    pub frames: u64,
    /// Time of the latest estimate, s.
    pub last_t: Option<f64>,
    /// A stream is attached (to this replica).
    pub streaming: bool,
    /// Seconds since the last request; null when another replica serves the session (shared
    /// PostgreSQL store).
    pub idle_secs: Option<f64>,
}

impl SessionSummary {
    /// Summarises `s`.
    pub fn new(s: &Session) -> Self {
        let snap = s.snapshot();
        SessionSummary {
            id: s.id(),
            kind: s.spec().estimator.kind(),
            frames: snap.frames,
            last_t: snap.last.as_ref().map(|o| o.estimate.t),
            streaming: s.is_streaming(),
            idle_secs: Some(s.idle_secs()),
        }
    }

    /// Summarises an open session another replica serves (or none does now), from its row
    /// in the shared store; `None` when its id or configuration no longer reads.
    pub fn from_row(row: &crate::store::SessionRow) -> Option<Self> {
        let stored = crate::session::StoredConfig::read(&row.config_json).ok()?;
        Some(SessionSummary {
            id: row.id.parse().ok()?,
            kind: stored.spec.estimator.kind(),
            frames: row.frames,
            last_t: row.last_t,
            streaming: false,
            idle_secs: None,
        })
    }
}

/// All sessions.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct SessionList {
    /// Number of sessions.
    pub count: usize,
    /// The cap.
    pub max_sessions: usize,
    /// Sessions, oldest first.
    pub sessions: Vec<SessionSummary>,
}

/// Body of `POST /v1/sessions/{id}/reset` (optional).
#[derive(Debug, Clone, Default, PartialEq, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ResetRequest {
    /// New initial state (default: the session's).
    pub initial: Option<InitialDto>,
}

/// Liveness / readiness answer.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct Health {
    /// `ok` (`/healthz`), `restoring` (`/healthz` while the store's sessions are being
    /// rebuilt after a start) or `ready` (`/readyz`).
    pub status: String,
    /// Live sessions.
    pub sessions: usize,
    /// The cap.
    pub max_sessions: usize,
}
