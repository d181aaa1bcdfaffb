use std::sync::atomic::AtomicBool;

use super::golden;
use crate::model::sdc::Rho;
use crate::tuning::{BenchmarkConfig, EvalError, Objective, ObjectiveConfig, TuningError};

fn objective(heading_weight: f64) -> Objective {
    let r = golden("circle_default", 3.0);
    let cfg = ObjectiveConfig {
        heading_weight,
        ..Default::default()
    };
    Objective::new(&r.run, &r.camera, &BenchmarkConfig::default(), &cfg).unwrap()
}

#[test]
fn objective_is_deterministic_and_counts_evaluations() {
    let obj = objective(0.0);
    let rho = Rho::new([0.1, 0.3, 0.2, 0.15, 0.25]).unwrap();
    let a = obj.evaluate(&obj.sdc_with(rho), None).unwrap();
    let b = obj.evaluate(&obj.sdc_with(rho), None).unwrap();
    assert_eq!(a.cost.to_bits(), b.cost.to_bits());
    assert_eq!(a, b);
    assert_eq!(obj.evaluations(), 2);
    assert_eq!(a.frames, obj.benchmark().len());
    assert_eq!(a.refused, 0);
    // J is position RMS in widths; the SDC tracks the camera within a fraction of a width.
    let w = crate::data::UltrasoundRun::clone(&golden("circle_default", 1.0).run)
        .header
        .params()
        .width;
    assert_eq!(a.cost, a.position_rms / w);
    assert!(a.cost > 0.0 && a.cost < 0.2, "{a:?}");
    // Different weights give a different J.
    assert_ne!(obj.cost(Rho::TABLE6).unwrap(), a.cost);
}

#[test]
fn heading_term_is_weighted_by_half_length_over_width() {
    let obj = objective(0.5);
    let s = obj.evaluate(&obj.sdc_with(Rho::UNIFORM), None).unwrap();
    let p = golden("circle_default", 1.0).run.header.params();
    let expect = s.position_rms / p.width + 0.5 * p.length / (2.0 * p.width) * s.heading_rms;
    assert!((s.cost - expect).abs() <= 1e-15 * expect);
    assert!(s.heading_rms > 0.0);
}

#[test]
fn ekf_is_scored_on_the_same_objective() {
    let obj = objective(0.0);
    let e = obj.evaluate(&obj.ekf(), None).unwrap();
    assert!(e.cost.is_finite() && e.cost > 0.0);
    assert_eq!(e.frames, obj.benchmark().len());
}

#[test]
fn cancel_flag_aborts_a_run() {
    let obj = objective(0.0);
    let cancel = AtomicBool::new(true);
    assert_eq!(
        obj.evaluate(&obj.sdc_with(Rho::UNIFORM), Some(&cancel)),
        Err(EvalError::Cancelled)
    );
    assert_eq!(obj.evaluations(), 0);
}

#[test]
fn bad_objective_settings_are_typed_errors() {
    let r = golden("circle_default", 4.0);
    let cfg = ObjectiveConfig {
        heading_weight: -1.0,
        ..Default::default()
    };
    let e = Objective::new(&r.run, &r.camera, &BenchmarkConfig::default(), &cfg).unwrap_err();
    assert!(matches!(e, TuningError::Config(_)));
    let sdc = crate::estimate::SdcConfig {
        eps_phi: 0.0,
        ..Default::default()
    };
    let cfg = ObjectiveConfig {
        sdc: Some(sdc),
        ..Default::default()
    };
    let e = Objective::new(&r.run, &r.camera, &BenchmarkConfig::default(), &cfg).unwrap_err();
    assert!(matches!(e, TuningError::Estimator(_)), "{e:?}");
    // Camera that misses the run: a benchmark error, not a panic.
    let mut cam = r.camera.clone();
    for c in &mut cam {
        c.t += 100.0;
    }
    let e = Objective::new(
        &r.run,
        &cam,
        &BenchmarkConfig::default(),
        &ObjectiveConfig::default(),
    )
    .unwrap_err();
    assert!(matches!(e, TuningError::Benchmark(_)), "{e:?}");
}
