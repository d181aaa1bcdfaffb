//! Tests of the filter-form CARE solver. Every `Ok` is re-verified here independently of the
//! solver's own checks (eigenvalues from `SymmetricEigen`, Hurwitz from the gain).

use nalgebra::{SMatrix, SVector};

use super::*;
use crate::linalg::checks::{is_hurwitz, spectral_abscissa};
use crate::sim::rng::Rng;

pub(super) type C2 = SMatrix<f64, 2, 6>;
pub(super) type S2 = SMatrix<f64, 2, 2>;

/// Independent acceptance test of a returned solution.
pub(super) fn assert_verified<const M: usize>(
    a: &StateCov,
    c: &SMatrix<f64, M, 6>,
    s_inv: &SMatrix<f64, M, M>,
    q: &StateCov,
    sol: &CareSolution,
) {
    let p = &sol.p;
    // Residual recomputed here from the raw inputs (no symmetrisation of G or Q).
    let g = c.transpose() * s_inv * c;
    let r = a * p + p * a.transpose() - p * g * p + q;
    let res = r.norm() / (2.0 * (a * p).norm() + (p * g * p).norm() + q.norm());
    assert!(res < 1e-9, "residual {res:e}");
    assert!(sol.residual < 1e-9, "reported residual {:e}", sol.residual);
    assert_eq!(care_residual(a, c, s_inv, q, p), sol.residual);
    assert!(
        (p - p.transpose()).norm() <= 1e-12 * p.norm(),
        "asymmetric P"
    );
    let min_eig = p.symmetric_eigenvalues().min();
    assert!(min_eig >= -1e-9 * p.norm(), "P not PSD: {min_eig:e}");
    let k = filter_gain(p, c, s_inv);
    let acl = a - k * c;
    assert!(is_hurwitz(&acl), "closed loop not Hurwitz");
    let s = spectral_abscissa(&acl).unwrap();
    assert!((s - sol.closed_loop_abscissa).abs() <= 1e-6 * s.abs().max(1.0));
}

pub(super) fn diag6(d: [f64; 6]) -> StateCov {
    StateCov::from_diagonal(&SVector::<f64, 6>::from_row_slice(&d))
}

fn random_spd<const N: usize>(r: &mut Rng, floor: f64) -> SMatrix<f64, N, N> {
    let l = SMatrix::<f64, N, N>::from_fn(|_, _| r.normal());
    l * l.transpose() + SMatrix::<f64, N, N>::identity() * floor
}

/// A random system with at least one unstable eigenvalue, a dense 2×6 C (observable almost
/// surely), SPD Q and SPD S.
fn random_system(r: &mut Rng) -> (StateCov, C2, S2, StateCov) {
    let a = loop {
        let a = StateCov::from_fn(|_, _| r.normal()) + StateCov::identity() * r.uniform(-0.5, 1.0);
        if spectral_abscissa(&a).unwrap() > 0.05 {
            break a;
        }
    };
    let c = C2::from_fn(|_, _| r.normal());
    let s: S2 = random_spd(r, 0.05);
    let s_inv = s.try_inverse().unwrap();
    let q = random_spd::<6>(r, 0.01) * r.uniform(0.1, 10.0);
    (a, c, symmetrize(&s_inv), q)
}

#[test]
fn random_systems_cold_and_warm() {
    let mut r = Rng::new(2024);
    let opts = CareOptions::default();
    let (mut max_sign, mut max_warm, mut total_warm) = (0, 0, 0);
    const N_SYS: usize = 250;
    for i in 0..N_SYS {
        let (a, c, s_inv, q) = random_system(&mut r);
        let cold = solve_filter_care(&a, &c, &s_inv, &q, None, &opts)
            .unwrap_or_else(|e| panic!("system {i}: {e}"));
        assert_eq!(cold.method, CareMethod::MatrixSign);
        assert_verified(&a, &c, &s_inv, &q, &cold);
        max_sign = max_sign.max(cold.sign_iterations);

        // Slightly perturbed A (relative 1e-3), warm-started from the previous solution.
        let e = StateCov::from_fn(|_, _| r.normal());
        let a2 = a + e * (1e-3 * a.norm() / e.norm());
        let warm = solve_filter_care(&a2, &c, &s_inv, &q, Some(&cold.p), &opts).unwrap();
        assert_eq!(warm.method, CareMethod::NewtonKleinman, "system {i}");
        assert_verified(&a2, &c, &s_inv, &q, &warm);
        assert!(
            warm.newton_steps <= 6,
            "system {i}: {} steps",
            warm.newton_steps
        );
        max_warm = max_warm.max(warm.newton_steps);
        total_warm += warm.newton_steps;
        let cold2 = solve_filter_care(&a2, &c, &s_inv, &q, None, &opts).unwrap();
        assert!(
            (warm.p - cold2.p).norm() <= 1e-8 * cold2.p.norm(),
            "system {i}"
        );
    }
    assert!(max_sign <= 40, "sign iterations up to {max_sign}");
    assert!(
        total_warm <= 3 * N_SYS,
        "mean warm steps {}",
        total_warm as f64 / N_SYS as f64
    );
    eprintln!(
        "random systems: sign ≤ {max_sign} it, warm ≤ {max_warm} (mean {:.2}) Newton steps",
        total_warm as f64 / N_SYS as f64
    );
}

#[test]
fn decoupled_scalar_modes_match_closed_form() {
    // Each mode: 2 a p − p² c²/s + q = 0  ⇒  p = (a + √(a² + q c²/s)) s / c².
    let av = [-2.0, -0.3, 0.0, 0.7, 3.0, -8.55e5];
    let cv = [1.0, 0.5, 2.0, 1.0, 0.1, 1.0];
    let sv = [0.01, 1.0, 0.2, 8.3e-5, 3.0, 1.0];
    let qv = [1.0, 1e-6, 0.3, 2.0, 5.0, 2.0];
    let a = diag6(av);
    let c = diag6(cv);
    let s_inv = diag6(sv.map(|s| 1.0 / s));
    let q = diag6(qv);
    let exact: [f64; 6] = std::array::from_fn(|i| {
        let (a, c, s, q) = (av[i], cv[i], sv[i], qv[i]);
        let root = (a * a + q * c * c / s).sqrt();
        // Same value, without cancellation for a ≪ 0 (the stiff yaw mode): q / (root − a).
        if a > 0.0 {
            (a + root) * s / (c * c)
        } else {
            q / (root - a)
        }
    });
    let opts = CareOptions::default();
    let cold = solve_filter_care(&a, &c, &s_inv, &q, None, &opts).unwrap();
    // Warm start from twice the solution (stabilising: a − 2 p c²/s < 0).
    let warm_p = diag6(exact.map(|p| 2.0 * p));
    let warm = solve_filter_care(&a, &c, &s_inv, &q, Some(&warm_p), &opts).unwrap();
    assert_eq!(warm.method, CareMethod::NewtonKleinman);
    for sol in [&cold, &warm] {
        assert_verified(&a, &c, &s_inv, &q, sol);
        for i in 0..6 {
            for j in 0..6 {
                let e = if i == j { exact[i] } else { 0.0 };
                let tol = 1e-10 * exact[i].max(exact[j]);
                assert!(
                    (sol.p[(i, j)] - e).abs() <= tol,
                    "({i},{j}) {} vs {e}",
                    sol.p[(i, j)]
                );
            }
        }
    }
}

#[test]
fn imaginary_axis_modes_give_typed_errors() {
    let mut r = Rng::new(7);
    let opts = CareOptions::default();
    let mut c = C2::zeros();
    c[(0, 0)] = 1.0;
    c[(1, 2)] = 1.0;
    let s_inv = S2::identity();
    for damping in [0.0, 1e-14, -1e-14, 1e-9, 1e-6] {
        // States 4, 5: an oscillator, unobserved and (in Q) unexcited.
        let mut a = StateCov::zeros();
        let blk = SMatrix::<f64, 4, 4>::from_fn(|_, _| r.normal());
        a.fixed_view_mut::<4, 4>(0, 0).copy_from(&blk);
        a[(4, 5)] = 1.0;
        a[(5, 4)] = -1.0;
        a[(4, 4)] = -damping;
        a[(5, 5)] = -damping;
        let mut q = StateCov::zeros();
        q.fixed_view_mut::<4, 4>(0, 0)
            .copy_from(&random_spd::<4>(&mut r, 0.1));
        let res = solve_filter_care(&a, &c, &s_inv, &q, None, &opts);
        match res {
            Ok(sol) => {
                assert!(damping > 0.0, "unstable or marginal mode accepted");
                assert_verified(&a, &c, &s_inv, &q, &sol);
            }
            Err(e) => assert!(damping <= 1e-9, "damping {damping}: {e}"),
        }
        // Weakly observed, excited oscillator: Hamiltonian eigenvalues near the axis.
        let mut a_w = a;
        a_w[(0, 4)] = damping.max(1e-12);
        let mut q_w = q;
        q_w[(5, 5)] = 1.0;
        if let Ok(sol) = solve_filter_care(&a_w, &c, &s_inv, &q_w, None, &opts) {
            assert_verified(&a_w, &c, &s_inv, &q_w, &sol);
        }
    }
}

#[test]
fn bad_inputs_are_typed_errors() {
    let (c, s_inv, q) = super::swimmer_tests::swimmer_outputs();
    let opts = CareOptions::default();
    let mut a = -StateCov::identity();
    a[(1, 2)] = f64::NAN;
    assert_eq!(
        solve_filter_care(&a, &c, &s_inv, &q, None, &opts),
        Err(CareError::NonFinite)
    );
    let a = -StateCov::identity();
    let mut q_bad = q;
    q_bad[(0, 1)] = 0.1;
    assert!(matches!(
        solve_filter_care(&a, &c, &s_inv, &q_bad, None, &opts),
        Err(CareError::InvalidInput(_))
    ));
    // A NaN or non-stabilising warm start is ignored, not trusted.
    let nan_warm = StateCov::from_element(f64::NAN);
    let sol = solve_filter_care(&a, &c, &s_inv, &q, Some(&nan_warm), &opts).unwrap();
    assert_eq!(sol.method, CareMethod::MatrixSign);
    let a_unstable = StateCov::identity();
    let mut q_full = q;
    q_full[(1, 1)] = 1.0;
    let c_full = StateCov::identity();
    let sol = solve_filter_care(
        &a_unstable,
        &c_full,
        &StateCov::identity(),
        &q_full,
        Some(&StateCov::zeros()),
        &opts,
    )
    .unwrap();
    assert_eq!(sol.method, CareMethod::MatrixSign);
}

#[test]
fn regulator_form_by_duality() {
    let mut r = Rng::new(99);
    for _ in 0..20 {
        let (a, c, s_inv, q) = random_system(&mut r);
        let b = c.transpose();
        let sol = solve_regulator_care(&a, &b, &s_inv, &q, None, &CareOptions::default()).unwrap();
        let x = sol.p;
        let g = b * s_inv * b.transpose();
        let res = a.transpose() * x + x * a - x * g * x + q;
        assert!(res.norm() <= 1e-9 * (2.0 * (a.transpose() * x).norm() + q.norm()));
        assert!(is_hurwitz(&(a - g * x)));
    }
}
