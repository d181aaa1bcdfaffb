//! Swimmer sessions: one estimator (and optionally one controller) per swimmer, and the
//! [`Registry`] that holds them with a cap and an idle TTL.
//!
//! A session's mutable state sits behind a `std::sync::Mutex` that is held only for the
//! synchronous estimator step, never across an `.await`. Every step is atomic: a refused frame
//! (or a batch with one refused frame) changes nothing — the estimator guarantees it for a
//! single step, and batches run on a copy that is committed only when every frame succeeded.

pub mod command;
pub mod durable;
pub mod lease;
pub mod registry;
pub mod replay;
pub mod simulation;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock, PoisonError};
use std::time::Instant;

use tokio_util::sync::CancellationToken;

pub use command::{
    Command, CommandSource, ControlLoop, ControlSetupError, ControllerSpec, Tracking,
    TubeAmplitudes,
};
pub use durable::{Pending, RestoreError, RestoreReport, SessionEvent, StoredConfig};
pub use registry::{CreateError, Registry};

use crate::auth::TenantId;
use crate::control::ControlError;
use crate::estimate::limits::{Gated, Implausible, Limits, LimitsError, PhysicalLimits};
use crate::estimate::robust::{
    Counters, Health, NisWindow, ResetReason, RobustConfig, RobustError, RobustEstimator,
};
use crate::estimate::{
    AppliedInput, Estimate, EstimateError, Estimator, EstimatorConfig, InitialState, Measurement,
    SdcMode,
};
use crate::ids::{Seq, SessionId};
use crate::metrics::{FrameOutcome, Metrics};
use crate::model::sdc::Rho;
use crate::model::{Preset, SwimmerParams};
use crate::store::Store;

/// The resolved, validated configuration of a session as created (immutable; the SDC
/// weights in force may since have been replaced, see [`Session::set_rho`] and
/// [`Session::estimator_config`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionSpec {
    /// Preset the parameters started from.
    pub preset: Preset,
    /// Swimmer parameters (SI).
    pub params: SwimmerParams,
    /// Estimator settings.
    pub estimator: EstimatorConfig,
    /// Initial state and heading prior.
    pub initial: InitialState,
    /// Robust wrapper settings (rewind window, divergence reset, stale detection).
    pub robust: RobustConfig,
    /// Controller settings.
    pub controller: Option<ControllerSpec>,
    /// Physical bounds of inputs and readings (maxima derived from the tubes when unset).
    pub limits: PhysicalLimits,
}

impl SessionSpec {
    /// The physical bounds in force: `limits` with the maxima derived from the tubes and the
    /// input switch's amplitude limit.
    pub fn resolved_limits(&self) -> Result<Limits, LimitsError> {
        let switch_max = self
            .controller
            .as_ref()
            .and_then(|c| c.switch.max_amplitude);
        self.limits.resolve(&self.params.tubes, switch_max)
    }
}

/// The input a frame says was applied since the previous frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AppliedSpec {
    /// Generalised force (SI).
    Force(AppliedInput),
    /// Per-tube amplitudes (m), mapped through the swimmer's tubes.
    Amplitudes(TubeAmplitudes),
}

/// One validated frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameInput {
    /// Time, s (strictly increasing per session).
    pub t: f64,
    /// Positions and optional velocities (SI).
    pub z: Measurement,
    /// Input applied over (t_prev, t]; `None` = the session's last issued command.
    pub applied: Option<AppliedSpec>,
}

/// Where a step's applied input came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AppliedSource {
    /// Given in the frame.
    Frame,
    /// The session's last issued command (zero without a controller).
    LastCommand,
}

/// Everything one accepted frame produced (SI; no allocation).
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutput {
    /// Number of frames accepted by the session so far, this one included.
    pub frame: u64,
    /// The estimate.
    pub estimate: Estimate,
    /// Health after this frame.
    pub health: Health,
    /// A late frame made the rewind window re-run (the estimate was revised).
    pub revised: bool,
    /// Set when the filter diverged and was re-initialised this frame.
    pub reset: Option<ResetReason>,
    /// NIS consistency window.
    pub nis_window: NisWindow,
    /// Axes (x, y) whose reading was ignored as a frozen tracker.
    pub stale: [bool; 2],
    /// The input used for the prediction.
    pub applied: AppliedInput,
    /// Its origin.
    pub applied_source: AppliedSource,
    /// The command issued for the next interval.
    pub command: Command,
    /// CARE fallbacks of this session so far.
    pub care_fallbacks: u64,
    /// Why the controller refused this frame (the estimate stands; the command is idle).
    pub controller_error: Option<ControlError>,
    /// Readings dropped as physically implausible (outside the workspace, too fast).
    pub gated: Gated,
}

/// Why a frame was refused. Nothing changed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    /// The estimator (or its robust wrapper) refused the frame.
    #[error(transparent)]
    Refused(#[from] RobustError),
    /// An applied input no tube can produce.
    #[error(transparent)]
    Implausible(#[from] Implausible),
    /// The frame could not be recorded durably (or the session is being rebuilt from its
    /// record after such a failure): it was not fused; retry it.
    #[error("{0}")]
    Unavailable(String),
}

impl From<EstimateError> for FrameError {
    fn from(e: EstimateError) -> Self {
        FrameError::Refused(RobustError::Estimate(e))
    }
}

impl FrameError {
    /// The offending field of the frame (`t`, `x`, `applied.force`, …); empty when the frame
    /// as a whole was refused (numerical failure, store unavailable).
    pub fn field(&self) -> &'static str {
        match self {
            FrameError::Unavailable(_) => "",
            FrameError::Implausible(e) => e.field,
            FrameError::Refused(RobustError::TooLate { .. }) => "t",
            FrameError::Refused(RobustError::Estimate(e)) => match e {
                EstimateError::NonFinite("force") => "applied.force",
                EstimateError::NonFinite("torque") => "applied.torque",
                EstimateError::NonFinite(name) => name,
                EstimateError::TimeNotIncreasing { .. } | EstimateError::GapTooLarge { .. } => "t",
                EstimateError::Numerical(_)
                | EstimateError::Config(_)
                | EstimateError::InvalidField { .. } => "",
            },
        }
    }
}

/// Why a reset was refused. Nothing changed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ResetError {
    /// The initial state is invalid.
    #[error(transparent)]
    Estimate(#[from] EstimateError),
    /// The initial state is outside the session's physical bounds.
    #[error(transparent)]
    Implausible(#[from] Implausible),
    /// The session is being rebuilt from its record; retry.
    #[error("{0}")]
    Unavailable(String),
}

impl From<FrameError> for ResetError {
    fn from(e: FrameError) -> Self {
        ResetError::Unavailable(e.to_string())
    }
}

/// A refused batch: the index of the first bad frame and why. Nothing changed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("frame {index}: {error}")]
pub struct BatchError {
    /// Index of the failing frame in the batch.
    pub index: usize,
    /// Why it failed.
    pub error: FrameError,
}

/// A read-only view of a session's progress.
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    /// Accepted frames.
    pub frames: u64,
    /// Client resets.
    pub resets: u64,
    /// CARE fallbacks.
    pub care_fallbacks: u64,
    /// Counters of the robust wrapper (since creation or the last reset).
    pub robust: Counters,
    /// The latest step, if any since creation or the last reset.
    pub last: Option<StepOutput>,
}

/// The mutable part of a session.
#[derive(Debug, Clone)]
struct SessionState {
    /// The physical bounds in force (resolved from `spec.limits` once).
    limits: Limits,
    estimator: RobustEstimator,
    control: Option<ControlLoop>,
    last_command: Command,
    frames: u64,
    resets: u64,
    care_fallbacks: u64,
    last: Option<StepOutput>,
}

/// Steps an observer ring holds (about 8.5 s at 30 Hz) before the slowest loses the oldest.
pub const WATCH_QUEUE: usize = 256;

/// One accepted step as observers see it: the readings as received and what they produced.
#[derive(Debug)]
pub struct ObservedStep {
    /// The frame's readings, as received (before any was gated).
    pub z: Measurement,
    /// The step's output.
    pub out: StepOutput,
    /// The step's wire encodings (index 1: with the covariance), each made once, by the first
    /// observer that sends it, and shared by the rest.
    pub encoded: [std::sync::OnceLock<bytes::Bytes>; 2],
}

impl ObservedStep {
    /// A step not yet encoded.
    pub fn new(z: Measurement, out: StepOutput) -> Self {
        ObservedStep {
            z,
            out,
            encoded: Default::default(),
        }
    }
}

/// What observers of a session receive.
#[derive(Debug, Clone)]
pub enum Observed {
    /// An accepted step (as fused: a step whose durable write then fails is rebuilt).
    Step(Arc<ObservedStep>),
    /// The watchdog set this command (no frame in time).
    Command(Command),
}

/// Source of [`Session::serial`].
static NEXT_SERIAL: AtomicU64 = AtomicU64::new(0);

/// One swimmer: its configuration, estimator and controller.
#[derive(Debug)]
pub struct Session {
    id: SessionId,
    spec: SessionSpec,
    care_mode: bool,
    created_ms: u64,
    /// Process-wide creation order (ties in `created_ms` are common: many sessions per ms).
    serial: u64,
    last_seen_ms: AtomicU64,
    streaming: AtomicBool,
    closed: CancellationToken,
    /// Where accepted frames are recorded (`None`: memory only).
    store: Option<Arc<Store>>,
    /// The owner.
    tenant: TenantId,
    /// A write failed: frames are refused until the state is rebuilt from the record.
    broken: AtomicBool,
    /// Another replica took the session's lease (PostgreSQL store): this copy is stale, takes
    /// nothing more and is replaced by a copy rebuilt from the store at the next lookup.
    fenced: AtomicBool,
    /// Until when ([`now_ms`]) this replica holds the session's lease, by its own clock (set
    /// short of the store's expiry); 0: not held. Unused with SQLite (one process).
    lease_until_ms: AtomicU64,
    /// When the last frame was accepted ([`now_ms`]); 0 before the first.
    last_frame_ms: AtomicU64,
    /// The watchdog has zeroed the command since the last frame.
    watchdog_tripped: AtomicBool,
    /// Woken when the watchdog changes the command (a stream pushes it to its client).
    command_changed: tokio::sync::Notify,
    /// Read-only observers (`…/watch`): every accepted step and watchdog command, through a
    /// bounded ring ([`WATCH_QUEUE`]); a slow observer loses the oldest, never the producer.
    observers: tokio::sync::broadcast::Sender<Observed>,
    /// The server's own feed of this session, once one was started (at most one, ever).
    simulation: std::sync::OnceLock<Arc<simulation::Simulation>>,
    state: Mutex<SessionState>,
}

/// Milliseconds since the first call (a monotonic clock for idle accounting).
pub fn now_ms() -> u64 {
    static EPOCH: OnceLock<Instant> = OnceLock::new();
    EPOCH.get_or_init(Instant::now).elapsed().as_millis() as u64
}

/// Why a session could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SessionError {
    /// The estimator refused its configuration.
    #[error(transparent)]
    Estimate(#[from] EstimateError),
    /// The controller or input switch refused theirs.
    #[error(transparent)]
    Control(#[from] ControlSetupError),
    /// The limits are unusable.
    #[error(transparent)]
    Limits(#[from] LimitsError),
    /// The initial state is outside the physical bounds.
    #[error(transparent)]
    Implausible(#[from] Implausible),
}

impl Session {
    /// Builds the estimator (and controller) of `spec`.
    pub fn new(id: SessionId, spec: SessionSpec) -> Result<Self, SessionError> {
        let state = SessionState::new(&spec)?;
        let now = now_ms();
        Ok(Session {
            id,
            care_mode: matches!(&spec.estimator, EstimatorConfig::Sdc(c) if c.mode == SdcMode::Care),
            created_ms: now,
            serial: NEXT_SERIAL.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
            last_seen_ms: AtomicU64::new(now),
            streaming: AtomicBool::new(false),
            closed: CancellationToken::new(),
            store: None,
            tenant: TenantId::default_tenant(),
            broken: AtomicBool::new(false),
            fenced: AtomicBool::new(false),
            lease_until_ms: AtomicU64::new(0),
            last_frame_ms: AtomicU64::new(0),
            watchdog_tripped: AtomicBool::new(false),
            command_changed: tokio::sync::Notify::new(),
            observers: tokio::sync::broadcast::channel(WATCH_QUEUE).0,
            simulation: std::sync::OnceLock::new(),
            state: Mutex::new(state),
            spec,
        })
    }

    /// Records this session's frames and events in `store` (see [`durable`]).
    pub fn with_store(mut self, store: Arc<Store>) -> Self {
        self.store = Some(store);
        self
    }

    /// Makes `tenant` the owner.
    pub fn with_tenant(mut self, tenant: TenantId) -> Self {
        self.tenant = tenant;
        self
    }

    /// The owner.
    pub fn tenant(&self) -> &TenantId {
        &self.tenant
    }

    /// The store the session records to, if any.
    pub fn store(&self) -> Option<&Arc<Store>> {
        self.store.as_ref()
    }

    /// The id (`id().as_str()` is the store's key).
    pub fn id(&self) -> SessionId {
        self.id
    }

    /// The configuration.
    pub fn spec(&self) -> &SessionSpec {
        &self.spec
    }

    /// Creation order within this process (strictly increasing).
    pub fn serial(&self) -> u64 {
        self.serial
    }

    /// Seconds since creation.
    pub fn age_secs(&self) -> f64 {
        now_ms().saturating_sub(self.created_ms) as f64 / 1e3
    }

    /// Seconds since the last request touched the session.
    pub fn idle_secs(&self) -> f64 {
        now_ms().saturating_sub(self.last_seen_ms.load(Ordering::Relaxed)) as f64 / 1e3
    }

    /// Marks the session as used now.
    pub fn touch(&self) {
        self.last_seen_ms.store(now_ms(), Ordering::Relaxed);
    }

    /// True while this replica holds the session's lease at `now` ([`now_ms`]) and the
    /// copy is not fenced.
    pub fn holds_lease(&self, now: u64) -> bool {
        now < self.lease_until_ms.load(Ordering::Acquire) && !self.is_fenced()
    }

    /// The lease is held until `until` ([`now_ms`]); 0 forgets it.
    pub fn set_lease_until(&self, until: u64) {
        self.lease_until_ms.store(until, Ordering::Release);
    }

    /// True once another replica took the session (this copy must not serve it).
    pub fn is_fenced(&self) -> bool {
        self.fenced.load(Ordering::Acquire)
    }

    /// Another replica took the session: refuse everything, forget the lease, and end the
    /// streams (they reconnect and reach the new owner).
    pub fn fence(&self) {
        if !self.fenced.swap(true, Ordering::AcqRel) {
            self.broken.store(true, Ordering::Release);
            self.set_lease_until(0);
            self.closed.cancel();
        }
    }

    /// True while a WebSocket stream is attached.
    pub fn is_streaming(&self) -> bool {
        self.streaming.load(Ordering::Acquire)
    }

    /// Attaches a stream; `None` if one is attached already. Detaches on drop.
    pub fn attach_stream(self: &Arc<Self>) -> Option<StreamGuard> {
        self.streaming
            .compare_exchange(false, true, Ordering::AcqRel, Ordering::Acquire)
            .ok()
            .map(|_| StreamGuard(Arc::clone(self)))
    }

    /// Cancelled when the session is deleted or expires.
    pub fn closed(&self) -> &CancellationToken {
        &self.closed
    }

    fn lock(&self) -> MutexGuard<'_, SessionState> {
        // A panic inside a step cannot leave a half-applied state (steps commit at the end),
        // so a poisoned lock is still consistent.
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Progress counters and the latest step.
    pub fn snapshot(&self) -> Snapshot {
        let st = self.lock();
        Snapshot {
            frames: st.frames,
            resets: st.resets,
            care_fallbacks: st.care_fallbacks,
            robust: st.estimator.counters(),
            last: st.last.clone(),
        }
    }

    /// Fuses one frame. On error nothing changes. The step counts as done (may be
    /// acknowledged to the client) once its [`Pending`] write is committed.
    pub fn step(
        &self,
        frame: &FrameInput,
        metrics: &Metrics,
    ) -> Result<(StepOutput, Pending), FrameError> {
        self.touch();
        self.writable()?;
        let mut st = self.lock();
        let result = st.step(&self.spec, frame, Some(metrics));
        let pending = match (&result, &self.store) {
            (Ok(out), Some(store)) => Pending::of(Some(store.append_frames(
                self.id.as_str(),
                vec![durable::frame_record(Seq(out.frame - 1), frame, out)],
            ))),
            _ => Pending::none(),
        };
        drop(st);
        match result {
            Ok(out) => {
                self.observe_step(&out, metrics);
                let observed = self.for_observers(std::iter::once((frame, &out)));
                Ok((out, pending.with_observed(observed)))
            }
            Err(e) => {
                self.observe_refusal(&e, metrics);
                Err(e)
            }
        }
    }

    /// Fuses a batch atomically: every frame or none. Outputs are appended to `out`; the
    /// batch counts as done once the returned [`Pending`] write is committed.
    pub fn step_batch(
        &self,
        frames: &[FrameInput],
        metrics: &Metrics,
        out: &mut Vec<StepOutput>,
    ) -> Result<Pending, BatchError> {
        self.touch();
        self.writable()
            .map_err(|error| BatchError { index: 0, error })?;
        let start = out.len();
        let pending;
        {
            let mut st = self.lock();
            let mut scratch = st.clone();
            for (index, f) in frames.iter().enumerate() {
                match scratch.step(&self.spec, f, Some(metrics)) {
                    Ok(o) => out.push(o),
                    Err(error) => {
                        out.truncate(start);
                        drop(st);
                        self.observe_refusal(&error, metrics);
                        return Err(BatchError { index, error });
                    }
                }
            }
            pending = match &self.store {
                Some(store) => Pending::of(Some(
                    store.append_frames(
                        self.id.as_str(),
                        frames
                            .iter()
                            .zip(&out[start..])
                            .map(|(f, o)| durable::frame_record(Seq(o.frame - 1), f, o))
                            .collect::<Vec<_>>(),
                    ),
                )),
                None => Pending::none(),
            };
            *st = scratch;
        }
        for o in &out[start..] {
            self.observe_step(o, metrics);
        }
        let observed = self.for_observers(frames.iter().zip(&out[start..]));
        Ok(pending.with_observed(observed))
    }

    fn writable(&self) -> Result<(), FrameError> {
        if self.is_broken() {
            return Err(FrameError::Unavailable(
                "the session is being rebuilt from its record after a store failure".into(),
            ));
        }
        Ok(())
    }

    /// Records `event` at the current frame count (under the session lock).
    fn record_event(&self, st: &SessionState, event: &SessionEvent) -> Pending {
        match &self.store {
            Some(store) => Pending::of(Some(
                store.append_event(self.id.as_str(), event.record(Seq(st.frames))),
            )),
            None => Pending::none(),
        }
    }

    /// The estimator configuration in force: the creation's, with the SDC weights of the last
    /// [`Session::set_rho`].
    pub fn estimator_config(&self) -> EstimatorConfig {
        self.lock().estimator.config().clone()
    }

    /// Replaces the SDC weights of a live SDC session, keeping the estimator's state (the next
    /// frame continues from the current estimate with the new gain matrix); later resets use
    /// the new ρ too. Returns the configuration now in force, or `None` (nothing changed)
    /// when the session runs an EKF.
    pub fn set_rho(&self, rho: Rho) -> Result<Option<(EstimatorConfig, Pending)>, FrameError> {
        self.touch();
        self.writable()?;
        let mut st = self.lock();
        if !matches!(st.estimator.config(), EstimatorConfig::Sdc(_)) {
            return Ok(None);
        }
        st.estimator.set_rho(rho);
        let pending = self.record_event(&st, &SessionEvent::Rho { rho });
        Ok(Some((st.estimator.config().clone(), pending)))
    }

    /// Re-initialises the estimator (and controller) at `initial` (default: the session's).
    pub fn reset(&self, initial: Option<&InitialState>) -> Result<Pending, ResetError> {
        self.touch();
        self.writable()?;
        let mut st = self.lock();
        if let Some(i) = initial {
            check_initial(&st.limits, i)?;
        }
        st.apply_reset(&self.spec, initial)
            .map_err(ResetError::Estimate)?;
        Ok(self.record_event(
            &st,
            &SessionEvent::Reset {
                initial: initial.copied(),
            },
        ))
    }

    /// The command to apply now: the last issued one, or the watchdog's hold.
    pub fn current_command(&self) -> Command {
        self.lock().last_command
    }

    /// The command in force (as [`Session::current_command`]) and the frames accepted so far,
    /// read under one lock; for answers that step nothing.
    pub fn in_force(&self) -> (Command, u64) {
        let st = self.lock();
        (st.last_command, st.frames)
    }

    /// Seconds since the last accepted frame (`None` before the first).
    pub fn since_last_frame_secs(&self) -> Option<f64> {
        match self.last_frame_ms.load(Ordering::Acquire) {
            0 => None,
            t => Some(now_ms().saturating_sub(t) as f64 / 1e3),
        }
    }

    /// True while the watchdog holds the command at zero.
    pub fn watchdog_tripped(&self) -> bool {
        self.watchdog_tripped.load(Ordering::Acquire)
    }

    /// Safety watchdog (run periodically): a session with a controller that received no
    /// frame for its `watchdog_secs` has its command replaced by all tubes off; returns that
    /// command the first time (the caller logs and counts it; an attached stream is woken
    /// to push it). The next accepted frame re-arms the watchdog.
    pub fn check_watchdog(&self, now: u64) -> Option<Command> {
        let limit = self.spec.controller.as_ref()?.watchdog_secs;
        let last = self.last_frame_ms.load(Ordering::Acquire);
        if last == 0 || self.watchdog_tripped() || (now.saturating_sub(last) as f64) < limit * 1e3 {
            return None;
        }
        let mut st = self.lock();
        // Re-check under the lock: a frame may have arrived meanwhile.
        if self.last_frame_ms.load(Ordering::Acquire) != last {
            return None;
        }
        st.last_command = st.last_command.held(CommandSource::Watchdog);
        self.watchdog_tripped.store(true, Ordering::Release);
        let command = st.last_command;
        drop(st);
        self.command_changed.notify_waiters();
        self.notify(|| Observed::Command(command));
        Some(command)
    }

    /// The server's simulated feed of this session, if one was started.
    pub fn simulation(&self) -> Option<&Arc<simulation::Simulation>> {
        self.simulation.get()
    }

    /// A new observer of this session's steps and commands (see [`Observed`]).
    pub fn watch(&self) -> tokio::sync::broadcast::Receiver<Observed> {
        self.observers.subscribe()
    }

    /// Sends to the observers, if any (nothing is built or copied without one).
    fn notify(&self, make: impl FnOnce() -> Observed) {
        if self.observers.receiver_count() > 0 {
            let _ = self.observers.send(make());
        }
    }

    /// Shows committed steps to the observers (from [`Pending::take_observed`]; the
    /// producer's answer should be on its way first).
    pub fn publish(&self, steps: Vec<Arc<ObservedStep>>) {
        for step in steps {
            let _ = self.observers.send(Observed::Step(step));
        }
    }

    /// The steps as observers will see them; empty (nothing built) when nobody watches.
    fn for_observers<'a>(
        &self,
        steps: impl Iterator<Item = (&'a FrameInput, &'a StepOutput)>,
    ) -> Vec<Arc<ObservedStep>> {
        if self.observers.receiver_count() == 0 {
            return Vec::new();
        }
        steps
            .map(|(f, o)| Arc::new(ObservedStep::new(f.z, o.clone())))
            .collect()
    }

    /// Resolves when the watchdog next changes the command.
    pub fn command_changed(&self) -> tokio::sync::futures::Notified<'_> {
        self.command_changed.notified()
    }

    fn observe_refusal(&self, e: &FrameError, metrics: &Metrics) {
        metrics.observe_frame(FrameOutcome::Rejected);
        if matches!(e, FrameError::Implausible(_)) {
            metrics.implausible.with_label_values(&["frame"]).inc();
        }
        if self.care_mode
            && matches!(
                e,
                FrameError::Refused(RobustError::Estimate(EstimateError::Numerical(_)))
            )
        {
            metrics.observe_care_failure();
        }
    }

    fn observe_step(&self, o: &StepOutput, metrics: &Metrics) {
        self.last_frame_ms.store(now_ms().max(1), Ordering::Release);
        self.watchdog_tripped.store(false, Ordering::Release);
        metrics.observe_estimate(&o.estimate);
        if o.gated.any() {
            metrics.implausible.with_label_values(&["position"]).inc();
        }
        if let Some(r) = o.reset {
            tracing::warn!(session = %self.id, reason = r.as_str(), frame = o.frame, t = o.estimate.t,
                "estimator diverged; re-initialised from the recent measurements");
            metrics.observe_reset(r.as_str());
            if self.care_mode && r == ResetReason::Numerical {
                metrics.observe_care_failure();
            }
        }
    }
}

/// Checks an initial state against the physical bounds.
fn check_initial(limits: &Limits, i: &InitialState) -> Result<(), Implausible> {
    limits.check_initial(i.x, i.y, i.vx, i.vy, i.omega)
}

/// Holds a session's stream slot.
#[derive(Debug)]
pub struct StreamGuard(Arc<Session>);

impl StreamGuard {
    /// The session.
    pub fn session(&self) -> &Arc<Session> {
        &self.0
    }
}

impl Drop for StreamGuard {
    fn drop(&mut self) {
        self.0.touch();
        self.0.streaming.store(false, Ordering::Release);
    }
}

impl SessionState {
    fn new(spec: &SessionSpec) -> Result<Self, SessionError> {
        let limits = spec.resolved_limits()?;
        check_initial(&limits, &spec.initial)?;
        let estimator =
            RobustEstimator::new(&spec.params, &spec.estimator, &spec.initial, spec.robust)?;
        let control = spec
            .controller
            .as_ref()
            .map(|c| ControlLoop::new(&spec.params, c))
            .transpose()?;
        Ok(SessionState {
            limits,
            estimator,
            control,
            last_command: Command::idle(&spec.params.tubes, Default::default()),
            frames: 0,
            resets: 0,
            care_fallbacks: 0,
            last: None,
        })
    }

    /// A client reset: a fresh estimator with the configuration in force (ρ included) at
    /// `initial` (default: the session's), the controller restarted. Nothing changes on error.
    fn apply_reset(
        &mut self,
        spec: &SessionSpec,
        initial: Option<&InitialState>,
    ) -> Result<(), EstimateError> {
        let init = initial.unwrap_or(&spec.initial);
        let config = self.estimator.config().clone();
        self.estimator = RobustEstimator::new(&spec.params, &config, init, spec.robust)?;
        if let Some(c) = &mut self.control {
            c.reset();
        }
        self.last_command = match &self.control {
            Some(c) => c.idle(),
            None => Command::idle(&spec.params.tubes, Default::default()),
        };
        self.last = None;
        self.resets += 1;
        Ok(())
    }

    fn step(
        &mut self,
        spec: &SessionSpec,
        frame: &FrameInput,
        metrics: Option<&Metrics>,
    ) -> Result<StepOutput, FrameError> {
        let (applied, applied_source) = match frame.applied {
            Some(AppliedSpec::Force(u)) => {
                self.limits.check_force(u.force, u.torque)?;
                (u, AppliedSource::Frame)
            }
            Some(AppliedSpec::Amplitudes(a)) => {
                self.limits.check_amplitudes([a.fwd, a.ccw, a.cw])?;
                (
                    command::delivered(&spec.params.tubes, &a),
                    AppliedSource::Frame,
                )
            }
            None => (self.last_command.delivered, AppliedSource::LastCommand),
        };
        // Readings outside the workspace are dropped (gated), not fused; the record keeps
        // them as received, and a replay drops them again.
        let (z, gated) = self.limits.admit(frame.z);
        let kind = self.estimator.inner().kind();
        let start = Instant::now();
        let result = self.estimator.step(frame.t, applied, &z);
        if let Some(m) = metrics {
            m.observe_step(kind, start.elapsed().as_secs_f64());
        }
        let tracked = result?;
        let estimate = tracked.estimate;
        // Everything below is infallible (a controller failure yields the idle command and
        // is reported), so a refused frame never leaves a partial update.
        let (mut command, controller_error) = match &mut self.control {
            None => (Command::idle(&spec.params.tubes, Default::default()), None),
            Some(c) => c.command(&estimate),
        };
        // Safety hold: no steering on an estimate that is lost or diverged (the controller
        // still runs, so it continues smoothly when the health recovers).
        if self.control.is_some() && tracked.health.holds_commands() {
            command = command.held(CommandSource::Unhealthy);
        }
        if estimate.gain == crate::estimate::GainMethod::SdcCareFallback {
            self.care_fallbacks += 1;
        }
        self.frames += 1;
        self.last_command = command;
        let out = StepOutput {
            frame: self.frames,
            estimate,
            health: tracked.health,
            revised: tracked.revised,
            reset: tracked.reset,
            nis_window: tracked.nis,
            stale: tracked.stale,
            applied,
            applied_source,
            command,
            care_fallbacks: self.care_fallbacks,
            controller_error,
            gated,
        };
        self.last = Some(out.clone());
        Ok(out)
    }
}

#[cfg(test)]
mod durable_tests;

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> SessionSpec {
        SessionSpec {
            preset: Preset::Default,
            params: SwimmerParams::default_preset(),
            estimator: EstimatorConfig::default(),
            initial: InitialState::default(),
            robust: RobustConfig::default(),
            limits: Default::default(),
            controller: None,
        }
    }

    fn frame(t: f64) -> FrameInput {
        FrameInput {
            t,
            z: Measurement::position(3.645e-3, 3.645e-3),
            applied: None,
        }
    }

    #[test]
    fn refused_frames_and_batches_change_nothing() {
        let m = Metrics::new().unwrap();
        let s = Session::new(SessionId::random(), spec()).unwrap();
        let (first, _) = s.step(&frame(0.0), &m).unwrap();
        assert_eq!(first.frame, 1);
        let before = s.snapshot();
        let e = s.step(&frame(0.0), &m).unwrap_err();
        assert_eq!(e.field(), "t");
        assert_eq!(s.snapshot(), before);
        let mut out = Vec::new();
        let err = s
            .step_batch(&[frame(0.1), frame(0.2), frame(0.15)], &m, &mut out)
            .unwrap_err();
        assert_eq!(err.index, 2);
        assert!(out.is_empty());
        assert_eq!(s.snapshot(), before);
        let _ = s
            .step_batch(&[frame(0.1), frame(0.2)], &m, &mut out)
            .unwrap();
        assert_eq!(out.len(), 2);
        assert_eq!(s.snapshot().frames, 3);
        assert_eq!(s.snapshot().last.as_ref(), Some(&out[1]));
    }

    #[test]
    fn set_rho_keeps_the_state_and_refuses_the_ekf() {
        let m = Metrics::new().unwrap();
        let ekf = Session::new(SessionId::random(), spec()).unwrap();
        assert!(ekf.set_rho(Rho::TABLE6).unwrap().is_none());
        let sdc_spec = SessionSpec {
            estimator: EstimatorConfig::Sdc(Default::default()),
            ..spec()
        };
        let s = Session::new(SessionId::random(), sdc_spec).unwrap();
        let _ = s.step(&frame(0.0), &m).unwrap();
        let _ = s.step(&frame(0.1), &m).unwrap();
        let before = s.snapshot();
        let (cfg, _) = s.set_rho(Rho::TABLE6).unwrap().unwrap();
        assert!(matches!(cfg, EstimatorConfig::Sdc(c) if c.rho == Rho::TABLE6));
        assert_eq!(s.snapshot(), before);
        assert_eq!(s.estimator_config(), cfg);
        let (next, _) = s.step(&frame(0.2), &m).unwrap();
        assert_eq!(next.frame, 3);
        let _ = s.reset(None).unwrap();
        assert_eq!(s.estimator_config(), cfg, "resets keep the applied rho");
    }

    #[test]
    fn one_stream_at_a_time() {
        let s = Arc::new(Session::new(SessionId::random(), spec()).unwrap());
        let g = s.attach_stream().unwrap();
        assert!(s.is_streaming());
        assert!(s.attach_stream().is_none());
        drop(g);
        assert!(!s.is_streaming());
        assert!(s.attach_stream().is_some());
    }
}

#[cfg(test)]
mod size_tests {
    use super::*;

    /// The inline part of a session stays far below the 16 KiB budget per idle session
    /// (the benchmark measures the whole, heap included, from the server's RSS).
    #[test]
    fn sessions_are_small() {
        let inline = std::mem::size_of::<Session>();
        let sdc = std::mem::size_of::<crate::estimate::SdcEstimator>();
        eprintln!(
            "Session {inline} B inline; an SDC estimator {sdc} B on the heap (x2 with the robust base)"
        );
        assert!(inline + 2 * sdc < 13 * 1024, "{inline} + 2 x {sdc}");
    }
}
