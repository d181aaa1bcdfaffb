//! The binary stream (`Sec-WebSocket-Protocol: microswim.bin.v3`, docs/api.md "Binary
//! frames") against the JSON stream: the golden circle_default run streamed both ways into
//! twin sessions gets the same answers, bit for bit; refused frames get the JSON path's
//! problems naming the field and change nothing; what stays JSON text on a binary session.

mod common;

use std::time::Duration;

use common::{recv, send, shared_data, spawn};
use futures_util::SinkExt;
use microswim::api::dto::binary::{self, Reply};
use microswim::api::dto::frame::{AmplitudesDto, AppliedDto, FrameDto};
use microswim::api::dto::ws::WsEstimate;
use microswim::data::UltrasoundRun;
use microswim::eval;
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::http::HeaderValue;

/// Opens `path` offering `protocols`; returns the socket and the protocol the server chose.
async fn connect(
    app: &common::TestApp,
    path: &str,
    protocols: &str,
) -> (common::Ws, Option<String>) {
    let mut req = app.ws_url(path).into_client_request().unwrap();
    req.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        HeaderValue::from_str(protocols).unwrap(),
    );
    let (ws, res) = tokio_tungstenite::connect_async(req).await.unwrap();
    let chosen = res
        .headers()
        .get("sec-websocket-protocol")
        .map(|v| v.to_str().unwrap().to_string());
    (ws, chosen)
}

/// The binary stream of session `id` (`query`: e.g. `?covariance=true`).
async fn binary_stream(app: &common::TestApp, id: &str, query: &str) -> common::Ws {
    let (ws, chosen) = connect(
        app,
        &format!("/v1/sessions/{id}/stream{query}"),
        binary::SUBPROTOCOL,
    )
    .await;
    assert_eq!(chosen.as_deref(), Some(binary::SUBPROTOCOL));
    ws
}

/// A binary answer, as the JSON answer would give it (`op` first, as the server writes).
fn as_json(m: &Message) -> Value {
    match m {
        Message::Binary(b) => match binary::decode_reply(b).unwrap() {
            Reply::Estimate(seq, reply) => {
                let mut v = json!({"op": "estimate"});
                let body = serde_json::to_value(WsEstimate { seq, reply }).unwrap();
                v.as_object_mut()
                    .unwrap()
                    .extend(body.as_object().unwrap().clone());
                v
            }
            Reply::Overloaded(o) => {
                let mut v = json!({"op": "overloaded"});
                let body = serde_json::to_value(o).unwrap();
                v.as_object_mut()
                    .unwrap()
                    .extend(body.as_object().unwrap().clone());
                v
            }
        },
        other => panic!("expected a binary answer, got {other:?}"),
    }
}

/// A text message as JSON.
fn text(m: &Message) -> Value {
    match m {
        Message::Text(t) => serde_json::from_str(t.as_str()).unwrap(),
        other => panic!("expected a text message, got {other:?}"),
    }
}

/// Frame `k` of a recorded run as `common::run_frame_msg` sends it, as a [`FrameDto`].
fn run_frame(run: &UltrasoundRun, k: usize) -> FrameDto {
    let f = &run.frames[k];
    let u = &run.frames[k.saturating_sub(1)];
    FrameDto {
        t: f.t,
        x: f.x,
        y: f.y,
        vx: f.vx,
        vy: f.vy,
        applied: Some(AppliedDto {
            force: Some(u.force),
            torque: Some(u.torque),
            amplitudes: None,
        }),
    }
}

async fn send_binary(ws: &mut common::Ws, bytes: &[u8]) {
    ws.send(Message::binary(bytes.to_vec())).await.unwrap();
}

#[tokio::test]
async fn circle_default_streamed_binary_equals_the_json_stream_bit_for_bit() {
    let run = UltrasoundRun::parse(&shared_data("circle_default.ultrasound.csv")).unwrap();
    let (_, configs, init) = eval::default_setup(&run);
    let app = spawn(common::config()).await;
    for (cfg, query) in configs.iter().zip(["", "?covariance=true"]) {
        let lib = eval::run_config(&run, cfg, &init).unwrap();
        let body = common::run_session_body(&run, cfg, &init);
        let (json_id, bin_id) = (app.create(body.clone()).await, app.create(body).await);
        let (mut jws, _) = tokio_tungstenite::connect_async(
            app.ws_url(&format!("/v1/sessions/{json_id}/stream{query}")),
        )
        .await
        .unwrap();
        let mut bws = binary_stream(&app, &bin_id, query).await;
        let (mut bytes_json, mut bytes_bin) = (0, 0);
        for k in 0..run.frames.len() {
            send(&mut jws, common::run_frame_msg(&run, k)).await;
            let frame = binary::encode_frame(Some(k as u64), &run_frame(&run, k)).unwrap();
            send_binary(&mut bws, &frame).await;
            let j = common::next_message(&mut jws).await;
            let b = common::next_message(&mut bws).await;
            bytes_json += j.len();
            bytes_bin += b.len();
            let (j, b) = (text(&j), as_json(&b));
            assert_eq!(j["op"], "estimate", "frame {k}: {j}");
            // Every member, every number bit for bit (JSON numbers are shortest round-trip,
            // read back exactly).
            assert_eq!(b, j, "frame {k}");
            common::assert_bit_identical(&b, &lib.estimates[k], k);
        }
        let (js, bs) = (app.session(&json_id).await, app.session(&bin_id).await);
        assert_eq!(bs["frames"], run.frames.len());
        assert_eq!(bs["latest"], js["latest"]);
        eprintln!(
            "{} {query}: {} frames, binary answers equal the JSON answers bit for bit; \
             {:.0} bytes per JSON answer, {:.0} per binary answer",
            cfg.kind().as_str(),
            run.frames.len(),
            bytes_json as f64 / run.frames.len() as f64,
            bytes_bin as f64 / run.frames.len() as f64
        );
    }
    app.stop().await;
}

#[tokio::test]
async fn refused_binary_frames_get_the_json_paths_problem_naming_the_field() {
    let app = spawn(common::config()).await;
    let body = json!({"initial": {"x": 3.6e-3, "y": 3.6e-3}});
    let (json_id, bin_id) = (app.create(body.clone()).await, app.create(body).await);
    let mut jws = app.ws(&json_id).await;
    let mut bws = binary_stream(&app, &bin_id, "").await;
    let good = |t: f64| FrameDto {
        t,
        x: Some(3.6e-3 + t * 1e-5),
        y: Some(3.6e-3),
        vx: None,
        vy: None,
        applied: Some(AppliedDto {
            force: Some(1e-9),
            torque: Some(0.0),
            amplitudes: None,
        }),
    };
    let as_msg = |seq: u64, f: &FrameDto| {
        let mut v = serde_json::to_value(f).unwrap();
        v["op"] = json!("frame");
        v["seq"] = json!(seq);
        v
    };
    // Both sessions take frame 1.
    send(&mut jws, as_msg(1, &good(0.0))).await;
    send_binary(
        &mut bws,
        &binary::encode_frame(Some(1), &good(0.0)).unwrap(),
    )
    .await;
    assert_eq!(recv(&mut jws).await["op"], "estimate");
    assert_eq!(as_json(&common::next_message(&mut bws).await)["frame"], 1);

    // Refused by the value rules: the same problem over both encodings.
    let mut negative = good(0.1);
    negative.applied = Some(AppliedDto {
        force: None,
        torque: None,
        amplitudes: Some(AmplitudesDto {
            fwd: 1e-6,
            ccw: 0.0,
            cw: -1e-6,
        }),
    });
    let mut huge = good(0.1);
    huge.applied = Some(AppliedDto {
        force: Some(1.0),
        torque: Some(0.0),
        amplitudes: None,
    });
    let cases = [
        (2, negative, "applied.amplitudes.cw", "invalid-field"),
        (3, good(0.0), "t", "time-not-increasing"),
        (4, good(-1.0), "t", "time-not-increasing"),
        (5, huge, "applied.force", "implausible-value"),
        (6, good(1e4), "t", "gap-too-large"),
    ];
    for (seq, f, field, kind) in cases {
        send(&mut jws, as_msg(seq, &f)).await;
        send_binary(&mut bws, &binary::encode_frame(Some(seq), &f).unwrap()).await;
        let j = recv(&mut jws).await;
        let b = text(&common::next_message(&mut bws).await);
        assert_eq!(b["op"], "error", "{b}");
        assert_eq!(b, j, "seq {seq}");
        assert_eq!(b["seq"], seq);
        assert_eq!(b["error"]["errors"][0]["field"], field, "{b}");
        assert_eq!(
            b["error"]["type"],
            format!("urn:microswim:problem:{kind}"),
            "{b}"
        );
    }

    // NaN and infinities, which JSON cannot carry: refused by the JSON path's rule for a
    // non-finite number (JSON's nearest, 1e999, is refused as the same type, same field).
    for (field, at) in [("t", 16), ("x", 24), ("y", 32), ("applied.torque", 64)] {
        for bad in [f64::NAN, f64::INFINITY] {
            let mut m = binary::encode_frame(Some(7), &good(0.2)).unwrap();
            m[at..at + 8].copy_from_slice(&bad.to_le_bytes());
            send_binary(&mut bws, &m).await;
            let b = text(&common::next_message(&mut bws).await);
            assert_eq!(b["op"], "error");
            assert_eq!(b["seq"], 7);
            assert_eq!(
                b["error"]["type"], "urn:microswim:problem:non-finite-number",
                "{b}"
            );
            assert_eq!(b["error"]["errors"][0]["field"], field, "{b}");
        }
        // The same frame over JSON with the field written as 1e999.
        let mut v = as_msg(7, &good(0.2));
        let sentinel = 123456.5;
        match field.split_once('.') {
            Some((a, b)) => v[a][b] = json!(sentinel),
            None => v[field] = json!(sentinel),
        }
        let raw = v.to_string().replace("123456.5", "1e999");
        jws.send(Message::text(raw)).await.unwrap();
        let j = recv(&mut jws).await;
        assert_eq!(
            j["error"]["type"], "urn:microswim:problem:non-finite-number",
            "{j}"
        );
        assert_eq!(j["error"]["errors"][0]["field"], field, "{j}");
    }

    // Layout errors, binary only, naming the field.
    let frame = binary::encode_frame(Some(8), &good(0.2)).unwrap();
    let mut unflagged = frame;
    unflagged[1] &= !binary::frame_flag::Y;
    let mut kind = frame;
    kind[0] = 0x05;
    let mut long = frame.to_vec();
    long.extend([0; 8]);
    for (bytes, field, seq) in [
        (frame[..20].to_vec(), "t", Some(8)),
        (frame[..5].to_vec(), "reserved", None),
        (long, "body", Some(8)),
        (unflagged.to_vec(), "y", Some(8)),
        (kind.to_vec(), "type", None),
    ] {
        send_binary(&mut bws, &bytes).await;
        let b = text(&common::next_message(&mut bws).await);
        assert_eq!(b["op"], "error", "{b}");
        assert_eq!(b["seq"], json!(seq), "{b}");
        assert_eq!(
            b["error"]["type"], "urn:microswim:problem:invalid-field",
            "{b}"
        );
        assert_eq!(b["error"]["errors"][0]["field"], field, "{b}");
    }

    // Nothing refused changed either session: both take the next frame as frame 2.
    send(&mut jws, as_msg(9, &good(0.2))).await;
    send_binary(
        &mut bws,
        &binary::encode_frame(Some(9), &good(0.2)).unwrap(),
    )
    .await;
    let j = recv(&mut jws).await;
    let b = as_json(&common::next_message(&mut bws).await);
    assert_eq!(b, j);
    assert_eq!(b["frame"], 2);
    app.stop().await;
}

#[tokio::test]
async fn a_binary_session_keeps_json_for_everything_but_frames_and_their_answers() {
    let app = spawn(common::config()).await;
    let id = app
        .create(json!({"controller": {"reference": {"kind": "figure8"}, "watchdog_secs": 0.2}}))
        .await;
    // The server picks the binary protocol among others offered.
    let (mut ws, chosen) = connect(
        &app,
        &format!("/v1/sessions/{id}/stream"),
        &format!("microswim.json.v9, {}", binary::SUBPROTOCOL),
    )
    .await;
    assert_eq!(chosen.as_deref(), Some(binary::SUBPROTOCOL));
    let frame = |t: f64| FrameDto {
        t,
        x: Some(3.645e-3 + t * 1e-5),
        y: Some(1.645e-3),
        vx: None,
        vy: None,
        applied: None,
    };
    send_binary(
        &mut ws,
        &binary::encode_frame(Some(1), &frame(0.0)).unwrap(),
    )
    .await;
    let first = as_json(&common::next_message(&mut ws).await);
    assert_eq!(
        (first["seq"].as_u64(), first["frame"].as_u64()),
        (Some(1), Some(1))
    );
    assert_eq!(first["command"]["source"], "controller");
    // A JSON frame on a binary session is answered in JSON.
    send(
        &mut ws,
        json!({"op": "frame", "seq": 2, "t": 0.05, "x": 3.6456e-3}),
    )
    .await;
    let second = text(&common::next_message(&mut ws).await);
    assert_eq!(
        (second["op"].as_str(), second["frame"].as_u64()),
        (Some("estimate"), Some(2))
    );
    // A batch and a reset are JSON, with JSON answers.
    send(
        &mut ws,
        json!({"op": "frames", "seq": 3, "frames": [{"t": 0.1, "x": 3.6457e-3}, {"t": 0.15, "y": 1.6451e-3}]}),
    )
    .await;
    let batch = text(&common::next_message(&mut ws).await);
    assert_eq!(batch["op"], "estimates", "{batch}");
    assert_eq!(batch["results"].as_array().unwrap().len(), 2);
    // The watchdog's command is pushed as JSON text.
    let pushed = text(&common::next_message(&mut ws).await);
    assert_eq!(pushed["op"], "command", "{pushed}");
    assert_eq!(pushed["command"]["source"], "watchdog");
    send(&mut ws, json!({"op": "reset", "seq": 4})).await;
    let reset = text(&common::next_message(&mut ws).await);
    assert_eq!(
        (reset["op"].as_str(), reset["seq"].as_u64()),
        (Some("reset"), Some(4))
    );
    let frames = reset["frames"].as_u64().unwrap();
    // After the reset, binary frames again.
    send_binary(&mut ws, &binary::encode_frame(None, &frame(0.0)).unwrap()).await;
    let after = as_json(&common::next_message(&mut ws).await);
    assert_eq!(after["op"], "estimate");
    assert_eq!(after["seq"], Value::Null);
    assert_eq!(after["frame"], frames + 1);
    app.stop().await;
}

#[tokio::test]
async fn a_late_binary_frame_is_answered_with_a_binary_overloaded() {
    let cfg = microswim::config::ServiceConfig {
        overload_deadline_ms: 100.0,
        ..common::config()
    };
    let app = spawn(cfg).await;
    let id = app
        .create(json!({"controller": {"reference": {"kind": "figure8"}, "watchdog_secs": 30}}))
        .await;
    let mut ws = binary_stream(&app, &id, "").await;
    let frame = |t: f64| FrameDto {
        t,
        x: Some(3.645e-3 + t * 1e-3),
        y: Some(1.645e-3),
        vx: None,
        vy: None,
        applied: None,
    };
    // As in tests/overload.rs: frames read 60 ms apart whose times advance 1 ms each fall
    // behind the stream's clock; the first past 100 ms is shed.
    let mut last = Value::Null;
    let mut k = 0u64;
    let shed = loop {
        if k > 0 {
            tokio::time::sleep(Duration::from_millis(60)).await;
        }
        k += 1;
        let f = binary::encode_frame(Some(k), &frame((k - 1) as f64 * 1e-3)).unwrap();
        send_binary(&mut ws, &f).await;
        let m = common::next_message(&mut ws).await;
        let Message::Binary(b) = &m else {
            panic!("{m:?}")
        };
        assert_eq!(
            b.len(),
            match b[0] {
                binary::kind::ESTIMATE => binary::ESTIMATE_LEN,
                _ => binary::OVERLOADED_LEN,
            }
        );
        let r = as_json(&m);
        if r["op"] == "overloaded" {
            break r;
        }
        assert!(k < 20, "no frame was shed: {r}");
        last = r;
    };
    assert_eq!(shed["seq"], k);
    assert_eq!(shed["frames"], k - 1, "not stepped");
    assert_eq!(shed["deadline"], 0.1);
    assert!(shed["lateness"].as_f64().unwrap() > 0.1);
    assert_eq!(shed["command"], last["command"], "the command in force");
    validate_overloaded(&shed);
    app.stop().await;
}

/// The decoded `overloaded` is what the JSON schema describes.
fn validate_overloaded(v: &Value) {
    common::validate(&common::spec(), "WsServerMessage", v).unwrap();
}
