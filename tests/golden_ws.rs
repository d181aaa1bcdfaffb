//! Streaming a recorded run through the WebSocket gives the same estimates as the library
//! replay (`eval::replay_config`, what `microswim estimate` runs) with the same configuration.
//!
//! Configuration as in the CLI: swimmer = the file header's parameters, EKF and SDC with
//! defaults except `filter.noise.sigma_pos = header.noise.sigma`, initial =
//! `eval::initial_from_run(&run, 0.1)`, inputs zero-order hold: frame k's (F, τ) acts over
//! (t_k, t_{k+1}], so it is sent as `applied` with frame k+1 (frame 0 carries its own).

mod common;

use approx::assert_relative_eq;
use common::{recv, send, spawn};
use microswim::data::UltrasoundRun;
use microswim::estimate::{EkfConfig, Estimate, EstimatorConfig, SdcConfig};
use microswim::eval;
use serde_json::{Value, json};

fn shared_data(name: &str) -> String {
    let manifest = env!("CARGO_MANIFEST_DIR");
    let candidates = [
        std::env::var("MICROSWIM_SHARED").ok(),
        Some(format!("{manifest}/../shared")),
        Some(format!("{manifest}/../../shared")),
    ];
    for dir in candidates.into_iter().flatten() {
        if let Ok(text) = std::fs::read_to_string(format!("{dir}/data/{name}")) {
            return text;
        }
    }
    panic!("shared/data/{name} not found (set MICROSWIM_SHARED)");
}

fn configs(run: &UltrasoundRun) -> [EstimatorConfig; 2] {
    let sigma = run.header.noise.sigma.expect("header noise sigma");
    let mut ekf = EkfConfig::default();
    ekf.filter.noise.sigma_pos = sigma;
    let mut sdc = SdcConfig::default();
    sdc.filter.noise.sigma_pos = sigma;
    [EstimatorConfig::Ekf(ekf), EstimatorConfig::Sdc(sdc)]
}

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
    let init = eval::initial_from_run(&run, 0.1);
    let h = &run.header;
    let app = spawn(common::config()).await;
    for cfg in configs(&run) {
        let lib = eval::replay_config(&run, &cfg, &init).unwrap();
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
        let s = app.session(&id).await;
        assert_eq!(s["frames"], run.frames.len());
        eprintln!(
            "{file} {}: {} frames agree with the library replay to 1e-9, {identical} bit for bit",
            cfg.kind().as_str(),
            run.frames.len()
        );
    }
    app.stop().await;
}

#[tokio::test]
async fn circle_default_stream_equals_library_replay() {
    stream_matches_library("circle_default.ultrasound.csv").await;
}

#[tokio::test]
async fn circle_thesis_stream_equals_library_replay() {
    stream_matches_library("circle_thesis.ultrasound.csv").await;
}
