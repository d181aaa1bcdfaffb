//! A whole tuning job: build the objective(s), optimise, validate on held-out data.
//! The spec is serde so the HTTP jobs API can take it as a request body; the job is
//! blocking (run it on a worker thread) and honours a cancel flag and a progress callback.

use std::sync::atomic::AtomicBool;

use serde::{Deserialize, Serialize};

use super::benchmark::{Benchmark, BenchmarkConfig, LagEstimate};
use super::config::{Candidate, OptimizerConfig};
use super::objective::{Objective, ObjectiveConfig, Score};
use super::optimize::optimize;
use super::report::{Baselines, OptimizeResult, Progress};
use super::search::{Ctx, par_map};
use super::{SettingError, TuningError};
use crate::data::{CameraSample, DataError, UltrasoundRun, parse_camera};
use crate::estimate::EstimatorConfig;
use crate::model::sdc::Rho;

/// Settings of a tuning job (everything except the data).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct TuningSpec {
    /// Benchmark construction.
    pub benchmark: BenchmarkConfig,
    /// Objective.
    pub objective: ObjectiveConfig,
    /// Optimiser.
    pub optimizer: OptimizerConfig,
    /// Fit on the first `fraction` of the scored span and validate on the rest (None: fit
    /// on everything).
    pub holdout_fraction: Option<f64>,
}

/// A recording: ultrasound run and camera benchmark.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Recording {
    /// A label for reports (e.g. the file stem).
    pub name: String,
    /// Ultrasound frames, inputs and header.
    pub run: UltrasoundRun,
    /// Camera samples.
    pub camera: Vec<CameraSample>,
}

impl Recording {
    /// Parses the two CSV texts of `shared/data`.
    pub fn parse(name: &str, ultrasound: &str, camera: &str) -> Result<Self, DataError> {
        Ok(Recording {
            name: name.to_string(),
            run: UltrasoundRun::parse(ultrasound)?,
            camera: parse_camera(camera)?,
        })
    }
}

/// What was scored.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BenchmarkSummary {
    /// Scored frames.
    pub frames: usize,
    /// First scored time, s.
    pub t_start: f64,
    /// Last scored time, s.
    pub t_end: f64,
    /// Lag applied to the camera, s.
    pub applied_lag: f64,
    /// Lag estimate (always computed, applied only with `lag.mode = estimate`).
    pub lag_estimate: Option<LagEstimate>,
}

impl From<&Benchmark> for BenchmarkSummary {
    fn from(b: &Benchmark) -> Self {
        BenchmarkSummary {
            frames: b.len(),
            t_start: b.samples.first().map_or(0.0, |s| s.t),
            t_end: b.samples.last().map_or(0.0, |s| s.t),
            applied_lag: b.applied_lag,
            lag_estimate: b.lag_estimate,
        }
    }
}

/// Scores of the fitted point and the baselines on held-out data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Validation {
    /// What it was scored on.
    pub on: String,
    /// The benchmark scored.
    pub benchmark: BenchmarkSummary,
    /// The fitted candidate.
    pub fitted: Score,
    /// Start, uniform, Table 6 and EKF.
    pub baselines: Baselines,
}

/// The job's report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TuningReport {
    /// Recording fitted on.
    pub fitted_on: String,
    /// The fit benchmark.
    pub benchmark: BenchmarkSummary,
    /// The optimiser's result.
    pub fit: OptimizeResult,
    /// Held-out scores (the rest of the run and/or another recording).
    pub validation: Vec<Validation>,
}

fn scores(
    obj: &Objective,
    cfgs: &[EstimatorConfig],
    threads: usize,
) -> Result<Vec<Score>, TuningError> {
    par_map(cfgs, threads, |c| obj.evaluate(c, None))
        .into_iter()
        .map(|r| r.map_err(|e| TuningError::Config(SettingError::new("", e.to_string()))))
        .collect()
}

/// Start, uniform, Table 6 and EKF on `ctx`'s objective (not cancellable: 3–4 runs).
pub(super) fn baselines(
    ctx: &Ctx,
    start: &Candidate,
    threads: usize,
) -> Result<Baselines, TuningError> {
    let b = evaluate_all(ctx.obj, &ctx.base, None, start, threads)?;
    ctx.seed_best(b.1.start.cost, start);
    Ok(b.1)
}

/// Scores `fitted` (if any) and the baselines; start = uniform is evaluated once.
fn evaluate_all(
    obj: &Objective,
    base: &crate::estimate::SdcConfig,
    fitted: Option<&Candidate>,
    start: &Candidate,
    threads: usize,
) -> Result<(Option<Score>, Baselines), TuningError> {
    let with = |rho: Rho| Candidate { rho, ..*start }.config(base);
    let same_as_uniform = *start
        == Candidate {
            rho: Rho::UNIFORM,
            ..*start
        };
    let mut cfgs = vec![with(Rho::UNIFORM), with(Rho::TABLE6), obj.ekf()];
    if !same_as_uniform {
        cfgs.push(start.config(base));
    }
    if let Some(f) = fitted {
        cfgs.push(f.config(base));
    }
    let s = scores(obj, &cfgs, threads)?;
    let start_score = if same_as_uniform { s[0] } else { s[3] };
    Ok((
        fitted.map(|_| s[s.len() - 1]),
        Baselines {
            start: start_score,
            uniform: s[0],
            table6: s[1],
            ekf: s[2],
        },
    ))
}

/// Scores the fitted candidate and the baselines on another objective.
pub fn validate(
    obj: &Objective,
    on: &str,
    fitted: &Candidate,
    start: &Candidate,
    threads: usize,
) -> Result<Validation, TuningError> {
    let (f, baselines) = evaluate_all(obj, obj.base_sdc(), Some(fitted), start, threads)?;
    Ok(Validation {
        on: on.to_string(),
        benchmark: obj.benchmark().into(),
        fitted: f.unwrap_or(baselines.start),
        baselines,
    })
}

/// Runs a tuning job: fit on `fit` (or its first `holdout_fraction`), validate on the rest
/// and on `holdout` when given. Validation is skipped when the fit was cancelled.
pub fn run_job(
    spec: &TuningSpec,
    fit: &Recording,
    holdout: Option<&Recording>,
    cancel: &AtomicBool,
    progress: impl FnMut(&Progress) + Send,
) -> Result<TuningReport, TuningError> {
    spec.optimizer.validate()?;
    let full = Benchmark::new(&fit.run, &fit.camera, &spec.benchmark)?;
    let (fit_bench, rest) = match spec.holdout_fraction {
        None => (full, None),
        Some(f) => {
            let (a, b) = full.split(f, spec.benchmark.min_frames)?;
            (a, Some(b))
        }
    };
    let obj = Objective::with_benchmark(&fit.run, fit_bench, &spec.objective)?;
    let other = match holdout {
        Some(h) => Some(Objective::new(
            &h.run,
            &h.camera,
            &spec.benchmark,
            &spec.objective,
        )?),
        None => None,
    };
    let result = optimize(&obj, &spec.optimizer, cancel, progress)?;
    let mut validation = Vec::new();
    if result.termination != super::Termination::Cancelled {
        let start = Candidate {
            rho: spec.optimizer.start,
            alpha: obj.base_sdc().alpha,
            noise_scale: 1.0,
        };
        let threads = spec.optimizer.threads;
        if let Some(b) = rest {
            let o = Objective::with_benchmark(&fit.run, b, &spec.objective)?;
            let on = format!("{} (rest of run)", fit.name);
            validation.push(validate(&o, &on, &result.best, &start, threads)?);
        }
        if let (Some(o), Some(h)) = (&other, holdout) {
            validation.push(validate(o, &h.name, &result.best, &start, threads)?);
        }
    }
    Ok(TuningReport {
        fitted_on: fit.name.clone(),
        benchmark: obj.benchmark().into(),
        fit: result,
        validation,
    })
}
