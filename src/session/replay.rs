//! The one replay of a stored record, for the three things that read a record back: restoring
//! a session (start-up, or after a failed write), replay jobs (another estimator configuration
//! over a recording) and the store's own round-trip tests.
//!
//! [`replay`] walks a [`SessionRecord`] in its stored order and hands each item to a
//! [`ReplayPolicy`], which decides what stepping and what each recorded event mean:
//!
//! * frames in `seq` (arrival) order, each with the applied input and readings it was stepped
//!   with live, so late frames re-enter the rewind window exactly as they did;
//! * every event with `at_seq ≤ seq` before that frame, so an event recorded after `n` frames
//!   acts between frame `n − 1` and frame `n`, as it did live; events after the last frame
//!   are applied at the end (unless the policy stopped).
//!
//! [`Comparison`] scores what a policy stepped against the outputs the record holds: a
//! session restored with its own configuration compares equal bit for bit
//! ([`ReplaySummary::is_exact`]).

use serde::Serialize;

use super::SessionEvent;
use crate::estimate::robust::Health;
use crate::estimate::{Estimate, wrap_angle};
use crate::ids::Seq;
use crate::model::StateIndex;
use crate::store::{FrameRecord, SessionRecord};

/// What a replay does with the record's items.
pub trait ReplayPolicy {
    /// Why the replay stopped with an error; an event the build cannot read is one.
    type Error: From<EventError>;

    /// Checked before frame `index` (and its events): true stops the replay there, so that
    /// `index` frames were replayed (cancellation).
    fn stop_before(&mut self, _index: usize) -> bool {
        false
    }

    /// A recorded event, acting before the frame with `seq == at_seq`.
    fn event(&mut self, at_seq: Seq, event: SessionEvent) -> Result<(), Self::Error>;

    /// A recorded frame.
    fn frame(&mut self, frame: &FrameRecord) -> Result<(), Self::Error>;
}

/// A recorded event this build cannot read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("recorded event at frame {at_seq}: {message}")]
pub struct EventError {
    /// Where (the `at_seq` of the event).
    pub at_seq: Seq,
    /// What.
    pub message: String,
}

/// How a replay ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    /// Every frame and event was replayed.
    Complete,
    /// The policy stopped before frame `replayed` (that many frames were replayed).
    Stopped {
        /// Frames replayed.
        replayed: usize,
    },
}

/// Replays `record` through `policy` (see the module documentation for the order).
pub fn replay<P: ReplayPolicy>(record: &SessionRecord, policy: &mut P) -> Result<Ending, P::Error> {
    let mut events = record.events.iter().peekable();
    let mut apply = |policy: &mut P, upto: Seq| -> Result<(), P::Error> {
        while let Some(e) = events.next_if(|e| e.at_seq <= upto) {
            let event = serde_json::from_str(&e.payload_json).map_err(|err| EventError {
                at_seq: e.at_seq,
                message: err.to_string(),
            })?;
            policy.event(e.at_seq, event)?;
        }
        Ok(())
    };
    for (index, f) in record.frames.iter().enumerate() {
        if policy.stop_before(index) {
            return Ok(Ending::Stopped { replayed: index });
        }
        apply(policy, f.seq)?;
        policy.frame(f)?;
    }
    apply(policy, Seq::END)?;
    Ok(Ending::Complete)
}

/// Recorded against replayed, over a replay.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplaySummary {
    /// Frames replayed.
    pub frames: usize,
    /// Frames the replayed estimator refused (0 when resuming with the recording's own
    /// configuration).
    pub refused: usize,
    /// The first refusal: seq and reason.
    pub first_refused: Option<(Seq, String)>,
    /// Frames with both a recorded and a replayed estimate.
    pub compared: usize,
    /// Largest |replayed − recorded| per state component (φ wrapped), SI; a NaN on either
    /// side counts as infinitely different.
    pub max_abs_diff: [f64; 6],
    /// RMS position difference √(Δx² + Δy²), m.
    pub rms_position_diff: f64,
    /// RMS heading difference (wrapped), rad.
    pub rms_heading_diff: f64,
    /// Frames whose health differs.
    pub health_changes: usize,
    /// Mean recorded NIS (over frames with an output).
    pub recorded_mean_nis: Option<f64>,
    /// Mean replayed NIS.
    pub replayed_mean_nis: Option<f64>,
}

impl ReplaySummary {
    /// True when every replayed estimate equals its recording bit for bit and nothing was
    /// refused: the resumed state is the one the session had.
    pub fn is_exact(&self) -> bool {
        self.refused == 0 && self.max_abs_diff.iter().all(|d| *d == 0.0)
    }

    /// The largest difference over the state components.
    pub fn max_state_diff(&self) -> f64 {
        self.max_abs_diff.iter().copied().fold(0.0, f64::max)
    }
}

/// Accumulates a [`ReplaySummary`] one frame at a time.
#[derive(Debug, Clone)]
pub struct Comparison {
    s: ReplaySummary,
    se_pos: f64,
    se_phi: f64,
    nis_rec: f64,
    n_rec: usize,
    nis_new: f64,
    n_new: usize,
}

impl Default for Comparison {
    fn default() -> Self {
        Comparison::new()
    }
}

impl Comparison {
    /// Nothing compared yet.
    pub fn new() -> Self {
        Comparison {
            s: ReplaySummary {
                frames: 0,
                refused: 0,
                first_refused: None,
                compared: 0,
                max_abs_diff: [0.0; 6],
                rms_position_diff: 0.0,
                rms_heading_diff: 0.0,
                health_changes: 0,
                recorded_mean_nis: None,
                replayed_mean_nis: None,
            },
            se_pos: 0.0,
            se_phi: 0.0,
            nis_rec: 0.0,
            n_rec: 0,
            nis_new: 0.0,
            n_new: 0,
        }
    }

    /// Frame `f` was replayed to `estimate` with `health`, or refused (`Err`: why).
    pub fn add<E: std::fmt::Display>(
        &mut self,
        f: &FrameRecord,
        replayed: Result<(&Estimate, Health), E>,
    ) {
        let s = &mut self.s;
        s.frames += 1;
        if let Some(o) = &f.output {
            self.nis_rec += o.nis;
            self.n_rec += 1;
        }
        let (estimate, health) = match replayed {
            Ok(r) => r,
            Err(why) => {
                s.refused += 1;
                s.first_refused.get_or_insert((f.seq, why.to_string()));
                return;
            }
        };
        self.nis_new += estimate.nis;
        self.n_new += 1;
        let Some(o) = &f.output else {
            return;
        };
        let q = &estimate.state;
        let d: [f64; 6] = std::array::from_fn(|i| {
            if i == StateIndex::PHI {
                wrap_angle(q[i] - o.state[i])
            } else {
                q[i] - o.state[i]
            }
        });
        for (m, di) in s.max_abs_diff.iter_mut().zip(d) {
            *m = if di.is_nan() {
                f64::INFINITY
            } else {
                m.max(di.abs())
            };
        }
        self.se_pos += d[StateIndex::X].powi(2) + d[StateIndex::Y].powi(2);
        self.se_phi += d[StateIndex::PHI].powi(2);
        s.compared += 1;
        if health.as_str() != o.health {
            s.health_changes += 1;
        }
    }

    /// The summary.
    pub fn finish(self) -> ReplaySummary {
        let mut s = self.s;
        if s.compared > 0 {
            let n = s.compared as f64;
            s.rms_position_diff = (self.se_pos / n).sqrt();
            s.rms_heading_diff = (self.se_phi / n).sqrt();
        }
        s.recorded_mean_nis = (self.n_rec > 0).then(|| self.nis_rec / self.n_rec as f64);
        s.replayed_mean_nis = (self.n_new > 0).then(|| self.nis_new / self.n_new as f64);
        s
    }
}
