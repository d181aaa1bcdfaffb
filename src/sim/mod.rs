//! Plant simulation and sensor models: deterministic given a seed.

pub mod rng;

/// Substep of the plant integration used for ground truth, s (model.md §3.3).
pub const SIM_SUBSTEP: f64 = 2.5e-4;
