//! How well can *any* estimator know the final heading of issue 14's Monte Carlo runs? For
//! each run of `microswim::sim::mismatch_monte_carlo` (the test's draws), the Cramér–Rao bound
//! of the heading at 20 s from that run's ultrasound positions: the plant is deterministic
//! given θ = (x₀, y₀, φ₀, k_F, k_τ, k_D, k_f, ẋ₀, ẏ₀, φ̇₀) and the positions carry white noise
//! σ per axis with the run's own drop-outs, so the Fisher information is
//! J = Σ_k Σ_axis ∂p/∂θ ∂p/∂θᵀ / σ² (sensitivities by central differences of the simulator
//! itself) plus the prior information: the draws' (1 / variance of the uniform
//! ±20 % / ±30 %) and the estimators' own on the start velocities (`InitialState::default()`,
//! about 0), and var φ(T) ≥ gᵀ J⁻¹ g with
//! g = ∂φ(T)/∂θ. An efficient estimator's chance of ending within 5° is then
//! erf(5° / (σ √2)); their sum over the runs is the count such an estimator would reach.
//!
//! ```sh
//! cargo run --release --example heading_bound -- [--seed 14] [--runs 300] [--threshold 5]
//!     [--known gains|medium|none]   # which of k_F, k_τ / k_D, k_f the estimator is told
//!                                   # (default none: all four unknown, as in the test)
//!     [--all]                       # print every run, not only those with σ ≥ threshold / 2
//!     [--step-scale K]              # central-difference steps × K (the bound should not move)
//!     [--at-rest]                   # the start velocities known to be 0 (as simulated)
//!     [--map]                       # on the runs printed: the MAP estimate of θ from the
//!                                   # run's noisy positions (Gauss–Newton from the true pose
//!                                   # and nominal gains), and its final heading error: is
//!                                   # the bound attained?
//! ```
//!
//! The bound is local (linearised at the truth) and for unbiased estimators; it says where
//! the information is, not what a particular filter does (compare `mismatch_mc --all`).

use microswim::data::UltrasoundRun;
use microswim::sim::{OpenLoop, PlantMismatch};
use nalgebra::{SMatrix, SVector};

/// θ = (x₀, y₀, φ₀, k_F, k_τ, k_D, k_f, ẋ₀, ẏ₀, φ̇₀), SI.
const N: usize = 10;
type Theta = SVector<f64, N>;
type Info = SMatrix<f64, N, N>;

/// The run's true positions (m) at every frame and its final heading (rad) for `theta`: the
/// simulator's own run from the start state and plant in θ.
fn trajectory(base: &OpenLoop, theta: &Theta) -> (Vec<[f64; 2]>, f64) {
    let mut sim = base.clone();
    sim.start = [theta[0], theta[1], theta[2]];
    sim.start_velocity = [theta[7], theta[8], theta[9]];
    sim.mismatch = PlantMismatch {
        thrust: theta[3],
        torque: theta[4],
        drag: theta[5],
        friction: theta[6],
    };
    let (run, _) = sim.run();
    let truth =
        |f: &microswim::data::UltrasoundFrame| f.truth.expect("simulated frames carry the truth");
    let pos = run
        .frames
        .iter()
        .map(|f| [truth(f).x, truth(f).y])
        .collect();
    (pos, truth(run.frames.last().unwrap()).phi)
}

fn main() {
    let mut seed = 14u64;
    let mut runs = 300usize;
    let mut threshold_deg = 5.0f64;
    let mut known = "none".to_string();
    let mut all = false;
    let mut step_scale = 1.0f64;
    let mut at_rest = false;
    let mut map = false;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--seed" => seed = args.next().and_then(|v| v.parse().ok()).expect("--seed N"),
            "--runs" => runs = args.next().and_then(|v| v.parse().ok()).expect("--runs N"),
            "--threshold" => {
                threshold_deg = args
                    .next()
                    .and_then(|v| v.parse().ok())
                    .expect("--threshold DEG")
            }
            "--known" => known = args.next().expect("--known gains|medium|none"),
            "--all" => all = true,
            "--at-rest" => at_rest = true,
            "--map" => map = true,
            "--step-scale" => {
                step_scale = args
                    .next()
                    .and_then(|v| v.parse().ok())
                    .expect("--step-scale K")
            }
            other => panic!("unknown argument {other}"),
        }
    }
    // Prior information per parameter: none on the start pose (the position's first frame is
    // in the likelihood already; the heading is anywhere), the uniform draws' variance on the
    // gains and scales, and "known" as a prior of σ 1e-6 of a gain.
    let exact = 1e12;
    let (gains_info, medium_info) = match known.as_str() {
        "none" => (1.0 / (0.4f64.powi(2) / 12.0), 1.0 / (0.6f64.powi(2) / 12.0)),
        "medium" => (1.0 / (0.4f64.powi(2) / 12.0), exact),
        "gains" => (exact, 1.0 / (0.6f64.powi(2) / 12.0)),
        other => panic!("--known gains|medium|none, not {other}"),
    };
    // The start velocities: the estimators' own prior (`InitialState::default()`: σ 1 mm/s,
    // 0.5 rad/s about 0), or known to be 0 with `--at-rest` (as the simulator starts).
    let init = microswim::estimate::InitialState::default();
    let (vel_info, omega_info) = if at_rest {
        // σ 1 nm/s and 1e-6 rad/s: the creeping swimmers move at 20–50 µm/s.
        (1e18, 1e12)
    } else {
        (init.sigma_vel.powi(-2), init.sigma_omega.powi(-2))
    };
    let prior = Theta::from([
        0.0,
        0.0,
        0.0,
        gains_info,
        gains_info,
        medium_info,
        medium_info,
        vel_info,
        vel_info,
        omega_info,
    ]);
    // Central-difference steps: 0.1 µm, 1e-4 rad, 1e-4 of a gain, 0.1 µm/s, 1e-4 rad/s.
    let steps =
        Theta::from([1e-7, 1e-7, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-7, 1e-7, 1e-4]) * step_scale;
    let threshold = threshold_deg.to_radians();
    let params = microswim::model::SwimmerParams::default_preset();
    let sims = microswim::sim::mismatch_monte_carlo(&params, seed, runs);
    let mut expected = 0.0;
    let (mut map_runs, mut map_ok, mut map_expected) = (0usize, 0usize, 0.0);
    let mut sigmas = Vec::with_capacity(runs);
    for (i, sim) in sims.iter().enumerate() {
        let (run, _) = sim.run();
        let sigma_pos = sim.ultrasound.sigma;
        let m = sim.mismatch;
        let truth = Theta::from([
            sim.start[0],
            sim.start[1],
            sim.start[2],
            m.thrust,
            m.torque,
            m.drag,
            m.friction,
            0.0,
            0.0,
            0.0,
        ]);
        let phi = run.frames.last().and_then(|f| f.truth).unwrap().phi;
        let (dpos, g) = sensitivities(sim, &truth, &steps);
        let info = information(&run, &dpos, &prior, sigma_pos);
        // Positions (m) and gains differ by 1e4: inverted at unit diagonal.
        let sigma_phi = (g.transpose() * spd_inverse(&info) * g)[(0, 0)]
            .max(0.0)
            .sqrt();
        let p_ok = erf(threshold / (sigma_phi * std::f64::consts::SQRT_2));
        expected += p_ok;
        sigmas.push(sigma_phi);
        let mut map_note = String::new();
        if map && (all || sigma_phi >= threshold / 2.0) {
            let mut nominal = truth;
            for (j, v) in [(3, 1.0), (4, 1.0), (5, 1.0), (6, 1.0)] {
                nominal[j] = v;
            }
            let mut prior_mean = nominal;
            for j in 0..3 {
                prior_mean[j] = 0.0;
            }
            let (_, phi_map) = map_estimate(sim, &run, &nominal, &prior_mean, &prior, &steps);
            let err = microswim::estimate::wrap_angle(phi_map - phi).abs();
            map_runs += 1;
            map_ok += usize::from(err < threshold);
            map_expected += p_ok;
            map_note = format!(" | MAP final error {:5.2}°", err.to_degrees());
        }
        let margin = m.thrust * run.frames[0].force / (m.friction * params.friction[0]) - 1.0;
        if all || sigma_phi >= threshold / 2.0 {
            println!(
                "run {i:3} {} plant kF {:.3} kτ {:.3} kD {:.3} kf {:.3} thrust margin {:+.3} | \
                 bound σφ(20 s) {:6.2}° P(<{threshold_deg}°) {:.3}{map_note}",
                if i % 2 == 1 { "LR    " } else { "circle" },
                m.thrust,
                m.torque,
                m.drag,
                m.friction,
                margin,
                sigma_phi.to_degrees(),
                p_ok
            );
        }
    }
    if map {
        println!(
            "MAP within {threshold_deg}° in {map_ok} of the {map_runs} runs printed, where an \
             efficient estimator would be in {map_expected:.1}"
        );
    }
    sigmas.sort_by(f64::total_cmp);
    let q = |f: f64| sigmas[((sigmas.len() - 1) as f64 * f).round() as usize].to_degrees();
    println!(
        "seed {seed}, {runs} runs, known: {known}{}: an efficient estimator ends within \
         {threshold_deg}° in {expected:.1}/{runs} ({:.1} %); bound σφ(20 s) median {:.2}°, \
         p90 {:.2}°, p97 {:.2}°, max {:.2}°",
        if at_rest { ", start at rest" } else { "" },
        100.0 * expected / runs as f64,
        q(0.5),
        q(0.9),
        q(0.97),
        q(1.0)
    );
}

/// ∂p/∂θ of every frame's position and ∂φ(T)/∂θ at `theta`, by central differences.
fn sensitivities(sim: &OpenLoop, theta: &Theta, steps: &Theta) -> (Vec<[Theta; 2]>, Theta) {
    let mut dpos: Vec<[Theta; 2]> = Vec::new();
    let mut g = Theta::zeros();
    for j in 0..N {
        let mut plus = *theta;
        let mut minus = *theta;
        plus[j] += steps[j];
        minus[j] -= steps[j];
        let (pp, fp) = trajectory(sim, &plus);
        let (pm, fm) = trajectory(sim, &minus);
        dpos.resize(pp.len(), [Theta::zeros(); 2]);
        for (k, d) in dpos.iter_mut().enumerate() {
            for axis in 0..2 {
                d[axis][j] = (pp[k][axis] - pm[k][axis]) / (2.0 * steps[j]);
            }
        }
        g[j] = (fp - fm) / (2.0 * steps[j]);
    }
    (dpos, g)
}

/// The positions' Fisher information over the axes `run` reported, plus `prior` (diagonal).
fn information(run: &UltrasoundRun, dpos: &[[Theta; 2]], prior: &Theta, sigma: f64) -> Info {
    let mut info = Info::from_diagonal(prior);
    for (f, d) in run.frames.iter().zip(dpos) {
        for (axis, present) in [f.x.is_some(), f.y.is_some()].into_iter().enumerate() {
            if present {
                info += d[axis] * d[axis].transpose() / (sigma * sigma);
            }
        }
    }
    info
}

/// (A)⁻¹ for an SPD `a` whose entries span many scales: inverted at unit diagonal.
fn spd_inverse(a: &Info) -> Info {
    let s = Theta::from_fn(|r, _| 1.0 / a[(r, r)].sqrt());
    let scaled = Info::from_fn(|r, c| a[(r, c)] * s[r] * s[c]);
    let inv = scaled
        .cholesky()
        .expect("the Fisher information plus the prior is positive definite")
        .inverse();
    Info::from_fn(|r, c| inv[(r, c)] * s[r] * s[c])
}

/// The MAP estimate of θ from the run's positions and the Gaussian prior (`prior_mean`,
/// information `prior`), by Gauss–Newton from `start`; returns it and its final heading.
fn map_estimate(
    sim: &OpenLoop,
    run: &UltrasoundRun,
    start: &Theta,
    prior_mean: &Theta,
    prior: &Theta,
    steps: &Theta,
) -> (Theta, f64) {
    let sigma = sim.ultrasound.sigma;
    // The negative log posterior (up to a constant); a trajectory that is not finite costs ∞.
    let cost = |theta: &Theta, pos: &[[f64; 2]]| -> f64 {
        let mut c = 0.5
            * (theta - prior_mean)
                .component_mul(&(theta - prior_mean))
                .dot(prior);
        for (f, p) in run.frames.iter().zip(pos) {
            for (axis, z) in [f.x, f.y].into_iter().enumerate() {
                if let Some(z) = z {
                    c += 0.5 * ((z - p[axis]) / sigma).powi(2);
                }
            }
        }
        if c.is_finite() { c } else { f64::INFINITY }
    };
    let mut theta = *start;
    let (mut pos, _) = trajectory(sim, &theta);
    let mut current = cost(&theta, &pos);
    for _ in 0..12 {
        let (dpos, _) = sensitivities(sim, &theta, steps);
        let info = information(run, &dpos, prior, sigma);
        // The gradient of the log posterior.
        let mut grad = -prior.component_mul(&(theta - prior_mean));
        for ((f, d), p) in run.frames.iter().zip(&dpos).zip(&pos) {
            for (axis, z) in [f.x, f.y].into_iter().enumerate() {
                if let Some(z) = z {
                    grad += d[axis] * ((z - p[axis]) / (sigma * sigma));
                }
            }
        }
        // Gauss–Newton, its step halved until the posterior improves.
        let mut delta = spd_inverse(&info) * grad;
        let mut improved = false;
        for _ in 0..20 {
            let trial = theta + delta;
            let (trial_pos, _) = trajectory(sim, &trial);
            let c = cost(&trial, &trial_pos);
            if c < current {
                (theta, pos, current, improved) = (trial, trial_pos, c, true);
                break;
            }
            delta *= 0.5;
        }
        // Converged when the step is below a thousandth of its own σ in every parameter.
        if !improved || (0..N).all(|j| delta[j].abs() * info[(j, j)].sqrt() < 1e-3) {
            break;
        }
    }
    let (_, phi) = trajectory(sim, &theta);
    (theta, phi)
}

/// erf(x) to 1.2e-7 (Numerical Recipes' erfc Chebyshev fit), for x ≥ 0.
fn erf(x: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.5 * x.abs());
    let tau = t
        * (-x * x - 1.265_512_23
            + t * (1.000_023_68
                + t * (0.374_091_96
                    + t * (0.096_784_18
                        + t * (-0.186_288_06
                            + t * (0.278_868_07
                                + t * (-1.135_203_98
                                    + t * (1.488_515_87
                                        + t * (-0.822_152_23 + t * 0.170_872_77)))))))))
            .exp();
    if x >= 0.0 { 1.0 - tau } else { tau - 1.0 }
}
