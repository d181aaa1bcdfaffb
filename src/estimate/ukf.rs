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
//! exponential per point. Mean and covariance are the weighted sample moments plus the EKF's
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
use super::filter::{Belief, Filter, NoiseSum, Prior};
use super::{
    AppliedInput, Estimate, EstimateError, Estimator, EstimatorKind, FilterConfig, GainMethod,
    HeadingBankConfig, InitialState, Measurement,
};
use crate::model::integrate::LinearFlow;
use crate::model::{GeneralizedForce, State, SwimmerParams};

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
    /// Online calibration (default: thrust and torque gains estimated).
    pub calibration: CalibrationConfig,
    /// Heading hypotheses while the heading is unknown.
    pub heading_bank: HeadingBankConfig,
}

impl Default for UkfConfig {
    fn default() -> Self {
        UkfConfig {
            sigma_points: SigmaPoints::default(),
            filter: super::EkfConfig::default().filter,
            calibration: CalibrationConfig::default(),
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
    for k in 0..steps {
        for (i, pt) in pts.iter_mut().take(count).enumerate() {
            let theta = pt
                .fixed_rows::<{ super::calibration::N_CAL }>(6)
                .into_owned();
            let (pi, ui) = effective(plant, u, &theta);
            let q: State = pt.fixed_rows::<6>(0).into_owned();
            let flow = LinearFlow::new(&pi, &q, ui, h);
            if i == 0 {
                // The central point (the posterior mean) also carries the transition of the
                // additive process noise Q_d.
                qd.add_substep(k, flow.yaw_damping(), &flow.transition(), h);
            }
            pt.fixed_rows_mut::<6>(0)
                .copy_from(&(q + flow.apply(&State::zeros(), true)));
        }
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
