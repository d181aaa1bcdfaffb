//! `microswim demo --closed-loop`: the service's tracking controller steers the simulated
//! swimmer through the amplitudes it answers, over the real WebSocket, and the swimmer follows
//! the figure-8, also when the tank's actuator is off by the mismatch_public gains.

mod common;

use microswim::cli::demo::{CLOSED_LOOP_SECS, DemoArgs, closed_loop};

fn args(url: String, thrust_gain: f64, torque_gain: f64) -> DemoArgs {
    DemoArgs {
        url,
        key: None,
        estimator: "ekf".into(),
        seed: 4,
        speed: 100.0,
        runs: 1,
        thrust_gain,
        torque_gain,
        dropout: 0.0,
        closed_loop: true,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_service_steers_the_virtual_swimmer_along_the_figure8() {
    let app = common::spawn(common::config()).await;
    let host = app.addr.to_string();
    let base = format!("http://{host}");
    for (thrust, torque) in [(1.0, 1.0), (0.93, 1.08)] {
        let a = args(base.clone(), thrust, torque);
        let out = closed_loop(&a, &host, &base, 0).await.unwrap();
        eprintln!(
            "closed loop, tank gains {thrust} / {torque}: RMS {:.3} µm over the second half",
            out.rms_tracking * 1e6
        );
        assert_eq!(out.frames, (CLOSED_LOOP_SECS * 30.0) as usize + 1);
        assert_eq!(
            out.uncommanded, 0,
            "every frame was answered with a command"
        );
        // The figure-8 is 5 × 3 mm; 0.15 mm RMS is the in-process closed loop's acceptance
        // (src/sim/closed_loop.rs).
        assert!(
            out.rms_tracking < 0.15e-3,
            "RMS {} µm with gains {thrust} / {torque}",
            out.rms_tracking * 1e6
        );
    }
    // The same loop in process (src/sim/closed_loop.rs: its own estimator and controller,
    // the same reference, switch limit, seed and tracker) lands on the same error: the
    // service's command path is the library's.
    let lib = microswim::sim::closed_loop::ClosedLoop {
        duration: CLOSED_LOOP_SECS,
        ..microswim::sim::closed_loop::ClosedLoop::figure8(
            microswim::model::SwimmerParams::default_preset(),
            4,
        )
    };
    let (_, summary) = lib.run(|_, _| {}).unwrap();
    let served = closed_loop(&args(base.clone(), 1.0, 1.0), &host, &base, 0)
        .await
        .unwrap();
    eprintln!(
        "in process: RMS {:.3} µm; through the service {:.3} µm",
        summary.rms_second_half * 1e6,
        served.rms_tracking * 1e6
    );
    let gap = (served.rms_tracking - summary.rms_second_half).abs();
    assert!(
        gap <= 0.05 * summary.rms_second_half,
        "{summary:?} against {served:?}"
    );
    app.stop().await;
}
