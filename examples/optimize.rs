//! `microswim optimize` as a stand-alone example until `main` wires the subcommand:
//! `cargo run --release --example optimize -- tests/data/circle_default.ultrasound.csv`.

use clap::Parser;

/// Fit the SDC weights ρ to a camera benchmark.
#[derive(Debug, Parser)]
struct Cli {
    #[command(flatten)]
    args: microswim::cli::optimize::OptimizeArgs,
}

fn main() -> std::process::ExitCode {
    match microswim::cli::optimize::run(&Cli::parse().args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::from(2)
        }
    }
}
