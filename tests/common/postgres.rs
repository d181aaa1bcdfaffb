//! A real PostgreSQL server for the tests of the PostgreSQL store: Debian's binaries
//! (`/usr/lib/postgresql/<version>/bin`, or `MICROSWIM_PG_BIN`), a cluster in a temporary
//! directory on a free loopback port, one per test process, one fresh database per test.
//!
//! Without the binaries a test gets `None` and says so on stderr, unless
//! `MICROSWIM_REQUIRE_POSTGRES=1` (CI sets it after installing them), which makes it fail.
//! The server runs under a shell that stops it (fast shutdown) when the test process's end of
//! its stdin pipe closes, so no server outlives the tests. PostgreSQL refuses to run as root:
//! as root the cluster belongs to the user `microswim-pg`, created if missing.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

const OS_USER: &str = "microswim-pg";

struct Server {
    port: u16,
    _dir: tempfile::TempDir,
    /// Closing it stops the server; kept for the life of the process.
    _stdin: Mutex<ChildStdin>,
    _child: Mutex<Child>,
}

static SERVER: OnceLock<Option<Server>> = OnceLock::new();
static NEXT_DB: AtomicUsize = AtomicUsize::new(0);

/// A URL of a new, empty database on the test server; `None` (said on stderr) when this
/// machine has no PostgreSQL and it is not required.
pub fn fresh_database(test: &str) -> Option<String> {
    let server = SERVER
        .get_or_init(|| std::thread::spawn(start).join().unwrap())
        .as_ref()?;
    let name = format!(
        "t{}_{}_{}",
        std::process::id(),
        NEXT_DB.fetch_add(1, Ordering::Relaxed),
        test.chars()
            .filter(char::is_ascii_alphanumeric)
            .take(30)
            .collect::<String>()
            .to_lowercase()
    );
    let admin = format!(
        "host=127.0.0.1 port={} user=postgres dbname=postgres",
        server.port
    );
    // On a thread of its own: the sync client cannot run on an async runtime's thread.
    let create = format!("CREATE DATABASE {name}");
    std::thread::spawn(move || {
        let mut c =
            postgres::Client::connect(&admin, postgres::NoTls).expect("connect to the test server");
        c.batch_execute(&create).unwrap();
    })
    .join()
    .unwrap();
    Some(format!(
        "postgres://postgres@127.0.0.1:{}/{name}",
        server.port
    ))
}

fn bin_dir() -> Option<PathBuf> {
    if let Some(d) = std::env::var_os("MICROSWIM_PG_BIN") {
        return Some(PathBuf::from(d));
    }
    let mut versions: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .ok()?
        .filter_map(Result::ok)
        .filter_map(|e| {
            let v = e.file_name().to_str()?.parse().ok()?;
            let bin = e.path().join("bin");
            bin.join("initdb").exists().then_some((v, bin))
        })
        .collect();
    versions.sort();
    versions.pop().map(|(_, b)| b)
}

fn start() -> Option<Server> {
    let Some(bin) = bin_dir() else {
        let required = std::env::var("MICROSWIM_REQUIRE_POSTGRES").is_ok_and(|v| v == "1");
        assert!(
            !required,
            "MICROSWIM_REQUIRE_POSTGRES=1 but no PostgreSQL binaries (apt-get install postgresql)"
        );
        eprintln!("NOTE: no PostgreSQL server binaries here: the PostgreSQL store test is not run");
        return None;
    };
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let root = is_root();
    if root {
        ensure_user();
        chown(dir.path());
    }
    let initdb = bin.join("initdb");
    let status = as_pg_user(
        root,
        &format!(
            "{} -D {} -A trust -U postgres --no-sync -E UTF8 --locale=C >{}/initdb.log 2>&1",
            initdb.display(),
            data.display(),
            dir.path().display()
        ),
    )
    .status()
    .unwrap();
    assert!(
        status.success(),
        "initdb failed: {}",
        log(dir.path(), "initdb.log")
    );
    let port = free_port();
    // fsync off: the tests check the store's contract, not the disk's (the server is
    // thrown away with the process).
    let server = format!(
        "{} -D {} -p {port} -k {} -c listen_addresses=127.0.0.1 -c fsync=off \
         -c max_connections=200 >{}/server.log 2>&1 & pid=$!; cat >/dev/null; kill -INT $pid; wait $pid",
        bin.join("postgres").display(),
        data.display(),
        dir.path().display(),
        dir.path().display()
    );
    let mut child = as_pg_user(root, &server)
        .stdin(Stdio::piped())
        .spawn()
        .unwrap();
    let stdin = child.stdin.take().unwrap();
    let admin = format!("host=127.0.0.1 port={port} user=postgres dbname=postgres");
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        match postgres::Client::connect(&admin, postgres::NoTls) {
            Ok(_) => break,
            Err(e) if Instant::now() < deadline => {
                let _ = e;
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e) => panic!(
                "the test PostgreSQL did not start: {e}\n{}",
                log(dir.path(), "server.log")
            ),
        }
    }
    eprintln!("test PostgreSQL ({}) on 127.0.0.1:{port}", bin.display());
    Some(Server {
        port,
        _dir: dir,
        _stdin: Mutex::new(stdin),
        _child: Mutex::new(child),
    })
}

fn as_pg_user(root: bool, script: &str) -> Command {
    let mut c = if root {
        let mut c = Command::new("runuser");
        c.args(["-u", OS_USER, "--", "sh", "-c", script]);
        c
    } else {
        let mut c = Command::new("sh");
        c.args(["-c", script]);
        c
    };
    c.stdout(Stdio::null());
    c
}

fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| o.stdout.starts_with(b"0\n"))
}

fn ensure_user() {
    let exists = Command::new("id")
        .arg(OS_USER)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !exists {
        let ok = Command::new("useradd")
            .args([
                "--system",
                "--no-create-home",
                "--shell",
                "/usr/sbin/nologin",
                OS_USER,
            ])
            .status()
            .is_ok_and(|s| s.success());
        assert!(ok, "cannot create the user {OS_USER} to run PostgreSQL as");
    }
}

fn chown(dir: &Path) {
    let ok = Command::new("chown")
        .args([&format!("{OS_USER}:"), dir.to_str().unwrap()])
        .status()
        .is_ok_and(|s| s.success());
    assert!(ok, "chown {}", dir.display());
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn log(dir: &Path, name: &str) -> String {
    std::fs::read_to_string(dir.join(name)).unwrap_or_default()
}
