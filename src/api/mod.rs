//! The HTTP/WebSocket surface: routes (every one registered through `utoipa_axum::routes!`,
//! so none escapes the OpenAPI document), wire types, problem documents, the stream.
//!
//! | route | what |
//! |---|---|
//! | `POST /v1/sessions` | create a session |
//! | `GET /v1/sessions` | list sessions |
//! | `GET /v1/sessions/{id}` | configuration, progress, latest estimate |
//! | `DELETE /v1/sessions/{id}` | delete |
//! | `POST /v1/sessions/{id}/reset` | re-initialise the estimator |
//! | `POST /v1/sessions/{id}/measurements` | one frame or an atomic batch |
//! | `GET /v1/sessions/{id}/stream` | WebSocket stream |
//! | `POST /v1/sessions/{id}/rho` | apply SDC weights (or a job's fitted ρ), keeping the state |
//! | `POST /v1/jobs/rho-optimization` | submit a ρ-fitting job (CSV dataset inline) |
//! | `GET /v1/jobs`, `GET /v1/jobs/{id}` | jobs: state, progress, result |
//! | `POST /v1/jobs/{id}/cancel` | cancel a job, keeping its record |
//! | `DELETE /v1/jobs/{id}` | cancel and forget a job |
//! | `GET /v1/recordings`, `GET /v1/recordings/{id}` | the store's session records |
//! | `GET /v1/recordings/{id}/export.csv`, `…/export.ndjson` | export a record |
//! | `DELETE /v1/recordings/{id}` | delete a closed session's record |
//! | `GET /healthz`, `/readyz`, `/metrics`, `/openapi.json` | operations |

pub mod auth;
mod doc;
pub mod dto;
pub mod jobs;
pub mod overload;
pub mod problem;
pub mod recordings;
pub mod routes;
pub mod simulation;
pub mod watch;
pub mod ws;

use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::app::AppState;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "microswim",
        description = "State estimation (SDC / EKF) and tracking control for an acoustic \
bubble-powered micro-swimmer tracked by ultrasound. SI units throughout. Errors are RFC 9457 \
`application/problem+json` documents naming the offending field in `errors[].field`. The \
WebSocket protocol of `/v1/sessions/{id}/stream` is described by the `WsClientMessage` and \
`WsServerMessage` schemas; with the subprotocol `microswim.bin.v3` its frames and their \
`estimate` and `overloaded` answers are binary messages instead (fixed little-endian layouts, \
docs/api.md \"Binary frames\").",
        license(name = "MIT OR Apache-2.0", identifier = "MIT OR Apache-2.0"),
    ),
    tags(
        (name = "sessions", description = "One estimator (and optionally one controller) per swimmer"),
        (name = "measurements", description = "Frames in, estimates and commands out"),
        (name = "stream", description = "The same over a WebSocket, with a rosbridge-style op/seq envelope"),
        (name = "jobs", description = "Background jobs: ρ fitting on a dataset or a recording; replay of a recording with another estimator configuration"),
        (name = "recordings", description = "Durable session records: every accepted frame with its estimate and command; exports"),
        (name = "operations", description = "Health, readiness, metrics, this document"),
        (name = "keys", description = "API keys (admin only): create, list, revoke"),
        (name = "simulation", description = "A virtual swimmer the server feeds a session from: rehearse without a tank"),
    ),
    modifiers(&BearerAuth),
    security(("bearer" = [])),
    components(schemas(
        dto::ws::WsClientMessage,
        dto::ws::WsServerMessage,
        watch::WatchMessage,
        dto::EstimateReply,
        dto::BatchReply,
    ))
)]
struct ApiDoc;

/// The `bearer` security scheme: `Authorization: Bearer msk_<id>_<secret>`.
struct BearerAuth;

impl utoipa::Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .bearer_format("msk_<16 hex>_<64 hex>")
                    .description(Some(
                        "An API key (`microswim keys create`). Not needed while the service runs \
                         open (`auth = off`, or a loopback address with no keys). /healthz, /readyz \
                         and /openapi.json never need one.",
                    ))
                    .build(),
            ),
        );
    }
}

/// Every route with its documentation (state still to be supplied).
pub fn api_router() -> OpenApiRouter<AppState> {
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(routes::create_session, routes::list_sessions))
        .routes(routes!(routes::get_session, routes::delete_session))
        .routes(routes!(routes::reset_session))
        .routes(routes!(routes::post_measurements))
        .routes(routes!(ws::stream))
        .routes(routes!(watch::watch))
        .routes(routes!(
            simulation::start_simulation,
            simulation::get_simulation,
            simulation::delete_simulation
        ))
        .routes(routes!(simulation::stop_simulation))
        .routes(routes!(auth::stream_ticket))
        .routes(routes!(auth::list_keys, auth::create_key))
        .routes(routes!(auth::revoke_key))
        .routes(routes!(jobs::apply_rho))
        .routes(routes!(jobs::create_rho_job))
        .routes(routes!(jobs::create_replay_job))
        .routes(routes!(jobs::list_jobs))
        .routes(routes!(jobs::get_job, jobs::delete_job))
        .routes(routes!(jobs::cancel_job))
        .routes(routes!(recordings::list_recordings))
        .routes(routes!(
            recordings::get_recording,
            recordings::delete_recording
        ))
        .routes(routes!(recordings::export_csv))
        .routes(routes!(recordings::export_ndjson))
        .routes(routes!(routes::dashboard))
        .routes(routes!(routes::healthz))
        .routes(routes!(routes::readyz))
        .routes(routes!(routes::metrics))
        .routes(routes!(routes::openapi_json))
}

/// The OpenAPI document generated from the code.
pub fn openapi() -> utoipa::openapi::OpenApi {
    let mut doc = api_router().split_for_parts().1;
    document_restoring(&mut doc);
    document_access(&mut doc);
    doc::document_rules(&mut doc);
    doc
}

/// The access gate (`api/auth.rs`) answers every `/v1` operation and `/metrics` with 401 (no
/// valid key), 403 (role) and 429 (rates) before the handler runs: added where an operation
/// documents none of its own. `/healthz`, `/readyz` and `/openapi.json` need no key.
fn document_access(doc: &mut utoipa::openapi::OpenApi) {
    use utoipa::openapi::security::SecurityRequirement;
    use utoipa::openapi::{ContentBuilder, Ref, ResponseBuilder};
    let problem = |description: &str| {
        ResponseBuilder::new()
            .description(description)
            .content(
                "application/problem+json",
                ContentBuilder::new()
                    .schema(Some(Ref::from_schema_name("Problem")))
                    .build(),
            )
            .build()
    };
    let answers = [
        (
            "401",
            problem("No valid API key (`WWW-Authenticate: Bearer`); nothing changed"),
        ),
        (
            "403",
            problem(
                "The key's role may not do this (a viewer writing; not an admin for keys and metrics); nothing changed",
            ),
        ),
        (
            "429",
            problem(
                "The tenant is over its request rate or quota, or this address failed to authenticate too often (`Retry-After`); nothing changed",
            ),
        ),
    ];
    for (path, op) in operations_mut(doc) {
        if !(path.starts_with("/v1/") || path == "/metrics") {
            op.security = Some(vec![SecurityRequirement::default()]);
            continue;
        }
        for (code, response) in &answers {
            op.responses
                .responses
                .entry((*code).to_string())
                .or_insert_with(|| response.clone().into());
        }
    }
}

/// Every `/v1` operation can answer 503 `restoring` right after a start (the `while_restoring`
/// layer in `app.rs`): added where an operation documents no 503 of its own.
fn document_restoring(doc: &mut utoipa::openapi::OpenApi) {
    use utoipa::openapi::{ContentBuilder, Ref, ResponseBuilder};
    let restoring = ResponseBuilder::new()
        .description(
            "Restoring: the service is still rebuilding its sessions from the store after a \
             start (problem `restoring`, `Retry-After: 1`)",
        )
        .content(
            "application/problem+json",
            ContentBuilder::new()
                .schema(Some(Ref::from_schema_name("Problem")))
                .build(),
        )
        .build();
    for (path, op) in operations_mut(doc) {
        if path.starts_with("/v1/") {
            op.responses
                .responses
                .entry("503".to_string())
                .or_insert_with(|| restoring.clone().into());
        }
    }
}

/// Every operation of `doc` with its path.
fn operations_mut(
    doc: &mut utoipa::openapi::OpenApi,
) -> impl Iterator<Item = (&str, &mut utoipa::openapi::path::Operation)> {
    doc.paths.paths.iter_mut().flat_map(|(path, item)| {
        [
            &mut item.get,
            &mut item.post,
            &mut item.put,
            &mut item.patch,
            &mut item.delete,
        ]
        .into_iter()
        .flatten()
        .map(move |op| (path.as_str(), op))
    })
}

/// The OpenAPI document as committed in `openapi/openapi.json` (pretty, trailing newline).
pub fn openapi_json() -> String {
    let mut s = openapi()
        .to_pretty_json()
        .unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
    s.push('\n');
    s
}
