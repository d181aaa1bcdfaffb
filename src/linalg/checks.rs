//! Cheap structural predicates on square matrices, shared by the Riccati solver and the
//! estimators (covariance sanity checks). Generic over the dimension so that a reduced
//! 5-state model (model.md §3.3, "model reduction") can use them too.

use nalgebra::{Cholesky, SMatrix, Schur};

use crate::model::StateCov;

/// `(P + Pᵀ) / 2`: the nearest symmetric matrix in the Frobenius norm.
pub fn symmetrize<const N: usize>(p: &SMatrix<f64, N, N>) -> SMatrix<f64, N, N> {
    (p + p.transpose()) * 0.5
}

/// True when `‖P − Pᵀ‖_F ≤ tol · ‖P‖_F` (relative symmetry) and every entry is finite.
///
/// The zero matrix is symmetric for any `tol ≥ 0`.
pub fn is_symmetric<const N: usize>(p: &SMatrix<f64, N, N>, tol: f64) -> bool {
    if !all_finite(p) {
        return false;
    }
    (p - p.transpose()).norm() <= tol * p.norm()
}

/// True when `P` is symmetric positive definite, decided by a Cholesky factorisation.
///
/// Only the lower triangle is read by the factorisation, so the caller should have checked
/// (or enforced) symmetry; non-finite entries give `false`.
pub fn is_positive_definite<const N: usize>(p: &SMatrix<f64, N, N>) -> bool {
    all_finite(p) && Cholesky::new(*p).is_some()
}

/// [`is_positive_definite`] for a `P` whose rows and columns outside `include` are decoupled
/// unit placeholders (zero off the diagonal, a positive diagonal), as the filter keeps the
/// gains it does not calibrate: the factorisation then runs on the included block only. A `P`
/// without that structure is factorised whole.
pub fn is_positive_definite_on<const N: usize>(
    p: &SMatrix<f64, N, N>,
    include: &[bool; N],
) -> bool {
    let decoupled = (0..N).filter(|&i| !include[i]).all(|i| {
        p[(i, i)] > 0.0
            && p[(i, i)].is_finite()
            && (0..N).all(|j| j == i || (p[(i, j)] == 0.0 && p[(j, i)] == 0.0))
    });
    if !decoupled {
        return is_positive_definite(p);
    }
    // LDLᵀ over the included rows (P is PD iff every pivot d is positive); an excluded row of
    // L is e_i, which adds nothing to any other, so its entries stay zero. A NaN or infinite
    // entry makes some pivot NaN or −∞, or is an infinite diagonal, which is checked.
    let mut l = SMatrix::<f64, N, N>::zeros();
    let mut d = [0.0f64; N];
    let mut inv_d = [0.0f64; N];
    for r in 0..N {
        if !include[r] {
            continue;
        }
        for c in 0..r {
            if !include[c] {
                continue;
            }
            let mut sum = p[(r, c)];
            for k in 0..c {
                sum -= l[(r, k)] * d[k] * l[(c, k)];
            }
            l[(r, c)] = sum * inv_d[c];
        }
        let mut pivot = p[(r, r)];
        for k in 0..r {
            pivot -= l[(r, k)] * d[k] * l[(r, k)];
        }
        // Also false for NaN.
        if !(pivot > 0.0 && p[(r, r)].is_finite()) {
            return false;
        }
        d[r] = pivot;
        inv_d[r] = 1.0 / pivot;
    }
    true
}

/// True when `P + δ I` is positive definite with `δ = rtol · max(‖P‖_F, f64::MIN_POSITIVE)`:
/// positive semi-definite up to a relative rounding allowance `rtol` (e.g. 1e-9).
pub fn is_positive_semidefinite<const N: usize>(p: &SMatrix<f64, N, N>, rtol: f64) -> bool {
    let delta = rtol * p.norm().max(f64::MIN_POSITIVE);
    let shifted = p + SMatrix::<f64, N, N>::identity() * delta;
    is_positive_definite(&shifted)
}

/// True when every entry is finite (no NaN, no ±∞).
pub fn all_finite<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> bool {
    m.iter().all(|v| v.is_finite())
}

/// Iteration cap of the real Schur QR iteration (typically 2–4 sweeps per eigenvalue).
const SCHUR_MAX_ITER: usize = 2000;

/// Spectral abscissa `max_i Re λ_i(M)` of a 6×6 matrix, from the real Schur form after a
/// Parlett–Reinsch balancing (which keeps the eigenvalues and improves their accuracy for
/// badly scaled matrices such as the stiff yaw block, 8.55e5 s⁻¹, of the thesis preset).
///
/// `None` when `M` has non-finite entries or the QR iteration fails to converge.
pub fn spectral_abscissa(m: &StateCov) -> Option<f64> {
    if !all_finite(m) {
        return None;
    }
    let mut b = *m;
    nalgebra::linalg::balancing::balance_parlett_reinsch(&mut b);
    let schur = Schur::try_new(b, f64::EPSILON, SCHUR_MAX_ITER)?;
    let s = schur
        .complex_eigenvalues()
        .iter()
        .map(|z| z.re)
        .fold(f64::NEG_INFINITY, f64::max);
    s.is_finite().then_some(s)
}

/// True when every eigenvalue of `M` has a strictly negative real part (as computed; see
/// [`spectral_abscissa`]). Conservative: a failed eigenvalue computation gives `false`.
///
/// Cost: one 6×6 real Schur decomposition, a few µs. A margin-aware test is
/// `spectral_abscissa(m).is_some_and(|s| s < -margin)`.
pub fn is_hurwitz(m: &StateCov) -> bool {
    spectral_abscissa(m).is_some_and(|s| s < 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    #[test]
    fn symmetrize_gives_symmetric_and_keeps_symmetric_part() {
        let p = Matrix3::new(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 10.0);
        let s = symmetrize(&p);
        assert_eq!(s, s.transpose());
        assert_eq!(s[(0, 1)], 3.0);
        assert!(is_symmetric(&s, 0.0));
        assert!(!is_symmetric(&p, 1e-3));
        assert!(is_symmetric(&Matrix3::zeros(), 0.0));
    }

    #[test]
    fn symmetry_rejects_non_finite() {
        let mut p = Matrix3::identity();
        p[(1, 1)] = f64::NAN;
        assert!(!is_symmetric(&p, 1.0));
        assert!(!is_positive_definite(&p));
    }

    #[test]
    fn definiteness_on_the_included_block_agrees_with_the_whole() {
        let mut r = crate::sim::rng::Rng::new(3);
        let mut seen = [0; 2];
        for trial in 0..400 {
            let mut p = nalgebra::Matrix5::<f64>::zeros();
            for i in 0..5 {
                for j in 0..=i {
                    let v = r.uniform(-1.0, 1.0);
                    p[(i, j)] = v;
                    p[(j, i)] = v;
                }
                p[(i, i)] += r.uniform(0.0, 2.5);
            }
            let include = [true, true, trial % 2 == 0, true, trial % 3 != 0];
            for i in 0..5 {
                if !include[i] {
                    p.row_mut(i).fill(0.0);
                    p.column_mut(i).fill(0.0);
                    p[(i, i)] = 1.0;
                }
            }
            let whole = is_positive_definite(&p);
            seen[usize::from(whole)] += 1;
            assert_eq!(
                is_positive_definite_on(&p, &include),
                whole,
                "trial {trial}: {p}"
            );
            // Without the placeholder structure the whole matrix decides.
            if !include[2] {
                let mut q = p;
                q[(2, 2)] = -1.0;
                assert!(!is_positive_definite_on(&q, &include));
                q[(2, 2)] = 1.0;
                q[(2, 0)] = 5.0;
                q[(0, 2)] = 5.0;
                assert_eq!(
                    is_positive_definite_on(&q, &include),
                    is_positive_definite(&q)
                );
            }
        }
        assert!(
            seen[0] > 20 && seen[1] > 20,
            "both outcomes drawn: {seen:?}"
        );
        let mut nan = nalgebra::Matrix5::<f64>::identity();
        nan[(4, 4)] = f64::NAN;
        assert!(!is_positive_definite_on(
            &nan,
            &[true, true, true, true, false]
        ));
    }

    #[test]
    fn definiteness() {
        let spd = Matrix3::new(4.0, 1.0, 0.0, 1.0, 3.0, 0.5, 0.0, 0.5, 2.0);
        assert!(is_positive_definite(&spd));
        let psd = Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, 0.0, 2.0));
        assert!(!is_positive_definite(&psd));
        assert!(is_positive_semidefinite(&psd, 1e-12));
        let indefinite = Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, -1e-3, 2.0));
        assert!(!is_positive_semidefinite(&indefinite, 1e-9));
        assert!(is_positive_semidefinite(&Matrix3::zeros(), 1e-9));
    }

    #[test]
    fn hurwitz_test_on_known_spectra() {
        // Stiff but stable: eigenvalues -8.55e5, -1, a complex pair -0.01 ± 2i, -3, -7.
        let mut m = StateCov::from_diagonal(&nalgebra::SVector::<f64, 6>::from_row_slice(&[
            -8.55e5, -1.0, -0.01, -0.01, -3.0, -7.0,
        ]));
        m[(2, 3)] = 2.0;
        m[(3, 2)] = -2.0;
        m[(0, 5)] = 1e3;
        let s = spectral_abscissa(&m).unwrap();
        assert!((s + 0.01).abs() < 1e-9, "{s}");
        assert!(is_hurwitz(&m));
        // Move the complex pair onto the imaginary axis, then just across it.
        m[(2, 2)] = 0.0;
        m[(3, 3)] = 0.0;
        assert!(!is_hurwitz(&m));
        m[(2, 2)] = 1e-6;
        m[(3, 3)] = 1e-6;
        assert!(!is_hurwitz(&m));
        m[(0, 0)] = f64::NAN;
        assert_eq!(spectral_abscissa(&m), None);
        assert!(!is_hurwitz(&m));
    }
}
