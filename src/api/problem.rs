//! RFC 9457 problem details: every 4xx/5xx the service sends is `application/problem+json`.
//!
//! Handlers return [`ApiError`]; [`ApiJson`] and [`parse_json`] turn JSON failures into
//! problems that name the offending field (`frames[2].x`, `estimator.rho[1]`). Responses that
//! other layers produce (404 for unknown routes, 405, body limits, timeouts, panics, WebSocket
//! upgrade refusals) are rewritten by [`problem_responses`] so that no error escapes in
//! another format. Core errors become problems in one place, the `From` impls of
//! `problem/from.rs`.

mod from;
mod strict;

pub use strict::Strict;

use std::borrow::Cow;

use axum::body::{Body, Bytes};
use axum::extract::{FromRequest, Request};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use serde::de::DeserializeOwned;
use utoipa::ToSchema;

/// Media type of problem responses.
pub const PROBLEM_JSON: &str = "application/problem+json";

/// One offending field.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct FieldError {
    /// Path of the field in the request (`t`, `frames[3].x`, `swimmer.mass`, `id`); `body` for
    /// the request body as a whole.
    pub field: String,
    /// What is wrong with it.
    pub message: String,
}

/// An RFC 9457 problem document.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct Problem {
    /// Problem type URI (`urn:microswim:problem:<slug>`, or `about:blank` for plain HTTP errors).
    #[serde(rename = "type")]
    #[schema(example = "urn:microswim:problem:time-not-increasing")]
    pub kind: Cow<'static, str>,
    /// Short summary of the problem type.
    #[schema(example = "Time does not increase")]
    pub title: Cow<'static, str>,
    /// HTTP status code.
    #[schema(example = 422)]
    pub status: u16,
    /// What happened in this occurrence.
    pub detail: String,
    /// The offending fields (may be empty).
    pub errors: Vec<FieldError>,
    /// Index of the failing frame of a batch (the batch was refused as a whole).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub index: Option<usize>,
}

/// The problem types of this API.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProblemType {
    /// The body is not JSON (400).
    MalformedJson,
    /// A field has the wrong type, is missing, unknown or out of range (422).
    InvalidField,
    /// NaN, ±Infinity or a number beyond f64 (422).
    NonFinite,
    /// A frame's time is not after the previous frame's (422).
    TimeNotIncreasing,
    /// The gap since the previous frame exceeds the estimator's `max_gap` (422).
    GapTooLarge,
    /// The estimator refused the frame for numerical reasons; nothing changed (422).
    NumericalFailure,
    /// The body exceeds the limit (413).
    PayloadTooLarge,
    /// The body is not `application/json` (415).
    UnsupportedMediaType,
    /// No such session (404).
    SessionNotFound,
    /// The session already has a stream attached (409).
    StreamBusy,
    /// The session cap is reached (503).
    SessionLimit,
    /// The service is shutting down (503).
    ShuttingDown,
    /// The service is still rebuilding its sessions from the store after a start (503).
    Restoring,
    /// The session is served by another replica and moves here shortly (503, `Retry-After`).
    SessionMoving,
    /// A dataset (CSV) is malformed or does not make a benchmark (422).
    InvalidDataset,
    /// No such job (404): the job named in the path.
    JobNotFound,
    /// The body names a job that does not exist (422): the path's resource exists, so the
    /// request's content, not its target, is wrong.
    UnknownJobReference,
    /// Jobs queued and running are at their limit (429).
    JobQueueFull,
    /// The job has not succeeded, so it has no ρ to apply (409).
    JobNotSucceeded,
    /// The session's estimator has no SDC weights (409).
    EstimatorNotSdc,
    /// The durable store failed or is rebuilding the session; nothing changed, retry (503).
    StoreUnavailable,
    /// No such recording in the store (404).
    RecordingNotFound,
    /// The recording belongs to a live session; delete the session first (409).
    RecordingLive,
    /// The service runs without a store (`db_path` empty), so there are no recordings (409).
    NoStore,
    /// No valid API key (401).
    Unauthorized,
    /// The key's role may not do this (403).
    Forbidden,
    /// Too many requests from this tenant, or failed authentications from this address (429).
    RateLimited,
    /// The tenant holds its maximum of sessions or jobs (429).
    TenantQuota,
    /// No such API key (404).
    KeyNotFound,
    /// A value no swimmer in this tank can have (force beyond what the tubes produce, a
    /// position far outside the field of view, …) (422).
    Implausible,
    /// The session has no simulated feed (404).
    SimulationNotFound,
    /// The session cannot be fed by a simulation: it has frames, a stream or a simulation (409).
    SimulationConflict,
    /// `max_simulations` feeds are running (503).
    SimulationLimit,
    /// The service is past its overload budget: it answers frames `overloaded` and takes no
    /// new session until the load drops (503, `Retry-After`).
    Overloaded,
}

impl ProblemType {
    /// (type URI, title, status).
    pub fn parts(self) -> (&'static str, &'static str, StatusCode) {
        use ProblemType::*;
        match self {
            MalformedJson => (
                "urn:microswim:problem:malformed-json",
                "Malformed JSON",
                StatusCode::BAD_REQUEST,
            ),
            InvalidField => (
                "urn:microswim:problem:invalid-field",
                "Invalid field",
                StatusCode::UNPROCESSABLE_ENTITY,
            ),
            NonFinite => (
                "urn:microswim:problem:non-finite-number",
                "Number is not finite",
                StatusCode::UNPROCESSABLE_ENTITY,
            ),
            TimeNotIncreasing => (
                "urn:microswim:problem:time-not-increasing",
                "Time does not increase",
                StatusCode::UNPROCESSABLE_ENTITY,
            ),
            GapTooLarge => (
                "urn:microswim:problem:gap-too-large",
                "Gap between frames too large",
                StatusCode::UNPROCESSABLE_ENTITY,
            ),
            NumericalFailure => (
                "urn:microswim:problem:numerical-failure",
                "Estimator refused the frame",
                StatusCode::UNPROCESSABLE_ENTITY,
            ),
            PayloadTooLarge => (
                "urn:microswim:problem:payload-too-large",
                "Payload too large",
                StatusCode::PAYLOAD_TOO_LARGE,
            ),
            UnsupportedMediaType => (
                "urn:microswim:problem:unsupported-media-type",
                "Unsupported media type",
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ),
            SessionNotFound => (
                "urn:microswim:problem:session-not-found",
                "Session not found",
                StatusCode::NOT_FOUND,
            ),
            StreamBusy => (
                "urn:microswim:problem:stream-busy",
                "Session already streaming",
                StatusCode::CONFLICT,
            ),
            SessionLimit => (
                "urn:microswim:problem:session-limit",
                "Session limit reached",
                StatusCode::SERVICE_UNAVAILABLE,
            ),
            ShuttingDown => (
                "urn:microswim:problem:shutting-down",
                "Service shutting down",
                StatusCode::SERVICE_UNAVAILABLE,
            ),
            Restoring => (
                "urn:microswim:problem:restoring",
                "Restoring sessions",
                StatusCode::SERVICE_UNAVAILABLE,
            ),
            InvalidDataset => (
                "urn:microswim:problem:invalid-dataset",
                "Invalid dataset",
                StatusCode::UNPROCESSABLE_ENTITY,
            ),
            JobNotFound => (
                "urn:microswim:problem:job-not-found",
                "Job not found",
                StatusCode::NOT_FOUND,
            ),
            UnknownJobReference => (
                "urn:microswim:problem:unknown-job-reference",
                "Unknown job reference",
                StatusCode::UNPROCESSABLE_ENTITY,
            ),
            JobQueueFull => (
                "urn:microswim:problem:job-queue-full",
                "Job queue full",
                StatusCode::TOO_MANY_REQUESTS,
            ),
            JobNotSucceeded => (
                "urn:microswim:problem:job-not-succeeded",
                "Job has no result",
                StatusCode::CONFLICT,
            ),
            EstimatorNotSdc => (
                "urn:microswim:problem:estimator-not-sdc",
                "Session estimator is not SDC",
                StatusCode::CONFLICT,
            ),
            StoreUnavailable => (
                "urn:microswim:problem:store-unavailable",
                "Durable store unavailable",
                StatusCode::SERVICE_UNAVAILABLE,
            ),
            RecordingNotFound => (
                "urn:microswim:problem:recording-not-found",
                "Recording not found",
                StatusCode::NOT_FOUND,
            ),
            RecordingLive => (
                "urn:microswim:problem:recording-live",
                "Recording belongs to a live session",
                StatusCode::CONFLICT,
            ),
            NoStore => (
                "urn:microswim:problem:no-store",
                "Service runs without a store",
                StatusCode::CONFLICT,
            ),
            Unauthorized => (
                "urn:microswim:problem:unauthorized",
                "Not authenticated",
                StatusCode::UNAUTHORIZED,
            ),
            Forbidden => (
                "urn:microswim:problem:forbidden",
                "Not allowed for this key",
                StatusCode::FORBIDDEN,
            ),
            RateLimited => (
                "urn:microswim:problem:rate-limited",
                "Too many requests",
                StatusCode::TOO_MANY_REQUESTS,
            ),
            TenantQuota => (
                "urn:microswim:problem:tenant-quota",
                "Tenant quota reached",
                StatusCode::TOO_MANY_REQUESTS,
            ),
            KeyNotFound => (
                "urn:microswim:problem:key-not-found",
                "API key not found",
                StatusCode::NOT_FOUND,
            ),
            SessionMoving => (
                "urn:microswim:problem:session-moving",
                "Session moving between replicas",
                StatusCode::SERVICE_UNAVAILABLE,
            ),
            Implausible => (
                "urn:microswim:problem:implausible-value",
                "Physically implausible value",
                StatusCode::UNPROCESSABLE_ENTITY,
            ),
            SimulationNotFound => (
                "urn:microswim:problem:simulation-not-found",
                "Session has no simulation",
                StatusCode::NOT_FOUND,
            ),
            SimulationConflict => (
                "urn:microswim:problem:simulation-conflict",
                "Session cannot be simulated",
                StatusCode::CONFLICT,
            ),
            SimulationLimit => (
                "urn:microswim:problem:simulation-limit",
                "Simulation limit reached",
                StatusCode::SERVICE_UNAVAILABLE,
            ),
            Overloaded => (
                "urn:microswim:problem:overloaded",
                "Service overloaded",
                StatusCode::SERVICE_UNAVAILABLE,
            ),
        }
    }
}

/// An error answer: a problem document plus its HTTP status.
#[derive(Debug, Clone, PartialEq)]
pub struct ApiError {
    /// HTTP status.
    pub status: StatusCode,
    /// Body (boxed: errors travel through `Result`s on the hot path).
    pub problem: Box<Problem>,
    /// `Retry-After`, s.
    pub retry_after: Option<u32>,
}

impl ApiError {
    /// A problem of type `t` about `field` (empty: none).
    pub fn new(t: ProblemType, detail: impl Into<String>, field: &str) -> Self {
        let (kind, title, status) = t.parts();
        let detail = detail.into();
        let errors = if field.is_empty() {
            Vec::new()
        } else {
            vec![FieldError {
                field: field.to_string(),
                message: detail.clone(),
            }]
        };
        ApiError {
            status,
            problem: Box::new(Problem {
                kind: Cow::Borrowed(kind),
                title: Cow::Borrowed(title),
                status: status.as_u16(),
                detail,
                errors,
                index: None,
            }),
            retry_after: None,
        }
    }

    /// A plain HTTP error (`about:blank`, title = the status's reason phrase).
    pub fn plain(status: StatusCode, detail: impl Into<String>) -> Self {
        ApiError {
            status,
            problem: Box::new(Problem {
                kind: Cow::Borrowed("about:blank"),
                title: Cow::Borrowed(status.canonical_reason().unwrap_or("Error")),
                status: status.as_u16(),
                detail: detail.into(),
                errors: Vec::new(),
                index: None,
            }),
            retry_after: None,
        }
    }

    /// Prefixes every field path with `prefix` (e.g. `frames[3]`).
    pub fn under(mut self, prefix: &str) -> Self {
        for e in &mut self.problem.errors {
            e.field = join_path(prefix, &e.field);
        }
        self
    }

    /// Prefixes every field path with `prefix`, and the detail too: for a problem whose detail
    /// starts with the field's name (`mass must be positive` becomes `swimmer.mass must be
    /// positive` about `swimmer.mass`).
    pub fn under_qualified(self, prefix: &str) -> Self {
        self.under(prefix)
            .map_detail(|detail| join_path(prefix, detail))
    }

    /// Says what failed or was being done: `what: <detail>` (`reading the store: …`, `camera
    /// CSV: …`).
    pub fn context(self, what: &str) -> Self {
        self.map_detail(|detail| format!("{what}: {detail}"))
    }

    /// A problem that names no field gets one entry for the value as a whole (field `""`), so
    /// that [`Self::under`] names the prefix (`controller.reference`, `frames[2]`).
    pub fn with_root_field(mut self) -> Self {
        if self.problem.errors.is_empty() {
            self.problem.errors.push(FieldError {
                field: String::new(),
                message: self.problem.detail.clone(),
            });
        }
        self
    }

    /// Rewrites the detail and the field messages that repeat it.
    fn map_detail(mut self, f: impl Fn(&str) -> String) -> Self {
        let detail = f(&self.problem.detail);
        for e in &mut self.problem.errors {
            if e.message == self.problem.detail {
                e.message.clone_from(&detail);
            }
        }
        self.problem.detail = detail;
        self
    }

    /// Sets the failing batch index.
    pub fn at_index(mut self, index: usize) -> Self {
        self.problem.index = Some(index);
        self
    }

    /// Sets `Retry-After`.
    pub fn retry_after(mut self, secs: u32) -> Self {
        self.retry_after = Some(secs);
        self
    }
}

/// `a.b` / `a[0]` path joining; an empty side yields the other.
pub fn join_path(prefix: &str, field: &str) -> String {
    match (prefix.is_empty(), field.is_empty()) {
        (true, _) => field.to_string(),
        (false, true) => prefix.to_string(),
        (false, false) if field.starts_with('[') => format!("{prefix}{field}"),
        (false, false) => format!("{prefix}.{field}"),
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = serde_json::to_vec(&self.problem).unwrap_or_default();
        let mut res = (self.status, body).into_response();
        res.headers_mut()
            .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
        if let Some(s) = self.retry_after {
            res.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        res
    }
}

/// Deserialises a JSON object, mapping failures to problems that name the field.
///
/// Every request body of this API is an object; a top-level array is refused, and so is an
/// array wherever a struct is expected (serde would otherwise read `[1, 2]` as a struct by
/// position; see [`Strict`]).
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    if bytes.iter().find(|b| !b.is_ascii_whitespace()) == Some(&b'[') {
        return Err(ApiError::new(
            ProblemType::InvalidField,
            "expected a JSON object, got an array",
            "body",
        ));
    }
    // Fast path: a plain parse (what `serde_path_to_error` wraps, so it accepts exactly the
    // same documents). The path-tracking parse, which is slower, runs only to explain a
    // failure. Both read through `Strict`: a struct only from an object, at every depth.
    let mut de = serde_json::Deserializer::from_slice(bytes);
    if let Ok(value) = T::deserialize(Strict(&mut de))
        && de.end().is_ok()
    {
        return Ok(value);
    }
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let value =
        serde_path_to_error::deserialize(Strict(&mut de)).map_err(|e| json_error(bytes, &e))?;
    de.end().map_err(|e| {
        ApiError::new(
            ProblemType::MalformedJson,
            format!("trailing characters after the JSON value: {e}"),
            "body",
        )
    })?;
    Ok(value)
}

fn json_error(bytes: &[u8], e: &serde_path_to_error::Error<serde_json::Error>) -> ApiError {
    use serde_json::error::Category;
    let inner = e.inner();
    let message = inner.to_string();
    let mut field = e.path().to_string();
    // `.` is the root, `?` a position serde_path_to_error could not name.
    while field == "." || field == "?" || field.ends_with(".?") {
        field.truncate(field.len().saturating_sub(2));
    }
    for marker in ["missing field `", "unknown field `"] {
        if let Some(rest) = message.strip_prefix(marker)
            && let Some(name) = rest.split('`').next()
            && !(field == name || field.ends_with(&format!(".{name}")))
        {
            field = join_path(&field, name);
        }
    }
    let at_non_finite = || {
        let offset = byte_offset(bytes, inner.line(), inner.column());
        let lo = offset.saturating_sub(2);
        let hi = (offset + 10).min(bytes.len());
        let near = String::from_utf8_lossy(&bytes[lo.min(hi)..hi]).to_ascii_lowercase();
        near.contains("nan") || near.contains("inf")
    };
    if message.starts_with("number out of range")
        || (inner.classify() == Category::Syntax && at_non_finite())
    {
        let detail = format!(
            "numbers must be finite (NaN, Infinity and values beyond ±1.8e308 are not JSON numbers): {message}"
        );
        let e = ApiError::new(ProblemType::NonFinite, detail, or_body(&field));
        return with_batch_index(e, &field);
    }
    let e = match inner.classify() {
        Category::Data => ApiError::new(ProblemType::InvalidField, message, or_body(&field)),
        Category::Syntax | Category::Eof | Category::Io => {
            ApiError::new(ProblemType::MalformedJson, message, or_body(&field))
        }
    };
    with_batch_index(e, &field)
}

/// A failure inside `frames[i]` of a batch also reports `index: i`.
fn with_batch_index(e: ApiError, field: &str) -> ApiError {
    let index = field
        .strip_prefix("frames[")
        .and_then(|r| r.split(']').next())
        .and_then(|i| i.parse().ok());
    match index {
        Some(i) => e.at_index(i),
        None => e,
    }
}

fn or_body(field: &str) -> &str {
    if field.is_empty() { "body" } else { field }
}

/// Byte offset of serde_json's 1-based (line, column).
fn byte_offset(bytes: &[u8], line: usize, column: usize) -> usize {
    let mut off = 0;
    for (i, l) in bytes.split(|b| *b == b'\n').enumerate() {
        if i + 1 == line {
            return off + column.saturating_sub(1);
        }
        off += l.len() + 1;
    }
    bytes.len()
}

/// JSON body extractor that requires `application/json` and answers problems.
#[derive(Debug, Clone)]
pub struct ApiJson<T>(pub T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequest<S> for ApiJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        check_json_content_type(req.headers())?;
        let bytes = read_body(req, state).await?;
        parse_json(&bytes).map(ApiJson)
    }
}

/// Reads a body within the configured limit (413 problem beyond it).
pub async fn read_body<S: Send + Sync>(req: Request, state: &S) -> Result<Bytes, ApiError> {
    Bytes::from_request(req, state).await.map_err(|rej| {
        let status = rej.status();
        if status == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::new(ProblemType::PayloadTooLarge, rej.body_text(), "body")
        } else {
            ApiError::plain(status, rej.body_text())
        }
    })
}

/// 415 unless the content type is JSON (`application/json` or `…+json`).
pub fn check_json_content_type(headers: &axum::http::HeaderMap) -> Result<(), ApiError> {
    let ct = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let essence = ct.split(';').next().unwrap_or("").trim();
    let ok = essence.eq_ignore_ascii_case("application/json")
        || (essence.len() > 5
            && essence[..essence.len() - 5].starts_with("application/")
            && essence.to_ascii_lowercase().ends_with("+json"));
    if ok {
        Ok(())
    } else {
        Err(ApiError::new(
            ProblemType::UnsupportedMediaType,
            format!("expected Content-Type: application/json, got `{ct}`"),
            "content-type",
        ))
    }
}

/// Rewrites every error response that is not already problem+json into one (keeping the
/// status and headers such as `Allow`; the original text becomes the `detail`).
pub async fn problem_responses(res: Response) -> Response {
    let status = res.status();
    if !(status.is_client_error() || status.is_server_error()) {
        return res;
    }
    let is_problem = res
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(PROBLEM_JSON.as_bytes()));
    if is_problem {
        return res;
    }
    let (mut parts, body) = res.into_parts();
    let text = axum::body::to_bytes(body, 4096).await.unwrap_or_default();
    let text = String::from_utf8_lossy(&text);
    let detail = if text.trim().is_empty() {
        status.canonical_reason().unwrap_or("error").to_string()
    } else {
        text.trim().to_string()
    };
    let problem = match status {
        StatusCode::PAYLOAD_TOO_LARGE => {
            ApiError::new(ProblemType::PayloadTooLarge, detail, "body").problem
        }
        _ => ApiError::plain(status, detail).problem,
    };
    parts
        .headers
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
    parts.headers.remove(header::CONTENT_LENGTH);
    Response::from_parts(
        parts,
        Body::from(serde_json::to_vec(&problem).unwrap_or_default()),
    )
}

/// Fallback for unknown routes.
pub async fn not_found(uri: axum::http::Uri) -> ApiError {
    ApiError::plain(
        StatusCode::NOT_FOUND,
        format!("no route for {}", uri.path()),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct F {
        t: f64,
        x: Option<f64>,
        frames: Option<Vec<G>>,
    }
    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct G {
        t: f64,
        x: Option<f64>,
    }

    fn err(s: &str) -> ApiError {
        parse_json::<F>(s.as_bytes()).unwrap_err()
    }

    #[test]
    fn json_errors_name_fields() {
        let e = err(r#"{"t": 1, "x": NaN}"#);
        assert_eq!(e.problem.kind, "urn:microswim:problem:non-finite-number");
        assert_eq!(e.problem.errors[0].field, "x");
        let e = err(r#"{"t": 1, "frames": [{"t": 1}, {"t": 2, "x": 1e999}]}"#);
        assert_eq!(e.status, StatusCode::UNPROCESSABLE_ENTITY);
        assert_eq!(e.problem.errors[0].field, "frames[1].x");
        let e = err(r#"{"t": 1, "frames": [{"x": 1}]}"#);
        assert_eq!(e.problem.errors[0].field, "frames[0].t", "{e:?}");
        let e = err(r#"{"t": 1, "y": 2}"#);
        assert_eq!(e.problem.errors[0].field, "y", "{e:?}");
        let e = err(r#"{"t": "soon"}"#);
        assert_eq!(e.problem.kind, "urn:microswim:problem:invalid-field");
        assert_eq!(e.problem.errors[0].field, "t");
        let e = err(r#"{"t": 1,"#);
        assert_eq!(e.status, StatusCode::BAD_REQUEST);
        let e = err(r#"{"t": 1} x"#);
        assert_eq!(e.status, StatusCode::BAD_REQUEST);
        assert_eq!(e.problem.errors[0].field, "body");
    }

    #[test]
    fn paths_join() {
        assert_eq!(join_path("frames[2]", "x"), "frames[2].x");
        assert_eq!(join_path("estimator", "[1]"), "estimator[1]");
        assert_eq!(join_path("", "x"), "x");
        assert_eq!(join_path("frames[2]", ""), "frames[2]");
    }
}
