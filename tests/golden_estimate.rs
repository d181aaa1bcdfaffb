//! Estimators on the golden runs of `shared/data`.

use microswim::data::UltrasoundRun;
use microswim::estimate::{EkfConfig, EstimatorConfig, SdcConfig};
use microswim::eval;

fn shared(name: &str) -> String {
    let dir = std::env::var("MICROSWIM_SHARED")
        .unwrap_or_else(|_| format!("{}/../shared", env!("CARGO_MANIFEST_DIR")));
    std::fs::read_to_string(format!("{dir}/data/{name}"))
        .unwrap_or_else(|e| panic!("{dir}/data/{name}: {e}"))
}

fn run_both(name: &str) {
    let run = UltrasoundRun::parse(&shared(name)).unwrap();
    let params = run.header.params();
    let init = eval::initial_from_run(&run, 0.1);
    let raw = eval::raw_accuracy(&run, 1.0, &params).unwrap();
    let mut noise = microswim::estimate::NoiseConfig::default();
    noise.sigma_pos = run.header.noise.sigma.unwrap();
    let mut ekf = EkfConfig::default();
    ekf.filter.noise = noise;
    let mut sdc = SdcConfig::default();
    sdc.filter.noise = noise;
    for cfg in [EstimatorConfig::Ekf(ekf), EstimatorConfig::Sdc(sdc)] {
        let r = eval::replay_config(&run, &cfg, &init).unwrap();
        let acc = eval::accuracy(&run, &r.estimates, 1.0, &params).unwrap();
        eprintln!(
            "{name} {:?}: pos {:.2} µm ({:.1}% of raw {:.2} µm), phi {:.3}°, refused {}, gated {}",
            cfg.kind(),
            acc.position_rmse * 1e6,
            100.0 * acc.position_rmse / raw.position_rmse,
            raw.position_rmse * 1e6,
            acc.heading_rmse.unwrap().to_degrees(),
            r.refused.len(),
            r.gated
        );
    }
}

#[test]
fn golden_default() {
    run_both("circle_default.ultrasound.csv");
}

#[test]
fn golden_thesis() {
    run_both("circle_thesis.ultrasound.csv");
}
