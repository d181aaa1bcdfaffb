//! Unscented Kalman filter (Julier & Uhlmann 1997; the scaled sigma points of Wan & van der
//! Merwe 2000), the third estimator kind, in the same pipeline as the EKF and the SDC
//! estimator: the same checks, gate, sequential Joseph updates, calibration states, commit.
//!
//! Prediction: 2n + 1 sigma points of the augmented posterior (n = 6 + the calibrated gains;
//! gains not calibrated are not sampled) are carried through the nonlinear model, each with
//! its own gains. The stiff modes (yaw damping, friction inside its smoothing band) forbid an
//! explicit step, so every point takes its own exponential Rosenbrock–Euler step (its own
//! Jacobian: a Ψ frozen at the central point mis-damps the points outside the friction band).
//! The points need only their state, so the step is
//! [`LinearFlow`](crate::model::integrate::LinearFlow): the same linearised step solved
//! through the Jacobian's block structure with scalar φ-functions instead of a 6×6 matrix
//! exponential per point. A point's substep is refined where a friction axis changes regime
//! during it (stops, reverses or leaves the smoothing band; `propagate_point`): a single
//! linearised step keeps the friction's frozen slope across the change, and points
//! overshooting through v = 0 biased the predicted speed upwards, which the filter paid for
//! with a thrust gain at the 0.25 clamp (issue 14's UKF failures). Mean and covariance are the weighted sample moments plus the EKF's
//! Q_d, with the central point's transition. The
//! measurements are linear (positions), so the update is the shared Kalman update, which the
//! unscented transform would reproduce exactly.
//!
//! α = 1 (points at ±√n σ, all weights positive), not the 1e-3 of robot_localization: with
//! the smoothed Coulomb friction (σ = tanh(v/0.02 mm/s)) a tiny spread makes the transform
//! extrapolate the friction's curvature inside the band over the whole prior, and one step
//! from the default prior (σ_v = 1 mm/s) predicted ẋ = 124 mm/s (`one_step_from_the_default_
//! prior_stays_physical`). With α = 1 the points average the friction over the spread.
//! Heading is unwrapped inside the filter; the points spread it by √n σ_φ ≤ 1.1 rad for the
//! bank's members (σ_φ = π/8), well inside ±π, so its sample mean needs no circular treatment.
//! Allocation-free: every array is fixed-size.

use nalgebra::SVector;
use serde::{Deserialize, Serialize};

use super::calibration::{AugCov, CalibrationConfig, N_AUG, effective};
use super::filter::{Belief, Filter, NoiseSum, Prior, friction_reversal};
use super::{
    AppliedInput, Estimate, EstimateError, Estimator, EstimatorKind, FilterConfig, GainMethod,
    HeadingBankConfig, InitialState, Measurement,
};
use crate::model::integrate::LinearFlow;
use crate::model::{GeneralizedForce, Plant, State, SwimmerParams};

/// Largest number of sigma points (2·N_AUG + 1).
const MAX_POINTS: usize = 2 * N_AUG + 1;

/// Sigma-point scaling of the UKF (Wan & van der Merwe).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SigmaPoints {
    /// Spread α of the points around the mean, in (0, 1] (default 1: the points sit at
    /// ±√n σ; see the module docs for why not robot_localization's 1e-3).
    #[schema(exclusive_minimum = 0.0, maximum = 1.0)]
    pub alpha: f64,
    /// Prior-knowledge term β (2 is optimal for Gaussians), in [0, 10] (default 2).
    #[schema(minimum = 0.0, maximum = 10.0)]
    pub beta: f64,
    /// Secondary scaling κ, in [0, 10] (default 0).
    #[schema(minimum = 0.0, maximum = 10.0)]
    pub kappa: f64,
}

impl Default for SigmaPoints {
    fn default() -> Self {
        SigmaPoints {
            alpha: 1.0,
            beta: 2.0,
            kappa: 0.0,
        }
    }
}

/// UKF configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
#[schema(as = UkfDto)]
pub struct UkfConfig {
    /// Sigma-point scaling.
    pub sigma_points: SigmaPoints,
    /// Shared filter settings (default `max_substep` 1/30 s, as the EKF's; also when
    /// `filter` is given in part).
    #[serde(deserialize_with = "super::config::ekf_filter")]
    pub filter: FilterConfig,
    /// Online calibration (default: thrust and torque gains, and the friction scale with prior
    /// σ 0.3, estimated: relinearised by the refinement, the friction scale is what the
    /// sigma points need to follow a swimmer through the friction band).
    #[serde(deserialize_with = "super::config::ukf_calibration")]
    pub calibration: CalibrationConfig,
    /// Heading hypotheses while the heading is unknown.
    pub heading_bank: HeadingBankConfig,
}

impl Default for UkfConfig {
    fn default() -> Self {
        UkfConfig {
            sigma_points: SigmaPoints::default(),
            filter: super::EkfConfig::default().filter,
            calibration: CalibrationConfig {
                friction: super::calibration::GainConfig {
                    prior_sigma: 0.3,
                    ..Default::default()
                },
                ..CalibrationConfig::default()
            },
            heading_bank: HeadingBankConfig::default(),
        }
    }
}

impl UkfConfig {
    /// Validates every field.
    pub fn validate(&self) -> Result<(), EstimateError> {
        self.filter.validate()?;
        self.calibration.validate()?;
        self.heading_bank.validate()?;
        let s = &self.sigma_points;
        if !(s.alpha.is_finite() && s.alpha > 0.0 && s.alpha <= 1.0) {
            return Err(EstimateError::field(
                "sigma_points.alpha",
                format!(
                    "must be in (0, 1] (got {})",
                    super::calibration::short(s.alpha)
                ),
            ));
        }
        for (name, v) in [
            ("sigma_points.beta", s.beta),
            ("sigma_points.kappa", s.kappa),
        ] {
            if !(v.is_finite() && (0.0..=10.0).contains(&v)) {
                return Err(EstimateError::field(
                    name,
                    format!("must be in [0, 10] (got {})", super::calibration::short(v)),
                ));
            }
        }
        Ok(())
    }
}

/// The unscented Kalman filter.
#[derive(Debug, Clone)]
pub struct Ukf {
    filter: Filter,
    cfg: UkfConfig,
    /// Indices of the sampled dimensions (the 6 kinematic states, then the calibrated gains).
    dims: [usize; N_AUG],
    n: usize,
}

impl Ukf {
    /// A new UKF at the prior `init`.
    pub fn new(
        params: &SwimmerParams,
        cfg: &UkfConfig,
        init: &InitialState,
    ) -> Result<Self, EstimateError> {
        cfg.validate()?;
        let filter = Filter::new(params, &cfg.filter, &cfg.calibration, init)?;
        let mut dims = [0; N_AUG];
        let mut n = 0;
        for (i, on) in [true; 6].iter().chain(filter.active_gains()).enumerate() {
            if *on {
                dims[n] = i;
                n += 1;
            }
        }
        Ok(Ukf {
            filter,
            cfg: *cfg,
            dims,
            n,
        })
    }

    /// The shared filter (posterior in internal units).
    pub fn filter(&self) -> &Filter {
        &self.filter
    }

    /// The shared filter, mutable (for a refinement of its posterior).
    pub fn filter_mut(&mut self) -> &mut Filter {
        &mut self.filter
    }
}

/// Sigma-point prediction of the augmented belief over `dt` (see the module docs).
fn sigma_point_prior(
    filter: &Filter,
    points: &SigmaPoints,
    dims: &[usize],
    u: GeneralizedForce,
    dt: f64,
) -> Result<Belief, EstimateError> {
    let post = filter.belief();
    let chol = post
        .p
        .cholesky()
        .ok_or(EstimateError::Numerical("covariance not positive definite"))?;
    let l = chol.l();
    let n = dims.len() as f64;
    let SigmaPoints { alpha, beta, kappa } = *points;
    let lambda = alpha * alpha * (n + kappa) - n;
    let c = (n + lambda).sqrt();
    let wm0 = lambda / (n + lambda);
    let wc0 = wm0 + 1.0 - alpha * alpha + beta;
    let wi = 0.5 / (n + lambda);
    let mut mean0 = SVector::<f64, N_AUG>::zeros();
    mean0.fixed_rows_mut::<6>(0).copy_from(&post.q);
    mean0
        .fixed_rows_mut::<{ super::calibration::N_CAL }>(6)
        .copy_from(&post.theta);
    let count = 2 * dims.len() + 1;
    let mut pts = [mean0; MAX_POINTS];
    for (k, &d) in dims.iter().enumerate() {
        let col = l.column(d) * c;
        pts[1 + k] += col;
        pts[1 + dims.len() + k] -= col;
    }
    let steps = (dt / filter.config().max_substep - 1e-9).ceil().max(1.0) as usize;
    let h = dt / steps as f64;
    let plant = filter.plant();
    let noise = filter.process_noise(u);
    let mut qd = NoiseSum::new(&noise);
    for (i, pt) in pts.iter_mut().take(count).enumerate() {
        let theta = pt
            .fixed_rows::<{ super::calibration::N_CAL }>(6)
            .into_owned();
        let (pi, ui) = effective(plant, u, &theta);
        let q: State = pt.fixed_rows::<6>(0).into_owned();
        // The central point (the posterior mean) also carries the transition of the
        // additive process noise Q_d.
        let q = propagate_point(&pi, ui, &q, dt, h, (i == 0).then_some(&mut qd));
        pt.fixed_rows_mut::<6>(0).copy_from(&q);
    }
    let mut mean = pts[0] * wm0;
    for pt in &pts[1..count] {
        mean += pt * wi;
    }
    let mut p = AugCov::zeros();
    for (k, pt) in pts[..count].iter().enumerate() {
        let d = pt - mean;
        p += d * d.transpose() * if k == 0 { wc0 } else { wi };
    }
    // Gains not sampled keep their placeholder variance (they never couple).
    for i in 6..N_AUG {
        if !dims.contains(&i) {
            p[(i, i)] = post.p[(i, i)];
        }
    }
    p += qd.finish(filter, dt);
    let p = (p + p.transpose()) * 0.5;
    Ok(Belief {
        q: mean.fixed_rows::<6>(0).into_owned(),
        theta: mean
            .fixed_rows::<{ super::calibration::N_CAL }>(6)
            .into_owned(),
        p,
    })
}

/// Shortest substep of a sigma point: a frame of 1/30 s in 64 pieces, as the EKF's refinement
/// ([`Filter::predict`]).
const MIN_SUBSTEP_FRACTION: f64 = 1.0 / 64.0;

/// One sigma point over `dt` by linearised (Rosenbrock) substeps of at most `h`. A substep is
/// redone in quarters (down to `dt`/64) when a Coulomb friction axis changes regime during
/// it: its velocity crosses zero from outside the smoothing band (the EKF's friction-reversal
/// test, [`Filter::predict`]) or leaves the band; after an accepted substep the length
/// doubles back towards `h`. A linearisation freezes the friction's slope, so a single step
/// across such a change is badly wrong: a point at sway 0.24 mm/s ends the frame at −0.30
/// mm/s instead of ≈ 0 (the friction kept past the stop), a surge point at −0.2 mm/s under
/// the circle's thrust at +1.05 mm/s instead of +0.13 (the friction kept pushing forward),
/// one at +0.02 mm/s at 0.04 instead of 0.15 (the band's slope kept outside it). With the
/// refinement the points end within 0.002 mm/s of a 10 µs RK4 reference
/// (`sigma_points_stop_at_the_friction_band`). When `qd` is given, each accepted substep is
/// added to it.
fn propagate_point(
    p: &Plant,
    u: GeneralizedForce,
    q0: &State,
    dt: f64,
    h: f64,
    mut qd: Option<&mut NoiseSum>,
) -> State {
    let h_min = dt * MIN_SUBSTEP_FRACTION;
    let mut q = *q0;
    let (mut t, mut hk, mut k) = (0.0, h, 0);
    while dt - t > 1e-12 * dt {
        let step = hk.min(dt - t);
        let flow = LinearFlow::new(p, &q, u, step);
        let next = q + flow.apply(&State::zeros(), true);
        if step > h_min * (1.0 + 1e-9)
            && (friction_reversal(p, &q, &next) || leaves_band(p, &q, &next))
        {
            hk = (step * 0.25).max(h_min);
            continue;
        }
        if let Some(qd) = qd.as_deref_mut() {
            qd.add_substep(k, flow.yaw_damping(), &flow.transition(), step);
        }
        q = next;
        t += step;
        k += 1;
        hk = (hk * 2.0).min(h);
    }
    q
}

/// True when a body velocity with friction starts inside the smoothing band (|v| < 1.5 ε)
/// and ends outside it.
fn leaves_band(p: &Plant, a: &State, b: &State) -> bool {
    let (a1, a2) = crate::model::body_velocity(a);
    let (b1, b2) = crate::model::body_velocity(b);
    let out = |ffr: f64, eps: f64, va: f64, vb: f64| {
        ffr > 0.0 && va.abs() < 1.5 * eps && vb.abs() > 1.5 * eps
    };
    out(p.ffr[0], p.v_eps, a1, b1)
        || out(p.ffr[1], p.v_eps, a2, b2)
        || out(p.ffr[2], p.w_eps, a[5], b[5])
}

impl Estimator for Ukf {
    fn step(
        &mut self,
        t: f64,
        u: AppliedInput,
        z: &Measurement,
    ) -> Result<Estimate, EstimateError> {
        let (points, dims) = (&self.cfg.sigma_points, &self.dims[..self.n]);
        let (est, _) = self.filter.step_with(t, u, z, |f, input| {
            let belief = sigma_point_prior(f, points, dims, input.u, input.dt)?;
            Ok(Prior::new(belief, GainMethod::Unscented))
        })?;
        Ok(est)
    }

    fn latest(&self) -> Estimate {
        self.filter.latest()
    }

    fn kind(&self) -> EstimatorKind {
        EstimatorKind::Ukf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sigma points near the friction's smoothing band, one frame on the circle's input (and
    /// on 80 % of its thrust, just below the surge friction): a single linearised step is up to
    /// 0.9 mm/s off where a friction axis changes regime (stops, reverses, leaves the band);
    /// the refined step ends within 0.003 mm/s (and 0.003 rad/s) of a 10 µs RK4 reference.
    #[test]
    fn sigma_points_stop_at_the_friction_band() {
        let plant = SwimmerParams::default_preset().to_plant();
        let dt = 1.0 / 30.0;
        let body = |q: &State| {
            let (s, c) = q[4].sin_cos();
            [c * q[1] + s * q[3], -s * q[1] + c * q[3], q[5]]
        };
        let mut worst_single: f64 = 0.0;
        for force in [3.433e-9, 0.8 * 3.433e-9] {
            let u = GeneralizedForce::from_si(force, 9.44e-13);
            // Body-frame surge, sway (mm/s) and yaw rate (rad/s) at heading 0.6 rad.
            for (v1, v2, w) in [
                (0.5, 0.24, 0.25),
                (-0.2, 0.0, 0.25),
                (0.07, -0.1, 0.25),
                (0.5, 0.04, 0.25),
                (0.1, 0.04, -0.1),
                (0.02, 0.0, 0.3),
                (-0.05, 0.03, 0.25),
                (1.5, -0.5, 1.0),
            ] {
                let phi: f64 = 0.6;
                let (s, c) = phi.sin_cos();
                let q = State::new(3.0, c * v1 - s * v2, 2.0, s * v1 + c * v2, phi, w);
                let reference = crate::model::integrate::propagate(&plant, &q, u, dt, 1e-5);
                let single = q + LinearFlow::new(&plant, &q, u, dt).apply(&State::zeros(), true);
                let refined = propagate_point(&plant, u, &q, dt, dt, None);
                let (r, o, n) = (body(&reference), body(&single), body(&refined));
                let err = |a: [f64; 3]| (0..3).map(|i| (a[i] - r[i]).abs()).fold(0.0, f64::max);
                worst_single = worst_single.max(err(o));
                assert!(
                    err(n) < 3e-3,
                    "start ({v1}, {v2}, {w}), F {force:e}: reference {r:?}, refined {n:?}, single {o:?}"
                );
                let dpos = (refined[0] - reference[0]).hypot(refined[2] - reference[2]);
                assert!(dpos < 1e-4, "position off by {dpos} mm");
            }
        }
        assert!(worst_single > 0.5, "{worst_single}");
    }

    /// From the default prior (at rest, σ_v = 1 mm/s, σ_ω = 0.5 rad/s) under the circle's
    /// thrust and torque, a few predictions stay where the EKF's are: speed below 1 mm/s.
    #[test]
    fn one_step_from_the_default_prior_stays_physical() {
        let params = SwimmerParams::default_preset();
        let init = InitialState {
            x: 3e-3,
            y: 2e-3,
            phi: 0.7,
            ..InitialState::default()
        };
        let u = AppliedInput {
            force: 3.433e-9,
            torque: 9.44e-13,
        };
        let mut ukf = Ukf::new(&params, &UkfConfig::default(), &init).unwrap();
        let mut ekf =
            super::super::Ekf::new(&params, &super::super::EkfConfig::default(), &init).unwrap();
        for k in 0..4 {
            let t = f64::from(k) / 30.0;
            let a = ukf.step(t, u, &Measurement::default()).unwrap();
            let b = ekf.step(t, u, &Measurement::default()).unwrap();
            let speed = a.state[1].hypot(a.state[3]);
            assert!(speed < 1e-3, "UKF speed {speed} m/s at step {k}");
            // Within the prior's position σ (50 µm) of the EKF's (the points average friction).
            assert!(
                (a.state[0] - b.state[0]).abs() < 5e-5,
                "x {} vs {}",
                a.state[0],
                b.state[0]
            );
            assert!(a.covariance.cholesky().is_some());
        }
    }
}
