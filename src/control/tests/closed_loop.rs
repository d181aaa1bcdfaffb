//! Closed loop with true-state feedback: plant (default preset, friction on) by RK4 at
//! 1.98 kHz, controller at 30 Hz with zero-order hold, commands delivered to the plant
//! through the input switch (model.md §6.6).

use super::{plant, rk4};
use crate::control::{
    Figure8, OscillatorLimit, Reference, TrackingController, TrackingGains, YawRealisation,
};
use crate::model::propulsion::{InputSwitch, SwitchConfig, TorqueSign};
use crate::model::{Plant, State, SwimmerParams};
use crate::sim::rng::Rng;

#[derive(Debug, Clone, Copy)]
struct Setup {
    plant: Plant,
    sway_friction_in_drift: bool,
    yaw: YawRealisation,
    gains: TrackingGains,
    limit: Option<OscillatorLimit>,
    /// Amplitude limit of the switch, m (None = tube radius).
    max_amplitude: Option<f64>,
    /// Initial offset (x mm, y mm, φ rad) and whether to start at the reference velocity.
    offset: [f64; 3],
    start_moving: bool,
    /// White noise standard deviations added to the fed-back state.
    noise: [f64; 6],
    t_end: f64,
}

impl Default for Setup {
    fn default() -> Self {
        Setup {
            plant: plant(),
            sway_friction_in_drift: false,
            yaw: YawRealisation::default(),
            gains: TrackingGains::default(),
            limit: None,
            max_amplitude: None,
            offset: [0.3, -0.3, 0.3],
            start_moving: false,
            noise: [0.0; 6],
            t_end: 100.0,
        }
    }
}

#[derive(Debug, Default)]
struct Run {
    /// None when the law or the plant went non-finite.
    diverged_at: Option<f64>,
    rms_second_half: f64,
    max_second_half: f64,
    heading_max_second_half: f64,
    f_range: (f64, f64),
    tau_range: (f64, f64),
    clipped_frames: usize,
    sign_changes: usize,
    min_amplitude: f64,
    max_amplitude: f64,
}

fn run(s: Setup) -> Run {
    let p = s.plant;
    let r = Reference::Figure8(Figure8::default());
    let mut c = TrackingController::new(p, r, s.gains)
        .unwrap()
        .with_sway_friction_in_drift(s.sway_friction_in_drift)
        .with_yaw_realisation(s.yaw)
        .with_oscillator_limit(s.limit);
    let config = SwitchConfig {
        max_amplitude: s.max_amplitude,
        ..SwitchConfig::default()
    };
    let mut sw = InputSwitch::new(SwimmerParams::default_preset().tubes, config).unwrap();
    let mut rng = Rng::new(1);
    let s0 = r.signals(&p, 0.0).unwrap();
    let v = if s.start_moving { 1.0 } else { 0.0 };
    let mut q = State::new(
        s0.p.x + s.offset[0],
        v * s0.p_dot.x,
        s0.p.y + s.offset[1],
        v * s0.p_dot.y,
        s0.phi + s.offset[2],
        v * s0.v3,
    );
    let (frame, sub) = (1.0 / 30.0, 66);
    let h = frame / sub as f64;
    let frames = (s.t_end / frame).round() as usize;
    let mut out = Run {
        f_range: (f64::MAX, f64::MIN),
        tau_range: (f64::MAX, f64::MIN),
        min_amplitude: f64::MAX,
        ..Run::default()
    };
    let (mut sum2, mut n2) = (0.0, 0);
    let mut last_sign = None::<TorqueSign>;
    for k in 0..frames {
        let t = k as f64 * frame;
        let q_hat = State::from_fn(|i, _| q[i] + s.noise[i] * rng.normal());
        let Ok(o) = c.command(t, &q_hat, frame) else {
            out.diverged_at = Some(t);
            return out;
        };
        assert!(o.force.force >= 0.0);
        let a = sw.allocate(o.force);
        let amps = [a.amplitudes.fwd, a.amplitudes.ccw, a.amplitudes.cw];
        assert!(amps.iter().all(|&x| x >= 0.0), "{amps:?}");
        out.min_amplitude = amps.iter().fold(out.min_amplitude, |m, &x| m.min(x));
        out.max_amplitude = amps.iter().fold(out.max_amplitude, |m, &x| m.max(x));
        out.sign_changes += last_sign.is_some_and(|l| l != a.sign) as usize;
        last_sign = Some(a.sign);
        out.clipped_frames += o.thrust_clipped as usize;
        out.f_range = (
            out.f_range.0.min(o.force.force),
            out.f_range.1.max(o.force.force),
        );
        out.tau_range = (
            out.tau_range.0.min(o.force.torque),
            out.tau_range.1.max(o.force.torque),
        );
        if t >= s.t_end / 2.0 {
            sum2 += o.errors.position.powi(2);
            n2 += 1;
            out.max_second_half = out.max_second_half.max(o.errors.position);
            out.heading_max_second_half = out.heading_max_second_half.max(o.errors.heading.abs());
        }
        for _ in 0..sub {
            q = rk4(&p, &q, a.delivered, h);
        }
        if !q.iter().all(|v| v.is_finite()) {
            out.diverged_at = Some(t);
            return out;
        }
    }
    out.rms_second_half = (sum2 / n2 as f64).sqrt();
    out
}

#[test]
fn figure8_true_state_feedback_tracks_within_spec() {
    let r = run(Setup::default());
    eprintln!("figure-8, defaults, through the switch: {r:#?}");
    assert_eq!(r.diverged_at, None);
    assert!(r.rms_second_half <= 0.25, "RMS {}", r.rms_second_half);
    assert!(r.f_range.0 >= 0.0 && r.min_amplitude >= 0.0);
    assert!(
        r.sign_changes >= 2,
        "torque sign changed {} times",
        r.sign_changes
    );
}

/// Only with the thesis's continuous yaw realisation: with the ZOH one (which delivers all of
/// τ̄1 instead of ≈ 20–40 %) the `2 Ffr2/(m v_eps)` gain on the true v2 in `f` makes the loop
/// lose tracking at ≈ 35 s (f jumps from −0.1 to −14 mm/s² within four frames as v2 breaks
/// away from friction). Another reason to keep the option off.
#[test]
fn figure8_with_sway_friction_in_the_drift_also_tracks() {
    let r = run(Setup {
        sway_friction_in_drift: true,
        yaw: YawRealisation::Continuous,
        ..Setup::default()
    });
    eprintln!("figure-8, sway friction in f: {r:#?}");
    assert_eq!(r.diverged_at, None);
    assert!(r.rms_second_half <= 0.25, "RMS {}", r.rms_second_half);
    assert!(r.sign_changes >= 2);
}

#[test]
fn realistic_amplitude_limit_tracks_from_harder_starts() {
    // Without an amplitude limit (50 µm = tube radius) these starts diverge (see the report);
    // a 6 µm limit (≈ 6.4 nN thrust, ≈ 10.9 nN·mm torque) keeps the loop bounded.
    for (offset, start_moving) in [
        ([0.3, -0.3, 0.3], true),
        ([1.0, -1.0, 1.0], false),
        ([0.0, 0.0, -1.5], false),
    ] {
        let r = run(Setup {
            max_amplitude: Some(6e-6),
            offset,
            start_moving,
            t_end: 60.0,
            ..Setup::default()
        });
        eprintln!(
            "offset {offset:?} moving {start_moving}: RMS {:.3} max {:.3} clipped {}",
            r.rms_second_half, r.max_second_half, r.clipped_frames
        );
        assert_eq!(r.diverged_at, None);
        assert!(
            r.rms_second_half <= 0.25,
            "{offset:?}: RMS {}",
            r.rms_second_half
        );
    }
}

fn tight_gains() -> TrackingGains {
    TrackingGains {
        lambda_r: 2.0,
        gamma1: 0.3,
        ..TrackingGains::default()
    }
}

/// With λ_r = 2, γ1 = 0.3 (the closed-loop figure-8 gains) and 6 µm amplitudes, the scan
/// below tracked (RMS over 30–60 s ≤ 0.25 mm) from 19 of 32 offset starts without the
/// oscillator limit and from 31 of 32 with it (§6.6 gains: 28 and 27). These three starts
/// lost tracking without it (RMS 5.6, 11.9 and 8.5 mm).
#[test]
fn oscillator_limit_keeps_tight_gains_tracking_from_offset_starts() {
    for (offset, start_moving) in [
        ([0.0, 0.0, -1.5], false),
        ([0.3, -0.3, 0.5], true),
        ([1.5, -1.5, 0.0], false),
    ] {
        let r = run(Setup {
            gains: tight_gains(),
            limit: Some(OscillatorLimit::default()),
            max_amplitude: Some(6e-6),
            offset,
            start_moving,
            t_end: 60.0,
            ..Setup::default()
        });
        eprintln!(
            "limit, offset {offset:?} moving {start_moving}: RMS {:.3} max {:.3} clipped {}",
            r.rms_second_half, r.max_second_half, r.clipped_frames
        );
        assert_eq!(r.diverged_at, None);
        assert!(
            r.rms_second_half <= 0.15,
            "{offset:?}: RMS {}",
            r.rms_second_half
        );
    }
}

/// §6.6 gains and λ_r = 2, γ1 = 0.3 (the closed-loop figure-8 gains) from 32 offset starts,
/// 6 µm amplitude limit, with and without the oscillator limit. Scan; run with
/// `cargo test --release --lib offset_start_scan -- --ignored --nocapture`.
#[test]
#[ignore]
fn offset_start_scan() {
    for (gains, limit) in [
        (TrackingGains::default(), None),
        (TrackingGains::default(), Some(OscillatorLimit::default())),
        (tight_gains(), None),
        (tight_gains(), Some(OscillatorLimit::default())),
    ] {
        let mut ok = 0;
        let mut total = 0;
        for d in [0.0, 0.3, 1.0, 1.5] {
            for phi in [0.0, 0.5, -1.5, 3.0] {
                for start_moving in [false, true] {
                    let r = run(Setup {
                        gains,
                        limit,
                        max_amplitude: Some(6e-6),
                        offset: [d, -d, phi],
                        start_moving,
                        t_end: 60.0,
                        ..Setup::default()
                    });
                    total += 1;
                    let good = r.diverged_at.is_none() && r.rms_second_half <= 0.25;
                    ok += usize::from(good);
                    if !good {
                        eprintln!(
                            "λ_r {} limit {:?} offset {d} {phi} moving {start_moving}: RMS {:.3}",
                            gains.lambda_r,
                            limit.is_some(),
                            r.rms_second_half
                        );
                    }
                }
            }
        }
        eprintln!(
            "λ_r {} limit {:?}: {ok}/{total} track",
            gains.lambda_r,
            limit.is_some()
        );
    }
}

/// Sensitivity of the certainty-equivalence loop to state errors (what an estimator will
/// add). Slow; run with `cargo test --lib noise_sensitivity -- --ignored --nocapture`.
#[test]
#[ignore]
fn noise_sensitivity_report() {
    let cases: [(&str, [f64; 6]); 5] = [
        ("position 0.01 mm", [0.01, 0.0, 0.01, 0.0, 0.0, 0.0]),
        ("velocity 0.001 mm/s", [0.0, 0.001, 0.0, 0.001, 0.0, 0.0]),
        ("velocity 0.005 mm/s", [0.0, 0.005, 0.0, 0.005, 0.0, 0.0]),
        ("heading 0.01 rad", [0.0, 0.0, 0.0, 0.0, 0.01, 0.0]),
        ("yaw rate 0.02 rad/s", [0.0, 0.0, 0.0, 0.0, 0.0, 0.02]),
    ];
    for max_amplitude in [None, Some(6e-6)] {
        for (name, noise) in cases {
            for sway_friction_in_drift in [false, true] {
                let r = run(Setup {
                    noise,
                    max_amplitude,
                    sway_friction_in_drift,
                    ..Setup::default()
                });
                eprintln!(
                    "limit {max_amplitude:?} {name} sway-fr-in-f {sway_friction_in_drift}: diverged {:?} RMS {:.3} max {:.3}",
                    r.diverged_at, r.rms_second_half, r.max_second_half
                );
            }
        }
    }
}
