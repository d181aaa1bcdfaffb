//! Acceptance test of every solution, and the residual it is based on.

use super::{CareError, CareMethod, CareOptions, NoSolutionReason, newton};
use crate::linalg::checks::{
    all_finite, is_positive_semidefinite, is_symmetric, spectral_abscissa,
};
use crate::model::StateCov;

/// Residual matrix `A P + P Aᵀ − P G P + Q` and its relative Frobenius norm.
pub(super) fn residual_with_gram(
    a: &StateCov,
    g: &StateCov,
    q: &StateCov,
    p: &StateCov,
) -> (StateCov, f64) {
    let ap = a * p;
    let pgp = p * g * p;
    let r = ap + ap.transpose() - pgp + q;
    let den = 2.0 * ap.norm() + pgp.norm() + q.norm();
    let rel = if den > 0.0 { r.norm() / den } else { 0.0 };
    (r, rel)
}

/// `max Re λ(A − P G)` if it is below `−margin · ‖A − P G‖_F`, else the typed failure.
pub(super) fn closed_loop_margin(
    a: &StateCov,
    g: &StateCov,
    p: &StateCov,
    opts: &CareOptions,
) -> Result<f64, CareError> {
    let acl = a - p * g;
    match spectral_abscissa(&acl) {
        Some(s) if s < -opts.stability_margin * acl.norm() => Ok(s),
        s => Err(CareError::NoStabilizingSolution {
            reason: NoSolutionReason::ClosedLoopNotHurwitz {
                abscissa: s.unwrap_or(f64::NAN),
            },
        }),
    }
}

/// The acceptance test of every `Ok`: finite, residual ≤ tol, symmetric, ⪰ 0, stabilising.
/// Returns the closed-loop spectral abscissa.
pub(super) fn verify(
    a: &StateCov,
    g: &StateCov,
    q: &StateCov,
    it: &newton::Iterate,
    method: CareMethod,
    opts: &CareOptions,
) -> Result<f64, CareError> {
    let p = &it.p;
    if !all_finite(p) {
        return Err(CareError::NonFinite);
    }
    // Recomputed rather than trusted from the iteration.
    let (_, residual) = residual_with_gram(a, g, q, p);
    if residual.is_nan() || residual > opts.tol || !is_symmetric(p, 1e-12) {
        return Err(CareError::NotConverged {
            method,
            iterations: it.steps,
            residual,
        });
    }
    if !is_positive_semidefinite(p, opts.tol) {
        let min_eigenvalue = p.symmetric_eigenvalues().min();
        return Err(CareError::NoStabilizingSolution {
            reason: NoSolutionReason::NotPositiveSemidefinite { min_eigenvalue },
        });
    }
    closed_loop_margin(a, g, p, opts)
}
