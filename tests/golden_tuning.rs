//! ρ fit on the golden runs of `shared/data` (model.md §5 reproduction test): the fitted
//! weights must beat Table 6 and uniform weights on the camera-benchmark objective and lie
//! on the simplex to 1e-12. Release builds use the default budget (400 evaluations). Debug
//! builds (one evaluation ≈ 1 s unoptimised, ~200× release) use 12 — the five simplex
//! vertices plus a short polish — which still has to beat both references by the margins
//! below.
//!
//! `cargo test --release --test golden_tuning -- --nocapture` prints the numbers.

use std::sync::atomic::AtomicBool;

use microswim::tuning::{
    OptimizerConfig, Recording, Termination, TuningReport, TuningSpec, run_job,
};

fn recording(name: &str) -> Recording {
    let dir = microswim::data::golden_dir();
    let read = |f: &str| {
        let path = dir.join(format!("{name}.{f}.csv"));
        std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    };
    Recording::parse(name, &read("ultrasound"), &read("camera")).unwrap()
}

fn spec() -> TuningSpec {
    let optimizer = if cfg!(debug_assertions) {
        OptimizerConfig {
            max_evaluations: 12,
            max_wall_time: 600.0,
            ..Default::default()
        }
    } else {
        OptimizerConfig::default()
    };
    TuningSpec {
        optimizer,
        ..Default::default()
    }
}

fn print(r: &TuningReport) {
    let f = &r.fit;
    eprintln!(
        "{}: rho {:?}\n  J fitted {:.5} | start {:.5} | uniform {:.5} | Table 6 {:.5} | EKF {:.5}\n  {} evaluations ({} total), {:.2} s, {:?}, lag {:?}",
        r.fitted_on,
        f.best.rho.weights(),
        f.score.cost,
        f.baselines.start.cost,
        f.baselines.uniform.cost,
        f.baselines.table6.cost,
        f.baselines.ekf.cost,
        f.evaluations,
        f.total_evaluations,
        f.wall_time,
        f.termination,
        r.benchmark.lag_estimate
    );
    for v in &r.validation {
        eprintln!(
            "  held out {}: fitted {:.5} | start {:.5} | uniform {:.5} | Table 6 {:.5} | EKF {:.5}",
            v.on,
            v.fitted.cost,
            v.baselines.start.cost,
            v.baselines.uniform.cost,
            v.baselines.table6.cost,
            v.baselines.ekf.cost
        );
    }
}

fn fit(name: &str) {
    let rec = recording(name);
    let never = AtomicBool::new(false);
    let r = run_job(&spec(), &rec, None, &never, |_| {}).unwrap();
    print(&r);
    let f = &r.fit;
    assert_ne!(f.termination, Termination::Cancelled);
    assert!(f.evaluations <= spec().optimizer.max_evaluations);
    let w = f.best.rho.weights();
    assert!((w.iter().sum::<f64>() - 1.0).abs() <= 1e-12, "{w:?}");
    assert!(w.iter().all(|&v| v >= 0.0), "{w:?}");
    assert!(f.score.cost <= f.baselines.table6.cost);
    assert!(f.score.cost <= f.baselines.uniform.cost);
    // Not merely "no worse": the fit must find a clearly better ρ than its uniform start.
    assert!(
        f.score.cost < 0.97 * f.baselines.uniform.cost,
        "{} vs uniform {}",
        f.score.cost,
        f.baselines.uniform.cost
    );
    assert_eq!(f.score.frames, r.benchmark.frames);
    assert!(r.benchmark.frames >= 850);
}

#[test]
fn fit_beats_table6_and_uniform_on_circle_default() {
    fit("circle_default");
}

#[test]
fn fit_beats_table6_and_uniform_on_circle_thesis() {
    fit("circle_thesis");
}

/// Held-out validation: fit on the first half of circle_default, score on the second half
/// (must still beat uniform and Table 6) and on circle_thesis. The latter is a different
/// plant (Nv3 10⁴× larger, no friction): ρ does not transfer there — reported, not asserted
/// (model.md §5: the optimal weights are tied to one experiment). Release only: the debug
/// budget stops at the ρ1 = 1 vertex, which overfits the first half.
#[test]
#[cfg_attr(
    debug_assertions,
    ignore = "needs the release budget: cargo test --release"
)]
fn held_out_validation() {
    let (a, b) = (recording("circle_default"), recording("circle_thesis"));
    let spec = TuningSpec {
        holdout_fraction: Some(0.5),
        ..spec()
    };
    let never = AtomicBool::new(false);
    let r = run_job(&spec, &a, Some(&b), &never, |_| {}).unwrap();
    print(&r);
    assert_eq!(r.validation.len(), 2);
    let rest = &r.validation[0];
    assert!(rest.fitted.cost < rest.baselines.uniform.cost, "{rest:?}");
    assert!(rest.fitted.cost < rest.baselines.table6.cost, "{rest:?}");
    assert!(r.validation[1].fitted.cost.is_finite());
}
