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
