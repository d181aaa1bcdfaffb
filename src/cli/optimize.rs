//! `microswim optimize ULTRASOUND [CAMERA]`: fit the SDC weights ρ to the camera benchmark
//! (model.md §5) and compare the fit with the start, uniform, Table 6 and the EKF.
//!
//! Progress goes to stderr as one in-place line (only when stderr is a terminal); the
//! result table (or JSON with `--json`) to stdout. `--out FILE` writes the JSON report
//! atomically, and only after the job succeeded.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use crate::model::sdc::Rho;
use crate::tuning::{
    LagMode, Phase, Progress, Recording, Score, Termination, TuningError, TuningReport, TuningSpec,
    run_job,
};

/// Arguments of `microswim optimize`.
#[derive(Debug, Clone, clap::Args)]
pub struct OptimizeArgs {
    /// Ultrasound run in the shared/data format (`NAME.ultrasound.csv`).
    pub ultrasound: PathBuf,
    /// Camera benchmark (`t,x,y,phi`); default: `NAME.camera.csv` beside the ultrasound file.
    pub camera: Option<PathBuf>,
    /// Print the report as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Also write the JSON report to this file (atomically, after success).
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// Write SVG figures to DIR: `objective.svg` (best J against evaluations, with the
    /// baselines).
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
    /// A JSON job spec (`TuningSpec`: benchmark, objective, optimizer, holdout_fraction);
    /// the flags below override its fields.
    #[arg(long, value_name = "FILE")]
    pub spec: Option<PathBuf>,
    /// Evaluation budget of the search (default 400).
    #[arg(long)]
    pub max_evals: Option<usize>,
    /// Wall-time limit, s (default 10).
    #[arg(long)]
    pub max_time: Option<f64>,
    /// Weight w_φ of the heading term of J (default 0: positions only).
    #[arg(long)]
    pub heading_weight: Option<f64>,
    /// Simplex grid divisions (step 1/N; 0 = no grid; default 4).
    #[arg(long)]
    pub grid: Option<u32>,
    /// Worker threads (default 2; the result does not depend on it).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Starting ρ, 5 comma-separated weights on the simplex (default uniform).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub start: Option<Vec<f64>>,
    /// Also restart near each vertex (θ = 3e_i).
    #[arg(long)]
    pub vertex_restarts: bool,
    /// Also fit α (prescribed degree of stability).
    #[arg(long)]
    pub fit_alpha: bool,
    /// Also fit a scale of the process noise Q.
    #[arg(long)]
    pub fit_noise_scale: bool,
    /// Camera lag: `off` (estimate and report only; default), `estimate` (apply the
    /// estimate) or a fixed value in seconds.
    #[arg(long, allow_hyphen_values = true)]
    pub lag: Option<String>,
    /// Seconds of initial transient left out of J (default 1).
    #[arg(long)]
    pub transient: Option<f64>,
    /// Fit on the first fraction of the scored span, validate on the rest.
    #[arg(long, value_name = "F")]
    pub holdout_fraction: Option<f64>,
    /// Validate the fit on another recording: ULTRASOUND CAMERA.
    #[arg(long, num_args = 2, value_names = ["ULTRASOUND", "CAMERA"])]
    pub validate_on: Option<Vec<PathBuf>>,
}

/// Why `microswim optimize` failed.
#[derive(Debug, thiserror::Error)]
pub enum OptimizeCliError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A file's contents are invalid.
    #[error("{path}: {message}")]
    Data {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A flag is invalid.
    #[error("{0}")]
    Args(String),
    /// The tuning job refused the data or the settings.
    #[error(transparent)]
    Tuning(#[from] TuningError),
}

fn read(path: &Path) -> Result<String, OptimizeCliError> {
    std::fs::read_to_string(path).map_err(|source| OptimizeCliError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// The camera file beside `NAME.ultrasound.csv`.
fn sibling_camera(us: &Path) -> Option<PathBuf> {
    let name = us.file_name()?.to_str()?;
    let stem = name.strip_suffix(".ultrasound.csv")?;
    Some(us.with_file_name(format!("{stem}.camera.csv")))
}

/// Reads a recording; a parse error names the file it came from.
pub fn load(us: &Path, cam: Option<&Path>) -> Result<Recording, OptimizeCliError> {
    let cam = match cam {
        Some(c) => c.to_path_buf(),
        None => sibling_camera(us).ok_or_else(|| {
            OptimizeCliError::Args(format!(
                "{}: cannot derive the camera file (expected NAME.ultrasound.csv); pass it explicitly",
                us.display()
            ))
        })?,
    };
    let data = |path: &Path, e: crate::data::DataError| OptimizeCliError::Data {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let run = crate::data::UltrasoundRun::parse(&read(us)?).map_err(|e| data(us, e))?;
    let camera = crate::data::parse_camera(&read(&cam)?).map_err(|e| data(&cam, e))?;
    let name = us
        .file_name()
        .and_then(|n| n.to_str())
        .map_or("run", |n| n.strip_suffix(".ultrasound.csv").unwrap_or(n));
    Ok(Recording {
        name: name.to_string(),
        run,
        camera,
    })
}

impl OptimizeArgs {
    /// The job spec: `--spec` (or the defaults) with the flags applied.
    pub fn spec(&self) -> Result<TuningSpec, OptimizeCliError> {
        let mut s = match &self.spec {
            Some(p) => serde_json::from_str(&read(p)?).map_err(|e| OptimizeCliError::Data {
                path: p.clone(),
                message: e.to_string(),
            })?,
            None => TuningSpec::default(),
        };
        let o = &mut s.optimizer;
        o.max_evaluations = self.max_evals.unwrap_or(o.max_evaluations);
        o.max_wall_time = self.max_time.unwrap_or(o.max_wall_time);
        o.grid_divisions = self.grid.unwrap_or(o.grid_divisions);
        o.threads = self.threads.unwrap_or(o.threads);
        o.vertex_restarts |= self.vertex_restarts;
        o.fit_alpha |= self.fit_alpha;
        o.fit_noise_scale |= self.fit_noise_scale;
        if let Some(w) = &self.start {
            let w: [f64; 5] = w.as_slice().try_into().map_err(|_| {
                OptimizeCliError::Args(format!("--start takes 5 weights (got {})", w.len()))
            })?;
            o.start = Rho::new(w).map_err(|e| OptimizeCliError::Args(format!("--start: {e}")))?;
        }
        if let Some(w) = self.heading_weight {
            s.objective.heading_weight = w;
        }
        if let Some(t) = self.transient {
            s.benchmark.transient = t;
        }
        if let Some(l) = &self.lag {
            s.benchmark.lag = match l.as_str() {
                "off" => LagMode::Off,
                "estimate" => LagMode::Estimate,
                v => LagMode::Fixed {
                    lag: v.parse().map_err(|_| {
                        OptimizeCliError::Args(format!(
                            "--lag takes off, estimate or seconds (got `{v}`)"
                        ))
                    })?,
                },
            };
        }
        if self.holdout_fraction.is_some() {
            s.holdout_fraction = self.holdout_fraction;
        }
        Ok(s)
    }
}

/// Reads the files, runs the job (progress on stderr) and returns the report.
pub fn execute(args: &OptimizeArgs) -> Result<TuningReport, OptimizeCliError> {
    execute_traced(args).map(|(report, _)| report)
}

/// As [`execute`], also returning every progress report (one per evaluation), for plots.
pub fn execute_traced(
    args: &OptimizeArgs,
) -> Result<(TuningReport, Vec<Progress>), OptimizeCliError> {
    let spec = args.spec()?;
    let fit = load(&args.ultrasound, args.camera.as_deref())?;
    let other = match args.validate_on.as_deref() {
        Some([u, c]) => Some(load(u, Some(c))?),
        Some(_) => return Err(OptimizeCliError::Args("--validate-on takes 2 files".into())),
        None => None,
    };
    for rec in std::iter::once(&fit).chain(other.as_ref()) {
        for w in consistency_warnings(rec, &spec) {
            eprintln!("warning: {}: {w}", rec.name);
        }
    }
    let never = AtomicBool::new(false);
    let mut line = ProgressLine::new(&spec);
    let mut trace = Vec::new();
    let report = run_job(&spec, &fit, other.as_ref(), &never, |p| {
        line.show(p);
        trace.push(*p);
    });
    line.finish();
    Ok((report?, trace))
}

/// Warnings about a recording whose camera track may not belong to its ultrasound run.
pub fn consistency_warnings(rec: &Recording, spec: &TuningSpec) -> Vec<String> {
    let mut out = Vec::new();
    let Ok(b) = crate::tuning::Benchmark::new(&rec.run, &rec.camera, &spec.benchmark) else {
        return out; // the job itself reports the error
    };
    if let Some(l) = b.lag_estimate {
        let sigma = rec.run.header.noise.sigma.unwrap_or(5e-5);
        if l.residual_rms > 3.0 * sigma {
            out.push(format!(
                "ultrasound and camera differ by {:.1} µm RMS per axis (ultrasound σ {:.1} µm): is this the right camera file?",
                l.residual_rms * 1e6,
                sigma * 1e6
            ));
        }
        if l.at_limit {
            out.push(format!(
                "the lag estimate sits at the search limit ({:+.1} ms)",
                l.lag * 1e3
            ));
        }
    }
    out
}

/// An in-place progress bar on stderr, at most ~10 updates per second, only on a terminal.
/// The bar shows the larger of the used evaluation budget and the used wall time; the
/// search may stop earlier (converged), never later.
struct ProgressLine {
    tty: bool,
    last: Option<Instant>,
    max_evaluations: usize,
    max_wall_time: f64,
}

impl ProgressLine {
    fn new(spec: &TuningSpec) -> Self {
        use std::io::IsTerminal;
        ProgressLine {
            tty: std::io::stderr().is_terminal(),
            last: None,
            max_evaluations: spec.optimizer.max_evaluations,
            max_wall_time: spec.optimizer.max_wall_time,
        }
    }

    fn show(&mut self, p: &Progress) {
        use std::io::Write;
        let due = self.last.is_none_or(|t| t.elapsed().as_millis() >= 100);
        if !self.tty || !(due || p.phase == Phase::Done) {
            return;
        }
        self.last = Some(Instant::now());
        let fraction = if p.phase == Phase::Done {
            1.0
        } else {
            let by_evals = p.evaluations as f64 / self.max_evaluations.max(1) as f64;
            let by_time = p.elapsed / self.max_wall_time;
            by_evals.max(by_time).min(0.99)
        };
        let w = p.best_rho.weights();
        let _ = write!(
            std::io::stderr().lock(),
            "\roptimize {} {:>5} evals  best J {:.5}  ρ [{:.3} {:.3} {:.3} {:.3} {:.3}]  {:<8} {:>5.1} s",
            super::bar(fraction),
            p.evaluations,
            p.best_cost,
            w[0],
            w[1],
            w[2],
            w[3],
            w[4],
            format!("{:?}", p.phase).to_lowercase(),
            p.elapsed
        );
    }

    fn finish(&self) {
        if self.tty && self.last.is_some() {
            eprintln!();
        }
    }
}

fn row(s: &mut String, name: &str, rho: Option<Rho>, sc: &Score) {
    let r = rho.map_or("—".to_string(), |r| {
        r.weights().map(|v| format!("{v:.4}")).join(" ")
    });
    let _ = writeln!(
        s,
        "{name:<9} {r:<34} {:>9.5} {:>9.2} µm {:>9.3}°",
        sc.cost,
        sc.position_rms * 1e6,
        sc.heading_rms.to_degrees()
    );
}

fn header(s: &mut String) {
    let _ = writeln!(
        s,
        "{:<9} {:<34} {:>9} {:>12} {:>10}",
        "", "ρ1..ρ5", "J", "position", "heading"
    );
}

/// Formats the report as tables.
pub fn table(r: &TuningReport) -> String {
    let mut s = String::new();
    let b = &r.benchmark;
    let lag = b.lag_estimate.map_or("lag not estimable".into(), |l| {
        format!(
            "lag estimate {:+.1} ± {:.1} ms",
            l.lag * 1e3,
            l.std_error * 1e3
        )
    });
    let _ = writeln!(
        s,
        "{}: {} frames scored ({:.2}–{:.2} s), {lag}, applied {:+.1} ms",
        r.fitted_on,
        b.frames,
        b.t_start,
        b.t_end,
        b.applied_lag * 1e3
    );
    let f = &r.fit;
    header(&mut s);
    row(&mut s, "fitted", Some(f.best.rho), &f.score);
    row(&mut s, "start", Some(r_start(r)), &f.baselines.start);
    row(&mut s, "uniform", Some(Rho::UNIFORM), &f.baselines.uniform);
    row(&mut s, "Table 6", Some(Rho::TABLE6), &f.baselines.table6);
    row(&mut s, "EKF", None, &f.baselines.ekf);
    if f.best.alpha != 0.0 || f.best.noise_scale != 1.0 {
        let _ = writeln!(
            s,
            "fitted α = {:.4} 1/s, process-noise scale = {:.4}",
            f.best.alpha, f.best.noise_scale
        );
    }
    let term = match f.termination {
        Termination::Converged => "converged",
        Termination::MaxEvaluations => "evaluation budget reached",
        Termination::WallTime => "wall-time limit reached",
        Termination::Cancelled => "cancelled",
    };
    let _ = writeln!(
        s,
        "{} evaluations ({} with baselines), {:.2} s, {term}",
        f.evaluations, f.total_evaluations, f.wall_time
    );
    for v in &r.validation {
        let _ = writeln!(s, "\nheld out: {} ({} frames)", v.on, v.benchmark.frames);
        header(&mut s);
        row(&mut s, "fitted", Some(f.best.rho), &v.fitted);
        row(&mut s, "start", Some(r_start(r)), &v.baselines.start);
        row(&mut s, "uniform", Some(Rho::UNIFORM), &v.baselines.uniform);
        row(&mut s, "Table 6", Some(Rho::TABLE6), &v.baselines.table6);
        row(&mut s, "EKF", None, &v.baselines.ekf);
    }
    s
}

fn r_start(r: &TuningReport) -> Rho {
    r.fit.start.rho
}

/// Entry point of `microswim optimize`.
pub fn run(args: &OptimizeArgs) -> Result<(), String> {
    let (report, trace) = execute_traced(args).map_err(|e| e.to_string())?;
    if let Some(dir) = &args.plot {
        super::plot::write_all(dir, &super::plot::optimize_figures(&trace, &report))?;
    }
    let json = serde_json::to_string_pretty(&report).map_err(|e| e.to_string())?;
    if let Some(path) = &args.out {
        super::write_atomic(path, &json)?;
    }
    if args.json {
        println!("{json}");
    } else {
        print!("{}", table(&report));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        args: OptimizeArgs,
    }

    fn args(v: &[&str]) -> OptimizeArgs {
        Cli::try_parse_from(std::iter::once("optimize").chain(v.iter().copied()))
            .unwrap()
            .args
    }

    fn shared() -> PathBuf {
        crate::data::golden_dir()
    }

    #[test]
    fn flags_override_the_spec() {
        let a = args(&[
            "run.ultrasound.csv",
            "--max-evals",
            "77",
            "--lag",
            "-0.01",
            "--start",
            "0.5,0.5,0,0,0",
            "--heading-weight",
            "0.5",
            "--validate-on",
            "a.csv",
            "b.csv",
        ]);
        assert_eq!(a.camera, None);
        let s = a.spec().unwrap();
        assert_eq!(s.optimizer.max_evaluations, 77);
        assert_eq!(s.benchmark.lag, LagMode::Fixed { lag: -0.01 });
        assert_eq!(s.optimizer.start.weights(), [0.5, 0.5, 0.0, 0.0, 0.0]);
        assert_eq!(s.objective.heading_weight, 0.5);
        assert_eq!(a.validate_on.unwrap().len(), 2);
        assert!(matches!(
            args(&["x", "--start", "0.5,0.5"]).spec(),
            Err(OptimizeCliError::Args(_))
        ));
        assert!(matches!(
            args(&["x", "--lag", "soon"]).spec(),
            Err(OptimizeCliError::Args(_))
        ));
        assert_eq!(
            sibling_camera(Path::new("/d/circle.ultrasound.csv")),
            Some(PathBuf::from("/d/circle.camera.csv"))
        );
    }

    #[test]
    fn bad_files_give_clear_errors_and_no_output() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("report.json");
        let out_s = out.to_str().unwrap();
        let us = shared().join("circle_default.ultrasound.csv");
        let us_s = us.to_str().unwrap();

        // Missing file: the message names it.
        let missing = dir.path().join("nope.ultrasound.csv");
        let e = run(&args(&[missing.to_str().unwrap(), "--out", out_s])).unwrap_err();
        assert!(e.contains("nope.ultrasound.csv"), "{e}");

        // Camera name not derivable.
        let e = execute(&args(&["/tmp/whatever.csv"])).unwrap_err();
        assert!(matches!(e, OptimizeCliError::Args(_)), "{e}");

        // A malformed camera file: a data error naming that file and line.
        let cam = dir.path().join("bad.camera.csv");
        std::fs::write(&cam, "t,x,y,phi\n0,1,2,3\n0.1,1,NaN,3\n").unwrap();
        let e = run(&args(&[us_s, cam.to_str().unwrap(), "--out", out_s])).unwrap_err();
        assert!(e.contains("bad.camera.csv") && e.contains("line 3"), "{e}");

        // A camera that does not cover the run: the benchmark refuses it.
        let late = dir.path().join("late.camera.csv");
        std::fs::write(&late, "t,x,y,phi\n100,1e-3,1e-3,0\n101,1e-3,1e-3,0\n").unwrap();
        let e = execute(&args(&[us_s, late.to_str().unwrap()])).unwrap_err();
        assert!(
            matches!(
                e,
                OptimizeCliError::Tuning(TuningError::Benchmark(
                    crate::tuning::BenchmarkError::InsufficientOverlap { .. }
                ))
            ),
            "{e}"
        );
        assert!(e.to_string().contains("camera [100.000, 101.000] s"), "{e}");

        // Another run's camera: accepted, but flagged.
        let fit = load(&us, Some(&shared().join("circle_thesis.camera.csv"))).unwrap();
        let w = consistency_warnings(&fit, &TuningSpec::default());
        assert!(w.iter().any(|w| w.contains("right camera file")), "{w:?}");
        let ok = load(&us, None).unwrap();
        assert!(consistency_warnings(&ok, &TuningSpec::default()).is_empty());

        // A bad spec file.
        let spec = dir.path().join("spec.json");
        std::fs::write(&spec, r#"{"optimizer": {"max_evaluations": "many"}}"#).unwrap();
        let e = run(&args(&[us_s, "--spec", spec.to_str().unwrap()])).unwrap_err();
        assert!(e.contains("spec.json"), "{e}");

        assert!(!out.exists(), "no output file after a failure");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 3);
    }
}
