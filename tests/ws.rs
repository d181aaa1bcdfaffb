//! The WebSocket stream against the real server: seq echo, batches and resets, errors that
//! keep the connection, size limit (1009), slow readers, keepalive, close codes, shutdown.

mod common;

use std::time::Duration;

use common::{close_code, frame, recv, send, spawn, validate};
use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;

fn with_op(mut v: Value, op: &str, seq: u64) -> Value {
    v["op"] = json!(op);
    v["seq"] = json!(seq);
    v
}

#[tokio::test]
async fn frames_are_answered_with_their_seq() {
    let app = spawn(common::config()).await;
    let spec = common::spec();
    let id = app.create(json!({"estimator": {"kind": "sdc"}})).await;
    let mut ws = app.ws(&id).await;
    assert_eq!(app.session(&id).await["streaming"], true);
    for k in 0..5u64 {
        send(&mut ws, with_op(frame(k as f64 / 30.0), "frame", 100 + k)).await;
        let r = recv(&mut ws).await;
        validate(&spec, "WsServerMessage", &r).unwrap();
        assert_eq!(r["op"], "estimate", "{r}");
        assert_eq!(r["seq"], 100 + k);
        assert_eq!(r["frame"], k + 1);
        assert_eq!(r["t"], k as f64 / 30.0);
        assert!(r["estimate"]["x"].is_f64());
        assert!(r["command"]["amplitudes"].is_object());
        assert!(r["diagnostics"]["nis"].is_f64());
    }
    // Without seq the answer has seq null; the REST view agrees with the stream.
    send(&mut ws, json!({"op": "frame", "t": 0.2, "y": 3.645e-3})).await;
    let r = recv(&mut ws).await;
    assert!(r["seq"].is_null());
    let s = app.session(&id).await;
    assert_eq!(s["frames"], 6);
    let mut latest = r.clone();
    latest.as_object_mut().unwrap().remove("op");
    latest.as_object_mut().unwrap().remove("seq");
    assert_eq!(s["latest"], latest);
    ws.close(None).await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert_eq!(app.session(&id).await["streaming"], false);
    app.stop().await;
}

#[tokio::test]
async fn batches_resets_and_covariance() {
    let app = spawn(common::config()).await;
    let spec = common::spec();
    let id = app.create(json!({})).await;
    let (mut ws, _) = tokio_tungstenite::connect_async(
        app.ws_url(&format!("/v1/sessions/{id}/stream?covariance=true")),
    )
    .await
    .unwrap();
    let frames: Vec<Value> = (0..4).map(|k| frame(k as f64 * 0.05)).collect();
    send(&mut ws, json!({"op": "frames", "seq": 1, "frames": frames})).await;
    let r = recv(&mut ws).await;
    validate(&spec, "WsServerMessage", &r).unwrap();
    assert_eq!(r["op"], "estimates");
    assert_eq!(r["seq"], 1);
    assert_eq!(r["results"].as_array().unwrap().len(), 4);
    assert_eq!(
        r["results"][0]["estimate"]["covariance"]
            .as_array()
            .unwrap()
            .len(),
        6
    );
    // An atomic batch with a bad third frame: error naming it, nothing applied.
    let bad = json!({"op": "frames", "seq": 2, "frames": [frame(0.3), frame(0.35), frame(0.32)]});
    send(&mut ws, bad).await;
    let r = recv(&mut ws).await;
    validate(&spec, "WsServerMessage", &r).unwrap();
    assert_eq!(r["op"], "error");
    assert_eq!(r["seq"], 2);
    assert_eq!(r["error"]["index"], 2);
    assert_eq!(r["error"]["errors"][0]["field"], "frames[2].t");
    assert_eq!(app.session(&id).await["frames"], 4);
    send(
        &mut ws,
        json!({"op": "reset", "seq": 3, "initial": {"x": 1e-3, "y": 1e-3}}),
    )
    .await;
    let r = recv(&mut ws).await;
    validate(&spec, "WsServerMessage", &r).unwrap();
    assert_eq!(r, json!({"op": "reset", "seq": 3, "frames": 4}));
    send(&mut ws, with_op(frame(0.0), "frame", 4)).await;
    let r = recv(&mut ws).await;
    assert_eq!(r["op"], "estimate");
    assert_eq!(r["diagnostics"]["gain"], "update_only");
    app.stop().await;
}

#[tokio::test]
async fn bad_messages_are_errors_and_change_nothing() {
    let app = spawn(common::config()).await;
    let spec = common::spec();
    let id = app.create(json!({})).await;
    let mut ws = app.ws(&id).await;
    send(&mut ws, with_op(frame(0.0), "frame", 1)).await;
    recv(&mut ws).await;
    let before = common::state_of(&app.session(&id).await);
    let cases: Vec<(&str, Value, &str, &str)> = vec![
        ("{not json", Value::Null, "malformed-json", "body"),
        (
            r#"{"op": "frame", "seq": 7, "t": 1.0, "x": NaN}"#,
            Value::Null,
            "non-finite-number",
            "x",
        ),
        (
            r#"{"op": "frame", "seq": 8, "t": "later"}"#,
            json!(8),
            "invalid-field",
            "t",
        ),
        (
            r#"{"op": "launch", "seq": 9}"#,
            json!(9),
            "invalid-field",
            "op",
        ),
        (
            r#"{"op": "frame", "seq": 10}"#,
            json!(10),
            "invalid-field",
            "t",
        ),
        (
            r#"{"op": "frame", "seq": 11, "t": 0.0, "x": 1e-3}"#,
            json!(11),
            "time-not-increasing",
            "t",
        ),
        (
            r#"{"op": "frame", "seq": 12, "t": 99.0, "x": 1e-3}"#,
            json!(12),
            "gap-too-large",
            "t",
        ),
        (
            r#"{"op": "frame", "seq": 13, "t": 0.1, "frames": []}"#,
            json!(13),
            "invalid-field",
            "frames",
        ),
        (
            r#"{"op": "frame", "seq": 14, "t": 0.1, "extra": 1}"#,
            json!(14),
            "invalid-field",
            "extra",
        ),
    ];
    for (text, seq, kind, field) in cases {
        ws.send(Message::text(text)).await.unwrap();
        let r = recv(&mut ws).await;
        validate(&spec, "WsServerMessage", &r).unwrap();
        assert_eq!(r["op"], "error", "{text}: {r}");
        assert_eq!(r["seq"], seq, "{text}: {r}");
        assert_eq!(
            r["error"]["type"],
            format!("urn:microswim:problem:{kind}"),
            "{text}: {r}"
        );
        assert_eq!(r["error"]["errors"][0]["field"], field, "{text}: {r}");
        assert_eq!(common::state_of(&app.session(&id).await), before, "{text}");
    }
    // Still connected and working.
    send(&mut ws, with_op(frame(0.1), "frame", 20)).await;
    let r = recv(&mut ws).await;
    assert_eq!(
        (r["op"].as_str(), r["seq"].as_u64()),
        (Some("estimate"), Some(20))
    );
    app.stop().await;
}

#[tokio::test]
async fn oversized_messages_close_with_1009() {
    let mut cfg = common::config();
    cfg.max_ws_message_bytes = 1024;
    let app = spawn(cfg).await;
    let id = app.create(json!({})).await;
    let mut ws = app.ws(&id).await;
    send(&mut ws, with_op(frame(0.0), "frame", 1)).await;
    recv(&mut ws).await;
    let pad = "x".repeat(2048);
    ws.send(Message::text(format!(
        r#"{{"op": "frame", "seq": 2, "pad": "{pad}"}}"#
    )))
    .await
    .unwrap();
    assert_eq!(close_code(&mut ws).await, Some(1009));
    assert_eq!(app.session(&id).await["frames"], 1);
    // The slot is free again.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut ws = app.ws(&id).await;
    send(&mut ws, with_op(frame(0.1), "frame", 3)).await;
    assert_eq!(recv(&mut ws).await["frame"], 2);
    app.stop().await;
}

#[tokio::test]
async fn binary_messages_close_with_1003() {
    let app = spawn(common::config()).await;
    let id = app.create(json!({})).await;
    let mut ws = app.ws(&id).await;
    ws.send(Message::binary(vec![1u8, 2, 3])).await.unwrap();
    assert_eq!(close_code(&mut ws).await, Some(1003));
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_readers_are_told_what_was_dropped() {
    let mut cfg = common::config();
    cfg.ws_queue_depth = 2;
    let app = spawn(cfg).await;
    let id = app.create(json!({})).await;
    let (ws, _) = tokio_tungstenite::connect_async(
        app.ws_url(&format!("/v1/sessions/{id}/stream?covariance=true")),
    )
    .await
    .unwrap();
    let (mut tx, mut rx) = ws.split();
    // ~90 frames per message, each answered with ~1.5 kB per frame: the socket buffers fill
    // long before the client starts reading.
    let messages = 300u64;
    let per = 60;
    let writer = tokio::spawn(async move {
        for m in 0..messages {
            let frames: Vec<Value> = (0..per)
                .map(|k| frame((m * per + k) as f64 * 1e-3))
                .collect();
            let msg = json!({"op": "frames", "seq": m, "frames": frames});
            tx.send(Message::text(msg.to_string())).await.unwrap();
        }
        tx
    });
    let mut tx = writer.await.unwrap();
    // Read nothing until the server has fused every frame (~38 MB of replies against socket
    // buffers of a few MB): most replies must have been dropped by then.
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    while app.session(&id).await["frames"] != messages * per {
        assert!(std::time::Instant::now() < deadline, "server too slow");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let (mut answered, mut dropped, mut notices) = (0u64, 0u64, 0u64);
    let mut last_total = 0;
    while answered + dropped < messages {
        let m = tokio::time::timeout(Duration::from_secs(20), rx.next())
            .await
            .expect("stalled")
            .unwrap()
            .unwrap();
        let Message::Text(t) = m else { continue };
        let v: Value = serde_json::from_str(t.as_str()).unwrap();
        match v["op"].as_str().unwrap() {
            "estimates" => answered += 1,
            "dropped" => {
                notices += 1;
                dropped += v["count"].as_u64().unwrap();
                last_total = v["total"].as_u64().unwrap();
                assert!(v["first_seq"].as_u64().unwrap() <= v["last_seq"].as_u64().unwrap());
            }
            other => panic!("unexpected {other}: {v}"),
        }
    }
    assert!(notices > 0 && dropped > 0, "nothing was dropped");
    assert_eq!(answered + dropped, messages);
    assert_eq!(last_total, dropped);
    // Every frame was fused even though replies were dropped.
    assert_eq!(app.session(&id).await["frames"], messages * per);
    let m = app.metrics().await;
    assert!(
        m.contains(&format!("microswim_ws_messages_dropped_total {dropped}")),
        "{m}"
    );
    tx.close().await.unwrap();
    app.stop().await;
}

#[tokio::test]
async fn ping_pong_and_keepalive() {
    let mut cfg = common::config();
    cfg.ws_ping_interval_secs = 0.2;
    let app = spawn(cfg).await;
    let id = app.create(json!({})).await;
    let mut ws = app.ws(&id).await;
    ws.send(Message::Ping(b"hello".to_vec().into()))
        .await
        .unwrap();
    let mut saw_pong = false;
    let mut saw_ping = false;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(3);
    while !(saw_pong && saw_ping) && tokio::time::Instant::now() < deadline {
        match tokio::time::timeout(Duration::from_secs(1), ws.next()).await {
            Ok(Some(Ok(Message::Pong(p)))) => saw_pong |= &p[..] == b"hello",
            Ok(Some(Ok(Message::Ping(_)))) => saw_ping = true,
            Ok(Some(Ok(m))) => panic!("unexpected {m:?}"),
            _ => {}
        }
    }
    assert!(saw_pong, "no pong for our ping");
    assert!(saw_ping, "the server did not ping");
    // Reading (and thus answering pings) keeps the connection alive beyond 3 intervals.
    tokio::time::sleep(Duration::from_millis(50)).await;
    let t0 = tokio::time::Instant::now();
    while t0.elapsed() < Duration::from_millis(900) {
        let _ = tokio::time::timeout(Duration::from_millis(100), ws.next()).await;
    }
    send(&mut ws, with_op(frame(0.0), "frame", 1)).await;
    assert_eq!(recv(&mut ws).await["seq"], 1);
    // A client that stops reading stops answering pings: closed with 1008.
    tokio::time::sleep(Duration::from_millis(1200)).await;
    assert_eq!(close_code(&mut ws).await, Some(1008));
    app.stop().await;
}

#[tokio::test]
async fn one_stream_per_session_and_unknown_sessions() {
    let app = spawn(common::config()).await;
    let id = app.create(json!({})).await;
    let _first = app.ws(&id).await;
    let err = tokio_tungstenite::connect_async(app.ws_url(&format!("/v1/sessions/{id}/stream")))
        .await
        .unwrap_err();
    match err {
        tokio_tungstenite::tungstenite::Error::Http(res) => {
            assert_eq!(res.status(), 409);
            let body: Value = serde_json::from_slice(res.body().as_deref().unwrap()).unwrap();
            assert_eq!(body["type"], "urn:microswim:problem:stream-busy");
        }
        other => panic!("{other}"),
    }
    let err = tokio_tungstenite::connect_async(
        app.ws_url("/v1/sessions/00000000-0000-4000-8000-000000000000/stream"),
    )
    .await
    .unwrap_err();
    assert!(
        matches!(&err, tokio_tungstenite::tungstenite::Error::Http(r) if r.status() == 404),
        "{err}"
    );
    app.stop().await;
}

#[tokio::test]
async fn deleting_a_session_closes_its_stream() {
    let app = spawn(common::config()).await;
    let id = app.create(json!({})).await;
    let mut ws = app.ws(&id).await;
    let res = app
        .client
        .delete(app.url(&format!("/v1/sessions/{id}")))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 204);
    assert_eq!(close_code(&mut ws).await, Some(1000));
    app.stop().await;
}

#[tokio::test]
async fn shutdown_closes_streams_with_1001() {
    let app = spawn(common::config()).await;
    let mut sockets = Vec::new();
    for _ in 0..3 {
        let id = app.create(json!({})).await;
        let mut ws = app.ws(&id).await;
        send(&mut ws, with_op(frame(0.0), "frame", 1)).await;
        recv(&mut ws).await;
        sockets.push(ws);
    }
    let m = app.metrics().await;
    assert!(m.contains("microswim_ws_connections_active 3"), "{m}");
    let t0 = std::time::Instant::now();
    let state = app.state.clone();
    let stop = tokio::spawn(app.stop());
    for ws in &mut sockets {
        assert_eq!(close_code(ws).await, Some(1001));
    }
    stop.await.unwrap();
    assert!(t0.elapsed() < Duration::from_secs(3), "{:?}", t0.elapsed());
    assert_eq!(state.metrics.ws_connections.get(), 0);
    assert!(!state.is_ready());
}
