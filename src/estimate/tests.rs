//! Behavioural tests of both estimators on simulated data.

use super::*;
use crate::model::{Preset, SwimmerParams};
use crate::sim::OpenLoop;

fn configs() -> [EstimatorConfig; 2] {
    [
        EstimatorConfig::Ekf(EkfConfig::default()),
        EstimatorConfig::Sdc(SdcConfig::default()),
    ]
}

fn circle(seed: u64) -> crate::data::UltrasoundRun {
    let mut sim = OpenLoop::circle(SwimmerParams::preset(Preset::Default), seed);
    sim.duration = 6.0;
    sim.run().0
}

fn build(cfg: &EstimatorConfig, run: &crate::data::UltrasoundRun) -> AnyEstimator {
    let init = crate::eval::initial_from_run(run, 0.1);
    cfg.build(&run.header.params(), &init).unwrap()
}

/// One frame as two readings at its time, x then y.
fn step_axes(
    est: &mut AnyEstimator,
    t: f64,
    u: AppliedInput,
    x: f64,
    y: f64,
) -> (Estimate, Estimate) {
    let axis = |x, y| Measurement {
        x,
        y,
        ..Default::default()
    };
    let first = est.step(t, u, &axis(Some(x), None)).unwrap();
    let second = est.step(t, u, &axis(None, Some(y))).unwrap();
    (first, second)
}

fn input(f: &crate::data::UltrasoundFrame) -> AppliedInput {
    AppliedInput {
        force: f.force,
        torque: f.torque,
    }
}

#[test]
fn bad_input_is_refused_and_changes_nothing() {
    let run = circle(1);
    for cfg in configs() {
        let mut est = build(&cfg, &run);
        for f in &run.frames[..30] {
            est.step(
                f.t,
                input(f),
                &Measurement::position(f.x.unwrap(), f.y.unwrap()),
            )
            .unwrap();
        }
        let before = est.latest();
        let t = before.t;
        let u = input(&run.frames[30]);
        let cases: [(f64, Measurement, AppliedInput); 6] = [
            (t, Measurement::position(1e-3, 1e-3), u),
            (t - 0.1, Measurement::position(1e-3, 1e-3), u),
            (f64::NAN, Measurement::position(1e-3, 1e-3), u),
            (t + 0.03, Measurement::position(f64::NAN, 1e-3), u),
            (
                t + 0.03,
                Measurement::position(1e-3, 1e-3),
                AppliedInput {
                    force: f64::INFINITY,
                    torque: 0.0,
                },
            ),
            (t + 100.0, Measurement::position(1e-3, 1e-3), u),
        ];
        for (t2, z, u2) in cases {
            assert!(
                est.step(t2, u2, &z).is_err(),
                "{:?} accepted t = {t2}",
                cfg.kind()
            );
            assert_eq!(
                est.latest(),
                before,
                "{:?}: state changed after a refused step",
                cfg.kind()
            );
        }
        // And it keeps working afterwards.
        let f = &run.frames[30];
        assert!(
            est.step(f.t, u, &Measurement::position(f.x.unwrap(), f.y.unwrap()))
                .is_ok()
        );
    }
}

#[test]
fn asynchronous_axes_at_one_timestamp_are_fused_in_order() {
    let run = circle(2);
    for cfg in configs() {
        let mut split = build(&cfg, &run);
        let mut joint = build(&cfg, &run);
        let mut u = input(&run.frames[0]);
        for f in &run.frames[..90] {
            let (x, y) = (f.x.unwrap(), f.y.unwrap());
            let a = joint.step(f.t, u, &Measurement::position(x, y)).unwrap();
            let (_, b) = step_axes(&mut split, f.t, u, x, y);
            assert_eq!(b.gain, GainMethod::UpdateOnly);
            // Sequential scalar updates: splitting the frame gives the same posterior.
            assert!((a.state - b.state).abs().max() < 1e-12, "{:?}", cfg.kind());
            // The same axis twice at one time is a repeated timestamp.
            assert!(matches!(
                split.step(
                    f.t,
                    u,
                    &Measurement {
                        y: Some(y),
                        ..Default::default()
                    }
                ),
                Err(EstimateError::TimeNotIncreasing { .. })
            ));
            u = input(f);
        }
    }
}

#[test]
fn gate_rejects_a_ten_sigma_outlier_and_reacquires_after_a_streak() {
    let run = circle(3);
    for cfg in configs() {
        let mut est = build(&cfg, &run);
        let mut u = input(&run.frames[0]);
        for (k, f) in run.frames.iter().enumerate().take(150) {
            let mut x = f.x.unwrap();
            if k == 60 {
                x += 10.0 * 5e-5;
            }
            // From frame 100 on the x tracker jumps by 2 mm for good: re-acquire.
            if k >= 100 {
                x += 2e-3;
            }
            let e = est
                .step(f.t, u, &Measurement::position(x, f.y.unwrap()))
                .unwrap();
            if k == 60 {
                assert_eq!(e.channels[0], ChannelOutcome::Gated, "{:?}", cfg.kind());
                assert_eq!(e.channels[1], ChannelOutcome::Accepted);
            }
            if k == 110 {
                assert_eq!(
                    e.channels[0],
                    ChannelOutcome::Reacquired,
                    "{:?}",
                    cfg.kind()
                );
            }
            if k > 120 {
                assert_eq!(
                    e.channels[0],
                    ChannelOutcome::Accepted,
                    "{:?} at {k}",
                    cfg.kind()
                );
                assert!((e.state[0] - f.truth.unwrap().x - 2e-3).abs() < 2e-4);
            }
            u = input(f);
        }
    }
}

#[test]
fn heading_is_recovered_from_a_wrong_prior_by_the_ekf() {
    let run = circle(4);
    let init = InitialState {
        phi: run.frames[0].truth.unwrap().phi + 0.8,
        sigma_phi: 1.0,
        ..crate::eval::initial_from_run(&run, 1.0)
    };
    let mut est = EstimatorConfig::Ekf(EkfConfig::default())
        .build(&run.header.params(), &init)
        .unwrap();
    let rep = crate::eval::run_estimator(&run, &mut est);
    let last = rep.estimates.last().unwrap();
    let truth = run.frames.last().unwrap().truth.unwrap();
    assert!(
        wrap_angle(last.state[4] - truth.phi).abs() < 0.05,
        "heading error {}",
        last.state[4] - truth.phi
    );
    assert!(last.heading_observable);
}

#[test]
fn heading_is_flagged_unobservable_and_stops_being_learned_while_coasting() {
    let mut sim = OpenLoop::circle(SwimmerParams::preset(Preset::Default), 5);
    sim.duration = 8.0;
    sim.inputs = crate::sim::InputSchedule {
        segments: vec![
            crate::sim::InputSegment {
                t: 0.0,
                force: 3.433e-9,
                torque: 9.44e-13,
            },
            crate::sim::InputSegment {
                t: 4.0,
                force: 0.0,
                torque: 0.0,
            },
        ],
    };
    let run = sim.run().0;
    // The 6-state filters: with calibration the gains' correlations with the measured
    // positions legitimately keep refining φ a little after the stop (−17 % over 4 s here).
    for cfg in configs().map(|c| c.without_calibration()) {
        let rep = crate::eval::run_estimator(&run, &mut build(&cfg, &run));
        let at = |t: f64| {
            rep.estimates
                .iter()
                .find(|e| (e.t - t).abs() < 1e-6)
                .unwrap()
        };
        assert!(at(3.9).heading_observable, "{:?}", cfg.kind());
        assert!(!at(6.0).heading_observable, "{:?}", cfg.kind());
        // Powered: σφ falls fast. Stopped and unpowered: only the residual correlation with
        // the measured positions remains, so σφ stays nearly flat.
        let (s1, s39, s5, s79) = (
            at(1.0).std()[4],
            at(3.9).std()[4],
            at(5.0).std()[4],
            at(7.9).std()[4],
        );
        assert!(
            s39 < 0.8 * s1,
            "{:?}: σφ {s1} → {s39} while observable",
            cfg.kind()
        );
        assert!(
            s79 > 0.85 * s5,
            "{:?}: σφ {s5} → {s79} while unobservable",
            cfg.kind()
        );
        let speed = |e: &Estimate| e.state[1].hypot(e.state[3]);
        assert!(
            speed(at(7.9)) < 1e-6,
            "{:?}: estimated speed {} after stopping",
            cfg.kind(),
            speed(at(7.9))
        );
    }
}

#[test]
fn sdre_mode_solves_the_care_each_frame_and_falls_back_when_undetectable() {
    let run = circle(6);
    // The thesis's gain: its A1 leaves φ undetectable, which is what the fallback is for.
    let mut cfg = SdcConfig {
        mode: SdcMode::Care,
        gain: SdcGain::Sdc,
        ..SdcConfig::default()
    };
    let rep = crate::eval::run_estimator(&run, &mut build(&EstimatorConfig::Sdc(cfg), &run));
    assert!(rep.refused.is_empty());
    let solved = rep
        .estimates
        .iter()
        .filter(|e| e.gain == GainMethod::SdcCare)
        .count();
    let warm = rep
        .estimates
        .iter()
        .filter(|e| e.care.is_some_and(|c| c.warm))
        .count();
    assert!(
        solved > rep.estimates.len() * 9 / 10,
        "CARE solved on {solved} of {} frames",
        rep.estimates.len()
    );
    assert!(warm > solved / 2, "warm starts {warm} of {solved}");
    for e in rep.estimates.iter().filter_map(|e| e.care) {
        assert!(e.residual < 1e-9);
    }
    let acc = crate::eval::accuracy(&run, &rep.estimates, 1.0, &run.header.params()).unwrap();
    let raw = crate::eval::raw_accuracy(&run, 1.0, &run.header.params()).unwrap();
    assert!(
        acc.position_rmse < raw.position_rmse,
        "SDRE mode {} vs raw {}",
        acc.position_rmse,
        raw.position_rmse
    );
    // ρ1 = 1 (A1 alone) leaves heading undetectable: no stabilising CARE solution with α > 0,
    // so every predicted frame falls back to propagation and says so (model.md §2.3).
    cfg.rho = crate::model::sdc::Rho::new([1.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
    cfg.alpha = 0.5;
    let rep = crate::eval::run_estimator(&run, &mut build(&EstimatorConfig::Sdc(cfg), &run));
    assert!(rep.refused.is_empty());
    assert!(
        rep.estimates[1..]
            .iter()
            .all(|e| e.gain == GainMethod::SdcCareFallback)
    );
    assert!(
        rep.estimates
            .iter()
            .all(|e| e.state.iter().all(|v| v.is_finite()))
    );
}

/// A circle whose real thrust is 0.7× the reported one (6 s).
fn weak_thrust_circle() -> crate::data::UltrasoundRun {
    let mut sim = OpenLoop::circle(SwimmerParams::preset(Preset::Default), 3);
    sim.duration = 6.0;
    sim.mismatch.thrust = 0.7;
    sim.run().0
}

#[test]
fn innovation_bias_fading_needs_biased_innovations_and_keeps_its_caps() {
    let exact = circle(4);
    let weak = weak_thrust_circle();
    let faded = |cfg: &EstimatorConfig, run: &crate::data::UltrasoundRun| {
        let mut est = build(cfg, run);
        let mut out = Vec::new();
        for f in &run.frames {
            let e = est
                .step(
                    f.t,
                    input(f),
                    &Measurement::position(f.x.unwrap(), f.y.unwrap()),
                )
                .unwrap();
            assert!(e.state.iter().all(|v| v.is_finite()));
            assert!(e.fading >= 1.0);
            out.push(e);
        }
        out
    };
    for cfg in configs() {
        let kind = cfg.kind();
        let nocal = cfg.without_calibration();
        // The model exact: a consistent filter's innovations never pass 3σ of their mean.
        assert!(
            faded(&nocal, &exact).iter().all(|e| e.fading == 1.0),
            "{kind:?}"
        );
        // 30 % less thrust than reported and nothing calibrated: the innovations keep one sign.
        let weak_runs = faded(&nocal, &weak);
        assert!(
            weak_runs.iter().filter(|e| e.fading > 1.0).count() > 30,
            "{kind:?}"
        );
        // Off, it never fades.
        let mut off = nocal.clone();
        match &mut off {
            EstimatorConfig::Ekf(c) => c.filter.adaptive.fading = 0.0,
            EstimatorConfig::Sdc(c) => c.filter.adaptive.fading = 0.0,
            EstimatorConfig::Ukf(c) => c.filter.adaptive.fading = 0.0,
        }
        assert!(
            faded(&off, &weak).iter().all(|e| e.fading == 1.0),
            "{kind:?}"
        );
        // A calibrated thrust gain with a tight, wrong prior: the fading would widen it, but
        // never past its prior σ (plus one prediction's random walk, 1e-3²/30 per frame, at
        // most 100× under the adaptive noise). The reply shows the filter's own σ with the
        // averaging over the configured gains off (that average's σ includes the two models'
        // disagreement).
        let mut tight = cfg.clone();
        let tighten = |c: &mut crate::estimate::CalibrationConfig| {
            c.thrust.prior_sigma = 0.02;
            c.nominal_prior = 0.0;
        };
        match &mut tight {
            EstimatorConfig::Ekf(c) => tighten(&mut c.calibration),
            EstimatorConfig::Sdc(c) => tighten(&mut c.calibration),
            EstimatorConfig::Ukf(c) => tighten(&mut c.calibration),
        }
        let runs = faded(&tight, &weak);
        assert!(runs.iter().any(|e| e.fading > 1.0), "{kind:?}");
        for e in &runs {
            let sigma = e.calibration.unwrap().get(Gain::Thrust).unwrap().sigma;
            let bound = (0.02f64.powi(2) + 100.0 * 1e-6 / 30.0).sqrt();
            assert!(sigma <= bound, "{kind:?}: thrust σ {sigma}");
        }
    }
}

#[test]
fn a_frame_split_into_its_axes_fades_as_the_whole_frame() {
    let run = weak_thrust_circle();
    for cfg in configs() {
        // The covariance matching's mean ν²/s is updated per reading, so a split frame weighs
        // its channels differently there; its threshold at the maximum keeps it out of this.
        let mut cfg = cfg.without_calibration();
        match &mut cfg {
            EstimatorConfig::Ekf(c) => c.filter.adaptive.threshold = 25.0,
            EstimatorConfig::Sdc(c) => c.filter.adaptive.threshold = 25.0,
            EstimatorConfig::Ukf(c) => c.filter.adaptive.threshold = 25.0,
        }
        let mut split = build(&cfg, &run);
        let mut joint = build(&cfg, &run);
        let mut faded = 0;
        for f in &run.frames {
            let (x, y) = (f.x.unwrap(), f.y.unwrap());
            let a = joint
                .step(f.t, input(f), &Measurement::position(x, y))
                .unwrap();
            let (first, b) = step_axes(&mut split, f.t, input(f), x, y);
            assert_eq!(first.fading, a.fading, "{:?}", cfg.kind());
            assert_eq!(b.fading, 1.0);
            assert!((a.state - b.state).abs().max() < 1e-9 * a.state.abs().max());
            faded += usize::from(a.fading > 1.0);
        }
        assert!(faded > 30, "{:?}: {faded} frames faded", cfg.kind());
    }
}
