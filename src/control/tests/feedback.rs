//! The signal conditioning between the estimator and the law: quasi-static sway and the
//! sampled-data (zero-order-hold) realisation of the yaw command.

use super::plant;
use crate::control::quasi_static_sway;
use crate::model::{State, body_velocity, dynamics::smooth_sign};

#[test]
fn quasi_static_sway_solves_the_sway_balance_for_fast_turns_too() {
    let p = plant();
    // Up to 10 rad/s at 1 mm/s in both directions: plain Newton from rhs/Yv2 cycled between
    // ≈ ±0.63 mm/s for |v1 v3| ≳ 0.75 (the default preset); the root is ≈ 1 µm/s there.
    for v1 in [0.2, 0.5, 1.0, -0.5] {
        for v3 in [0.0, 0.1, 0.5, 1.0, 1.5, 3.0, 10.0, -2.0] {
            for phi in [0.0, 1.0, -2.5] {
                let (s, c) = f64::sin_cos(phi);
                let q = State::new(1.0, c * v1, 2.0, s * v1, phi, v3);
                let out = quasi_static_sway(&p, &q);
                let (v1o, v2) = body_velocity(&out);
                let residual = p.yv2 * v2 + p.ffr[1] * smooth_sign(v2, p.v_eps).0 + p.m * v1 * v3;
                assert!(
                    residual.abs() < 1e-12,
                    "v1 {v1} v3 {v3}: residual {residual}"
                );
                assert!((v1o - v1).abs() < 1e-12);
                // Same sign as −v1 v3 and never more than the friction-free slip.
                assert!(v2 * (v1 * v3) <= 0.0);
                assert!(v2.abs() <= (p.m * v1 * v3 / p.yv2).abs() + 1e-15);
                assert_eq!([out[0], out[2], out[4], out[5]], [q[0], q[2], q[4], q[5]]);
            }
        }
    }
}

mod yaw {
    use super::plant;
    use crate::control::yaw::{torque_for_yaw_rate, yaw_rate_after};
    use crate::control::{Reference, TrackingController, TrackingGains, YawRealisation};
    use crate::model::{GeneralizedForce, State, integrate::propagate};
    use crate::sim::{SIM_SUBSTEP, rng::Rng};

    const DT: f64 = 1.0 / 30.0;

    #[test]
    fn yaw_rate_after_agrees_with_the_plant_integrator() {
        let p = plant();
        let mut rng = Rng::new(11);
        for _ in 0..200 {
            let (w0, tau) = (rng.uniform(-3.0, 3.0), rng.uniform(-4.0, 4.0));
            let q = State::new(0.0, 0.0, 0.0, 0.0, 0.3, w0);
            let u = GeneralizedForce::new(0.0, tau);
            let ours = yaw_rate_after(&p, w0, tau, DT);
            // Bit-identical to the closed-loop plant (same step, same substeps) ...
            assert_eq!(ours, propagate(&p, &q, u, DT, SIM_SUBSTEP)[5]);
            // ... and within 1e-4 (relative) of a 10× finer integration.
            let fine = propagate(&p, &q, u, DT, SIM_SUBSTEP / 10.0)[5];
            assert!(
                (ours - fine).abs() < 1e-4 * (1.0 + fine.abs()),
                "w0 {w0} τ {tau}: {ours} vs {fine}"
            );
        }
    }

    #[test]
    fn zoh_torque_hits_the_target_rate_including_friction_reversals() {
        let p = plant();
        let mut rng = Rng::new(12);
        for _ in 0..300 {
            let w0 = rng.uniform(-2.0, 2.0);
            // Targets across zero exercise the friction sign flip inside the frame.
            let target = rng.uniform(-2.0, 2.0);
            let tau = torque_for_yaw_rate(&p, w0, target, DT);
            let got = yaw_rate_after(&p, w0, tau, DT);
            assert!(
                (got - target).abs() < 1e-9,
                "w0 {w0} target {target}: τ {tau} gives {got}"
            );
        }
    }

    /// The mechanism behind the loss of tracking: under a 30 Hz hold the thesis torque
    /// `Nv3 v3 + I0 τ̄1` realises only a fraction of `Δt τ̄1`, because the yaw mode (14 ms)
    /// is faster than the frame; the ZOH realisation delivers all of it.
    #[test]
    fn continuous_torque_under_a_hold_realises_only_part_of_the_yaw_acceleration() {
        let p = plant();
        for (w0, tau_bar1) in [(0.4, 5.0), (-0.3, -8.0), (0.5, -3.0), (1.0, 2.0)] {
            let sig = w0 / f64::abs(w0);
            let cont = p.nv3 * w0 + p.i0 * tau_bar1 + p.ffr[2] * sig;
            let w_cont = yaw_rate_after(&p, w0, cont, DT);
            let ratio = (w_cont - w0) / (DT * tau_bar1);
            assert!(ratio < 0.45, "w0 {w0} τ̄1 {tau_bar1}: ratio {ratio}");
            let zoh = torque_for_yaw_rate(&p, w0, w0 + DT * tau_bar1, DT);
            let w_zoh = yaw_rate_after(&p, w0, zoh, DT);
            assert!(((w_zoh - w0) / (DT * tau_bar1) - 1.0).abs() < 1e-8);
        }
    }

    #[test]
    fn controller_applies_the_realisation_it_is_configured_with() {
        let p = plant();
        let r = Reference::default();
        let s = r.signals(&p, 0.0).unwrap();
        let q = State::new(s.p.x + 0.05, 0.4, s.p.y - 0.05, 0.1, s.phi + 0.1, 0.3);
        let mk = |y| {
            TrackingController::new(p, r, TrackingGains::default())
                .unwrap()
                .with_yaw_realisation(y)
        };
        let mut zoh = mk(YawRealisation::ZeroOrderHold);
        let mut cont = mk(YawRealisation::Continuous);
        assert_eq!(zoh.yaw_realisation(), YawRealisation::default());
        let (oz, oc) = (
            zoh.command(0.0, &q, DT).unwrap(),
            cont.command(0.0, &q, DT).unwrap(),
        );
        let (az, ac) = (oz.aux.unwrap(), oc.aux.unwrap());
        // Same law, same τ̄1; only the torque differs.
        assert_eq!(az.tau_bar1, ac.tau_bar1);
        assert_eq!(oc.force.torque, ac.torque_continuous);
        let w_next = yaw_rate_after(&p, q[5], oz.force.torque, DT);
        assert!((w_next - (q[5] + DT * az.tau_bar1)).abs() < 1e-9);
        // With dt = 0 there is no hold to realise: the continuous torque is used.
        let o0 = mk(YawRealisation::ZeroOrderHold)
            .command(0.0, &q, 0.0)
            .unwrap();
        assert_eq!(o0.force.torque, o0.aux.unwrap().torque_continuous);
    }
}
