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
//!
//! **Structure.** The model's Jacobian (and every product of matrices with its pattern) is
//! block upper triangular in a fixed way: nothing feeds a position but its velocity, the yaw
//! (φ, φ̇) is driven by nothing translational, and φ̇ by nothing but itself
//! ([`TRANSITION_ROWS`]). When `X` has that pattern, [`exp_and_phi1`] multiplies only the
//! entries that can be non-zero (≈ 60 of a product's 216 multiply-adds, ≈ 30 when one factor
//! is the Jacobian). The skipped terms are exact zeros, and the others are summed in the same
//! order as nalgebra's dense product, so the result is bit for bit the dense algorithm's
//! (`structured_products_equal_the_dense_ones`).

use super::StateCov;

/// Taylor degree of φ1 after scaling (see the module docs for the truncation bound).
const DEGREE: usize = 13;

/// Largest ‖Y‖∞ after scaling.
const SCALED_NORM: f64 = 0.5;

/// Rows that may be non-zero in each column of a matrix with the transition pattern (bit i =
/// row i): a position column is its own unit vector; a velocity column reaches positions and
/// velocities; the heading column also the heading; the yaw-rate column everything. Closed
/// under products, so e^X and φ1(X) keep the pattern of X.
pub const TRANSITION_ROWS: [u8; 6] = [0b000001, 0b001111, 0b000100, 0b001111, 0b011111, 0b111111];

/// Rows that may be non-zero in each column of the model's Jacobian
/// ([`super::dynamics::jacobian`]): ẋ feeds x, ẍ, ÿ; ẏ feeds ẍ, y, ÿ; φ feeds ẍ, ÿ; φ̇ feeds φ
/// and φ̈.
pub const JACOBIAN_ROWS: [u8; 6] = [0, 0b001011, 0, 0b001110, 0b001010, 0b110000];

/// True when every entry of `x` outside `rows` (per column, as [`TRANSITION_ROWS`]) is zero.
#[inline]
pub fn has_pattern(x: &StateCov, rows: &[u8; 6]) -> bool {
    (0..6).all(|j| (0..6).all(|i| rows[j] & (1 << i) != 0 || x[(i, j)] == 0.0))
}

/// All rows, for a dense factor.
const DENSE_ROWS: [u8; 6] = [0b11_1111; 6];

/// `a · b` where `a` has the pattern `a_rows` and `b` has `b_rows`: only the terms that can
/// be non-zero, each entry summed over k ascending as nalgebra's dense product does (the
/// skipped terms are exact zeros, so the result is the dense product's, bit for bit).
#[inline(always)]
fn mul_structured(a: &StateCov, a_rows: &[u8; 6], b: &StateCov, b_rows: &[u8; 6]) -> StateCov {
    let mut c = StateCov::zeros();
    for j in 0..6 {
        for k in 0..6 {
            if b_rows[j] & (1 << k) == 0 {
                continue;
            }
            let bkj = b[(k, j)];
            for i in 0..6 {
                if a_rows[k] & (1 << i) != 0 {
                    c[(i, j)] += bkj * a[(i, k)];
                }
            }
        }
    }
    c
}

/// `a · b` for two matrices with the transition pattern (e.g. Φ's of successive substeps).
pub fn mul_transition(a: &StateCov, b: &StateCov) -> StateCov {
    debug_assert!(has_pattern(a, &TRANSITION_ROWS) && has_pattern(b, &TRANSITION_ROWS));
    mul_structured(a, &TRANSITION_ROWS, b, &TRANSITION_ROWS)
}

/// `a · bᵀ` where `b` has the pattern `b_rows` (`a` dense), summed as the dense product.
#[inline(always)]
fn mul_transposed(a: &StateCov, b: &StateCov, b_rows: &[u8; 6]) -> StateCov {
    let mut c = StateCov::zeros();
    for j in 0..6 {
        for k in 0..6 {
            if b_rows[k] & (1 << j) != 0 {
                let f = b[(j, k)];
                for i in 0..6 {
                    c[(i, j)] += f * a[(i, k)];
                }
            }
        }
    }
    c
}

/// `Φ M Φᵀ` for Φ with the transition pattern and any M: the dense `(Φ M) Φᵀ`, bit for bit.
pub fn congruence_transition(phi: &StateCov, m: &StateCov) -> StateCov {
    debug_assert!(has_pattern(phi, &TRANSITION_ROWS));
    let a = mul_structured(phi, &TRANSITION_ROWS, m, &DENSE_ROWS);
    mul_transposed(&a, phi, &TRANSITION_ROWS)
}

/// `Φ diag(d) Φᵀ` for Φ with the transition pattern: the dense `(Φ D) Φᵀ`, bit for bit.
pub fn congruence_diagonal(phi: &StateCov, d: &[f64; 6]) -> StateCov {
    debug_assert!(has_pattern(phi, &TRANSITION_ROWS));
    let mut a = StateCov::zeros();
    for k in 0..6 {
        for i in 0..6 {
            if TRANSITION_ROWS[k] & (1 << i) != 0 {
                a[(i, k)] = d[k] * phi[(i, k)];
            }
        }
    }
    mul_transposed(&a, phi, &TRANSITION_ROWS)
}

/// `(e^X, φ1(X))` with `φ1(X) = ∫₀¹ e^{Xs} ds = Σ X^k/(k+1)!`. `X` must be finite.
pub fn exp_and_phi1(x: &StateCov) -> (StateCov, StateCov) {
    if has_pattern(x, &JACOBIAN_ROWS) {
        exp_and_phi1_with(
            x,
            |a, b| mul_structured(a, &JACOBIAN_ROWS, b, &TRANSITION_ROWS),
            |a, b| mul_structured(a, &TRANSITION_ROWS, b, &TRANSITION_ROWS),
        )
    } else if has_pattern(x, &TRANSITION_ROWS) {
        let mul = |a: &StateCov, b: &StateCov| mul_transition(a, b);
        exp_and_phi1_with(x, mul, mul)
    } else {
        exp_and_phi1_with(x, |a, b| a * b, |a, b| a * b)
    }
}

/// The scaled Taylor algorithm of the module docs with `mul_x(X-like, ·)` for the Horner
/// products by the scaled X and `mul(·, ·)` for the squarings.
#[inline(always)]
fn exp_and_phi1_with(
    x: &StateCov,
    mul_x: impl Fn(&StateCov, &StateCov) -> StateCov,
    mul: impl Fn(&StateCov, &StateCov) -> StateCov,
) -> (StateCov, StateCov) {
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
        psi = mul_x(&y, &psi);
        for i in 0..6 {
            psi[(i, i)] += inv_fact[k];
        }
    }
    let mut e = id + mul_x(&y, &psi);
    for _ in 0..squarings {
        psi = mul(&(id + e), &psi) * 0.5;
        e = mul(&e, &e);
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
                let q = crate::model::random_state(&mut r);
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
    fn structured_products_equal_the_dense_ones() {
        // The Jacobian's pattern is what `exp_and_phi1` assumes for the structured path.
        for (params, force) in [
            (SwimmerParams::default_preset(), 3.4),
            (SwimmerParams::thesis(), 0.656),
        ] {
            let p = params.to_plant();
            let mut r = crate::sim::rng::Rng::new(11);
            for _ in 0..100 {
                let q = crate::model::random_state(&mut r);
                let j = jacobian(&p, &q, GeneralizedForce::new(force, 0.9));
                assert!(has_pattern(&j, &JACOBIAN_ROWS));
                for h in [1.0 / 240.0, 1.0 / 60.0, 1.0 / 30.0, 0.5] {
                    let x = j * h;
                    let (e, psi) = exp_and_phi1(&x);
                    let (e_d, psi_d) = exp_and_phi1_with(&x, |a, b| a * b, |a, b| a * b);
                    assert!(
                        has_pattern(&e, &TRANSITION_ROWS) && has_pattern(&psi, &TRANSITION_ROWS)
                    );
                    // Bit for bit (zeros may differ only in sign).
                    for (a, b) in e
                        .iter()
                        .chain(psi.iter())
                        .zip(e_d.iter().chain(psi_d.iter()))
                    {
                        assert!(a == b, "structured {a:e} against dense {b:e}");
                    }
                }
            }
        }
        // The congruences and products the filter takes from this module.
        let p = SwimmerParams::default_preset().to_plant();
        let q = State::new(3.6, 0.4, 1.7, 0.2, 0.8, 0.25);
        let (phi, psi) = exp_and_phi1(&(jacobian(&p, &q, GeneralizedForce::new(3.4, 0.9)) / 60.0));
        let mut m = StateCov::from_fn(|i, j| ((i * 7 + j * 3) % 5) as f64 - 1.7);
        m = m * m.transpose();
        let d = [1e-6, 0.3, 1e-6, 0.3, 1e-6, 0.0];
        let same = |a: &StateCov, b: &StateCov| a.iter().zip(b.iter()).all(|(x, y)| x == y);
        assert!(same(
            &congruence_transition(&phi, &m),
            &(phi * m * phi.transpose())
        ));
        let dm = StateCov::from_diagonal(&State::from(d));
        assert!(same(
            &congruence_diagonal(&phi, &d),
            &(phi * dm * phi.transpose())
        ));
        assert!(same(&mul_transition(&phi, &psi), &(phi * psi)));
        // A matrix outside the pattern takes the dense path.
        let mut x = StateCov::identity() * -0.3;
        x[(5, 0)] = 0.2;
        assert!(!has_pattern(&x, &TRANSITION_ROWS));
        let (e, _) = exp_and_phi1(&x);
        assert!(e[(5, 0)] != 0.0);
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
