//! The agents' part of the `auv` command line: clap argument structs and their entry points,
//! so the binary only dispatches.

use crate::checkpoint::{Checkpoint, CheckpointPolicy};
use crate::config::PpoConfig;
use crate::error::{AgentError, Result};
use crate::plot::{self, RecordFile};
use crate::train::{self, load_scene, TrainOptions};
use auv_bridge::env::InProcessEnv;
use auv_bridge::episode::record_episode;
use auv_bridge::eval::{run_episodes, EpisodeResult, EvalSummary, Policy, ScriptedPolicy};
use auv_bridge::SimConfig;
use auv_plugins::policy::ScriptedKind;
use auv_plugins::seed::episode_seed;
use clap::{Args, Subcommand};
use serde::Serialize;
use std::path::{Path, PathBuf};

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
}

impl ConfigArgs {
    pub fn resolve(&self) -> Result<PpoConfig> {
        let mut cfg = PpoConfig::preset(&self.algo)?;
        if let Some(p) = &self.config {
            let text = std::fs::read_to_string(p).map_err(|e| AgentError::io(p, e))?;
            cfg = cfg.merge_toml(&text, &p.display().to_string())?;
        }
        for kv in &self.set {
            cfg = cfg.set(kv)?;
        }
        if let Some(e) = self.envs {
            cfg.envs = e;
        }
        cfg.algo = self.algo.clone();
        cfg.validate()?;
        Ok(cfg)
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
    /// node, instead of as processes (any configuration; processes need one their flags carry).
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
    let report = if crate::baseline::is_baseline_algo(&args.cfg.algo) {
        if args.bus.is_some() {
            return Err(AgentError::Other(format!(
                "--bus trains PPO only; {} steps its environments in process",
                args.cfg.algo
            )));
        }
        let c = &args.cfg;
        crate::baseline::train(&c.algo, c.config.as_deref(), &c.set, c.envs, &opts)?
    } else {
        train::train(args.cfg.resolve()?, &opts)?
    };
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).unwrap_or_default()
        );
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
    let r = if crate::baseline::is_baseline_algo(&args.cfg.algo) {
        bench_baseline(args)?
    } else {
        train::bench(args.cfg.resolve()?, &args.scene, args.seed, args.updates)?
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&r).unwrap_or_default());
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
fn bench_baseline(args: &BenchTrainArgs) -> Result<train::BenchReport> {
    let out = std::env::temp_dir().join(format!(
        "auv-bench-{}-{}-{}",
        args.cfg.algo,
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0)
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
    let c = &args.cfg;
    let report = crate::baseline::train(&c.algo, c.config.as_deref(), &c.set, c.envs, &opts);
    let config = std::fs::read_to_string(out.join("config.json")).unwrap_or_default();
    let _ = std::fs::remove_dir_all(&out);
    let r = report?;
    let config: serde_json::Value = serde_json::from_str(&config).unwrap_or_default();
    let field = |k: &str| config["config"][k].as_u64();
    let (rs, us) = (r.rollout_s, r.update_s);
    Ok(train::BenchReport {
        algo: r.algo,
        scene: r.scene,
        envs: field("envs").unwrap_or(0) as usize,
        rollout_steps: field("rollout_steps").map(|n| n as usize),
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
        torch_threads: field("torch_threads").unwrap_or(1) as usize,
    })
}

/// The environment and policy `auv eval --checkpoint` runs: the checkpoint's own observation,
/// shield and reward settings on `scene` (default: the scene it was trained on).
pub fn checkpoint_eval_setup(
    checkpoint: &Path,
    scene: Option<&str>,
    envs: usize,
    stochastic: bool,
) -> Result<(SimConfig, CheckpointPolicy)> {
    let ck = Checkpoint::load(checkpoint)?;
    let scene = load_scene(scene.unwrap_or(&ck.meta.scene))?;
    let sim = ck.sim_config(scene);
    Ok((sim, ck.into_policy(envs.max(1), stochastic)))
}

/// Evaluates a checkpoint over `episodes` episodes with seeds `episode_seed(seed, j)`.
pub fn eval_checkpoint(
    checkpoint: &Path,
    scene: Option<&str>,
    episodes: u64,
    seed: u64,
    envs: usize,
    stochastic: bool,
    fixed_phase: bool,
) -> Result<(EvalSummary, Vec<EpisodeResult>)> {
    if crate::baseline::is_checkpoint(checkpoint) {
        let (s, r, _, _) = crate::baseline::eval_checkpoint(
            checkpoint,
            scene,
            episodes,
            seed,
            envs,
            stochastic,
            fixed_phase,
        )?;
        return Ok((s, r));
    }
    let (mut sim, mut policy) = checkpoint_eval_setup(checkpoint, scene, envs, stochastic)?;
    sim.scene.fixed_phase |= fixed_phase;
    let min_steps = sim.scene.min_steps();
    let mut env = InProcessEnv::new(sim, envs.max(1));
    let results = run_episodes(&mut env, &mut policy, episodes, seed, |_| {})?;
    Ok((EvalSummary::from_results(&results, min_steps), results))
}

/// Arguments of an evaluation of a checkpoint (for `auv eval --checkpoint`).
#[derive(Debug, Clone, Args)]
pub struct EvalCheckpointArgs {
    #[arg(long, required_unless_present = "policy")]
    pub checkpoint: Option<PathBuf>,
    /// A scripted policy instead (greedy, cpm-greedy, random); needs --scene.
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
    let baseline_ck = args
        .checkpoint
        .as_ref()
        .filter(|c| crate::baseline::is_checkpoint(c));
    let (summary, policy, scene) = if let Some(ck) = baseline_ck {
        let (s, _, algo, scene) = crate::baseline::eval_checkpoint(
            ck,
            args.scene.as_deref(),
            args.episodes,
            args.seed,
            args.envs,
            args.stochastic,
            args.fixed_phase,
        )?;
        (s, algo, scene)
    } else if let Some(ck) = &args.checkpoint {
        let meta = crate::checkpoint::read_meta(&crate::checkpoint::resolve(ck)?)?;
        let (summary, _) = eval_checkpoint(
            ck,
            args.scene.as_deref(),
            args.episodes,
            args.seed,
            args.envs,
            args.stochastic,
            args.fixed_phase,
        )?;
        (
            summary,
            meta.config.algo.clone(),
            args.scene.clone().unwrap_or(meta.scene),
        )
    } else {
        let name = args.policy.clone().unwrap_or_default();
        let scene_name = args
            .scene
            .clone()
            .ok_or_else(|| AgentError::Other("--policy needs --scene".into()))?;
        let mut sim = SimConfig::new(load_scene(&scene_name)?);
        sim.cpm.action_conditioned = true;
        sim.scene.fixed_phase |= args.fixed_phase;
        let min_steps = sim.scene.min_steps();
        let mut pol: Box<dyn Policy> = if name == "shield-greedy" {
            sim.obs.shield = true;
            Box::new(crate::bc::ShieldGreedy::new(&sim))
        } else {
            let kind: ScriptedKind = name.parse().map_err(AgentError::Other)?;
            Box::new(ScriptedPolicy::new(kind, &sim, args.envs.max(1)).map_err(AgentError::Other)?)
        };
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
        println!(
            "{}",
            serde_json::to_string_pretty(&report).unwrap_or_default()
        );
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
    /// ...or a scripted policy (greedy, cpm-greedy, random)...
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
    let seed = episode_seed(a.seed, a.episode);
    let (rec, world, label) = if let Some(path) = &a.record {
        let scene = load_scene(
            a.scene
                .as_deref()
                .ok_or_else(|| AgentError::Other("--record needs --scene".into()))?,
        )?;
        let text = std::fs::read_to_string(path).map_err(|e| AgentError::io(path, e))?;
        let rec: RecordFile = serde_json::from_str(&text)
            .map_err(|e| AgentError::Other(format!("{}: {e}", path.display())))?;
        (rec, scene.world, path.display().to_string())
    } else {
        let (sim, mut policy, label): (SimConfig, Box<dyn Policy>, String) = if let Some(ck) = a
            .checkpoint
            .as_ref()
            .filter(|c| crate::baseline::is_checkpoint(c))
        {
            let (sim, pol, _, _) =
                crate::baseline::eval_setup(ck, a.scene.as_deref(), a.stochastic)?;
            (sim, Box::new(pol), ck.display().to_string())
        } else if let Some(ck) = &a.checkpoint {
            let (sim, pol) = checkpoint_eval_setup(ck, a.scene.as_deref(), 1, a.stochastic)?;
            (sim, Box::new(pol), ck.display().to_string())
        } else {
            let name = a.policy.as_deref().ok_or_else(|| {
                AgentError::Other("give --checkpoint, --policy or --record".into())
            })?;
            let kind: ScriptedKind = name.parse().map_err(AgentError::Other)?;
            let scene = load_scene(
                a.scene
                    .as_deref()
                    .ok_or_else(|| AgentError::Other("--policy needs --scene".into()))?,
            )?;
            let mut sim = SimConfig::new(scene);
            sim.cpm.action_conditioned = true;
            let pol = ScriptedPolicy::new(kind, &sim, 1).map_err(AgentError::Other)?;
            (sim, Box::new(pol), name.to_string())
        };
        let r = record_episode(&sim, seed, policy.as_mut(), true)?;
        let rec: RecordFile = serde_json::from_value(
            serde_json::to_value(&r).map_err(|e| AgentError::Other(e.to_string()))?,
        )
        .map_err(|e| AgentError::Other(e.to_string()))?;
        (rec, sim.scene.world, label)
    };
    let w = (world.min, world.max);
    let w = ([w.0[0], w.0[1], w.0[2]], [w.1[0], w.1[1], w.1[2]]);
    let title = format!("{label}: {} in {} steps", rec.outcome, rec.steps);
    plot::plot_path(&rec, w, &a.out, &a.name, &title)
}
