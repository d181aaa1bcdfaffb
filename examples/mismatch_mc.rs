//! Issue 14's Monte Carlo outside the test harness, for diagnosis: the same draws as
//! `monte_carlo_over_plant_mismatch_and_unknown_heading` in `tests/mismatch.rs` (seed 14), or
//! another seed, and for every failed run (final heading error ≥ 5°) the plant's gains, the
//! filter's final gains, when the bank collapsed and the heading error over time.
//!
//! ```sh
//! cargo run --release --example mismatch_mc -- [--seed 14] [--runs 300] [--kind ekf|sdc|ukf]
//!     [--friction]        # calibrate the friction scale as well
//!     [--all]             # print every run, not only the failures
//!     [--file RUN.csv]    # instead: that recorded run (its header's σ), from its first truth
//!     [--trace N]         # run N only, printing truth and estimate every 0.5 s (and the
//!                         # 2-s mean of the position innovations as z-scores)
//!     [--config JSON]     # any estimator configuration, e.g. '{"kind":"ekf","heading_bank":{"hypotheses":12}}'
//!     [--oracle [both|plant|heading|medium]]   # the filter is given the plant (its true
//!                         # gains, drag and friction, calibration off) and/or the true initial
//!                         # heading with σ_φ = 0.05 rad (default both; plant: heading unknown,
//!                         # a bank; heading: the calibration as configured; medium: the true
//!                         # drag and friction only, gains calibrated, heading unknown)
//! ```
//!
//! `--oracle` asks whether a run's final heading is information-limited: if a filter that
//! knows the plant and the start heading still ends ≥ 5° off, the positions do not carry the
//! heading there, whatever the calibration or the bank do.

use microswim::estimate::{EkfConfig, EstimatorConfig, SdcConfig, UkfConfig, wrap_angle};
use microswim::model::SwimmerParams;

fn main() {
    let mut seed = 14u64;
    let mut runs = 300usize;
    let mut kind = "ekf".to_string();
    let mut friction = false;
    let mut all = false;
    let mut config: Option<String> = None;
    let mut trace: Option<usize> = None;
    let mut file: Option<String> = None;
    // (true gains, true drag and friction, true initial heading)
    let mut oracle: Option<(bool, bool, bool)> = None;
    let mut args = std::env::args().skip(1).peekable();
    while let Some(a) = args.next() {
        match a.as_str() {
            "--seed" => seed = args.next().and_then(|v| v.parse().ok()).expect("--seed N"),
            "--runs" => runs = args.next().and_then(|v| v.parse().ok()).expect("--runs N"),
            "--kind" => kind = args.next().expect("--kind ekf|sdc|ukf"),
            "--friction" => friction = true,
            "--config" => config = Some(args.next().expect("--config JSON")),
            "--all" => all = true,
            "--file" => file = args.next(),
            "--trace" => trace = args.next().and_then(|v| v.parse().ok()),
            "--oracle" => {
                let which = args.next_if(|v| !v.starts_with("--"));
                oracle = Some(match which.as_deref() {
                    None | Some("both") => (true, true, true),
                    Some("plant") => (true, true, false),
                    Some("heading") => (false, false, true),
                    Some("medium") => (false, true, false),
                    Some(other) => panic!("--oracle both|plant|heading|medium, not {other}"),
                });
            }
            other => panic!("unknown argument {other}"),
        }
    }
    let params = SwimmerParams::default_preset();
    let sims = microswim::sim::mismatch_monte_carlo(&params, seed, runs);
    let mut cfg = match kind.as_str() {
        "ekf" => EstimatorConfig::Ekf(EkfConfig::default()),
        "sdc" => EstimatorConfig::Sdc(SdcConfig::default()),
        "ukf" => EstimatorConfig::Ukf(UkfConfig::default()),
        other => panic!("unknown kind {other}"),
    };
    if let Some(json) = &config {
        cfg = serde_json::from_str(json).expect("--config: an estimator configuration");
        // The summary names the kind that ran, which `--config` may have changed.
        kind = cfg.kind().as_str().to_string();
    }
    if friction {
        match &mut cfg {
            EstimatorConfig::Ekf(c) => c.calibration.friction.enabled = true,
            EstimatorConfig::Sdc(c) => c.calibration.friction.enabled = true,
            EstimatorConfig::Ukf(c) => c.calibration.friction.enabled = true,
        }
    }
    if let Some(path) = &file {
        let text = std::fs::read_to_string(path).expect("--file: readable");
        let run = microswim::data::UltrasoundRun::parse(&text).expect("--file: a run");
        let (p, _, init) = microswim::eval::default_setup(&run);
        if let Some(s) = run.header.noise.sigma {
            match &mut cfg {
                EstimatorConfig::Ekf(c) => c.filter.noise.sigma_pos = s,
                EstimatorConfig::Sdc(c) => c.filter.noise.sigma_pos = s,
                EstimatorConfig::Ukf(c) => c.filter.noise.sigma_pos = s,
            }
        }
        for (name, c) in [("on", cfg.clone()), ("off", cfg.without_calibration())] {
            let rep = microswim::eval::run_config(&run, &c, &init).unwrap();
            let acc = microswim::eval::accuracy(&run, &rep.estimates, 1.0, &p).unwrap();
            let cal = rep
                .estimates
                .last()
                .unwrap()
                .calibration
                .unwrap_or_default();
            // Position RMSE by time window: where a difference comes from.
            let windows: Vec<String> = [(1.0, 3.0), (3.0, 10.0), (10.0, 20.0), (20.0, 1e9)]
                .iter()
                .map(|&(a, b)| {
                    let (mut sum, mut n) = (0.0, 0);
                    for (e, f) in rep.estimates.iter().zip(&run.frames) {
                        if e.t >= a && e.t < b {
                            let tr = f.truth.unwrap();
                            sum += (e.state[0] - tr.x).powi(2) + (e.state[2] - tr.y).powi(2);
                            n += 1;
                        }
                    }
                    format!("[{a},{b}) {:.2}", (sum / f64::from(n.max(1))).sqrt() * 1e6)
                })
                .collect();
            let faded = rep.estimates.iter().filter(|e| e.fading > 1.0).count();
            println!("  faded frames: {faded} of {}", rep.estimates.len());
            println!("  by window (µm): {}", windows.join("  "));
            println!(
                "{path} {kind} calibration {name}: {:.2} µm, φ {:.2}°, gains {:?} {:?} {:?}",
                acc.position_rmse * 1e6,
                acc.heading_rmse.unwrap_or(f64::NAN).to_degrees(),
                cal.thrust.map(|g| g.value),
                cal.torque.map(|g| g.value),
                cal.friction.map(|g| g.value)
            );
        }
        return;
    }
    let mut ok = 0;
    let mut ratios = Vec::new();
    let mut phi_z = Vec::new();
    for (i, sim) in sims.iter().enumerate() {
        if trace.is_some_and(|n| n != i) {
            continue;
        }
        let (run, _) = sim.run();
        let rep = match oracle {
            None => {
                let init = microswim::eval::unknown_heading(&run, [sim.start[0], sim.start[1]]);
                let mut est = cfg.build(&params, &init).unwrap();
                microswim::eval::run_estimator(&run, &mut est)
            }
            Some((true_gains, true_medium, true_heading)) => {
                let mut init = microswim::eval::unknown_heading(&run, [sim.start[0], sim.start[1]]);
                if true_heading {
                    init.phi = sim.start[2];
                    init.sigma_phi = 0.05;
                }
                // The plant as the simulator ran it: drag and friction scaled in the
                // parameters, the delivered thrust and torque in the frames' inputs.
                let m = sim.mismatch;
                let mut plant = params;
                if true_medium {
                    plant.xv1 *= m.drag;
                    plant.yv2 *= m.drag;
                    plant.friction = plant.friction.map(|f| f * m.friction);
                }
                let mut delivered = run.clone();
                if true_gains {
                    for f in &mut delivered.frames {
                        f.force *= m.thrust;
                        f.torque *= m.torque;
                    }
                }
                let c = if true_gains {
                    cfg.without_calibration()
                } else {
                    cfg.clone()
                };
                let mut est = c.build(&plant, &init).unwrap();
                microswim::eval::run_estimator(&delivered, &mut est)
            }
        };
        if let Some((k, e)) = rep.refused.first() {
            println!(
                "run {i}: {} frames refused, first {k}: {e}",
                rep.refused.len()
            );
        }
        let mut history = Vec::new();
        let mut collapsed_at = None;
        let mut win: std::collections::VecDeque<[f64; 2]> = Default::default();
        for (e, f) in rep.estimates.iter().zip(&run.frames) {
            win.push_back([e.normalized_innovation[0], e.normalized_innovation[1]]);
            if win.len() > 60 {
                win.pop_front();
            }
            if collapsed_at.is_none() && e.heading_observable {
                collapsed_at = Some(e.t);
            }
            let k = (e.t * 30.0).round() as i64;
            if trace.is_some() && k % 15 == 0 {
                let tr = f.truth.unwrap();
                let sp = |vx: f64, vy: f64, phi: f64| {
                    let (s, c) = phi.sin_cos();
                    (1e3 * (c * vx + s * vy), 1e3 * (-s * vx + c * vy))
                };
                let (tv1, tv2) = sp(tr.vx, tr.vy, tr.phi);
                let (ev1, ev2) = sp(e.state[1], e.state[3], e.state[4]);
                let std = e.std();
                let cal = e.calibration.unwrap_or_default();
                let n = win.len() as f64;
                let mx: f64 = win.iter().map(|w| w[0]).sum::<f64>() / n;
                let my: f64 = win.iter().map(|w| w[1]).sum::<f64>() / n;
                // The last 2 s of position innovations as z-scores, and this frame's fading.
                print!(
                    "mean ν/√s z {:5.1} {:5.1} fading {:.3} | ",
                    mx * n.sqrt(),
                    my * n.sqrt(),
                    e.fading
                );
                println!(
                    "t {:5.2} Δφ {:7.2}° σφ {:6.2}° | v1 {tv1:.4} est {ev1:.4} (σvx {:.4}) v2 {tv2:.4} est {ev2:.4} mm/s | ω {:.4} est {:.4} | kF {:.3} kτ {:.3}±{:.3} | nis {:.2} noise×{:.1} obs {}",
                    e.t,
                    wrap_angle(e.state[4] - tr.phi).to_degrees(),
                    std[4].to_degrees(),
                    std[1] * 1e3,
                    tr.omega,
                    e.state[5],
                    cal.thrust.map_or(1.0, |g| g.value),
                    cal.torque.map_or(1.0, |g| g.value),
                    cal.torque.map_or(0.0, |g| g.sigma),
                    e.nis,
                    e.noise_scale,
                    e.heading_observable,
                );
            }
            if k % 60 == 0 {
                let tr = f.truth.unwrap();
                history.push(wrap_angle(e.state[4] - tr.phi).to_degrees());
            }
        }
        let last = rep.estimates.last().unwrap();
        let truth = run.frames.last().unwrap().truth.unwrap();
        let err = wrap_angle(last.state[4] - truth.phi).abs().to_degrees();
        let acc = microswim::eval::accuracy(&run, &rep.estimates, 1.0, &params).unwrap();
        let raw = microswim::eval::raw_accuracy(&run, 1.0, &params).unwrap();
        let ratio = acc.position_rmse / raw.position_rmse;
        ratios.push(ratio);
        phi_z.push(err / last.std()[4].to_degrees());
        let good = err < 5.0;
        ok += usize::from(good);
        if all || !good {
            let m = sim.mismatch;
            let cal = last.calibration.unwrap_or_default();
            let g = |g: Option<microswim::estimate::calibration::GainEstimate>| {
                g.map_or("-".to_string(), |g| {
                    format!("{:.3}±{:.3}", g.value, g.sigma)
                })
            };
            let shape = if i % 2 == 1 { "LR" } else { "circle" };
            println!(
                "run {i:3} {shape:6} plant kF {:.3} kτ {:.3} kD {:.3} kf {:.3} | est kF {} kτ {} kf {} | \
                 final {err:6.1}° (σφ {:.1}°) pos {ratio:.3}×raw noise×{:.1} first observable {} | Δφ every 2 s: {}",
                m.thrust,
                m.torque,
                m.drag,
                m.friction,
                g(cal.thrust),
                g(cal.torque),
                g(cal.friction),
                last.std()[4].to_degrees(),
                last.noise_scale,
                collapsed_at.map_or("never".into(), |t| format!("{t:.2}s")),
                history
                    .iter()
                    .map(|d| format!("{d:.0}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            );
        }
    }
    ratios.sort_by(f64::total_cmp);
    // How honest the final σφ is: a consistent filter has |error| > 3σ in 0.3 % of runs.
    println!(
        "final |Δφ| / σφ: > 2 in {} runs, > 3 in {}, > 5 in {} of {runs}",
        phi_z.iter().filter(|&&r| r > 2.0).count(),
        phi_z.iter().filter(|&&r| r > 3.0).count(),
        phi_z.iter().filter(|&&r| r > 5.0).count(),
    );
    println!(
        "{kind}{}{}: final heading error < 5° in {ok}/{runs} ({:.1} %), median position RMSE {:.3} × raw",
        if friction { " +friction" } else { "" },
        match oracle {
            None => "",
            Some((true, true, true)) => " oracle (plant, heading)",
            Some((true, true, false)) => " oracle (plant)",
            Some((false, true, false)) => " oracle (drag, friction)",
            Some(_) => " oracle (heading)",
        },
        100.0 * ok as f64 / runs as f64,
        ratios[ratios.len() / 2]
    );
}
