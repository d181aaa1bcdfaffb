//! Continuous Lyapunov equation `A X + X Aᵀ + Q = 0` for 6×6 matrices.
//!
//! This is the inner linear solve of every Newton–Kleinman step of the filter-form Riccati
//! equation (model.md §3.1: `(A − K C) P + P (A − K C)ᵀ + Q + … = 0`). It is also the
//! steady-state covariance of `ẋ = A x + w` with `E[w wᵀ] = Q δ(t)`.
//!
//! Method: vectorisation. The operator `X ↦ A X + X Aᵀ` has the eigenvalues `λ_i + λ_j` of
//! `I ⊗ A + A ⊗ I`, so the equation has a unique solution iff `λ_i(A) + λ_j(A) ≠ 0` for all
//! i, j (always true for Hurwitz A). The operator maps symmetric matrices to symmetric
//! matrices, so for symmetric Q [`solve_lyapunov`] solves only for the 21 entries of the upper
//! triangle (a 21×21 LU, about 6·10³ flops), five times cheaper than the full 36×36 system of
//! [`solve_lyapunov_general`] and symmetric by construction. At n = 6 this beats a
//! Bartels–Stewart solver, whose real Schur form alone costs about as much.

use nalgebra::{LU, SMatrix, SVector};

use super::checks::all_finite;
use crate::model::StateCov;

const N: usize = 6;
/// Number of independent entries of a symmetric 6×6 matrix.
const NSYM: usize = N * (N + 1) / 2;

/// The Lyapunov equation could not be solved.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum LyapunovError {
    /// `λ_i(A) + λ_j(A) ≈ 0` for some pair: the Lyapunov operator is (numerically) singular.
    #[error("Lyapunov operator is singular (eigenvalues of A symmetric about the imaginary axis)")]
    Singular,
    /// An input or the solution contains NaN or ±∞.
    #[error("non-finite input or solution in the Lyapunov equation")]
    NonFinite,
}

/// Pivot ratio below which an LU factorisation is declared singular (≈ 64 ulp).
const SINGULAR_PIVOT_RATIO: f64 = 64.0 * f64::EPSILON;

/// Position of the symmetric entry (i, j) in the packed upper triangle (row-major).
const fn sym_index(i: usize, j: usize) -> usize {
    let (r, c) = if i <= j { (i, j) } else { (j, i) };
    r * N - r * (r + 1) / 2 + c
}

/// Solves `A X + X Aᵀ + Q = 0` for symmetric `Q` (its antisymmetric part is ignored); the
/// solution is exactly symmetric.
///
/// Errors: [`LyapunovError::Singular`] when `λ_i + λ_j ≈ 0` for some eigenvalue pair of A
/// (e.g. A has an eigenvalue on the imaginary axis, or a pair ±λ), [`LyapunovError::NonFinite`]
/// on NaN/∞ in the inputs or the result. No allocation; everything is on the stack.
pub fn solve_lyapunov(a: &StateCov, q: &StateCov) -> Result<StateCov, LyapunovError> {
    if !all_finite(a) || !all_finite(q) {
        return Err(LyapunovError::NonFinite);
    }
    let mut l = SMatrix::<f64, NSYM, NSYM>::zeros();
    let mut b = SVector::<f64, NSYM>::zeros();
    for i in 0..N {
        for j in i..N {
            let r = sym_index(i, j);
            for k in 0..N {
                l[(r, sym_index(k, j))] += a[(i, k)];
                l[(r, sym_index(i, k))] += a[(j, k)];
            }
            b[r] = -0.5 * (q[(i, j)] + q[(j, i)]);
        }
    }
    let lu = LU::new(l);
    check_pivots(lu.u().diagonal().iter().copied())?;
    if !lu.solve_mut(&mut b) {
        return Err(LyapunovError::Singular);
    }
    let mut x = StateCov::zeros();
    for i in 0..N {
        for j in i..N {
            let v = b[sym_index(i, j)];
            x[(i, j)] = v;
            x[(j, i)] = v;
        }
    }
    if all_finite(&x) {
        Ok(x)
    } else {
        Err(LyapunovError::NonFinite)
    }
}

/// Solves `A X + X Aᵀ + Q = 0` for any (also non-symmetric) `Q` through the full 36×36
/// Kronecker-sum system `(I ⊗ A + A ⊗ I) vec X = −vec Q` (column-major `vec`).
///
/// About five times slower than [`solve_lyapunov`]; kept for non-symmetric right-hand sides
/// and as an independent cross-check in tests. Same errors as [`solve_lyapunov`].
pub fn solve_lyapunov_general(a: &StateCov, q: &StateCov) -> Result<StateCov, LyapunovError> {
    if !all_finite(a) || !all_finite(q) {
        return Err(LyapunovError::NonFinite);
    }
    const NN: usize = N * N;
    let mut k = SMatrix::<f64, NN, NN>::zeros();
    // vec index of X(i, j) is i + N j.
    for j in 0..N {
        for i in 0..N {
            let r = i + N * j;
            for m in 0..N {
                k[(r, m + N * j)] += a[(i, m)]; // (A X)(i, j) = Σ_m A(i, m) X(m, j)
                k[(r, i + N * m)] += a[(j, m)]; // (X Aᵀ)(i, j) = Σ_m X(i, m) A(j, m)
            }
        }
    }
    let mut b = SVector::<f64, NN>::from_iterator(q.iter().map(|v| -v));
    let lu = LU::new(k);
    check_pivots(lu.u().diagonal().iter().copied())?;
    if !lu.solve_mut(&mut b) {
        return Err(LyapunovError::Singular);
    }
    let x = StateCov::from_iterator(b.iter().copied());
    if all_finite(&x) {
        Ok(x)
    } else {
        Err(LyapunovError::NonFinite)
    }
}

/// Relative Frobenius residual `‖A X + X Aᵀ + Q‖ / (2 ‖A X‖ + ‖Q‖)` (0 when the denominator
/// vanishes), the backward-error-like quantity reported by the tests.
pub fn lyapunov_residual(a: &StateCov, x: &StateCov, q: &StateCov) -> f64 {
    let ax = a * x;
    let r = ax + x * a.transpose() + q;
    let den = 2.0 * ax.norm() + q.norm();
    if den > 0.0 { r.norm() / den } else { 0.0 }
}

/// Declares an LU factorisation singular when `min |U_ii| ≤ 64 ε · max |U_ii|`, given the
/// diagonal of U.
fn check_pivots(u_diag: impl Iterator<Item = f64>) -> Result<(), LyapunovError> {
    let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
    for p in u_diag {
        lo = lo.min(p.abs());
        hi = hi.max(p.abs());
    }
    if !hi.is_finite() {
        return Err(LyapunovError::NonFinite);
    }
    if hi == 0.0 || lo <= SINGULAR_PIVOT_RATIO * hi {
        return Err(LyapunovError::Singular);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::rng::Rng;

    /// A random 6×6 with all eigenvalues in the open left half plane: a random matrix shifted
    /// left by its spectral abscissa bound plus a margin.
    fn random_hurwitz(r: &mut Rng) -> StateCov {
        let m = StateCov::from_fn(|_, _| r.normal());
        let shift = m.norm() + r.uniform(0.01, 1.0);
        m - StateCov::identity() * shift
    }

    fn random_spd(r: &mut Rng) -> StateCov {
        let l = StateCov::from_fn(|_, _| r.normal());
        l * l.transpose() + StateCov::identity() * 0.1
    }

    #[test]
    fn sym_index_is_a_bijection_onto_0_to_21() {
        let mut seen = [false; NSYM];
        for i in 0..N {
            for j in i..N {
                assert_eq!(sym_index(i, j), sym_index(j, i));
                assert!(!seen[sym_index(i, j)]);
                seen[sym_index(i, j)] = true;
            }
        }
        assert!(seen.iter().all(|&s| s));
    }

    #[test]
    fn residual_vanishes_on_random_hurwitz_systems() {
        let mut r = Rng::new(11);
        for _ in 0..200 {
            let a = random_hurwitz(&mut r);
            let q = random_spd(&mut r);
            let x = solve_lyapunov(&a, &q).unwrap();
            assert!(
                lyapunov_residual(&a, &x, &q) < 1e-13,
                "{}",
                lyapunov_residual(&a, &x, &q)
            );
            // Hurwitz A and Q ≻ 0 give X ≻ 0 (Lyapunov's theorem).
            assert!(nalgebra::Cholesky::new(x).is_some());
            let xg = solve_lyapunov_general(&a, &q).unwrap();
            assert!((x - xg).norm() <= 1e-12 * x.norm());
        }
    }

    #[test]
    fn general_solver_handles_non_symmetric_q() {
        let mut r = Rng::new(12);
        let a = random_hurwitz(&mut r);
        let q = StateCov::from_fn(|_, _| r.normal());
        let x = solve_lyapunov_general(&a, &q).unwrap();
        assert!(lyapunov_residual(&a, &x, &q) < 1e-13);
    }

    #[test]
    fn stiff_diagonal_has_closed_form() {
        // X_ij = Q_ij / -(a_i + a_j) for diagonal A, with a yaw-like rate of 8.55e5 s⁻¹.
        let d = [-0.5, -8.7, -30.6, -1.0, -1e-2, -8.55e5];
        let a = StateCov::from_diagonal(&SVector::<f64, 6>::from_row_slice(&d));
        let mut r = Rng::new(13);
        let q = random_spd(&mut r);
        let x = solve_lyapunov(&a, &q).unwrap();
        for i in 0..N {
            for j in 0..N {
                let exact = -q[(i, j)] / (d[i] + d[j]);
                assert!((x[(i, j)] - exact).abs() <= 1e-13 * exact.abs(), "{i} {j}");
            }
        }
    }

    #[test]
    fn singular_operator_is_a_typed_error() {
        // Eigenvalues 1 and −1: λ1 + λ2 = 0.
        let mut a = StateCov::identity() * -1.0;
        a[(0, 0)] = 1.0;
        let q = StateCov::identity();
        assert_eq!(solve_lyapunov(&a, &q), Err(LyapunovError::Singular));
        assert_eq!(solve_lyapunov_general(&a, &q), Err(LyapunovError::Singular));
        // A zero eigenvalue (λ + λ = 0).
        a[(0, 0)] = 0.0;
        assert_eq!(solve_lyapunov(&a, &q), Err(LyapunovError::Singular));
    }

    #[test]
    fn non_finite_is_a_typed_error() {
        let mut a = StateCov::identity() * -1.0;
        a[(2, 3)] = f64::NAN;
        let q = StateCov::identity();
        assert_eq!(solve_lyapunov(&a, &q), Err(LyapunovError::NonFinite));
        assert_eq!(
            solve_lyapunov_general(&a, &q),
            Err(LyapunovError::NonFinite)
        );
    }
}
