//! Running an estimator over a golden run (CSV) and scoring it (thesis Fig. 10 metric).
//!
//! Position RMSE is normalised by the swimmer width (0.46 mm) as in the thesis; heading RMSE
//! uses wrapped differences. Scores skip an initial transient (default 1 s) so that the
//! prior does not dominate.

use serde::Serialize;

use crate::data::{Truth, UltrasoundRun};
use crate::estimate::{
    AppliedInput, Estimate, EstimateError, Estimator, EstimatorConfig, InitialState, Measurement,
    wrap_angle,
};
use crate::model::SwimmerParams;

/// Accuracy of a run against ground truth (SI).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Accuracy {
    /// Position RMSE, m.
    pub position_rmse: f64,
    /// Position RMSE / swimmer width.
    pub position_rmse_widths: f64,
    /// Heading RMSE, rad (None for the raw measurement).
    pub heading_rmse: Option<f64>,
    /// Scored frames.
    pub frames: usize,
}

impl Accuracy {
    /// From sums of squared position and heading errors over `n` frames.
    fn from_sums(se: f64, sh: Option<f64>, n: usize, width: f64) -> Option<Self> {
        (n > 0).then(|| {
            let rmse = (se / n as f64).sqrt();
            Accuracy {
                position_rmse: rmse,
                position_rmse_widths: rmse / width,
                heading_rmse: sh.map(|sh| (sh / n as f64).sqrt()),
                frames: n,
            }
        })
    }
}

/// Per-frame estimates of a run plus bookkeeping.
#[derive(Debug, Clone)]
pub struct RunEstimates {
    /// One estimate per accepted frame.
    pub estimates: Vec<Estimate>,
    /// Frames refused by the estimator (should be 0 on clean data).
    pub refused: Vec<(usize, EstimateError)>,
    /// Channels rejected by the gate.
    pub gated: usize,
}

/// The initial state the data README prescribes: the first row's truth, velocities zero;
/// without truth, the first measurement with an uninformative heading.
pub fn initial_from_run(run: &UltrasoundRun, sigma_phi: f64) -> InitialState {
    let f0 = &run.frames[0];
    let sigma = run.header.noise.sigma.unwrap_or(5e-5);
    match f0.truth {
        Some(tr) => InitialState {
            x: tr.x,
            y: tr.y,
            phi: tr.phi,
            sigma_pos: sigma,
            sigma_phi,
            ..Default::default()
        },
        None => InitialState {
            x: f0.x.unwrap_or(0.0),
            y: f0.y.unwrap_or(0.0),
            phi: 0.0,
            sigma_pos: sigma,
            sigma_phi: sigma_phi.max(std::f64::consts::PI),
            ..Default::default()
        },
    }
}

/// The initial state of a run whose heading is unknown: the first fix (`fallback` for a
/// missing axis), φ = 0 with σ_φ = π, so a heading bank acquires it (issue 14's Monte Carlo).
pub fn unknown_heading(run: &UltrasoundRun, fallback: [f64; 2]) -> InitialState {
    let f0 = run.frames.first();
    InitialState {
        x: f0.and_then(|f| f.x).unwrap_or(fallback[0]),
        y: f0.and_then(|f| f.y).unwrap_or(fallback[1]),
        phi: 0.0,
        sigma_pos: 5e-5,
        sigma_phi: InitialState::UNKNOWN_SIGMA_PHI,
        ..InitialState::default()
    }
}

/// Runs an estimator over every frame. Input ZOH: frame k's (F, τ) acts until frame k+1.
pub fn run_estimator(run: &UltrasoundRun, est: &mut impl Estimator) -> RunEstimates {
    let mut out = RunEstimates {
        estimates: Vec::with_capacity(run.frames.len()),
        refused: Vec::new(),
        gated: 0,
    };
    let mut u = AppliedInput {
        force: run.frames[0].force,
        torque: run.frames[0].torque,
    };
    for (k, f) in run.frames.iter().enumerate() {
        let z = Measurement {
            x: f.x,
            y: f.y,
            vx: f.vx,
            vy: f.vy,
        };
        match est.step(f.t, u, &z) {
            Ok(e) => {
                out.gated += e
                    .channels
                    .iter()
                    .filter(|c| matches!(c, crate::estimate::ChannelOutcome::Gated))
                    .count();
                out.estimates.push(e);
            }
            Err(e) => out.refused.push((k, e)),
        }
        u = AppliedInput {
            force: f.force,
            torque: f.torque,
        };
    }
    out
}

/// Builds the configured estimator for a run (plant from the header) and runs it over the frames.
pub fn run_config(
    run: &UltrasoundRun,
    cfg: &EstimatorConfig,
    init: &InitialState,
) -> Result<RunEstimates, EstimateError> {
    let params = run.header.params();
    let mut est = cfg.build(&params, init)?;
    Ok(run_estimator(run, &mut est))
}

/// Scores estimates against the run's truth after `skip` seconds.
pub fn accuracy(
    run: &UltrasoundRun,
    estimates: &[Estimate],
    skip: f64,
    params: &SwimmerParams,
) -> Option<Accuracy> {
    let t0 = run.frames.first()?.t;
    let truth: std::collections::HashMap<u64, Truth> = run
        .frames
        .iter()
        .filter_map(|f| f.truth.map(|tr| (f.t.to_bits(), tr)))
        .collect();
    let (mut se, mut sh, mut n) = (0.0, 0.0, 0usize);
    for e in estimates.iter().filter(|e| e.t - t0 >= skip) {
        let Some(tr) = truth.get(&e.t.to_bits()) else {
            continue;
        };
        se += (e.state[0] - tr.x).powi(2) + (e.state[2] - tr.y).powi(2);
        sh += wrap_angle(e.state[4] - tr.phi).powi(2);
        n += 1;
    }
    Accuracy::from_sums(se, Some(sh), n, params.width)
}

/// RMSE of the raw ultrasound positions against truth (frames where both axes are valid).
pub fn raw_accuracy(run: &UltrasoundRun, skip: f64, params: &SwimmerParams) -> Option<Accuracy> {
    let t0 = run.frames.first()?.t;
    let (mut se, mut n) = (0.0, 0usize);
    for f in run.frames.iter().filter(|f| f.t - t0 >= skip) {
        if let (Some(x), Some(y), Some(tr)) = (f.x, f.y, f.truth) {
            se += (x - tr.x).powi(2) + (y - tr.y).powi(2);
            n += 1;
        }
    }
    Accuracy::from_sums(se, None, n, params.width)
}

/// The configuration `microswim estimate` uses for a run: plant from the header, default
/// EKF and SDC settings with the header's ultrasound σ, and the README's initial state
/// with a 0.1 rad heading prior. The service's golden test sends the same over the wire.
pub fn default_setup(run: &UltrasoundRun) -> (SwimmerParams, [EstimatorConfig; 2], InitialState) {
    use crate::estimate::{EkfConfig, SdcConfig};
    let params = run.header.params();
    let mut ekf = EkfConfig::default();
    let mut sdc = SdcConfig::default();
    if let Some(s) = run.header.noise.sigma {
        ekf.filter.noise.sigma_pos = s;
        sdc.filter.noise.sigma_pos = s;
    }
    (
        params,
        [EstimatorConfig::Ekf(ekf), EstimatorConfig::Sdc(sdc)],
        initial_from_run(run, 0.1),
    )
}
