//! Dense linear algebra for the 6-state estimator: the filter-form continuous algebraic
//! Riccati equation (CARE) of the SDRE filter (model.md §3.1, thesis eq. 4.3.11 corrected),
//! the continuous Lyapunov equation, and structural checks on covariances.
//!
//! Everything is fixed-size nalgebra (`SMatrix`, on the stack): no heap allocation, no I/O,
//! typed errors. See [`care`] for the solver, its verification and the numerical caveats.

pub mod care;
pub mod checks;
pub mod lyapunov;

pub use care::{
    CareError, CareMethod, CareOptions, CareSolution, NoSolutionReason, care_residual, filter_gain,
    solve_filter_care, solve_regulator_care,
};
pub use checks::{
    all_finite, is_hurwitz, is_positive_definite, is_positive_semidefinite, is_symmetric,
    spectral_abscissa, symmetrize,
};
pub use lyapunov::{LyapunovError, lyapunov_residual, solve_lyapunov, solve_lyapunov_general};
