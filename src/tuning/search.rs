//! Search machinery shared by the optimiser phases: the parameter space, the evaluation
//! context (cancellation, wall-time deadline, progress) and a deterministic parallel map.

use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::config::{Candidate, Parametrization};
use super::objective::{EvalError, Objective, Score};
use super::report::{Phase, Progress, Termination};
use super::simplex::{self, DIM, THETA_BOX};
use crate::estimate::SdcConfig;

/// Bounds of the extra coordinates: α ∈ [0, 50] 1/s and ln(noise scale) ∈ [−7, 7].
pub(super) const ALPHA_MAX: f64 = 50.0;
pub(super) const LN_SCALE_BOX: f64 = 7.0;

/// The coordinates searched: 4 simplex coordinates, then α and ln(noise scale) if fitted.
#[derive(Debug, Clone, Copy)]
pub(super) struct Space {
    pub param: Parametrization,
    pub fit_alpha: bool,
    pub fit_noise_scale: bool,
    pub base_alpha: f64,
}

impl Space {
    pub fn dim(&self) -> usize {
        DIM + usize::from(self.fit_alpha) + usize::from(self.fit_noise_scale)
    }

    pub fn decode(&self, p: &[f64]) -> Candidate {
        let c: [f64; DIM] = std::array::from_fn(|i| p[i]);
        let w = match self.param {
            Parametrization::LogRatio => simplex::softmax(&c),
            Parametrization::Projection => simplex::from_coordinates(&c),
        };
        let mut k = DIM;
        let mut next = |on: bool| {
            on.then(|| {
                k += 1;
                p[k - 1]
            })
        };
        let alpha = next(self.fit_alpha).map_or(self.base_alpha, |a| {
            if a.is_finite() {
                a.clamp(0.0, ALPHA_MAX)
            } else {
                0.0
            }
        });
        let ln_s = next(self.fit_noise_scale).map_or(0.0, |s| {
            if s.is_finite() {
                s.clamp(-LN_SCALE_BOX, LN_SCALE_BOX)
            } else {
                0.0
            }
        });
        Candidate {
            rho: simplex::rho(w),
            alpha,
            noise_scale: ln_s.exp(),
        }
    }

    /// Coordinates of a candidate (weights floored at 1e-3 for the log-ratio map so that
    /// faces of the simplex start inside the box, where the surface is not flat).
    pub fn encode(&self, c: &Candidate) -> Vec<f64> {
        let w = c.rho.weights();
        let mut p: Vec<f64> = match self.param {
            Parametrization::LogRatio => simplex::log_ratio(&w, 1e-3).to_vec(),
            Parametrization::Projection => simplex::to_coordinates(&w).to_vec(),
        };
        if self.fit_alpha {
            p.push(c.alpha);
        }
        if self.fit_noise_scale {
            p.push(c.noise_scale.ln());
        }
        p
    }

    /// Upper bound of coordinate i (for keeping the initial simplex inside the box).
    pub fn upper(&self, i: usize) -> f64 {
        match (i, self.param) {
            (0..DIM, Parametrization::LogRatio) => THETA_BOX,
            (0..DIM, Parametrization::Projection) => 1.0,
            (DIM, _) if self.fit_alpha => ALPHA_MAX,
            _ => LN_SCALE_BOX,
        }
    }
}

/// Why a task stopped before converging.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub(super) enum Stop {
    Budget,
    WallTime,
    Cancelled,
}

impl From<Stop> for Termination {
    fn from(s: Stop) -> Self {
        match s {
            Stop::Budget => Termination::MaxEvaluations,
            Stop::WallTime => Termination::WallTime,
            Stop::Cancelled => Termination::Cancelled,
        }
    }
}

type ProgressFn<'a> = dyn FnMut(&Progress) + Send + 'a;

struct Shared<'a> {
    best: Option<(f64, Candidate)>,
    phase: Phase,
    progress: &'a mut ProgressFn<'a>,
}

/// What every evaluation needs; shared by reference between worker threads.
pub(super) struct Ctx<'a> {
    pub obj: &'a Objective,
    pub base: SdcConfig,
    pub space: Space,
    pub cancel: &'a AtomicBool,
    pub deadline: Instant,
    pub started: Instant,
    /// Hit when the deadline or the cancel flag stopped some task.
    pub stopped: Mutex<Option<Stop>>,
    shared: Mutex<Shared<'a>>,
}

impl<'a> Ctx<'a> {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        obj: &'a Objective,
        space: Space,
        cancel: &'a AtomicBool,
        deadline: Instant,
        started: Instant,
        progress: &'a mut ProgressFn<'a>,
    ) -> Self {
        Ctx {
            obj,
            base: *obj.base_sdc(),
            space,
            cancel,
            deadline,
            started,
            stopped: Mutex::new(None),
            shared: Mutex::new(Shared {
                best: None,
                phase: Phase::Baselines,
                progress,
            }),
        }
    }

    pub fn set_phase(&self, phase: Phase) {
        let mut s = self.shared.lock().unwrap_or_else(|e| e.into_inner());
        s.phase = phase;
        if phase == Phase::Done {
            self.report(&mut s);
        }
    }

    /// Offers a point evaluated outside [`Ctx::eval`] (the start) as the best so far.
    pub fn seed_best(&self, cost: f64, c: &Candidate) {
        let mut s = self.shared.lock().unwrap_or_else(|e| e.into_inner());
        if s.best.is_none_or(|(b, _)| cost < b) {
            s.best = Some((cost, *c));
        }
        self.report(&mut s);
    }

    fn report(&self, s: &mut Shared<'a>) {
        if let Some((cost, c)) = s.best {
            let p = Progress {
                evaluations: self.obj.evaluations(),
                best_cost: cost,
                best_rho: c.rho,
                phase: s.phase,
                elapsed: self.started.elapsed().as_secs_f64(),
            };
            (s.progress)(&p);
        }
    }

    fn stop(&self, s: Stop) -> Stop {
        let mut g = self.stopped.lock().unwrap_or_else(|e| e.into_inner());
        if g.is_none() || s == Stop::Cancelled {
            *g = Some(s);
        }
        s
    }

    /// Evaluates a candidate unless a global stop applies. Invalid candidates score +∞.
    pub fn eval(&self, c: &Candidate, track_best: bool) -> Result<Score, Stop> {
        if self.cancel.load(Ordering::Relaxed) {
            return Err(self.stop(Stop::Cancelled));
        }
        if Instant::now() >= self.deadline {
            return Err(self.stop(Stop::WallTime));
        }
        let score = match self.obj.evaluate(&c.config(&self.base), Some(self.cancel)) {
            Ok(s) => s,
            Err(EvalError::Cancelled) => return Err(self.stop(Stop::Cancelled)),
            Err(EvalError::Estimator(_)) => Score {
                cost: f64::INFINITY,
                position_rms: f64::INFINITY,
                heading_rms: f64::INFINITY,
                frames: 0,
                refused: 0,
            },
        };
        let mut s = self.shared.lock().unwrap_or_else(|e| e.into_inner());
        if track_best && s.best.is_none_or(|(b, _)| score.cost < b) {
            s.best = Some((score.cost, *c));
        }
        self.report(&mut s);
        Ok(score)
    }
}

/// Maps `f` over `items` on up to `threads` scoped threads (dynamic scheduling); results
/// come back in item order, so the outcome does not depend on the schedule.
pub(super) fn par_map<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    f: impl Fn(&T) -> R + Sync,
) -> Vec<R> {
    let t = threads.clamp(1, items.len().max(1));
    if t == 1 {
        return items.iter().map(f).collect();
    }
    let next = AtomicUsize::new(0);
    let mut out: Vec<(usize, R)> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..t)
            .map(|_| {
                s.spawn(|| {
                    let mut mine = Vec::new();
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(item) = items.get(i) else { break };
                        mine.push((i, f(item)));
                    }
                    mine
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|w| w.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    });
    out.sort_by_key(|(i, _)| *i);
    out.into_iter().map(|(_, r)| r).collect()
}
