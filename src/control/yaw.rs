//! Sampled-data realisation of the yaw command: the torque that, held over one frame,
//! gives the yaw rate the continuous-time law asks for at the end of the frame.

use crate::model::{Plant, integrate::yaw_step};

/// Longest substep of the yaw propagation used by the inversion, s (the plant integrator's
/// [`crate::sim::SIM_SUBSTEP`]). The yaw row is `I0 v̇3 = τ − Nv3 v3 − Ffr3 σ(v3)`; the
/// exponential step is exact for the linear part, and the friction stiffness near zero rate
/// is `(Nv3 + Ffr3/ω_eps)/I0 ≈ 1.1e3 s⁻¹` for the default preset, so λh ≤ 0.27. Same steps
/// as the closed-loop plant; within ≈ 2e-5 (relative) of a 10× finer integration.
const YAW_SUBSTEP: f64 = 2.5e-4;

/// Yaw rate after holding `torque` for `dt` from the rate `w0` (model.md §1.1 yaw row).
pub(crate) fn yaw_rate_after(p: &Plant, w0: f64, torque: f64, dt: f64) -> f64 {
    if dt <= 0.0 {
        return w0;
    }
    let n = (dt / YAW_SUBSTEP).ceil().max(1.0) as usize;
    let h = dt / n as f64;
    let mut w = w0;
    for _ in 0..n {
        w = yaw_step(p, 0.0, w, torque, h).1;
    }
    w
}

/// The constant torque that takes the yaw rate from `w0` to `w_target` in `dt` (the yaw rate
/// after `dt` is strictly increasing in the torque, so the root is unique). Regula falsi
/// (Illinois) on a bracket grown from the friction-free closed form.
pub(crate) fn torque_for_yaw_rate(p: &Plant, w0: f64, w_target: f64, dt: f64) -> f64 {
    let beta = (-dt * p.nv3 / p.i0).exp();
    // Friction-free: w(dt) = τ/Nv3 + (w0 − τ/Nv3) β.
    let guess = p.nv3 * (w_target - beta * w0) / (1.0 - beta);
    let g = |tau: f64| yaw_rate_after(p, w0, tau, dt) - w_target;
    let mut span = 2.0 * p.ffr[2] + 1e-3 * (1.0 + guess.abs());
    let (mut a, mut b) = (guess - span, guess + span);
    let (mut ga, mut gb) = (g(a), g(b));
    for _ in 0..60 {
        if ga <= 0.0 && gb >= 0.0 {
            break;
        }
        span *= 2.0;
        if ga > 0.0 {
            a -= span;
            ga = g(a);
        }
        if gb < 0.0 {
            b += span;
            gb = g(b);
        }
    }
    let tol = 1e-12 * (1.0 + w_target.abs());
    let mut side = 0i8;
    for _ in 0..100 {
        let c = (a * gb - b * ga) / (gb - ga);
        let gc = g(c);
        if gc.abs() <= tol || (b - a).abs() <= 1e-14 * (1.0 + c.abs()) {
            return c;
        }
        if gc > 0.0 {
            b = c;
            gb = gc;
            if side == 1 {
                ga *= 0.5;
            }
            side = 1;
        } else {
            a = c;
            ga = gc;
            if side == -1 {
                gb *= 0.5;
            }
            side = -1;
        }
    }
    0.5 * (a + b)
}
