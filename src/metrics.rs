//! Prometheus metrics: one [`Metrics`] of typed handles owned by the app state.
//!
//! Naming follows the Prometheus conventions (base units, `_total` counters) and labels stay
//! low-cardinality: `method`, `route` (the axum route template, never a raw path or a
//! session id), `status`, `kind`, `outcome`, `reason`, `state`. Label values used on the hot
//! path are resolved once at start-up so that recording a step costs a few atomic adds.

use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::Response;
use prometheus::{
    Encoder, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, Opts,
    Registry, TextEncoder,
};

use crate::estimate::{ChannelOutcome, Estimate, EstimatorKind, GainMethod};

/// Buckets of HTTP latency, s (0.5 ms – 10 s).
const HTTP_BUCKETS: [f64; 14] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];
/// Buckets of one estimator step, s (1 µs – 25 ms).
const STEP_BUCKETS: [f64; 14] = [
    1e-6, 2.5e-6, 5e-6, 1e-5, 2.5e-5, 5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2,
];
/// Buckets of the normalised innovation squared (χ² with 1–4 degrees of freedom).
const NIS_BUCKETS: [f64; 12] = [
    0.1, 0.5, 1.0, 2.0, 3.0, 4.0, 6.0, 9.21, 13.28, 20.0, 50.0, 100.0,
];
/// Buckets of a tuning job, s (1 s – 1 h).
const JOB_BUCKETS: [f64; 10] = [
    1.0, 5.0, 15.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0,
];

/// Outcome of one received frame, for `microswim_measurements_total`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameOutcome {
    /// Fused with no channel gated.
    Accepted,
    /// Accepted, but at least one channel was rejected by the χ² gate.
    Gated,
    /// Refused by the service (bad value, time, gap, numerical failure); nothing changed.
    Rejected,
    /// Answered `overloaded` without a step: read later than `overload_deadline_ms` behind its
    /// stream's clock (WebSocket); nothing changed, nothing recorded.
    Overloaded,
}

/// Every metric the service exports.
#[derive(Debug, Clone)]
pub struct Metrics {
    registry: Registry,
    /// `microswim_http_requests_total{method,route,status}`.
    pub http_requests: IntCounterVec,
    /// `microswim_http_request_duration_seconds{method,route}`.
    pub http_duration: HistogramVec,
    step_ekf: Histogram,
    step_sdc: Histogram,
    step_ukf: Histogram,
    care_ok: IntCounter,
    care_fallback: IntCounter,
    care_failed: IntCounter,
    noise_widened: IntCounter,
    covariance_faded: IntCounter,
    frames_accepted: IntCounter,
    frames_gated: IntCounter,
    frames_rejected: IntCounter,
    frames_overloaded: IntCounter,
    nis: Histogram,
    /// `microswim_sessions_active`.
    pub sessions_active: IntGauge,
    /// `microswim_sessions_max` (the configured cap, for alerting on saturation).
    pub sessions_max: IntGauge,
    /// `microswim_sessions_rejected_total`.
    pub sessions_rejected: IntCounter,
    /// `microswim_overload_fraction`: of the frames received in the last second, the fraction
    /// answered `overloaded` (updated once a second).
    pub overload_fraction: prometheus::Gauge,
    /// `microswim_overload_active`: 1 while the service is past its budget (new sessions are
    /// refused with 503), else 0.
    pub overload_active: IntGauge,
    /// `microswim_sessions_overload_refusals_total`: creations refused while past the budget.
    pub overload_refusals: IntCounter,
    /// `microswim_ws_connections_active`.
    pub ws_connections: IntGauge,
    /// `microswim_watchers_active`: open read-only observers (`…/watch`).
    pub watchers: IntGauge,
    /// `microswim_watch_missed_total`: messages observers lost by falling behind.
    pub watch_missed: IntCounter,
    /// `microswim_simulations_running`: sessions fed from a virtual swimmer by the server.
    pub simulations: IntGauge,
    /// `microswim_ws_messages_dropped_total`.
    pub ws_dropped: IntCounter,
    /// `microswim_estimator_resets_total{reason}`.
    pub resets: IntCounterVec,
    /// `microswim_jobs_total{state}` (the `/v1/jobs` tuning jobs).
    pub jobs: IntCounterVec,
    /// `microswim_job_duration_seconds` (the `/v1/jobs` tuning jobs).
    pub job_duration: Histogram,
    /// `microswim_watchdog_trips_total`: commands zeroed because frames stopped.
    pub watchdog_trips: IntCounter,
    /// `microswim_sessions_restored_total`: sessions rebuilt from the store at start-up.
    pub sessions_restored: IntCounter,
    /// `microswim_session_leases_total{event}` (PostgreSQL store): `taken` (this replica
    /// rebuilt a session another held, or whose copy here was stale), `handed_over` (released
    /// to the replica that asked), `lost` (another replica took it; this copy was dropped).
    pub session_leases: IntCounterVec,
    /// `microswim_auth_refusals_total{reason}`: requests refused by the access gate
    /// (`unauthenticated`, `forbidden`, `auth_failures`, `rate_limited`).
    pub auth_refusals: IntCounterVec,
    /// `microswim_tenant_quota_refusals_total{what}`: creations refused by a tenant quota
    /// (`sessions`, `jobs`).
    pub quota_refusals: IntCounterVec,
    /// `microswim_implausible_total{what}`: values refused or gated as physically implausible
    /// (`frame` refused, `position` gated outside the workspace, `initial` refused).
    pub implausible: IntCounterVec,
    /// `microswim_store_recording_bytes`: bytes the recordings' rows hold (live and closed), as
    /// of the retention policy's last run.
    pub recording_bytes: IntGauge,
    /// `microswim_recordings_purged_total{reason}`: closed recordings deleted by the retention
    /// policy (`age`, `bytes`).
    pub recordings_purged: IntCounterVec,
    store_commits: IntCounter,
    store_frames: IntCounter,
    store_failures: IntCounter,
    store_ckpt_background: IntCounter,
    store_ckpt_catch_up: IntCounter,
    store_flushed: IntCounter,
    store_flush_failures: IntCounter,
    store_log_pending: IntGauge,
    store_seen: std::sync::Arc<std::sync::Mutex<crate::store::StoreStats>>,
}

/// Reset reasons (label values of `microswim_estimator_resets_total`).
pub mod reset_reason {
    /// A client asked for it (`POST …/reset` or the `reset` WebSocket op).
    pub const CLIENT: &str = "client";
    /// A step produced non-finite numbers or an indefinite covariance (robust wrapper).
    pub const NUMERICAL: &str = "numerical";
    /// The windowed NIS exploded (robust wrapper).
    pub const NIS_EXPLOSION: &str = "nis_explosion";
}

impl Metrics {
    /// Registers every metric (and the `process_*` collector on Linux).
    pub fn new() -> Result<Self, prometheus::Error> {
        let registry = Registry::new();
        let counter_vec = |name: &str, help: &str, labels: &[&str]| {
            let c = IntCounterVec::new(Opts::new(name, help), labels)?;
            registry.register(Box::new(c.clone()))?;
            Ok::<_, prometheus::Error>(c)
        };
        let histogram = |name: &str, help: &str, buckets: &[f64]| {
            let h = Histogram::with_opts(HistogramOpts::new(name, help).buckets(buckets.to_vec()))?;
            registry.register(Box::new(h.clone()))?;
            Ok::<_, prometheus::Error>(h)
        };
        let counter = |name: &str, help: &str| {
            let c = IntCounter::new(name, help)?;
            registry.register(Box::new(c.clone()))?;
            Ok::<_, prometheus::Error>(c)
        };
        let gauge = |name: &str, help: &str| {
            let g = IntGauge::new(name, help)?;
            registry.register(Box::new(g.clone()))?;
            Ok::<_, prometheus::Error>(g)
        };

        let http_requests = counter_vec(
            "microswim_http_requests_total",
            "HTTP requests by method, route template and status code.",
            &["method", "route", "status"],
        )?;
        let http_duration = HistogramVec::new(
            HistogramOpts::new(
                "microswim_http_request_duration_seconds",
                "HTTP request latency by method and route template.",
            )
            .buckets(HTTP_BUCKETS.to_vec()),
            &["method", "route"],
        )?;
        registry.register(Box::new(http_duration.clone()))?;
        let step = HistogramVec::new(
            HistogramOpts::new(
                "microswim_estimator_step_duration_seconds",
                "Wall time of one estimator step by estimator kind.",
            )
            .buckets(STEP_BUCKETS.to_vec()),
            &["kind"],
        )?;
        registry.register(Box::new(step.clone()))?;
        let care = counter_vec(
            "microswim_care_solves_total",
            "Per-frame CARE solves of SDC sessions in care mode by outcome (ok, fallback, failed).",
            &["outcome"],
        )?;
        let frames = counter_vec(
            "microswim_measurements_total",
            "Received frames by outcome: accepted, gated (accepted with a channel gated), rejected (refused, nothing changed) or overloaded (answered at once without a step: too late behind the stream's clock).",
            &["outcome"],
        )?;
        let resets = counter_vec(
            "microswim_estimator_resets_total",
            "Estimator re-initialisations by reason (client, numerical, nis_explosion).",
            &["reason"],
        )?;
        let jobs = counter_vec(
            "microswim_jobs_total",
            "Tuning jobs by final state.",
            &["state"],
        )?;
        for r in [
            reset_reason::CLIENT,
            reset_reason::NUMERICAL,
            reset_reason::NIS_EXPLOSION,
        ] {
            resets.with_label_values(&[r]);
        }
        for s in ["succeeded", "failed", "cancelled"] {
            jobs.with_label_values(&[s]);
        }
        let checkpoints = counter_vec(
            "microswim_store_checkpoints_total",
            "WAL checkpoints of the durable store by mode: background (its own thread) or catch_up (the writer, between groups, so the WAL can restart).",
            &["mode"],
        )?;
        let recordings_purged = counter_vec(
            "microswim_recordings_purged_total",
            "Closed recordings deleted by the retention policy, by reason (age, bytes).",
            &["reason"],
        )?;
        for r in ["age", "bytes"] {
            recordings_purged.with_label_values(&[r]);
        }
        let process = prometheus::process_collector::ProcessCollector::for_self();
        registry.register(Box::new(process))?;

        Ok(Metrics {
            http_requests,
            http_duration,
            step_ekf: step.with_label_values(&["ekf"]),
            step_sdc: step.with_label_values(&["sdc"]),
            step_ukf: step.with_label_values(&["ukf"]),
            care_ok: care.with_label_values(&["ok"]),
            care_fallback: care.with_label_values(&["fallback"]),
            care_failed: care.with_label_values(&["failed"]),
            frames_accepted: frames.with_label_values(&["accepted"]),
            frames_gated: frames.with_label_values(&["gated"]),
            frames_rejected: frames.with_label_values(&["rejected"]),
            frames_overloaded: frames.with_label_values(&["overloaded"]),
            nis: histogram(
                "microswim_nis",
                "Normalised innovation squared of fused frames (chi-squared with nis_dof degrees of freedom).",
                &NIS_BUCKETS,
            )?,
            sessions_active: gauge("microswim_sessions_active", "Live estimation sessions.")?,
            recording_bytes: gauge(
                "microswim_store_recording_bytes",
                "Bytes the recordings' rows hold in the durable store (live and closed), as of the retention policy's last run.",
            )?,
            recordings_purged,
            sessions_max: gauge(
                "microswim_sessions_max",
                "Configured maximum number of sessions.",
            )?,
            sessions_rejected: counter(
                "microswim_sessions_rejected_total",
                "Session creations refused because the session cap was reached.",
            )?,
            overload_fraction: {
                let g = prometheus::Gauge::new(
                    "microswim_overload_fraction",
                    "Fraction of the frames received in the last second that were answered overloaded (not stepped).",
                )?;
                registry.register(Box::new(g.clone()))?;
                g
            },
            overload_active: gauge(
                "microswim_overload_active",
                "1 while the service is past its budget (more than 10 % of the last second's frames answered overloaded): new sessions get 503.",
            )?,
            overload_refusals: counter(
                "microswim_sessions_overload_refusals_total",
                "Session creations refused with 503 because the service was past its budget.",
            )?,
            ws_connections: gauge("microswim_ws_connections_active", "Open WebSocket streams.")?,
            watchers: gauge(
                "microswim_watchers_active",
                "Open read-only observers of sessions (/v1/sessions/{id}/watch).",
            )?,
            simulations: gauge(
                "microswim_simulations_running",
                "Sessions the server feeds from a virtual swimmer (/v1/sessions/{id}/simulation).",
            )?,
            watch_missed: counter(
                "microswim_watch_missed_total",
                "Messages observers lost by falling behind (the oldest are dropped; the producer never waits).",
            )?,
            ws_dropped: counter(
                "microswim_ws_messages_dropped_total",
                "Outbound WebSocket messages dropped because a client read too slowly.",
            )?,
            resets,
            jobs,
            job_duration: histogram(
                "microswim_job_duration_seconds",
                "Wall time of finished tuning jobs.",
                &JOB_BUCKETS,
            )?,
            watchdog_trips: counter(
                "microswim_watchdog_trips_total",
                "Controller commands zeroed by the safety watchdog because no frame arrived in time.",
            )?,
            sessions_restored: counter(
                "microswim_sessions_restored_total",
                "Sessions rebuilt from the durable store at start-up.",
            )?,
            session_leases: counter_vec(
                "microswim_session_leases_total",
                "Session lease changes of this replica (event: taken, handed_over, lost).",
                &["event"],
            )?,
            auth_refusals: counter_vec(
                "microswim_auth_refusals_total",
                "Requests refused by authentication, role or rate (reason: unauthenticated, forbidden, auth_failures, rate_limited).",
                &["reason"],
            )?,
            quota_refusals: counter_vec(
                "microswim_tenant_quota_refusals_total",
                "Creations refused because the tenant holds its maximum (what: sessions, jobs).",
                &["what"],
            )?,
            implausible: counter_vec(
                "microswim_implausible_total",
                "Physically implausible values (what: frame = refused frame, position = reading outside the workspace, gated; initial = refused initial state).",
                &["what"],
            )?,
            store_commits: counter(
                "microswim_store_commits_total",
                "Group commits of the durable store (frame-log writes and SQLite transactions).",
            )?,
            store_frames: counter(
                "microswim_store_frames_total",
                "Frames committed to the durable store.",
            )?,
            store_failures: counter(
                "microswim_store_write_failures_total",
                "Store writes that failed (the frames were refused and the session rebuilt from its record).",
            )?,
            store_ckpt_background: checkpoints.with_label_values(&["background"]),
            store_ckpt_catch_up: checkpoints.with_label_values(&["catch_up"]),
            store_flushed: counter(
                "microswim_store_flushed_frames_total",
                "Frames moved from the store's frame log into its SQLite tables.",
            )?,
            noise_widened: counter(
                "microswim_adaptive_noise_frames_total",
                "Frames whose estimate ran with the process noise widened by the innovation-adaptive noise (the model is off).",
            )?,
            covariance_faded: counter(
                "microswim_fading_frames_total",
                "Frames after which the covariance was faded because the position innovations' mean was off zero (innovation-bias fading).",
            )?,
            store_flush_failures: counter(
                "microswim_store_flush_failures_total",
                "Flushes of logged frames into SQLite that failed (the frames stay in the frame log and are retried).",
            )?,
            store_log_pending: gauge(
                "microswim_store_log_pending_frames",
                "Acknowledged frames held in the store's frame log and not yet in its SQLite tables.",
            )?,
            store_seen: Default::default(),
            registry,
        })
    }

    /// Records the wall time of one estimator step.
    pub fn observe_step(&self, kind: EstimatorKind, seconds: f64) {
        match kind {
            EstimatorKind::Ekf => self.step_ekf.observe(seconds),
            EstimatorKind::Sdc => self.step_sdc.observe(seconds),
            EstimatorKind::Ukf => self.step_ukf.observe(seconds),
        }
    }

    /// Records a committed estimate: frame outcome, NIS, CARE outcome, re-acquisitions.
    pub fn observe_estimate(&self, e: &Estimate) {
        let gated = e.channels.contains(&ChannelOutcome::Gated);
        self.observe_frame(if gated {
            FrameOutcome::Gated
        } else {
            FrameOutcome::Accepted
        });
        if e.nis_dof > 0 {
            self.nis.observe(e.nis);
        }
        if e.noise_scale > 1.0 {
            self.noise_widened.inc();
        }
        if e.fading > 1.0 {
            self.covariance_faded.inc();
        }
        match e.gain {
            GainMethod::SdcCare => self.care_ok.inc(),
            GainMethod::SdcCareFallback => self.care_fallback.inc(),
            _ => {}
        }
    }

    /// Counts an estimator reset (`reason` is one of [`reset_reason`]).
    pub fn observe_reset(&self, reason: &str) {
        self.resets.with_label_values(&[reason]).inc();
    }

    /// Counts one frame.
    pub fn observe_frame(&self, outcome: FrameOutcome) {
        match outcome {
            FrameOutcome::Accepted => self.frames_accepted.inc(),
            FrameOutcome::Gated => self.frames_gated.inc(),
            FrameOutcome::Rejected => self.frames_rejected.inc(),
            FrameOutcome::Overloaded => self.frames_overloaded.inc(),
        }
    }

    /// Counts `n` frames answered `overloaded` (a batch counts each of its frames).
    pub fn observe_overloaded(&self, n: u64) {
        self.frames_overloaded.inc_by(n);
    }

    /// Frames received so far: (all outcomes, of which overloaded). Read by the budget
    /// monitor once a second (nothing is added on the per-frame path for it).
    pub fn frames_received(&self) -> (u64, u64) {
        let overloaded = self.frames_overloaded.get();
        let stepped =
            self.frames_accepted.get() + self.frames_gated.get() + self.frames_rejected.get();
        (stepped + overloaded, overloaded)
    }

    /// Counts a CARE step that failed outright (the frame was refused).
    pub fn observe_care_failure(&self) {
        self.care_failed.inc();
    }

    /// Brings the store counters up to the store's own (called before encoding).
    pub fn sync_store(&self, now: crate::store::StoreStats) {
        let mut seen = self
            .store_seen
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        self.store_commits
            .inc_by(now.groups.saturating_sub(seen.groups));
        self.store_frames
            .inc_by(now.frames.saturating_sub(seen.frames));
        self.store_failures
            .inc_by(now.failed.saturating_sub(seen.failed));
        self.store_ckpt_background.inc_by(
            now.background_checkpoints
                .saturating_sub(seen.background_checkpoints),
        );
        self.store_ckpt_catch_up.inc_by(
            now.catch_up_checkpoints
                .saturating_sub(seen.catch_up_checkpoints),
        );
        self.store_flushed
            .inc_by(now.flushed_frames.saturating_sub(seen.flushed_frames));
        self.store_flush_failures
            .inc_by(now.flush_failures.saturating_sub(seen.flush_failures));
        self.store_log_pending
            .set(i64::try_from(now.pending_frames).unwrap_or(i64::MAX));
        *seen = now;
    }

    /// The text exposition format (version 0.0.4).
    pub fn encode(&self) -> String {
        let mut buf = Vec::with_capacity(16 * 1024);
        let encoder = TextEncoder::new();
        if let Err(e) = encoder.encode(&self.registry.gather(), &mut buf) {
            tracing::error!(error = %e, "encoding metrics failed");
        }
        String::from_utf8(buf).unwrap_or_default()
    }
}

/// Content type of [`Metrics::encode`].
pub const TEXT_FORMAT: &str = "text/plain; version=0.0.4; charset=utf-8";

/// The standard methods by name; anything else is `other` (bounded label values).
fn method_label(m: &axum::http::Method) -> &'static str {
    use axum::http::Method;
    match *m {
        Method::GET => "GET",
        Method::POST => "POST",
        Method::PUT => "PUT",
        Method::DELETE => "DELETE",
        Method::PATCH => "PATCH",
        Method::HEAD => "HEAD",
        Method::OPTIONS => "OPTIONS",
        Method::TRACE => "TRACE",
        Method::CONNECT => "CONNECT",
        _ => "other",
    }
}

/// Middleware counting requests and their latency by method, route template and status.
pub async fn track_http(State(metrics): State<Metrics>, req: Request, next: Next) -> Response {
    let start = Instant::now();
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_owned());
    let method = req.method().clone();
    let response = next.run(req).await;
    let route = route.as_deref().unwrap_or("unmatched");
    let method = method_label(&method);
    metrics
        .http_requests
        .with_label_values(&[method, route, response.status().as_str()])
        .inc();
    metrics
        .http_duration
        .with_label_values(&[method, route])
        .observe(start.elapsed().as_secs_f64());
    response
}
