//! The pure, generic core of the control law (model.md §6.3–6.5 steps 1–4), written over
//! [`Real`] so that the same code gives values (`f64`) and the exact directional derivative
//! `u̇_d1` ([`Dual`]). Nothing here holds state.

use super::dual::{Dual, Real};
use super::tracking::TrackingGains;
use super::{PathDerivatives, ReferenceSignals, unwrap_near};
use crate::model::Plant;

/// The reference kinematics the law depends on (a subset of [`ReferenceSignals`]).
#[derive(Debug, Clone, Copy)]
pub(crate) struct RefKin<T> {
    pub p: [T; 2],
    pub v: [T; 2],
    pub phi: T,
    pub v3: T,
    pub v2: T,
    pub f1: T,
    pub a: f64,
}

impl RefKin<f64> {
    pub fn of(s: &ReferenceSignals) -> Self {
        RefKin {
            p: [s.p.x, s.p.y],
            v: [s.p_dot.x, s.p_dot.y],
            phi: s.phi,
            v3: s.v3,
            v2: s.v2,
            f1: s.f1,
            a: s.a,
        }
    }
}

/// The same kinematics as duals in time (derivative d/dt), from the analytic path
/// derivatives (model.md §6.2; uses p_r up to the fourth derivative). `φ_r` is put on the
/// branch nearest `phi_near`.
pub(crate) fn ref_kin_dual(path: &PathDerivatives, a: f64, phi_near: f64) -> RefKin<Dual> {
    let d = |k: usize, i: usize| Dual::new(path.d[k][i], path.d[k + 1][i]);
    let g = [d(2, 0) + d(1, 0) * a, d(2, 1) + d(1, 1) * a];
    let gd = [d(3, 0) + d(2, 0) * a, d(3, 1) + d(2, 1) * a];
    let raw = g[1].atan2(g[0]);
    let phi = raw + (unwrap_near(raw.v, phi_near) - raw.v);
    let v3 = (g[0] * gd[1] - g[1] * gd[0]) / (g[0] * g[0] + g[1] * g[1]);
    let (s, c) = (phi.sin(), phi.cos());
    let (v, acc) = ([d(1, 0), d(1, 1)], [d(2, 0), d(2, 1)]);
    RefKin {
        p: [d(0, 0), d(0, 1)],
        v,
        phi,
        v3,
        v2: -s * v[0] + c * v[1],
        f1: c * acc[0] + s * acc[1],
        a,
    }
}

/// Errors after the transformation of model.md §6.3 (corrected thesis eq. 6.1.5).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Transformed<T> {
    /// `p̃ = p − p_r`, mm.
    pub p_err: [T; 2],
    /// `z = [z1, z2] = [φ̃, r_∥]` with `r = p̃̇ + λ_r p̃` (thesis eq. 6.1.2).
    pub z: [T; 2],
    /// `r_⊥ = −s r_x + c r_y`.
    pub r_perp: T,
    /// `w_aux = −z1 z2 − 2 r_⊥` (the thesis's ω).
    pub w: T,
    /// Actual body velocities `v1, v2` (mm/s) and `v3 = φ̇` (rad/s).
    pub v1: T,
    pub v2: T,
    pub v3: T,
    /// Reference velocity in the actual body axes, `v_∥rc, v_⊥rc`, mm/s.
    pub v_par_rc: T,
    pub v_perp_rc: T,
}

/// model.md §6.3 with `z1 = φ − φ_r − 2π k_wrap` (k_wrap fixed by the caller so that
/// derivatives stay on one branch).
pub(crate) fn transform<T: Real>(
    q: &[T; 6],
    rk: &RefKin<T>,
    lambda_r: f64,
    k_wrap: f64,
) -> Transformed<T> {
    let (s, c) = (q[4].sin(), q[4].cos());
    let p_err = [q[0] - rk.p[0], q[2] - rk.p[1]];
    let r = [
        q[1] - rk.v[0] + p_err[0] * lambda_r,
        q[3] - rk.v[1] + p_err[1] * lambda_r,
    ];
    let z1 = q[4] - rk.phi + (-std::f64::consts::TAU * k_wrap);
    let z2 = c * r[0] + s * r[1];
    let r_perp = -s * r[0] + c * r[1];
    Transformed {
        p_err,
        z: [z1, z2],
        r_perp,
        w: -z1 * z2 - r_perp * 2.0,
        v1: c * q[1] + s * q[3],
        v2: -s * q[1] + c * q[3],
        v3: q[5],
        v_par_rc: c * rk.v[0] + s * rk.v[1],
        v_perp_rc: -s * rk.v[0] + c * rk.v[1],
    }
}

/// `δ_d = γ0 e^{−γ1 t} + ε1` and `δ̇_d = −γ1 γ0 e^{−γ1 t}` (thesis eq. 6.1.10).
pub(crate) fn delta_d<T: Real>(g: &TrackingGains, t: T) -> (T, T) {
    let e = (t * -g.gamma1).exp() * g.gamma0;
    (e + g.eps1, e * -g.gamma1)
}

/// Floor on δ_d that keeps the `z_d` oscillator within reach of the sampled loop (see
/// [`super::OscillatorLimit`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct DeltaFloor {
    /// Ω_max, rad/s.
    pub omega_max: f64,
    /// κ, 1/s: how fast δ rises towards the floor.
    pub rise_rate: f64,
    /// Smoothing scale of |·| and of the soft plus, in δ units.
    pub smooth: f64,
}

impl DeltaFloor {
    /// `ψ = √(|k1 w + f| (1 + w²) / Ω_max)`: the δ at which `|(k1 w + f)/δ²| (1 + w²)`, the
    /// dominant part of the oscillator rate `Ω_z`, equals Ω_max.
    pub fn psi<T: Real>(&self, k1: f64, w: T, f: T) -> T {
        let a = w * k1 + f;
        let abs_a = (a * a + self.smooth * self.smooth).sqrt();
        (abs_a * (w * w + 1.0) * (1.0 / self.omega_max)).sqrt()
    }

    /// Soft plus `s ln(1 + e^{x/s})`, evaluated without overflow.
    fn soft_plus<T: Real>(&self, x: T) -> T {
        let s = self.smooth;
        if x.value() > 0.0 {
            x + ((x * (-1.0 / s)).exp()).ln_1p() * s
        } else {
            (x * (1.0 / s)).exp().ln_1p() * s
        }
    }
}

/// Steps 2–4 of model.md §6.5 at one point.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Core<T> {
    pub tr: Transformed<T>,
    /// Drift `f` (model.md §6.4, corrected thesis eq. 6.1.8).
    pub f: T,
    pub delta: T,
    pub delta_dot: T,
    /// Rotation rate of the oscillator, `Ω_z = (k1 w + f)/δ² + w Ω1`.
    pub omega_z: T,
    /// `[u_d1, u2] = u_a − k2 z` (thesis eq. 6.1.6–6.1.7).
    pub u_d: [T; 2],
}

/// The law's view of the plant and gains.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Law {
    pub plant: Plant,
    pub gains: TrackingGains,
    /// Add the smoothed sway friction to the sway drift `a v2` in `f` (model.md §6.7 option).
    pub sway_friction_in_drift: bool,
    /// Optional floor on δ_d (None: the thesis schedule).
    pub delta_floor: Option<DeltaFloor>,
}

impl Law {
    /// Sway drift `h(v2) = (Yv2 v2 [+ Ffr2 σ(v2)]) / m`, mm/s².
    pub fn sway_drift<T: Real>(&self, v2: T) -> T {
        let p = &self.plant;
        let lin = v2 * (p.yv2 / p.m);
        if self.sway_friction_in_drift && p.ffr[1] != 0.0 {
            lin + (v2 * (1.0 / p.v_eps)).tanh() * (p.ffr[1] / p.m)
        } else {
            lin
        }
    }

    /// `f = 2[v_3r z2 − F_1r sin z1 − (a v_2r cos z1 − h(v2)) − λ_r (v2 − v_⊥rc)]`
    /// (model.md §6.4; with `h(v2) = a v2` exactly the corrected thesis eq. 6.1.8).
    pub fn drift<T: Real>(&self, rk: &RefKin<T>, tr: &Transformed<T>) -> T {
        let [z1, z2] = tr.z;
        (rk.v3 * z2
            - rk.f1 * z1.sin()
            - (rk.v2 * z1.cos() * rk.a - self.sway_drift(tr.v2))
            - (tr.v2 - tr.v_perp_rc) * self.gains.lambda_r)
            * 2.0
    }

    /// `δ̇_d` as a function of the state: `−γ1 (δ − ε1)` (the thesis schedule
    /// `δ_d = γ0 e^{−γ1 t} + ε1` solves it), plus `κ sp(ψ(w, f) − δ)` with the floor on.
    pub fn delta_rate<T: Real>(&self, w: T, f: T, delta: T) -> T {
        let g = &self.gains;
        let decay = (delta + (-g.eps1)) * (-g.gamma1);
        match &self.delta_floor {
            None => decay,
            Some(fl) => decay + fl.soft_plus(fl.psi(g.k1, w, f) - delta) * fl.rise_rate,
        }
    }

    /// model.md §6.5 steps 1–4: errors, drift, δ_d, `Ω1`, `u_a`, `[u_d1, u2]`. `delta` is
    /// δ_d at this instant (as a dual it carries δ̇_d); δ̇_d is [`Self::delta_rate`].
    pub fn core<T: Real>(
        &self,
        q: &[T; 6],
        rk: &RefKin<T>,
        z_d: [T; 2],
        delta: T,
        k_wrap: f64,
    ) -> Core<T> {
        let g = &self.gains;
        let tr = transform(q, rk, g.lambda_r, k_wrap);
        let f = self.drift(rk, &tr);
        let delta_dot = self.delta_rate(tr.w, f, delta);
        let kwf = (tr.w * g.k1 + f) / (delta * delta);
        let omega1 = delta_dot / delta + tr.w * kwf + g.k2;
        // u_a = ((k1 w + f)/δ²) J z_d + Ω1 z_d,  J z_d = [−z_d2, z_d1]
        let u_a = [
            -kwf * z_d[1] + omega1 * z_d[0],
            kwf * z_d[0] + omega1 * z_d[1],
        ];
        Core {
            tr,
            f,
            delta,
            delta_dot,
            omega_z: kwf + tr.w * omega1,
            u_d: [u_a[0] - tr.z[0] * g.k2, u_a[1] - tr.z[1] * g.k2],
        }
    }

    /// `u̇_d1 = ∇_q U · q̇ + ∇_{z_d} U · ż_d + ∂_δ U · δ̇ + ∂_t U`, exact by forward-mode duals
    /// (model.md §6.5; δ̈ enters through `δ̇ = delta_rate(w, f, δ)` evaluated on duals). `U`
    /// does not depend on `φ̇`, so `q̇[5]` is irrelevant.
    #[allow(clippy::too_many_arguments)]
    pub fn u_d1_dot(
        &self,
        path: &PathDerivatives,
        q: &[f64; 6],
        q_dot: &[f64; 6],
        z_d: [f64; 2],
        zd_dot: [f64; 2],
        delta: (f64, f64),
        phi_near: f64,
        k_wrap: f64,
    ) -> f64 {
        let rk = ref_kin_dual(path, self.plant.yv2 / self.plant.m, phi_near);
        let qd: [Dual; 6] = std::array::from_fn(|i| Dual::new(q[i], q_dot[i]));
        let zd = [Dual::new(z_d[0], zd_dot[0]), Dual::new(z_d[1], zd_dot[1])];
        self.core(&qd, &rk, zd, Dual::new(delta.0, delta.1), k_wrap)
            .u_d[0]
            .d
    }
}
