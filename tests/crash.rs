//! Crash test of the real binary: stream a recorded run over the WebSocket (pipelined, as an
//! imaging PC does), `kill -9` the server mid-stream, restart it on the same store, and check
//! that every acknowledged frame is in the exported record and that the session continues
//! exactly (bit for bit) where its record stops. On both stores: the SQLite file, and
//! PostgreSQL, where the restarted process stands for the replica that takes over.

mod common;
#[path = "common/postgres.rs"]
mod pg;

use std::process::Child;
use std::time::Duration;

use common::{
    assert_bit_identical, create_at, run_frame_msg, run_session_body, shared_data, stream_at,
};
use futures_util::{SinkExt, StreamExt};
use microswim::data::UltrasoundRun;
use microswim::eval;
use serde_json::Value;
use tokio_tungstenite::tungstenite::Message;

const BIN: &str = env!("CARGO_BIN_EXE_microswim");

/// `microswim serve` in `dir` on a free port, on the store `db_url` (PostgreSQL) or, with
/// `None`, its default store `microswim.db` in `dir`.
fn serve(dir: &std::path::Path, db_url: Option<&str>) -> (Child, String) {
    match db_url {
        Some(url) => common::serve_binary(BIN, dir, &["--db-url", url]),
        None => common::serve_binary(BIN, dir, &[]),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_acknowledged_frame_survives_kill_9() {
    kill_9_and_resume(None).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_acknowledged_frame_survives_kill_9_on_postgres() {
    if let Some(url) = pg::fresh_database("crash") {
        kill_9_and_resume(Some(&url)).await;
    }
}

async fn kill_9_and_resume(db_url: Option<&str>) {
    let run = UltrasoundRun::parse(&shared_data("circle_default.ultrasound.csv")).unwrap();
    let (_, configs, init) = eval::default_setup(&run);
    let cfg = &configs[0];
    let lib = eval::run_config(&run, cfg, &init).unwrap();
    let n = run.frames.len();
    let dir = tempfile::tempdir().unwrap();
    let http = reqwest::Client::new();

    let (mut child, addr) = serve(dir.path(), db_url);
    let id = create_at(&addr, &run_session_body(&run, cfg, &init)).await;
    let (mut tx, mut rx) = stream_at(&addr, &id).await.split();
    // The writer sends every frame without waiting for answers; the reader collects the
    // acknowledgements and the process is killed once a third of them has arrived.
    let frames: Vec<String> = (0..n).map(|k| run_frame_msg(&run, k).to_string()).collect();
    let writer = tokio::spawn(async move {
        for f in frames {
            if tx.send(Message::text(f)).await.is_err() {
                break;
            }
        }
    });
    let mut acked = Vec::new();
    while acked.len() < n / 3 {
        match tokio::time::timeout(Duration::from_secs(10), rx.next()).await {
            Ok(Some(Ok(Message::Text(t)))) => {
                let r: Value = serde_json::from_str(t.as_str()).unwrap();
                assert_eq!(r["op"], "estimate", "{r}");
                let k = r["seq"].as_u64().unwrap() as usize;
                assert_bit_identical(&r, &lib.estimates[k], k);
                acked.push(k);
            }
            Ok(Some(Ok(_))) => {}
            other => panic!("stream ended early: {other:?}"),
        }
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    writer.abort();
    assert_eq!(
        acked,
        (0..acked.len()).collect::<Vec<_>>(),
        "answers in order"
    );

    // Restart on the same store.
    let (mut child, addr) = serve(dir.path(), db_url);
    let s: Value = http
        .get(format!("http://{addr}/v1/sessions/{id}"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let stored = s["frames"].as_u64().unwrap() as usize;
    assert!(
        stored >= acked.len(),
        "{stored} frames restored, {} acknowledged",
        acked.len()
    );
    assert_bit_identical(&s["latest"], &lib.estimates[stored - 1], stored - 1);
    let nd = http
        .get(format!("http://{addr}/v1/recordings/{id}/export.ndjson"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let recorded: Vec<Value> = nd
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .filter(|v| v["type"] == "frame")
        .collect();
    assert_eq!(recorded.len(), stored);
    for &k in &acked {
        let f = &recorded[k];
        assert_eq!(f["seq"], k);
        assert_eq!(
            f["t"].as_f64().unwrap().to_bits(),
            run.frames[k].t.to_bits()
        );
        assert_eq!(f["x"].as_f64(), run.frames[k].x, "frame {k}");
        let est = f["output"]["state"][0].as_f64().unwrap();
        assert_eq!(
            est.to_bits(),
            lib.estimates[k].state[0].to_bits(),
            "frame {k}"
        );
    }
    eprintln!(
        "kill -9 after {} acknowledged frames ({stored} committed): all acknowledged frames in the record",
        acked.len()
    );

    // Continue from where the record stops: bit-identical to an uninterrupted run.
    let mut ws = stream_at(&addr, &id).await;
    for k in stored..n {
        ws.send(Message::text(run_frame_msg(&run, k).to_string()))
            .await
            .unwrap();
        let r = loop {
            match tokio::time::timeout(Duration::from_secs(10), ws.next()).await {
                Ok(Some(Ok(Message::Text(t)))) => {
                    break serde_json::from_str::<Value>(t.as_str()).unwrap();
                }
                Ok(Some(Ok(_))) => continue,
                other => panic!("no answer to frame {k}: {other:?}"),
            }
        };
        assert_eq!(r["op"], "estimate", "frame {k}: {r}");
        assert_bit_identical(&r, &lib.estimates[k], k);
    }
    eprintln!(
        "resumed at frame {stored}: frames {stored}..{n} bit-identical to the uninterrupted replay"
    );
    child.kill().unwrap();
    child.wait().unwrap();
}
