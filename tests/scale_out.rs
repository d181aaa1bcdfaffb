//! Replicas sharing one PostgreSQL store: a session is served by one replica at a time (its
//! lease), moves to the replica its requests reach (handover), stays put while a stream is
//! attached, and moves off a replica killed with `kill -9` once its lease expires — each
//! time rebuilt by replay, every reply bit-identical to the uninterrupted library run.

mod common;
#[path = "common/postgres.rs"]
mod pg_server;

use std::time::{Duration, Instant};

use common::*;
use microswim::data::UltrasoundRun;
use microswim::eval;
use serde_json::{Value, json};

/// A replica's configuration: `name`, the shared database, 1 s leases.
fn replica(name: &str, db_url: &str) -> microswim::config::ServiceConfig {
    microswim::config::ServiceConfig {
        db_url: Some(db_url.to_string()),
        replica_id: Some(name.to_string()),
        lease_secs: 1.0,
        ..config()
    }
}

/// Frames `range` of `run` as a REST batch.
fn batch(run: &UltrasoundRun, range: std::ops::Range<usize>) -> Value {
    let frames: Vec<Value> = range
        .map(|k| {
            let mut m = run_frame_msg(run, k);
            let o = m.as_object_mut().unwrap();
            o.remove("op");
            o.remove("seq");
            m
        })
        .collect();
    json!({ "frames": frames })
}

/// POSTs `body` to session `id` on `app` until it is served (200). A paused machine can make
/// the handover outlast lease + 0.5 s: the answer is then 503 session-moving, nothing changed,
/// and the client retries, as a lab client would.
async fn post_until_served(app: &TestApp, id: &str, body: Value) -> Value {
    let t0 = Instant::now();
    loop {
        let (st, _, r) = app.post(id, body.clone()).await;
        if st == 200 {
            return r;
        }
        assert_eq!(r["type"], "urn:microswim:problem:session-moving", "{r}");
        assert!(t0.elapsed() < Duration::from_secs(10), "{r}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_moves_to_the_replica_its_requests_reach_and_never_has_two_writers() {
    let Some(url) = pg_server::fresh_database("handover") else {
        return;
    };
    let run = UltrasoundRun::parse(&shared_data("circle_default.ultrasound.csv")).unwrap();
    let (_, configs, init) = eval::default_setup(&run);
    let lib = eval::run_config(&run, &configs[0], &init).unwrap();
    let a = spawn(replica("a", &url)).await;
    let b = spawn(replica("b", &url)).await;
    let id = a.create(run_session_body(&run, &configs[0], &init)).await;

    let check = |reply: &Value, from: usize| {
        for (j, r) in reply["results"].as_array().unwrap().iter().enumerate() {
            assert_bit_identical(r, &lib.estimates[from + j], from + j);
        }
    };
    let (st, _, r) = a.post(&id, batch(&run, 0..100)).await;
    assert_eq!(st, 200, "{r}");
    check(&r, 0);

    // The next requests reach b: a holds the lease since its own requests, so b waits for
    // a's handover (a idle for two renewal periods) and rebuilds the session from the store.
    let t0 = Instant::now();
    let r = post_until_served(&b, &id, batch(&run, 100..200)).await;
    check(&r, 100);
    eprintln!("handover a → b answered in {:?}", t0.elapsed());
    assert_eq!(b.session(&id).await["frames"], 200);

    // Back to a: its copy is stale (b wrote 100 frames), so it is rebuilt, not reused.
    let r = post_until_served(&a, &id, batch(&run, 200..300)).await;
    check(&r, 200);
    let metric = |text: &str, event: &str| {
        text.lines()
            .find(|l| {
                l.starts_with(&format!(
                    "microswim_session_leases_total{{event=\"{event}\"}}"
                ))
            })
            .and_then(|l| l.rsplit(' ').next())
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(0)
    };
    let (ma, mb) = (a.metrics().await, b.metrics().await);
    assert_eq!(metric(&ma, "handed_over"), 1, "{ma}");
    assert_eq!(metric(&mb, "handed_over"), 1, "{mb}");
    assert_eq!(metric(&ma, "taken"), 1);
    assert_eq!(metric(&mb, "taken"), 1);

    // A session created on a and asked of b first: its lease is free, so b takes it at once
    // (no handover wait); a's copy is dropped at its next renewal.
    let lost_before = metric(&a.metrics().await, "lost");
    let fresh = a.create(run_session_body(&run, &configs[0], &init)).await;
    let t0 = Instant::now();
    let (st, _, r) = b.post(&fresh, batch(&run, 0..10)).await;
    assert_eq!(st, 200, "{r}");
    check(&r, 0);
    eprintln!("a session created on a answered by b in {:?}", t0.elapsed());
    let deadline = Instant::now() + Duration::from_secs(10);
    while metric(&a.metrics().await, "lost") < lost_before + 1 {
        assert!(Instant::now() < deadline, "a kept its copy");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(
        metric(&b.metrics().await, "handed_over"),
        1,
        "no handover for it"
    );

    // A stream on a keeps the session there: b's request waits a lease and a half-second,
    // then is told to retry; nothing is written by b.
    let mut ws = a.ws(&id).await;
    send(&mut ws, run_frame_msg(&run, 300)).await;
    let r = recv(&mut ws).await;
    assert_eq!(r["op"], "estimate", "{r}");
    assert_bit_identical(&r, &lib.estimates[300], 300);
    let res = b
        .client
        .post(b.url(&format!("/v1/sessions/{id}/measurements")))
        .json(&batch(&run, 301..302))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 503);
    assert!(res.headers().contains_key("retry-after"));
    let p: Value = res.json().await.unwrap();
    assert_eq!(p["type"], "urn:microswim:problem:session-moving", "{p}");
    send(&mut ws, run_frame_msg(&run, 301)).await;
    let r = recv(&mut ws).await;
    assert_bit_identical(&r, &lib.estimates[301], 301);
    assert_eq!(a.session(&id).await["frames"], 302);
    drop(ws);
    a.stop().await;
    b.stop().await;
}

/// Starts the binary as replica `name` on the shared database.
fn serve_replica(dir: &std::path::Path, name: &str, db_url: &str) -> (std::process::Child, String) {
    serve_binary(
        env!("CARGO_BIN_EXE_microswim"),
        dir,
        &[
            "--db-url",
            db_url,
            "--replica-id",
            name,
            "--lease-secs",
            "1",
        ],
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_replicas_stream_resumes_on_another_bit_identical() {
    let Some(url) = pg_server::fresh_database("failover") else {
        return;
    };
    let run = UltrasoundRun::parse(&shared_data("circle_default.ultrasound.csv")).unwrap();
    let (_, configs, init) = eval::default_setup(&run);
    let lib = eval::run_config(&run, &configs[0], &init).unwrap();
    let n = run.frames.len();
    let dir = tempfile::tempdir().unwrap();
    let (mut a, addr_a) = serve_replica(dir.path(), "a", &url);
    let (mut b, addr_b) = serve_replica(dir.path(), "b", &url);
    let http = reqwest::Client::new();
    let id = create_at(&addr_a, &run_session_body(&run, &configs[0], &init)).await;
    let mut ws = stream_at(&addr_a, &id).await;
    let kill_at = 300;
    for k in 0..kill_at {
        send(&mut ws, run_frame_msg(&run, k)).await;
        assert_bit_identical(&recv(&mut ws).await, &lib.estimates[k], k);
    }
    a.kill().unwrap(); // SIGKILL: no lease released
    a.wait().unwrap();
    let killed = Instant::now();
    drop(ws);

    // The client reconnects to b and resumes after the last stored frame.
    let s: Value = loop {
        let res = http
            .get(format!("http://{addr_b}/v1/sessions/{id}"))
            .send()
            .await
            .unwrap();
        if res.status() == 200 {
            break res.json().await.unwrap();
        }
        assert_eq!(res.status(), 503, "{:?}", res.text().await);
        assert!(killed.elapsed() < Duration::from_secs(10));
    };
    let failover = killed.elapsed();
    let stored = s["frames"].as_u64().unwrap() as usize;
    assert_eq!(stored, kill_at, "every acknowledged frame, and only those");
    assert_bit_identical(&s["latest"], &lib.estimates[stored - 1], stored - 1);
    eprintln!("failover to b in {failover:?} (lease 1 s)");
    // The figure the rehearsal reports; here a bound a paused CI machine still keeps.
    assert!(failover < Duration::from_secs(6), "{failover:?}");
    let mut ws = stream_at(&addr_b, &id).await;
    for k in stored..n {
        send(&mut ws, run_frame_msg(&run, k)).await;
        let r = recv(&mut ws).await;
        assert_eq!(r["op"], "estimate", "frame {k}: {r}");
        assert_bit_identical(&r, &lib.estimates[k], k);
    }
    b.kill().unwrap();
    b.wait().unwrap();
}

/// A ρ-fitting job's body on the vendored circle_default (at most `evaluations`).
fn rho_job(evaluations: usize) -> Value {
    json!({
        "name": "circle_default",
        "ultrasound_csv": shared_data("circle_default.ultrasound.csv"),
        "camera_csv": shared_data("circle_default.camera.csv"),
        "spec": {"optimizer": {"max_evaluations": evaluations, "max_wall_time": 600.0}}
    })
}

async fn submit(app: &TestApp, body: &Value) -> String {
    let (status, v) = submit_job(app, body).await;
    assert_eq!(status, 202, "{v}");
    v["id"].as_str().unwrap().to_string()
}

/// Polls `id` on `app` until `done` holds (30 s).
async fn job_until(app: &TestApp, id: &str, done: impl Fn(&Value) -> bool) -> Value {
    wait_for_job(app, id, Duration::from_secs(30), done).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jobs_are_answered_by_every_replica_and_move_when_their_replica_stops() {
    let Some(url) = pg_server::fresh_database("jobs") else {
        return;
    };
    let a = spawn(replica("a", &url)).await;
    let b = spawn(replica("b", &url)).await;

    // Submitted to a, run by a (its worker is free), read and applied on b.
    let small = submit(&a, &rho_job(30)).await;
    let done = job_until(&b, &small, |j| j["state"] == "succeeded").await;
    assert_eq!(done["replica"], "a", "{done}");
    assert_eq!(done["rho"].as_array().unwrap().len(), 5);
    let sdc = b.create(json!({"estimator": {"kind": "sdc"}})).await;
    let res = b
        .client
        .post(b.url(&format!("/v1/sessions/{sdc}/rho")))
        .json(&json!({"job": small}))
        .send()
        .await
        .unwrap();
    let s: Value = res.json().await.unwrap();
    assert_eq!(s["estimator"]["rho"], done["rho"], "{s}");

    // A long job on a, cancelled from b: a stops it at its next heartbeat.
    let long = submit(&a, &rho_job(1_000_000)).await;
    job_until(&b, &long, |j| j["state"] == "running").await;
    let res = b
        .client
        .post(b.url(&format!("/v1/jobs/{long}/cancel")))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 202);
    let j = job_until(&b, &long, |j| j["state"] == "cancelled").await;
    assert_eq!(j["replica"], "a", "{j}");

    // Another long job on a; a shuts down: the job goes back to the queue and b runs it.
    let moved = submit(&a, &rho_job(1_000_000)).await;
    job_until(&b, &moved, |j| {
        j["state"] == "running" && j["replica"] == "a"
    })
    .await;
    a.stop().await;
    let j = job_until(&b, &moved, |j| {
        j["state"] == "running" && j["replica"] == "b"
    })
    .await;
    assert_eq!(j["cancel_requested"], false, "{j}");
    let res = b.client.get(b.url("/v1/jobs")).send().await.unwrap();
    let list: Value = res.json().await.unwrap();
    assert_eq!(list["count"], 3, "{list}");
    // Deleted while b runs it: the row goes at once, b stops it and writes nothing back.
    let res = b
        .client
        .delete(b.url(&format!("/v1/jobs/{moved}")))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 204);
    let res = b
        .client
        .get(b.url(&format!("/v1/jobs/{moved}")))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 404);
    // b's worker is freed within a heartbeat and the optimiser's next check.
    let t0 = Instant::now();
    while !b.state.jobs.list().is_empty() {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "the deleted job still runs on b"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let res = b.client.get(b.url("/v1/jobs")).send().await.unwrap();
    let list: Value = res.json().await.unwrap();
    assert_eq!(list["count"], 2, "the deleted job came back: {list}");
    b.stop().await;
}
