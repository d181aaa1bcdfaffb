//! Building and running the service: state, middleware stack, graceful shutdown.
//!
//! [`Application::build`] binds the listener (port 0 picks a free port, see
//! [`Application::local_addr`]); [`Application::run_until_stopped`] serves until the given
//! signal. Shutdown: readiness turns 503, the shared [`CancellationToken`] is cancelled (every
//! WebSocket closes with 1001 — axum's graceful shutdown does not wait for upgraded sockets, so
//! they are tracked in a [`TaskTracker`]), axum drains in-flight requests, and everything is
//! given `shutdown_grace_secs` in total.

use std::future::Future;
use std::net::SocketAddr;
use std::ops::Deref;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use axum::Router;
use axum::body::Bytes;
use axum::extract::DefaultBodyLimit;
use axum::http::{HeaderName, Request, StatusCode};
use axum::serve::ListenerExt;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tower_http::LatencyUnit;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::timeout::TimeoutLayer;
use tower_http::trace::{DefaultOnResponse, TraceLayer};
use tracing::Level;

use crate::api;
use crate::auth::{Access, AuthMode, Gate, GateLimits, KeyRecord, KeySet, Role, TenantId};
use crate::config::ServiceConfig;
use crate::jobs::JobManager;
use crate::metrics::Metrics;
use crate::session::Registry;
use crate::store::{SessionRow, Store, StoreOptions};

/// The response header naming the replica that answered (its `replica_id`).
pub const REPLICA_HEADER: HeaderName = HeaderName::from_static("x-microswim-replica");

/// Everything handlers share.
#[derive(Debug)]
pub struct Shared {
    /// Settings.
    pub config: ServiceConfig,
    /// Metric handles.
    pub metrics: Metrics,
    /// Live sessions.
    pub registry: Registry,
    /// Tuning jobs.
    pub jobs: Arc<JobManager>,
    /// Cancelled when shutdown begins.
    pub shutdown: CancellationToken,
    /// WebSocket connection tasks.
    pub tracker: TaskTracker,
    /// The OpenAPI document served at `/openapi.json`.
    pub openapi_json: Bytes,
    /// Authentication, roles and rates.
    pub gate: Gate,
    /// The simulated feeds running (`max_simulations`).
    pub simulations: crate::session::simulation::SimulationSlots,
    /// Past the overload budget? (`POST /v1/sessions` answers 503 while it is.)
    pub overload: api::overload::Budget,
    ready: AtomicBool,
    /// Open sessions of the store are still being rebuilt (start-up, in the background).
    restoring: AtomicBool,
}

/// Cheaply clonable handle on [`Shared`].
#[derive(Debug, Clone)]
pub struct AppState(Arc<Shared>);

impl Deref for AppState {
    type Target = Shared;
    fn deref(&self) -> &Shared {
        &self.0
    }
}

impl AppState {
    /// State for `config`: opens the store (if any) and lists its open sessions, which
    /// [`crate::session::durable::restore_all`] rebuilds (the state reports [`AppState::is_restoring`] until then).
    fn new(config: ServiceConfig) -> std::io::Result<(Self, Vec<SessionRow>)> {
        let metrics = Metrics::new().map_err(std::io::Error::other)?;
        let mut pending = Vec::new();
        let mut registry =
            Registry::new(config.max_sessions, config.session_ttl(), metrics.clone());
        if let Some(location) = config.store_location() {
            let opts = StoreOptions {
                synchronous: config.db_synchronous,
                ..StoreOptions::default()
            };
            let store = Store::open_at(&location, opts, config.ownership()).map_err(|e| {
                std::io::Error::other(format!("opening the store ({location}): {e}"))
            })?;
            tracing::info!(store = %location, synchronous = ?config.db_synchronous, "store open");
            if let Some(pg) = store.postgres() {
                // Shared by replicas: a session is rebuilt by the replica its requests reach,
                // when that replica takes its lease (session::lease), not all at start-up.
                tracing::info!(replica = %pg.ownership().replica, lease_secs = pg.ownership().lease_secs(),
                    "PostgreSQL store: sessions are served under leases");
            } else {
                pending = store
                    .list_sessions()
                    .map_err(|e| std::io::Error::other(format!("reading the store: {e}")))?
                    .into_iter()
                    .filter(|r| r.closed_at_ms.is_none())
                    .collect();
            }
            registry = registry.with_store(Arc::new(store));
        } else {
            tracing::warn!(
                "running without a store (db_path empty): sessions do not survive a restart"
            );
        }
        let gate = build_gate(&config, registry.store().map(|s| &**s))?;
        let mut jobs = JobManager::new(
            config.job_concurrency,
            config.job_queue_depth,
            metrics.clone(),
        );
        if let Some(store) = registry.store() {
            // PostgreSQL: the jobs live in the store, shared by the replicas; their status is
            // kept as `GET /v1/jobs/{id}` renders it. SQLite: replays read from the store.
            let render: crate::jobs::shared::RenderStatus = Box::new(|job| {
                serde_json::to_value(api::jobs::JobDto::new(job)).unwrap_or_default()
            });
            jobs = jobs.with_shared_queue(Arc::clone(store), render, config.ownership().lease);
        }
        let jobs = Arc::new(jobs);
        let state = AppState(Arc::new(Shared {
            config,
            metrics,
            registry,
            jobs,
            shutdown: CancellationToken::new(),
            tracker: TaskTracker::new(),
            openapi_json: Bytes::from(api::openapi_json()),
            gate,
            simulations: Default::default(),
            overload: api::overload::Budget::default(),
            ready: AtomicBool::new(true),
            restoring: AtomicBool::new(!pending.is_empty()),
        }));
        Ok((state, pending))
    }

    /// True while open sessions of the store are being rebuilt after a start: `/readyz` and
    /// every `/v1` route answer 503 `restoring` (a client would otherwise see its session as
    /// unknown); `/healthz`, `/metrics` and `/openapi.json` answer.
    pub fn is_restoring(&self) -> bool {
        self.restoring.load(Ordering::Acquire)
    }

    /// True until shutdown begins.
    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::Acquire)
    }

    /// Begins shutdown: readiness off, streams and the server told to stop.
    pub fn begin_shutdown(&self) {
        if self.ready.swap(false, Ordering::AcqRel) {
            tracing::info!("shutdown requested");
        }
        self.jobs.close();
        self.shutdown.cancel();
    }
}

/// The access gate for `config`: the store's keys plus the bootstrap key, and the mode
/// resolved against the listen address (a refusal to start is an error).
fn build_gate(config: &ServiceConfig, store: Option<&Store>) -> std::io::Result<Gate> {
    let stored = match store {
        Some(s) => s
            .keys()
            .map_err(|e| std::io::Error::other(format!("reading the API keys: {e}")))?,
        None => Vec::new(),
    };
    let keys = KeySet::new(stored);
    let bootstrap = config.bootstrap_key.as_ref().map(|t| {
        KeyRecord::new(
            t,
            TenantId::default_tenant(),
            Role::Admin,
            "bootstrap".into(),
            0,
        )
    });
    let usable = keys.active() + usize::from(bootstrap.is_some());
    let access =
        Access::resolve(config.auth, config.listen, usable).map_err(std::io::Error::other)?;
    match access {
        Access::Open if config.auth == AuthMode::Off => tracing::warn!(
            listen = %config.listen,
            "authentication off (auth = off): anyone who reaches the port can read and change every session"
        ),
        Access::Open => tracing::warn!(
            listen = %config.listen,
            "authentication off: loopback address and no API keys; create one with `microswim keys create --tenant NAME --role admin` and restart to require keys"
        ),
        Access::Keys => tracing::info!(
            keys = usable,
            "authentication required (Authorization: Bearer <API key>)"
        ),
    }
    Ok(Gate::new(
        access,
        keys,
        bootstrap,
        GateLimits {
            tenant_requests_per_sec: config.tenant_requests_per_sec,
            auth_failures_per_min: config.auth_failures_per_min,
        },
    ))
}

/// The router with every layer (outermost first: request id, trace, request-id propagation,
/// problem rewriting, metrics, panic catching, timeout, body limit).
pub fn router(state: AppState) -> Router {
    let (routes, _) = api::api_router().split_for_parts();
    let x_request_id = HeaderName::from_static("x-request-id");
    let config = &state.config;
    // Which replica answered (behind a proxy, for logs and the failover rehearsal).
    let replica = config
        .replica_id
        .as_deref()
        .and_then(|r| axum::http::HeaderValue::from_str(r).ok());
    routes
        .fallback(api::problem::not_found)
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            while_restoring,
        ))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            api::auth::gate,
        ))
        .layer(DefaultBodyLimit::max(config.max_body_bytes()))
        .layer(TimeoutLayer::with_status_code(
            StatusCode::SERVICE_UNAVAILABLE,
            config.request_timeout(),
        ))
        .layer(CatchPanicLayer::new())
        .layer(axum::middleware::from_fn_with_state(
            state.metrics.clone(),
            crate::metrics::track_http,
        ))
        .layer(axum::middleware::map_response(
            api::problem::problem_responses,
        ))
        .layer(PropagateRequestIdLayer::new(x_request_id.clone()))
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(|req: &Request<_>| {
                    let route = req
                        .extensions()
                        .get::<axum::extract::MatchedPath>()
                        .map(|p| p.as_str().to_owned())
                        .unwrap_or_default();
                    let id = req
                        .headers()
                        .get("x-request-id")
                        .and_then(|v| v.to_str().ok())
                        .unwrap_or("");
                    tracing::info_span!(
                        "request",
                        method = %req.method(),
                        path = %req.uri().path(),
                        route = %route,
                        request_id = %id,
                    )
                })
                .on_response(
                    DefaultOnResponse::new()
                        .level(Level::INFO)
                        .latency_unit(LatencyUnit::Micros),
                ),
        )
        .layer(SetRequestIdLayer::new(x_request_id, MakeRequestUuid))
        .layer(axum::middleware::map_response(
            move |mut res: axum::response::Response| {
                let replica = replica.clone();
                async move {
                    if let Some(r) = replica {
                        res.headers_mut().insert(REPLICA_HEADER, r);
                    }
                    res
                }
            },
        ))
        .with_state(state)
}

/// While the store's sessions are being rebuilt, every `/v1` request is answered 503
/// `restoring` with `Retry-After: 1` (nothing is read or changed).
async fn while_restoring(
    axum::extract::State(app): axum::extract::State<AppState>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    use axum::response::IntoResponse;
    if app.is_restoring() && req.uri().path().starts_with("/v1/") {
        return api::problem::ApiError::new(
            api::problem::ProblemType::Restoring,
            "the service is rebuilding its sessions from the store; retry shortly",
            "",
        )
        .retry_after(1)
        .into_response();
    }
    next.run(req).await
}

/// A bound, not yet running service.
#[derive(Debug)]
pub struct Application {
    listener: TcpListener,
    /// `metrics_listen`: `/metrics` only, open.
    metrics_listener: Option<TcpListener>,
    state: AppState,
    /// Open sessions of the store, rebuilt once serving has begun.
    pending: Vec<SessionRow>,
}

impl Application {
    /// Binds `config.listen`, builds the state and lists the store's open sessions (rebuilt
    /// by [`Application::run_until_stopped`] in the background, after it starts serving, so
    /// that liveness answers at once however long the records are).
    pub async fn build(config: ServiceConfig) -> std::io::Result<Self> {
        let listener = TcpListener::bind(config.listen).await?;
        let metrics_listener = match config.metrics_listen {
            Some(addr) => Some(TcpListener::bind(addr).await?),
            None => None,
        };
        let mut config = config;
        if config.replica_id.is_none() {
            // The bound port: `listen` may say 0.
            let port = listener.local_addr()?.port();
            config.replica_id = Some(crate::ids::ReplicaId::default_for_port(port).to_string());
        }
        let (state, pending) = AppState::new(config)?;
        Ok(Application {
            listener,
            metrics_listener,
            state,
            pending,
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// The bound `metrics_listen` address, if any.
    pub fn metrics_addr(&self) -> Option<SocketAddr> {
        self.metrics_listener
            .as_ref()
            .and_then(|l| l.local_addr().ok())
    }

    /// The shared state (for tests and embedding).
    pub fn state(&self) -> &AppState {
        &self.state
    }

    /// Serves until `signal` resolves (or [`AppState::begin_shutdown`] is called), then shuts
    /// down gracefully within `shutdown_grace_secs`.
    pub async fn run_until_stopped(
        self,
        signal: impl Future<Output = ()> + Send + 'static,
    ) -> std::io::Result<()> {
        let Application {
            listener,
            metrics_listener,
            state,
            pending,
        } = self;
        if let Some(ml) = metrics_listener {
            let addr = ml.local_addr()?;
            tracing::info!(addr = %addr, "metrics listening (GET /metrics, open)");
            let metrics_only = Router::new()
                .route("/metrics", axum::routing::get(api::routes::metrics))
                .with_state(state.clone());
            let stop = state.shutdown.clone();
            tokio::spawn(async move {
                let served = axum::serve(ml, metrics_only)
                    .with_graceful_shutdown(stop.cancelled_owned())
                    .await;
                if let Err(e) = served {
                    tracing::error!(error = %e, "the metrics listener failed");
                }
            });
        }
        let addr = listener.local_addr()?;
        tracing::info!(
            addr = %addr,
            max_sessions = state.config.max_sessions,
            restoring = pending.len(),
            "listening"
        );
        if !pending.is_empty() {
            let restorer = state.clone();
            tokio::task::spawn_blocking(move || {
                if let Some(store) = restorer.registry.store() {
                    crate::session::durable::restore_all(
                        &restorer.registry,
                        store,
                        pending,
                        &restorer.metrics,
                        &restorer.shutdown,
                    );
                }
                restorer.restoring.store(false, Ordering::Release);
                tracing::info!("ready: restore finished");
            });
        }
        let on_signal = state.clone();
        tokio::spawn(async move {
            tokio::select! {
                () = signal => on_signal.begin_shutdown(),
                () = on_signal.shutdown.cancelled() => {}
            }
        });
        let reaper = spawn_reaper(state.clone());
        let key_reloader = spawn_key_reloader(state.clone());
        let watchdog = spawn_watchdog(state.clone());
        let overload = spawn_overload_monitor(state.clone());
        let retention = spawn_retention(state.clone());
        let leases = spawn_lease_renewal(state.clone());
        let claimer = tokio::spawn(Arc::clone(&state.jobs).run_claimer(state.shutdown.clone()));
        let token = state.shutdown.clone();
        let grace = state.config.shutdown_grace();
        // Small request/response messages: no Nagle delay (axum leaves it on).
        let listener = listener.tap_io(|tcp| {
            if let Err(e) = tcp.set_nodelay(true) {
                tracing::debug!(error = %e, "TCP_NODELAY not set");
            }
        });
        let serve = axum::serve(
            listener,
            router(state.clone()).into_make_service_with_connect_info::<SocketAddr>(),
        )
        .with_graceful_shutdown(token.clone().cancelled_owned());
        let started = tokio::sync::OnceCell::<tokio::time::Instant>::new();
        let drained = async {
            token.cancelled().await;
            let _ = started.set(tokio::time::Instant::now());
            tokio::time::sleep(grace).await;
        };
        tokio::select! {
            r = serve => r?,
            () = drained => tracing::warn!("grace period over with requests still in flight"),
        }
        let t0 = started
            .get()
            .copied()
            .unwrap_or_else(tokio::time::Instant::now);
        state.tracker.close();
        let left = grace.saturating_sub(t0.elapsed());
        if tokio::time::timeout(left, state.tracker.wait())
            .await
            .is_err()
        {
            tracing::warn!(
                open = state.tracker.len(),
                "grace period over with WebSocket streams still open"
            );
        }
        reaper.abort();
        key_reloader.abort();
        watchdog.abort();
        overload.abort();
        retention.abort();
        leases.abort();
        claimer.abort();
        if state.jobs.is_shared() {
            state.jobs.wait_idle(Duration::from_secs(2)).await;
        }
        let releaser = state.clone();
        match tokio::task::spawn_blocking(move || {
            crate::session::lease::release_all(&releaser.registry)
        })
        .await
        {
            Ok(Ok(n)) if n > 0 => tracing::info!(sessions = n, "session leases released"),
            Ok(Err(e)) => {
                tracing::warn!(error = %e, "releasing the session leases failed; they expire instead")
            }
            _ => {}
        }
        state.registry.clear();
        tracing::info!("stopped");
        Ok(())
    }
}

/// The safety watchdog: every 50 ms, sessions with a controller that received no frame for
/// their `watchdog_secs` get the all-tubes-off command.
fn spawn_watchdog(state: AppState) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_millis(50));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = tick.tick() => {
                    let now = crate::session::now_ms();
                    for s in state.registry.list() {
                        if s.check_watchdog(now).is_some() {
                            state.metrics.watchdog_trips.inc();
                            tracing::warn!(session = %s.id(), since_last_frame_secs = s.since_last_frame_secs().unwrap_or(0.0),
                                "watchdog: no frame in time, command set to all tubes off");
                        }
                    }
                }
                () = state.shutdown.cancelled() => break,
            }
        }
    })
}

/// The overload budget ([`api::overload`]): every [`api::overload::BUDGET_WINDOW`], the frames
/// received and answered `overloaded` since the last run decide whether the service is past
/// its budget. Nothing runs with shedding off (`overload_deadline_ms = 0`).
fn spawn_overload_monitor(state: AppState) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        if state.config.overload_deadline().is_none() {
            return;
        }
        let mut tick = tokio::time::interval(api::overload::BUDGET_WINDOW);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut last = state.metrics.frames_received();
        let probe = tokio::time::sleep(api::overload::LAG_PROBE);
        tokio::pin!(probe);
        let mut asked = tokio::time::Instant::now() + api::overload::LAG_PROBE;
        loop {
            tokio::select! {
                () = &mut probe => {
                    let now = tokio::time::Instant::now();
                    state.overload.record_lag(now.saturating_duration_since(asked));
                    asked = now + api::overload::LAG_PROBE;
                    probe.as_mut().reset(asked);
                }
                _ = tick.tick() => {
                    let now = state.metrics.frames_received();
                    state.overload.close_window(
                        now.0.saturating_sub(last.0),
                        now.1.saturating_sub(last.1),
                        &state.metrics,
                    );
                    last = now;
                }
                () = state.shutdown.cancelled() => break,
            }
        }
    })
}

/// Every [`KEY_RELOAD`], re-reads the store's keys, so that keys created or revoked with the
/// `microswim keys` command (another process) take effect without a restart.
fn spawn_key_reloader(state: AppState) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        if state.gate.access() != Access::Keys {
            return;
        }
        let Some(store) = state.registry.store().cloned() else {
            return;
        };
        let mut tick = tokio::time::interval(KEY_RELOAD);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = tick.tick() => {
                    let store = store.clone();
                    let epoch = state.gate.epoch();
                    match tokio::task::spawn_blocking(move || store.keys()).await {
                        Ok(Ok(keys)) => {
                            state.gate.set_keys(KeySet::new(keys), epoch);
                        }
                        Ok(Err(e)) => tracing::warn!(error = %e, "reloading the API keys failed; the previous set stays in force"),
                        Err(_) => {}
                    }
                }
                () = state.shutdown.cancelled() => break,
            }
        }
    })
}

/// Every `retention_interval_secs`, measures the recordings (`microswim_store_recording_bytes`)
/// and deletes the closed ones the retention policy selects (`microswim_recordings_purged_total`;
/// a policy that keeps everything deletes nothing). Without a store nothing runs.
fn spawn_retention(state: AppState) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let Some(store) = state.registry.store().cloned() else {
            return;
        };
        let mut tick = tokio::time::interval(state.config.retention_interval());
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = tick.tick() => retention_pass(&state, store.clone()).await,
                () = state.shutdown.cancelled() => break,
            }
        }
    })
}

/// One run of the retention policy, off the async workers (the store's reads block).
async fn retention_pass(state: &AppState, store: Arc<Store>) {
    let policy = state.config.retention();
    let now = crate::store::unix_ms_now();
    match tokio::task::spawn_blocking(move || store.purge(&policy, now)).await {
        Ok(Ok((plan, failed))) => {
            let bytes = i64::try_from(plan.bytes_after).unwrap_or(i64::MAX);
            state.metrics.recording_bytes.set(bytes);
            for (r, why) in &plan.delete {
                let reason = why.as_str();
                state
                    .metrics
                    .recordings_purged
                    .with_label_values(&[reason])
                    .inc();
                tracing::info!(recording = %r.id, bytes = r.bytes, reason, "retention: recording deleted");
            }
            if let Some(e) = failed {
                tracing::warn!(error = %e, "retention: a recording could not be deleted; retrying next run");
            }
        }
        Ok(Err(e)) => tracing::warn!(error = %e, "retention: reading the recordings' sizes failed"),
        Err(_) => {}
    }
}

/// With a PostgreSQL store, renews this replica's session leases every quarter lease
/// ([`crate::session::lease::renew`]); nothing runs with SQLite.
fn spawn_lease_renewal(state: AppState) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let Some(lease) = state
            .registry
            .store()
            .and_then(|s| s.postgres())
            .map(|pg| pg.ownership().lease)
        else {
            return;
        };
        let mut tick = tokio::time::interval(crate::session::lease::renewal_period(lease));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = tick.tick() => {
                    let s = state.clone();
                    let renewed = tokio::task::spawn_blocking(move || {
                        crate::session::lease::renew(&s.registry, &s.metrics)
                    })
                    .await;
                    if let Ok(Err(e)) = renewed {
                        tracing::warn!(error = %e, "renewing the session leases failed; retrying next period");
                    }
                }
                () = state.shutdown.cancelled() => break,
            }
        }
    })
}

/// How often the store's keys are re-read.
pub const KEY_RELOAD: Duration = Duration::from_secs(2);

fn spawn_reaper(state: AppState) -> tokio::task::JoinHandle<()> {
    let every =
        (state.config.session_ttl() / 4).clamp(Duration::from_millis(50), Duration::from_secs(30));
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(every);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = tick.tick() => { state.registry.reap(); }
                () = state.shutdown.cancelled() => break,
            }
        }
    })
}

/// Resolves on SIGTERM or Ctrl-C.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {}
        () = term => {}
    }
}
