//! Per-step cost of the estimators (criterion). `cargo bench --bench core`.
//!
//! Each iteration is one full step (validation, prediction, covariance propagation, two
//! sequential position updates, commit) on the golden default run's frames, cycling
//! through them so that the linearisation point changes as it does live.

use criterion::{Criterion, criterion_group, criterion_main};
use microswim::data::UltrasoundRun;
use microswim::estimate::{
    AppliedInput, CalibrationConfig, EkfConfig, Estimator, EstimatorConfig, HeadingBankConfig,
    InitialState, Measurement, SdcConfig, SdcGain, SdcMode, UkfConfig,
};
use microswim::eval;

fn load() -> UltrasoundRun {
    let path = microswim::data::golden_dir().join("circle_default.ultrasound.csv");
    UltrasoundRun::parse(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn bench_steps(c: &mut Criterion) {
    let run = load();
    let (params, [ekf, sdc], init) = eval::default_setup(&run);
    let EstimatorConfig::Sdc(sdc_cfg) = sdc.clone() else {
        unreachable!()
    };
    // The thesis's estimator (its gain, no calibration): what `sdc_step` measured before the
    // hybrid gain and calibration became the defaults.
    let thesis = SdcConfig {
        gain: SdcGain::Sdc,
        calibration: CalibrationConfig::OFF,
        ..sdc_cfg
    };
    let care = EstimatorConfig::Sdc(SdcConfig {
        mode: SdcMode::Care,
        ..thesis
    });
    let ukf = EstimatorConfig::Ukf(UkfConfig {
        filter: *ekf.filter(),
        ..UkfConfig::default()
    });
    // A bank of 8 EKFs that never collapses (the collapse needs 1 − 1e-9 of the weight,
    // more than the floor of the 7 others leaves): the cost until a real bank collapses.
    let bank = match ekf.clone() {
        EstimatorConfig::Ekf(c) => EstimatorConfig::Ekf(EkfConfig {
            heading_bank: HeadingBankConfig {
                hypotheses: 8,
                collapse_weight: 1.0 - 1e-9,
            },
            ..c
        }),
        other => other,
    };
    let bank_init = InitialState {
        sigma_phi: std::f64::consts::PI,
        ..init
    };
    // (name, configuration, prior, warm-up frames, frames per cycle).
    // The calibrated EKF without the reply's averaging over the configured gains: on this
    // exact-model run the default computes all four models every frame (its worst case).
    let unaveraged = match ekf.clone() {
        EstimatorConfig::Ekf(mut c) => {
            c.calibration.nominal_prior = 0.0;
            EstimatorConfig::Ekf(c)
        }
        other => other,
    };
    // The step benches measure one filter step: the moving-horizon refinement (every 30
    // frames, on by default) is off there, and measured amortised per frame in `*_refined_step`.
    let refined = [
        ("ekf_refined_step", ekf.clone()),
        (
            "ukf_refined_step",
            EstimatorConfig::Ukf(UkfConfig {
                filter: *ekf.filter(),
                ..UkfConfig::default()
            }),
        ),
    ];
    let off = microswim::estimate::calibration::RefinementConfig::OFF;
    let (ekf, sdc, ukf, unaveraged, bank) = (
        ekf.with_refinement(off),
        sdc.with_refinement(off),
        ukf.with_refinement(off),
        unaveraged.with_refinement(off),
        bank.with_refinement(off),
    );
    let care = care.with_refinement(off);
    let thesis_cfg = EstimatorConfig::Sdc(thesis);
    let cases = [
        ("ekf_step", ekf.clone(), init, 300, usize::MAX),
        (refined[0].0, refined[0].1.clone(), init, 300, usize::MAX),
        (refined[1].0, refined[1].1.clone(), init, 300, usize::MAX),
        ("ekf_unaveraged_step", unaveraged, init, 300, usize::MAX),
        (
            "ekf_nocal_step",
            ekf.without_calibration(),
            init,
            300,
            usize::MAX,
        ),
        ("sdc_step", sdc.clone(), init, 300, usize::MAX),
        (
            "sdc_nocal_step",
            sdc.without_calibration(),
            init,
            300,
            usize::MAX,
        ),
        ("sdc_thesis_step", thesis_cfg, init, 300, usize::MAX),
        ("sdc_care_step", care, init, 300, usize::MAX),
        ("ukf_step", ukf, init, 300, usize::MAX),
        // The bank's first second (it may not collapse before 30 frames; given time all
        // eight hypotheses converge and it collapses even at this weight).
        ("bank8_ekf_step", bank, bank_init, 0, 29),
        // One member of that bank alone over the same frames (its prior: the true heading
        // with the member's σ_φ = π/8): what "8× one filter" is measured against.
        (
            "bank_member_ekf_step",
            ekf.clone(),
            InitialState {
                sigma_phi: std::f64::consts::PI / 8.0,
                ..init
            },
            0,
            29,
        ),
    ];
    for (name, cfg, init, warm, cycle) in cases {
        // Warm the estimator up on the first `warm` frames, then cycle through the next
        // `cycle` (or all the rest) from that state.
        let base = {
            let mut e = cfg.build(&params, &init).unwrap();
            if warm > 0 {
                let _ = eval::run_estimator(
                    &UltrasoundRun {
                        header: run.header.clone(),
                        frames: run.frames[..warm].to_vec(),
                    },
                    &mut e,
                );
            }
            e
        };
        let frames = &run.frames[warm..(warm.saturating_add(cycle)).min(run.frames.len())];
        let mut est = base.clone();
        let mut k = 0usize;
        c.bench_function(name, |b| {
            b.iter(|| {
                if k == frames.len() {
                    // Back to the cycle's start (a copy once per cycle).
                    k = 0;
                    est = base.clone();
                }
                let f = &frames[k];
                let prev = match (k, warm) {
                    (0, 0) => &frames[0],
                    (0, w) => &run.frames[w - 1],
                    _ => &frames[k - 1],
                };
                k += 1;
                let z = Measurement {
                    x: f.x,
                    y: f.y,
                    vx: None,
                    vy: None,
                };
                let u = AppliedInput {
                    force: prev.force,
                    torque: prev.torque,
                };
                std::hint::black_box(est.step(f.t, u, &z).unwrap())
            })
        });
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(60).measurement_time(std::time::Duration::from_secs(3)).warm_up_time(std::time::Duration::from_secs(1));
    targets = bench_steps, bench_parts, bench_nominal_average
}
criterion_main!(benches);

fn bench_parts(c: &mut Criterion) {
    use microswim::estimate::process::{ProcessNoise, discretize};
    use microswim::model::{
        GeneralizedForce, State, SwimmerParams, integrate::propagate, jacobian,
    };
    let p = SwimmerParams::default_preset().to_plant();
    let q = State::new(3.6, 0.4, 1.7, 0.2, 0.8, 0.25);
    let u = GeneralizedForce::new(3.433, 0.944);
    let noise = ProcessNoise {
        diag: [1e-6, 0.3, 1e-6, 0.3, 1e-6, 2.0],
    };
    c.bench_function("part_propagate_1_frame", |b| {
        b.iter(|| propagate(&p, std::hint::black_box(&q), u, 1.0 / 30.0, 1.0 / 600.0))
    });
    let a = jacobian(&p, &q, u);
    c.bench_function("part_jacobian", |b| {
        b.iter(|| jacobian(&p, std::hint::black_box(&q), u))
    });
    c.bench_function("part_discretize", |b| {
        b.iter(|| discretize(std::hint::black_box(&a), &noise, 1.0 / 30.0))
    });
    c.bench_function("part_expm6", |b| {
        b.iter(|| (std::hint::black_box(a) * (1.0 / 30.0)).exp())
    });
    // What the Rosenbrock step and the calibration sensitivities use instead (e^X and φ1(X)).
    c.bench_function("part_exp_and_phi1", |b| {
        b.iter(|| microswim::model::expm::exp_and_phi1(&(std::hint::black_box(a) * (1.0 / 30.0))))
    });
}

/// The reply's averaging over the configured gains alone, for the default two gains and for
/// all four, at a posterior whose every model keeps a weight (the averaging's worst case).
fn bench_nominal_average(c: &mut Criterion) {
    use microswim::estimate::calibration::{AugCov, LogGains};
    use microswim::model::State;
    for (name, four) in [
        ("part_nominal_average_2", false),
        ("part_nominal_average_4", true),
    ] {
        let mut cal = CalibrationConfig::default();
        if four {
            cal.drag.enabled = true;
            cal.friction.enabled = true;
        }
        // An SPD posterior: a fixed, well-conditioned lower-triangular factor, gains σ ≈ 2 %
        // correlated with the kinematic states, and log-gains 1 σ off their configured zeros.
        let l = AugCov::from_fn(|r, c| {
            if c > r {
                0.0
            } else if c == r {
                if r < 6 { 0.05 } else { 0.02 }
            } else {
                0.004 * (((r * 7 + c * 3) % 5) as f64 - 2.0)
            }
        });
        let p = l * l.transpose();
        let q = State::new(3.6, 0.4, 1.7, 0.2, 0.8, 0.25);
        let theta = LogGains::from_fn(|i, _| 0.02 * (1.0 - 0.5 * i as f64));
        assert!(cal.nominal_average(&q, &theta, &p).is_some());
        c.bench_function(name, |b| {
            b.iter(|| cal.nominal_average(std::hint::black_box(&q), &theta, &p))
        });
    }
}
