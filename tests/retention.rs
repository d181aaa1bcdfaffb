//! The retention policy of a running service: a closed recording older than
//! `retention_max_age_secs` is deleted by the periodic run, a live session's recording is kept
//! and goes on recording, and both are visible in the metrics.

mod common;

use std::time::Duration;

use serde_json::{Value, json};

/// The value of the metric line starting with `name` (labels included), if any.
fn metric(text: &str, name: &str) -> Option<f64> {
    text.lines()
        .find(|l| l.starts_with(name) && l[name.len()..].starts_with(' '))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
}

async fn status(app: &common::TestApp, method: reqwest::Method, path: &str) -> u16 {
    app.client
        .request(method, app.url(path))
        .send()
        .await
        .unwrap()
        .status()
        .as_u16()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closed_recordings_past_the_age_limit_are_deleted_live_ones_kept() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = microswim::config::ServiceConfig {
        retention_max_age_secs: Some(0.2),
        retention_interval_secs: 0.1,
        ..common::config_with_store(&dir.path().join("microswim.db"))
    };
    let app = common::spawn(cfg).await;
    let (closed, live) = (app.create(json!({})).await, app.create(json!({})).await);
    const FRAMES: usize = 300;
    for id in [&closed, &live] {
        let frames: Vec<Value> = (0..FRAMES)
            .map(|k| common::frame(k as f64 / 30.0))
            .collect();
        let (code, _, body) = app.post(id, json!({"frames": frames})).await;
        assert_eq!(code, 200, "{body}");
    }
    // Closing the first session keeps its recording until the policy deletes it.
    let recording = |id: &str| format!("/v1/recordings/{id}");
    assert_eq!(
        status(
            &app,
            reqwest::Method::DELETE,
            &format!("/v1/sessions/{closed}")
        )
        .await,
        204
    );
    assert_eq!(
        status(&app, reqwest::Method::GET, &recording(&closed)).await,
        200
    );

    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    while status(&app, reqwest::Method::GET, &recording(&closed)).await != 404 {
        assert!(
            tokio::time::Instant::now() < deadline,
            "the closed recording was not deleted"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // The live session's recording stays, and the session goes on.
    assert_eq!(
        status(&app, reqwest::Method::GET, &recording(&live)).await,
        200
    );
    let (code, _, body) = app.post(&live, common::frame(FRAMES as f64 / 30.0)).await;
    assert_eq!(code, 200, "{body}");

    // One deletion by age; the gauge measures what is left (the live recording) once the
    // policy has run again after the deletion.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let m = app.metrics().await;
    assert_eq!(
        metric(&m, "microswim_recordings_purged_total{reason=\"age\"}"),
        Some(1.0),
        "{m}"
    );
    assert_eq!(
        metric(&m, "microswim_recordings_purged_total{reason=\"bytes\"}"),
        Some(0.0)
    );
    let bytes = metric(&m, "microswim_store_recording_bytes").unwrap();
    let per_frame = bytes / (FRAMES + 1) as f64;
    eprintln!("retention: live recording {bytes} bytes, {per_frame:.0} bytes per frame");
    assert!(
        per_frame > 50.0 && per_frame < 5000.0,
        "{per_frame} bytes per frame"
    );
    app.stop().await;
}
