//! Input validation and the small API guarantees of the controller.

use super::plant;
use crate::control::{
    Circle, ControlError, Figure8, Hold, Reference, TrackingController, TrackingGains,
};
use crate::model::State;

fn controller() -> TrackingController {
    TrackingController::new(plant(), Reference::default(), TrackingGains::default()).unwrap()
}

fn on_reference(r: &Reference, t: f64) -> State {
    let s = r.signals(&plant(), t).unwrap();
    State::new(s.p.x, s.p_dot.x, s.p.y, s.p_dot.y, s.phi, s.v3)
}

#[test]
fn gains_are_validated() {
    assert!(TrackingGains::default().validate().is_ok());
    let bad = TrackingGains {
        eps1: 0.0,
        ..TrackingGains::default()
    };
    assert_eq!(bad.validate(), Err(ControlError::NotPositive("eps1", 0.0)));
    let bad = TrackingGains {
        k3: f64::NAN,
        ..TrackingGains::default()
    };
    assert_eq!(bad.validate(), Err(ControlError::NonFinite("k3")));
    assert!(TrackingController::new(plant(), Reference::default(), bad).is_err());
    let mut p = plant();
    p.m = -1.0;
    assert!(TrackingController::new(p, Reference::default(), TrackingGains::default()).is_err());
}

#[test]
fn non_finite_inputs_are_typed_errors_and_leave_the_state_alone() {
    let mut c = controller();
    let q = on_reference(c.reference(), 0.0);
    c.command(0.0, &q, 1.0 / 30.0).unwrap();
    let z_d = c.z_d();
    let mut bad = q;
    bad[3] = f64::NAN;
    assert_eq!(
        c.command(0.1, &bad, 0.03),
        Err(ControlError::NonFinite("q_hat"))
    );
    assert!(matches!(
        c.command(f64::INFINITY, &q, 0.03),
        Err(ControlError::NonFinite(_))
    ));
    assert!(matches!(
        c.command(0.1, &q, -1.0),
        Err(ControlError::NegativeOrNonFinite("dt"))
    ));
    assert_eq!(c.z_d(), z_d);
}

#[test]
fn on_the_reference_the_errors_vanish_and_the_command_is_finite_and_forward() {
    for r in [
        Reference::Figure8(Figure8::default()),
        Reference::Circle(Circle::default()),
    ] {
        let mut c = TrackingController::new(plant(), r, TrackingGains::default()).unwrap();
        for k in 0..300 {
            let t = k as f64 / 30.0;
            let o = c.command(t, &on_reference(&r, t), 1.0 / 30.0).unwrap();
            assert!(o.force.force >= 0.0 && o.force.torque.is_finite());
            assert!(o.errors.position < 1e-12 && o.errors.heading.abs() < 1e-12);
            let aux = o.aux.unwrap();
            assert!((aux.z_d[0].hypot(aux.z_d[1]) - aux.delta_d).abs() < 1e-12);
        }
    }
}

#[test]
fn hold_commands_nothing_and_reports_the_distance() {
    let r = Reference::Hold(Hold { point: [1.0, 1.0] });
    let mut c = TrackingController::new(plant(), r, TrackingGains::default()).unwrap();
    let q = State::new(4.0, 0.2, 5.0, 0.0, 0.3, 0.1);
    let o = c.command(3.0, &q, 0.03).unwrap();
    assert_eq!((o.force.force, o.force.torque), (0.0, 0.0));
    assert!((o.errors.position - 5.0).abs() < 1e-12);
    assert!(o.aux.is_none() && !o.thrust_clipped);
    // Switching to a moving reference restarts the oscillator.
    c.set_reference(Reference::default()).unwrap();
    assert_eq!(
        c.z_d(),
        [
            TrackingGains::default().gamma0 + TrackingGains::default().eps1,
            0.0
        ]
    );
}

#[test]
fn zero_order_hold_advance_uses_dt() {
    let mut a = controller();
    let mut b = controller();
    let q = on_reference(a.reference(), 0.0);
    a.command(0.0, &q, 0.0).unwrap();
    b.command(0.0, &q, 0.5).unwrap();
    let g = TrackingGains::default();
    assert!((a.z_d()[0].hypot(a.z_d()[1]) - (g.gamma0 + g.eps1)).abs() < 1e-15);
    let db = g.gamma0 * (-g.gamma1 * 0.5f64).exp() + g.eps1;
    assert!((b.z_d()[0].hypot(b.z_d()[1]) - db).abs() < 1e-15);
}
