//! Optimiser settings and the candidate point (serde; the HTTP jobs API's request body).

use serde::{Deserialize, Serialize};

use super::{SettingError, TuningError};
use crate::estimate::{EstimatorConfig, SdcConfig};
use crate::model::sdc::Rho;

/// How the simplex is parametrised for Nelder–Mead.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Parametrization {
    /// ρ = softmax([θ, 0]), θ ∈ [−12, 12]⁴ (default).
    #[default]
    LogRatio,
    /// ρ = P([x, 1 − Σx]), the Euclidean projection (reaches exact zeros; flat outside).
    Projection,
}

/// Optimiser settings (serde, with documented defaults).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimizerConfig {
    /// Evaluation budget of the search (baselines excluded; default 400).
    pub max_evaluations: usize,
    /// Wall-time limit, s (default 10).
    pub max_wall_time: f64,
    /// Grid step 1/`grid_divisions` (default 4: 70 points; 0 disables the grid). Reduced
    /// automatically until the grid takes at most half the budget.
    pub grid_divisions: u32,
    /// Initial Nelder–Mead step per coordinate (default 1.0 in θ; use ≈ 0.25 for the
    /// projection parametrisation). The polish uses a quarter of it.
    pub initial_step: f64,
    /// Restarts from this many best grid points (default 3).
    pub grid_restarts: usize,
    /// Also restart near each vertex: θ = 3e_i and θ = −3·1 (default false; the grid covers
    /// the vertices — turn it on when the grid is off).
    pub vertex_restarts: bool,
    /// Nelder–Mead stops when the std of the simplex costs falls below this (default 1e-6).
    pub tolerance: f64,
    /// Number of best distinct restart results polished (default 2).
    pub polish: usize,
    /// Starting ρ (default uniform).
    pub start: Rho,
    /// Simplex parametrisation.
    pub parametrization: Parametrization,
    /// Also fit α ∈ [0, 50] 1/s (default false).
    pub fit_alpha: bool,
    /// Also fit a scale of the process-noise density Q in [e⁻⁷, e⁷] (default false).
    pub fit_noise_scale: bool,
    /// Weights below this are tried at exactly 0 at the end (default 1e-3; 0 disables).
    pub snap_threshold: f64,
    /// Worker threads (default 2; the result does not depend on it).
    pub threads: usize,
}

impl Default for OptimizerConfig {
    fn default() -> Self {
        OptimizerConfig {
            max_evaluations: 400,
            max_wall_time: 10.0,
            grid_divisions: 4,
            initial_step: 1.0,
            grid_restarts: 3,
            vertex_restarts: false,
            tolerance: 1e-6,
            polish: 2,
            start: Rho::UNIFORM,
            parametrization: Parametrization::LogRatio,
            fit_alpha: false,
            fit_noise_scale: false,
            snap_threshold: 1e-3,
            threads: 2,
        }
    }
}

impl OptimizerConfig {
    /// Validates every field.
    pub fn validate(&self) -> Result<(), TuningError> {
        let bad = |field, m: String| Err(TuningError::Config(SettingError::new(field, m)));
        if self.max_evaluations < 10 {
            return bad(
                "optimizer.max_evaluations",
                format!(
                    "max_evaluations must be ≥ 10 (got {})",
                    self.max_evaluations
                ),
            );
        }
        if !(self.max_wall_time.is_finite() && self.max_wall_time > 0.0) {
            return bad(
                "optimizer.max_wall_time",
                format!(
                    "max_wall_time must be positive (got {})",
                    self.max_wall_time
                ),
            );
        }
        for (field, name, v) in [
            ("optimizer.initial_step", "initial_step", self.initial_step),
            ("optimizer.tolerance", "tolerance", self.tolerance),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(field, format!("{name} must be positive (got {v})"));
            }
        }
        if !(0.0..0.2).contains(&self.snap_threshold) {
            return bad(
                "optimizer.snap_threshold",
                format!(
                    "snap_threshold must be in [0, 0.2) (got {})",
                    self.snap_threshold
                ),
            );
        }
        if self.threads == 0 || self.threads > 64 {
            return bad(
                "optimizer.threads",
                format!("threads must be in 1..=64 (got {})", self.threads),
            );
        }
        Ok(())
    }
}

/// A point of the search: ρ plus the optional extra coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    /// SDC weights.
    pub rho: Rho,
    /// Prescribed degree of stability α, 1/s.
    pub alpha: f64,
    /// Multiplier of the process-noise density Q (1 = base).
    pub noise_scale: f64,
}

impl Candidate {
    /// The SDC configuration of this candidate on top of `base`.
    pub fn config(&self, base: &SdcConfig) -> EstimatorConfig {
        let mut c = SdcConfig {
            rho: self.rho,
            alpha: self.alpha,
            ..*base
        };
        let (s, n) = (self.noise_scale, &mut c.filter.noise);
        if s != 1.0 {
            n.thrust_noise *= s.sqrt();
            n.torque_noise *= s.sqrt();
            n.accel_psd *= s;
            n.yaw_accel_psd *= s;
            n.position_psd *= s;
            n.heading_psd *= s;
        }
        EstimatorConfig::Sdc(c)
    }
}
