//! Moving-horizon refinement of a calibrated filter: every `every` frames, an iterated
//! extended Kalman smoother (IEKS) over the last `window` frames, started from the filter's
//! own posterior just before the window (a Kalman arrival cost, Rao & Rawlings 2001), and
//! the filter's posterior replaced by the smoother's at the window's end.
//!
//! Why: a recursive filter linearises once, at its current mean. Where the swimmer creeps
//! through the friction band its velocity, and so the friction's slope and the heading's
//! information, is uncertain, and a linearisation error there is never revisited. The IEKS
//! is Gauss–Newton on the MAP of the whole window's trajectory, process noise included
//! (Bell 1994): it relinearises the same model along the smoothed trajectory until that
//! trajectory stops moving. A Gauss–Newton MAP of the plant attains the Cramér–Rao bound on
//! the runs where the filters fall short (docs/science.md, "How many of these runs can any
//! estimator get right?").
//!
//! Only the position readings the filter accepted enter the window (gated ones stay out);
//! the process noise is the filter's at its current adaptive scale. The arrival beliefs are
//! the posteriors after each refinement: each summarises only frames before its time, so no
//! frame is counted twice.

use std::cell::RefCell;
use std::collections::VecDeque;

use super::calibration::{
    AugCov, AugState, Included, LogGains, MAX_LOG_GAIN, N_AUG, N_CAL, RefinementConfig,
};
use super::filter::{Belief, Filter, Transition};
use super::{AppliedInput, Channel, ChannelOutcome, Estimate, Measurement};
use crate::model::{GeneralizedForce, State};
use crate::units;

/// One frame of a window as the filter fused it (internal units).
#[derive(Debug, Clone, Copy)]
pub struct WindowFrame {
    /// Time, s.
    pub t: f64,
    /// Interval since the previous frame (0: a second reading at the same time).
    pub dt: f64,
    /// Generalised force applied over the interval.
    pub u: GeneralizedForce,
    /// Accepted x and y readings.
    pub z: [Option<f64>; 2],
    /// Their variances.
    pub r: [f64; 2],
    /// Linearisation point: the filter's posterior mean at this frame, then the smoothed mean.
    pub nominal: AugState,
}

/// The smoother's per-frame working set, reused across refinements on a thread (about 1.4 MB
/// for a window of 600 frames).
#[derive(Default)]
struct Scratch {
    /// Posterior (m_k, P_k) of the forward pass.
    post: Vec<(AugState, AugCov)>,
    /// Prior (m⁻_k, P⁻_k) and the transition into frame k (`None`: same time).
    prior: Vec<(AugState, AugCov, Option<Transition>)>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// Grows this thread's smoother working set to `frames` frames at once (a filter's
/// construction calls it for its window; a thread that steps filters built elsewhere grows it
/// at its first refinement), so that refinements on this thread allocate no more.
pub fn reserve_scratch(frames: usize) {
    SCRATCH.with(|s| {
        let mut s = s.borrow_mut();
        let Scratch { post, prior } = &mut *s;
        if post.capacity() < frames {
            post.reserve(frames - post.len());
        }
        if prior.capacity() < frames {
            prior.reserve(frames - prior.len());
        }
    });
}

fn aug(q: &State, theta: &LogGains) -> AugState {
    let mut m = AugState::zeros();
    m.fixed_rows_mut::<6>(0).copy_from(q);
    m.fixed_rows_mut::<N_CAL>(6).copy_from(theta);
    m
}

/// The IEKS over `frames` from the arrival belief `start` (see the module docs): each
/// iteration runs the Kalman filter of the model linearised along the frames' `nominal`
/// trajectory, then the Rauch–Tung–Striebel pass
/// `x^s_k = m_k + P_k Φ_aᵀ (P⁻_{k+1})⁻¹ (x^s_{k+1} − m⁻_{k+1})`, whose means become the next
/// `nominal`. Returns the last forward pass's posterior at the window's end: the filter's own,
/// linearised where the data say the swimmer was. `None` when a pass is not finite or a
/// covariance not positive definite (the frames' points may have moved: any is a valid one).
pub fn smooth(
    filter: &Filter,
    start: &Belief,
    frames: &mut [WindowFrame],
    iterations: u32,
) -> Option<Belief> {
    if frames.is_empty() {
        return None;
    }
    reserve_scratch(frames.len());
    SCRATCH.with(|s| {
        let mut s = s.borrow_mut();
        let Scratch { post, prior } = &mut *s;
        smooth_with(filter, start, frames, iterations, post, prior)
    })
}

fn smooth_with(
    filter: &Filter,
    start: &Belief,
    frames: &mut [WindowFrame],
    iterations: u32,
    post: &mut Vec<(AugState, AugCov)>,
    prior: &mut Vec<(AugState, AugCov, Option<Transition>)>,
) -> Option<Belief> {
    let active = *filter.active_gains();
    let mask = Included::new(&active).mask();
    let start_mean = aug(&start.q, &start.theta);
    let mut result = None;
    for _ in 0..iterations.max(1) {
        post.clear();
        prior.clear();
        let (mut m, mut p) = (start_mean, start.p);
        let mut lin = start_mean;
        for f in frames.iter() {
            let mut transition = None;
            if f.dt > 0.0 {
                let q: State = lin.fixed_rows::<6>(0).into_owned();
                let theta: LogGains = lin.fixed_rows::<N_CAL>(6).into_owned();
                let noise = filter.process_noise_at(&theta, f.u);
                let pred = filter.predict_from(&q, &theta, f.u, f.dt, Some(&noise));
                // The linearised model about `lin`: m⁻ = f(lin) + Φ_a (m − lin).
                let d = m - lin;
                let dq =
                    pred.phi.phi * d.fixed_rows::<6>(0) + pred.phi.gamma * d.fixed_rows::<N_CAL>(6);
                m.fixed_rows_mut::<6>(0).copy_from(&(pred.q + dq));
                p = pred.phi.propagate(&p, &active) + pred.qd;
                transition = Some(pred.phi);
            }
            prior.push((m, p, transition));
            for (axis, j) in [(0, 0), (1, 2)] {
                let Some(y) = f.z[axis] else { continue };
                let s = p[(j, j)] + f.r[axis];
                let pj = p.column(j).into_owned();
                let kg = pj / s;
                m += kg * (y - m[j]);
                p -= kg * pj.transpose();
                p = (p + p.transpose()) * 0.5;
            }
            for i in 6..N_AUG {
                m[i] = m[i].clamp(-MAX_LOG_GAIN, MAX_LOG_GAIN);
            }
            post.push((m, p));
            lin = f.nominal;
        }
        if m.iter().chain(p.iter()).any(|v| !v.is_finite())
            || !crate::linalg::checks::is_positive_definite_on(&p, &mask)
        {
            return None;
        }
        result = Some(Belief {
            q: m.fixed_rows::<6>(0).into_owned(),
            theta: m.fixed_rows::<N_CAL>(6).into_owned(),
            p,
        });
        // Backwards: the smoothed means, the next iteration's linearisation points.
        let n = frames.len();
        let mut xs = m;
        frames[n - 1].nominal = xs;
        for k in (0..n - 1).rev() {
            let (mk, pk) = &post[k];
            let (mp, pp, transition) = &prior[k + 1];
            xs = match transition {
                Some(t) => {
                    let mut phi_a = AugCov::identity();
                    phi_a.fixed_view_mut::<6, 6>(0, 0).copy_from(&t.phi);
                    phi_a.fixed_view_mut::<6, N_CAL>(0, 6).copy_from(&t.gamma);
                    let mut pp = *pp;
                    let mut cross = pk * phi_a.transpose();
                    // Gains not calibrated: decoupled placeholders that never move.
                    for (i, on) in mask.iter().enumerate() {
                        if !on {
                            pp.row_mut(i).fill(0.0);
                            pp.column_mut(i).fill(0.0);
                            pp[(i, i)] = 1.0;
                            cross.row_mut(i).fill(0.0);
                            cross.column_mut(i).fill(0.0);
                        }
                    }
                    let g = pp.cholesky()?.solve(&cross.transpose()).transpose();
                    mk + g * (xs - mp)
                }
                // A second reading at the same time: the same state.
                None => xs + (mk - mp),
            };
            if xs.iter().any(|v| !v.is_finite()) {
                return None;
            }
            frames[k].nominal = xs;
        }
    }
    result
}

/// The window of one filter and its arrival beliefs (the posteriors after each refinement).
/// Capacity is reserved once, at creation: recording a frame does not allocate.
///
/// Readings at one time (the two transducers' axes sent apart) are one frame, and a
/// refinement runs only when a new time starts, before its prediction: so splitting a frame
/// into its axes changes nothing here either.
#[derive(Debug, Default)]
pub struct MovingHorizon {
    cfg: RefinementConfig,
    frames: VecDeque<WindowFrame>,
    /// (time, posterior) after each refinement within the window, oldest first: every frame
    /// after the oldest is in `frames`.
    arrivals: VecDeque<(f64, Belief)>,
    /// Frames since the last refinement.
    since: u32,
    /// Of those, frames whose reply found the heading observable.
    observable: u32,
    /// Refinements that replaced the posterior.
    refinements: u64,
}

/// A copy keeps the reserved capacity (a derived clone would shrink it to the length, and the
/// copy would then allocate as its window grows).
impl Clone for MovingHorizon {
    fn clone(&self) -> Self {
        let mut frames = VecDeque::with_capacity(self.frames.capacity());
        frames.extend(self.frames.iter().copied());
        let mut arrivals = VecDeque::with_capacity(self.arrivals.capacity());
        arrivals.extend(self.arrivals.iter().copied());
        MovingHorizon {
            cfg: self.cfg,
            frames,
            arrivals,
            since: self.since,
            observable: self.observable,
            refinements: self.refinements,
        }
    }
}

impl MovingHorizon {
    /// Most arrivals kept: one per refinement within the window, and the one before it.
    fn max_arrivals(&self) -> usize {
        self.cfg.window as usize / self.cfg.period().max(1) as usize + 2
    }

    /// An empty window (no capacity when `cfg` is off).
    pub fn new(cfg: RefinementConfig) -> Self {
        let (frames, arrivals) = if cfg.enabled {
            let w = cfg.window as usize;
            (w + 1, w / cfg.period().max(1) as usize + 2)
        } else {
            (0, 0)
        };
        MovingHorizon {
            cfg,
            frames: VecDeque::with_capacity(frames),
            arrivals: VecDeque::with_capacity(arrivals),
            since: 0,
            observable: 0,
            refinements: 0,
        }
    }

    /// Refinements that replaced the posterior so far.
    pub fn refinements(&self) -> u64 {
        self.refinements
    }

    /// Forgets the window: the next frame starts a new one from the posterior then.
    pub fn clear(&mut self) {
        self.frames.clear();
        self.arrivals.clear();
        self.since = 0;
        self.observable = 0;
    }

    /// True when the next new time should first refine the posterior: `every` frames since the
    /// last refinement, some of them with the heading observable. (A swimmer at rest adds no
    /// information, and a relinearisation then must not shrink σ_φ while the reply says the
    /// heading is unobservable.)
    pub fn due(&self) -> bool {
        self.since >= self.cfg.period()
            && self.observable > 0
            && !self.frames.is_empty()
            && !self.arrivals.is_empty()
    }

    /// The smoothed posterior at the last recorded time (what `filter` holds now), or `None`
    /// if the smoother failed. The frames' linearisation points move; nothing else does.
    pub fn refine(&mut self, filter: &Filter) -> Option<Belief> {
        // The oldest arrival whose window fits, and the frames after it.
        let window = self.cfg.window as usize;
        while self.arrivals.len() > 1 {
            let t0 = self.arrivals[0].0;
            if self.frames.iter().filter(|f| f.t > t0).count() <= window {
                break;
            }
            self.arrivals.pop_front();
        }
        let (t0, start) = self.arrivals[0];
        while self.frames.front().is_some_and(|f| f.t <= t0) {
            self.frames.pop_front();
        }
        let refined = smooth(
            filter,
            &start,
            self.frames.make_contiguous(),
            self.cfg.iterations,
        );
        if refined.is_some() {
            self.refinements += 1;
        }
        refined
    }

    /// Records the reading `filter` has just committed at `t` (`dt` since the previous one,
    /// `u` applied over it, `z` as fused, `est` the reply). `arrival` is the posterior at the
    /// previous time when this step started with a refinement (refined, or as it was if the
    /// smoother failed): the start of a later window.
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &mut self,
        filter: &Filter,
        t: f64,
        dt: f64,
        u: AppliedInput,
        z: &Measurement,
        est: &Estimate,
        arrival: Option<Belief>,
    ) {
        if let (Some(b), Some(last)) = (arrival, self.frames.back()) {
            if self.arrivals.len() >= self.max_arrivals() {
                self.arrivals.pop_front();
            }
            self.arrivals.push_back((last.t, b));
            self.since = 0;
            self.observable = 0;
        }
        let b = filter.belief();
        let nominal = aug(&b.q, &b.theta);
        // A re-acquired axis: the filter judged its own prior wrong there, and so is any window
        // through it. Start again from the posterior now.
        if est.channels.contains(&ChannelOutcome::Reacquired) {
            self.clear();
        }
        let accepted = |k: usize| {
            matches!(
                est.channels[k],
                ChannelOutcome::Accepted | ChannelOutcome::Reacquired
            )
        };
        let l = units::LENGTH;
        let readings = [
            z.x.filter(|_| accepted(0)).map(|v| v * l),
            z.y.filter(|_| accepted(1)).map(|v| v * l),
        ];
        match (self.frames.back_mut(), self.arrivals.back_mut()) {
            (_, None) => self.arrivals.push_back((t, *b)),
            // Another reading of the last time: part of its frame (or of its arrival).
            (Some(f), _) if dt == 0.0 && f.t == t => {
                for (slot, r) in f.z.iter_mut().zip(readings) {
                    if r.is_some() {
                        *slot = r;
                    }
                }
                f.nominal = nominal;
            }
            (None, Some(a)) if dt == 0.0 && a.0 == t => a.1 = *b,
            _ => {
                if self.frames.len() > self.cfg.window as usize {
                    let old = self.frames.pop_front().expect("non-empty");
                    // An arrival needs every frame after it.
                    while self.arrivals.front().is_some_and(|a| a.0 < old.t) {
                        self.arrivals.pop_front();
                    }
                    if self.arrivals.is_empty() {
                        self.frames.clear();
                        self.arrivals.push_back((t, *b));
                        return;
                    }
                }
                self.frames.push_back(WindowFrame {
                    t,
                    dt,
                    u: GeneralizedForce::from_si(u.force, u.torque),
                    z: readings,
                    r: [
                        filter.measurement_variance(Channel::X, dt),
                        filter.measurement_variance(Channel::Y, dt),
                    ],
                    nominal,
                });
                self.since += 1;
                self.observable += u32::from(est.heading_observable);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimate::{EkfConfig, Estimator, InitialState};
    use crate::model::SwimmerParams;

    /// A calibrated EKF with the gate and the adaptive noise off, over a simulated run with
    /// mismatched gains; its posterior after every frame, and the frames as the window holds them.
    fn ekf_run(
        refine: bool,
    ) -> (
        crate::estimate::Ekf,
        Vec<Belief>,
        Vec<WindowFrame>,
        Vec<Estimate>,
    ) {
        let params = SwimmerParams::default_preset();
        let mut sim = crate::sim::OpenLoop::circle(params, 3);
        sim.duration = 6.0;
        sim.mismatch.thrust = 0.9;
        sim.mismatch.torque = 1.1;
        let (run, _) = sim.run();
        let mut cfg = EkfConfig::default();
        cfg.filter.gate.enabled = false;
        cfg.filter.adaptive.enabled = false;
        cfg.calibration.refinement.enabled = refine;
        cfg.calibration.refinement.every = 30;
        cfg.calibration.refinement.iterations = 3;
        let init = InitialState {
            x: sim.start[0],
            y: sim.start[1],
            phi: sim.start[2] + 0.3,
            sigma_phi: 0.5,
            ..InitialState::default()
        };
        let mut ekf = crate::estimate::Ekf::new(&params, &cfg, &init).unwrap();
        let (mut beliefs, mut frames, mut estimates) =
            (vec![*ekf.filter().belief()], vec![], vec![]);
        let mut u = AppliedInput::default();
        let mut last_t = None;
        for f in &run.frames {
            let z = Measurement {
                x: f.x,
                y: f.y,
                vx: None,
                vy: None,
            };
            let e = ekf.step(f.t, u, &z).unwrap();
            let b = *ekf.filter().belief();
            let l = units::LENGTH;
            if let Some(t0) = last_t {
                frames.push(WindowFrame {
                    t: f.t,
                    dt: f.t - t0,
                    u: GeneralizedForce::from_si(u.force, u.torque),
                    z: [f.x.map(|v| v * l), f.y.map(|v| v * l)],
                    r: [ekf.filter().measurement_variance(Channel::X, 1.0); 2],
                    nominal: aug(&b.q, &b.theta),
                });
                beliefs.push(b);
            } else {
                beliefs[0] = b;
            }
            estimates.push(e);
            last_t = Some(f.t);
            u = AppliedInput {
                force: f.force,
                torque: f.torque,
            };
        }
        (ekf, beliefs, frames, estimates)
    }

    /// One iteration linearised along the filter's own posteriors is the filter itself: the
    /// smoother's forward pass reproduces the EKF's posterior at the window's end.
    #[test]
    fn one_pass_along_the_filters_means_is_the_filter() {
        let (ekf, beliefs, mut frames, _) = ekf_run(false);
        let start = beliefs[0];
        let end = *ekf.filter().belief();
        let b = smooth(ekf.filter(), &start, &mut frames, 1).expect("smoothed");
        let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-9);
        for i in 0..6 {
            assert!(
                rel(b.q[i], end.q[i]) < 1e-9,
                "q[{i}] {} vs {}",
                b.q[i],
                end.q[i]
            );
        }
        for i in 0..2 {
            assert!((b.theta[i] - end.theta[i]).abs() < 1e-12, "θ[{i}]");
        }
        let scale = end.p.abs().max();
        assert!((b.p - end.p).abs().max() < 1e-8 * scale, "P");
    }

    /// Iterating relinearises: the smoothed trajectory moves towards a fixed point (its heading
    /// updates shrink tenfold in four iterations) and every result is a symmetric positive
    /// definite posterior.
    #[test]
    fn iterations_converge_to_a_positive_definite_posterior() {
        let (ekf, beliefs, frames, _) = ekf_run(false);
        let start = beliefs[0];
        let mut steps = Vec::new();
        let mut prev = frames.clone();
        let mut cur = frames.clone();
        for _ in 0..4 {
            let b = smooth(ekf.filter(), &start, &mut cur, 1).expect("smoothed");
            let mask = Included::new(ekf.filter().active_gains()).mask();
            assert!(crate::linalg::checks::is_positive_definite_on(&b.p, &mask));
            assert_eq!(b.p, b.p.transpose());
            let moved = cur
                .iter()
                .zip(&prev)
                .map(|(a, b)| (a.nominal[4] - b.nominal[4]).abs())
                .fold(0.0, f64::max);
            steps.push(moved);
            prev = cur.clone();
        }
        assert!(steps[3] < 0.1 * steps[0], "heading updates {steps:?}");
    }

    /// In the filter: once 30 frames follow the first, each new time after 30 more starts with
    /// a refinement, and the replies differ from the first refinement on, never before it.
    #[test]
    fn the_filter_refines_every_30_frames() {
        let (ekf, _, frames, estimates) = ekf_run(true);
        assert_eq!(ekf.filter().refinements(), ((frames.len() - 1) / 30) as u64);
        let (off, _, _, est_off) = ekf_run(false);
        assert_eq!(off.filter().refinements(), 0);
        assert_eq!(estimates[30], est_off[30]);
        assert_ne!(estimates[31].state, est_off[31].state);
    }
}
