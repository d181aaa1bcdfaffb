//! Read-only observers (`GET /v1/sessions/{id}/watch`): they see every estimate the producer
//! gets, a slow one loses the oldest with a `missed` count, and the producer's replies are
//! the same with or without observers.

mod common;

use std::time::Duration;

use common::{recv, spawn};
use serde_json::{Value, json};

fn frames(from: usize, n: usize) -> Value {
    let frames: Vec<Value> = (from..from + n)
        .map(|k| {
            let t = (k + 1) as f64 / 30.0;
            json!({"t": t, "x": 3.6e-3 + 1e-4 * (t * 0.3).sin(), "y": 1.7e-3 + 1e-4 * (t * 0.3).cos()})
        })
        .collect();
    json!({"frames": frames})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn observers_see_every_estimate_and_a_slow_one_is_told_what_it_missed() {
    // The slow observer does not read, so it answers no ping: keepalive far beyond the test.
    let app = spawn(microswim::config::ServiceConfig {
        ws_ping_interval_secs: 600.0,
        ..common::config()
    })
    .await;
    let watched = app.create(json!({})).await;
    let alone = app.create(json!({})).await;
    let url = app.ws_url(&format!("/v1/sessions/{watched}/watch"));
    let (mut fast, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
    // Connected but not read until the end.
    let (mut slow, _) = tokio_tungstenite::connect_async(&url).await.unwrap();

    // Phase 1, a producer at its own pace (one frame per round trip): the observer that
    // reads sees every estimate, in order, as the producer got it.
    const LIVE: usize = 300;
    let reader = tokio::spawn(async move {
        let mut seen = Vec::new();
        while seen.len() < LIVE {
            let m = recv(&mut fast).await;
            assert_eq!(m["op"], "estimate", "{m}");
            seen.push(m);
        }
        fast
    });
    let (mut with, mut without) = (Vec::new(), Vec::new());
    for k in 0..LIVE {
        let f = &frames(k, 1)["frames"][0];
        let (s, _, r) = app.post(&watched, f.clone()).await;
        assert_eq!(s, 200, "{r}");
        with.push(r);
        let (s, _, r) = app.post(&alone, f.clone()).await;
        assert_eq!(s, 200, "{r}");
        without.push(r);
    }
    let fast = tokio::time::timeout(Duration::from_secs(60), reader)
        .await
        .unwrap()
        .unwrap();
    drop(fast);
    // Phase 2, bursts of 1000-frame batches: far more than the ring holds.
    const BURST: usize = 8_000;
    for chunk in 0..BURST / 1000 {
        let body = frames(LIVE + chunk * 1000, 1000);
        let (s, _, r) = app.post(&watched, body.clone()).await;
        assert_eq!(s, 200, "{r}");
        with.extend(r["results"].as_array().unwrap().iter().cloned());
        let (s, _, r) = app.post(&alone, body).await;
        assert_eq!(s, 200, "{r}");
        without.extend(r["results"].as_array().unwrap().iter().cloned());
    }
    // The producer's replies do not depend on being watched.
    assert_eq!(with.len(), without.len());
    for (a, b) in with.iter().zip(&without) {
        assert_eq!(a["estimate"], b["estimate"]);
    }
    // The slow observer: bounded (the ring holds WATCH_QUEUE), told how many it lost, and it
    // ends on the newest frame.
    let total = (LIVE + BURST) as u64;
    let (mut missed, mut got, mut last_frame) = (0u64, 0u64, 0u64);
    while got + missed < total {
        let m = tokio::time::timeout(Duration::from_secs(30), recv(&mut slow))
            .await
            .unwrap();
        match m["op"].as_str() {
            Some("missed") => missed += m["count"].as_u64().unwrap(),
            Some("estimate") => {
                got += 1;
                let f = m["frame"].as_u64().unwrap();
                assert!(f > last_frame, "out of order: {f} after {last_frame}");
                last_frame = f;
            }
            other => panic!("{other:?} {m}"),
        }
    }
    println!("slow observer: {got} estimates, {missed} missed of {total}");
    assert!(missed > 0, "the slow observer lost nothing");
    assert_eq!(last_frame, total, "the newest are kept");
    assert!(app.metrics().await.contains("microswim_watch_missed_total"));
    app.stop().await;
}

#[tokio::test]
async fn watching_an_unknown_session_is_a_404() {
    let app = spawn(common::config()).await;
    match tokio_tungstenite::connect_async(app.ws_url("/v1/sessions/nope/watch")).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => assert_eq!(r.status(), 404),
        other => panic!("{:?}", other.map(|_| ())),
    }
    app.stop().await;
}
