//! Performance work must not move an estimate: every kind, with and without online
//! calibration, on the three golden runs, against `tests/data/reference/estimates.csv` (every
//! 30th frame and the last) within 1e-9 relative. The file holds the estimates of 75e387c,
//! before the step's structured products (the uncalibrated kinds on mismatch_public: those of
//! the innovation-bias fading, which moved only them); `MICROSWIM_UPDATE_REFERENCE=1 cargo test --release
//! --test golden_reference` rewrites it from today's code, for a change meant to move them.

use microswim::cli::estimate::compare;
use microswim::data::{UltrasoundRun, golden_dir};
use std::fmt::Write as _;

const RUNS: [&str; 3] = ["circle_default", "circle_thesis", "mismatch_public"];
const HEADER: &str = "run,config,t,x,vx,y,vy,phi,omega,k_thrust,k_torque";
const REFERENCE: &str = "tests/data/reference/estimates.csv";

/// Today's rows, as the reference file prints them.
fn rows() -> Vec<(String, String, [f64; 9])> {
    let mut out = Vec::new();
    for run_name in RUNS {
        let path = golden_dir().join(format!("{run_name}.ultrasound.csv"));
        let run = UltrasoundRun::parse(&std::fs::read_to_string(path).unwrap()).unwrap();
        let (_, series) = compare(&run, run_name, 1.0).unwrap();
        for (config, est) in series {
            for (i, e) in est.iter().enumerate() {
                if i % 30 != 0 && i + 1 != est.len() {
                    continue;
                }
                let gain = |g| {
                    e.calibration
                        .and_then(|c| c.get(g))
                        .map_or(f64::NAN, |k| k.value)
                };
                let q = e.state;
                out.push((
                    run_name.to_string(),
                    config.clone(),
                    [
                        e.t,
                        q[0],
                        q[1],
                        q[2],
                        q[3],
                        q[4],
                        q[5],
                        gain(microswim::estimate::Gain::Thrust),
                        gain(microswim::estimate::Gain::Torque),
                    ],
                ));
            }
        }
    }
    out
}

fn parse(text: &str) -> Vec<(String, String, [f64; 9])> {
    text.lines()
        .filter(|l| !l.starts_with('#') && *l != HEADER)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 11, "reference row {l}");
            let v = |i: usize| {
                if f[i].is_empty() {
                    f64::NAN
                } else {
                    f[i].parse::<f64>().unwrap()
                }
            };
            (
                f[0].to_string(),
                f[1].to_string(),
                std::array::from_fn(|i| v(i + 2)),
            )
        })
        .collect()
}

#[test]
fn estimates_on_the_golden_runs_match_the_reference() {
    let now = rows();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(REFERENCE);
    if std::env::var_os("MICROSWIM_UPDATE_REFERENCE").is_some() {
        let mut s = String::from(
            "# Estimates on the golden runs: every 30th frame and the last, each kind with and without calibration (tests/golden_reference.rs).\n",
        );
        s.push_str(HEADER);
        s.push('\n');
        for (run, cfg, v) in &now {
            let _ = write!(
                s,
                "{run},{cfg},{:.6},{:.12e},{:.12e},{:.12e},{:.12e},{:.12e},{:.12e}",
                v[0], v[1], v[2], v[3], v[4], v[5], v[6]
            );
            for k in &v[7..] {
                if k.is_nan() {
                    s.push(',');
                } else {
                    let _ = write!(s, ",{k:.12}");
                }
            }
            s.push('\n');
        }
        std::fs::write(&path, s).unwrap();
        return;
    }
    let reference = parse(&std::fs::read_to_string(&path).unwrap());
    assert_eq!(reference.len(), now.len(), "rows in {REFERENCE}");
    // Per column, the scale below which "relative" means relative to the column's own size
    // (velocities and yaw rate pass through zero): its largest magnitude in the reference.
    let mut scale = [0.0f64; 9];
    for (_, _, v) in &reference {
        for (s, x) in scale.iter_mut().zip(v) {
            if x.is_finite() {
                *s = s.max(x.abs());
            }
        }
    }
    let mut worst = 0.0f64;
    for ((run, cfg, want), (run_now, cfg_now, got)) in reference.iter().zip(&now) {
        assert_eq!((run, cfg), (run_now, cfg_now));
        for c in 0..9 {
            let (a, b) = (got[c], want[c]);
            assert_eq!(
                a.is_nan(),
                b.is_nan(),
                "{run} {cfg} t = {} column {c}",
                want[0]
            );
            if b.is_nan() {
                continue;
            }
            // The gains are printed with 9 decimals in the 75e387c reference: 1e-9 absolute.
            let tol = if c >= 7 {
                1e-9
            } else {
                1e-9 * b.abs().max(1e-3 * scale[c])
            };
            let err = (a - b).abs();
            worst = worst.max(err / b.abs().max(1e-3 * scale[c]).max(1e-300));
            assert!(
                err <= tol,
                "{run} {cfg} t = {}: column {c} is {a:e}, reference {b:e} (tolerance {tol:e})",
                want[0]
            );
        }
    }
    eprintln!(
        "{} rows within 1e-9; worst relative difference {worst:e}",
        now.len()
    );
}
