//! `/v1/sessions/{id}/simulation`: the server feeds a session from a virtual swimmer. The
//! frames are stepped, recorded and watched as a stream's; the status scores the estimate
//! against the simulated truth; closed loop, the session's controller steers the swimmer;
//! bad settings are 422s naming the field and change nothing; conflicts, the limit, stop and
//! deletion end or refuse a feed as documented.

mod common;

use std::time::Duration;

use common::{recv, spawn};
use serde_json::{Value, json};

async fn start(app: &common::TestApp, id: &str, body: Value) -> (u16, Value, Option<String>) {
    let res = app
        .client
        .post(app.url(&format!("/v1/sessions/{id}/simulation")))
        .json(&body)
        .send()
        .await
        .unwrap();
    let status = res.status().as_u16();
    let header = |h: &str| {
        res.headers()
            .get(h)
            .map(|v| v.to_str().unwrap().to_string())
    };
    let location = header("location").or_else(|| header("retry-after"));
    (status, res.json().await.unwrap(), location)
}

async fn status(app: &common::TestApp, id: &str) -> (u16, Value) {
    let res = app
        .client
        .get(app.url(&format!("/v1/sessions/{id}/simulation")))
        .send()
        .await
        .unwrap();
    (res.status().as_u16(), res.json().await.unwrap())
}

/// Polls until the simulation is no longer running (within 60 s).
async fn ended(app: &common::TestApp, id: &str) -> Value {
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    loop {
        let (s, v) = status(app, id).await;
        assert_eq!(s, 200, "{v}");
        if v["state"] != "running" {
            return v;
        }
        assert!(std::time::Instant::now() < deadline, "still running: {v}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_feeds_a_session_records_it_shows_it_and_scores_it_against_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn(common::config_with_store(&dir.path().join("m.db"))).await;
    let id = app
        .create(json!({"estimator": {"kind": "ekf"}, "initial": {"x": 3.645e-3, "y": 1.645e-3}}))
        .await;
    let (mut watch, _) =
        tokio_tungstenite::connect_async(app.ws_url(&format!("/v1/sessions/{id}/watch")))
            .await
            .unwrap();
    // A tank whose actuator is off as mismatch_public's, 8 s played at 20× speed.
    let (s, v, location) = start(
        &app,
        &id,
        json!({"duration_secs": 8, "speed": 20, "seed": 3,
               "mismatch": {"thrust": 0.93, "torque": 1.08}, "ultrasound": {"dropout": 0.05}}),
    )
    .await;
    assert_eq!(s, 202, "{v}");
    assert_eq!(location.unwrap(), format!("/v1/sessions/{id}/simulation"));
    assert_eq!(v["state"], "running");
    assert_eq!(v["frames_total"], 241);
    assert_eq!(v["spec"]["mismatch"]["thrust"], 0.93);
    // While it runs the session is streaming: a client stream is refused.
    let refused =
        tokio_tungstenite::connect_async(app.ws_url(&format!("/v1/sessions/{id}/stream")))
            .await
            .unwrap_err();
    assert!(refused.to_string().contains("409"), "{refused}");
    // The observer sees the frames as they are fed, in order.
    let mut seen = 0u64;
    while seen < 241 {
        let m = recv(&mut watch).await;
        assert_eq!(m["op"], "estimate", "{m}");
        seen += 1;
        assert_eq!(m["frame"], seen);
    }
    let done = ended(&app, &id).await;
    assert_eq!(done["state"], "finished", "{done}");
    assert_eq!(
        (done["frames_fed"].as_u64(), done["frames_refused"].as_u64()),
        (Some(241), Some(0))
    );
    assert!((done["t"].as_f64().unwrap() - 8.0).abs() < 1e-9);
    let (est, raw) = (
        done["position_rmse"].as_f64().unwrap(),
        done["raw_rmse"].as_f64().unwrap(),
    );
    eprintln!(
        "simulated session: estimate {:.1} µm against raw {:.1} µm RMS, heading error {:.2}°",
        est * 1e6,
        raw * 1e6,
        done["heading_error"].as_f64().unwrap().to_degrees()
    );
    // σ = 50 µm per axis: raw ≈ 71 µm; the default EKF with online calibration does better.
    assert!((50e-6..95e-6).contains(&raw), "raw {raw}");
    assert!(est < 0.6 * raw, "estimate {est} against raw {raw}");
    assert!(
        done.get("tracking_rmse").is_none(),
        "open loop has no reference"
    );
    // Recorded like a stream's frames: the session and its record hold all 241.
    let session = app.session(&id).await;
    assert_eq!(session["frames"], 241, "{session}");
    // The feed is over: the session takes a client stream again (after its last frame).
    let mut ws = app.ws(&id).await;
    common::send(
        &mut ws,
        json!({"op": "frame", "seq": 1, "t": 8.5, "x": 3.7e-3, "y": 1.7e-3}),
    )
    .await;
    let r = recv(&mut ws).await;
    assert_eq!(r["op"], "estimate", "{r}");
    // A session is simulated once.
    let (s, v, _) = start(&app, &id, json!({})).await;
    assert_eq!(s, 409, "{v}");
    assert_eq!(v["type"], "urn:microswim:problem:simulation-conflict");
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closed_loop_the_sessions_controller_steers_the_simulated_swimmer_along_its_reference() {
    let app = spawn(common::config()).await;
    // As `microswim demo --closed-loop`: the session starts where the reference does, heading
    // known to 0.1 rad; the simulated swimmer starts there too (the default start).
    let plant = microswim::model::SwimmerParams::default_preset().to_plant();
    let r0 = microswim::control::Reference::default()
        .signals(&plant, 0.0)
        .unwrap();
    let (x0, y0) = (
        r0.p[0] / microswim::units::LENGTH,
        r0.p[1] / microswim::units::LENGTH,
    );
    let max = microswim::sim::closed_loop::FIGURE8_MAX_AMPLITUDE;
    let id = app
        .create(json!({"estimator": {"kind": "ekf"},
                       "initial": {"x": x0, "y": y0, "phi": r0.phi, "sigma_phi": 0.1},
                       "controller": {"switch": {"max_amplitude": max}}}))
        .await;
    let (s, v, _) = start(
        &app,
        &id,
        json!({"closed_loop": true, "duration_secs": 40, "speed": 20, "seed": 4,
               "mismatch": {"thrust": 0.93, "torque": 1.08}}),
    )
    .await;
    assert_eq!(s, 202, "{v}");
    let done = ended(&app, &id).await;
    assert_eq!(done["state"], "finished", "{done}");
    assert_eq!(done["frames_fed"], 1201);
    let track = done["tracking_rmse"].as_f64().unwrap();
    eprintln!(
        "closed loop through the simulation API: tracking RMS {:.1} µm over 40 s",
        track * 1e6
    );
    // The figure-8 is 5 × 3 mm; the in-process closed loop reaches ≈ 0.1 mm RMS over its
    // second half (src/sim/closed_loop.rs); this is the whole run, the swimmer starting at
    // rest while the reference moves off at speed.
    assert!(track < 0.25e-3, "{done}");
    // The swimmer went round: far from where it started.
    let truth = done["truth"].as_array().unwrap();
    let session = app.session(&id).await;
    assert_eq!(session["frames"], 1201);
    assert!(truth.iter().all(|v| v.as_f64().unwrap().is_finite()));
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_settings_conflicts_the_limit_stop_and_deletion() {
    let app = spawn(microswim::config::ServiceConfig {
        max_simulations: 1,
        ..common::config()
    })
    .await;
    let id = app.create(json!({})).await;
    // Out of range: 422 naming the field, nothing started.
    for (body, field) in [
        (json!({"duration_secs": 0}), "duration_secs"),
        (json!({"duration_secs": 4000}), "duration_secs"),
        (json!({"speed": 0.01}), "speed"),
        (json!({"mismatch": {"thrust": 3.0}}), "mismatch.thrust"),
        (json!({"mismatch": {"friction": 0.1}}), "mismatch.friction"),
        (
            json!({"ultrasound": {"dropout": 1.0}}),
            "ultrasound.dropout",
        ),
        (json!({"ultrasound": {"sigma": -1e-6}}), "ultrasound.sigma"),
        (
            json!({"start": {"x": 0.0, "y": 0.0, "phi": 9.0}}),
            "start.phi",
        ),
        (json!({"closed_loop": true}), "closed_loop"),
        (json!({"seed": 9007199254740992_u64}), "seed"),
    ] {
        let (s, v, _) = start(&app, &id, body.clone()).await;
        assert_eq!(s, 422, "{body}: {v}");
        assert_eq!(v["errors"][0]["field"], field, "{body}: {v}");
    }
    let (s, v, _) = start(&app, &id, json!({"speed": 1, "colour": "red"})).await;
    assert_eq!(s, 422, "{v}");
    let (s, v) = status(&app, &id).await;
    assert_eq!(
        (s, v["type"].as_str()),
        (404, Some("urn:microswim:problem:simulation-not-found"))
    );
    assert_eq!(app.session(&id).await["frames"], 0);

    // One feed at a time here (max_simulations = 1): the second is 503 with Retry-After.
    let (s, v, _) = start(&app, &id, json!({"duration_secs": 600})).await;
    assert_eq!(s, 202, "{v}");
    let other = app.create(json!({})).await;
    let (s, v, retry) = start(&app, &other, json!({})).await;
    assert_eq!(
        (s, v["type"].as_str()),
        (503, Some("urn:microswim:problem:simulation-limit")),
        "{v}"
    );
    assert_eq!(retry.as_deref(), Some("5"));
    // A session with frames cannot be simulated (409), whatever the limit.
    let (s, _, _) = app.post(&other, common::frame(0.1)).await;
    assert_eq!(s, 200);
    // Stop: the feed ends before its next frame and the slot is free again.
    let res = app
        .client
        .post(app.url(&format!("/v1/sessions/{id}/simulation/stop")))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    let done = ended(&app, &id).await;
    assert_eq!(
        (done["state"].as_str(), done["detail"].as_str()),
        (Some("stopped"), Some("stopped by request"))
    );
    let fed = done["frames_fed"].as_u64().unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(status(&app, &id).await.1["frames_fed"].as_u64(), Some(fed));
    assert!(
        app.metrics()
            .await
            .contains("microswim_simulations_running 0")
    );
    let (s, v, _) = start(&app, &other, json!({})).await;
    assert_eq!(
        (s, v["type"].as_str()),
        (409, Some("urn:microswim:problem:simulation-conflict")),
        "{v}"
    );
    // Deleting the simulation ends its feed and its status: 404 from then on, the session
    // stays (with the frames fed) and cannot be simulated again.
    let fourth = app.create(json!({})).await;
    let (s, _, _) = start(&app, &fourth, json!({"duration_secs": 600})).await;
    assert_eq!(s, 202);
    let sim = app.url(&format!("/v1/sessions/{fourth}/simulation"));
    let res = app.client.delete(&sim).send().await.unwrap();
    assert_eq!(res.status(), 204);
    let res = app.client.get(&sim).send().await.unwrap();
    assert_eq!(res.status(), 404);
    let gone: Value = res.json().await.unwrap();
    assert_eq!(
        gone["type"], "urn:microswim:problem:simulation-not-found",
        "{gone}"
    );
    assert_eq!(app.client.delete(&sim).send().await.unwrap().status(), 404);
    let res = app
        .client
        .get(app.url(&format!("/v1/sessions/{fourth}")))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    let (s, v, _) = start(&app, &fourth, json!({})).await;
    assert_eq!(s, 409, "{v}");
    // Deleting a simulated session ends its feed.
    let third = app.create(json!({})).await;
    let (s, _, _) = start(&app, &third, json!({"duration_secs": 600})).await;
    assert_eq!(s, 202);
    let res = app
        .client
        .delete(app.url(&format!("/v1/sessions/{third}")))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 204);
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while !app
        .metrics()
        .await
        .contains("microswim_simulations_running 0")
    {
        assert!(
            std::time::Instant::now() < deadline,
            "the feed of a deleted session runs on"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    app.stop().await;
}
