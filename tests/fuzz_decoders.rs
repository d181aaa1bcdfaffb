//! Generated inputs against the frame, batch and WebSocket decoders (120,000 in all): no
//! panic, every refusal a problem document (REST) or an `error` message (WebSocket), the
//! session unchanged by every refusal, and no estimate ever non-finite.

mod common;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use common::{recv, spawn};
use futures_util::SinkExt;
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;
use tower::ServiceExt;

/// xorshift64*: reproducible, no dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
    fn chance(&mut self, p: f64) -> bool {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64 <= p
    }
}

/// A number, mostly plausible, sometimes not: JSON text.
fn number(r: &mut Rng, typical: f64) -> String {
    match r.below(16) {
        0 => "1e308".into(),
        1 => "-1.7976931348623157e308".into(),
        2 => "1e400".into(),
        3 => "NaN".into(),
        4 => "\"3.6e-3\"".into(),
        5 => "null".into(),
        6 => "true".into(),
        7 => "[]".into(),
        8 => "-0.0".into(),
        9 => "123456789012345678901234567890".into(),
        10 => format!("{}", typical * 1e5),
        _ => format!("{:e}", typical * (0.5 + (r.below(1000) as f64) / 1000.0)),
    }
}

fn frame(r: &mut Rng, t_next: f64) -> String {
    let mut fields = Vec::new();
    let t = match r.below(10) {
        0 => number(r, 1.0),
        1 => format!("{}", t_next - 1.0),
        2 => format!("{}", t_next + 1e6),
        _ => format!("{t_next}"),
    };
    if !r.chance(0.03) {
        fields.push(format!("\"t\": {t}"));
    }
    for (k, typical) in [("x", 3.6e-3), ("y", 1.7e-3), ("vx", 1e-4), ("vy", 1e-4)] {
        if r.chance(0.6) {
            let v = if r.chance(0.8) {
                format!("{typical:e}")
            } else {
                number(r, typical)
            };
            fields.push(format!("\"{k}\": {v}"));
        }
    }
    match r.below(6) {
        0 => fields.push(format!(
            "\"applied\": {{\"force\": {}, \"torque\": {}}}",
            number(r, 1e-9),
            number(r, 1e-13)
        )),
        1 => fields.push(format!(
            "\"applied\": {{\"amplitudes\": {{\"fwd\": {}, \"cw\": {}}}}}",
            number(r, 2e-6),
            number(r, 1e-6)
        )),
        2 => fields.push("\"applied\": {\"force\": 1e-9}".into()),
        3 if r.chance(0.2) => fields.push("\"bogus\": 1".into()),
        _ => {}
    }
    format!("{{{}}}", fields.join(", "))
}

/// Byte-level damage to a text.
fn mutate(r: &mut Rng, mut s: Vec<u8>) -> Vec<u8> {
    if s.is_empty() {
        return s;
    }
    match r.below(5) {
        0 => s.truncate(r.below(s.len() as u64) as usize),
        1 => {
            let i = r.below(s.len() as u64) as usize;
            s[i] = r.below(256) as u8;
        }
        2 => {
            let i = r.below(s.len() as u64) as usize;
            s.insert(i, b"{}[],:\"0e-"[r.below(10) as usize]);
        }
        3 => {
            let i = r.below(s.len() as u64) as usize;
            s.remove(i);
        }
        _ => s = [b"[".as_slice(), &s, b"]"].concat(),
    }
    s
}

fn finite_estimate(v: &Value) -> bool {
    ["x", "y", "phi", "vx", "vy", "omega"]
        .iter()
        .all(|k| v[k].as_f64().is_some_and(f64::is_finite))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn generated_frames_batches_and_stream_messages() {
    // The decoders under test, not the tenant's request rate (2000/s by default: the
    // in-process loop runs faster than that).
    let app = spawn(microswim::config::ServiceConfig {
        tenant_requests_per_sec: 1e9,
        ..common::config()
    })
    .await;
    let id = app.create(json!({"estimator": {"kind": "sdc"}})).await;
    let session = app
        .state
        .registry
        .get(&id.parse::<microswim::ids::SessionId>().unwrap())
        .unwrap();
    let router = microswim::app::router(app.state.clone());
    let mut r = Rng(0x9e37_79b9_7f4a_7c15);
    let (mut accepted, mut refused) = (0u64, 0u64);
    let t_of = |s: &microswim::session::Snapshot| s.last.as_ref().map_or(0.0, |o| o.estimate.t);
    // What a refusal must leave as it was: everything but the count of refused late frames
    // (a diagnostic counter, the one documented exception).
    let state = || {
        let mut s = session.snapshot();
        s.robust.too_late = 0;
        s
    };

    const REST: usize = 80_000;
    for i in 0..REST {
        let before = state();
        let t_next = t_of(&before) + 1.0 / 30.0;
        let text = if r.chance(0.3) {
            let n = 1 + r.below(4);
            let frames: Vec<String> = (0..n)
                .map(|k| frame(&mut r, t_next + k as f64 / 30.0))
                .collect();
            format!("{{\"frames\": [{}]}}", frames.join(", "))
        } else {
            frame(&mut r, t_next)
        };
        let body = if r.chance(0.25) {
            mutate(&mut r, text.into_bytes())
        } else {
            text.into_bytes()
        };
        let req = Request::post(format!("/v1/sessions/{id}/measurements"))
            .header("content-type", "application/json")
            .body(Body::from(body.clone()))
            .unwrap();
        let res = router.clone().oneshot(req).await.unwrap();
        let status = res.status();
        let ct = res
            .headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string();
        let bytes = axum::body::to_bytes(res.into_body(), usize::MAX)
            .await
            .unwrap();
        let v: Value = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
        let input = String::from_utf8_lossy(&body);
        if status == StatusCode::OK {
            accepted += 1;
            let estimates: Vec<&Value> = match v["results"].as_array() {
                Some(list) => list.iter().map(|x| &x["estimate"]).collect(),
                None => vec![&v["estimate"]],
            };
            assert!(
                estimates.iter().all(|e| finite_estimate(e)),
                "#{i} {input} -> {v}"
            );
        } else {
            refused += 1;
            assert!(status.is_client_error(), "#{i} {input} -> {status} {v}");
            assert_eq!(ct, "application/problem+json", "#{i} {input}");
            assert!(v["type"].is_string() && v["errors"].is_array(), "#{i} {v}");
            assert!(
                v["detail"].as_str().is_some_and(|d| d.len() < 600),
                "#{i} {v}"
            );
            assert_eq!(state(), before, "#{i} {input} changed the session");
        }
    }
    println!("REST: {REST} generated frames and batches, {accepted} accepted, {refused} refused");
    assert!(
        accepted > 1000 && refused > 10_000,
        "{accepted} / {refused}"
    );

    // The same over the WebSocket: every message gets an estimate or an error, never a close.
    let mut ws = app.ws(&id).await;
    let (mut ws_ok, mut ws_err) = (0u64, 0u64);
    const WS: usize = 40_000;
    for i in 0..WS {
        let before = state();
        let t_next = t_of(&before) + 1.0 / 30.0;
        let f = frame(&mut r, t_next);
        let inner = f.trim_start_matches('{').trim_end_matches('}');
        let text = match r.below(10) {
            0 => format!("{{\"op\": \"reset\", \"seq\": {i}}}"),
            1 => format!("{{\"op\": \"frames\", \"seq\": {i}, \"frames\": [{f}]}}"),
            2 => format!("{{\"op\": \"teleport\", \"seq\": {i}}}"),
            _ if inner.is_empty() => format!("{{\"op\": \"frame\", \"seq\": {i}}}"),
            _ => format!("{{\"op\": \"frame\", \"seq\": {i}, {inner}}}"),
        };
        let text = if r.chance(0.2) {
            String::from_utf8_lossy(&mutate(&mut r, text.into_bytes())).into_owned()
        } else {
            text
        };
        ws.send(Message::text(text.clone())).await.unwrap();
        let reply = recv(&mut ws).await;
        match reply["op"].as_str() {
            Some("estimate") => {
                ws_ok += 1;
                assert!(
                    finite_estimate(&reply["estimate"]),
                    "#{i} {text} -> {reply}"
                );
            }
            Some("estimates") | Some("reset") => ws_ok += 1,
            Some("error") => {
                ws_err += 1;
                assert!(reply["error"]["type"].is_string(), "#{i} {reply}");
                assert_eq!(state(), before, "#{i} {text} changed the session");
            }
            other => panic!("#{i} {text} -> {other:?} {reply}"),
        }
    }
    println!("WebSocket: {WS} generated messages, {ws_ok} answered, {ws_err} refused");
    assert!(ws_ok > 1000 && ws_err > 5000, "{ws_ok} / {ws_err}");
    drop(ws);
    app.stop().await;
}
