//! `microswim simulate`: a scenario → CSV of truth, measurements and both estimators'
//! estimates, plus the recording in the shared/data format for `estimate` and `optimize`.

use std::fmt::Write as _;
use std::path::PathBuf;

use crate::model::{Preset, SwimmerParams};
use crate::sim::{InputSchedule, OpenLoop};

/// Open-loop scenarios.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ScenarioKind {
    /// The thesis's circle experiment (constant thrust and torque, R ≈ 2 mm).
    Circle,
    /// A user-given input schedule (`--inputs FILE` with lines `t,force,torque`, SI).
    Schedule,
}

/// Arguments of `microswim simulate`.
#[derive(Debug, Clone, clap::Args)]
pub struct SimulateArgs {
    /// Scenario.
    #[arg(long, value_enum, default_value_t = ScenarioKind::Circle)]
    pub scenario: ScenarioKind,
    /// Parameter preset (`thesis` is Tables 2–5 as printed: add --frictionless to move at all).
    #[arg(long, value_enum, default_value = "default")]
    pub preset: PresetArg,
    /// Remove Coulomb friction from the preset.
    #[arg(long)]
    pub frictionless: bool,
    /// Input schedule file for `--scenario schedule`.
    #[arg(long)]
    pub inputs: Option<PathBuf>,
    /// Duration, s.
    #[arg(long, default_value_t = 30.0)]
    pub duration: f64,
    /// Seed of all random draws.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Ultrasound noise σ per axis, m.
    #[arg(long, default_value_t = 5e-5)]
    pub sigma: f64,
    /// Per-axis drop-out probability.
    #[arg(long, default_value_t = 0.0)]
    pub dropout: f64,
    /// Per-axis outlier probability (10σ jumps).
    #[arg(long, default_value_t = 0.0)]
    pub outliers: f64,
    /// Initial heading of the swimmer, rad.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub phi0: f64,
    /// Combined CSV (truth, measurements, estimates) to this file instead of stdout.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also write `PREFIX.ultrasound.csv` and `PREFIX.camera.csv` (shared/data format).
    #[arg(long, value_name = "PREFIX")]
    pub run_out: Option<PathBuf>,
}

/// Preset names on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PresetArg {
    /// model.md §7.6.
    Default,
    /// Thesis Tables 2–5 as printed.
    Thesis,
}

impl From<PresetArg> for Preset {
    fn from(p: PresetArg) -> Self {
        match p {
            PresetArg::Default => Preset::Default,
            PresetArg::Thesis => Preset::Thesis,
        }
    }
}

/// Entry point of `microswim simulate`.
pub fn run(args: &SimulateArgs) -> Result<(), String> {
    let mut params = SwimmerParams::preset(args.preset.into());
    if args.frictionless {
        params.friction = [0.0; 3];
    }
    for w in params.consistency_warnings() {
        eprintln!("warning: {w}");
    }
    if !(args.duration.is_finite() && args.duration > 0.0 && args.duration <= 3600.0) {
        return Err("--duration must be in (0, 3600] s".into());
    }
    let mut sim = OpenLoop::circle(params, args.seed);
    sim.duration = args.duration;
    sim.start[2] = args.phi0;
    sim.ultrasound.sigma = args.sigma;
    sim.ultrasound.dropout = args.dropout;
    sim.ultrasound.outlier_prob = args.outliers;
    sim.ultrasound.validate()?;
    if args.scenario == ScenarioKind::Schedule {
        let path = args
            .inputs
            .as_ref()
            .ok_or("--scenario schedule needs --inputs FILE")?;
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        sim.inputs =
            InputSchedule::parse_csv(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    }
    let (run, camera) = sim.run();
    let (cmp, series) = super::estimate::compare(&run, "simulation", 1.0)?;
    let mut csv = String::from(
        "t,true_x,true_y,true_phi,true_vx,true_vy,true_omega,meas_x,meas_y,F,tau,\
         ekf_x,ekf_y,ekf_phi,ekf_vx,ekf_vy,ekf_omega,sdc_x,sdc_y,sdc_phi,sdc_vx,sdc_vy,sdc_omega\n",
    );
    let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.9e}"));
    for (k, f) in run.frames.iter().enumerate() {
        let tr = f.truth.unwrap_or(crate::data::Truth {
            x: 0.0,
            y: 0.0,
            phi: 0.0,
            vx: 0.0,
            vy: 0.0,
            omega: 0.0,
        });
        let _ = write!(
            csv,
            "{:.6},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{},{},{:.6e},{:.6e}",
            f.t,
            tr.x,
            tr.y,
            tr.phi,
            tr.vx,
            tr.vy,
            tr.omega,
            opt(f.x),
            opt(f.y),
            f.force,
            f.torque
        );
        for (_, est) in &series {
            match est.iter().find(|e| e.t == f.t) {
                Some(e) => {
                    let q = e.state;
                    let _ = write!(
                        csv,
                        ",{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e}",
                        q[0], q[2], q[4], q[1], q[3], q[5]
                    );
                }
                None => csv.push_str(",,,,,,"),
            }
        }
        csv.push('\n');
        super::progress("simulate", k + 1, run.frames.len());
    }
    if let Some(prefix) = &args.run_out {
        let p = prefix.display();
        super::write_atomic(&PathBuf::from(format!("{p}.ultrasound.csv")), &run.to_csv())?;
        super::write_atomic(
            &PathBuf::from(format!("{p}.camera.csv")),
            &crate::data::camera_to_csv(&camera),
        )?;
    }
    match &args.out {
        Some(path) => {
            super::write_atomic(path, &csv)?;
            print!("{}", super::estimate::table(&cmp));
        }
        None => print!("{csv}"),
    }
    Ok(())
}
