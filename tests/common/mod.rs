//! Shared helpers of the integration tests: boot the real server on 127.0.0.1:0, talk to it
//! with reqwest and tokio-tungstenite, and check bodies against the OpenAPI schemas.
#![allow(dead_code)]

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use microswim::app::{AppState, Application};
use microswim::config::ServiceConfig;
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;

/// A running server.
pub struct TestApp {
    pub addr: SocketAddr,
    pub client: reqwest::Client,
    pub state: AppState,
    handle: tokio::task::JoinHandle<std::io::Result<()>>,
}

/// Test defaults: loopback, port 0, short grace, no store (memory only; the durable tests
/// use [`config_with_store`]).
pub fn config() -> ServiceConfig {
    ServiceConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        shutdown_grace_secs: 3.0,
        db_path: None,
        ..ServiceConfig::default()
    }
}

/// [`config`] with the store at `db`.
pub fn config_with_store(db: &std::path::Path) -> ServiceConfig {
    ServiceConfig {
        db_path: Some(db.to_path_buf()),
        ..config()
    }
}

/// A WebSocket client connection.
pub type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// Boots the server.
pub async fn spawn(cfg: ServiceConfig) -> TestApp {
    TestApp::run(Application::build(cfg).await.unwrap()).await
}

impl TestApp {
    /// Runs a built application and waits until it is ready.
    pub async fn run(app: Application) -> TestApp {
        let addr = app.local_addr().unwrap();
        let state = app.state().clone();
        let handle = tokio::spawn(app.run_until_stopped(std::future::pending()));
        let t = TestApp {
            addr,
            client: reqwest::Client::new(),
            state,
            handle,
        };
        t.wait_ready().await;
        t
    }

    /// Waits until `/readyz` answers 200 (a store's open sessions are rebuilt in the
    /// background after the start; `/v1` answers 503 `restoring` until then).
    pub async fn wait_ready(&self) {
        let deadline = std::time::Instant::now() + Duration::from_secs(60);
        loop {
            let r = self.client.get(self.url("/readyz")).send().await;
            if r.is_ok_and(|r| r.status() == 200) {
                return;
            }
            assert!(std::time::Instant::now() < deadline, "not ready in 60 s");
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    pub fn ws_url(&self, path: &str) -> String {
        format!("ws://{}{path}", self.addr)
    }

    /// Shuts down and waits for the server to finish.
    pub async fn stop(self) {
        self.state.begin_shutdown();
        tokio::time::timeout(Duration::from_secs(10), self.handle)
            .await
            .expect("server did not stop")
            .unwrap()
            .unwrap();
    }

    /// POST /v1/sessions with `body`: the response, whatever its status.
    pub async fn create_response(&self, body: &Value) -> reqwest::Response {
        self.client
            .post(self.url("/v1/sessions"))
            .json(body)
            .send()
            .await
            .unwrap()
    }

    /// Creates a session (asserting 201) and returns its id.
    pub async fn create(&self, body: Value) -> String {
        let res = self.create_response(&body).await;
        let status = res.status();
        let v: Value = res.json().await.unwrap();
        assert_eq!(status, 201, "{v}");
        v["id"].as_str().unwrap().to_string()
    }

    /// GET a session (asserting 200).
    pub async fn session(&self, id: &str) -> Value {
        let res = self
            .client
            .get(self.url(&format!("/v1/sessions/{id}")))
            .send()
            .await
            .unwrap();
        assert_eq!(res.status(), 200);
        res.json().await.unwrap()
    }

    /// POST a raw body to the measurements endpoint; returns (status, content type, body).
    pub async fn post_raw(&self, id: &str, body: &str) -> (u16, String, Value) {
        let res = self
            .client
            .post(self.url(&format!("/v1/sessions/{id}/measurements")))
            .header("content-type", "application/json")
            .body(body.to_string())
            .send()
            .await
            .unwrap();
        let status = res.status().as_u16();
        let ct = res
            .headers()
            .get("content-type")
            .map(|v| v.to_str().unwrap().to_string())
            .unwrap_or_default();
        let v = res.json().await.unwrap_or(Value::Null);
        (status, ct, v)
    }

    /// POST JSON frames.
    pub async fn post(&self, id: &str, body: Value) -> (u16, String, Value) {
        self.post_raw(id, &body.to_string()).await
    }

    /// Opens the stream of a session.
    pub async fn ws(&self, id: &str) -> Ws {
        let (ws, _) =
            tokio_tungstenite::connect_async(self.ws_url(&format!("/v1/sessions/{id}/stream")))
                .await
                .unwrap();
        ws
    }

    /// The body of GET `path` as text, whatever its status.
    pub async fn get_text(&self, path: &str) -> String {
        self.client
            .get(self.url(path))
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap()
    }

    /// GET `path` as JSON (whatever the status).
    pub async fn get_json(&self, path: &str) -> Value {
        self.client
            .get(self.url(path))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap()
    }

    /// The metrics text.
    pub async fn metrics(&self) -> String {
        self.get_text("/metrics").await
    }
}

/// POST a ρ-fitting job; returns (status, body) (a refusal is problem+json).
pub async fn submit_job(app: &TestApp, body: &Value) -> (u16, Value) {
    let res = app
        .client
        .post(app.url("/v1/jobs/rho-optimization"))
        .json(body)
        .send()
        .await
        .unwrap();
    let status = res.status().as_u16();
    if status >= 400 {
        let ct = res.headers()["content-type"].to_str().unwrap().to_string();
        assert_eq!(ct, "application/problem+json");
    }
    (status, res.json().await.unwrap())
}

/// GET a job (asserting 200).
pub async fn job(app: &TestApp, id: &str) -> Value {
    let res = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}")))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    res.json().await.unwrap()
}

/// Cancels a job with `POST /v1/jobs/{id}/cancel` (asserting 202).
pub async fn cancel_job(app: &TestApp, id: &str) -> Value {
    let res = app
        .client
        .post(app.url(&format!("/v1/jobs/{id}/cancel")))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 202);
    res.json().await.unwrap()
}

/// Polls job `id` until `done` holds, at most `timeout`.
pub async fn wait_for_job(
    app: &TestApp,
    id: &str,
    timeout: Duration,
    done: impl Fn(&Value) -> bool,
) -> Value {
    let t0 = Instant::now();
    loop {
        let j = job(app, id).await;
        if done(&j) {
            return j;
        }
        assert!(
            t0.elapsed() < timeout,
            "job did not get there in {timeout:?}: {j}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Creates a session on the server at `addr` (`host:port`, another process) with `body`
/// (asserting 201); returns its id.
pub async fn create_at(addr: &str, body: &Value) -> String {
    let res = reqwest::Client::new()
        .post(format!("http://{addr}/v1/sessions"))
        .json(body)
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 201);
    res.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string()
}

/// Opens the stream of session `id` on the server at `addr`.
pub async fn stream_at(addr: &str, id: &str) -> Ws {
    tokio_tungstenite::connect_async(format!("ws://{addr}/v1/sessions/{id}/stream"))
        .await
        .unwrap()
        .0
}

/// Sends a JSON text message.
pub async fn send(ws: &mut Ws, v: Value) {
    ws.send(Message::text(v.to_string())).await.unwrap();
}

/// The next message other than a ping or pong, binary or text, within 10 s.
pub async fn next_message(ws: &mut Ws) -> Message {
    loop {
        let m = tokio::time::timeout(Duration::from_secs(10), ws.next())
            .await
            .expect("no message within 10 s")
            .expect("stream ended")
            .expect("websocket error");
        if !matches!(m, Message::Ping(_) | Message::Pong(_)) {
            return m;
        }
    }
}

/// The next text message as JSON (answering pings on the way), within 10 s.
pub async fn recv(ws: &mut Ws) -> Value {
    match next_message(ws).await {
        Message::Text(t) => serde_json::from_str(t.as_str()).unwrap(),
        other => panic!("unexpected message {other:?}"),
    }
}

/// Reads until a close frame arrives; returns its code.
pub async fn close_code(ws: &mut Ws) -> Option<u16> {
    loop {
        match tokio::time::timeout(Duration::from_secs(10), ws.next()).await {
            Err(_) => panic!("no close within 10 s"),
            Ok(None) => return None,
            Ok(Some(Err(e))) => panic!("websocket error before close: {e}"),
            Ok(Some(Ok(Message::Close(f)))) => return f.map(|f| u16::from(f.code)),
            Ok(Some(Ok(_))) => continue,
        }
    }
}

/// A frame at `t` with both positions near the field-of-view centre (a deterministic
/// micrometre jitter: exactly repeated values would be flagged as a frozen tracker).
pub fn frame(t: f64) -> Value {
    let (jx, jy) = ((t * 37.0).sin() * 2e-6, (t * 53.0).cos() * 2e-6);
    json!({"t": t, "x": 3.645e-3 + jx, "y": 3.645e-3 + jy})
}

/// The session's state to compare before/after a refused request.
pub fn state_of(session: &Value) -> (Value, Value) {
    (session["frames"].clone(), session["latest"].clone())
}

/// The generated OpenAPI document.
pub fn spec() -> Value {
    serde_json::from_str(&microswim::api::openapi_json()).unwrap()
}

/// Checks `value` against `#/components/schemas/<name>` (a strict subset of JSON Schema:
/// `$ref`, `type` (incl. arrays with "null"), `properties` + `required` (undeclared
/// properties are errors), `items`, `prefixItems`, `enum`, `oneOf`, `allOf`).
pub fn validate(spec: &Value, name: &str, value: &Value) -> Result<(), String> {
    let schema = json!({"$ref": format!("#/components/schemas/{name}")});
    check(spec, &schema, value, "$")
}

fn check(spec: &Value, s: &Value, v: &Value, at: &str) -> Result<(), String> {
    if let Some(r) = s.get("$ref").and_then(Value::as_str) {
        let name = r.trim_start_matches("#/components/schemas/");
        let target = &spec["components"]["schemas"][name];
        if target.is_null() {
            return Err(format!("{at}: dangling {r}"));
        }
        return check(spec, target, v, at);
    }
    if let Some(all) = s.get("allOf").and_then(Value::as_array) {
        // allOf with object parts: merge properties, then check once (undeclared = error).
        let mut merged = json!({"type": "object", "properties": {}, "required": []});
        merge_all_of(spec, all, &mut merged);
        return check(spec, &merged, v, at);
    }
    if let Some(one) = s.get("oneOf").and_then(Value::as_array) {
        let results: Vec<_> = one.iter().map(|o| check(spec, o, v, at)).collect();
        let ok = results.iter().filter(|r| r.is_ok()).count();
        return match ok {
            1 => Ok(()),
            0 => Err(format!(
                "{at}: matches no oneOf alternative ({:?}): {v}",
                results
                    .iter()
                    .filter_map(|r| r.as_ref().err())
                    .collect::<Vec<_>>()
            )),
            _ if v.is_null() => Ok(()),
            n => Err(format!("{at}: matches {n} oneOf alternatives")),
        };
    }
    if let Some(e) = s.get("enum").and_then(Value::as_array)
        && !e.contains(v)
    {
        return Err(format!("{at}: {v} not in {e:?}"));
    }
    if let Some(t) = s.get("type") {
        let types: Vec<&str> = match t {
            Value::String(t) => vec![t.as_str()],
            Value::Array(a) => a.iter().filter_map(Value::as_str).collect(),
            _ => vec![],
        };
        let actual = match v {
            Value::Null => "null",
            Value::Bool(_) => "boolean",
            Value::Number(n) if n.is_i64() || n.is_u64() => "integer",
            Value::Number(_) => "number",
            Value::String(_) => "string",
            Value::Array(_) => "array",
            Value::Object(_) => "object",
        };
        let ok = types.contains(&actual) || (actual == "integer" && types.contains(&"number"));
        if !ok {
            return Err(format!("{at}: {actual} is not {types:?}"));
        }
    }
    match v {
        Value::Object(map) => {
            let props = s.get("properties").and_then(Value::as_object);
            if let Some(req) = s.get("required").and_then(Value::as_array) {
                for r in req.iter().filter_map(Value::as_str) {
                    if !map.contains_key(r) {
                        return Err(format!("{at}: missing required `{r}`"));
                    }
                }
            }
            if let Some(props) = props {
                for (k, val) in map {
                    let ps = props
                        .get(k)
                        .ok_or_else(|| format!("{at}: undeclared property `{k}`"))?;
                    check(spec, ps, val, &format!("{at}.{k}"))?;
                }
            }
        }
        Value::Array(items) => {
            if let Some(prefix) = s.get("prefixItems").and_then(Value::as_array) {
                for (i, (ps, item)) in prefix.iter().zip(items).enumerate() {
                    check(spec, ps, item, &format!("{at}[{i}]"))?;
                }
            } else if let Some(is) = s.get("items") {
                for (i, item) in items.iter().enumerate() {
                    check(spec, is, item, &format!("{at}[{i}]"))?;
                }
            }
        }
        _ => {}
    }
    Ok(())
}

fn merge_all_of(spec: &Value, parts: &[Value], merged: &mut Value) {
    for part in parts {
        let part = resolve(spec, part);
        if let Some(nested) = part.get("allOf").and_then(Value::as_array) {
            merge_all_of(spec, nested, merged);
        }
        if let Some(p) = part.get("properties").and_then(Value::as_object) {
            for (k, ps) in p {
                merged["properties"][k] = ps.clone();
            }
        }
        if let Some(r) = part.get("required").and_then(Value::as_array) {
            merged["required"]
                .as_array_mut()
                .unwrap()
                .extend(r.iter().cloned());
        }
    }
}

fn resolve<'a>(spec: &'a Value, s: &'a Value) -> &'a Value {
    match s.get("$ref").and_then(Value::as_str) {
        Some(r) => resolve(
            spec,
            &spec["components"]["schemas"][r.trim_start_matches("#/components/schemas/")],
        ),
        None => s,
    }
}

/// A golden run's file, from [`microswim::data::golden_dir`] (`tests/data`, or
/// `$MICROSWIM_SHARED/data` when that is set).
pub fn shared_data(name: &str) -> String {
    let path = microswim::data::golden_dir().join(name);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The `POST /v1/sessions` body of a recorded run with estimator `cfg` (as `microswim
/// estimate` sets it up: the header's swimmer, the run's initial state).
pub fn run_session_body(
    run: &microswim::data::UltrasoundRun,
    cfg: &microswim::estimate::EstimatorConfig,
    init: &microswim::estimate::InitialState,
) -> Value {
    let h = &run.header;
    json!({
        "swimmer": {"mass": h.m, "inertia": h.i0, "xv1": h.xv1, "yv2": h.yv2,
            "nv3": h.nv3, "friction": h.friction, "friction_eps": h.friction_eps},
        "estimator": serde_json::to_value(cfg).unwrap(),
        "initial": serde_json::to_value(init).unwrap(),
    })
}

/// Frame `k` of a recorded run as a WebSocket `frame` message with `seq = k`; the input of
/// frame k − 1 is what acted over (t_{k−1}, t_k] (zero-order hold), sent as `applied`.
pub fn run_frame_msg(run: &microswim::data::UltrasoundRun, k: usize) -> Value {
    let f = &run.frames[k];
    let u = &run.frames[k.saturating_sub(1)];
    let mut msg = json!({"op": "frame", "seq": k, "t": f.t,
        "applied": {"force": u.force, "torque": u.torque}});
    for (name, v) in [("x", f.x), ("y", f.y), ("vx", f.vx), ("vy", f.vy)] {
        if let Some(v) = v {
            msg[name] = json!(v);
        }
    }
    msg
}

/// Asserts a reply's estimate is bit-identical to the library's.
pub fn assert_bit_identical(reply: &Value, lib: &microswim::estimate::Estimate, k: usize) {
    let e = &reply["estimate"];
    let got = |v: &Value| {
        v.as_f64()
            .unwrap_or_else(|| panic!("frame {k}: not a number in {reply}"))
    };
    let pairs = [
        (got(&reply["t"]), lib.t),
        (got(&e["x"]), lib.state[0]),
        (got(&e["vx"]), lib.state[1]),
        (got(&e["y"]), lib.state[2]),
        (got(&e["vy"]), lib.state[3]),
        (got(&e["phi_unwrapped"]), lib.state[4]),
        (got(&e["omega"]), lib.state[5]),
        (got(&reply["diagnostics"]["nis"]), lib.nis),
    ];
    for (i, (a, b)) in pairs.into_iter().enumerate() {
        assert_eq!(
            a.to_bits(),
            b.to_bits(),
            "frame {k} component {i}: {a} vs {b}"
        );
    }
}

/// Starts the `microswim` binary (`serve` on a free port, JSON logs) in `dir`, whose
/// `microswim.db` is its default store, with `extra` flags; returns the child and its address
/// (read from the `listening` log line) once it is ready (after the `ready: restore finished`
/// line when the `listening` line announced sessions to restore).
pub fn serve_binary(
    bin: &str,
    dir: &std::path::Path,
    extra: &[&str],
) -> (std::process::Child, String) {
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};
    let mut child = Command::new(bin)
        .args(["serve", "--listen", "127.0.0.1:0", "--log-format", "json"])
        .args(extra)
        .env_remove("MICROSWIM_CONFIG")
        .env_remove("MICROSWIM_LISTEN")
        .env_remove("MICROSWIM_DB_PATH")
        .env_remove("MICROSWIM_DB_URL")
        .current_dir(dir)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut addr = None;
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let Ok(v) = serde_json::from_str::<Value>(&line) else {
                continue;
            };
            if v["message"] == "listening" {
                let a = v["addr"].as_str().unwrap().to_string();
                if v["restoring"].as_u64().unwrap_or(0) == 0 {
                    let _ = tx.send(a);
                } else {
                    addr = Some(a);
                }
            } else if v["message"] == "ready: restore finished"
                && let Some(a) = addr.take()
            {
                let _ = tx.send(a);
            }
        }
    });
    let addr = rx
        .recv_timeout(Duration::from_secs(60))
        .expect("no `listening` (and `ready: restore finished`) log line");
    (child, addr)
}
