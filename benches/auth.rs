//! What authentication costs (criterion). `cargo bench --bench auth`.
//!
//! * `gate_check`: the access decision of one REST request with a valid key (parse the token,
//!   look the key up, SHA-256 of the secret, constant-time compare, role, tenant rate).
//! * `rest_get_session/{open,keys}`: one whole in-process `GET /v1/sessions/{id}` through the
//!   router and every layer, without and with authentication, side by side: the difference
//!   is what a key costs a REST request. A WebSocket is authenticated once at the upgrade,
//!   so its frames pay nothing.

use std::time::Instant;

use axum::body::Body;
use axum::http::Request;
use criterion::{Criterion, criterion_group, criterion_main};
use microswim::app::Application;
use microswim::auth::{Access, ApiToken, Attempt, Gate, GateLimits, KeyRecord, KeySet, Role};
use microswim::config::{AuthMode, ServiceConfig};
use tower::ServiceExt;

fn bench_gate(c: &mut Criterion) {
    let tokens: Vec<ApiToken> = (0..1000).map(|_| ApiToken::generate().unwrap()).collect();
    let keys = KeySet::new(tokens.iter().enumerate().map(|(i, t)| {
        KeyRecord::new(
            t,
            format!("lab-{}", i % 50).parse().unwrap(),
            Role::Operator,
            String::new(),
            0,
        )
    }));
    let gate = Gate::new(
        Access::Keys,
        keys,
        None,
        GateLimits {
            tenant_requests_per_sec: 1e12,
            auth_failures_per_min: 30.0,
        },
    );
    let header = format!("Bearer {}", tokens[500].reveal());
    c.bench_function("gate_check", |b| {
        b.iter(|| {
            let a = Attempt {
                writes: true,
                path: "/v1/sessions/0f7c2f0e-2b7e-4a52-9d2b-5a1c2e3f4a5b/measurements",
                authorization: Some(&header),
                ticket: None,
                client: None,
            };
            gate.check(std::hint::black_box(&a), Instant::now())
                .unwrap()
        })
    });
}

fn bench_rest(c: &mut Criterion) {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let admin = ApiToken::generate().unwrap();
    let mut group = c.benchmark_group("rest_get_session");
    for (name, auth) in [("open", AuthMode::Off), ("keys", AuthMode::Required)] {
        let cfg = ServiceConfig {
            listen: "127.0.0.1:0".parse().unwrap(),
            db_path: None,
            auth,
            bootstrap_key: Some(admin.clone()),
            tenant_requests_per_sec: 1e9,
            ..ServiceConfig::default()
        };
        let app = rt.block_on(Application::build(cfg)).unwrap();
        let state = app.state().clone();
        let router = microswim::app::router(state);
        let bearer = format!("Bearer {}", admin.reveal());
        let create = Request::post("/v1/sessions")
            .header("authorization", &bearer)
            .body(Body::empty())
            .unwrap();
        let res = rt.block_on(router.clone().oneshot(create)).unwrap();
        let loc = res.headers()["location"].to_str().unwrap().to_string();
        group.bench_function(name, |b| {
            b.iter(|| {
                let req = Request::get(&loc)
                    .header("authorization", &bearer)
                    .body(Body::empty())
                    .unwrap();
                let res = rt.block_on(router.clone().oneshot(req)).unwrap();
                assert_eq!(res.status(), 200);
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_gate, bench_rest);
criterion_main!(benches);
