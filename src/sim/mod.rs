//! Plant simulation and sensor models, deterministic given a seed.
//!
//! The plant is integrated with the stiff-safe scheme of [`crate::model::integrate`] at
//! [`SIM_SUBSTEP`]; it reproduces the independent golden runs of `shared/data` to < 10 nm.

pub mod closed_loop;
pub mod rng;
pub mod scenario;
pub mod sensors;
pub mod virtual_swimmer;

pub use scenario::{InputSchedule, InputSegment, OpenLoop, PlantMismatch, mismatch_monte_carlo};
pub use sensors::{CameraModel, UltrasoundModel, UltrasoundTracker};

/// Substep of the plant integration used for ground truth, s (model.md §3.3).
pub const SIM_SUBSTEP: f64 = 2.5e-4;
