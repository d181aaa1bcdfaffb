//! Continuous algebraic Riccati equation (CARE) in **filter form** for the 6-state SDRE filter
//! (model.md §3.1, the corrected thesis eq. 4.3.11):
//!
//! ```text
//! A P + P Aᵀ − P Cᵀ S⁻¹ C P + Q = 0,   P = Pᵀ ⪰ 0,   A − P Cᵀ S⁻¹ C Hurwitz (stabilising)
//! K = P Cᵀ S⁻¹                                         (observer gain, see filter_gain)
//! ```
//!
//! **What the caller passes.** The solver knows nothing about α or the Riccati factor c:
//! - prescribed degree of stability α (model.md §3.2): pass `A + α I` as `a`; the stabilising
//!   solution then gives `Re λ(A − K C) < −α`;
//! - Riccati factor `c ∈ {1, 2}` (model.md §3.1, "Factor 2"): pass `c · S⁻¹` as `s_inv`, i.e.
//!   S already divided by c; the gain is still `K = P Cᵀ S⁻¹` with the *unscaled* S;
//! - `S` and `Q` are spectral densities (`S ≈ R_d Δt` for samples of covariance `R_d` every Δt).
//!
//! **Regulator form (duality).** `Aᵀ X + X A − X B R⁻¹ Bᵀ X + Q = 0` is the filter form with
//! `A → Aᵀ`, `C → Bᵀ`, `S → R`; [`solve_regulator_care`] does exactly that substitution.
//! The thesis's printed `Āᵀ P + P Ā` is this regulator form and has no stabilising solution for
//! the swimmer (model.md §3.1): do not use it for the estimator.
//!
//! **Method.** With `G = Cᵀ S⁻¹ C`:
//! 1. warm path: Newton–Kleinman (in correction form) from the previous solution, taken only if
//!    `A − P_prev G` is Hurwitz (checked first); 1–3 steps when A moved a little;
//! 2. cold path (no or unusable warm start, or warm Newton failure): Byers' determinant-scaled
//!    Newton iteration for the sign of the Hamiltonian `[[Aᵀ, −G], [−Q, −A]]`, P from the
//!    least-squares (QR) solution of `[W12; W22 + I] P = −[W11 + I; W21]`, symmetrised, then
//!    polished by Newton–Kleinman (usually 1–2 steps);
//! 3. verification, always, before `Ok`: relative residual ≤ `tol`, symmetry, `P ⪰ 0`
//!    (Cholesky of `P + tol‖P‖ I`), `A − P G` Hurwitz with a relative margin.
//!
//! A stabilising solution exists iff (A, C) is detectable and (A, Q^½) has no uncontrollable
//! mode on the imaginary axis. It does **not** exist for the swimmer with ρ1 = 1 (factorisation
//! A1): heading and yaw rate are then unobservable from positions (model.md §2.3). The solver
//! returns an error then, never a non-stabilising `Ok`.

mod newton;
mod sign;
#[cfg(test)]
mod swimmer_tests;
#[cfg(test)]
mod tests;
mod verify;

use nalgebra::SMatrix;

use super::checks::{all_finite, is_symmetric, symmetrize};
use crate::model::StateCov;
use verify::{closed_loop_margin, residual_with_gram, verify};

/// Tuning of [`solve_filter_care`]. The defaults suit the swimmer in internal mm·mg·s units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CareOptions {
    /// Largest accepted relative Frobenius residual (see [`care_residual`]); default 1e-9.
    pub tol: f64,
    /// Newton–Kleinman step cap, for the warm path and for the polish; default 20.
    pub max_newton: usize,
    /// Matrix-sign iteration cap (cold path); default 50 (typically 7–10 are used, about 25
    /// with Hamiltonian eigenvalues 1e-9 from the imaginary axis).
    pub max_sign: usize,
    /// Relative Hurwitz margin: the closed loop must satisfy
    /// `max Re λ(A − P G) < −stability_margin · ‖A − P G‖_F`; default 1e-12 (≈ 4500 ε). It
    /// rejects closed-loop eigenvalues that are zero up to rounding (e.g. an unobservable
    /// heading mode). With the thesis's stiff yaw (‖A‖ ≈ 8.55e5) this is ≈ 1e-6 s⁻¹, while its
    /// genuine heading decay rates go down to ≈ 2e-4 s⁻¹: do not raise it much.
    pub stability_margin: f64,
}

impl Default for CareOptions {
    fn default() -> Self {
        CareOptions {
            tol: 1e-9,
            max_newton: 20,
            max_sign: 50,
            stability_margin: 1e-12,
        }
    }
}

/// Which path produced a solution (for metrics and logs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CareMethod {
    /// Newton–Kleinman from the caller's warm start.
    NewtonKleinman,
    /// Cold start: Hamiltonian matrix sign function, then Newton–Kleinman polish.
    MatrixSign,
}

/// A verified stabilising solution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CareSolution {
    /// The solution P (symmetric, positive semi-definite).
    pub p: StateCov,
    /// The path that produced it.
    pub method: CareMethod,
    /// Matrix-sign iterations (0 on the warm path).
    pub sign_iterations: usize,
    /// Newton–Kleinman steps (warm iterations, or polish steps after the sign function).
    pub newton_steps: usize,
    /// Relative Frobenius residual of `p` (see [`care_residual`]).
    pub residual: f64,
    /// `max Re λ(A − P Cᵀ S⁻¹ C)` (< 0): the slowest closed-loop decay rate, 1/s.
    pub closed_loop_abscissa: f64,
}

/// Why no stabilising solution was returned.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum NoSolutionReason {
    /// The Hamiltonian has eigenvalues on (or numerically at) the imaginary axis: a mode on the
    /// axis is unobservable and not excited by Q, or the problem is at the edge of solvability.
    #[error("Hamiltonian has eigenvalues on the imaginary axis")]
    ImaginaryAxisEigenvalues,
    /// The stable invariant subspace of the Hamiltonian is not a graph `[I; P]`: typically
    /// (A, C) is not detectable.
    #[error("stable invariant subspace is not a graph (A, C not detectable?)")]
    StableSubspaceNotGraph,
    /// The candidate solution leaves `A − P G` unstable (or within the margin of the axis).
    #[error("closed loop not Hurwitz (spectral abscissa {abscissa:e})")]
    ClosedLoopNotHurwitz {
        /// Computed `max Re λ(A − P G)`; NaN when the eigenvalues could not be computed.
        abscissa: f64,
    },
    /// The candidate solution is not positive semi-definite.
    #[error("solution not positive semi-definite (smallest eigenvalue {min_eigenvalue:e})")]
    NotPositiveSemidefinite {
        /// Smallest eigenvalue of the candidate.
        min_eigenvalue: f64,
    },
}

/// The CARE could not be solved to a verified stabilising solution.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum CareError {
    /// There is (numerically) no stabilising solution.
    #[error("no stabilising Riccati solution: {reason}")]
    NoStabilizingSolution {
        /// The failed condition.
        reason: NoSolutionReason,
    },
    /// An iteration hit its cap or the final residual exceeds the tolerance.
    #[error("{method:?} did not converge after {iterations} iterations (residual {residual:e})")]
    NotConverged {
        /// The path that failed (the cold path is the last one tried).
        method: CareMethod,
        /// Iterations spent in the failing stage.
        iterations: usize,
        /// Relative CARE residual, or for a sign-iteration failure its last relative step.
        residual: f64,
    },
    /// A linear system inside a Newton step was numerically singular.
    #[error("singular linear system in the Riccati iteration")]
    Singular,
    /// An input or an intermediate result contains NaN or ±∞.
    #[error("non-finite input or intermediate in the Riccati solver")]
    NonFinite,
    /// Q or S⁻¹ is not symmetric (relative asymmetry above 1e-10).
    #[error("invalid input: {0}")]
    InvalidInput(&'static str),
}

/// Relative asymmetry accepted in Q and S⁻¹ (both are then symmetrised).
const INPUT_SYMMETRY_TOL: f64 = 1e-10;

/// Solves the filter-form CARE `A P + P Aᵀ − P Cᵀ S⁻¹ C P + Q = 0` for the stabilising P.
///
/// `a` is A (already `A + α I` if a degree of stability α is wanted), `c` the M×6 output
/// matrix, `s_inv` the M×M inverse measurement spectral density (already `c · S⁻¹` for a
/// Riccati factor c), `q` the process-noise spectral density (symmetric, ⪰ 0), `warm` an
/// optional previous solution. Every `Ok` is verified (see the module docs). No allocation.
pub fn solve_filter_care<const M: usize>(
    a: &StateCov,
    c: &SMatrix<f64, M, 6>,
    s_inv: &SMatrix<f64, M, M>,
    q: &StateCov,
    warm: Option<&StateCov>,
    opts: &CareOptions,
) -> Result<CareSolution, CareError> {
    if !all_finite(a) || !all_finite(c) || !all_finite(s_inv) || !all_finite(q) {
        return Err(CareError::NonFinite);
    }
    if !is_symmetric(q, INPUT_SYMMETRY_TOL) {
        return Err(CareError::InvalidInput("Q must be symmetric"));
    }
    if !is_symmetric(s_inv, INPUT_SYMMETRY_TOL) {
        return Err(CareError::InvalidInput("S⁻¹ must be symmetric"));
    }
    let g = symmetrize(&(c.transpose() * s_inv * c));
    solve_with_gram(a, &g, &symmetrize(q), warm, opts)
}

/// Regulator form `Aᵀ X + X A − X B R⁻¹ Bᵀ X + Q = 0` with `A − B R⁻¹ Bᵀ X` Hurwitz, by
/// duality: [`solve_filter_care`] with `(Aᵀ, Bᵀ, R⁻¹)`. The LQR gain is `R⁻¹ Bᵀ X`.
pub fn solve_regulator_care<const M: usize>(
    a: &StateCov,
    b: &SMatrix<f64, 6, M>,
    r_inv: &SMatrix<f64, M, M>,
    q: &StateCov,
    warm: Option<&StateCov>,
    opts: &CareOptions,
) -> Result<CareSolution, CareError> {
    solve_filter_care(&a.transpose(), &b.transpose(), r_inv, q, warm, opts)
}

/// Observer gain `K = P Cᵀ S⁻¹` (model.md §3.1). Pass the **unscaled** S⁻¹ here even when the
/// solver was given `c · S⁻¹` for a Riccati factor c.
pub fn filter_gain<const M: usize>(
    p: &StateCov,
    c: &SMatrix<f64, M, 6>,
    s_inv: &SMatrix<f64, M, M>,
) -> SMatrix<f64, 6, M> {
    p * c.transpose() * s_inv
}

/// Relative Frobenius residual of a candidate P:
/// `‖A P + P Aᵀ − P G P + Q‖ / (2‖A P‖ + ‖P G P‖ + ‖Q‖)`, with `G = Cᵀ S⁻¹ C` (0 when the
/// denominator vanishes), after symmetrising G and Q exactly as the solver does, so that it
/// reproduces [`CareSolution::residual`]. A backward-error-like measure; the rounding floor is
/// about ε·κ, i.e. 1e-16…1e-12 depending on the conditioning (large ‖P‖ ‖G‖ raises it).
pub fn care_residual<const M: usize>(
    a: &StateCov,
    c: &SMatrix<f64, M, 6>,
    s_inv: &SMatrix<f64, M, M>,
    q: &StateCov,
    p: &StateCov,
) -> f64 {
    let g = symmetrize(&(c.transpose() * s_inv * c));
    residual_with_gram(a, &g, &symmetrize(q), p).1
}

/// Warm path first when usable, else (or on its failure) the cold path; then verification.
fn solve_with_gram(
    a: &StateCov,
    g: &StateCov,
    q: &StateCov,
    warm: Option<&StateCov>,
    opts: &CareOptions,
) -> Result<CareSolution, CareError> {
    if let Some(p0) = warm.filter(|p| all_finite(*p)).map(symmetrize)
        && closed_loop_margin(a, g, &p0, opts).is_ok()
        && let Ok(it) = newton::iterate(a, g, q, p0, opts)
        && let Ok(abscissa) = verify(a, g, q, &it, CareMethod::NewtonKleinman, opts)
    {
        return Ok(CareSolution {
            p: it.p,
            method: CareMethod::NewtonKleinman,
            sign_iterations: 0,
            newton_steps: it.steps,
            residual: it.residual,
            closed_loop_abscissa: abscissa,
        });
    }
    let (p0, sign_iterations) = sign::initial_solution(a, g, q, opts)?;
    // Polish only from a stabilising start: Newton–Kleinman from a non-stabilising P would
    // converge to a non-stabilising solution (or diverge).
    closed_loop_margin(a, g, &p0, opts)?;
    let it = newton::iterate(a, g, q, p0, opts)?;
    let abscissa = verify(a, g, q, &it, CareMethod::MatrixSign, opts)?;
    Ok(CareSolution {
        p: it.p,
        method: CareMethod::MatrixSign,
        sign_iterations,
        newton_steps: it.steps,
        residual: it.residual,
        closed_loop_abscissa: abscissa,
    })
}
