//! The ρ-fit objective of model.md §5:
//!
//! `J = (1/W)·RMS‖p̂_k − p_k^cam‖ + w_φ·(L/2W)·RMS wrap(φ̂_k − φ_k^cam)` over the scored
//! frames of a [`Benchmark`], W and L the swimmer's width and length (default w_φ = 0).
//!
//! One evaluation runs the whole estimator over the recording (up to the last scored frame)
//! with fixed data, so J is deterministic. A run whose estimate turns non-finite scores +∞;
//! a frame the estimator refuses is scored with its unchanged latest estimate.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use serde::{Deserialize, Serialize};

use super::benchmark::{Benchmark, BenchmarkConfig};
use super::{SettingError, TuningError};
use crate::data::{CameraSample, UltrasoundRun};
use crate::estimate::{
    AppliedInput, EkfConfig, EstimateError, Estimator, EstimatorConfig, InitialState, Measurement,
    SdcConfig, wrap_angle,
};
use crate::model::SwimmerParams;
use crate::model::sdc::Rho;

/// The thesis's SDC estimator on `c`'s settings: its own gain, no online calibration.
fn thesis_estimator(c: SdcConfig) -> SdcConfig {
    SdcConfig {
        gain: crate::estimate::SdcGain::Sdc,
        calibration: crate::estimate::CalibrationConfig::OFF,
        ..c
    }
}

/// Frames between two checks of the cancellation flag inside one run.
pub const CANCEL_CHECK_FRAMES: usize = 100;

/// Objective settings. `None` fields take the `microswim estimate` baseline
/// ([`crate::eval::default_setup`]): default SDC and EKF configurations with
/// `filter.noise.sigma_pos` from the run header, and
/// `eval::initial_from_run(run, initial_sigma_phi)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObjectiveConfig {
    /// Weight w_φ of the heading term (default 0: positions only).
    pub heading_weight: f64,
    /// Base SDC configuration; the fit overrides ρ (and α / noise scale when fitted).
    /// Default: the baseline's with the thesis gain (`gain: sdc`) and calibration off.
    pub sdc: Option<SdcConfig>,
    /// EKF configuration of the baseline.
    pub ekf: Option<EkfConfig>,
    /// Initial state; default from the run's first frame.
    pub initial: Option<InitialState>,
    /// σ of the heading prior used by the default initial state, rad (default 0.1).
    pub initial_sigma_phi: f64,
}

impl Default for ObjectiveConfig {
    fn default() -> Self {
        ObjectiveConfig {
            heading_weight: 0.0,
            sdc: None,
            ekf: None,
            initial: None,
            initial_sigma_phi: 0.1,
        }
    }
}

/// One evaluation's result. Non-finite values are `null` in JSON.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Score {
    /// J (dimensionless, swimmer widths); +∞ when the run diverged.
    #[serde(with = "super::finite_or_null")]
    pub cost: f64,
    /// Position RMS error, m.
    #[serde(with = "super::finite_or_null")]
    pub position_rms: f64,
    /// Wrapped heading RMS error, rad.
    #[serde(with = "super::finite_or_null")]
    pub heading_rms: f64,
    /// Frames scored.
    pub frames: usize,
    /// Frames the estimator refused (scored with its latest estimate).
    pub refused: usize,
}

/// Why one evaluation did not produce a score.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvalError {
    /// The cancellation flag was raised during the run.
    #[error("cancelled")]
    Cancelled,
    /// The estimator could not be built (invalid configuration).
    #[error(transparent)]
    Estimator(#[from] EstimateError),
}

/// J over one recording and its benchmark. `Sync`: it can be shared by worker threads.
#[derive(Debug)]
pub struct Objective {
    run: UltrasoundRun,
    params: SwimmerParams,
    bench: Benchmark,
    sdc: SdcConfig,
    ekf: EkfConfig,
    initial: InitialState,
    heading_weight: f64,
    evaluations: AtomicUsize,
}

impl Objective {
    /// Builds the benchmark from the camera samples and the objective on top of it.
    pub fn new(
        run: &UltrasoundRun,
        camera: &[CameraSample],
        bench: &BenchmarkConfig,
        cfg: &ObjectiveConfig,
    ) -> Result<Self, TuningError> {
        let b = Benchmark::new(run, camera, bench)?;
        Self::with_benchmark(run, b, cfg)
    }

    /// The objective on an already built (e.g. split) benchmark of `run`.
    pub fn with_benchmark(
        run: &UltrasoundRun,
        bench: Benchmark,
        cfg: &ObjectiveConfig,
    ) -> Result<Self, TuningError> {
        if !(cfg.heading_weight.is_finite() && cfg.heading_weight >= 0.0) {
            return Err(TuningError::Config(SettingError::new(
                "objective.heading_weight",
                format!(
                    "heading_weight must be finite and ≥ 0 (got {})",
                    cfg.heading_weight
                ),
            )));
        }
        if bench.samples.iter().any(|s| s.frame >= run.frames.len()) {
            return Err(TuningError::Config(SettingError::new(
                "",
                "benchmark does not belong to this run",
            )));
        }
        let params = run.header.params();
        params
            .validate()
            .map_err(|e| TuningError::Config(SettingError::new("", e.to_string())))?;
        let (_, [ekf0, sdc0], _) = crate::eval::default_setup(run);
        // ρ shapes the gain only under the thesis's SDC gain, so a fit without a base
        // configuration fits the thesis's estimator: `gain: sdc`, no online calibration (the
        // thesis gain's weak heading column cannot carry the gains' correlations).
        let sdc = match (cfg.sdc, sdc0) {
            (Some(c), _) => c,
            (None, EstimatorConfig::Sdc(c)) => thesis_estimator(c),
            (None, _) => thesis_estimator(SdcConfig::default()),
        };
        let ekf = match (cfg.ekf, ekf0) {
            (Some(c), _) | (None, EstimatorConfig::Ekf(c)) => c,
            (None, _) => EkfConfig::default(),
        };
        sdc.validate()?;
        ekf.filter.validate()?;
        let initial = cfg
            .initial
            .unwrap_or_else(|| crate::eval::initial_from_run(run, cfg.initial_sigma_phi));
        initial.validate()?;
        Ok(Objective {
            run: run.clone(),
            params,
            bench,
            sdc,
            ekf,
            initial,
            heading_weight: cfg.heading_weight,
            evaluations: AtomicUsize::new(0),
        })
    }

    /// The benchmark.
    pub fn benchmark(&self) -> &Benchmark {
        &self.bench
    }

    /// The base SDC configuration (ρ of the baseline included).
    pub fn base_sdc(&self) -> &SdcConfig {
        &self.sdc
    }

    /// The base configuration with weights ρ.
    pub fn sdc_with(&self, rho: Rho) -> EstimatorConfig {
        EstimatorConfig::Sdc(SdcConfig { rho, ..self.sdc })
    }

    /// The EKF baseline configuration.
    pub fn ekf(&self) -> EstimatorConfig {
        EstimatorConfig::Ekf(self.ekf)
    }

    /// Completed evaluations so far.
    pub fn evaluations(&self) -> usize {
        self.evaluations.load(Ordering::Relaxed)
    }

    /// J of the SDC estimator with weights ρ (the base configuration otherwise).
    pub fn cost(&self, rho: Rho) -> Result<f64, EvalError> {
        Ok(self.evaluate(&self.sdc_with(rho), None)?.cost)
    }

    /// Runs `cfg` over the recording and scores it. `cancel` is polled every
    /// [`CANCEL_CHECK_FRAMES`] frames.
    pub fn evaluate(
        &self,
        cfg: &EstimatorConfig,
        cancel: Option<&AtomicBool>,
    ) -> Result<Score, EvalError> {
        let mut est = cfg.build(&self.params, &self.initial)?;
        let samples = &self.bench.samples;
        let last = samples.last().map_or(0, |s| s.frame);
        let frames = &self.run.frames[..=last];
        let mut u = AppliedInput {
            force: frames[0].force,
            torque: frames[0].torque,
        };
        let (mut se, mut sh, mut refused, mut next) = (0.0, 0.0, 0usize, 0usize);
        for (k, f) in frames.iter().enumerate() {
            if k % CANCEL_CHECK_FRAMES == 0 && cancel.is_some_and(|c| c.load(Ordering::Relaxed)) {
                return Err(EvalError::Cancelled);
            }
            let z = Measurement {
                x: f.x,
                y: f.y,
                vx: f.vx,
                vy: f.vy,
            };
            let q = match est.step(f.t, u, &z) {
                Ok(e) => e.state,
                Err(_) => {
                    refused += 1;
                    est.latest().state
                }
            };
            if samples.get(next).is_some_and(|s| s.frame == k) {
                let s = &samples[next];
                se += (q[0] - s.x).powi(2) + (q[2] - s.y).powi(2);
                sh += wrap_angle(q[4] - s.phi).powi(2);
                next += 1;
            }
            u = AppliedInput {
                force: f.force,
                torque: f.torque,
            };
        }
        self.evaluations.fetch_add(1, Ordering::Relaxed);
        let n = next.max(1) as f64;
        let (pos, head) = ((se / n).sqrt(), (sh / n).sqrt());
        let w = self.params.width;
        let mut cost = pos / w + self.heading_weight * self.params.length / (2.0 * w) * head;
        if !cost.is_finite() {
            cost = f64::INFINITY;
        }
        Ok(Score {
            cost,
            position_rms: pos,
            heading_rms: head,
            frames: next,
            refused,
        })
    }
}
