//! `/v1/recordings`: the durable store's session records — listing, metadata, exports (CSV in
//! the `shared/data` ultrasound format, NDJSON with everything) and deletion.
//!
//! A recording exists for every session created while the service has a store; it is kept
//! when the session is deleted or expires (it is then *closed*), and removed only by
//! `DELETE /v1/recordings/{id}`. Reads run on the blocking pool (SQLite is synchronous) on
//! their own read connection, concurrently with the writer.

use std::sync::Arc;

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use super::auth::Caller;
use super::problem::{ApiError, Problem, ProblemType};
use crate::app::AppState;
use crate::auth::{Principal, Role};
use crate::data::{NoiseHeader, RunHeader};
use crate::ids::SessionId;
use crate::session::StoredConfig;
use crate::store::{SessionRow, Store, StoreError};

/// One recording.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct RecordingDto {
    /// The session id.
    pub id: String,
    /// Creation time, ms since the Unix epoch.
    pub created_at_ms: i64,
    /// When the session was deleted or expired (null while live), ms since the Unix epoch.
    pub closed_at_ms: Option<i64>,
    /// The session is live in this process.
    pub live: bool,
    /// Frames recorded.
    pub frames: u64,
    /// Events recorded (new ρ, client resets).
    pub events: u64,
    /// Time of the last frame in arrival order, s.
    pub last_t: Option<f64>,
}

/// All recordings.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct RecordingList {
    /// Number of recordings.
    pub count: usize,
    /// Recordings by id.
    pub recordings: Vec<RecordingDto>,
}

fn dto(app: &AppState, r: SessionRow) -> RecordingDto {
    // Shared store: an open session is live on whichever replica serves it.
    let shared = app.registry.store().is_some_and(|s| s.postgres().is_some());
    let live = (shared && r.closed_at_ms.is_none())
        || r.id
            .parse::<SessionId>()
            .ok()
            .and_then(|id| app.registry.get(&id))
            .is_some();
    RecordingDto {
        id: r.id,
        created_at_ms: r.created_at_ms,
        closed_at_ms: r.closed_at_ms,
        live,
        frames: r.frames,
        events: r.events,
        last_t: r.last_t,
    }
}

/// True when `caller` may see the recording `row` (its tenant's, or an admin).
pub fn visible(caller: &Principal, row: &SessionRow) -> bool {
    caller.role == Role::Admin
        || StoredConfig::tenant_of(&row.config_json).is_some_and(|t| caller.sees(&t))
}

/// The row of recording `id` if it exists and `caller` may see it (blocking).
fn visible_row(
    store: &Store,
    caller: &Principal,
    id: &str,
) -> Result<Option<SessionRow>, StoreError> {
    Ok(store.session(id)?.filter(|row| visible(caller, row)))
}

fn store_of(app: &AppState) -> Result<Arc<Store>, ApiError> {
    app.registry.store().cloned().ok_or_else(|| {
        ApiError::new(
            ProblemType::NoStore,
            "the service runs without a store (db_path is empty): nothing is recorded",
            "",
        )
    })
}

fn not_found(id: &str) -> ApiError {
    ApiError::new(
        ProblemType::RecordingNotFound,
        format!("no recording `{id}`"),
        "id",
    )
}

/// What a failed store operation of this API was doing.
const READING: &str = "reading the store";

/// Runs a store read on the blocking pool.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, StoreError> + Send + 'static,
) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f)
        .await
        .unwrap_or(Err(StoreError::Closed))
        .map_err(|e| ApiError::from(e).context(READING))
}

/// A store answer with an unknown session as `None` (exports and deletion report it as an
/// error, a lookup as `None`).
fn found<T>(r: Result<T, StoreError>) -> Result<Option<T>, StoreError> {
    match r {
        Ok(v) => Ok(Some(v)),
        Err(StoreError::UnknownSession(_)) => Ok(None),
        Err(e) => Err(e),
    }
}

/// List recordings.
#[utoipa::path(
    get, path = "/v1/recordings", tag = "recordings",
    responses(
        (status = 200, description = "Every recording, by id", body = RecordingList),
        (status = 409, description = "The service runs without a store", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "The store cannot be read", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn list_recordings(
    State(app): State<AppState>,
    Caller(caller): Caller,
) -> Result<Json<RecordingList>, ApiError> {
    let store = store_of(&app)?;
    let rows = blocking(move || store.list_sessions()).await?;
    let recordings: Vec<_> = rows
        .into_iter()
        .filter(|r| visible(&caller, r))
        .map(|r| dto(&app, r))
        .collect();
    Ok(Json(RecordingList {
        count: recordings.len(),
        recordings,
    }))
}

/// One recording's metadata.
#[utoipa::path(
    get, path = "/v1/recordings/{id}", tag = "recordings",
    params(("id" = String, Path, description = "Session id")),
    responses(
        (status = 200, description = "The recording", body = RecordingDto),
        (status = 404, description = "Unknown recording", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The service runs without a store", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "The store cannot be read", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn get_recording(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
) -> Result<Json<RecordingDto>, ApiError> {
    let store = store_of(&app)?;
    let key = id.clone();
    let row = blocking(move || visible_row(&store, &caller, &key))
        .await?
        .ok_or_else(|| not_found(&id))?;
    Ok(Json(dto(&app, row)))
}

/// The recording as CSV in the `shared/data` ultrasound format.
///
/// A `# {json header}` line (scenario = the session id, the swimmer's plant, the position noise
/// σ of the session's estimator), then `t,x,vx,y,vy,x_valid,y_valid,F,tau`: one row per distinct
/// time in time order (late frames sorted in, the two axes of one time merged), `F, tau` the
/// input applied from the row to the next. `microswim estimate` reads it back.
#[utoipa::path(
    get, path = "/v1/recordings/{id}/export.csv", tag = "recordings",
    params(("id" = String, Path, description = "Session id")),
    responses(
        (status = 200, description = "The CSV", body = String, content_type = "text/csv"),
        (status = 404, description = "Unknown recording", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The service runs without a store", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "The store cannot be read", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn export_csv(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let store = store_of(&app)?;
    let key = id.clone();
    let csv = blocking(move || {
        let Some(row) = visible_row(&store, &caller, &key)? else {
            return Ok(None);
        };
        found(store.export_csv(&key, &header_for(&row)))
    })
    .await?
    .ok_or_else(|| not_found(&id))?;
    Ok(attachment(
        csv,
        "text/csv; charset=utf-8",
        &id,
        "ultrasound.csv",
    ))
}

/// The recording as NDJSON: a `session` line (with the stored configuration), then the frames
/// (inputs and outputs) and events in order, losslessly.
#[utoipa::path(
    get, path = "/v1/recordings/{id}/export.ndjson", tag = "recordings",
    params(("id" = String, Path, description = "Session id")),
    responses(
        (status = 200, description = "The NDJSON", body = String, content_type = "application/x-ndjson"),
        (status = 404, description = "Unknown recording", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The service runs without a store", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "The store cannot be read", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn export_ndjson(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let store = store_of(&app)?;
    let key = id.clone();
    let text = blocking(move || {
        if visible_row(&store, &caller, &key)?.is_none() {
            return Ok(None);
        }
        found(store.export_ndjson(&key))
    })
    .await?
    .ok_or_else(|| not_found(&id))?;
    Ok(attachment(text, "application/x-ndjson", &id, "ndjson"))
}

/// Delete a recording (frames and events). A live session's recording cannot be deleted:
/// delete the session first.
#[utoipa::path(
    delete, path = "/v1/recordings/{id}", tag = "recordings",
    params(("id" = String, Path, description = "Session id")),
    responses(
        (status = 204, description = "Deleted"),
        (status = 404, description = "Unknown recording", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The session is live, or the service runs without a store", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "The store failed", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn delete_recording(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    let store = store_of(&app)?;
    let (reader, key) = (store.clone(), id.clone());
    let row = blocking(move || visible_row(&reader, &caller, &key))
        .await?
        .ok_or_else(|| not_found(&id))?;
    // Live here, or (shared store) open and served by whichever replica holds it.
    let live_here = id
        .parse::<SessionId>()
        .is_ok_and(|uuid| app.registry.get(&uuid).is_some());
    if live_here || (store.postgres().is_some() && row.closed_at_ms.is_none()) {
        return Err(ApiError::new(
            ProblemType::RecordingLive,
            "the recording belongs to a live session; DELETE /v1/sessions/{id} first",
            "id",
        ));
    }
    found(store.delete_session(&id).await)
        .map_err(|e| ApiError::from(e).context(READING))?
        .ok_or_else(|| not_found(&id))?;
    tracing::info!(recording = %id, "recording deleted");
    Ok(StatusCode::NO_CONTENT)
}

/// The CSV header of a recording: its swimmer and noise, from the stored configuration when
/// it still resolves (else the default swimmer).
fn header_for(row: &SessionRow) -> RunHeader {
    let spec = StoredConfig::read(&row.config_json).ok().map(|c| c.spec);
    run_header(row.id.clone(), spec.as_ref())
}

/// A `shared/data` run header for a recorded session with configuration `spec` (`None`: the
/// default swimmer, no noise): its plant and its estimator's position noise σ.
pub fn run_header(scenario: String, spec: Option<&crate::session::SessionSpec>) -> RunHeader {
    let params = spec.map_or_else(crate::model::SwimmerParams::default_preset, |s| s.params);
    let sigma = spec.map(|s| s.estimator.filter().noise.sigma_pos);
    RunHeader {
        scenario,
        m: params.mass,
        i0: params.inertia,
        xv1: params.xv1,
        yv2: params.yv2,
        nv3: params.nv3,
        friction: params.friction,
        friction_eps: params.friction_eps,
        noise: NoiseHeader { sigma },
    }
}

fn attachment(body: String, content_type: &'static str, id: &str, ext: &str) -> Response {
    let disposition = HeaderValue::from_str(&format!("attachment; filename=\"{id}.{ext}\""))
        .unwrap_or_else(|_| HeaderValue::from_static("attachment"));
    (
        [
            (header::CONTENT_TYPE, HeaderValue::from_static(content_type)),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        body,
    )
        .into_response()
}
