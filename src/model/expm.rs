//! The matrix exponential and its integral for the 6×6 linearisations of the swimmer model.
//!
//! [`exp_and_phi1`] returns `E = e^X` and `Ψ = φ1(X) = ∫₀¹ e^{Xs} ds` together, by scaling and
//! squaring a Taylor series:
//! - scale `Y = X / 2^s` so that ‖Y‖∞ ≤ 1/2;
//! - `φ1(Y) = Σ_{k=0}^{13} Y^k/(k+1)!` by Horner (truncation ≤ 0.5¹⁴/14! ≈ 7e-16 relative);
//! - `e^Y = I + Y φ1(Y)`;
//! - square back s times with `φ1(2Y) = ½ (I + e^Y) φ1(Y)` and `e^{2Y} = (e^Y)²`.
//!
//! Both are needed per prediction substep: `Φ = e^{Jh}` propagates the covariance, and
//! `h Ψ(Jh)` is both the exponential Rosenbrock–Euler increment (`q + hΨ f`) and the
//! sensitivity of the state to a constant parameter over the substep (`Γ = hΨ ∂f/∂θ`), which
//! is what online calibration needs for any number of parameters at one mat-vec each. The
//! stiff yaw mode (‖Jh‖ ≈ 3e4 with the thesis's Nv3) costs about 16 squarings, all on the stack.

use super::StateCov;

/// Taylor degree of φ1 after scaling (see the module docs for the truncation bound).
const DEGREE: usize = 13;

/// Largest ‖Y‖∞ after scaling.
const SCALED_NORM: f64 = 0.5;

/// `(e^X, φ1(X))` with `φ1(X) = ∫₀¹ e^{Xs} ds = Σ X^k/(k+1)!`. `X` must be finite.
pub fn exp_and_phi1(x: &StateCov) -> (StateCov, StateCov) {
    let norm = (0..6)
        .map(|i| x.row(i).iter().map(|v| v.abs()).sum::<f64>())
        .fold(0.0, f64::max);
    let squarings = if norm > SCALED_NORM {
        (norm / SCALED_NORM).log2().ceil() as i32
    } else {
        0
    };
    let y = x * 0.5f64.powi(squarings);
    // 1/(k+1)! for k = 0..=DEGREE.
    let mut inv_fact = [1.0; DEGREE + 1];
    for k in 1..=DEGREE {
        inv_fact[k] = inv_fact[k - 1] / (k + 1) as f64;
    }
    let id = StateCov::identity();
    let mut psi = id * inv_fact[DEGREE];
    for k in (0..DEGREE).rev() {
        psi = y * psi;
        for i in 0..6 {
            psi[(i, i)] += inv_fact[k];
        }
    }
    let mut e = id + y * psi;
    for _ in 0..squarings {
        psi = (id + e) * psi * 0.5;
        e = e * e;
    }
    (e, psi)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{GeneralizedForce, State, SwimmerParams, jacobian};
    use nalgebra::SMatrix;

    /// Reference: e^X and φ1(X) from nalgebra's Padé exponential of the 12×12 block matrix
    /// `[[X, I], [0, 0]]`, whose top-right block is φ1(X).
    fn reference(x: &StateCov) -> (StateCov, StateCov) {
        let mut m = SMatrix::<f64, 12, 12>::zeros();
        m.fixed_view_mut::<6, 6>(0, 0).copy_from(x);
        m.fixed_view_mut::<6, 6>(0, 6)
            .copy_from(&StateCov::identity());
        let e = m.exp();
        (
            e.fixed_view::<6, 6>(0, 0).into_owned(),
            e.fixed_view::<6, 6>(0, 6).into_owned(),
        )
    }

    fn rel(a: &StateCov, b: &StateCov) -> f64 {
        (a - b).norm() / b.norm().max(1e-300)
    }

    #[test]
    fn matches_the_block_pade_reference_on_model_jacobians() {
        // The thesis's Nv3 makes ‖X‖ up to 4e5 (16–20 squarings in both methods): the two
        // agree to 1e-7 there, to 1e-11 on the default parameters.
        for (params, tol) in [
            (SwimmerParams::default_preset(), 1e-11),
            (SwimmerParams::thesis(), 1e-7),
        ] {
            let mut worst: f64 = 0.0;
            let p = params.to_plant();
            let mut r = crate::sim::rng::Rng::new(7);
            for _ in 0..200 {
                let q = State::new(
                    r.uniform(0.0, 7.0),
                    r.uniform(-1.0, 1.0),
                    r.uniform(0.0, 7.0),
                    r.uniform(-1.0, 1.0),
                    r.uniform(-20.0, 20.0),
                    r.uniform(-1.0, 1.0),
                );
                let j = jacobian(&p, &q, GeneralizedForce::new(3.4, 0.9));
                for h in [1.0 / 240.0, 1.0 / 60.0, 1.0 / 30.0, 0.5] {
                    let x = j * h;
                    let (e, psi) = exp_and_phi1(&x);
                    let (e_ref, psi_ref) = reference(&x);
                    worst = worst.max(rel(&e, &e_ref)).max(rel(&psi, &psi_ref));
                    // Ψ's identity: X Ψ = E − I.
                    let id_err = (x * psi - (e - StateCov::identity())).norm();
                    let scale = 1.0 + e.norm() + x.norm() * psi.norm();
                    assert!(
                        id_err < 1e-13 * scale,
                        "XΨ ≠ E − I: {id_err} (scale {scale})"
                    );
                }
            }
            eprintln!("worst relative difference {worst:e}");
            assert!(worst < tol, "worst relative difference {worst}");
        }
    }

    #[test]
    fn scalar_cases_are_exact() {
        for a in [-28_500.0, -72.0, -2.4, -1e-9, 0.0, 0.3, 3.0] {
            let x = StateCov::identity() * a;
            let (e, psi) = exp_and_phi1(&x);
            let e_ref = f64::exp(a);
            let psi_ref = if a == 0.0 { 1.0 } else { f64::exp_m1(a) / a };
            assert!((e[(0, 0)] - e_ref).abs() <= 1e-14 * e_ref.max(1e-300) + 1e-300);
            assert!((psi[(0, 0)] - psi_ref).abs() <= 2e-15 * psi_ref, "a = {a}");
        }
    }
}
