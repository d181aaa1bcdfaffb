//! Dense linear algebra for the 6-state estimator: the continuous Lyapunov equation and
//! structural checks on covariances.
//!
//! Everything is fixed-size nalgebra (`SMatrix`, on the stack): no heap allocation, no I/O,
//! typed errors.

pub mod checks;
pub mod lyapunov;

pub use checks::{
    all_finite, is_hurwitz, is_positive_definite, is_positive_semidefinite, is_symmetric,
    spectral_abscissa, symmetrize,
};
pub use lyapunov::{LyapunovError, lyapunov_residual, solve_lyapunov, solve_lyapunov_general};
