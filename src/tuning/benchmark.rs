//! The camera benchmark of the ρ-fit (model.md §5): camera samples (60 FPS) interpolated to
//! the ultrasound timestamps, after an initial transient.
//!
//! Interpolation is linear in x and y and linear in the *unwrapped* heading. A camera–
//! ultrasound lag is always estimated and reported ([`LagEstimate`]) but, by default
//! ([`LagMode::Off`]), not applied: the shared recordings come from one clock, and with
//! 50–60 µm ultrasound noise the estimate's standard error (a few ms) is larger than any
//! lag it could correct. [`LagMode::Estimate`] applies the estimate, [`LagMode::Fixed`] a
//! known value. Convention: with lag τ the benchmark at ultrasound time t is the camera at
//! t + τ (a positive τ means the camera clock runs late).

use serde::{Deserialize, Serialize};

use super::SettingError;
use super::track::{Track, estimate_lag};
use crate::data::{CameraSample, UltrasoundFrame, UltrasoundRun};

/// How the camera–ultrasound lag is handled.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "mode", rename_all = "lowercase", deny_unknown_fields)]
pub enum LagMode {
    /// Estimate and report the lag, do not apply it (default).
    #[default]
    Off,
    /// Apply the estimated lag.
    Estimate,
    /// Apply a known lag, s.
    Fixed {
        /// The lag, s.
        lag: f64,
    },
}

/// Benchmark construction settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BenchmarkConfig {
    /// Frames earlier than this after the first ultrasound frame are not scored, s (default 1).
    pub transient: f64,
    /// Lag handling (default: estimate and report, do not apply).
    pub lag: LagMode,
    /// Largest lag searched, s (default 0.2).
    pub max_lag: f64,
    /// Fewest scored frames accepted (default 60).
    pub min_frames: usize,
    /// Fraction of the post-transient ultrasound span the camera must cover (default 0.5).
    pub min_overlap: f64,
}

impl Default for BenchmarkConfig {
    fn default() -> Self {
        BenchmarkConfig {
            transient: 1.0,
            lag: LagMode::Off,
            max_lag: 0.2,
            min_frames: 60,
            min_overlap: 0.5,
        }
    }
}

/// Why a benchmark could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BenchmarkError {
    /// A value is NaN or infinite.
    #[error("{source_name} sample {index}: {field} is not finite")]
    NonFinite {
        /// `camera` or `ultrasound`.
        source_name: &'static str,
        /// 0-based sample index.
        index: usize,
        /// The field.
        field: &'static str,
    },
    /// Timestamps must increase strictly.
    #[error("{source_name} sample {index}: time does not increase")]
    TimeNotIncreasing {
        /// `camera` or `ultrasound`.
        source_name: &'static str,
        /// 0-based sample index.
        index: usize,
    },
    /// The camera and the scored ultrasound span do not overlap enough.
    #[error(
        "camera [{camera_start:.3}, {camera_end:.3}] s covers {covered:.3} s of the scored ultrasound span [{scored_start:.3}, {scored_end:.3}] s; at least {required:.3} s are needed"
    )]
    InsufficientOverlap {
        /// First camera time (lag applied), s.
        camera_start: f64,
        /// Last camera time (lag applied), s.
        camera_end: f64,
        /// Start of the scored ultrasound span, s.
        scored_start: f64,
        /// End of the scored ultrasound span, s.
        scored_end: f64,
        /// Covered duration, s.
        covered: f64,
        /// Required duration, s.
        required: f64,
    },
    /// Too few frames would be scored.
    #[error("{scored} frames would be scored; at least {required} are needed")]
    TooFewFrames {
        /// Frames available.
        scored: usize,
        /// The minimum.
        required: usize,
    },
    /// A setting is out of range.
    #[error("invalid benchmark setting: {0}")]
    Config(SettingError),
}

/// The lag estimate: least-squares alignment of the ultrasound positions with the camera
/// track (the cross-correlation peak of a pure delay), coarse grid then Gauss–Newton.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LagEstimate {
    /// Estimated lag, s.
    pub lag: f64,
    /// Its standard error from the residual scatter, s.
    pub std_error: f64,
    /// RMS per axis of ultrasound − camera at the estimated lag, m. Much more than the
    /// ultrasound σ means the camera track does not belong to this run.
    pub residual_rms: f64,
    /// True when the estimate sits at ±max_lag (no interior optimum: suspicious data).
    pub at_limit: bool,
    /// Position samples used.
    pub samples: usize,
}

/// One scored frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BenchmarkSample {
    /// Index of the ultrasound frame.
    pub frame: usize,
    /// Ultrasound time, s.
    pub t: f64,
    /// Camera x, m.
    pub x: f64,
    /// Camera y, m.
    pub y: f64,
    /// Camera heading, rad (unwrapped).
    pub phi: f64,
}

/// Camera benchmark at the scored ultrasound frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Benchmark {
    /// Scored frames in time order.
    pub samples: Vec<BenchmarkSample>,
    /// The lag estimate (None when too few samples to estimate it).
    pub lag_estimate: Option<LagEstimate>,
    /// The lag applied to the camera timestamps, s.
    pub applied_lag: f64,
}

fn check_inputs(run: &UltrasoundRun, cam: &[CameraSample]) -> Result<(), BenchmarkError> {
    let nf = |source_name, index, field| BenchmarkError::NonFinite {
        source_name,
        index,
        field,
    };
    for (i, c) in cam.iter().enumerate() {
        for (field, v) in [("t", c.t), ("x", c.x), ("y", c.y), ("phi", c.phi)] {
            if !v.is_finite() {
                return Err(nf("camera", i, field));
            }
        }
        if i > 0 && c.t <= cam[i - 1].t {
            return Err(BenchmarkError::TimeNotIncreasing {
                source_name: "camera",
                index: i,
            });
        }
    }
    for (i, f) in run.frames.iter().enumerate() {
        let vals = [("t", Some(f.t)), ("x", f.x), ("y", f.y)];
        let more = [("F", Some(f.force)), ("tau", Some(f.torque))];
        for (field, v) in vals.into_iter().chain(more) {
            if v.is_some_and(|v| !v.is_finite()) {
                return Err(nf("ultrasound", i, field));
            }
        }
        if i > 0 && f.t <= run.frames[i - 1].t {
            return Err(BenchmarkError::TimeNotIncreasing {
                source_name: "ultrasound",
                index: i,
            });
        }
    }
    if cam.len() < 2 || run.frames.len() < 2 {
        return Err(BenchmarkError::TooFewFrames {
            scored: 0,
            required: 2,
        });
    }
    Ok(())
}

impl Benchmark {
    /// Builds the benchmark of `run` from the camera track.
    pub fn new(
        run: &UltrasoundRun,
        camera: &[CameraSample],
        cfg: &BenchmarkConfig,
    ) -> Result<Self, BenchmarkError> {
        let finite_pos = |v: f64| v.is_finite() && v >= 0.0;
        let ok = finite_pos(cfg.transient)
            && finite_pos(cfg.max_lag)
            && (0.0..=1.0).contains(&cfg.min_overlap);
        if !ok {
            return Err(BenchmarkError::Config(SettingError::new(
                "benchmark",
                "transient and max_lag must be finite and ≥ 0, min_overlap in [0, 1]",
            )));
        }
        check_inputs(run, camera)?;
        let track = Track::new(camera);
        let t0 = run.frames[0].t;
        let scored_start = t0 + cfg.transient;
        let scored_end = run.frames[run.frames.len() - 1].t;
        let after: Vec<&UltrasoundFrame> =
            run.frames.iter().filter(|f| f.t >= scored_start).collect();
        let lag_estimate = estimate_lag(&track, &after, cfg.max_lag);
        let applied_lag = match cfg.lag {
            LagMode::Off => 0.0,
            LagMode::Fixed { lag } if lag.is_finite() => lag,
            LagMode::Fixed { .. } => {
                return Err(BenchmarkError::Config(SettingError::new(
                    "benchmark",
                    "fixed lag must be finite",
                )));
            }
            LagMode::Estimate => lag_estimate.map_or(0.0, |l| l.lag),
        };
        let (ca, cb) = track.range();
        let (ca, cb) = (ca - applied_lag, cb - applied_lag);
        let covered = (cb.min(scored_end) - ca.max(scored_start)).max(0.0);
        let required = cfg.min_overlap * (scored_end - scored_start).max(0.0);
        if covered < required || covered == 0.0 {
            return Err(BenchmarkError::InsufficientOverlap {
                camera_start: ca,
                camera_end: cb,
                scored_start,
                scored_end,
                covered,
                required,
            });
        }
        let samples: Vec<BenchmarkSample> = run
            .frames
            .iter()
            .enumerate()
            .filter(|(_, f)| f.t >= scored_start)
            .filter_map(|(frame, f)| {
                let [x, y, phi] = track.at(f.t + applied_lag)?;
                Some(BenchmarkSample {
                    frame,
                    t: f.t,
                    x,
                    y,
                    phi,
                })
            })
            .collect();
        let bench = Benchmark {
            samples,
            lag_estimate,
            applied_lag,
        };
        bench.require(cfg.min_frames)?;
        Ok(bench)
    }

    fn require(&self, min_frames: usize) -> Result<(), BenchmarkError> {
        if self.samples.len() < min_frames.max(1) {
            return Err(BenchmarkError::TooFewFrames {
                scored: self.samples.len(),
                required: min_frames.max(1),
            });
        }
        Ok(())
    }

    /// Number of scored frames.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// True when no frame is scored (never for a constructed benchmark).
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Splits the scored frames in time: the first `fraction` of the scored span and the
    /// rest (fit / held-out). Each part must keep `min_frames` frames.
    pub fn split(
        &self,
        fraction: f64,
        min_frames: usize,
    ) -> Result<(Benchmark, Benchmark), BenchmarkError> {
        if !(fraction > 0.0 && fraction < 1.0) {
            return Err(BenchmarkError::Config(SettingError::new(
                "holdout_fraction",
                format!("split fraction must be in (0, 1) (got {fraction})"),
            )));
        }
        let (a, b) = (self.samples[0].t, self.samples[self.samples.len() - 1].t);
        let cut = a + fraction * (b - a);
        let part = |keep: &dyn Fn(f64) -> bool| Benchmark {
            samples: self.samples.iter().filter(|s| keep(s.t)).copied().collect(),
            lag_estimate: self.lag_estimate,
            applied_lag: self.applied_lag,
        };
        let (first, rest) = (part(&|t| t < cut), part(&|t| t >= cut));
        first.require(min_frames)?;
        rest.require(min_frames)?;
        Ok((first, rest))
    }
}
