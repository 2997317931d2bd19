//! The agents' part of the `auv` command line: clap argument structs and their entry points,
//! so the binary only dispatches.

use crate::algo::{self, AlgoConfig};
use crate::error::{AgentError, Result};
use crate::plot::{self, PathSource};
use crate::run::{load_scene, TrainOptions};
use crate::train;
use auv_bridge::env::InProcessEnv;
use auv_bridge::eval::{policy_by_name, prepare_world, run_episodes, EvalSummary};
use auv_bridge::SimConfig;
use clap::{Args, Subcommand};
use serde::Serialize;
use std::path::PathBuf;

/// Prints `v` as pretty JSON (`--json`).
fn write_stdout_json(v: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(|e| AgentError::json("stdout", e))?;
    println!("{text}");
    Ok(())
}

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

impl ConfigArgs {
    pub fn resolve(&self) -> Result<AlgoConfig> {
        let mut sets: Vec<String> = self
            .protocol
            .train_sets()
            .iter()
            .map(|s| s.to_string())
            .collect();
        sets.extend(self.set.iter().cloned());
        AlgoConfig::resolve(&self.algo, self.config.as_deref(), &sets, self.envs)
    }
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
}

pub fn train(args: &TrainArgs) -> Result<train::TrainReport> {
    let out = args
        .resume
        .clone()
        .or_else(|| args.out.clone())
        .ok_or_else(|| AgentError::Other("--out is required".into()))?;
    let opts = TrainOptions {
        scene: args.scene.clone(),
        seed: args.seed,
        out,
        total_steps: args.steps,
        resume: args.resume.is_some(),
        init: args.init.clone(),
        progress: !args.quiet,
        bus: args.bus.map(|kind| train::TrainBus {
            kind,
            peers: args.peers.clone(),
            threads: args.peer_threads,
            exe: None,
        }),
    };
    let report = args.cfg.resolve()?.train(&opts)?;
    if args.json {
        write_stdout_json(&report)?;
    } else {
        println!(
            "trained {} steps ({} updates, {} episodes) in {:.1} s, {:.0} env-steps/s; checkpoint {}",
            report.global_step,
            report.updates,
            report.episodes,
            report.wall_s,
            report.env_steps_per_s,
            report.final_checkpoint.display()
        );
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

pub fn bench_train(args: &BenchTrainArgs) -> Result<train::BenchReport> {
    let r = match args.cfg.resolve()? {
        AlgoConfig::Ppo(cfg) => train::bench(cfg, &args.scene, args.seed, args.updates)?,
        baseline => bench_baseline(&baseline, args)?,
    };
    if args.json {
        write_stdout_json(&r)?;
    } else {
        println!(
            "{}: {:.0} env-steps/s ({} steps in {:.2} s; rollout {:.2} s = {:.0} %, update {:.2} s)",
            r.algo,
            r.env_steps_per_s,
            r.env_steps,
            r.wall_s,
            r.rollout_s,
            100.0 * r.rollout_fraction,
            r.update_s
        );
    }
    Ok(r)
}

/// A baseline's throughput: a short real training run, timed by the trainer itself.
fn bench_baseline(cfg: &AlgoConfig, args: &BenchTrainArgs) -> Result<train::BenchReport> {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_err(|e| AgentError::Other(format!("system clock before 1970: {e}")))?
        .subsec_nanos();
    let out = std::env::temp_dir().join(format!(
        "auv-bench-{}-{}-{nanos}",
        args.cfg.algo,
        std::process::id(),
    ));
    let opts = TrainOptions {
        scene: args.scene.clone(),
        seed: args.seed,
        out: out.clone(),
        total_steps: args.baseline_steps,
        resume: false,
        init: None,
        progress: false,
        bus: None,
    };
    let report = cfg.train(&opts);
    // The run directory is scratch; a failed run's error is the one to report.
    let cleanup = std::fs::remove_dir_all(&out).map_err(|e| AgentError::io(&out, e));
    let r = report?;
    cleanup?;
    let (rs, us) = (r.rollout_s, r.update_s);
    Ok(train::BenchReport {
        algo: r.algo,
        scene: r.scene,
        envs: cfg.envs(),
        rollout_steps: cfg.rollout_steps(),
        minibatch: None,
        epochs: None,
        updates: r.updates as usize,
        env_steps: r.global_step,
        wall_s: r.wall_s,
        env_steps_per_s: r.env_steps_per_s,
        rollout_s: rs,
        update_s: us,
        rollout_fraction: rs / (rs + us).max(1e-12),
        rollout_env_steps_per_s: r.global_step as f64 / rs.max(1e-12),
        torch_threads: cfg.torch_threads(),
    })
}

pub use crate::algo::eval_checkpoint;

/// Arguments of an evaluation through tch (the `agents` example; `auv eval --checkpoint` runs
/// `auv_policy::eval` instead).
#[derive(Debug, Clone, Args)]
pub struct EvalCheckpointArgs {
    #[arg(long, required_unless_present = "policy")]
    pub checkpoint: Option<PathBuf>,
    /// A scripted policy instead (greedy, cpm-greedy, random, shield-greedy, cpm-lookahead or
    /// oracle); needs --scene.
    #[arg(long, conflicts_with = "checkpoint")]
    pub policy: Option<String>,
    /// Scene (default: the one the checkpoint was trained on).
    #[arg(long)]
    pub scene: Option<String>,
    #[arg(long, default_value_t = 1000)]
    pub episodes: u64,
    /// Base seed of the evaluation episodes (training episodes use a disjoint derivation).
    #[arg(long, default_value_t = 1_000_003)]
    pub seed: u64,
    #[arg(long, default_value_t = 8)]
    pub envs: usize,
    /// Sample actions instead of taking the argmax.
    #[arg(long)]
    pub stochastic: bool,
    #[arg(long)]
    pub fixed_phase: bool,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub policy: String,
    pub checkpoint: Option<PathBuf>,
    pub scene: String,
    pub seed: u64,
    pub stochastic: bool,
    pub fixed_phase: bool,
    pub wall_s: f64,
    #[serde(flatten)]
    pub summary: EvalSummary,
}

pub fn eval(args: &EvalCheckpointArgs) -> Result<EvalReport> {
    let t = std::time::Instant::now();
    let (summary, policy, scene) = if let Some(ck) = &args.checkpoint {
        let setup = algo::eval_setup(ck, args.scene.as_deref(), args.envs, args.stochastic)?;
        let (algo, scene) = (setup.algo.clone(), setup.scene.clone());
        let (s, _) = algo::evaluate(setup, args.episodes, args.seed, args.envs, args.fixed_phase)?;
        (s, algo, scene)
    } else {
        let name = args
            .policy
            .clone()
            .ok_or_else(|| AgentError::Other("give --checkpoint or --policy".into()))?;
        let scene_name = args
            .scene
            .clone()
            .ok_or_else(|| AgentError::Other("--policy needs --scene".into()))?;
        let mut sim = SimConfig::new(load_scene(&scene_name)?);
        sim.cpm.action_conditioned = true;
        sim.scene.fixed_phase |= args.fixed_phase;
        prepare_world(&name, &mut sim).map_err(AgentError::policy("--policy"))?;
        let min_steps = sim.scene.min_steps();
        let mut pol = policy_by_name(&name, &sim, args.envs.max(1))
            .map_err(AgentError::policy("--policy"))?;
        let mut env = InProcessEnv::new(sim, args.envs.max(1));
        let results = run_episodes(&mut env, pol.as_mut(), args.episodes, args.seed, |_| {})?;
        (
            EvalSummary::from_results(&results, min_steps),
            name,
            scene_name,
        )
    };
    let report = EvalReport {
        policy,
        checkpoint: args.checkpoint.clone(),
        scene,
        seed: args.seed,
        stochastic: args.stochastic,
        fixed_phase: args.fixed_phase,
        wall_s: t.elapsed().as_secs_f64(),
        summary,
    };
    if args.json {
        write_stdout_json(&report)?;
    } else {
        let s = &report.summary;
        println!(
            "{} on {}: {}/{} success ({:.2} %, 95 % CI {:.2}-{:.2}), collision {}, out of bounds {}, time limit {}, avg steps {}, path efficiency {}",
            report.policy,
            report.scene,
            s.success,
            s.episodes,
            100.0 * s.success_rate,
            100.0 * s.ci95[0],
            100.0 * s.ci95[1],
            s.collision,
            s.out_of_bounds,
            s.time_limit,
            s.avg_steps_success.map(|a| format!("{a:.1}")).unwrap_or("-".into()),
            s.path_efficiency.map(|a| format!("{a:.3}")).unwrap_or("-".into()),
        );
    }
    Ok(report)
}

/// `auv plot RUN_DIR... --out DIR` or `auv plot path ...`.
#[derive(Debug, Clone, Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct PlotArgs {
    #[command(subcommand)]
    pub command: Option<PlotCommand>,
    /// Run directories to overlay (each holds episodes.jsonl).
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    #[arg(long, default_value = "plots")]
    pub out: PathBuf,
}

#[derive(Debug, Clone, Subcommand)]
pub enum PlotCommand {
    /// 3D path diagram of one episode with the obstacles' tracks.
    Path(PlotPathArgs),
}

#[derive(Debug, Clone, Args)]
pub struct PlotPathArgs {
    /// Policy from a checkpoint (or run directory)...
    #[arg(long, conflicts_with_all = ["policy", "record"])]
    pub checkpoint: Option<PathBuf>,
    /// ...or a scripted policy (greedy, cpm-greedy, random, shield-greedy, cpm-lookahead or
    /// oracle)...
    #[arg(long, conflicts_with = "record")]
    pub policy: Option<String>,
    /// ...or an episode recorded as JSON (`EpisodeRecord`).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Scene (default: the checkpoint's; required with --policy or --record).
    #[arg(long)]
    pub scene: Option<String>,
    /// Base seed and episode index: the episode seed is `episode_seed(seed, episode)`.
    #[arg(long, default_value_t = 1_000_003)]
    pub seed: u64,
    #[arg(long, default_value_t = 0)]
    pub episode: u64,
    #[arg(long)]
    pub stochastic: bool,
    #[arg(long, default_value = "plots")]
    pub out: PathBuf,
    /// File stem of the figure.
    #[arg(long, default_value = "path")]
    pub name: String,
}

pub fn plot(args: &PlotArgs) -> Result<Vec<PathBuf>> {
    let files = match &args.command {
        Some(PlotCommand::Path(p)) => plot_path(p)?,
        None => plot::plot_runs(&args.runs, &args.out)?,
    };
    for f in &files {
        println!("{}", f.display());
    }
    Ok(files)
}

fn plot_path(a: &PlotPathArgs) -> Result<Vec<PathBuf>> {
    let source = match (&a.checkpoint, &a.policy, &a.record) {
        (Some(ck), _, _) => PathSource::Checkpoint(ck),
        (_, Some(p), _) => PathSource::Policy(p),
        (_, _, Some(r)) => PathSource::Record(r),
        _ => {
            return Err(AgentError::Other(
                "give --checkpoint, --policy or --record".into(),
            ))
        }
    };
    plot::plot_episode_path(&plot::PathFigure {
        source,
        scene: a.scene.as_deref(),
        seed: a.seed,
        episode: a.episode,
        stochastic: a.stochastic,
        out: &a.out,
        name: &a.name,
    })
}
