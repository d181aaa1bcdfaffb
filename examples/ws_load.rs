//! Load generator: N concurrent WebSocket sessions against a running `microswim serve`.
//!
//! ```text
//! cargo build --release --bin microswim --example ws_load
//! target/release/microswim serve --listen 127.0.0.1:8080 --log-format json 2>/dev/null &
//! target/release/examples/ws_load --sessions 1000 --rate 30 --duration 30     # paced, 30 Hz each
//! target/release/examples/ws_load --sessions 64 --flood --window 8 --duration 20  # max throughput
//! target/release/examples/ws_load --sessions 300 --duration 15 --binary         # binary frames
//! ```
//!
//! Each session streams a synthetic circle (with a micrometre jitter and the circle run's
//! thrust/torque as `applied`) at `--rate` Hz with staggered phases, or, with `--flood`, keeps
//! `--window` frames in flight and sends the next as soon as a reply arrives. Latency is the
//! round trip from sending a frame to receiving the reply with its `seq`; frames the server
//! answers `overloaded` (read later than its `overload_deadline_ms`, not stepped) are counted
//! and timed apart from the estimates. Before the run it
//! measures the server's memory per idle session (`--idle-sessions` created and deleted) from
//! the server's own `process_resident_memory_bytes`. Loopback only; bounded in time (≤ 300 s)
//! and in sessions (≤ 4096).
//!
//! A thread of its own watches for pauses of the whole machine during the run (see
//! [`PauseWatch`]); besides the plain percentiles the run prints them for the frames that were
//! not in flight during a pause, and for those sent well after one (the server between pauses).
//! `--probe-pauses --duration 20` measures the idle machine's pauses alone.
//!
//! `--binary` streams binary frames instead of JSON (the subprotocol `microswim.bin.v3`,
//! docs/api.md "Binary frames"): the same frames, answered by binary `estimate`s. Both
//! encodings read only what they need of an answer (the JSON `op` and `seq`, the binary type
//! and `seq`), so runs with and without it, alternated, compare the server's cost per frame
//! of the two encodings.
//!
//! `--observers K` also opens K read-only watchers (`GET /v1/sessions/{id}/watch`) on every
//! session, on a client thread of their own, and prints what they received and missed: run
//! `--sessions 1 --observers 0` and `--observers 20` one after the other to see what the
//! observers cost the producer's round trip.

use std::time::{Duration, Instant};

use clap::Parser;
use futures_util::{SinkExt, StreamExt};
use microswim::api::dto::binary;
use microswim::api::dto::frame::{AppliedDto, FrameDto};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

#[derive(Debug, Parser)]
#[command(about = "WebSocket load generator for microswim (loopback only)")]
struct Args {
    /// Server base URL (must be loopback).
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    url: String,
    /// Concurrent streaming sessions (≤ 4096).
    #[arg(long, default_value_t = 1000)]
    sessions: usize,
    /// Frames per second per session (paced mode).
    #[arg(long, default_value_t = 30.0)]
    rate: f64,
    /// Measured duration, s (≤ 300).
    #[arg(long, default_value_t = 20.0)]
    duration: f64,
    /// Warm-up before measuring, s.
    #[arg(long, default_value_t = 3.0)]
    warmup: f64,
    /// Estimator of the sessions: a kind (ekf, sdc, ukf), or a whole `estimator` object as JSON
    /// (e.g. '{"kind":"ekf","calibration":{"refinement":{"enabled":false}}}').
    #[arg(long, default_value = "ekf")]
    estimator: String,
    /// Send as fast as replies come back, with `--window` frames in flight per session.
    #[arg(long)]
    flood: bool,
    /// Frames in flight per session in flood mode.
    #[arg(long, default_value_t = 8)]
    window: usize,
    /// Idle sessions created (and deleted) to measure memory per idle session (0: skip).
    #[arg(long, default_value_t = 2000)]
    idle_sessions: usize,
    /// Client threads (each a single-threaded runtime owning every N-th connection).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Run every connection on one multi-threaded runtime with `--threads` workers instead.
    #[arg(long)]
    multi_thread: bool,
    /// Only watch for machine pauses for `--duration` seconds, with no load and no server
    /// (the baseline a run's pause count is compared with), then exit.
    #[arg(long)]
    probe_pauses: bool,
    /// Read-only watchers per session (`/watch`), on a client thread of their own (≤ 64).
    #[arg(long, default_value_t = 0)]
    observers: usize,
    /// Send binary frames and read binary answers (subprotocol `microswim.bin.v3`) instead
    /// of JSON text.
    #[arg(long)]
    binary: bool,
}

const RING: usize = 4096;

/// How long after a machine pause a frame counts as "away from pauses", µs.
const SETTLE_US: u32 = 100_000;

/// What one connection measured.
#[derive(Default)]
struct ConnStats {
    latencies_us: Vec<u32>,
    /// When each measured frame was sent, µs after the start (same order as `latencies_us`).
    sent_us: Vec<u32>,
    /// How late each measured frame left against its 30 Hz schedule (paced mode), µs.
    send_lag_us: Vec<u32>,
    replies: u64,
    errors: u64,
    dropped: u64,
    /// Frames answered `overloaded` (not stepped: read too late by the server).
    overloaded: u64,
    /// Round trips of the measured `overloaded` answers, µs.
    overloaded_us: Vec<u32>,
}

fn main() {
    let args = Args::parse();
    assert!(
        args.url.starts_with("http://127.") || args.url.starts_with("http://localhost"),
        "loopback targets only"
    );
    assert!(
        args.sessions >= 1 && args.sessions <= 4096,
        "--sessions in 1..=4096"
    );
    assert!(
        args.duration > 0.0 && args.duration <= 300.0,
        "--duration in (0, 300]"
    );
    assert!(
        args.rate > 0.0 && args.rate <= 1000.0,
        "--rate in (0, 1000]"
    );
    if args.probe_pauses {
        let watch = PauseWatch::start(Instant::now());
        std::thread::sleep(Duration::from_secs_f64(args.duration));
        let p = watch.finish();
        println!("idle {}", p.summary());
        return;
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(args.threads.max(1))
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(run(args));
}

/// One unlabelled sample of the server's `/metrics` (NaN if absent).
async fn metric(client: &reqwest::Client, base: &str, name: &str) -> f64 {
    let text = client
        .get(format!("{base}/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' '))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(f64::NAN)
}

async fn rss(client: &reqwest::Client, base: &str) -> f64 {
    metric(client, base, "process_resident_memory_bytes").await
}

/// The one process named `microswim` on this machine (the server under test), if there is
/// exactly one: its CPU time is then read from `/proc` in 10 ms ticks instead of the whole
/// seconds of `process_cpu_seconds_total`.
fn server_pid() -> Option<u32> {
    let mut found = std::fs::read_dir("/proc").ok()?.filter_map(|e| {
        let pid: u32 = e.ok()?.file_name().to_str()?.parse().ok()?;
        let comm = std::fs::read_to_string(format!("/proc/{pid}/comm")).ok()?;
        (comm.trim() == "microswim").then_some(pid)
    });
    let pid = found.next()?;
    found.next().is_none().then_some(pid)
}

/// This process's CPU time so far, s (`/proc/self/stat` utime + stime, in USER_HZ = 100).
fn own_cpu() -> f64 {
    proc_cpu("self")
}

fn proc_cpu(pid: &str) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| {
            // Fields after the parenthesised command name; utime and stime are the 12th and
            // 13th of them.
            let rest = s.rsplit_once(')')?.1;
            let f: Vec<&str> = rest.split_whitespace().collect();
            Some((f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?) / 100.0)
        })
        .unwrap_or(f64::NAN)
}

async fn create_sessions(
    client: &reqwest::Client,
    base: &str,
    n: usize,
    kind: &str,
) -> Vec<String> {
    let body = if kind.trim_start().starts_with('{') {
        format!(r#"{{"estimator": {kind}}}"#)
    } else {
        format!(r#"{{"estimator": {{"kind": "{kind}"}}}}"#)
    };
    let mut ids = Vec::with_capacity(n);
    for chunk in (0..n).collect::<Vec<_>>().chunks(64) {
        let futs = chunk.iter().map(|_| {
            let req = client
                .post(format!("{base}/v1/sessions"))
                .header("content-type", "application/json")
                .body(body.clone());
            async move {
                let res = req.send().await.unwrap();
                assert_eq!(
                    res.status(),
                    201,
                    "create failed: {}",
                    res.text().await.unwrap()
                );
                let v: serde_json::Value = res.json().await.unwrap();
                v["id"].as_str().unwrap().to_string()
            }
        });
        ids.extend(futures_util::future::join_all(futs).await);
    }
    ids
}

async fn delete_sessions(client: &reqwest::Client, base: &str, ids: &[String]) {
    for chunk in ids.chunks(64) {
        let futs = chunk
            .iter()
            .map(|id| client.delete(format!("{base}/v1/sessions/{id}")).send());
        for r in futures_util::future::join_all(futs).await {
            r.unwrap();
        }
    }
}

async fn run(args: Args) {
    let base = args.url.trim_end_matches('/').to_string();
    let client = reqwest::Client::new();
    println!(
        "ws_load: {} sessions, {}, {} s (+{} s warm-up), estimator {}, {} frames",
        args.sessions,
        if args.flood {
            format!("flood with {} in flight", args.window)
        } else {
            format!("{} Hz each", args.rate)
        },
        args.duration,
        args.warmup,
        args.estimator,
        if args.binary {
            "binary (microswim.bin.v3)"
        } else {
            "JSON"
        }
    );

    // Memory per idle session.
    if args.idle_sessions > 0 {
        let before = rss(&client, &base).await;
        let ids = create_sessions(&client, &base, args.idle_sessions, &args.estimator).await;
        tokio::time::sleep(Duration::from_millis(300)).await;
        let after = rss(&client, &base).await;
        println!(
            "idle sessions: {} created, server RSS {:.1} → {:.1} MiB: {:.0} bytes per idle session",
            ids.len(),
            before / 1048576.0,
            after / 1048576.0,
            (after - before) / ids.len() as f64
        );
        delete_sessions(&client, &base, &ids).await;
    }

    let rss_start = rss(&client, &base).await;
    let ids = create_sessions(&client, &base, args.sessions, &args.estimator).await;
    let ws_base = base.replacen("http://", "ws://", 1);
    let n = ids.len();
    let cfg = StreamCfg {
        n,
        warm: Duration::from_secs_f64(args.warmup),
        stop: Duration::from_secs_f64(args.warmup + args.duration),
        rate: args.rate,
        flood: args.flood.then_some(args.window.max(1)),
        binary: args.binary,
    };
    // Each client thread runs its own single-threaded runtime and owns every `threads`-th
    // connection: no work stealing and no cross-thread wake-ups per frame. `--multi-thread`
    // runs every connection on one multi-threaded runtime instead (the former generator).
    let shards = if args.multi_thread {
        1
    } else {
        args.threads.clamp(1, n)
    };
    let (ready_tx, mut ready_rx) = tokio::sync::mpsc::unbounded_channel();
    let mut starts = Vec::with_capacity(shards);
    let mut threads = Vec::with_capacity(shards);
    for shard in 0..shards {
        let urls: Vec<(usize, String)> = ids
            .iter()
            .enumerate()
            .filter(|(i, _)| i % shards == shard)
            .map(|(i, id)| (i, format!("{ws_base}/v1/sessions/{id}/stream")))
            .collect();
        let (start_tx, start_rx) = std::sync::mpsc::channel::<Instant>();
        starts.push(start_tx);
        let ready = ready_tx.clone();
        let workers = args.multi_thread.then_some(args.threads.max(1));
        threads.push(std::thread::spawn(move || {
            stream_shard(urls, workers, ready, start_rx, cfg)
        }));
    }
    drop(ready_tx);
    let mut connected = 0;
    while let Some(k) = ready_rx.recv().await {
        connected += k;
    }
    assert!(args.observers <= 64, "--observers in 0..=64");
    let watch_urls: Vec<String> = ids
        .iter()
        .flat_map(|id| {
            std::iter::repeat_n(format!("{ws_base}/v1/sessions/{id}/watch"), args.observers)
        })
        .collect();
    let observers = (!watch_urls.is_empty()).then(|| Observers::start(watch_urls, cfg.stop));
    let rss_connected = rss(&client, &base).await;
    println!(
        "{} sessions streaming on {} client thread(s){}; server RSS {:.1} MiB ({:.1} KiB per session with an open stream)",
        connected,
        if args.multi_thread {
            args.threads
        } else {
            shards
        },
        if args.multi_thread {
            " (one multi-threaded runtime)"
        } else {
            " (one single-threaded runtime each)"
        },
        rss_connected / 1048576.0,
        (rss_connected - rss_start) / 1024.0 / connected as f64
    );
    let pid = server_pid();
    let cpu_of_server = async |client: &reqwest::Client| match pid {
        Some(p) => proc_cpu(&p.to_string()),
        None => metric(client, &base, "process_cpu_seconds_total").await,
    };
    let (server_cpu0, own_cpu0) = (cpu_of_server(&client).await, own_cpu());
    let t0 = Instant::now();
    let pause_watch = PauseWatch::start(t0);
    for s in &starts {
        s.send(t0).unwrap();
    }
    let mut all = ConnStats::default();
    for t in threads {
        let s = tokio::task::spawn_blocking(move || t.join().unwrap())
            .await
            .unwrap();
        all.merge(s);
    }
    let pauses = pause_watch.finish();
    if let Some(o) = observers {
        let (watchers, messages, missed) = tokio::task::spawn_blocking(move || o.finish())
            .await
            .unwrap();
        println!(
            "observers: {watchers} watching ({} per session), {messages} messages received, {missed} reported missed",
            args.observers
        );
    }
    let (server_cpu1, own_cpu1) = (cpu_of_server(&client).await, own_cpu());
    let rss_end = rss(&client, &base).await;
    let measured = all.latencies_us.len();
    println!(
        "throughput: {:.0} measurements/s over {} s ({} replies measured, {} total, {} errors, {} dropped)",
        measured as f64 / args.duration,
        args.duration,
        measured,
        all.replies,
        all.errors,
        all.dropped
    );
    // Frames whose round trip overlaps a pause of the whole machine (see `PauseWatch`); the
    // backlog a pause leaves behind stays in (frames sent after it are kept).
    let mut clean: Vec<u32> = all
        .latencies_us
        .iter()
        .zip(&all.sent_us)
        .filter(|&(&rtt, &sent)| !pauses.overlaps(sent, sent.saturating_add(rtt)))
        .map(|(&rtt, _)| rtt)
        .collect();
    let excluded = measured - clean.len();
    // And away from them: sent at least `SETTLE` after the last pause ended (its backlog
    // drained), answered before the next began. Shows what the server does between pauses.
    let mut settled: Vec<u32> = all
        .latencies_us
        .iter()
        .zip(&all.sent_us)
        .filter(|&(&rtt, &sent)| pauses.settled(sent, sent.saturating_add(rtt), SETTLE_US))
        .map(|(&rtt, _)| rtt)
        .collect();
    let shed = all.overloaded_us.len();
    println!(
        "overloaded: {:.0} answers/s over {} s ({} measured, {} total; {:.1} % of the measured answers), round trip {}",
        shed as f64 / args.duration,
        args.duration,
        shed,
        all.overloaded,
        100.0 * shed as f64 / (shed + measured).max(1) as f64,
        Percentiles::of(&mut all.overloaded_us)
    );
    println!(
        "round trip (stepped frames): {}",
        Percentiles::of(&mut all.latencies_us)
    );
    println!("{}", pauses.summary());
    println!(
        "round trip of frames not in flight during a pause ({} of {} excluded, {:.2} %): {}",
        excluded,
        measured,
        100.0 * excluded as f64 / measured.max(1) as f64,
        Percentiles::of(&mut clean)
    );
    println!(
        "round trip away from pauses (sent ≥ {} ms after one ended, answered before the next; {:.1} % of frames): {}",
        SETTLE_US / 1000,
        100.0 * settled.len() as f64 / measured.max(1) as f64,
        Percentiles::of(&mut settled)
    );
    if !args.flood {
        all.send_lag_us.sort_unstable();
        let lag = |p: f64| {
            let n = all.send_lag_us.len();
            if n == 0 {
                return f64::NAN;
            }
            let k = ((p / 100.0) * (n - 1) as f64).round() as usize;
            f64::from(all.send_lag_us[k]) / 1000.0
        };
        // The round trip is timed from the actual send; this is how far sends slipped
        // behind the camera clock (timer granularity 1 ms, generator scheduling).
        println!(
            "send lag behind schedule: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
            lag(50.0),
            lag(99.0),
            lag(100.0)
        );
    }
    // Over the whole stream (warm-up and drain included), per reply received.
    let per = |cpu: f64| 1e6 * cpu / all.replies.max(1) as f64;
    println!(
        "CPU while streaming ({} replies): server {:.2} s = {:.1} µs per frame ({}), generator {:.2} s = {:.1} µs per frame",
        all.replies,
        server_cpu1 - server_cpu0,
        per(server_cpu1 - server_cpu0),
        match pid {
            Some(p) => format!("/proc/{p}"),
            None => "process_cpu_seconds_total, whole seconds".to_string(),
        },
        own_cpu1 - own_cpu0,
        per(own_cpu1 - own_cpu0)
    );
    println!(
        "server RSS: {:.1} MiB at start, {:.1} MiB connected, {:.1} MiB at the end",
        rss_start / 1048576.0,
        rss_connected / 1048576.0,
        rss_end / 1048576.0
    );
    delete_sessions(&client, &base, &ids).await;
}

/// Read-only watchers on a thread of their own: each reads its watch stream until `stop`
/// after the start, counting messages and the `missed` notices' counts.
struct Observers {
    thread: std::thread::JoinHandle<(usize, u64, u64)>,
}

impl Observers {
    /// Returns once every watcher is connected.
    fn start(urls: Vec<String>, stop: Duration) -> Self {
        let (connected_tx, connected_rx) = std::sync::mpsc::channel();
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap();
            rt.block_on(async move {
                let t0 = Instant::now();
                let mut sockets = Vec::with_capacity(urls.len());
                for url in urls {
                    let (ws, _) = tokio_tungstenite::connect_async(url.as_str())
                        .await
                        .expect("watch connect");
                    sockets.push(ws);
                }
                let _ = connected_tx.send(());
                let mut tasks = Vec::with_capacity(sockets.len());
                for ws in sockets {
                    tasks.push(tokio::spawn(async move {
                        let (mut messages, mut missed) = (0u64, 0u64);
                        let (_tx, mut rx) = ws.split();
                        // The producers start after every watcher connected: a second of margin.
                        let deadline =
                            tokio::time::sleep_until((t0 + stop + Duration::from_secs(1)).into());
                        tokio::pin!(deadline);
                        loop {
                            tokio::select! {
                                m = rx.next() => match m {
                                    Some(Ok(Message::Text(t))) => {
                                        messages += 1;
                                        if t.contains("\"op\":\"missed\"") {
                                            let v: serde_json::Value =
                                                serde_json::from_str(&t).unwrap_or_default();
                                            missed += v["count"].as_u64().unwrap_or(0);
                                        }
                                    }
                                    Some(Ok(_)) => {}
                                    _ => break,
                                },
                                () = &mut deadline => break,
                            }
                        }
                        (messages, missed)
                    }));
                }
                let n = tasks.len();
                let (mut messages, mut missed) = (0, 0);
                for t in tasks {
                    let (a, b) = t.await.unwrap();
                    messages += a;
                    missed += b;
                }
                (n, messages, missed)
            })
        });
        let _ = connected_rx.recv();
        Observers { thread }
    }

    fn finish(self) -> (usize, u64, u64) {
        self.thread.join().expect("observer thread")
    }
}

/// p50 / p90 / p99 / max of latencies in µs, printed in ms.
struct Percentiles([f64; 4]);

impl Percentiles {
    fn of(v: &mut [u32]) -> Self {
        v.sort_unstable();
        let at = |p: f64| match v.len() {
            0 => f64::NAN,
            n => f64::from(v[((p / 100.0) * (n - 1) as f64).round() as usize]) / 1000.0,
        };
        Percentiles([at(50.0), at(90.0), at(99.0), at(100.0)])
    }
}

impl std::fmt::Display for Percentiles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let [p50, p90, p99, max] = self.0;
        write!(
            f,
            "p50 {p50:.2} ms, p90 {p90:.2} ms, p99 {p99:.2} ms, max {max:.2} ms"
        )
    }
}

/// Watches for pauses of the whole machine: a thread that sleeps 1 ms at a time and records
/// every sleep that took longer than [`PauseWatch::THRESHOLD`]. On this workplace's VM both
/// vCPUs stop together several times a second for 5–100 ms with nothing else running (two such
/// loops pinned to different CPUs see the same gaps at the same instants); a frame in flight
/// then waits out the pause whatever the server does. Under load a gap can also be this
/// thread waiting for a CPU; the run prints how many it saw so the two can be told apart
/// (compare with an idle run of the same length).
struct PauseWatch {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: std::thread::JoinHandle<Pauses>,
}

/// Pause intervals in µs since the start, sorted and disjoint; and the watched span.
struct Pauses {
    spans: Vec<(u32, u32)>,
    watched_us: u64,
}

impl PauseWatch {
    const THRESHOLD: Duration = Duration::from_millis(3);

    fn start(t0: Instant) -> Self {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = stop.clone();
        let us = move |at: Instant| at.duration_since(t0).as_micros().min(u32::MAX as u128) as u32;
        let thread = std::thread::spawn(move || {
            let mut spans = Vec::new();
            while !flag.load(std::sync::atomic::Ordering::Relaxed) {
                let before = Instant::now();
                std::thread::sleep(Duration::from_millis(1));
                let after = Instant::now();
                if after - before > Self::THRESHOLD {
                    spans.push((us(before), us(after)));
                }
            }
            Pauses {
                spans,
                watched_us: t0.elapsed().as_micros() as u64,
            }
        });
        PauseWatch { stop, thread }
    }

    fn finish(self) -> Pauses {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.thread.join().expect("pause watch thread")
    }
}

impl Pauses {
    /// Whether any pause overlaps the interval `[from, to]` (µs).
    fn overlaps(&self, from: u32, to: u32) -> bool {
        let i = self.spans.partition_point(|&(_, end)| end < from);
        self.spans.get(i).is_some_and(|&(start, _)| start <= to)
    }

    /// Whether `[from, to]` starts at least `settle` µs after the end of the last pause before
    /// it (or of the watch's start) and ends before the next pause begins.
    fn settled(&self, from: u32, to: u32, settle: u32) -> bool {
        let i = self.spans.partition_point(|&(_, end)| end < from);
        let after_last = i
            .checked_sub(1)
            .map_or(from >= settle, |k| from - self.spans[k].1 >= settle);
        let before_next = self.spans.get(i).is_none_or(|&(start, _)| start > to);
        after_last && before_next
    }

    fn watched_secs(&self) -> f64 {
        self.watched_us as f64 / 1e6
    }

    fn summary(&self) -> String {
        format!(
            "machine pauses (a 1 ms sleep on an otherwise idle thread took > {} ms): {} in {:.0} s, {:.0} ms in all ({:.1} % of the time), longest {:.1} ms",
            PauseWatch::THRESHOLD.as_millis(),
            self.spans.len(),
            self.watched_secs(),
            self.total_ms(),
            100.0 * self.total_ms() / 1000.0 / self.watched_secs().max(1e-9),
            self.longest_ms()
        )
    }

    fn total_ms(&self) -> f64 {
        self.spans
            .iter()
            .map(|&(a, b)| f64::from(b - a) / 1000.0)
            .sum()
    }

    fn longest_ms(&self) -> f64 {
        self.spans
            .iter()
            .map(|&(a, b)| f64::from(b - a) / 1000.0)
            .fold(0.0, f64::max)
    }
}

impl ConnStats {
    fn merge(&mut self, s: ConnStats) {
        self.latencies_us.extend(s.latencies_us);
        self.sent_us.extend(s.sent_us);
        self.send_lag_us.extend(s.send_lag_us);
        self.replies += s.replies;
        self.errors += s.errors;
        self.dropped += s.dropped;
        self.overloaded += s.overloaded;
        self.overloaded_us.extend(s.overloaded_us);
    }
}

/// What every connection of a run shares.
#[derive(Debug, Clone, Copy)]
struct StreamCfg {
    n: usize,
    warm: Duration,
    stop: Duration,
    rate: f64,
    flood: Option<usize>,
    /// Binary frames (`microswim.bin.v3`) instead of JSON.
    binary: bool,
}

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// One client thread: connects its share of the sessions on its own runtime, reports them
/// connected, waits for the common start time, streams, and returns what it measured.
fn stream_shard(
    urls: Vec<(usize, String)>,
    workers: Option<usize>,
    ready: tokio::sync::mpsc::UnboundedSender<usize>,
    start: std::sync::mpsc::Receiver<Instant>,
    cfg: StreamCfg,
) -> ConnStats {
    let rt = match workers {
        Some(w) => tokio::runtime::Builder::new_multi_thread()
            .worker_threads(w)
            .enable_all()
            .build(),
        None => tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build(),
    }
    .unwrap();
    let sockets: Vec<(usize, Ws)> = rt.block_on(async {
        let mut sockets = Vec::with_capacity(urls.len());
        for (i, url) in urls {
            // A small read buffer: tungstenite zero-fills it on every read (128 KiB by
            // default, which made the generator spend half its time in memset; 8 KiB still
            // cost 4 % of it). A reply is about 1.3 KB.
            let config = tokio_tungstenite::tungstenite::protocol::WebSocketConfig::default()
                .read_buffer_size(4096)
                .write_buffer_size(0);
            let mut request = url.into_client_request().expect("stream URL");
            if cfg.binary {
                request.headers_mut().insert(
                    "Sec-WebSocket-Protocol",
                    binary::SUBPROTOCOL.parse().expect("a header value"),
                );
            }
            let (ws, _) = tokio_tungstenite::connect_async_with_config(request, Some(config), true)
                .await
                .expect("websocket connect");
            sockets.push((i, ws));
        }
        sockets
    });
    let _ = ready.send(sockets.len());
    drop(ready);
    let Ok(t0) = start.recv() else {
        return ConnStats::default();
    };
    rt.block_on(async move {
        let tasks: Vec<_> = sockets
            .into_iter()
            .map(|(i, ws)| {
                let phase = Duration::from_secs_f64(i as f64 / cfg.n as f64 / cfg.rate);
                tokio::spawn(connection(ws, i, t0, phase, cfg))
            })
            .collect();
        let mut all = ConnStats::default();
        for t in tasks {
            all.merge(t.await.unwrap());
        }
        all
    })
}

/// The thrust and torque every frame reports as applied (the circle run's).
const APPLIED: (f64, f64) = (3.433e-9, 9.44e-13);

/// The position of frame `seq` at `t`: a 2 mm circle at 0.25 rad/s with a micrometre jitter.
fn circle(seq: u64, t: f64) -> (f64, f64) {
    let w = 0.25 * t - std::f64::consts::FRAC_PI_2;
    let jx = (t * 37.0 + seq as f64).sin() * 5e-6;
    let jy = (t * 53.0).cos() * 5e-6;
    (
        3.645e-3 + 2e-3 * w.cos() + jx,
        3.645e-3 + 2e-3 * w.sin() + jy,
    )
}

/// A frame as binary (the same frame as [`frame_json`]'s).
fn frame_binary(seq: u64, t: f64) -> [u8; binary::FRAME_LEN] {
    let (x, y) = circle(seq, t);
    let frame = FrameDto {
        t,
        x: Some(x),
        y: Some(y),
        vx: None,
        vy: None,
        applied: Some(AppliedDto {
            force: Some(APPLIED.0),
            torque: Some(APPLIED.1),
            amplitudes: None,
        }),
    };
    binary::encode_frame(Some(seq), &frame).expect("force with torque")
}

/// A frame as JSON (numbers written by serde_json's shortest round-trip formatter, cheaper
/// than `Display` for f64).
fn frame_json(seq: u64, t: f64) -> String {
    let (x, y) = circle(seq, t);
    let mut buf = Vec::with_capacity(160);
    let num = |buf: &mut Vec<u8>, v: f64| {
        serde_json::to_writer(&mut *buf, &v).expect("finite");
    };
    buf.extend_from_slice(br#"{"op":"frame","seq":"#);
    serde_json::to_writer(&mut buf, &seq).expect("integer");
    buf.extend_from_slice(br#","t":"#);
    num(&mut buf, t);
    buf.extend_from_slice(br#","x":"#);
    num(&mut buf, x);
    buf.extend_from_slice(br#","y":"#);
    num(&mut buf, y);
    // `APPLIED`, as serde_json writes it.
    buf.extend_from_slice(br#","applied":{"force":3.433e-9,"torque":9.44e-13}}"#);
    String::from_utf8(buf).expect("JSON is UTF-8")
}

/// What an answer is, read as far as the generator needs (JSON: `op` and `seq` without a
/// full parse; binary: the type byte and `seq`).
enum Answer {
    Estimate(u64),
    Overloaded(u64),
    Dropped,
    /// An error (with its `seq`, if any) or anything else.
    Other(Option<u64>),
}

fn answer_of(m: &Message) -> Option<Answer> {
    match m {
        Message::Text(text) => {
            let text = text.as_str();
            // The server writes `op` first.
            if text.starts_with(r#"{"op":"dropped""#) {
                return Some(Answer::Dropped);
            }
            let seq = seq_of(text);
            Some(if text.starts_with(r#"{"op":"overloaded""#) {
                Answer::Overloaded(seq?)
            } else if text.starts_with(r#"{"op":"estimate""#) {
                Answer::Estimate(seq?)
            } else {
                Answer::Other(seq)
            })
        }
        Message::Binary(b) if b.len() >= 16 => {
            let seq = (b[1] & binary::reply_flag::SEQ != 0)
                .then(|| u64::from_le_bytes(b[8..16].try_into().expect("8 bytes")));
            Some(match b[0] {
                binary::kind::ESTIMATE => Answer::Estimate(seq?),
                binary::kind::OVERLOADED => Answer::Overloaded(seq?),
                _ => Answer::Other(seq),
            })
        }
        _ => None,
    }
}

/// Finds `"seq":N` in a reply without parsing the whole document.
fn seq_of(text: &str) -> Option<u64> {
    let i = text.find("\"seq\":")? + 6;
    let rest = &text[i..];
    let end = rest
        .find(|c: char| !c.is_ascii_digit())
        .unwrap_or(rest.len());
    rest[..end].parse().ok()
}

/// One connection in one task: send on the tick (or on each reply in flood mode), read replies.
async fn connection(
    mut ws: Ws,
    index: usize,
    t0: Instant,
    phase: Duration,
    cfg: StreamCfg,
) -> ConnStats {
    let StreamCfg {
        warm,
        stop,
        rate,
        flood,
        binary,
        ..
    } = cfg;
    let mut sent = vec![Duration::ZERO; RING];
    let dt = 1.0 / rate;
    let mut seq = 0u64;
    let mut tick = tokio::time::interval_at(
        tokio::time::Instant::from_std(t0 + phase),
        Duration::from_secs_f64(dt),
    );
    // Burst keeps every session on its own fixed schedule (a camera does not slow down when
    // the host is busy). `Delay` re-phased a late session to "now + period": sessions
    // delayed together stayed together, the staggered phases collapsed into clusters that
    // fed their own queueing, and the offered rate fell below `--rate` (28.2k of 30k/s).
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
    let mut stats = ConnStats::default();
    let end = tokio::time::Instant::from_std(t0 + stop);
    let drain = tokio::time::sleep_until(end + Duration::from_secs(2));
    tokio::pin!(drain);
    let mut outstanding = 0usize;
    macro_rules! send_one {
        () => {{
            let t = seq as f64 * dt + index as f64 * 1e-9;
            let frame = if binary {
                Message::binary(frame_binary(seq, t).to_vec())
            } else {
                Message::text(frame_json(seq, t))
            };
            sent[seq as usize % RING] = t0.elapsed();
            if ws.send(frame).await.is_err() {
                break;
            }
            seq += 1;
            outstanding += 1;
        }};
    }
    if let Some(w) = flood {
        for _ in 0..w {
            send_one!();
        }
    }
    loop {
        let sending = tokio::time::Instant::now() < end;
        tokio::select! {
            due = tick.tick(), if sending && flood.is_none() && outstanding < RING / 2 => {
                let lag = tokio::time::Instant::now().saturating_duration_since(due);
                let at = t0.elapsed();
                if at >= warm && at < stop {
                    stats.send_lag_us.push(lag.as_micros().min(u32::MAX as u128) as u32);
                }
                send_one!();
            }
            () = &mut drain, if !sending => break,
            m = ws.next() => {
                let Some(Ok(m)) = m else { break };
                let Some(answer) = answer_of(&m) else { continue };
                let now = t0.elapsed();
                let since = |at: Duration| now.saturating_sub(at).as_micros().min(u32::MAX as u128) as u32;
                match answer {
                    Answer::Dropped => {
                        stats.dropped += 1;
                        continue;
                    }
                    Answer::Other(None) => continue,
                    Answer::Other(Some(_)) => stats.errors += 1,
                    Answer::Overloaded(rseq) => {
                        // Not stepped: the server read it later than its overload deadline.
                        stats.overloaded += 1;
                        let at = sent[rseq as usize % RING];
                        if at >= warm && at < stop {
                            stats.overloaded_us.push(since(at));
                        }
                    }
                    Answer::Estimate(rseq) => {
                        stats.replies += 1;
                        let at = sent[rseq as usize % RING];
                        if at >= warm && at < stop {
                            stats.latencies_us.push(since(at));
                            stats.sent_us.push(at.as_micros().min(u32::MAX as u128) as u32);
                        }
                    }
                }
                outstanding = outstanding.saturating_sub(1);
                if !sending && outstanding == 0 {
                    break;
                }
                if sending && flood.is_some() {
                    send_one!();
                }
            }
        }
    }
    let _ = ws.close(None).await;
    stats
}
