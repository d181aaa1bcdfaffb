//! Replay of stored frames through an estimator: to resume a session after a restart (same
//! configuration: the state is rebuilt exactly, the deviation from the recorded outputs is 0)
//! and to compare a recording with another estimator configuration.
//!
//! Frames are fed in `seq` (arrival) order with their stored inputs, exactly as the live
//! session fed them, so late frames are re-inserted by the rewind window as they were live.

use serde::Serialize;

use super::FrameRecord;
use crate::estimate::robust::{RobustEstimator, Tracked};
use crate::estimate::wrap_angle;

/// One replayed frame next to its recording.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplayedFrame {
    /// Sequence number.
    pub seq: u64,
    /// Frame time, s.
    pub t: f64,
    /// Recorded [x, ẋ, y, ẏ, φ, φ̇], if the frame has an output.
    pub recorded: Option<[f64; 6]>,
    /// Replayed estimate; `None` if the estimator refused the frame.
    pub replayed: Option<[f64; 6]>,
    /// Recorded health.
    pub recorded_health: Option<String>,
    /// Replayed health.
    pub replayed_health: Option<&'static str>,
}

/// Summary of a replay.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplaySummary {
    /// Frames replayed.
    pub frames: usize,
    /// Frames the estimator refused (0 when resuming with the recording's own configuration).
    pub refused: usize,
    /// The first refusal: seq and reason.
    pub first_refused: Option<(u64, String)>,
    /// Frames with both a recorded and a replayed estimate.
    pub compared: usize,
    /// Largest |replayed − recorded| per state component (φ wrapped), SI.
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
}

/// The result of [`replay`].
#[derive(Debug, Clone)]
pub struct Replay {
    /// Summary.
    pub summary: ReplaySummary,
    /// The last successful step (the session's latest estimate after resuming).
    pub last: Option<Tracked>,
    /// Per-frame comparison, when asked for.
    pub series: Vec<ReplayedFrame>,
}

/// Compares replayed steps with their recordings one frame at a time (what [`replay`] does
/// over a slice; callers that apply recorded events between frames or check for
/// cancellation step it themselves). `frames` counts the frames fed.
#[derive(Debug, Clone)]
pub struct Comparison {
    s: ReplaySummary,
    se_pos: f64,
    se_phi: f64,
    nis_rec: f64,
    n_rec: usize,
    nis_new: f64,
    n_new: usize,
    last: Option<Tracked>,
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
            last: None,
        }
    }

    /// Steps `est` with the frame's stored inputs and compares the result with the
    /// recorded output; returns the step (`None`: refused, counted).
    /// Steps `est` on `f` with the readings `z` (the record's, or what a session's physical
    /// limits admit of them).
    pub fn step(
        &mut self,
        est: &mut RobustEstimator,
        f: &FrameRecord,
        z: &crate::estimate::Measurement,
    ) -> Option<Tracked> {
        let s = &mut self.s;
        s.frames += 1;
        let replayed = match est.step(f.t, f.input(), z) {
            Ok(tr) => {
                self.last = Some(tr);
                self.nis_new += tr.estimate.nis;
                self.n_new += 1;
                Some(tr)
            }
            Err(e) => {
                s.refused += 1;
                s.first_refused.get_or_insert((f.seq, e.to_string()));
                None
            }
        };
        if let Some(o) = &f.output {
            self.nis_rec += o.nis;
            self.n_rec += 1;
        }
        if let (Some(o), Some(tr)) = (&f.output, replayed) {
            let q = &tr.estimate.state;
            let d: [f64; 6] = std::array::from_fn(|i| match i {
                4 => wrap_angle(q[4] - o.state[4]),
                _ => q[i] - o.state[i],
            });
            for (m, di) in s.max_abs_diff.iter_mut().zip(d) {
                // NaN-proof: a NaN anywhere counts as infinitely different.
                *m = if di.is_nan() {
                    f64::INFINITY
                } else {
                    m.max(di.abs())
                };
            }
            self.se_pos += d[0] * d[0] + d[2] * d[2];
            self.se_phi += d[4] * d[4];
            s.compared += 1;
            if tr.health.as_str() != o.health {
                s.health_changes += 1;
            }
        }
        replayed
    }

    /// The summary so far and the last successful step.
    pub fn finish(self) -> (ReplaySummary, Option<Tracked>) {
        let mut s = self.s;
        if s.compared > 0 {
            let n = s.compared as f64;
            s.rms_position_diff = (self.se_pos / n).sqrt();
            s.rms_heading_diff = (self.se_phi / n).sqrt();
        }
        s.recorded_mean_nis = (self.n_rec > 0).then(|| self.nis_rec / self.n_rec as f64);
        s.replayed_mean_nis = (self.n_new > 0).then(|| self.nis_new / self.n_new as f64);
        (s, self.last)
    }
}

/// Feeds `frames` (in the given order, normally seq order) to `est` and compares each step with
/// the recorded output. `est` ends in the state after the last frame.
pub fn replay(est: &mut RobustEstimator, frames: &[FrameRecord], keep_series: bool) -> Replay {
    let mut cmp = Comparison::new();
    let mut series = Vec::with_capacity(if keep_series { frames.len() } else { 0 });
    for f in frames {
        let replayed = cmp.step(est, f, &f.measurement());
        if keep_series {
            series.push(ReplayedFrame {
                seq: f.seq,
                t: f.t,
                recorded: f.output.as_ref().map(|o| o.state),
                replayed: replayed.map(|tr| std::array::from_fn(|i| tr.estimate.state[i])),
                recorded_health: f.output.as_ref().map(|o| o.health.clone()),
                replayed_health: replayed.map(|tr| tr.health.as_str()),
            });
        }
    }
    let (summary, last) = cmp.finish();
    Replay {
        summary,
        last,
        series,
    }
}
