//! A PPO training run: behaviour cloning, checkpoints, resume and transfer, in the run
//! directory of [`crate::run`]; and PPO's throughput bench.

use crate::checkpoint::{self, Meta};
use crate::config::PpoConfig;
use crate::error::{AgentError, Result};
use crate::ppo::{Agent, Learner, UpdateStats};
use crate::run::{self, Distributed, LocalWorkers, RunLogs, UpdateLine};
pub use crate::run::{load_scene, TrainBus, TrainOptions, TrainReport};
use auv_bridge::env::InProcessEnv;
use auv_plugins::observation::OBS_LAYOUT_VERSION;
use auv_rollout::link::WorkerPool;
use auv_rollout::slow::SlowEnv;
use auv_rollout::wire::RunSpec;
use auv_rollout::{LocalEnvs, RolloutSource};
use serde::Serialize;
use std::time::Instant;

/// One line of a PPO run's `updates.jsonl`.
pub type UpdateLog = UpdateLine<UpdateStats>;

/// Trains `cfg` (ignored on resume, where the run's own configuration is used).
pub fn train(cfg: PpoConfig, opts: &TrainOptions) -> Result<TrainReport> {
    let out = &opts.out;
    let resume_from =
        if opts.resume {
            Some(checkpoint::resolve(out).map_err(|_| {
                AgentError::ckpt(out, "--resume: no checkpoint in this run directory")
            })?)
        } else {
            None
        };
    let (cfg, scene_name, seed, meta) = match &resume_from {
        Some(dir) => {
            let m = checkpoint::read_meta(dir)?;
            (m.config.clone(), m.scene.clone(), m.seed, Some(m))
        }
        None => {
            run::refuse_existing_run(out, true)?;
            (cfg, opts.scene.clone(), opts.seed, None)
        }
    };
    cfg.validate()?;
    tch::set_num_threads(cfg.torch_threads as i32);
    let scene = load_scene(&scene_name)?;
    let sim = cfg.sim_config(scene);
    sim.validate()
        .map_err(|e| AgentError::Other(e.to_string()))?;
    let obs_len = sim.obs.len();
    std::fs::create_dir_all(out).map_err(|e| AgentError::io(out, e))?;

    let mut agent = Agent::new(&cfg, obs_len, seed);
    if let (Some(dir), Some(m)) = (&resume_from, &meta) {
        checkpoint::load_weights(dir, &mut agent.vs)?;
        agent.obs_norm = m.obs_norm.clone();
    } else if let Some(init) = &opts.init {
        checkpoint::init_from(&mut agent, init)?;
    }
    let mut local_workers = None;
    let source: Box<dyn RolloutSource> = match (&opts.distributed, &opts.bus) {
        (Some(d), _) => {
            let (pool, workers) =
                start_distributed(d, &cfg, &scene_name, seed, obs_len, opts.step_delay)?;
            local_workers = workers;
            Box::new(pool)
        }
        (None, None) => Box::new(LocalEnvs::new(
            SlowEnv::wrap(
                Box::new(InProcessEnv::new(sim.clone(), cfg.envs)),
                opts.step_delay,
            ),
            cfg.clone(),
            seed,
        )),
        (None, Some(bus)) => {
            if opts.progress {
                eprintln!(
                    "environments over {}: peers {} as {}",
                    bus.kind.name(),
                    bus.peers,
                    if bus.hosts_threads() {
                        "threads"
                    } else {
                        "processes"
                    }
                );
            }
            let env = SlowEnv::wrap(Box::new(bus.start(&sim, cfg.envs)?), opts.step_delay);
            Box::new(LocalEnvs::new(env, cfg.clone(), seed))
        }
    };
    let mut learner = Learner::with_source(cfg.clone(), agent, source, seed);
    let mut prior_seconds = 0.0;
    let start = Instant::now();
    if meta.is_none() && opts.init.is_none() && cfg.bc_episodes > 0 {
        if opts.progress {
            eprintln!(
                "behaviour cloning: {} {} episodes, {} epochs",
                cfg.bc_episodes, cfg.bc_teacher, cfg.bc_epochs
            );
        }
        let demos = crate::bc::demos(&sim, &cfg.bc_teacher, cfg.bc_episodes, seed, cfg.envs)?;
        let report = crate::bc::pretrain(&mut learner, &demos, cfg.bc_epochs, cfg.bc_lr, seed)?;
        let rounds = if cfg.dagger_rounds > 0 {
            crate::bc::dagger(
                &mut learner,
                &sim,
                &cfg.bc_teacher,
                demos,
                cfg.dagger_rounds,
                cfg.dagger_episodes,
                cfg.dagger_epochs,
                cfg.bc_lr,
                cfg.dagger_max_replans,
                seed,
                &mut |r| {
                    if opts.progress {
                        eprintln!(
                            "dagger round {}: learner reached the target in {}/{} episodes \
                             (avg {:.0} steps), {} labelled steps, fit accuracy {:.3}",
                            r.round,
                            r.learner_successes,
                            r.episodes,
                            r.learner_avg_steps_success.unwrap_or(f64::NAN),
                            r.labelled_steps,
                            r.bc.final_accuracy
                        );
                    }
                },
            )?
        } else {
            Vec::new()
        };
        #[derive(Serialize)]
        struct BcFile<'a> {
            clone: &'a crate::bc::BcReport,
            dagger: &'a [crate::bc::DaggerRound],
        }
        let p = out.join("bc.json");
        // As a JSON value: its maps are sorted, as bc.json always was.
        let bc = serde_json::to_value(BcFile {
            clone: &report,
            dagger: &rounds,
        })
        .map_err(|e| AgentError::json(&p, e))?;
        run::write_json(&p, &bc)?;
    }
    // A fitted policy keeps the statistics it was fitted to (cloning fits them on the demos).
    learner.obs_norm_frozen = match &meta {
        Some(m) => m.obs_norm_frozen,
        None => cfg.freeze_obs_norm && (opts.init.is_some() || cfg.bc_episodes > 0),
    };
    if let Some(m) = &meta {
        learner.global_step = m.global_step;
        learner.updates = m.updates;
        learner.episodes_started = m.episodes_started;
        learner.episodes_done = m.episodes_done;
        learner.reward_scaler = m.reward_scaler.clone();
        prior_seconds = m.train_seconds;
        // Checkpoints from before the optimiser state was saved resume with fresh moments.
        if let Some(p) = resume_from
            .as_ref()
            .map(|d| d.join(crate::optim::OPTIMIZER_FILE))
            .filter(|p| p.is_file())
        {
            learner.opt.load(&p)?;
        }
    }
    learner.reset_envs()?;

    let effective = run::effective_config(
        &cfg.algo,
        &scene_name,
        seed,
        opts.total_steps,
        opts.init.as_deref(),
        &cfg,
        obs_len,
    )?;
    let mut logs = RunLogs::open(out, &effective, meta.as_ref().map(|m| m.global_step))?;

    let bar = if opts.progress {
        let b = indicatif::ProgressBar::new(opts.total_steps);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} steps {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b.set_position(learner.global_step.min(opts.total_steps));
        b
    } else {
        indicatif::ProgressBar::hidden()
    };

    let (mut rollout_total, mut update_total) = (0.0, 0.0);
    let steps_at_start = learner.global_step;
    let meta_of = |l: &Learner, secs: f64| Meta {
        format: checkpoint::FORMAT.into(),
        version: checkpoint::FORMAT_VERSION,
        obs_layout_version: OBS_LAYOUT_VERSION,
        obs_len,
        scene: scene_name.clone(),
        seed,
        config: l.cfg.clone(),
        obs_norm: l.agent.obs_norm.clone(),
        obs_norm_frozen: l.obs_norm_frozen,
        reward_scaler: l.reward_scaler.clone(),
        global_step: l.global_step,
        updates: l.updates,
        episodes_started: l.episodes_started,
        episodes_done: l.episodes_done,
        train_seconds: secs,
    };
    while learner.global_step < opts.total_steps {
        let frac = learner.global_step as f64 / opts.total_steps.max(1) as f64;
        let lr = if cfg.anneal_lr {
            cfg.lr * (1.0 - frac).max(0.05)
        } else {
            cfg.lr
        };
        let t0 = Instant::now();
        let ro = learner.collect(&mut |e| logs.episode(e))?;
        let t1 = Instant::now();
        let stats = learner.update(&ro, lr)?;
        let t2 = Instant::now();
        let (rs, us) = ((t1 - t0).as_secs_f64(), (t2 - t1).as_secs_f64());
        rollout_total += rs;
        update_total += us;
        let (sr, mr, ml) = logs.recent();
        let log = UpdateLog {
            update: learner.updates,
            global_step: learner.global_step,
            episodes: learner.episodes_done,
            lr,
            stats,
            env_steps_per_s: (ro.steps * ro.envs) as f64 / (rs + us),
            rollout_s: rs,
            update_s: us,
            recent_success_rate: sr,
            recent_mean_return: mr,
            recent_mean_length: ml,
        };
        logs.update(&log)?;
        bar.set_position(learner.global_step.min(opts.total_steps));
        bar.set_message(format!(
            "{:.0} steps/s, {} episodes, success {:.1} %, return {:.0}, len {:.0}",
            log.env_steps_per_s,
            learner.episodes_done,
            100.0 * sr.unwrap_or(0.0),
            mr.unwrap_or(0.0),
            ml.unwrap_or(0.0)
        ));
        if cfg.checkpoint_every > 0 && learner.updates % cfg.checkpoint_every as u64 == 0 {
            checkpoint::save(
                &run::checkpoint_dir(out, learner.updates),
                &learner.agent,
                Some(&learner.opt),
                &meta_of(&learner, prior_seconds + start.elapsed().as_secs_f64()),
            )?;
        }
    }
    bar.finish();
    learner.source.finish(learner.global_step);
    if let Some(w) = local_workers {
        w.wait(std::time::Duration::from_secs(10));
    }
    let wall = start.elapsed().as_secs_f64();
    let final_dir = out.join("final");
    checkpoint::save(
        &final_dir,
        &learner.agent,
        Some(&learner.opt),
        &meta_of(&learner, prior_seconds + wall),
    )?;
    let (sr, mr, _) = logs.recent();
    Ok(TrainReport {
        out: out.clone(),
        algo: cfg.algo.clone(),
        scene: scene_name.clone(),
        seed,
        global_step: learner.global_step,
        updates: learner.updates,
        episodes: learner.episodes_done,
        wall_s: wall,
        env_steps_per_s: (learner.global_step - steps_at_start) as f64 / wall.max(1e-9),
        rollout_s: rollout_total,
        update_s: update_total,
        final_checkpoint: final_dir,
        recent_success_rate: sr,
        recent_mean_return: mr,
        workers: learner.source.status(),
    })
}

/// Opens the learner's side of a distributed run and, for `auv train --workers N`, starts the
/// worker processes on this host (environments split over them in id order).
fn start_distributed(
    d: &Distributed,
    cfg: &PpoConfig,
    scene: &str,
    seed: u64,
    obs_len: usize,
    step_delay: std::time::Duration,
) -> Result<(WorkerPool, Option<LocalWorkers>)> {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let spec = RunSpec {
        run: format!("{}-{nanos:x}", std::process::id()),
        seed,
        scene: scene.to_string(),
        scene_toml: run::scene_text(scene)?,
        config: cfg.clone(),
        obs_len: obs_len as u32,
        step_delay_us: step_delay.as_micros() as u64,
    };
    let mut pool_opts = d.pool.clone();
    let mut port = None;
    if d.spawn > 0 && pool_opts.zenoh.listen.is_empty() && pool_opts.zenoh.config_file.is_none() {
        let p = auv_bridge::bus::zenoh_bus::reserve_port()
            .map_err(|e| AgentError::io("reserving a loopback port", e))?;
        pool_opts.zenoh.listen = vec![p.endpoint()];
        port = Some(p);
    }
    let endpoint = pool_opts.zenoh.listen.first().cloned();
    let pool = WorkerPool::open(pool_opts, spec)?;
    drop(port);
    if d.spawn == 0 {
        return Ok((pool, None));
    }
    if cfg.envs < d.spawn {
        return Err(AgentError::Other(format!(
            "--workers {} needs at least as many environments (--envs {})",
            d.spawn, cfg.envs
        )));
    }
    let exe = d.worker_exe()?;
    let endpoint = endpoint.ok_or_else(|| {
        AgentError::Other("--workers: the learner listens on no endpoint to give them".into())
    })?;
    let mut children = LocalWorkers(Vec::new());
    for k in 0..d.spawn {
        let envs = cfg.envs / d.spawn + usize::from(k < cfg.envs % d.spawn);
        let child = std::process::Command::new(&exe)
            .args([
                "worker",
                "--quiet",
                "--name",
                &d.pool.name,
                "--connect",
                &endpoint,
            ])
            .args(["--envs", &envs.to_string(), "--id", &format!("w{k:03}")])
            .stdin(std::process::Stdio::null())
            .spawn()
            .map_err(|e| AgentError::io(exe.display().to_string(), e))?;
        children.0.push(child);
    }
    Ok((pool, Some(children)))
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub algo: String,
    pub scene: String,
    pub envs: usize,
    /// Transitions per rollout (DQN has none: it steps and learns in turn).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rollout_steps: Option<usize>,
    /// PPO only (the baselines have no minibatch epochs).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub minibatch: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub epochs: Option<usize>,
    pub updates: usize,
    pub env_steps: u64,
    pub wall_s: f64,
    pub env_steps_per_s: f64,
    pub rollout_s: f64,
    pub update_s: f64,
    pub rollout_fraction: f64,
    pub rollout_env_steps_per_s: f64,
    pub torch_threads: usize,
}

/// End-to-end training throughput (rollout + update) over `updates` updates, no files written.
pub fn bench(cfg: PpoConfig, scene_name: &str, seed: u64, updates: usize) -> Result<BenchReport> {
    cfg.validate()?;
    tch::set_num_threads(cfg.torch_threads as i32);
    let sim = cfg.sim_config(load_scene(scene_name)?);
    let obs_len = sim.obs.len();
    let agent = Agent::new(&cfg, obs_len, seed);
    let env = InProcessEnv::new(sim, cfg.envs);
    let mut learner = Learner::new(cfg.clone(), agent, env, seed)?;
    learner.reset_envs()?;
    let (mut rs, mut us) = (0.0, 0.0);
    let start = Instant::now();
    for _ in 0..updates.max(1) {
        let t0 = Instant::now();
        let ro = learner.collect(&mut |_| Ok(()))?;
        let t1 = Instant::now();
        learner.update(&ro, cfg.lr)?;
        rs += (t1 - t0).as_secs_f64();
        us += t1.elapsed().as_secs_f64();
    }
    let wall = start.elapsed().as_secs_f64();
    let steps = learner.global_step;
    Ok(BenchReport {
        algo: cfg.algo.clone(),
        scene: scene_name.to_string(),
        envs: cfg.envs,
        rollout_steps: Some(cfg.steps_per_env() * cfg.envs),
        minibatch: Some(cfg.minibatch),
        epochs: Some(cfg.epochs),
        updates: updates.max(1),
        env_steps: steps,
        wall_s: wall,
        env_steps_per_s: steps as f64 / wall,
        rollout_s: rs,
        update_s: us,
        rollout_fraction: rs / (rs + us),
        rollout_env_steps_per_s: steps as f64 / rs,
        torch_threads: cfg.torch_threads,
    })
}

/// One row of `auv bench distributed`.
#[derive(Debug, Clone, Serialize)]
pub struct DistributedBenchRow {
    /// `in-process` or `workers`.
    pub mode: &'static str,
    pub workers: usize,
    pub envs: usize,
    pub updates: usize,
    pub env_steps: u64,
    pub wall_s: f64,
    /// End to end: rollouts collected and learned from per second.
    pub env_steps_per_s: f64,
    /// Collection alone: the rollout's env-steps over the time the learner waited for it.
    pub collect_env_steps_per_s: f64,
    /// The learner's update alone: env-steps of rollouts it consumes per second.
    pub update_env_steps_per_s: f64,
    /// `env_steps_per_s` over the in-process row's.
    pub vs_in_process: f64,
    /// `collect_env_steps_per_s` over the one-worker row's.
    pub collect_vs_one_worker: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct DistributedBenchReport {
    pub algo: String,
    pub scene: String,
    pub envs: usize,
    pub rollout_steps: usize,
    pub env_step_delay_ms: f64,
    pub torch_threads: usize,
    pub rows: Vec<DistributedBenchRow>,
}

/// In-process training beside training with each worker count of `workers` (processes on
/// this host over Zenoh on loopback), `updates` timed updates each, after one warm-up.
pub fn bench_distributed(
    cfg: PpoConfig,
    scene_name: &str,
    seed: u64,
    updates: usize,
    workers: &[usize],
    step_delay: std::time::Duration,
) -> Result<DistributedBenchReport> {
    cfg.validate()?;
    tch::set_num_threads(cfg.torch_threads as i32);
    let sim = cfg.sim_config(load_scene(scene_name)?);
    let obs_len = sim.obs.len();
    let updates = updates.max(1);
    let time = |learner: &mut Learner| -> Result<(u64, f64, f64, f64)> {
        learner.reset_envs()?;
        let ro = learner.collect(&mut |_| Ok(()))?;
        learner.update(&ro, cfg.lr)?;
        let (steps0, t0) = (learner.global_step, Instant::now());
        let (mut rs, mut us) = (0.0, 0.0);
        for _ in 0..updates {
            let a = Instant::now();
            let ro = learner.collect(&mut |_| Ok(()))?;
            let b = Instant::now();
            learner.update(&ro, cfg.lr)?;
            rs += (b - a).as_secs_f64();
            us += b.elapsed().as_secs_f64();
        }
        Ok((
            learner.global_step - steps0,
            t0.elapsed().as_secs_f64(),
            rs,
            us,
        ))
    };
    let row = |mode, w, (steps, wall, rs, us): (u64, f64, f64, f64)| DistributedBenchRow {
        mode,
        workers: w,
        envs: cfg.envs,
        updates,
        env_steps: steps,
        wall_s: wall,
        env_steps_per_s: steps as f64 / wall,
        collect_env_steps_per_s: steps as f64 / rs,
        update_env_steps_per_s: steps as f64 / us,
        vs_in_process: 1.0,
        collect_vs_one_worker: None,
    };
    let env = SlowEnv::wrap(
        Box::new(InProcessEnv::new(sim.clone(), cfg.envs)),
        step_delay,
    );
    let mut learner = Learner::with_source(
        cfg.clone(),
        Agent::new(&cfg, obs_len, seed),
        Box::new(LocalEnvs::new(env, cfg.clone(), seed)),
        seed,
    );
    let mut rows = vec![row("in-process", 0, time(&mut learner)?)];
    drop(learner);
    for &w in workers {
        let d = Distributed {
            pool: auv_rollout::link::PoolOptions {
                name: format!("bench-{}-{w}", std::process::id()),
                zenoh: Default::default(),
                workers_min: w,
                deadline: std::time::Duration::from_secs(600),
                verbose: false,
            },
            spawn: w,
            worker_exe: None,
        };
        let (pool, kids) = start_distributed(&d, &cfg, scene_name, seed, obs_len, step_delay)?;
        let mut learner = Learner::with_source(
            cfg.clone(),
            Agent::new(&cfg, obs_len, seed),
            Box::new(pool),
            seed,
        );
        rows.push(row("workers", w, time(&mut learner)?));
        learner.source.finish(learner.global_step);
        drop(learner);
        if let Some(k) = kids {
            k.wait(std::time::Duration::from_secs(10));
        }
    }
    let base = rows[0].env_steps_per_s;
    let one = rows
        .iter()
        .find(|r| r.workers == 1)
        .map(|r| r.collect_env_steps_per_s);
    for r in &mut rows {
        r.vs_in_process = r.env_steps_per_s / base;
        if r.mode == "workers" {
            r.collect_vs_one_worker = one.map(|o| r.collect_env_steps_per_s / o);
        }
    }
    Ok(DistributedBenchReport {
        algo: cfg.algo.clone(),
        scene: scene_name.to_string(),
        envs: cfg.envs,
        rollout_steps: cfg.steps_per_env() * cfg.envs,
        env_step_delay_ms: step_delay.as_secs_f64() * 1000.0,
        torch_threads: cfg.torch_threads,
        rows,
    })
}
