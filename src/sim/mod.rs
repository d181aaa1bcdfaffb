//! sim (in progress)
pub mod rng;
