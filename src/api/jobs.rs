//! The jobs API: `POST /v1/jobs/rho-optimization` (dataset inline as the CSV pair of
//! `shared/data`), `GET /v1/jobs`, `GET /v1/jobs/{id}`, `DELETE /v1/jobs/{id}` (cancel), and
//! `POST /v1/sessions/{id}/rho` (apply a fitted ρ to a live SDC session).
//!
//! The dataset is parsed and validated (CSV, benchmark overlap, frame count, settings) in
//! the handler, on the blocking pool, before any job exists: a malformed dataset is a
//! problem naming `ultrasound_csv` / `camera_csv` (with the CSV line) or the `spec` field,
//! and nothing is created.

use std::time::{SystemTime, UNIX_EPOCH};

use axum::Json;
use axum::extract::{Path, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use uuid::Uuid;

use super::dto::SessionDto;
use super::problem::{ApiError, ApiJson, Problem, ProblemType, check_json_content_type};
use super::routes::{frame_problem, lookup};
use crate::app::AppState;
use crate::data::DataError;
use crate::jobs::{Job, JobInput, JobState, SubmitError};
use crate::model::sdc::{Rho, RhoError};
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
    pub ultrasound_csv: String,
    /// `*.camera.csv`: `t,x,y,phi`.
    pub camera_csv: String,
    /// A label for the report (default `holdout`).
    #[serde(default)]
    pub name: Option<String>,
}

/// A ρ-fitting job: the dataset inline plus optional settings.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateRhoJob {
    /// `*.ultrasound.csv` of the recording to fit on (the format of `shared/data`).
    pub ultrasound_csv: String,
    /// `*.camera.csv`, the benchmark.
    pub camera_csv: String,
    /// A label for the report (default `dataset`).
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

/// A job.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct JobDto {
    /// Job id.
    pub id: Uuid,
    /// Always `rho-optimization`.
    pub kind: String,
    /// `queued`, `running`, `succeeded`, `failed` or `cancelled`.
    #[schema(example = "running")]
    pub state: String,
    /// Label of the fitted recording.
    pub name: String,
    /// A cancellation was requested (a running job stops at its next check).
    pub cancel_requested: bool,
    /// Submission time, Unix seconds.
    pub created_at: f64,
    /// Start time, Unix seconds.
    pub started_at: Option<f64>,
    /// End time, Unix seconds.
    pub finished_at: Option<f64>,
    /// Latest progress (null before the first evaluation).
    pub progress: Option<JobProgressDto>,
    /// The fitted ρ (succeeded, or the best so far when cancelled mid-run).
    pub rho: Option<[f64; 5]>,
    /// The full report (`TuningReport` of the core: fitted point, score, baselines incl.
    /// Table 6 and EKF, grid, runs, termination, validation) once finished.
    #[schema(value_type = Option<Object>)]
    pub result: Option<TuningReport>,
    /// Why the job failed.
    pub error: Option<String>,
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
            kind: "rho-optimization".into(),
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
            rho: st.result.as_ref().map(|r| r.fit.best.rho.weights()),
            result: st.result,
            error: st.error,
        }
    }
}

/// All jobs kept in memory.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct JobList {
    /// Number of jobs listed.
    pub count: usize,
    /// Jobs, newest first (results omitted: GET the job).
    pub jobs: Vec<JobDto>,
}

/// Apply SDC weights to a live session: exactly one of `rho` and `job`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ApplyRho {
    /// Weights of A1–A5 on the probability simplex.
    #[serde(default)]
    pub rho: Option<[f64; 5]>,
    /// A succeeded `rho-optimization` job whose fitted ρ to apply.
    #[serde(default)]
    pub job: Option<String>,
}

fn data_error(field: &str, e: &DataError) -> ApiError {
    let what = if field.starts_with("holdout") {
        "held-out "
    } else {
        ""
    };
    ApiError::new(
        ProblemType::InvalidDataset,
        format!("{what}{}: {e}; no job was created", csv_name(field)),
        field,
    )
}

fn csv_name(field: &str) -> &'static str {
    if field.ends_with("camera_csv") {
        "camera CSV"
    } else {
        "ultrasound CSV"
    }
}

fn benchmark_error(prefix: &str, e: &BenchmarkError) -> ApiError {
    let field = match e {
        BenchmarkError::NonFinite { source_name, .. }
        | BenchmarkError::TimeNotIncreasing { source_name, .. } => {
            if *source_name == "camera" {
                "camera_csv"
            } else {
                "ultrasound_csv"
            }
        }
        // A run shorter than the benchmark's transient has an empty scored span.
        BenchmarkError::InsufficientOverlap {
            scored_start,
            scored_end,
            ..
        } if scored_end <= scored_start => {
            let field = super::problem::join_path(prefix, "ultrasound_csv");
            return ApiError::new(
                ProblemType::InvalidDataset,
                format!(
                    "the run ends at {scored_end:.3} s, before the scored span starts \
                     ({scored_start:.3} s, after spec.benchmark.transient): too few frames; \
                     no job was created"
                ),
                &field,
            );
        }
        BenchmarkError::InsufficientOverlap { .. } => "camera_csv",
        BenchmarkError::TooFewFrames { .. } => "ultrasound_csv",
        BenchmarkError::Config(_) => {
            return ApiError::new(
                ProblemType::InvalidField,
                format!("{e}; no job was created"),
                "spec.benchmark",
            );
        }
    };
    let field = super::problem::join_path(prefix, field);
    ApiError::new(
        ProblemType::InvalidDataset,
        format!("{e}; no job was created"),
        &field,
    )
}

fn tuning_error(prefix: &str, e: &TuningError) -> ApiError {
    match e {
        TuningError::Benchmark(b) => benchmark_error(prefix, b),
        TuningError::Estimator(_) => ApiError::new(
            ProblemType::InvalidField,
            format!("{e}; no job was created"),
            "spec",
        ),
        TuningError::Config(m) => {
            // Messages start with the setting's name (`max_evaluations must be ≥ 10`).
            let name = m
                .split_whitespace()
                .next()
                .filter(|w| !w.is_empty() && w.chars().all(|c| c.is_ascii_lowercase() || c == '_'))
                .unwrap_or("");
            let field = if m.contains("heading_weight") {
                "spec.objective.heading_weight".to_string()
            } else {
                super::problem::join_path("spec.optimizer", name)
            };
            ApiError::new(
                ProblemType::InvalidField,
                format!("{e}; no job was created"),
                &field,
            )
        }
        TuningError::Internal(_) => {
            ApiError::plain(StatusCode::INTERNAL_SERVER_ERROR, e.to_string())
        }
    }
}

fn recording(
    prefix: &str,
    name: &str,
    ultrasound: &str,
    camera: &str,
) -> Result<Recording, ApiError> {
    let us = super::problem::join_path(prefix, "ultrasound_csv");
    let cam = super::problem::join_path(prefix, "camera_csv");
    let run = crate::data::UltrasoundRun::parse(ultrasound).map_err(|e| data_error(&us, &e))?;
    let camera = crate::data::parse_camera(camera).map_err(|e| data_error(&cam, &e))?;
    Ok(Recording {
        name: name.to_string(),
        run,
        camera,
    })
}

/// Parses and validates everything `run_job` would check up front.
fn validate(req: CreateRhoJob) -> Result<JobInput, ApiError> {
    let spec = req.spec;
    spec.optimizer
        .validate()
        .map_err(|e| tuning_error("", &e))?;
    let fit = recording(
        "",
        req.name.as_deref().unwrap_or("dataset"),
        &req.ultrasound_csv,
        &req.camera_csv,
    )?;
    let full = Benchmark::new(&fit.run, &fit.camera, &spec.benchmark)
        .map_err(|e| benchmark_error("", &e))?;
    let fit_bench = match spec.holdout_fraction {
        None => full,
        Some(f) => {
            full.split(f, spec.benchmark.min_frames)
                .map_err(|e| match e {
                    BenchmarkError::Config(m) => ApiError::new(
                        ProblemType::InvalidField,
                        format!("{m}; no job was created"),
                        "spec.holdout_fraction",
                    ),
                    e => benchmark_error("", &e),
                })?
                .0
        }
    };
    Objective::with_benchmark(&fit.run, fit_bench, &spec.objective)
        .map_err(|e| tuning_error("", &e))?;
    let holdout = match &req.holdout {
        None => None,
        Some(h) => {
            let r = recording(
                "holdout",
                h.name.as_deref().unwrap_or("holdout"),
                &h.ultrasound_csv,
                &h.camera_csv,
            )?;
            Objective::new(&r.run, &r.camera, &spec.benchmark, &spec.objective)
                .map_err(|e| tuning_error("holdout", &e))?;
            Some(r)
        }
    };
    Ok(JobInput { spec, fit, holdout })
}

/// Submit a ρ-fitting job.
///
/// The body carries the recording inline as the two CSV texts of `shared/data` (plus an
/// optional held-out recording and `TuningSpec` overrides, e.g.
/// `{"optimizer": {"max_evaluations": 100}}`). It is validated before anything is queued:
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
    let input = tokio::task::spawn_blocking(move || {
        let req: CreateRhoJob = super::problem::parse_json(&bytes)?;
        validate(req)
    })
    .await
    .map_err(|e| ApiError::plain(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))??;
    let job = app.jobs.submit(input).map_err(|e| match e {
        SubmitError::QueueFull { .. } => {
            ApiError::new(ProblemType::JobQueueFull, e.to_string(), "").retry_after(10)
        }
        SubmitError::ShuttingDown => {
            ApiError::new(ProblemType::ShuttingDown, e.to_string(), "").retry_after(1)
        }
    })?;
    tracing::info!(job = %job.id(), fit = %job.name(), "job queued");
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
pub async fn list_jobs(State(app): State<AppState>) -> Json<JobList> {
    let jobs: Vec<JobDto> = app
        .jobs
        .list()
        .iter()
        .map(|j| JobDto {
            result: None,
            ..JobDto::new(j)
        })
        .collect();
    Json(JobList {
        count: jobs.len(),
        jobs,
    })
}

fn job_lookup(app: &AppState, id: &str, field: &str) -> Result<std::sync::Arc<Job>, ApiError> {
    let not_found = || {
        ApiError::new(
            ProblemType::JobNotFound,
            format!("no job `{id}` (finished jobs are kept for an hour)"),
            field,
        )
    };
    let uuid = Uuid::parse_str(id).map_err(|_| not_found())?;
    app.jobs.get(&uuid).ok_or_else(not_found)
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
    Path(id): Path<String>,
) -> Result<Json<JobDto>, ApiError> {
    let job = job_lookup(&app, &id, "id")?;
    Ok(Json(JobDto::new(&job)))
}

/// Cancel a job.
///
/// A queued job is `cancelled` at once; a running one stops at the optimiser's next check
/// (between evaluations and every 100 frames inside one) and then reports `cancelled` with
/// the best point so far. Finished jobs are unchanged. Answers the job as it is now.
#[utoipa::path(
    delete, path = "/v1/jobs/{id}", tag = "jobs",
    params(("id" = String, Path, description = "Job id (UUID)")),
    responses(
        (status = 202, description = "Cancellation requested (or the job had finished)", body = JobDto),
        (status = 404, description = "Unknown job", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn cancel_job(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> Result<(StatusCode, Json<JobDto>), ApiError> {
    let job = job_lookup(&app, &id, "id")?;
    app.jobs.cancel(&job);
    tracing::info!(job = %job.id(), "job cancellation requested");
    Ok((StatusCode::ACCEPTED, Json(JobDto::new(&job))))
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
        (status = 404, description = "Unknown session or job", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The session is not SDC, or the job has not succeeded", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "rho off the simplex, or not exactly one of rho and job", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn apply_rho(
    State(app): State<AppState>,
    Path(id): Path<String>,
    ApiJson(req): ApiJson<ApplyRho>,
) -> Result<Json<SessionDto>, ApiError> {
    let session = lookup(&app, &id)?;
    let rho = match (req.rho, req.job.as_deref()) {
        (Some(w), None) => Rho::new(w).map_err(|e| {
            let field = match e {
                RhoError::BadWeight(i, _) => format!("rho[{i}]"),
                RhoError::NotNormalized(_) => "rho".to_string(),
            };
            ApiError::new(
                ProblemType::InvalidField,
                format!("{e} (rho must lie on the probability simplex)"),
                &field,
            )
        })?,
        (None, Some(job_id)) => {
            let job = job_lookup(&app, job_id, "job")?;
            let st = job.status();
            match (&st.result, st.state) {
                (Some(r), JobState::Succeeded) => r.fit.best.rho,
                _ => {
                    return Err(ApiError::new(
                        ProblemType::JobNotSucceeded,
                        format!(
                            "job `{job_id}` is {}; only a succeeded job's ρ can be applied",
                            st.state.as_str()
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
    let Some((_, pending)) = session.set_rho(rho).map_err(|e| frame_problem(&e))? else {
        return Err(ApiError::new(
            ProblemType::EstimatorNotSdc,
            "the session runs an EKF, which has no SDC weights; create an SDC session",
            "estimator.kind",
        ));
    };
    pending
        .committed(&session)
        .await
        .map_err(|e| frame_problem(&e))?;
    tracing::info!(session = %session.id(), rho = ?rho.weights(), "rho applied");
    Ok(Json(SessionDto::new(&session)))
}
