//! One Nelder–Mead run through argmin (`Vec<f64>` backend) with a per-run evaluation budget.
//!
//! argmin's `NelderMead::init` unwraps the cost of the initial simplex, so a stop request
//! (cancel, deadline, budget) during the first n + 1 evaluations returns +∞ instead of an
//! error; afterwards it returns an error, which ends the executor. The best point of a run
//! is tracked here, not taken from argmin's state, so a stopped run still reports it.

use std::cell::{Cell, RefCell};

use argmin::core::{CostFunction, Executor, State, TerminationReason};
use argmin::solver::neldermead::NelderMead;

use super::config::Candidate;
use super::objective::Score;
use super::report::Termination;
use super::search::{Ctx, Stop};

/// Outcome of one Nelder–Mead run.
#[derive(Debug, Clone, Copy)]
pub(super) struct NmOutcome {
    pub best: Option<(Score, Candidate)>,
    pub evaluations: usize,
    pub termination: Termination,
}

struct Tracker {
    calls: Cell<usize>,
    used: Cell<usize>,
    stop: Cell<Option<Stop>>,
    best: RefCell<Option<(Score, Candidate)>>,
}

struct NmCost<'t, 'c, 'a> {
    ctx: &'c Ctx<'a>,
    t: &'t Tracker,
    budget: usize,
    dim: usize,
}

impl CostFunction for NmCost<'_, '_, '_> {
    type Param = Vec<f64>;
    type Output = f64;

    fn cost(&self, p: &Vec<f64>) -> Result<f64, argmin::core::Error> {
        let t = self.t;
        let in_init = t.calls.get() <= self.dim;
        t.calls.set(t.calls.get() + 1);
        let stopped = || {
            if in_init {
                Ok(f64::INFINITY)
            } else {
                Err(argmin::core::Error::msg("stopped"))
            }
        };
        if t.stop.get().is_some() {
            return stopped();
        }
        if t.used.get() >= self.budget {
            t.stop.set(Some(Stop::Budget));
            return stopped();
        }
        let c = self.ctx.space.decode(p);
        match self.ctx.eval(&c, true) {
            Ok(s) => {
                t.used.set(t.used.get() + 1);
                let mut b = t.best.borrow_mut();
                if b.is_none_or(|(bs, _)| s.cost < bs.cost) {
                    *b = Some((s, c));
                }
                Ok(s.cost)
            }
            Err(stop) => {
                t.stop.set(Some(stop));
                stopped()
            }
        }
    }
}

/// One Nelder–Mead run from `x0` with an explicit initial step per coordinate (the vertex
/// x0 + step·e_i, or x0 − step·e_i where that would leave the box).
pub(super) fn nelder_mead(
    ctx: &Ctx,
    x0: &[f64],
    steps: &[f64],
    budget: usize,
    tolerance: f64,
) -> Result<NmOutcome, String> {
    let dim = x0.len();
    let mut simplex = vec![x0.to_vec()];
    for i in 0..dim {
        let mut v = x0.to_vec();
        let up = v[i] + steps[i] <= ctx.space.upper(i);
        v[i] += if up { steps[i] } else { -steps[i] };
        simplex.push(v);
    }
    let t = Tracker {
        calls: Cell::new(0),
        used: Cell::new(0),
        stop: Cell::new(None),
        best: RefCell::new(None),
    };
    let cost = NmCost {
        ctx,
        t: &t,
        budget,
        dim,
    };
    let solver = NelderMead::new(simplex)
        .with_sd_tolerance(tolerance)
        .map_err(|e| e.to_string())?;
    let run = Executor::new(cost, solver)
        .configure(|s| s.max_iters(budget as u64))
        .ctrlc(false)
        .timer(false)
        .run();
    let termination = match (run, t.stop.get()) {
        (_, Some(stop)) => stop.into(),
        (Ok(r), None) => match r.state.get_termination_reason() {
            Some(TerminationReason::SolverConverged) => Termination::Converged,
            _ => Termination::MaxEvaluations,
        },
        (Err(e), None) => return Err(format!("Nelder–Mead: {e}")),
    };
    Ok(NmOutcome {
        best: *t.best.borrow(),
        evaluations: t.used.get(),
        termination,
    })
}
