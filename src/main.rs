//! The `microswim` command line.

use clap::{Parser, Subcommand};
use microswim::cli;

#[derive(Debug, Parser)]
#[command(
    name = "microswim",
    version,
    about = "State estimation and tracking control for an acoustic micro-swimmer"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Simulate a scenario: CSV of truth, measurements and estimates.
    Simulate(cli::simulate::SimulateArgs),
    /// Run SDC and EKF over a recorded run and compare them with the raw measurement.
    Estimate(cli::estimate::EstimateArgs),
    /// Figure-8 tracking with estimator-only feedback (thesis §5.2).
    ClosedLoop(cli::closed_loop::ClosedLoopArgs),
    /// Fit the SDC weights ρ to a recorded run against a camera benchmark.
    Optimize(cli::optimize::OptimizeArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Simulate(a) => cli::simulate::run(a),
        Command::Estimate(a) => cli::estimate::run(a),
        Command::ClosedLoop(a) => cli::closed_loop::run(a),
        Command::Optimize(a) => cli::optimize::run(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::from(2)
        }
    }
}
