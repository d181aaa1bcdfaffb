//! Tracking control of the underactuated swimmer (thesis §5.1 and Appendix A, corrected in
//! model.md §6) and the reference trajectories it tracks.
//!
//! - [`reference`](mod@reference): analytic paths (figure-8, circle, hold) and the reference signals of
//!   model.md §6.2 (`φ_r`, `v_3r`, `v̇_3r`, `v_1r`, `v_2r`, `F_1r`, feed-forward).
//! - [`tracking`](mod@tracking): the controller of model.md §6.5 (Dixon's unified transformation,
//!   `z_d` oscillator, one backstepping step through `η`), with its gains.
//!
//! Deviations from the thesis law (each documented where it lives, with the evidence):
//! - [`YawRealisation::ZeroOrderHold`] (default): τ̄1 is realised for the frame's hold
//!   instead of through the continuous-time inversion of thesis 5.1.5, which under a 30 Hz
//!   hold delivers only ≈ 0.2–0.4 of the commanded yaw acceleration. This was the cause of
//!   the loss of tracking in long runs.
//! - [`OscillatorLimit`] (opt-in; on in `sim::closed_loop::ClosedLoop::figure8`): δ_d
//!   becomes a state that rises when the errors would make the `z_d` oscillator outrun the
//!   frame rate; without it, it is the thesis schedule `γ0 e^{−γ1 t} + ε1`.
//! - [`quasi_static_sway`] for estimator feedback: the law is fed the sway velocity that
//!   balances the sway row instead of the poorly observed estimate.
//!
//! Symbols renamed from the thesis (model.md §1.4, §6.7): the filtered-error gain μ of
//! thesis eq. 6.1.2 is `lambda_r`; the auxiliary error ω of eq. 6.1.5 is `w_aux`.
//! Everything is in internal units (mm, mg, s; nN, nN·mm) and pure: time is an argument.

mod dual;
mod law;
pub mod reference;
mod step;
pub mod tracking;
pub(crate) mod yaw;

pub use reference::{Circle, Figure8, Hold, PathDerivatives, Reference, ReferenceSignals};
pub use tracking::{
    AuxErrors, ControlOutput, OscillatorLimit, TrackingController, TrackingErrors, TrackingGains,
    YawRealisation,
};

/// Errors of the control layer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControlError {
    /// An input or parameter that must be finite was NaN or infinite.
    #[error("{0} must be finite")]
    NonFinite(&'static str),
    /// A value that must be strictly positive was not.
    #[error("{0} must be positive (got {1})")]
    NotPositive(&'static str, f64),
    /// A value that must be non-zero was zero.
    #[error("{0} must not be zero")]
    Zero(&'static str),
    /// `g = p̈_r + a ṗ_r` vanishes (or nearly): `φ_r` is undefined, so the reference is not
    /// feasible for the underactuated swimmer (model.md §6.2). `t` is NaN when found by
    /// sampling a period at validation.
    #[error(
        "reference infeasible at t = {t} s: |g| = {g_norm} mm/s² (the reference must keep moving)"
    )]
    InfeasibleReference {
        /// Time, s.
        t: f64,
        /// |g|, mm/s².
        g_norm: f64,
    },
    /// The control law produced a non-finite value (e.g. overflow far from the reference).
    #[error("control law produced a non-finite {0}")]
    NonFiniteOutput(&'static str),
    /// A value that must be finite and non-negative was not.
    #[error("{0} (finite, >= 0) must be finite")]
    NegativeOrNonFinite(&'static str),
}

impl ControlError {
    /// The offending input or parameter (`k1`, `radius`, `center.x`, `plant.m`, `dt`); `None`
    /// when the reference or the law as a whole failed.
    pub fn field(&self) -> Option<&'static str> {
        match self {
            ControlError::NonFinite(n)
            | ControlError::NotPositive(n, _)
            | ControlError::Zero(n)
            | ControlError::NegativeOrNonFinite(n) => Some(n),
            ControlError::InfeasibleReference { .. } | ControlError::NonFiniteOutput(_) => None,
        }
    }
}

/// Wraps an angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let w = a - std::f64::consts::TAU * (a / std::f64::consts::TAU).round();
    if w <= -std::f64::consts::PI {
        w + std::f64::consts::TAU
    } else {
        w
    }
}

/// `angle + 2πk` with k chosen so that the result is within π of `near`.
pub fn unwrap_near(angle: f64, near: f64) -> f64 {
    near + wrap_angle(angle - near)
}

#[cfg(test)]
mod tests;

/// The root of `Yv2 v2 + Ffr2 σ(v2) = rhs` (σ = tanh(·/v_eps)), mm/s.
///
/// The left side is strictly increasing and odd, so the root lies between 0 and `rhs/Yv2`.
/// Plain Newton from `rhs/Yv2` diverges once that start is a few `v_eps` out (tanh is flat
/// there, so the first step overshoots to ≈ ∓Ffr2/Yv2 and then cycles): for the default
/// preset it returned a sway of ≈ 0.63 mm/s instead of ≈ 1 µm/s as soon as
/// `|v1 v3| ≳ 0.75 mm·rad/s²`, which injected ≈ 2a·0.63 ≈ 38 mm/s² into the law's drift `f`.
/// Newton is therefore kept inside the bracket and falls back to bisection.
pub(crate) fn solve_sway_balance(plant: &crate::model::Plant, rhs: f64) -> f64 {
    if rhs == 0.0 {
        return 0.0;
    }
    let g = |v: f64| {
        let (sig, dsig) = crate::model::dynamics::smooth_sign(v, plant.v_eps);
        (
            plant.yv2 * v + plant.ffr[1] * sig - rhs,
            plant.yv2 + plant.ffr[1] * dsig,
        )
    };
    let edge = rhs / plant.yv2;
    let (mut lo, mut hi) = if edge > 0.0 { (0.0, edge) } else { (edge, 0.0) };
    // Start from the friction-dominated (linearised tanh) solution, inside the bracket.
    let mut v = (rhs / (plant.yv2 + plant.ffr[1] / plant.v_eps)).clamp(lo, hi);
    for _ in 0..200 {
        let (gv, dg) = g(v);
        if gv == 0.0 {
            return v;
        }
        if gv > 0.0 {
            hi = v;
        } else {
            lo = v;
        }
        let newton = v - gv / dg;
        let next = if newton > lo && newton < hi {
            newton
        } else {
            0.5 * (lo + hi)
        };
        if (next - v).abs() <= 1e-15 * (1.0 + v.abs()) {
            return next;
        }
        v = next;
    }
    v
}

/// Replaces the body sway velocity of `q` by its quasi-static value, the root of
/// `Yv2 v2 + Ffr2 σ(v2) = −m v1 v3` (the sway row of model.md §1.1 with v̇2 = 0).
///
/// Why: the law's drift `f` and `u̇_d1` weigh v2 with gains of order 2a‖z_d‖/δ² ≈ 300, and v2
/// is the least observable velocity (it is the sideways slip, ≈ 4 µm/s, while the estimator's
/// velocity error is ≈ 10 µm/s and a heading error δφ adds speed·δφ). Sway relaxes in
/// m/Yv2 = 33 ms (1 ms with friction), so the quasi-static value is accurate to the estimate
/// of v1 and v3, which are well observed. Used for estimator-only feedback.
pub fn quasi_static_sway(
    plant: &crate::model::Plant,
    q: &crate::model::State,
) -> crate::model::State {
    let (s, c) = q[4].sin_cos();
    let (v1, _) = crate::model::body_velocity(q);
    let rhs = -plant.m * v1 * q[5];
    let v2 = solve_sway_balance(plant, rhs);
    let mut out = *q;
    out[1] = c * v1 - s * v2;
    out[3] = s * v1 + c * v2;
    out
}
