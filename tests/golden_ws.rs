//! Streaming a recorded run through the WebSocket gives the same estimates as the library
//! run (`eval::run_config`, what `microswim estimate` runs) with the same configuration.
//!
//! Configuration as in the CLI (`eval::default_setup`): swimmer = the file header's
//! parameters, EKF and SDC with defaults except `filter.noise.sigma_pos = header.noise.sigma`,
//! initial = `eval::initial_from_run(&run, 0.1)`, inputs zero-order hold: frame k's (F, τ) acts over
//! (t_k, t_{k+1}], so it is sent as `applied` with frame k+1 (frame 0 carries its own).

mod common;

use approx::assert_relative_eq;
use common::{recv, send, shared_data, spawn};
use microswim::data::UltrasoundRun;
use microswim::estimate::Estimate;
use microswim::eval;
use serde_json::{Value, json};

/// Asserts agreement to 1e-9 (relative); returns whether the state is bit-identical.
fn assert_same(reply: &Value, lib: &Estimate, k: usize) -> bool {
    let e = &reply["estimate"];
    let got = |v: &Value| v.as_f64().unwrap_or_else(|| panic!("frame {k}: {reply}"));
    let s = lib.std();
    let pairs = [
        (got(&reply["t"]), lib.t),
        (got(&e["x"]), lib.state[0]),
        (got(&e["vx"]), lib.state[1]),
        (got(&e["y"]), lib.state[2]),
        (got(&e["vy"]), lib.state[3]),
        (got(&e["phi_unwrapped"]), lib.state[4]),
        (got(&e["omega"]), lib.state[5]),
        (got(&e["std"]["x"]), s[0]),
        (got(&e["std"]["phi"]), s[4]),
        (got(&reply["diagnostics"]["nis"]), lib.nis),
    ];
    for (i, (a, b)) in pairs.into_iter().enumerate() {
        assert_relative_eq!(a, b, max_relative = 1e-9, epsilon = 1e-300);
        assert!(a.is_finite(), "frame {k} component {i}");
    }
    pairs.iter().all(|(a, b)| a.to_bits() == b.to_bits())
}

async fn stream_matches_library(file: &str) {
    let run = UltrasoundRun::parse(&shared_data(file)).unwrap();
    let (params, configs, init) = eval::default_setup(&run);
    assert_eq!(params, run.header.params());
    let h = &run.header;
    let app = spawn(common::config()).await;
    for cfg in configs {
        let lib = eval::run_config(&run, &cfg, &init).unwrap();
        assert!(lib.refused.is_empty(), "{:?}", lib.refused);
        let id = app
            .create(json!({
                "swimmer": {"mass": h.m, "inertia": h.i0, "xv1": h.xv1, "yv2": h.yv2,
                    "nv3": h.nv3, "friction": h.friction, "friction_eps": h.friction_eps},
                "estimator": serde_json::to_value(&cfg).unwrap(),
                "initial": serde_json::to_value(init).unwrap(),
            }))
            .await;
        let mut ws = app.ws(&id).await;
        let mut identical = 0;
        for (k, f) in run.frames.iter().enumerate() {
            let u = &run.frames[k.saturating_sub(1)];
            let mut msg = json!({"op": "frame", "seq": k, "t": f.t,
                "applied": {"force": u.force, "torque": u.torque}});
            for (name, v) in [("x", f.x), ("y", f.y), ("vx", f.vx), ("vy", f.vy)] {
                if let Some(v) = v {
                    msg[name] = json!(v);
                }
            }
            send(&mut ws, msg).await;
            let r = recv(&mut ws).await;
            assert_eq!(r["op"], "estimate", "frame {k}: {r}");
            assert_eq!(r["seq"], k);
            identical += usize::from(assert_same(&r, &lib.estimates[k], k));
        }
        assert_eq!(identical, run.frames.len(), "not bit-identical");
        let s = app.session(&id).await;
        assert_eq!(s["frames"], run.frames.len());
        eprintln!(
            "{file} {}: {} frames agree with the library run to 1e-9, {identical} bit for bit",
            cfg.kind().as_str(),
            run.frames.len()
        );
    }
    app.stop().await;
}

#[tokio::test]
async fn circle_default_stream_equals_library_run() {
    stream_matches_library("circle_default.ultrasound.csv").await;
}

#[tokio::test]
async fn circle_thesis_stream_equals_library_run() {
    stream_matches_library("circle_thesis.ultrasound.csv").await;
}

/// The closed loop of `sim::closed_loop` (figure-8, EKF feedback, the service's controller and
/// input switch) driven through the WebSocket: the simulator's measurements go in without
/// `applied` (so the session's own last command is assumed applied, as the lab's hardware
/// would), and the estimates, amplitudes and delivered inputs must match the simulator's.
#[tokio::test]
async fn closed_loop_through_the_stream_equals_the_simulator() {
    use microswim::model::SwimmerParams;
    use microswim::sim::UltrasoundTracker;
    use microswim::sim::closed_loop::ClosedLoop;
    let params = SwimmerParams::default_preset();
    let seed = 7;
    let setup = ClosedLoop::figure8(params, seed);
    let (samples, summary) = setup.run(|_, _| {}).unwrap();
    // The simulator's initial state (closed_loop.rs): the reference's start pose.
    let plant = params.to_plant();
    let sig0 = setup.reference.signals(&plant, 0.0).unwrap();
    let app = spawn(common::config()).await;
    let id = app
        .create(json!({
            "estimator": serde_json::to_value(&setup.estimator).unwrap(),
            "initial": {"x": samples[0].truth[0], "y": samples[0].truth[2], "phi": sig0.phi,
                "sigma_pos": setup.ultrasound.sigma.max(1e-6), "sigma_phi": 0.1},
            "controller": {"reference": {"kind": "figure8"}},
        }))
        .await;
    let mut ws = app.ws(&id).await;
    let mut tracker = UltrasoundTracker::new(setup.ultrasound, seed);
    let mut worst = 0.0f64;
    for (k, s) in samples.iter().enumerate() {
        let reading = tracker.read(s.t, [s.truth[0], s.truth[2]]);
        let mut msg = json!({"op": "frame", "seq": k, "t": s.t});
        if let Some(x) = reading.pos[0] {
            msg["x"] = json!(x);
        }
        if let Some(y) = reading.pos[1] {
            msg["y"] = json!(y);
        }
        send(&mut ws, msg).await;
        let r = recv(&mut ws).await;
        assert_eq!(r["op"], "estimate", "frame {k}: {r}");
        assert_eq!(r["command"]["source"], "controller", "frame {k}: {r}");
        let got = |v: &Value| v.as_f64().unwrap();
        let e = &r["estimate"];
        let c = &r["command"];
        let pairs = [
            (got(&e["x"]), s.estimate[0], 1e-9),
            (got(&e["vx"]), s.estimate[1], 1e-12),
            (got(&e["y"]), s.estimate[2], 1e-9),
            (got(&e["vy"]), s.estimate[3], 1e-12),
            (got(&e["phi_unwrapped"]), s.estimate[4], 1e-6),
            (got(&c["amplitudes"]["fwd"]), s.amplitudes[0], 1e-12),
            (got(&c["amplitudes"]["ccw"]), s.amplitudes[1], 1e-12),
            (got(&c["amplitudes"]["cw"]), s.amplitudes[2], 1e-12),
            (got(&c["force"]), s.applied[0], 1e-16),
            (got(&c["torque"]), s.applied[1], 1e-19),
        ];
        for (i, (a, b, abs)) in pairs.into_iter().enumerate() {
            worst = worst.max((a - b).abs() / abs);
            assert!(
                (a - b).abs() <= abs + 1e-6 * b.abs(),
                "frame {k} quantity {i}: service {a} vs simulator {b}"
            );
        }
    }
    eprintln!(
        "closed loop: {} frames match the simulator (worst error {worst:.2e} of tolerance); \
         simulator RMS tracking error {:.1} µm",
        samples.len(),
        summary.rms_second_half * 1e6
    );
    app.stop().await;
}

/// Issue 14's service acceptance: a session created with no `initial.phi` (and one 3 rad off
/// with `sigma_phi` = π) on mismatch_public, streamed over the WebSocket, has its heading
/// within 5° of the truth from 5 s on, for every kind (the UKF within 6°: see
/// docs/science.md), and every reply's calibration and std are finite.
#[tokio::test]
async fn an_unknown_heading_is_acquired_over_the_stream() {
    let run = UltrasoundRun::parse(&shared_data("mismatch_public.ultrasound.csv")).unwrap();
    let h = &run.header;
    let f0 = &run.frames[0];
    let truth0 = f0.truth.unwrap();
    let app = spawn(common::config()).await;
    for kind in ["ekf", "sdc", "ukf"] {
        for initial in [
            json!({"x": f0.x, "y": f0.y, "sigma_pos": 5e-5}),
            json!({"x": f0.x, "y": f0.y, "sigma_pos": 5e-5,
                "phi": truth0.phi + 3.0, "sigma_phi": std::f64::consts::PI}),
        ] {
            let id = app
                .create(json!({
                    "swimmer": {"mass": h.m, "inertia": h.i0, "xv1": h.xv1, "yv2": h.yv2,
                        "nv3": h.nv3, "friction": h.friction, "friction_eps": h.friction_eps},
                    "estimator": {"kind": kind,
                        "filter": {"noise": {"sigma_pos": h.noise.sigma.unwrap()}}},
                    "initial": initial,
                }))
                .await;
            let mut ws = app.ws(&id).await;
            let mut worst_after_5s: f64 = 0.0;
            let mut first_std_phi = None;
            for (k, f) in run.frames.iter().enumerate() {
                let u = &run.frames[k.saturating_sub(1)];
                let mut msg = json!({"op": "frame", "seq": k, "t": f.t,
                    "applied": {"force": u.force, "torque": u.torque}});
                for (name, v) in [("x", f.x), ("y", f.y)] {
                    if let Some(v) = v {
                        msg[name] = json!(v);
                    }
                }
                send(&mut ws, msg).await;
                let r = recv(&mut ws).await;
                assert_eq!(r["op"], "estimate", "{kind} frame {k}: {r}");
                let e = &r["estimate"];
                let phi = e["phi"].as_f64().unwrap();
                let std_phi = e["std"]["phi"].as_f64().unwrap();
                assert!(std_phi.is_finite());
                first_std_phi.get_or_insert(std_phi);
                let kf = e["calibration"]["thrust"]["value"].as_f64().unwrap();
                assert!(kf.is_finite() && kf > 0.0);
                let err = microswim::estimate::wrap_angle(phi - f.truth.unwrap().phi).abs();
                if f.t >= 5.0 {
                    worst_after_5s = worst_after_5s.max(err);
                }
            }
            // While the heading is unknown the reply says so: σ_φ starts near a radian or more.
            assert!(first_std_phi.unwrap() > 1.0, "{kind}: σφ {first_std_phi:?}");
            let bound: f64 = if kind == "ukf" { 6.0 } else { 5.0 };
            eprintln!(
                "{kind} initial {initial}: worst heading error after 5 s {:.2}°",
                worst_after_5s.to_degrees()
            );
            assert!(worst_after_5s < bound.to_radians(), "{kind} {initial}");
        }
    }
    app.stop().await;
}
