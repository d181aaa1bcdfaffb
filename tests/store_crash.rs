//! `kill -9` during a stream of group commits loses no acknowledged frame and leaves no half
//! batch, across several kill / restart rounds that resume where the store says they stopped.
//!
//! The parent re-executes this test binary (`std::env::current_exe()`) filtered to
//! `crash_child`, with the database path in an environment variable. The child appends
//! batches of 1–23 frames (every 10th batch 400) for four sessions from four threads and
//! prints `ack SESSION LAST_SEQ` after each acknowledgement. The parent kills it with SIGKILL
//! (`Child::kill` on Unix) after some acknowledgements, reads what was printed before the
//! kill, reopens the database and checks it.

use microswim::ids::Seq;
use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use microswim::store::{FrameOutput, FrameRecord, Store, StoreError};

const CHILD_ENV: &str = "MICROSWIM_STORE_CRASH_CHILD";
const SESSIONS: usize = 4;

/// Batch `first..first + len`: every frame carries its batch (force = first, torque = len).
fn batch(session: usize, first: u64) -> Vec<FrameRecord> {
    let len = if (first / 7) % 10 == 3 {
        400
    } else {
        1 + (first * 7 + session as u64 * 3) % 23
    };
    (first..first + len)
        .map(|seq| FrameRecord {
            seq: Seq(seq),
            t: seq as f64 / 30.0,
            force: first as f64,
            torque: len as f64,
            x: Some(1e-3 + seq as f64 * 1e-7),
            y: (seq % 5 != 0).then_some(2e-3),
            vx: None,
            vy: None,
            output: Some(FrameOutput {
                state: [1e-3, 0.0, 2e-3, 0.0, 0.1, 0.0],
                nis: 1.0,
                health: "ok".into(),
                reply_json: Some(format!(r#"{{"seq":{seq},"amplitudes":[1.2e-6,0,3.4e-7]}}"#)),
            }),
        })
        .collect()
}

/// The child: appends until killed (or 60 s, should the parent be gone).
#[test]
fn crash_child() {
    let Ok(path) = std::env::var(CHILD_ENV) else {
        return; // only meaningful when run by the parent
    };
    let store = Arc::new(Store::open(&path).unwrap());
    let threads: Vec<_> = (0..SESSIONS)
        .map(|s| {
            let store = store.clone();
            std::thread::spawn(move || {
                let id = format!("s{s}");
                let mut next = match store.session(&id).unwrap() {
                    Some(row) => row.frames,
                    None => {
                        store.create_session(&id, "{}", 0).wait().unwrap();
                        0
                    }
                };
                let start = Instant::now();
                while start.elapsed() < Duration::from_secs(60) {
                    let frames = batch(s, next);
                    let last = frames[frames.len() - 1].seq.get();
                    store.append_frames(&id, frames).wait().unwrap();
                    let mut out = std::io::stdout().lock();
                    writeln!(out, "ack {s} {last}").unwrap();
                    out.flush().unwrap();
                    next = last + 1;
                }
            })
        })
        .collect();
    for t in threads {
        t.join().unwrap();
    }
}

fn parse_ack(line: &str) -> Option<(usize, u64)> {
    let mut it = line.strip_prefix("ack ")?.split(' ');
    Some((it.next()?.parse().ok()?, it.next()?.parse().ok()?))
}

/// Checks the database after a kill; returns the frames stored per session.
fn verify(path: &std::path::Path, acked: &[Option<u64>]) -> Vec<u64> {
    let conn = rusqlite::Connection::open(path).unwrap();
    let check: String = conn
        .query_row("PRAGMA integrity_check", [], |r| r.get(0))
        .unwrap();
    assert_eq!(check, "ok");
    drop(conn);
    let store = Store::open(path).unwrap();
    let mut counts = Vec::new();
    for (s, acked) in acked.iter().enumerate() {
        let id = format!("s{s}");
        let frames = match store.frames(&id) {
            Ok(f) => f,
            // Killed before this session's creation was committed: nothing was acknowledged.
            Err(StoreError::UnknownSession(_)) if acked.is_none() => {
                counts.push(0);
                continue;
            }
            Err(e) => panic!("{id}: {e}"),
        };
        let n = frames.len() as u64;
        assert_eq!(store.session(&id).unwrap().unwrap().frames, n);
        if let Some(a) = acked {
            assert!(
                *a < n,
                "{id}: seq {a} was acknowledged, only {n} frames stored"
            );
        }
        let mut expected = Vec::new();
        for (k, f) in frames.iter().enumerate() {
            assert_eq!(f.seq, Seq(k as u64), "{id}: seqs not contiguous");
            let seq = f.seq.get();
            let (first, len) = (f.force as u64, f.torque as u64);
            assert!(
                first <= seq && seq < first + len && first + len <= n,
                "{id}: half batch: frame {} of batch {first}+{len}, {n} stored",
                f.seq
            );
            if seq == first {
                expected = batch(s, first);
            }
            assert_eq!(f, &expected[(seq - first) as usize]);
        }
        counts.push(n);
    }
    counts
}

#[test]
fn kill_9_loses_no_acknowledged_frame() {
    if std::env::var(CHILD_ENV).is_ok() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("crash.sqlite");
    let mut acked: Vec<Option<u64>> = vec![None; SESSIONS];
    for round in 0..4 {
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args(["crash_child", "--exact", "--nocapture", "--test-threads=1"])
            .env(CHILD_ENV, &path)
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let target = 150 + 97 * round;
        let mut seen = 0;
        while seen < target {
            let line = lines
                .next()
                .unwrap_or_else(|| panic!("round {round}: child ended after {seen} acks"))
                .unwrap();
            if let Some((s, seq)) = parse_ack(&line) {
                assert!(acked[s].is_none_or(|a| seq > a), "acks out of order");
                acked[s] = Some(seq);
                seen += 1;
            }
        }
        child.kill().unwrap(); // SIGKILL
        let status = child.wait().unwrap();
        assert!(!status.success(), "the child was not killed");
        // Acknowledgements printed before the kill are still in the pipe.
        for line in lines {
            if let Some((s, seq)) = parse_ack(&line.unwrap()) {
                acked[s] = Some(seq);
            }
        }
        let counts = verify(&path, &acked);
        let unacked: Vec<u64> = counts
            .iter()
            .zip(&acked)
            .map(|(n, a)| n - a.map_or(0, |a| a + 1))
            .collect();
        eprintln!(
            "round {round}: stored {counts:?}, committed but not yet acknowledged {unacked:?}"
        );
    }
}
