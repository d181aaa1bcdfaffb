//! The continuous–discrete filter pipeline shared by the SDC estimator and the EKF
//! (model.md §3.5): input validation, nonlinear prediction, sequential scalar updates with
//! a χ² gate and the Joseph form, and a commit that refuses non-finite or indefinite results.

use super::calibration::{
    AugCov, AugState, CalibrationConfig, CalibrationEstimate, Gain, GainSensitivity, Included,
    LogGains, MAX_LOG_GAIN, N_AUG, N_CAL, NominalAverage, effective, sensitivity,
};
use super::process::ProcessNoise;
use super::refine::MovingHorizon;
use super::{
    AppliedInput, CareStats, Channel, ChannelOutcome, Estimate, EstimateError, FilterConfig,
    GainMethod, InitialState, Measurement,
};
use crate::linalg::checks::is_positive_definite_on;
use crate::model::expm::{
    TRANSITION_ROWS, congruence_diagonal, congruence_transition, has_pattern, mul_transition,
};
use crate::model::{
    GeneralizedForce, Plant, State, StateCov, SwimmerParams, f_and_jacobian,
    integrate::rosenbrock_step_from,
};
use crate::units;

/// Largest ν²/s one channel contributes to a step's log-likelihood (5σ).
const LIKELIHOOD_CAP: f64 = 25.0;

/// Cap on the substeps of one prediction (reached only while friction stops the swimmer).
const MAX_SUBSTEPS: usize = 64;

/// Prior or posterior mean and covariance (internal units), augmented with the log-gains of
/// online calibration ([`super::calibration`]). Gains not calibrated keep θ = 0 and a unit
/// placeholder variance with no cross-covariance, so they never move and never couple.
#[derive(Debug, Clone, Copy)]
pub struct Belief {
    /// Kinematic mean [x, ẋ, y, ẏ, φ, φ̇].
    pub q: State,
    /// Log-gains θ = ln k.
    pub theta: LogGains,
    /// Covariance of [q, θ].
    pub p: AugCov,
}

impl Belief {
    /// The kinematic block of the covariance.
    pub fn kinematic_cov(&self) -> StateCov {
        self.p.fixed_view::<6, 6>(0, 0).into_owned()
    }
}

/// The augmented transition `Φ_a = [[Φ, Γ], [0, I]]` of one interval: the kinematic Φ and
/// the sensitivity Γ of the state at the end of the interval to the log-gains.
#[derive(Debug, Clone, Copy)]
pub struct Transition {
    /// Kinematic transition Φ.
    pub phi: StateCov,
    /// ∂q(t+Δt)/∂θ; the columns of gains not calibrated are zero.
    pub gamma: GainSensitivity,
}

impl Transition {
    /// `Φ_a`, dense: the reference the structured propagation is tested against.
    #[cfg(test)]
    fn matrix(&self) -> AugCov {
        let mut m = AugCov::identity();
        m.fixed_view_mut::<6, 6>(0, 0).copy_from(&self.phi);
        m.fixed_view_mut::<6, N_CAL>(0, 6).copy_from(&self.gamma);
        m
    }

    /// `Φ_a P Φ_aᵀ` for the gains `active`, without the products by Φ_a's structural zeros:
    /// the identity block, the columns of gains not calibrated (zero by construction) and, when
    /// Φ has the model's transition pattern, Φ's own zeros. Each entry is summed over k
    /// ascending like the dense product `Φ_a P Φ_aᵀ`, and the skipped terms are exact zeros, so
    /// the result is the dense one bit for bit (`structured_propagation_equals_the_dense_one`).
    pub fn propagate(&self, p: &AugCov, active: &[bool; N_CAL]) -> AugCov {
        if has_pattern(&self.phi, &TRANSITION_ROWS) {
            self.propagate_with(p, active, &TRANSITION_ROWS)
        } else {
            self.propagate_with(p, active, &[0b11_1111; 6])
        }
    }

    #[inline(always)]
    fn propagate_with(&self, p: &AugCov, active: &[bool; N_CAL], rows: &[u8; 6]) -> AugCov {
        let (phi, gamma) = (&self.phi, &self.gamma);
        // Rows and columns of gains not calibrated are P's (zero, and a unit diagonal) in M
        // and in the result: only the included ones are computed.
        let included = Included::new(active);
        // M = Φ_a P: rows 6.. are P's.
        let mut m = *p;
        for &j in included.indices() {
            let mut col = [0.0; 6];
            for k in 0..6 {
                let pkj = p[(k, j)];
                for (i, c) in col.iter_mut().enumerate() {
                    if rows[k] & (1 << i) != 0 {
                        *c += pkj * phi[(i, k)];
                    }
                }
            }
            for g in 0..N_CAL {
                if active[g] {
                    let pkj = p[(6 + g, j)];
                    for (i, c) in col.iter_mut().enumerate() {
                        *c += pkj * gamma[(i, g)];
                    }
                }
            }
            for (i, c) in col.into_iter().enumerate() {
                m[(i, j)] = c;
            }
        }
        // M Φ_aᵀ: columns 6.. are M's; column j < 6 is Σ_k M[:, k] Φ_a[j, k].
        let mut out = m;
        for j in 0..6 {
            let mut col = [0.0; N_AUG];
            for k in 0..6 {
                if rows[k] & (1 << j) != 0 {
                    let f = phi[(j, k)];
                    for &i in included.indices() {
                        col[i] += f * m[(i, k)];
                    }
                }
            }
            for g in 0..N_CAL {
                if active[g] {
                    let f = gamma[(j, g)];
                    for &i in included.indices() {
                        col[i] += f * m[(i, 6 + g)];
                    }
                }
            }
            for &i in included.indices() {
                out[(i, j)] = col[i];
            }
        }
        out
    }
}

/// Result of the measurement update.
#[derive(Debug, Clone, Copy)]
pub struct Update {
    /// Posterior.
    pub belief: Belief,
    nis: f64,
    dof: u8,
    log_likelihood: f64,
    /// Σ min(ν²/s, 25) over the present channels (gated ones included) and their count: the
    /// adaptive noise's statistic.
    capped_nis: f64,
    present: u8,
    channels: [ChannelOutcome; 4],
    innovation: [f64; 4],
    streak: [u32; 4],
}

/// Output of [`Filter::predict`] (internal units).
#[derive(Debug, Clone, Copy)]
pub struct Prediction {
    /// Predicted kinematic mean (the log-gains are random walks: their mean does not move).
    pub q: State,
    /// Augmented Jacobian transition `[[Φ, Γ], [0, I]]` over the interval.
    pub phi: Transition,
    /// Augmented discrete process noise (zero when not requested).
    pub qd: AugCov,
}

/// What a kind's prediction hands to [`Filter::step_with`].
#[derive(Debug, Clone, Copy)]
pub struct Prior {
    /// The predicted belief.
    pub belief: Belief,
    /// Where its covariance (and so the gain) came from.
    pub gain: GainMethod,
    /// CARE statistics when a CARE was solved.
    pub care: Option<CareStats>,
}

impl Prior {
    /// A prior without CARE statistics.
    pub fn new(belief: Belief, gain: GainMethod) -> Self {
        Prior {
            belief,
            gain,
            care: None,
        }
    }
}

/// A validated step request.
#[derive(Debug, Clone, Copy)]
pub struct StepInput {
    /// Time since the previous step, s (0 on the first step).
    pub dt: f64,
    /// Applied generalised force, internal units.
    pub u: GeneralizedForce,
}

/// Filter state and configuration shared by both estimators.
#[derive(Debug, Clone)]
pub struct Filter {
    plant: Plant,
    cfg: FilterConfig,
    calibration: CalibrationConfig,
    /// Which log-gains are estimated (`calibration.active()`).
    active: [bool; N_CAL],
    belief: Belief,
    t: Option<f64>,
    last_dt: f64,
    /// Channels fused (or gated) at the last accepted time.
    last_channels: [bool; 4],
    streak: [u32; 4],
    /// Exponentially weighted mean of the per-channel ν²/s (adaptive noise).
    nis_mean: f64,
    /// Current scale of the process noise (1 = as configured).
    noise_scale: f64,
    /// Exponentially weighted means of the position channels' ν/√s (innovation-bias test).
    innovation_mean: [f64; 2],
    last: Estimate,
    /// The moving-horizon refinement's window ([`super::refine`]).
    horizon: MovingHorizon,
    /// Whether the refinement runs (configured, some gain calibrated, not a bank member).
    refining: bool,
}

impl Filter {
    /// A filter at the prior `init`.
    pub fn new(
        params: &SwimmerParams,
        cfg: &FilterConfig,
        calibration: &CalibrationConfig,
        init: &InitialState,
    ) -> Result<Self, EstimateError> {
        params
            .validate()
            .map_err(|e| EstimateError::Config(e.to_string()))?;
        cfg.validate()?;
        calibration.validate()?;
        init.validate()?;
        let q = units::state_from_si(&State::new(
            init.x, init.vx, init.y, init.vy, init.phi, init.omega,
        ));
        let sd = [
            init.sigma_pos * units::LENGTH,
            init.sigma_vel * units::LENGTH,
            init.sigma_pos * units::LENGTH,
            init.sigma_vel * units::LENGTH,
            init.sigma_phi,
            init.sigma_omega,
        ];
        let (theta, cal_var) = calibration.prior();
        let mut p = AugCov::zeros();
        for (i, s) in sd.iter().enumerate() {
            p[(i, i)] = s * s;
        }
        for (i, v) in cal_var.iter().enumerate() {
            p[(6 + i, 6 + i)] = *v;
        }
        let active = calibration.active();
        let refinement = calibration.refinement_in_force();
        if refinement.enabled {
            super::refine::reserve_scratch(refinement.window as usize + 1);
        }
        let belief = Belief { q, theta, p };
        let avg = reply_average(calibration, &belief);
        let last = Estimate {
            t: f64::NAN,
            state: units::state_to_si(&avg.q),
            covariance: units::cov_to_si(&avg.p),
            calibration: CalibrationEstimate::new(&avg.theta, &avg.theta_var, &active, &avg.weight),
            nis: 0.0,
            nis_dof: 0,
            log_likelihood: 0.0,
            channels: [ChannelOutcome::Absent; 4],
            normalized_innovation: [0.0; 4],
            gain: GainMethod::UpdateOnly,
            care: None,
            heading_observable: false,
            noise_scale: 1.0,
            fading: 1.0,
        };
        Ok(Filter {
            plant: params.to_plant(),
            cfg: *cfg,
            calibration: *calibration,
            active,
            belief,
            t: None,
            last_dt: 1.0 / 30.0,
            last_channels: [false; 4],
            streak: [0; 4],
            nis_mean: 1.0,
            noise_scale: 1.0,
            innovation_mean: [0.0; 2],
            last,
            horizon: MovingHorizon::new(refinement),
            refining: refinement.enabled,
        })
    }

    /// Starts (true: a new window from the current posterior) or suspends the moving-horizon
    /// refinement; it runs only where configured. A bank's members are suspended until the
    /// bank collapses to one of them.
    pub fn set_refining(&mut self, on: bool) {
        self.refining = on && self.horizon_enabled();
        self.horizon.clear();
    }

    fn horizon_enabled(&self) -> bool {
        self.calibration.refinement_in_force().enabled
    }

    /// Refinements that replaced the posterior since creation (or the last restart of the
    /// window).
    pub fn refinements(&self) -> u64 {
        self.horizon.refinements()
    }

    /// Plant coefficients (internal units).
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// Configuration.
    pub fn config(&self) -> &FilterConfig {
        &self.cfg
    }

    /// Which log-gains are estimated.
    pub fn active_gains(&self) -> &[bool; N_CAL] {
        &self.active
    }

    /// The plant and input under the current log-gains (what the filter predicts with).
    pub fn effective(&self, u: GeneralizedForce) -> (Plant, GeneralizedForce) {
        effective(&self.plant, u, &self.belief.theta)
    }

    /// Random-walk variance of each log-gain over `dt` (0 for gains not calibrated).
    pub fn calibration_noise(&self, dt: f64) -> [f64; N_CAL] {
        Gain::ALL.map(|g| match self.calibration.gain(g) {
            c if c.enabled => c.rate * c.rate * dt * self.noise_scale,
            _ => 0.0,
        })
    }

    /// Current posterior (internal units).
    pub fn belief(&self) -> &Belief {
        &self.belief
    }

    /// Replaces the posterior (a refinement of it, [`super::refine`]) and the reply's state,
    /// covariance and calibration with it; the rest of the last reply stays.
    fn replace_belief(&mut self, belief: Belief) {
        self.belief = belief;
        let avg = reply_average(&self.calibration, &belief);
        self.last.state = units::state_to_si(&avg.q);
        self.last.covariance = units::cov_to_si(&avg.p);
        self.last.calibration =
            CalibrationEstimate::new(&avg.theta, &avg.theta_var, &self.active, &avg.weight);
    }

    /// Latest estimate.
    pub fn latest(&self) -> Estimate {
        self.last
    }

    /// Validates a step and converts its input; nothing changes.
    pub fn check(
        &self,
        t: f64,
        u: AppliedInput,
        z: &Measurement,
    ) -> Result<StepInput, EstimateError> {
        if !t.is_finite() {
            return Err(EstimateError::NonFinite("t"));
        }
        for (name, v) in [("x", z.x), ("y", z.y), ("vx", z.vx), ("vy", z.vy)] {
            if v.is_some_and(|v| !v.is_finite()) {
                return Err(EstimateError::NonFinite(name));
            }
        }
        if !u.force.is_finite() {
            return Err(EstimateError::NonFinite("force"));
        }
        if !u.torque.is_finite() {
            return Err(EstimateError::NonFinite("torque"));
        }
        let dt = match self.t {
            None => 0.0,
            Some(last) if t == last && !self.overlaps_last(z) => 0.0,
            Some(last) if t <= last => return Err(EstimateError::TimeNotIncreasing { t, last }),
            Some(last) => t - last,
        };
        if dt > self.cfg.max_gap {
            return Err(EstimateError::GapTooLarge {
                dt,
                max: self.cfg.max_gap,
            });
        }
        Ok(StepInput {
            dt,
            u: GeneralizedForce::from_si(u.force, u.torque),
        })
    }

    /// True if `z` carries a channel already used at the last accepted time.
    fn overlaps_last(&self, z: &Measurement) -> bool {
        let present = [z.x.is_some(), z.y.is_some(), z.vx.is_some(), z.vy.is_some()];
        !present.iter().any(|p| *p) || present.iter().zip(self.last_channels).any(|(a, b)| *a && b)
    }

    /// Nonlinear state prediction with f(q̂, u) over `dt` by exponential Rosenbrock–Euler
    /// substeps (at most `max_substep` long), which also yield the Jacobian transition
    /// Φ = Π e^{J_k h} and, when `noise` is given, Q_d by the composite trapezoid
    /// `Q_d ← Φ_k Q_d Φ_kᵀ + (Q + Φ_k Q Φ_kᵀ) h/2` with the stiff yaw-rate noise in closed form.
    pub fn predict(
        &self,
        u: GeneralizedForce,
        dt: f64,
        noise: Option<&ProcessNoise>,
    ) -> Prediction {
        self.predict_from(&self.belief.q, &self.belief.theta, u, dt, noise)
    }

    /// [`Filter::predict`] from the state `q` under the log-gains `theta` instead of the
    /// posterior's mean (the moving-horizon refinement linearises along its own trajectory).
    pub fn predict_from(
        &self,
        q: &State,
        theta: &LogGains,
        u: GeneralizedForce,
        dt: f64,
        noise: Option<&ProcessNoise>,
    ) -> Prediction {
        let mut n = (dt / self.cfg.max_substep - 1e-9).ceil().max(1.0) as usize;
        loop {
            let (pred, friction_reversal) = self.predict_with(q, theta, u, dt, noise, n);
            // A linearised step cannot see Coulomb friction stop the swimmer: it carries the
            // constant friction force past v = 0 and the velocity chatters in sign from frame
            // to frame. When that happens, redo the interval with finer substeps.
            if !friction_reversal || n >= MAX_SUBSTEPS {
                return pred;
            }
            n = (n * 4).min(MAX_SUBSTEPS);
        }
    }

    fn predict_with(
        &self,
        q0: &State,
        theta: &LogGains,
        u: GeneralizedForce,
        dt: f64,
        noise: Option<&ProcessNoise>,
        n: usize,
    ) -> (Prediction, bool) {
        let h = dt / n as f64;
        let (plant, u) = effective(&self.plant, u, theta);
        let mut q = *q0;
        let mut phi = StateCov::identity();
        let mut gamma = nalgebra::SMatrix::<f64, 6, N_CAL>::zeros();
        let mut qd = noise.map(NoiseSum::new);
        let mut reversal = false;
        let calibrating = self.active.iter().any(|a| *a);
        for k in 0..n {
            let (fq, jac) = f_and_jacobian(&plant, &q, u);
            let step = rosenbrock_step_from(&q, &fq, &jac, h);
            let phi_k = step.phi;
            if calibrating {
                // Γ ← Φ_k Γ + ∫₀ʰ e^{Js} ds · ∂f/∂θ (the gains are constant over the interval).
                gamma = phi_k * gamma + step.integral * sensitivity(&plant, &q, u, &self.active);
            }
            reversal |= friction_reversal(&plant, &q, &step.q);
            q = step.q;
            phi = mul_transition(&phi_k, &phi);
            if let Some(qd) = &mut qd {
                qd.add_substep(k, -jac[(5, 5)], &phi_k, h);
            }
        }
        let pred = Prediction {
            q,
            phi: Transition { phi, gamma },
            qd: qd.map_or_else(AugCov::zeros, |qd| qd.finish(self, dt)),
        };
        (pred, reversal)
    }

    /// Process noise for the input `u`: actuation uncertainty as white acceleration noise
    /// (model.md §3.5, "Default tuning"), plus floors.
    pub fn process_noise(&self, u: GeneralizedForce) -> ProcessNoise {
        self.process_noise_at(&self.belief.theta, u)
    }

    /// [`Filter::process_noise`] under the log-gains `theta`.
    pub fn process_noise_at(&self, theta: &LogGains, u: GeneralizedForce) -> ProcessNoise {
        let n = &self.cfg.noise;
        let (plant, u) = effective(&self.plant, u, theta);
        let p = &plant;
        let l2 = units::LENGTH * units::LENGTH;
        let cal = &self.calibration;
        let thrust_noise = if cal.thrust.enabled {
            cal.residual_noise
        } else {
            n.thrust_noise
        };
        let torque_noise = if cal.torque.enabled {
            cal.residual_noise
        } else {
            n.torque_noise
        };
        let qv = (thrust_noise * u.force / p.m).powi(2) * n.correlation_time + n.accel_psd * l2;
        let qw = (torque_noise * u.torque / p.i0).powi(2) * n.correlation_time + n.yaw_accel_psd;
        let qp = n.position_psd * l2;
        let k = self.noise_scale;
        ProcessNoise {
            diag: [qp * k, qv * k, qp * k, qv * k, n.heading_psd * k, qw * k],
        }
    }

    /// Measurement variance of a channel, internal units.
    pub fn measurement_variance(&self, ch: Channel, dt: f64) -> f64 {
        let sp = self.cfg.noise.sigma_pos * units::LENGTH;
        match ch {
            Channel::X | Channel::Y => sp * sp,
            Channel::Vx | Channel::Vy => match self.cfg.noise.sigma_vel {
                Some(s) => (s * units::LENGTH).powi(2),
                None => 2.0 * sp * sp / (dt * dt),
            },
        }
    }

    /// Sequential scalar updates of `prior` with the frame `z` (SI), gated and in Joseph form.
    pub fn update(&self, prior: Belief, z: &Measurement, dt: f64) -> Update {
        let Belief {
            mut q,
            mut theta,
            mut p,
        } = prior;
        let dt_v = if dt > 0.0 { dt } else { self.last_dt };
        let included = Included::new(&self.active);
        let values = [z.x, z.y, z.vx, z.vy];
        let gate = &self.cfg.gate;
        let mut out = Update {
            belief: prior,
            nis: 0.0,
            dof: 0,
            log_likelihood: 0.0,
            capped_nis: 0.0,
            present: 0,
            channels: [ChannelOutcome::Absent; 4],
            innovation: [0.0; 4],
            streak: self.streak,
        };
        for (k, ch) in Channel::ALL.into_iter().enumerate() {
            let Some(zv) = values[k] else { continue };
            if matches!(ch, Channel::Vx | Channel::Vy) && !self.cfg.noise.use_velocity {
                continue;
            }
            let j = ch.state_index();
            let r = self.measurement_variance(ch, dt_v);
            let nu = zv * units::LENGTH - q[j];
            let mut s = p[(j, j)] + r;
            let d2 = nu * nu / s;
            // Every present channel counts in the likelihood, gated or not (a hypothesis
            // must not escape its penalty by gating), with ν²/s capped so that one outlier
            // cannot decide between hypotheses on its own.
            out.log_likelihood -= 0.5 * (d2.min(LIKELIHOOD_CAP) + (std::f64::consts::TAU * s).ln());
            out.capped_nis += d2.min(LIKELIHOOD_CAP);
            out.present += 1;
            let mut outcome = ChannelOutcome::Accepted;
            if gate.enabled && d2 > gate.threshold {
                if out.streak[k] < gate.reacquire_after {
                    out.streak[k] += 1;
                    out.channels[k] = ChannelOutcome::Gated;
                    out.innovation[k] = nu / s.sqrt();
                    continue;
                }
                // Re-acquire: the prior is evidently wrong on this axis; widen it so that
                // this measurement is believed, then fuse normally.
                p[(j, j)] += nu * nu;
                let jv = if j == 0 || j == 2 { j + 1 } else { j };
                p[(jv, jv)] += (nu / dt_v.max(1e-3)).powi(2);
                s = p[(j, j)] + r;
                outcome = ChannelOutcome::Reacquired;
            }
            out.streak[k] = 0;
            let pj = p.column(j).into_owned();
            let kg = pj / s;
            q += kg.fixed_rows::<6>(0) * nu;
            theta += kg.fixed_rows::<N_CAL>(6) * nu;
            let c = p[(j, j)] + r;
            joseph_update(&mut p, &pj, &kg, c, &included);
            out.nis += nu * nu / s;
            out.dof += 1;
            out.channels[k] = outcome;
            out.innovation[k] = nu / s.sqrt();
        }
        // Keep each gain within [1/4, 4] of the model (see MAX_LOG_GAIN).
        theta.apply(|t| *t = t.clamp(-MAX_LOG_GAIN, MAX_LOG_GAIN));
        out.belief = Belief { q, theta, p };
        out
    }

    /// One step of any estimator kind: validate the frame, predict with `predict` (not
    /// called for a second transducer's reading at the previous time), fuse the frame, and
    /// commit. `predict` returns the prior, where its gain came from and any CARE statistics.
    /// Returns the estimate and the prior it was updated from. On error nothing changes.
    pub fn step_with(
        &mut self,
        t: f64,
        u: AppliedInput,
        z: &Measurement,
        predict: impl FnOnce(&Filter, &StepInput) -> Result<Prior, EstimateError>,
    ) -> Result<(Estimate, Prior), EstimateError> {
        let input = self.check(t, u, z)?;
        // A new time may first refine the posterior at the last one (undone on error).
        let mut undo = None;
        let mut arrival = None;
        if input.dt > 0.0 && self.refining && self.horizon.due() {
            undo = Some((self.belief, self.last));
            let mut horizon = std::mem::take(&mut self.horizon);
            let refined = horizon.refine(self);
            self.horizon = horizon;
            if let Some(b) = refined {
                self.replace_belief(b);
            }
            arrival = Some(self.belief);
        }
        // The fading acts on the covariance this prediction starts from; undone on error.
        let means = self.innovation_mean;
        let (fading, unfaded) = if input.dt > 0.0 {
            self.fade(input.dt)
        } else {
            (1.0, None)
        };
        let prior = if input.dt == 0.0 {
            Ok(Prior {
                belief: self.belief,
                gain: GainMethod::UpdateOnly,
                care: None,
            })
        } else {
            predict(self, &input)
        };
        let result = prior.and_then(|prior| {
            let upd = self.update(prior.belief, z, input.dt);
            let est = self.commit(t, input.dt, input.u, upd, prior.gain, prior.care, fading)?;
            Ok((est, prior))
        });
        match &result {
            Err(_) => {
                self.innovation_mean = means;
                if let Some(p) = unfaded {
                    self.belief.p = p;
                }
                if let Some(before) = undo {
                    (self.belief, self.last) = before;
                }
            }
            Ok((est, _)) if self.refining => {
                let mut horizon = std::mem::take(&mut self.horizon);
                horizon.record(self, t, input.dt, u, z, est, arrival);
                self.horizon = horizon;
            }
            Ok(_) => {}
        }
        result
    }

    /// Accepts the posterior of a step if it is finite and positive definite; `fading` is the
    /// factor its prior's starting covariance was faded by (reported).
    #[allow(clippy::too_many_arguments)]
    pub fn commit(
        &mut self,
        t: f64,
        dt: f64,
        u: GeneralizedForce,
        upd: Update,
        gain: GainMethod,
        care: Option<CareStats>,
        fading: f64,
    ) -> Result<Estimate, EstimateError> {
        let Belief { q, theta, p } = upd.belief;
        if q.iter().chain(theta.iter()).any(|v| !v.is_finite()) {
            return Err(EstimateError::Numerical("non-finite state"));
        }
        if p.iter().any(|v| !v.is_finite()) {
            return Err(EstimateError::Numerical("non-finite covariance"));
        }
        // The gains not calibrated are decoupled unit placeholders (see `Belief`).
        if !is_positive_definite_on(&p, &Included::new(&self.active).mask()) {
            return Err(EstimateError::Numerical("covariance not positive definite"));
        }
        if !upd.nis.is_finite() {
            return Err(EstimateError::Numerical("non-finite innovation"));
        }
        let present = upd.channels.map(|c| c != ChannelOutcome::Absent);
        if self.t == Some(t) {
            for (l, p) in self.last_channels.iter_mut().zip(present) {
                *l |= p;
            }
        } else {
            self.last_channels = present;
        }
        self.belief = upd.belief;
        self.t = Some(t);
        if dt > 0.0 {
            self.last_dt = dt;
        }
        self.streak = upd.streak;
        let adaptive = &self.cfg.adaptive;
        if adaptive.enabled && upd.present > 0 {
            // Covariance matching: the innovations' mean over `window` seconds against its
            // expectation 1; above `threshold`, scale Q by (mean / threshold)².
            let step = if dt > 0.0 { dt } else { self.last_dt };
            let beta = -(-step / adaptive.window).exp_m1();
            let frame = upd.capped_nis / f64::from(upd.present);
            self.nis_mean += beta * (frame - self.nis_mean);
            let ratio = self.nis_mean / adaptive.threshold;
            self.noise_scale = if ratio > 1.0 {
                (ratio * ratio).min(adaptive.max_scale)
            } else {
                1.0
            };
            // The innovation-bias test's means (see `fade`).
            for (k, mean) in self.innovation_mean.iter_mut().enumerate() {
                if upd.channels[k] != ChannelOutcome::Absent {
                    let nu = upd.innovation[k].clamp(-LIKELIHOOD_CAP.sqrt(), LIKELIHOOD_CAP.sqrt());
                    *mean += beta * (nu - *mean);
                }
            }
        }
        // The reply: the posterior averaged over each gain's being as configured or not (the
        // belief itself stays the calibrated posterior).
        let avg = reply_average(&self.calibration, &upd.belief);
        self.last = Estimate {
            t,
            state: units::state_to_si(&avg.q),
            covariance: units::cov_to_si(&avg.p),
            calibration: CalibrationEstimate::new(
                &avg.theta,
                &avg.theta_var,
                &self.active,
                &avg.weight,
            ),
            nis: upd.nis,
            nis_dof: upd.dof,
            log_likelihood: upd.log_likelihood,
            channels: upd.channels,
            normalized_innovation: upd.innovation,
            gain,
            care,
            heading_observable: heading_observable(&avg.q, &avg.p, u),
            noise_scale: self.noise_scale,
            fading,
        };
        Ok(self.last)
    }

    /// Innovation-bias fading ([`AdaptiveNoiseConfig`]), before the prediction over `dt` (> 0):
    /// the position channels' means of ν/√s (weight β per commit, updated in `commit`; a channel
    /// absent at the last time decays towards 0 here, its evidence growing old) are z-scores
    /// against the N(0, β/(2−β)) of a consistent filter. Where one fused at the last time is past
    /// the threshold, the posterior is faded by the congruence D P D (D diagonal, so P stays
    /// positive definite) with D² = λ, reduced for each gain to keep it within its prior
    /// variance and for the heading within (0.5 rad)². λ − 1 is per 1/30 s of `dt`, so readings
    /// of one axis at a time fade no faster than whole frames, and splitting a frame into its
    /// axes changes nothing. Returns λ (1 = not faded) and the covariance before, if faded.
    fn fade(&mut self, dt: f64) -> (f64, Option<AugCov>) {
        let adaptive = &self.cfg.adaptive;
        // Off: the means are not read, so nothing here need run on the per-frame path.
        if !adaptive.enabled || adaptive.fading == 0.0 {
            return (1.0, None);
        }
        let beta = -(-dt / adaptive.window).exp_m1();
        let null_var = beta / (2.0 - beta);
        let mut z2: f64 = 0.0;
        for (mean, &fused) in self.innovation_mean.iter_mut().zip(&self.last_channels) {
            if fused {
                z2 = z2.max(*mean * *mean / null_var);
            } else {
                *mean *= 1.0 - beta;
            }
        }
        let threshold2 = adaptive.bias_threshold * adaptive.bias_threshold;
        if z2 <= threshold2 {
            return (1.0, None);
        }
        let frames = (dt * FADING_RATE).min(1.0);
        let lambda = 1.0 + adaptive.fading * (z2 / threshold2 - 1.0).min(10.0) * frames;
        let unfaded = self.belief.p;
        let (_, prior_var) = self.calibration.prior();
        let p = &mut self.belief.p;
        let mut d = [1.0; N_AUG];
        for (i, di) in d.iter_mut().enumerate() {
            let cap = match i {
                4 => MAX_FADED_HEADING_VAR,
                i if i >= 6 => prior_var[i - 6],
                _ => f64::INFINITY,
            };
            *di = lambda.min(cap / p[(i, i)]).max(1.0).sqrt();
        }
        let included = Included::new(&self.active);
        let idx = included.indices();
        for &a in idx {
            for &b in idx {
                p[(a, b)] *= d[a] * d[b];
            }
        }
        (lambda, Some(unfaded))
    }
}

/// What a reply shows of `belief`: averaged over each gain's being as configured or not
/// ([`CalibrationConfig::nominal_average`]), or the posterior itself (weights 0) when that is off.
fn reply_average(calibration: &CalibrationConfig, belief: &Belief) -> NominalAverage {
    let Belief { q, theta, p } = belief;
    calibration
        .nominal_average(q, theta, p)
        .unwrap_or_else(|| NominalAverage {
            weight: [0.0; N_CAL],
            q: *q,
            p: belief.kinematic_cov(),
            theta: *theta,
            theta_var: p.fixed_view::<N_CAL, N_CAL>(6, 6).diagonal(),
        })
}

/// Frames per second in which the fading gain is expressed (the ultrasound's 30 Hz).
const FADING_RATE: f64 = 30.0;

/// Largest heading variance the fading leaves, rad² ((0.5 rad)², well below the 1 rad at
/// which a heading counts as unknown and a bank is started).
const MAX_FADED_HEADING_VAR: f64 = 0.25;

/// Joseph form for H = e_jᵀ, in place: P' = (I − K H) P (I − K H)ᵀ + r K Kᵀ
/// = P − K pⱼᵀ − pⱼ Kᵀ + (P_jj + r) K Kᵀ with pⱼ = P e_j, then symmetrised as ½(P' + P'ᵀ).
/// Each entry is computed with the operations, in the order, of that matrix expression.
/// Entries outside `included` are left alone: there pⱼ and K are zero, so they would not move.
#[inline]
fn joseph_update(p: &mut AugCov, pj: &AugState, kg: &AugState, c: f64, included: &Included) {
    let entry = |p: &AugCov, a: usize, b: usize| {
        p[(a, b)] - kg[a] * pj[b] - pj[a] * kg[b] + kg[a] * kg[b] * c
    };
    let idx = included.indices();
    for (nb, &b) in idx.iter().enumerate() {
        for &a in &idx[..=nb] {
            let v = (entry(p, a, b) + entry(p, b, a)) * 0.5;
            p[(a, b)] = v;
            p[(b, a)] = v;
        }
    }
}

/// The discrete process noise of one prediction, summed over its substeps: the composite
/// trapezoid `Q_d ← Φ_k Q_d Φ_kᵀ + (Q + Φ_k Q Φ_kᵀ) h/2` for everything but the stiff yaw-rate
/// noise, which is added in closed form at the end (with the damping of the first substep),
/// and the log-gains' random walk.
#[derive(Debug, Clone, Copy)]
pub struct NoiseSum {
    qc: StateCov,
    /// The diagonal of `qc`.
    qc_diag: [f64; 6],
    qd: StateCov,
    yaw_psd: f64,
    yaw_rate: f64,
}

impl NoiseSum {
    /// An empty sum for the continuous noise `noise`.
    pub fn new(noise: &ProcessNoise) -> Self {
        let mut qc_diag = noise.diag;
        qc_diag[5] = 0.0;
        NoiseSum {
            qc: StateCov::from_diagonal(&State::from(qc_diag)),
            qc_diag,
            qd: StateCov::zeros(),
            yaw_psd: noise.diag[5],
            yaw_rate: 0.0,
        }
    }

    /// Adds substep `k` of length `h`, whose yaw damping rate is `yaw_rate` (−J₅₅) and
    /// transition `phi_k`.
    pub fn add_substep(&mut self, k: usize, yaw_rate: f64, phi_k: &StateCov, h: f64) {
        if k == 0 {
            self.yaw_rate = yaw_rate;
        }
        let qc = &self.qc;
        // Φ_k's are the model Jacobian's exponentials: the transition pattern's products.
        self.qd = congruence_transition(phi_k, &self.qd)
            + (qc + congruence_diagonal(phi_k, &self.qc_diag)) * (0.5 * h);
    }

    /// The augmented Q_d over the whole interval `dt` of `filter`'s prediction.
    pub fn finish(mut self, filter: &Filter, dt: f64) -> AugCov {
        super::process::add_yaw_noise(&mut self.qd, self.yaw_rate, self.yaw_psd, dt);
        let mut qd_aug = AugCov::zeros();
        qd_aug.fixed_view_mut::<6, 6>(0, 0).copy_from(&self.qd);
        for (i, v) in filter.calibration_noise(dt).into_iter().enumerate() {
            qd_aug[(6 + i, 6 + i)] = v;
        }
        qd_aug
    }
}

/// True when a body velocity with friction crossed zero from outside the smoothing band.
pub(super) fn friction_reversal(p: &Plant, a: &State, b: &State) -> bool {
    let (a1, a2) = crate::model::body_velocity(a);
    let (b1, b2) = crate::model::body_velocity(b);
    let crossed =
        |ffr: f64, eps: f64, va: f64, vb: f64| ffr > 0.0 && va.abs() > 1.5 * eps && va * vb < 0.0;
    crossed(p.ffr[0], p.v_eps, a1, b1)
        || crossed(p.ffr[1], p.v_eps, a2, b2)
        || crossed(p.ffr[2], p.w_eps, a[5], b[5])
}

/// Heading is observable from positions only through the thrust direction and the velocity
/// direction: it needs thrust and a speed well above its uncertainty (model.md §4).
fn heading_observable(q: &State, p: &StateCov, u: GeneralizedForce) -> bool {
    let speed2 = q[1] * q[1] + q[3] * q[3];
    if u.force <= 1e-6 || speed2 <= 0.0 {
        return false;
    }
    let var = (q[1] * q[1] * p[(1, 1)] + 2.0 * q[1] * q[3] * p[(1, 3)] + q[3] * q[3] * p[(3, 3)])
        / speed2;
    let speed = speed2.sqrt();
    speed > 0.02 && speed > 3.0 * var.max(0.0).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{integrate::rosenbrock_step, jacobian};

    fn bits_equal(a: &AugCov, b: &AugCov) -> bool {
        a.iter().zip(b.iter()).all(|(x, y)| x == y)
    }

    #[test]
    fn structured_propagation_equals_the_dense_one() {
        let plant = SwimmerParams::default_preset().to_plant();
        let mut r = crate::sim::rng::Rng::new(5);
        for trial in 0..50 {
            let q = crate::model::random_state(&mut r);
            let u = GeneralizedForce::new(3.4, 0.9);
            let jac = jacobian(&plant, &q, u);
            let step = rosenbrock_step(&plant, &q, u, &jac, 1.0 / 60.0);
            let active = [trial % 2 == 0, trial % 3 == 0, trial % 5 == 0, false];
            let mut gamma = step.integral * sensitivity(&plant, &q, u, &active);
            // A random SPD P whose inactive gains are decoupled unit variances, as in a Belief.
            let mut l = AugCov::zeros();
            for i in 0..N_AUG {
                for j in 0..=i {
                    l[(i, j)] = r.uniform(-1.0, 1.0);
                }
                l[(i, i)] += 2.0;
            }
            let mut p = l * l.transpose();
            for (g, on) in active.iter().enumerate() {
                if !on {
                    p.row_mut(6 + g).fill(0.0);
                    p.column_mut(6 + g).fill(0.0);
                    p[(6 + g, 6 + g)] = 1.0;
                    assert!(gamma.column(g).iter().all(|v| *v == 0.0));
                }
            }
            let t = Transition {
                phi: step.phi,
                gamma,
            };
            let dense = t.matrix() * p * t.matrix().transpose();
            assert!(
                bits_equal(&t.propagate(&p, &active), &dense),
                "trial {trial}"
            );
            // A Φ outside the model's pattern takes the dense loops: still the same bits.
            let mut phi = step.phi;
            phi[(5, 0)] = 0.3;
            gamma[(0, 0)] += 1e-3;
            let t = Transition { phi, gamma };
            let dense = t.matrix() * p * t.matrix().transpose();
            let all = [true; N_CAL];
            assert!(
                bits_equal(&t.propagate(&p, &all), &dense),
                "trial {trial}, dense Φ"
            );
        }
    }
}
