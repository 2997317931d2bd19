//! Checkpoints: a directory with `model.safetensors` (weights), `meta.json` (configuration,
//! normaliser state, counters) and, from training, `optimizer.safetensors` (Adam's state); and
//! the evaluation policy built from one.

use crate::config::PpoConfig;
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
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tch::Tensor;

pub const FORMAT: &str = "auv-agents-checkpoint";
pub const FORMAT_VERSION: u32 = 1;
pub const WEIGHTS: &str = "model.safetensors";
pub const META: &str = "meta.json";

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
    let mut found: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map_err(|e| AgentError::io(&dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join(META).is_file())
        .collect();
    found.sort();
    Ok(found.pop())
}

/// Writes weights, meta and (when training) the optimiser state, so `--resume` continues with
/// Adam's moments instead of restarting them.
pub fn save(dir: &Path, agent: &Agent, opt: Option<&FlatAdam>, meta: &Meta) -> Result<()> {
    let tmp = dir.with_extension("tmp");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| AgentError::io(&tmp, e))?;
    agent.vs.save(tmp.join(WEIGHTS))?;
    if let Some(opt) = opt {
        opt.save(&tmp.join(OPTIMIZER_FILE))?;
    }
    let json = serde_json::to_string_pretty(meta).map_err(|e| AgentError::Other(e.to_string()))?;
    std::fs::write(tmp.join(META), json).map_err(|e| AgentError::io(tmp.join(META), e))?;
    // Replace atomically-ish so an interrupted save never leaves a half checkpoint under `dir`.
    let _ = std::fs::remove_dir_all(dir);
    std::fs::rename(&tmp, dir).map_err(|e| AgentError::io(dir, e))?;
    Ok(())
}

pub fn read_meta(dir: &Path) -> Result<Meta> {
    let p = dir.join(META);
    let text = std::fs::read_to_string(&p).map_err(|e| AgentError::io(&p, e))?;
    let meta: Meta = serde_json::from_str(&text)
        .map_err(|e| AgentError::ckpt(&p, format!("bad meta.json: {e}")))?;
    if meta.format != FORMAT || meta.version != FORMAT_VERSION {
        return Err(AgentError::ckpt(
            &p,
            format!(
                "format {} v{} is not {FORMAT} v{FORMAT_VERSION}",
                meta.format, meta.version
            ),
        ));
    }
    if meta.obs_layout_version != OBS_LAYOUT_VERSION {
        return Err(AgentError::ckpt(
            &p,
            format!(
                "observation layout v{} (this build has v{OBS_LAYOUT_VERSION})",
                meta.obs_layout_version
            ),
        ));
    }
    meta.config.validate()?;
    if meta.obs_len != meta.config.obs_config().len() {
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

/// Loads weights into `agent`, checking every tensor's name and shape first.
pub fn load_weights(dir: &Path, agent: &mut Agent) -> Result<()> {
    let p = dir.join(WEIGHTS);
    if !p.is_file() {
        return Err(AgentError::ckpt(&p, "missing"));
    }
    let stored: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(&p)
        .map_err(|e| AgentError::ckpt(&p, format!("unreadable weights: {e}")))?
        .into_iter()
        .collect();
    for (name, var) in agent.vs.variables() {
        match stored.get(&name) {
            None => return Err(AgentError::ckpt(&p, format!("tensor `{name}` is missing"))),
            Some(t) if t.size() != var.size() => {
                return Err(AgentError::ckpt(
                    &p,
                    format!(
                        "tensor `{name}` has shape {:?}, expected {:?}",
                        t.size(),
                        var.size()
                    ),
                ))
            }
            Some(_) => {}
        }
    }
    agent
        .vs
        .load(&p)
        .map_err(|e| AgentError::ckpt(&p, e.to_string()))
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
        load_weights(&dir, &mut agent)?;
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
        let (p, _, state) = self.agent.step(
            &obs[..n * self.agent.obs_len],
            &batch.action_mask[..n],
            &self.state,
        );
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
    load_weights(&dir, dst)?;
    if let (Some(n), true) = (&meta.obs_norm, dst.obs_norm.is_some()) {
        dst.obs_norm = Some(n.clone());
    }
    Ok(meta)
}
