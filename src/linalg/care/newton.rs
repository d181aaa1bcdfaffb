//! Newton–Kleinman iteration for the filter-form CARE, in correction form.
//!
//! With `R(P) = A P + P Aᵀ − P G P + Q` and `A_k = A − P_k G`, the Newton step solves the
//! Lyapunov equation `A_k Δ + Δ A_kᵀ + R(P_k) = 0` and sets `P_{k+1} = P_k + Δ`. This is
//! Kleinman's iteration `A_k P_{k+1} + P_{k+1} A_kᵀ + Q + P_k G P_k = 0` rewritten so that the
//! small correction, not the whole P, is computed: better final accuracy when polishing.
//! From a stabilising P_0 all iterates are stabilising and convergence is quadratic
//! (Kleinman 1968), given (A, Q^½) stabilisable in the dual sense.

use super::verify::residual_with_gram;
use super::{CareError, CareOptions};
use crate::linalg::checks::{all_finite, symmetrize};
use crate::linalg::lyapunov::{LyapunovError, solve_lyapunov};
use crate::model::StateCov;

/// Result of the iteration: the last iterate, its relative residual and the step count.
#[derive(Debug, Clone, Copy)]
pub(super) struct Iterate {
    pub p: StateCov,
    pub residual: f64,
    pub steps: usize,
}

/// Runs Newton steps from `p0` until the relative residual is below `tol / 100`, or it is
/// below `tol` but shrank by less than 10× in the last step (the rounding floor of an
/// ill-conditioned problem), or `max_newton` steps were taken. Whether
/// the result is acceptable is decided by the caller's verification.
pub(super) fn iterate(
    a: &StateCov,
    g: &StateCov,
    q: &StateCov,
    p0: StateCov,
    opts: &CareOptions,
) -> Result<Iterate, CareError> {
    let target = opts.tol * 1e-2;
    let mut p = p0;
    let (mut r, mut res) = residual_with_gram(a, g, q, &p);
    let mut steps = 0;
    while res > target && steps < opts.max_newton {
        let acl = a - p * g;
        let delta = solve_lyapunov(&acl, &r).map_err(|e| match e {
            LyapunovError::Singular => CareError::Singular,
            LyapunovError::NonFinite => CareError::NonFinite,
        })?;
        let p_new = symmetrize(&(p + delta));
        if !all_finite(&p_new) {
            return Err(CareError::NonFinite);
        }
        let (r_new, res_new) = residual_with_gram(a, g, q, &p_new);
        steps += 1;
        if res_new <= opts.tol && res_new > 0.1 * res {
            // Acceptable and no longer converging quadratically: the rounding floor. Keep
            // the better of the last two iterates.
            if res_new < res {
                p = p_new;
                res = res_new;
            }
            break;
        }
        p = p_new;
        r = r_new;
        res = res_new;
    }
    Ok(Iterate {
        p,
        residual: res,
        steps,
    })
}
