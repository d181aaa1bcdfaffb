mod export;
mod replay;

use super::*;
use crate::ids::Seq;

const CFG: &str =
    "{\n  \"estimator\": {\"kind\": \"ekf\", \"note\": \"a \\\" b\\\\\"},\n  \"x\": 0.1\n}";

fn rec(seq: u64, t: f64) -> FrameRecord {
    let k = seq as f64;
    FrameRecord {
        seq: Seq(seq),
        t,
        force: 3.4e-9 + k * 1e-12,
        torque: 9.4e-13,
        x: Some(3.6e-3 + k * 1e-6),
        y: (seq % 3 != 1).then_some(1.7e-3 - k * 1e-6),
        vx: Some(5e-4),
        vy: None,
        output: (seq % 4 != 3).then(|| FrameOutput {
            state: [1e-3, 2e-4, 1.5e-3, -1e-4, 0.3 + k, 0.5],
            nis: 1.25,
            health: "ok".into(),
            reply_json: seq
                .is_multiple_of(2)
                .then(|| format!(r#"{{"seq":{seq},"cmd":[1.5,0]}}"#)),
        }),
    }
}

fn recs(range: std::ops::Range<u64>) -> Vec<FrameRecord> {
    range.map(|s| rec(s, s as f64 / 30.0)).collect()
}

fn store_with(id: &str, n: u64) -> Store {
    let s = Store::in_memory().unwrap();
    s.create_session(id, CFG, 1_700_000_000_000).wait().unwrap();
    s.append_frames(id, recs(0..n)).wait().unwrap();
    s
}

/// The PostgreSQL server of the tests (the integration tests use the same harness).
#[path = "../../../tests/common/postgres.rs"]
mod pg_server;

/// A backend the store contract is checked on.
#[derive(Debug, Clone, Copy)]
enum Backend {
    /// A SQLite file in a temporary directory.
    Sqlite,
    /// A fresh database on the test PostgreSQL server.
    Postgres,
}

/// A store that keeps its temporary directory while it lives.
struct Opened {
    store: Store,
    _dir: Option<tempfile::TempDir>,
}

impl std::ops::Deref for Opened {
    type Target = Store;
    fn deref(&self) -> &Store {
        &self.store
    }
}

/// An empty store of backend `b`; `None` when this machine has no PostgreSQL (the harness
/// says so, or fails the test when PostgreSQL is required).
fn empty(b: Backend) -> Option<Opened> {
    match b {
        Backend::Sqlite => {
            let dir = tempfile::tempdir().unwrap();
            let store = Store::open(dir.path().join("db.sqlite")).unwrap();
            Some(Opened {
                store,
                _dir: Some(dir),
            })
        }
        Backend::Postgres => {
            let url = pg_server::fresh_database("store")?;
            let store = Store::Postgres(PgStore::connect(&url, StoreOptions::default()).unwrap());
            Some(Opened { store, _dir: None })
        }
    }
}

/// [`empty`] with session `id` holding frames `0..n`.
fn opened(b: Backend, id: &str, n: u64) -> Option<Opened> {
    let s = empty(b)?;
    s.create_session(id, CFG, 1_700_000_000_000).wait().unwrap();
    s.append_frames(id, recs(0..n)).wait().unwrap();
    Some(s)
}

/// `fn name(b: Backend) { … }` as the tests `name::sqlite` and `name::postgres`.
macro_rules! on_both_backends {
    (fn $name:ident($b:ident: Backend) $body:block) => {
        mod $name {
            #[allow(unused_imports)]
            use super::*;
            fn check($b: Backend) $body
            #[test]
            fn sqlite() {
                check(Backend::Sqlite)
            }
            #[test]
            fn postgres() {
                check(Backend::Postgres)
            }
        }
    };
}

on_both_backends! {
fn round_trip_and_listing(b: Backend) {
    let Some(s) = opened(b, "a", 10) else {
        return;
    };
    assert_eq!(s.frames("a").unwrap(), recs(0..10));
    let row = s.session("a").unwrap().unwrap();
    assert_eq!((row.frames, row.last_t), (10, Some(9.0 / 30.0)));
    assert_eq!(
        (row.config_json.as_str(), row.created_at_ms),
        (CFG, 1_700_000_000_000)
    );
    s.create_session("b", "{}", 1).wait().unwrap();
    let ids: Vec<_> = s
        .list_sessions()
        .unwrap()
        .into_iter()
        .map(|r| (r.id, r.frames))
        .collect();
    assert_eq!(ids, [("a".to_string(), 10), ("b".to_string(), 0)]);
    assert_eq!(s.session("b").unwrap().unwrap().last_t, None);
    let st = s.stats();
    assert_eq!((st.writes, st.frames, st.failed), (3, 10, 0));
}
}

on_both_backends! {
fn nan_outputs_read_back_as_nan(b: Backend) {
    let Some(s) = opened(b, "a", 0) else {
        return;
    };
    let mut f = rec(0, 0.0);
    f.output.as_mut().unwrap().nis = f64::NAN;
    s.append_frames("a", [f]).wait().unwrap();
    assert!(
        s.frames("a").unwrap()[0]
            .output
            .as_ref()
            .unwrap()
            .nis
            .is_nan()
    );
}
}

on_both_backends! {
fn a_batch_is_all_or_nothing(b: Backend) {
    let Some(s) = opened(b, "a", 3) else {
        return;
    };
    let mut bad = recs(3..8);
    bad[3].seq = Seq(9); // a gap inside the batch
    assert!(matches!(
        s.append_frames("a", bad).wait(),
        Err(StoreError::Seq {
            expected: Seq(6),
            got: Seq(9),
            ..
        })
    ));
    let mut nan = recs(3..8);
    nan[4].x = Some(f64::NAN);
    assert!(matches!(
        s.append_frames("a", nan).wait(),
        Err(StoreError::Invalid(_))
    ));
    let mut json = recs(3..5);
    json[1].output.as_mut().unwrap().reply_json = Some("{oops".into());
    assert!(matches!(
        s.append_frames("a", json).wait(),
        Err(StoreError::Invalid(_))
    ));
    assert_eq!(s.frames("a").unwrap(), recs(0..3));
    s.append_frames("a", recs(3..8)).wait().unwrap();
    assert_eq!(s.frames("a").unwrap(), recs(0..8));
}
}

#[test]
fn a_failed_log_write_stores_nothing_and_changes_no_seq() {
    let s = store_with("a", 3);
    s.create_session("b", CFG, 0).wait().unwrap();
    s.fail_log_writes(true);
    let bad = s.append_frames("a", recs(3..8));
    let bad_b = s.append_frames("b", recs(0..2));
    assert!(matches!(bad.wait(), Err(StoreError::Log(_))));
    assert!(matches!(bad_b.wait(), Err(StoreError::Log(_))));
    // Not frames: still committed.
    s.append_event("a", event(3, "rho")).wait().unwrap();
    s.fail_log_writes(false);
    assert_eq!(s.frames("a").unwrap(), recs(0..3));
    assert!(s.frames("b").unwrap().is_empty());
    s.append_frames("a", recs(3..8)).wait().unwrap();
    s.append_frames("b", recs(0..2)).wait().unwrap();
    assert_eq!(s.frames("a").unwrap(), recs(0..8));
    assert_eq!(s.frames("b").unwrap(), recs(0..2));
}

/// A flush of logged frames that fails in the database loses nothing: the frames stay pending
/// (and in the log), the read that needed them reports the error, and the next flush works.
#[test]
fn a_flush_failing_in_the_database_keeps_the_frames_pending() {
    let s = store_with("a", 3);
    s.exec_on_writer(
        "CREATE TEMP TRIGGER boom BEFORE INSERT ON frame_chunks
         WHEN NEW.first_seq <= 5 AND NEW.last_seq >= 5
         BEGIN SELECT RAISE(ABORT, 'injected'); END",
    )
    .unwrap();
    s.append_frames("a", recs(3..8)).wait().unwrap();
    assert!(matches!(s.frames("a"), Err(StoreError::Db(_))));
    assert!(s.stats().flush_failures >= 1);
    assert_eq!(s.stats().pending_frames, 5);
    assert!(matches!(
        s.append_frames("a", recs(7..8)).wait(),
        Err(StoreError::Seq {
            expected: Seq(8),
            ..
        })
    ));
    s.exec_on_writer("DROP TRIGGER boom").unwrap();
    assert_eq!(s.frames("a").unwrap(), recs(0..8));
    s.append_frames("a", recs(8..9)).wait().unwrap();
    assert_eq!(s.frames("a").unwrap(), recs(0..9));
}

on_both_backends! {
fn failures_inside_a_group_do_not_spoil_the_others(b: Backend) {
    let Some(s) = opened(b, "a", 0) else {
        return;
    };
    // Queued without waiting, so they normally share one group transaction.
    let acks: Vec<Ack> = (0..50u64)
        .map(|k| match k % 5 {
            4 => s.append_frames("nope", recs(0..1)),
            3 => s.append_frames("a", recs(0..2)), // duplicate seqs
            _ => s.append_frames("a", recs(k / 5 * 3 + k % 5..k / 5 * 3 + k % 5 + 1)),
        })
        .collect();
    let results: Vec<_> = acks.into_iter().map(Ack::wait).collect();
    for (k, r) in results.iter().enumerate() {
        match k % 5 {
            4 => assert!(matches!(r, Err(StoreError::UnknownSession(_)))),
            3 => assert!(matches!(r, Err(StoreError::Seq { .. }))),
            _ => assert!(r.is_ok(), "{k}: {r:?}"),
        }
    }
    assert_eq!(s.frames("a").unwrap(), recs(0..30));
    assert!(s.stats().groups < 50);
}
}

on_both_backends! {
fn order_is_kept_across_threads_and_seqs_are_checked(b: Backend) {
    let Some(s) = empty(b) else {
        return;
    };
    let s = std::sync::Arc::new(s);
    let handles: Vec<_> = (0..4)
        .map(|i| {
            let s = s.clone();
            std::thread::spawn(move || {
                let id = format!("s{i}");
                s.create_session(&id, CFG, 0).wait().unwrap();
                let acks: Vec<Ack> = (0..200)
                    .map(|k| s.append_frames(&id, recs(k..k + 1)))
                    .collect();
                acks.into_iter().try_for_each(Ack::wait)
            })
        })
        .collect();
    for h in handles {
        h.join().unwrap().unwrap();
    }
    for i in 0..4 {
        assert_eq!(s.frames(&format!("s{i}")).unwrap(), recs(0..200));
    }
    let gap = s.append_frames("s0", recs(201..202)).wait();
    assert!(matches!(
        gap,
        Err(StoreError::Seq {
            expected: Seq(200),
            got: Seq(201),
            ..
        })
    ));
    let dup = s.append_frames("s0", recs(199..200)).wait();
    assert!(matches!(
        dup,
        Err(StoreError::Seq {
            expected: Seq(200),
            got: Seq(199),
            ..
        })
    ));
}
}

on_both_backends! {
fn create_delete_and_errors(b: Backend) {
    let Some(s) = opened(b, "a", 5) else {
        return;
    };
    assert!(matches!(
        s.create_session("a", CFG, 0).wait(),
        Err(StoreError::SessionExists(_))
    ));
    assert!(matches!(
        s.create_session("c", "{", 0).wait(),
        Err(StoreError::Invalid(_))
    ));
    assert!(matches!(
        s.create_session("", CFG, 0).wait(),
        Err(StoreError::Invalid(_))
    ));
    assert!(matches!(s.frames("zz"), Err(StoreError::UnknownSession(_))));
    assert!(matches!(
        s.delete_session("zz").wait(),
        Err(StoreError::UnknownSession(_))
    ));
    s.delete_session("a").wait().unwrap();
    assert!(s.session("a").unwrap().is_none());
    assert!(matches!(
        s.append_frames("a", recs(5..6)).wait(),
        Err(StoreError::UnknownSession(_))
    ));
    s.create_session("a", "{}", 2).wait().unwrap();
    s.append_frames("a", recs(0..1)).wait().unwrap();
    assert_eq!(s.frames("a").unwrap(), recs(0..1));
}
}

#[test]
fn reopening_is_idempotent_and_keeps_data() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.sqlite");
    {
        let s = Store::open(&path).unwrap();
        s.create_session("a", CFG, 0).wait().unwrap();
        s.append_frames("a", recs(0..4)).wait().unwrap();
        // A read connection sees what was acknowledged.
        assert_eq!(s.frames("a").unwrap().len(), 4);
        s.close().unwrap();
    }
    for _ in 0..2 {
        let s = Store::open(&path).unwrap();
        assert_eq!(s.frames("a").unwrap(), recs(0..4));
    }
    let conn = rusqlite::Connection::open(&path).unwrap();
    let v: i64 = conn
        .query_row("PRAGMA user_version", [], |r| r.get(0))
        .unwrap();
    assert_eq!(v, SCHEMA_VERSION);
    let mode: String = conn
        .query_row("PRAGMA journal_mode", [], |r| r.get(0))
        .unwrap();
    assert_eq!(mode, "wal");
    drop(conn);
}

/// A fresh file gets the whole schema at [`SCHEMA_VERSION`]; a file with any other
/// `user_version` (a newer build's, a pre-release build's, or another program's SQLite file)
/// is refused with the version found and left as it was.
#[test]
fn a_fresh_file_gets_the_schema_and_other_versions_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.sqlite");
    Store::open(&path).unwrap().close().unwrap();
    let conn = rusqlite::Connection::open(&path).unwrap();
    let q = |sql: &str| -> i64 { conn.query_row(sql, [], |r| r.get(0)).unwrap() };
    assert_eq!(q("PRAGMA user_version"), SCHEMA_VERSION);
    let tables: Vec<String> = conn
        .prepare("SELECT name FROM sqlite_schema WHERE type = 'table' ORDER BY name")
        .unwrap()
        .query_map([], |r| r.get(0))
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(
        tables,
        [
            "api_keys",
            "events",
            "frame_chunks",
            "sessions",
            "sid_counter"
        ]
    );
    assert_eq!(q("SELECT next FROM sid_counter"), 1);
    for found in [SCHEMA_VERSION + 1, 4, 99, -1] {
        conn.pragma_update(None, "user_version", found).unwrap();
        match Store::open(&path) {
            Err(e @ StoreError::UnknownSchema { .. }) => {
                assert!(
                    matches!(e, StoreError::UnknownSchema { found: f, supported: SCHEMA_VERSION } if f == found)
                );
                assert!(e.to_string().contains(&format!("version {found} ")), "{e}");
            }
            other => panic!("version {found} opened: {other:?}"),
        }
        assert_eq!(
            q("PRAGMA user_version"),
            found,
            "the refused file was changed"
        );
    }
    drop(conn);
    // Another program's database: tables, user_version 0.
    let other = dir.path().join("other.sqlite");
    rusqlite::Connection::open(&other)
        .unwrap()
        .execute_batch("CREATE TABLE t (x INTEGER)")
        .unwrap();
    assert!(matches!(
        Store::open(&other),
        Err(StoreError::UnknownSchema { found: 0, .. })
    ));
}

/// A stored chunk is checked when read: a damaged one is an error naming the session, never
/// frames that were not written.
#[test]
fn a_damaged_chunk_is_reported_not_read() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.sqlite");
    let s = Store::open(&path).unwrap();
    s.create_session("a", CFG, 0).wait().unwrap();
    s.append_frames("a", recs(0..40)).wait().unwrap();
    s.close().unwrap();
    let conn = rusqlite::Connection::open(&path).unwrap();
    // Byte 11 of the first record is in its session row id, under its checksum.
    conn.execute_batch(
        "UPDATE frame_chunks
         SET records = CAST(substr(records, 1, 10) || x'ff' || substr(records, 12) AS BLOB)",
    )
    .unwrap();
    drop(conn);
    let s = Store::open(&path).unwrap();
    match s.frames("a") {
        Err(StoreError::Invalid(m)) => assert!(m.contains("`a`") && m.contains("damaged"), "{m}"),
        other => panic!(
            "expected a damaged-chunk error, got {:?}",
            other.map(|f| f.len())
        ),
    }
}

#[tokio::test]
async fn acks_can_be_awaited() {
    let s = Store::in_memory().unwrap();
    s.create_session("a", CFG, 0).await.unwrap();
    let acks: Vec<Ack> = (0..20)
        .map(|k| s.append_frames("a", recs(k..k + 1)))
        .collect();
    for a in acks {
        a.await.unwrap();
    }
    assert!(matches!(
        s.append_frames("a", recs(0..1)).await,
        Err(StoreError::Seq { .. })
    ));
    assert_eq!(s.session("a").unwrap().unwrap().frames, 20);
}

fn event(at_seq: u64, kind: &str) -> EventRecord {
    EventRecord {
        at_seq: Seq(at_seq),
        kind: kind.into(),
        payload_json: format!(r#"{{"at":{at_seq}}}"#),
        at_ms: 1_700_000_000_000 + at_seq as i64,
    }
}

on_both_backends! {
fn events_are_ordered_with_the_frames_and_closed_sessions_take_nothing(b: Backend) {
    let Some(s) = opened(b, "a", 3) else {
        return;
    };
    s.append_event("a", event(3, "rho")).wait().unwrap();
    s.append_event("a", event(3, "reset")).wait().unwrap();
    // An event must sit at the current frame count: not before, not ahead.
    for wrong in [2, 4] {
        let e = s.append_event("a", event(wrong, "rho")).wait().unwrap_err();
        assert!(
            matches!(e, StoreError::Seq { expected: Seq(3), got, .. } if got == Seq(wrong)),
            "{e}"
        );
    }
    let bad = EventRecord {
        payload_json: "{not json".into(),
        ..event(3, "rho")
    };
    assert!(matches!(
        s.append_event("a", bad).wait(),
        Err(StoreError::Invalid(_))
    ));
    s.append_frames("a", recs(3..5)).wait().unwrap();
    s.append_event("a", event(5, "rho")).wait().unwrap();
    let record = s.record("a").unwrap();
    assert_eq!(record.frames, recs(0..5));
    let kinds: Vec<_> = record
        .events
        .iter()
        .map(|e| (e.at_seq, e.kind.as_str()))
        .collect();
    assert_eq!(kinds, [(Seq(3), "rho"), (Seq(3), "reset"), (Seq(5), "rho")]);
    assert_eq!((record.row.events, record.row.closed_at_ms), (3, None));

    // NDJSON: events in place (after frame at_seq - 1), the trailing one last.
    let nd = s.export_ndjson("a").unwrap();
    let types: Vec<String> = nd
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            match v["type"].as_str().unwrap() {
                "frame" => format!("f{}", v["seq"]),
                "event" => format!("e{}", v["event"].as_str().unwrap()),
                t => t.to_string(),
            }
        })
        .collect();
    assert_eq!(
        types,
        [
            "session", "f0", "f1", "f2", "erho", "ereset", "f3", "f4", "erho"
        ]
    );

    s.close_session("a", 42).wait().unwrap();
    s.close_session("a", 43).wait().unwrap(); // idempotent: the first time stays
    assert_eq!(s.session("a").unwrap().unwrap().closed_at_ms, Some(42));
    assert!(matches!(
        s.append_frames("a", recs(5..6)).wait(),
        Err(StoreError::SessionClosed(_))
    ));
    assert!(matches!(
        s.append_event("a", event(5, "rho")).wait(),
        Err(StoreError::SessionClosed(_))
    ));
    assert_eq!(
        s.frames("a").unwrap().len(),
        5,
        "a closed record stays readable"
    );
    s.delete_session("a").wait().unwrap();
    assert!(matches!(s.events("a"), Err(StoreError::UnknownSession(_))));
    // The id is free again, with no leftover events.
    s.create_session("a", "{}", 1).wait().unwrap();
    assert!(s.events("a").unwrap().is_empty());
}
}

/// Continuous commits never let a PASSIVE checkpoint rewind the WAL by itself; the writer's
/// catch-up does (`checkpoint.rs`). Without it this run leaves a WAL of ≈ 200 MB.
#[test]
fn the_wal_stays_bounded_under_continuous_writes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.sqlite");
    let wal = dir.path().join("db.sqlite-wal");
    let opts = StoreOptions {
        wal_checkpoint_pages: 64,
        wal_restart_pages: 512,
        ..StoreOptions::default()
    };
    let (sessions, rounds) = (200u64, 150u64);
    let s = Store::open_with(&path, opts).unwrap();
    for k in 0..sessions {
        s.create_session(&format!("s{k}"), CFG, 0).wait().unwrap();
    }
    let mut largest = 0;
    for r in 0..rounds {
        // One frame per session per round, as 30 Hz streams interleave.
        let acks: Vec<Ack> = (0..sessions)
            .map(|k| s.append_frames(&format!("s{k}"), recs(r..r + 1)))
            .collect();
        for a in acks {
            a.wait().unwrap();
        }
        largest = largest.max(std::fs::metadata(&wal).map_or(0, |m| m.len()));
    }
    let st = s.stats();
    assert_eq!(st.frames, sessions * rounds);
    assert!(st.catch_up_checkpoints >= 1, "{st:?}");
    // 512 frames of 4 KiB + 24 B, plus what one group and one background run add.
    assert!(largest < 8 << 20, "WAL grew to {largest} bytes ({st:?})");
    s.close().unwrap();
    let s = Store::open(&path).unwrap();
    for k in [0, sessions / 2, sessions - 1] {
        assert_eq!(s.frames(&format!("s{k}")).unwrap(), recs(0..rounds));
    }
}

/// Options under which frames stay in the frame log until the test reads or closes (no flush
/// after an idle queue).
fn no_idle_flush() -> StoreOptions {
    StoreOptions {
        flush_idle_ms: 600_000,
        ..StoreOptions::default()
    }
}

fn segments(dir: &std::path::Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|n| n.contains("-frames-"))
        .collect();
    v.sort();
    v
}

/// Frames acknowledged but still only in the frame log when the process dies are in the
/// database after the next open; a deleted session's logged frames do not come back.
#[test]
fn logged_frames_survive_a_crash_and_deleted_ones_stay_deleted() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.sqlite");
    // The last frames must still be only in the log: no idle flush, and no session due for
    // one (with the default `flush_frames`, a's first 40 would leave it queued as due, and the
    // writer's next round could flush its last 5 before the crash: correct, but not this test).
    let opts = StoreOptions {
        flush_frames: 1000,
        ..no_idle_flush()
    };
    let s = Store::open_with(&path, opts).unwrap();
    s.create_session("a", CFG, 0).wait().unwrap();
    s.create_session("gone", CFG, 0).wait().unwrap();
    s.append_frames("a", recs(0..40)).wait().unwrap();
    // A read flushes these 40 and returns once they are in SQLite.
    assert_eq!(s.session("a").unwrap().unwrap().frames, 40);
    s.append_event("a", event(40, "rho")).wait().unwrap();
    s.append_frames("gone", recs(0..5)).wait().unwrap();
    s.append_frames("a", recs(40..45)).wait().unwrap(); // pending, only in the log
    s.delete_session("gone").wait().unwrap();
    // The deleted session's 5 frames are flushed before its deletion or dropped with it,
    // depending on whether the writer had taken them from the front yet; a's last 5 wait.
    // (`pending_frames` is what the writer holds, set after each of its steps: it lags the
    // frame log both ways, so only the recovery below tells where a's last 5 are.)
    let st = s.stats();
    assert!(matches!(st.flushed_frames, 40 | 45), "{st:?}");
    assert!(st.pending_frames <= 10, "{st:?}");
    s.crash();
    assert_eq!(segments(dir.path()), ["db.sqlite-frames-1"]);
    let s = Store::open(&path).unwrap();
    assert_eq!(s.stats().recovered_frames, 5, "{:?}", s.stats());
    assert!(segments(dir.path()).iter().all(|n| n.ends_with("-2")));
    assert_eq!(s.frames("a").unwrap(), recs(0..45));
    assert_eq!(s.events("a").unwrap(), [event(40, "rho")]);
    assert!(s.session("gone").unwrap().is_none());
    s.create_session("gone", CFG, 0).wait().unwrap();
    assert!(s.frames("gone").unwrap().is_empty());
    s.append_frames("a", recs(45..46)).wait().unwrap();
    s.close().unwrap();
    assert!(
        segments(dir.path()).is_empty(),
        "a clean close leaves no log"
    );
    let s = Store::open(&path).unwrap();
    assert_eq!(s.stats().recovered_frames, 0);
    assert_eq!(s.frames("a").unwrap(), recs(0..46));
}

/// Session row ids are never reused, so a logged frame of a deleted session cannot be taken
/// for a later session's (`sid_counter`).
#[test]
fn session_row_ids_are_not_reused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.sqlite");
    let s = Store::open(&path).unwrap();
    for id in ["a", "b"] {
        s.create_session(id, CFG, 0).wait().unwrap();
    }
    s.delete_session("b").wait().unwrap();
    s.create_session("c", CFG, 0).wait().unwrap();
    s.close().unwrap();
    let conn = rusqlite::Connection::open(&path).unwrap();
    let sids: Vec<(String, i64)> = conn
        .prepare("SELECT id, sid FROM sessions ORDER BY sid")
        .unwrap()
        .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(sids, [("a".to_string(), 1), ("c".to_string(), 3)]);
}

/// Under continuous appends the log moves to new segments and deletes the flushed ones;
/// what is read back is every frame, in order.
#[test]
fn log_segments_rotate_and_are_deleted_once_flushed() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.sqlite");
    let opts = StoreOptions {
        log_segment_bytes: 16 << 10,
        ..StoreOptions::default()
    };
    let s = Store::open_with(&path, opts).unwrap();
    let sessions = 20u64;
    for k in 0..sessions {
        s.create_session(&format!("s{k}"), CFG, 0).wait().unwrap();
    }
    let (mut most, mut newest) = (0, 0u64);
    for r in 0..100u64 {
        let acks: Vec<Ack> = (0..sessions)
            .map(|k| s.append_frames(&format!("s{k}"), recs(r..r + 1)))
            .collect();
        for a in acks {
            a.wait().unwrap();
        }
        let now = segments(dir.path());
        most = most.max(now.len());
        let number = |n: &String| n.rsplit('-').next().unwrap().parse::<u64>().unwrap();
        newest = now.iter().map(number).fold(newest, u64::max);
    }
    // 2000 frames of ≈ 200 bytes in segments of 16 KiB: ≈ 25 segments written, never more on
    // disk at once than the frames the writer may fall behind by (appends are queued to it
    // once `INBOX_CAP` frames wait) fill, plus a few.
    assert!(newest >= 10, "only {newest} segments written");
    let behind = (super::front::INBOX_CAP * 220).div_ceil(16 << 10);
    assert!(most <= behind + 4, "{most} segments at once");
    for k in [0, sessions - 1] {
        assert_eq!(s.frames(&format!("s{k}")).unwrap(), recs(0..100));
    }
    // Once the writer has caught up (a read of everything flushes it all), the old segments
    // are gone.
    s.sqlite().read(None, |_| Ok(())).unwrap();
    assert!(
        segments(dir.path()).len() <= 2,
        "{:?}",
        segments(dir.path())
    );
    let st = s.stats();
    assert_eq!((st.flushed_frames, st.pending_frames), (2000, 0), "{st:?}");
    s.close().unwrap();
    assert!(segments(dir.path()).is_empty());
}

/// `synchronous = full` (fdatasync of the log at every group) keeps the same record through a
/// crash.
#[test]
fn the_full_durability_mode_recovers_the_same_record() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.sqlite");
    let opts = StoreOptions {
        synchronous: Synchronous::Full,
        ..no_idle_flush()
    };
    let s = Store::open_with(&path, opts).unwrap();
    s.create_session("a", CFG, 0).wait().unwrap();
    for k in 0..50 {
        s.append_frames("a", recs(k..k + 1)).wait().unwrap();
    }
    s.crash();
    let s = Store::open_with(&path, opts).unwrap();
    assert_eq!(s.stats().recovered_frames, 50 - 32);
    assert_eq!(s.frames("a").unwrap(), recs(0..50));
}

// A read sees every frame acknowledged before it began, as a contiguous prefix, while
// appends go on (each read flushes the session's logged frames first).
on_both_backends! {
fn reads_see_every_acknowledged_frame_while_appends_go_on(b: Backend) {
    let Some(s) = empty(b) else {
        return;
    };
    let s = std::sync::Arc::new(s);
    s.create_session("a", CFG, 0).wait().unwrap();
    let acked = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let writer = {
        let (s, acked) = (s.clone(), acked.clone());
        std::thread::spawn(move || {
            for k in 0..600 {
                s.append_frames("a", recs(k..k + 1)).wait().unwrap();
                acked.store(k + 1, std::sync::atomic::Ordering::SeqCst);
            }
        })
    };
    let mut reads = 0;
    loop {
        let before = acked.load(std::sync::atomic::Ordering::SeqCst);
        let frames = s.frames("a").unwrap();
        assert!(frames.len() as u64 >= before, "{} < {before}", frames.len());
        assert_eq!(frames, recs(0..frames.len() as u64));
        reads += 1;
        if before == 600 {
            break;
        }
    }
    writer.join().unwrap();
    assert!(reads > 1);
}
}

/// A crash in the middle of a log write leaves a torn record at the end of the segment: the
/// store opens, keeps every whole record before it, and takes the next frames where the
/// record ends.
#[test]
fn a_torn_log_tail_is_ignored_and_the_session_continues() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.sqlite");
    let opts = no_idle_flush();
    let s = Store::open_with(&path, opts).unwrap();
    s.create_session("a", CFG, 0).wait().unwrap();
    for k in 0..10 {
        s.append_frames("a", recs(k..k + 1)).wait().unwrap();
    }
    s.crash();
    // The last write (frame 9) cut short, as a killed process would leave it.
    let segment = dir.path().join("db.sqlite-frames-1");
    let len = std::fs::metadata(&segment).unwrap().len();
    let file = std::fs::OpenOptions::new()
        .write(true)
        .open(&segment)
        .unwrap();
    file.set_len(len - 7).unwrap();
    drop(file);
    let s = Store::open_with(&path, opts).unwrap();
    assert_eq!(s.stats().recovered_frames, 9);
    assert_eq!(s.frames("a").unwrap(), recs(0..9));
    assert!(matches!(
        s.append_frames("a", recs(10..11)).wait(),
        Err(StoreError::Seq {
            expected: Seq(9),
            ..
        })
    ));
    s.append_frames("a", recs(9..11)).wait().unwrap();
    s.close().unwrap();
    assert_eq!(
        Store::open(&path).unwrap().frames("a").unwrap(),
        recs(0..11)
    );
}

/// Direct appends (written on the caller's thread) never overtake a write of the same session
/// still queued to the writer: events, fired without waiting, land between exactly the frames
/// they were issued between, and a close refuses every frame after it.
#[test]
fn direct_appends_keep_their_order_with_queued_writes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.sqlite");
    let s = Store::open(&path).unwrap();
    s.create_session("a", CFG, 0).wait().unwrap();
    s.create_session("b", CFG, 0).wait().unwrap();
    let mut acks = Vec::new();
    let mut events = Vec::new();
    for k in 0..600u64 {
        acks.push(s.append_frames("a", recs(k..k + 1)));
        acks.push(s.append_frames("b", recs(k..k + 1)));
        if k % 7 == 3 {
            events.push(event(k + 1, "rho"));
            acks.push(s.append_event("a", event(k + 1, "rho")));
        }
    }
    for (n, a) in acks.into_iter().enumerate() {
        a.wait().unwrap_or_else(|e| panic!("write {n}: {e}"));
    }
    let close = s.close_session("a", 1);
    let after = s.append_frames("a", recs(600..601));
    close.wait().unwrap();
    assert!(matches!(after.wait(), Err(StoreError::SessionClosed(_))));
    assert_eq!(s.frames("a").unwrap(), recs(0..600));
    assert_eq!(s.events("a").unwrap(), events);
    assert_eq!(s.frames("b").unwrap(), recs(0..600));
    // A deleted session takes nothing more, directly or not.
    s.delete_session("b").wait().unwrap();
    let e = s.append_frames("b", recs(600..601)).wait().unwrap_err();
    assert!(matches!(e, StoreError::UnknownSession(_)), "{e}");
    s.close().unwrap();
    let s = Store::open(&path).unwrap();
    assert_eq!(s.frames("a").unwrap(), recs(0..600));
    assert!(s.session("b").unwrap().is_none());
}

/// A frame whose seq does not continue the session is refused on the direct path as on the
/// queued one, and changes nothing.
#[test]
fn a_direct_append_checks_the_seq() {
    let s = store_with("a", 3);
    s.append_frames("a", recs(3..4)).wait().unwrap();
    for wrong in [recs(3..4), recs(5..6), recs(0..2)] {
        let e = s.append_frames("a", wrong).wait().unwrap_err();
        assert!(
            matches!(
                e,
                StoreError::Seq {
                    expected: Seq(4),
                    ..
                }
            ),
            "{e}"
        );
    }
    s.append_frames("a", recs(4..6)).wait().unwrap();
    assert_eq!(s.frames("a").unwrap(), recs(0..6));
}

/// When the writer falls behind, appends are queued to it again (back-pressure): here its
/// thread is held up, so no more than `INBOX_CAP` frames are logged without it, and every
/// frame still arrives, in order.
#[test]
fn a_writer_that_falls_behind_holds_appends_back() {
    let s = std::sync::Arc::new(Store::in_memory().unwrap());
    s.create_session("a", CFG, 0).wait().unwrap();
    let cap = super::front::INBOX_CAP as u64;
    // Hold the writer thread inside a read until released.
    let (hold_tx, hold_rx) = std::sync::mpsc::channel::<()>();
    let (held_tx, held_rx) = std::sync::mpsc::channel::<()>();
    let reader = {
        let s = s.clone();
        std::thread::spawn(move || {
            s.sqlite()
                .read(None, move |_| {
                    held_tx.send(()).unwrap();
                    hold_rx.recv().unwrap();
                    Ok(())
                })
                .unwrap()
        })
    };
    held_rx.recv().unwrap();
    let acks: Vec<Ack> = (0..cap + 50)
        .map(|k| s.append_frames("a", recs(k..k + 1)))
        .collect();
    let queued = acks.iter().filter(|a| !a.is_ready()).count() as u64;
    assert_eq!(queued, 50, "frames past the cap wait for the writer");
    hold_tx.send(()).unwrap();
    reader.join().unwrap();
    for a in acks {
        a.wait().unwrap();
    }
    assert_eq!(s.frames("a").unwrap(), recs(0..cap + 50));
}

/// Listing counts the frames still only in the frame log, without flushing them.
#[test]
fn the_listing_counts_logged_frames_without_flushing_them() {
    let dir = tempfile::tempdir().unwrap();
    let s = Store::open_with(dir.path().join("db.sqlite"), no_idle_flush()).unwrap();
    s.create_session("a", CFG, 0).wait().unwrap();
    s.create_session("b", CFG, 0).wait().unwrap();
    s.create_session("c", CFG, 0).wait().unwrap();
    s.append_frames("a", recs(0..40)).wait().unwrap();
    // A read flushes the 40 and returns once they are in SQLite.
    assert_eq!(s.session("a").unwrap().unwrap().frames, 40);
    s.append_event("a", event(40, "rho")).wait().unwrap();
    s.append_frames("a", recs(40..45)).wait().unwrap();
    s.append_frames("b", recs(0..3)).wait().unwrap();
    let before = s.stats().flushed_frames;
    let rows = s.list_sessions().unwrap();
    let got: Vec<_> = rows
        .iter()
        .map(|r| (r.id.as_str(), r.frames, r.last_t, r.events))
        .collect();
    let t = |seq: u64| Some(recs(seq..seq + 1)[0].t);
    assert_eq!(
        got,
        [("a", 45, t(44), 1), ("b", 3, t(2), 0), ("c", 0, None, 0)]
    );
    // The later frames (below the batch size, no idle flush) only a flushing read moves. b's 3
    // stay out of SQLite whatever the timing. a's 5 may already be in SQLite: when the writer is
    // slow (a loaded machine: CI runs this beside a compiling crate), they arrive while a's
    // event still counts as queued and take the writer's path behind it, which stores them.
    let st = s.stats();
    assert_eq!(before, 40, "{st:?}");
    // 43 or 48 would mean the listing moved b's.
    assert!(
        st.flushed_frames == 40 || st.flushed_frames == 45,
        "the listing flushed: {st:?}"
    );
    // The same as a flushed read gives.
    assert_eq!(s.session("a").unwrap().unwrap().frames, 45);
    assert_eq!(s.session("b").unwrap().unwrap().last_t, t(2));
}

on_both_backends! {
fn purge_deletes_closed_recordings_by_age_and_size_and_keeps_live_ones(b: Backend) {
    let Some(s) = empty(b) else {
        return;
    };
    for (id, n) in [("live", 300), ("old", 300), ("mid", 300), ("new", 300)] {
        s.create_session(id, CFG, 0).wait().unwrap();
        s.append_frames(id, recs(0..n)).wait().unwrap();
    }
    s.close_session("old", 1_000).wait().unwrap();
    s.close_session("mid", 2_000).wait().unwrap();
    s.close_session("new", 3_000).wait().unwrap();
    let sizes = s.recording_sizes().unwrap();
    let of = |id: &str| sizes.iter().find(|r| r.id == id).unwrap().bytes;
    // 300 frames with their outputs: tens of bytes each, the same for every recording.
    assert!(of("live") > 300 * 40, "{sizes:?}");
    assert_eq!(of("old"), of("live"));
    let total: u64 = sizes.iter().map(|r| r.bytes).sum();

    // Age: closed more than 1.5 s before t = 3 s.
    let by_age = RetentionPolicy {
        max_age_ms: Some(1_500),
        max_bytes: None,
    };
    let (plan, err) = s.purge(&by_age, 3_000).unwrap();
    assert!(err.is_none());
    assert_eq!(plan.delete.len(), 1);
    assert_eq!(plan.delete[0].0.id, "old");
    assert_eq!(plan.delete[0].1, PurgeReason::Age);
    assert_eq!(
        (plan.bytes_before, plan.bytes_after),
        (total, total - of("old"))
    );
    assert!(s.session("old").unwrap().is_none());

    // Size: room for two recordings; the oldest closed one goes, the live one stays.
    let by_size = RetentionPolicy {
        max_age_ms: None,
        max_bytes: Some(2 * of("live")),
    };
    let (plan, _) = s.purge(&by_size, 3_000).unwrap();
    let gone: Vec<_> = plan.delete.iter().map(|(r, _)| r.id.as_str()).collect();
    assert_eq!(gone, ["mid"]);
    let left: Vec<_> = s
        .list_sessions()
        .unwrap()
        .into_iter()
        .map(|r| r.id)
        .collect();
    assert_eq!(left, ["live", "new"]);
    // Nothing more to do: a second pass deletes nothing.
    assert!(s.purge(&by_size, 3_000).unwrap().0.delete.is_empty());
    // The live session goes on recording; once the total is over the limit again, the
    // remaining closed recording goes, never the live one.
    s.append_frames("live", recs(300..301)).wait().unwrap();
    let (plan, _) = s.purge(&by_size, 3_000).unwrap();
    assert_eq!(plan.delete[0].0.id, "new");
    assert_eq!(s.frames("live").unwrap().len(), 301);
}
}

/// Migrations run once however many replicas connect at the same time; reconnecting applies
/// nothing and keeps the data; a database a newer build migrated is refused and untouched.
#[test]
fn postgres_migrations_run_once_and_a_newer_schema_is_refused() {
    let Some(url) = pg_server::fresh_database("migrations") else {
        return;
    };
    // One replica's three connections (another replica could not write to its session).
    let owner = Ownership::anonymous();
    let stores: Vec<_> = (0..3)
        .map(|_| {
            let (url, owner) = (url.clone(), owner.clone());
            std::thread::spawn(move || {
                Store::Postgres(PgStore::connect_as(&url, StoreOptions::default(), owner).unwrap())
            })
        })
        .collect::<Vec<_>>()
        .into_iter()
        .map(|h| h.join().unwrap())
        .collect();
    stores[0].create_session("a", CFG, 0).wait().unwrap();
    stores[1].append_frames("a", recs(0..3)).wait().unwrap();
    assert_eq!(stores[2].frames("a").unwrap(), recs(0..3));
    drop(stores);
    let again = PgStore::connect(&url, StoreOptions::default()).unwrap();
    assert_eq!(again.frames("a").unwrap(), recs(0..3));
    drop(again);

    let mut admin = postgres::Client::connect(&url, postgres::NoTls).unwrap();
    let applied: Vec<i32> = admin
        .query("SELECT version FROM microswim_schema ORDER BY version", &[])
        .unwrap()
        .iter()
        .map(|r| r.get(0))
        .collect();
    let shipped: Vec<i32> = POSTGRES_MIGRATIONS.iter().map(|m| m.0).collect();
    assert_eq!(applied, shipped);
    admin
        .execute("INSERT INTO microswim_schema (version) VALUES (999)", &[])
        .unwrap();
    match PgStore::connect(&url, StoreOptions::default()) {
        Err(StoreError::UnknownSchema { found: 999, .. }) => {}
        other => panic!("a newer schema must be refused, got {other:?}"),
    }
    let frames: i64 = admin
        .query_one("SELECT next_seq FROM sessions WHERE id = 'a'", &[])
        .unwrap()
        .get(0);
    assert_eq!(frames, 3, "left untouched");
}

/// Two replicas share a database: a new session is its creator's with its lease free; once
/// the creator holds it, the other is refused every write to it (fenced), is told who holds it and for how long, and takes it once it is
/// released (at once) or expired; the old holder is then fenced in turn, and a holder taking
/// it back learns that another held it meanwhile (its copy is stale).
#[test]
fn postgres_leases_give_a_session_one_writer_at_a_time() {
    use std::time::Duration;
    let Some(url) = pg_server::fresh_database("leases") else {
        return;
    };
    let replica = |name: &str| {
        let owner = Ownership {
            replica: name.parse().unwrap(),
            lease: Duration::from_millis(400),
        };
        Store::Postgres(PgStore::connect_as(&url, StoreOptions::default(), owner).unwrap())
    };
    let (a, b) = (replica("a:1"), replica("b:1"));
    let (pa, pb) = (a.postgres().unwrap(), b.postgres().unwrap());
    let ids = |v: &[&str]| v.iter().map(ToString::to_string).collect::<Vec<_>>();
    a.create_session("s", CFG, 0).wait().unwrap();
    // A new session is its creator's, with its lease free: whoever asks first takes it.
    assert!(pb.not_owned(ids(&["s", "nope"])).unwrap() == ["s", "nope"]);
    assert!(pa.not_owned(ids(&["s"])).unwrap().is_empty());
    assert_eq!(
        pa.acquire_lease("s").unwrap(),
        LeaseGrant::Acquired {
            previous: Some("a:1".into())
        }
    );
    a.append_frames("s", recs(0..2)).wait().unwrap();

    match pb.acquire_lease("s").unwrap() {
        LeaseGrant::Held { owner, remaining } => {
            assert_eq!(owner, "a:1");
            assert!(remaining <= Duration::from_millis(400), "{remaining:?}");
        }
        other => panic!("a's lease is live: {other:?}"),
    }
    let fenced = |r: Result<(), StoreError>| matches!(r, Err(StoreError::NotOwner { ref owner, .. }) if owner == "a:1");
    assert!(fenced(b.append_frames("s", recs(2..3)).wait()));
    let ev = EventRecord {
        at_seq: Seq(2),
        kind: "reset".into(),
        payload_json: "{}".into(),
        at_ms: 1,
    };
    assert!(fenced(b.append_event("s", ev.clone()).wait()));
    assert!(fenced(b.close_session("s", 5).wait()));
    assert!(fenced(b.delete_session("s").wait()));
    assert_eq!(
        b.session("s").unwrap().unwrap().frames,
        2,
        "nothing changed"
    );

    // a renews and is told b asks for it; it hands it over.
    assert_eq!(
        pa.renew_leases(ids(&["s"])).unwrap(),
        [("s".to_string(), true)]
    );
    assert_eq!(pa.release_leases(ids(&["s"])).unwrap(), 1);
    assert_eq!(
        pb.acquire_lease("s").unwrap(),
        LeaseGrant::Acquired {
            previous: Some("a:1".into())
        }
    );
    b.append_frames("s", recs(2..3)).wait().unwrap();
    b.append_event(
        "s",
        EventRecord {
            at_seq: Seq(3),
            ..ev
        },
    )
    .wait()
    .unwrap();
    assert!(matches!(
        a.append_frames("s", recs(3..4)).wait(),
        Err(StoreError::NotOwner { ref owner, .. }) if owner == "b:1"
    ));
    assert!(
        pa.renew_leases(ids(&["s"])).unwrap().is_empty(),
        "a lost it"
    );
    assert_eq!(
        pb.renew_leases(ids(&["s"])).unwrap(),
        [("s".to_string(), false)]
    );

    // b stops renewing: a takes it once the lease expired, and learns b held it.
    assert!(matches!(
        pa.acquire_lease("s").unwrap(),
        LeaseGrant::Held { .. }
    ));
    std::thread::sleep(Duration::from_millis(450));
    assert_eq!(
        pa.acquire_lease("s").unwrap(),
        LeaseGrant::Acquired {
            previous: Some("b:1".into())
        }
    );
    assert_eq!(
        pa.acquire_lease("s").unwrap(),
        LeaseGrant::Acquired {
            previous: Some("a:1".into())
        },
        "taking one's own lease again"
    );
    assert_eq!(a.record("s").unwrap().frames, recs(0..3));
    a.close_session("s", 9).wait().unwrap();
    assert_eq!(
        pb.acquire_lease("s").unwrap(),
        LeaseGrant::Missing,
        "closed"
    );
    assert_eq!(pb.acquire_lease("nope").unwrap(), LeaseGrant::Missing);
    b.delete_session("s").wait().unwrap();
    assert!(
        b.session("s").unwrap().is_none(),
        "a closed recording is anyone's to delete"
    );
}

/// The server ends the store's connections (a restart, a failover of the database): the
/// store reconnects, and neither the next write nor the next read sees an error.
#[test]
fn postgres_connections_that_break_are_reopened() {
    let Some(url) = pg_server::fresh_database("reconnect") else {
        return;
    };
    let s = Store::Postgres(PgStore::connect(&url, StoreOptions::default()).unwrap());
    s.create_session("a", CFG, 0).wait().unwrap();
    s.append_frames("a", recs(0..2)).wait().unwrap();
    let mut admin = postgres::Client::connect(&url, postgres::NoTls).unwrap();
    let ended = admin
        .query(
            "SELECT pg_terminate_backend(pid) FROM pg_stat_activity
             WHERE application_name = 'microswim' AND datname = current_database()",
            &[],
        )
        .unwrap()
        .len();
    assert_eq!(ended, 2, "the writer's and the reader's connections");
    // The next write finds its connection dead before COMMIT, so it is retried on a new one;
    // the next read likewise.
    s.append_frames("a", recs(2..3)).wait().unwrap();
    assert_eq!(s.frames("a").unwrap(), recs(0..3));
    s.append_frames("a", recs(3..5)).wait().unwrap();
    assert_eq!(s.session("a").unwrap().unwrap().frames, 5);
}

on_both_backends! {
fn api_keys_are_stored_listed_and_revoked(b: Backend) {
    use crate::auth::{ApiToken, KeyRecord, Role};
    let Some(s) = empty(b) else {
        return;
    };
    let token = ApiToken::generate().unwrap();
    let key = KeyRecord::new(&token, "lab-a".parse().unwrap(), Role::Operator, "rig 2".into(), 7);
    s.insert_key(&key).unwrap();
    assert!(matches!(s.insert_key(&key), Err(StoreError::Invalid(_))), "the id exists");
    assert_eq!(s.keys().unwrap(), std::slice::from_ref(&key));
    let revoked = s.revoke_key(&key.id, 9).unwrap().unwrap();
    assert_eq!(revoked.revoked_at_ms, Some(9));
    // Revoking twice keeps the first time; an unknown id is None.
    assert_eq!(s.revoke_key(&key.id, 11).unwrap().unwrap().revoked_at_ms, Some(9));
    let other = ApiToken::generate().unwrap();
    let other = KeyRecord::new(&other, "lab-b".parse().unwrap(), Role::Viewer, String::new(), 8);
    assert!(s.revoke_key(&other.id, 12).unwrap().is_none());
    assert_eq!(s.keys().unwrap(), [revoked]);
}
}

on_both_backends! {
// Appends queued together are answered as if stored one at a time, whatever their mix:
// a refused append leaves its session's count where it was, so the next one may fit.
fn queued_appends_are_answered_as_one_at_a_time(b: Backend) {
    let Some(s) = opened(b, "a", 5) else {
        return;
    };
    s.create_session("b", CFG, 0).wait().unwrap();
    s.create_session("closed", CFG, 0).wait().unwrap();
    s.close_session("closed", 1).wait().unwrap();
    let acks: Vec<Ack> = vec![
        s.append_frames("a", recs(3..5)), // behind: expected 5
        s.append_frames("b", recs(0..2)),
        s.append_frames("a", recs(5..6)), // fits after the refusal
        s.append_frames("closed", recs(0..1)),
        s.append_frames("a", recs(6..8)),
        s.append_frames("b", recs(3..4)), // a gap: expected 2
        s.append_frames("b", recs(2..3)),
        s.append_frames("a", Vec::new()), // nothing, on an open session: fine
        s.append_frames("nope", recs(0..1)),
        s.append_frames("a", recs(8..9)),
    ];
    let got: Vec<String> = acks
        .into_iter()
        .map(|a| match a.wait() {
            Ok(()) => "ok".to_string(),
            Err(StoreError::Seq { expected, got, .. }) => format!("seq {expected}/{got}"),
            Err(StoreError::SessionClosed(_)) => "closed".into(),
            Err(StoreError::UnknownSession(_)) => "unknown".into(),
            Err(e) => format!("{e}"),
        })
        .collect();
    assert_eq!(
        got,
        ["seq 5/3", "ok", "ok", "closed", "ok", "seq 2/3", "ok", "ok", "unknown", "ok"]
    );
    assert_eq!(s.frames("a").unwrap(), recs(0..9));
    assert_eq!(s.frames("b").unwrap(), recs(0..3));
    assert_eq!(s.session("closed").unwrap().unwrap().frames, 0);
}
}
