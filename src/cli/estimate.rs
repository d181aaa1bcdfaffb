//! `microswim estimate FILE`: SDC and EKF over a recorded run, compared with the raw
//! ultrasound against the run's ground truth.

use std::fmt::Write as _;
use std::path::PathBuf;

use serde::Serialize;

use crate::data::UltrasoundRun;
use crate::estimate::{Estimate, Gain};
use crate::eval::{self, Accuracy};

/// Arguments of `microswim estimate`.
#[derive(Debug, Clone, clap::Args)]
pub struct EstimateArgs {
    /// Recorded ultrasound run in the shared/data format (`NAME.ultrasound.csv`).
    pub file: PathBuf,
    /// Print the comparison table as JSON.
    #[arg(long)]
    pub json: bool,
    /// Write `DIR/ekf.csv`, `DIR/sdc.csv`, `DIR/ukf.csv` (each kind in its default
    /// configuration) and `DIR/<kind>-nocal.csv`: one row per frame, t,x,vx,y,vy,phi,omega
    /// (SI), the calibrated gains and the posterior probability that each is as configured.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Write SVG figures to DIR: `trajectory.svg` (truth, ultrasound, estimates),
    /// `heading.svg` (φ and its error with ±2σ bands), `error.svg` (position error).
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
    /// Seconds of initial transient left out of the scores.
    #[arg(long, default_value_t = 1.0)]
    pub skip: f64,
    /// SDC weights ρ1..ρ5 (on the simplex), e.g. `--rho 0.0004,0.5986,0.0006,0.3999,0.0005`.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub rho: Option<Vec<f64>>,
    /// SDC covariance: propagated (SDC-KF, default) or per-frame CARE (the thesis's SDRE).
    #[arg(long, value_enum)]
    pub sdc_mode: Option<SdcModeArg>,
    /// SDC gain matrix: the SDC combination (default) or the hybrid Jacobian heading column.
    #[arg(long, value_enum)]
    pub sdc_gain: Option<SdcGainArg>,
    /// Prescribed degree of stability α of the SDC estimator, 1/s.
    #[arg(long)]
    pub alpha: Option<f64>,
}

/// `--sdc-mode` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SdcModeArg {
    /// P propagated with Φ = e^{A(ρ,q)Δt}.
    Propagate,
    /// P from the filter-form CARE each frame.
    Care,
}

/// `--sdc-gain` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SdcGainArg {
    /// Σρ_i A_i with the ε-blend.
    Sdc,
    /// A1 plus the Jacobian heading column.
    Hybrid,
}

impl EstimateArgs {
    /// Applies the SDC options to `cfg`.
    pub fn apply_sdc(&self, cfg: &mut crate::estimate::SdcConfig) -> Result<(), String> {
        use crate::estimate::{SdcGain, SdcMode};
        if let Some(r) = &self.rho {
            if r.len() != 5 {
                return Err(format!(
                    "--rho takes 5 comma-separated weights (got {})",
                    r.len()
                ));
            }
            cfg.rho = crate::model::sdc::Rho::new([r[0], r[1], r[2], r[3], r[4]])
                .map_err(|e| format!("--rho: {e}"))?;
        }
        if let Some(m) = self.sdc_mode {
            cfg.mode = match m {
                SdcModeArg::Propagate => SdcMode::Propagate,
                SdcModeArg::Care => SdcMode::Care,
            };
        }
        if let Some(g) = self.sdc_gain {
            cfg.gain = match g {
                SdcGainArg::Sdc => SdcGain::Sdc,
                SdcGainArg::Hybrid => SdcGain::Hybrid,
            };
        }
        if let Some(a) = self.alpha {
            cfg.alpha = a;
        }
        cfg.validate().map_err(|e| e.to_string())
    }
}

/// Per-estimator estimates of a comparison: (name, one estimate per frame).
pub type Series = Vec<(String, Vec<Estimate>)>;

/// One row of the comparison.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// `raw`, `ekf` or `sdc`.
    pub method: String,
    /// Accuracy against truth.
    #[serde(flatten)]
    pub accuracy: Accuracy,
    /// Position RMSE as a fraction of the raw measurement's.
    pub vs_raw: f64,
    /// Frames the estimator refused (0 on valid data).
    pub refused: usize,
    /// Channels rejected by the innovation gate.
    pub gated: usize,
    /// Thrust gain at the end of the run (online calibration; `None` when not calibrated).
    pub final_thrust_gain: Option<f64>,
    /// Torque gain at the end of the run.
    pub final_torque_gain: Option<f64>,
}

/// The whole comparison.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// Input file.
    pub file: String,
    /// Frames in the run.
    pub frames: usize,
    /// Seconds skipped before scoring.
    pub skip: f64,
    /// Rows: raw, then each kind in its default configuration (ekf, sdc, ukf), then each
    /// without online calibration (ekf-nocal, sdc-nocal, ukf-nocal).
    pub rows: Vec<Row>,
    /// Which estimator has the lower position RMSE.
    pub better_position: String,
    /// Which estimator has the lower heading RMSE.
    pub better_heading: String,
}

/// Runs both estimators over `run` and returns their estimates and the comparison.
pub fn compare(run: &UltrasoundRun, file: &str, skip: f64) -> Result<(Comparison, Series), String> {
    compare_with(run, file, skip, &|_| Ok(()))
}

/// As [`compare`], with the SDC configuration adjusted by `tweak`.
pub fn compare_with(
    run: &UltrasoundRun,
    file: &str,
    skip: f64,
    tweak: &dyn Fn(&mut crate::estimate::SdcConfig) -> Result<(), String>,
) -> Result<(Comparison, Series), String> {
    let (params, [ekf, mut sdc], init) = eval::default_setup(run);
    if let crate::estimate::EstimatorConfig::Sdc(c) = &mut sdc {
        tweak(c)?;
    }
    let mut ukf = crate::estimate::UkfConfig::default();
    ukf.filter.noise.sigma_pos = ekf.filter().noise.sigma_pos;
    let configs = [ekf, sdc, crate::estimate::EstimatorConfig::Ukf(ukf)];
    let raw = eval::raw_accuracy(run, skip, &params)
        .ok_or("the run has no ground truth (true_x, true_y) to score against")?;
    let mut rows = vec![Row {
        method: "raw".into(),
        accuracy: raw,
        vs_raw: 1.0,
        refused: 0,
        gated: 0,
        final_thrust_gain: None,
        final_torque_gain: None,
    }];
    let mut series = Vec::new();
    // Each kind in its default configuration (online calibration on), then each without
    // calibration (`-nocal`): the price of calibrating on a run whose model is exact, and
    // what it buys on one whose actuator is off.
    let uncalibrated: Vec<_> = configs
        .iter()
        .map(|c| {
            (
                format!("{}-nocal", c.kind().as_str()),
                c.without_calibration(),
            )
        })
        .collect();
    let runs = configs
        .iter()
        .map(|c| (c.kind().as_str().to_string(), c.clone()))
        .chain(uncalibrated);
    for (name, cfg) in runs {
        let rep = eval::run_config(run, &cfg, &init).map_err(|e| e.to_string())?;
        let acc = eval::accuracy(run, &rep.estimates, skip, &params).ok_or("no frames to score")?;
        rows.push(Row {
            method: name.clone(),
            vs_raw: acc.position_rmse / raw.position_rmse,
            accuracy: acc,
            refused: rep.refused.len(),
            gated: rep.gated,
            final_thrust_gain: final_gain(&rep.estimates, Gain::Thrust),
            final_torque_gain: final_gain(&rep.estimates, Gain::Torque),
        });
        series.push((name, rep.estimates));
    }
    let pick = |f: &dyn Fn(&Row) -> f64| {
        let (a, b) = (&rows[1], &rows[2]);
        if f(a) <= f(b) {
            a.method.clone()
        } else {
            b.method.clone()
        }
    };
    let better_position = pick(&|r| r.accuracy.position_rmse);
    let better_heading = pick(&|r| r.accuracy.heading_rmse.unwrap_or(f64::INFINITY));
    Ok((
        Comparison {
            file: file.into(),
            frames: run.frames.len(),
            skip,
            rows,
            better_position,
            better_heading,
        },
        series,
    ))
}

/// The calibrated gain `g` of the last estimate.
fn final_gain(est: &[Estimate], g: Gain) -> Option<f64> {
    est.last()?.calibration?.get(g).map(|e| e.value)
}

/// Formats the comparison as a table.
pub fn table(c: &Comparison) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{}: {} frames, scored after {:.1} s",
        c.file, c.frames, c.skip
    );
    let _ = writeln!(
        s,
        "{:<10} {:>14} {:>10} {:>9} {:>13} {:>8} {:>6}  final gains (thrust, torque)",
        "method", "position RMSE", "/ width", "vs raw", "heading RMSE", "refused", "gated",
    );
    for r in &c.rows {
        let h = r
            .accuracy
            .heading_rmse
            .map_or("—".to_string(), |h| format!("{:.3}°", h.to_degrees()));
        let gains = match (r.final_thrust_gain, r.final_torque_gain) {
            (Some(f), Some(t)) => format!("{f:.4}, {t:.4}"),
            (Some(f), None) => format!("{f:.4}, —"),
            (None, Some(t)) => format!("—, {t:.4}"),
            (None, None) => String::new(),
        };
        let _ = writeln!(
            s,
            "{:<10} {:>11.2} µm {:>10.4} {:>8.1}% {:>13} {:>8} {:>6}  {}",
            r.method,
            r.accuracy.position_rmse * 1e6,
            r.accuracy.position_rmse_widths,
            r.vs_raw * 100.0,
            h,
            r.refused,
            r.gated,
            gains
        );
    }
    let (e, d) = (&c.rows[1], &c.rows[2]);
    let ratio = |a: f64, b: f64| if a <= b { b / a } else { a / b };
    let _ = writeln!(
        s,
        "better position: {} ({:.2}x lower RMSE); better heading: {} ({:.2}x lower RMSE)",
        c.better_position,
        ratio(e.accuracy.position_rmse, d.accuracy.position_rmse),
        c.better_heading,
        ratio(
            e.accuracy.heading_rmse.unwrap_or(0.0),
            d.accuracy.heading_rmse.unwrap_or(0.0)
        )
    );
    s
}

/// One CSV per estimator: `t,x,vx,y,vy,phi,omega` (SI; φ unwrapped), then the calibrated
/// gains `k_thrust,k_torque,k_drag,k_friction` and `w_thrust,w_torque,w_drag,w_friction`, the
/// posterior probability that each is as configured (empty when that gain is not calibrated).
pub fn estimates_csv(est: &[Estimate]) -> String {
    let mut s = String::from(
        "t,x,vx,y,vy,phi,omega,k_thrust,k_torque,k_drag,k_friction,w_thrust,w_torque,w_drag,w_friction\n",
    );
    for e in est {
        let q = e.state;
        let _ = write!(
            s,
            "{:.6},{:.12e},{:.12e},{:.12e},{:.12e},{:.12e},{:.12e}",
            e.t, q[0], q[1], q[2], q[3], q[4], q[5]
        );
        for g in Gain::ALL {
            match e.calibration.and_then(|c| c.get(g)) {
                Some(k) => {
                    let _ = write!(s, ",{:.9}", k.value);
                }
                None => s.push(','),
            }
        }
        for g in Gain::ALL {
            match e.calibration.and_then(|c| c.get(g)) {
                Some(k) => {
                    let _ = write!(s, ",{:.6}", k.nominal_weight);
                }
                None => s.push(','),
            }
        }
        s.push('\n');
    }
    s
}

/// Entry point of `microswim estimate`.
pub fn run(args: &EstimateArgs) -> Result<(), String> {
    let text =
        std::fs::read_to_string(&args.file).map_err(|e| format!("{}: {e}", args.file.display()))?;
    let run = UltrasoundRun::parse(&text).map_err(|e| format!("{}: {e}", args.file.display()))?;
    for w in run.header.params().consistency_warnings() {
        eprintln!("warning: {w}");
    }
    let (cmp, series) = compare_with(&run, &args.file.display().to_string(), args.skip, &|c| {
        args.apply_sdc(c)
    })?;
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        for (name, est) in &series {
            let path = dir.join(format!("{name}.csv"));
            super::write_atomic(&path, &estimates_csv(est))?;
        }
    }
    if let Some(dir) = &args.plot {
        super::plot::write_all(dir, &super::plot::estimate_figures(&run, &series))?;
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&cmp).map_err(|e| e.to_string())?
        );
    } else {
        print!("{}", table(&cmp));
    }
    Ok(())
}
