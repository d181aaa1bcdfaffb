//! Wire types of what a frame produces: estimate, command and diagnostics (SI).

use serde::Serialize;
use utoipa::ToSchema;

use super::frame::AmplitudesDto;
use crate::estimate::robust::{Health, ResetReason};
use crate::estimate::{ChannelOutcome, GainMethod};
use crate::model::StateIndex;
use crate::session::command::{TorqueGate, TorqueSign};
use crate::session::{AppliedSource, Command, CommandSource, StepOutput};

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
    /// Online calibration: each estimated gain (1 = the model) with the σ of its logarithm;
    /// absent when the session calibrates nothing, a gain absent when it is not estimated.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calibration: Option<crate::estimate::CalibrationEstimate>,
}

/// Who produced the command.
// The wire names are `CommandSource::as_str`'s (tested below).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum CommandSourceDto {
    /// No controller: every tube off.
    None,
    /// The session's tracking controller.
    Controller,
    /// The controller refused this frame (see `diagnostics.controller_error`): all tubes off.
    ControllerFailed,
    /// Safety hold: the estimate's health is `lost` or `diverged`; all tubes off until it
    /// recovers.
    Unhealthy,
    /// Safety watchdog: no frame within the session's `watchdog_secs`; all tubes off until
    /// the next frame.
    Watchdog,
}

/// Tracking errors of a controlled frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct TrackingDto {
    /// The reference position `[x, y]` at this frame, m (JSON only: the binary encoding
    /// does not carry it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reference: Option<[f64; 2]>,
    /// Distance of the estimate from the reference, m.
    pub position_error: f64,
    /// Heading error wrapped to (−π, π], rad (0 for `hold`).
    pub heading_error: f64,
    /// The law asked for negative thrust and got 0.
    pub thrust_clipped: bool,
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
    /// Tracking errors (null without a controller).
    pub tracking: Option<TrackingDto>,
}

impl CommandDto {
    /// The wire form of a command.
    pub fn new(c: &Command) -> Self {
        CommandDto {
            source: match c.source {
                CommandSource::None => CommandSourceDto::None,
                CommandSource::Controller => CommandSourceDto::Controller,
                CommandSource::ControllerFailed => CommandSourceDto::ControllerFailed,
                CommandSource::Unhealthy => CommandSourceDto::Unhealthy,
                CommandSource::Watchdog => CommandSourceDto::Watchdog,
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
            tracking: c.tracking.map(|t| TrackingDto {
                reference: Some(t.reference),
                position_error: t.position_error,
                heading_error: t.heading_error,
                thrust_clipped: t.thrust_clipped,
            }),
        }
    }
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

/// The channels rejected by the χ² gate in a frame, in the order x, y, vx, vy: a list on the
/// wire, kept as the channels' outcomes, so that building a reply allocates nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GatedDto(ChannelsDto);

impl GatedDto {
    /// The gated channels among `channels`.
    pub fn of(channels: ChannelsDto) -> Self {
        GatedDto(channels)
    }

    /// The gated channels, in order.
    pub fn iter(&self) -> impl Iterator<Item = ChannelDto> {
        let c = self.0;
        [
            (c.x, ChannelDto::X),
            (c.y, ChannelDto::Y),
            (c.vx, ChannelDto::Vx),
            (c.vy, ChannelDto::Vy),
        ]
        .into_iter()
        .filter(|(o, _)| *o == ChannelOutcomeDto::Gated)
        .map(|(_, n)| n)
    }

    /// No channel was gated.
    pub fn is_empty(&self) -> bool {
        self.iter().next().is_none()
    }
}

impl Serialize for GatedDto {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(self.iter())
    }
}

/// Normalised innovation ν/√s per channel (0 when absent; null when it exceeds the range of
/// f64, as for an absurd reading such as y = 1e308 m, which is gated).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct InnovationDto {
    /// x.
    pub x: Option<f64>,
    /// y.
    pub y: Option<f64>,
    /// ẋ.
    pub vx: Option<f64>,
    /// ẏ.
    pub vy: Option<f64>,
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
    /// No prediction: the first frame, or the other transducer's reading at the previous
    /// frame's time.
    UpdateOnly,
    /// EKF Jacobian propagation.
    EkfJacobian,
    /// SDC combination propagation.
    SdcPropagated,
    /// Filter-form CARE solved this frame.
    SdcCare,
    /// The CARE had no verified solution; P was propagated instead.
    SdcCareFallback,
    /// P from the unscented transform (UKF).
    Unscented,
}

impl From<GainMethod> for GainDto {
    fn from(g: GainMethod) -> Self {
        match g {
            GainMethod::UpdateOnly => Self::UpdateOnly,
            GainMethod::EkfJacobian => Self::EkfJacobian,
            GainMethod::SdcPropagated => Self::SdcPropagated,
            GainMethod::SdcCare => Self::SdcCare,
            GainMethod::SdcCareFallback => Self::SdcCareFallback,
            GainMethod::Unscented => Self::Unscented,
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

/// Session health derived from the innovations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum HealthDto {
    /// Innovations consistent with the noise model.
    Ok,
    /// Inconsistent NIS window, gated or stale channels.
    Degraded,
    /// No accepted measurement for longer than `robust.lost_after`.
    Lost,
    /// The filter diverged this frame and was re-initialised.
    Diverged,
}

/// Why the filter was re-initialised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ResetReasonDto {
    /// A step produced non-finite numbers or an indefinite covariance.
    Numerical,
    /// The windowed NIS was far above its bound.
    NisExplosion,
}

/// Windowed NIS statistics with two-sided 99 % χ² bounds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct NisWindowDto {
    /// Mean NIS per fused channel over the window.
    pub mean: f64,
    /// Lower bound of the mean for a consistent filter.
    pub lower: f64,
    /// Upper bound (null while the window is empty).
    pub upper: Option<f64>,
    /// Degrees of freedom in the window.
    pub dof: u32,
    /// `lower ≤ mean ≤ upper`.
    pub consistent: bool,
}

/// Axes whose reading was ignored as a frozen tracker.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
pub struct StaleDto {
    /// x repeated the same value too often.
    pub x: bool,
    /// y repeated the same value too often.
    pub y: bool,
}

/// Readings dropped as physically implausible (`limits`): not fused, the frame's time and
/// input still counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
pub struct ImplausibleDto {
    /// x (and ẋ) outside the workspace.
    pub x: bool,
    /// y (and ẏ) outside the workspace.
    pub y: bool,
    /// A velocity reading beyond `limits.max_speed`.
    pub velocity: bool,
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
    #[schema(value_type = Vec<ChannelDto>)]
    pub gated: GatedDto,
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
    /// Scale of the process noise (innovation-adaptive; 1 = as configured, above 1 while the
    /// innovations say the model is off: health is then `degraded`).
    pub noise_scale: f64,
    /// Factor by which the covariance this frame's prediction started from was faded
    /// (innovation-bias fading: the position innovations' mean over the adaptive window was off
    /// zero; 1 = not faded).
    pub fading: f64,
    /// Input used for the prediction.
    pub applied: AppliedOutDto,
    /// Session health.
    pub health: HealthDto,
    /// A late frame was inserted and the rewind window re-run.
    pub revised: bool,
    /// Set when the filter diverged and was re-initialised this frame.
    pub reset: Option<ResetReasonDto>,
    /// NIS consistency window.
    pub nis_window: NisWindowDto,
    /// Readings ignored as a frozen tracker.
    pub stale: StaleDto,
    /// Readings dropped as physically implausible.
    pub implausible: ImplausibleDto,
    /// Why the controller refused this frame (the estimate stands; all tubes off).
    pub controller_error: Option<String>,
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
        let channels = ChannelsDto {
            x: channels[0],
            y: channels[1],
            vx: channels[2],
            vy: channels[3],
        };
        let ni = e.normalized_innovation;
        EstimateReply {
            t: e.t,
            frame: o.frame,
            estimate: EstimateDto {
                x: e.state[StateIndex::X],
                y: e.state[StateIndex::Y],
                phi: e.phi_wrapped(),
                phi_unwrapped: e.state[StateIndex::PHI],
                vx: e.state[StateIndex::VX],
                vy: e.state[StateIndex::VY],
                omega: e.state[StateIndex::OMEGA],
                std: StdDto {
                    x: s[StateIndex::X],
                    y: s[StateIndex::Y],
                    phi: s[StateIndex::PHI],
                    vx: s[StateIndex::VX],
                    vy: s[StateIndex::VY],
                    omega: s[StateIndex::OMEGA],
                },
                covariance: covariance.then(|| {
                    std::array::from_fn(|i| std::array::from_fn(|j| e.covariance[(i, j)]))
                }),
                heading_observable: e.heading_observable,
                calibration: e.calibration,
            },
            command: CommandDto::new(c),
            diagnostics: DiagnosticsDto {
                nis: e.nis,
                nis_dof: e.nis_dof,
                channels,
                gated: GatedDto::of(channels),
                normalized_innovation: {
                    let finite = |v: f64| v.is_finite().then_some(v);
                    InnovationDto {
                        x: finite(ni[0]),
                        y: finite(ni[1]),
                        vx: finite(ni[2]),
                        vy: finite(ni[3]),
                    }
                },
                gain: e.gain.into(),
                care: e.care.map(|c| CareDto {
                    iterations: c.iterations,
                    residual: c.residual,
                    warm: c.warm,
                }),
                care_fallback: e.gain == GainMethod::SdcCareFallback,
                care_fallbacks: o.care_fallbacks,
                noise_scale: e.noise_scale,
                fading: e.fading,
                applied: AppliedOutDto {
                    force: o.applied.force,
                    torque: o.applied.torque,
                    source: match o.applied_source {
                        AppliedSource::Frame => AppliedSourceDto::Frame,
                        AppliedSource::LastCommand => AppliedSourceDto::LastCommand,
                    },
                },
                health: match o.health {
                    Health::Ok => HealthDto::Ok,
                    Health::Degraded => HealthDto::Degraded,
                    Health::Lost => HealthDto::Lost,
                    Health::Diverged => HealthDto::Diverged,
                },
                revised: o.revised,
                reset: o.reset.map(|r| match r {
                    ResetReason::Numerical => ResetReasonDto::Numerical,
                    ResetReason::NisExplosion => ResetReasonDto::NisExplosion,
                }),
                nis_window: NisWindowDto {
                    mean: o.nis_window.mean,
                    lower: o.nis_window.lower,
                    upper: o.nis_window.upper.is_finite().then_some(o.nis_window.upper),
                    dof: o.nis_window.dof,
                    consistent: o.nis_window.consistent,
                },
                stale: StaleDto {
                    x: o.stale[0],
                    y: o.stale[1],
                },
                implausible: ImplausibleDto {
                    x: o.gated.x,
                    y: o.gated.y,
                    velocity: o.gated.velocity,
                },
                controller_error: o.controller_error.as_ref().map(ToString::to_string),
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

#[cfg(test)]
mod tests {
    use super::*;

    /// One name per source: the JSON reply says what the recordings, metrics and logs say.
    #[test]
    fn command_sources_have_the_cores_names_on_the_wire() {
        for source in [
            CommandSource::None,
            CommandSource::Controller,
            CommandSource::ControllerFailed,
            CommandSource::Unhealthy,
            CommandSource::Watchdog,
        ] {
            let idle = Command::idle(&crate::model::TubeSet::default(), Default::default());
            let c = idle.held(source);
            let wire = serde_json::to_value(CommandDto::new(&c).source).unwrap();
            assert_eq!(wire, source.as_str(), "{source:?}");
        }
    }
}
