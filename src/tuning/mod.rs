//! ρ-weight fitting (thesis Table 6, model.md §5).
//!
//! J(ρ) = (1/W)·RMS position error of the SDC estimate against the camera benchmark
//! [+ w_φ·(L/2W)·RMS wrapped heading error], minimised over the simplex of the five SDC
//! weights with softmax/log-ratio Nelder–Mead (argmin) from several starts, seeded by a
//! coarse simplex grid.
//!
//! | module | what it holds |
//! |---|---|
//! | [`simplex`] | log-ratio / softmax and projection maps, the simplex grid |
//! | [`benchmark`] | camera → ultrasound-time interpolation, lag estimate, validation |
//! | [`objective`] | J, one deterministic estimator run per evaluation |
//! | [`config`] | optimiser settings, the candidate point |
//! | [`mod@optimize`] | baselines, grid, Nelder–Mead restarts (argmin), polish, snap |
//! | [`report`] | progress, termination, the result |
//! | [`job`] | serde job spec, held-out validation, the report |
//!
//! Use from a blocking thread: [`run_job`] (or [`optimize()`]) takes a `&AtomicBool` cancel
//! flag, polled between evaluations and every 100 frames inside one, and a progress
//! callback `FnMut(&Progress) + Send` called after every evaluation.

pub mod benchmark;
pub mod config;
pub mod job;
mod nm;
pub mod objective;
pub mod optimize;
pub mod report;
mod search;
pub mod simplex;
mod track;

#[cfg(test)]
mod tests;

pub use benchmark::{
    Benchmark, BenchmarkConfig, BenchmarkError, BenchmarkSample, LagEstimate, LagMode,
};
pub use config::{Candidate, OptimizerConfig, Parametrization};
pub use job::{
    BenchmarkSummary, Recording, TuningReport, TuningSpec, Validation, run_job, validate,
};
pub use objective::{EvalError, Objective, ObjectiveConfig, Score};
pub use optimize::optimize;
pub use report::{
    Baselines, Convergence, ConvergencePoint, GridSummary, OptimizeResult, Phase, Progress,
    RunSummary, Termination,
};

/// Serde for costs that may be +∞ (a diverged run): JSON `null` ↔ +∞, since JSON has no
/// infinity.
pub(crate) mod finite_or_null {
    use serde::{Deserialize, Deserializer, Serializer};

    /// Non-finite values are written as `null`.
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else {
            s.serialize_none()
        }
    }

    /// `null` reads back as +∞.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
    }
}

/// A setting out of range, or a run the settings cannot be used on.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct SettingError {
    /// Path of the setting in the [`TuningSpec`] (`optimizer.max_evaluations`,
    /// `objective.heading_weight`, `benchmark`, `holdout_fraction`); empty when no one
    /// setting is at fault.
    pub field: &'static str,
    /// What is wrong (`max_evaluations must be ≥ 10 (got 5)`).
    pub message: String,
}

impl SettingError {
    /// A [`SettingError`] about `field`.
    pub fn new(field: &'static str, message: impl Into<String>) -> Self {
        SettingError {
            field,
            message: message.into(),
        }
    }
}

/// Why a tuning job could not run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TuningError {
    /// The benchmark could not be built from the data.
    #[error("benchmark: {0}")]
    Benchmark(#[from] BenchmarkError),
    /// The estimator configuration is invalid.
    #[error("estimator: {0}")]
    Estimator(#[from] crate::estimate::EstimateError),
    /// A tuning setting is invalid.
    #[error("invalid setting: {0}")]
    Config(SettingError),
    /// The optimiser failed internally (a bug).
    #[error("internal optimiser error: {0}")]
    Internal(String),
}
