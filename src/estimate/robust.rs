//! Robust estimation around either estimator: a bounded rewind window for late frames, stale
//! (frozen tracker) detection, windowed NIS consistency, a session health state, and a typed
//! reset from recent accepted measurements when the filter diverges.
//!
//! The wrapper keeps a `base` copy of the estimator as it was just before the oldest frame of
//! the window; a late frame inside the window is inserted in time order and the window is
//! re-run from `base` (the estimate is then flagged `revised`). Frames older than the window
//! are refused with [`RobustError::TooLate`]. Cost with the window on: one extra step per frame
//! (advancing `base`); with `rewind_frames = 0` nothing extra.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use super::{
    AnyEstimator, AppliedInput, ChannelOutcome, Estimate, EstimateError, Estimator,
    EstimatorConfig, InitialState, Measurement,
};
use crate::model::SwimmerParams;

/// Settings of the robust wrapper. The wire form of a session's `robust` member: every
/// member optional, [`RobustConfig::validate`] the one place its limits are checked.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
#[schema(as = RobustDto)]
pub struct RobustConfig {
    /// Late frames up to this many frames old are inserted and the window re-run (flagged
    /// `revised`); 0 (the default) refuses any frame not after the previous one.
    #[schema(maximum = 300)]
    pub rewind_frames: usize,
    /// Frames in the NIS consistency window (default 30).
    #[schema(minimum = 1, maximum = 10000)]
    pub nis_window: usize,
    /// Health is `lost` when no channel was accepted for this long, s (default 1).
    #[schema(exclusive_minimum = 0.0)]
    pub lost_after: f64,
    /// Windowed mean NIS per channel above this is divergence: the filter is re-initialised
    /// from recent measurements (default 25).
    #[schema(exclusive_minimum = 1.0)]
    pub diverged_nis: f64,
    /// An axis repeating exactly the same value this many times is a frozen tracker; its
    /// readings are ignored until it changes (default 3).
    #[schema(format = Int64, maximum = 4294967295_u64)]
    pub stale_repeats: u32,
    /// Accepted measurements kept to re-initialise after divergence (default 10).
    #[schema(maximum = 10000)]
    pub reset_history: usize,
}

/// Largest rewind window, frames (10 s at 30 Hz): each late frame re-runs the window.
pub const MAX_REWIND_FRAMES: usize = 300;
/// Largest NIS window and reset history, frames: both are preallocated per session.
pub const MAX_ROBUST_WINDOW: usize = 10_000;

impl Default for RobustConfig {
    /// The rewind window is off, so timestamps must increase strictly (the service's
    /// contract); a session opts in to late frames with `rewind_frames > 0`.
    fn default() -> Self {
        RobustConfig {
            rewind_frames: 0,
            nis_window: 30,
            lost_after: 1.0,
            diverged_nis: 25.0,
            stale_repeats: 3,
            reset_history: 10,
        }
    }
}

impl RobustConfig {
    /// Validates every field; errors name `robust.<field>`.
    pub fn validate(&self) -> Result<(), EstimateError> {
        use crate::estimate::limits::Num;
        if self.rewind_frames > MAX_REWIND_FRAMES {
            return Err(EstimateError::field(
                "robust.rewind_frames",
                format!(
                    "must be at most {MAX_REWIND_FRAMES} (got {})",
                    self.rewind_frames
                ),
            ));
        }
        if self.nis_window == 0 || self.nis_window > MAX_ROBUST_WINDOW {
            return Err(EstimateError::field(
                "robust.nis_window",
                format!(
                    "must be in 1 ..= {MAX_ROBUST_WINDOW} (got {})",
                    self.nis_window
                ),
            ));
        }
        if self.reset_history > MAX_ROBUST_WINDOW {
            return Err(EstimateError::field(
                "robust.reset_history",
                format!(
                    "must be at most {MAX_ROBUST_WINDOW} (got {})",
                    self.reset_history
                ),
            ));
        }
        if !(self.lost_after.is_finite() && self.lost_after > 0.0) {
            return Err(EstimateError::field(
                "robust.lost_after",
                format!("must be positive (got {})", Num(self.lost_after)),
            ));
        }
        if !(self.diverged_nis.is_finite() && self.diverged_nis > 1.0) {
            return Err(EstimateError::field(
                "robust.diverged_nis",
                format!("must be greater than 1 (got {})", Num(self.diverged_nis)),
            ));
        }
        Ok(())
    }
}

/// Session health derived from the innovations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Health {
    /// Innovations consistent with the noise model.
    Ok,
    /// Inconsistent NIS window, gated or stale channels, or the adaptive noise widening the
    /// filter (the model is off).
    Degraded,
    /// No accepted measurement for longer than `lost_after`.
    Lost,
    /// The filter diverged this frame and was reset.
    Diverged,
}

impl Health {
    /// Lower-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            Health::Ok => "ok",
            Health::Degraded => "degraded",
            Health::Lost => "lost",
            Health::Diverged => "diverged",
        }
    }

    /// True when the estimate is not trustworthy enough to steer by (`lost`, `diverged`):
    /// a controller's commands are held at zero then.
    pub fn holds_commands(self) -> bool {
        matches!(self, Health::Lost | Health::Diverged)
    }
}

/// Why the filter was reset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResetReason {
    /// A step produced non-finite numbers or an indefinite covariance.
    Numerical,
    /// The windowed NIS was far above its bound.
    NisExplosion,
}

impl ResetReason {
    /// Metric label.
    pub fn as_str(self) -> &'static str {
        match self {
            ResetReason::Numerical => "numerical",
            ResetReason::NisExplosion => "nis_explosion",
        }
    }
}

/// Windowed NIS statistics with two-sided 99 % χ² bounds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NisWindow {
    /// Mean NIS per fused channel over the window.
    pub mean: f64,
    /// Lower bound of the mean for a consistent filter.
    pub lower: f64,
    /// Upper bound.
    pub upper: f64,
    /// Degrees of freedom in the window.
    pub dof: u32,
    /// `lower ≤ mean ≤ upper`.
    pub consistent: bool,
}

/// A step of the robust estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tracked {
    /// The latest estimate (after any re-run).
    pub estimate: Estimate,
    /// Health after this frame.
    pub health: Health,
    /// True when a late frame made the window re-run (the estimate was revised).
    pub revised: bool,
    /// Set when the filter was reset this frame.
    pub reset: Option<ResetReason>,
    /// NIS consistency window.
    pub nis: NisWindow,
    /// Axes (x, y) whose reading was ignored as a frozen tracker.
    pub stale: [bool; 2],
}

/// Why a frame was refused (nothing changed).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RobustError {
    /// The estimator refused the frame.
    #[error(transparent)]
    Estimate(#[from] EstimateError),
    /// Older than the rewind window.
    #[error("frame at {} s is older than the rewind window (oldest {} s)", crate::estimate::limits::Num(*t), crate::estimate::limits::Num(*oldest))]
    TooLate {
        /// The frame time.
        t: f64,
        /// The oldest time still re-runnable.
        oldest: f64,
    },
}

/// An accepted fix: time and the accepted x / y (m).
type Fix = (f64, Option<f64>, Option<f64>);

/// A frame as the wrapper stores it.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Frame {
    t: f64,
    u: AppliedInput,
    z: Measurement,
}

/// Robust estimator: see the module docs.
#[derive(Debug, Clone)]
pub struct RobustEstimator {
    cfg: RobustConfig,
    est_cfg: EstimatorConfig,
    params: SwimmerParams,
    live: AnyEstimator,
    base: AnyEstimator,
    window: VecDeque<Frame>,
    history: VecDeque<Fix>,
    nis: VecDeque<(f64, u8)>,
    last_accept: Option<f64>,
    stale: [(f64, u32); 2],
    counters: Counters,
}

/// Running counters of the wrapper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Counters {
    /// Late frames inserted into the window.
    pub late_accepted: u64,
    /// Late frames refused as too old.
    pub too_late: u64,
    /// Divergence resets.
    pub resets: u64,
    /// Readings ignored as stale.
    pub stale_readings: u64,
}

impl RobustEstimator {
    /// Builds the estimator and its wrapper.
    pub fn new(
        params: &SwimmerParams,
        est_cfg: &EstimatorConfig,
        init: &InitialState,
        cfg: RobustConfig,
    ) -> Result<Self, EstimateError> {
        cfg.validate()?;
        let live = est_cfg.build(params, init)?;
        Ok(RobustEstimator {
            cfg,
            est_cfg: est_cfg.clone(),
            params: *params,
            base: live.clone(),
            live,
            window: VecDeque::with_capacity(cfg.rewind_frames + 1),
            history: VecDeque::with_capacity(cfg.reset_history + 1),
            nis: VecDeque::with_capacity(cfg.nis_window + 1),
            last_accept: None,
            stale: [(f64::NAN, 0); 2],
            counters: Counters::default(),
        })
    }

    /// Replaces the SDC weights of the live estimator, of the rewind base and of the
    /// configuration used for divergence resets, keeping every state; `false` (nothing
    /// changed) for the EKF. A later rewind re-runs its window under the new ρ.
    pub fn set_rho(&mut self, rho: crate::model::sdc::Rho) -> bool {
        let EstimatorConfig::Sdc(c) = &mut self.est_cfg else {
            return false;
        };
        c.rho = rho;
        self.live.set_rho(rho) && self.base.set_rho(rho)
    }

    /// The estimator configuration in force (ρ may differ from creation, see
    /// [`RobustEstimator::set_rho`]).
    pub fn config(&self) -> &EstimatorConfig {
        &self.est_cfg
    }

    /// The wrapped estimator.
    pub fn inner(&self) -> &AnyEstimator {
        &self.live
    }

    /// Counters since creation.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// Latest estimate.
    pub fn latest(&self) -> Estimate {
        self.live.latest()
    }

    /// Fuses one frame (possibly late). On error nothing changes.
    pub fn step(
        &mut self,
        t: f64,
        u: AppliedInput,
        z: &Measurement,
    ) -> Result<Tracked, RobustError> {
        let received = *z;
        let (z, stale) = self.filter_stale(z);
        let last_t = self.live.latest().t;
        let late = last_t.is_finite() && t < last_t;
        let frame = Frame { t, u, z };
        let mut reset = None;
        // A late frame's own step (its NIS and fix feed the windows; the newest estimate is
        // what the client gets).
        let mut own = None;
        let estimate = if late {
            let (newest, late_own) = self.insert_late(frame)?;
            own = Some(late_own);
            newest
        } else {
            match self.live.step(t, u, &z) {
                Ok(e) => {
                    self.push_window(frame);
                    e
                }
                Err(EstimateError::Numerical(_)) => {
                    reset = Some(ResetReason::Numerical);
                    self.reset_at(frame)?
                }
                Err(e) => return Err(e.into()),
            }
        };
        self.commit_stale(&received, stale);
        let mut estimate = estimate;
        self.record(own.as_ref().unwrap_or(&estimate));
        let mut nis = self.nis_window();
        if reset.is_none() && nis.dof >= 10 && nis.mean > self.cfg.diverged_nis {
            reset = Some(ResetReason::NisExplosion);
            estimate = self.reset_at(frame)?;
            self.record(&estimate);
            nis = self.nis_window();
        }
        if reset.is_some() {
            self.counters.resets += 1;
        }
        let health = if reset.is_some() {
            Health::Diverged
        } else if self.last_accept.is_none_or(|a| t - a > self.cfg.lost_after) {
            Health::Lost
        } else if !nis.consistent
            || estimate.noise_scale > 1.0
            || stale.iter().any(|s| *s)
            || estimate
                .channels
                .iter()
                .any(|c| matches!(c, ChannelOutcome::Gated | ChannelOutcome::Reacquired))
        {
            Health::Degraded
        } else {
            Health::Ok
        };
        Ok(Tracked {
            estimate,
            health,
            revised: late,
            reset,
            nis,
            stale,
        })
    }

    /// Drops readings of an axis that repeats exactly the same value (a frozen tracker).
    fn filter_stale(&self, z: &Measurement) -> (Measurement, [bool; 2]) {
        let mut out = *z;
        let mut stale = [false; 2];
        for (axis, v) in [z.x, z.y].into_iter().enumerate() {
            if let Some(v) = v
                && v == self.stale[axis].0
                && self.stale[axis].1 + 1 >= self.cfg.stale_repeats
            {
                stale[axis] = true;
                if axis == 0 {
                    out.x = None;
                    out.vx = None;
                } else {
                    out.y = None;
                    out.vy = None;
                }
            }
        }
        (out, stale)
    }

    /// Updates the repeat counters with the frame as received.
    fn commit_stale(&mut self, z: &Measurement, stale: [bool; 2]) {
        for (axis, v) in [z.x, z.y].into_iter().enumerate() {
            let Some(v) = v else { continue };
            let slot = &mut self.stale[axis];
            if v == slot.0 {
                slot.1 = slot.1.saturating_add(1);
            } else {
                *slot = (v, 1);
            }
            if stale[axis] {
                self.counters.stale_readings += 1;
            }
        }
    }

    fn push_window(&mut self, f: Frame) {
        if self.cfg.rewind_frames == 0 {
            // No window: `base` is never read (every late frame is refused before it would
            // be), so do not copy the estimator on the per-frame path.
            return;
        }
        self.window.push_back(f);
        while self.window.len() > self.cfg.rewind_frames {
            let old = self.window.pop_front().expect("non-empty");
            if self.base.step(old.t, old.u, &old.z).is_err() {
                // The base cannot follow (it would have been reset live): restart the window.
                self.base = self.live.clone();
                self.window.clear();
            }
        }
    }

    /// Inserts a late frame into the rewind window and re-runs it; returns the newest
    /// estimate and the late frame's own.
    fn insert_late(&mut self, f: Frame) -> Result<(Estimate, Estimate), RobustError> {
        let Some(oldest) = self.window.front().map(|w| w.t) else {
            self.counters.too_late += 1;
            return Err(RobustError::TooLate {
                t: f.t,
                oldest: self.live.latest().t,
            });
        };
        if f.t < oldest {
            self.counters.too_late += 1;
            return Err(RobustError::TooLate { t: f.t, oldest });
        }
        let pos = self
            .window
            .iter()
            .position(|w| w.t > f.t)
            .unwrap_or(self.window.len());
        let mut window = self.window.clone();
        window.insert(pos, f);
        let mut tmp = self.base.clone();
        let mut last = None;
        let mut own = None;
        for (i, w) in window.iter().enumerate() {
            let e = tmp.step(w.t, w.u, &w.z)?;
            if i == pos {
                own = Some(e);
            }
            last = Some(e);
        }
        self.live = tmp;
        self.window = window;
        while self.window.len() > self.cfg.rewind_frames {
            let old = self.window.pop_front().expect("non-empty");
            let _ = self.base.step(old.t, old.u, &old.z);
        }
        self.counters.late_accepted += 1;
        let last = last.expect("window not empty");
        Ok((last, own.unwrap_or(last)))
    }

    /// Re-initialises from the recent accepted measurements and fuses `f` as the first frame.
    fn reset_at(&mut self, f: Frame) -> Result<Estimate, RobustError> {
        let prev = self.live.latest();
        let finite = prev.state.iter().all(|v| v.is_finite());
        let last_x = self.history.iter().rev().find_map(|h| h.1);
        let last_y = self.history.iter().rev().find_map(|h| h.2);
        let x =
            f.z.x
                .or(last_x)
                .unwrap_or(if finite { prev.state[0] } else { 0.0 });
        let y =
            f.z.y
                .or(last_y)
                .unwrap_or(if finite { prev.state[2] } else { 0.0 });
        let (vx, vy) = self.history_velocity();
        let speed = vx.hypot(vy);
        let (phi, sigma_phi) = if speed > 5e-5 {
            (vy.atan2(vx), 0.5)
        } else if finite {
            (prev.state[4], 1.0)
        } else {
            (0.0, std::f64::consts::PI)
        };
        let sigma = self.est_cfg.filter().noise.sigma_pos;
        let init = InitialState {
            x,
            y,
            phi,
            vx,
            vy,
            omega: 0.0,
            sigma_pos: 2.0 * sigma,
            sigma_vel: 1e-3,
            sigma_phi,
            sigma_omega: 1.0,
        };
        let mut fresh = self.est_cfg.build(&self.params, &init)?;
        let e = fresh.step(f.t, f.u, &f.z)?;
        self.live = fresh;
        self.base = self.live.clone();
        self.window.clear();
        self.nis.clear();
        Ok(e)
    }

    /// Least-squares velocity over the accepted-measurement history (0 if too short).
    fn history_velocity(&self) -> (f64, f64) {
        let fit = |pick: &dyn Fn(&Fix) -> Option<f64>| {
            let pts: Vec<(f64, f64)> = self
                .history
                .iter()
                .filter_map(|h| pick(h).map(|v| (h.0, v)))
                .collect();
            if pts.len() < 3 || pts.last().unwrap().0 - pts[0].0 < 0.1 {
                return 0.0;
            }
            let n = pts.len() as f64;
            let mt = pts.iter().map(|p| p.0).sum::<f64>() / n;
            let mv = pts.iter().map(|p| p.1).sum::<f64>() / n;
            let sxy: f64 = pts.iter().map(|p| (p.0 - mt) * (p.1 - mv)).sum();
            let sxx: f64 = pts.iter().map(|p| (p.0 - mt).powi(2)).sum();
            if sxx > 0.0 { sxy / sxx } else { 0.0 }
        };
        (fit(&|h| h.1), fit(&|h| h.2))
    }

    fn record(&mut self, e: &Estimate) {
        let acc = |k: usize| {
            matches!(
                e.channels[k],
                ChannelOutcome::Accepted | ChannelOutcome::Reacquired
            )
        };
        let x = acc(0).then(|| e.state[0]);
        let y = acc(1).then(|| e.state[2]);
        if x.is_some() || y.is_some() {
            // A late frame does not move the last acceptance back in time.
            self.last_accept = Some(self.last_accept.map_or(e.t, |a| a.max(e.t)));
            self.history.push_back((e.t, x, y));
            while self.history.len() > self.cfg.reset_history {
                self.history.pop_front();
            }
        }
        self.nis.push_back((e.nis, e.nis_dof));
        while self.nis.len() > self.cfg.nis_window {
            self.nis.pop_front();
        }
    }

    fn nis_window(&self) -> NisWindow {
        let (sum, dof) = self
            .nis
            .iter()
            .fold((0.0, 0u32), |(s, d), (n, k)| (s + n, d + u32::from(*k)));
        if dof == 0 {
            return NisWindow {
                mean: 0.0,
                lower: 0.0,
                upper: f64::INFINITY,
                dof,
                consistent: true,
            };
        }
        let k = f64::from(dof);
        // Wilson–Hilferty approximation of the χ²_k quantiles (z = ±2.576 for 99 %).
        let q = |z: f64| k * (1.0 - 2.0 / (9.0 * k) + z * (2.0 / (9.0 * k)).sqrt()).powi(3) / k;
        let (lower, upper) = (q(-2.576).max(0.0), q(2.576));
        let mean = sum / k;
        NisWindow {
            mean,
            lower,
            upper,
            dof,
            // Fewer than 10 channels is too few for the test: call it consistent.
            consistent: dof < 10 || (mean >= lower && mean <= upper),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimate::{EkfConfig, SdcConfig};
    use crate::sim::{OpenLoop, UltrasoundModel};

    /// A rewind window of 15 frames (half a second at 30 Hz), for the late-frame tests.
    fn rewind_15() -> RobustConfig {
        RobustConfig {
            rewind_frames: 15,
            ..RobustConfig::default()
        }
    }

    /// Per-axis streams: x on even and y on odd frames of a 60 Hz simulation, so each
    /// transducer runs at 30 Hz with its own timestamps.
    struct Stream {
        frames: Vec<(f64, AppliedInput, Measurement)>,
        truth: Vec<(f64, f64, f64)>,
        sigma: f64,
        params: SwimmerParams,
        phi0: f64,
    }

    fn stream(seed: u64, messy: bool) -> Stream {
        let mut sim = OpenLoop::circle(SwimmerParams::default_preset(), seed);
        sim.duration = 60.0;
        sim.start[2] = -0.5; // heading passes through φ = 0 and turns 2.4 times
        sim.ultrasound = UltrasoundModel {
            rate: 60.0,
            ..UltrasoundModel::default()
        };
        if messy {
            sim.ultrasound.dropout = 0.15;
            sim.ultrasound.outlier_prob = 0.02;
            sim.ultrasound.frozen = Some([20.0, 22.0]);
        }
        let (run, _) = sim.run();
        let mut frames = Vec::new();
        for (k, f) in run.frames.iter().enumerate() {
            let u = AppliedInput {
                force: f.force,
                torque: f.torque,
            };
            let z = if k % 2 == 0 {
                Measurement {
                    x: f.x,
                    ..Default::default()
                }
            } else {
                Measurement {
                    y: f.y,
                    ..Default::default()
                }
            };
            frames.push((f.t, u, z));
        }
        if messy {
            // Bursts of late frames: every 3 s, four frames arrive three frames late.
            let mut k = 90;
            while k + 8 < frames.len() {
                let burst: Vec<_> = frames.drain(k..k + 4).collect();
                for (i, f) in burst.into_iter().enumerate() {
                    frames.insert(k + 3 + i, f);
                }
                k += 180;
            }
        }
        let truth = run
            .frames
            .iter()
            .map(|f| (f.t, f.truth.unwrap().x, f.truth.unwrap().y))
            .collect();
        Stream {
            frames,
            truth,
            sigma: sim.ultrasound.sigma,
            params: sim.params,
            phi0: sim.start[2],
        }
    }

    fn run(s: &Stream, cfg: &EstimatorConfig) -> (f64, Counters, usize) {
        let init = InitialState {
            x: 3.645e-3,
            y: 1.645e-3,
            phi: s.phi0,
            sigma_pos: s.sigma,
            sigma_phi: 0.1,
            ..InitialState::default()
        };
        let mut est = RobustEstimator::new(&s.params, cfg, &init, rewind_15()).unwrap();
        let (mut se, mut n, mut refused) = (0.0, 0usize, 0usize);
        for (t, u, z) in &s.frames {
            let Ok(tr) = est.step(*t, *u, z) else {
                refused += 1;
                continue;
            };
            assert!(tr.estimate.state.iter().all(|v| v.is_finite()));
            // Score the live estimate at its own time after the initial transient.
            if tr.estimate.t > 2.0 {
                let truth = s.truth.iter().find(|x| x.0 == tr.estimate.t).unwrap();
                se += (tr.estimate.state[0] - truth.1).powi(2)
                    + (tr.estimate.state[2] - truth.2).powi(2);
                n += 1;
            }
        }
        ((se / n as f64).sqrt(), est.counters(), refused)
    }

    #[test]
    fn messy_asynchronous_streams_stay_finite_and_within_twice_the_clean_error() {
        for cfg in [
            EstimatorConfig::Ekf(EkfConfig::default()),
            EstimatorConfig::Sdc(SdcConfig::default()),
        ] {
            let (clean, _, refused_clean) = run(&stream(11, false), &cfg);
            let (messy, counters, refused) = run(&stream(11, true), &cfg);
            eprintln!(
                "{:?}: clean {:.1} µm, messy {:.1} µm, {counters:?}, refused {refused}",
                cfg.kind(),
                clean * 1e6,
                messy * 1e6
            );
            assert_eq!(refused_clean, 0);
            assert!(
                messy < 2.0 * clean,
                "{:?}: messy {messy} vs clean {clean}",
                cfg.kind()
            );
            assert!(counters.late_accepted > 0, "late frames were exercised");
            assert!(
                counters.stale_readings > 0,
                "the frozen tracker was detected"
            );
        }
    }

    fn ekf_at_start(s: &Stream) -> (EstimatorConfig, InitialState) {
        let init = InitialState {
            x: 3.645e-3,
            y: 1.645e-3,
            phi: s.phi0,
            ..InitialState::default()
        };
        (EstimatorConfig::Ekf(EkfConfig::default()), init)
    }

    #[test]
    fn frames_older_than_the_window_are_refused_and_change_nothing() {
        let s = stream(12, false);
        let (cfg, init) = ekf_at_start(&s);
        let mut est = RobustEstimator::new(&s.params, &cfg, &init, rewind_15()).unwrap();
        for (t, u, z) in &s.frames[..100] {
            est.step(*t, *u, z).unwrap();
        }
        let before = est.latest();
        let (t, u, z) = s.frames[50];
        assert!(matches!(
            est.step(t, u, &z),
            Err(RobustError::TooLate { .. })
        ));
        assert_eq!(est.latest(), before);
        assert_eq!(est.counters().too_late, 1);
    }

    #[test]
    fn a_diverged_filter_is_reset_from_recent_measurements() {
        let s = stream(13, false);
        let (cfg, init) = ekf_at_start(&s);
        let robust = RobustConfig {
            diverged_nis: 4.0,
            ..RobustConfig::default()
        };
        let mut est = RobustEstimator::new(&s.params, &cfg, &init, robust).unwrap();
        let mut resets = 0;
        for (k, (t, u, z)) in s.frames.iter().take(600).enumerate() {
            // A systematic 3.5σ bias on both axes for 2 s: inside the 4σ gate, so it is fused
            // and drives the windowed NIS far above its bound.
            let mut z = *z;
            if (200..260).contains(&k) {
                z.x = z.x.map(|x| x + 3.5 * 5e-5);
                z.y = z.y.map(|y| y + 3.5 * 5e-5);
            }
            let tr = est.step(*t, *u, &z).unwrap();
            if tr.reset.is_some() {
                assert_eq!(tr.health, Health::Diverged);
                resets += 1;
            }
            assert!(tr.estimate.state.iter().all(|v| v.is_finite()));
        }
        assert!(resets >= 1, "no reset happened");
        assert_eq!(est.counters().resets, resets);
    }

    /// A late frame's own step feeds the NIS window and the fix history (not the newest
    /// frame a second time), and it does not move the last acceptance back in time.
    #[test]
    fn a_late_frame_scores_its_own_innovation() {
        let s = stream(3, false);
        let (cfg, init) = ekf_at_start(&s);
        let rc = RobustConfig {
            rewind_frames: 10,
            ..RobustConfig::default()
        };
        let mut in_order = RobustEstimator::new(&s.params, &cfg, &init, rc).unwrap();
        let mut late = RobustEstimator::new(&s.params, &cfg, &init, rc).unwrap();
        let f = &s.frames;
        let mut own = None;
        for (k, (t, u, z)) in f.iter().enumerate().take(40) {
            let tr = in_order.step(*t, *u, z).unwrap();
            if k == 38 {
                own = Some(tr.estimate);
            }
        }
        for (t, u, z) in f.iter().take(38).chain(std::iter::once(&f[39])) {
            late.step(*t, *u, z).unwrap();
        }
        let newest = late.latest();
        let (t, u, z) = &f[38];
        let tr = late.step(*t, *u, z).unwrap();
        assert!(tr.revised);
        let own = own.unwrap();
        assert_eq!(late.nis.back().unwrap().0.to_bits(), own.nis.to_bits());
        assert_ne!(own.nis.to_bits(), newest.nis.to_bits());
        assert_eq!(
            late.last_accept,
            Some(f[39].0),
            "not moved back to the late frame"
        );
        assert_eq!(late.history.back().unwrap().0, own.t);
        assert_eq!(late.latest().state, in_order.latest().state);
    }
}
