//! Figure-8 closed loop over seeds: RMS position error over the last half of each run.
//!
//! ```text
//! cargo run --release --example closed_loop_sweep -- [options]
//!   --seeds A-B        seeds (default 1-10)
//!   --duration S       run length, s (default 14)
//!   --sdc              SDC estimator instead of the EKF
//!   --estimator JSON   any estimator configuration, e.g. '{"kind":"ekf","filter":{"adaptive":{"fading":0}}}'
//!   --truth            true-state feedback
//!   --offset DX DY DPHI  start offset in mm, mm, rad (the estimator's prior stays on the reference)
//!   --continuous-yaw   thesis yaw realisation instead of the zero-order-hold one
//!   --no-limit         no oscillator limit
//!   --thesis-gains     model.md §6.6 gains (λ_r = 1, γ1 = 0.1) instead of FIGURE8_GAINS
//!   --max-amplitude UM amplitude limit in µm (0: the tube radius; default 6)
//!   --lambda X / --gamma1 X / --eps1 X   override one gain (after --thesis-gains)
//!   --csv PATH         per-frame diagnostics of the last seed
//! ```

use microswim::control::{TrackingGains, YawRealisation};
use microswim::estimate::{EstimatorConfig, SdcConfig};
use microswim::model::SwimmerParams;
use microswim::sim::closed_loop::{ClosedLoop, Feedback};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut cl = ClosedLoop::figure8(SwimmerParams::default_preset(), 1);
    let (mut seeds, mut csv) = ((1u64, 10u64), None::<String>);
    let mut i = 0;
    let num = |i: usize| -> f64 { args[i].parse().expect("number") };
    while i < args.len() {
        match args[i].as_str() {
            "--seeds" => {
                let (a, b) = args[i + 1].split_once('-').expect("A-B");
                seeds = (a.parse().unwrap(), b.parse().unwrap());
                i += 1;
            }
            "--duration" => {
                cl.duration = num(i + 1);
                i += 1;
            }
            "--sdc" => cl.estimator = EstimatorConfig::Sdc(SdcConfig::default()),
            "--estimator" => {
                cl.estimator =
                    serde_json::from_str(&args[i + 1]).expect("--estimator: a configuration");
                i += 1;
            }
            "--truth" => cl.feedback = Feedback::Truth,
            "--offset" => {
                cl.offset = [num(i + 1) * 1e-3, num(i + 2) * 1e-3, num(i + 3)];
                i += 3;
            }
            "--continuous-yaw" => cl.yaw = YawRealisation::Continuous,
            "--no-limit" => cl.oscillator_limit = None,
            "--thesis-gains" => cl.gains = TrackingGains::default(),
            "--lambda" => {
                cl.gains.lambda_r = num(i + 1);
                i += 1;
            }
            "--gamma1" => {
                cl.gains.gamma1 = num(i + 1);
                i += 1;
            }
            "--eps1" => {
                cl.gains.eps1 = num(i + 1);
                i += 1;
            }
            "--max-amplitude" => {
                let um = num(i + 1);
                cl.switch.max_amplitude = (um > 0.0).then_some(um * 1e-6);
                i += 1;
            }
            "--csv" => {
                csv = Some(args[i + 1].clone());
                i += 1;
            }
            other => panic!("unknown option {other}"),
        }
        i += 1;
    }
    println!("seed  rms_mm  rms_widths  max_mm  clipped  saturated  switches  max_|w_aux|");
    // One progress bar over every frame of every seed (stderr, only on a terminal).
    let runs = (seeds.0..=seeds.1).count();
    for (i, seed) in (seeds.0..=seeds.1).enumerate() {
        cl.seed = seed;
        let result =
            cl.run(|done, total| microswim::cli::progress("sweep", i * total + done, runs * total));
        microswim::cli::progress_clear();
        match result {
            Ok((samples, s)) => {
                println!(
                    "{seed:>4}  {:.4}  {:.3}       {:.4}  {:>7}  {:>9}  {:>8}  {:.3}",
                    s.rms_second_half * 1e3,
                    s.rms_second_half_widths,
                    s.max_second_half * 1e3,
                    s.thrust_clipped,
                    s.saturated_frames,
                    s.sign_switches,
                    s.max_w_aux_second_half
                );
                if let (Some(path), true) = (&csv, seed == seeds.1) {
                    write_csv(path, &samples);
                }
            }
            Err(e) => println!("{seed:>4}  failed: {e}"),
        }
    }
}

fn write_csv(path: &str, samples: &[microswim::sim::closed_loop::LoopSample]) {
    let mut out = String::from(
        "t,err_mm,heading_err,fed_heading_err,fed_yaw_rate_err,w_aux,z1,z2,zd1,zd2,eta,delta,\
         drift,u_d1_dot,tau_bar1,F_cmd,tau_cmd,tau_cont,gate,saturated\n",
    );
    for s in samples {
        let d = &s.diag;
        let e = (s.truth[0] - s.reference[0]).hypot(s.truth[2] - s.reference[1]) * 1e3;
        let row = [
            s.t,
            e,
            d.heading_error,
            d.fed_heading_error,
            d.fed_yaw_rate_error,
            d.w_aux,
            d.z[0],
            d.z[1],
            d.z_d[0],
            d.z_d[1],
            d.eta,
            d.delta_d,
            d.drift,
            d.u_d1_dot,
            d.tau_bar1,
            d.commanded[0],
            d.commanded[1],
            d.torque_continuous,
            f64::from(d.torque_gate),
            f64::from(u8::from(d.amplitude_saturated)),
        ];
        let line: Vec<String> = row.iter().map(|v| format!("{v:.6}")).collect();
        out += &line.join(",");
        out.push('\n');
    }
    std::fs::write(path, out).expect("write csv");
}
