use super::plant;
use crate::control::{Circle, ControlError, Figure8, Hold, Reference, unwrap_near, wrap_angle};

fn moving() -> [Reference; 3] {
    [
        Reference::Figure8(Figure8::default()),
        Reference::Circle(Circle::default()),
        Reference::Figure8(Figure8 {
            center: [0.0, 1.0],
            ax: -1.0,
            ay: 0.7,
            omega: -0.4,
        }),
    ]
}

#[test]
fn path_derivatives_match_finite_differences() {
    let h = 1e-4;
    for r in moving() {
        for i in 0..50 {
            let t = 0.37 + 1.9 * i as f64;
            let (dp, dm, d) = (r.path(t + h).d, r.path(t - h).d, r.path(t).d);
            for k in 0..4 {
                let fd = (dp[k] - dm[k]) / (2.0 * h);
                let err = (fd - d[k + 1]).norm();
                assert!(
                    err < 1e-6 * (1.0 + d[k + 1].norm()),
                    "{r:?} k={k} t={t}: {err}"
                );
            }
        }
    }
}

#[test]
fn signals_are_consistent_and_feasible() {
    let p = plant();
    let h = 1e-4;
    for r in moving() {
        for i in 0..80 {
            let t = 0.11 + 0.97 * i as f64;
            let s = r.signals(&p, t).unwrap();
            let sp = r.signals(&p, t + h).unwrap().unwrapped_near(s.phi);
            let sm = r.signals(&p, t - h).unwrap().unwrapped_near(s.phi);
            let tol = |x: f64| 1e-6 * (1.0 + x.abs());
            assert!(
                ((sp.phi - sm.phi) / (2.0 * h) - s.v3).abs() < tol(s.v3),
                "v3r at {t}"
            );
            assert!(
                ((sp.v3 - sm.v3) / (2.0 * h) - s.v3_dot).abs() < tol(s.v3_dot),
                "v3r_dot"
            );
            // F_1r = v̇_1r − v_2r v_3r, and the sway row: v̇_2r + v_1r v_3r = −a v_2r.
            let v1_dot = (sp.v1 - sm.v1) / (2.0 * h);
            let v2_dot = (sp.v2 - sm.v2) / (2.0 * h);
            assert!(
                (v1_dot - s.v2 * s.v3 - s.f1).abs() < tol(s.f1),
                "F1r at {t}"
            );
            assert!(
                (v2_dot + s.v1 * s.v3 + s.a * s.v2).abs() < 1e-6,
                "sway row at {t}"
            );
        }
    }
}

#[test]
fn figure8_numbers_of_model_md_6_2() {
    let p = plant();
    let r = Reference::Figure8(Figure8::default());
    let frictionless = crate::model::Plant { ffr: [0.0; 3], ..p };
    let (mut vmin, mut vmax, mut w3, mut drift) = (f64::MAX, 0.0f64, 0.0f64, 0.0f64);
    let (mut fmin, mut fmax, mut tmax) = (f64::MAX, f64::MIN, 0.0f64);
    for i in 0..4000 {
        let s = r.signals(&p, 40.0 * i as f64 / 4000.0).unwrap();
        let speed = s.p_dot.norm();
        vmin = vmin.min(speed);
        vmax = vmax.max(speed);
        w3 = w3.max(s.v3.abs());
        drift = drift.max((s.v2 / s.v1).atan().abs());
        let ff = s.feedforward(&frictionless);
        fmin = fmin.min(ff.force);
        fmax = fmax.max(ff.force);
        tmax = tmax.max(ff.torque.abs());
    }
    assert!(
        (vmin - 0.27).abs() < 0.01 && (vmax - 0.61).abs() < 0.01,
        "{vmin} {vmax}"
    );
    assert!(w3 < 0.59 && w3 > 0.55, "{w3}");
    assert!(drift < 0.02, "{drift}");
    assert!(
        (fmin - 0.35).abs() < 0.01 && (fmax - 0.81).abs() < 0.01,
        "{fmin} {fmax}"
    );
    assert!((tmax - 0.58).abs() < 0.02, "{tmax}");
}

#[test]
fn phi_r_is_continuous_when_unwrapped() {
    let p = plant();
    let dt = 1.0 / 30.0;
    for (r, winding) in [
        (Reference::Figure8(Figure8::default()), 0.0),
        (Reference::Circle(Circle::default()), std::f64::consts::TAU),
    ] {
        let period = r.period().unwrap();
        let n = (2.0 * period / dt).round() as usize;
        let mut prev = r.signals(&p, 0.0).unwrap().phi;
        let first = prev;
        let mut at_period = None;
        for i in 1..=n {
            let t = i as f64 * dt;
            let s = r.signals(&p, t).unwrap().unwrapped_near(prev);
            assert!(
                (s.phi - prev).abs() <= 0.6 * dt * 1.05 + 1e-9,
                "jump at {t}"
            );
            prev = s.phi;
            if at_period.is_none() && t >= period - 1e-9 {
                at_period = Some(r.signals(&p, period).unwrap().unwrapped_near(prev).phi);
            }
        }
        assert!((at_period.unwrap() - first - winding).abs() < 0.05, "{r:?}");
    }
}

#[test]
fn serde_tagged_round_trip() {
    for r in moving()
        .into_iter()
        .chain([Reference::Hold(Hold { point: [1.0, 2.0] })])
    {
        let s = serde_json::to_string(&r).unwrap();
        assert_eq!(serde_json::from_str::<Reference>(&s).unwrap(), r);
    }
    let r: Reference = serde_json::from_str(
        r#"{"kind":"circle","center":[3.645,3.645],"radius":2.0,"omega":0.25,"phase":0.0}"#,
    )
    .unwrap();
    assert!(matches!(r, Reference::Circle(c) if c.radius == 2.0));
}

#[test]
fn validation_rejects_bad_references() {
    let p = plant();
    assert!(Reference::default().validate(&p).is_ok());
    let r = Reference::Circle(Circle {
        radius: 0.0,
        ..Circle::default()
    });
    assert_eq!(r.validate(&p), Err(ControlError::Zero("radius")));
    let r = Reference::Figure8(Figure8 {
        omega: f64::NAN,
        ..Figure8::default()
    });
    assert_eq!(r.validate(&p), Err(ControlError::NonFinite("omega")));
    // An almost flat "figure-8" stops and reverses: g passes through 0.
    let r = Reference::Figure8(Figure8 {
        ax: 1e-9,
        ..Figure8::default()
    });
    assert!(matches!(
        r.validate(&p),
        Err(ControlError::InfeasibleReference { .. })
    ));
    assert!(
        Reference::Hold(Hold { point: [0.0, 0.0] })
            .signals(&p, 0.0)
            .is_err()
    );
}

#[test]
fn angle_helpers() {
    use std::f64::consts::PI;
    assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
    assert!((wrap_angle(-PI) - PI).abs() < 1e-12);
    assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-15);
    assert!((unwrap_near(0.1, 4.0 * PI) - (4.0 * PI + 0.1)).abs() < 1e-12);
}
