//! Closed-loop simulation (thesis §5.2): plant → ultrasound → estimator → tracking controller
//! → input switch → plant, at the ultrasound frame rate with a zero-order hold.
//!
//! The controller sees only the estimate (`Feedback::Estimate`, the thesis's setting) or, for
//! comparison, the true state. The plant receives what the tube amplitudes actually deliver
//! (the input switch's forward map), not the law's request.

use serde::Serialize;

use super::SIM_SUBSTEP;
use super::sensors::{UltrasoundModel, UltrasoundTracker};
use crate::control::{ControlError, Reference, TrackingController, TrackingGains};
use crate::estimate::{AppliedInput, Estimator, EstimatorConfig, InitialState, Measurement};
use crate::model::propulsion::{InputSwitch, SwitchConfig, TubeAmplitudes};
use crate::model::{GeneralizedForce, State, SwimmerParams, integrate::propagate};
use crate::units;

/// What the controller is fed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Feedback {
    /// The estimator's output only (thesis §5.2).
    Estimate,
    /// The true state (for comparison).
    Truth,
}

/// A closed-loop scenario.
#[derive(Debug, Clone)]
pub struct ClosedLoop {
    /// Plant parameters.
    pub params: SwimmerParams,
    /// Reference trajectory (internal units, mm).
    pub reference: Reference,
    /// Controller gains.
    pub gains: TrackingGains,
    /// Input switch settings.
    pub switch: SwitchConfig,
    /// Estimator.
    pub estimator: EstimatorConfig,
    /// Start offset from the reference's initial pose: [dx m, dy m, dφ rad].
    pub offset: [f64; 3],
    /// Duration, s.
    pub duration: f64,
    /// Ultrasound tracker.
    pub ultrasound: UltrasoundModel,
    /// Feedback signal.
    pub feedback: Feedback,
    /// Seed.
    pub seed: u64,
}

/// One frame of a closed-loop run (SI).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct LoopSample {
    /// Time, s.
    pub t: f64,
    /// True [x, ẋ, y, ẏ, φ, φ̇].
    pub truth: [f64; 6],
    /// Estimated state.
    pub estimate: [f64; 6],
    /// Reference position, m.
    pub reference: [f64; 2],
    /// Delivered thrust (N) and torque (N·m).
    pub applied: [f64; 2],
    /// Tube amplitudes fwd, ccw, cw (m).
    pub amplitudes: [f64; 3],
}

/// Summary of a closed-loop run.
#[derive(Debug, Clone, Serialize)]
pub struct LoopSummary {
    /// RMS position error over the second half, m.
    pub rms_second_half: f64,
    /// Same, in swimmer widths.
    pub rms_second_half_widths: f64,
    /// Largest position error over the second half, m.
    pub max_second_half: f64,
    /// RMS estimation error of position over the run, m.
    pub estimation_rms: f64,
    /// Range [min, max] of each tube amplitude fwd, ccw, cw (m).
    pub amplitude_ranges: [[f64; 2]; 3],
    /// Frames where the law asked for negative thrust.
    pub thrust_clipped: usize,
    /// Torque-sign switches of the input switch.
    pub sign_switches: usize,
    /// Frames.
    pub frames: usize,
}

/// Why a closed-loop run stopped.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LoopError {
    /// The controller refused.
    #[error("controller: {0}")]
    Control(#[from] ControlError),
    /// The estimator refused.
    #[error("estimator: {0}")]
    Estimate(#[from] crate::estimate::EstimateError),
    /// Invalid configuration.
    #[error("{0}")]
    Config(String),
}

impl ClosedLoop {
    /// The thesis's §5.2 setting: figure-8 (model.md §6.2), 14 s at 30 Hz, EKF feedback.
    pub fn figure8(params: SwimmerParams, seed: u64) -> Self {
        ClosedLoop {
            params,
            reference: Reference::default(),
            gains: TrackingGains::default(),
            switch: SwitchConfig::default(),
            estimator: EstimatorConfig::default(),
            offset: [0.0; 3],
            duration: 14.0,
            ultrasound: UltrasoundModel::default(),
            feedback: Feedback::Estimate,
            seed,
        }
    }

    /// Runs the loop; `progress(done, total)` is called once per frame.
    pub fn run(
        &self,
        mut progress: impl FnMut(usize, usize),
    ) -> Result<(Vec<LoopSample>, LoopSummary), LoopError> {
        let plant = self.params.to_plant();
        let dt = 1.0 / self.ultrasound.rate;
        let n = (self.duration * self.ultrasound.rate).round() as usize;
        let sig0 = self.reference.signals(&plant, 0.0)?;
        let start = State::new(
            sig0.p[0] + self.offset[0] * units::LENGTH,
            0.0,
            sig0.p[1] + self.offset[1] * units::LENGTH,
            0.0,
            sig0.phi + self.offset[2],
            0.0,
        );
        let mut q = start;
        let si0 = units::state_to_si(&start);
        // The estimator starts at the first measurement with the reference heading as prior.
        let init = InitialState {
            x: si0[0],
            y: si0[2],
            phi: sig0.phi,
            sigma_pos: self.ultrasound.sigma.max(1e-6),
            sigma_phi: self.offset[2].abs().max(0.1),
            ..InitialState::default()
        };
        let mut est = self.estimator.build(&self.params, &init)?;
        let mut ctrl = TrackingController::new(plant, self.reference, self.gains)?;
        let mut switch = InputSwitch::new(self.params.tubes, self.switch)
            .map_err(|e| LoopError::Config(e.to_string()))?;
        let mut tracker = UltrasoundTracker::new(self.ultrasound, self.seed);
        let mut applied = GeneralizedForce::default();
        let mut samples = Vec::with_capacity(n + 1);
        let (mut clipped, mut switches) = (0usize, 0usize);
        let mut last_sign = switch.sign();
        for k in 0..=n {
            let t = k as f64 * dt;
            let si = units::state_to_si(&q);
            let reading = tracker.read(t, [si[0], si[2]]);
            let (f_si, tau_si) = applied.to_si();
            let z = Measurement {
                x: reading.pos[0],
                y: reading.pos[1],
                vx: None,
                vy: None,
            };
            let e = est.step(
                t,
                AppliedInput {
                    force: f_si,
                    torque: tau_si,
                },
                &z,
            )?;
            let fed = match self.feedback {
                Feedback::Estimate => {
                    crate::control::quasi_static_sway(&plant, &units::state_from_si(&e.state))
                }
                Feedback::Truth => q,
            };
            let out = ctrl.command(t, &fed, dt)?;
            clipped += usize::from(out.thrust_clipped);
            let alloc = switch.allocate(out.force);
            if alloc.sign != last_sign {
                switches += 1;
                last_sign = alloc.sign;
            }
            applied = alloc.delivered;
            let sig = self.reference.signals(&plant, t)?;
            let TubeAmplitudes { fwd, ccw, cw } = alloc.amplitudes;
            let (fa, ta) = applied.to_si();
            samples.push(LoopSample {
                t,
                truth: si.into(),
                estimate: e.state.into(),
                reference: [sig.p[0] / units::LENGTH, sig.p[1] / units::LENGTH],
                applied: [fa, ta],
                amplitudes: [fwd, ccw, cw],
            });
            q = propagate(&plant, &q, applied, dt, SIM_SUBSTEP);
            progress(k + 1, n + 1);
        }
        Ok((
            samples.clone(),
            summarize(&samples, &self.params, clipped, switches),
        ))
    }
}

fn summarize(
    samples: &[LoopSample],
    params: &SwimmerParams,
    clipped: usize,
    switches: usize,
) -> LoopSummary {
    let half = samples.len() / 2;
    let err = |s: &LoopSample| (s.truth[0] - s.reference[0]).hypot(s.truth[2] - s.reference[1]);
    let second: Vec<f64> = samples[half..].iter().map(err).collect();
    let rms = (second.iter().map(|e| e * e).sum::<f64>() / second.len().max(1) as f64).sqrt();
    let est_rms = (samples
        .iter()
        .map(|s| (s.truth[0] - s.estimate[0]).powi(2) + (s.truth[2] - s.estimate[2]).powi(2))
        .sum::<f64>()
        / samples.len().max(1) as f64)
        .sqrt();
    let mut ranges = [[f64::INFINITY, f64::NEG_INFINITY]; 3];
    for s in samples {
        for (r, a) in ranges.iter_mut().zip(s.amplitudes) {
            r[0] = r[0].min(a);
            r[1] = r[1].max(a);
        }
    }
    LoopSummary {
        rms_second_half: rms,
        rms_second_half_widths: rms / params.width,
        max_second_half: second.iter().copied().fold(0.0, f64::max),
        estimation_rms: est_rms,
        amplitude_ranges: ranges,
        thrust_clipped: clipped,
        sign_switches: switches,
        frames: samples.len(),
    }
}
