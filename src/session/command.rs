//! The command a session issues each frame and the per-session control loop (tracking
//! controller + input switch).
//!
//! Without a controller a session issues the idle command: every tube off. With one, after
//! each accepted estimate the controller is evaluated at trajectory time `t − t0` (`t0` is
//! the first frame after creation or reset) on the estimate, with the quasi-static sway
//! velocity substituted as in the closed-loop simulation (`sim::closed_loop`,
//! `Feedback::Estimate`), and its (F, τ) goes through the input switch to per-tube
//! amplitudes. The oscillator of the law is advanced by the last frame interval (1/30 s
//! before the second frame).

use crate::control::{
    ControlError, OscillatorLimit, Reference, TrackingController, TrackingGains, YawRealisation,
};
use crate::estimate::{AppliedInput, Estimate};
use crate::model::propulsion::{InputSwitch, SwitchConfig};
pub use crate::model::propulsion::{
    SaturationFlags, TorqueGate, TorqueSign, TubeAmplitudes, TubeFrequencies,
};
use crate::model::{ModelError, Plant, SwimmerParams, TubeSet};
use crate::units;

/// Who produced a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandSource {
    /// No controller configured: every tube off.
    None,
    /// The session's tracking controller.
    Controller,
    /// The controller refused this frame (see the diagnostics); every tube off.
    ControllerFailed,
    /// Safety hold: the estimate's health is `lost` or `diverged`; every tube off until it
    /// recovers.
    Unhealthy,
    /// Safety watchdog: no frame arrived within the session's `watchdog_secs`; every tube off
    /// until the next frame.
    Watchdog,
}

impl CommandSource {
    /// Lower-case name (the wire's).
    pub fn as_str(self) -> &'static str {
        match self {
            CommandSource::None => "none",
            CommandSource::Controller => "controller",
            CommandSource::ControllerFailed => "controller_failed",
            CommandSource::Unhealthy => "unhealthy",
            CommandSource::Watchdog => "watchdog",
        }
    }
}

/// Tracking errors of a controlled frame (SI).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tracking {
    /// The reference position p_r, m.
    pub reference: [f64; 2],
    /// ‖p̂ − p_r‖, m.
    pub position_error: f64,
    /// φ̂ − φ_r wrapped, rad (0 for `hold`).
    pub heading_error: f64,
    /// The law asked for negative thrust and got 0.
    pub thrust_clipped: bool,
}

/// The command issued after a frame; what the hardware should apply until the next frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// Producer.
    pub source: CommandSource,
    /// Generalised force the amplitudes deliver (SI: N, N·m); assumed applied over the next
    /// interval when the next frame carries no `applied`.
    pub delivered: AppliedInput,
    /// Torque sign held by the switch.
    pub sign: TorqueSign,
    /// Torque gate.
    pub torque_gate: TorqueGate,
    /// Amplitudes, m.
    pub amplitudes: TubeAmplitudes,
    /// Frequencies, Hz.
    pub frequencies: TubeFrequencies,
    /// Saturation.
    pub saturated: SaturationFlags,
    /// Tracking errors (controlled frames only).
    pub tracking: Option<Tracking>,
}

impl Command {
    /// This command with every tube off, for `source` (a safety hold): the switch's sign
    /// and the frequencies stay, the tracking errors are kept for the record.
    pub fn held(&self, source: CommandSource) -> Self {
        Command {
            source,
            delivered: AppliedInput::default(),
            torque_gate: TorqueGate::Deadband,
            amplitudes: TubeAmplitudes::default(),
            saturated: SaturationFlags::default(),
            ..*self
        }
    }

    /// Every tube off.
    pub fn idle(tubes: &TubeSet, sign: TorqueSign) -> Self {
        Command {
            source: CommandSource::None,
            delivered: AppliedInput::default(),
            sign,
            torque_gate: TorqueGate::Deadband,
            amplitudes: TubeAmplitudes::default(),
            frequencies: TubeFrequencies {
                fwd: tubes.fwd.frequency,
                ccw: tubes.ccw.frequency,
                cw: tubes.cw.frequency,
            },
            saturated: SaturationFlags::default(),
            tracking: None,
        }
    }
}

/// Configuration of a session's controller (internal units, as the core takes it).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerSpec {
    /// Reference trajectory (mm, rad, s).
    pub reference: Reference,
    /// Gains.
    pub gains: TrackingGains,
    /// How the law's yaw acceleration becomes the held torque.
    pub yaw: YawRealisation,
    /// Floor on δ_d for large errors (None: the thesis schedule).
    pub oscillator_limit: Option<OscillatorLimit>,
    /// Input switch settings (torque thresholds in nN·mm).
    pub switch: SwitchConfig,
    /// Safety watchdog: with no frame for this long the command goes to all tubes off, s.
    pub watchdog_secs: f64,
}

/// Default safety watchdog timeout, s (15 frames at 30 Hz).
pub const DEFAULT_WATCHDOG_SECS: f64 = 0.5;

impl ControllerSpec {
    /// The closed-loop settings validated in `sim::closed_loop` (`ClosedLoop::figure8`): its
    /// gains, the zero-order-hold yaw realisation, the oscillator limit and the 6 µm
    /// amplitude limit, tracking `reference`.
    pub fn validated(reference: Reference) -> Self {
        use crate::sim::closed_loop::{FIGURE8_GAINS, FIGURE8_MAX_AMPLITUDE};
        ControllerSpec {
            reference,
            gains: FIGURE8_GAINS,
            yaw: YawRealisation::ZeroOrderHold,
            oscillator_limit: Some(OscillatorLimit::default()),
            switch: SwitchConfig {
                max_amplitude: Some(FIGURE8_MAX_AMPLITUDE),
                ..SwitchConfig::default()
            },
            watchdog_secs: DEFAULT_WATCHDOG_SECS,
        }
    }
}

/// Why a controller could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControlSetupError {
    /// The swimmer's plant is outside the controller's range (derived from parameters that
    /// passed their own checks, e.g. an overflow of the unit conversion).
    #[error(transparent)]
    Plant(ControlError),
    /// The controller refused gains or reference.
    #[error(transparent)]
    Control(#[from] ControlError),
    /// The input switch refused its settings.
    #[error(transparent)]
    Switch(#[from] ModelError),
}

/// A session's controller and input switch.
#[derive(Debug, Clone)]
pub struct ControlLoop {
    controller: TrackingController,
    switch: InputSwitch,
    plant: Plant,
    t0: Option<f64>,
    last_t: Option<f64>,
    dt: f64,
}

/// Frame interval assumed before the second frame, s.
const NOMINAL_DT: f64 = 1.0 / 30.0;

impl ControlLoop {
    /// Builds (and so validates) the loop for `params`.
    pub fn new(params: &SwimmerParams, spec: &ControllerSpec) -> Result<Self, ControlSetupError> {
        let plant = params.to_plant();
        crate::control::tracking::validate_plant(&plant).map_err(ControlSetupError::Plant)?;
        Ok(ControlLoop {
            controller: TrackingController::new(plant, spec.reference, spec.gains)?
                .with_yaw_realisation(spec.yaw)
                .with_oscillator_limit(spec.oscillator_limit),
            switch: InputSwitch::new(params.tubes, spec.switch)?,
            plant,
            t0: None,
            last_t: None,
            dt: NOMINAL_DT,
        })
    }

    /// Restarts tracking at the next frame.
    pub fn reset(&mut self) {
        self.controller.reset();
        self.switch.reset();
        self.t0 = None;
        self.last_t = None;
        self.dt = NOMINAL_DT;
    }

    /// The command after `estimate`. On a controller error nothing changes: the idle command
    /// is returned with the error.
    pub fn command(&mut self, e: &Estimate) -> (Command, Option<ControlError>) {
        let t0 = self.t0.unwrap_or(e.t);
        let dt = match self.last_t {
            Some(prev) if e.t > prev => e.t - prev,
            _ => self.dt,
        };
        let fed = crate::control::quasi_static_sway(&self.plant, &units::state_from_si(&e.state));
        let out = match self.controller.command(e.t - t0, &fed, dt) {
            Ok(out) => out,
            Err(err) => {
                let mut idle = Command::idle(self.switch.tubes(), self.switch.sign());
                idle.source = CommandSource::ControllerFailed;
                return (idle, Some(err));
            }
        };
        self.t0 = Some(t0);
        self.last_t = Some(e.t);
        self.dt = dt;
        // The tubes are asked for what the calibrated plant needs to deliver `out.force`.
        let wanted = crate::estimate::calibration::command_for(out.force, e.calibration.as_ref());
        let alloc = self.switch.allocate(wanted);
        let (force, torque) = alloc.delivered.to_si();
        let mut saturated = alloc.saturated;
        saturated.thrust_clipped_negative |= out.thrust_clipped;
        let command = Command {
            source: CommandSource::Controller,
            delivered: AppliedInput { force, torque },
            sign: alloc.sign,
            torque_gate: alloc.torque_gate,
            amplitudes: alloc.amplitudes,
            frequencies: alloc.frequencies,
            saturated,
            tracking: Some(Tracking {
                reference: out.errors.reference.map(|v| v / units::LENGTH),
                position_error: out.errors.position / units::LENGTH,
                heading_error: out.errors.heading,
                thrust_clipped: out.thrust_clipped,
            }),
        };
        (command, None)
    }

    /// The idle command with the switch's current sign.
    pub fn idle(&self) -> Command {
        Command::idle(self.switch.tubes(), self.switch.sign())
    }
}

/// Forward map amplitudes (m) → generalised force (SI) through the swimmer's tubes.
pub fn delivered(tubes: &TubeSet, a: &TubeAmplitudes) -> AppliedInput {
    let (force, torque) = InputSwitch::forward(tubes, a).to_si();
    AppliedInput { force, torque }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forward_map_matches_the_thrust_law() {
        let tubes = TubeSet::default();
        let a = TubeAmplitudes {
            fwd: 10e-6,
            ccw: 5e-6,
            cw: 0.0,
        };
        let u = delivered(&tubes, &a);
        let kf = tubes.fwd.thrust_coefficient();
        approx::assert_relative_eq!(u.force, kf * (10e-6 * 5300.0f64).powi(2));
        let f_ccw = tubes.ccw.thrust_coefficient() * (5e-6 * 8300.0f64).powi(2);
        approx::assert_relative_eq!(u.torque, 2.0 * 3.5e-4 * f_ccw, max_relative = 1e-12);
        assert_eq!(delivered(&tubes, &TubeAmplitudes::default()).force, 0.0);
    }

    #[test]
    fn controller_commands_through_the_switch() {
        let params = SwimmerParams::default_preset();
        let spec = ControllerSpec::validated(Reference::default());
        let mut cl = ControlLoop::new(&params, &spec).unwrap();
        let init = crate::estimate::InitialState::default();
        let est = crate::estimate::EstimatorConfig::default()
            .build(&params, &init)
            .unwrap();
        use crate::estimate::Estimator;
        let mut e = est.latest();
        e.t = 0.0;
        let (c, err) = cl.command(&e);
        assert!(err.is_none());
        assert_eq!(c.source, CommandSource::Controller);
        assert!(c.tracking.is_some());
        let u = delivered(&params.tubes, &c.amplitudes);
        approx::assert_relative_eq!(u.force, c.delivered.force, max_relative = 1e-12);
        let bad = ControllerSpec {
            gains: TrackingGains {
                k1: -1.0,
                ..spec.gains
            },
            ..spec
        };
        assert!(matches!(
            ControlLoop::new(&params, &bad),
            Err(ControlSetupError::Control(ControlError::NotPositive(
                "k1",
                _
            )))
        ));
    }
}
