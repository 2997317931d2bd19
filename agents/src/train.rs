//! A training run: directory layout, logs, checkpoints, resume and transfer.
//!
//! ```text
//! OUT/config.json        effective configuration (+ scene, seed, step budget)
//! OUT/episodes.jsonl     one line per finished training episode
//! OUT/updates.jsonl      one line per PPO update
//! OUT/checkpoints/update-NNNNNN/{model.safetensors,meta.json}
//! OUT/final/{model.safetensors,meta.json}
//! ```

use crate::checkpoint::{self, Meta};
use crate::config::PpoConfig;
use crate::error::{AgentError, Result};
use crate::ppo::{Agent, EpisodeLog, Learner, UpdateStats};
use auv_bridge::bus::BusKind;
use auv_bridge::cli::PeerWorld;
use auv_bridge::cosim::{Cosim, CosimOptions, Hosting};
use auv_bridge::env::{InProcessEnv, VecEnv};
use auv_bridge::peer::Layout;
use auv_bridge::SimConfig;
use auv_plugins::observation::OBS_LAYOUT_VERSION;
use auv_plugins::scene::Scene;
use auv_schemas::Outcome;
use serde::Serialize;
use std::collections::VecDeque;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, Clone)]
pub struct TrainOptions {
    pub scene: String,
    pub seed: u64,
    pub out: PathBuf,
    pub total_steps: u64,
    /// Continue the run in `out` from its newest checkpoint.
    pub resume: bool,
    /// Initialise the weights from this checkpoint (transfer learning).
    pub init: Option<PathBuf>,
    pub progress: bool,
    /// Step the environments over a bus instead of in process (PPO only).
    pub bus: Option<TrainBus>,
}

/// `auv train --bus`: the learner is the lockstep master, the plugins are bus peers.
#[derive(Debug, Clone)]
pub struct TrainBus {
    pub kind: BusKind,
    pub peers: Layout,
    /// Peers as threads of this process (each with its own session or node), not processes.
    pub threads: bool,
    /// The executable that hosts peer processes (`plugin` subcommand); default: this one.
    pub exe: Option<PathBuf>,
}

impl TrainBus {
    /// Peers run as threads: when asked, and always on the in-process transport.
    fn hosts_threads(&self) -> bool {
        self.threads || self.kind == BusKind::InProcess
    }

    /// Starts the peers of `sim` (built on scene `scene`) and its master for `envs` environments.
    pub fn start(&self, sim: &SimConfig, scene: &str, envs: usize) -> Result<Cosim> {
        let mut o = CosimOptions::new(self.kind, &format!("train-{}", std::process::id()), envs);
        o.layout = self.peers.clone();
        o.hosting = if self.hosts_threads() {
            Hosting::Threads
        } else {
            let world = PeerWorld::for_sim(scene, sim).map_err(|e| {
                AgentError::Other(format!("{e:#} (`auv train --peer-threads` does that)"))
            })?;
            let exe = match &self.exe {
                Some(e) => e.clone(),
                None => std::env::current_exe().map_err(|e| AgentError::Other(e.to_string()))?,
            };
            Hosting::Processes {
                exe,
                extra: world.to_args(),
            }
        };
        Cosim::start(sim, o).map_err(|e| {
            AgentError::Other(format!(
                "starting the plugin peers over {}: {e}",
                self.kind.name()
            ))
        })
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct UpdateLog {
    pub update: u64,
    pub global_step: u64,
    pub episodes: u64,
    pub lr: f64,
    #[serde(flatten)]
    pub stats: UpdateStats,
    pub env_steps_per_s: f64,
    pub rollout_s: f64,
    pub update_s: f64,
    /// Over the last 100 training episodes.
    pub recent_success_rate: Option<f64>,
    pub recent_mean_return: Option<f64>,
    pub recent_mean_length: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    pub out: PathBuf,
    pub algo: String,
    pub scene: String,
    pub seed: u64,
    pub global_step: u64,
    pub updates: u64,
    pub episodes: u64,
    pub wall_s: f64,
    pub env_steps_per_s: f64,
    pub rollout_s: f64,
    pub update_s: f64,
    pub final_checkpoint: PathBuf,
    pub recent_success_rate: Option<f64>,
    pub recent_mean_return: Option<f64>,
}

pub fn load_scene(name: &str) -> Result<Scene> {
    Scene::load(name).map_err(|e| AgentError::Scene(e.to_string()))
}

fn open_log(
    path: &Path,
    keep_until_step: Option<u64>,
) -> Result<std::io::BufWriter<std::fs::File>> {
    // On resume, drop log lines written after the checkpoint we continue from.
    if let Some(limit) = keep_until_step {
        if let Ok(text) = std::fs::read_to_string(path) {
            let kept: String = text
                .lines()
                .filter(|l| {
                    serde_json::from_str::<serde_json::Value>(l)
                        .ok()
                        .and_then(|v| v.get("global_step").and_then(|g| g.as_u64()))
                        .is_some_and(|g| g <= limit)
                })
                .map(|l| format!("{l}\n"))
                .collect();
            std::fs::write(path, kept).map_err(|e| AgentError::io(path, e))?;
        }
    }
    let f = std::fs::OpenOptions::new()
        .create(true)
        .append(keep_until_step.is_some())
        .write(true)
        .truncate(keep_until_step.is_none())
        .open(path)
        .map_err(|e| AgentError::io(path, e))?;
    Ok(std::io::BufWriter::new(f))
}

fn write_line<T: Serialize>(w: &mut impl Write, v: &T, path: &Path) -> Result<()> {
    let line = serde_json::to_string(v).map_err(|e| AgentError::Other(e.to_string()))?;
    writeln!(w, "{line}").map_err(|e| AgentError::io(path, e))
}

struct Recent {
    window: VecDeque<(bool, f64, u32)>,
}

impl Recent {
    fn push(&mut self, e: &EpisodeLog) {
        if self.window.len() == 100 {
            self.window.pop_front();
        }
        self.window
            .push_back((e.outcome == Outcome::Success, e.ret, e.length));
    }
    fn stats(&self) -> (Option<f64>, Option<f64>, Option<f64>) {
        if self.window.is_empty() {
            return (None, None, None);
        }
        let n = self.window.len() as f64;
        let s = self.window.iter().filter(|w| w.0).count() as f64 / n;
        let r = self.window.iter().map(|w| w.1).sum::<f64>() / n;
        let l = self.window.iter().map(|w| w.2 as f64).sum::<f64>() / n;
        (Some(s), Some(r), Some(l))
    }
}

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
            if out.join("episodes.jsonl").exists() {
                return Err(AgentError::Other(format!(
                    "{} already holds a run; use --resume to continue it or choose another --out",
                    out.display()
                )));
            }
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
        checkpoint::load_weights(dir, &mut agent)?;
        agent.obs_norm = m.obs_norm.clone();
    } else if let Some(init) = &opts.init {
        checkpoint::init_from(&mut agent, init)?;
    }
    let env: Box<dyn VecEnv> = match &opts.bus {
        None => Box::new(InProcessEnv::new(sim.clone(), cfg.envs)),
        Some(bus) => {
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
            Box::new(bus.start(&sim, &scene_name, cfg.envs)?)
        }
    };
    let mut learner = Learner::with_env(cfg.clone(), agent, env, seed)?;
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
        let p = out.join("bc.json");
        let json = serde_json::json!({ "clone": report, "dagger": rounds });
        std::fs::write(&p, serde_json::to_string_pretty(&json).unwrap_or_default())
            .map_err(|e| AgentError::io(&p, e))?;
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

    let effective = serde_json::json!({
        "algo": cfg.algo, "scene": scene_name, "seed": seed, "total_steps": opts.total_steps,
        "init": opts.init, "config": cfg, "obs_len": obs_len, "obs_layout_version": OBS_LAYOUT_VERSION,
    });
    let cfg_path = out.join("config.json");
    std::fs::write(
        &cfg_path,
        serde_json::to_string_pretty(&effective).unwrap_or_default(),
    )
    .map_err(|e| AgentError::io(&cfg_path, e))?;
    let keep = meta.as_ref().map(|m| m.global_step);
    let ep_path = out.join("episodes.jsonl");
    let up_path = out.join("updates.jsonl");
    let mut ep_log = open_log(&ep_path, keep)?;
    let mut up_log = open_log(&up_path, keep)?;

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

    let mut recent = Recent {
        window: VecDeque::new(),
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
    let mut io_err: Option<AgentError> = None;
    while learner.global_step < opts.total_steps {
        let frac = learner.global_step as f64 / opts.total_steps.max(1) as f64;
        let lr = if cfg.anneal_lr {
            cfg.lr * (1.0 - frac).max(0.05)
        } else {
            cfg.lr
        };
        let t0 = Instant::now();
        let ro = learner.collect(&mut |e| {
            recent.push(e);
            if let Err(err) = write_line(&mut ep_log, e, &ep_path) {
                io_err.get_or_insert(err);
            }
        })?;
        if let Some(e) = io_err.take() {
            return Err(e);
        }
        let t1 = Instant::now();
        let stats = learner.update(&ro, lr)?;
        let t2 = Instant::now();
        let (rs, us) = ((t1 - t0).as_secs_f64(), (t2 - t1).as_secs_f64());
        rollout_total += rs;
        update_total += us;
        let (sr, mr, ml) = recent.stats();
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
        write_line(&mut up_log, &log, &up_path)?;
        ep_log.flush().map_err(|e| AgentError::io(&ep_path, e))?;
        up_log.flush().map_err(|e| AgentError::io(&up_path, e))?;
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
            let dir = out
                .join("checkpoints")
                .join(format!("update-{:06}", learner.updates));
            checkpoint::save(
                &dir,
                &learner.agent,
                Some(&learner.opt),
                &meta_of(&learner, prior_seconds + start.elapsed().as_secs_f64()),
            )?;
        }
    }
    bar.finish();
    let wall = start.elapsed().as_secs_f64();
    let final_dir = out.join("final");
    checkpoint::save(
        &final_dir,
        &learner.agent,
        Some(&learner.opt),
        &meta_of(&learner, prior_seconds + wall),
    )?;
    let (sr, mr, _) = recent.stats();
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
    })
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
        let ro = learner.collect(&mut |_| {})?;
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
