use std::sync::Mutex;
use std::sync::atomic::AtomicBool;

use super::golden;
use crate::tuning::{
    BenchmarkConfig, Objective, ObjectiveConfig, OptimizerConfig, Parametrization, Phase, Progress,
    Termination, TuningError, TuningSpec, optimize, run_job,
};

fn objective() -> Objective {
    let r = golden("circle_thesis", 3.0);
    Objective::new(
        &r.run,
        &r.camera,
        &BenchmarkConfig::default(),
        &ObjectiveConfig::default(),
    )
    .unwrap()
}

fn small(threads: usize) -> OptimizerConfig {
    OptimizerConfig {
        max_evaluations: 30,
        grid_divisions: 2,
        grid_restarts: 1,
        polish: 1,
        threads,
        max_wall_time: 600.0,
        ..Default::default()
    }
}

fn on_simplex(w: [f64; 5]) {
    assert!((w.iter().sum::<f64>() - 1.0).abs() <= 1e-12, "{w:?}");
    assert!(w.iter().all(|&v| v >= 0.0), "{w:?}");
}

#[test]
fn result_does_not_depend_on_threads_and_respects_the_budget() {
    let never = AtomicBool::new(false);
    let obj = objective();
    // 70 evaluations: the grid (15), two parallel restarts (22 each), one polish.
    let cfg = |threads| OptimizerConfig {
        max_evaluations: 70,
        ..small(threads)
    };
    let one = optimize(&obj, &cfg(1), &never, |_| {}).unwrap();
    let two = optimize(&objective(), &cfg(2), &never, |_| {}).unwrap();
    assert_eq!(one.runs.len(), 3, "{:?}", one.runs);
    assert_eq!(one.best, two.best);
    assert_eq!(one.score, two.score);
    assert_eq!(one.runs, two.runs);
    assert_eq!(one.grid, two.grid);
    assert_eq!(one.evaluations, two.evaluations);
    assert!(one.evaluations <= 70, "{}", one.evaluations);
    assert_eq!(one.total_evaluations, obj.evaluations());
    // Never worse than the start, which is one of its own candidates.
    assert!(one.score.cost <= one.baselines.start.cost);
    assert_eq!(one.grid.map(|g| (g.divisions, g.points)), Some((2, 15)));
    on_simplex(one.best.rho.weights());
}

#[test]
fn progress_reports_a_non_increasing_best_and_ends_with_done() {
    let seen: Mutex<Vec<Progress>> = Mutex::new(Vec::new());
    let never = AtomicBool::new(false);
    let r = optimize(&objective(), &small(2), &never, |p| {
        seen.lock().unwrap().push(*p)
    })
    .unwrap();
    let seen = seen.into_inner().unwrap();
    assert!(seen.len() >= r.evaluations);
    assert!(seen.windows(2).all(|w| w[1].best_cost <= w[0].best_cost));
    let last = seen.last().unwrap();
    assert_eq!(last.phase, Phase::Done);
    assert_eq!(last.best_cost, r.score.cost);
    assert_eq!(last.evaluations, r.total_evaluations);
}

#[test]
fn cancellation_and_wall_time_stop_the_search() {
    let cancel = AtomicBool::new(true);
    let r = optimize(&objective(), &small(2), &cancel, |_| {}).unwrap();
    assert_eq!(r.termination, Termination::Cancelled);
    assert_eq!(r.evaluations, 0);
    assert_eq!(r.score, r.baselines.start);

    let never = AtomicBool::new(false);
    let cfg = OptimizerConfig {
        max_wall_time: 1e-6,
        ..small(1)
    };
    let r = optimize(&objective(), &cfg, &never, |_| {}).unwrap();
    assert_eq!(r.termination, Termination::WallTime);
    assert!(r.evaluations <= 1);

    // A cancelled job skips validation.
    let rec = golden("circle_thesis", 3.0);
    let spec = TuningSpec {
        optimizer: small(1),
        holdout_fraction: Some(0.5),
        benchmark: BenchmarkConfig {
            min_frames: 30,
            ..Default::default()
        },
        ..Default::default()
    };
    let rep = run_job(&spec, &rec, None, &cancel, |_| {}).unwrap();
    assert!(rep.validation.is_empty());
}

#[test]
fn projection_parametrisation_and_extra_coordinates() {
    let never = AtomicBool::new(false);
    let cfg = OptimizerConfig {
        parametrization: Parametrization::Projection,
        initial_step: 0.25,
        fit_alpha: true,
        fit_noise_scale: true,
        ..small(2)
    };
    let r = optimize(&objective(), &cfg, &never, |_| {}).unwrap();
    on_simplex(r.best.rho.weights());
    assert!((0.0..=50.0).contains(&r.best.alpha));
    assert!(r.best.noise_scale > 0.0);
    assert!(r.score.cost <= r.baselines.start.cost);
}

#[test]
fn holdout_split_is_reported() {
    let never = AtomicBool::new(false);
    let rec = golden("circle_thesis", 4.0);
    let spec = TuningSpec {
        optimizer: small(2),
        holdout_fraction: Some(0.5),
        benchmark: BenchmarkConfig {
            min_frames: 30,
            ..Default::default()
        },
        ..Default::default()
    };
    let rep = run_job(&spec, &rec, Some(&rec), &never, |_| {}).unwrap();
    assert_eq!(rep.validation.len(), 2);
    let v = &rep.validation[0];
    assert!(v.on.contains("rest of run"));
    assert!(v.benchmark.t_start > rep.benchmark.t_end);
    assert_eq!(
        rep.benchmark.frames + v.benchmark.frames,
        rep.validation[1].benchmark.frames
    );
    assert!(v.fitted.cost.is_finite() && v.baselines.ekf.cost.is_finite());
    // JSON round trip of the spec and the report (the HTTP API's bodies).
    let s = serde_json::to_string(&spec).unwrap();
    assert_eq!(serde_json::from_str::<TuningSpec>(&s).unwrap(), spec);
    let j = serde_json::to_string(&rep).unwrap();
    let back: crate::tuning::TuningReport = serde_json::from_str(&j).unwrap();
    let (a, b) = (back.fit.best.rho.weights(), rep.fit.best.rho.weights());
    assert!((0..5).all(|i| (a[i] - b[i]).abs() < 1e-15));
    assert_eq!(back.fit.runs.len(), rep.fit.runs.len());
    assert!((back.validation[0].fitted.cost - v.fitted.cost).abs() < 1e-15);
}

#[test]
fn bad_optimizer_settings_are_typed_errors() {
    let never = AtomicBool::new(false);
    for cfg in [
        OptimizerConfig {
            max_evaluations: 3,
            ..Default::default()
        },
        OptimizerConfig {
            max_wall_time: 0.0,
            ..Default::default()
        },
        OptimizerConfig {
            initial_step: f64::NAN,
            ..Default::default()
        },
        OptimizerConfig {
            threads: 0,
            ..Default::default()
        },
    ] {
        assert!(matches!(
            optimize(&objective(), &cfg, &never, |_| {}),
            Err(TuningError::Config(_))
        ));
    }
    let j = r#"{"max_evaluations": 100, "bogus": 1}"#;
    assert!(serde_json::from_str::<OptimizerConfig>(j).is_err());
    let j = r#"{"max_evaluations": 100, "start": [0.5, 0.5, 0.5, 0, 0]}"#;
    assert!(serde_json::from_str::<OptimizerConfig>(j).is_err());
}
