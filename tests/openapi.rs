//! OpenAPI drift: the committed `openapi/openapi.json` must equal what the code generates.
//! Regenerate with `MICROSWIM_UPDATE_OPENAPI=1 cargo test --test openapi`.

mod common;

const PATH: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json");

#[test]
fn committed_spec_matches_the_code() {
    let generated = microswim::api::openapi_json();
    if std::env::var("MICROSWIM_UPDATE_OPENAPI").is_ok_and(|v| v == "1") {
        std::fs::write(PATH, &generated).unwrap();
        eprintln!("wrote {PATH}");
        return;
    }
    let committed = std::fs::read_to_string(PATH).unwrap_or_else(|e| {
        panic!("{PATH}: {e}; generate it with MICROSWIM_UPDATE_OPENAPI=1 cargo test --test openapi")
    });
    assert!(
        committed == generated,
        "openapi/openapi.json differs from the code; regenerate with \
         MICROSWIM_UPDATE_OPENAPI=1 cargo test --test openapi and review the diff"
    );
}

#[test]
fn spec_is_openapi_3_1_and_documents_every_route() {
    let spec: serde_json::Value = serde_json::from_str(&microswim::api::openapi_json()).unwrap();
    assert!(spec["openapi"].as_str().unwrap().starts_with("3.1"));
    let paths = spec["paths"].as_object().unwrap();
    for (path, method) in [
        ("/v1/sessions", "post"),
        ("/v1/sessions", "get"),
        ("/v1/sessions/{id}", "get"),
        ("/v1/sessions/{id}", "delete"),
        ("/v1/sessions/{id}/reset", "post"),
        ("/v1/sessions/{id}/measurements", "post"),
        ("/v1/sessions/{id}/stream", "get"),
        ("/healthz", "get"),
        ("/readyz", "get"),
        ("/metrics", "get"),
        ("/openapi.json", "get"),
    ] {
        assert!(
            paths[path][method].is_object(),
            "{method} {path} undocumented"
        );
    }
    // Every $ref resolves.
    let text = spec.to_string();
    for part in text.split("\"$ref\":\"#/components/schemas/").skip(1) {
        let name = part.split('"').next().unwrap();
        assert!(
            spec["components"]["schemas"][name].is_object(),
            "dangling $ref {name}"
        );
    }
}

#[tokio::test]
async fn served_spec_is_the_committed_file() {
    let app = common::spawn(common::config()).await;
    let res = app
        .client
        .get(app.url("/openapi.json"))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200);
    assert_eq!(
        res.headers()["content-type"].to_str().unwrap(),
        "application/json"
    );
    let body = res.text().await.unwrap();
    assert_eq!(body, microswim::api::openapi_json());
    app.stop().await;
}

/// A numeric rule the document states for a member of a request body.
#[derive(Debug)]
struct Range {
    /// Path of the member in the body (`estimator.alpha`, `swimmer.friction[0]`).
    path: Vec<String>,
    integer: bool,
    minimum: Option<f64>,
    exclusive_minimum: Option<f64>,
    maximum: Option<f64>,
    exclusive_maximum: Option<f64>,
}

/// Every range stated under `schema` (following `$ref`, `oneOf` and fixed-length arrays).
fn ranges(
    spec: &serde_json::Value,
    schema: &serde_json::Value,
    path: &[String],
    out: &mut Vec<Range>,
) {
    if let Some(r) = schema["$ref"].as_str() {
        let name = r.trim_start_matches("#/components/schemas/");
        return ranges(spec, &spec["components"]["schemas"][name], path, out);
    }
    for key in ["oneOf", "allOf"] {
        for item in schema[key].as_array().into_iter().flatten() {
            ranges(spec, item, path, out);
        }
    }
    if let Some(props) = schema["properties"].as_object() {
        for (name, p) in props {
            let mut at = path.to_vec();
            at.push(name.clone());
            ranges(spec, p, &at, out);
        }
    }
    if schema["items"].is_object() {
        let mut at = path.to_vec();
        let last = at.pop().unwrap_or_default();
        at.push(format!("{last}[0]"));
        ranges(spec, &schema["items"], &at, out);
    }
    let kinds = match &schema["type"] {
        serde_json::Value::String(s) => vec![s.clone()],
        serde_json::Value::Array(a) => a
            .iter()
            .filter_map(|t| t.as_str().map(String::from))
            .collect(),
        _ => vec![],
    };
    let numeric = kinds.iter().any(|k| k == "number" || k == "integer");
    let f = |k: &str| schema[k].as_f64();
    let any_bound = ["minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum"]
        .iter()
        .any(|k| f(k).is_some());
    if numeric && any_bound {
        out.push(Range {
            path: path.to_vec(),
            integer: kinds.iter().any(|k| k == "integer"),
            minimum: f("minimum"),
            exclusive_minimum: f("exclusiveMinimum"),
            maximum: f("maximum"),
            exclusive_maximum: f("exclusiveMaximum"),
        });
    }
}

/// A `POST /v1/sessions` body with the member at `path` set to `v` (a fixed-length array
/// member gets `v` first and valid values after it; SDC and UKF members get their kind).
fn body_with(path: &[String], v: serde_json::Value) -> serde_json::Value {
    let mut body = serde_json::json!({});
    let mut at = &mut body;
    for (i, seg) in path.iter().enumerate() {
        let last = i + 1 == path.len();
        let (name, array) = match seg.strip_suffix("[0]") {
            Some(n) => (n, true),
            None => (seg.as_str(), false),
        };
        let value = match (last, array) {
            (true, false) => v.clone(),
            (true, true) => {
                let n = if name == "friction" { 3 } else { 2 };
                let mut items = vec![serde_json::json!(1e-3); n];
                items[0] = v.clone();
                serde_json::Value::Array(items)
            }
            (false, _) => serde_json::json!({}),
        };
        at[name] = value;
        at = &mut at[name];
    }
    if path[0] == "estimator" {
        let sdc = ["eps_phi", "alpha", "riccati_factor", "adaptive_rho", "rho"];
        if sdc.contains(&path[1].as_str()) {
            body["estimator"]["kind"] = "sdc".into();
        } else if path[1] == "sigma_points" {
            body["estimator"]["kind"] = "ukf".into();
        }
    }
    body
}

/// Every range the document states for `POST /v1/sessions` is the server's: a value just
/// outside it is refused with 422 naming the member, a value at the bound (just inside an
/// exclusive one) is accepted.
#[tokio::test]
async fn every_stated_range_of_a_session_is_enforced() {
    let spec = common::spec();
    let mut found = Vec::new();
    ranges(
        &spec,
        &spec["components"]["schemas"]["CreateSession"],
        &[],
        &mut found,
    );
    // The weights are on the simplex as a whole (refused as `estimator.rho`), not alone.
    found.retain(|r| r.path.last().is_some_and(|p| p != "rho[0]"));
    assert!(found.len() > 40, "only {} ranges found", found.len());
    let app = common::spawn(common::config()).await;
    let post = |body: serde_json::Value| {
        let req = app.client.post(app.url("/v1/sessions")).json(&body);
        async move {
            let res = req.send().await.unwrap();
            let status = res.status().as_u16();
            (status, res.json::<serde_json::Value>().await.unwrap())
        }
    };
    let step = |b: f64, integer: bool| {
        if integer {
            1.0
        } else {
            1e-6 * b.abs().max(1.0)
        }
    };
    let number = |v: f64, integer: bool| {
        if integer {
            serde_json::json!(v as i64)
        } else {
            serde_json::json!(v)
        }
    };
    let mut checked = 0;
    for r in &found {
        let field = r.path.join(".");
        let d = |b| step(b, r.integer);
        let mut cases = Vec::new();
        if let Some(b) = r.minimum {
            cases.push((b - d(b), false));
            cases.push((b, true));
        }
        if let Some(b) = r.exclusive_minimum {
            cases.push((b, false));
            cases.push((b + d(b), true));
        }
        if let Some(b) = r.maximum {
            cases.push((b + d(b), false));
            cases.push((b, true));
        }
        if let Some(b) = r.exclusive_maximum {
            cases.push((b, false));
            cases.push((b - d(b), true));
        }
        for (v, accepted) in cases {
            let body = body_with(&r.path, number(v, r.integer));
            let (status, answer) = post(body.clone()).await;
            if accepted {
                assert_eq!(
                    status, 201,
                    "{field} = {v} should be accepted: {body} → {answer}"
                );
            } else {
                assert_eq!(
                    status, 422,
                    "{field} = {v} should be refused: {body} → {answer}"
                );
                let named = answer["errors"][0]["field"].as_str().unwrap_or_default();
                assert_eq!(named, field, "{field} = {v}: {answer}");
            }
            checked += 1;
        }
    }
    assert!(checked > 80, "{checked}");
    app.stop().await;
}

/// Bodies the document refuses are refused: a JSON array where it says object (at any
/// depth), a body of only whitespace where it says the body is optional; and an integral
/// float where it says integer is that integer.
#[tokio::test]
async fn bodies_are_read_as_the_document_says() {
    let app = common::spawn(common::config()).await;
    let raw = |path: &str, body: &str| {
        let req = app
            .client
            .post(app.url(path))
            .header("content-type", "application/json")
            .body(body.to_string());
        async move {
            let res = req.send().await.unwrap();
            let status = res.status().as_u16();
            (
                status,
                res.json::<serde_json::Value>().await.unwrap_or_default(),
            )
        }
    };
    for (body, field) in [
        (r#"{"swimmer": []}"#, "swimmer"),
        (r#"{"swimmer": ["default"]}"#, "swimmer"),
        (
            r#"{"estimator": {"filter": {"gate": [true, 16, 10]}}}"#,
            "estimator.filter.gate",
        ),
        (
            r#"{"controller": {"oscillator_limit": [20, 50]}}"#,
            "controller.oscillator_limit",
        ),
        (r#"[]"#, "body"),
    ] {
        let (status, answer) = raw("/v1/sessions", body).await;
        assert_eq!(status, 422, "{body}: {answer}");
        assert_eq!(answer["errors"][0]["field"], field, "{body}: {answer}");
    }
    for body in [" ", "\n\t "] {
        let (status, answer) = raw("/v1/sessions", body).await;
        assert_eq!(status, 400, "{body:?}: {answer}");
        assert_eq!(answer["type"], "urn:microswim:problem:malformed-json");
    }
    // (No body at all is the documented default: `session_crud` in tests/api.rs.)
    let (status, answer) = raw("/v1/sessions", r#"{"robust": {"nis_window": 40.0}}"#).await;
    assert_eq!(status, 201, "{answer}");
    assert_eq!(answer["robust"]["nis_window"], 40);
    let (status, answer) = raw("/v1/sessions", r#"{"robust": {"nis_window": 40.5}}"#).await;
    assert_eq!(status, 422, "{answer}");
    assert_eq!(answer["errors"][0]["field"], "robust.nis_window");
    app.stop().await;
}
