//! CARE tests on the swimmer model in internal units (model.md §2.3, §3.1–3.3): uniform ρ is
//! detectable for both presets (also with the thesis's stiff yaw, Nv3/I0 ≈ 8.55e5 s⁻¹); the
//! A1 factorisation is not, and must never give an `Ok`.

use nalgebra::SMatrix;

use super::tests::{C2, S2, assert_verified, diag6};
use super::*;
use crate::linalg::checks::spectral_abscissa;
use crate::model::sdc::{Rho, factorization, sdc_matrix};
use crate::model::{State, SwimmerParams};

pub(super) fn swimmer_outputs() -> (C2, S2, StateCov) {
    let mut c = C2::zeros();
    c[(0, 0)] = 1.0;
    c[(1, 2)] = 1.0;
    let s = 0.05f64.powi(2) / 30.0; // measurement variance × Δt
    let s_inv = S2::identity() / s;
    let q = diag6([1e-6, 0.3, 1e-6, 0.3, 1e-6, 2.0]);
    (c, s_inv, q)
}

fn swimmer_states() -> [State; 4] {
    [
        State::from_row_slice(&[0.0, 0.5, 0.0, 0.1, 0.7, 0.25]),
        State::from_row_slice(&[1.2, -0.3, -2.0, 0.4, 2.5, -0.1]),
        State::from_row_slice(&[-3.0, 0.05, 4.0, -0.5, -0.05, 0.0]),
        State::from_row_slice(&[10.0, 0.2, 10.0, 0.2, 15.0, 1.0]),
    ]
}

#[test]
fn swimmer_uniform_rho_has_a_verified_solution() {
    let (c, s_inv, q) = swimmer_outputs();
    let opts = CareOptions::default();
    for params in [SwimmerParams::default_preset(), SwimmerParams::thesis()] {
        let plant = params.to_plant();
        let mut prev: Option<StateCov> = None;
        for x in swimmer_states() {
            let a = sdc_matrix(&plant, &x, &Rho::UNIFORM, 0.1);
            let sol = solve_filter_care(&a, &c, &s_inv, &q, None, &opts)
                .unwrap_or_else(|e| panic!("yaw rate {}: {e}", plant.yaw_rate_constant()));
            assert_verified(&a, &c, &s_inv, &q, &sol);
            // α = 0.5 shift: still solvable and decays faster than α (model.md §3.2).
            let a_alpha = a + StateCov::identity() * 0.5;
            let sa = solve_filter_care(&a_alpha, &c, &s_inv, &q, prev.as_ref(), &opts).unwrap();
            assert_verified(&a_alpha, &c, &s_inv, &q, &sa);
            assert!(spectral_abscissa(&(a - filter_gain(&sa.p, &c, &s_inv) * c)).unwrap() < -0.5);
            // Warm path along a slowly moving trajectory.
            let x2 = x + State::from_row_slice(&[0.01, 0.001, 0.01, 0.001, 0.01, 0.0]);
            let a2 = sdc_matrix(&plant, &x2, &Rho::UNIFORM, 0.1);
            let w = solve_filter_care(&a2, &c, &s_inv, &q, Some(&sol.p), &opts).unwrap();
            assert_eq!(w.method, CareMethod::NewtonKleinman);
            assert_verified(&a2, &c, &s_inv, &q, &w);
            assert!(w.newton_steps <= 4, "{} warm steps", w.newton_steps);
            prev = Some(sa.p);
        }
    }
}

#[test]
fn swimmer_four_outputs() {
    // Positions and finite-difference velocities (thesis mode, model.md §3.5).
    let mut c = SMatrix::<f64, 4, 6>::zeros();
    for (row, col) in [(0, 0), (1, 1), (2, 2), (3, 3)] {
        c[(row, col)] = 1.0;
    }
    let (dt, sp) = (1.0 / 30.0, 0.05f64);
    let rv = 2.0 * sp * sp / (dt * dt);
    let s_inv = SMatrix::<f64, 4, 4>::from_diagonal(&nalgebra::Vector4::new(
        1.0 / (sp * sp * dt),
        1.0 / (rv * dt),
        1.0 / (sp * sp * dt),
        1.0 / (rv * dt),
    ));
    let (_, _, q) = swimmer_outputs();
    for params in [SwimmerParams::default_preset(), SwimmerParams::thesis()] {
        let plant = params.to_plant();
        let a = sdc_matrix(&plant, &swimmer_states()[1], &Rho::TABLE6, 0.1);
        // Riccati factor 2: pass 2 S⁻¹.
        let sol = solve_filter_care(&a, &c, &(s_inv * 2.0), &q, None, &CareOptions::default());
        assert_verified(&a, &c, &(s_inv * 2.0), &q, &sol.unwrap());
    }
}

fn is_no_solution(r: &Result<CareSolution, CareError>) -> bool {
    matches!(
        r,
        Err(CareError::NoStabilizingSolution { .. } | CareError::NotConverged { .. })
    )
}

#[test]
fn swimmer_a1_is_not_detectable() {
    // model.md §2.3: with ρ1 = 1 heading and yaw rate are unobservable from positions.
    let (c, s_inv, q) = swimmer_outputs();
    let opts = CareOptions::default();
    for params in [SwimmerParams::default_preset(), SwimmerParams::thesis()] {
        let plant = params.to_plant();
        for x in swimmer_states() {
            let a1 = factorization(&plant, &x, 1, 0.1);
            let a1_alpha = a1 + StateCov::identity() * 0.5;
            let r = solve_filter_care(&a1_alpha, &c, &s_inv, &q, None, &opts);
            assert!(is_no_solution(&r), "{r:?}");
            // Also with a warm start taken from the detectable uniform-ρ problem.
            let a = sdc_matrix(&plant, &x, &Rho::UNIFORM, 0.1) + StateCov::identity() * 0.5;
            let good = solve_filter_care(&a, &c, &s_inv, &q, None, &opts).unwrap();
            let r = solve_filter_care(&a1_alpha, &c, &s_inv, &q, Some(&good.p), &opts);
            assert!(is_no_solution(&r), "{r:?}");
            // Without α the heading mode sits at 0: still no *stabilising* solution.
            assert!(solve_filter_care(&a1, &c, &s_inv, &q, None, &opts).is_err());
        }
        // At φ = 0 the ε-blend falls back to A1 (model.md §2.4): same failure.
        let x0 = State::from_row_slice(&[0.0, 0.5, 0.0, 0.1, 0.0, 0.0]);
        let a0 = sdc_matrix(&plant, &x0, &Rho::UNIFORM, 0.1);
        assert!(solve_filter_care(&a0, &c, &s_inv, &q, None, &opts).is_err());
    }
}
