//! The `microswim` binary: `serve` exits cleanly on SIGTERM after closing streams with 1001;
//! `healthcheck` exits 0 iff the URL answers 200; bad configuration exits 2.

mod common;

use std::process::Command;
use std::time::{Duration, Instant};

use common::{close_code, create_at, recv, send, stream_at};
use serde_json::json;

const BIN: &str = env!("CARGO_BIN_EXE_microswim");

/// A fresh directory that lives until the test process ends.
fn workdir() -> std::path::PathBuf {
    tempfile::tempdir().unwrap().keep()
}

/// Starts `microswim serve` on a free port in a fresh directory.
fn serve(extra: &[&str]) -> (std::process::Child, String) {
    common::serve_binary(BIN, &workdir(), extra)
}

fn healthcheck(url: &str) -> i32 {
    Command::new(BIN)
        .args(["healthcheck", "--url", url, "--timeout-secs", "2"])
        .status()
        .unwrap()
        .code()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_closes_streams_with_1001_and_exits() {
    let (mut child, addr) = serve(&["--shutdown-grace-secs", "5"]);
    let id = create_at(&addr, &json!({})).await;
    let mut ws = stream_at(&addr, &id).await;
    send(
        &mut ws,
        json!({"op": "frame", "seq": 1, "t": 0.0, "x": 3.6e-3, "y": 3.6e-3}),
    )
    .await;
    assert_eq!(recv(&mut ws).await["seq"], 1);

    let t0 = Instant::now();
    let ok = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok);
    assert_eq!(close_code(&mut ws).await, Some(1001));
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "did not exit");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert!(status.success(), "{status:?}");
    assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn healthcheck_probes_the_service() {
    let (mut child, addr) = serve(&[]);
    let code = tokio::task::spawn_blocking({
        let addr = addr.clone();
        move || healthcheck(&format!("http://{addr}/healthz"))
    })
    .await
    .unwrap();
    assert_eq!(code, 0);
    let code = tokio::task::spawn_blocking({
        let addr = addr.clone();
        move || healthcheck(&format!("http://{addr}/nothing-here"))
    })
    .await
    .unwrap();
    assert_eq!(code, 1);
    child.kill().unwrap();
    child.wait().unwrap();
    // Nothing listens there any more.
    let code = tokio::task::spawn_blocking(move || healthcheck(&format!("http://{addr}/healthz")))
        .await
        .unwrap();
    assert_eq!(code, 1);
}

#[test]
fn bad_configuration_exits_2() {
    let out = Command::new(BIN)
        .args(["serve", "--listen", "127.0.0.1:0"])
        .env("MICROSWIM_MAX_SESSIONS", "many")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("MICROSWIM_MAX_SESSIONS"), "{err}");
}

/// The default store is `microswim.db` in the working directory; `--db-path ""` runs without one.
#[tokio::test]
async fn the_store_is_on_by_default_and_can_be_turned_off() {
    for (flags, expect_db) in [(&[][..], true), (&["--db-path", ""][..], false)] {
        let dir = workdir();
        let (mut child, addr) = common::serve_binary(BIN, &dir, flags);
        let res = reqwest::get(format!("http://{addr}/v1/recordings"))
            .await
            .unwrap();
        let status = res.status().as_u16();
        child.kill().unwrap();
        let _ = child.wait();
        assert_eq!(status, if expect_db { 200 } else { 409 }, "{flags:?}");
        assert_eq!(dir.join("microswim.db").exists(), expect_db, "{flags:?}");
    }
}

/// `serve --demo`: a virtual swimmer streams into the service within seconds of its start,
/// and `microswim demo` streams a whole run into a running service.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_demo_swimmer_streams_a_live_session() {
    let started = std::time::Instant::now();
    let (child, addr) = serve(&["--demo"]);
    // Killed however the test ends (a live child would hold the test's output open).
    struct Kill(std::process::Child);
    impl Drop for Kill {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let _child = Kill(child);
    let url = format!("http://{addr}");
    let client = reqwest::Client::new();
    let live = loop {
        let v: serde_json::Value = client
            .get(format!("{url}/v1/sessions"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        if v["sessions"][0]["frames"].as_u64().unwrap_or(0) >= 10 {
            break started.elapsed();
        }
        assert!(
            started.elapsed().as_secs() < 30,
            "no live demo session: {v}"
        );
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    };
    println!(
        "serve --demo: a live session with 10 frames {:.2} s after start",
        live.as_secs_f64()
    );
    // The dashboard is there to watch it.
    let page = client.get(&url).send().await.unwrap();
    assert_eq!(page.status(), 200);
    assert!(page.text().await.unwrap().contains("<canvas"));
    // The command against the same service: a whole run, fast.
    let out = Command::new(BIN)
        .args(["demo", "--url", &url, "--speed", "50", "--estimator", "ekf"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("frames streamed"), "{err}");
}

/// Vertex counts of the `<polyline>`s of an SVG document, after checking that it is one
/// well-formed-looking SVG document.
fn svg_polylines(path: &std::path::Path) -> Vec<usize> {
    let svg = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let name = path.display();
    assert!(
        svg.starts_with("<svg"),
        "{name}: {}",
        &svg[..svg.len().min(80)]
    );
    assert!(
        svg.contains(r#"xmlns="http://www.w3.org/2000/svg""#),
        "{name}"
    );
    assert!(svg.trim_end().ends_with("</svg>"), "{name}");
    assert_eq!(svg.matches("<svg").count(), 1, "{name}");
    assert_eq!(
        svg.matches("<text").count(),
        svg.matches("</text>").count(),
        "{name}"
    );
    assert_eq!(svg.matches('<').count(), svg.matches('>').count(), "{name}");
    svg.split("<polyline")
        .skip(1)
        .map(|p| {
            let pts = p.split("points=\"").nth(1).expect("points attribute");
            pts[..pts.find('"').unwrap()].split_whitespace().count()
        })
        .collect()
}

fn run_ok(args: &[&str]) {
    let out = Command::new(BIN).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `--plot DIR` writes SVG figures whose lines carry the data (not an empty frame).
#[test]
fn plot_writes_svg_figures() {
    let data = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/circle_default.ultrasound.csv"
    );
    let dir = workdir();
    let d = |s: &str| dir.join(s).display().to_string();

    run_ok(&["estimate", data, "--plot", &d("estimate")]);
    for (fig, min_points) in [("trajectory", 800), ("heading", 800), ("error", 800)] {
        let lines = svg_polylines(&dir.join("estimate").join(format!("{fig}.svg")));
        // truth or ultrasound plus ekf, sdc and ukf, each with a point per frame (903)
        let long = lines.iter().filter(|&&n| n >= min_points).count();
        assert!(long >= 4, "{fig}: {lines:?}");
    }
    let traj = std::fs::read_to_string(dir.join("estimate/trajectory.svg")).unwrap();
    for label in ["truth", "ultrasound", "ekf", "sdc", "ukf", "x [mm]"] {
        assert!(traj.contains(label), "{label}");
    }
    // 903 fixes, thinned evenly to at most MAX_MARKERS (600)
    assert!(traj.matches("<circle").count() >= 400, "ultrasound fixes");
    let heading = std::fs::read_to_string(dir.join("estimate/heading.svg")).unwrap();
    assert!(heading.matches("<polygon").count() >= 6, "±2σ bands");

    run_ok(&["closed-loop", "--duration", "4", "--plot", &d("loop")]);
    for fig in ["trajectory", "heading", "tracking_error", "amplitudes"] {
        let lines = svg_polylines(&dir.join("loop").join(format!("{fig}.svg")));
        assert!(lines.iter().any(|&n| n >= 120), "{fig}: {lines:?}");
    }

    run_ok(&[
        "optimize",
        data,
        "--max-evals",
        "40",
        "--grid",
        "0",
        "--plot",
        &d("opt"),
    ]);
    let lines = svg_polylines(&dir.join("opt/objective.svg"));
    assert!(lines.iter().any(|&n| n >= 20), "{lines:?}");
}
