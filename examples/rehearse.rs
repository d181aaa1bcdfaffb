//! The client of the failover rehearsal (`deploy/rehearse.sh` starts PostgreSQL, three
//! replicas and nginx, then runs this): streams a recorded run over the WebSocket through the
//! proxy, submits a ρ-fitting job directly to the replica serving the session, `kill -9`s that
//! replica after `--kill-at` acknowledged frames, reconnects through the proxy, resumes after
//! the last stored frame and streams the rest, then waits for the job.
//!
//! Every reply is compared bit for bit with the library's uninterrupted run, and at the end
//! so is the stored recording (every frame, in order). The last line reads
//! `acknowledged N, lost L, failover S s, job finished by replica K`; the exit status is
//! non-zero when anything acknowledged is missing, any estimate differs, or the job was not
//! finished (succeeded) by another replica.
//!
//! ```text
//! target/release/examples/rehearse --proxy http://127.0.0.1:18080 \
//!     --pids r1=123,r2=124,r3=125 --addrs r1=127.0.0.1:18081,r2=127.0.0.1:18082,r3=127.0.0.1:18083
//! ```

use std::collections::HashMap;
use std::time::{Duration, Instant};

use clap::Parser;
use futures_util::{SinkExt, StreamExt};
use microswim::data::UltrasoundRun;
use microswim::estimate::Estimate;
use microswim::eval;
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;

#[derive(Debug, Parser)]
#[command(about = "Failover rehearsal client (see deploy/rehearse.sh)")]
struct Args {
    /// The proxy's base URL.
    #[arg(long)]
    proxy: String,
    /// `replica_id=pid` of every replica (the one serving the session is killed).
    #[arg(long, value_delimiter = ',')]
    pids: Vec<String>,
    /// `replica_id=host:port` of every replica (the ρ-fitting job is submitted to the one
    /// serving the session, directly).
    #[arg(long, value_delimiter = ',')]
    addrs: Vec<String>,
    /// Acknowledged frames before the kill.
    #[arg(long, default_value_t = 300)]
    kill_at: usize,
    /// Evaluations of the ρ-fitting job (enough that it still runs at the kill).
    #[arg(long, default_value_t = 400)]
    job_evaluations: usize,
    /// The recorded run (default: the vendored circle_default).
    #[arg(long)]
    run: Option<std::path::PathBuf>,
}

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// Frame `k` of `run` as a stream message (`seq = k`; the previous frame's input applied).
fn frame_msg(run: &UltrasoundRun, k: usize) -> String {
    let f = &run.frames[k];
    let u = &run.frames[k.saturating_sub(1)];
    let mut m = json!({"op": "frame", "seq": k, "t": f.t,
        "applied": {"force": u.force, "torque": u.torque}});
    for (name, v) in [("x", f.x), ("y", f.y), ("vx", f.vx), ("vy", f.vy)] {
        if let Some(v) = v {
            m[name] = json!(v);
        }
    }
    m.to_string()
}

/// True when the reply's time, state and NIS are bit-identical to the library's.
fn identical(reply: &Value, lib: &Estimate) -> bool {
    let e = &reply["estimate"];
    [
        (&reply["t"], lib.t),
        (&e["x"], lib.state[0]),
        (&e["vx"], lib.state[1]),
        (&e["y"], lib.state[2]),
        (&e["vy"], lib.state[3]),
        (&e["phi_unwrapped"], lib.state[4]),
        (&e["omega"], lib.state[5]),
        (&reply["diagnostics"]["nis"], lib.nis),
    ]
    .into_iter()
    .all(|(v, b)| v.as_f64().is_some_and(|a| a.to_bits() == b.to_bits()))
}

/// Connects the session's stream through the proxy; returns it and the replica serving it.
async fn connect(ws_url: &str) -> Result<(Ws, String), String> {
    let (ws, res) = tokio_tungstenite::connect_async(ws_url)
        .await
        .map_err(|e| e.to_string())?;
    let replica = res
        .headers()
        .get("x-microswim-replica")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("?")
        .to_string();
    Ok((ws, replica))
}

/// Sends frame `k` and waits for its answer.
async fn step(ws: &mut Ws, run: &UltrasoundRun, k: usize) -> Result<Value, String> {
    ws.send(Message::text(frame_msg(run, k)))
        .await
        .map_err(|e| e.to_string())?;
    loop {
        match tokio::time::timeout(Duration::from_secs(10), ws.next()).await {
            Ok(Some(Ok(Message::Text(t)))) => {
                return serde_json::from_str(t.as_str()).map_err(|e| e.to_string());
            }
            Ok(Some(Ok(Message::Close(c)))) => return Err(format!("closed: {c:?}")),
            Ok(Some(Ok(_))) => {}
            Ok(Some(Err(e))) => return Err(e.to_string()),
            Ok(None) => return Err("stream ended".into()),
            Err(_) => return Err("no answer in 10 s".into()),
        }
    }
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a = Args::parse();
    let addrs: HashMap<String, String> = a
        .addrs
        .iter()
        .map(|p| {
            let (name, addr) = p.split_once('=').ok_or("--addrs: name=host:port")?;
            Ok::<_, Box<dyn std::error::Error>>((name.to_string(), addr.to_string()))
        })
        .collect::<Result<_, _>>()?;
    let pids: HashMap<String, u32> = a
        .pids
        .iter()
        .map(|p| {
            let (name, pid) = p.split_once('=').ok_or("--pids: name=pid")?;
            Ok::<_, Box<dyn std::error::Error>>((name.to_string(), pid.parse()?))
        })
        .collect::<Result<_, _>>()?;
    let path = a
        .run
        .clone()
        .unwrap_or_else(|| microswim::data::golden_dir().join("circle_default.ultrasound.csv"));
    let run = UltrasoundRun::parse(&std::fs::read_to_string(&path)?)?;
    let (_, configs, init) = eval::default_setup(&run);
    let lib = eval::run_config(&run, &configs[0], &init)?;
    let n = run.frames.len();
    let http = reqwest::Client::new();
    let h = &run.header;
    let body = json!({
        "swimmer": {"mass": h.m, "inertia": h.i0, "xv1": h.xv1, "yv2": h.yv2,
            "nv3": h.nv3, "friction": h.friction, "friction_eps": h.friction_eps},
        "estimator": serde_json::to_value(&configs[0])?,
        "initial": serde_json::to_value(init)?,
    });
    let res = http
        .post(format!("{}/v1/sessions", a.proxy))
        .json(&body)
        .send()
        .await?;
    let created_by = res
        .headers()
        .get("x-microswim-replica")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("?")
        .to_string();
    if res.status() != 201 {
        return Err(format!(
            "creating the session: {} {}",
            res.status(),
            res.text().await?
        )
        .into());
    }
    let id = res.json::<Value>().await?["id"]
        .as_str()
        .ok_or("no id")?
        .to_string();
    let ws_url = format!(
        "{}/v1/sessions/{id}/stream",
        a.proxy.replacen("http", "ws", 1)
    );
    let (mut ws, owner) = connect(&ws_url).await?;
    println!("session {id}: created by {created_by}, streamed by {owner}");

    // A ρ-fitting job on the replica that is about to die.
    let dir = path
        .parent()
        .map(std::path::Path::to_path_buf)
        .unwrap_or_default();
    let camera = std::fs::read_to_string(dir.join("circle_default.camera.csv"))?;
    let owner_addr = addrs
        .get(&owner)
        .ok_or_else(|| format!("replica `{owner}` is not in --addrs"))?;
    let res = http
        .post(format!("http://{owner_addr}/v1/jobs/rho-optimization"))
        .json(&json!({
            "name": "rehearsal",
            "ultrasound_csv": std::fs::read_to_string(&path)?,
            "camera_csv": camera,
            "spec": {"optimizer": {"max_evaluations": a.job_evaluations, "max_wall_time": 600.0}},
        }))
        .send()
        .await?;
    if res.status() != 202 {
        return Err(format!("submitting the job: {} {}", res.status(), res.text().await?).into());
    }
    let job_id = res.json::<Value>().await?["id"]
        .as_str()
        .ok_or("no job id")?
        .to_string();
    let job_url = format!("{}/v1/jobs/{job_id}", a.proxy);
    let mut mismatches = 0usize;
    let mut acknowledged = 0usize;
    for k in 0..a.kill_at.min(n) {
        let r = step(&mut ws, &run, k).await?;
        if r["op"] != "estimate" {
            return Err(format!("frame {k}: {r}").into());
        }
        mismatches += usize::from(!identical(&r, &lib.estimates[k]));
        acknowledged += 1;
    }
    let before: Value = http.get(&job_url).send().await?.json().await?;
    if before["state"] != "running" || before["replica"] != owner.as_str() {
        return Err(format!(
            "the job should be running on {owner} at the kill (raise --job-evaluations): {before}"
        )
        .into());
    }
    let pid = *pids
        .get(&owner)
        .ok_or_else(|| format!("replica `{owner}` is not in --pids"))?;
    let status = std::process::Command::new("kill")
        .args(["-9", &pid.to_string()])
        .status()?;
    if !status.success() {
        return Err(format!("kill -9 {pid} failed").into());
    }
    let killed = Instant::now();
    println!("kill -9 {owner} (pid {pid}) after {acknowledged} acknowledged frames");
    drop(ws);

    // Reconnect through the proxy until a replica serves the session, then resume after the
    // last stored frame.
    let (mut ws, new_owner) = loop {
        match connect(&ws_url).await {
            Ok(c) => break c,
            Err(e) if killed.elapsed() < Duration::from_secs(30) => {
                note_once(&e);
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            Err(e) => return Err(format!("no replica took the session in 30 s: {e}").into()),
        }
    };
    let s: Value = http
        .get(format!("{}/v1/sessions/{id}", a.proxy))
        .send()
        .await?
        .json()
        .await?;
    let stored = s["frames"].as_u64().ok_or("no frame count")? as usize;
    let lost = acknowledged.saturating_sub(stored);
    let mut failover = None;
    for k in stored..n {
        let r = step(&mut ws, &run, k).await?;
        if r["op"] != "estimate" {
            return Err(format!("frame {k} after the failover: {r}").into());
        }
        failover.get_or_insert_with(|| killed.elapsed());
        mismatches += usize::from(!identical(&r, &lib.estimates[k]));
        acknowledged += 1;
    }
    ws.close(None).await.ok();

    // The stored recording: every frame, its estimate bit-identical.
    let nd = http
        .get(format!("{}/v1/recordings/{id}/export.ndjson", a.proxy))
        .send()
        .await?
        .text()
        .await?;
    let recorded: Vec<Value> = nd
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|v| v["type"] == "frame")
        .collect();
    let mut record_mismatches = usize::from(recorded.len() != n);
    for (k, f) in recorded.iter().enumerate().take(n) {
        let same = f["output"]["state"][0]
            .as_f64()
            .is_some_and(|x| x.to_bits() == lib.estimates[k].state[0].to_bits());
        record_mismatches += usize::from(!same || f["seq"] != k);
    }
    let failover = failover.unwrap_or_default().as_secs_f64();

    // The job: picked up by another replica once the dead one's heartbeat is stale.
    let job = loop {
        let j: Value = http.get(&job_url).send().await?.json().await?;
        if matches!(
            j["state"].as_str(),
            Some("succeeded" | "failed" | "cancelled")
        ) {
            break j;
        }
        if killed.elapsed() > Duration::from_secs(120) {
            return Err(format!("the job did not finish in 120 s after the kill: {j}").into());
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let job_replica = job["replica"].as_str().unwrap_or("?").to_string();
    let job_ok = job["state"] == "succeeded" && job_replica != owner;
    println!(
        "job {job_id}: {} on {job_replica} ({} evaluations), {:.1} s after the kill",
        job["state"],
        job["result"]["fit"]["evaluations"],
        killed.elapsed().as_secs_f64()
    );
    println!(
        "after the failover: {new_owner} resumed at frame {stored}; {} frames recorded; {mismatches} estimate(s) and {record_mismatches} recorded frame(s) differ from the uninterrupted run",
        recorded.len()
    );
    println!(
        "acknowledged {acknowledged}, lost {lost}, failover {failover:.2} s, job finished by replica {job_replica}"
    );
    if lost > 0 || mismatches > 0 || record_mismatches > 0 || !job_ok {
        return Err("the rehearsal failed".into());
    }
    Ok(())
}

/// Reconnection attempts fail while the proxy still tries the dead replica or the new one
/// waits for the lease: said once per distinct reason.
fn note_once(e: &str) {
    use std::sync::Mutex;
    static SEEN: Mutex<Vec<String>> = Mutex::new(Vec::new());
    let mut seen = SEEN.lock().unwrap_or_else(|p| p.into_inner());
    if !seen.iter().any(|s| s == e) {
        eprintln!("reconnecting: {e}");
        seen.push(e.to_string());
    }
}
