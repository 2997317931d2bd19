//! Stand-alone driver of the agents' commands (the same Args as `auv train|plot|bench train`,
//! plus checkpoint evaluation through tch), for working on the agents crate without the CLIs.

use auv_agents::cli;
use clap::{Parser, Subcommand};

#[derive(Parser)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    Train(cli::TrainArgs),
    Eval(cli::EvalCheckpointArgs),
    Plot(auv_plot::cli::PlotArgs),
    BenchTrain(cli::BenchTrainArgs),
}

fn main() -> std::process::ExitCode {
    let r = match Cli::parse().command {
        Command::Train(a) => cli::train(&a).map(|_| ()),
        Command::Eval(a) => cli::eval(&a).map(|_| ()),
        Command::Plot(a) => auv_plot::cli::plot(&a).map(|_| ()).map_err(Into::into),
        Command::BenchTrain(a) => cli::bench_train(&a).map(|_| ()),
    };
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::from(1)
        }
    }
}
