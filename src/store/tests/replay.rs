use super::store_with;
use crate::estimate::robust::{RobustConfig, RobustEstimator};
use crate::estimate::{EkfConfig, EstimatorConfig, InitialState};
use crate::model::SwimmerParams;
use crate::sim::scenario::OpenLoop;
use crate::sim::sensors::UltrasoundModel;
use crate::store::replay::replay;
use crate::store::*;

/// A messy live stream: dropouts, frozen tracker, outliers and bursts of late frames.
fn live_stream() -> Vec<(f64, AppliedInputs)> {
    let mut sim = OpenLoop::circle(SwimmerParams::default_preset(), 7);
    sim.duration = 12.0;
    sim.ultrasound = UltrasoundModel {
        dropout: 0.1,
        outlier_prob: 0.02,
        frozen: Some([4.0, 5.0]),
        ..UltrasoundModel::default()
    };
    let (run, _) = sim.run();
    let mut out: Vec<(f64, AppliedInputs)> = run
        .frames
        .windows(2)
        .map(|w| {
            let u = crate::estimate::AppliedInput {
                force: w[0].force,
                torque: w[0].torque,
            };
            let z = crate::estimate::Measurement {
                x: w[1].x,
                y: w[1].y,
                vx: None,
                vy: None,
            };
            (w[1].t, (u, z))
        })
        .collect();
    let mut k = 40;
    while k + 6 < out.len() {
        out.swap(k, k + 2); // frame k arrives two frames late
        k += 50;
    }
    out
}

type AppliedInputs = (crate::estimate::AppliedInput, crate::estimate::Measurement);

fn estimator(sigma_pos: f64) -> RobustEstimator {
    let mut cfg = EkfConfig::default();
    cfg.filter.noise.sigma_pos = sigma_pos;
    let init = InitialState {
        x: 3.645e-3,
        y: 1.645e-3,
        sigma_pos: 5e-5,
        ..InitialState::default()
    };
    let p = SwimmerParams::default_preset();
    RobustEstimator::new(
        &p,
        &EstimatorConfig::Ekf(cfg),
        &init,
        RobustConfig::default(),
    )
    .unwrap()
}

#[test]
fn replay_resumes_exactly_and_compares_other_configs() {
    let s = store_with("a", 0);
    let mut live = estimator(5e-5);
    let mut seq = 0;
    for (t, (u, z)) in live_stream() {
        let Ok(tr) = live.step(t, u, &z) else {
            continue;
        };
        let f = FrameRecord::new(seq, t, u, &z, Some(FrameOutput::from_tracked(&tr, None)));
        s.append_frames("a", [f]).wait().unwrap();
        seq += 1;
    }
    assert!(live.counters().late_accepted > 0 && live.counters().stale_readings > 0);
    let frames = s.frames("a").unwrap();
    let mut resumed = estimator(5e-5);
    let r = replay(&mut resumed, &frames, false);
    assert!(r.summary.is_exact(), "{:?}", r.summary);
    assert_eq!(r.summary.compared, frames.len());
    assert_eq!(resumed.latest(), live.latest());
    // Another configuration: a comparison, not an identity.
    let mut other = estimator(2e-4);
    let cmp = replay(&mut other, &frames, true);
    assert_eq!(cmp.series.len(), frames.len());
    assert!(!cmp.summary.is_exact());
    assert!(cmp.summary.rms_position_diff > 0.0 && cmp.summary.rms_position_diff < 1e-3);
}
