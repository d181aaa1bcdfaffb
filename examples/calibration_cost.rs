//! What online calibration costs on plants that match the model: simulated circles (the
//! golden runs' scenario, new seeds), each kind's default configuration with calibration on
//! and off, position RMSE after 1 s. `--mismatch F,T` gives the plant thrust and torque gains
//! F and T instead (the small mismatches where averaging over the configured gains could cost).
//!
//! cargo run --release --example calibration_cost -- [--seeds 1-40] [--preset default|thesis]
//!     [--kind ekf|sdc|ukf] [--config JSON] [--mismatch F,T]
use microswim::estimate::EstimatorConfig;
use microswim::model::SwimmerParams;
use microswim::sim::OpenLoop;

fn main() {
    let mut args = std::env::args().skip(1);
    let (mut lo, mut hi) = (1u64, 40u64);
    let mut preset = "thesis".to_string();
    let mut kind = "ekf".to_string();
    let mut config: Option<String> = None;
    let mut gains = (1.0, 1.0);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--seeds" => {
                let s = args.next().expect("--seeds A-B");
                let (a, b) = s.split_once('-').expect("--seeds A-B");
                (lo, hi) = (a.parse().unwrap(), b.parse().unwrap());
            }
            "--preset" => preset = args.next().expect("--preset default|thesis"),
            "--kind" => kind = args.next().expect("--kind ekf|sdc|ukf"),
            "--config" => config = Some(args.next().expect("--config JSON")),
            "--mismatch" => {
                let s = args.next().expect("--mismatch F,T");
                let (f, t) = s.split_once(',').expect("--mismatch F,T");
                gains = (f.parse().expect("F"), t.parse().expect("T"));
            }
            other => panic!("unknown argument {other}"),
        }
    }
    // The golden runs' set-ups: circle_default (model.md §7.6, σ 50 µm) and circle_thesis
    // (Tables 2–5 without friction, σ 60 µm, started at φ = 0.2).
    let (params, sigma) = match preset.as_str() {
        "default" => (SwimmerParams::default_preset(), 5e-5),
        "thesis" => (
            SwimmerParams {
                friction: [0.0; 3],
                ..SwimmerParams::thesis()
            },
            6e-5,
        ),
        other => panic!("--preset default|thesis, not {other}"),
    };
    let mut cfg: EstimatorConfig = match &config {
        Some(json) => serde_json::from_str(json).expect("--config: an estimator configuration"),
        None => serde_json::from_value(serde_json::json!({ "kind": kind })).unwrap(),
    };
    match &mut cfg {
        EstimatorConfig::Ekf(c) => c.filter.noise.sigma_pos = sigma,
        EstimatorConfig::Sdc(c) => c.filter.noise.sigma_pos = sigma,
        EstimatorConfig::Ukf(c) => c.filter.noise.sigma_pos = sigma,
    }
    let off = cfg.without_calibration();
    let mut ratios = Vec::new();
    let (mut sum_on, mut sum_off) = (0.0, 0.0);
    for seed in lo..=hi {
        let mut sim = OpenLoop::circle(params, seed);
        sim.ultrasound.sigma = sigma;
        sim.start[2] = 0.2;
        sim.mismatch.thrust = gains.0;
        sim.mismatch.torque = gains.1;
        let (run, _) = sim.run();
        let init = microswim::eval::initial_from_run(&run, 0.1);
        let score = |c: &EstimatorConfig| {
            let rep = microswim::eval::run_config(&run, c, &init).unwrap();
            let acc = microswim::eval::accuracy(&run, &rep.estimates, 1.0, &params).unwrap();
            acc.position_rmse
        };
        let (a, b) = (score(&cfg), score(&off));
        sum_on += a * a;
        sum_off += b * b;
        ratios.push(a / b);
        println!(
            "seed {seed:3}: on {:6.2} µm  off {:6.2} µm  ratio {:.3}",
            a * 1e6,
            b * 1e6,
            a / b
        );
    }
    ratios.sort_by(f64::total_cmp);
    let n = ratios.len();
    println!(
        "{preset} {kind}: {n} runs, calibration on / off: median {:.3}, mean {:.3}, RMS over runs {:.3}, worst {:.3}",
        ratios[n / 2],
        ratios.iter().sum::<f64>() / n as f64,
        (sum_on / sum_off).sqrt(),
        ratios[n - 1]
    );
}
