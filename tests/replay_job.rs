//! Replay jobs (`POST /v1/jobs/replay`): a session recorded in the store (circle_default
//! streamed through REST batches) replayed with its own configuration (exact) and with
//! another estimator (a finite difference), recorded events applied in place, and the
//! problems of a bad request.

mod common;

use std::time::Duration;

use common::{
    TestApp, config, config_with_store, run_frame_msg, run_session_body, shared_data, spawn,
    validate,
};
use microswim::data::UltrasoundRun;
use microswim::eval;
use serde_json::{Value, json};

fn circle() -> UltrasoundRun {
    UltrasoundRun::parse(&shared_data("circle_default.ultrasound.csv")).unwrap()
}

/// The creation body of a session on `run`'s swimmer with `estimator` (as `microswim estimate`).
fn create_body(run: &UltrasoundRun, estimator: Value) -> Value {
    let (_, configs, init) = eval::default_setup(run);
    let mut body = run_session_body(run, &configs[0], &init);
    body["estimator"] = estimator;
    body
}

/// Frame `k` of `run` as a REST frame (the WebSocket message without `op` and `seq`).
fn frame(run: &UltrasoundRun, k: usize) -> Value {
    let mut v = run_frame_msg(run, k);
    let m = v.as_object_mut().unwrap();
    m.remove("op");
    m.remove("seq");
    v
}

/// Posts frames `range` of `run` in batches of 100.
async fn stream(app: &TestApp, id: &str, run: &UltrasoundRun, range: std::ops::Range<usize>) {
    let ks: Vec<usize> = range.collect();
    for chunk in ks.chunks(100) {
        let frames: Vec<Value> = chunk.iter().map(|&k| frame(run, k)).collect();
        let (status, _, body) = app.post(id, json!({"frames": frames})).await;
        assert_eq!(status, 200, "{body}");
    }
}

/// POST /v1/jobs/replay; (status, content type, body).
async fn submit(app: &TestApp, body: Value) -> (u16, String, Value) {
    let res = app
        .client
        .post(app.url("/v1/jobs/replay"))
        .json(&body)
        .send()
        .await
        .unwrap();
    let status = res.status().as_u16();
    let ct = res
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    (status, ct, res.json().await.unwrap())
}

/// Submits (asserting 202) and polls until the job is finished; returns the job.
async fn run_job(app: &TestApp, body: Value) -> Value {
    let (status, _, job) = submit(app, body).await;
    assert_eq!(status, 202, "{job}");
    assert_eq!(job["kind"], "replay");
    let id = job["id"].as_str().unwrap().to_string();
    for _ in 0..3000 {
        let j: Value = app.get_json(&format!("/v1/jobs/{id}")).await;
        let state = j["state"].as_str().unwrap();
        if state != "queued" && state != "running" {
            return j;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    panic!("job {id} did not finish within 60 s");
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[tokio::test]
async fn replay_of_a_recorded_session_with_its_own_and_another_estimator() {
    let run = circle();
    let n = run.frames.len();
    let (_, [ekf, _], _) = eval::default_setup(&run);
    let dir = tempfile::tempdir().unwrap();
    let app = spawn(config_with_store(&dir.path().join("db.sqlite"))).await;
    let spec = common::spec();
    let id = app
        .create(create_body(&run, serde_json::to_value(&ekf).unwrap()))
        .await;
    stream(&app, &id, &run, 0..n).await;

    // The recording's own configuration: bit for bit.
    let same = run_job(&app, json!({"recording": id})).await;
    validate(&spec, "JobDto", &same).unwrap();
    assert_eq!(same["state"], "succeeded", "{same}");
    assert_eq!(same["name"], id.as_str());
    assert!(same["rho"].is_null());
    // A finished replay's last progress report: every frame.
    assert_eq!(same["replay_progress"]["frames_done"], n, "{same}");
    assert_eq!(same["replay_progress"]["frames_total"], n);
    assert!(same["progress"].is_null());
    let r = &same["result"];
    assert_eq!(r["recording"], id.as_str());
    assert_eq!(r["frames"], n);
    assert_eq!(r["replayed"], n);
    assert_eq!(r["refused"], 0);
    assert_eq!(r["estimator"]["kind"], "ekf");
    let c = &r["comparison"];
    assert_eq!(c["compared"], n);
    assert_eq!(c["exact"], true, "{c}");
    for k in ["x", "vx", "y", "vy", "phi", "omega"] {
        assert_eq!(num(&c["max_abs_diff"][k]), 0.0, "{k}: {c}");
    }
    assert_eq!(num(&c["rms_position_diff"]), 0.0);
    assert_eq!(c["health_changes"], 0);
    assert_eq!(c["recorded_mean_nis"], c["replayed_mean_nis"]);
    assert_eq!(r["recorded_health"], r["replayed_health"]);
    assert!(r["series"].is_null());
    let secs_same = num(&r["elapsed"]);
    let read_same = num(&r["read_secs"]);

    // The same configuration given explicitly: also exact.
    let explicit = run_job(
        &app,
        json!({"recording": id, "estimator": serde_json::to_value(&ekf).unwrap()}),
    )
    .await;
    assert_eq!(explicit["result"]["comparison"]["exact"], true);

    // The SDC estimator on the same frames: a finite, nonzero, small difference.
    let sdc = run_job(
        &app,
        json!({"recording": id, "estimator": {"kind": "sdc"}, "series": true}),
    )
    .await;
    validate(&spec, "JobDto", &sdc).unwrap();
    assert_eq!(sdc["state"], "succeeded", "{sdc}");
    let r = &sdc["result"];
    assert_eq!(r["refused"], 0);
    assert_eq!(r["estimator"]["kind"], "sdc");
    let c = &r["comparison"];
    assert_eq!(c["exact"], false);
    let rms = num(&c["rms_position_diff"]);
    let rms_phi = num(&c["rms_heading_diff"]);
    assert!(rms > 0.0 && rms < 5e-5, "RMS position difference {rms} m");
    assert!(
        rms_phi.is_finite() && rms_phi < 0.1,
        "RMS heading {rms_phi}"
    );
    assert!(num(&c["max_abs_diff"]["x"]) > 0.0);
    assert!(num(&c["replayed_mean_nis"]).is_finite());
    let h = &r["replayed_health"];
    assert_eq!(
        [&h["ok"], &h["degraded"], &h["lost"], &h["diverged"]]
            .iter()
            .map(|v| v.as_u64().unwrap())
            .sum::<u64>(),
        n as u64
    );
    let series = r["series"].as_array().unwrap();
    assert_eq!(series.len(), n);
    let last = &series[n - 1];
    assert_eq!(last["seq"], n - 1);
    assert_eq!(num(&last["t"]), run.frames[n - 1].t);
    assert!(num(&last["replayed_std"]["x"]) > 0.0);
    let dx = num(&last["replayed"]["x"]) - num(&last["recorded"]["x"]);
    assert!(dx.abs() <= num(&c["max_abs_diff"]["x"]));
    eprintln!(
        "replay of {n} frames: record read in {:.1} ms, own config exact in {:.1} ms; SDC vs recorded EKF: RMS position \
         {:.2} µm, RMS heading {:.3}°, max |Δx| {:.2} µm, health changes {}, mean NIS {:.3} \
         (recorded) vs {:.3}, {:.1} ms",
        read_same * 1e3,
        secs_same * 1e3,
        rms * 1e6,
        rms_phi.to_degrees(),
        num(&c["max_abs_diff"]["x"]) * 1e6,
        c["health_changes"],
        num(&c["recorded_mean_nis"]),
        num(&c["replayed_mean_nis"]),
        num(&r["elapsed"]) * 1e3,
    );

    // Listed as replay jobs (results omitted), newest first.
    let list: Value = app.get_json("/v1/jobs").await;
    validate(&spec, "JobList", &list).unwrap();
    assert_eq!(list["count"], 3);
    let jobs = list["jobs"].as_array().unwrap();
    assert!(
        jobs.iter()
            .all(|j| j["kind"] == "replay" && j["result"].is_null())
    );
    assert_eq!(jobs[0]["id"], sdc["id"]);
    let metrics = app.metrics().await;
    assert!(
        metrics.contains("microswim_jobs_total{state=\"succeeded\"} 3"),
        "{metrics}"
    );
    // A replay job has no ρ to apply.
    let s = app.create(json!({"estimator": {"kind": "sdc"}})).await;
    let res = app
        .client
        .post(app.url(&format!("/v1/sessions/{s}/rho")))
        .json(&json!({"job": sdc["id"]}))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 409);
    let p: Value = res.json().await.unwrap();
    assert_eq!(p["errors"][0]["field"], "job", "{p}");
    app.stop().await;
}

/// Recorded ρ changes and resets are applied where they happened: the recording's own
/// configuration replays exactly; an explicit ρ skips the recorded ones.
#[tokio::test]
async fn recorded_events_are_applied_in_place() {
    let run = circle();
    let dir = tempfile::tempdir().unwrap();
    let app = spawn(config_with_store(&dir.path().join("db.sqlite"))).await;
    let (_, [_, sdc], _) = eval::default_setup(&run);
    // ρ shapes the gain only under the thesis's SDC gain.
    let sdc = match sdc {
        microswim::estimate::EstimatorConfig::Sdc(c) => {
            microswim::estimate::EstimatorConfig::Sdc(microswim::estimate::SdcConfig {
                gain: microswim::estimate::SdcGain::Sdc,
                ..c
            })
        }
        other => other,
    };
    let id = app
        .create(create_body(&run, serde_json::to_value(&sdc).unwrap()))
        .await;
    stream(&app, &id, &run, 0..100).await;
    let res = app
        .client
        .post(app.url(&format!("/v1/sessions/{id}/rho")))
        .json(&json!({"rho": [0.6, 0.1, 0.1, 0.1, 0.1]}))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    stream(&app, &id, &run, 100..200).await;
    let f = &run.frames[200];
    let res = app
        .client
        .post(app.url(&format!("/v1/sessions/{id}/reset")))
        .json(&json!({"initial": {"x": f.x.unwrap_or(3.645e-3), "y": f.y.unwrap_or(3.645e-3), "phi": 0.3}}))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    stream(&app, &id, &run, 200..300).await;

    let same = run_job(&app, json!({"recording": id})).await;
    let r = &same["result"];
    assert_eq!(same["state"], "succeeded", "{same}");
    assert_eq!(r["frames"], 300);
    assert_eq!(
        r["events"],
        json!({"rho_applied": 1, "rho_skipped": 0, "resets": 1})
    );
    assert_eq!(r["comparison"]["exact"], true, "{r}");

    // An explicit ρ is the point of the replay: the recorded change is skipped.
    let own = run_job(
        &app,
        json!({"recording": id, "series": true,
            "estimator": {"kind": "sdc", "gain": "sdc", "rho": [0.2, 0.2, 0.2, 0.2, 0.2]}}),
    )
    .await;
    let r = &own["result"];
    assert_eq!(
        r["events"],
        json!({"rho_applied": 0, "rho_skipped": 1, "resets": 1})
    );
    assert_eq!(r["comparison"]["exact"], false);
    // Until the recorded ρ change both ran the same estimator (uniform ρ): identical there.
    let series = r["series"].as_array().unwrap();
    for p in &series[..100] {
        assert_eq!(p["recorded"], p["replayed"], "{p}");
    }
    assert_ne!(series[150]["recorded"], series[150]["replayed"]);
    let ekf = run_job(&app, json!({"recording": id, "estimator": {"kind": "ekf"}})).await;
    assert_eq!(
        ekf["result"]["events"],
        json!({"rho_applied": 0, "rho_skipped": 1, "resets": 1})
    );
    app.stop().await;
}

/// A cancellation is honoured within 100 frames and reports what was compared so far.
#[tokio::test]
async fn cancelled_replay_stops_within_100_frames() {
    use std::sync::atomic::AtomicBool;
    let run = circle();
    let dir = tempfile::tempdir().unwrap();
    let app = spawn(config_with_store(&dir.path().join("db.sqlite"))).await;
    let id = app.create(create_body(&run, json!({"kind": "ekf"}))).await;
    stream(&app, &id, &run, 0..300).await;
    let store = app.state.registry.store().unwrap().clone();
    let input = microswim::jobs::ReplayInput {
        recording: id.clone(),
        params: run.header.params(),
        estimator: Default::default(),
        initial: eval::initial_from_run(&run, 0.1),
        robust: microswim::estimate::robust::RobustConfig::default(),
        limits: microswim::estimate::limits::PhysicalLimits::default()
            .resolve(&run.header.params().tubes, None)
            .unwrap(),
        apply_rho_events: false,
        series: false,
    };
    let cancel = AtomicBool::new(true);
    let (r, seen) = tokio::task::spawn_blocking(move || {
        let mut seen = Vec::new();
        let r = microswim::jobs::replay::run_replay(&store, &input, &cancel, |p| seen.push(*p))
            .unwrap();
        (r, seen)
    })
    .await
    .unwrap();
    assert!(r.cancelled);
    assert_eq!(r.frames, 300);
    // Reported at the start and at the first check, where the cancellation stopped it.
    let done: Vec<usize> = seen.iter().map(|p| p.frames_done).collect();
    assert_eq!(done, [0, 100]);
    assert!(seen.iter().all(|p| p.frames_total == 300));
    assert_eq!(r.replayed, 100);
    app.stop().await;
}

#[tokio::test]
async fn bad_replay_requests_are_problems_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn(config_with_store(&dir.path().join("db.sqlite"))).await;
    let spec = common::spec();
    let id = app.create(json!({})).await;
    let (status, _, _) = app.post(&id, common::frame(0.0)).await;
    assert_eq!(status, 200);
    let cases = [
        (
            json!({"recording": "no-such-session"}),
            404,
            "recording-not-found",
            "recording",
        ),
        (
            json!({"recording": id, "estimator": {"kind": "sdc", "rho": [0.5, 0.5, 0.5, 0, 0]}}),
            422,
            "invalid-field",
            "estimator.rho",
        ),
        (
            json!({"recording": id, "estimator": {"kind": "ekf", "alpha": 1.0}}),
            422,
            "invalid-field",
            "estimator.alpha",
        ),
        (
            json!({"recording": id, "estimator": {"filter": {"noise": {"sigma_pos": -1}}}}),
            422,
            "invalid-field",
            "estimator.filter.noise.sigma_pos",
        ),
        (
            json!({"recording": id, "initial": {"sigma_phi": 0}}),
            422,
            "invalid-field",
            "initial.sigma_phi",
        ),
        (
            json!({"recording": id, "robust": {"nis_window": 0}}),
            422,
            "invalid-field",
            "robust.nis_window",
        ),
    ];
    for (body, code, kind, field) in cases {
        let (status, ct, p) = submit(&app, body.clone()).await;
        assert_eq!(status, code, "{body}: {p}");
        assert_eq!(ct, "application/problem+json", "{body}");
        assert_eq!(p["type"], format!("urn:microswim:problem:{kind}"), "{p}");
        assert_eq!(p["errors"][0]["field"], field, "{body}: {p}");
        validate(&spec, "Problem", &p).unwrap();
    }
    let (status, ct, p) = submit(&app, json!({"recording": id, "speed": 2})).await;
    assert!(status == 400 || status == 422, "{p}");
    assert_eq!(ct, "application/problem+json");
    // Nothing was created.
    let list: Value = app.get_json("/v1/jobs").await;
    assert_eq!(list["count"], 0, "{list}");
    app.stop().await;

    // Without a store there are no recordings.
    let app = spawn(config()).await;
    let (status, ct, p) = submit(&app, json!({"recording": "x"})).await;
    assert_eq!(status, 409, "{p}");
    assert_eq!(ct, "application/problem+json");
    assert_eq!(p["type"], "urn:microswim:problem:no-store");
    assert_eq!(p["errors"][0]["field"], "recording");
    app.stop().await;
}

/// A ρ-fitting job on a recording (its frames as the run) fits exactly what the same job on
/// the original CSV fits.
#[tokio::test]
async fn rho_job_on_a_recording_equals_the_inline_dataset() {
    let run = circle();
    let n = run.frames.len();
    let ultrasound = shared_data("circle_default.ultrasound.csv");
    let camera = shared_data("circle_default.camera.csv");
    let dir = tempfile::tempdir().unwrap();
    let app = spawn(config_with_store(&dir.path().join("db.sqlite"))).await;
    let (_, [ekf, _], _) = eval::default_setup(&run);
    let id = app
        .create(create_body(&run, serde_json::to_value(&ekf).unwrap()))
        .await;
    stream(&app, &id, &run, 0..n).await;
    let spec = json!({"optimizer": {"max_evaluations": 12}});
    let mut results = vec![];
    for body in [
        json!({"recording": id, "camera_csv": camera, "spec": spec}),
        json!({"ultrasound_csv": ultrasound, "camera_csv": camera, "spec": spec}),
    ] {
        let res = app
            .client
            .post(app.url("/v1/jobs/rho-optimization"))
            .json(&body)
            .send()
            .await
            .unwrap();
        let status = res.status();
        let job: Value = res.json().await.unwrap();
        assert_eq!(status, 202, "{job}");
        let jid = job["id"].as_str().unwrap().to_string();
        let done = loop {
            let j: Value = app.get_json(&format!("/v1/jobs/{jid}")).await;
            if j["state"] != "queued" && j["state"] != "running" {
                break j;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        };
        assert_eq!(done["state"], "succeeded", "{done}");
        assert_eq!(done["kind"], "rho-optimization");
        results.push(done);
    }
    assert_eq!(results[0]["name"], id.as_str());
    let (a, b) = (&results[0]["result"], &results[1]["result"]);
    assert_eq!(a["benchmark"], b["benchmark"]);
    assert_eq!(a["fit"]["best"], b["fit"]["best"]);
    assert_eq!(results[0]["rho"], results[1]["rho"]);

    // Problems: unknown recording, both datasets, neither.
    for (body, code, field) in [
        (
            json!({"recording": "nope", "camera_csv": camera}),
            404,
            "recording",
        ),
        (
            json!({"recording": id, "ultrasound_csv": ultrasound, "camera_csv": camera}),
            422,
            "recording",
        ),
        (json!({"camera_csv": camera}), 422, "ultrasound_csv"),
    ] {
        let res = app
            .client
            .post(app.url("/v1/jobs/rho-optimization"))
            .json(&body)
            .send()
            .await
            .unwrap();
        assert_eq!(res.status().as_u16(), code);
        let p: Value = res.json().await.unwrap();
        assert_eq!(p["errors"][0]["field"], field, "{p}");
    }
    app.stop().await;
    let app = spawn(config()).await;
    let res = app
        .client
        .post(app.url("/v1/jobs/rho-optimization"))
        .json(&json!({"recording": "x", "camera_csv": camera}))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 409);
    app.stop().await;
}

/// Readings outside the session's workspace are dropped live; the replay drops the same ones
/// (one rule, `Limits::admit`), so replaying with the recording's own configuration stays
/// exact, and the restart rebuild too.
#[tokio::test]
async fn implausible_readings_are_dropped_alike_live_and_in_replay() {
    let run = circle();
    let dir = tempfile::tempdir().unwrap();
    let app = spawn(config_with_store(&dir.path().join("db.sqlite"))).await;
    let id = app.create(create_body(&run, json!({"kind": "ekf"}))).await;
    stream(&app, &id, &run, 0..100).await;
    // A glitch far outside the field of view on x, and an absurd velocity on y.
    let mut glitch = frame(&run, 100);
    glitch["x"] = json!(0.5);
    glitch["vy"] = json!(3.0);
    let (status, _, r) = app.post(&id, glitch).await;
    assert_eq!(status, 200, "{r}");
    assert_eq!(
        r["diagnostics"]["implausible"],
        json!({"x": true, "y": false, "velocity": true})
    );
    stream(&app, &id, &run, 101..200).await;
    let job = run_job(&app, json!({"recording": id})).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["result"]["comparison"]["exact"], true, "{job}");
    // An implausible applied force is refused, naming the field, and changes nothing.
    let before = app.session(&id).await["frames"].clone();
    let mut f = frame(&run, 200);
    f["applied"] = json!({"force": 1e-3, "torque": 0.0});
    let (status, _, p) = app.post(&id, f).await;
    assert_eq!(status, 422, "{p}");
    assert_eq!(p["type"], "urn:microswim:problem:implausible-value");
    assert_eq!(p["errors"][0]["field"], "applied.force");
    assert!(p["detail"].as_str().unwrap().len() < 200, "{p}");
    assert_eq!(app.session(&id).await["frames"], before);
    app.stop().await;
}
