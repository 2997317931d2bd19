//! `auv-train`: the commands of `auv` that train, in the one binary that links libtorch. `auv`
//! runs it for `auv train`, `auv experiment` and `auv bench train|policy`, with the same
//! arguments, so `auv-train train ...` is `auv train ...`.

mod bench_policy;
mod experiment;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use anyhow::{Context, Result};
use auv_train_args::{BenchTrainArgs, ExperimentArgs, PolicyBenchArgs, TrainArgs};
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "auv-train",
    version,
    about = "The commands of `auv` that train (libtorch): `auv train`, `auv experiment`, `auv bench train|policy`"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train a recurrent PPO agent (cpm-lstm-ppo, lstm-ppo, cpm-lstm-ppo+) or a baseline.
    Train(TrainArgs),
    /// The learner of a distributed run (`auv learner`).
    Learner(auv_train_args::LearnerArgs),
    /// A rollout worker (`auv worker`), for hosts with only this binary.
    #[command(hide = true)]
    Worker(auv_train_args::WorkerArgs),
    /// A Zenoh router (`auv router`), for hosts with only this binary.
    #[command(hide = true)]
    Router(auv_bridge::router::RouterArgs),
    /// Run an experiment file (experiments/NAME.toml): training, evaluations, figures, table.
    Experiment(ExperimentArgs),
    /// Measure speed; prints JSON.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// A plugin peer of `train --bus` (which spawns this binary's own `plugin`, as `auv` does).
    #[command(hide = true)]
    Plugin(auv_bridge::cli::PluginArgs),
}

#[derive(Subcommand)]
enum BenchCommand {
    /// End-to-end training env-steps/s (rollout + update) and its split.
    Train(BenchTrainArgs),
    /// Training with rollouts from 1, 2, 4 worker processes beside in-process training.
    Distributed(auv_train_args::BenchDistributedArgs),
    /// A trained policy's decision through auv-policy (no libtorch) and through tch: latency
    /// at batch 1 (p50, p99) and decisions/s at larger batches, in one run.
    Policy(PolicyBenchArgs),
}

/// Prints a value as one line of JSON on stdout.
pub(crate) fn print_json(v: &impl serde::Serialize) -> Result<()> {
    println!(
        "{}",
        serde_json::to_string(v).context("serialising output")?
    );
    Ok(())
}

fn main() -> std::process::ExitCode {
    auv_bridge::cli::default_sigpipe();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("AUV_LOG")
                .unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let result = match Cli::parse().command {
        Command::Train(a) => auv_agents::cli::train(&a).map(|_| ()).map_err(Into::into),
        Command::Learner(a) => auv_agents::cli::learner(&a).map(|_| ()).map_err(Into::into),
        Command::Worker(a) => auv_train_args::run_worker(&a)
            .map(|_| ())
            .map_err(Into::into),
        Command::Router(a) => auv_bridge::router::run(&a),
        Command::Experiment(a) => experiment::run(a),
        Command::Bench(BenchCommand::Train(a)) => auv_agents::cli::bench_train(&a)
            .map(|_| ())
            .map_err(Into::into),
        Command::Bench(BenchCommand::Policy(a)) => bench_policy::run(a),
        Command::Bench(BenchCommand::Distributed(a)) => auv_agents::cli::bench_distributed(&a)
            .map(|_| ())
            .map_err(Into::into),
        Command::Plugin(a) => auv_bridge::cli::plugin(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(1)
        }
    }
}
