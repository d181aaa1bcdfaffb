//! The rules of the OpenAPI document that the derives cannot state: which request bodies
//! may be absent, which members exclude each other, the headers of a WebSocket upgrade, and
//! the links between operations (what schemathesis' stateful phase follows: create a
//! session → frames → ρ → jobs). Each rule names the handler that enforces it.

use serde_json::json;
use utoipa::openapi::link::Link;
use utoipa::openapi::path::{Operation, Parameter, ParameterIn};
use utoipa::openapi::request_body::RequestBody;
use utoipa::openapi::schema::{ObjectBuilder, OneOf, Schema, SchemaType, Type};
use utoipa::openapi::{OpenApi, RefOr, Required};

/// Every rule below, applied to `doc`.
pub(super) fn document_rules(doc: &mut OpenApi) {
    optional_bodies(doc);
    // `apply_rho` and the ρ job's `validate` refuse both or neither with 422.
    exactly_one_of(doc, "ApplyRho", "rho", "job");
    exactly_one_of(doc, "CreateRhoJob", "ultrasound_csv", "recording");
    upgrade_headers(doc);
    links(doc);
}

fn operation<'a>(doc: &'a mut OpenApi, path: &str, method: &str) -> Option<&'a mut Operation> {
    let item = doc.paths.paths.get_mut(path)?;
    match method {
        "get" => item.get.as_mut(),
        "post" => item.post.as_mut(),
        "delete" => item.delete.as_mut(),
        _ => None,
    }
}

/// `POST /v1/sessions`, `…/reset` and `…/simulation` read an empty body as `{}`
/// (`OptionalJson` in routes.rs; a body of only whitespace is malformed JSON).
fn optional_bodies(doc: &mut OpenApi) {
    for path in [
        "/v1/sessions",
        "/v1/sessions/{id}/reset",
        "/v1/sessions/{id}/simulation",
    ] {
        if let Some(RefOr::T(RequestBody { required, .. })) =
            operation(doc, path, "post").and_then(|op| op.request_body.as_mut())
        {
            *required = Some(Required::False);
        }
    }
}

/// The object schema `name` as a `oneOf` of two objects: one with `a` (not null) and `b`
/// absent or null, the other the other way round.
fn exactly_one_of(doc: &mut OpenApi, name: &str, a: &str, b: &str) {
    let Some(components) = doc.components.as_mut() else {
        return;
    };
    let Some(RefOr::T(Schema::Object(object))) = components.schemas.get(name).cloned() else {
        return;
    };
    let branch = |keep: &str, drop: &str| {
        let mut o = object.clone();
        o.description = Some(format!("With `{keep}` (and no `{drop}`)."));
        if let Some(RefOr::T(Schema::Object(p))) = o.properties.get_mut(keep)
            && let SchemaType::Array(types) = &p.schema_type
            && let [t] = types
                .iter()
                .filter(|t| **t != Type::Null)
                .collect::<Vec<_>>()[..]
        {
            p.schema_type = SchemaType::Type(t.clone());
        }
        let null = ObjectBuilder::new()
            .schema_type(Type::Null)
            .description(Some(format!("Absent or null with `{keep}`.")));
        o.properties.insert(drop.to_string(), null.into());
        if !o.required.iter().any(|r| r == keep) {
            o.required.push(keep.to_string());
        }
        RefOr::T(Schema::Object(o))
    };
    let mut one_of = OneOf::new();
    one_of.description = object.description.clone();
    one_of.items = vec![branch(a, b), branch(b, a)];
    components
        .schemas
        .insert(name.to_string(), RefOr::T(Schema::OneOf(one_of)));
}

/// A WebSocket route answers 400 unless the request is an upgrade (axum's
/// `WebSocketUpgrade`): the four handshake headers of RFC 6455 are required. The stream also
/// takes the optional `Sec-WebSocket-Protocol` (binary frames).
fn upgrade_headers(doc: &mut OpenApi) {
    let header = |name: &str, description: &str, schema: ObjectBuilder| {
        let mut p = Parameter::new(name);
        p.parameter_in = ParameterIn::Header;
        p.required = Required::True;
        p.description = Some(description.into());
        p.schema = Some(schema.into());
        p
    };
    let text = || ObjectBuilder::new().schema_type(Type::String);
    let headers = [
        header(
            "Connection",
            "`Upgrade` (RFC 6455 §4.1).",
            text().enum_values(Some(["Upgrade"])),
        ),
        header(
            "Upgrade",
            "`websocket`.",
            text().enum_values(Some(["websocket"])),
        ),
        header(
            "Sec-WebSocket-Version",
            "`13`.",
            text().enum_values(Some(["13"])),
        ),
        header(
            "Sec-WebSocket-Key",
            "The client's nonce (RFC 6455: 16 random bytes in base64; any value is taken).",
            text(),
        ),
    ];
    for path in ["/v1/sessions/{id}/stream", "/v1/sessions/{id}/watch"] {
        if let Some(op) = operation(doc, path, "get") {
            op.parameters
                .get_or_insert_with(Vec::new)
                .extend(headers.iter().cloned().map(RefOr::T));
        }
    }
    // The stream's binary encoding is chosen by subprotocol; any other offer leaves it JSON.
    let mut protocol = header(
        "Sec-WebSocket-Protocol",
        "Subprotocols the client offers (RFC 6455 §4.1). `microswim.bin.v3` selects binary \
         frames and answers (echoed in the 101 answer; layout in docs/api.md, \"Binary \
         frames\"); without it, or with only others (none is selected), the stream is JSON \
         text.",
        text(),
    );
    protocol.required = Required::False;
    if let Some(op) = operation(doc, "/v1/sessions/{id}/stream", "get") {
        op.parameters
            .get_or_insert_with(Vec::new)
            .push(RefOr::T(protocol));
    }
}

/// A link from a response: `(link name, target operationId, parameters, request body)`.
type Target = (
    &'static str,
    &'static str,
    &'static [(&'static str, &'static str)],
    Option<fn() -> serde_json::Value>,
);

/// The session's id in a response that is a session (`SessionDto`).
const SESSION: &[(&str, &str)] = &[("id", "$response.body#/id")];
/// The session of the request path.
const SAME_SESSION: &[(&str, &str)] = &[("id", "$request.path.id")];

/// A job's answer (`JobDto`): read it, cancel it, delete it.
const JOB: &[Target] = &[
    ("GetJob", "get_job", &[("id", "$response.body#/id")], None),
    (
        "CancelJob",
        "cancel_job",
        &[("id", "$response.body#/id")],
        None,
    ),
    (
        "DeleteJob",
        "delete_job",
        &[("id", "$response.body#/id")],
        None,
    ),
];

/// What each response leads to: `(path, method, status, links)`.
const LINKS: &[(&str, &str, &str, &[Target])] = &[
    // A new session: frames, reset, ρ, its recording, reads.
    (
        "/v1/sessions",
        "post",
        "201",
        &[
            ("PostMeasurements", "post_measurements", SESSION, None),
            ("ResetSession", "reset_session", SESSION, None),
            ("ApplyRho", "apply_rho", SESSION, None),
            ("GetSession", "get_session", SESSION, None),
            ("GetRecording", "get_recording", SESSION, None),
            ("DeleteSession", "delete_session", SESSION, None),
            ("StartSimulation", "start_simulation", SESSION, None),
        ],
    ),
    // A simulation started: follow it, stop it (its status stays readable), delete it.
    (
        "/v1/sessions/{id}/simulation",
        "post",
        "202",
        &[
            ("GetSimulation", "get_simulation", SAME_SESSION, None),
            ("StopSimulation", "stop_simulation", SAME_SESSION, None),
            ("DeleteSimulation", "delete_simulation", SAME_SESSION, None),
        ],
    ),
    // After frames: more frames, ρ, a replay of what was recorded, exports.
    (
        "/v1/sessions/{id}/measurements",
        "post",
        "200",
        &[
            (
                "PostMoreMeasurements",
                "post_measurements",
                SAME_SESSION,
                None,
            ),
            ("ApplyRho", "apply_rho", SAME_SESSION, None),
            (
                "ReplayRecording",
                "create_replay_job",
                &[],
                Some(|| json!({"recording": "$request.path.id"})),
            ),
            ("ExportCsv", "export_csv", SAME_SESSION, None),
            ("ExportNdjson", "export_ndjson", SAME_SESSION, None),
        ],
    ),
    // After ρ: frames with it, a replay of the recording.
    (
        "/v1/sessions/{id}/rho",
        "post",
        "200",
        &[
            ("PostMeasurements", "post_measurements", SESSION, None),
            (
                "ReplayRecording",
                "create_replay_job",
                &[],
                Some(|| json!({"recording": "$response.body#/id"})),
            ),
        ],
    ),
    ("/v1/jobs/replay", "post", "202", JOB),
    ("/v1/jobs/rho-optimization", "post", "202", JOB),
];

fn links(doc: &mut OpenApi) {
    for &(path, method, status, targets) in LINKS {
        let Some(op) = operation(doc, path, method) else {
            continue;
        };
        let Some(RefOr::T(response)) = op.responses.responses.get_mut(status) else {
            continue;
        };
        for &(name, target, parameters, body) in targets {
            let mut link = Link::builder().operation_id(target);
            for (parameter, expression) in parameters {
                link = link.parameter(*parameter, *expression);
            }
            link = link.request_body(body.map(|b| b()));
            response.links.insert(name.to_string(), link.build().into());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every link of the table lands: on an existing response, towards an existing
    /// operation, with parameters that operation has.
    #[test]
    fn every_link_is_in_the_document_and_targets_an_operation() {
        let doc = super::super::openapi();
        let value = serde_json::to_value(&doc).unwrap();
        let mut ids = std::collections::BTreeMap::new();
        for (path, item) in value["paths"].as_object().unwrap() {
            for (method, op) in item.as_object().unwrap() {
                if let Some(id) = op["operationId"].as_str() {
                    ids.insert(id.to_string(), (path.clone(), method.clone(), op.clone()));
                }
            }
        }
        let all = LINKS.iter().flat_map(|&(path, method, status, targets)| {
            targets.iter().map(move |t| (path, method, status, t))
        });
        for (path, method, status, &(name, target, parameters, _)) in all {
            let link = &value["paths"][path][method]["responses"][status]["links"][name];
            assert_eq!(
                link["operationId"], target,
                "{method} {path} {status} {name}"
            );
            let (_, _, op) = ids.get(target).unwrap_or_else(|| panic!("no {target}"));
            for (p, _) in parameters {
                assert!(
                    op["parameters"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .any(|q| q["name"] == *p),
                    "{target} has no parameter {p}"
                );
            }
        }
    }
}
