//! Cost of one ρ-fit objective evaluation: one full SDC run over a golden recording
//! (901 frames, 871 scored) plus the scoring. `cargo bench --bench objective`.
//!
//! Prints the median of 40 timed evaluations per run (and the EKF's, for comparison)
//! before criterion's own estimate.

use std::time::Instant;

use criterion::{Criterion, criterion_group, criterion_main};
use microswim::model::sdc::Rho;
use microswim::tuning::{BenchmarkConfig, Objective, ObjectiveConfig, Recording};

fn load(name: &str) -> Objective {
    let dir = microswim::data::golden_dir();
    let read = |f: &str| {
        let path = dir.join(format!("{name}.{f}.csv"));
        std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    };
    let r = Recording::parse(name, &read("ultrasound"), &read("camera")).unwrap();
    Objective::new(
        &r.run,
        &r.camera,
        &BenchmarkConfig::default(),
        &ObjectiveConfig::default(),
    )
    .unwrap()
}

fn median_ms(mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..40)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    0.5 * (t[19] + t[20])
}

fn bench_objective(c: &mut Criterion) {
    for name in ["circle_default", "circle_thesis"] {
        let obj = load(name);
        let sdc = obj.sdc_with(Rho::UNIFORM);
        let ekf = obj.ekf();
        let m_sdc = median_ms(|| {
            std::hint::black_box(obj.evaluate(&sdc, None).unwrap());
        });
        let m_ekf = median_ms(|| {
            std::hint::black_box(obj.evaluate(&ekf, None).unwrap());
        });
        println!(
            "objective {name}: median of 40 evaluations: SDC {m_sdc:.2} ms, EKF {m_ekf:.2} ms ({} scored frames)",
            obj.benchmark().len()
        );
        let mut g = c.benchmark_group(format!("objective/{name}"));
        g.sample_size(20);
        g.bench_function("sdc_uniform", |b| {
            b.iter(|| std::hint::black_box(obj.evaluate(&sdc, None).unwrap()))
        });
        g.finish();
    }
}

criterion_group!(benches, bench_objective);
criterion_main!(benches);
