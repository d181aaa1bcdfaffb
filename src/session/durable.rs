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
    AppliedSource, AppliedSpec, FrameError, FrameInput, Session, SessionError, SessionSpec,
    SessionState,
};
use crate::auth::TenantId;
use crate::estimate::InitialState;
use crate::model::sdc::Rho;
use crate::store::{
    Ack, EventRecord, FrameOutput, FrameRecord, SessionRecord, Store, StoreError, unix_ms_now,
};

/// Version of the `config_json` document a session is stored with.
pub const CONFIG_FORMAT: u32 = 1;

/// The stored configuration of a session: the creation request as the client sent it (the
/// service layer resolves it again on restore, exactly as at creation).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StoredConfig {
    /// [`CONFIG_FORMAT`].
    pub format: u32,
    /// The `POST /v1/sessions` body (`{}` when empty).
    pub create: Box<serde_json::value::RawValue>,
    /// The tenant the session belongs to (records written before tenants: `default`).
    #[serde(default)]
    pub tenant: TenantId,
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

    pub(super) fn record(&self, at_seq: u64) -> EventRecord {
        EventRecord {
            at_seq,
            kind: self.kind().to_string(),
            // Serialising plain numbers and enums cannot fail.
            payload_json: serde_json::to_string(self).unwrap_or_else(|_| "{}".into()),
            at_ms: unix_ms_now(),
        }
    }

    fn parse(e: &EventRecord) -> Result<Self, RestoreError> {
        serde_json::from_str(&e.payload_json).map_err(|err| RestoreError::Event {
            at_seq: e.at_seq,
            message: err.to_string(),
        })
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
pub(super) fn frame_record(seq: u64, frame: &FrameInput, out: &super::StepOutput) -> FrameRecord {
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
#[derive(Debug)]
#[must_use = "a step is durable only once its Pending write is committed"]
pub struct Pending(pub(super) Option<Ack>);

impl Pending {
    /// Nothing to wait for (no store).
    pub fn none() -> Self {
        Pending(None)
    }

    /// True when there is nothing to wait for.
    pub fn is_none(&self) -> bool {
        self.0.is_none()
    }

    /// Polls the write (for hand-written poll loops); `Ready(Ok)` at once without a store.
    pub fn poll_committed(
        &mut self,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Result<(), StoreError>> {
        use std::future::Future;
        match &mut self.0 {
            None => std::task::Poll::Ready(Ok(())),
            Some(ack) => std::pin::Pin::new(ack).poll(cx),
        }
    }

    /// Reports a failed write: marks the session broken and starts its rebuild.
    pub fn failed(session: &Arc<Session>, e: &StoreError) -> FrameError {
        session.store_failed(e);
        FrameError::Unavailable(format!("the frame could not be recorded ({e})"))
    }

    /// Waits for the write. On failure the session is marked broken and rebuilt from its
    /// record in the background; the step must then be reported as not done.
    pub async fn committed(self, session: &Arc<Session>) -> Result<(), FrameError> {
        let Some(ack) = self.0 else {
            return Ok(());
        };
        ack.await.map_err(|e| Pending::failed(session, &e))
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
        at_seq: u64,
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
    /// Largest |replayed − recorded| over the state components (φ unwrapped), SI; 0 when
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

/// Rebuilds the mutable state of a session with `spec` from its record.
pub(super) fn rebuild(
    spec: &SessionSpec,
    record: &SessionRecord,
) -> Result<(SessionState, RestoreReport), RestoreError> {
    let mut st = SessionState::new(spec)?;
    let mut report = RestoreReport {
        frames: 0,
        events: 0,
        refused: 0,
        max_state_diff: 0.0,
    };
    let mut events = record.events.iter().peekable();
    let mut apply_events = |st: &mut SessionState, upto: u64, report: &mut RestoreReport| {
        while let Some(e) = events.next_if(|e| e.at_seq <= upto) {
            match SessionEvent::parse(e)? {
                SessionEvent::Rho { rho } => {
                    st.estimator.set_rho(rho);
                }
                SessionEvent::Reset { initial } => {
                    st.apply_reset(spec, initial.as_ref())
                        .map_err(|err| RestoreError::Event {
                            at_seq: e.at_seq,
                            message: err.to_string(),
                        })?
                }
            }
            report.events += 1;
        }
        Ok::<(), RestoreError>(())
    };
    for f in &record.frames {
        apply_events(&mut st, f.seq, &mut report)?;
        let input = FrameInput {
            t: f.t,
            z: f.measurement(),
            applied: Some(AppliedSpec::Force(f.input())),
        };
        // Replay steps are not observed in the service's metrics.
        match st.step(spec, &input, None) {
            Ok(mut out) => {
                // Reported only: the input itself is the stored one either way.
                if recorded_source(f) == Some(AppliedSource::LastCommand) {
                    out.applied_source = AppliedSource::LastCommand;
                    if let Some(last) = &mut st.last {
                        last.applied_source = AppliedSource::LastCommand;
                    }
                }
                if let Some(o) = &f.output {
                    for (i, rec) in o.state.iter().enumerate() {
                        let d = (out.estimate.state[i] - rec).abs();
                        report.max_state_diff = if d.is_nan() {
                            f64::INFINITY
                        } else {
                            report.max_state_diff.max(d)
                        };
                    }
                }
            }
            Err(_) => report.refused += 1,
        }
        report.frames += 1;
    }
    apply_events(&mut st, u64::MAX, &mut report)?;
    // Frames count from the record: every stored frame was accepted live.
    st.frames = record.frames.len() as u64;
    Ok((st, report))
}

impl StoredConfig {
    /// The stored configuration for a creation request body (`{}` when empty).
    pub fn for_request(body: &str, tenant: &TenantId) -> Result<String, serde_json::Error> {
        let body = if body.trim().is_empty() { "{}" } else { body };
        serde_json::to_string(&StoredConfig {
            format: CONFIG_FORMAT,
            create: serde_json::value::RawValue::from_string(body.to_string())?,
            tenant: tenant.clone(),
        })
    }

    /// The tenant of a stored configuration (`None` when it cannot be read: then nobody but
    /// an admin sees the record).
    pub fn tenant_of(config_json: &str) -> Option<TenantId> {
        #[derive(Deserialize)]
        struct Owner {
            #[serde(default)]
            tenant: TenantId,
        }
        serde_json::from_str::<Owner>(config_json)
            .ok()
            .map(|o| o.tenant)
    }

    /// Parses a stored configuration; the creation body as text.
    pub fn parse(config_json: &str) -> Result<(String, TenantId), RestoreError> {
        let c: StoredConfig =
            serde_json::from_str(config_json).map_err(|e| RestoreError::Config(e.to_string()))?;
        if c.format != CONFIG_FORMAT {
            return Err(RestoreError::Config(format!(
                "stored config format {} is not {CONFIG_FORMAT}",
                c.format
            )));
        }
        Ok((c.create.get().to_string(), c.tenant))
    }
}

impl Session {
    /// A session rebuilt from its stored record (service startup): same id, same spec, the
    /// state after the last recorded frame.
    pub fn restore(
        id: uuid::Uuid,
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
            .record(&self.id_text)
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
