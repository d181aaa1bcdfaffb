//! Tenants, roles and keys, end to end on the real server: every route of
//! `openapi/openapi.json` × {no key, another tenant's key, a viewer writing, a revoked key}
//! is refused with the right status and changes nothing; quotas, rates and the start-up
//! policy.

mod common;

use std::time::Duration;

use common::{TestApp, config_with_store, spawn};
use microswim::auth::{ApiToken, AuthMode};
use microswim::config::ServiceConfig;
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

/// A server requiring keys, with a bootstrap admin key and the store in `dir`.
async fn secured(
    dir: &std::path::Path,
    tune: impl FnOnce(&mut ServiceConfig),
) -> (TestApp, String) {
    let admin = ApiToken::generate().unwrap();
    let mut cfg = ServiceConfig {
        auth: AuthMode::Required,
        bootstrap_key: Some(admin.clone()),
        auth_failures_per_min: 1e6,
        tenant_requests_per_sec: 1e6,
        ..config_with_store(&dir.join("auth.db"))
    };
    tune(&mut cfg);
    (spawn(cfg).await, admin.reveal())
}

/// A request with `key` (if any).
async fn call(
    app: &TestApp,
    method: &str,
    path: &str,
    key: Option<&str>,
    body: Option<&Value>,
) -> (u16, reqwest::header::HeaderMap, Value) {
    let method = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
    let mut req = app.client.request(method, app.url(path));
    if let Some(k) = key {
        req = req.bearer_auth(k);
    }
    if let Some(b) = body {
        req = req.json(b);
    }
    let res = req.send().await.unwrap();
    let status = res.status().as_u16();
    let headers = res.headers().clone();
    let text = res.text().await.unwrap();
    (
        status,
        headers,
        serde_json::from_str(&text).unwrap_or(Value::String(text)),
    )
}

async fn new_key(app: &TestApp, admin: &str, tenant: &str, role: &str) -> (String, String) {
    let (s, _, b) = call(
        app,
        "POST",
        "/v1/keys",
        Some(admin),
        Some(&json!({"tenant": tenant, "role": role, "label": "test"})),
    )
    .await;
    assert_eq!(s, 201, "{b}");
    let token = b["token"].as_str().unwrap().to_string();
    assert!(token.starts_with("msk_"));
    (b["id"].as_str().unwrap().to_string(), token)
}

/// What a tenant holds, as its admin sees it (volatile fields left out).
async fn snapshot(app: &TestApp, admin: &str, session: &str) -> Value {
    let (_, _, s) = call(
        app,
        "GET",
        &format!("/v1/sessions/{session}"),
        Some(admin),
        None,
    )
    .await;
    let (_, _, sessions) = call(app, "GET", "/v1/sessions", Some(admin), None).await;
    let (_, _, jobs) = call(app, "GET", "/v1/jobs", Some(admin), None).await;
    let (_, _, recs) = call(app, "GET", "/v1/recordings", Some(admin), None).await;
    let (_, _, keys) = call(app, "GET", "/v1/keys", Some(admin), None).await;
    let ids = |v: &Value, list: &str| -> Vec<Value> {
        let mut out: Vec<Value> = v[list]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| {
                json!([
                    x["id"],
                    x["state"],
                    x["frames"],
                    x["closed_at_ms"],
                    x["revoked_at_ms"]
                ])
            })
            .collect();
        out.sort_by_key(|x| x.to_string());
        out
    };
    json!({
        "session": [s["frames"], s["resets"], s["latest"], s["estimator"]],
        "sessions": ids(&sessions, "sessions"),
        "jobs": ids(&jobs, "jobs"),
        "recordings": ids(&recs, "recordings"),
        "keys": ids(&keys, "keys"),
    })
}

fn operations() -> Vec<(String, String)> {
    let doc: Value = serde_json::from_str(
        &std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json"))
            .unwrap(),
    )
    .unwrap();
    let mut ops = Vec::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for m in ["get", "post", "put", "patch", "delete"] {
            if item.get(m).is_some() {
                ops.push((m.to_uppercase(), path.clone()));
            }
        }
    }
    ops
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_route_refuses_the_wrong_caller_and_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (app, admin) = secured(dir.path(), |_| {}).await;
    let admin = admin.as_str();
    let (_, op_a) = new_key(&app, admin, "lab-a", "operator").await;
    let (_, op_b) = new_key(&app, admin, "lab-b", "operator").await;
    let (viewer_id, viewer_a) = new_key(&app, admin, "lab-a", "viewer").await;
    let (revoked_id, revoked) = new_key(&app, admin, "lab-a", "operator").await;
    let (s, _, _) = call(
        &app,
        "DELETE",
        &format!("/v1/keys/{revoked_id}"),
        Some(admin),
        None,
    )
    .await;
    assert_eq!(s, 200);

    // Tenant a's resources: a session with frames (so a recording), a finished replay job.
    let (s, _, created) = call(
        &app,
        "POST",
        "/v1/sessions",
        Some(&op_a),
        Some(&json!({"estimator": {"kind": "sdc"}})),
    )
    .await;
    assert_eq!(s, 201, "{created}");
    let sid = created["id"].as_str().unwrap().to_string();
    for i in 1..=5 {
        let frame = json!({"t": i as f64 / 30.0, "x": 3.6e-3, "y": 1.7e-3});
        let (s, _, b) = call(
            &app,
            "POST",
            &format!("/v1/sessions/{sid}/measurements"),
            Some(&op_a),
            Some(&frame),
        )
        .await;
        assert_eq!(s, 200, "{b}");
    }
    let (s, _, job) = call(
        &app,
        "POST",
        "/v1/jobs/replay",
        Some(&op_a),
        Some(&json!({"recording": sid})),
    )
    .await;
    assert_eq!(s, 202, "{job}");
    let jid = job["id"].as_str().unwrap().to_string();
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    loop {
        let (_, _, j) = call(&app, "GET", &format!("/v1/jobs/{jid}"), Some(&op_a), None).await;
        if j["state"] == "succeeded" {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "{j}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // The operator of tenant a sees its own; b sees none of it.
    let (s, _, _) = call(
        &app,
        "GET",
        &format!("/v1/sessions/{sid}"),
        Some(&op_a),
        None,
    )
    .await;
    assert_eq!(s, 200);

    let before = snapshot(&app, admin, &sid).await;
    let fill = |path: &str| {
        let id = if path.starts_with("/v1/jobs/") {
            jid.clone()
        } else if path.starts_with("/v1/keys/") {
            viewer_id.clone()
        } else {
            sid.clone()
        };
        path.replace("{id}", &id)
    };
    let body_for = |path: &str| -> Option<Value> {
        Some(match path {
            "/v1/sessions" => json!({}),
            "/v1/sessions/{id}/measurements" => json!({"t": 10.0, "x": 3.6e-3, "y": 1.7e-3}),
            "/v1/sessions/{id}/reset" => json!({}),
            "/v1/sessions/{id}/rho" => json!({"rho": [0.2, 0.2, 0.2, 0.2, 0.2]}),
            "/v1/jobs/replay" => json!({"recording": sid}),
            "/v1/jobs/rho-optimization" => json!({"recording": sid, "camera_csv": "t,x,y\n"}),
            "/v1/keys" => json!({"tenant": "lab-z", "role": "admin"}),
            _ => return None,
        })
    };
    // Open: probes, the document, and the dashboard page (it asks for a key for its data).
    let open = ["/", "/healthz", "/readyz", "/openapi.json"];
    let (mut attempts, mut refused) = (0u32, 0u32);
    let mut failures = Vec::new();
    for (method, path) in operations() {
        let url = fill(&path);
        let body = if method == "POST" {
            body_for(&path)
        } else {
            None
        };
        // What the gate counts as a write (microswim::auth::writes): watching and getting a
        // ticket only read.
        let writes = microswim::auth::writes(method == "GET", path.ends_with("/stream"), &path);
        let resource = path.contains("{id}");
        let admin_only = path.starts_with("/v1/keys") || path == "/metrics";
        if open.contains(&path.as_str()) {
            let (s, _, _) = call(&app, &method, &url, None, None).await;
            assert_eq!(s, 200, "{method} {path} is open");
            continue;
        }
        // (case, key, expected status; None = allowed, checked below)
        let mut cases: Vec<(&str, Option<&str>, Option<u16>)> = vec![
            ("no key", None, Some(401)),
            ("revoked key", Some(&revoked), Some(401)),
        ];
        if admin_only {
            cases.push(("another tenant's operator", Some(&op_b), Some(403)));
        } else if resource {
            cases.push(("another tenant's operator", Some(&op_b), Some(404)));
        } else if !writes {
            cases.push(("another tenant's operator (list)", Some(&op_b), None));
        }
        if writes || admin_only {
            cases.push(("viewer", Some(&viewer_a), Some(403)));
        }
        for (case, key, expected) in cases {
            attempts += 1;
            let status = if path.ends_with("/stream") {
                // A real upgrade: the gate sees the Upgrade header.
                let mut req = app.ws_url(&url).into_client_request().unwrap();
                if let Some(k) = key {
                    req.headers_mut()
                        .insert("authorization", format!("Bearer {k}").parse().unwrap());
                }
                match tokio_tungstenite::connect_async(req).await {
                    Ok(_) => 101,
                    Err(tokio_tungstenite::tungstenite::Error::Http(r)) => r.status().as_u16(),
                    Err(e) => panic!("{e}"),
                }
            } else {
                let (s, headers, b) = call(&app, &method, &url, key, body.as_ref()).await;
                if s == 401 {
                    assert!(headers.get("www-authenticate").is_some(), "{method} {path}");
                    assert_eq!(b["type"], "urn:microswim:problem:unauthorized", "{b}");
                }
                if expected.is_none() {
                    // A list: 200, none of tenant a's items.
                    let text = b.to_string();
                    if s != 200 || text.contains(&sid) || text.contains(&jid) {
                        failures.push(format!("{case}: {method} {path} -> {s} leaks {text}"));
                    } else {
                        refused += 1;
                    }
                    continue;
                }
                s
            };
            if Some(status) == expected {
                refused += 1;
            } else {
                failures.push(format!(
                    "{case}: {method} {path} -> {status}, expected {expected:?}"
                ));
            }
        }
    }
    let after = snapshot(&app, admin, &sid).await;
    println!(
        "cross-tenant, wrong-role, missing and revoked keys: {attempts} attempts, {refused} refused"
    );
    assert!(failures.is_empty(), "{failures:#?}");
    assert_eq!(refused, attempts);
    assert!(attempts >= 60, "{attempts}");
    assert_eq!(before, after, "a refused request changed something");
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn quotas_rates_and_tickets() {
    let dir = tempfile::tempdir().unwrap();
    let (app, admin) = secured(dir.path(), |c| {
        c.tenant_max_sessions = 2;
        c.auth_failures_per_min = 6.0;
    })
    .await;
    let (_, op) = new_key(&app, &admin, "lab-q", "operator").await;
    let (_, viewer) = new_key(&app, &admin, "lab-q", "viewer").await;
    for _ in 0..2 {
        let (s, _, _) = call(&app, "POST", "/v1/sessions", Some(&op), Some(&json!({}))).await;
        assert_eq!(s, 201);
    }
    let (s, h, b) = call(&app, "POST", "/v1/sessions", Some(&op), Some(&json!({}))).await;
    assert_eq!(
        (s, b["type"].as_str()),
        (429, Some("urn:microswim:problem:tenant-quota")),
        "{b}"
    );
    assert!(h.get("retry-after").is_some());
    // Another tenant is not affected by lab-q's quota.
    let (s, _, _) = call(&app, "POST", "/v1/sessions", Some(&admin), Some(&json!({}))).await;
    assert_eq!(s, 201);

    // A ticket opens the stream once, without a header; a viewer's ticket opens only the
    // read-only watch.
    let (_, _, list) = call(&app, "GET", "/v1/sessions", Some(&op), None).await;
    let sid = list["sessions"][0]["id"].as_str().unwrap().to_string();
    let ticket_path = format!("/v1/sessions/{sid}/stream-ticket");
    let (s, _, vt) = call(&app, "POST", &ticket_path, Some(&viewer), None).await;
    assert_eq!(s, 201, "{vt}");
    let url = app.ws_url(&format!(
        "/v1/sessions/{sid}/stream?ticket={}",
        vt["ticket"].as_str().unwrap()
    ));
    match tokio_tungstenite::connect_async(&url).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => assert_eq!(r.status(), 403),
        other => panic!(
            "a viewer's ticket opened the stream: {:?}",
            other.map(|_| ())
        ),
    }
    let (_, _, vt) = call(&app, "POST", &ticket_path, Some(&viewer), None).await;
    let url = app.ws_url(&format!(
        "/v1/sessions/{sid}/watch?ticket={}",
        vt["ticket"].as_str().unwrap()
    ));
    let (watcher, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
    drop(watcher);
    let (s, _, t) = call(
        &app,
        "POST",
        &format!("/v1/sessions/{sid}/stream-ticket"),
        Some(&op),
        None,
    )
    .await;
    assert_eq!(s, 201, "{t}");
    let url = app.ws_url(t["url"].as_str().unwrap());
    let (mut ws, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
    common::send(
        &mut ws,
        json!({"op": "frame", "seq": 1, "t": 0.1, "x": 3.6e-3, "y": 1.7e-3}),
    )
    .await;
    assert_eq!(common::recv(&mut ws).await["op"], "estimate");
    drop(ws);
    tokio::time::sleep(Duration::from_millis(100)).await;
    match tokio_tungstenite::connect_async(&url).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => assert_eq!(r.status(), 401),
        other => panic!("a spent ticket opened a stream: {:?}", other.map(|_| ())),
    }

    // Failed authentications: 6 per minute per address (the spent ticket was one), then 429
    // even with a good key.
    let mut statuses = Vec::new();
    for _ in 0..6 {
        statuses.push(
            call(&app, "GET", "/v1/sessions", Some("msk_nope"), None)
                .await
                .0,
        );
    }
    assert_eq!(statuses, [401, 401, 401, 401, 401, 429]);
    let (s, h, _) = call(&app, "GET", "/v1/sessions", Some(&op), None).await;
    assert_eq!(s, 429);
    assert!(h.get("retry-after").is_some());
    // Health stays open.
    assert_eq!(call(&app, "GET", "/healthz", None, None).await.0, 200);
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tenant_request_rate_answers_429_with_retry_after() {
    let dir = tempfile::tempdir().unwrap();
    let (app, admin) = secured(dir.path(), |c| c.tenant_requests_per_sec = 5.0).await;
    let mut statuses = Vec::new();
    for _ in 0..12 {
        statuses.push(
            call(&app, "GET", "/v1/sessions", Some(&admin), None)
                .await
                .0,
        );
    }
    // A burst of twice the rate, then 429.
    assert!(statuses[..10].iter().all(|s| *s == 200), "{statuses:?}");
    assert_eq!(statuses[11], 429, "{statuses:?}");
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keys_made_by_the_command_line_work_and_revocation_takes_effect() {
    let dir = tempfile::tempdir().unwrap();
    let (app, admin) = secured(dir.path(), |_| {}).await;
    // The command's view of the same store file, as `microswim keys create` uses it.
    let file = microswim::store::KeyFile::open(&dir.path().join("auth.db")).unwrap();
    let token = ApiToken::generate().unwrap();
    let rec = microswim::auth::KeyRecord::new(
        &token,
        "lab-cli".parse().unwrap(),
        microswim::auth::Role::Operator,
        "cli".into(),
        1,
    );
    file.insert_key(&rec).unwrap();
    let key = token.reveal();
    let wait_for = |want: u16| {
        let (app, key) = (&app, key.clone());
        async move {
            let deadline = std::time::Instant::now() + Duration::from_secs(10);
            loop {
                let s = call(app, "GET", "/v1/sessions", Some(&key), None).await.0;
                if s == want {
                    return;
                }
                assert!(
                    std::time::Instant::now() < deadline,
                    "still {s}, want {want}"
                );
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    };
    wait_for(200).await;
    file.revoke_key(token.id(), 2).unwrap();
    wait_for(401).await;
    // The admin lists it as revoked, without any secret.
    let (_, _, keys) = call(&app, "GET", "/v1/keys", Some(&admin), None).await;
    let text = keys.to_string();
    assert!(
        text.contains(token.id().as_str()) && !text.contains(&key[21..]),
        "{text}"
    );
    app.stop().await;
}

#[tokio::test]
async fn start_up_policy() {
    use microswim::app::Application;
    let dir = tempfile::tempdir().unwrap();
    let base = config_with_store(&dir.path().join("p.db"));
    // Loopback, no keys, auto: open.
    let app = Application::build(base.clone()).await.unwrap();
    assert_eq!(app.state().gate.access(), microswim::auth::Access::Open);
    drop(app);
    // Another address, no keys, auto: refuses to start, saying how to fix it.
    let exposed = ServiceConfig {
        listen: "0.0.0.0:0".parse().unwrap(),
        ..base.clone()
    };
    let e = Application::build(exposed.clone())
        .await
        .unwrap_err()
        .to_string();
    assert!(e.contains("--auth off") && e.contains("keys create"), "{e}");
    // Unless auth is off explicitly.
    let off = ServiceConfig {
        auth: AuthMode::Off,
        ..exposed
    };
    let app = Application::build(off).await.unwrap();
    assert_eq!(app.state().gate.access(), microswim::auth::Access::Open);
}
