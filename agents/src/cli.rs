//! The entry points of the commands that train (`auv-train`'s), and a checkpoint evaluation
//! through tch. Their argument structs are `auv-train-args`', which `auv` parses without
//! libtorch.

use crate::algo::{self, AlgoConfig};
use crate::error::{AgentError, Result};
use crate::run::{load_scene, TrainOptions};
use crate::train;
use auv_bridge::env::InProcessEnv;
use auv_bridge::eval::{policy_by_name, prepare_world, run_episodes, EvalSummary};
use auv_bridge::SimConfig;
pub use auv_train_args::{BenchTrainArgs, ConfigArgs, LearnerArgs, TrainArgs};
use clap::Args;
use serde::Serialize;
use std::path::PathBuf;

/// Prints `v` as pretty JSON (`--json`).
fn write_stdout_json(v: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(|e| AgentError::json("stdout", e))?;
    println!("{text}");
    Ok(())
}

/// The configuration `args` name: the preset, then the protocol's settings, then --config and
/// the --set overrides.
pub fn resolve(args: &ConfigArgs) -> Result<AlgoConfig> {
    let sets = args.protocol.with_sets(&args.set);
    AlgoConfig::resolve(&args.algo, args.config.as_deref(), &sets, args.envs)
}

pub fn train(args: &TrainArgs) -> Result<train::TrainReport> {
    let distributed = args.workers.map(|n| crate::run::Distributed {
        pool: auv_rollout::link::PoolOptions {
            name: format!("train-{}", std::process::id()),
            zenoh: Default::default(),
            workers_min: n as usize,
            deadline: std::time::Duration::from_secs(600),
            verbose: !args.quiet,
        },
        spawn: n as usize,
        worker_exe: None,
    });
    train_with(args, distributed)
}

/// `--env-step-delay-ms` as a duration.
fn step_delay(ms: f64) -> Result<std::time::Duration> {
    if !(ms.is_finite() && ms >= 0.0) {
        return Err(AgentError::Other(format!(
            "--env-step-delay-ms {ms}: give a number of milliseconds ≥ 0"
        )));
    }
    Ok(std::time::Duration::from_secs_f64(ms / 1000.0))
}

/// Where `auv learner` listens when given no endpoint: this host only.
pub const DEFAULT_LEARNER_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// `auv learner`: `train` with its rollouts from workers that join over Zenoh.
pub fn learner(args: &LearnerArgs) -> Result<train::TrainReport> {
    if !(args.deadline.is_finite() && args.deadline > 0.0) {
        return Err(AgentError::Other(format!(
            "--deadline {}: give a positive number of seconds",
            args.deadline
        )));
    }
    let mut zenoh = args.mesh.zenoh();
    if zenoh.listen.is_empty() && zenoh.connect.is_empty() && zenoh.config_file.is_none() {
        zenoh.listen = vec![DEFAULT_LEARNER_ENDPOINT.to_string()];
        eprintln!(
            "learner: listening on {DEFAULT_LEARNER_ENDPOINT} (give --listen for other hosts)"
        );
    }
    let distributed = crate::run::Distributed {
        pool: auv_rollout::link::PoolOptions {
            name: args.mesh.name.clone(),
            zenoh,
            workers_min: args.workers_min as usize,
            deadline: std::time::Duration::from_secs_f64(args.deadline),
            // Joins, departures and waits are rare and matter: said even with --quiet.
            verbose: true,
        },
        spawn: args.train.workers.unwrap_or(0) as usize,
        worker_exe: None,
    };
    train_with(&args.train, Some(distributed))
}

fn train_with(
    args: &TrainArgs,
    distributed: Option<crate::run::Distributed>,
) -> Result<train::TrainReport> {
    let step_delay = step_delay(args.env_step_delay_ms)?;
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
        distributed,
        step_delay,
    };
    let report = resolve(&args.cfg)?.train(&opts)?;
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

pub fn bench_distributed(
    args: &auv_train_args::BenchDistributedArgs,
) -> Result<train::DistributedBenchReport> {
    let AlgoConfig::Ppo(cfg) = resolve(&args.cfg)? else {
        return Err(AgentError::Other(
            "bench distributed measures PPO; choose a PPO --algo".into(),
        ));
    };
    let step_delay = step_delay(args.env_step_delay_ms)?;
    if let Some(w) = args.workers.iter().find(|&&w| w == 0 || w > cfg.envs) {
        return Err(AgentError::Other(format!(
            "--workers {w}: each worker needs at least one of the {} environments",
            cfg.envs
        )));
    }
    let r = train::bench_distributed(
        cfg,
        &args.scene,
        args.seed,
        args.updates,
        &args.workers,
        step_delay,
    )?;
    if args.json {
        write_stdout_json(&r)?;
    } else {
        println!(
            "{} on {}, {} envs, step delay {} ms",
            r.algo, r.scene, r.envs, r.env_step_delay_ms
        );
        for row in &r.rows {
            println!(
                "{:>10} {:>2} workers: {:>8.0} env-steps/s end to end ({:.2} x in process), \
                 collection {:>8.0}/s, update {:>8.0}/s",
                row.mode,
                row.workers,
                row.env_steps_per_s,
                row.vs_in_process,
                row.collect_env_steps_per_s,
                row.update_env_steps_per_s
            );
        }
    }
    Ok(r)
}

pub fn bench_train(args: &BenchTrainArgs) -> Result<train::BenchReport> {
    let r = match resolve(&args.cfg)? {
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
    let opts = TrainOptions::fresh(&args.scene, args.seed, out.clone(), args.baseline_steps);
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
