//! Throughput and acknowledgement latency of the session store's group-commit writer, against
//! plain SQLite group commit.
//!
//! `cargo run --release --example store_bench -- [--mode log|rows|postgres] [--sessions N]
//! [--rate HZ] [--seconds S] [--batch B] [--sync normal|full] [--dir PATH] [--db-url URL]`
//!
//! Each session is a tokio task that appends `B` frames (with a ~100-byte reply JSON, as the
//! service would), awaits the acknowledgement, and repeats: as fast as it can (`--rate 0`,
//! the default: maximum throughput) or paced at `HZ` per session (`--rate 30`: the service's
//! real load, e.g. 1000 sessions × 30 Hz = 30,000 frames/s offered; a session that fell behind
//! catches up, as frames queued in its socket would). Latency is from the call to the resolved
//! acknowledgement. The database is a fresh file (default: in the system temp directory;
//! `--dir target` puts it on the build disk).
//!
//! `--mode log` (default) measures [`Store`]: frames go to the frame log and into SQLite in
//! chunks later. `--mode rows` measures the plain alternative, [`RowStore`] below: one writer
//! thread commits everything queued as one transaction (group commit), each frame a row of a
//! `(sid, seq)`-keyed table, with the same WAL mode, `synchronous` setting, page cache and
//! off-commit checkpoints as the store; each append is acknowledged after its commit.
//! `--mode postgres --db-url postgres://…` measures the PostgreSQL backend ([`Store::Postgres`])
//! on that server (the server's own durability settings apply: `synchronous_commit`, `fsync`);
//! its sessions get ids of their own, so the database may be reused.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use clap::Parser;
use microswim::store::{FrameOutput, FrameRecord, Store, StoreLocation, StoreOptions, Synchronous};
use rusqlite::{Connection, params};
use tokio::sync::oneshot;

#[derive(Parser)]
struct Args {
    /// `log`: the store (frame log); `rows`: plain SQLite group commit, a row per frame;
    /// `postgres`: the PostgreSQL store at `--db-url`.
    #[arg(long, default_value = "log")]
    mode: String,
    /// The PostgreSQL database of `--mode postgres`.
    #[arg(long)]
    db_url: Option<String>,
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

/// Plain SQLite group commit, the same append interface as [`Store`]: one writer thread
/// takes every append queued (up to `max_group_frames` frames), checks its seqs, inserts each
/// frame as a row in one transaction and acknowledges the appends once it committed.
struct RowStore {
    tx: Option<mpsc::SyncSender<RowOp>>,
    thread: Option<std::thread::JoinHandle<()>>,
    stop: Arc<AtomicBool>,
    checkpointer: Option<std::thread::JoinHandle<()>>,
}

type RowAck = oneshot::Sender<Result<(), String>>;

enum RowOp {
    Create(String, RowAck),
    Append(String, Vec<FrameRecord>, RowAck),
}

/// The schema a row per frame needs (the store's `sessions`, and frames as columns).
const ROW_SCHEMA: &str = "
CREATE TABLE sessions (
    sid INTEGER PRIMARY KEY, id TEXT NOT NULL UNIQUE, config_json TEXT NOT NULL,
    created_at_ms INTEGER NOT NULL, closed_at_ms INTEGER
) STRICT;
CREATE TABLE frames (
    sid INTEGER NOT NULL REFERENCES sessions (sid), seq INTEGER NOT NULL,
    t REAL NOT NULL, force REAL NOT NULL, torque REAL NOT NULL,
    x REAL, y REAL, vx REAL, vy REAL, has_output INTEGER NOT NULL,
    est_x REAL, est_vx REAL, est_y REAL, est_vy REAL, est_phi REAL, est_omega REAL,
    nis REAL, health TEXT, reply_json TEXT,
    PRIMARY KEY (sid, seq)
) STRICT;";

impl RowStore {
    fn open(path: &Path, opts: &StoreOptions) -> Result<RowStore, Box<dyn std::error::Error>> {
        let sync = match opts.synchronous {
            Synchronous::Normal => "NORMAL",
            Synchronous::Full => "FULL",
        };
        let mut conn = Connection::open(path)?;
        conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get::<_, String>(0))?;
        // As the store's writer: a 64 MiB page cache, foreign keys, `synchronous`.
        conn.pragma_update(None, "cache_size", -65536)?;
        conn.pragma_update(None, "synchronous", sync)?;
        conn.pragma_update(None, "foreign_keys", true)?;
        conn.execute_batch(ROW_SCHEMA)?;
        // As the store's `checkpoint.rs`: no checkpoint inside a commit; a thread runs PASSIVE
        // checkpoints every 100 ms once 1000 pages wait, and the writer copies the rest itself
        // once the WAL reaches `wal_restart_pages`, so that the WAL restarts.
        let pages = Arc::new(AtomicI64::new(0));
        let hook = pages.clone();
        conn.wal_hook(Some(move |_: &mut rusqlite::hooks::Wal, n| {
            hook.store(i64::from(n), Ordering::Relaxed);
            Ok(())
        }))?;
        let stop = Arc::new(AtomicBool::new(false));
        let ckpt = Connection::open(path)?;
        ckpt.pragma_update(None, "synchronous", sync)?;
        let (halt, wal) = (stop.clone(), pages.clone());
        let start_pages = opts.wal_checkpoint_pages;
        let checkpointer = std::thread::spawn(move || {
            let mut copied = 0;
            while !halt.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(100));
                let n = wal.load(Ordering::Relaxed);
                if n < copied {
                    copied = 0; // the WAL restarted
                }
                if n - copied >= start_pages
                    && let Ok((_, c)) =
                        ckpt.wal_checkpoint_v2(None::<&str>, rusqlite::wal::CheckpointMode::PASSIVE)
                {
                    copied = i64::from(c);
                }
            }
        });
        let (tx, rx) = mpsc::sync_channel(opts.queue_capacity);
        let (max_frames, restart) = (opts.max_group_frames, opts.wal_restart_pages);
        let thread = std::thread::spawn(move || row_writer(conn, rx, max_frames, &pages, restart));
        Ok(RowStore {
            tx: Some(tx),
            thread: Some(thread),
            stop,
            checkpointer: Some(checkpointer),
        })
    }

    async fn call(&self, op: impl FnOnce(RowAck) -> RowOp) -> Result<(), String> {
        let (done, ack) = oneshot::channel();
        let tx = self.tx.as_ref().ok_or("closed")?;
        tx.send(op(done)).map_err(|_| "closed".to_string())?;
        ack.await.map_err(|_| "closed".to_string())?
    }

    async fn create_session(&self, id: &str) -> Result<(), String> {
        self.call(|done| RowOp::Create(id.to_string(), done)).await
    }

    async fn append_frames(&self, id: &str, frames: Vec<FrameRecord>) -> Result<(), String> {
        self.call(|done| RowOp::Append(id.to_string(), frames, done))
            .await
    }
}

impl Drop for RowStore {
    fn drop(&mut self) {
        drop(self.tx.take());
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.checkpointer.take() {
            let _ = t.join();
        }
    }
}

/// The writer thread of [`RowStore`].
fn row_writer(
    mut conn: Connection,
    rx: mpsc::Receiver<RowOp>,
    max_frames: usize,
    wal_pages: &AtomicI64,
    restart_pages: i64,
) {
    // Per session id: (row id, next seq).
    let mut open: HashMap<String, (i64, u64)> = HashMap::new();
    let mut next_sid = 1;
    while let Ok(first) = rx.recv() {
        let mut group = vec![first];
        let mut frames = 0;
        while frames < max_frames
            && let Ok(op) = rx.try_recv()
        {
            frames += match &op {
                RowOp::Append(_, f, _) => f.len(),
                RowOp::Create(..) => 1,
            };
            group.push(op);
        }
        let mut acks = Vec::with_capacity(group.len());
        let committed = (|| -> rusqlite::Result<()> {
            let tx = conn.transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)?;
            for op in group {
                match op {
                    RowOp::Create(id, done) => {
                        if open.contains_key(&id) {
                            acks.push((done, Err(format!("session `{id}` exists"))));
                            continue;
                        }
                        tx.prepare_cached(
                            "INSERT INTO sessions (sid, id, config_json, created_at_ms)
                             VALUES (?1, ?2, '{}', 0)",
                        )?
                        .execute(params![next_sid, id])?;
                        open.insert(id, (next_sid, 0));
                        next_sid += 1;
                        acks.push((done, Ok(())));
                    }
                    RowOp::Append(id, frames, done) => {
                        let Some(entry) = open.get_mut(&id) else {
                            acks.push((done, Err(format!("unknown session `{id}`"))));
                            continue;
                        };
                        let (sid, next) = *entry;
                        if let Some((want, f)) =
                            (next..).zip(&frames).find(|(k, f)| f.seq.get() != *k)
                        {
                            acks.push((done, Err(format!("expected seq {want}, got {}", f.seq))));
                            continue;
                        }
                        let mut st = tx.prepare_cached(
                            "INSERT INTO frames (sid, seq, t, force, torque, x, y, vx, vy,
                                 has_output, est_x, est_vx, est_y, est_vy, est_phi, est_omega,
                                 nis, health, reply_json)
                             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13,
                                 ?14, ?15, ?16, ?17, ?18, ?19)",
                        )?;
                        for f in &frames {
                            let o = f.output.as_ref();
                            let s = |i: usize| o.map(|o| o.state[i]);
                            st.execute(params![
                                sid,
                                f.seq,
                                f.t,
                                f.force,
                                f.torque,
                                f.x,
                                f.y,
                                f.vx,
                                f.vy,
                                o.is_some(),
                                s(0),
                                s(1),
                                s(2),
                                s(3),
                                s(4),
                                s(5),
                                o.map(|o| o.nis),
                                o.map(|o| o.health.as_str()),
                                o.and_then(|o| o.reply_json.as_deref()),
                            ])?;
                        }
                        entry.1 = next + frames.len() as u64;
                        acks.push((done, Ok(())));
                    }
                }
            }
            tx.commit()
        })();
        if let Err(e) = &committed {
            // Nothing of the group is stored; the seqs it advanced are unknown now.
            eprintln!("group commit failed: {e}");
            std::process::exit(1);
        }
        for (done, r) in acks {
            let _ = done.send(r);
        }
        if wal_pages.load(Ordering::Relaxed) >= restart_pages {
            let _ = conn.wal_checkpoint_v2(None::<&str>, rusqlite::wal::CheckpointMode::PASSIVE);
        }
    }
    let _ = conn.wal_checkpoint_v2(None::<&str>, rusqlite::wal::CheckpointMode::TRUNCATE);
}

/// The store measured: the frame log, or plain SQLite rows.
enum Backend {
    Log(Store),
    Rows(RowStore),
}

impl Backend {
    async fn create_session(&self, id: &str) -> Result<(), String> {
        match self {
            Backend::Log(s) => s
                .create_session(id, "{}", 0)
                .await
                .map_err(|e| e.to_string()),
            Backend::Rows(r) => r.create_session(id).await,
        }
    }

    async fn append_frames(&self, id: &str, frames: Vec<FrameRecord>) -> Result<(), String> {
        match self {
            Backend::Log(s) => s.append_frames(id, frames).await.map_err(|e| e.to_string()),
            Backend::Rows(r) => r.append_frames(id, frames).await,
        }
    }
}

/// CPU seconds (user + system) of this process so far, from `/proc/self/stat`.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the command name (in parentheses): utime and stime are the 12th and 13th.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<f64> = rest
        .split_whitespace()
        .skip(11)
        .take(2)
        .filter_map(|v| v.parse().ok())
        .collect();
    // Clock ticks are 100 a second on Linux.
    f.iter().sum::<f64>() / 100.0
}

/// Bytes of every file in `dir` (database, WAL, frame-log segments).
fn dir_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|d| {
            d.filter_map(Result::ok)
                .filter_map(|e| e.metadata().ok())
                .map(|m| m.len())
                .sum()
        })
        .unwrap_or(0)
}

fn frame(seq: u64) -> FrameRecord {
    let t = seq as f64 / 30.0;
    FrameRecord {
        seq: microswim::ids::Seq(seq),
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
    let store = Arc::new(match a.mode.as_str() {
        "log" => Backend::Log(Store::open_with(&path, opts)?),
        "rows" => Backend::Rows(RowStore::open(&path, &opts)?),
        "postgres" => {
            let url = a
                .db_url
                .as_deref()
                .ok_or("--mode postgres needs --db-url")?;
            Backend::Log(Store::open_at(
                &StoreLocation::Postgres(url.to_string()),
                opts,
                microswim::store::Ownership::anonymous(),
            )?)
        }
        m => return Err(format!("--mode {m}: expected log, rows or postgres").into()),
    });
    // A tag of this run: a PostgreSQL database keeps the sessions of earlier runs.
    let run = format!(
        "{}-{}",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)?
            .as_millis()
    );
    for s in 0..a.sessions {
        store.create_session(&format!("{run}-s{s}")).await?;
    }
    let cpu0 = cpu_seconds();
    let start = Instant::now();
    let end = start + Duration::from_secs_f64(a.seconds);
    let n = a.sessions;
    let tasks: Vec<_> = (0..a.sessions)
        .map(|s| {
            let store = store.clone();
            let (batch, rate) = (a.batch, a.rate);
            let id = format!("{run}-s{s}");
            tokio::spawn(async move {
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
                Ok::<_, String>((seq, lat))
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
    let cpu = cpu_seconds() - cpu0;
    lat.sort_unstable();
    let groups = match &*store {
        Backend::Log(s) => {
            let st = s.stats();
            format!(
                ", {} groups ({:.1} writes/group), WAL checkpoints: {} in the background, {} by the writer",
                st.groups,
                st.writes as f64 / st.groups.max(1) as f64,
                st.background_checkpoints,
                st.catch_up_checkpoints
            )
        }
        Backend::Rows(_) => String::new(),
    };
    println!(
        "mode {} sessions {} rate {} Hz batch {} sync {}: {frames} frames in {elapsed:.2} s = {:.0} frames/s{groups}",
        a.mode,
        a.sessions,
        a.rate,
        a.batch,
        a.sync,
        frames as f64 / elapsed,
    );
    println!(
        "cpu {cpu:.2} s over the run ({:.2} µs/frame)",
        cpu * 1e6 / frames.max(1) as f64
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
    if a.mode == "postgres" {
        return Ok(());
    }
    let running = dir_bytes(tmp.path());
    match Arc::try_unwrap(store) {
        Ok(Backend::Log(s)) => s.close()?,
        Ok(b) => drop(b),
        Err(_) => return Err("the store is still shared".into()),
    }
    let closed = std::fs::metadata(&path)?.len();
    println!(
        "bytes/frame: {:.0} on disk at the end of the run (database, WAL, frame log: {:.1} MB), {:.0} in the database after close",
        running as f64 / frames.max(1) as f64,
        running as f64 / 1e6,
        closed as f64 / frames.max(1) as f64
    );
    Ok(())
}
