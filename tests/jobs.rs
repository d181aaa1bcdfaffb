//! The jobs API over HTTP: a ρ fit of the golden `circle_default` recording polled to
//! completion and applied to a live session, cancellation, deletion, the bounded queue, malformed
//! datasets, and live WebSocket latency while a job runs.
//!
//! Debug builds (one SDC evaluation ≈ 1 s) use the debug budget of `golden_tuning` (12
//! evaluations); release builds the default (400). `--nocapture` prints the numbers.

mod common;

use std::time::{Duration, Instant};

use common::{
    cancel_job, config, frame, job, recv, send, spawn, submit_job, validate, wait_for_job,
};
use serde_json::{Value, json};

fn pair(name: &str) -> (String, String) {
    let dir = microswim::data::golden_dir();
    let read = |f: &str| {
        let path = dir.join(format!("{name}.{f}.csv"));
        std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    };
    (read("ultrasound"), read("camera"))
}

fn budget() -> usize {
    if cfg!(debug_assertions) { 12 } else { 400 }
}

fn terminal(j: &Value) -> bool {
    matches!(
        j["state"].as_str(),
        Some("succeeded" | "failed" | "cancelled")
    )
}

fn body(us: &str, cam: &str, max_evaluations: usize) -> Value {
    json!({
        "name": "circle_default",
        "ultrasound_csv": us,
        "camera_csv": cam,
        "spec": {"optimizer": {"max_evaluations": max_evaluations, "max_wall_time": 600.0}}
    })
}

/// A server with one job worker and one queue slot, and a ρ fit of circle_default that runs
/// until cancelled (a million evaluations).
async fn one_worker_and_a_long_fit() -> (common::TestApp, Value) {
    let app = spawn(microswim::config::ServiceConfig {
        job_concurrency: 1,
        job_queue_depth: 1,
        ..config()
    })
    .await;
    let (us, cam) = pair("circle_default");
    (app, body(&us, &cam, 1_000_000))
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// WebSocket round trips (frame → estimate) on a live session, ms.
async fn ws_round_trips(ws: &mut common::Ws, t0: &mut f64, n: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        *t0 += 1.0 / 30.0;
        let mut f = frame(*t0);
        f["op"] = json!("frame");
        f["seq"] = json!(k);
        let start = Instant::now();
        send(ws, f).await;
        let r = recv(ws).await;
        out.push(start.elapsed().as_secs_f64() * 1e3);
        assert_eq!(r["op"], "estimate", "{r}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn golden_job_succeeds_and_its_rho_applies_to_a_live_session() {
    let app = spawn(config()).await;
    let spec = common::spec();
    let (us, cam) = pair("circle_default");
    let sdc = app.create(json!({"estimator": {"kind": "sdc"}})).await;
    let ekf = app.create(json!({})).await;
    let mut ws = app.ws(&sdc).await;
    let mut t = 0.0;
    let mut idle = ws_round_trips(&mut ws, &mut t, 100).await;

    let submitted = Instant::now();
    let (status, j) = submit_job(&app, &body(&us, &cam, budget())).await;
    assert_eq!(status, 202, "{j}");
    validate(&spec, "JobDto", &j).unwrap();
    assert!(
        matches!(j["state"].as_str(), Some("queued" | "running")),
        "{j}"
    );
    let id = j["id"].as_str().unwrap().to_string();

    // Live latency while the job runs (the job keeps both cores busy).
    wait_for_job(&app, &id, Duration::from_secs(30), |j| {
        j["state"] == "running"
    })
    .await;
    let mut busy = Vec::new();
    while busy.len() < 300 {
        busy.extend(ws_round_trips(&mut ws, &mut t, 20).await);
        if terminal(&job(&app, &id).await) {
            break;
        }
    }
    let during = busy.len();
    let done = wait_for_job(&app, &id, Duration::from_secs(600), terminal).await;
    let job_secs = submitted.elapsed().as_secs_f64();
    validate(&spec, "JobDto", &done).unwrap();
    assert_eq!(done["state"], "succeeded", "{done}");
    let fit = &done["result"]["fit"];
    let rho: Vec<f64> = serde_json::from_value(done["rho"].clone()).unwrap();
    assert_eq!(rho.len(), 5);
    assert!(rho.iter().all(|w| *w >= 0.0), "{rho:?}");
    assert!((rho.iter().sum::<f64>() - 1.0).abs() < 1e-12, "{rho:?}");
    let cost = fit["score"]["cost"].as_f64().unwrap();
    let table6 = fit["baselines"]["table6"]["cost"].as_f64().unwrap();
    assert!(cost <= table6, "J {cost} > Table 6 {table6}");
    let progress = &done["progress"];
    assert!(progress["evaluations"].as_u64().unwrap() >= 4, "{progress}");
    // The convergence: improvements only, ending at the best cost the last report gave.
    let conv = done["convergence"].as_array().unwrap();
    let point = |p: &Value| {
        (
            p["evaluations"].as_u64().unwrap(),
            p["best_cost"].as_f64().unwrap(),
        )
    };
    assert!(!conv.is_empty(), "{done}");
    assert!(
        conv.windows(2).all(|w| {
            let ((e0, c0), (e1, c1)) = (point(&w[0]), point(&w[1]));
            e0 < e1 && c0 > c1
        }),
        "{conv:?}"
    );
    assert_eq!(
        point(conv.last().unwrap()).1,
        progress["best_cost"].as_f64().unwrap()
    );
    let listed = app.get_json("/v1/jobs").await;
    assert_eq!(
        listed["jobs"][0]["convergence"],
        json!([]),
        "the list leaves it out"
    );
    let (p50i, p99i) = (percentile(&mut idle, 0.5), percentile(&mut idle, 0.99));
    let (p50b, p99b) = (percentile(&mut busy, 0.5), percentile(&mut busy, 0.99));
    eprintln!(
        "job: J {cost:.5} (Table 6 {table6:.5}), rho {rho:?}, {} evaluations, {:.2} s optimiser, {job_secs:.2} s submit→succeeded",
        fit["total_evaluations"],
        fit["wall_time"].as_f64().unwrap()
    );
    eprintln!(
        "WS frame→estimate round trip: idle p50 {p50i:.2} ms p99 {p99i:.2} ms (n=100); during job p50 {p50b:.2} ms p99 {p99b:.2} ms (n={during})"
    );
    assert!(during >= 20, "too few round trips measured during the job");
    assert!(
        p99b < 250.0,
        "live stream stalled while a job ran: p99 {p99b} ms"
    );

    // Apply the fitted ρ with one call; the session keeps its estimate.
    let before = app.session(&sdc).await;
    let res = app
        .client
        .post(app.url(&format!("/v1/sessions/{sdc}/rho")))
        .json(&json!({"job": id}))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    let s: Value = res.json().await.unwrap();
    validate(&spec, "SessionDto", &s).unwrap();
    assert_eq!(s["estimator"]["rho"], done["rho"]);
    assert_eq!(s["frames"], before["frames"]);
    assert_eq!(s["latest"], before["latest"]);
    assert_eq!(app.session(&sdc).await["estimator"]["rho"], done["rho"]);
    let after = ws_round_trips(&mut ws, &mut t, 3).await;
    assert_eq!(after.len(), 3);
    assert_eq!(
        app.session(&sdc).await["frames"],
        before["frames"].as_u64().unwrap() + 3
    );

    // Explicit weights, bad weights, an EKF session, unknown job.
    let post = |sid: &str, b: Value| {
        let req = app
            .client
            .post(app.url(&format!("/v1/sessions/{sid}/rho")))
            .json(&b);
        async move {
            let r = req.send().await.unwrap();
            (r.status().as_u16(), r.json::<Value>().await.unwrap())
        }
    };
    let (st, s) = post(&sdc, json!({"rho": [0, 0.5, 0, 0.5, 0]})).await;
    assert_eq!(st, 200);
    assert_eq!(s["estimator"]["rho"], json!([0.0, 0.5, 0.0, 0.5, 0.0]));
    let (st, p) = post(&sdc, json!({"rho": [0.5, 0.5, 0.5, 0, 0]})).await;
    assert_eq!(
        (st, p["errors"][0]["field"].as_str()),
        (422, Some("rho")),
        "{p}"
    );
    let (st, p) = post(&sdc, json!({"rho": [1.2, -0.2, 0, 0, 0]})).await;
    assert_eq!(
        (st, p["errors"][0]["field"].as_str()),
        (422, Some("rho[1]")),
        "{p}"
    );
    let (st, p) = post(&ekf, json!({"job": id})).await;
    assert_eq!(st, 409, "{p}");
    assert_eq!(p["type"], "urn:microswim:problem:estimator-not-sdc");
    // The session exists, so a body naming no job is the content's fault (422), not a
    // missing target (404).
    let (st, p) = post(&sdc, json!({"job": uuid::Uuid::new_v4().to_string()})).await;
    assert_eq!(
        (st, p["errors"][0]["field"].as_str()),
        (422, Some("job")),
        "{p}"
    );
    assert_eq!(p["type"], "urn:microswim:problem:unknown-job-reference");
    let (st, _) = post(&sdc, json!({})).await;
    assert_eq!(st, 422);

    let m = app.metrics().await;
    assert!(
        m.contains("microswim_jobs_total{state=\"succeeded\"} 1"),
        "{m}"
    );
    assert!(m.contains("microswim_job_duration_seconds_count 1"), "{m}");
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancellation_is_prompt_and_the_queue_is_bounded() {
    let (app, big) = one_worker_and_a_long_fit().await;
    let (s, a) = submit_job(&app, &big).await;
    assert_eq!(s, 202, "{a}");
    let (s, b) = submit_job(&app, &big).await;
    assert_eq!(s, 202, "{b}");
    let (s, p) = submit_job(&app, &big).await;
    assert_eq!(s, 429, "{p}");
    assert_eq!(p["type"], "urn:microswim:problem:job-queue-full");
    let (a, b) = (a["id"].as_str().unwrap(), b["id"].as_str().unwrap());
    assert_eq!(job(&app, b).await["state"], "queued");

    // A queued job is cancelled at once and frees its queue slot.
    let c = cancel_job(&app, b).await;
    assert_eq!(c["state"], "cancelled", "{c}");
    let (s, c2) = submit_job(&app, &big).await;
    assert_eq!(s, 202, "{c2}");
    let c2 = c2["id"].as_str().unwrap().to_string();

    // A running job stops promptly once past the (uninterruptible) baselines.
    wait_for_job(&app, a, Duration::from_secs(120), |j| {
        j["progress"]["evaluations"].as_u64().unwrap_or(0) >= 4
    })
    .await;
    let t0 = Instant::now();
    let r = cancel_job(&app, a).await;
    assert_eq!(r["cancel_requested"], true);
    let j = wait_for_job(&app, a, Duration::from_secs(10), terminal).await;
    let took = t0.elapsed();
    eprintln!("cancel → cancelled in {:.0} ms", took.as_secs_f64() * 1e3);
    assert_eq!(j["state"], "cancelled", "{j}");
    assert!(took < Duration::from_secs(2), "cancellation took {took:?}");
    assert_eq!(j["result"]["fit"]["termination"], "cancelled");
    // The next queued job starts; cancel it too.
    wait_for_job(&app, &c2, Duration::from_secs(10), |j| {
        j["state"] == "running"
    })
    .await;
    cancel_job(&app, &c2).await;
    wait_for_job(&app, &c2, Duration::from_secs(60), terminal).await;
    // A cancelled job's ρ cannot be applied.
    let sdc = app.create(json!({"estimator": {"kind": "sdc"}})).await;
    let res = app
        .client
        .post(app.url(&format!("/v1/sessions/{sdc}/rho")))
        .json(&json!({"job": a}))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 409);
    let m = app.metrics().await;
    assert!(
        m.contains("microswim_jobs_total{state=\"cancelled\"} 3"),
        "{m}"
    );
    app.stop().await;
}

/// `DELETE` is not a cancel: the job is gone (404, left out of the list), a running one stops
/// and frees its worker for the next, and a finished one is forgotten too.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_deleted_job_is_gone_and_frees_its_worker() {
    let (app, big) = one_worker_and_a_long_fit().await;
    let (_, a) = submit_job(&app, &big).await;
    let (_, b) = submit_job(&app, &big).await;
    let (a, b) = (a["id"].as_str().unwrap(), b["id"].as_str().unwrap());
    wait_for_job(&app, a, Duration::from_secs(120), |j| {
        j["state"] == "running"
    })
    .await;
    let url = |id: &str| app.url(&format!("/v1/jobs/{id}"));

    let res = app.client.delete(url(a)).send().await.unwrap();
    assert_eq!(res.status(), 204);
    let res = app.client.get(url(a)).send().await.unwrap();
    assert_eq!(res.status(), 404);
    let p: Value = res.json().await.unwrap();
    assert_eq!(p["type"], "urn:microswim:problem:job-not-found", "{p}");
    let list: Value = app.get_json("/v1/jobs").await;
    let ids: Vec<&str> = list["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, [b], "{list}");
    assert_eq!(
        app.client.delete(url(a)).send().await.unwrap().status(),
        404
    );

    // a's worker goes to b once a has stopped.
    wait_for_job(&app, b, Duration::from_secs(30), |j| {
        j["state"] == "running"
    })
    .await;
    // A finished job is deleted too.
    cancel_job(&app, b).await;
    wait_for_job(&app, b, Duration::from_secs(30), terminal).await;
    assert_eq!(
        app.client.delete(url(b)).send().await.unwrap().status(),
        204
    );
    assert_eq!(app.client.get(url(b)).send().await.unwrap().status(), 404);
    let m = app.metrics().await;
    assert!(
        m.contains("microswim_jobs_total{state=\"cancelled\"} 2"),
        "{m}"
    );
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_datasets_are_refused_and_create_nothing() {
    let app = spawn(config()).await;
    let (us, cam) = pair("circle_default");
    let mut lines: Vec<&str> = us.lines().collect();
    // NaN in the ultrasound x of data line 5 (file line 7: header, columns, rows).
    let bad_row = {
        let mut cols: Vec<&str> = lines[6].split(',').collect();
        cols[1] = "NaN";
        cols.join(",")
    };
    lines[6] = &bad_row;
    let nan_us = lines.join("\n") + "\n";
    let unknown_col = cam.replacen("t,x,y,phi", "t,x,y,psi", 1);
    // Camera covering only the first second of a 30 s run.
    let short_cam: String = cam.lines().take(60).collect::<Vec<_>>().join("\n") + "\n";
    // Camera shifted by 1000 s: no overlap at all.
    let shifted_cam: String = cam
        .lines()
        .enumerate()
        .map(|(i, l)| {
            if i == 0 {
                l.to_string()
            } else {
                let (t, rest) = l.split_once(',').unwrap();
                format!("{},{rest}", t.parse::<f64>().unwrap() + 1000.0)
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    let few_us2: String = us.lines().take(50).collect::<Vec<_>>().join("\n") + "\n";
    let few_us: String = us.lines().take(12).collect::<Vec<_>>().join("\n") + "\n";
    let cases: Vec<(&str, Value, &str, &str)> = vec![
        ("NaN", body(&nan_us, &cam, 12), "ultrasound_csv", "line 7"),
        (
            "unknown column",
            body(&us, &unknown_col, 12),
            "camera_csv",
            "psi",
        ),
        (
            "short camera",
            body(&us, &short_cam, 12),
            "camera_csv",
            "covers",
        ),
        (
            "shifted camera",
            body(&us, &shifted_cam, 12),
            "camera_csv",
            "covers",
        ),
        (
            "run shorter than the transient",
            body(&few_us, &cam, 12),
            "ultrasound_csv",
            "too few frames",
        ),
        (
            "too few frames",
            body(&few_us2, &cam, 12),
            "ultrasound_csv",
            "frames",
        ),
        (
            "bad holdout",
            json!({"ultrasound_csv": us, "camera_csv": cam,
                   "holdout": {"ultrasound_csv": us, "camera_csv": unknown_col}}),
            "holdout.camera_csv",
            "psi",
        ),
        (
            "bad setting",
            json!({"ultrasound_csv": us, "camera_csv": cam,
                   "spec": {"optimizer": {"max_evaluations": "many"}}}),
            "spec.optimizer.max_evaluations",
            "",
        ),
        (
            "unknown setting",
            json!({"ultrasound_csv": us, "camera_csv": cam, "spec": {"optimiser": {}}}),
            "spec.optimiser",
            "",
        ),
        (
            "missing camera",
            json!({"ultrasound_csv": us}),
            "camera_csv",
            "",
        ),
        (
            "small budget",
            body(&us, &cam, 3),
            "spec.optimizer.max_evaluations",
            "≥ 10",
        ),
    ];
    for (what, b, field, detail) in cases {
        let (status, p) = submit_job(&app, &b).await;
        assert_eq!(status, 422, "{what}: {p}");
        validate(&common::spec(), "Problem", &p).unwrap();
        assert_eq!(p["errors"][0]["field"], field, "{what}: {p}");
        assert!(
            p["detail"].as_str().unwrap().contains(detail),
            "{what}: {p}"
        );
    }
    let res = app
        .client
        .post(app.url("/v1/jobs/rho-optimization"))
        .header("content-type", "application/json")
        .body("{\"ultrasound_csv\": ")
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 400);
    let list: Value = app.get_json("/v1/jobs").await;
    assert_eq!(list["count"], 0, "{list}");
    let res = app
        .client
        .get(app.url(&format!("/v1/jobs/{}", uuid::Uuid::new_v4())))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 404);
    app.stop().await;
}
