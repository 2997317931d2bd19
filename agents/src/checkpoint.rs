//! Checkpoints of every algorithm: a directory with `model.safetensors` (weights) and
//! `meta.json` (format, configuration, counters). PPO's `meta.json` also holds the normaliser
//! state, and training adds `optimizer.safetensors` (Adam's state). A baseline's `meta.json` has
//! `format = "auv-agents-baseline"` and names the algorithm, so a loader can tell the two apart
//! before parsing either ([`kind`]). The format and its reader are [`auv_policy::checkpoint`]'s;
//! here are the writers, the tch loaders and the tch evaluation policy of a PPO checkpoint.

use crate::error::{AgentError, Result};
use crate::model;
use crate::optim::{FlatAdam, OPTIMIZER_FILE};
use crate::ppo::{argmax, sample, Agent};
use auv_bridge::env::StepBatch;
use auv_bridge::eval::Policy;
use auv_bridge::SimConfig;
use auv_plugins::scene::Scene;
use auv_policy::act::EpisodeRngs;
pub use auv_policy::checkpoint::{
    kind, latest, read_baseline_meta, read_meta, resolve, upgrade, AnyMeta, BaselineConfig,
    BaselineMeta, Kind, Meta, BASELINE_FORMAT, BASELINE_FORMAT_VERSION, FORMAT, FORMAT_VERSION,
    META, WEIGHTS,
};
use auv_schemas::NUM_ACTIONS;
use rand::Rng;
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::{nn, Tensor};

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
    rngs: EpisodeRngs,
}

impl CheckpointPolicy {
    pub fn new(agent: Agent, obs_clip: f64, num_envs: usize, stochastic: bool) -> Self {
        let state = agent.net.zero_state(num_envs as i64);
        let rngs = EpisodeRngs::new(num_envs);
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
            self.rngs.begin(env, seed);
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
            self.rngs = EpisodeRngs::new(n);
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
                sample(pi, self.rngs.get(i).random::<f32>())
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
