use super::*;
use crate::model::SwimmerParams;
use crate::sim::rng::Rng;
use proptest::prelude::*;

fn switch() -> InputSwitch {
    InputSwitch::new(TubeSet::default(), SwitchConfig::default()).unwrap()
}

proptest! {
    #[test]
    fn thrust_law_inverse_round_trips(force in 0.0f64..1e-6) {
        let tubes = TubeSet::default();
        for tube in [tubes.fwd, tubes.ccw] {
            let amp = amplitude_for_thrust(&tube, force);
            prop_assert!(amp >= 0.0);
            let back = thrust(&tube, amp);
            prop_assert!((back - force).abs() <= 1e-12 * force.max(1e-18));
        }
    }

    #[test]
    fn amplitude_round_trips(amp in 0.0f64..5e-5) {
        let tube = TubeSet::default().fwd;
        let a = amplitude_for_thrust(&tube, thrust(&tube, amp));
        prop_assert!((a - amp).abs() <= 1e-12 * amp.max(1e-18));
    }
}

#[test]
fn negative_thrust_maps_to_zero_amplitude() {
    let tube = TubeSet::default().fwd;
    assert_eq!(amplitude_for_thrust(&tube, -1e-9), 0.0);
    let a = switch().allocate(GeneralizedForce::new(-2.0, 0.0));
    assert_eq!(a.amplitudes.fwd, 0.0);
    assert!(a.saturated.thrust_clipped_negative);
    assert_eq!(a.delivered.force, 0.0);
}

#[test]
fn never_commands_a_negative_amplitude_and_reproduces_unsaturated_commands() {
    let mut rng = Rng::new(7);
    let mut sw = switch();
    let mut exact = 0;
    for _ in 0..20_000 {
        // Mostly plausible commands, some huge ones to exercise saturation.
        let scale = if rng.chance(0.05) { 1e3 } else { 1.0 };
        let cmd = GeneralizedForce::new(
            rng.uniform(-2.0, 10.0) * scale,
            rng.uniform(-3.0, 3.0) * scale,
        );
        let a = sw.allocate(cmd);
        let amps = [a.amplitudes.fwd, a.amplitudes.ccw, a.amplitudes.cw];
        assert!(amps.iter().all(|&x| (0.0..=50e-6).contains(&x)), "{amps:?}");
        assert!(a.amplitudes.ccw == 0.0 || a.amplitudes.cw == 0.0);
        assert!(a.delivered.force >= 0.0);
        if !a.saturated.any() && a.torque_gate == TorqueGate::Active {
            exact += 1;
            assert!((a.delivered.force - cmd.force).abs() < 1e-9 * (1.0 + cmd.force.abs()));
            assert!((a.delivered.torque - cmd.torque).abs() < 1e-9 * (1.0 + cmd.torque.abs()));
        }
        if a.torque_gate != TorqueGate::Active {
            assert_eq!(a.delivered.torque, 0.0);
        }
    }
    assert!(exact > 10_000, "only {exact} exact allocations");
}

#[test]
fn saturation_clips_and_flags() {
    let mut sw = InputSwitch::new(
        TubeSet::default(),
        SwitchConfig {
            max_amplitude: Some(3e-6),
            ..SwitchConfig::default()
        },
    )
    .unwrap();
    let a = sw.allocate(GeneralizedForce::new(3.433, 0.944));
    assert!(a.saturated.fwd && !a.saturated.ccw && !a.saturated.cw);
    assert_eq!(a.amplitudes.fwd, 3e-6);
    assert!(a.delivered.force < 3.433);
    assert!((a.delivered.torque - 0.944).abs() < 1e-9);
    // Default limit = tube radius (50 µm): about 441 nN of forward thrust.
    let a = switch().allocate(GeneralizedForce::new(1e4, -1e4));
    assert!(a.saturated.fwd && a.saturated.cw && !a.saturated.ccw);
    assert_eq!(a.amplitudes.fwd, 50e-6);
    assert_eq!(a.amplitudes.cw, 50e-6);
    assert!(
        (a.delivered.force - 441.1).abs() < 0.5,
        "{}",
        a.delivered.force
    );
}

#[test]
fn hysteresis_prevents_chattering() {
    let mut sw = switch(); // τ_min = 0.01, τ_h = 0.02 nN·mm
    assert_eq!(
        sw.allocate(GeneralizedForce::new(1.0, 0.5)).sign,
        TorqueSign::Ccw
    );
    // τ oscillating inside ±τ_h: σ never changes, and the wrong-signed half is withheld.
    for k in 0..1000 {
        let tau = 0.019 * (k as f64 * 0.37).sin();
        let a = sw.allocate(GeneralizedForce::new(1.0, tau));
        assert_eq!(a.sign, TorqueSign::Ccw);
        assert!(a.amplitudes.cw == 0.0);
        match a.torque_gate {
            TorqueGate::Deadband => assert!(tau.abs() < 0.01),
            TorqueGate::Hysteresis => assert!(tau <= -0.01),
            TorqueGate::Active => assert!(tau >= 0.01),
        }
    }
    // Crossing −τ_h flips to CW; staying above +τ_h afterwards is needed to flip back.
    let a = sw.allocate(GeneralizedForce::new(1.0, -0.021));
    assert_eq!(
        (a.sign, a.torque_gate),
        (TorqueSign::Cw, TorqueGate::Active)
    );
    assert!(a.amplitudes.cw > 0.0 && a.amplitudes.ccw == 0.0);
    let a = sw.allocate(GeneralizedForce::new(1.0, 0.015));
    assert_eq!(
        (a.sign, a.torque_gate),
        (TorqueSign::Cw, TorqueGate::Hysteresis)
    );
    assert_eq!(a.delivered.torque, 0.0);
    let a = sw.allocate(GeneralizedForce::new(1.0, 0.005));
    assert_eq!(a.torque_gate, TorqueGate::Deadband);
    let a = sw.allocate(GeneralizedForce::new(1.0, 0.02));
    assert_eq!(
        (a.sign, a.torque_gate),
        (TorqueSign::Ccw, TorqueGate::Active)
    );
    sw.allocate(GeneralizedForce::new(1.0, -1.0));
    sw.reset();
    assert_eq!(sw.sign(), TorqueSign::Ccw);
}

#[test]
fn sanity_numbers_of_model_md_7_6() {
    let tubes = SwimmerParams::default_preset().tubes;
    assert!((tubes.fwd.thrust_coefficient() - 6.283e-6).abs() < 1e-9);
    let a = switch().allocate(GeneralizedForce::new(3.433, 0.944));
    assert!(
        (a.amplitudes.fwd - 4.41e-6).abs() < 0.005e-6,
        "{}",
        a.amplitudes.fwd
    );
    assert_eq!(a.frequencies.fwd, 5300.0);
    // Pair at 0.35 mm: 0.944 nN·mm / (2 · 0.35 mm) = 1.349 nN per tube → 1.76 µm at 8.3 kHz.
    let per_tube: f64 = 0.944e-12 / (2.0 * 3.5e-4);
    assert!((per_tube - 1.349e-9).abs() < 1e-12);
    assert!(
        (a.amplitudes.ccw - 1.76e-6).abs() < 0.01e-6,
        "{}",
        a.amplitudes.ccw
    );
    assert_eq!(a.amplitudes.cw, 0.0);
    assert_eq!(a.frequencies.ccw, 8300.0);
    // Single tube at 0.35 mm: 2.70 nN → 2.50 µm.
    let single = Tube {
        count: 1,
        ..tubes.ccw
    };
    assert!((amplitude_for_thrust(&single, 0.944e-12 / 3.5e-4) - 2.50e-6).abs() < 0.01e-6);
    let back = InputSwitch::forward(&tubes, &a.amplitudes);
    assert!((back.force - 3.433).abs() < 1e-9 && (back.torque - 0.944).abs() < 1e-9);
}

#[test]
fn forward_map_is_the_matrix_of_model_md_7_2() {
    let tubes = TubeSet::default();
    let amps = TubeAmplitudes {
        fwd: 2e-6,
        ccw: 1e-6,
        cw: 1.5e-6,
    };
    let g = InputSwitch::forward(&tubes, &amps);
    let nd = 2.0 * 3.5e-4;
    let tau = nd * thrust(&tubes.ccw, 1e-6) - nd * thrust(&tubes.cw, 1.5e-6);
    assert!((g.force - thrust(&tubes.fwd, 2e-6) * 1e9).abs() < 1e-12);
    assert!((g.torque - tau * 1e12).abs() < 1e-12);
    assert!(g.torque < 0.0);
}

#[test]
fn rejects_bad_config_and_survives_nan_commands() {
    let bad = SwitchConfig {
        torque_deadband: -1.0,
        ..SwitchConfig::default()
    };
    assert!(InputSwitch::new(TubeSet::default(), bad).is_err());
    let bad = SwitchConfig {
        max_amplitude: Some(f64::NAN),
        ..SwitchConfig::default()
    };
    assert!(InputSwitch::new(TubeSet::default(), bad).is_err());
    let a = switch().allocate(GeneralizedForce::new(f64::NAN, f64::INFINITY));
    assert!(a.non_finite_command);
    assert_eq!(a.amplitudes, TubeAmplitudes::default());
}
