//! Throughput and acknowledgement latency of the session store's group-commit writer.
//!
//! `cargo run --release --example store_bench -- [--sessions N] [--rate HZ] [--seconds S]
//! [--batch B] [--sync normal|full] [--dir PATH]`
//!
//! Each session is a tokio task that appends `B` frames (with a ~100-byte reply JSON, as the
//! service would), awaits the acknowledgement, and repeats: as fast as it can (`--rate 0`,
//! the default: maximum throughput) or paced at `HZ` per session (`--rate 30`: the service's
//! real load, e.g. 1000 sessions × 30 Hz = 30,000 frames/s offered; a session that fell behind
//! catches up, as frames queued in its socket would). Latency is from the call to the resolved
//! `Ack`: queueing + group commit. The database is a fresh file (default: in the system temp
//! directory; `--dir target` puts it on the build disk).

use std::sync::Arc;
use std::time::{Duration, Instant};

use clap::Parser;
use microswim::store::{FrameOutput, FrameRecord, Store, StoreOptions, Synchronous};

#[derive(Parser)]
struct Args {
    /// Concurrent sessions.
    #[arg(long, default_value_t = 256)]
    sessions: usize,
    /// Appends per second per session (0: unpaced).
    #[arg(long, default_value_t = 0.0)]
    rate: f64,
    /// Duration of the measurement, s.
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    /// Frames per append call.
    #[arg(long, default_value_t = 1)]
    batch: u64,
    /// normal (survives kill -9) or full (also power loss).
    #[arg(long, default_value = "normal")]
    sync: String,
    /// Directory for the database file (default: a temporary directory).
    #[arg(long)]
    dir: Option<std::path::PathBuf>,
}

fn frame(seq: u64) -> FrameRecord {
    let t = seq as f64 / 30.0;
    FrameRecord {
        seq,
        t,
        force: 3.433e-9,
        torque: 9.44e-13,
        x: Some(3.645e-3 + 1e-4 * t.sin()),
        y: Some(1.645e-3 + 1e-4 * t.cos()),
        vx: None,
        vy: None,
        output: Some(FrameOutput {
            state: [3.6e-3, 1e-4, 1.6e-3, -1e-4, 0.4 * t, 0.4],
            nis: 1.7,
            health: "ok".into(),
            reply_json: Some(format!(
                r#"{{"seq":{seq},"health":"ok","command":{{"force":3.433e-9,"torque":9.44e-13,"amplitudes":[1.1e-6,0.0,2.3e-7]}}}}"#
            )),
        }),
    }
}

fn pct(sorted: &[Duration], p: f64) -> f64 {
    let i = ((sorted.len() as f64 * p).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[i].as_secs_f64() * 1e3
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a = Args::parse();
    let tmp = tempfile::tempdir_in(a.dir.clone().unwrap_or_else(std::env::temp_dir))?;
    let path = tmp.path().join("bench.sqlite");
    let opts = StoreOptions {
        synchronous: if a.sync == "full" {
            Synchronous::Full
        } else {
            Synchronous::Normal
        },
        ..StoreOptions::default()
    };
    let store = Arc::new(Store::open_with(&path, opts)?);
    for s in 0..a.sessions {
        store.create_session(&format!("s{s}"), "{}", 0).await?;
    }
    let start = Instant::now();
    let end = start + Duration::from_secs_f64(a.seconds);
    let n = a.sessions;
    let tasks: Vec<_> = (0..a.sessions)
        .map(|s| {
            let store = store.clone();
            let (batch, rate) = (a.batch, a.rate);
            tokio::spawn(async move {
                let id = format!("s{s}");
                let mut lat = Vec::new();
                // Staggered phases, as cameras started at random moments would be (all
                // sessions on one phase would measure a 1000-frame burst every period).
                let mut tick = (rate > 0.0).then(|| {
                    let period = Duration::from_secs_f64(1.0 / rate);
                    let phase = period.mul_f64(s as f64 / n as f64);
                    let mut i = tokio::time::interval_at((start + phase).into(), period);
                    i.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
                    i
                });
                let mut seq = 0;
                while Instant::now() < end {
                    if let Some(i) = tick.as_mut() {
                        i.tick().await;
                    }
                    let frames: Vec<_> = (seq..seq + batch).map(frame).collect();
                    let t0 = Instant::now();
                    store.append_frames(&id, frames).await?;
                    lat.push(t0.elapsed());
                    seq += batch;
                }
                Ok::<_, microswim::store::StoreError>((seq, lat))
            })
        })
        .collect();
    let (mut frames, mut lat) = (0u64, Vec::new());
    for t in tasks {
        let (n, l) = t.await??;
        frames += n;
        lat.extend(l);
    }
    let elapsed = start.elapsed().as_secs_f64();
    let st = store.stats();
    lat.sort_unstable();
    println!(
        "sessions {} rate {} Hz batch {} sync {}: {frames} frames in {elapsed:.2} s = {:.0} frames/s, \
         {} groups ({:.1} writes/group)",
        a.sessions,
        a.rate,
        a.batch,
        a.sync,
        frames as f64 / elapsed,
        st.groups,
        st.writes as f64 / st.groups.max(1) as f64
    );
    println!(
        "ack latency ms: p50 {:.3} p90 {:.3} p99 {:.3} p99.9 {:.3} max {:.3} (n = {})",
        pct(&lat, 0.5),
        pct(&lat, 0.9),
        pct(&lat, 0.99),
        pct(&lat, 0.999),
        pct(&lat, 1.0),
        lat.len()
    );
    let size = std::fs::metadata(&path)?.len()
        + std::fs::metadata(tmp.path().join("bench.sqlite-wal")).map_or(0, |m| m.len());
    println!(
        "database + WAL: {:.1} MB ({:.0} bytes/frame); WAL checkpoints: {} in the background, {} by the writer",
        size as f64 / 1e6,
        size as f64 / frames.max(1) as f64,
        st.background_checkpoints,
        st.catch_up_checkpoints
    );
    drop(store);
    Ok(())
}
