//! The ρ optimiser (model.md §5, §8.5): baselines, an optional coarse simplex grid,
//! Nelder–Mead restarts with an explicit initial step (default 1.0 in θ, avoiding the
//! degenerate simplex around θ = 0) from the start ρ, from the best grid points and
//! optionally near each vertex (θ = 3e_i, θ = −3·1), a finer polish of the best distinct
//! results, and a snap of tiny weights to exact zeros.
//!
//! Every evaluation is deterministic and every restart has its own evaluation budget,
//! fixed before the phase starts, so the result does not depend on the number of threads
//! or their schedule. Only the wall-time limit and cancellation (both reported in
//! [`Termination`](super::Termination)) make a result depend on timing.

use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use super::TuningError;
use super::config::{Candidate, OptimizerConfig, Parametrization};
use super::nm::{NmOutcome, nelder_mead};
use super::objective::{Objective, Score};
use super::report::{GridSummary, OptimizeResult, Phase, Progress, RunSummary};
use super::search::{Ctx, Space, Stop, par_map};
use super::simplex::{self, DIM};

fn better(a: &Option<(Score, Candidate)>, b: &Option<(Score, Candidate)>) -> bool {
    match (a, b) {
        (Some(a), Some(b)) => a.0.cost < b.0.cost,
        (Some(_), None) => true,
        _ => false,
    }
}

/// Runs the optimiser on `obj`. Blocking; call it from a worker thread. `cancel` is polled
/// between evaluations and every 100 frames inside one; `progress` is called after every
/// evaluation (from the worker threads, serialised by a mutex that the workers wait on,
/// so keep it cheap: e.g. a `tokio::sync::watch` send) and once at the end.
pub fn optimize(
    obj: &Objective,
    cfg: &OptimizerConfig,
    cancel: &AtomicBool,
    mut progress: impl FnMut(&Progress) + Send,
) -> Result<OptimizeResult, TuningError> {
    cfg.validate()?;
    let started = Instant::now();
    let evals0 = obj.evaluations();
    let deadline = started + Duration::from_secs_f64(cfg.max_wall_time);
    let space = Space {
        param: cfg.parametrization,
        fit_alpha: cfg.fit_alpha,
        fit_noise_scale: cfg.fit_noise_scale,
        base_alpha: obj.base_sdc().alpha,
    };
    let ctx = Ctx::new(obj, space, cancel, deadline, started, &mut progress);
    let start = Candidate {
        rho: cfg.start,
        alpha: obj.base_sdc().alpha,
        noise_scale: 1.0,
    };
    let baselines = super::job::baselines(&ctx, &start, cfg.threads)?;
    let mut best = Some((baselines.start, start));
    let mut search_evals = 0usize;

    // Grid: at most half the budget.
    ctx.set_phase(Phase::Grid);
    let mut divisions = cfg.grid_divisions;
    while divisions > 0 && simplex::grid(divisions).len() > cfg.max_evaluations / 2 {
        divisions -= 1;
    }
    let mut grid = None;
    let mut grid_top: Vec<(Score, Candidate)> = Vec::new();
    if divisions > 0 {
        let pts: Vec<Candidate> = simplex::grid(divisions)
            .into_iter()
            .map(|w| Candidate {
                rho: simplex::rho(w),
                ..start
            })
            .collect();
        let scores = par_map(&pts, cfg.threads, |c| ctx.eval(c, true).ok());
        grid_top = scores
            .iter()
            .zip(&pts)
            .filter_map(|(s, c)| s.map(|s| (s, *c)))
            .collect();
        search_evals += grid_top.len();
        // Stable sort: equal costs keep grid order, so the first is the grid's best.
        grid_top.sort_by(|a, b| a.0.cost.total_cmp(&b.0.cost));
        if let Some(&(s, c)) = grid_top.first() {
            grid = Some(GridSummary {
                divisions,
                points: grid_top.len(),
                best: c,
                cost: s.cost,
            });
            if s.cost < best.map_or(f64::INFINITY, |b| b.0.cost) {
                best = Some((s, c));
            }
        }
        grid_top.truncate(cfg.grid_restarts);
    }

    // Restarts.
    ctx.set_phase(Phase::Restarts);
    let mut starts = vec![space.encode(&start)];
    for (_, c) in &grid_top {
        let p = space.encode(c);
        if !starts.contains(&p) {
            starts.push(p);
        }
    }
    if cfg.vertex_restarts {
        for v in 0..5 {
            let mut w = [0.05; 5];
            w[v] = 0.8;
            let mut p = space.encode(&Candidate {
                rho: simplex::rho(w),
                ..start
            });
            if cfg.parametrization == Parametrization::LogRatio {
                // θ = 3e_i (vertex i < 5) and θ = −3·1 (vertex 5), model.md §5.
                for (i, x) in p.iter_mut().take(DIM).enumerate() {
                    *x = if v == 4 {
                        -3.0
                    } else if i == v {
                        3.0
                    } else {
                        0.0
                    };
                }
            }
            starts.push(p);
        }
    }
    starts.dedup();
    // Budget: restarts share what the grid and the polish reserve leave; the last starts
    // are dropped if a run would get fewer than 4(n+1) evaluations, all of them below
    // 2(n+1).
    let dim = space.dim();
    let left = cfg.max_evaluations.saturating_sub(search_evals + 1);
    let polish_reserve = match cfg.polish {
        0 => 0,
        k => (left / 5).max(2 * (dim + 1) * k).min(left / 2),
    };
    let remaining = left - polish_reserve;
    let min_run = 4 * (dim + 1);
    while starts.len() > 1 && remaining / starts.len() < min_run {
        starts.pop();
    }
    let per_run = remaining / starts.len().max(1);
    if per_run < 2 * (dim + 1) {
        // Too small to move a simplex: leave the whole budget to the polish.
        starts.clear();
    }
    let steps = |scale: f64| -> Vec<f64> {
        (0..dim)
            .map(|i| {
                if i < DIM {
                    cfg.initial_step * scale
                } else {
                    scale
                }
            })
            .collect()
    };
    let restart_steps = steps(1.0);
    let outcomes = par_map(&starts, cfg.threads, |x0| {
        nelder_mead(&ctx, x0, &restart_steps, per_run, cfg.tolerance)
    });
    let mut runs = Vec::new();
    let mut finals: Vec<(Score, Candidate)> = Vec::new();
    for (o, x0) in outcomes.into_iter().zip(&starts) {
        let o = o.map_err(TuningError::Internal)?;
        search_evals += o.evaluations;
        runs.push(summary(Phase::Restarts, space.decode(x0), &o, per_run));
        if let Some(b) = o.best {
            finals.push(b);
        }
        if better(&o.best, &best) {
            best = o.best;
        }
    }

    // Polish the best distinct restart results with a finer step.
    ctx.set_phase(Phase::Polish);
    finals.sort_by(|a, b| a.0.cost.total_cmp(&b.0.cost));
    let mut picks: Vec<Candidate> = Vec::new();
    for (_, c) in &finals {
        let far = |p: &Candidate| {
            let (a, b) = (p.rho.weights(), c.rho.weights());
            (0..5).any(|i| (a[i] - b[i]).abs() > 1e-3)
        };
        if picks.len() < cfg.polish && picks.iter().all(far) {
            picks.push(*c);
        }
    }
    if picks.is_empty() && cfg.polish > 0 {
        // No restart ran (tiny budget): polish the best point so far.
        picks.extend(best.map(|b| b.1));
    }
    let left = cfg.max_evaluations.saturating_sub(search_evals + 1);
    let per_polish = left / picks.len().max(1);
    let mut termination = Stop::Budget.into();
    if per_polish > dim + 1 {
        let x0s: Vec<Vec<f64>> = picks.iter().map(|c| space.encode(c)).collect();
        let polish_steps = steps(0.25);
        let outcomes = par_map(&x0s, cfg.threads, |x0| {
            nelder_mead(&ctx, x0, &polish_steps, per_polish, cfg.tolerance)
        });
        for (k, (o, c)) in outcomes.into_iter().zip(&picks).enumerate() {
            let o = o.map_err(TuningError::Internal)?;
            search_evals += o.evaluations;
            runs.push(summary(Phase::Polish, *c, &o, per_polish));
            if k == 0 {
                termination = o.termination;
            }
            if better(&o.best, &best) {
                best = o.best;
            }
        }
    }

    // Snap tiny weights to exact zeros.
    let (mut score, mut cand) = best.unwrap_or((baselines.start, start));
    let w = cand.rho.weights();
    if cfg.snap_threshold > 0.0 && w.iter().any(|&v| v > 0.0 && v < cfg.snap_threshold) {
        let snapped = Candidate {
            rho: simplex::rho(w.map(|v| if v < cfg.snap_threshold { 0.0 } else { v })),
            ..cand
        };
        if let Ok(s) = ctx.eval(&snapped, true) {
            search_evals += 1;
            if s.cost <= score.cost {
                (score, cand) = (s, snapped);
            }
        }
    }
    if let Some(stop) = *ctx.stopped.lock().unwrap_or_else(|e| e.into_inner()) {
        termination = stop.into();
    }
    ctx.set_phase(Phase::Done);
    Ok(OptimizeResult {
        start,
        best: cand,
        score,
        baselines,
        grid,
        runs,
        evaluations: search_evals,
        total_evaluations: obj.evaluations() - evals0,
        wall_time: started.elapsed().as_secs_f64(),
        termination,
    })
}

fn summary(phase: Phase, start: Candidate, o: &NmOutcome, budget: usize) -> RunSummary {
    RunSummary {
        phase,
        start,
        best: o.best.map(|b| b.1),
        cost: o.best.map_or(f64::INFINITY, |b| b.0.cost),
        evaluations: o.evaluations,
        budget,
        termination: o.termination,
    }
}
