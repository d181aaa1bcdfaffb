//! Per-step cost of the estimators (criterion). `cargo bench --bench core`.
//!
//! Each iteration is one full step (validation, prediction, covariance propagation, two
//! sequential position updates, commit) on the golden default run's frames, cycling
//! through them so that the linearisation point changes as it does live.

use criterion::{Criterion, criterion_group, criterion_main};
use microswim::data::UltrasoundRun;
use microswim::estimate::{
    AppliedInput, Estimator, EstimatorConfig, Measurement, SdcConfig, SdcMode,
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
    let care = EstimatorConfig::Sdc(SdcConfig {
        mode: SdcMode::Care,
        ..sdc_cfg
    });
    for (name, cfg) in [
        ("ekf_step", ekf),
        ("sdc_step", sdc),
        ("sdc_care_step", care),
    ] {
        // Warm the estimator up on the first 300 frames, then cycle through the rest.
        let base = {
            let mut e = cfg.build(&params, &init).unwrap();
            let _ = eval::replay(
                &UltrasoundRun {
                    header: run.header.clone(),
                    frames: run.frames[..300].to_vec(),
                },
                &mut e,
            );
            e
        };
        let frames = &run.frames[300..];
        let mut est = base.clone();
        let mut k = 0usize;
        c.bench_function(name, |b| {
            b.iter(|| {
                if k == frames.len() {
                    // Back to frame 300 (a memcpy once every 600 steps).
                    k = 0;
                    est = base.clone();
                }
                let f = &frames[k];
                let prev = if k == 0 {
                    &run.frames[299]
                } else {
                    &frames[k - 1]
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
    targets = bench_steps, bench_parts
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
}
