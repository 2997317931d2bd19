//! What the feed-forward baselines ([`crate::dqn`], [`crate::trpo`]) share: the MLP, the `+`
//! presets, the run setup (the run directory of [`crate::run`], so `auv plot` overlays them
//! with PPO), checkpoint saving, the evaluation policy a checkpoint becomes, and learning from
//! demonstrations.

use crate::checkpoint::{self, BaselineMeta, BASELINE_FORMAT, BASELINE_FORMAT_VERSION};
pub use crate::config::{is_baseline_algo, BASELINE_ALGOS as ALGOS};
use crate::error::{AgentError, Result};
use crate::model;
use crate::run::{self, load_scene, Episodes, RunLogs, TrainOptions, TrainReport};
use auv_bridge::env::{InProcessEnv, StepBatch};
use auv_bridge::eval::Policy;
use auv_bridge::SimConfig;
use auv_plugins::observation::OBS_LAYOUT_VERSION;
use auv_policy::act::{choose, EpisodeRngs};
use auv_schemas::{Outcome, NUM_ACTIONS};
use rand::Rng;
use serde::Serialize;
use std::path::Path;
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// `input -> 3 x tanh(width) -> out`: the paper's three fully connected tanh layers without
/// the LSTM, the same stack as the PPO heads.
pub use crate::model::mlp;

pub use auv_policy::config::plus_preset;

/// Writes per-step `[f32]` slices into one tensor `[rows, len]`.
pub fn rows_tensor(data: &[f32], len: usize) -> Tensor {
    Tensor::from_slice(data).view([(data.len() / len.max(1)) as i64, len as i64])
}

/// Action values or logits with masked actions pushed to [`model::MASKED_LOGIT`].
pub fn masked(x: &Tensor, mask_bits: &[u8]) -> Tensor {
    x.masked_fill(
        &model::mask_tensor(mask_bits).logical_not(),
        model::MASKED_LOGIT,
    )
}

// ---------------------------------------------------------------------------------------------
// A baseline's run: setup, checkpoints, report.

/// Counters of a run so far, as its checkpoints and report record them.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    pub global_step: u64,
    pub updates: u64,
    pub episodes_done: u64,
    pub train_seconds: f64,
}

/// The common part of a baseline training run: what it is, its env, logs and episodes.
pub struct RunSetup {
    pub algo: String,
    /// The algorithm's configuration as checkpoints record it.
    pub config: serde_json::Value,
    pub sim: SimConfig,
    pub obs_len: usize,
    pub env: InProcessEnv,
    pub logs: RunLogs,
    pub episodes: Episodes,
}

pub fn setup_run<C: Serialize>(
    algo: &str,
    cfg: &C,
    sim_of: impl FnOnce(auv_plugins::scene::Scene) -> SimConfig,
    envs: usize,
    opts: &TrainOptions,
) -> Result<RunSetup> {
    if opts.resume || opts.init.is_some() {
        return Err(AgentError::Other(format!(
            "{algo}: --resume and --init are implemented for PPO only"
        )));
    }
    let sim = sim_of(load_scene(&opts.scene)?);
    sim.validate()
        .map_err(|e| AgentError::Other(e.to_string()))?;
    let obs_len = sim.obs.len();
    run::refuse_existing_run(&opts.out, false)?;
    let effective = run::effective_config(
        algo,
        &opts.scene,
        opts.seed,
        opts.total_steps,
        None,
        cfg,
        obs_len,
    )?;
    let logs = RunLogs::open(&opts.out, &effective, None)?;
    let config = serde_json::to_value(cfg).map_err(|e| AgentError::json("config", e))?;
    let mut env = InProcessEnv::new(sim.clone(), envs);
    let mut episodes = Episodes::new(opts.seed, envs);
    episodes.start_all(&mut env)?;
    Ok(RunSetup {
        algo: algo.to_string(),
        config,
        sim,
        obs_len,
        env,
        logs,
        episodes,
    })
}

impl RunSetup {
    /// Saves the variables of `stores` as a checkpoint at `dir`, with `progress` in its meta.
    pub fn save(
        &self,
        dir: &Path,
        opts: &TrainOptions,
        stores: &[&nn::VarStore],
        progress: Progress,
    ) -> Result<()> {
        let meta = BaselineMeta {
            format: BASELINE_FORMAT.into(),
            version: BASELINE_FORMAT_VERSION,
            algo: self.algo.clone(),
            obs_layout_version: OBS_LAYOUT_VERSION,
            obs_len: self.obs_len,
            scene: opts.scene.clone(),
            seed: opts.seed,
            config: self.config.clone(),
            global_step: progress.global_step,
            updates: progress.updates,
            episodes_done: progress.episodes_done,
            train_seconds: progress.train_seconds,
        };
        checkpoint::save_baseline(dir, stores, &meta)
    }

    /// The report `auv train` prints; `rollout_s` and `update_s` are the run's totals.
    pub fn report(
        &self,
        opts: &TrainOptions,
        progress: Progress,
        rollout_s: f64,
        update_s: f64,
    ) -> TrainReport {
        let (sr, mr, _) = self.logs.recent();
        let wall_s = progress.train_seconds;
        TrainReport {
            out: opts.out.clone(),
            algo: self.algo.clone(),
            scene: opts.scene.clone(),
            seed: opts.seed,
            global_step: progress.global_step,
            updates: progress.updates,
            episodes: progress.episodes_done,
            wall_s,
            env_steps_per_s: progress.global_step as f64 / wall_s.max(1e-9),
            rollout_s,
            update_s,
            final_checkpoint: opts.out.join("final"),
            workers: None,
            recent_success_rate: sr,
            recent_mean_return: mr,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Evaluation policy.

/// How a [`FfPolicy`] picks among its network's six outputs, as the libtorch-free policies do.
pub use auv_policy::act::Pick;

/// A feed-forward checkpoint as an evaluation policy: one forward per batch, masked actions are
/// never chosen.
pub struct FfPolicy {
    _vs: nn::VarStore,
    net: nn::Sequential,
    obs_len: usize,
    pick: Pick,
    rngs: EpisodeRngs,
}

impl FfPolicy {
    pub fn new(vs: nn::VarStore, net: nn::Sequential, obs_len: usize, pick: Pick) -> Self {
        Self {
            _vs: vs,
            net,
            obs_len,
            pick,
            rngs: EpisodeRngs::default(),
        }
    }
}

impl Policy for FfPolicy {
    fn begin(&mut self, env: usize, seed: u64) {
        self.rngs.begin(env, seed);
    }

    fn act(&mut self, batch: &StepBatch, actions: &mut [u8]) {
        let n = actions
            .len()
            .min(batch.action_mask.len())
            .min(batch.obs.len() / self.obs_len.max(1));
        if n == 0 {
            return;
        }
        self.rngs.grow(n);
        let out = tch::no_grad(|| {
            let x = rows_tensor(&batch.obs[..n * self.obs_len], self.obs_len);
            let y = masked(&self.net.forward(&x), &batch.action_mask[..n]);
            let y = match self.pick {
                Pick::Sample => y.softmax(-1, Kind::Float),
                _ => y,
            };
            // `Policy::act` has no error path, and a CPU float tensor always converts.
            Vec::<f32>::try_from(y.view([-1])).expect("the network's outputs convert to f32")
        });
        for i in 0..n {
            let row = &out[i * NUM_ACTIONS..(i + 1) * NUM_ACTIONS];
            actions[i] = choose(self.pick, row, batch.action_mask[i], self.rngs.get(i)) as u8;
        }
    }
}

/// DQN's exploring choice, shared with the libtorch-free policies.
pub use auv_policy::act::random_allowed;

// ---------------------------------------------------------------------------------------------
// Demonstrations (ours, beyond the paper): the warm start PPO's `cpm-lstm-ppo+` uses.

pub use auv_policy::config::DemoConfig;

/// Records the demonstrations of `d` on `sim` (seeds disjoint from training and evaluation).
pub fn record_demos(
    d: &DemoConfig,
    sim: &SimConfig,
    seed: u64,
    envs: usize,
) -> Result<Vec<crate::bc::Demo>> {
    let mut sim = sim.clone();
    // The planners read the action-conditioned CPM; the observation is unchanged by it.
    sim.cpm.action_conditioned = true;
    let demos = crate::bc::demos(&sim, &d.teacher, d.episodes, seed, envs)?;
    if !demos.iter().any(|d| d.outcome == Outcome::Success) {
        return Err(AgentError::Other(format!(
            "demos: {} succeeded in none of {} episodes",
            d.teacher, d.episodes
        )));
    }
    Ok(demos)
}

/// The labelled steps of successful demonstrations whose action the mask allows:
/// `(obs [n * len], action [n], mask [n])`.
pub fn demo_steps(demos: &[crate::bc::Demo]) -> (Vec<f32>, Vec<i64>, Vec<u8>) {
    let (mut obs, mut act, mut mask) = (vec![], vec![], vec![]);
    for d in demos.iter().filter(|d| d.outcome == Outcome::Success) {
        let l = d.obs.len() / d.actions.len().max(1);
        for t in (0..d.actions.len()).filter(|&t| d.labelled(t)) {
            obs.extend_from_slice(&d.obs[t * l..(t + 1) * l]);
            act.push(d.actions[t]);
            mask.push(d.mask[t]);
        }
    }
    (obs, act, mask)
}

/// Fits the logits of `net` to the demonstrated actions by masked cross-entropy (`epochs`
/// passes of Adam, minibatches of 256); returns the final epoch's (loss, accuracy).
pub fn clone_policy(
    net: &nn::Sequential,
    vs: &nn::VarStore,
    demos: &[crate::bc::Demo],
    epochs: usize,
    lr: f64,
    rng: &mut impl Rng,
) -> Result<(f64, f64)> {
    use nn::OptimizerConfig;
    use rand::seq::SliceRandom;
    let (obs, act, mask) = demo_steps(demos);
    let n = act.len();
    if n == 0 {
        return Err(AgentError::Other("demos: no labelled step to clone".into()));
    }
    let l = obs.len() / n;
    let x = rows_tensor(&obs, l);
    let a = Tensor::from_slice(&act);
    let m = model::mask_tensor(&mask);
    let mut opt = nn::Adam::default().build(vs, lr)?;
    let mut order: Vec<i64> = (0..n as i64).collect();
    let (mut loss, mut acc) = (f64::NAN, f64::NAN);
    for _ in 0..epochs {
        order.shuffle(rng);
        let (mut sl, mut sa, mut nb) = (0.0, 0.0, 0.0);
        for mb in order.chunks(256) {
            let idx = Tensor::from_slice(mb);
            let logp = model::masked_log_softmax(
                &net.forward(&x.index_select(0, &idx)),
                &m.index_select(0, &idx),
            );
            let ai = a.index_select(0, &idx);
            let ce = -logp.gather(-1, &ai.unsqueeze(-1), false).mean(Kind::Float);
            opt.zero_grad();
            ce.backward();
            opt.step();
            let hit = tch::no_grad(|| logp.argmax(-1, false).eq_tensor(&ai).to_kind(Kind::Float));
            sl += f64::try_from(ce.detach())?;
            sa += f64::try_from(hit.mean(Kind::Float))?;
            nb += 1.0;
        }
        (loss, acc) = (sl / nb, sa / nb);
    }
    Ok((loss, acc))
}
