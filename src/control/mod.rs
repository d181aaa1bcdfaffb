//! Tracking control of the underactuated swimmer (thesis §5.1 and Appendix A, corrected in
//! model.md §6) and the reference trajectories it tracks.
//!
//! - [`reference`](mod@reference): analytic paths (figure-8, circle, hold) and the reference signals of
//!   model.md §6.2 (`φ_r`, `v_3r`, `v̇_3r`, `v_1r`, `v_2r`, `F_1r`, feed-forward).
//! - [`tracking`](mod@tracking): the controller of model.md §6.5 (Dixon's unified transformation,
//!   `z_d` oscillator, one backstepping step through `η`), with its gains.
//!
//! Symbols renamed from the thesis (model.md §1.4, §6.7): the filtered-error gain μ of
//! thesis eq. 6.1.2 is `lambda_r`; the auxiliary error ω of eq. 6.1.5 is `w_aux`.
//! Everything is in internal units (mm, mg, s; nN, nN·mm) and pure: time is an argument.

mod dual;
mod law;
pub mod reference;
mod step;
pub mod tracking;

pub use reference::{Circle, Figure8, Hold, PathDerivatives, Reference, ReferenceSignals};
pub use tracking::{AuxErrors, ControlOutput, TrackingController, TrackingErrors, TrackingGains};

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
