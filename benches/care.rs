//! Benchmarks of the filter-form CARE solver and the Lyapunov solver on the swimmer's SDC
//! matrix A(q) (default preset, uniform ρ, positions measured at 30 Hz, σ_p = 0.05 mm).
//!
//! Run with `cargo bench --bench care`. Criterion prints its mean estimates; a final table
//! prints the median per call from a separate batch timing.

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::Criterion;
use microswim::linalg::{CareOptions, filter_gain, is_hurwitz, solve_filter_care, solve_lyapunov};
use microswim::model::sdc::{Rho, sdc_matrix};
use microswim::model::{State, StateCov, SwimmerParams};
use nalgebra::{SMatrix, SVector};

/// The swimmer problem: A at the current estimate, A one frame earlier, C, S⁻¹, Q.
struct Problem {
    a: StateCov,
    a_prev: StateCov,
    c: SMatrix<f64, 2, 6>,
    s_inv: SMatrix<f64, 2, 2>,
    q: StateCov,
}

fn problem(params: SwimmerParams) -> Problem {
    let plant = params.to_plant();
    let x = State::from_row_slice(&[1.2, -0.3, -2.0, 0.4, 2.5, -0.1]);
    // One 30 Hz frame earlier along the motion.
    let dt = 1.0 / 30.0;
    let x_prev = State::from_row_slice(&[
        x[0] - dt * x[1],
        x[1],
        x[2] - dt * x[3],
        x[3],
        x[4] - dt * x[5],
        x[5],
    ]);
    let mut c = SMatrix::<f64, 2, 6>::zeros();
    c[(0, 0)] = 1.0;
    c[(1, 2)] = 1.0;
    let s = 0.05f64.powi(2) / 30.0;
    Problem {
        a: sdc_matrix(&plant, &x, &Rho::UNIFORM, 0.1),
        a_prev: sdc_matrix(&plant, &x_prev, &Rho::UNIFORM, 0.1),
        c,
        s_inv: SMatrix::<f64, 2, 2>::identity() / s,
        q: StateCov::from_diagonal(&SVector::<f64, 6>::from_row_slice(&[
            1e-6, 0.3, 1e-6, 0.3, 1e-6, 2.0,
        ])),
    }
}

/// Median time per call over `batches` batches of `per_batch` calls.
fn median_ns(mut f: impl FnMut(), batches: usize, per_batch: usize) -> f64 {
    let mut t: Vec<f64> = (0..batches)
        .map(|_| {
            let start = Instant::now();
            for _ in 0..per_batch {
                f();
            }
            start.elapsed().as_nanos() as f64 / per_batch as f64
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn main() {
    let opts = CareOptions::default();
    let d = problem(SwimmerParams::default_preset());
    let th = problem(SwimmerParams::thesis());
    let p_prev = solve_filter_care(&d.a_prev, &d.c, &d.s_inv, &d.q, None, &opts).unwrap();
    let p_now = solve_filter_care(&d.a, &d.c, &d.s_inv, &d.q, None, &opts).unwrap();
    let acl = d.a - filter_gain(&p_now.p, &d.c, &d.s_inv) * d.c;
    let warm = solve_filter_care(&d.a, &d.c, &d.s_inv, &d.q, Some(&p_prev.p), &opts).unwrap();
    let th_cold = solve_filter_care(&th.a, &th.c, &th.s_inv, &th.q, None, &opts).unwrap();
    println!(
        "default cold: {} sign + {} Newton; warm: {} Newton (residual {:.1e}); thesis cold: {} sign + {} Newton",
        p_now.sign_iterations,
        p_now.newton_steps,
        warm.newton_steps,
        warm.residual,
        th_cold.sign_iterations,
        th_cold.newton_steps
    );

    let cold = || {
        black_box(solve_filter_care(
            black_box(&d.a),
            &d.c,
            &d.s_inv,
            &d.q,
            None,
            &opts,
        ))
        .unwrap();
    };
    let warm = || {
        black_box(solve_filter_care(
            black_box(&d.a),
            &d.c,
            &d.s_inv,
            &d.q,
            Some(&p_prev.p),
            &opts,
        ))
        .unwrap();
    };
    let lyap = || {
        black_box(solve_lyapunov(black_box(&acl), &d.q)).unwrap();
    };
    let hurwitz = || {
        black_box(is_hurwitz(black_box(&acl)));
    };
    let thesis_cold = || {
        black_box(solve_filter_care(
            black_box(&th.a),
            &th.c,
            &th.s_inv,
            &th.q,
            None,
            &opts,
        ))
        .unwrap();
    };

    let mut c = Criterion::default()
        .sample_size(30)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3))
        .configure_from_args();
    c.bench_function("care cold (default preset)", |b| b.iter(cold));
    c.bench_function("care warm (default preset)", |b| b.iter(warm));
    c.bench_function("lyapunov 6x6 (closed loop)", |b| b.iter(lyap));
    c.bench_function("is_hurwitz 6x6", |b| b.iter(hurwitz));
    c.bench_function("care cold (thesis preset)", |b| b.iter(thesis_cold));
    c.final_summary();

    println!("\nmedian per call (101 batches):");
    for (name, f, n) in [
        ("care cold (default preset)", &cold as &dyn Fn(), 50),
        ("care warm (default preset)", &warm, 200),
        ("lyapunov 6x6 (closed loop)", &lyap, 1000),
        ("is_hurwitz 6x6", &hurwitz, 1000),
        ("care cold (thesis preset)", &thesis_cold, 50),
    ] {
        let ns = median_ns(f, 101, n);
        println!("  {name:<28} {:>9.2} µs", ns / 1e3);
    }
}
