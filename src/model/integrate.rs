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
    rosenbrock_step_from(q, &super::dynamics::f(p, q, u), jac, h)
}

/// [`rosenbrock_step`] from f(q, u) already evaluated (e.g. by
/// [`super::dynamics::f_and_jacobian`], which shares the trigonometric and friction terms).
pub fn rosenbrock_step_from(
    q: &State,
    fq: &State,
    jac: &super::StateCov,
    h: f64,
) -> RosenbrockStep {
    let (phi, psi) = super::expm::exp_and_phi1(&(jac * h));
    let integral = psi * h;
    RosenbrockStep {
        q: q + integral * fq,
        phi,
        integral,
    }
}

/// φ1(z)..φ4(z), φ_k(z) = Σ_{j≥0} z^j/(j+k)! (so ∫₀ᵗ e^{λ(t−s)} s^{k−1}/(k−1)! ds = t^k φ_k(λt)):
/// Taylor below |z| = 1 (truncation < 1e-16), else the recurrence φ_{k+1} = (φ_k − 1/k!)/z
/// from e^z (at most ≈ 1.5 digits lost at |z| = 1).
#[inline]
fn phi1234(z: f64) -> [f64; 4] {
    if z.abs() < 1.0 {
        // 1/n! for n = 1..=20.
        const INV_FACT: [f64; 21] = {
            let mut t = [1.0; 21];
            let mut n = 1;
            while n < 21 {
                t[n] = t[n - 1] / n as f64;
                n += 1;
            }
            t
        };
        let mut out = [0.0; 4];
        for (k, o) in out.iter_mut().enumerate() {
            // Σ_{j=0}^{16} z^j/(j+k+1)! by Horner.
            let mut acc = INV_FACT[k + 17];
            for j in (0..17).rev() {
                acc = acc * z + INV_FACT[j + k + 1];
            }
            *o = acc;
        }
        out
    } else {
        let p1 = z.exp_m1() / z;
        let p2 = (p1 - 1.0) / z;
        let p3 = (p2 - 0.5) / z;
        let p4 = (p3 - 1.0 / 6.0) / z;
        [p1, p2, p3, p4]
    }
}

/// The linearised dynamics `δż = f + J δz` over one step, solved through the Jacobian's block
/// structure (model.md §4) with scalar φ-functions instead of 6×6 matrix functions, for the
/// UKF's sigma points: the yaw pair (φ, φ̇) is autonomous, the velocity block
/// `V = −R diag(d1, d2) Rᵀ / m` is diagonal in the body frame, the velocities feel the heading
/// through one column, and the positions integrate the velocities. The yaw part is solved
/// exactly, each body-frame velocity exactly under the heading increment δφ(s) taken as the
/// quadratic through its values at 0, h/2 and h (∫ e^{λ(h−s)} sᵏ ds in closed form), and the
/// positions by one more integral. The quadratic is the only departure from the matrix
/// exponential (δφ(s) is smooth apart from the stiff yaw's boundary layer of width I0/Nv3);
/// `structured_flow_matches_the_matrix_exponential` checks the two.
#[derive(Debug, Clone, Copy)]
pub struct LinearFlow {
    h: f64,
    f: State,
    /// a = J₅₅ and φ1(ah), φ2(ah), φ2(ah/2).
    a: f64,
    yaw: [f64; 3],
    /// Rotation to the body frame of the linearisation point (sin, cos).
    sc: (f64, f64),
    /// λ_i h and φ1..φ4 of it for the two body-frame velocity eigenvalues.
    lambda_h: [f64; 2],
    vel: [[f64; 4]; 2],
    /// Heading column of the velocity rows, body frame.
    k: [f64; 2],
}

impl LinearFlow {
    /// The flow of the model linearised at (q, u) over `h`.
    pub fn new(p: &Plant, q: &State, u: GeneralizedForce, h: f64) -> Self {
        let (f, jac) = super::dynamics::f_and_jacobian(p, q, u);
        let a = jac[(5, 5)];
        let [a1, a2, _, _] = phi1234(a * h);
        let [_, m2, _, _] = phi1234(0.5 * a * h);
        let (s, c) = q[4].sin_cos();
        let (jxx, jxy, jyy) = (jac[(1, 1)], jac[(1, 3)], jac[(3, 3)]);
        let l1 = c * c * jxx + 2.0 * s * c * jxy + s * s * jyy;
        let l2 = s * s * jxx - 2.0 * s * c * jxy + c * c * jyy;
        LinearFlow {
            h,
            f,
            a,
            yaw: [a1, a2, m2],
            sc: (s, c),
            lambda_h: [l1 * h, l2 * h],
            vel: [phi1234(l1 * h), phi1234(l2 * h)],
            k: [
                c * jac[(1, 4)] + s * jac[(3, 4)],
                -s * jac[(1, 4)] + c * jac[(3, 4)],
            ],
        }
    }

    /// The yaw damping rate −J₅₅ of the linearisation.
    pub fn yaw_damping(&self) -> f64 {
        -self.a
    }

    /// δz(h) from δz(0) = `z0`, with the constant forcing f(q, u) if `forced` (else the
    /// homogeneous flow: `e^{Jh} z0`).
    pub fn apply(&self, z0: &State, forced: bool) -> State {
        let h = self.h;
        let fz = if forced { self.f } else { State::zeros() };
        let [a1, a2, m2] = self.yaw;
        let e_ah = 1.0 + self.a * h * a1;
        // Yaw: δω(t) = e^{at} δω0 + t φ1(at) f_ω,
        //      δφ(t) = δφ0 + t f_φ + t φ1(at) δω0 + t² φ2(at) f_ω.
        let omega_end = e_ah * z0[5] + h * a1 * fz[5];
        let d_phi = |t: f64, p1: f64, p2: f64| t * fz[4] + t * p1 * z0[5] + t * t * p2 * fz[5];
        let m1 = 1.0 + 0.5 * self.a * h * m2;
        let (phi_half, phi_end) = (d_phi(0.5 * h, m1, m2), d_phi(h, a1, a2));
        // δφ(s) − δφ0 ≈ α1 s + α2 s².
        let alpha2 = 2.0 * (phi_end - 2.0 * phi_half) / (h * h);
        let alpha1 = (4.0 * phi_half - phi_end) / h;
        let (s, c) = self.sc;
        let g = [c * fz[1] + s * fz[3], -s * fz[1] + c * fz[3]];
        let w0 = [c * z0[1] + s * z0[3], -s * z0[1] + c * z0[3]];
        let (mut w, mut big_w) = ([0.0; 2], [0.0; 2]);
        for i in 0..2 {
            let [p1, p2, p3, p4] = self.vel[i];
            let e_lh = 1.0 + self.lambda_h[i] * p1;
            let forcing = g[i] + self.k[i] * z0[4];
            w[i] = e_lh * w0[i]
                + forcing * h * p1
                + self.k[i] * (alpha1 * h * h * p2 + 2.0 * alpha2 * h.powi(3) * p3);
            big_w[i] = w0[i] * h * p1
                + forcing * h * h * p2
                + self.k[i] * (alpha1 * h.powi(3) * p3 + 2.0 * alpha2 * h.powi(4) * p4);
        }
        State::new(
            z0[0] + h * fz[0] + c * big_w[0] - s * big_w[1],
            c * w[0] - s * w[1],
            z0[2] + h * fz[2] + s * big_w[0] + c * big_w[1],
            s * w[0] + c * w[1],
            z0[4] + phi_end,
            omega_end,
        )
    }
}

impl LinearFlow {
    /// Φ = e^{Jh}, column by column from the homogeneous flow.
    pub fn transition(&self) -> super::StateCov {
        let mut phi = super::StateCov::zeros();
        for j in 0..6 {
            let mut e = State::zeros();
            e[j] = 1.0;
            phi.set_column(j, &self.apply(&e, false));
        }
        phi
    }
}

/// The state of [`rosenbrock_step`] (`q + h φ1(Jh) f`) through [`LinearFlow`], without any 6×6
/// matrix function: the UKF's sigma points need only their state.
pub fn rosenbrock_state(p: &Plant, q: &State, u: GeneralizedForce, h: f64) -> State {
    q + LinearFlow::new(p, q, u, h).apply(&State::zeros(), true)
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

    /// The sigma points' structured flow against the matrix-exponential Rosenbrock step it
    /// replaces (state and Φ = e^{Jh}), over random states of both presets (friction band
    /// included) and step lengths.
    #[test]
    fn structured_flow_matches_the_matrix_exponential() {
        for params in [SwimmerParams::default_preset(), SwimmerParams::thesis()] {
            let p = params.to_plant();
            let mut r = crate::sim::rng::Rng::new(11);
            let (mut worst, mut worst_phi): (f64, f64) = (0.0, 0.0);
            for _ in 0..2000 {
                // Speeds from inside the friction band (0.02 mm/s) to 1 mm/s.
                let scale = 10f64.powf(r.uniform(-3.0, 0.0));
                let q = State::new(
                    r.uniform(0.0, 7.0),
                    r.uniform(-1.0, 1.0) * scale,
                    r.uniform(0.0, 7.0),
                    r.uniform(-1.0, 1.0) * scale,
                    r.uniform(-20.0, 20.0),
                    r.uniform(-1.0, 1.0),
                );
                let u = GeneralizedForce::new(r.uniform(0.0, 5.0), r.uniform(-1.0, 1.0));
                for h in [1.0 / 240.0, 1.0 / 30.0] {
                    let jac = crate::model::jacobian(&p, &q, u);
                    let full = rosenbrock_step(&p, &q, u, &jac, h);
                    let fast = rosenbrock_state(&p, &q, u, h);
                    // Per component pair, against 1e-3 of the step's own increment plus
                    // 3e-5 internal units (30 nm, 30 nm/s, 3e-5 rad: far below the
                    // ultrasound's 50 µm; measured worst 0.68 of this on the default preset,
                    // 0.24 on the thesis preset).
                    let d = full.q - q;
                    for (i, j) in [(0, 2), (1, 3), (4, 4), (5, 5)] {
                        let size = 1e-3 * d[i].hypot(d[j]) + 3e-5;
                        let err = (fast[i] - full.q[i]).hypot(fast[j] - full.q[j]);
                        worst = worst.max(err / size);
                    }
                    let phi = LinearFlow::new(&p, &q, u, h).transition();
                    worst_phi = worst_phi.max((phi - full.phi).norm() / full.phi.norm());
                }
            }
            eprintln!("state: worst difference against its bound {worst:.3}; Φ: {worst_phi:e}");
            assert!(worst < 1.0, "worst {worst}");
            assert!(worst_phi < 1e-3, "Φ worst {worst_phi}");
        }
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
