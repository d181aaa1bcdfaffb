//! The jobs API: `POST /v1/jobs/rho-optimization` (dataset inline as the CSV pair of
//! `shared/data`), `POST /v1/jobs/replay` (a recorded session through another estimator
//! configuration), `GET /v1/jobs`, `GET /v1/jobs/{id}`, `POST /v1/jobs/{id}/cancel` (cancel,
//! keeping the record), `DELETE /v1/jobs/{id}` (cancel and forget), and
//! `POST /v1/sessions/{id}/rho` (apply a fitted ρ to a live SDC session).
//!
//! The dataset is parsed and validated (CSV, benchmark overlap, frame count, settings) in
//! the handler, on the blocking pool, before any job exists: a malformed dataset is a
//! problem naming `ultrasound_csv` / `camera_csv` (with the CSV line) or the `spec` field,
//! and nothing is created.

use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use axum::Json;
use axum::extract::{Path, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::auth::Caller;
use super::dto::{EstimatorRequest, InitialDto, RobustCountersDto, SessionDto};
use super::problem::{ApiError, ApiJson, Problem, ProblemType, check_json_content_type, join_path};
use super::routes::lookup;
use crate::app::AppState;
use crate::auth::Principal;
use crate::data::DataError;
use crate::estimate::EstimatorConfig;
use crate::estimate::robust::{RobustConfig, RobustEstimator};
use crate::ids::JobId;
use crate::jobs::replay::{HealthCounts, SeriesPoint};
use crate::jobs::{
    Job, JobInput, JobKind, JobRequest, JobResult, JobState, ReplayInput, ReplayReport,
};
use crate::model::sdc::Rho;
use crate::session::{SessionSpec, StoredConfig};
use crate::store::{SessionRow, Store, StoreError};
use crate::tuning::{
    Benchmark, BenchmarkError, Objective, Phase, Recording, TuningError, TuningReport, TuningSpec,
};

/// Largest job submission body, bytes (a 900-frame CSV pair is ≈ 300 KB; room for a
/// held-out pair and longer runs).
pub const JOB_BODY_LIMIT: usize = 4 * 1024 * 1024;

/// One recording as the two CSV texts of `shared/data`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DatasetDto {
    /// `*.ultrasound.csv`: a `# {json header}` line, then `t,x,vx,y,vy,x_valid,y_valid,F,tau[,true_*]`.
    #[schema(min_length = 1)]
    pub ultrasound_csv: String,
    /// `*.camera.csv`: `t,x,y,phi`.
    #[schema(min_length = 1)]
    pub camera_csv: String,
    /// A label for the report (default `holdout`).
    #[serde(default)]
    pub name: Option<String>,
}

/// A ρ-fitting job: the dataset (inline, or a recorded session plus its camera benchmark)
/// and optional settings.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateRhoJob {
    /// `*.ultrasound.csv` of the recording to fit on (the format of `shared/data`); exactly
    /// one of this and `recording`.
    #[serde(default)]
    #[schema(min_length = 1)]
    pub ultrasound_csv: Option<String>,
    /// Id of a recorded session in the store to fit on instead (its frames as the
    /// ultrasound run, its swimmer parameters and `sigma_pos` as the run's header).
    #[serde(default)]
    pub recording: Option<String>,
    /// `*.camera.csv`, the benchmark.
    #[schema(min_length = 1)]
    pub camera_csv: String,
    /// A label for the report (default `dataset`, or the recording's id).
    #[serde(default)]
    pub name: Option<String>,
    /// Tuning settings (`TuningSpec` of the core: `benchmark`, `objective`, `optimizer`,
    /// `holdout_fraction`); every member optional, defaults as `microswim optimize`.
    #[serde(default)]
    #[schema(value_type = Object)]
    pub spec: TuningSpec,
    /// Another recording to validate the fitted ρ on.
    #[serde(default)]
    pub holdout: Option<DatasetDto>,
}

/// The latest progress report of a running job.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct JobProgressDto {
    /// Objective evaluations so far (baselines included).
    pub evaluations: usize,
    /// Best cost J so far (null while none is finite).
    pub best_cost: Option<f64>,
    /// Its ρ.
    pub best_rho: [f64; 5],
    /// `baselines`, `grid`, `restarts`, `polish` or `done`.
    pub phase: String,
    /// Seconds since the optimiser started.
    pub elapsed: f64,
}

/// One improvement of a ρ fit's best cost.
#[derive(Debug, Clone, Copy, Serialize, ToSchema)]
pub struct ConvergencePointDto {
    /// Objective evaluations so far (baselines included).
    pub evaluations: usize,
    /// The best cost J after them.
    pub best_cost: f64,
}

/// How far a running replay job is.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ReplayProgressDto {
    /// Frames replayed so far.
    pub frames_done: usize,
    /// Frames in the recording.
    pub frames_total: usize,
    /// Seconds since the replay started (after the record was read).
    pub elapsed: f64,
}

/// A job.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct JobDto {
    /// Job id.
    #[schema(value_type = uuid::Uuid)]
    pub id: JobId,
    /// `rho-optimization` or `replay`.
    #[schema(example = "replay")]
    pub kind: String,
    /// `queued`, `running`, `succeeded`, `failed` or `cancelled`.
    #[schema(example = "running")]
    pub state: String,
    /// Label of the fitted recording (replay: the recording's session id).
    pub name: String,
    /// A cancellation was requested (a running job stops at its next check).
    pub cancel_requested: bool,
    /// Submission time, Unix seconds.
    pub created_at: f64,
    /// Start time, Unix seconds.
    pub started_at: Option<f64>,
    /// End time, Unix seconds.
    pub finished_at: Option<f64>,
    /// Latest progress of a `rho-optimization` job (null before the first evaluation, and
    /// for replays).
    pub progress: Option<JobProgressDto>,
    /// A `rho-optimization` job's best cost against evaluations: a point each time it
    /// improved (at most 256, thinned evenly past that; empty for replays, and in the list).
    pub convergence: Vec<ConvergencePointDto>,
    /// Latest progress of a `replay` job, updated every 100 frames (null before it started,
    /// and for ρ fits).
    pub replay_progress: Option<ReplayProgressDto>,
    /// The fitted ρ (rho-optimization: succeeded, or the best so far when cancelled mid-run).
    pub rho: Option<[f64; 5]>,
    /// The full report once finished: for `rho-optimization` the core's `TuningReport`
    /// (fitted point, score, baselines incl. Table 6 and EKF, grid, runs, termination,
    /// validation), for `replay` a `ReplayReportDto`.
    pub result: Option<JobResultDto>,
    /// Why the job failed.
    pub error: Option<String>,
    /// The replica running the job, or that ran it (shared PostgreSQL store; null otherwise).
    pub replica: Option<String>,
}

fn unix(t: SystemTime) -> f64 {
    t.duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

impl JobDto {
    /// Describes `job`.
    pub fn new(job: &Job) -> Self {
        let st = job.status();
        JobDto {
            id: job.id(),
            kind: job.kind().as_str().into(),
            state: st.state.as_str().into(),
            name: job.name().into(),
            cancel_requested: st.cancel_requested,
            created_at: unix(st.created_at),
            started_at: st.started_at.map(unix),
            finished_at: st.finished_at.map(unix),
            progress: st.progress.map(|p| JobProgressDto {
                evaluations: p.evaluations,
                best_cost: p.best_cost.is_finite().then_some(p.best_cost),
                best_rho: p.best_rho.weights(),
                phase: match p.phase {
                    Phase::Baselines => "baselines",
                    Phase::Grid => "grid",
                    Phase::Restarts => "restarts",
                    Phase::Polish => "polish",
                    Phase::Done => "done",
                }
                .into(),
                elapsed: p.elapsed,
            }),
            convergence: st
                .convergence
                .points()
                .iter()
                .map(|p| ConvergencePointDto {
                    evaluations: p.evaluations,
                    best_cost: p.best_cost,
                })
                .collect(),
            replay_progress: st.replay_progress.map(|p| ReplayProgressDto {
                frames_done: p.frames_done,
                frames_total: p.frames_total,
                elapsed: p.elapsed,
            }),
            rho: st
                .result
                .as_ref()
                .and_then(JobResult::tuning)
                .map(|r| r.fit.best.rho.weights()),
            result: st.result.map(|r| match r {
                JobResult::Rho(r) => JobResultDto::Rho(Box::new(r)),
                JobResult::Replay(r) => JobResultDto::Replay(Box::new(ReplayReportDto::new(&r))),
            }),
            error: st.error,
            replica: st.replica,
        }
    }
}

/// All jobs kept in memory.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct JobList {
    /// Number of jobs listed.
    pub count: usize,
    /// Jobs, newest first (results and convergence omitted: GET the job).
    pub jobs: Vec<JobDto>,
}

/// Apply SDC weights to a live session: exactly one of `rho` and `job`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ApplyRho {
    /// Weights of A1–A5 on the probability simplex.
    #[serde(default)]
    #[schema(value_type = Option<[crate::schema::Fraction; 5]>, inline, min_items = 5, max_items = 5)]
    pub rho: Option<[f64; 5]>,
    /// A succeeded `rho-optimization` job whose fitted ρ to apply.
    #[serde(default)]
    pub job: Option<String>,
}

fn recording(
    prefix: &str,
    name: &str,
    ultrasound: &str,
    camera: &str,
) -> Result<Recording, ApiError> {
    let held_out = if prefix.is_empty() { "" } else { "held-out " };
    let csv = |e: DataError, name: &str, field: &str| {
        ApiError::from(e)
            .context(&format!("{held_out}{name}"))
            .under(&join_path(prefix, field))
    };
    let run = crate::data::UltrasoundRun::parse(ultrasound)
        .map_err(|e| csv(e, "ultrasound CSV", "ultrasound_csv"))?;
    let camera =
        crate::data::parse_camera(camera).map_err(|e| csv(e, "camera CSV", "camera_csv"))?;
    Ok(Recording {
        name: name.to_string(),
        run,
        camera,
    })
}

/// Parses and validates everything `run_job` would check up front.
fn validate(
    req: CreateRhoJob,
    store: Option<Arc<Store>>,
    caller: &Principal,
) -> Result<JobInput, ApiError> {
    let spec = req.spec;
    spec.optimizer.validate()?;
    let (ultrasound, default_name) = match (req.ultrasound_csv, &req.recording) {
        (Some(csv), None) => (csv, "dataset"),
        (None, Some(id)) => (recorded_run_csv(store, caller, id)?, id.as_str()),
        (Some(_), Some(_)) | (None, None) => {
            return Err(ApiError::new(
                ProblemType::InvalidField,
                "give exactly one of `ultrasound_csv` and `recording`; no job was created",
                if req.recording.is_some() {
                    "recording"
                } else {
                    "ultrasound_csv"
                },
            ));
        }
    };
    let fit = recording(
        "",
        req.name.as_deref().unwrap_or(default_name),
        &ultrasound,
        &req.camera_csv,
    )?;
    let full = Benchmark::new(&fit.run, &fit.camera, &spec.benchmark)?;
    let fit_bench = match spec.holdout_fraction {
        None => full,
        Some(f) => {
            full.split(f, spec.benchmark.min_frames)
                .map_err(|e| match e {
                    // Said as the setting's own rule, without "invalid benchmark setting".
                    BenchmarkError::Config(s) => ApiError::new(
                        ProblemType::InvalidField,
                        format!("{s}; no job was created"),
                        &join_path("spec", s.field),
                    ),
                    e => e.into(),
                })?
                .0
        }
    };
    Objective::with_benchmark(&fit.run, fit_bench, &spec.objective)?;
    let holdout = match &req.holdout {
        None => None,
        Some(h) => {
            let r = recording(
                "holdout",
                h.name.as_deref().unwrap_or("holdout"),
                &h.ultrasound_csv,
                &h.camera_csv,
            )?;
            Objective::new(&r.run, &r.camera, &spec.benchmark, &spec.objective).map_err(|e| {
                match e {
                    // The held-out recording's own faults; the settings are the fit's.
                    TuningError::Benchmark(b) if !matches!(b, BenchmarkError::Config(_)) => {
                        ApiError::from(b).under("holdout")
                    }
                    e => e.into(),
                }
            })?;
            Some(r)
        }
    };
    Ok(JobInput { spec, fit, holdout })
}

/// Submit a ρ-fitting job.
///
/// The body carries the recording inline as the two CSV texts of `shared/data` (plus an
/// optional held-out recording and `TuningSpec` overrides, e.g.
/// `{"optimizer": {"max_evaluations": 100}}`), or instead of `ultrasound_csv` the id of a
/// session recorded in the store (`recording`), whose frames are the run (its swimmer
/// parameters and estimator `sigma_pos` the run's header); `camera_csv` is the benchmark
/// either way. It is validated before anything is queued:
/// a malformed dataset (unknown column, non-finite value, too few frames, camera not
/// covering the ultrasound span) is a 422 naming the field and the CSV line; no job is
/// created. The job runs on a worker thread; poll `GET /v1/jobs/{id}`.
#[utoipa::path(
    post, path = "/v1/jobs/rho-optimization", tag = "jobs",
    request_body(content = CreateRhoJob, description = "Dataset (CSV inline) and settings"),
    responses(
        (status = 202, description = "Queued", body = JobDto,
            headers(("location" = String, description = "URL of the job"))),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown recording", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "A recording was named but the service runs without a store", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body too large (limit 4 MiB)", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid dataset or settings; no job was created", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "Job queue full", body = Problem, content_type = "application/problem+json",
            headers(("retry-after" = u32, description = "Seconds to wait"))),
        (status = 503, description = "Shutting down", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn create_rho_job(
    State(app): State<AppState>,
    Caller(caller): Caller,
    req: Request,
) -> Result<Response, ApiError> {
    check_json_content_type(req.headers())?;
    let bytes = axum::body::to_bytes(req.into_body(), JOB_BODY_LIMIT)
        .await
        .map_err(|e| {
            ApiError::new(
                ProblemType::PayloadTooLarge,
                format!("the body could not be read within {JOB_BODY_LIMIT} bytes: {e}"),
                "body",
            )
        })?;
    let store = app.registry.store().cloned();
    let who = caller.clone();
    let input = tokio::task::spawn_blocking(move || {
        let req: CreateRhoJob = super::problem::parse_json(&bytes)?;
        validate(req, store, &who)
    })
    .await
    .map_err(|e| ApiError::plain(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))??;
    submit(&app, &caller, input).await
}

/// Queues a validated job: 202 with its location, or the queue's problem.
async fn submit(
    app: &AppState,
    caller: &Principal,
    input: impl Into<JobRequest>,
) -> Result<Response, ApiError> {
    let submitted = app
        .jobs
        .submit(input, &caller.tenant, app.config.tenant_max_jobs)
        .await;
    let job = submitted.inspect_err(|e| {
        if matches!(e, crate::jobs::SubmitError::TenantFull { .. }) {
            app.metrics
                .quota_refusals
                .with_label_values(&["jobs"])
                .inc();
        }
    })?;
    tracing::info!(job = %job.id(), kind = job.kind().as_str(), name = %job.name(), "job queued");
    let location = HeaderValue::from_str(&format!("/v1/jobs/{}", job.id()))
        .unwrap_or_else(|_| HeaderValue::from_static("/v1/jobs"));
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, location)],
        Json(JobDto::new(&job)),
    )
        .into_response())
}

/// List jobs (kept in memory: finished ones for an hour, at most 64).
#[utoipa::path(
    get, path = "/v1/jobs", tag = "jobs",
    responses((status = 200, description = "Jobs, newest first, without results", body = JobList))
)]
pub async fn list_jobs(
    State(app): State<AppState>,
    Caller(caller): Caller,
) -> Result<Response, ApiError> {
    if app.jobs.is_shared() {
        let rows = app
            .jobs
            .shared_jobs()
            .await
            .map_err(|e| ApiError::from(e).context("listing the jobs"))?;
        let jobs: Vec<serde_json::Value> = rows
            .into_iter()
            .filter(|r| r.tenant.parse().is_ok_and(|t| caller.sees(&t)))
            .map(|r| {
                let mut v = r.status;
                if let Some(o) = v.as_object_mut() {
                    o.insert("result".into(), serde_json::Value::Null);
                    o.insert("convergence".into(), serde_json::json!([]));
                }
                v
            })
            .collect();
        return Ok(Json(serde_json::json!({"count": jobs.len(), "jobs": jobs})).into_response());
    }
    let jobs: Vec<JobDto> = app
        .jobs
        .list()
        .iter()
        .filter(|j| caller.sees(j.tenant()))
        .map(|j| JobDto {
            result: None,
            convergence: Vec::new(),
            ..JobDto::new(j)
        })
        .collect();
    Ok(Json(JobList {
        count: jobs.len(),
        jobs,
    })
    .into_response())
}

/// A job as a handler finds it: this process's, or a row of the shared queue.
enum FoundJob {
    Local(std::sync::Arc<Job>),
    Shared(Box<crate::store::JobRow>),
}

impl FoundJob {
    /// The job as the API shows it.
    fn status(&self) -> serde_json::Value {
        match self {
            FoundJob::Local(j) => serde_json::to_value(JobDto::new(j)).unwrap_or_default(),
            FoundJob::Shared(r) => r.status.clone(),
        }
    }

    /// (kind, state, fitted ρ of a succeeded ρ fit).
    fn outcome(&self) -> (String, String, Option<[f64; 5]>) {
        match self {
            FoundJob::Local(j) => {
                let st = j.status();
                let rho = match (st.result.as_ref().and_then(JobResult::tuning), st.state) {
                    (Some(r), JobState::Succeeded) => Some(r.fit.best.rho.weights()),
                    _ => None,
                };
                (j.kind().as_str().into(), st.state.as_str().into(), rho)
            }
            FoundJob::Shared(r) => {
                let rho = (r.state == "succeeded")
                    .then(|| serde_json::from_value::<[f64; 5]>(r.status["rho"].clone()).ok())
                    .flatten();
                (r.kind.clone(), r.state.clone(), rho)
            }
        }
    }
}

/// Finds a job the caller may see. `problem` is [`ProblemType::JobNotFound`] for the job in
/// the path and [`ProblemType::UnknownJobReference`] for one named in a body.
async fn job_lookup(
    app: &AppState,
    caller: &Principal,
    id: &str,
    field: &str,
    problem: ProblemType,
) -> Result<FoundJob, ApiError> {
    let not_found = || {
        ApiError::new(
            problem,
            format!("no job `{id}` (finished jobs are kept for an hour)"),
            field,
        )
    };
    let uuid: JobId = id.parse().map_err(|_| not_found())?;
    if app.jobs.is_shared() {
        return app
            .jobs
            .shared_job(uuid.as_str())
            .await
            .map_err(|e| ApiError::from(e).context("reading the job"))?
            .filter(|r| r.tenant.parse().is_ok_and(|t| caller.sees(&t)))
            .map(|r| FoundJob::Shared(Box::new(r)))
            .ok_or_else(not_found);
    }
    app.jobs
        .get(&uuid)
        .filter(|j| caller.sees(j.tenant()))
        .map(FoundJob::Local)
        .ok_or_else(not_found)
}

/// Get a job: state, progress, result.
#[utoipa::path(
    get, path = "/v1/jobs/{id}", tag = "jobs",
    params(("id" = String, Path, description = "Job id (UUID)")),
    responses(
        (status = 200, description = "The job", body = JobDto),
        (status = 404, description = "Unknown job", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn get_job(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let job = job_lookup(&app, &caller, &id, "id", ProblemType::JobNotFound).await?;
    Ok(Json(job.status()))
}

/// Cancel a job, keeping it.
///
/// A queued job is `cancelled` at once; a running one stops at the optimiser's next check
/// (between evaluations and every 100 frames inside one) and then reports `cancelled` with
/// the best point so far, readable with `GET /v1/jobs/{id}` as any finished job's. Finished
/// jobs are unchanged. Answers the job as it is now.
#[utoipa::path(
    post, path = "/v1/jobs/{id}/cancel", tag = "jobs",
    params(("id" = String, Path, description = "Job id (UUID)")),
    responses(
        (status = 202, description = "Cancellation requested (or the job had finished)", body = JobDto),
        (status = 404, description = "Unknown job", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn cancel_job(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
) -> Result<(StatusCode, Json<serde_json::Value>), ApiError> {
    let job = job_lookup(&app, &caller, &id, "id", ProblemType::JobNotFound).await?;
    let now = match job {
        FoundJob::Local(j) => {
            app.jobs.cancel(&j);
            FoundJob::Local(j)
        }
        FoundJob::Shared(row) => app
            .jobs
            .cancel_shared(&row)
            .await
            .map_err(|e| ApiError::from(e).context("cancelling the job"))?
            .map_or(FoundJob::Shared(row), |r| FoundJob::Shared(Box::new(r))),
    };
    tracing::info!(job = %id, "job cancellation requested");
    Ok((StatusCode::ACCEPTED, Json(now.status())))
}

/// Delete a job: cancel it if it is queued or running, and forget it.
///
/// From then on `GET /v1/jobs/{id}` answers 404 and the list leaves it out; a running job
/// stops at its next check (as with `POST /v1/jobs/{id}/cancel`) and its result is dropped.
/// To keep a cancelled job's best point, cancel it instead.
#[utoipa::path(
    delete, path = "/v1/jobs/{id}", tag = "jobs",
    params(("id" = String, Path, description = "Job id (UUID)")),
    responses(
        (status = 204, description = "Deleted"),
        (status = 404, description = "Unknown job", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn delete_job(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    match job_lookup(&app, &caller, &id, "id", ProblemType::JobNotFound).await? {
        FoundJob::Local(j) => app.jobs.delete(&j),
        FoundJob::Shared(row) => {
            app.jobs
                .delete_shared(&row)
                .await
                .map_err(|e| ApiError::from(e).context("deleting the job"))?;
        }
    }
    tracing::info!(job = %id, "job deleted");
    Ok(StatusCode::NO_CONTENT)
}

/// Apply SDC weights to a live session, keeping its estimate.
///
/// `{"rho": [..5]}` or `{"job": "<id of a succeeded rho-optimization job>"}`. The estimator
/// keeps its state (mean, covariance, time); the next frame uses the new gain matrix, and
/// later resets use the new ρ. Only for SDC sessions (409 for an EKF).
#[utoipa::path(
    post, path = "/v1/sessions/{id}/rho", tag = "sessions",
    params(("id" = String, Path, description = "Session id (UUID)")),
    request_body(content = ApplyRho, description = "The weights or the job that fitted them"),
    responses(
        (status = 200, description = "Applied; the session with its new estimator settings", body = SessionDto),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown session", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The session is not SDC, or the job has not succeeded", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "rho off the simplex, not exactly one of rho and job, or no such job", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn apply_rho(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
    ApiJson(req): ApiJson<ApplyRho>,
) -> Result<Json<SessionDto>, ApiError> {
    let session = lookup(&app, &caller, &id).await?;
    let rho = match (req.rho, req.job.as_deref()) {
        (Some(w), None) => Rho::new(w)?,
        (None, Some(job_id)) => {
            let job = job_lookup(
                &app,
                &caller,
                job_id,
                "job",
                ProblemType::UnknownJobReference,
            )
            .await?;
            match job.outcome() {
                (_, _, Some(w)) => Rho::new(w)?,
                (kind, _, None) if kind != JobKind::RhoOptimization.as_str() => {
                    return Err(ApiError::new(
                        ProblemType::JobNotSucceeded,
                        format!(
                            "job `{job_id}` is a {kind} job; only a rho-optimization job's ρ can be applied"
                        ),
                        "job",
                    ));
                }
                (_, state, None) => {
                    return Err(ApiError::new(
                        ProblemType::JobNotSucceeded,
                        format!(
                            "job `{job_id}` is {state}; only a succeeded job's ρ can be applied"
                        ),
                        "job",
                    ));
                }
            }
        }
        _ => {
            return Err(ApiError::new(
                ProblemType::InvalidField,
                "give exactly one of `rho` and `job`",
                "body",
            ));
        }
    };
    let Some((_, pending)) = session.set_rho(rho)? else {
        return Err(ApiError::new(
            ProblemType::EstimatorNotSdc,
            "the session runs an EKF, which has no SDC weights; create an SDC session",
            "estimator.kind",
        ));
    };
    pending.committed(&session).await?;
    tracing::info!(session = %session.id(), rho = ?rho.weights(), "rho applied");
    Ok(Json(SessionDto::new(&session)))
}

// === replay jobs ===

/// Largest recording a replay job returns a per-frame series for (≈ 11 min at 30 Hz; a
/// finished job is kept in memory for an hour).
pub const MAX_SERIES_FRAMES: u64 = 20_000;

/// A replay job: a recorded session through another estimator configuration, compared with
/// what the session estimated. Members other than `recording` default to the recording's
/// own configuration (as created).
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateReplayJob {
    /// Id of the recorded session (live or closed) in the store.
    pub recording: String,
    /// Estimator settings, as at session creation (default: the recording's).
    #[serde(default)]
    pub estimator: Option<EstimatorRequest>,
    /// Robust wrapper settings (default: the recording's).
    #[serde(default)]
    pub robust: Option<RobustConfig>,
    /// Initial state, also for recorded resets without their own (default: the recording's).
    #[serde(default)]
    pub initial: Option<InitialDto>,
    /// Return a per-frame series (recordings of at most 20000 frames).
    #[serde(default)]
    pub series: bool,
}

/// A position and heading (SI; φ unwrapped as estimated).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct PoseDto {
    /// x, m.
    pub x: f64,
    /// y, m.
    pub y: f64,
    /// φ, rad.
    pub phi: f64,
}

impl From<[f64; 3]> for PoseDto {
    fn from([x, y, phi]: [f64; 3]) -> Self {
        PoseDto { x, y, phi }
    }
}

/// One frame of a replay series.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct ReplaySeriesPointDto {
    /// Sequence number in the recording.
    pub seq: u64,
    /// Frame time, s.
    pub t: f64,
    /// The recorded estimate (null: no stored output).
    pub recorded: Option<PoseDto>,
    /// The replayed estimate (null: refused by the replayed estimator).
    pub replayed: Option<PoseDto>,
    /// σ of the replayed estimate.
    pub replayed_std: Option<PoseDto>,
}

impl From<&SeriesPoint> for ReplaySeriesPointDto {
    fn from(p: &SeriesPoint) -> Self {
        ReplaySeriesPointDto {
            seq: p.seq.get(),
            t: p.t,
            recorded: p.recorded.map(Into::into),
            replayed: p.replayed.map(Into::into),
            replayed_std: p.replayed_std.map(Into::into),
        }
    }
}

/// Per-component difference of two states, SI (null: not finite).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct StateDiffDto {
    /// x, m.
    pub x: Option<f64>,
    /// ẋ, m/s.
    pub vx: Option<f64>,
    /// y, m.
    pub y: Option<f64>,
    /// ẏ, m/s.
    pub vy: Option<f64>,
    /// φ (wrapped difference), rad.
    pub phi: Option<f64>,
    /// φ̇, rad/s.
    pub omega: Option<f64>,
}

fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

/// Recorded vs replayed over the frames both estimated.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct ReplayComparisonDto {
    /// Frames with both a recorded and a replayed estimate.
    pub compared: usize,
    /// RMS position difference √(Δx² + Δy²), m (null: not finite).
    pub rms_position_diff: Option<f64>,
    /// RMS heading difference (wrapped), rad (null: not finite).
    pub rms_heading_diff: Option<f64>,
    /// Largest |replayed − recorded| per state component.
    pub max_abs_diff: StateDiffDto,
    /// Frames whose health differs.
    pub health_changes: usize,
    /// Mean recorded NIS.
    pub recorded_mean_nis: Option<f64>,
    /// Mean replayed NIS.
    pub replayed_mean_nis: Option<f64>,
    /// Nothing refused and every replayed state equal to its recording bit for bit.
    pub exact: bool,
}

/// Frames per health.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
pub struct HealthCountsDto {
    /// `ok`.
    pub ok: u64,
    /// `degraded`.
    pub degraded: u64,
    /// `lost`.
    pub lost: u64,
    /// `diverged`.
    pub diverged: u64,
}

impl From<HealthCounts> for HealthCountsDto {
    fn from(h: HealthCounts) -> Self {
        HealthCountsDto {
            ok: h.ok,
            degraded: h.degraded,
            lost: h.lost,
            diverged: h.diverged,
        }
    }
}

/// Recorded events met during a replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
pub struct ReplayEventsDto {
    /// `rho` events applied (SDC replay without an explicit ρ).
    pub rho_applied: u64,
    /// `rho` events skipped (EKF replay, or the job gave its own ρ).
    pub rho_skipped: u64,
    /// `reset` events applied (re-initialised at the event's initial state or the job's).
    pub resets: u64,
}

/// A refused frame.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct RefusalDto {
    /// Sequence number.
    pub seq: u64,
    /// Why.
    pub reason: String,
}

/// The result of a replay job.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct ReplayReportDto {
    /// The recorded session's id.
    pub recording: String,
    /// Estimator settings replayed with (as started; recorded ρ events may change ρ).
    pub estimator: EstimatorConfig,
    /// Frames in the recording.
    pub frames: usize,
    /// Frames fed to the replayed estimator (all unless cancelled).
    pub replayed: usize,
    /// Frames the replayed estimator refused.
    pub refused: usize,
    /// The first refusal.
    pub first_refused: Option<RefusalDto>,
    /// Recorded events applied or skipped.
    pub events: ReplayEventsDto,
    /// Recorded vs replayed.
    pub comparison: ReplayComparisonDto,
    /// Health of the replayed frames.
    pub replayed_health: HealthCountsDto,
    /// Health of the recorded frames.
    pub recorded_health: HealthCountsDto,
    /// The replayed estimator's wrapper counters.
    pub robust_counters: RobustCountersDto,
    /// The replay stopped early on a cancellation.
    pub cancelled: bool,
    /// Replay wall time, s.
    pub elapsed: f64,
    /// Time reading the record from the store, s.
    pub read_secs: f64,
    /// Per-frame series (`series: true`).
    pub series: Option<Vec<ReplaySeriesPointDto>>,
}

impl ReplayReportDto {
    /// The wire form of `r`.
    pub fn new(r: &ReplayReport) -> Self {
        let c = &r.comparison;
        let d = c.max_abs_diff.map(finite);
        ReplayReportDto {
            recording: r.recording.clone(),
            estimator: r.estimator.clone(),
            frames: r.frames,
            replayed: r.replayed,
            refused: r.refused,
            first_refused: r.first_refused.as_ref().map(|(seq, reason)| RefusalDto {
                seq: seq.get(),
                reason: reason.clone(),
            }),
            events: ReplayEventsDto {
                rho_applied: r.events.rho_applied,
                rho_skipped: r.events.rho_skipped,
                resets: r.events.resets,
            },
            comparison: ReplayComparisonDto {
                compared: c.compared,
                rms_position_diff: finite(c.rms_position_diff),
                rms_heading_diff: finite(c.rms_heading_diff),
                max_abs_diff: StateDiffDto {
                    x: d[0],
                    vx: d[1],
                    y: d[2],
                    vy: d[3],
                    phi: d[4],
                    omega: d[5],
                },
                health_changes: c.health_changes,
                recorded_mean_nis: c.recorded_mean_nis.and_then(finite),
                replayed_mean_nis: c.replayed_mean_nis.and_then(finite),
                exact: c.is_exact(),
            },
            replayed_health: r.replayed_health.into(),
            recorded_health: r.recorded_health.into(),
            robust_counters: RobustCountersDto {
                late_accepted: r.robust_counters.late_accepted,
                too_late: r.robust_counters.too_late,
                resets: r.robust_counters.resets,
                stale_readings: r.robust_counters.stale_readings,
            },
            cancelled: r.cancelled,
            elapsed: r.elapsed,
            read_secs: r.read_secs,
            series: r
                .series
                .as_ref()
                .map(|s| s.iter().map(Into::into).collect()),
        }
    }
}

/// A finished job's report: the core's `TuningReport` (rho-optimization) or a
/// [`ReplayReportDto`] (replay).
///
/// The schema is written by hand: the tuning report is documented as an object with `fit`
/// (its shape is the core's), the replay report by reference.
#[derive(Debug, Clone, Serialize)]
#[serde(untagged)]
pub enum JobResultDto {
    /// rho-optimization.
    Rho(Box<TuningReport>),
    /// replay.
    Replay(Box<ReplayReportDto>),
}

impl utoipa::PartialSchema for JobResultDto {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{ObjectBuilder, OneOfBuilder, Ref, Type};
        let tuning = ObjectBuilder::new()
            .schema_type(Type::Object)
            .required("fitted_on")
            .required("fit")
            .description(Some(
                "rho-optimization: the core's `TuningReport` (fitted_on, benchmark, fit, validation).",
            ));
        OneOfBuilder::new()
            .item(tuning)
            .item(Ref::from_schema_name("ReplayReportDto"))
            .description(Some(
                "The report of a finished job: a `TuningReport` (rho-optimization) or a `ReplayReportDto` (replay).",
            ))
            .into()
    }
}

impl ToSchema for JobResultDto {
    fn schemas(
        schemas: &mut Vec<(
            String,
            utoipa::openapi::RefOr<utoipa::openapi::schema::Schema>,
        )>,
    ) {
        schemas.push((
            "ReplayReportDto".into(),
            <ReplayReportDto as utoipa::PartialSchema>::schema(),
        ));
        <ReplayReportDto as ToSchema>::schemas(schemas);
    }
}

/// What a failed store read of a job's recording was doing.
const RECORDING_UNREADABLE: &str = "the recording could not be read";

fn recording_not_found(id: &str) -> ApiError {
    ApiError::new(
        ProblemType::RecordingNotFound,
        format!("no recording `{id}` in the store; no job was created"),
        "recording",
    )
}

fn no_store(what: &str) -> ApiError {
    ApiError::new(
        ProblemType::NoStore,
        format!(
            "the service runs without a store (db_path empty), so there are no recordings {what}"
        ),
        "recording",
    )
}

/// The recording's row and the session configuration it was created with (blocking); another
/// tenant's recording is answered like an unknown one.
fn recorded_spec(
    store: &Store,
    caller: &Principal,
    id: &str,
) -> Result<(SessionRow, SessionSpec), ApiError> {
    let row = match store.session(id) {
        Ok(Some(row)) if super::recordings::visible(caller, &row) => row,
        Ok(Some(_)) => return Err(recording_not_found(id)),
        Ok(None) | Err(StoreError::Invalid(_)) => return Err(recording_not_found(id)),
        Err(e) => return Err(ApiError::from(e).context(RECORDING_UNREADABLE)),
    };
    let unreadable = |why: String| {
        ApiError::new(
            ProblemType::InvalidField,
            format!(
                "the recording's stored configuration does not resolve in this build ({why}); no job was created"
            ),
            "recording",
        )
    };
    let spec = StoredConfig::read(&row.config_json)
        .map_err(|e| unreadable(e.to_string()))?
        .spec;
    Ok((row, spec))
}

/// A recorded session as the text of a `shared/data` ultrasound CSV (blocking): its frames
/// (inputs as applied), a header with its swimmer parameters and its estimator's `sigma_pos`.
fn recorded_run_csv(
    store: Option<Arc<Store>>,
    caller: &Principal,
    id: &str,
) -> Result<String, ApiError> {
    let store = store.ok_or_else(|| no_store("to fit on"))?;
    let (_, spec) = recorded_spec(&store, caller, id)?;
    let header = super::recordings::run_header(format!("recording {id}"), Some(&spec));
    store
        .export_csv(id, &header)
        .map_err(|e| ApiError::from(e).context(RECORDING_UNREADABLE))
}

/// Reads the recording's row and resolves its configuration, then the job's (blocking).
fn validate_replay(
    store: Arc<Store>,
    caller: &Principal,
    req: CreateReplayJob,
) -> Result<ReplayInput, ApiError> {
    let (row, spec) = recorded_spec(&store, caller, &req.recording)?;
    let explicit_rho = req.estimator.as_ref().is_some_and(|e| e.rho.is_some());
    let estimator = match &req.estimator {
        Some(e) => e.resolve()?,
        None => spec.estimator.clone(),
    };
    let robust = req.robust.unwrap_or(spec.robust);
    let initial = match &req.initial {
        Some(i) => i.resolve()?,
        None => spec.initial,
    };
    if req.series && row.frames > MAX_SERIES_FRAMES {
        return Err(ApiError::new(
            ProblemType::InvalidField,
            format!(
                "the recording has {} frames; a series is returned for at most {MAX_SERIES_FRAMES}; no job was created",
                row.frames
            ),
            "series",
        ));
    }
    // What the worker builds, refused here rather than as a failed job.
    RobustEstimator::new(&spec.params, &estimator, &initial, robust)?;
    let apply_rho_events = matches!(estimator, EstimatorConfig::Sdc(_)) && !explicit_rho;
    let limits = spec.resolved_limits()?;
    Ok(ReplayInput {
        recording: req.recording,
        limits,
        params: spec.params,
        estimator,
        initial,
        robust,
        apply_rho_events,
        series: req.series,
    })
}

/// Submit a replay job: a recorded session through another estimator configuration.
///
/// The recording's frames are fed in arrival order with the input the session applied,
/// exactly as the session stepped them; recorded resets re-initialise the replayed estimator
/// (at the reset's initial state, else the job's), recorded ρ changes are applied when the
/// replay runs SDC without an explicit `estimator.rho`. The result compares the replayed
/// estimates with the recorded ones (RMS and largest differences, health changes, mean NIS)
/// and, with `series: true`, gives them frame by frame. Validated before anything is queued
/// (404 unknown recording, 409 without a store, 422 naming the field); then queued with the
/// ρ-fitting jobs (same queue, limits, cancellation). Poll `GET /v1/jobs/{id}`.
#[utoipa::path(
    post, path = "/v1/jobs/replay", tag = "jobs",
    request_body(content = CreateReplayJob, description = "The recording and the configuration to replay it with"),
    responses(
        (status = 202, description = "Queued", body = JobDto,
            headers(("location" = String, description = "URL of the job"))),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown recording", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The service runs without a store", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid estimator, robust or initial settings; no job was created", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "Job queue full", body = Problem, content_type = "application/problem+json",
            headers(("retry-after" = u32, description = "Seconds to wait"))),
        (status = 503, description = "Shutting down, or the store could not be read", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn create_replay_job(
    State(app): State<AppState>,
    Caller(caller): Caller,
    ApiJson(req): ApiJson<CreateReplayJob>,
) -> Result<Response, ApiError> {
    let Some(store) = app.registry.store().cloned() else {
        return Err(no_store("to replay"));
    };
    let who = caller.clone();
    let input = tokio::task::spawn_blocking(move || validate_replay(store, &who, req))
        .await
        .map_err(|e| ApiError::plain(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))??;
    submit(&app, &caller, input).await
}
