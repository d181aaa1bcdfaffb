//! `/v1/sessions/{id}/simulation`: the server feeds a new session from a virtual swimmer
//! ([`crate::session::simulation`]), so a lab can rehearse without a tank and a newcomer sees
//! a live session (open the dashboard, or watch it) without writing a client.

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};

use super::auth::Caller;
use super::problem::{ApiError, Problem, ProblemType};
use super::routes::{OptionalJson, lookup};
use crate::app::AppState;
use crate::session::simulation::{self, FeedContext, SimulationSpec, SimulationStatus};

/// Feed a new session from a virtual swimmer.
///
/// The server simulates the swimmer of the session's parameters in a tank that may differ from
/// them (`mismatch`), reads it with a simulated ultrasound (noise, drop-outs, speckle jumps) at
/// 30 frames/s × `speed`, and steps the session with every frame as a stream would: each frame
/// is recorded, observers (`…/watch`, the dashboard) see it, and in `closed_loop` the
/// session's controller steers the simulated tubes. The session must be new (no frame, no
/// stream); while the simulation runs a client stream is refused (409). `GET` follows its
/// progress and scores the estimate against the simulated truth. The body is optional (30 s of
/// the open-loop circle, exact model, default ultrasound).
#[utoipa::path(
    post, path = "/v1/sessions/{id}/simulation", tag = "simulation",
    params(("id" = String, Path, description = "Session id (UUID)")),
    request_body(content = SimulationSpec, description = "What to simulate (optional)"),
    responses(
        (status = 202, description = "Started", body = SimulationStatus,
            headers(("location" = String, description = "URL of the simulation"))),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown session", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The session has frames, a stream or a simulation already", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body too large", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "A setting out of range, or `closed_loop` for a session without a controller", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "`max_simulations` running, or shutting down", body = Problem, content_type = "application/problem+json",
            headers(("retry-after" = u32, description = "Seconds to wait"))),
    )
)]
pub async fn start_simulation(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
    OptionalJson(spec): OptionalJson<SimulationSpec>,
) -> Result<Response, ApiError> {
    let session = lookup(&app, &caller, &id).await?;
    if app.shutdown.is_cancelled() {
        return Err(ApiError::new(
            ProblemType::ShuttingDown,
            "the service is shutting down",
            "",
        ));
    }
    let sim = simulation::start(
        &session,
        spec,
        &FeedContext {
            slots: &app.simulations,
            max: app.config.max_simulations,
            metrics: &app.metrics,
            shutdown: &app.shutdown,
            tracker: &app.tracker,
        },
    )?;
    tracing::info!(session = %session.id(), "simulation started");
    let location = format!("/v1/sessions/{}/simulation", session.id());
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, location)],
        Json(sim.status()),
    )
        .into_response())
}

/// A session's simulation: progress, the simulated truth, and the estimate's errors against it.
#[utoipa::path(
    get, path = "/v1/sessions/{id}/simulation", tag = "simulation",
    params(("id" = String, Path, description = "Session id (UUID)")),
    responses(
        (status = 200, description = "The simulation", body = SimulationStatus),
        (status = 404, description = "Unknown session, or a session never simulated (by this process)", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn get_simulation(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
) -> Result<Json<SimulationStatus>, ApiError> {
    Ok(Json(simulation_of(&app, &caller, &id).await?.status()))
}

/// Stop a session's simulation, keeping its status readable (the session and its record stay;
/// the feed ends before its next frame). Stopping an ended simulation changes nothing.
#[utoipa::path(
    post, path = "/v1/sessions/{id}/simulation/stop", tag = "simulation",
    params(("id" = String, Path, description = "Session id (UUID)")),
    responses(
        (status = 200, description = "Stopping (or already ended): the simulation as it is now", body = SimulationStatus),
        (status = 404, description = "Unknown session, or a session never simulated (by this process)", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn stop_simulation(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
) -> Result<Json<SimulationStatus>, ApiError> {
    let sim = simulation_of(&app, &caller, &id).await?;
    sim.stop();
    Ok(Json(sim.status()))
}

/// Delete a session's simulation: stop it and forget its status (`GET` answers 404 from then
/// on). The session, its frames and its record stay, and it cannot be simulated again.
#[utoipa::path(
    delete, path = "/v1/sessions/{id}/simulation", tag = "simulation",
    params(("id" = String, Path, description = "Session id (UUID)")),
    responses(
        (status = 204, description = "Stopped and deleted"),
        (status = 404, description = "Unknown session, or a session never simulated (by this process)", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn delete_simulation(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    simulation_of(&app, &caller, &id).await?.delete();
    Ok(StatusCode::NO_CONTENT)
}

/// The simulation of session `id` (404 naming `id` for an unknown session or one never
/// simulated by this process).
async fn simulation_of(
    app: &AppState,
    caller: &crate::auth::Principal,
    id: &str,
) -> Result<std::sync::Arc<simulation::Simulation>, ApiError> {
    let session = lookup(app, caller, id).await?;
    session
        .simulation()
        .filter(|sim| !sim.is_deleted())
        .cloned()
        .ok_or_else(|| {
        ApiError::new(
            ProblemType::SimulationNotFound,
            "the session has no simulation (none was started, it was deleted, or the server restarted since)",
            "id",
        )
    })
}
