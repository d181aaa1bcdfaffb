//! Monte Carlo robustness: 240 randomized runs across both presets, both estimators and
//! random initial heading errors up to 1 rad, through the robust wrapper, with drop-outs and
//! outliers. Reports non-finite outputs (must be 0) and divergences.
//! `cargo test --release --test monte_carlo -- --nocapture` prints the table in docs/science.md.

use microswim::estimate::robust::{RobustConfig, RobustEstimator};
use microswim::estimate::{
    AppliedInput, EkfConfig, EstimatorConfig, InitialState, Measurement, SdcConfig, wrap_angle,
};
use microswim::model::SwimmerParams;
use microswim::sim::OpenLoop;
use microswim::sim::rng::Rng;

#[derive(Default, Debug)]
struct Tally {
    runs: usize,
    non_finite: usize,
    diverged: usize,
    resets: u64,
    final_heading_err: Vec<f64>,
}

#[test]
fn monte_carlo_runs_never_produce_non_finite_estimates() {
    let presets = [
        ("default", SwimmerParams::default_preset()),
        ("thesis (frictionless)", {
            let mut p = SwimmerParams::thesis();
            p.friction = [0.0; 3];
            p
        }),
    ];
    let kinds = [
        EstimatorConfig::Ekf(EkfConfig::default()),
        EstimatorConfig::Sdc(SdcConfig::default()),
    ];
    let mut rng = Rng::new(2026);
    let mut table = Vec::new();
    for (pname, params) in presets {
        for cfg in &kinds {
            let mut tally = Tally::default();
            for run_i in 0..60 {
                let seed = rng.next_u64();
                let mut sim = OpenLoop::circle(params, seed);
                sim.duration = 12.0;
                sim.start[2] = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
                sim.ultrasound.dropout = 0.1;
                sim.ultrasound.outlier_prob = 0.01;
                let (run, _) = sim.run();
                let heading_error = rng.uniform(-1.0, 1.0);
                let init = InitialState {
                    x: run.frames[0].x.unwrap_or(sim.start[0]),
                    y: run.frames[0].y.unwrap_or(sim.start[1]),
                    phi: sim.start[2] + heading_error,
                    sigma_pos: 5e-5,
                    sigma_phi: 1.0,
                    ..InitialState::default()
                };
                let mut est =
                    RobustEstimator::new(&params, cfg, &init, RobustConfig::default()).unwrap();
                let mut u = AppliedInput::default();
                let mut finite = true;
                let mut last = None;
                for f in &run.frames {
                    if let Ok(tr) = est.step(
                        f.t,
                        u,
                        &Measurement {
                            x: f.x,
                            y: f.y,
                            vx: None,
                            vy: None,
                        },
                    ) {
                        finite &= tr
                            .estimate
                            .state
                            .iter()
                            .chain(tr.estimate.covariance.iter())
                            .all(|v| v.is_finite());
                        last = Some(tr.estimate);
                    }
                    u = AppliedInput {
                        force: f.force,
                        torque: f.torque,
                    };
                }
                let e = last.expect("estimates");
                let tr = run.frames.last().unwrap().truth.unwrap();
                let pos_err = (e.state[0] - tr.x).hypot(e.state[2] - tr.y);
                let head_err = wrap_angle(e.state[4] - tr.phi).abs();
                tally.runs += 1;
                tally.non_finite += usize::from(!finite);
                // Diverged: final position off by more than 5σ of the tracker or heading > 0.5 rad.
                tally.diverged += usize::from(pos_err > 2.5e-4 || head_err > 0.5);
                tally.resets += est.counters().resets;
                tally.final_heading_err.push(head_err);
                let _ = run_i;
            }
            table.push((pname, cfg.kind().as_str(), tally));
        }
    }
    eprintln!(
        "{:<22} {:<4} {:>5} {:>10} {:>9} {:>7} {:>22}",
        "preset", "est", "runs", "non-finite", "diverged", "resets", "median final |Δφ| (rad)"
    );
    let mut total = 0;
    for (p, k, t) in &mut table {
        t.final_heading_err.sort_by(f64::total_cmp);
        let med = t.final_heading_err[t.final_heading_err.len() / 2];
        eprintln!(
            "{p:<22} {k:<4} {:>5} {:>10} {:>9} {:>7} {:>22.4}",
            t.runs, t.non_finite, t.diverged, t.resets, med
        );
        total += t.runs;
        assert_eq!(t.non_finite, 0, "{p} {k}: non-finite estimates");
    }
    assert!(total >= 200);
    // The EKF recovers heading from errors up to 1 rad on both presets.
    for (p, k, t) in &table {
        if *k == "ekf" {
            assert!(
                t.diverged * 20 <= t.runs,
                "{p} ekf: {} of {} runs diverged",
                t.diverged,
                t.runs
            );
        }
    }
}
