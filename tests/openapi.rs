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
