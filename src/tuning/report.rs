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

/// One improvement of the best cost: after `evaluations` evaluations (baselines included),
/// the best J was `best_cost`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ConvergencePoint {
    /// Evaluations so far.
    pub evaluations: usize,
    /// Best J so far (finite).
    pub best_cost: f64,
}

/// The best cost against evaluations, from the progress reports: a point each time the best
/// improves, at most [`Convergence::MAX_POINTS`] (past that, every other point is dropped; the
/// first and the latest are always kept). Invariants: evaluations increase and costs
/// strictly decrease along the points.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Convergence {
    points: Vec<ConvergencePoint>,
}

impl Convergence {
    /// Points kept at most.
    pub const MAX_POINTS: usize = 256;

    /// Takes a progress report: a point when its best cost is finite and below the last one.
    pub fn record(&mut self, p: &Progress) {
        if !p.best_cost.is_finite()
            || self.points.last().is_some_and(|last| {
                p.best_cost >= last.best_cost || p.evaluations < last.evaluations
            })
        {
            return;
        }
        if self.points.len() == Self::MAX_POINTS {
            let last = self.points.len() - 1;
            let mut i = 0;
            self.points.retain(|_| {
                let keep = i % 2 == 0 || i == last;
                i += 1;
                keep
            });
        }
        self.points.push(ConvergencePoint {
            evaluations: p.evaluations,
            best_cost: p.best_cost,
        });
    }

    /// The points, oldest first.
    pub fn points(&self) -> &[ConvergencePoint] {
        &self.points
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn report(evaluations: usize, best_cost: f64) -> Progress {
        Progress {
            evaluations,
            best_cost,
            best_rho: Rho::UNIFORM,
            phase: Phase::Restarts,
            elapsed: 0.0,
        }
    }

    #[test]
    fn convergence_keeps_the_improvements_within_its_bound() {
        let mut c = Convergence::default();
        c.record(&report(1, f64::INFINITY));
        assert!(c.points().is_empty(), "an infinite cost is not a point");
        c.record(&report(2, 5.0));
        c.record(&report(3, 5.0));
        c.record(&report(4, 6.0));
        c.record(&report(5, 4.0));
        assert_eq!(
            c.points(),
            [
                ConvergencePoint {
                    evaluations: 2,
                    best_cost: 5.0
                },
                ConvergencePoint {
                    evaluations: 5,
                    best_cost: 4.0
                }
            ]
        );
        // Many improvements: bounded, first and latest kept, monotone throughout.
        for k in 0..10_000 {
            c.record(&report(6 + k, 4.0 - (k + 1) as f64 * 1e-4));
        }
        let pts = c.points();
        assert!(pts.len() <= Convergence::MAX_POINTS && pts.len() > Convergence::MAX_POINTS / 2);
        assert_eq!(pts[0].evaluations, 2);
        assert_eq!(pts.last().unwrap().evaluations, 6 + 9_999);
        assert!(
            pts.windows(2)
                .all(|w| w[0].evaluations < w[1].evaluations && w[0].best_cost > w[1].best_cost)
        );
    }
}
