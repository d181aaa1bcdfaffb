//! Stiff-safe propagation of the plant over one zero-order-hold interval (model.md §3.3).
//!
//! The yaw subsystem (φ, φ̇) does not depend on the translation, so it is advanced first with
//! an exponential Rosenbrock–Euler step, exact for the linear yaw damping however stiff
//! (the thesis's Nv3 gives Nv3/I0 ≈ 8.6e5 s⁻¹, i.e. λΔt ≈ 28 500 at 30 Hz, where an explicit
//! step explodes) and second-order accurate for the smoothed yaw friction. The translation
//! (ẍ, ÿ) is then integrated with classical RK4 on substeps, with φ taken from the yaw
//! solution at each stage time. Substeps bound λh for the friction stiffness near zero
//! velocity ((Yv2 + Ffr2/v_eps)/m ≈ 1e3 s⁻¹ for the default parameters).

use super::{GeneralizedForce, Plant, State, dynamics::smooth_sign};

/// φ1(z) = (e^z − 1)/z and φ2(z) = (e^z − 1 − z)/z², accurate for small |z|.
#[inline]
fn phi12(z: f64) -> (f64, f64) {
    if z.abs() < 1e-3 {
        (1.0 + z / 2.0 + z * z / 6.0, 0.5 + z / 6.0 + z * z / 24.0)
    } else {
        let em1 = z.exp_m1();
        (em1 / z, (em1 - z) / (z * z))
    }
}

/// Advances (φ, φ̇) by `h` from (φ0, ω0) under constant torque: exponential Rosenbrock–Euler,
/// exact when there is no yaw friction (thesis eq. 3.2.3, yaw row).
#[inline]
pub fn yaw_step(p: &Plant, phi0: f64, w0: f64, torque: f64, h: f64) -> (f64, f64) {
    let (sig, dsig) = smooth_sign(w0, p.w_eps);
    let rhs = (torque - p.nv3 * w0 - p.ffr[2] * sig) / p.i0;
    let jac = -(p.nv3 + p.ffr[2] * dsig) / p.i0;
    let (f1, f2) = phi12(jac * h);
    (phi0 + h * w0 + h * h * f2 * rhs, w0 + h * f1 * rhs)
}

/// World-frame translational acceleration at heading φ and velocity (vx, vy) (model.md §1.2).
#[inline]
fn accel(p: &Plant, phi: f64, vx: f64, vy: f64, thrust: f64) -> (f64, f64) {
    let (s, c) = phi.sin_cos();
    let v1 = c * vx + s * vy;
    let v2 = -s * vx + c * vy;
    let (sig1, _) = smooth_sign(v1, p.v_eps);
    let (sig2, _) = smooth_sign(v2, p.v_eps);
    let g1 = thrust - p.ffr[0] * sig1 - p.xv1 * v1;
    let g2 = -p.ffr[1] * sig2 - p.yv2 * v2;
    ((c * g1 - s * g2) / p.m, (s * g1 + c * g2) / p.m)
}

/// Propagates `q` over `dt` under the constant generalised force `u`, with substeps no longer
/// than `max_substep`. Returns the state at `t + dt`.
pub fn propagate(p: &Plant, q: &State, u: GeneralizedForce, dt: f64, max_substep: f64) -> State {
    if dt <= 0.0 {
        return *q;
    }
    let n = (dt / max_substep).ceil().max(1.0) as usize;
    let h = dt / n as f64;
    let (mut x, mut vx, mut y, mut vy, mut phi, mut w) = (q[0], q[1], q[2], q[3], q[4], q[5]);
    for _ in 0..n {
        let (phi_mid, _) = yaw_step(p, phi, w, u.torque, 0.5 * h);
        let (phi_end, w_end) = yaw_step(p, phi, w, u.torque, h);
        // RK4 on (x, vx, y, vy) with φ(t) from the yaw solution.
        let (ax1, ay1) = accel(p, phi, vx, vy, u.force);
        let (vx2, vy2) = (vx + 0.5 * h * ax1, vy + 0.5 * h * ay1);
        let (ax2, ay2) = accel(p, phi_mid, vx2, vy2, u.force);
        let (vx3, vy3) = (vx + 0.5 * h * ax2, vy + 0.5 * h * ay2);
        let (ax3, ay3) = accel(p, phi_mid, vx3, vy3, u.force);
        let (vx4, vy4) = (vx + h * ax3, vy + h * ay3);
        let (ax4, ay4) = accel(p, phi_end, vx4, vy4, u.force);
        x += h / 6.0 * (vx + 2.0 * vx2 + 2.0 * vx3 + vx4);
        y += h / 6.0 * (vy + 2.0 * vy2 + 2.0 * vy3 + vy4);
        vx += h / 6.0 * (ax1 + 2.0 * ax2 + 2.0 * ax3 + ax4);
        vy += h / 6.0 * (ay1 + 2.0 * ay2 + 2.0 * ay3 + ay4);
        phi = phi_end;
        w = w_end;
    }
    State::new(x, vx, y, vy, phi, w)
}

/// One exponential Rosenbrock–Euler step of the full state (Hochbruck–Ostermann):
/// `q(t+h) ≈ q + h φ1(J h) f(q, u)` with `Φ = e^{Jh}` and `hφ1(Jh) = ∫₀ʰ e^{Js} ds` from one
/// scaled Taylor evaluation ([`super::expm::exp_and_phi1`]). Exact for linear
/// dynamics (the stiff yaw included), second order otherwise, L-stable; the Jacobian `jac` =
/// ∂f/∂q at q. The integral also maps a constant perturbation of f over the step to the state
/// at its end (the sensitivity to calibrated gains).
pub fn rosenbrock_step(
    p: &Plant,
    q: &State,
    u: GeneralizedForce,
    jac: &super::StateCov,
    h: f64,
) -> RosenbrockStep {
    let fq = super::dynamics::f(p, q, u);
    let (phi, psi) = super::expm::exp_and_phi1(&(jac * h));
    let integral = psi * h;
    RosenbrockStep {
        q: q + integral * fq,
        phi,
        integral,
    }
}

/// Result of [`rosenbrock_step`].
#[derive(Debug, Clone, Copy)]
pub struct RosenbrockStep {
    /// State at the end of the step.
    pub q: State,
    /// Φ = e^{Jh}.
    pub phi: super::StateCov,
    /// ∫₀ʰ e^{Js} ds = h φ1(Jh).
    pub integral: super::StateCov,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::SwimmerParams;

    /// Yaw step response against the analytic solution with the thesis's Nv3 at Δt = 1/30 s.
    #[test]
    fn yaw_step_response_matches_analytic_solution_with_thesis_nv3() {
        let mut params = SwimmerParams::thesis();
        params.friction = [0.0; 3];
        let p = params.to_plant();
        let a = p.nv3 / p.i0;
        assert!(a * (1.0 / 30.0) > 2.0e4, "the case must be stiff");
        let tau = 2980.0; // nN·mm, the thesis circle torque
        let w_ss = tau / p.nv3;
        let dt = 1.0 / 30.0;
        let mut q = State::new(0.0, 0.0, 0.0, 0.0, 0.2, 0.0);
        for k in 1..=90 {
            q = propagate(&p, &q, GeneralizedForce::new(0.0, tau), dt, dt);
            let t = k as f64 * dt;
            let phi_exact = 0.2 + w_ss * t - w_ss * (1.0 - (-a * t).exp()) / a;
            assert!(
                (q[5] - w_ss).abs() < 1e-12 * w_ss,
                "ω = {} vs {}",
                q[5],
                w_ss
            );
            assert!(
                (q[4] - phi_exact).abs() < 1e-12,
                "φ = {} vs {}",
                q[4],
                phi_exact
            );
        }
    }

    #[test]
    fn yaw_transient_is_exact_for_default_parameters_without_friction() {
        let mut params = SwimmerParams::default_preset();
        params.friction = [0.0; 3];
        let p = params.to_plant();
        let a = p.nv3 / p.i0;
        let (tau, w0, dt) = (0.944, -0.3, 1.0 / 30.0);
        let w_ss = tau / p.nv3;
        let q = propagate(
            &p,
            &State::new(0.0, 0.0, 0.0, 0.0, 1.0, w0),
            GeneralizedForce::new(0.0, tau),
            dt,
            dt,
        );
        let e = (-a * dt).exp();
        assert!((q[5] - (w_ss + (w0 - w_ss) * e)).abs() < 1e-12);
        assert!((q[4] - (1.0 + w_ss * dt + (w0 - w_ss) * (1.0 - e) / a)).abs() < 1e-12);
    }

    /// Straight-line surge with no friction: v(t) = F/X (1 − e^{−X t/m}) in closed form.
    #[test]
    fn surge_acceleration_matches_closed_form() {
        let mut params = SwimmerParams::default_preset();
        params.friction = [0.0; 3];
        let p = params.to_plant();
        let (f, phi) = (0.656, 0.7);
        let mut q = State::new(1.0, 0.0, 2.0, 0.0, phi, 0.0);
        let dt = 1.0 / 30.0;
        for _ in 0..30 {
            q = propagate(&p, &q, GeneralizedForce::new(f, 0.0), dt, 1.0 / 600.0);
        }
        let t = 1.0;
        let k = p.xv1 / p.m;
        let v = f / p.xv1 * (1.0 - (-k * t).exp());
        let s = f / p.xv1 * (t - (1.0 - (-k * t).exp()) / k);
        assert!((q[1] - v * phi.cos()).abs() < 1e-9);
        assert!((q[3] - v * phi.sin()).abs() < 1e-9);
        assert!((q[0] - 1.0 - s * phi.cos()).abs() < 1e-9);
        assert!((q[2] - 2.0 - s * phi.sin()).abs() < 1e-9);
    }
}
