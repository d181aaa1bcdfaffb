//! One evaluation of the control law (model.md §6.5 steps 1–7) in `f64`, on top of the
//! generic core in `law`.

use nalgebra::Vector2;

use super::law::{Core, Law, RefKin};
use super::{ControlError, Reference, ReferenceSignals};
use crate::model::{GeneralizedForce, State, dynamics, dynamics::smooth_sign};

type V2 = Vector2<f64>;

/// Steps 1–5 at one (q, z_d, δ_d): the core plus the surge thrust.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Stage {
    pub core: Core<f64>,
    /// Surge thrust before the forward-only clip, nN.
    pub force: f64,
}

impl Law {
    /// model.md §6.5 steps 1–5. Step 5: `Π2 = F_1r cos z1 − a v_2r sin z1 − λ_r (v1 − v_∥rc)`
    /// (corrected thesis 6.1.3), `F̄1 = u2 + Π2 − r_⊥ v3`, `F = Xv1 v1 + m F̄1 + Ffr1 σ(v1)`
    /// (thesis 5.1.4 with the surge friction compensation of 5.1.2).
    pub fn stage(
        &self,
        q: &State,
        sig: &ReferenceSignals,
        z_d: V2,
        delta: f64,
        k_wrap: f64,
    ) -> Stage {
        let p = &self.plant;
        let q6: [f64; 6] = std::array::from_fn(|i| q[i]);
        let core = self.core(&q6, &RefKin::of(sig), [z_d.x, z_d.y], delta, k_wrap);
        let tr = &core.tr;
        let z1 = tr.z[0];
        let pi2 = sig.f1 * z1.cos()
            - sig.a * sig.v2 * z1.sin()
            - self.gains.lambda_r * (tr.v1 - tr.v_par_rc);
        let fbar1 = core.u_d[1] + pi2 - tr.r_perp * tr.v3;
        let force = p.xv1 * tr.v1 + p.m * fbar1 + p.ffr[0] * smooth_sign(tr.v1, p.v_eps).0;
        Stage { core, force }
    }

    /// `ż_d = (δ̇/δ) z_d + Ω_z J z_d` (model.md §6.5 step 4).
    pub fn zd_rate(st: &Stage, z_d: V2) -> V2 {
        let c = &st.core;
        c.delta_dot / c.delta * z_d + c.omega_z * V2::new(-z_d.y, z_d.x)
    }
}

/// One evaluation of the law (model.md §6.5 steps 1–6) at `(t, q, z_d)`, touching no state.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Evaluation {
    pub stage: Stage,
    pub sig: ReferenceSignals,
    /// `z_d` rescaled to `‖z_d‖ = δ_d`.
    pub z_d: V2,
    pub u_d1_dot: f64,
    pub torque: f64,
    /// `τ̄1`, the yaw acceleration the law asks for, rad/s².
    pub tau_bar1: f64,
}

/// Evaluates the law at time `t` with `δ_d = delta`; `phi_prev` (the previous `φ_r`) unwraps
/// `φ_r`.
pub(crate) fn evaluate(
    law: &Law,
    reference: &Reference,
    t: f64,
    q: &State,
    z_d: V2,
    delta: f64,
    phi_prev: Option<f64>,
) -> Result<Evaluation, ControlError> {
    let mut sig = reference.signals(&law.plant, t)?;
    if let Some(prev) = phi_prev {
        sig = sig.unwrapped_near(prev);
    }
    let k_wrap = ((q[4] - sig.phi) / std::f64::consts::TAU).round();
    // Keep ‖z_d‖ = δ_d exactly, whatever the caller's time steps were.
    let z_d = delta * z_d.normalize();
    let st = law.stage(q, &sig, z_d, delta, k_wrap);
    // u̇_d1 along the closed-loop field with the thrust actually applied (clipped).
    let q_dot = dynamics::f(&law.plant, q, GeneralizedForce::new(st.force.max(0.0), 0.0));
    let zd_dot = Law::zd_rate(&st, z_d);
    let u_d1_dot = law.u_d1_dot(
        &reference.path(t),
        &std::array::from_fn(|i| q[i]),
        &std::array::from_fn(|i| q_dot[i]),
        [z_d.x, z_d.y],
        [zd_dot.x, zd_dot.y],
        (delta, st.core.delta_dot),
        sig.phi,
        k_wrap,
    );
    let tau_bar1 = yaw_accel(law, &st, &sig, z_d, u_d1_dot);
    let torque = yaw_torque(law, st.core.tr.v3, tau_bar1);
    for (name, v) in [("force", st.force), ("torque", torque)] {
        if !v.is_finite() {
            return Err(ControlError::NonFiniteOutput(name));
        }
    }
    Ok(Evaluation {
        stage: st,
        sig,
        z_d,
        u_d1_dot,
        torque,
        tau_bar1,
    })
}

/// model.md §6.5 step 6: `η = u_d1 − u1`, `z̃ = z_d − z`,
/// `τ̄1 = u̇_d1 + v̇_3r + k3 η − w z2 + z̃1` (corrected thesis 6.1.4).
pub(crate) fn yaw_accel(
    law: &Law,
    st: &Stage,
    sig: &ReferenceSignals,
    z_d: V2,
    u_d1_dot: f64,
) -> f64 {
    let (g, tr) = (&law.gains, &st.core.tr);
    let eta = st.core.u_d[0] - (tr.v3 - sig.v3);
    let z_tilde1 = z_d.x - tr.z[0];
    u_d1_dot + sig.v3_dot + g.k3 * eta - tr.w * tr.z[1] + z_tilde1
}

/// `τ = Nv3 v3 + I0 τ̄1 + Ffr3 σ(v3)` (thesis 5.1.5 plus yaw friction compensation, 5.1.2).
pub(crate) fn yaw_torque(law: &Law, v3: f64, tau_bar1: f64) -> f64 {
    let p = &law.plant;
    p.nv3 * v3 + p.i0 * tau_bar1 + p.ffr[2] * smooth_sign(v3, p.w_eps).0
}

/// model.md §6.5 step 7: `z_d ← (δ(t+Δt)/δ(t)) Rot(Ω_z Δt) z_d`, renormalised so that
/// `‖z_d‖ = δ_next` holds to rounding.
pub(crate) fn advance(st: &Stage, z_d: V2, delta_next: f64, dt: f64) -> V2 {
    let (s, c) = (st.core.omega_z * dt).sin_cos();
    let rotated = V2::new(c * z_d.x - s * z_d.y, s * z_d.x + c * z_d.y);
    delta_next * rotated.normalize()
}

/// δ_d after `dt` by `δ̇ = delta_rate(w, f, δ)` with `w`, `f` frozen at this evaluation
/// (RK4 on 8 substeps; exact enough for a scalar that moves on ≥ 1/κ time scales).
pub(crate) fn delta_after(law: &Law, st: &Stage, delta: f64, dt: f64) -> f64 {
    let (w, f) = (st.core.tr.w, st.core.f);
    let rate = |d: f64| law.delta_rate(w, f, d);
    let n = 8;
    let h = dt / n as f64;
    let mut d = delta;
    for _ in 0..n {
        let k1 = rate(d);
        let k2 = rate(d + 0.5 * h * k1);
        let k3 = rate(d + 0.5 * h * k2);
        let k4 = rate(d + h * k3);
        d += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
    }
    d.max(law.gains.eps1)
}
