//! Checkpoints of every algorithm: a directory with `model.safetensors` (weights) and
//! `meta.json` (format, configuration, counters). PPO's `meta.json` also holds the normaliser
//! state, and training adds `optimizer.safetensors` (Adam's state). A baseline's `meta.json` has
//! `format = "auv-agents-baseline"` and names the algorithm, so a loader can tell the two apart
//! before parsing either ([`kind`]). Also the evaluation policy of a PPO checkpoint.

use crate::config::{format1, is_baseline_algo, ConfigError, PpoConfig};
use crate::error::{AgentError, Result};
use crate::model;
use crate::normalize::{RewardScaler, RunningMeanStd};
use crate::optim::{FlatAdam, OPTIMIZER_FILE};
use crate::ppo::{argmax, sample, Agent};
use auv_bridge::env::StepBatch;
use auv_bridge::eval::Policy;
use auv_bridge::SimConfig;
use auv_plugins::observation::OBS_LAYOUT_VERSION;
use auv_plugins::scene::Scene;
use auv_plugins::seed::{self, Stream};
use auv_schemas::NUM_ACTIONS;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::{nn, Tensor};

pub const FORMAT: &str = "auv-agents-checkpoint";
pub const FORMAT_VERSION: u32 = 2;
pub const BASELINE_FORMAT: &str = "auv-agents-baseline";
pub const BASELINE_FORMAT_VERSION: u32 = 2;
pub const WEIGHTS: &str = "model.safetensors";
pub const META: &str = "meta.json";

/// `meta.json` of a PPO checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Meta {
    pub format: String,
    pub version: u32,
    pub obs_layout_version: u32,
    pub obs_len: usize,
    pub scene: String,
    pub seed: u64,
    pub config: PpoConfig,
    pub obs_norm: Option<RunningMeanStd>,
    /// The observation statistics are fixed (see `PpoConfig::freeze_obs_norm`).
    #[serde(default)]
    pub obs_norm_frozen: bool,
    pub reward_scaler: Option<RewardScaler>,
    pub global_step: u64,
    pub updates: u64,
    pub episodes_started: u64,
    pub episodes_done: u64,
    /// Wall-clock seconds of training up to this checkpoint (summed over resumes).
    pub train_seconds: f64,
}

/// `meta.json` of a DQN or TRPO checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BaselineMeta {
    pub format: String,
    pub version: u32,
    pub algo: String,
    pub obs_layout_version: u32,
    pub obs_len: usize,
    pub scene: String,
    pub seed: u64,
    /// The algorithm's configuration (`DqnConfig` or `TrpoConfig`).
    pub config: serde_json::Value,
    pub global_step: u64,
    pub updates: u64,
    pub episodes_done: u64,
    pub train_seconds: f64,
}

/// Which learner wrote a checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Ppo,
    Baseline,
}

/// Finds the checkpoint directory: `path` itself, or a run directory's `final/`, or its newest
/// `checkpoints/*`.
pub fn resolve(path: &Path) -> Result<PathBuf> {
    if path.join(META).is_file() {
        return Ok(path.to_path_buf());
    }
    if path.join("final").join(META).is_file() {
        return Ok(path.join("final"));
    }
    if let Some(p) = latest(path)? {
        return Ok(p);
    }
    Err(AgentError::ckpt(
        path,
        "not a checkpoint (no meta.json) nor a run directory with one",
    ))
}

/// The newest periodic checkpoint of a run directory.
pub fn latest(run: &Path) -> Result<Option<PathBuf>> {
    let dir = run.join("checkpoints");
    if !dir.is_dir() {
        return Ok(None);
    }
    let mut found = Vec::new();
    for entry in std::fs::read_dir(&dir).map_err(|e| AgentError::io(&dir, e))? {
        let p = entry.map_err(|e| AgentError::io(&dir, e))?.path();
        if p.join(META).is_file() {
            found.push(p);
        }
    }
    found.sort();
    Ok(found.pop())
}

/// The learner that wrote the checkpoint at `path` (a checkpoint or run directory), from the
/// `format` of its `meta.json`.
pub fn kind(path: &Path) -> Result<Kind> {
    #[derive(Deserialize)]
    struct Format {
        format: String,
    }
    let (p, f): (_, Format) = read_json(&resolve(path)?)?;
    match f.format.as_str() {
        FORMAT => Ok(Kind::Ppo),
        BASELINE_FORMAT => Ok(Kind::Baseline),
        other => Err(AgentError::ckpt(p, format!("unknown format `{other}`"))),
    }
}

/// Writes a checkpoint into a temporary sibling of `dir` (`write_weights` fills it), then
/// renames it over `dir`, so an interrupted save never leaves a half checkpoint under `dir`.
pub fn save_dir(
    dir: &Path,
    meta: &impl Serialize,
    write_weights: impl FnOnce(&Path) -> Result<()>,
) -> Result<()> {
    let tmp = dir.with_extension("tmp");
    remove_dir_if_present(&tmp)?;
    std::fs::create_dir_all(&tmp).map_err(|e| AgentError::io(&tmp, e))?;
    write_weights(&tmp)?;
    let meta_path = tmp.join(META);
    let json = serde_json::to_string_pretty(meta).map_err(|e| AgentError::json(&meta_path, e))?;
    std::fs::write(&meta_path, json).map_err(|e| AgentError::io(&meta_path, e))?;
    remove_dir_if_present(dir)?;
    std::fs::rename(&tmp, dir).map_err(|e| AgentError::io(dir, e))
}

fn remove_dir_if_present(dir: &Path) -> Result<()> {
    match std::fs::remove_dir_all(dir) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(AgentError::io(dir, e)),
        _ => Ok(()),
    }
}

/// Writes weights, meta and (when training) the optimiser state, so `--resume` continues with
/// Adam's moments instead of restarting them.
pub fn save(dir: &Path, agent: &Agent, opt: Option<&FlatAdam>, meta: &Meta) -> Result<()> {
    save_dir(dir, meta, |tmp| {
        agent.vs.save(tmp.join(WEIGHTS))?;
        match opt {
            Some(opt) => opt.save(&tmp.join(OPTIMIZER_FILE)),
            None => Ok(()),
        }
    })
}

/// Saves the variables of `stores` (their names are already prefixed by their roots) and
/// `meta`: a DQN or TRPO checkpoint.
pub fn save_baseline(dir: &Path, stores: &[&nn::VarStore], meta: &BaselineMeta) -> Result<()> {
    save_dir(dir, meta, |tmp| {
        let mut named: Vec<(String, Tensor)> = stores.iter().flat_map(|s| s.variables()).collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(Tensor::write_safetensors(&named, tmp.join(WEIGHTS))?)
    })
}

fn read_json<T: DeserializeOwned>(dir: &Path) -> Result<(PathBuf, T)> {
    let p = dir.join(META);
    let text = std::fs::read_to_string(&p).map_err(|e| AgentError::io(&p, e))?;
    let bad = |e: String| AgentError::ckpt(&p, format!("bad meta.json: {e}"));
    let mut v: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    upgrade(&mut v).map_err(|e| bad(e.to_string()))?;
    let v = serde_json::from_value(v).map_err(|e| bad(e.to_string()))?;
    Ok((p, v))
}

/// Version 1 of either format kept the world settings flat in `config`; version 2 nests them
/// under `config.world`. The one migration: v1 is read as the v2 it stands for.
fn upgrade(meta: &mut serde_json::Value) -> std::result::Result<(), ConfigError> {
    if meta["version"] != 1 || !matches!(meta["format"].as_str(), Some(FORMAT | BASELINE_FORMAT)) {
        return Ok(());
    }
    if let Some(config) = meta["config"].as_object_mut() {
        format1::migrate(config)?;
    }
    meta["version"] = 2.into();
    Ok(())
}

/// The format, version and observation layout a meta.json must name to be read by this build.
fn check_header(
    p: &Path,
    (format, version): (&str, u32),
    (want_format, want_version): (&str, u32),
    obs_layout_version: u32,
) -> Result<()> {
    if format != want_format || version != want_version {
        return Err(AgentError::ckpt(
            p,
            format!("format {format} v{version} is not {want_format} v{want_version}"),
        ));
    }
    if obs_layout_version != OBS_LAYOUT_VERSION {
        return Err(AgentError::ckpt(
            p,
            format!(
                "observation layout v{obs_layout_version} (this build has v{OBS_LAYOUT_VERSION})"
            ),
        ));
    }
    Ok(())
}

pub fn read_meta(dir: &Path) -> Result<Meta> {
    let (p, meta): (_, Meta) = read_json(dir)?;
    check_header(
        &p,
        (&meta.format, meta.version),
        (FORMAT, FORMAT_VERSION),
        meta.obs_layout_version,
    )?;
    meta.config.validate()?;
    if meta.obs_len != meta.config.world.obs.len() {
        return Err(AgentError::ckpt(
            &p,
            format!(
                "obs_len {} does not match the configured observation",
                meta.obs_len
            ),
        ));
    }
    if let Some(n) = &meta.obs_norm {
        if n.dim() != meta.obs_len || n.var.len() != meta.obs_len {
            return Err(AgentError::ckpt(
                &p,
                "observation normaliser has the wrong size",
            ));
        }
    }
    Ok(meta)
}

pub fn read_baseline_meta(dir: &Path) -> Result<BaselineMeta> {
    let (p, meta): (_, BaselineMeta) = read_json(dir)?;
    check_header(
        &p,
        (&meta.format, meta.version),
        (BASELINE_FORMAT, BASELINE_FORMAT_VERSION),
        meta.obs_layout_version,
    )?;
    if !is_baseline_algo(&meta.algo) {
        return Err(AgentError::ckpt(
            &p,
            format!("unknown algorithm `{}`", meta.algo),
        ));
    }
    Ok(meta)
}

/// Copies the stored weights into every variable of `vs`, checking every tensor's name, shape
/// and kind first.
pub fn load_weights(dir: &Path, vs: &mut nn::VarStore) -> Result<()> {
    let p = dir.join(WEIGHTS);
    if !p.is_file() {
        return Err(AgentError::ckpt(&p, "missing"));
    }
    let stored: HashMap<String, Tensor> = Tensor::read_safetensors(&p)
        .map_err(|e| AgentError::ckpt(&p, format!("unreadable weights: {e}")))?
        .into_iter()
        .collect();
    let vars = vs.variables();
    for (name, var) in &vars {
        match stored.get(name) {
            None => return Err(AgentError::ckpt(&p, format!("tensor `{name}` is missing"))),
            Some(t) if t.size() != var.size() || t.kind() != var.kind() => {
                return Err(AgentError::ckpt(
                    &p,
                    format!(
                        "tensor `{name}` has shape {:?} ({:?}), expected shape {:?} ({:?})",
                        t.size(),
                        t.kind(),
                        var.size(),
                        var.kind()
                    ),
                ))
            }
            Some(_) => {}
        }
    }
    tch::no_grad(|| {
        vars.iter().try_for_each(|(name, var)| {
            let mut v = var.shallow_clone();
            v.f_copy_(&stored[name])
                .map_err(|e| AgentError::ckpt(&p, format!("tensor `{name}`: {e}")))
        })
    })
}

/// A loaded checkpoint.
pub struct Checkpoint {
    pub dir: PathBuf,
    pub meta: Meta,
    pub agent: Agent,
}

impl Checkpoint {
    pub fn load(path: &Path) -> Result<Self> {
        let dir = resolve(path)?;
        let meta = read_meta(&dir)?;
        // Tiny per-step ops: more intra-op threads only add contention.
        tch::set_num_threads(meta.config.torch_threads.max(1) as i32);
        let mut agent = Agent::new(&meta.config, meta.obs_len, 0);
        load_weights(&dir, &mut agent.vs)?;
        agent.obs_norm = meta.obs_norm.clone();
        Ok(Self { dir, meta, agent })
    }

    /// The environment configuration the checkpoint was trained for, on `scene`.
    pub fn sim_config(&self, scene: Scene) -> SimConfig {
        self.meta.config.sim_config(scene)
    }

    pub fn into_policy(self, num_envs: usize, stochastic: bool) -> CheckpointPolicy {
        CheckpointPolicy::new(self.agent, self.meta.config.obs_clip, num_envs, stochastic)
    }
}

/// A trained policy for [`auv_bridge::eval::run_episodes`]: argmax by default, sampling with
/// `stochastic` (seeded per episode); keeps each env's LSTM state across steps and zeroes it at
/// [`Policy::begin`].
pub struct CheckpointPolicy {
    agent: Agent,
    obs_clip: f64,
    state: model::State,
    starts: Vec<f32>,
    stochastic: bool,
    rngs: Vec<ChaCha8Rng>,
}

impl CheckpointPolicy {
    pub fn new(agent: Agent, obs_clip: f64, num_envs: usize, stochastic: bool) -> Self {
        let state = agent.net.zero_state(num_envs as i64);
        let rngs = (0..num_envs)
            .map(|_| seed::rng(0, Stream::Policy))
            .collect();
        Self {
            agent,
            obs_clip,
            state,
            starts: vec![1.0; num_envs],
            stochastic,
            rngs,
        }
    }
}

impl Policy for CheckpointPolicy {
    fn begin(&mut self, env: usize, seed: u64) {
        if env < self.starts.len() {
            self.starts[env] = 1.0;
            self.rngs[env] = seed::rng(seed, Stream::Policy);
        }
    }

    fn act(&mut self, batch: &StepBatch, actions: &mut [u8]) {
        let n = self
            .starts
            .len()
            .min(actions.len())
            .min(batch.action_mask.len());
        if n != self.starts.len() {
            // A batch of another size than the policy was built for: fall back to zero state.
            self.state = self.agent.net.zero_state(n as i64);
            self.starts = vec![1.0; n];
            self.rngs = (0..n).map(|_| seed::rng(0, Stream::Policy)).collect();
        }
        self.state = model::reset_state(&self.state, &Tensor::from_slice(&self.starts));
        self.starts.iter_mut().for_each(|s| *s = 0.0);
        let obs = self.agent.prepare_obs(batch, self.obs_clip);
        // `Policy::act` has no error path, and the network's CPU float outputs always convert.
        let (p, _, state) = self
            .agent
            .step(
                &obs[..n * self.agent.obs_len],
                &batch.action_mask[..n],
                &self.state,
            )
            .expect("the policy network's outputs convert to f32");
        self.state = state;
        for i in 0..n {
            let pi = &p[i * NUM_ACTIONS..(i + 1) * NUM_ACTIONS];
            let a = if self.stochastic {
                sample(pi, self.rngs[i].random::<f32>())
            } else {
                argmax(pi)
            };
            actions[i] = a as u8;
        }
    }
}

/// Copies weights from `src` (a checkpoint) into `dst` for transfer learning: every tensor must
/// match in name and shape.
pub fn init_from(dst: &mut Agent, src: &Path) -> Result<Meta> {
    let dir = resolve(src)?;
    let meta = read_meta(&dir)?;
    if meta.obs_len != dst.obs_len {
        return Err(AgentError::ckpt(
            &dir,
            format!(
                "observation length {} differs from this run's {}",
                meta.obs_len, dst.obs_len
            ),
        ));
    }
    load_weights(&dir, &mut dst.vs)?;
    if let (Some(n), true) = (&meta.obs_norm, dst.obs_norm.is_some()) {
        dst.obs_norm = Some(n.clone());
    }
    Ok(meta)
}
