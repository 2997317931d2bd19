//! The arguments of the commands that train: `auv train`, `auv experiment`, `auv bench train`
//! and `auv bench policy`. They live apart from `auv-agents` so that the everyday `auv` binary,
//! which does not link libtorch, parses them (real `--help`, errors before anything starts) and
//! then runs the `auv-train` companion, which parses the same arguments again.

use clap::{Args, Subcommand};
use std::path::PathBuf;

/// Hyper-parameter overrides shared by `train` and `bench train`.
#[derive(Debug, Clone, Args)]
pub struct ConfigArgs {
    /// Algorithm preset: cpm-lstm-ppo, lstm-ppo or cpm-lstm-ppo+; or a baseline: dqn, trpo
    /// (the paper's), dqn+ or trpo+ (with the rich observation, the shield and demonstrations).
    #[arg(long, default_value = "cpm-lstm-ppo+")]
    pub algo: String,
    /// TOML file of hyper-parameter overrides (keys as in the run's config.json).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// One override, `key=value` (TOML value syntax); repeatable, applied after --config.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Number of environments stepped together.
    #[arg(long)]
    pub envs: Option<usize>,
    /// `paper`: train in the paper's one fixed scene (`world.fixed_phase = true`, before the
    /// --set overrides); `held-out` (default): obstacle phases seeded per episode.
    #[arg(long, value_enum, default_value_t = auv_bridge::eval::Protocol::HeldOut)]
    pub protocol: auv_bridge::eval::Protocol,
}

/// `auv train`: recurrent PPO on a scene.
#[derive(Debug, Clone, Args)]
pub struct TrainArgs {
    #[command(flatten)]
    pub cfg: ConfigArgs,
    /// Scene name or path to a scene file.
    #[arg(long, default_value = "multi-dynamic")]
    pub scene: String,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Run directory (logs, checkpoints, config).
    #[arg(long, required_unless_present = "resume")]
    pub out: Option<PathBuf>,
    /// Total environment steps.
    #[arg(long, default_value_t = 1_000_000)]
    pub steps: u64,
    /// Continue the interrupted run in this directory from its newest checkpoint.
    #[arg(long, conflicts_with_all = ["init", "out"])]
    pub resume: Option<PathBuf>,
    /// Initialise weights from this checkpoint or run directory (transfer learning).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Print the final report as JSON.
    #[arg(long)]
    pub json: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Step the environments over this bus (iceoryx2, zenoh or in-process): the plugins run as
    /// peers (see `--peers`) and the learner is the lockstep master. The same seed trains the
    /// same policy as without it. PPO only.
    #[arg(long)]
    pub bus: Option<auv_bridge::bus::BusKind>,
    /// With --bus: the plugins' grouping into peers, `per-plugin`, `sim-group` or explicit
    /// (`vehicle+obstacles+sonar,cpm,reward,observation`).
    #[arg(long, default_value = "sim-group", value_parser = auv_bridge::cli::parse_peers, requires = "bus")]
    pub peers: auv_bridge::peer::Layout,
    /// With --bus: host the peers as threads of this process, each with its own session or
    /// node, instead of as processes (both take any configuration: processes get it as
    /// `--world-json`).
    #[arg(long, requires = "bus")]
    pub peer_threads: bool,
    /// Collect the rollouts in this many `auv worker` processes on this host instead of in
    /// process (the learner and workers meet over Zenoh on loopback). `--envs` stays the total:
    /// `--envs 4 --workers 2` trains the same bytes as `--envs 4`. PPO only.
    #[arg(long, conflicts_with = "bus", value_parser = clap::value_parser!(u32).range(1..=64))]
    pub workers: Option<u32>,
    /// Each environment's step takes at least this long (milliseconds): a stand-in for a heavy
    /// simulator or a vehicle in the loop, to measure distributed collection. PPO only.
    #[arg(long, default_value_t = 0.0)]
    pub env_step_delay_ms: f64,
}

/// `auv bench distributed`: PPO training with rollouts from 1, 2, 4 ... worker processes on
/// this host, beside in-process training, on the same configuration.
#[derive(Debug, Clone, Args)]
pub struct BenchDistributedArgs {
    #[command(flatten)]
    pub cfg: ConfigArgs,
    #[arg(long, default_value = "multi-dynamic")]
    pub scene: String,
    /// Worker counts to measure (comma-separated); each splits the `--envs` environments.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4")]
    pub workers: Vec<usize>,
    /// Timed updates per row (after one untimed warm-up update).
    #[arg(long, default_value_t = 4)]
    pub updates: usize,
    /// Each environment's step takes at least this long (ms): a slow simulator or vehicle.
    #[arg(long, default_value_t = 0.0)]
    pub env_step_delay_ms: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long)]
    pub json: bool,
}

/// Where the learner and the workers of a distributed run meet: Zenoh endpoints, or a config
/// file (a client of a router, with TLS: `bridge/zenoh-client.json5`).
#[derive(Debug, Clone, Args)]
pub struct MeshArgs {
    /// The run's name: its keys are `auv/<NAME>/train/...`. Learner and workers must agree.
    #[arg(long, default_value = "train")]
    pub name: String,
    /// Zenoh endpoints to listen on, e.g. `tcp/0.0.0.0:7447` (repeatable).
    #[arg(long)]
    pub listen: Vec<String>,
    /// Zenoh endpoints to connect to: a router, or the learner (repeatable).
    #[arg(long)]
    pub connect: Vec<String>,
    /// A Zenoh JSON5 config (mode, TLS, ...); --listen and --connect apply on top of it.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
}

impl MeshArgs {
    pub fn zenoh(&self) -> auv_bridge::bus::zenoh_bus::ZenohOptions {
        auv_bridge::bus::zenoh_bus::ZenohOptions {
            config_file: self.zenoh_config.clone(),
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            no_gossip: false,
        }
    }
}

/// `auv learner`: the optimiser of a distributed run; rollouts come from `auv worker`s.
#[derive(Debug, Clone, Args)]
pub struct LearnerArgs {
    #[command(flatten)]
    pub train: TrainArgs,
    #[command(flatten)]
    pub mesh: MeshArgs,
    /// Wait for this many workers before each update.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub workers_min: u64,
    /// Seconds a worker has to deliver its rollout once a job is out; one that misses it is
    /// left out of that update.
    #[arg(long, default_value_t = 600.0)]
    pub deadline: f64,
}

/// `auv worker`: hosts environments and collects rollouts for a learner.
#[derive(Debug, Clone, Args)]
pub struct WorkerArgs {
    #[command(flatten)]
    pub mesh: MeshArgs,
    /// Environments this worker hosts.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u64).range(1..=4096))]
    pub envs: u64,
    /// The worker's id (letters, digits, `-`, `_`, `.`); environments are assigned in id
    /// order. Default: `<hostname>-<pid>`.
    #[arg(long)]
    pub id: Option<String>,
    /// Keep serving after the run finishes (until interrupted).
    #[arg(long)]
    pub stay: bool,
    /// Step this worker's environments over this bus (iceoryx2, zenoh or in-process): the
    /// plugins run as peers (see `--peers`) and the worker is their lockstep master. The same
    /// seed collects the same rollouts as without it.
    #[arg(long)]
    pub bus: Option<auv_bridge::bus::BusKind>,
    /// With --bus: the plugins' grouping into peers (as for `auv train --bus`).
    #[arg(long, default_value = "sim-group", value_parser = auv_bridge::cli::parse_peers, requires = "bus")]
    pub peers: auv_bridge::peer::Layout,
    /// With --bus: host the peers as threads of this process instead of as processes.
    #[arg(long, requires = "bus")]
    pub peer_threads: bool,
    /// No progress lines on stderr.
    #[arg(long)]
    pub quiet: bool,
    /// Print the worker's report as JSON when it stops.
    #[arg(long)]
    pub json: bool,
}

impl WorkerArgs {
    /// The options of [`auv_rollout::worker::run`].
    pub fn options(&self) -> auv_rollout::worker::WorkerOptions {
        let id = self.id.clone().unwrap_or_else(|| {
            let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
                .map(|h| h.trim().to_string())
                .unwrap_or_else(|_| "worker".into());
            let host: String = host
                .chars()
                .map(|c| {
                    if c.is_ascii_alphanumeric() || c == '-' {
                        c
                    } else {
                        '-'
                    }
                })
                .collect();
            format!("{host}-{}", std::process::id())
        });
        auv_rollout::worker::WorkerOptions {
            name: self.mesh.name.clone(),
            id,
            envs: self.envs as usize,
            zenoh: self.mesh.zenoh(),
            stay: self.stay,
            verbose: !self.quiet,
            bus: self.bus.map(|kind| auv_rollout::bus::TrainBus {
                kind,
                peers: self.peers.clone(),
                threads: self.peer_threads,
                exe: None,
            }),
        }
    }
}

/// Runs `auv worker` until the run it serves finishes (or Ctrl-C).
pub fn run_worker(
    args: &WorkerArgs,
) -> Result<auv_rollout::worker::WorkerReport, auv_rollout::Error> {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let report = auv_rollout::worker::run(&args.options(), stop)?;
    if args.json {
        println!("{}", serde_json::to_string(&report).unwrap_or_default());
    }
    Ok(report)
}

/// `auv bench train`: end-to-end training throughput.
#[derive(Debug, Clone, Args)]
pub struct BenchTrainArgs {
    #[command(flatten)]
    pub cfg: ConfigArgs,
    #[arg(long, default_value = "multi-dynamic")]
    pub scene: String,
    /// PPO updates to time (each = one rollout + its epochs).
    #[arg(long, default_value_t = 3)]
    pub updates: usize,
    /// dqn and trpo: environment steps to time (a real training run into a temporary folder,
    /// past DQN's learning start).
    #[arg(long, default_value_t = 40_960)]
    pub baseline_steps: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long)]
    pub json: bool,
}

/// `auv experiment`.
#[derive(Debug, Clone, Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct ExperimentArgs {
    #[command(subcommand)]
    pub command: Option<ExperimentCommand>,
    /// Experiment name (a file `experiments/NAME.toml`) or a path to an experiment file.
    #[arg(required = true)]
    pub name: Option<String>,
    /// The tiny budget of the file's [smoke] section (what CI runs).
    #[arg(long, conflicts_with_all = ["seeds", "steps", "eval_episodes"])]
    pub smoke: bool,
    /// A reduced budget: these training seeds instead of the file's (e.g. 0 or 0,1).
    #[arg(long, value_delimiter = ',')]
    pub seeds: Option<Vec<u64>>,
    /// A reduced budget: training steps per run instead of the file's.
    #[arg(long)]
    pub steps: Option<u64>,
    /// A reduced budget: episodes per evaluation instead of the file's.
    #[arg(long)]
    pub eval_episodes: Option<u64>,
    /// Output root; the experiment writes to OUT/NAME (default runs/experiments,
    /// runs/experiments-smoke with --smoke, runs/experiments-budget/<budget> with a reduced
    /// budget).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the steps and whether each would run, resume or be skipped; run nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// No progress display.
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, Clone, Subcommand)]
pub enum ExperimentCommand {
    /// The experiment files shipped in experiments/.
    List,
}

/// `auv bench policy`.
#[derive(Debug, Clone, Args)]
pub struct PolicyBenchArgs {
    /// Checkpoint directories to time (any algorithm).
    #[arg(
        long = "checkpoint",
        value_name = "DIR",
        default_values = ["models/cpm-lstm-ppo-plus_multi-dynamic", "models/dqn_multi-dynamic_seed0"]
    )]
    pub checkpoints: Vec<PathBuf>,
    /// Decisions timed one by one at batch 1.
    #[arg(long, default_value_t = 20_000)]
    pub decisions: usize,
    /// Batch sizes whose throughput is measured.
    #[arg(long, value_delimiter = ',', default_values_t = [16, 64])]
    pub batches: Vec<usize>,
    /// Seconds of stepping per path and batch size for the throughput.
    #[arg(long, default_value_t = 1.0)]
    pub seconds: f64,
    #[arg(long)]
    pub json: bool,
}
