//! Unit conversions between SI (the API boundary) and the internal mm·mg·s system.
//!
//! Every quantity inside the numeric core is in millimetres, milligrams and seconds
//! (model.md, "Conventions"): force in nN, torque in nN·mm, inertia in mg·mm², linear drag
//! in nN·s/mm and rotational drag in nN·mm·s. With these units all model coefficients are
//! O(0.01–10), which keeps the matrix exponential and the Riccati solver well conditioned.
//! Only the functions here know the factors.

/// metres → millimetres.
pub const LENGTH: f64 = 1e3;
/// kilograms → milligrams.
pub const MASS: f64 = 1e6;
/// newtons → nanonewtons (mg·mm/s²).
pub const FORCE: f64 = 1e9;
/// newton-metres → nN·mm.
pub const TORQUE: f64 = 1e12;
/// kg·m² → mg·mm².
pub const INERTIA: f64 = 1e12;
/// N·s/m → nN·s/mm.
pub const LINEAR_DRAG: f64 = 1e6;
/// N·m·s → nN·mm·s.
pub const ROTATIONAL_DRAG: f64 = 1e12;

/// Scale factor of each state component `[x, ẋ, y, ẏ, φ, φ̇]` from SI to internal units.
pub const STATE: [f64; 6] = [LENGTH, LENGTH, LENGTH, LENGTH, 1.0, 1.0];

use crate::model::{State, StateCov};

/// Converts an SI state to internal units.
pub fn state_from_si(q: &State) -> State {
    State::from_fn(|i, _| q[i] * STATE[i])
}

/// Converts an internal state to SI.
pub fn state_to_si(q: &State) -> State {
    State::from_fn(|i, _| q[i] / STATE[i])
}

/// Converts an internal covariance to SI (`P_si[i][j] = P[i][j] / (s_i s_j)`).
pub fn cov_to_si(p: &StateCov) -> StateCov {
    StateCov::from_fn(|i, j| p[(i, j)] / (STATE[i] * STATE[j]))
}

/// Converts an SI covariance to internal units.
pub fn cov_from_si(p: &StateCov) -> StateCov {
    StateCov::from_fn(|i, j| p[(i, j)] * STATE[i] * STATE[j])
}
