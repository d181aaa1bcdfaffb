//! Durable sessions: what a session writes to the [`Store`] and how it is rebuilt from it.
//!
//! Every accepted frame is appended (inputs exactly as the estimator consumed them, plus the
//! estimate and the command it produced) *while the session lock is held*, so the store's
//! order is the session's order; the caller replies only once the write's [`Pending`] is
//! committed. State changes between frames (new SDC weights, client resets) are appended as
//! events at the current frame count. A session is rebuilt by deterministic replay of its
//! record: the configuration, then frames and events in order, every frame with the applied
//! input it was stepped with — the estimator and the controller end in exactly the state they
//! had (checked: the replayed estimates equal the recorded ones bit for bit).
//!
//! When a write fails (disk full, I/O error), the session has stepped past its record. It is
//! marked *broken*: frames are refused (503) until it has been rebuilt from the record, which
//! holds exactly the acknowledged frames; nothing acknowledged is lost and nothing unrecorded
//! survives.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::{
    AppliedSource, AppliedSpec, FrameError, FrameInput, ObservedStep, Session, SessionError,
    SessionSpec, SessionState,
};
use crate::auth::TenantId;
use crate::estimate::InitialState;
use crate::model::sdc::Rho;
use tokio_util::sync::CancellationToken;

use super::registry::Registry;
use super::replay::{Comparison, EventError, ReplayPolicy, replay};
use crate::ids::{Seq, SessionId};
use crate::metrics::Metrics;
use crate::store::{
    Ack, EventRecord, FrameOutput, FrameRecord, SessionRecord, SessionRow, Store, StoreError,
    unix_ms_now,
};

/// Version of the `config_json` document a session is stored with: 2 holds the resolved
/// [`SessionSpec`], so a restore needs nothing from the service layer and cannot resolve a
/// request differently from creation.
pub const CONFIG_FORMAT: u32 = 2;

/// The stored configuration of a session: its resolved spec and its tenant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoredConfig {
    /// [`CONFIG_FORMAT`].
    pub format: u32,
    /// The tenant the session belongs to.
    pub tenant: TenantId,
    /// The configuration the session was created with (ρ changes are events).
    pub spec: SessionSpec,
}

/// A state change between frames, as recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SessionEvent {
    /// New SDC weights ([`Session::set_rho`]).
    Rho {
        /// The weights.
        rho: Rho,
    },
    /// Client reset ([`Session::reset`]) to `initial` (`None`: the session's own).
    Reset {
        /// The initial state reset to.
        initial: Option<InitialState>,
    },
}

impl SessionEvent {
    fn kind(&self) -> &'static str {
        match self {
            SessionEvent::Rho { .. } => "rho",
            SessionEvent::Reset { .. } => "reset",
        }
    }

    pub(super) fn record(&self, at_seq: Seq) -> EventRecord {
        EventRecord {
            at_seq,
            kind: self.kind().to_string(),
            // Serialising plain numbers and enums cannot fail.
            payload_json: serde_json::to_string(self).unwrap_or_else(|_| "{}".into()),
            at_ms: unix_ms_now(),
        }
    }
}

/// The command as stored with each frame (the reply's essentials; SI), with where the
/// frame's applied input came from.
#[derive(Serialize)]
struct StoredCommand {
    /// `frame` or `last_command`.
    applied_source: &'static str,
    source: &'static str,
    force: f64,
    torque: f64,
    amplitudes: [f64; 3],
    sign: &'static str,
}

/// The store record of one accepted frame.
pub(super) fn frame_record(seq: Seq, frame: &FrameInput, out: &super::StepOutput) -> FrameRecord {
    let c = &out.command;
    let cmd = StoredCommand {
        applied_source: match out.applied_source {
            AppliedSource::Frame => "frame",
            AppliedSource::LastCommand => "last_command",
        },
        source: c.source.as_str(),
        force: c.delivered.force,
        torque: c.delivered.torque,
        amplitudes: [c.amplitudes.fwd, c.amplitudes.ccw, c.amplitudes.cw],
        sign: match c.sign {
            super::command::TorqueSign::Ccw => "ccw",
            super::command::TorqueSign::Cw => "cw",
        },
    };
    let e = &out.estimate;
    FrameRecord::new(
        seq,
        frame.t,
        out.applied,
        &frame.z,
        Some(FrameOutput {
            state: std::array::from_fn(|i| e.state[i]),
            nis: e.nis,
            health: out.health.as_str().to_string(),
            reply_json: serde_json::to_string(&cmd).ok(),
        }),
    )
}

/// A write that must be committed before the step it belongs to is acknowledged to the
/// client. Without a store it is committed already.
///
/// It also carries the accepted steps for the session's observers (`…/watch`), which are told
/// only once the write has committed and after the producer got its answer: an observer never
/// sees a step that is not recorded, and its wake-up never delays the producer's reply.
#[derive(Debug)]
#[must_use = "a step is durable only once its Pending write is committed"]
pub struct Pending {
    pub(super) ack: Option<Ack>,
    /// Empty when nobody watched at the time of the step (then nothing was built).
    observed: Vec<Arc<ObservedStep>>,
}

impl Pending {
    /// Nothing to wait for (no store).
    pub fn none() -> Self {
        Pending {
            ack: None,
            observed: Vec::new(),
        }
    }

    /// The store's acknowledgement of a write.
    pub(super) fn of(ack: Option<Ack>) -> Self {
        Pending {
            ack,
            observed: Vec::new(),
        }
    }

    /// Adds the steps to show the observers once the write has committed.
    pub(super) fn with_observed(mut self, observed: Vec<Arc<ObservedStep>>) -> Self {
        self.observed = observed;
        self
    }

    /// True when there is nothing to wait for.
    pub fn is_none(&self) -> bool {
        self.ack.is_none()
    }

    /// Polls the write (for hand-written poll loops); `Ready(Ok)` at once without a store.
    /// Once it is `Ready(Ok)`, hand [`Pending::take_observed`] to [`Session::publish`] after
    /// the answer is on its way.
    pub fn poll_committed(
        &mut self,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Result<(), StoreError>> {
        use std::future::Future;
        match &mut self.ack {
            None => std::task::Poll::Ready(Ok(())),
            Some(ack) => std::pin::Pin::new(ack).poll(cx),
        }
    }

    /// The steps for the observers (empty after the first call).
    pub fn take_observed(&mut self) -> Vec<Arc<ObservedStep>> {
        std::mem::take(&mut self.observed)
    }

    /// Reports a failed write: marks the session broken and starts its rebuild.
    pub fn failed(session: &Arc<Session>, e: &StoreError) -> FrameError {
        session.store_failed(e);
        FrameError::Unavailable(format!("the frame could not be recorded ({e})"))
    }

    /// Waits for the write. On failure the session is marked broken and rebuilt from its
    /// record in the background; the step must then be reported as not done.
    /// Once committed the observers are told.
    pub async fn committed(self, session: &Arc<Session>) -> Result<(), FrameError> {
        if let Some(ack) = self.ack {
            ack.await.map_err(|e| Pending::failed(session, &e))?;
        }
        session.publish(self.observed);
        Ok(())
    }
}

/// Why a session could not be rebuilt from its record.
#[derive(Debug, thiserror::Error)]
pub enum RestoreError {
    /// The stored configuration does not build a session any more.
    #[error("configuration: {0}")]
    Config(String),
    /// The estimator or controller refused the configuration.
    #[error(transparent)]
    Build(#[from] SessionError),
    /// An event could not be parsed or applied.
    #[error("event at frame {at_seq}: {message}")]
    Event {
        /// Where.
        at_seq: Seq,
        /// What.
        message: String,
    },
    /// The store could not be read.
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// What a rebuild found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RestoreReport {
    /// Frames replayed.
    pub frames: u64,
    /// Events re-applied.
    pub events: u64,
    /// Frames the estimator refused on replay (0 for the build that recorded them).
    pub refused: u64,
    /// Largest |replayed − recorded| over the state components (φ wrapped), SI; 0 when
    /// the replay is exact.
    pub max_state_diff: f64,
}

impl RestoreReport {
    /// True when the rebuilt session is exactly the recorded one.
    pub fn is_exact(&self) -> bool {
        self.refused == 0 && self.max_state_diff == 0.0
    }
}

/// Where a recorded frame's applied input came from (from its stored command).
fn recorded_source(f: &FrameRecord) -> Option<AppliedSource> {
    #[derive(Deserialize)]
    struct Source<'a> {
        #[serde(borrow)]
        applied_source: Option<&'a str>,
    }
    let json = f.output.as_ref()?.reply_json.as_deref()?;
    match serde_json::from_str::<Source<'_>>(json)
        .ok()?
        .applied_source?
    {
        "last_command" => Some(AppliedSource::LastCommand),
        "frame" => Some(AppliedSource::Frame),
        _ => None,
    }
}

/// A session's restore as a [`ReplayPolicy`]: steps the session state as live, with each
/// frame's stored applied input.
struct Rebuild<'a> {
    spec: &'a SessionSpec,
    st: SessionState,
    cmp: Comparison,
    events: u64,
}

impl ReplayPolicy for Rebuild<'_> {
    type Error = RestoreError;

    fn event(&mut self, at_seq: Seq, event: SessionEvent) -> Result<(), RestoreError> {
        match event {
            SessionEvent::Rho { rho } => {
                self.st.estimator.set_rho(rho);
            }
            SessionEvent::Reset { initial } => self
                .st
                .apply_reset(self.spec, initial.as_ref())
                .map_err(|err| RestoreError::Event {
                    at_seq,
                    message: err.to_string(),
                })?,
        }
        self.events += 1;
        Ok(())
    }

    fn frame(&mut self, f: &FrameRecord) -> Result<(), RestoreError> {
        let input = FrameInput {
            t: f.t,
            z: f.measurement(),
            applied: Some(AppliedSpec::Force(f.input())),
        };
        // Replay steps are not observed in the service's metrics.
        let step = self.st.step(self.spec, &input, None);
        if step.is_ok() && recorded_source(f) == Some(AppliedSource::LastCommand) {
            // Reported only: the input itself is the stored one either way.
            if let Some(last) = &mut self.st.last {
                last.applied_source = AppliedSource::LastCommand;
            }
        }
        self.cmp
            .add(f, step.as_ref().map(|out| (&out.estimate, out.health)));
        Ok(())
    }
}

impl From<EventError> for RestoreError {
    fn from(e: EventError) -> Self {
        RestoreError::Event {
            at_seq: e.at_seq,
            message: e.message,
        }
    }
}

/// Rebuilds the mutable state of a session with `spec` from its record.
pub(super) fn rebuild(
    spec: &SessionSpec,
    record: &SessionRecord,
) -> Result<(SessionState, RestoreReport), RestoreError> {
    let mut rebuild = Rebuild {
        spec,
        st: SessionState::new(spec)?,
        cmp: Comparison::new(),
        events: 0,
    };
    replay(record, &mut rebuild)?;
    let summary = rebuild.cmp.finish();
    let mut st = rebuild.st;
    // Frames count from the record: every stored frame was accepted live.
    st.frames = record.frames.len() as u64;
    Ok((
        st,
        RestoreReport {
            frames: summary.frames as u64,
            events: rebuild.events,
            refused: summary.refused as u64,
            max_state_diff: summary.max_state_diff(),
        },
    ))
}

impl StoredConfig {
    /// The document stored for a new session.
    pub fn new(spec: &SessionSpec, tenant: &TenantId) -> Self {
        StoredConfig {
            format: CONFIG_FORMAT,
            tenant: tenant.clone(),
            spec: spec.clone(),
        }
    }

    /// As the store's `config_json` text (f64 written shortest-exact, so [`StoredConfig::read`]
    /// gives back the same bits).
    pub fn to_json(&self) -> String {
        // A spec is plain numbers, enums and options: serialising it cannot fail.
        serde_json::to_string(self).expect("a session spec serialises")
    }

    /// The tenant of a stored configuration (`None` when it cannot be read: then nobody but
    /// an admin sees the record).
    pub fn tenant_of(config_json: &str) -> Option<TenantId> {
        #[derive(Deserialize)]
        struct Owner {
            tenant: TenantId,
        }
        serde_json::from_str::<Owner>(config_json)
            .ok()
            .map(|o| o.tenant)
    }

    /// Reads a stored configuration; `Err` says why this build cannot.
    pub fn read(config_json: &str) -> Result<Self, RestoreError> {
        #[derive(Deserialize)]
        struct Format {
            format: u32,
        }
        let f: Format =
            serde_json::from_str(config_json).map_err(|e| RestoreError::Config(e.to_string()))?;
        if f.format != CONFIG_FORMAT {
            return Err(RestoreError::Config(format!(
                "stored config format {} is not {CONFIG_FORMAT}",
                f.format
            )));
        }
        serde_json::from_str(config_json).map_err(|e| RestoreError::Config(e.to_string()))
    }
}

impl Session {
    /// A session rebuilt from its stored record (service startup): same id, same spec, the
    /// state after the last recorded frame.
    pub fn restore(
        id: SessionId,
        tenant: TenantId,
        spec: SessionSpec,
        record: &SessionRecord,
        store: Arc<Store>,
    ) -> Result<(Self, RestoreReport), RestoreError> {
        let (mut state, report) = rebuild(&spec, record)?;
        let session = Session::new(id, spec)?
            .with_store(store)
            .with_tenant(tenant);
        // Frames stopped at least for the downtime: a controlled session starts held at all
        // tubes off (as its watchdog would have it) until its next frame.
        if session.spec.controller.is_some() && state.frames > 0 {
            state.last_command = state.last_command.held(super::CommandSource::Watchdog);
            session.watchdog_tripped.store(true, Ordering::Release);
        }
        *session.lock() = state;
        Ok((session, report))
    }

    /// True while the session refuses frames because its record is being rebuilt.
    pub fn is_broken(&self) -> bool {
        self.broken.load(Ordering::Acquire)
    }

    /// A write of this session failed: refuse frames and rebuild from the record (once).
    fn store_failed(self: &Arc<Self>, e: &StoreError) {
        if let StoreError::NotOwner { owner, .. } = e {
            tracing::warn!(session = %self.id, owner = %owner, "another replica took the session; this copy stops serving it");
            self.fence();
            return;
        }
        if self.broken.swap(true, Ordering::AcqRel) {
            return;
        }
        tracing::error!(session = %self.id, error = %e, "store write failed; rebuilding the session from its record");
        let Some(store) = self.store.clone() else {
            return;
        };
        let Ok(rt) = tokio::runtime::Handle::try_current() else {
            // Outside a runtime (sync callers, tests): rebuild inline.
            self.recover(&store);
            return;
        };
        let me = Arc::clone(self);
        rt.spawn(async move {
            let mut delay = Duration::from_millis(100);
            loop {
                let (m, s) = (Arc::clone(&me), Arc::clone(&store));
                let done = tokio::task::spawn_blocking(move || m.recover(&s))
                    .await
                    .unwrap_or(false);
                if done || me.closed().is_cancelled() {
                    break;
                }
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
        });
    }

    /// Rebuilds the state from the record; true when done (the session takes frames again).
    fn recover(&self, store: &Store) -> bool {
        let result = store
            .record(self.id.as_str())
            .map_err(RestoreError::from)
            .and_then(|record| rebuild(&self.spec, &record));
        match result {
            Ok((state, report)) => {
                let mut st = self.lock();
                // The wrapper counters the record does not hold (too-late refusals) restart.
                let resets = st.resets.max(state.resets);
                *st = state;
                st.resets = resets;
                drop(st);
                self.broken.store(false, Ordering::Release);
                tracing::warn!(session = %self.id, frames = report.frames, exact = report.is_exact(), "session rebuilt from its record");
                true
            }
            Err(e) => {
                tracing::error!(session = %self.id, error = %e, "rebuilding the session from its record failed; retrying");
                false
            }
        }
    }
}

/// Rebuilds every open session of the registry's store (start-up), on one thread per core
/// (the replay is CPU-bound, and nothing else runs until it ends), longest records first so
/// that the threads finish together. A session whose record cannot be rebuilt any more (its
/// configuration no longer valid for this build) is logged and left in the store untouched,
/// so nothing is lost; it is not served.
pub fn restore_all(
    registry: &Registry,
    store: &Arc<Store>,
    mut rows: Vec<SessionRow>,
    metrics: &Metrics,
    shutdown: &CancellationToken,
) {
    use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize};
    let started = std::time::Instant::now();
    rows.sort_by_key(|r| std::cmp::Reverse(r.frames));
    let threads = std::thread::available_parallelism()
        .map_or(1, std::num::NonZeroUsize::get)
        .clamp(1, rows.len().max(1));
    let next = AtomicUsize::new(0);
    let (restored, frames) = (AtomicU64::new(0), AtomicU64::new(0));
    let stop = AtomicBool::new(false);
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| {
                while !stop.load(Ordering::Relaxed) {
                    if shutdown.is_cancelled() {
                        if !stop.swap(true, Ordering::Relaxed) {
                            tracing::warn!("shutdown during the restore: the remaining sessions stay in the store");
                        }
                        break;
                    }
                    let Some(row) = rows.get(next.fetch_add(1, Ordering::Relaxed)) else {
                        break;
                    };
                    match restore_one(registry, store, metrics, row) {
                        Restored::Session(n) => {
                            restored.fetch_add(1, Ordering::Relaxed);
                            frames.fetch_add(n, Ordering::Relaxed);
                        }
                        Restored::Failed => {}
                        Restored::CapReached => {
                            stop.store(true, Ordering::Relaxed);
                        }
                    }
                }
            });
        }
    });
    let restored = restored.into_inner();
    if restored > 0 {
        tracing::info!(
            sessions = restored,
            frames = frames.into_inner(),
            threads,
            secs = started.elapsed().as_secs_f64(),
            "sessions restored from the store"
        );
    }
}

/// What became of one stored session at start-up.
enum Restored {
    /// Serving again; frames replayed.
    Session(u64),
    /// Logged and left in the store.
    Failed,
    /// The session cap is reached: stop restoring.
    CapReached,
}

/// Rebuilds session `id` from its record in `store` (blocking: reads and replays it). A
/// record that replays differently (another build wrote it) is logged and served as rebuilt.
pub fn rebuild_stored(store: &Arc<Store>, id: &str) -> Result<Session, String> {
    let sid = id
        .parse::<SessionId>()
        .map_err(|e| format!("session id `{id}`: {e}"))?;
    let record = store.record(id).map_err(|e| e.to_string())?;
    let stored = StoredConfig::read(&record.row.config_json).map_err(|e| e.to_string())?;
    let (session, report) =
        Session::restore(sid, stored.tenant, stored.spec, &record, Arc::clone(store))
            .map_err(|e| e.to_string())?;
    if !report.is_exact() {
        tracing::warn!(session = %id, refused = report.refused, max_state_diff = report.max_state_diff,
            "restored session differs from its recording (recorded by another build?)");
    }
    Ok(session)
}

fn restore_one(
    registry: &Registry,
    store: &Arc<Store>,
    metrics: &Metrics,
    row: &SessionRow,
) -> Restored {
    match rebuild_stored(store, &row.id) {
        Ok(session) => {
            let frames = session.snapshot().frames;
            if !registry.insert_restored(session) {
                tracing::error!(session = %row.id, max = registry.max(),
                    "session cap reached while restoring; raise max_sessions to serve the rest");
                return Restored::CapReached;
            }
            metrics.sessions_restored.inc();
            Restored::Session(frames)
        }
        Err(e) => {
            tracing::error!(session = %row.id, error = %e, "cannot restore the session; its record is kept");
            Restored::Failed
        }
    }
}
