//! Wire types of what a frame produces: estimate, command and diagnostics (SI).

use serde::Serialize;
use utoipa::ToSchema;

use super::frame::AmplitudesDto;
use crate::estimate::{ChannelOutcome, GainMethod};
use crate::session::command::{TorqueGate, TorqueSign};
use crate::session::{AppliedSource, CommandSource, StepOutput};

/// Standard deviations of the estimate (SI).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct StdDto {
    /// σ of x, m.
    pub x: f64,
    /// σ of y, m.
    pub y: f64,
    /// σ of φ, rad.
    pub phi: f64,
    /// σ of ẋ, m/s.
    pub vx: f64,
    /// σ of ẏ, m/s.
    pub vy: f64,
    /// σ of φ̇, rad/s.
    pub omega: f64,
}

/// The state estimate after a frame (SI).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct EstimateDto {
    /// x, m.
    pub x: f64,
    /// y, m.
    pub y: f64,
    /// Heading wrapped to (−π, π], rad.
    pub phi: f64,
    /// Heading unwrapped (continuous over turns), rad.
    pub phi_unwrapped: f64,
    /// ẋ, m/s.
    pub vx: f64,
    /// ẏ, m/s.
    pub vy: f64,
    /// φ̇, rad/s.
    pub omega: f64,
    /// Standard deviations.
    pub std: StdDto,
    /// Full 6×6 covariance, row-major, state order [x, vx, y, vy, phi, omega] (SI); present
    /// only when requested with `?covariance=true`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub covariance: Option<[[f64; 6]; 6]>,
    /// False while heading is unobservable (thrust off or the swimmer too slow).
    pub heading_observable: bool,
}

/// Who produced the command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum CommandSourceDto {
    /// No controller: every tube off.
    None,
    /// The session's tracking controller.
    Controller,
}

/// Which torque set the switch holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum TorqueSignDto {
    /// Counter-clockwise set.
    Ccw,
    /// Clockwise set.
    Cw,
}

/// Whether the torque tubes are driven.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum TorqueGateDto {
    /// The selected set delivers the commanded torque.
    Active,
    /// |τ| below the deadband: both sets off.
    Deadband,
    /// τ opposes the held sign within the hysteresis band: both sets off.
    Hysteresis,
}

/// Drive frequency per tube set, Hz.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct FrequenciesDto {
    /// Forward tube, Hz.
    pub fwd: f64,
    /// Counter-clockwise set, Hz.
    pub ccw: f64,
    /// Clockwise set, Hz.
    pub cw: f64,
}

/// What the allocation had to give up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
pub struct SaturationDto {
    /// Negative thrust was commanded; the forward tube cannot reverse.
    pub thrust_clipped_negative: bool,
    /// Forward amplitude clipped.
    pub fwd: bool,
    /// Counter-clockwise amplitude clipped.
    pub ccw: bool,
    /// Clockwise amplitude clipped.
    pub cw: bool,
}

/// The command for the interval until the next frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct CommandDto {
    /// Producer.
    pub source: CommandSourceDto,
    /// Thrust the amplitudes deliver, N.
    pub force: f64,
    /// Torque the amplitudes deliver, N·m.
    pub torque: f64,
    /// Torque sign held by the input switch.
    pub sign: TorqueSignDto,
    /// Torque gate.
    pub torque_gate: TorqueGateDto,
    /// Amplitudes, m.
    pub amplitudes: AmplitudesDto,
    /// Frequencies, Hz.
    pub frequencies: FrequenciesDto,
    /// Saturation flags.
    pub saturated: SaturationDto,
}

/// Outcome of one measurement channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ChannelOutcomeDto {
    /// Not in the frame (or velocities disabled).
    Absent,
    /// Fused.
    Accepted,
    /// Rejected by the χ² gate.
    Gated,
    /// Accepted after repeated gating, with the covariance inflated.
    Reacquired,
}

impl From<ChannelOutcome> for ChannelOutcomeDto {
    fn from(c: ChannelOutcome) -> Self {
        match c {
            ChannelOutcome::Absent => Self::Absent,
            ChannelOutcome::Accepted => Self::Accepted,
            ChannelOutcome::Gated => Self::Gated,
            ChannelOutcome::Reacquired => Self::Reacquired,
        }
    }
}

/// Outcome per channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
pub struct ChannelsDto {
    /// x.
    pub x: ChannelOutcomeDto,
    /// y.
    pub y: ChannelOutcomeDto,
    /// ẋ.
    pub vx: ChannelOutcomeDto,
    /// ẏ.
    pub vy: ChannelOutcomeDto,
}

/// Normalised innovation ν/√s per channel (0 when absent).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct InnovationDto {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// ẋ.
    pub vx: f64,
    /// ẏ.
    pub vy: f64,
}

/// A measurement channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ChannelDto {
    /// x.
    X,
    /// y.
    Y,
    /// ẋ.
    Vx,
    /// ẏ.
    Vy,
}

/// Where the gain of a step came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum GainDto {
    /// First frame: update from the prior.
    Initial,
    /// EKF Jacobian propagation.
    EkfJacobian,
    /// SDC combination propagation.
    SdcPropagated,
    /// Filter-form CARE solved this frame.
    SdcCare,
    /// The CARE had no verified solution; P was propagated instead.
    SdcCareFallback,
}

impl From<GainMethod> for GainDto {
    fn from(g: GainMethod) -> Self {
        match g {
            GainMethod::Initial => Self::Initial,
            GainMethod::EkfJacobian => Self::EkfJacobian,
            GainMethod::SdcPropagated => Self::SdcPropagated,
            GainMethod::SdcCare => Self::SdcCare,
            GainMethod::SdcCareFallback => Self::SdcCareFallback,
        }
    }
}

/// Statistics of a CARE solve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct CareDto {
    /// Iterations.
    pub iterations: u32,
    /// Relative residual.
    pub residual: f64,
    /// The warm Newton–Kleinman path sufficed.
    pub warm: bool,
}

/// Origin of the applied input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AppliedSourceDto {
    /// Given in the frame.
    Frame,
    /// The session's last issued command.
    LastCommand,
}

/// The input used for the prediction up to this frame (SI).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct AppliedOutDto {
    /// Thrust, N.
    pub force: f64,
    /// Torque, N·m.
    pub torque: f64,
    /// Origin.
    pub source: AppliedSourceDto,
}

/// Filter diagnostics of one frame.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct DiagnosticsDto {
    /// Normalised innovation squared over the fused channels.
    pub nis: f64,
    /// Fused channels (degrees of freedom of `nis`).
    pub nis_dof: u8,
    /// Outcome per channel.
    pub channels: ChannelsDto,
    /// Channels rejected by the χ² gate in this frame.
    pub gated: Vec<ChannelDto>,
    /// Normalised innovations.
    pub normalized_innovation: InnovationDto,
    /// Gain method.
    pub gain: GainDto,
    /// CARE statistics when a CARE was solved.
    pub care: Option<CareDto>,
    /// This frame fell back from the CARE to propagation.
    pub care_fallback: bool,
    /// CARE fallbacks of the session so far.
    pub care_fallbacks: u64,
    /// Input used for the prediction.
    pub applied: AppliedOutDto,
}

/// Everything a frame produces.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct EstimateReply {
    /// Time of the estimate, s.
    pub t: f64,
    /// Frames accepted by the session so far, this one included.
    pub frame: u64,
    /// State estimate.
    pub estimate: EstimateDto,
    /// Command for the next interval.
    pub command: CommandDto,
    /// Diagnostics.
    pub diagnostics: DiagnosticsDto,
}

/// The replies of a batch, in order.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct BatchReply {
    /// One reply per frame.
    pub results: Vec<EstimateReply>,
}

impl EstimateReply {
    /// The wire form of a step; `covariance` adds the full matrix.
    pub fn new(o: &StepOutput, covariance: bool) -> Self {
        let e = &o.estimate;
        let s = e.std();
        let c = &o.command;
        let channels = e.channels.map(ChannelOutcomeDto::from);
        let names = [ChannelDto::X, ChannelDto::Y, ChannelDto::Vx, ChannelDto::Vy];
        let gated = e
            .channels
            .iter()
            .zip(names)
            .filter(|(c, _)| **c == ChannelOutcome::Gated)
            .map(|(_, n)| n)
            .collect();
        let ni = e.normalized_innovation;
        EstimateReply {
            t: e.t,
            frame: o.frame,
            estimate: EstimateDto {
                x: e.state[0],
                y: e.state[2],
                phi: e.phi_wrapped(),
                phi_unwrapped: e.state[4],
                vx: e.state[1],
                vy: e.state[3],
                omega: e.state[5],
                std: StdDto {
                    x: s[0],
                    y: s[2],
                    phi: s[4],
                    vx: s[1],
                    vy: s[3],
                    omega: s[5],
                },
                covariance: covariance.then(|| {
                    std::array::from_fn(|i| std::array::from_fn(|j| e.covariance[(i, j)]))
                }),
                heading_observable: e.heading_observable,
            },
            command: CommandDto {
                source: match c.source {
                    CommandSource::None => CommandSourceDto::None,
                    CommandSource::Controller => CommandSourceDto::Controller,
                },
                force: c.delivered.force,
                torque: c.delivered.torque,
                sign: match c.sign {
                    TorqueSign::Ccw => TorqueSignDto::Ccw,
                    TorqueSign::Cw => TorqueSignDto::Cw,
                },
                torque_gate: match c.torque_gate {
                    TorqueGate::Active => TorqueGateDto::Active,
                    TorqueGate::Deadband => TorqueGateDto::Deadband,
                    TorqueGate::Hysteresis => TorqueGateDto::Hysteresis,
                },
                amplitudes: AmplitudesDto {
                    fwd: c.amplitudes.fwd,
                    ccw: c.amplitudes.ccw,
                    cw: c.amplitudes.cw,
                },
                frequencies: FrequenciesDto {
                    fwd: c.frequencies.fwd,
                    ccw: c.frequencies.ccw,
                    cw: c.frequencies.cw,
                },
                saturated: SaturationDto {
                    thrust_clipped_negative: c.saturated.thrust_clipped_negative,
                    fwd: c.saturated.fwd,
                    ccw: c.saturated.ccw,
                    cw: c.saturated.cw,
                },
            },
            diagnostics: DiagnosticsDto {
                nis: e.nis,
                nis_dof: e.nis_dof,
                channels: ChannelsDto {
                    x: channels[0],
                    y: channels[1],
                    vx: channels[2],
                    vy: channels[3],
                },
                gated,
                normalized_innovation: InnovationDto {
                    x: ni[0],
                    y: ni[1],
                    vx: ni[2],
                    vy: ni[3],
                },
                gain: e.gain.into(),
                care: e.care.map(|c| CareDto {
                    iterations: c.iterations,
                    residual: c.residual,
                    warm: c.warm,
                }),
                care_fallback: e.gain == GainMethod::SdcCareFallback,
                care_fallbacks: o.care_fallbacks,
                applied: AppliedOutDto {
                    force: o.applied.force,
                    torque: o.applied.torque,
                    source: match o.applied_source {
                        AppliedSource::Frame => AppliedSourceDto::Frame,
                        AppliedSource::LastCommand => AppliedSourceDto::LastCommand,
                    },
                },
            },
        }
    }
}

/// The answer of `POST /v1/sessions/{id}/measurements`: a reply for a frame, `results` for a
/// batch.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[serde(untagged)]
#[allow(clippy::large_enum_variant)] // built and serialised at once, never stored
pub enum MeasurementReply {
    /// Answer to one frame.
    Frame(EstimateReply),
    /// Answer to a batch.
    Batch(BatchReply),
}
