//! What the optimiser reports: progress, termination, per-run summaries and the result.

use serde::{Deserialize, Serialize};

use super::config::Candidate;
use super::objective::Score;
use crate::model::sdc::Rho;

/// Optimiser phase, for progress reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Start, uniform, Table 6 and EKF costs.
    Baselines,
    /// Simplex grid.
    Grid,
    /// Nelder–Mead restarts.
    Restarts,
    /// Polish of the best results.
    Polish,
    /// Finished (the last report).
    Done,
}

/// A progress report, sent after every evaluation and once at the end.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// Evaluations so far (baselines included).
    pub evaluations: usize,
    /// Best J so far.
    #[serde(with = "super::finite_or_null")]
    pub best_cost: f64,
    /// Its ρ.
    pub best_rho: Rho,
    /// Current phase.
    pub phase: Phase,
    /// Seconds since the start.
    pub elapsed: f64,
}

/// Why the optimiser stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// The final polish converged (simplex cost spread below the tolerance).
    Converged,
    /// The evaluation budget ran out first.
    MaxEvaluations,
    /// The wall-time limit was hit (result depends on timing).
    WallTime,
    /// The cancellation flag was raised (result depends on timing).
    Cancelled,
}

/// J of the reference configurations on the same objective.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Baselines {
    /// The starting ρ (base α and noise).
    pub start: Score,
    /// Uniform ρ.
    pub uniform: Score,
    /// Thesis Table 6 ρ.
    pub table6: Score,
    /// The EKF with the same filter settings.
    pub ekf: Score,
}

/// One Nelder–Mead run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    /// Phase (restarts or polish).
    pub phase: Phase,
    /// Where it started.
    pub start: Candidate,
    /// Its best point (None if stopped before any evaluation).
    pub best: Option<Candidate>,
    /// Its best J (+∞, `null` in JSON, when it made no evaluation).
    #[serde(with = "super::finite_or_null")]
    pub cost: f64,
    /// Evaluations used.
    pub evaluations: usize,
    /// Budget it had.
    pub budget: usize,
    /// Why it stopped.
    pub termination: Termination,
}

/// The grid phase.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GridSummary {
    /// Divisions used (step 1/divisions; possibly fewer than configured).
    pub divisions: u32,
    /// Points evaluated.
    pub points: usize,
    /// The best grid point.
    pub best: Candidate,
    /// Its J.
    #[serde(with = "super::finite_or_null")]
    pub cost: f64,
}

/// The optimiser's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OptimizeResult {
    /// The starting point (start ρ, base α and noise).
    pub start: Candidate,
    /// Best point found (ρ on the simplex: Σρ = 1 to rounding, exact zeros possible).
    pub best: Candidate,
    /// Its score.
    pub score: Score,
    /// Reference costs.
    pub baselines: Baselines,
    /// The grid phase (None when disabled).
    pub grid: Option<GridSummary>,
    /// Every Nelder–Mead run, restarts then polishes.
    pub runs: Vec<RunSummary>,
    /// Search evaluations (baselines excluded).
    pub evaluations: usize,
    /// All objective evaluations of this call (baselines included).
    pub total_evaluations: usize,
    /// Wall time, s.
    pub wall_time: f64,
    /// Why it stopped.
    pub termination: Termination,
}
