//! A training run's directory and bookkeeping, the same for every algorithm, so `auv plot`
//! overlays any runs:
//!
//! ```text
//! OUT/config.json        effective configuration (+ scene, seed, step budget)
//! OUT/episodes.jsonl     one line per finished training episode
//! OUT/updates.jsonl      one line per update (PPO, TRPO) or log interval (DQN)
//! OUT/checkpoints/update-NNNNNN/{model.safetensors,meta.json}
//! OUT/final/{model.safetensors,meta.json}
//! ```
//!
//! Also what a run is asked to do ([`TrainOptions`]) and what it reports ([`TrainReport`]), and
//! the training episodes' seeds and returns over a batched env ([`Episodes`]).

use crate::error::{AgentError, Result};
use auv_bridge::env::{StepBatch, VecEnv};
use auv_plugins::observation::OBS_LAYOUT_VERSION;
use auv_plugins::scene::Scene;
use auv_plugins::seed::{episode_seed, mix};
use auv_schemas::Outcome;
use serde::Serialize;
use std::collections::VecDeque;
use std::io::Write;
use std::path::{Path, PathBuf};

const EPISODES_FILE: &str = "episodes.jsonl";
const UPDATES_FILE: &str = "updates.jsonl";
const CONFIG_FILE: &str = "config.json";
/// Training episodes the `recent_*` statistics average over.
const RECENT_EPISODES: usize = 100;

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
    /// Collect the rollouts in workers over Zenoh instead (PPO only).
    pub distributed: Option<Distributed>,
    /// Each environment's step takes at least this long (a stand-in for a slow simulator).
    pub step_delay: std::time::Duration,
}

impl TrainOptions {
    /// A new run of `total_steps` in `out`, its environments in this process: no resume,
    /// warm start, bus, workers, progress display or step delay.
    pub fn fresh(scene: &str, seed: u64, out: PathBuf, total_steps: u64) -> Self {
        Self {
            scene: scene.to_string(),
            seed,
            out,
            total_steps,
            resume: false,
            init: None,
            progress: false,
            bus: None,
            distributed: None,
            step_delay: std::time::Duration::ZERO,
        }
    }
}

/// `auv learner` and `auv train --workers N`: rollouts come from workers.
#[derive(Debug, Clone)]
pub struct Distributed {
    pub pool: auv_rollout::link::PoolOptions,
    /// Worker processes to start on this host, splitting the configuration's environments.
    pub spawn: usize,
    /// The executable whose `worker` subcommand hosts them; default: `auv` beside this
    /// executable, then `$AUV_EXE`, then this executable.
    pub worker_exe: Option<PathBuf>,
}

impl Distributed {
    pub fn worker_exe(&self) -> Result<PathBuf> {
        if let Some(e) = &self.worker_exe {
            return Ok(e.clone());
        }
        let me = std::env::current_exe().map_err(|e| AgentError::io("current executable", e))?;
        let beside = me.with_file_name("auv");
        if beside.is_file() {
            return Ok(beside);
        }
        if let Some(e) = std::env::var_os("AUV_EXE") {
            return Ok(PathBuf::from(e));
        }
        Ok(me)
    }
}

/// Worker processes of `auv train --workers N`, killed if the learner stops early.
pub struct LocalWorkers(pub Vec<std::process::Child>);

impl LocalWorkers {
    /// Waits up to `grace` for the workers to exit on their own, then kills the rest.
    pub fn wait(mut self, grace: std::time::Duration) {
        let until = std::time::Instant::now() + grace;
        for c in &mut self.0 {
            while std::time::Instant::now() < until {
                if matches!(c.try_wait(), Ok(Some(_))) {
                    break;
                }
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
        }
    }
}

impl Drop for LocalWorkers {
    fn drop(&mut self) {
        for c in &mut self.0 {
            if matches!(c.try_wait(), Ok(None)) {
                let _ = c.kill();
            }
            let _ = c.wait();
        }
    }
}

pub use auv_rollout::bus::TrainBus;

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
    /// Distributed runs: the workers and the exchange's counters.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub workers: Option<auv_rollout::wire::Status>,
}

/// The text of scene `name` (built in, or a file), as workers receive it.
pub fn scene_text(name: &str) -> Result<String> {
    if let Some((_, t)) = auv_plugins::scene::BUILTIN.iter().find(|(n, _)| *n == name) {
        return Ok(t.to_string());
    }
    std::fs::read_to_string(name).map_err(|e| AgentError::io(name, e))
}

pub fn load_scene(name: &str) -> Result<Scene> {
    Ok(auv_policy::eval::load_scene(name)?)
}

/// Seed of training episode `n` of a run with `seed` (disjoint in practice from evaluation
/// seeds, which use `episode_seed(eval_seed, j)` directly).
pub fn train_episode_seed(seed: u64, n: u64) -> u64 {
    episode_seed(mix(seed ^ 0x7472_6169_6e5f_7365), n)
}

/// A finished training episode (raw return): one line of `episodes.jsonl`.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeLog {
    pub episode: u64,
    pub global_step: u64,
    #[serde(rename = "return")]
    pub ret: f64,
    pub length: u32,
    pub outcome: Outcome,
    pub seed: u64,
}

/// One line of `updates.jsonl`: the fields every algorithm shares around its own `stats`.
#[derive(Debug, Clone, Serialize)]
pub struct UpdateLine<S: Serialize> {
    pub update: u64,
    pub global_step: u64,
    pub episodes: u64,
    pub lr: f64,
    #[serde(flatten)]
    pub stats: S,
    pub env_steps_per_s: f64,
    pub rollout_s: f64,
    pub update_s: f64,
    /// Over the last 100 training episodes.
    pub recent_success_rate: Option<f64>,
    pub recent_mean_return: Option<f64>,
    pub recent_mean_length: Option<f64>,
}

/// The directory of the periodic checkpoint after `update`.
pub fn checkpoint_dir(out: &Path, update: u64) -> PathBuf {
    out.join("checkpoints").join(format!("update-{update:06}"))
}

/// Refuses a directory that already holds a run; `resumable`: the message points at `--resume`.
pub fn refuse_existing_run(out: &Path, resumable: bool) -> Result<()> {
    if !out.join(EPISODES_FILE).exists() {
        return Ok(());
    }
    let hint = if resumable {
        "use --resume to continue it or choose another --out"
    } else {
        "choose another --out"
    };
    Err(AgentError::Other(format!(
        "{} already holds a run; {hint}",
        out.display()
    )))
}

/// What `config.json` records: the algorithm, its configuration and what the run was asked.
pub fn effective_config(
    algo: &str,
    scene: &str,
    seed: u64,
    total_steps: u64,
    init: Option<&Path>,
    config: &impl Serialize,
    obs_len: usize,
) -> Result<serde_json::Value> {
    let config = serde_json::to_value(config).map_err(|e| AgentError::json("config", e))?;
    let init = serde_json::to_value(init).map_err(|e| AgentError::json("init", e))?;
    Ok(serde_json::json!({
        "algo": algo, "scene": scene, "seed": seed, "total_steps": total_steps,
        "init": init, "config": config, "obs_len": obs_len,
        "obs_layout_version": OBS_LAYOUT_VERSION,
    }))
}

/// Writes `value` as pretty JSON.
pub fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| AgentError::json(path, e))?;
    std::fs::write(path, text).map_err(|e| AgentError::io(path, e))
}

/// The open logs of a run and the window of its recent episodes.
pub struct RunLogs {
    pub out: PathBuf,
    episodes: JsonLines,
    updates: JsonLines,
    recent: VecDeque<(bool, f64, u32)>,
}

impl RunLogs {
    /// Creates `out`, writes `config.json` and opens the logs: fresh, or with `resume_at` kept
    /// up to that global step (lines written after the checkpoint resumed from are dropped).
    pub fn open(out: &Path, effective: &serde_json::Value, resume_at: Option<u64>) -> Result<Self> {
        std::fs::create_dir_all(out).map_err(|e| AgentError::io(out, e))?;
        write_json(&out.join(CONFIG_FILE), effective)?;
        Ok(Self {
            out: out.to_path_buf(),
            episodes: JsonLines::open(out.join(EPISODES_FILE), resume_at)?,
            updates: JsonLines::open(out.join(UPDATES_FILE), resume_at)?,
            recent: VecDeque::new(),
        })
    }

    pub fn episode(&mut self, e: &EpisodeLog) -> Result<()> {
        if self.recent.len() == RECENT_EPISODES {
            self.recent.pop_front();
        }
        self.recent
            .push_back((e.outcome == Outcome::Success, e.ret, e.length));
        self.episodes.write(e)
    }

    /// Writes the update's line and flushes both logs.
    pub fn update<S: Serialize>(&mut self, u: &UpdateLine<S>) -> Result<()> {
        self.updates.write(u)?;
        self.episodes.flush()?;
        self.updates.flush()
    }

    /// Success rate, mean return and mean length over the last 100 episodes.
    pub fn recent(&self) -> (Option<f64>, Option<f64>, Option<f64>) {
        if self.recent.is_empty() {
            return (None, None, None);
        }
        let n = self.recent.len() as f64;
        let s = self.recent.iter().filter(|w| w.0).count() as f64 / n;
        let r = self.recent.iter().map(|w| w.1).sum::<f64>() / n;
        let l = self.recent.iter().map(|w| w.2 as f64).sum::<f64>() / n;
        (Some(s), Some(r), Some(l))
    }
}

struct JsonLines {
    path: PathBuf,
    w: std::io::BufWriter<std::fs::File>,
}

impl JsonLines {
    fn open(path: PathBuf, keep_until_step: Option<u64>) -> Result<Self> {
        if let Some(limit) = keep_until_step {
            keep_lines_until(&path, limit)?;
        }
        let f = std::fs::OpenOptions::new()
            .create(true)
            .append(keep_until_step.is_some())
            .write(true)
            .truncate(keep_until_step.is_none())
            .open(&path)
            .map_err(|e| AgentError::io(&path, e))?;
        Ok(Self {
            path,
            w: std::io::BufWriter::new(f),
        })
    }

    fn write<T: Serialize>(&mut self, v: &T) -> Result<()> {
        let line = serde_json::to_string(v).map_err(|e| AgentError::json(&self.path, e))?;
        writeln!(self.w, "{line}").map_err(|e| AgentError::io(&self.path, e))
    }

    fn flush(&mut self) -> Result<()> {
        self.w.flush().map_err(|e| AgentError::io(&self.path, e))
    }
}

/// Drops the lines of a log whose `global_step` is past `limit` (a missing log stays missing).
fn keep_lines_until(path: &Path, limit: u64) -> Result<()> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(AgentError::io(path, e)),
    };
    let lines: Vec<&str> = text.lines().collect();
    let mut kept = String::with_capacity(text.len());
    for (i, l) in lines.iter().enumerate() {
        let v: serde_json::Value = match serde_json::from_str(l) {
            Ok(v) => v,
            // A run killed mid-write leaves its last line cut short: that line is dropped.
            Err(_) if i + 1 == lines.len() => break,
            Err(e) => return Err(AgentError::json(path, e)),
        };
        if v.get("global_step")
            .and_then(|g| g.as_u64())
            .is_some_and(|g| g <= limit)
        {
            kept.push_str(l);
            kept.push('\n');
        }
    }
    std::fs::write(path, kept).map_err(|e| AgentError::io(path, e))
}

/// Episode bookkeeping over a batched env: training seeds ([`train_episode_seed`]), raw
/// returns, and restarting finished envs.
pub struct Episodes {
    pub seed: u64,
    pub started: u64,
    pub done: u64,
    ret: Vec<f64>,
    ep_seed: Vec<u64>,
}

impl Episodes {
    pub fn new(seed: u64, envs: usize) -> Self {
        Self {
            seed,
            started: 0,
            done: 0,
            ret: vec![0.0; envs],
            ep_seed: vec![0; envs],
        }
    }

    pub fn start(&mut self, env: &mut dyn VecEnv, i: usize) -> Result<()> {
        let s = train_episode_seed(self.seed, self.started);
        self.started += 1;
        env.reset_one(i, s)?;
        self.ep_seed[i] = s;
        self.ret[i] = 0.0;
        Ok(())
    }

    pub fn start_all(&mut self, env: &mut dyn VecEnv) -> Result<()> {
        (0..env.num_envs()).try_for_each(|i| self.start(env, i))
    }

    /// After `env.step`: accumulates the returns of `batch` and logs the episodes it ends;
    /// returns the envs to [`Episodes::restart`] once `batch` (the final observations, before
    /// any reset) is no longer needed.
    pub fn record(
        &mut self,
        batch: &StepBatch,
        global_step: u64,
        on_episode: &mut dyn FnMut(&EpisodeLog) -> Result<()>,
    ) -> Result<Vec<usize>> {
        let mut ended = Vec::new();
        for i in 0..batch.reward.len() {
            self.ret[i] += batch.reward[i];
            if batch.done(i) {
                self.done += 1;
                on_episode(&EpisodeLog {
                    episode: self.done - 1,
                    global_step,
                    ret: self.ret[i],
                    length: batch.info[i].tick,
                    outcome: batch.info[i].outcome,
                    seed: self.ep_seed[i],
                })?;
                ended.push(i);
            }
        }
        Ok(ended)
    }

    /// Starts the next training episode in each of the `ended` envs, in order.
    pub fn restart(&mut self, env: &mut dyn VecEnv, ended: &[usize]) -> Result<()> {
        ended.iter().try_for_each(|&i| self.start(env, i))
    }

    /// [`Episodes::record`], then [`Episodes::restart`]: `batch` is a copy of the step's batch.
    pub fn finish_step(
        &mut self,
        env: &mut dyn VecEnv,
        batch: &StepBatch,
        global_step: u64,
        on_episode: &mut dyn FnMut(&EpisodeLog) -> Result<()>,
    ) -> Result<()> {
        let ended = self.record(batch, global_step, on_episode)?;
        self.restart(env, &ended)
    }
}
