//! The shared job queue (PostgreSQL store): every replica submits into, answers from and runs
//! jobs of one `jobs` table.
//!
//! - **Submit** ([`JobManager::submit_shared`]): the validated request is stored as JSON.
//!   With a free worker here the job starts here at once (owner this replica, `running`);
//!   otherwise it waits `queued` for whichever replica frees a worker first.
//! - **Claim** ([`JobManager::run_claimer`], every [`CLAIM_EVERY`] and on submission): a
//!   replica with a free worker takes the oldest waiting job, `FOR UPDATE SKIP LOCKED`, so two
//!   replicas never take the same one. A `running` job whose heartbeat is older than the
//!   lease (`lease_secs`) counts as waiting: its replica died, and it is run again from the
//!   start (ρ fits and replays are deterministic, so the result is the one it would have had).
//! - **Heartbeat** (every [`HEARTBEAT`] while it runs): the status as the API renders it is
//!   written with the heartbeat; the answer says whether a cancellation was requested (on any
//!   replica), or that another replica took the job over (this run's outcome is then
//!   dropped).
//! - **Read**: `GET /v1/jobs/{id}` on any replica reads the row, so the status is at most one
//!   heartbeat old.
//! - **Shutdown**: the jobs running here stop and go back to the queue.
//! - Admission: the table's queued and running jobs count against `job_concurrency +
//!   job_queue_depth` and the tenant's `tenant_max_jobs` (checked, then inserted: replicas
//!   submitting at the same instant may pass one or two over).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use tokio::sync::{Notify, OwnedSemaphorePermit};
use tokio_util::sync::CancellationToken;

use super::{
    FINISHED_TTL, Job, JobKind, JobManager, JobRequest, JobState, JobStatus, MAX_FINISHED,
    SubmitError,
};
use crate::auth::TenantId;
use crate::ids::JobId;
use crate::store::{JobRow, PgStore, Store, StoreError, unix_ms_now};

/// How often an idle replica looks for waiting jobs.
pub const CLAIM_EVERY: Duration = Duration::from_millis(250);
/// How often a running job's status and heartbeat are written.
pub const HEARTBEAT: Duration = Duration::from_millis(500);

/// Renders a job's status as the API shows it (the API layer supplies it).
pub type RenderStatus = Box<dyn Fn(&Job) -> serde_json::Value + Send + Sync>;

/// The shared queue's parts.
pub(super) struct SharedQueue {
    store: Arc<Store>,
    render: RenderStatus,
    /// A heartbeat older than this marks a dead replica's job.
    stale: Duration,
    /// Wakes the claimer (a job was queued here).
    work: Notify,
}

fn ms(t: SystemTime) -> i64 {
    t.duration_since(UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_millis()).unwrap_or(i64::MAX))
}

fn pg(store: &Store) -> &PgStore {
    store
        .postgres()
        .expect("the shared queue needs a PostgreSQL store")
}

use crate::session::lease::blocking;

impl JobManager {
    /// Keeps the jobs in `store`'s shared queue (a PostgreSQL store; no effect on SQLite),
    /// their status rendered by `render`; jobs of a replica whose heartbeat is older than
    /// `stale` are run again elsewhere. Also the store replays read from.
    pub fn with_shared_queue(
        mut self,
        store: Arc<Store>,
        render: RenderStatus,
        stale: Duration,
    ) -> Self {
        if store.postgres().is_some() {
            self.shared = Some(SharedQueue {
                store: Arc::clone(&store),
                render,
                stale,
                work: Notify::new(),
            });
        }
        self.with_store(store)
    }

    /// True when the jobs live in the shared queue.
    pub fn is_shared(&self) -> bool {
        self.shared.is_some()
    }

    fn queue(&self) -> &SharedQueue {
        self.shared.as_ref().expect("the shared queue")
    }

    /// [`JobManager::submit`] into the shared queue.
    pub(super) async fn submit_shared(
        self: &Arc<Self>,
        input: JobRequest,
        tenant: &TenantId,
        tenant_limit: usize,
    ) -> Result<Arc<Job>, SubmitError> {
        let q = self.queue();
        let store = Arc::clone(&q.store);
        let who = tenant.to_string();
        let (active, own) = blocking(move || pg(&store).active_jobs(&who))
            .await
            .map_err(|e| SubmitError::Store(e.to_string()))?;
        self.admit(active as usize, own as usize, tenant, tenant_limit)?;
        let request_json =
            serde_json::to_string(&input).map_err(|e| SubmitError::Store(e.to_string()))?;
        let job = Arc::new(Job::submitted(&input, tenant));
        // A free worker here: start here, now.
        let permit = Arc::clone(&self.permits).try_acquire_owned().ok();
        let me = pg(&q.store).ownership().replica.to_string();
        if permit.is_some() {
            let mut st = job.lock();
            st.state = JobState::Running;
            st.started_at = Some(SystemTime::now());
            st.replica = Some(me.clone());
        }
        let row = JobRow {
            id: job.id.to_string(),
            tenant: tenant.to_string(),
            kind: job.kind.as_str().to_string(),
            name: job.name.clone(),
            request_json,
            status: (q.render)(&job),
            state: job.status().state.as_str().to_string(),
            cancel_requested: false,
            owner: permit.as_ref().map(|_| me),
            attempts: i32::from(permit.is_some()),
            created_at_ms: ms(job.status().created_at),
        };
        let store = Arc::clone(&q.store);
        blocking(move || pg(&store).insert_job(row))
            .await
            .map_err(|e| SubmitError::Store(e.to_string()))?;
        match permit {
            Some(permit) => self.start(Arc::clone(&job), input, permit),
            None => q.work.notify_one(),
        }
        Ok(job)
    }

    /// Runs `job` here under the shared queue's heartbeat.
    fn start(self: &Arc<Self>, job: Arc<Job>, input: JobRequest, permit: OwnedSemaphorePermit) {
        self.lock().insert(job.id, Arc::clone(&job));
        let manager = Arc::clone(self);
        tokio::spawn(async move { manager.run_here(job, input, permit).await });
    }

    async fn run_here(
        self: Arc<Self>,
        job: Arc<Job>,
        input: JobRequest,
        permit: OwnedSemaphorePermit,
    ) {
        let q = self.queue();
        let me = pg(&q.store).ownership().replica.to_string();
        job.lock().replica = Some(me);
        let stop = CancellationToken::new();
        let heartbeat = {
            let (manager, job, stop) = (Arc::clone(&self), Arc::clone(&job), stop.clone());
            tokio::spawn(async move {
                let mut tick = tokio::time::interval(HEARTBEAT);
                tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
                loop {
                    tokio::select! {
                        _ = tick.tick() => {}
                        () = stop.cancelled() => break,
                    }
                    let q = manager.queue();
                    let (store, id, status) =
                        (Arc::clone(&q.store), job.id.to_string(), (q.render)(&job));
                    match blocking(move || pg(&store).update_job(&id, "running", status, None))
                        .await
                    {
                        Ok(Some(cancel)) => {
                            if cancel && !job.cancel.swap(true, Ordering::AcqRel) {
                                job.lock().cancel_requested = true;
                                tracing::info!(job = %job.id, "job cancellation requested (shared queue)");
                            }
                        }
                        Ok(None) => {
                            tracing::warn!(job = %job.id, "the job was deleted or another replica took it over; this run stops");
                            job.lost.store(true, Ordering::Release);
                            job.cancel.store(true, Ordering::Release);
                            break;
                        }
                        Err(e) => {
                            tracing::warn!(job = %job.id, error = %e, "job heartbeat failed; retrying")
                        }
                    }
                }
            })
        };
        let state = self.execute(&job, input, permit).await;
        stop.cancel();
        let _ = heartbeat.await;
        self.lock().remove(&job.id);
        if job.lost.load(Ordering::Acquire) {
            return;
        }
        let requeue = job.requeue.load(Ordering::Acquire) && state == JobState::Cancelled;
        let (store, id) = (Arc::clone(&q.store), job.id.to_string());
        let written = if requeue {
            let status = (q.render)(&Job::new(
                job.id,
                job.tenant.clone(),
                job.kind,
                job.name.clone(),
                job.status().created_at,
            ));
            blocking(move || pg(&store).requeue_job(&id, status).map(|_| ())).await
        } else {
            let status = (q.render)(&job);
            let finished = job.status().finished_at.map(ms);
            let state = state.as_str();
            blocking(move || {
                pg(&store)
                    .update_job(&id, state, status, finished)
                    .map(|_| ())
            })
            .await
        };
        match written {
            Ok(()) if requeue => {
                tracing::info!(job = %job.id, "job returned to the shared queue (shutdown)")
            }
            Ok(()) => {}
            Err(e) => tracing::error!(job = %job.id, error = %e,
                "the job's outcome could not be written; another replica runs it again once its heartbeat is stale"),
        }
    }

    /// Takes waiting jobs while workers are free, every [`CLAIM_EVERY`] or when woken, until
    /// `shutdown`; drops finished jobs past [`FINISHED_TTL`] (at most [`MAX_FINISHED`] kept)
    /// once a minute.
    pub async fn run_claimer(self: Arc<Self>, shutdown: CancellationToken) {
        if self.shared.is_none() {
            return;
        }
        let mut last_prune = tokio::time::Instant::now() - Duration::from_secs(60);
        loop {
            tokio::select! {
                () = tokio::time::sleep(CLAIM_EVERY) => {}
                () = self.queue().work.notified() => {}
                () = shutdown.cancelled() => break,
            }
            while !self.closed.load(Ordering::Acquire) {
                let Ok(permit) = Arc::clone(&self.permits).try_acquire_owned() else {
                    break;
                };
                let (store, stale) = (Arc::clone(&self.queue().store), self.queue().stale);
                match blocking(move || pg(&store).claim_job(stale)).await {
                    Ok(Some(row)) => self.claimed(row, permit).await,
                    Ok(None) => break,
                    Err(e) => {
                        tracing::warn!(error = %e, "claiming a job from the shared queue failed");
                        break;
                    }
                }
            }
            if last_prune.elapsed() >= Duration::from_secs(60) {
                last_prune = tokio::time::Instant::now();
                let store = Arc::clone(&self.queue().store);
                let before = unix_ms_now() - FINISHED_TTL.as_millis() as i64;
                if let Err(e) =
                    blocking(move || pg(&store).prune_jobs(before, MAX_FINISHED as i64)).await
                {
                    tracing::warn!(error = %e, "pruning finished jobs failed");
                }
            }
        }
    }

    /// Starts a job claimed from the queue (or fails it when its request no longer reads).
    async fn claimed(self: &Arc<Self>, row: JobRow, permit: OwnedSemaphorePermit) {
        let created =
            UNIX_EPOCH + Duration::from_millis(u64::try_from(row.created_at_ms).unwrap_or(0));
        let parsed = (|| {
            let id: JobId = row.id.parse().map_err(|e| format!("job id: {e}"))?;
            let tenant: TenantId = row.tenant.parse().map_err(|e| format!("tenant: {e}"))?;
            let kind = JobKind::parse(&row.kind).ok_or_else(|| format!("kind `{}`", row.kind))?;
            let input: JobRequest = serde_json::from_str(&row.request_json)
                .map_err(|e| format!("the stored request does not read: {e}"))?;
            Ok::<_, String>((id, tenant, kind, input))
        })();
        match parsed {
            Ok((id, tenant, kind, input)) => {
                if row.attempts > 1 {
                    tracing::warn!(job = %id, attempts = row.attempts, "job taken over from a replica that stopped; running it again");
                }
                let job = Arc::new(Job::new(id, tenant, kind, row.name, created));
                tracing::info!(job = %job.id, kind = kind.as_str(), "job claimed from the shared queue");
                self.start(job, input, permit);
            }
            Err(reason) => {
                tracing::error!(job = %row.id, %reason, "a claimed job cannot run; marked failed");
                let status = serde_json::json!({"id": row.id, "kind": row.kind, "state": "failed",
                    "name": row.name, "cancel_requested": row.cancel_requested,
                    "created_at": row.created_at_ms as f64 / 1e3, "error": reason});
                let store = Arc::clone(&self.queue().store);
                let now = unix_ms_now();
                let _ =
                    blocking(move || pg(&store).update_job(&row.id, "failed", status, Some(now)))
                        .await;
            }
        }
    }

    /// Waits up to `limit` for the jobs running here to end (shutdown: they stop at their next
    /// cancellation check and are written back to the queue).
    pub async fn wait_idle(&self, limit: Duration) {
        let deadline = tokio::time::Instant::now() + limit;
        while !self.lock().is_empty() && tokio::time::Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// The shared queue's job `id` (`None`: no such job).
    pub async fn shared_job(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        let (store, id) = (Arc::clone(&self.queue().store), id.to_string());
        blocking(move || pg(&store).job(&id)).await
    }

    /// Every job of the shared queue, newest first.
    pub async fn shared_jobs(&self) -> Result<Vec<JobRow>, StoreError> {
        let store = Arc::clone(&self.queue().store);
        blocking(move || pg(&store).jobs()).await
    }

    /// Requests the cancellation of shared job `row` (see [`PgStore::cancel_job`]); the row
    /// as it is now.
    pub async fn cancel_shared(&self, row: &JobRow) -> Result<Option<JobRow>, StoreError> {
        let q = self.queue();
        let created =
            UNIX_EPOCH + Duration::from_millis(u64::try_from(row.created_at_ms).unwrap_or(0));
        let cancelled = match (
            row.id.parse(),
            row.tenant.parse(),
            JobKind::parse(&row.kind),
        ) {
            (Ok(id), Ok(tenant), Some(kind)) => {
                let job = Job::new(id, tenant, kind, row.name.clone(), created);
                job.cancel.store(true, Ordering::Release);
                job.finish(JobState::Cancelled, |st| st.cancel_requested = true);
                (q.render)(&job)
            }
            _ => row.status.clone(),
        };
        let (store, id) = (Arc::clone(&q.store), row.id.clone());
        let now = unix_ms_now();
        blocking(move || pg(&store).cancel_job(&id, cancelled, now)).await
    }

    /// Deletes shared job `row`: its row goes, so no replica answers for it or claims it; a
    /// replica running it stops at its next heartbeat (at once when it runs here) without
    /// writing an outcome (it stays in this replica's own table, which `list` shows, until its
    /// worker has stopped).
    pub async fn delete_shared(&self, row: &JobRow) -> Result<(), StoreError> {
        if let Some(job) = row
            .id
            .parse()
            .ok()
            .and_then(|id| self.lock().get(&id).cloned())
        {
            job.lost.store(true, Ordering::Release);
            job.cancel.store(true, Ordering::Release);
        }
        let (store, id) = (Arc::clone(&self.queue().store), row.id.clone());
        blocking(move || pg(&store).delete_job(&id).map(|_| ())).await
    }
}

impl Job {
    /// A new queued job of `tenant` doing `input`, submitted now.
    pub(super) fn submitted(input: &JobRequest, tenant: &TenantId) -> Job {
        Job::new(
            JobId::random(),
            tenant.clone(),
            input.kind(),
            input.name().to_string(),
            SystemTime::now(),
        )
    }

    /// A new queued job.
    pub(super) fn new(
        id: JobId,
        tenant: TenantId,
        kind: JobKind,
        name: String,
        created_at: SystemTime,
    ) -> Job {
        Job {
            id,
            tenant,
            kind,
            name,
            cancel: AtomicBool::new(false),
            requeue: AtomicBool::new(false),
            lost: AtomicBool::new(false),
            deleted: AtomicBool::new(false),
            status: std::sync::Mutex::new(JobStatus::queued(created_at)),
            finished: std::sync::Mutex::new(None),
        }
    }
}
