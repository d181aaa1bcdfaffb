//! State-dependent coefficient (SDC) factorisations A1–A5 of the dynamics and their convex
//! combination A(ρ) = Σ ρ_i A_i (thesis eq. 4.3.1–4.3.6, corrected per model.md §1.3, §2).
//!
//! For every ρ on the simplex, `A(ρ, q) q + B(q) u + d(q) = f(q, u)` exactly. The heading
//! column is built with the singularity-free ε-blend of model.md §2.4 instead of the thesis's
//! division by q5, which keeps the identity exact and every entry bounded at φ = 0.

use serde::{Deserialize, Serialize};

use super::{Plant, State, StateCov};

/// Convex SDC weights ρ = (ρ1 … ρ5) on the probability simplex (thesis eq. 4.3.1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "[f64; 5]", into = "[f64; 5]")]
pub struct Rho([f64; 5]);

/// Tolerance on Σρ_i = 1 accepted from users.
pub const SIMPLEX_TOLERANCE: f64 = 1e-9;

/// ρ is not on the simplex.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RhoError {
    /// A weight is NaN, infinite or negative.
    #[error("rho[{0}] = {1} must be finite and non-negative")]
    BadWeight(usize, f64),
    /// The weights do not sum to one.
    #[error("rho must sum to 1 (sum = {0})")]
    NotNormalized(f64),
}

impl RhoError {
    /// The offending member: `rho[i]` for one weight, `rho` for their sum.
    pub fn field(&self) -> String {
        match self {
            RhoError::BadWeight(i, _) => format!("rho[{i}]"),
            RhoError::NotNormalized(_) => "rho".to_string(),
        }
    }
}

impl Rho {
    /// Uniform weights (0.2 each): every factorisation contributes, heading is observable.
    pub const UNIFORM: Rho = Rho([0.2; 5]);
    /// Thesis Table 6 (fitted to the thesis's own recording; a reproduction preset only).
    pub const TABLE6: Rho = Rho([0.0004, 0.5986, 0.0006, 0.3999, 0.0005]);

    /// Validates and builds ρ; the weights are renormalised to sum to exactly one.
    pub fn new(w: [f64; 5]) -> Result<Self, RhoError> {
        for (i, &v) in w.iter().enumerate() {
            if !v.is_finite() || v < 0.0 {
                return Err(RhoError::BadWeight(i, v));
            }
        }
        let sum: f64 = w.iter().sum();
        if (sum - 1.0).abs() > SIMPLEX_TOLERANCE {
            return Err(RhoError::NotNormalized(sum));
        }
        Ok(Rho(w.map(|v| v / sum)))
    }

    /// The weights.
    pub fn weights(&self) -> [f64; 5] {
        self.0
    }

    /// The vertex ρ = e_i (factorisation A_{i+1} alone).
    pub fn vertex(i: usize) -> Rho {
        let mut w = [0.0; 5];
        w[i] = 1.0;
        Rho(w)
    }

    /// ρ from non-negative weights that need not sum to one (an adaptive estimator's
    /// posterior); `None` if they are not finite, negative, or all zero.
    pub fn normalised(w: [f64; 5]) -> Option<Rho> {
        let sum: f64 = w.iter().sum();
        (w.iter().all(|v| v.is_finite() && *v >= 0.0) && sum > 0.0).then(|| Rho(w.map(|v| v / sum)))
    }
}

impl Default for Rho {
    fn default() -> Self {
        Rho::UNIFORM
    }
}

impl TryFrom<[f64; 5]> for Rho {
    type Error = RhoError;
    fn try_from(w: [f64; 5]) -> Result<Self, RhoError> {
        Rho::new(w)
    }
}

impl From<Rho> for [f64; 5] {
    fn from(r: Rho) -> Self {
        r.0
    }
}

/// The four velocity-coupling coefficients of the x and y rows (model.md §1.3, derived):
/// `(C21, C41, C22, C42)` such that ẍ ∋ C21 ẋ + C41 ẏ and ÿ ∋ C22 ẋ + C42 ẏ.
pub fn velocity_coefficients(p: &Plant, phi: f64) -> (f64, f64, f64, f64) {
    let (s, c) = phi.sin_cos();
    let (x, y) = (p.xv1, p.yv2);
    let c21 = -(x * c * c + y * s * s) / p.m;
    let cross = (y - x) * s * c / p.m;
    let c42 = -(x * s * s + y * c * c) / p.m;
    (c21, cross, cross, c42)
}

/// The skeleton shared by every A_i: integrators and yaw damping.
fn skeleton(p: &Plant) -> StateCov {
    let mut a = StateCov::zeros();
    a[(0, 1)] = 1.0;
    a[(2, 3)] = 1.0;
    a[(4, 5)] = 1.0;
    a[(5, 5)] = -p.nv3 / p.i0;
    a
}

/// A(ρ, q) with the ε-blend of the heading column (model.md §2.2 written out, §2.4).
///
/// `eps` is the blend width in rad (≈ 0.1); it must be positive.
pub fn sdc_matrix(p: &Plant, q: &State, rho: &Rho, eps: f64) -> StateCov {
    let [_, r2, r3, r4, r5] = rho.0;
    let (c21, c41, c22, c42) = velocity_coefficients(p, q[4]);
    let q5 = q[4];
    let den = q5 * q5 + eps * eps;
    let g = q5 / den;
    let h = eps * eps / den;
    let mut a = skeleton(p);
    a[(1, 1)] = c21 * (1.0 - r2 + r2 * h);
    a[(1, 3)] = c41 * (1.0 - r3 + r3 * h);
    a[(1, 4)] = (r2 * c21 * q[1] + r3 * c41 * q[3]) * g;
    a[(3, 1)] = c22 * (1.0 - r5 + r5 * h);
    a[(3, 3)] = c42 * (1.0 - r4 + r4 * h);
    a[(3, 4)] = (r4 * c42 * q[3] + r5 * c22 * q[1]) * g;
    a
}

/// One of the five individual factorisations A_i (i = 1…5), for tests and diagnostics.
pub fn factorization(p: &Plant, q: &State, i: usize, eps: f64) -> StateCov {
    let mut w = [0.0; 5];
    w[i - 1] = 1.0;
    sdc_matrix(p, q, &Rho(w), eps)
}

/// Hybrid gain matrix: the A1 velocity block with the sway friction factored into it, plus the
/// *Jacobian* heading column (model.md §2.4, "rotation invariance"). Used only for the gain.
///
/// The sway friction is an SDC factorisation of its own: `Ffr2 σ(v2) = (Ffr2 σ(v2)/v2) · v2`
/// with the bounded secant `σ(v)/v ≤ 1/v_eps`, so the velocity block is
/// `−R diag(Xv1, Yv2 + Ffr2 σ2/v2) Rᵀ / m`. Sway is unactuated and stays inside the friction's
/// smoothing band (|v2| ≈ 4 µm/s against v_eps = 20 µm/s), where the secant is the local slope:
/// without it the gain believes the sway velocity relaxes in m/Yv2 = 33 ms while friction pins
/// it within about 1 ms, and a calibrating SDC estimator mistakes sway for heading. On the
/// driven axes (surge at 0.5 mm/s, yaw at 0.25 rad/s, far outside the band) the secant would
/// overstate the damping by the friction-to-drag ratio (4× in surge, 3× in yaw), so friction
/// stays in the affine term d(q) there, as in the thesis. Measured on simulated circles with
/// ±10 % actuator mismatch, the calibrated SDC estimator's position RMSE went from 0.48× raw
/// (drag-only block) to 0.17× (this block); factoring surge and yaw as well made it 0.55×.
pub fn hybrid_matrix(p: &Plant, q: &State, jac: &StateCov) -> StateCov {
    let (s, c) = q[4].sin_cos();
    let v2 = -s * q[1] + c * q[3];
    let d1 = p.xv1;
    let d2 = p.yv2 + p.ffr[1] * secant(v2, p.v_eps);
    let mut a = skeleton(p);
    a[(1, 1)] = -(d1 * c * c + d2 * s * s) / p.m;
    a[(1, 3)] = -(d1 - d2) * s * c / p.m;
    a[(3, 1)] = a[(1, 3)];
    a[(3, 3)] = -(d1 * s * s + d2 * c * c) / p.m;
    a[(1, 4)] = jac[(1, 4)];
    a[(3, 4)] = jac[(3, 4)];
    a
}

/// σ(v)/v = tanh(v/ε)/v, continuous at 0 (→ 1/ε) and bounded by 1/ε.
fn secant(v: f64, eps: f64) -> f64 {
    let x = v / eps;
    if x.abs() < 1e-6 {
        (1.0 - x * x / 3.0) / eps
    } else {
        x.tanh() / v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{GeneralizedForce, SwimmerParams, dynamics};
    use crate::sim::rng::Rng;

    fn random_simplex(r: &mut Rng) -> Rho {
        let e: [f64; 5] = std::array::from_fn(|_| -r.uniform(1e-12, 1.0).ln());
        let s: f64 = e.iter().sum();
        Rho::new(e.map(|v| v / s)).unwrap()
    }

    /// Σρ_i A_i(q) q + B(q) u + d(q) = f(q, u) to 1e-10 relative (model.md §2.2).
    #[test]
    fn sdc_identity_reproduces_dynamics() {
        let mut r = Rng::new(7);
        for params in [SwimmerParams::default_preset(), SwimmerParams::thesis()] {
            let p = params.to_plant();
            for _ in 0..2000 {
                let q = State::new(
                    r.uniform(-4.0, 4.0),
                    r.uniform(-2.0, 2.0),
                    r.uniform(-4.0, 4.0),
                    r.uniform(-2.0, 2.0),
                    if r.uniform(0.0, 1.0) < 0.1 {
                        0.0
                    } else {
                        r.uniform(-20.0, 20.0)
                    },
                    r.uniform(-1.0, 1.0),
                );
                let u = GeneralizedForce::new(r.uniform(0.0, 5.0), r.uniform(-3.0, 3.0));
                let rho = random_simplex(&mut r);
                let eps = r.uniform(0.01, 0.5);
                let a = sdc_matrix(&p, &q, &rho, eps);
                let b = dynamics::input_matrix(&p, &q);
                let d = dynamics::friction_term(&p, &q);
                let lhs = a * q + b * nalgebra::Vector2::new(u.force, u.torque) + d;
                let rhs = dynamics::f(&p, &q, u);
                let scale = rhs.norm().max(a.abs().max() * q.norm());
                let err = (lhs - rhs).norm() / scale;
                assert!(
                    err < 1e-10,
                    "relative error {err} at q = {q:?}, rho = {rho:?}"
                );
            }
        }
    }

    #[test]
    fn heading_column_is_bounded_at_zero_heading() {
        let p = SwimmerParams::default_preset().to_plant();
        let q = State::new(1.0, 0.5, 1.0, 0.1, 0.0, 0.2);
        let a = sdc_matrix(&p, &q, &Rho::UNIFORM, 0.1);
        assert!(a.iter().all(|v| v.is_finite()));
        assert_eq!(a[(1, 4)], 0.0);
        // At φ = 0 the blend falls back to A1 exactly.
        let a1 = factorization(&p, &q, 1, 0.1);
        assert!((a - a1).abs().max() < 1e-15);
    }

    #[test]
    fn rho_validation() {
        assert!(Rho::new([0.2; 5]).is_ok());
        assert!(matches!(
            Rho::new([0.5, 0.5, 0.5, 0.0, 0.0]),
            Err(RhoError::NotNormalized(_))
        ));
        assert!(matches!(
            Rho::new([1.2, -0.2, 0.0, 0.0, 0.0]),
            Err(RhoError::BadWeight(1, _))
        ));
        assert!(matches!(
            Rho::new([f64::NAN, 0.0, 0.0, 0.0, 1.0]),
            Err(RhoError::BadWeight(0, _))
        ));
        let t6: f64 = Rho::TABLE6.weights().iter().sum();
        assert!((t6 - 1.0).abs() < 1e-12);
    }
}
