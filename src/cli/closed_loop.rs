//! `microswim closed-loop`: the thesis's §5.2 tracking simulation with estimator-only
//! feedback; prints the tracking error and the tube amplitude ranges.

use std::fmt::Write as _;
use std::path::PathBuf;

use crate::estimate::{EkfConfig, EstimatorConfig, SdcConfig};
use crate::model::SwimmerParams;
use crate::sim::closed_loop::{ClosedLoop, Feedback};

/// Arguments of `microswim closed-loop`.
#[derive(Debug, Clone, clap::Args)]
pub struct ClosedLoopArgs {
    /// Duration, s.
    #[arg(long, default_value_t = 14.0)]
    pub duration: f64,
    /// Estimator providing the feedback.
    #[arg(long, value_enum, default_value = "ekf")]
    pub estimator: KindArg,
    /// Feed the controller the true state instead (for comparison).
    #[arg(long)]
    pub true_state: bool,
    /// Seed of the ultrasound noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Start offset from the reference: dx,dy (m) and dφ (rad), e.g. `--offset 3e-4,-3e-4,0.3`.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub offset: Option<Vec<f64>>,
    /// Write one CSV row per frame (truth, estimate, reference, applied force, amplitudes).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write SVG figures to DIR: `trajectory.svg`, `heading.svg`, `tracking_error.svg`,
    /// `amplitudes.svg`.
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Estimator kinds on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum KindArg {
    /// EKF.
    Ekf,
    /// SDC estimator.
    Sdc,
}

/// Entry point of `microswim closed-loop`.
pub fn run(args: &ClosedLoopArgs) -> Result<(), String> {
    if !(args.duration.is_finite() && args.duration > 0.0 && args.duration <= 3600.0) {
        return Err("--duration must be in (0, 3600] s".into());
    }
    let mut cl = ClosedLoop::figure8(SwimmerParams::default_preset(), args.seed);
    cl.duration = args.duration;
    cl.estimator = match args.estimator {
        KindArg::Ekf => EstimatorConfig::Ekf(EkfConfig::default()),
        KindArg::Sdc => EstimatorConfig::Sdc(SdcConfig::default()),
    };
    if args.true_state {
        cl.feedback = Feedback::Truth;
    }
    if let Some(o) = &args.offset {
        if o.len() != 3 || o.iter().any(|v| !v.is_finite()) {
            return Err("--offset takes dx,dy,dphi (m, m, rad)".into());
        }
        cl.offset = [o[0], o[1], o[2]];
    }
    let (samples, summary) = cl
        .run(|done, total| super::progress("closed-loop", done, total))
        .map_err(|e| e.to_string())?;
    if let Some(path) = &args.out {
        let mut s = String::from(
            "t,true_x,true_vx,true_y,true_vy,true_phi,true_omega,est_x,est_vx,est_y,est_vy,est_phi,est_omega,ref_x,ref_y,F,tau,amp_fwd,amp_ccw,amp_cw\n",
        );
        for p in &samples {
            let _ = write!(s, "{:.6}", p.t);
            for v in p
                .truth
                .iter()
                .chain(&p.estimate)
                .chain(&p.reference)
                .chain(&p.applied)
                .chain(&p.amplitudes)
            {
                let _ = write!(s, ",{v:.9e}");
            }
            s.push('\n');
        }
        super::write_atomic(path, &s)?;
    }
    if let Some(dir) = &args.plot {
        let kind = cl.estimator.kind().as_str();
        super::plot::write_all(dir, &super::plot::closed_loop_figures(&samples, kind))?;
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())?
        );
        return Ok(());
    }
    let feedback = if args.true_state {
        "true state"
    } else {
        cl.estimator.kind().as_str()
    };
    println!(
        "figure-8, {:.1} s at 30 Hz, feedback: {feedback}, seed {}",
        args.duration, args.seed
    );
    println!(
        "tracking RMS over the last half: {:.1} µm = {:.3} swimmer widths (max {:.1} µm)",
        summary.rms_second_half * 1e6,
        summary.rms_second_half_widths,
        summary.max_second_half * 1e6
    );
    println!(
        "estimation RMS (position): {:.1} µm",
        summary.estimation_rms * 1e6
    );
    for (name, r) in ["fwd (5300 Hz)", "ccw (8300 Hz)", "cw (8300 Hz)"]
        .iter()
        .zip(summary.amplitude_ranges)
    {
        println!(
            "amplitude {name:<14} {:>6.3} … {:>6.3} µm",
            r[0] * 1e6,
            r[1] * 1e6
        );
    }
    println!(
        "thrust clipped at 0 on {} frames; torque sign switches: {}",
        summary.thrust_clipped, summary.sign_switches
    );
    Ok(())
}
