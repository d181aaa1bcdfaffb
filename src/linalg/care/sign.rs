//! Cold start: the matrix sign function of the 12×12 Hamiltonian (Roberts 1971, with Byers'
//! 1987 determinant scaling, as in Drake's `ContinuousAlgebraicRiccatiEquation`).
//!
//! The filter form `A P + P Aᵀ − P G P + Q = 0` is the regulator form for `Ã = Aᵀ`, whose
//! Hamiltonian is `H = [[Aᵀ, −G], [−Q, −A]]`. The stabilising P spans its stable invariant
//! subspace as `[I; P]`: `H [I; P] = [I; P] (A − P G)ᵀ`. With `W = sign(H)`, that subspace is
//! the null space of `W + I`, hence the overdetermined (12×6) linear system
//! `[W12; W22 + I] P = −[W11 + I; W21]`, solved by Householder QR in the least-squares sense.

use nalgebra::{LU, QR, SMatrix};

use super::{CareError, CareMethod, CareOptions, NoSolutionReason};
use crate::linalg::checks::{all_finite, symmetrize};
use crate::model::StateCov;

type Ham = SMatrix<f64, 12, 12>;

/// Pivot ratio of an iterate's LU below which it counts as singular: an eigenvalue of H on
/// the imaginary axis (the only way a scaled Newton sign iterate can become singular).
const SINGULAR_PIVOT_RATIO: f64 = 1e3 * f64::EPSILON;
/// Converged when the relative step `‖Z_{k+1} − Z_k‖_F / ‖Z_{k+1}‖_F` is below this...
const SIGN_TOL: f64 = 1e-10;
/// ...or when it stopped shrinking (rounding floor) after falling below this.
const SIGN_FLOOR: f64 = 1e-6;
/// Determinant scaling is switched off below this relative step, where it no longer helps
/// and would slow the final quadratic convergence (Higham, *Functions of Matrices*, §5.5).
const SCALING_OFF: f64 = 1e-2;
/// Rank threshold of the least-squares extraction (ratio of the smallest to largest |R_ii|).
const GRAPH_RANK_RATIO: f64 = 1e-12;

/// Assembles `H = [[Aᵀ, −G], [−Q, −A]]`.
fn hamiltonian(a: &StateCov, g: &StateCov, q: &StateCov) -> Ham {
    let mut h = Ham::zeros();
    h.fixed_view_mut::<6, 6>(0, 0).copy_from(&a.transpose());
    h.fixed_view_mut::<6, 6>(0, 6).copy_from(&(-g));
    h.fixed_view_mut::<6, 6>(6, 0).copy_from(&(-q));
    h.fixed_view_mut::<6, 6>(6, 6).copy_from(&(-a));
    h
}

/// `sign(H)` by the scaled Newton iteration `Z ← (Z/μ + μ Z⁻¹)/2`, `μ = |det Z|^{1/12}`.
/// Returns the sign and the iteration count.
fn matrix_sign(h: &Ham, max_iter: usize) -> Result<(Ham, usize), CareError> {
    let mut z = *h;
    let mut scale = true;
    let mut prev_step = f64::INFINITY;
    for k in 1..=max_iter {
        let lu = LU::new(z);
        let u = lu.u();
        let (mut lo, mut hi, mut log_det) = (f64::INFINITY, 0.0f64, 0.0);
        for i in 0..12 {
            let d = u[(i, i)].abs();
            lo = lo.min(d);
            hi = hi.max(d);
            log_det += d.ln();
        }
        if !hi.is_finite() {
            return Err(CareError::NonFinite);
        }
        if lo <= SINGULAR_PIVOT_RATIO * hi {
            return Err(CareError::NoStabilizingSolution {
                reason: NoSolutionReason::ImaginaryAxisEigenvalues,
            });
        }
        let zinv = lu.try_inverse().ok_or(CareError::NoStabilizingSolution {
            reason: NoSolutionReason::ImaginaryAxisEigenvalues,
        })?;
        let mu = if scale { (log_det / 12.0).exp() } else { 1.0 };
        let z_new = (z / mu + zinv * mu) * 0.5;
        if !all_finite(&z_new) {
            return Err(CareError::NonFinite);
        }
        let step = (z_new - z).norm() / z_new.norm();
        z = z_new;
        if step < SCALING_OFF {
            scale = false;
        }
        if step < SIGN_TOL || (step < SIGN_FLOOR && step > 0.5 * prev_step) {
            return Ok((z, k));
        }
        prev_step = step;
    }
    Err(CareError::NotConverged {
        method: CareMethod::MatrixSign,
        iterations: max_iter,
        residual: prev_step,
    })
}

/// Cold-start candidate P (symmetrised, not yet polished or verified) and the number of
/// sign iterations.
pub(super) fn initial_solution(
    a: &StateCov,
    g: &StateCov,
    q: &StateCov,
    opts: &CareOptions,
) -> Result<(StateCov, usize), CareError> {
    let (w, iterations) = matrix_sign(&hamiltonian(a, g, q), opts.max_sign)?;
    let id = StateCov::identity();
    let mut lhs = SMatrix::<f64, 12, 6>::zeros();
    lhs.fixed_view_mut::<6, 6>(0, 0)
        .copy_from(&w.fixed_view::<6, 6>(0, 6));
    lhs.fixed_view_mut::<6, 6>(6, 0)
        .copy_from(&(w.fixed_view::<6, 6>(6, 6) + id));
    let mut rhs = SMatrix::<f64, 12, 6>::zeros();
    rhs.fixed_view_mut::<6, 6>(0, 0)
        .copy_from(&(-(w.fixed_view::<6, 6>(0, 0) + id)));
    rhs.fixed_view_mut::<6, 6>(6, 0)
        .copy_from(&(-w.fixed_view::<6, 6>(6, 0)));
    let qr = QR::new(lhs);
    let r = qr.r();
    let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
    for i in 0..6 {
        lo = lo.min(r[(i, i)].abs());
        hi = hi.max(r[(i, i)].abs());
    }
    if lo.is_nan() || lo <= GRAPH_RANK_RATIO * hi {
        return Err(CareError::NoStabilizingSolution {
            reason: NoSolutionReason::StableSubspaceNotGraph,
        });
    }
    qr.q_tr_mul(&mut rhs);
    let top: StateCov = rhs.fixed_rows::<6>(0).into_owned();
    let p = r
        .solve_upper_triangular(&top)
        .ok_or(CareError::NoStabilizingSolution {
            reason: NoSolutionReason::StableSubspaceNotGraph,
        })?;
    if !all_finite(&p) {
        return Err(CareError::NonFinite);
    }
    Ok((symmetrize(&p), iterations))
}
