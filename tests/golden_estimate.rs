//! Estimators on the golden runs of `shared/data`, configured exactly as
//! `microswim estimate` configures them.

use microswim::cli::estimate::compare;
use microswim::data::UltrasoundRun;
use microswim::estimate::Estimate;

fn shared(name: &str) -> String {
    let path = microswim::data::golden_dir().join(name);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn check_invariants(name: &str, kind: &str, est: &[Estimate]) {
    let mut nis = 0.0;
    let mut dof = 0u32;
    for e in est {
        assert!(
            e.state.iter().all(|v| v.is_finite()),
            "{name} {kind}: non-finite state"
        );
        let p = e.covariance;
        assert!(
            (p - p.transpose()).abs().max() <= 1e-12 * p.abs().max(),
            "{name} {kind}: P not symmetric"
        );
        assert!(
            p.cholesky().is_some(),
            "{name} {kind}: P not positive definite at t = {}",
            e.t
        );
        nis += e.nis;
        dof += u32::from(e.nis_dof);
    }
    // Consistency: the average NIS per fused channel is ≈ 1 for a calibrated filter.
    let mean = nis / f64::from(dof);
    eprintln!("{name} {kind}: mean NIS per channel {mean:.3}");
    assert!(
        (0.6..1.6).contains(&mean),
        "{name} {kind}: mean NIS per channel {mean}"
    );
}

fn check(name: &str) {
    let run = UltrasoundRun::parse(&shared(name)).unwrap();
    let (cmp, series) = compare(&run, name, 1.0).unwrap();
    eprint!("{}", microswim::cli::estimate::table(&cmp));
    let [raw, ekf, sdc] = [&cmp.rows[0], &cmp.rows[1], &cmp.rows[2]];
    assert_eq!((ekf.method.as_str(), sdc.method.as_str()), ("ekf", "sdc"));
    // Issue 2 acceptance: EKF ≤ 25% of the raw RMSE and φ ≤ 5°.
    assert!(
        ekf.vs_raw <= 0.25,
        "{name}: EKF at {:.1}% of raw",
        ekf.vs_raw * 100.0
    );
    assert!(ekf.accuracy.heading_rmse.unwrap() <= 5f64.to_radians());
    // SDC: finite, bounded, no divergence (below the raw measurement's RMSE).
    assert!(sdc.accuracy.position_rmse < raw.accuracy.position_rmse);
    assert!(sdc.accuracy.heading_rmse.unwrap() < 10f64.to_radians());
    assert_eq!(ekf.refused + sdc.refused, 0);
    for (kind, est) in &series {
        assert_eq!(est.len(), run.frames.len());
        check_invariants(name, kind, est);
    }
}

#[test]
fn golden_default_run() {
    check("circle_default.ultrasound.csv");
}

#[test]
fn golden_thesis_run() {
    check("circle_thesis.ultrasound.csv");
}
