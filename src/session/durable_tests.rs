//! Durable sessions and the safety holds: record → rebuild is exact, a failed write is
//! refused and rolled back to the record, the watchdog and the health hold zero the command.

use std::sync::Arc;

use crate::ids::SessionId;

use super::*;
use crate::control::Reference;
use crate::store::Store;

fn controlled_spec(kind: EstimatorConfig) -> SessionSpec {
    SessionSpec {
        preset: Preset::Default,
        params: SwimmerParams::default_preset(),
        estimator: kind,
        initial: InitialState::default(),
        robust: crate::estimate::robust::RobustConfig::default(),
        limits: Default::default(),
        controller: Some(ControllerSpec::validated(Reference::default())),
    }
}

/// A swimmer drifting on a slow arc, x and y alternately missing.
fn frame(k: usize) -> FrameInput {
    let t = k as f64 / 30.0;
    let (x0, y0) = (3.645e-3, 3.645e-3);
    let x = x0 + 2e-4 * (0.3 * t).sin();
    let y = y0 + 2e-4 * (1.0 - (0.3 * t).cos());
    FrameInput {
        t,
        z: Measurement {
            x: (k % 7 != 3).then_some(x),
            y: (k % 5 != 2).then_some(y),
            vx: None,
            vy: None,
        },
        applied: None,
    }
}

fn durable(spec: SessionSpec, store: &Arc<Store>) -> Arc<Session> {
    let s = Session::new(SessionId::random(), spec).unwrap();
    store
        .create_session(s.id().as_str(), "{}", 0)
        .wait()
        .unwrap();
    Arc::new(s.with_store(Arc::clone(store)))
}

fn commit(p: Pending) {
    if let Some(ack) = p.ack {
        ack.wait().unwrap();
    }
}

#[test]
fn a_session_rebuilt_from_its_record_is_the_same_session() {
    let m = Metrics::new().unwrap();
    for kind in [
        EstimatorConfig::default(),
        EstimatorConfig::Sdc(Default::default()),
    ] {
        let store = Arc::new(Store::in_memory().unwrap());
        let spec = controlled_spec(kind);
        let live = durable(spec.clone(), &store);
        let mut k = 0;
        for _ in 0..40 {
            commit(live.step(&frame(k), &m).unwrap().1);
            k += 1;
        }
        if let Ok(Some((_, p))) = live.set_rho(Rho::TABLE6) {
            commit(p);
        }
        let mut batch_out = Vec::new();
        let batch: Vec<_> = (k..k + 5).map(frame).collect();
        commit(live.step_batch(&batch, &m, &mut batch_out).unwrap());
        k += 5;
        let moved = InitialState {
            x: 3.7e-3,
            ..InitialState::default()
        };
        commit(live.reset(Some(&moved)).unwrap());
        for _ in 0..30 {
            commit(live.step(&frame(k), &m).unwrap().1);
            k += 1;
        }

        let record = store.record(live.id().as_str()).unwrap();
        assert_eq!(record.frames.len(), 75);
        assert_eq!(record.events.len(), if kind_is_sdc(&spec) { 2 } else { 1 });
        let (restored, report) = Session::restore(
            live.id(),
            crate::auth::TenantId::default_tenant(),
            spec.clone(),
            &record,
            Arc::clone(&store),
        )
        .unwrap();
        assert!(report.is_exact(), "{report:?}");
        assert_eq!(report.frames, 75);
        assert_eq!(restored.snapshot(), live.snapshot());
        assert_eq!(restored.estimator_config(), live.estimator_config());
        // Restored with a controller: held at all off (frames stopped) until the next frame.
        let held = restored.current_command();
        assert_eq!(held, live.current_command().held(CommandSource::Watchdog));
        assert!(restored.watchdog_tripped());
        // Both continue identically (estimator and controller state).
        let restored = Arc::new(restored);
        // (with the input stated, as the restored one holds all off until its next frame).
        for _ in 0..20 {
            let mut f = frame(k);
            f.applied = Some(AppliedSpec::Force(live.current_command().delivered));
            let (a, pa) = live.step(&f, &m).unwrap();
            commit(pa);
            let b = restored.step(&f, &m);
            // The restored copy writes to the same record: its seq is now taken.
            let (b, pb) = b.unwrap();
            assert!(
                pb.ack.unwrap().wait().is_err(),
                "the store refuses a duplicate seq"
            );
            assert_eq!(a, b);
            k += 1;
        }
    }
}

fn kind_is_sdc(spec: &SessionSpec) -> bool {
    matches!(spec.estimator, EstimatorConfig::Sdc(_))
}

#[test]
fn a_failed_write_is_refused_and_the_session_falls_back_to_its_record() {
    let m = Metrics::new().unwrap();
    let store = Arc::new(Store::in_memory().unwrap());
    let s = durable(controlled_spec(EstimatorConfig::default()), &store);
    for k in 0..10 {
        commit(s.step(&frame(k), &m).unwrap().1);
    }
    let before = s.snapshot();
    store.fail_log_writes(true);
    let (_, pending) = s.step(&frame(10), &m).unwrap();
    let err = pending.ack.unwrap().wait().unwrap_err();
    // What the API layer does with a failed write: refuse the frame, rebuild from the record
    // (inline here: no runtime).
    let refused = Pending::failed(&s, &err);
    assert!(matches!(refused, FrameError::Unavailable(_)), "{refused:?}");
    assert!(!s.is_broken(), "rebuilt");
    assert_eq!(
        s.snapshot(),
        before,
        "the unrecorded frame is gone from memory too"
    );
    store.fail_log_writes(false);
    let (out, p) = s.step(&frame(10), &m).unwrap();
    commit(p);
    assert_eq!(out.frame, 11);
    assert_eq!(store.frames(s.id().as_str()).unwrap().len(), 11);
}

#[test]
fn the_watchdog_zeroes_the_command_until_the_next_frame() {
    let m = Metrics::new().unwrap();
    let mut spec = controlled_spec(EstimatorConfig::default());
    if let Some(c) = &mut spec.controller {
        c.watchdog_secs = 0.2;
    }
    let s = Session::new(SessionId::random(), spec).unwrap();
    assert!(
        s.check_watchdog(now_ms() + 10_000).is_none(),
        "not armed before a frame"
    );
    let mut last = None;
    for k in 0..60 {
        last = Some(s.step(&frame(k), &m).unwrap().0);
    }
    let issued = last.unwrap().command;
    assert_eq!(issued.source, CommandSource::Controller);
    assert!(
        issued.amplitudes.fwd > 0.0,
        "the controller drives the swimmer"
    );
    let now = now_ms();
    assert!(
        s.check_watchdog(now + 100).is_none(),
        "0.1 s is within the limit"
    );
    let held = s.check_watchdog(now + 300).expect("trips after 0.2 s");
    assert_eq!(held.source, CommandSource::Watchdog);
    assert_eq!(held.amplitudes, TubeAmplitudes::default());
    assert_eq!(held.delivered, AppliedInput::default());
    assert_eq!(s.current_command(), held);
    assert!(s.watchdog_tripped());
    assert!(s.check_watchdog(now + 900).is_none(), "reported once");
    // The next frame assumes the zero command was applied, and re-arms the watchdog.
    let (next, _) = s.step(&frame(60), &m).unwrap();
    assert_eq!(next.applied, AppliedInput::default());
    assert_eq!(next.command.source, CommandSource::Controller);
    assert!(!s.watchdog_tripped());
    // Sessions without a controller have no watchdog.
    let plain = Session::new(
        SessionId::random(),
        SessionSpec {
            controller: None,
            ..controlled_spec(EstimatorConfig::default())
        },
    )
    .unwrap();
    let _ = plain.step(&frame(0), &m).unwrap();
    assert!(plain.check_watchdog(now_ms() + 100_000).is_none());
}

#[test]
fn commands_are_held_at_zero_while_the_track_is_lost() {
    let m = Metrics::new().unwrap();
    let s = Session::new(
        SessionId::random(),
        controlled_spec(EstimatorConfig::default()),
    )
    .unwrap();
    for k in 0..30 {
        let _ = s.step(&frame(k), &m).unwrap();
    }
    // The tracker loses the swimmer: frames keep coming with no position for 2 s (lost
    // after `lost_after` = 1 s), then it is found again.
    let mut saw_hold = false;
    for k in 30..120 {
        let mut f = frame(k);
        if k < 90 {
            f.z = Measurement {
                x: None,
                y: None,
                vx: None,
                vy: None,
            };
        }
        let (out, _) = s.step(&f, &m).unwrap();
        if out.health.holds_commands() {
            saw_hold = true;
            assert_eq!(
                out.command.source,
                CommandSource::Unhealthy,
                "{:?}",
                out.health
            );
            assert_eq!(out.command.amplitudes, TubeAmplitudes::default());
        } else {
            assert_ne!(out.command.source, CommandSource::Unhealthy);
        }
    }
    assert!(saw_hold, "2 s without a position must make the track lost");
    let health = s.snapshot().last.unwrap().health;
    assert!(!health.holds_commands(), "found again: {health:?}");
    assert_eq!(s.current_command().source, CommandSource::Controller);
}

/// The stored configuration is the resolved spec: it reads back equal, and written again it
/// is the same text (every f64 bit for bit, `-0.0` included), for every estimator kind, the
/// thesis preset, a controller and explicit limits.
#[test]
fn a_stored_spec_reads_back_bit_for_bit() {
    use crate::estimate::{SdcConfig, UkfConfig};
    let tenant = crate::auth::TenantId::default();
    let mut thesis = controlled_spec(EstimatorConfig::Sdc(SdcConfig::default()));
    thesis.preset = Preset::Thesis;
    thesis.params = SwimmerParams::thesis();
    thesis.initial.phi = -0.0;
    thesis.initial.x = 1.0 / 3.0 * 1e-3;
    let mut bounded = controlled_spec(EstimatorConfig::Ukf(UkfConfig::default()));
    bounded.controller = None;
    bounded.limits.max_speed = 0.01;
    bounded.limits.max_force = Some(2e-8);
    for spec in [controlled_spec(EstimatorConfig::default()), thesis, bounded] {
        let json = StoredConfig::new(&spec, &tenant).to_json();
        let back = StoredConfig::read(&json).unwrap();
        assert_eq!(back.spec, spec);
        assert_eq!(back.tenant, tenant);
        assert_eq!(StoredConfig::new(&back.spec, &tenant).to_json(), json);
        assert_eq!(StoredConfig::tenant_of(&json), Some(tenant.clone()));
    }
    // Another format is refused with the reason, not misread.
    let old = r#"{"format":1,"create":{},"tenant":"default"}"#;
    let err = StoredConfig::read(old).unwrap_err().to_string();
    assert!(err.contains("format 1"), "{err}");
}
