//! REST handlers: sessions, measurements, health, metrics and the OpenAPI document.

use std::sync::Arc;

use axum::Json;
use axum::extract::{FromRequest, Path, Query, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use serde::de::DeserializeOwned;
use utoipa::IntoParams;

use super::auth::Caller;
use super::dto::{
    BatchReply, CreateSession, EstimateReply, FrameMessage, Frames, Health, ResetRequest,
    SessionDto, SessionList, SessionSummary,
};
use super::problem::{ApiError, ApiJson, Problem, ProblemType, check_json_content_type, read_body};
use crate::app::AppState;
use crate::auth::Principal;
use crate::ids::SessionId;
use crate::session::{CreateError, Session, SessionError, StoredConfig, lease};

/// `?covariance=true` adds the full covariance to each estimate (any other parameter is
/// refused with 400).
#[derive(Debug, Clone, Copy, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct CovarianceQuery {
    /// Include the full 6×6 covariance (default false).
    #[serde(default)]
    pub covariance: bool,
}

/// A JSON body that may be absent: no bytes at all read as `T::default()` (the OpenAPI
/// document says the body is optional). A body of only whitespace is not JSON: 400 problem.
#[derive(Debug, Clone)]
pub struct OptionalJson<T>(pub T);

impl<T: DeserializeOwned + Default, S: Send + Sync> FromRequest<S> for OptionalJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let headers = req.headers().clone();
        let bytes = read_body(req, state).await?;
        if bytes.is_empty() {
            return Ok(OptionalJson(T::default()));
        }
        check_json_content_type(&headers)?;
        super::problem::parse_json(&bytes).map(OptionalJson)
    }
}

/// The live session `id` if `caller` may see it (404 problem naming `id` otherwise: another
/// tenant's session is answered like an unknown one). With a PostgreSQL store the session is
/// served by this replica, taken over from another if need be ([`lease::serve_here`]).
pub async fn lookup(
    app: &AppState,
    caller: &Principal,
    id: &str,
) -> Result<Arc<Session>, ApiError> {
    let not_found = || {
        ApiError::new(
            ProblemType::SessionNotFound,
            format!("no session `{id}` (it may have expired or been deleted)"),
            "id",
        )
    };
    let uuid: SessionId = id.parse().map_err(|_| not_found())?;
    lease::serve_here(&app.registry, uuid, &app.metrics)
        .await?
        .filter(|s| caller.sees(s.tenant()))
        .ok_or_else(not_found)
}

fn shutting_down() -> ApiError {
    ApiError::new(
        ProblemType::ShuttingDown,
        "the service is shutting down",
        "",
    )
    .retry_after(1)
}

/// Create a session.
///
/// Every member is optional: `{}` (or an empty body) gives the default swimmer, an EKF and the
/// default initial state. Parameters are validated; the answer echoes the resolved
/// configuration (with physical-consistency warnings for the thesis preset).
#[utoipa::path(
    post, path = "/v1/sessions", tag = "sessions",
    request_body(content = CreateSession, description = "Session configuration (SI units)"),
    responses(
        (status = 201, description = "Created", body = SessionDto,
            headers(("location" = String, description = "URL of the new session"))),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body too large", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid configuration (e.g. negative mass, rho off the simplex)", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Session cap reached, shutting down, or past the overload budget (`urn:microswim:problem:overloaded`: more than 10 % of the last second's frames were answered `overloaded`)", body = Problem, content_type = "application/problem+json",
            headers(("retry-after" = u32, description = "Seconds to wait"))),
    )
)]
pub async fn create_session(
    State(app): State<AppState>,
    Caller(caller): Caller,
    OptionalJson(req): OptionalJson<CreateSession>,
) -> Result<Response, ApiError> {
    if app.shutdown.is_cancelled() {
        return Err(shutting_down());
    }
    if app.overload.is_past() {
        app.metrics.overload_refusals.inc();
        return Err(ApiError::new(
            ProblemType::Overloaded,
            format!(
                "the service is past its overload budget ({:.0} % of the last second's frames were answered `overloaded`); retry when the load drops",
                100.0 * app.metrics.overload_fraction.get()
            ),
            "",
        )
        .retry_after(crate::api::overload::RETRY_AFTER_SECS));
    }
    let spec = req.resolve()?;
    let stored = StoredConfig::new(&spec, &caller.tenant).to_json();
    let session = app
        .registry
        .create(spec, &caller.tenant, app.config.tenant_max_sessions)
        .inspect_err(|e| match e {
            CreateError::TenantFull { .. } => {
                app.metrics
                    .quota_refusals
                    .with_label_values(&["sessions"])
                    .inc();
            }
            CreateError::Build(SessionError::Implausible(_)) => {
                app.metrics
                    .implausible
                    .with_label_values(&["initial"])
                    .inc();
            }
            _ => {}
        })?;
    let id = session.id();
    if let Some(store) = session.store() {
        let created = store
            .create_session(id.as_str(), &stored, crate::store::unix_ms_now())
            .await;
        if let Err(e) = created {
            app.registry.discard(&id);
            return Err(ApiError::from(e).context("the session could not be recorded"));
        }
    }
    let dto = SessionDto::new(&session);
    for w in &dto.warnings {
        tracing::warn!(session = %id, warning = %w, "swimmer parameters are physically inconsistent");
    }
    tracing::info!(session = %id, kind = session.spec().estimator.kind().as_str(), "session created");
    let location = HeaderValue::from_str(&format!("/v1/sessions/{id}"))
        .unwrap_or_else(|_| HeaderValue::from_static("/v1/sessions"));
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, location)],
        Json(dto),
    )
        .into_response())
}

/// List sessions.
#[utoipa::path(
    get, path = "/v1/sessions", tag = "sessions",
    responses(
        (status = 200, description = "All live sessions, oldest first", body = SessionList),
        (status = 503, description = "The shared store could not be read", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn list_sessions(
    State(app): State<AppState>,
    Caller(caller): Caller,
) -> Result<Json<SessionList>, ApiError> {
    if let Some(store) = app.registry.store().filter(|s| s.postgres().is_some()) {
        return list_shared(&app, &caller, Arc::clone(store)).await;
    }
    let mut sessions = app.registry.list();
    sessions.retain(|s| caller.sees(s.tenant()));
    // Oldest first, by creation order (creation times tie within a millisecond).
    sessions.sort_by_key(|s| s.serial());
    Ok(Json(SessionList {
        count: sessions.len(),
        max_sessions: app.registry.max(),
        sessions: sessions.iter().map(|s| SessionSummary::new(s)).collect(),
    }))
}

/// The listing with a shared (PostgreSQL) store: every open session of the store the caller
/// may see, oldest first; those this replica serves as [`SessionSummary::new`] says, the others
/// from their rows.
async fn list_shared(
    app: &AppState,
    caller: &Principal,
    store: Arc<crate::store::Store>,
) -> Result<Json<SessionList>, ApiError> {
    let rows = tokio::task::spawn_blocking(move || store.list_sessions())
        .await
        .map_err(|e| ApiError::new(ProblemType::StoreUnavailable, e.to_string(), ""))?
        .map_err(|e| ApiError::from(e).context("listing the sessions"))?;
    let mut rows: Vec<_> = rows
        .into_iter()
        .filter(|r| r.closed_at_ms.is_none() && super::recordings::visible(caller, r))
        .collect();
    rows.sort_by(|a, b| (a.created_at_ms, &a.id).cmp(&(b.created_at_ms, &b.id)));
    let now = crate::session::now_ms();
    let sessions: Vec<SessionSummary> = rows
        .iter()
        .filter_map(|r| {
            let local =
                r.id.parse::<SessionId>()
                    .ok()
                    .and_then(|id| app.registry.peek(&id))
                    .filter(|s| s.holds_lease(now));
            match local {
                Some(s) => Some(SessionSummary::new(&s)),
                None => SessionSummary::from_row(r),
            }
        })
        .collect();
    Ok(Json(SessionList {
        count: sessions.len(),
        max_sessions: app.registry.max(),
        sessions,
    }))
}

/// Get a session: configuration, progress and the latest estimate.
#[utoipa::path(
    get, path = "/v1/sessions/{id}", tag = "sessions",
    params(("id" = String, Path, description = "Session id (UUID)")),
    responses(
        (status = 200, description = "The session", body = SessionDto),
        (status = 404, description = "Unknown session", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn get_session(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
) -> Result<Json<SessionDto>, ApiError> {
    let s = lookup(&app, &caller, &id).await?;
    Ok(Json(SessionDto::new(&s)))
}

/// Delete a session (an attached stream is closed with code 1000). Its recording stays in the
/// store (`/v1/recordings/{id}`) until deleted there.
#[utoipa::path(
    delete, path = "/v1/sessions/{id}", tag = "sessions",
    params(("id" = String, Path, description = "Session id (UUID)")),
    responses(
        (status = 204, description = "Deleted"),
        (status = 404, description = "Unknown session", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn delete_session(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    let s = lookup(&app, &caller, &id).await?;
    if let Some((_, Some(ack))) = app.registry.remove(&s.id())
        && let Err(e) = ack.await
    {
        // The session is gone from memory; its record stays open and would be restored
        // at the next start. Say so rather than pretend.
        tracing::error!(session = %s.id(), error = %e, "closing the session's record failed");
        return Err(ApiError::from(e).context(
            "the session was removed but its record could not be closed (it would be \
             restored at the next start)",
        ));
    }
    tracing::info!(session = %s.id(), "session deleted");
    Ok(StatusCode::NO_CONTENT)
}

/// Re-initialise a session's estimator (at its own or a new initial state).
#[utoipa::path(
    post, path = "/v1/sessions/{id}/reset", tag = "sessions",
    params(("id" = String, Path, description = "Session id (UUID)")),
    request_body(content = ResetRequest, description = "Optional new initial state"),
    responses(
        (status = 200, description = "Reset", body = SessionDto),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown session", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body too large", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid initial state", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn reset_session(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
    OptionalJson(req): OptionalJson<ResetRequest>,
) -> Result<Json<SessionDto>, ApiError> {
    let s = lookup(&app, &caller, &id).await?;
    let initial = req.initial.as_ref().map(|i| i.resolve()).transpose()?;
    s.reset(initial.as_ref())?.committed(&s).await?;
    app.metrics
        .resets
        .with_label_values(&[crate::metrics::reset_reason::CLIENT])
        .inc();
    Ok(Json(SessionDto::new(&s)))
}

/// Fuse one frame or a batch of frames.
///
/// A frame is `{"t", "x"?, "y"?, "vx"?, "vy"?, "applied"?}` (SI); a batch `{"frames": [...]}`.
/// A batch is atomic: it is validated frame by frame in order and either every frame is
/// fused or none is (the problem names the first failing frame in `index` and
/// `errors[].field`). A refused frame changes nothing.
#[utoipa::path(
    post, path = "/v1/sessions/{id}/measurements", tag = "measurements",
    params(("id" = String, Path, description = "Session id (UUID)"), CovarianceQuery),
    request_body(content = super::dto::MeasurementRequest, description = "One frame or a batch"),
    responses(
        (status = 200, description = "The reply to the frame (`EstimateReply`) or to the batch (`BatchReply`)",
            body = super::dto::reply::MeasurementReply),
        (status = 400, description = "Malformed JSON or query", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown session", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body too large", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Refused frame: non-finite value, time not increasing, gap too large, bad field; nothing changed",
            body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn post_measurements(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
    Query(q): Query<CovarianceQuery>,
    ApiJson(body): ApiJson<FrameMessage>,
) -> Result<Response, ApiError> {
    let session = lookup(&app, &caller, &id).await?;
    match body.rest_body()?.into_frames(app.config.max_batch_frames)? {
        Frames::Single(f) => {
            let (out, pending) = session.step(&f, &app.metrics)?;
            pending.committed(&session).await?;
            Ok(Json(EstimateReply::new(&out, q.covariance)).into_response())
        }
        Frames::Batch(frames) => {
            let mut out = Vec::with_capacity(frames.len());
            session
                .step_batch(&frames, &app.metrics, &mut out)?
                .committed(&session)
                .await?;
            let results = out
                .iter()
                .map(|o| EstimateReply::new(o, q.covariance))
                .collect();
            Ok(Json(BatchReply { results }).into_response())
        }
    }
}

/// Liveness: the process serves requests.
#[utoipa::path(
    get, path = "/healthz", tag = "operations",
    responses((status = 200, description = "Alive", body = Health))
)]
pub async fn healthz(State(app): State<AppState>) -> Json<Health> {
    Json(Health {
        status: if app.is_restoring() {
            "restoring"
        } else {
            "ok"
        }
        .into(),
        sessions: app.registry.len(),
        max_sessions: app.registry.max(),
    })
}

/// Readiness: 200 while accepting work; 503 while the sessions of the store are being rebuilt
/// after a start, and once shutdown began.
#[utoipa::path(
    get, path = "/readyz", tag = "operations",
    responses(
        (status = 200, description = "Ready", body = Health),
        (status = 503, description = "Restoring sessions, or shutting down", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn readyz(State(app): State<AppState>) -> Result<Json<Health>, ApiError> {
    if !app.is_ready() {
        return Err(shutting_down());
    }
    if app.is_restoring() {
        return Err(ApiError::new(
            ProblemType::Restoring,
            "rebuilding the open sessions from the store",
            "",
        )
        .retry_after(1));
    }
    Ok(Json(Health {
        status: "ready".into(),
        sessions: app.registry.len(),
        max_sessions: app.registry.max(),
    }))
}

/// Prometheus metrics (text exposition format 0.0.4).
#[utoipa::path(
    get, path = "/metrics", tag = "operations",
    responses((status = 200, description = "Metrics", body = String, content_type = "text/plain"))
)]
pub async fn metrics(State(app): State<AppState>) -> Response {
    if let Some(store) = app.registry.store() {
        app.metrics.sync_store(store.stats());
    }
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static(crate::metrics::TEXT_FORMAT),
        )],
        app.metrics.encode(),
    )
        .into_response()
}

/// This API's OpenAPI 3.1 document (the same as `openapi/openapi.json`).
#[utoipa::path(
    get, path = "/openapi.json", tag = "operations",
    responses((status = 200, description = "OpenAPI document", body = Object, content_type = "application/json"))
)]
pub async fn openapi_json(State(app): State<AppState>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        app.openapi_json.clone(),
    )
        .into_response()
}

/// The dashboard page (embedded in the binary; everything it shows comes from this API).
const DASHBOARD_HTML: &str = include_str!("dashboard/index.html");

/// The lab's dashboard: sessions, a live session (trajectory with the 2σ ellipse, heading
/// ± 2σ, NIS with gate decisions, velocities, amplitudes per tube), recordings with exports
/// and replays, jobs. Open; it asks for an API key when the service requires one.
#[utoipa::path(
    get, path = "/", tag = "operations",
    responses((status = 200, description = "The dashboard (HTML)", body = String, content_type = "text/html"))
)]
pub async fn dashboard() -> Response {
    (
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static("text/html; charset=utf-8"),
            ),
            (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
        ],
        DASHBOARD_HTML,
    )
        .into_response()
}
