use super::{synthetic_camera, synthetic_run};
use crate::estimate::wrap_angle;
use crate::sim::rng::Rng;
use crate::tuning::{Benchmark, BenchmarkConfig, BenchmarkError, LagMode};

fn line(t: f64) -> (f64, f64) {
    (1e-3 + 2e-4 * t, 2e-3 - 1e-4 * t)
}

#[test]
fn interpolation_is_exact_on_linear_data() {
    // Ultrasound frames fall between camera samples (offset 7 ms); the heading crosses ±π
    // repeatedly in its wrapped form, so only unwrapped interpolation is linear.
    let run = synthetic_run(300, 0.007, line);
    let cam = synthetic_camera(620, 0.0, |t| {
        let (x, y) = line(t);
        (x, y, wrap_angle(3.0 + 0.9 * t))
    });
    let b = Benchmark::new(&run, &cam, &BenchmarkConfig::default()).unwrap();
    assert_eq!(b.applied_lag, 0.0);
    assert_eq!(b.samples[0].t, run.frames[b.samples[0].frame].t);
    assert!(b.samples[0].t >= 1.007 - 1e-12);
    assert_eq!(
        b.len(),
        run.frames.iter().filter(|f| f.t >= 1.007 - 1e-12).count()
    );
    for s in &b.samples {
        let (x, y) = line(s.t);
        assert!((s.x - x).abs() < 1e-17, "{} {}", s.x, x);
        assert!((s.y - y).abs() < 1e-17);
        assert!(
            (s.phi - (3.0 + 0.9 * s.t)).abs() < 1e-12,
            "{} at {}",
            s.phi,
            s.t
        );
    }
}

/// A 2 mm circle at 0.5 mm/s; the camera is late by `lag` (its sample stamped t shows the
/// swimmer at t − lag); ultrasound noise σ.
fn circle_case(
    lag: f64,
    sigma: f64,
) -> (crate::data::UltrasoundRun, Vec<crate::data::CameraSample>) {
    let p = |t: f64| {
        let w = 0.25;
        (3.6e-3 + 2e-3 * (w * t).cos(), 1.6e-3 + 2e-3 * (w * t).sin())
    };
    let mut rng = Rng::new(7);
    let mut run = synthetic_run(901, 0.0, p);
    for f in &mut run.frames {
        f.x = f.x.map(|v| v + sigma * rng.normal());
        f.y = f.y.map(|v| v + sigma * rng.normal());
    }
    let cam = synthetic_camera(1801, 0.0, |t| {
        let (x, y) = p(t - lag);
        (x, y, 0.25 * (t - lag))
    });
    (run, cam)
}

#[test]
fn lag_estimate_recovers_a_known_shift() {
    let lag = 0.037;
    let (run, cam) = circle_case(lag, 0.0);
    let b = Benchmark::new(&run, &cam, &BenchmarkConfig::default()).unwrap();
    let est = b.lag_estimate.unwrap();
    assert!((est.lag - lag).abs() < 1e-4, "{est:?}");
    assert!(est.residual_rms < 1e-8 && !est.at_limit, "{est:?}");
    assert_eq!(
        b.applied_lag, 0.0,
        "off by default: estimated, reported, not applied"
    );

    // Noisy ultrasound (50 µm): within 3 standard errors, and the SE is a few ms.
    let (run, cam) = circle_case(lag, 5e-5);
    let cfg = BenchmarkConfig {
        lag: LagMode::Estimate,
        ..Default::default()
    };
    let b = Benchmark::new(&run, &cam, &cfg).unwrap();
    let est = b.lag_estimate.unwrap();
    assert!((est.lag - lag).abs() < 3.0 * est.std_error, "{est:?}");
    assert!(est.std_error > 5e-4 && est.std_error < 1e-2, "{est:?}");
    assert!((est.residual_rms / 5e-5 - 1.0).abs() < 0.1, "{est:?}");
    assert_eq!(b.applied_lag, est.lag);
    // Applied: the benchmark now lines up with the true positions.
    let s = b.samples[100];
    let x = 3.6e-3 + 2e-3 * (0.25 * s.t).cos();
    assert!((s.x - x).abs() < 0.5e-3 * 3.0 * est.std_error + 1e-9);

    // A known lag can be applied as is.
    let cfg = BenchmarkConfig {
        lag: LagMode::Fixed { lag },
        ..Default::default()
    };
    let b = Benchmark::new(&run, &cam, &cfg).unwrap();
    assert_eq!(b.applied_lag, lag);
    let s = b.samples[100];
    assert!((s.x - (3.6e-3 + 2e-3 * (0.25 * s.t).cos())).abs() < 1e-8);
}

#[test]
fn mismatched_time_ranges_are_rejected() {
    let run = synthetic_run(900, 0.0, line);
    let cfg = BenchmarkConfig::default();
    // Camera covers only the last 10 s of 30.
    let late = synthetic_camera(601, 20.0, |t| (line(t).0, line(t).1, 0.0));
    let e = Benchmark::new(&run, &late, &cfg).unwrap_err();
    assert!(
        matches!(e, BenchmarkError::InsufficientOverlap { covered, required, .. }
            if (covered - 9.967).abs() < 0.01 && (required - 14.483).abs() < 0.01),
        "{e:?}"
    );
    // No overlap at all.
    let after = synthetic_camera(601, 40.0, |t| (line(t).0, line(t).1, 0.0));
    let e = Benchmark::new(&run, &after, &cfg).unwrap_err();
    assert!(matches!(e, BenchmarkError::InsufficientOverlap { covered, .. } if covered == 0.0));
    // The message names both spans.
    assert!(e.to_string().contains("camera [40.000, 50.000] s"), "{e}");
}

#[test]
fn too_few_frames_are_rejected() {
    // 2 s of ultrasound: 1 s transient leaves 30 frames (< 60).
    let run = synthetic_run(60, 0.0, line);
    let cam = synthetic_camera(200, 0.0, |t| (line(t).0, line(t).1, 0.0));
    let e = Benchmark::new(&run, &cam, &BenchmarkConfig::default()).unwrap_err();
    assert_eq!(
        e,
        BenchmarkError::TooFewFrames {
            scored: 30,
            required: 60
        }
    );
    // Accepted with a lower minimum.
    let cfg = BenchmarkConfig {
        min_frames: 30,
        ..Default::default()
    };
    assert_eq!(Benchmark::new(&run, &cam, &cfg).unwrap().len(), 30);
}

#[test]
fn non_finite_values_are_rejected() {
    let run = synthetic_run(300, 0.0, line);
    let mut cam = synthetic_camera(600, 0.0, |t| (line(t).0, line(t).1, 0.0));
    cam[17].x = f64::NAN;
    let e = Benchmark::new(&run, &cam, &BenchmarkConfig::default()).unwrap_err();
    assert_eq!(
        e,
        BenchmarkError::NonFinite {
            source_name: "camera",
            index: 17,
            field: "x"
        }
    );
    cam[17].x = 1e-3;
    cam[40].phi = f64::INFINITY;
    let e = Benchmark::new(&run, &cam, &BenchmarkConfig::default()).unwrap_err();
    assert!(matches!(
        e,
        BenchmarkError::NonFinite {
            index: 40,
            field: "phi",
            ..
        }
    ));
    cam[40].phi = 0.0;
    let mut bad = run.clone();
    bad.frames[5].y = Some(f64::NAN);
    let e = Benchmark::new(&bad, &cam, &BenchmarkConfig::default()).unwrap_err();
    assert!(matches!(
        e,
        BenchmarkError::NonFinite {
            source_name: "ultrasound",
            index: 5,
            field: "y"
        }
    ));
    let mut back = cam.clone();
    back[9].t = back[8].t;
    let e = Benchmark::new(&run, &back, &BenchmarkConfig::default()).unwrap_err();
    assert!(matches!(
        e,
        BenchmarkError::TimeNotIncreasing {
            source_name: "camera",
            index: 9
        }
    ));
    let cfg = BenchmarkConfig {
        transient: f64::NAN,
        ..Default::default()
    };
    assert!(matches!(
        Benchmark::new(&run, &cam, &cfg),
        Err(BenchmarkError::Config(_))
    ));
}

#[test]
fn split_keeps_both_parts_in_time_order() {
    let run = synthetic_run(900, 0.0, line);
    let cam = synthetic_camera(1800, 0.0, |t| (line(t).0, line(t).1, 0.0));
    let b = Benchmark::new(&run, &cam, &BenchmarkConfig::default()).unwrap();
    let (a, r) = b.split(0.5, 60).unwrap();
    assert_eq!(a.len() + r.len(), b.len());
    assert!(a.samples.last().unwrap().t < r.samples[0].t);
    assert!((a.len() as i64 - r.len() as i64).abs() <= 1);
    assert!(matches!(
        b.split(0.99, 60),
        Err(BenchmarkError::TooFewFrames { .. })
    ));
    assert!(matches!(b.split(1.0, 60), Err(BenchmarkError::Config(_))));
}
