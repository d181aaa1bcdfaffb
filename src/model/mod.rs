//! The swimmer model: parameters, world-frame dynamics, SDC factorisations, propulsion and
//! the input switch. Pure functions of their arguments; internal mm·mg·s units.

pub mod dynamics;
pub mod expm;
pub mod integrate;
pub mod params;
pub mod propulsion;
pub mod sdc;

pub use dynamics::{GeneralizedForce, body_velocity, f, f_and_jacobian, jacobian};
pub use params::{Geometry, Plant, Preset, SwimmerParams, Tube, TubeSet};

/// Estimator / plant state q = [x, ẋ, y, ẏ, φ, φ̇].
pub type State = nalgebra::SVector<f64, 6>;
/// 6×6 matrix on the state (covariances, Jacobians, SDC matrices).
pub type StateCov = nalgebra::SMatrix<f64, 6, 6>;

/// A state from the box the tests linearise the model at: positions in [0, 7] mm, velocities
/// within ±1 mm/s, heading within ±20 rad, yaw rate within ±1 rad/s.
#[cfg(test)]
pub(crate) fn random_state(r: &mut crate::sim::rng::Rng) -> State {
    State::new(
        r.uniform(0.0, 7.0),
        r.uniform(-1.0, 1.0),
        r.uniform(0.0, 7.0),
        r.uniform(-1.0, 1.0),
        r.uniform(-20.0, 20.0),
        r.uniform(-1.0, 1.0),
    )
}

/// Where each component of a [`State`] sits: `q[StateIndex::PHI]` is the heading φ.
#[derive(Debug, Clone, Copy)]
pub struct StateIndex;

impl StateIndex {
    /// x, world frame (m; mm inside the model).
    pub const X: usize = 0;
    /// ẋ.
    pub const VX: usize = 1;
    /// y, world frame.
    pub const Y: usize = 2;
    /// ẏ.
    pub const VY: usize = 3;
    /// Heading φ, rad, unwrapped.
    pub const PHI: usize = 4;
    /// Yaw rate φ̇, rad/s.
    pub const OMEGA: usize = 5;
}

/// Invalid model parameters or inputs.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    /// A value that must be finite was NaN or infinite.
    #[error("{0} must be finite")]
    NonFinite(&'static str),
    /// A value that must be strictly positive was not.
    #[error("{0} must be positive (got {1})")]
    NotPositive(&'static str, f64),
    /// A value that must be non-negative was negative.
    #[error("{0} must not be negative (got {1})")]
    Negative(&'static str, f64),
}

impl ModelError {
    /// The offending parameter (`mass`, `friction[1]`, `tubes.lever_arm`, …).
    pub fn field(&self) -> &'static str {
        match self {
            ModelError::NonFinite(n)
            | ModelError::NotPositive(n, _)
            | ModelError::Negative(n, _) => n,
        }
    }
}
