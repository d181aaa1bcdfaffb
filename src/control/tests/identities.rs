//! The error-dynamics identities of model.md §6.4 and the Lyapunov decrease of §6.5, checked
//! by finite differences along the true (friction-on) dynamics.

use nalgebra::Vector2;

use super::plant;
use crate::control::dual::Dual;
use crate::control::law::{Law, RefKin, Transformed, delta_d, ref_kin_dual, transform};
use crate::control::step::evaluate;
use crate::control::{Circle, Figure8, Reference, ReferenceSignals, TrackingGains};
use crate::model::{GeneralizedForce, Plant, State, dynamics, dynamics::smooth_sign};
use crate::sim::rng::Rng;

const H: f64 = 1e-5;

fn law(plant: Plant, sway_friction_in_drift: bool) -> Law {
    Law {
        plant,
        gains: TrackingGains::default(),
        sway_friction_in_drift,
        delta_floor: None,
    }
}

fn references() -> [Reference; 2] {
    [
        Reference::Figure8(Figure8::default()),
        Reference::Circle(Circle::default()),
    ]
}

/// A state near the reference at t.
fn near(s: &ReferenceSignals, rng: &mut Rng) -> State {
    State::new(
        s.p.x + rng.uniform(-0.5, 0.5),
        s.p_dot.x + rng.uniform(-0.3, 0.3),
        s.p.y + rng.uniform(-0.5, 0.5),
        s.p_dot.y + rng.uniform(-0.3, 0.3),
        s.phi + rng.uniform(-0.6, 0.6),
        s.v3 + rng.uniform(-0.5, 0.5),
    )
}

fn tf(q: &State, s: &ReferenceSignals, lam: f64) -> Transformed<f64> {
    transform(&std::array::from_fn(|i| q[i]), &RefKin::of(s), lam, 0.0)
}

/// Signals at t ± H on the same branch as the centre.
fn shifted(r: &Reference, p: &Plant, s: &ReferenceSignals, sign: f64) -> ReferenceSignals {
    r.signals(p, s.t + sign * H).unwrap().unwrapped_near(s.phi)
}

#[test]
fn error_dynamics_match_finite_differences() {
    let p = plant();
    let frictionless = Plant { ffr: [0.0; 3], ..p };
    let mut rng = Rng::new(11);
    let lam = TrackingGains::default().lambda_r;
    for r in references() {
        for _ in 0..300 {
            let s = r.signals(&p, rng.uniform(0.0, 80.0)).unwrap();
            let q = near(&s, &mut rng);
            let u = GeneralizedForce::new(rng.uniform(0.0, 5.0), rng.uniform(-2.0, 2.0));
            let qd = dynamics::f(&p, &q, u);
            let (sp, sm) = (shifted(&r, &p, &s, 1.0), shifted(&r, &p, &s, -1.0));
            let tr = tf(&q, &s, lam);
            let trp = tf(&(q + H * qd), &sp, lam);
            let trm = tf(&(q - H * qd), &sm, lam);
            let z_dot = [0, 1].map(|i| (trp.z[i] - trm.z[i]) / (2.0 * H));
            let w_dot = (trp.w - trm.w) / (2.0 * H);
            let [z1, z2] = tr.z;
            // model.md §6.4
            let u1 = tr.v3 - s.v3;
            let fbar1 = (u.force - p.xv1 * tr.v1 - p.ffr[0] * smooth_sign(tr.v1, p.v_eps).0) / p.m;
            let u2 = fbar1 - s.f1 * z1.cos()
                + s.a * s.v2 * z1.sin()
                + lam * (tr.v1 - tr.v_par_rc)
                + tr.r_perp * tr.v3;
            let rk = RefKin::of(&s);
            let f_on = law(p, true).drift(&rk, &tr);
            let tol = |x: f64| 1e-6 * (1.0 + x.abs());
            assert!((z_dot[0] - u1).abs() < tol(u1));
            assert!(
                (z_dot[1] - u2).abs() < tol(u2),
                "z2_dot {} vs {u2}",
                z_dot[1]
            );
            let w_model = u1 * z2 - u2 * z1 + f_on;
            assert!(
                (w_dot - w_model).abs() < tol(w_model),
                "w_dot {w_dot} vs {w_model}"
            );
            // §6.5 as printed (drift a·v2 only) misses exactly 2 Ffr2 σ(v2)/m when the plant
            // has sway friction, and is exact without it.
            let f_off = law(p, false).drift(&rk, &tr);
            let miss = 2.0 * p.ffr[1] * smooth_sign(tr.v2, p.v_eps).0 / p.m;
            assert!((f_on - f_off - miss).abs() < 1e-9 * (1.0 + miss.abs()));
            let f0_on = law(frictionless, true).drift(&rk, &tr);
            assert_eq!(f0_on, law(frictionless, false).drift(&rk, &tr));
        }
    }
}

/// V = ½w² + ½‖z_d − z‖² + ½η² at (q, z_d, t).
fn lyapunov(
    law: &Law,
    s: &ReferenceSignals,
    q: &State,
    z_d: Vector2<f64>,
    delta: f64,
) -> (f64, [f64; 3]) {
    let c = law.stage(q, s, z_d, delta, 0.0).core;
    let eta = c.u_d[0] - (q[5] - s.v3);
    let zt = z_d - Vector2::from(c.tr.z);
    let v = 0.5 * (c.tr.w.powi(2) + zt.norm_squared() + eta * eta);
    (v, [c.tr.w, zt.norm(), eta])
}

/// V̇ by forward-mode duals along (q̇, ż_d, δ̇, 1).
#[allow(clippy::too_many_arguments)]
fn lyapunov_dot(
    law: &Law,
    r: &Reference,
    s: &ReferenceSignals,
    q: &State,
    qd: &State,
    z_d: Vector2<f64>,
    zd_dot: Vector2<f64>,
    delta: Dual,
) -> f64 {
    let rk = ref_kin_dual(&r.path(s.t), s.a, s.phi);
    let qq: [Dual; 6] = std::array::from_fn(|i| Dual::new(q[i], qd[i]));
    let zd = [Dual::new(z_d.x, zd_dot.x), Dual::new(z_d.y, zd_dot.y)];
    let c = law.core(&qq, &rk, zd, delta, 0.0);
    let eta = c.u_d[0] - (qq[5] - rk.v3);
    let zt = [zd[0] - c.tr.z[0], zd[1] - c.tr.z[1]];
    ((c.tr.w * c.tr.w + zt[0] * zt[0] + zt[1] * zt[1] + eta * eta) * 0.5).d
}

/// Checks `V̇ = −k1 w² − k2‖z̃‖² − k3 η²` along the true closed-loop field at random states,
/// exactly (duals) and by Richardson-extrapolated central differences (independent of the
/// dual machinery). `pick(t, rng)` gives the state offset scale and δ_d at t.
/// Returns how many samples had the δ floor active (ψ > δ).
fn check_lyapunov_identity(
    lw: &Law,
    seed: u64,
    tol_fd: f64,
    pick: impl Fn(f64, &mut Rng) -> (f64, f64),
) -> usize {
    let p = lw.plant;
    let g = lw.gains;
    let mut rng = Rng::new(seed);
    let (mut checked, mut worst, mut worst_fd, mut floor_active) = (0, 0.0f64, 0.0f64, 0);
    for r in references() {
        for _ in 0..300 {
            let t = rng.uniform(0.0, 60.0);
            let s = r.signals(&p, t).unwrap();
            let (scale, delta) = pick(t, &mut rng);
            let mut q = near(&s, &mut rng);
            for i in 0..6 {
                q[i] += (scale - 1.0) * (q[i] - on_ref(&s)[i]);
            }
            let th = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
            let z_d = delta * Vector2::new(th.cos(), th.sin());
            let ev = evaluate(lw, &r, t, &q, z_d, delta, None).unwrap();
            if ev.stage.force < 0.0 {
                continue; // the forward-only clip breaks the cancellation
            }
            let u = GeneralizedForce::new(ev.stage.force, ev.torque);
            let qd = dynamics::f(&p, &q, u);
            let zd_dot = Law::zd_rate(&ev.stage, z_d);
            let delta_dot = ev.stage.core.delta_dot;
            if let Some(fl) = &lw.delta_floor {
                let c = &ev.stage.core;
                floor_active += usize::from(fl.psi(g.k1, c.tr.w, c.f) > delta);
            }
            let v_dot = lyapunov_dot(
                lw,
                &r,
                &s,
                &q,
                &qd,
                z_d,
                zd_dot,
                Dual::new(delta, delta_dot),
            );
            let v_at = |h: f64| {
                let sh = r.signals(&p, t + h).unwrap().unwrapped_near(s.phi);
                lyapunov(
                    lw,
                    &sh,
                    &(q + h * qd),
                    z_d + h * zd_dot,
                    delta + h * delta_dot,
                )
                .0
            };
            let d = |h: f64| (v_at(h) - v_at(-h)) / (2.0 * h);
            let v_dot_fd = (4.0 * d(2e-6) - d(4e-6)) / 3.0;
            let (_, [w, zt, eta]) = lyapunov(lw, &s, &q, z_d, delta);
            let model = -g.k1 * w * w - g.k2 * zt * zt - g.k3 * eta * eta;
            worst = worst.max((v_dot - model).abs() / (1.0 + model.abs()));
            worst_fd = worst_fd.max((v_dot_fd - model).abs() / (1.0 + model.abs()));
            checked += 1;
        }
    }
    assert!(checked > 250, "{checked}");
    eprintln!(
        "V̇ identity at {checked} states: worst relative mismatch {worst:e} (dual), {worst_fd:e} (FD)"
    );
    assert!(worst < 1e-10, "worst relative V̇ mismatch {worst:e}");
    assert!(
        worst_fd < tol_fd,
        "worst relative V̇ mismatch (FD) {worst_fd:e}"
    );
    floor_active
}

fn on_ref(s: &ReferenceSignals) -> State {
    State::new(s.p.x, s.p_dot.x, s.p.y, s.p_dot.y, s.phi, s.v3)
}

#[test]
fn lyapunov_derivative_is_negative_definite_in_w_ztilde_eta() {
    let lw = law(plant(), true);
    let g = lw.gains;
    check_lyapunov_identity(&lw, 5, 1e-6, |t, _| (1.0, delta_d(&g, t).0));
}

/// With the oscillator limit δ_d is a state with `δ̇ = −γ1 (δ − ε1) + κ sp(ψ − δ)`; the
/// identity must survive (the law uses the actual δ̇, and δ̈ in `u̇_d1`). Larger errors and
/// δ from ε1 to 3 so that the floor is active in part of the samples. κ = 5 s⁻¹ here (not
/// the default 50): the identity does not depend on κ, but with δ̇ ≈ 500 s⁻¹ the
/// finite-difference reference needs steps far below 1e-6 to resolve V along the path (the
/// dual result still matched to 1e-11).
#[test]
fn lyapunov_identity_holds_with_the_oscillator_limit() {
    let mut lw = law(plant(), true);
    lw.delta_floor = Some(crate::control::law::DeltaFloor {
        omega_max: 20.0,
        rise_rate: 5.0,
        smooth: 0.01,
    });
    let eps1 = lw.gains.eps1;
    // Errors up to 4× larger make V strongly curved along the path: FD to 1e-5 only.
    let active = check_lyapunov_identity(&lw, 6, 1e-5, |_, rng| {
        (rng.uniform(1.0, 4.0), eps1 + rng.uniform(0.0, 3.0))
    });
    assert!(active > 50, "floor active at {active} states");
}

#[test]
fn zd_norm_follows_delta_d() {
    let p = plant();
    let r = Reference::Figure8(Figure8::default());
    let mut c = crate::control::TrackingController::new(p, r, TrackingGains::default()).unwrap();
    let g = TrackingGains::default();
    let s0 = r.signals(&p, 0.0).unwrap();
    let q = State::new(s0.p.x, s0.p_dot.x, s0.p.y, s0.p_dot.y, s0.phi, s0.v3);
    let mut t = 0.0;
    let mut rng = Rng::new(3);
    assert!((Vector2::from(c.z_d()).norm() - delta_d(&g, 0.0).0).abs() < 1e-15);
    for _ in 0..500 {
        let dt = rng.uniform(0.0, 0.1);
        let out = c.command(t, &q, dt).unwrap();
        let aux = out.aux.unwrap();
        assert!((Vector2::from(aux.z_d).norm() - aux.delta_d).abs() < 1e-14);
        t += dt;
        assert!((Vector2::from(c.z_d()).norm() - delta_d(&g, t).0).abs() < 1e-14);
    }
}

#[test]
fn dual_u_d1_dot_matches_richardson_differences() {
    let p = plant();
    let lw = law(p, true);
    let mut rng = Rng::new(9);
    let mut worst = 0.0f64;
    for r in references() {
        for _ in 0..200 {
            let t = rng.uniform(0.0, 60.0);
            let s = r.signals(&p, t).unwrap();
            let q = near(&s, &mut rng);
            let th = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
            let z_d = delta_d(&lw.gains, t).0 * Vector2::new(th.cos(), th.sin());
            let ev = evaluate(&lw, &r, t, &q, z_d, delta_d(&lw.gains, t).0, None).unwrap();
            // The dual kinematics carry the same values as the f64 signals.
            let rk = ref_kin_dual(&r.path(t), s.a, s.phi);
            assert!((rk.phi.v - s.phi).abs() < 1e-12 && (rk.v3.v - s.v3).abs() < 1e-12);
            assert!((rk.f1.v - s.f1).abs() < 1e-12 && (rk.v2.v - s.v2).abs() < 1e-12);
            let qd = dynamics::f(&p, &q, GeneralizedForce::new(ev.stage.force.max(0.0), 0.0));
            let zd = Law::zd_rate(&ev.stage, z_d);
            let u = |h: f64| {
                let sh = r.signals(&p, t + h).unwrap().unwrapped_near(s.phi);
                lw.stage(
                    &(q + h * qd),
                    &sh,
                    z_d + h * zd,
                    delta_d(&lw.gains, t + h).0,
                    0.0,
                )
                .core
                .u_d[0]
            };
            let d = |h: f64| (u(h) - u(-h)) / (2.0 * h);
            let rich = (4.0 * d(1e-5) - d(2e-5)) / 3.0;
            worst = worst.max((rich - ev.u_d1_dot).abs() / (1.0 + rich.abs()));
        }
    }
    assert!(worst < 1e-7, "worst relative u̇_d1 mismatch {worst:e}");
}
