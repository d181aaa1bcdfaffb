//! Overload, stated and handled (issue 18): a WebSocket frame read later than
//! `overload_deadline_ms` behind its stream's clock is answered `overloaded` without a step;
//! new sessions get 503 with `Retry-After` while the service is past its budget; under twice
//! the capacity what is answered stays timely, every acknowledged frame is in the store, and
//! the service recovers when the load drops.
//!
//! The timings asserted are either relative (lateness against a deadline several times the
//! longest VM pause seen here, ≈ 100 ms) or generous bounds on a percentile; the load is sized
//! from a capacity measured in the same run.

mod common;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{frame, recv, send, spawn, validate};
use futures_util::{SinkExt, StreamExt};
use microswim::config::{ConfigError, ServiceConfig};
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;

fn framed(t: f64, seq: u64) -> Value {
    let mut v = frame(t);
    v["op"] = json!("frame");
    v["seq"] = json!(seq);
    v
}

/// The frames of a recording as exported (`type: frame` lines of the NDJSON export).
async fn recorded(app: &common::TestApp, id: &str) -> Vec<Value> {
    let nd = app
        .get_text(&format!("/v1/recordings/{id}/export.ndjson"))
        .await;
    nd.lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .filter(|v| v["type"] == "frame")
        .collect()
}

/// `microswim_measurements_total{outcome="overloaded"}`.
async fn overloaded_total(app: &common::TestApp) -> f64 {
    let m = app.metrics().await;
    m.lines()
        .find_map(|l| l.strip_prefix("microswim_measurements_total{outcome=\"overloaded\"} "))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(f64::NAN)
}

/// POST /v1/sessions with the default body: (status, Retry-After, body).
async fn try_create(app: &common::TestApp) -> (u16, Option<String>, Value) {
    let res = app.create_response(&json!({})).await;
    let status = res.status().as_u16();
    let retry = res
        .headers()
        .get("retry-after")
        .map(|v| v.to_str().unwrap().to_string());
    (status, retry, res.json().await.unwrap_or(Value::Null))
}

#[tokio::test]
async fn a_late_frame_is_answered_overloaded_and_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = ServiceConfig {
        overload_deadline_ms: 100.0,
        ..common::config_with_store(&dir.path().join("m.db"))
    };
    let app = spawn(cfg).await;
    let spec = common::spec();
    let id = app
        .create(json!({"controller": {"reference": {"kind": "figure8"}, "watchdog_secs": 30}}))
        .await;
    let mut ws = app.ws(&id).await;
    let t0 = Instant::now();
    send(&mut ws, framed(0.0, 1)).await;
    let first = recv(&mut ws).await;
    assert_eq!(
        (first["op"].as_str(), first["frame"].as_u64()),
        (Some("estimate"), Some(1))
    );
    // Frames read 60 ms apart whose times advance 1 ms each: their answers fall behind the
    // stream's clock by ≈ 59 ms a frame (frames waiting somewhere between the client's clock
    // and the server's read; each gap is shorter than the deadline, so it is no pause of the
    // stream). The first past 100 ms is shed.
    let (mut before, mut recorded_n, mut last_cmd) = (
        common::state_of(&app.session(&id).await),
        1,
        first["command"].clone(),
    );
    let mut k = 1u64;
    let shed = loop {
        tokio::time::sleep(Duration::from_millis(60)).await;
        k += 1;
        send(&mut ws, framed((k - 1) as f64 * 1e-3, k)).await;
        let r = recv(&mut ws).await;
        if r["op"] == "overloaded" {
            break r;
        }
        assert_eq!(r["op"], "estimate", "{r}");
        assert!(k < 20, "no frame was shed: {r}");
        before = common::state_of(&app.session(&id).await);
        recorded_n += 1;
        last_cmd = r["command"].clone();
    };
    validate(&spec, "WsServerMessage", &shed).unwrap();
    assert_eq!(shed["seq"], k);
    assert_eq!(shed["frames"], recorded_n, "the frame count is unchanged");
    assert_eq!(shed["deadline"], 0.1);
    let lateness = shed["lateness"].as_f64().unwrap();
    assert!(lateness > 0.1, "{lateness}");
    // The command in force: the last issued one (no watchdog hold yet).
    assert_eq!(shed["command"], last_cmd, "{shed}");
    assert_eq!(shed["command"]["source"], "controller");
    let t_late = (k - 1) as f64 * 1e-3;
    // A batch as late is shed as a whole.
    k += 1;
    let batch =
        json!({"op": "frames", "seq": k, "frames": [frame(t_late + 1e-3), frame(t_late + 2e-3)]});
    send(&mut ws, batch).await;
    let shed = recv(&mut ws).await;
    assert_eq!(
        (shed["op"].as_str(), shed["seq"].as_u64()),
        (Some("overloaded"), Some(k))
    );
    assert_eq!(common::state_of(&app.session(&id).await), before);
    assert_eq!(
        recorded(&app, &id).await.len(),
        recorded_n as usize,
        "nothing was recorded"
    );
    assert_eq!(overloaded_total(&app).await, 3.0);

    // A timely frame (its t at least the time elapsed on the server) is stepped as usual.
    let t = t0.elapsed().as_secs_f64() + 0.2;
    k += 1;
    send(&mut ws, framed(t, k)).await;
    let next = recv(&mut ws).await;
    assert_eq!(next["op"], "estimate", "{next}");
    assert_eq!(
        (next["seq"].as_u64(), next["frame"].as_u64()),
        (Some(k), Some(recorded_n + 1))
    );
    assert_eq!(next["t"], t);
    let rec = recorded(&app, &id).await;
    assert_eq!(rec.len(), recorded_n as usize + 1);
    assert_eq!(rec[recorded_n as usize]["t"], t);
    // And so is the next one in real time after it.
    tokio::time::sleep(Duration::from_millis(40)).await;
    send(&mut ws, framed(t + 0.04, k + 1)).await;
    assert_eq!(recv(&mut ws).await["op"], "estimate");
    app.stop().await;
}

#[tokio::test]
async fn shedding_off_steps_every_frame_however_late() {
    let cfg = ServiceConfig {
        overload_deadline_ms: 0.0,
        ..common::config()
    };
    let app = spawn(cfg).await;
    let id = app.create(json!({})).await;
    let mut ws = app.ws(&id).await;
    send(&mut ws, framed(0.0, 1)).await;
    assert_eq!(recv(&mut ws).await["op"], "estimate");
    tokio::time::sleep(Duration::from_millis(300)).await;
    send(&mut ws, framed(0.01, 2)).await;
    assert_eq!(recv(&mut ws).await["frame"], 2);
    app.stop().await;
}

/// Sends frames whose times stay behind the server's clock as fast as the server answers,
/// until `stop` is set; returns how many were answered `overloaded`.
async fn late_sender(mut ws: common::Ws, stop: Arc<std::sync::atomic::AtomicBool>) -> u64 {
    send(&mut ws, framed(0.0, 0)).await;
    assert_eq!(recv(&mut ws).await["op"], "estimate");
    let mut shed = 0;
    let mut seq = 1u64;
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        // 1 µs of client time per frame: the client's clock falls behind the server's.
        send(&mut ws, framed(seq as f64 * 1e-6, seq)).await;
        let r = recv(&mut ws).await;
        if r["op"] == "overloaded" {
            shed += 1;
        }
        seq += 1;
        if seq.is_multiple_of(64) {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }
    shed
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn new_sessions_get_503_while_past_the_budget_then_201() {
    let cfg = ServiceConfig {
        overload_deadline_ms: 50.0,
        ..common::config()
    };
    let app = spawn(cfg).await;
    let id = app.create(json!({})).await;
    let ws = app.ws(&id).await;
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let sender = tokio::spawn(late_sender(ws, stop.clone()));

    // Within a few budget windows, creation is refused.
    let t0 = Instant::now();
    let (status, retry, body) = loop {
        let (status, retry, body) = try_create(&app).await;
        if status != 201 {
            break (status, retry, body);
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "never past the budget"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(status, 503, "{body}");
    assert_eq!(body["type"], "urn:microswim:problem:overloaded", "{body}");
    assert_eq!(retry.as_deref(), Some("1"));
    let m = app.metrics().await;
    assert!(m.contains("microswim_overload_active 1"), "{m}");
    assert!(m.contains("microswim_sessions_overload_refusals_total 1"));

    // The load stops: within a few windows creation succeeds again.
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let shed = sender.await.unwrap();
    assert!(shed >= 30, "{shed}");
    let t1 = Instant::now();
    loop {
        let (status, _, body) = try_create(&app).await;
        if status == 201 {
            break;
        }
        assert_eq!(status, 503, "{body}");
        assert!(t1.elapsed() < Duration::from_secs(20), "no recovery");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(app.metrics().await.contains("microswim_overload_active 0"));
    app.stop().await;
}

#[test]
fn bad_deadlines_are_refused_naming_the_key() {
    let env = |k: &str| (k == "MICROSWIM_OVERLOAD_DEADLINE_MS").then(|| "-5".to_string());
    let e = ServiceConfig::load(None, &env, &toml::Table::new()).unwrap_err();
    assert!(
        matches!(
            &e,
            ConfigError::Invalid {
                key: "overload_deadline_ms",
                ..
            }
        ),
        "{e:?}"
    );
    assert!(e.to_string().contains("0 (off)"), "{e}");
    let mut flags = toml::Table::new();
    flags.insert("overload_deadline_ms".into(), toml::Value::Float(0.5));
    let e = ServiceConfig::load(None, &|_| None, &flags).unwrap_err();
    assert!(e.to_string().starts_with("overload_deadline_ms:"), "{e}");
    flags.insert(
        "overload_deadline_ms".into(),
        toml::Value::String("soon".into()),
    );
    let e = ServiceConfig::load(None, &|_| None, &flags).unwrap_err();
    assert!(
        matches!(&e, ConfigError::Flag { flag, .. } if flag == "overload-deadline-ms"),
        "{e:?}"
    );
    // 0 turns shedding off; the default is 100 ms.
    flags.insert("overload_deadline_ms".into(), toml::Value::Integer(0));
    let c = ServiceConfig::load(None, &|_| None, &flags).unwrap();
    assert_eq!(c.overload_deadline(), None);
    let c = ServiceConfig::load(None, &|_| None, &toml::Table::new()).unwrap();
    assert_eq!(c.overload_deadline(), Some(Duration::from_millis(100)));
}

/// What one real-time stream saw: per answered seq, the op, when it should have been
/// answered (its scheduled send) and when it was.
#[derive(Default)]
struct Seen {
    /// seq → (op, scheduled send, received), in arrival order.
    answers: Vec<(u64, String, Duration, Duration)>,
    /// seq → t of every frame sent.
    sent_t: HashMap<u64, f64>,
}

/// A stream sending `rate` Hz on its own fixed schedule (t = the scheduled time since `t0`,
/// the phase included) from `from` to `until` after `t0`, reading every answer; returns what
/// it saw once every frame is answered.
async fn real_time(
    ws: common::Ws,
    t0: Instant,
    phase: Duration,
    rate: f64,
    from: Duration,
    until: Duration,
    seen: Arc<Mutex<Seen>>,
) {
    let (mut tx, mut rx) = ws.split();
    let dt = Duration::from_secs_f64(1.0 / rate);
    let sent = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let done = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let sender = {
        let (seen, sent, done) = (seen.clone(), sent.clone(), done.clone());
        tokio::spawn(async move {
            let start = t0 + from + phase;
            let mut tick = tokio::time::interval_at(start.into(), dt);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
            let mut seq = 0u64;
            loop {
                let due = tick.tick().await.into_std();
                if due >= t0 + until {
                    break;
                }
                let t = due.duration_since(t0).as_secs_f64();
                seen.lock().unwrap().sent_t.insert(seq, t);
                let msg = framed(t, seq).to_string();
                if tx.send(Message::text(msg)).await.is_err() {
                    break;
                }
                seq += 1;
                sent.store(seq, std::sync::atomic::Ordering::Release);
            }
            done.store(true, std::sync::atomic::Ordering::Release);
            tx
        })
    };
    let mut answered = 0u64;
    loop {
        if done.load(std::sync::atomic::Ordering::Acquire)
            && answered == sent.load(std::sync::atomic::Ordering::Acquire)
        {
            break;
        }
        assert!(
            t0.elapsed() < until + Duration::from_secs(30),
            "unanswered frames"
        );
        // A short wait: the sender may finish after the last answer came.
        let Ok(m) = tokio::time::timeout(Duration::from_millis(50), rx.next()).await else {
            continue;
        };
        let Some(Ok(Message::Text(text))) = m else {
            continue;
        };
        let now = t0.elapsed();
        let v: Value = serde_json::from_str(text.as_str()).unwrap();
        let op = v["op"].as_str().unwrap_or("").to_string();
        if op == "command" {
            continue;
        }
        let seq = v["seq"].as_u64().expect("an answer with its seq");
        let mut s = seen.lock().unwrap();
        let t = s.sent_t[&seq];
        s.answers.push((seq, op, Duration::from_secs_f64(t), now));
        answered += 1;
    }
    let mut tx = sender.await.unwrap();
    let _ = tx.close().await;
}

/// p-th percentile of `v` (sorted in place).
fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    v[((p / 100.0) * (v.len() - 1) as f64).round() as usize]
}

/// Floods `ids` (8 frames in flight each, times far ahead of real time: never late) for
/// `secs`; returns the estimates per second over the last `secs - 0.5` s.
async fn capacity(app: &common::TestApp, ids: &[String], secs: f64) -> f64 {
    let t0 = Instant::now();
    let counted = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let mut tasks = Vec::new();
    for id in ids {
        let mut ws = app.ws(id).await;
        let counted = counted.clone();
        tasks.push(tokio::spawn(async move {
            let mut seq = 0u64;
            let next = |seq: u64| framed(seq as f64 / 30.0, seq).to_string();
            for _ in 0..8 {
                ws.send(Message::text(next(seq))).await.unwrap();
                seq += 1;
            }
            let mut outstanding = 8;
            while outstanding > 0 {
                let Some(Ok(Message::Text(t))) = ws.next().await else {
                    continue;
                };
                outstanding -= 1;
                let elapsed = t0.elapsed().as_secs_f64();
                if t.as_str().starts_with(r#"{"op":"estimate""#) && elapsed > 0.5 {
                    counted.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
                if elapsed < secs {
                    ws.send(Message::text(next(seq))).await.unwrap();
                    seq += 1;
                    outstanding += 1;
                }
            }
            let _ = ws.close(None).await;
        }));
    }
    for t in tasks {
        t.await.unwrap();
    }
    counted.load(std::sync::atomic::Ordering::Relaxed) as f64 / (secs - 0.5)
}

/// Twice the capacity, offered by real-time streams, then a tenth of it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn twice_the_capacity_is_shed_timely_loses_nothing_and_recovers() {
    const DEADLINE: f64 = 0.25;
    const RATE: f64 = 100.0;
    let dir = tempfile::tempdir().unwrap();
    let cfg = ServiceConfig {
        overload_deadline_ms: DEADLINE * 1e3,
        ws_queue_depth: 4096,
        ..common::config_with_store(&dir.path().join("m.db"))
    };
    let app = spawn(cfg).await;
    // An expensive session (a bank of UKFs: no initial heading) so that the server's steps,
    // not the test's client, are the bottleneck.
    let body = json!({"estimator": {"kind": "ukf"}, "initial": {"x": 3.645e-3, "y": 3.645e-3}});
    let mut flood_ids = Vec::new();
    for _ in 0..32 {
        flood_ids.push(app.create(body.clone()).await);
    }
    let cap = capacity(&app, &flood_ids, 2.5).await;
    let n = ((2.0 * cap / RATE).ceil() as usize).clamp(4, 1000);
    eprintln!(
        "capacity {cap:.0} frames/s: {n} streams at {RATE} Hz offer {:.0}/s",
        n as f64 * RATE
    );
    let mut ids = Vec::new();
    for _ in 0..n {
        ids.push(app.create(body.clone()).await);
    }

    // Phase 1, 0–6 s: all n streams; phase 2, 6–10 s: a tenth of them go on.
    let (load_end, end) = (Duration::from_secs(6), Duration::from_secs(10));
    let keep = (n / 10).max(2);
    let t0 = Instant::now() + Duration::from_millis(500);
    let seen: Vec<Arc<Mutex<Seen>>> = (0..n).map(|_| Arc::default()).collect();
    let mut tasks = Vec::new();
    for (i, id) in ids.iter().enumerate() {
        let ws = app.ws(id).await;
        let phase = Duration::from_secs_f64(i as f64 / n as f64 / RATE);
        let until = if i < keep { end } else { load_end };
        tasks.push(tokio::spawn(real_time(
            ws,
            t0,
            phase,
            RATE,
            Duration::ZERO,
            until,
            seen[i].clone(),
        )));
    }
    // While the load lasts, creation is refused at some point (503 + Retry-After).
    let mut refused = None;
    while t0.elapsed() < load_end {
        let (status, retry, body) = try_create(&app).await;
        if status == 503 {
            assert_eq!(body["type"], "urn:microswim:problem:overloaded", "{body}");
            refused = Some(retry);
            break;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // After it, creation succeeds again before the end.
    tokio::time::sleep(load_end.saturating_sub(t0.elapsed()) + Duration::from_secs(2)).await;
    let mut recovered = false;
    while t0.elapsed() < end {
        if try_create(&app).await.0 == 201 {
            recovered = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    for t in tasks {
        t.await.unwrap();
    }

    // What was answered during the load, from its second half (the backlog had time to grow).
    let (mut stepped_late, mut all_late) = (Vec::new(), Vec::new());
    let (mut stepped, mut shed, mut errors) = (0u64, 0u64, 0u64);
    let mut tail = (0u64, 0u64);
    for s in &seen {
        let s = s.lock().unwrap();
        for (_, op, due, at) in &s.answers {
            let late = at.saturating_sub(*due).as_secs_f64();
            let in_load = *due < load_end;
            match op.as_str() {
                "estimate" if in_load => stepped += 1,
                "overloaded" if in_load => shed += 1,
                "estimate" | "overloaded" => {}
                _ => errors += 1,
            }
            if in_load && *due >= load_end / 2 {
                all_late.push(late);
                if op == "estimate" {
                    stepped_late.push(late);
                }
            }
            if *due >= end - Duration::from_secs(1) {
                tail.0 += 1;
                tail.1 += u64::from(op == "estimate");
            }
        }
    }
    let secs = load_end.as_secs_f64();
    let (p50, p90) = (pct(&mut stepped_late, 50.0), pct(&mut stepped_late, 90.0));
    let all_p90 = pct(&mut all_late, 90.0);
    eprintln!(
        "load: {:.0} stepped/s, {:.0} overloaded/s; stepped answered late by p50 {:.3} s, p90 {:.3} s; all answers p90 {:.3} s; last second {}/{} stepped; refused {refused:?}, recovered {recovered}",
        stepped as f64 / secs,
        shed as f64 / secs,
        p50,
        p90,
        all_p90,
        tail.1,
        tail.0
    );
    assert_eq!(errors, 0);
    assert!(
        shed as f64 >= 0.1 * (stepped + shed) as f64,
        "twice the capacity sheds: {shed} of {}",
        stepped + shed
    );
    assert!(stepped as f64 / secs >= 0.3 * cap, "the goodput stays");
    // Bounded lateness: without shedding the backlog grows by half a second per second (over
    // 1.5 s at the phase's midpoint, 3 s at its end).
    assert!(p90 < 1.0, "stepped frames p90 {p90} s late");
    assert!(all_p90 < 1.5, "all answers p90 {all_p90} s late");
    assert_eq!(
        refused,
        Some(Some("1".to_string())),
        "503 with Retry-After while past budget"
    );
    assert!(recovered, "201 again after the load dropped");
    assert!(
        tail.0 > 0 && tail.1 as f64 >= 0.8 * tail.0 as f64,
        "frames stepped again after the load dropped: {tail:?}"
    );

    // Nothing acknowledged is lost: every estimate received is in the store, in order, and
    // the store holds nothing else (no replies were dropped: the queue is deep enough).
    for (id, s) in ids.iter().zip(&seen) {
        let mut acked: Vec<(u64, f64)> = {
            let s = s.lock().unwrap();
            s.answers
                .iter()
                .filter(|a| a.1 == "estimate")
                .map(|a| (a.0, s.sent_t[&a.0]))
                .collect()
        };
        acked.sort_by_key(|a| a.0);
        let rec = recorded(&app, id).await;
        let rec_t: Vec<f64> = rec.iter().map(|r| r["t"].as_f64().unwrap()).collect();
        let acked_t: Vec<f64> = acked.iter().map(|a| a.1).collect();
        assert_eq!(rec_t, acked_t, "session {id}");
        assert_eq!(app.session(id).await["frames"], acked.len());
    }
    app.stop().await;
}
