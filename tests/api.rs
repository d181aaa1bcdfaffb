//! REST API against the real server on 127.0.0.1:0: sessions, measurements, every bad-input
//! case of the issue (status, problem body, and the session unchanged afterwards), the cap,
//! TTL expiry, health and metrics.

mod common;

use std::time::Duration;

use common::{frame, spawn, state_of, validate};
use serde_json::{Value, json};

/// Checks a problem answer: status, media type, RFC 9457 members and the offending field.
fn assert_problem(got: &(u16, String, Value), status: u16, kind: &str, field: &str) {
    let (s, ct, body) = got;
    assert_eq!(*s, status, "{body}");
    assert_eq!(ct, "application/problem+json", "{body}");
    assert_eq!(
        body["type"],
        format!("urn:microswim:problem:{kind}"),
        "{body}"
    );
    assert!(
        body["title"].as_str().is_some_and(|t| !t.is_empty()),
        "{body}"
    );
    assert_eq!(body["status"], status, "{body}");
    assert!(
        body["detail"].as_str().is_some_and(|t| !t.is_empty()),
        "{body}"
    );
    let fields: Vec<&str> = body["errors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["field"].as_str().unwrap())
        .collect();
    assert!(fields.contains(&field), "expected field {field} in {body}");
    validate(&common::spec(), "Problem", body).unwrap();
}

#[tokio::test]
async fn session_crud() {
    let app = spawn(common::config()).await;
    let spec = common::spec();
    let res = app
        .client
        .post(app.url("/v1/sessions"))
        .json(&json!({"estimator": {"kind": "sdc"}, "initial": {"x": 1e-3, "y": 2e-3, "phi": 0.5, "sigma_phi": 0.2}}))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 201);
    let location = res.headers()["location"].to_str().unwrap().to_string();
    let created: Value = res.json().await.unwrap();
    validate(&spec, "SessionDto", &created).unwrap();
    let id = created["id"].as_str().unwrap();
    assert_eq!(location, format!("/v1/sessions/{id}"));
    assert_eq!(created["estimator"]["kind"], "sdc");
    assert_eq!(
        created["estimator"]["rho"],
        json!([0.2, 0.2, 0.2, 0.2, 0.2])
    );
    assert_eq!(created["initial"]["phi"], 0.5);
    assert_eq!(created["initial"]["sigma_phi"], 0.2);
    assert_eq!(created["swimmer"]["preset"], "default");
    assert_eq!(created["frames"], 0);
    assert!(created["latest"].is_null());
    assert!(created["warnings"].as_array().unwrap().is_empty());

    let got = app.session(id).await;
    validate(&spec, "SessionDto", &got).unwrap();
    assert_eq!(got["estimator"], created["estimator"]);

    // An empty body is the all-defaults session; the thesis preset comes with warnings.
    let res = app
        .client
        .post(app.url("/v1/sessions"))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 201);
    let default: Value = res.json().await.unwrap();
    assert_eq!(default["estimator"]["kind"], "ekf");
    let thesis = app
        .create(json!({"swimmer": {"preset": "thesis", "mass": 1.6e-7}}))
        .await;
    let thesis = app.session(&thesis).await;
    assert_eq!(thesis["swimmer"]["preset"], "thesis");
    assert_eq!(thesis["swimmer"]["mass"], 1.6e-7);
    assert_eq!(thesis["swimmer"]["nv3"], 1.1918e-8);
    assert!(!thesis["warnings"].as_array().unwrap().is_empty());
    let explicit = app
        .create(
            json!({"swimmer": {"mass": 2e-7, "inertia": 2e-14, "xv1": 1e-6, "yv2": 4e-6,
            "nv3": 1e-12, "friction": [0, 0, 0], "friction_eps": [1e-5, 0.1]}}),
        )
        .await;
    assert_eq!(
        app.session(&explicit).await["swimmer"]["friction"],
        json!([0.0, 0.0, 0.0])
    );

    let list: Value = app.get_json("/v1/sessions").await;
    validate(&spec, "SessionList", &list).unwrap();
    assert_eq!(list["count"], 4);
    assert_eq!(list["sessions"][0]["id"], id, "oldest first");

    let res = app
        .client
        .delete(app.url(&format!("/v1/sessions/{id}")))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 204);
    for _ in 0..2 {
        let res = app
            .client
            .get(app.url(&format!("/v1/sessions/{id}")))
            .send()
            .await
            .unwrap();
        assert_eq!(res.status(), 404);
        let res = app
            .client
            .delete(app.url(&format!("/v1/sessions/{id}")))
            .send()
            .await
            .unwrap();
        assert_eq!(res.status(), 404);
    }
    app.stop().await;
}

#[tokio::test]
async fn single_frames_and_batches() {
    let app = spawn(common::config()).await;
    let spec = common::spec();
    let id = app.create(json!({})).await;
    let r = app.post(&id, frame(0.0)).await;
    assert_eq!(r.0, 200, "{}", r.2);
    validate(&spec, "EstimateReply", &r.2).unwrap();
    validate(&spec, "MeasurementReply", &r.2).unwrap();
    assert_eq!(r.2["frame"], 1);
    assert_eq!(r.2["t"], 0.0);
    assert_eq!(r.2["diagnostics"]["gain"], "update_only");
    assert_eq!(r.2["diagnostics"]["channels"]["x"], "accepted");
    assert_eq!(r.2["diagnostics"]["channels"]["vx"], "absent");
    assert_eq!(r.2["diagnostics"]["applied"]["source"], "last_command");
    assert_eq!(r.2["command"]["source"], "none");
    assert_eq!(
        r.2["command"]["amplitudes"],
        json!({"fwd": 0.0, "ccw": 0.0, "cw": 0.0})
    );
    assert_eq!(r.2["command"]["frequencies"]["fwd"], 5300.0);
    assert!(r.2["estimate"].get("covariance").is_none());

    // x only, with the applied input as amplitudes; full covariance on request.
    let res = app
        .client
        .post(app.url(&format!("/v1/sessions/{id}/measurements?covariance=true")))
        .json(&json!({"t": 1.0 / 30.0, "x": 3.65e-3, "applied": {"amplitudes": {"fwd": 1e-6}}}))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    let r: Value = res.json().await.unwrap();
    validate(&spec, "EstimateReply", &r).unwrap();
    assert_eq!(r["diagnostics"]["channels"]["y"], "absent");
    assert_eq!(r["diagnostics"]["nis_dof"], 1);
    assert_eq!(r["diagnostics"]["applied"]["source"], "frame");
    assert!(r["diagnostics"]["applied"]["force"].as_f64().unwrap() > 0.0);
    let cov = r["estimate"]["covariance"].as_array().unwrap();
    assert_eq!(cov.len(), 6);
    let sx = r["estimate"]["std"]["x"].as_f64().unwrap();
    approx::assert_relative_eq!(cov[0][0].as_f64().unwrap().sqrt(), sx, max_relative = 1e-12);

    let frames: Vec<Value> = (2..6)
        .map(|k| {
            json!({"t": k as f64 / 30.0, "x": 3.645e-3, "y": 3.645e-3,
            "applied": {"force": 3e-9, "torque": 1e-12}})
        })
        .collect();
    let r = app.post(&id, json!({"frames": frames})).await;
    assert_eq!(r.0, 200, "{}", r.2);
    validate(&spec, "BatchReply", &r.2).unwrap();
    validate(&spec, "MeasurementReply", &r.2).unwrap();
    let results = r.2["results"].as_array().unwrap();
    assert_eq!(results.len(), 4);
    assert_eq!(results[3]["frame"], 6);
    assert_eq!(results[0]["diagnostics"]["applied"]["torque"], 1e-12);
    let s = app.session(&id).await;
    assert_eq!(s["frames"], 6);
    assert_eq!(s["latest"], results[3]);
    app.stop().await;
}

#[tokio::test]
async fn bad_frames_change_nothing() {
    let mut cfg = common::config();
    cfg.max_batch_frames = 8;
    let app = spawn(cfg).await;
    let id = app
        .create(json!({"estimator": {"kind": "ekf", "filter": {"max_gap": 5.0}}}))
        .await;
    assert_eq!(app.post(&id, frame(0.0)).await.0, 200);
    assert_eq!(app.post(&id, frame(0.1)).await.0, 200);
    let before = state_of(&app.session(&id).await);

    let cases: Vec<(&str, u16, &str, &str)> = vec![
        // NaN / Inf are not JSON numbers: refused at parse time, naming the field.
        (
            r#"{"t": 0.2, "x": NaN, "y": 3.6e-3}"#,
            422,
            "non-finite-number",
            "x",
        ),
        (
            r#"{"t": 0.2, "x": 3.6e-3, "y": Infinity}"#,
            422,
            "non-finite-number",
            "y",
        ),
        (
            r#"{"t": 0.2, "x": -Infinity}"#,
            422,
            "non-finite-number",
            "x",
        ),
        (r#"{"t": 0.2, "vx": 1e999}"#, 422, "non-finite-number", "vx"),
        (
            r#"{"t": 0.2, "x": 1e-3, "applied": {"force": NaN, "torque": 0}}"#,
            422,
            "non-finite-number",
            "applied.force",
        ),
        (
            r#"{"frames": [{"t": 0.2}, {"t": 0.3, "y": NaN}]}"#,
            422,
            "non-finite-number",
            "frames[1].y",
        ),
        // Time going backwards, repeated, absurd gap.
        (
            r#"{"t": 0.05, "x": 3.6e-3}"#,
            422,
            "time-not-increasing",
            "t",
        ),
        (
            r#"{"t": 0.1, "x": 3.6e-3}"#,
            422,
            "time-not-increasing",
            "t",
        ),
        (r#"{"t": 1e6, "x": 3.6e-3}"#, 422, "gap-too-large", "t"),
        // An atomic batch whose third frame goes back in time: nothing of it is applied.
        (
            r#"{"frames": [{"t": 0.2, "x": 3.6e-3}, {"t": 0.3}, {"t": 0.25}]}"#,
            422,
            "time-not-increasing",
            "frames[2].t",
        ),
        (
            r#"{"frames": [{"t": 0.2}, {"t": 100.0}]}"#,
            422,
            "gap-too-large",
            "frames[1].t",
        ),
        // Malformed JSON and wrong shapes.
        (r#"{"t": 0.2, "x": "#, 400, "malformed-json", "x"),
        (r#"{"t": 0.2, "x": 1e-3}}"#, 400, "malformed-json", "body"),
        (r#"[1, 2]"#, 422, "invalid-field", "body"),
        (r#"{"t": "soon"}"#, 422, "invalid-field", "t"),
        (r#"{"x": 1e-3}"#, 422, "invalid-field", "t"),
        (r#"{"t": 0.2, "z": 1e-3}"#, 422, "invalid-field", "z"),
        (
            r#"{"t": 0.2, "applied": {"force": 1e-9}}"#,
            422,
            "invalid-field",
            "applied.torque",
        ),
        (
            r#"{"t": 0.2, "applied": {"force": 1e-9, "torque": 0, "amplitudes": {}}}"#,
            422,
            "invalid-field",
            "applied",
        ),
        (
            r#"{"t": 0.2, "applied": {"amplitudes": {"fwd": -1e-6}}}"#,
            422,
            "invalid-field",
            "applied.amplitudes.fwd",
        ),
        (r#"{"frames": []}"#, 422, "invalid-field", "frames"),
        (
            r#"{"frames": [{"t": 0.2}], "t": 0.2}"#,
            422,
            "invalid-field",
            "frames",
        ),
    ];
    for (body, status, kind, field) in &cases {
        let r = app.post_raw(&id, body).await;
        assert_problem(&r, *status, kind, field);
        if body.contains("frames[2]") || field.starts_with("frames[") {
            assert!(r.2["index"].is_number(), "{}", r.2);
        }
        assert_eq!(state_of(&app.session(&id).await), before, "after {body}");
    }
    // The failing index of a batch.
    let r = app
        .post_raw(
            &id,
            r#"{"frames": [{"t": 0.2, "x": 3.6e-3}, {"t": 0.3}, {"t": 0.25}]}"#,
        )
        .await;
    assert_eq!(r.2["index"], 2);

    // Too many frames; an oversized body; not JSON at all.
    let many: Vec<Value> = (0..9).map(|k| json!({"t": 1.0 + k as f64})).collect();
    let r = app.post(&id, json!({"frames": many})).await;
    assert_problem(&r, 422, "invalid-field", "frames");
    let huge = format!(
        r#"{{"t": 0.2, "x": 1e-3, "pad": "{}"}}"#,
        "x".repeat(64 * 1024)
    );
    let r = app.post_raw(&id, &huge).await;
    assert_problem(&r, 413, "payload-too-large", "body");
    let res = app
        .client
        .post(app.url(&format!("/v1/sessions/{id}/measurements")))
        .header("content-type", "text/plain")
        .body(frame(0.2).to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 415);
    assert_eq!(
        res.json::<Value>().await.unwrap()["type"],
        "urn:microswim:problem:unsupported-media-type"
    );
    assert_eq!(state_of(&app.session(&id).await), before);

    // Unknown session (valid and invalid ids).
    let other = "00000000-0000-4000-8000-000000000000";
    for bad in [other, "not-a-uuid"] {
        let r = app.post(bad, frame(0.2)).await;
        assert_problem(&r, 404, "session-not-found", "id");
    }

    // The session still works, and picks up exactly where it was.
    let r = app.post(&id, frame(0.2)).await;
    assert_eq!(r.0, 200);
    assert_eq!(r.2["frame"], 3);
    app.stop().await;
}

#[tokio::test]
async fn bad_configurations_create_nothing() {
    let app = spawn(common::config()).await;
    let count = |app: &common::TestApp| {
        let (c, u) = (app.client.clone(), app.url("/v1/sessions"));
        async move {
            c.get(u)
                .send()
                .await
                .unwrap()
                .json::<Value>()
                .await
                .unwrap()["count"]
                .as_u64()
                .unwrap()
        }
    };
    let post = |body: &'static str| {
        let (c, u) = (app.client.clone(), app.url("/v1/sessions"));
        async move {
            let res = c
                .post(u)
                .header("content-type", "application/json")
                .body(body)
                .send()
                .await
                .unwrap();
            let s = res.status().as_u16();
            let ct = res.headers()["content-type"].to_str().unwrap().to_string();
            (s, ct, res.json::<Value>().await.unwrap())
        }
    };
    app.create(json!({})).await;
    let cases: Vec<(&'static str, u16, &str, &str)> = vec![
        (
            r#"{"swimmer": {"mass": -1.5e-7}}"#,
            422,
            "invalid-field",
            "swimmer.mass",
        ),
        (
            r#"{"swimmer": {"preset": "thesis", "friction": [0, -1, 0]}}"#,
            422,
            "invalid-field",
            "swimmer.friction[1]",
        ),
        (
            r#"{"swimmer": {"preset": "huge"}}"#,
            422,
            "invalid-field",
            "swimmer.preset",
        ),
        (
            r#"{"swimmer": {"friction": [0, 0]}}"#,
            422,
            "invalid-field",
            "swimmer.friction",
        ),
        (
            r#"{"estimator": {"kind": "sdc", "rho": [0.5, 0.5, 0.5, 0, 0]}}"#,
            422,
            "invalid-field",
            "estimator.rho",
        ),
        (
            r#"{"estimator": {"kind": "sdc", "rho": [1.1, -0.1, 0, 0, 0]}}"#,
            422,
            "invalid-field",
            "estimator.rho[1]",
        ),
        (
            r#"{"estimator": {"kind": "sdc", "alpha": -1}}"#,
            422,
            "invalid-field",
            "estimator.alpha",
        ),
        (
            r#"{"estimator": {"kind": "ekf", "filter": {"noise": {"sigma_pos": 0}}}}"#,
            422,
            "invalid-field",
            "estimator.filter.noise.sigma_pos",
        ),
        (
            r#"{"estimator": {"kind": "ekf", "filter": {"noise": {"sigma_poz": 1}}}}"#,
            422,
            "invalid-field",
            "estimator.filter.noise.sigma_poz",
        ),
        (
            r#"{"estimator": {"kind": "kalman"}}"#,
            422,
            "invalid-field",
            "estimator.kind",
        ),
        (
            r#"{"estimator": {"kind": "ekf", "rho": [1, 0, 0, 0, 0]}}"#,
            422,
            "invalid-field",
            "estimator.rho",
        ),
        (
            r#"{"initial": {"sigma_phi": -0.1}}"#,
            422,
            "invalid-field",
            "initial.sigma_phi",
        ),
        (
            r#"{"initial": {"x": NaN}}"#,
            422,
            "non-finite-number",
            "initial.x",
        ),
        (
            r#"{"controller": {"gains": {"k1": -1}}}"#,
            422,
            "invalid-field",
            "controller.gains.k1",
        ),
        (
            r#"{"controller": {"reference": {"kind": "hold", "ax": 1e-3}}}"#,
            422,
            "invalid-field",
            "controller.reference.ax",
        ),
        (
            r#"{"controller": {"reference": {"kind": "spiral"}}}"#,
            422,
            "invalid-field",
            "controller.reference.kind",
        ),
        (
            r#"{"controller": {"switch": {"max_amplitude": 0}}}"#,
            422,
            "invalid-field",
            "controller.switch.max_amplitude",
        ),
        (
            r#"{"robust": {"nis_window": 0}}"#,
            422,
            "invalid-field",
            "robust.nis_window",
        ),
        (r#"{"swimer": {}}"#, 422, "invalid-field", "swimer"),
        (r#"{"swimmer": "#, 400, "malformed-json", "swimmer"),
    ];
    for (body, status, kind, field) in cases {
        let r = post(body).await;
        assert_problem(&r, status, kind, field);
        assert_eq!(count(&app).await, 1, "after {body}");
    }
    app.stop().await;
}

#[tokio::test]
async fn session_cap_answers_503() {
    let mut cfg = common::config();
    cfg.max_sessions = 2;
    let app = spawn(cfg).await;
    let a = app.create(json!({})).await;
    app.create(json!({})).await;
    let res = app.create_response(&json!({})).await;
    assert_eq!(res.status(), 503);
    assert_eq!(res.headers()["retry-after"], "5");
    let ct = res.headers()["content-type"].to_str().unwrap().to_string();
    let body: Value = res.json().await.unwrap();
    assert_eq!(ct, "application/problem+json");
    assert_eq!(body["type"], "urn:microswim:problem:session-limit");
    assert_eq!(body["status"], 503);
    let m = app.metrics().await;
    assert!(m.contains("microswim_sessions_rejected_total 1"), "{m}");
    assert!(m.contains("microswim_sessions_active 2"));
    assert!(m.contains("microswim_sessions_max 2"));
    // Deleting one makes room again.
    app.client
        .delete(app.url(&format!("/v1/sessions/{a}")))
        .send()
        .await
        .unwrap();
    app.create(json!({})).await;
    app.stop().await;
}

#[tokio::test]
async fn idle_sessions_expire() {
    let mut cfg = common::config();
    cfg.session_ttl_secs = 0.3;
    let app = spawn(cfg).await;
    let idle = app.create(json!({})).await;
    let busy = app.create(json!({})).await;
    for k in 0..8 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        assert_eq!(app.post(&busy, frame(k as f64 * 0.1)).await.0, 200);
    }
    let res = app
        .client
        .get(app.url(&format!("/v1/sessions/{idle}")))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 404);
    assert_eq!(
        res.json::<Value>().await.unwrap()["type"],
        "urn:microswim:problem:session-not-found"
    );
    assert_eq!(app.session(&busy).await["frames"], 8);
    tokio::time::sleep(Duration::from_millis(500)).await;
    let m = app.metrics().await;
    assert!(m.contains("microswim_sessions_active 0"), "{m}");
    app.stop().await;
}

#[tokio::test]
async fn reset_restarts_the_estimator() {
    let app = spawn(common::config()).await;
    let id = app.create(json!({"estimator": {"kind": "sdc"}})).await;
    for k in 0..3 {
        app.post(&id, frame(10.0 + k as f64 / 30.0)).await;
    }
    let res = app
        .client
        .post(app.url(&format!("/v1/sessions/{id}/reset")))
        .json(&json!({"initial": {"x": 1e-3, "y": 1e-3}}))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    let s: Value = res.json().await.unwrap();
    assert_eq!(s["frames"], 3);
    assert_eq!(s["resets"], 1);
    assert!(s["latest"].is_null());
    // Time restarts with the estimator.
    let r = app.post(&id, json!({"t": 0.0, "x": 1e-3, "y": 1e-3})).await;
    assert_eq!(r.0, 200);
    assert_eq!(r.2["diagnostics"]["gain"], "update_only");
    let r = app
        .client
        .post(app.url(&format!("/v1/sessions/{id}/reset")))
        .json(&json!({"initial": {"sigma_pos": 0}}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 422);
    assert_eq!(app.session(&id).await["resets"], 1);
    assert!(
        app.metrics()
            .await
            .contains("microswim_estimator_resets_total{reason=\"client\"} 1")
    );
    app.stop().await;
}

#[tokio::test]
async fn every_error_is_a_problem() {
    let app = spawn(common::config()).await;
    let res = app.client.get(app.url("/nowhere")).send().await.unwrap();
    assert_eq!(res.status(), 404);
    assert_eq!(res.headers()["content-type"], "application/problem+json");
    let res = app
        .client
        .put(app.url("/v1/sessions"))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 405);
    assert!(res.headers().contains_key("allow"));
    assert_eq!(res.headers()["content-type"], "application/problem+json");
    let body: Value = res.json().await.unwrap();
    assert_eq!(body["status"], 405);
    assert_eq!(body["type"], "about:blank");
    let id = app.create(json!({})).await;
    // A plain GET of the stream route is not a WebSocket upgrade.
    let res = app
        .client
        .get(app.url(&format!("/v1/sessions/{id}/stream")))
        .send()
        .await
        .unwrap();
    assert!(res.status().is_client_error());
    assert_eq!(res.headers()["content-type"], "application/problem+json");
    let res = app
        .client
        .post(app.url(&format!("/v1/sessions/{id}/measurements?covariance=maybe")))
        .json(&frame(0.0))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 400);
    assert_eq!(res.headers()["content-type"], "application/problem+json");
    let res = app.client.get(app.url("/healthz")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    assert!(res.headers().contains_key("x-request-id"));
    let res = app.client.get(app.url("/readyz")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    app.state.begin_shutdown();
    tokio::time::sleep(Duration::from_millis(50)).await;
    app.stop().await;
}

#[tokio::test]
async fn metrics_after_traffic() {
    let app = spawn(common::config()).await;
    let ekf = app.create(json!({})).await;
    let sdc = app
        // φ0 = 0 known (no heading bank): the thesis gain's A1-dominated CARE is undetectable.
        .create(
            json!({"estimator": {"kind": "sdc", "mode": "care", "gain": "sdc"},
            "initial": {"phi": 0.0}}),
        )
        .await;
    for id in [&ekf, &sdc] {
        for k in 0..5 {
            app.post(id, frame(k as f64 / 30.0)).await;
        }
        // An outlier gets gated; a repeated time is rejected.
        app.post(id, json!({"t": 0.2, "x": 9e-3, "y": 3.645e-3}))
            .await;
        app.post(id, frame(0.2)).await;
    }
    app.post("nope", frame(0.0)).await;
    let res = app.client.get(app.url("/metrics")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    assert!(
        res.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/plain; version=0.0.4")
    );
    let m = res.text().await.unwrap();
    for series in [
        "microswim_http_requests_total{method=\"POST\",route=\"/v1/sessions/{id}/measurements\",status=\"200\"} 12",
        "microswim_http_requests_total{method=\"POST\",route=\"/v1/sessions/{id}/measurements\",status=\"422\"} 2",
        "microswim_http_requests_total{method=\"POST\",route=\"/v1/sessions/{id}/measurements\",status=\"404\"} 1",
        "microswim_http_requests_total{method=\"POST\",route=\"/v1/sessions\",status=\"201\"} 2",
        "microswim_http_request_duration_seconds_bucket{method=\"POST\",route=\"/v1/sessions/{id}/measurements\",le=\"+Inf\"} 15",
        "microswim_estimator_step_duration_seconds_count{kind=\"ekf\"} 7",
        "microswim_estimator_step_duration_seconds_count{kind=\"sdc\"} 7",
        "microswim_measurements_total{outcome=\"accepted\"} 10",
        "microswim_measurements_total{outcome=\"gated\"} 2",
        "microswim_measurements_total{outcome=\"rejected\"} 2",
        "microswim_care_solves_total{outcome=\"fallback\"} 5",
        "microswim_care_solves_total{outcome=\"ok\"} 0",
        "microswim_care_solves_total{outcome=\"failed\"} 0",
        "microswim_nis_count 12",
        "microswim_sessions_active 2",
        "microswim_sessions_rejected_total 0",
        "microswim_ws_connections_active 0",
        "microswim_ws_messages_dropped_total 0",
        "microswim_estimator_resets_total{reason=\"client\"} 0",
        "microswim_jobs_total{state=\"failed\"} 0",
        "microswim_job_duration_seconds_count 0",
        "process_resident_memory_bytes",
        "process_open_fds",
    ] {
        assert!(m.contains(series), "missing `{series}` in\n{m}");
    }
    assert!(
        !m.contains(&ekf) && !m.contains(&sdc),
        "a session id leaked into labels"
    );
    promtool_check(&m);
    app.stop().await;
}

/// `promtool check metrics` must accept the exposition without warnings (skipped, with a
/// note, where promtool is not installed).
fn promtool_check(text: &str) {
    use std::io::Write;
    use std::process::{Command, Stdio};
    let child = Command::new("promtool")
        .args(["check", "metrics"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn();
    let Ok(mut child) = child else {
        eprintln!(
            "NOTE: promtool not found; skipping `promtool check metrics` (apt-get install prometheus)"
        );
        return;
    };
    child
        .stdin
        .take()
        .unwrap()
        .write_all(text.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    let said = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "promtool failed: {said}");
    assert!(said.trim().is_empty(), "promtool warnings: {said}");
}

#[tokio::test]
async fn controller_sessions_issue_commands() {
    let app = spawn(common::config()).await;
    let spec = common::spec();
    let id = app
        .create(
            json!({"controller": {"reference": {"kind": "circle", "radius": 1.5e-3},
            "switch": {"max_amplitude": 4e-5}}, "initial": {"phi": 0.0}}),
        )
        .await;
    let s = app.session(&id).await;
    validate(&spec, "SessionDto", &s).unwrap();
    assert_eq!(s["controller"]["reference"]["kind"], "circle");
    assert_eq!(s["controller"]["reference"]["radius"], 1.5e-3);
    assert_eq!(s["controller"]["switch"]["max_amplitude"], 4e-5);
    assert_eq!(s["controller"]["gains"]["k3"], 3.0);
    let mut previous: Option<Value> = None;
    for k in 0..5 {
        let r = app.post(&id, frame(k as f64 / 30.0)).await;
        assert_eq!(r.0, 200, "{}", r.2);
        validate(&spec, "EstimateReply", &r.2).unwrap();
        let c = &r.2["command"];
        assert_eq!(c["source"], "controller");
        let err = c["tracking"]["position_error"].as_f64().unwrap();
        assert!(err > 0.0);
        // The reference point is the one the error is measured from: |p̂ − p_r| = error.
        let (e, pr) = (&r.2["estimate"], &c["tracking"]["reference"]);
        let dist = (e["x"].as_f64().unwrap() - pr[0].as_f64().unwrap())
            .hypot(e["y"].as_f64().unwrap() - pr[1].as_f64().unwrap());
        assert!((dist - err).abs() <= 1e-9 * err, "{dist} against {err}");
        let amps = &c["amplitudes"];
        for tube in ["fwd", "ccw", "cw"] {
            let a = amps[tube].as_f64().unwrap();
            assert!((0.0..=4e-5).contains(&a), "{tube} = {a}");
        }
        // Without `applied`, the previous command is what was applied.
        let applied = &r.2["diagnostics"]["applied"];
        assert_eq!(applied["source"], "last_command");
        match &previous {
            None => assert_eq!(applied["force"], 0.0),
            Some(p) => {
                assert_eq!(applied["force"], p["force"]);
                assert_eq!(applied["torque"], p["torque"]);
            }
        }
        previous = Some(c.clone());
    }
    assert!(previous.unwrap()["force"].as_f64().unwrap() > 0.0);
    // A reset restarts the controller too; the first command after it is issued again.
    let res = app
        .client
        .post(app.url(&format!("/v1/sessions/{id}/reset")))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    let r = app.post(&id, frame(0.0)).await;
    assert_eq!(r.2["diagnostics"]["applied"]["force"], 0.0);
    assert_eq!(r.2["command"]["source"], "controller");
    app.stop().await;
}

/// An absurd but finite reading (found by schemathesis: y = f64::MAX) is gated, and its
/// normalised innovation, beyond the range of f64, is null, not a number the schema forbids.
#[tokio::test]
async fn an_absurd_finite_reading_is_gated_and_the_reply_keeps_its_schema() {
    let app = spawn(common::config()).await;
    let spec = common::spec();
    let id = app.create(json!({})).await;
    let (status, _, ok) = app.post(&id, frame(0.0)).await;
    assert_eq!(status, 200, "{ok}");
    let (status, _, r) = app
        .post(
            &id,
            json!({"t": 1.0 / 30.0, "x": -3.9637747451776257e34, "y": 1.7976931348623157e308}),
        )
        .await;
    assert_eq!(status, 200, "{r}");
    validate(&spec, "MeasurementReply", &r).unwrap();
    // Far outside the workspace (`limits`): dropped before the χ² gate, neither fused.
    assert_eq!(
        r["diagnostics"]["implausible"],
        json!({"x": true, "y": true, "velocity": false})
    );
    assert_eq!(r["diagnostics"]["gated"], json!([]));
    for k in ["x", "y", "phi", "vx", "vy", "omega"] {
        assert!(
            r["estimate"][k].as_f64().is_some_and(f64::is_finite),
            "{k}: {r}"
        );
    }
}
