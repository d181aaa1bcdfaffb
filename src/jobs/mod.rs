//! Background jobs: a bounded queue in front of a concurrency limit, each job a blocking
//! computation on tokio's blocking pool (never on the async workers, so a running job cannot
//! stall live sessions). Two kinds share the queue, the limits and the metrics:
//! ρ fitting ([`tuning::run_job`] on an inline dataset) and replay of a recorded session
//! with another estimator configuration ([`replay::run_replay`]).
//!
//! - Admission: at most `job_concurrency + job_queue_depth` jobs are queued or running; one
//!   more is refused ([`SubmitError::QueueFull`]) — nothing is created.
//! - Concurrency: a semaphore with `job_concurrency` permits; a queued job waits for one.
//! - Progress: the optimiser's callback writes the latest [`Progress`] into the job's status
//!   (replay jobs report none: they take milliseconds per thousand frames).
//! - Cancellation: [`JobManager::cancel`] raises the job's flag (polled by the optimiser
//!   between evaluations and every 100 frames inside one, by a replay every 100 frames); a
//!   queued job is cancelled at once.
//! - Memory: the datasets are owned by the worker and dropped when it ends; finished records
//!   (status and report, a few KiB) are kept for [`FINISHED_TTL`] and at most
//!   [`MAX_FINISHED`] of them, oldest dropped first.
//! - Metrics: `microswim_jobs_total{state}` and `microswim_job_duration_seconds` per finished
//!   job.
//! - Shared queue ([`shared`], PostgreSQL store): the jobs live in the store, every replica
//!   answers for every job and runs any queued one; a job whose replica died is run again by
//!   another.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant, SystemTime};

use crate::ids::JobId;
use serde::{Deserialize, Serialize};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::auth::TenantId;
use crate::metrics::Metrics;
use crate::store::Store;
use crate::tuning::{self, Progress, Recording, Termination, TuningReport, TuningSpec};

pub mod replay;
pub mod shared;

pub use replay::{ReplayInput, ReplayReport};

/// Finished records are forgotten after this long.
pub const FINISHED_TTL: Duration = Duration::from_secs(3600);
/// At most this many finished records are kept.
pub const MAX_FINISHED: usize = 64;

/// A job's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobState {
    /// Waiting for a worker.
    Queued,
    /// Optimising.
    Running,
    /// Finished with a report.
    Succeeded,
    /// The optimiser refused the data or settings.
    Failed,
    /// Cancelled (before or while running).
    Cancelled,
}

impl JobState {
    /// The wire name.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    /// Succeeded, failed or cancelled.
    pub fn is_terminal(self) -> bool {
        !matches!(self, JobState::Queued | JobState::Running)
    }
}

/// What a job does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobKind {
    /// ρ fitting on an inline dataset.
    RhoOptimization,
    /// Replay of a recorded session with another estimator configuration.
    Replay,
}

impl JobKind {
    /// The kind of wire name `s`.
    pub fn parse(s: &str) -> Option<JobKind> {
        [JobKind::RhoOptimization, JobKind::Replay]
            .into_iter()
            .find(|k| k.as_str() == s)
    }

    /// The wire name.
    pub fn as_str(self) -> &'static str {
        match self {
            JobKind::RhoOptimization => "rho-optimization",
            JobKind::Replay => "replay",
        }
    }
}

/// A finished job's report.
// Built once per job and kept in the job table, never on a per-frame path: the size
// difference (the replay report carries an estimator configuration) costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum JobResult {
    /// Of a ρ-fitting job.
    Rho(TuningReport),
    /// Of a replay job.
    Replay(ReplayReport),
}

impl JobResult {
    /// The ρ-fitting report, if this is one.
    pub fn tuning(&self) -> Option<&TuningReport> {
        match self {
            JobResult::Rho(r) => Some(r),
            JobResult::Replay(_) => None,
        }
    }

    /// The replay report, if this is one.
    pub fn replay(&self) -> Option<&ReplayReport> {
        match self {
            JobResult::Replay(r) => Some(r),
            JobResult::Rho(_) => None,
        }
    }
}

/// What a job reports.
#[derive(Debug, Clone, PartialEq)]
pub struct JobStatus {
    /// State.
    pub state: JobState,
    /// The latest progress report of a ρ fit (None before the first evaluation).
    pub progress: Option<Progress>,
    /// A ρ fit's best cost against evaluations, from its progress reports.
    pub convergence: tuning::Convergence,
    /// The latest progress report of a replay (None before it started).
    pub replay_progress: Option<replay::ReplayProgress>,
    /// The report (succeeded; also kept when cancelled mid-run: the best point so far, or
    /// the frames replayed so far).
    pub result: Option<JobResult>,
    /// Why it failed.
    pub error: Option<String>,
    /// Cancellation was requested.
    pub cancel_requested: bool,
    /// Submission time.
    pub created_at: SystemTime,
    /// When a worker picked it up.
    pub started_at: Option<SystemTime>,
    /// When it finished.
    pub finished_at: Option<SystemTime>,
    /// The replica running it, or that ran it (shared queue; `None` otherwise).
    pub replica: Option<String>,
}

impl JobStatus {
    /// A job submitted at `created_at`, waiting.
    pub fn queued(created_at: SystemTime) -> Self {
        JobStatus {
            state: JobState::Queued,
            progress: None,
            convergence: tuning::Convergence::default(),
            replay_progress: None,
            result: None,
            error: None,
            cancel_requested: false,
            created_at,
            started_at: None,
            finished_at: None,
            replica: None,
        }
    }
}

/// One job.
#[derive(Debug)]
pub struct Job {
    id: JobId,
    tenant: TenantId,
    kind: JobKind,
    name: String,
    cancel: AtomicBool,
    /// Shared queue: the cancellation is a shutdown's, so the job goes back to the queue.
    requeue: AtomicBool,
    /// Shared queue: another replica took the job over; this run's outcome is not written.
    lost: AtomicBool,
    /// Deleted (`DELETE /v1/jobs/{id}`): no longer found or listed; dropped once finished.
    deleted: AtomicBool,
    status: Mutex<JobStatus>,
    finished: Mutex<Option<Instant>>,
}

impl Job {
    /// The id.
    pub fn id(&self) -> JobId {
        self.id
    }

    /// The owner.
    pub fn tenant(&self) -> &TenantId {
        &self.tenant
    }

    /// What the job does.
    pub fn kind(&self) -> JobKind {
        self.kind
    }

    /// The fit recording's label (replay: the recording's id).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// A copy of the status.
    pub fn status(&self) -> JobStatus {
        self.lock().clone()
    }

    fn lock(&self) -> MutexGuard<'_, JobStatus> {
        self.status.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn finish(&self, state: JobState, f: impl FnOnce(&mut JobStatus)) -> bool {
        let mut st = self.lock();
        if st.state.is_terminal() {
            return false;
        }
        st.state = state;
        st.finished_at = Some(SystemTime::now());
        f(&mut st);
        *self.finished.lock().unwrap_or_else(PoisonError::into_inner) = Some(Instant::now());
        true
    }

    fn finished_since(&self) -> Option<Instant> {
        *self.finished.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn is_deleted(&self) -> bool {
        self.deleted.load(Ordering::Acquire)
    }
}

/// The data and settings of a ρ-fitting job (validated by the caller).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct JobInput {
    /// Settings.
    pub spec: TuningSpec,
    /// The recording fitted on.
    pub fit: Recording,
    /// An optional held-out recording.
    pub holdout: Option<Recording>,
}

/// A job to run (validated by the caller). Its JSON is what the shared queue keeps.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", content = "input", rename_all = "kebab-case")]
pub enum JobRequest {
    /// ρ fitting.
    Rho(Box<JobInput>),
    /// Replay of a recording.
    Replay(Box<ReplayInput>),
}

impl From<JobInput> for JobRequest {
    fn from(i: JobInput) -> Self {
        JobRequest::Rho(Box::new(i))
    }
}

impl From<ReplayInput> for JobRequest {
    fn from(i: ReplayInput) -> Self {
        JobRequest::Replay(Box::new(i))
    }
}

impl JobRequest {
    fn kind(&self) -> JobKind {
        match self {
            JobRequest::Rho(_) => JobKind::RhoOptimization,
            JobRequest::Replay(_) => JobKind::Replay,
        }
    }

    fn name(&self) -> &str {
        match self {
            JobRequest::Rho(i) => &i.fit.name,
            JobRequest::Replay(i) => &i.recording,
        }
    }
}

/// Why a job was not accepted.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SubmitError {
    /// Queue and workers are full.
    #[error("{active} jobs are queued or running (limit {limit}); retry later")]
    QueueFull {
        /// Jobs queued or running.
        active: usize,
        /// `job_concurrency + job_queue_depth`.
        limit: usize,
    },
    /// The tenant's jobs are at its quota.
    #[error("tenant `{tenant}` has {limit} jobs queued or running (its maximum); retry later")]
    TenantFull {
        /// The tenant.
        tenant: TenantId,
        /// Its cap.
        limit: usize,
    },
    /// The service is shutting down.
    #[error("the service is shutting down")]
    ShuttingDown,
    /// The shared queue (the store) could not be used; nothing was queued.
    #[error("the shared job queue is unavailable: {0}")]
    Store(String),
}

/// Holds the jobs; cheap to share behind the app state.
pub struct JobManager {
    /// Every job (memory mode), or the jobs running here (shared queue).
    jobs: Mutex<HashMap<JobId, Arc<Job>>>,
    permits: Arc<Semaphore>,
    concurrency: usize,
    queue_depth: usize,
    metrics: Metrics,
    closed: AtomicBool,
    /// The store replays read their recordings from.
    store: Option<Arc<Store>>,
    /// The shared queue (PostgreSQL store), if any.
    shared: Option<shared::SharedQueue>,
}

impl std::fmt::Debug for JobManager {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("JobManager")
            .field("concurrency", &self.concurrency)
            .field("queue_depth", &self.queue_depth)
            .field("shared", &self.shared.is_some())
            .finish_non_exhaustive()
    }
}

impl JobManager {
    /// `concurrency` workers (at least 1) behind a queue of `queue_depth`.
    pub fn new(concurrency: usize, queue_depth: usize, metrics: Metrics) -> Self {
        let concurrency = concurrency.max(1);
        JobManager {
            jobs: Mutex::new(HashMap::new()),
            permits: Arc::new(Semaphore::new(concurrency)),
            concurrency,
            queue_depth,
            metrics,
            closed: AtomicBool::new(false),
            store: None,
            shared: None,
        }
    }

    /// Replays read their recordings from `store`.
    pub fn with_store(mut self, store: Arc<Store>) -> Self {
        self.store = Some(store);
        self
    }

    fn lock(&self) -> MutexGuard<'_, HashMap<JobId, Arc<Job>>> {
        self.jobs.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Queued plus running jobs allowed.
    pub fn limit(&self) -> usize {
        self.concurrency + self.queue_depth
    }

    /// Admits one more job of `tenant` with `active` jobs queued or running in all and `own`
    /// of its own, or says why not.
    fn admit(
        &self,
        active: usize,
        own: usize,
        tenant: &TenantId,
        tenant_limit: usize,
    ) -> Result<(), SubmitError> {
        if active >= self.limit() {
            return Err(SubmitError::QueueFull {
                active,
                limit: self.limit(),
            });
        }
        if own >= tenant_limit {
            return Err(SubmitError::TenantFull {
                tenant: tenant.clone(),
                limit: tenant_limit,
            });
        }
        Ok(())
    }

    /// Queues a job of `tenant`, which may have at most `tenant_limit` queued or running:
    /// in this process, or in the shared queue ([`shared`]) when there is one.
    pub async fn submit(
        self: &Arc<Self>,
        input: impl Into<JobRequest>,
        tenant: &TenantId,
        tenant_limit: usize,
    ) -> Result<Arc<Job>, SubmitError> {
        let input = input.into();
        if self.closed.load(Ordering::Acquire) {
            return Err(SubmitError::ShuttingDown);
        }
        if self.shared.is_some() {
            self.submit_shared(input, tenant, tenant_limit).await
        } else {
            self.submit_here(input, tenant, tenant_limit)
        }
    }

    /// [`JobManager::submit`] in this process.
    fn submit_here(
        self: &Arc<Self>,
        input: JobRequest,
        tenant: &TenantId,
        tenant_limit: usize,
    ) -> Result<Arc<Job>, SubmitError> {
        let job = {
            let mut jobs = self.lock();
            prune(&mut jobs);
            let active = jobs
                .values()
                .filter(|j| !j.lock().state.is_terminal())
                .count();
            let own = jobs
                .values()
                .filter(|j| &j.tenant == tenant && !j.lock().state.is_terminal())
                .count();
            self.admit(active, own, tenant, tenant_limit)?;
            let job = Arc::new(Job::submitted(&input, tenant));
            jobs.insert(job.id, Arc::clone(&job));
            job
        };
        let manager = Arc::clone(self);
        let j = Arc::clone(&job);
        tokio::spawn(async move {
            let Ok(permit) = Arc::clone(&manager.permits).acquire_owned().await else {
                return;
            };
            manager.execute(&j, input, permit).await;
        });
        Ok(job)
    }

    /// Runs `job` on the blocking pool holding `permit`; records its outcome and metrics.
    async fn execute(
        &self,
        job: &Arc<Job>,
        input: JobRequest,
        permit: OwnedSemaphorePermit,
    ) -> JobState {
        {
            let mut st = job.lock();
            if st.state.is_terminal() {
                return st.state; // cancelled while queued
            }
            st.state = JobState::Running;
            st.started_at = Some(SystemTime::now());
        }
        let store = self.store.clone();
        tracing::info!(job = %job.id, kind = job.kind.as_str(), name = %job.name, "job started");
        let started = Instant::now();
        let worker = Arc::clone(job);
        let outcome = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            match input {
                JobRequest::Rho(input) => {
                    let JobInput { spec, fit, holdout } = *input;
                    let progress = |p: &Progress| {
                        let mut st = worker.lock();
                        st.progress = Some(*p);
                        st.convergence.record(p);
                    };
                    tuning::run_job(&spec, &fit, holdout.as_ref(), &worker.cancel, progress)
                        .map(|r| {
                            let cancelled = r.fit.termination == Termination::Cancelled;
                            (JobResult::Rho(r), cancelled)
                        })
                        .map_err(|e| e.to_string())
                }
                JobRequest::Replay(input) => {
                    let progress =
                        |p: &replay::ReplayProgress| worker.lock().replay_progress = Some(*p);
                    let Some(store) = store else {
                        return Err("replays need the store".to_string());
                    };
                    replay::run_replay(&store, &input, &worker.cancel, progress)
                        .map(|r| {
                            let cancelled = r.cancelled;
                            (JobResult::Replay(r), cancelled)
                        })
                        .map_err(|e| e.to_string())
                }
            }
        })
        .await;
        let secs = started.elapsed().as_secs_f64();
        let state = match outcome {
            Ok(Ok((report, cancelled))) => {
                let state = if cancelled {
                    JobState::Cancelled
                } else {
                    JobState::Succeeded
                };
                job.finish(state, |st| st.result = Some(report));
                state
            }
            Ok(Err(e)) => {
                job.finish(JobState::Failed, |st| st.error = Some(e));
                JobState::Failed
            }
            Err(e) => {
                let msg = format!("the job's worker panicked: {e}");
                job.finish(JobState::Failed, |st| st.error = Some(msg));
                JobState::Failed
            }
        };
        self.metrics.jobs.with_label_values(&[state.as_str()]).inc();
        self.metrics.job_duration.observe(secs);
        tracing::info!(job = %job.id, kind = job.kind.as_str(), state = state.as_str(), secs, "job finished");
        state
    }

    /// The job `id` (not a deleted one).
    pub fn get(&self, id: &JobId) -> Option<Arc<Job>> {
        let mut jobs = self.lock();
        prune(&mut jobs);
        jobs.get(id).filter(|j| !j.is_deleted()).cloned()
    }

    /// Every job, newest first (not the deleted ones).
    pub fn list(&self) -> Vec<Arc<Job>> {
        let mut jobs = self.lock();
        prune(&mut jobs);
        let mut v: Vec<_> = jobs.values().filter(|j| !j.is_deleted()).cloned().collect();
        drop(jobs);
        v.sort_by_key(|j| std::cmp::Reverse(j.lock().created_at));
        v
    }

    /// Requests cancellation: a queued job is cancelled at once, a running one at its next
    /// check (milliseconds in release builds). Finished jobs are unchanged.
    pub fn cancel(&self, job: &Job) {
        job.cancel.store(true, Ordering::Release);
        let queued = {
            let mut st = job.lock();
            if !st.state.is_terminal() {
                st.cancel_requested = true;
            }
            st.state == JobState::Queued
        };
        if queued && job.finish(JobState::Cancelled, |_| {}) {
            self.metrics
                .jobs
                .with_label_values(&[JobState::Cancelled.as_str()])
                .inc();
            self.metrics.job_duration.observe(0.0);
        }
    }

    /// Deletes `job`: cancels it ([`JobManager::cancel`]) and forgets it, so that
    /// [`JobManager::get`] and [`JobManager::list`] no longer answer for it. A running job
    /// keeps its worker, and counts against the limits, until its next cancellation check;
    /// its record is dropped once it has finished.
    pub fn delete(&self, job: &Job) {
        job.deleted.store(true, Ordering::Release);
        self.cancel(job);
        prune(&mut self.lock());
    }

    /// Refuses new jobs and cancels every active one (shutdown). With the shared queue the
    /// jobs running here go back to the queue for another replica instead.
    pub fn close(&self) {
        self.closed.store(true, Ordering::Release);
        for j in self.lock().values() {
            if self.shared.is_some() {
                j.requeue.store(true, Ordering::Release);
                j.cancel.store(true, Ordering::Release);
            } else {
                self.cancel(j);
            }
        }
    }
}

/// Drops deleted jobs that have finished and finished records past the TTL, then the oldest
/// beyond [`MAX_FINISHED`].
fn prune(jobs: &mut HashMap<JobId, Arc<Job>>) {
    jobs.retain(|_, j| {
        j.finished_since()
            .is_none_or(|t| !j.is_deleted() && t.elapsed() < FINISHED_TTL)
    });
    let mut finished: Vec<(Instant, JobId)> = jobs
        .values()
        .filter_map(|j| j.finished_since().map(|t| (t, j.id)))
        .collect();
    if finished.len() > MAX_FINISHED {
        finished.sort();
        for (_, id) in &finished[..finished.len() - MAX_FINISHED] {
            jobs.remove(id);
        }
    }
}
