use super::store_with;
use crate::estimate::robust::{RobustConfig, RobustEstimator};
use crate::estimate::{EkfConfig, EstimatorConfig, InitialState};
use crate::model::SwimmerParams;
use crate::session::SessionEvent;
use crate::session::replay::{Comparison, EventError, ReplayPolicy, ReplaySummary, replay};
use crate::sim::scenario::OpenLoop;
use crate::sim::sensors::UltrasoundModel;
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
        // Late frames are part of what the replay must reproduce.
        RobustConfig {
            rewind_frames: 15,
            ..RobustConfig::default()
        },
    )
    .unwrap()
}

/// Steps a bare estimator over a record (events: none are recorded here).
struct Resume<'a> {
    est: &'a mut RobustEstimator,
    cmp: Comparison,
    replayed: Vec<Option<[f64; 6]>>,
}

impl ReplayPolicy for Resume<'_> {
    type Error = EventError;
    fn event(&mut self, at_seq: crate::ids::Seq, _: SessionEvent) -> Result<(), EventError> {
        panic!("no event was recorded, got one at {at_seq}")
    }
    fn frame(&mut self, f: &FrameRecord) -> Result<(), EventError> {
        let step = self.est.step(f.t, f.input(), &f.measurement());
        self.cmp
            .add(f, step.as_ref().map(|tr| (&tr.estimate, tr.health)));
        self.replayed.push(
            step.ok()
                .map(|tr| std::array::from_fn(|i| tr.estimate.state[i])),
        );
        Ok(())
    }
}

fn resume(
    est: &mut RobustEstimator,
    record: &SessionRecord,
) -> (ReplaySummary, Vec<Option<[f64; 6]>>) {
    let mut policy = Resume {
        est,
        cmp: Comparison::new(),
        replayed: Vec::new(),
    };
    replay(record, &mut policy).unwrap();
    (policy.cmp.finish(), policy.replayed)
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
    let record = s.record("a").unwrap();
    let mut resumed = estimator(5e-5);
    let (summary, _) = resume(&mut resumed, &record);
    assert!(summary.is_exact(), "{summary:?}");
    assert_eq!(summary.compared, record.frames.len());
    assert_eq!(resumed.latest(), live.latest());
    // Another configuration: a comparison, not an identity.
    let mut other = estimator(2e-4);
    let (summary, series) = resume(&mut other, &record);
    assert_eq!(series.len(), record.frames.len());
    assert!(series.iter().all(Option::is_some));
    assert!(!summary.is_exact());
    assert!(summary.rms_position_diff > 0.0 && summary.rms_position_diff < 1e-3);
}
