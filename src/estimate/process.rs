//! Discretisation of the linearised error dynamics over one frame: Φ = e^{AΔt} and the
//! discrete process noise Q_d = ∫₀^Δt e^{As} Q_c e^{Aᵀs} ds (model.md §3.3).
//!
//! Van Loan's block exponential `expm([[−A, Q_c], [0, Aᵀ]]Δt)` is the textbook route, but it
//! contains e^{+aΔt} for the yaw mode, which overflows with the thesis's Nv3 (aΔt ≈ 28 500;
//! see the test below). Instead the integral is split:
//! - the yaw-rate noise (the only stiff direction) is integrated in closed form through the
//!   exact yaw block `[[1, (1−e^{−aΔt})/a], [0, e^{−aΔt}]]`;
//! - everything else uses Simpson's rule with Φ(Δt/2), which is exact for the integrator
//!   chains (position from velocity noise grows as Δt³/3).
//!
//! Φ itself comes from the scaled Taylor exponential of [`crate::model::expm`], which handles
//! the stiff entry (‖AΔt‖ ≈ 3e4 needs about 16 squarings) on the stack and also yields
//! ∫₀^Δt e^{As} ds for the calibration sensitivities.

use crate::model::StateCov;

/// Process-noise spectral densities in internal units (diagonal of Q_c).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProcessNoise {
    /// [x, ẋ, y, ẏ, φ, φ̇] spectral densities (mm²/s, mm²/s³, …, rad²/s³).
    pub diag: [f64; 6],
}

/// Φ and Q_d for one interval.
#[derive(Debug, Clone, Copy)]
pub struct Discretized {
    /// State transition Φ = e^{AΔt}.
    pub phi: StateCov,
    /// ∫₀^Δt e^{As} ds: maps a constant perturbation of the dynamics (a calibrated gain's
    /// ∂f/∂θ) to the state at the end of the interval.
    pub integral: StateCov,
    /// Discrete process-noise covariance.
    pub qd: StateCov,
}

/// Computes Φ and Q_d for the linearisation `a` over `dt` (dt > 0, finite `a`).
pub fn discretize(a: &StateCov, noise: &ProcessNoise, dt: f64) -> Discretized {
    let (half, psi_half) = crate::model::expm::exp_and_phi1(&(a * (0.5 * dt)));
    let phi = half * half;
    // dt φ1(A dt) = (dt/2) (I + e^{A dt/2}) φ1(A dt/2).
    let integral = (StateCov::identity() + half) * psi_half * (0.5 * dt);
    let mut q = StateCov::from_diagonal(&noise.diag.into());
    let q_w = q[(5, 5)];
    q[(5, 5)] = 0.0;
    let qd_simpson =
        (q + 4.0 * half * q * half.transpose() + phi * q * phi.transpose()) * (dt / 6.0);
    let mut qd = qd_simpson;
    // Closed-form yaw block for the φ̇ noise, with a = −A[5,5] (> 0 for a damped yaw).
    add_yaw_noise(&mut qd, -a[(5, 5)], q_w, dt);
    Discretized { phi, integral, qd }
}

/// Adds the closed-form contribution of yaw-rate noise `q_w` with damping rate `a` (1/s).
pub fn add_yaw_noise(qd: &mut StateCov, a: f64, q_w: f64, dt: f64) {
    let (pp, pw, ww) = yaw_noise(a, q_w, dt);
    qd[(4, 4)] += pp;
    qd[(4, 5)] += pw;
    qd[(5, 4)] += pw;
    qd[(5, 5)] += ww;
}

/// ∫₀^Δt g(s) g(s)ᵀ q ds with g(s) = [(1−e^{−as})/a, e^{−as}] (heading, yaw rate).
fn yaw_noise(a: f64, q: f64, dt: f64) -> (f64, f64, f64) {
    let x = a * dt;
    if x.abs() < 1e-4 {
        // Series in a: undamped limit g = [s, 1].
        return (q * dt.powi(3) / 3.0, q * dt * dt / 2.0, q * dt);
    }
    let e1 = -(-x).exp_m1(); // 1 − e^{−aΔt}
    let e2 = -(-2.0 * x).exp_m1(); // 1 − e^{−2aΔt}
    let ww = q * e2 / (2.0 * a);
    let pw = q / a * (e1 / a - e2 / (2.0 * a));
    let pp = q / (a * a) * (dt - 2.0 * e1 / a + e2 / (2.0 * a));
    (pp, pw, ww)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{GeneralizedForce, State, SwimmerParams, jacobian};
    use nalgebra::SMatrix;

    fn van_loan(a: &StateCov, q: &StateCov, dt: f64) -> (StateCov, StateCov) {
        let mut m = SMatrix::<f64, 12, 12>::zeros();
        m.fixed_view_mut::<6, 6>(0, 0).copy_from(&(-a));
        m.fixed_view_mut::<6, 6>(0, 6).copy_from(q);
        m.fixed_view_mut::<6, 6>(6, 6).copy_from(&a.transpose());
        let e = (m * dt).exp();
        let phi = e.fixed_view::<6, 6>(6, 6).transpose();
        let qd = phi * e.fixed_view::<6, 6>(0, 6);
        (phi, qd)
    }

    const NOISE: ProcessNoise = ProcessNoise {
        diag: [1e-6, 0.3, 1e-6, 0.3, 1e-6, 2.0],
    };

    #[test]
    fn matches_van_loan_where_van_loan_is_representable() {
        let p = SwimmerParams::default_preset().to_plant();
        let q = State::new(3.6, 0.4, 1.7, 0.2, 0.8, 0.25);
        let a = jacobian(&p, &q, GeneralizedForce::new(3.4, 0.9));
        let dt = 1.0 / 30.0;
        let d = discretize(&a, &NOISE, dt);
        let (phi, qd) = van_loan(&a, &StateCov::from_diagonal(&NOISE.diag.into()), dt);
        assert!((d.phi - phi).abs().max() < 1e-10 * phi.abs().max());
        for i in 0..6 {
            let rel = (d.qd[(i, i)] - qd[(i, i)]).abs() / qd[(i, i)];
            assert!(
                rel < 0.02,
                "Q_d[{i},{i}] = {} vs Van Loan {} ({rel})",
                d.qd[(i, i)],
                qd[(i, i)]
            );
        }
        assert!((d.qd - d.qd.transpose()).abs().max() < 1e-15);
    }

    #[test]
    fn stiff_yaw_is_finite_where_van_loan_overflows() {
        let p = SwimmerParams::thesis().to_plant();
        let q = State::new(3.6, 0.4, 1.7, 0.2, 0.8, 0.25);
        let a = jacobian(&p, &q, GeneralizedForce::new(0.656, 2980.0));
        let dt = 1.0 / 30.0;
        let (_, qd_vl) = van_loan(&a, &StateCov::from_diagonal(&NOISE.diag.into()), dt);
        assert!(
            qd_vl.iter().any(|v| !v.is_finite()),
            "Van Loan was expected to overflow here"
        );
        let d = discretize(&a, &NOISE, dt);
        assert!(d.phi.iter().chain(d.qd.iter()).all(|v| v.is_finite()));
        let rate = -a[(5, 5)]; // Nv3/I0 plus the yaw friction stiffness
        assert!(rate > 8e5);
        // Stationary yaw-rate variance q/(2a) and Φ66 = e^{−aΔt} = 0.
        assert!((d.qd[(5, 5)] - 2.0 / (2.0 * rate)).abs() < 1e-12);
        assert!(d.phi[(5, 5)].abs() < 1e-300);
        assert!((d.phi[(4, 5)] - 1.0 / rate).abs() < 1e-12);
        assert!(d.qd.cholesky().is_some());
    }
}
