//! Replay jobs: a recorded session's frames through another estimator configuration,
//! compared with what the session estimated live.
//!
//! The worker reads the record (row, frames, events) from the store, builds a
//! [`RobustEstimator`] from the job's configuration (swimmer parameters from the recording),
//! then feeds the frames in `seq` order with their stored applied input, with
//! [`crate::session::replay::replay`], the engine a session's restore uses, and this
//! policy for the recorded events:
//!
//! * `rho` (new SDC weights): applied only when the replay runs an SDC estimator whose ρ was
//!   not given explicitly by the job (otherwise the job's ρ is the point of the replay);
//!   counted as skipped otherwise.
//! * `reset` (client reset): the estimator is re-initialised at the event's initial state, or
//!   the job's initial state when the event has none, keeping the configuration in force.
//!
//! Cancellation is checked every [`CANCEL_CHECK_FRAMES`] frames; a cancelled replay reports
//! what it compared so far.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::estimate::limits::Limits;
use crate::estimate::robust::{Counters, RobustConfig, RobustEstimator};
use crate::estimate::{EstimatorConfig, InitialState};
use crate::ids::Seq;
use crate::model::StateIndex;
use crate::model::SwimmerParams;
use crate::session::SessionEvent;
use crate::session::replay::{Comparison, Ending, EventError, ReplayPolicy, ReplaySummary, replay};
use crate::store::{FrameRecord, Store, StoreError};

/// Frames between two cancellation checks.
pub const CANCEL_CHECK_FRAMES: usize = 100;

/// How far a replay is: reported when it starts, every [`CANCEL_CHECK_FRAMES`] frames and at
/// the end.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplayProgress {
    /// Frames replayed so far.
    pub frames_done: usize,
    /// Frames in the recording.
    pub frames_total: usize,
    /// Seconds since the replay started (after reading the record).
    pub elapsed: f64,
}

/// A replay job's inputs (validated by the caller), without the store that holds the
/// recording (each replica has its own handle on it).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ReplayInput {
    /// The recorded session's id.
    pub recording: String,
    /// Swimmer parameters (the recording's).
    pub params: SwimmerParams,
    /// Estimator configuration to replay with.
    pub estimator: EstimatorConfig,
    /// Initial state (start and resets without their own).
    pub initial: InitialState,
    /// Robust wrapper settings.
    pub robust: RobustConfig,
    /// The recording's physical limits (readings outside them are dropped, as live).
    pub limits: Limits,
    /// Apply recorded `rho` events (SDC configuration without an explicit ρ).
    pub apply_rho_events: bool,
    /// Keep a per-frame series.
    pub series: bool,
}

/// Frames per replayed health.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct HealthCounts {
    /// `ok`.
    pub ok: u64,
    /// `degraded`.
    pub degraded: u64,
    /// `lost`.
    pub lost: u64,
    /// `diverged` (divergence resets).
    pub diverged: u64,
}

impl HealthCounts {
    fn add(&mut self, h: &str) {
        match h {
            "ok" => self.ok += 1,
            "degraded" => self.degraded += 1,
            "lost" => self.lost += 1,
            "diverged" => self.diverged += 1,
            _ => {}
        }
    }
}

/// One frame of the series: the recording next to the replay (SI; φ unwrapped as estimated).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SeriesPoint {
    /// Sequence number.
    pub seq: Seq,
    /// Frame time, s.
    pub t: f64,
    /// Recorded [x, y, φ] (None: the frame has no stored output).
    pub recorded: Option<[f64; 3]>,
    /// Replayed [x, y, φ] (None: the replayed estimator refused the frame).
    pub replayed: Option<[f64; 3]>,
    /// Replayed σ of [x, y, φ].
    pub replayed_std: Option<[f64; 3]>,
}

/// Recorded events met during the replay.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct EventCounts {
    /// `rho` events applied.
    pub rho_applied: u64,
    /// `rho` events skipped (EKF replay, or the job gave its own ρ).
    pub rho_skipped: u64,
    /// `reset` events applied.
    pub resets: u64,
}

/// What a replay job reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplayReport {
    /// The recorded session's id.
    pub recording: String,
    /// The estimator configuration replayed with (as started; recorded ρ events may have
    /// changed ρ since).
    pub estimator: EstimatorConfig,
    /// Frames in the recording.
    pub frames: usize,
    /// Frames fed to the replayed estimator (all of them unless cancelled).
    pub replayed: usize,
    /// Frames the replayed estimator refused.
    pub refused: usize,
    /// The first refusal: seq and reason.
    pub first_refused: Option<(Seq, String)>,
    /// Recorded events applied or skipped.
    pub events: EventCounts,
    /// Recorded vs replayed.
    pub comparison: ReplaySummary,
    /// Health of the replayed frames.
    pub replayed_health: HealthCounts,
    /// Health of the recorded frames.
    pub recorded_health: HealthCounts,
    /// The replayed estimator's wrapper counters (summed over reset events).
    pub robust_counters: Counters,
    /// The replay stopped early on a cancellation.
    pub cancelled: bool,
    /// Replay wall time, s (reading the record excluded).
    pub elapsed: f64,
    /// Reading the record, s.
    pub read_secs: f64,
    /// Per-frame series (when asked for).
    pub series: Option<Vec<SeriesPoint>>,
}

/// Why a replay job failed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The record could not be read.
    #[error("reading the recording: {0}")]
    Store(#[from] StoreError),
    /// The estimator refused the configuration or an event.
    #[error("{0}")]
    Estimator(String),
    /// A recorded event could not be parsed.
    #[error("recorded event at frame {at_seq}: {message}")]
    Event {
        /// Where.
        at_seq: Seq,
        /// What.
        message: String,
    },
}

fn add_counters(total: &mut Counters, c: Counters) {
    total.late_accepted += c.late_accepted;
    total.too_late += c.too_late;
    total.resets += c.resets;
    total.stale_readings += c.stale_readings;
}

impl From<EventError> for ReplayError {
    fn from(e: EventError) -> Self {
        ReplayError::Event {
            at_seq: e.at_seq,
            message: e.message,
        }
    }
}

/// A replay job as a [`ReplayPolicy`]: steps the job's estimator and compares.
struct JobReplay<'a, P: FnMut(usize)> {
    input: &'a ReplayInput,
    est: RobustEstimator,
    counters: Counters,
    events: EventCounts,
    cmp: Comparison,
    recorded_health: HealthCounts,
    replayed_health: HealthCounts,
    series: Option<Vec<SeriesPoint>>,
    cancel: &'a AtomicBool,
    progress: P,
}

fn build_estimator(
    input: &ReplayInput,
    cfg: &EstimatorConfig,
    init: &InitialState,
) -> Result<RobustEstimator, ReplayError> {
    RobustEstimator::new(&input.params, cfg, init, input.robust)
        .map_err(|e| ReplayError::Estimator(e.to_string()))
}

impl<P: FnMut(usize)> ReplayPolicy for JobReplay<'_, P> {
    type Error = ReplayError;

    fn stop_before(&mut self, index: usize) -> bool {
        if !index.is_multiple_of(CANCEL_CHECK_FRAMES) || index == 0 {
            return false;
        }
        (self.progress)(index);
        self.cancel.load(Ordering::Acquire)
    }

    fn event(&mut self, _at_seq: Seq, event: SessionEvent) -> Result<(), ReplayError> {
        match event {
            SessionEvent::Rho { rho } => {
                if self.input.apply_rho_events && self.est.set_rho(rho) {
                    self.events.rho_applied += 1;
                } else {
                    self.events.rho_skipped += 1;
                }
            }
            SessionEvent::Reset { initial } => {
                add_counters(&mut self.counters, self.est.counters());
                let cfg = self.est.config().clone();
                self.est = build_estimator(
                    self.input,
                    &cfg,
                    initial.as_ref().unwrap_or(&self.input.initial),
                )?;
                self.events.resets += 1;
            }
        }
        Ok(())
    }

    fn frame(&mut self, f: &FrameRecord) -> Result<(), ReplayError> {
        // The readings the live session fused: the same physical limits drop the same ones.
        let (z, _) = self.input.limits.admit(f.measurement());
        let step = self.est.step(f.t, f.input(), &z);
        self.cmp
            .add(f, step.as_ref().map(|tr| (&tr.estimate, tr.health)));
        if let Some(o) = &f.output {
            self.recorded_health.add(&o.health);
        }
        let step = step.ok();
        if let Some(tr) = &step {
            self.replayed_health.add(tr.health.as_str());
        }
        if let Some(series) = &mut self.series {
            let pose = |q: &[f64]| [q[StateIndex::X], q[StateIndex::Y], q[StateIndex::PHI]];
            series.push(SeriesPoint {
                seq: f.seq,
                t: f.t,
                recorded: f.output.as_ref().map(|o| pose(&o.state)),
                replayed: step.map(|tr| pose(tr.estimate.state.as_slice())),
                replayed_std: step.map(|tr| pose(tr.estimate.std().as_slice())),
            });
        }
        Ok(())
    }
}

/// Runs the replay (blocking: call it on the blocking pool).
pub fn run_replay(
    store: &Store,
    input: &ReplayInput,
    cancel: &AtomicBool,
    mut progress: impl FnMut(&ReplayProgress),
) -> Result<ReplayReport, ReplayError> {
    let read_start = Instant::now();
    let record = store.record(&input.recording)?;
    let read_secs = read_start.elapsed().as_secs_f64();
    let started = Instant::now();
    let total = record.frames.len();
    let report = |frames_done: usize| {
        progress(&ReplayProgress {
            frames_done,
            frames_total: total,
            elapsed: started.elapsed().as_secs_f64(),
        });
    };
    let mut job = JobReplay {
        input,
        est: build_estimator(input, &input.estimator, &input.initial)?,
        counters: Counters::default(),
        events: EventCounts::default(),
        cmp: Comparison::new(),
        recorded_health: HealthCounts::default(),
        replayed_health: HealthCounts::default(),
        series: input.series.then(|| Vec::with_capacity(total)),
        cancel,
        progress: report,
    };
    (job.progress)(0);
    let ending = replay(&record, &mut job)?;
    let cancelled = matches!(ending, Ending::Stopped { .. });
    if !cancelled {
        (job.progress)(total);
    }
    let mut counters = job.counters;
    add_counters(&mut counters, job.est.counters());
    let comparison = job.cmp.finish();
    let (events, recorded_health, replayed_health, series) = (
        job.events,
        job.recorded_health,
        job.replayed_health,
        job.series,
    );
    Ok(ReplayReport {
        recording: input.recording.clone(),
        estimator: input.estimator.clone(),
        frames: record.frames.len(),
        replayed: comparison.frames,
        refused: comparison.refused,
        first_refused: comparison.first_refused.clone(),
        events,
        comparison,
        replayed_health,
        recorded_health,
        robust_counters: counters,
        cancelled,
        elapsed: started.elapsed().as_secs_f64(),
        read_secs,
        series,
    })
}
