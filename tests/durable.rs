//! Durable sessions through the real server (in process, a store in a temporary directory):
//! a session continues after a restart exactly where it stopped, its record exports as the
//! `shared/data` CSV and as NDJSON, deleted sessions are not restored but their records stay
//! until deleted (on the SQLite file and on PostgreSQL); and the safety watchdog zeroes the
//! command when frames stop.

mod common;
#[path = "common/postgres.rs"]
mod pg;

use common::{
    assert_bit_identical, config, config_with_store, recv, run_frame_msg, run_session_body, send,
    shared_data, spawn,
};
use microswim::config::ServiceConfig;
use microswim::data::UltrasoundRun;
use microswim::eval;
use serde_json::{Value, json};

async fn get(app: &common::TestApp, path: &str) -> (u16, Value) {
    let res = app.client.get(app.url(path)).send().await.unwrap();
    let status = res.status().as_u16();
    (status, res.json().await.unwrap_or(Value::Null))
}

async fn text(app: &common::TestApp, path: &str) -> (u16, String, String) {
    let res = app.client.get(app.url(path)).send().await.unwrap();
    let status = res.status().as_u16();
    let ct = res.headers()["content-type"].to_str().unwrap().to_string();
    (status, ct, res.text().await.unwrap())
}

async fn delete(app: &common::TestApp, path: &str) -> u16 {
    let res = app.client.delete(app.url(path)).send().await.unwrap();
    res.status().as_u16()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_continues_after_a_restart_exactly_and_its_record_exports() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("microswim.db");
    restart_and_export(|| config_with_store(&db)).await;
}

/// The same on PostgreSQL: the second process stands for the replica that takes over.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_continues_after_a_restart_exactly_and_its_record_exports_on_postgres() {
    let Some(url) = pg::fresh_database("durable") else {
        return;
    };
    restart_and_export(|| ServiceConfig {
        db_url: Some(url.clone()),
        ..config()
    })
    .await;
}

async fn restart_and_export(store: impl Fn() -> ServiceConfig) {
    let run = UltrasoundRun::parse(&shared_data("circle_default.ultrasound.csv")).unwrap();
    let (_, configs, init) = eval::default_setup(&run);
    let cfg = &configs[0];
    let lib = eval::run_config(&run, cfg, &init).unwrap();
    let n = run.frames.len();
    let split = n / 2;

    // First life: half the run.
    let app = spawn(store()).await;
    let id = app.create(run_session_body(&run, cfg, &init)).await;
    let gone = app.create(json!({})).await;
    let mut ws = app.ws(&id).await;
    for k in 0..split {
        send(&mut ws, run_frame_msg(&run, k)).await;
        let r = recv(&mut ws).await;
        assert_eq!(r["op"], "estimate", "frame {k}: {r}");
        assert_bit_identical(&r, &lib.estimates[k], k);
    }
    assert_eq!(app.session(&id).await["recorded"], true);
    assert_eq!(delete(&app, &format!("/v1/sessions/{gone}")).await, 204);
    drop(ws);
    app.stop().await;

    // Second life: the session is back with its state; the deleted one is not.
    let app = spawn(store()).await;
    let (_, list) = get(&app, "/v1/sessions").await;
    let ids: Vec<&str> = list["sessions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, [id.as_str()], "{list}");
    let s = app.session(&id).await;
    assert_eq!(s["frames"], split);
    assert_bit_identical(&s["latest"], &lib.estimates[split - 1], split - 1);
    // SQLite rebuilds every open session at start-up; PostgreSQL when a replica takes the
    // session's lease (here at the first request for it).
    let rebuilt = if app.state.registry.store().unwrap().postgres().is_some() {
        "microswim_session_leases_total{event=\"taken\"} 1"
    } else {
        "microswim_sessions_restored_total 1"
    };
    assert!(app.metrics().await.contains(rebuilt), "{rebuilt}");
    let mut ws = app.ws(&id).await;
    for k in split..n {
        send(&mut ws, run_frame_msg(&run, k)).await;
        let r = recv(&mut ws).await;
        assert_eq!(r["op"], "estimate", "frame {k}: {r}");
        assert_eq!(r["frame"], k + 1);
        assert_bit_identical(&r, &lib.estimates[k], k);
    }
    drop(ws);
    eprintln!(
        "{n} frames, restart after {split}: every estimate bit-identical to the library replay"
    );

    // The record: metadata, CSV (the input run back), NDJSON (everything).
    let (st, rec) = get(&app, &format!("/v1/recordings/{id}")).await;
    assert_eq!(st, 200, "{rec}");
    assert_eq!(
        (rec["frames"].as_u64(), rec["live"].as_bool()),
        (Some(n as u64), Some(true))
    );
    let (st, ct, csv) = text(&app, &format!("/v1/recordings/{id}/export.csv")).await;
    assert_eq!((st, ct.as_str()), (200, "text/csv; charset=utf-8"));
    let back = UltrasoundRun::parse(&csv).unwrap();
    assert_eq!(back.frames.len(), n);
    assert_eq!(back.header.noise.sigma, run.header.noise.sigma);
    for (k, (a, b)) in back.frames.iter().zip(&run.frames).enumerate() {
        assert!((a.t - b.t).abs() < 1e-9, "frame {k}");
        for (p, q) in [(a.x, b.x), (a.y, b.y)] {
            assert_eq!(p.is_some(), q.is_some(), "frame {k}");
            assert!(
                (p.unwrap_or(0.0) - q.unwrap_or(0.0)).abs() < 1e-9,
                "frame {k}"
            );
        }
        if k + 1 < n {
            assert!(
                (a.force - b.force).abs() <= 1e-9 * b.force.abs().max(1e-12),
                "frame {k}"
            );
        }
    }
    let (st, ct, nd) = text(&app, &format!("/v1/recordings/{id}/export.ndjson")).await;
    assert_eq!((st, ct.as_str()), (200, "application/x-ndjson"));
    let lines: Vec<Value> = nd
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), n + 1);
    assert_eq!(lines[0]["type"], "session");
    assert_eq!(lines[0]["config"]["spec"]["estimator"]["kind"], "ekf");
    assert_eq!(lines[0]["config"]["format"], 2);
    assert_eq!(lines[n]["seq"], n - 1);
    assert_eq!(lines[n]["output"]["reply"]["source"], "none");

    // Deleting: the live session's record is protected; after the session goes, it stays
    // (closed) until deleted.
    let (st, p) = {
        let res = app
            .client
            .delete(app.url(&format!("/v1/recordings/{id}")))
            .send()
            .await
            .unwrap();
        (res.status().as_u16(), res.json::<Value>().await.unwrap())
    };
    assert_eq!(
        (st, p["type"].as_str()),
        (409, Some("urn:microswim:problem:recording-live"))
    );
    assert_eq!(delete(&app, &format!("/v1/sessions/{id}")).await, 204);
    let (_, rec) = get(&app, &format!("/v1/recordings/{id}")).await;
    assert_eq!(rec["live"], false);
    assert!(rec["closed_at_ms"].as_i64().is_some(), "{rec}");
    let (_, all) = get(&app, "/v1/recordings").await;
    assert_eq!(all["count"], 2, "both recordings stay: {all}");
    assert_eq!(delete(&app, &format!("/v1/recordings/{id}")).await, 204);
    let (st, p) = get(&app, &format!("/v1/recordings/{id}")).await;
    assert_eq!(st, 404);
    assert_eq!(p["errors"][0]["field"], "id");
    app.stop().await;

    // Without a store there are no recordings (a clear 409, not an empty list).
    let app = spawn(config()).await;
    let (st, p) = get(&app, "/v1/recordings").await;
    assert_eq!(
        (st, p["type"].as_str()),
        (409, Some("urn:microswim:problem:no-store"))
    );
    assert_eq!(
        app.session(&app.create(json!({})).await).await["recorded"],
        false
    );
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_watchdog_zeroes_the_command_when_frames_stop() {
    let app = spawn(config()).await;
    let id = app
        .create(json!({"controller": {"reference": {"kind": "figure8"}, "watchdog_secs": 0.3}}))
        .await;
    let mut ws = app.ws(&id).await;
    let mut last = Value::Null;
    for k in 0..20 {
        let t = k as f64 / 30.0;
        let mut msg = common::frame(t);
        msg["op"] = json!("frame");
        msg["seq"] = json!(k);
        send(&mut ws, msg).await;
        last = recv(&mut ws).await;
        assert_eq!(last["op"], "estimate", "{last}");
    }
    assert_eq!(last["command"]["source"], "controller", "{last}");
    assert!(last["command"]["amplitudes"]["fwd"].as_f64().unwrap() > 0.0);
    // Frames stop: within the watchdog time (plus its 50 ms sweep) the stream is told.
    let started = std::time::Instant::now();
    let pushed = recv(&mut ws).await;
    let waited = started.elapsed().as_secs_f64();
    assert_eq!(pushed["op"], "command", "{pushed}");
    assert_eq!(pushed["command"]["source"], "watchdog");
    for tube in ["fwd", "ccw", "cw"] {
        assert_eq!(pushed["command"]["amplitudes"][tube], 0.0, "{pushed}");
    }
    assert_eq!(pushed["command"]["force"], 0.0);
    assert!(pushed["reason"].as_str().unwrap().contains("no frame"));
    assert!(waited < 2.0, "pushed after {waited:.2} s");
    eprintln!("watchdog (0.3 s) pushed all-off after {waited:.3} s without frames");
    let s = app.session(&id).await;
    assert_eq!(s["command"]["source"], "watchdog", "{}", s["command"]);
    assert!(s["since_last_frame_secs"].as_f64().unwrap() >= 0.3);
    assert!(
        app.metrics()
            .await
            .contains("microswim_watchdog_trips_total 1")
    );
    // The next frame: the zero command is what acted meanwhile; the controller resumes.
    let mut msg = common::frame(20.0 / 30.0);
    msg["op"] = json!("frame");
    msg["seq"] = json!(20);
    send(&mut ws, msg).await;
    let r = recv(&mut ws).await;
    assert_eq!(r["op"], "estimate", "{r}");
    assert_eq!(
        r["diagnostics"]["applied"]["force"], 0.0,
        "{}",
        r["diagnostics"]
    );
    assert_ne!(r["command"]["source"], "watchdog");
    assert_eq!(
        app.session(&id).await["command"]["source"],
        r["command"]["source"]
    );
    // A session without a controller has no watchdog (its command is idle anyway).
    let plain = app.create(json!({})).await;
    app.post(&plain, common::frame(0.0)).await;
    tokio::time::sleep(std::time::Duration::from_millis(700)).await;
    assert_eq!(app.session(&plain).await["command"]["source"], "none");
    drop(ws);
    app.stop().await;
}

/// A restart answers liveness before its sessions are rebuilt (a long record must not trip a
/// startup probe): until the restore is done `/healthz` says `restoring`, `/readyz` and every
/// `/v1` route answer 503 `restoring` with `Retry-After`, and nothing is changed; then the
/// sessions are back with their frames.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn liveness_answers_while_the_sessions_are_restored() {
    use tower::ServiceExt;
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("microswim.db");
    let app = spawn(config_with_store(&db)).await;
    let mut ids = Vec::new();
    for _ in 0..3 {
        let id = app.create(json!({})).await;
        for k in 0..30 {
            let (status, _, body) = app.post(&id, common::frame(k as f64 / 30.0)).await;
            assert_eq!(status, 200, "{body}");
        }
        ids.push(id);
    }
    app.stop().await;

    // Built (store opened, open sessions listed) but not yet restoring: what it answers.
    let built = microswim::app::Application::build(config_with_store(&db))
        .await
        .unwrap();
    let state = built.state().clone();
    assert!(state.is_restoring());
    let ask = |path: &'static str| {
        let router = microswim::app::router(state.clone());
        async move {
            let req = axum::http::Request::get(path)
                .body(axum::body::Body::empty())
                .unwrap();
            let res = router.oneshot(req).await.unwrap();
            let status = res.status().as_u16();
            let headers = res.headers().clone();
            let body = axum::body::to_bytes(res.into_body(), 1 << 20)
                .await
                .unwrap();
            (status, headers, body)
        }
    };
    let (status, _, body) = ask("/healthz").await;
    assert_eq!(status, 200);
    let health: Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(health["status"], "restoring");
    assert_eq!(health["sessions"], 0);
    for path in ["/readyz", "/v1/sessions", "/v1/recordings"] {
        let (status, headers, body) = ask(path).await;
        assert_eq!(status, 503, "{path}");
        assert_eq!(
            headers["content-type"], "application/problem+json",
            "{path}"
        );
        assert_eq!(headers["retry-after"], "1", "{path}");
        let p: Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(p["type"], "urn:microswim:problem:restoring", "{path}: {p}");
    }
    assert_eq!(ask("/metrics").await.0, 200);
    assert_eq!(state.registry.len(), 0);

    // Running: the restore finishes in the background (`run` waits for /readyz) and the
    // sessions are back.
    let app = common::TestApp::run(built).await;
    assert!(!state.is_restoring());
    for id in &ids {
        let s = app.session(id).await;
        assert_eq!(s["frames"], 30, "{s}");
    }
    app.stop().await;
}
