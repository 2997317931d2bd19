//! `auv`: train, evaluate, run and inspect the AUV obstacle-avoidance co-simulation. It does
//! not link libtorch: `train`, `experiment` and `bench train|policy` are parsed here (for
//! `--help` and argument errors) and then run by the `auv-train` companion.

mod cmd;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "auv",
    version,
    about = "3D dynamic obstacle avoidance for an AUV: CPM-LSTM-PPO on a plugin co-simulation bridge"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the built-in scenes or show one.
    #[command(subcommand)]
    Scene(cmd::scene::SceneCommand),
    /// Evaluate the collision prediction model on one situation read as JSON from stdin.
    Cpm(cmd::cpm::CpmArgs),
    /// Run one episode and print its outcome and path.
    Run(cmd::run::RunArgs),
    /// Train a recurrent PPO agent (cpm-lstm-ppo, lstm-ppo, cpm-lstm-ppo+) or a baseline; runs auv-train (libtorch).
    Train(auv_train_args::TrainArgs),
    /// The learner of a distributed run: trains as `train` does, on rollouts from `auv worker`s
    /// that join over Zenoh (on any host); runs auv-train (libtorch).
    Learner(auv_train_args::LearnerArgs),
    /// A rollout worker of a distributed run: hosts environments and collects rollouts for the
    /// learner with the newest weights (no libtorch).
    Worker(auv_train_args::WorkerArgs),
    /// Evaluate a policy over many seeded episodes.
    Eval(cmd::eval::EvalArgs),
    /// Serve a preset's training environments to another process (e.g. a Python learner) as
    /// JSON lines over stdin/stdout.
    Gym(cmd::gym::GymArgs),
    /// Figures from training runs (`plot RUN_DIR...`) or a 3D path diagram (`plot path`).
    Plot(auv_plot::cli::PlotArgs),
    /// Run an experiment file (experiments/NAME.toml): training, evaluations, figures, table; runs auv-train.
    Experiment(auv_train_args::ExperimentArgs),
    /// Measure speed; prints JSON.
    #[command(subcommand)]
    Bench(cmd::bench::BenchCommand),
    /// Host one plugin (vehicle, obstacles, sonar, cpm, reward, observation), or several joined by `+`, as a bus peer.
    Plugin(auv_bridge::cli::PluginArgs),
    /// Republish an MCAP recording on a bus, whole or only its sonar frames.
    Replay(auv_bridge::cli::ReplayArgs),
    /// Host a policy (scripted or a checkpoint) as the agent peer of `auv run --agent external`.
    Agent(auv_agent_cli::AgentCmd),
    /// A Zenoh router for set-ups across hosts; TLS and access control come from its config
    /// (bridge/zenoh-router.json5).
    Router(auv_bridge::router::RouterArgs),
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
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Scene(c) => cmd::scene::run(c),
        Command::Cpm(a) => cmd::cpm::run(a),
        Command::Run(a) => cmd::run::run(a),
        Command::Train(_) | Command::Learner(_) | Command::Experiment(_) => cmd::companion::exec(),
        Command::Worker(a) => auv_train_args::run_worker(&a)
            .map(|_| ())
            .map_err(Into::into),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Gym(a) => cmd::gym::run(a),
        Command::Plot(a) => auv_plot::cli::plot(&a).map(|_| ()).map_err(Into::into),
        Command::Bench(c) => cmd::bench::run(c),
        Command::Plugin(a) => auv_bridge::cli::plugin(a),
        Command::Replay(a) => auv_bridge::cli::replay(a),
        Command::Agent(a) => auv_agent_cli::run(a),
        Command::Router(a) => auv_bridge::router::run(&a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(1)
        }
    }
}
