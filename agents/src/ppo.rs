//! Recurrent PPO, CleanRL-style: collect a rollout, compute GAE, then run the clipped update
//! over minibatches of whole sequences. Read top to bottom:
//!
//! 1. [`gae`] (in [`crate::advantage`]): advantages with termination (no bootstrap) vs
//!    truncation (bootstrap the value of the final observation).
//! 2. [`ppo_loss`]: clipped surrogate, value loss, entropy, approx KL and clip fraction, as
//!    masked means over the valid steps of padded sequences.
//! 3. [`Learner::collect`]: steps the batched env, resetting each env's LSTM state when an
//!    episode starts, and records the state at every step.
//! 4. [`Learner::update`]: cuts each env's trajectory into sequences that start at episode starts
//!    (so none crosses an episode boundary), at most `seq_len` long; each minibatch goes through
//!    the LSTM in one call from the recorded state at its sequences' first steps.

pub use crate::advantage::gae;
use crate::advantage::Transitions;
use crate::config::PpoConfig;
use crate::error::Result;
use crate::model::{self, Net, State};
use crate::normalize::{RewardScaler, RunningMeanStd};
use crate::optim::FlatAdam;
pub use crate::run::EpisodeLog;
use auv_bridge::env::{StepBatch, VecEnv};
use auv_plugins::seed::mix;
/// The action choices of evaluation and rollouts, shared with the libtorch-free policies.
pub use auv_policy::act::{argmax, sample};
pub use auv_rollout::sequences;
use auv_rollout::{LocalEnvs, PolicyWeights, RolloutSource, Shard};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::nn;
use tch::{Device, Kind, Tensor};

/// The network's weights as `model.safetensors` bytes, named as a checkpoint names them.
pub fn weights_bytes(vs: &nn::VarStore) -> Result<Vec<u8>> {
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let mut data = Vec::with_capacity(vars.len());
    for (name, t) in &vars {
        let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        let v = Vec::<f32>::try_from(t.detach().to_kind(Kind::Float).reshape([-1]))?;
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        data.push((name.clone(), shape, bytes));
    }
    let views = data
        .iter()
        .map(|(n, shape, bytes)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes)
                .map(|v| (n.as_str(), v))
        })
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| crate::error::AgentError::Other(format!("weights: {e}")))?;
    safetensors::serialize(views, None)
        .map_err(|e| crate::error::AgentError::Other(format!("weights: {e}")))
}

/// Scalars of one minibatch's loss.
pub struct LossParts {
    pub loss: Tensor,
    /// The loss's value term alone (on the graph), for its gradient diagnostic.
    pub value_term: Tensor,
    pub policy: f64,
    pub value: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_frac: f64,
}

/// Normalises the advantages of the valid steps to zero mean and unit variance (padding is
/// left untouched). Done on the host: a minibatch is only a few hundred numbers.
pub fn normalize_advantages(adv: &mut [f32], valid: &[f32]) {
    let n: f64 = valid.iter().map(|&v| v as f64).sum::<f64>().max(1.0);
    let mean = adv
        .iter()
        .zip(valid)
        .map(|(&a, &v)| (a * v) as f64)
        .sum::<f64>()
        / n;
    let var = adv
        .iter()
        .zip(valid)
        .map(|(&a, &v)| v as f64 * (a as f64 - mean).powi(2))
        .sum::<f64>()
        / n;
    let scale = 1.0 / (var.sqrt() + 1e-8);
    for (a, &v) in adv.iter_mut().zip(valid) {
        if v > 0.0 {
            *a = ((*a as f64 - mean) * scale) as f32;
        }
    }
}

/// Host-side inputs of one minibatch's loss, one entry per (padded) step.
pub struct LossInputs<'a> {
    pub old_logp: &'a [f32],
    /// Advantages, already normalised if wanted ([`normalize_advantages`]).
    pub adv: &'a [f32],
    pub returns: &'a [f32],
    /// Entropy of the policy at each step (logged; the bonus uses `entropy_t`).
    pub entropy: &'a [f32],
    /// 1.0 on real steps, 0.0 on padding.
    pub valid: &'a [f32],
}

/// The PPO loss (eq 4). `new_logp` and `new_value` (`[M]`, on the graph) are the only tensors;
/// everything that needs no gradient is computed on the host from one copy of each.
///
/// The clipped surrogate `max(-A r, -A clip(r, 1-e, 1+e))` has gradient `-A dr` where the
/// unclipped term is the larger and 0 where the clipped one is (it is constant there), so the
/// graph holds `dot(r, w)` with `w = -A [not clipped] valid / n`: three nodes instead of seven.
/// `entropy_t` is the entropy on the graph when the bonus is non-zero.
pub fn ppo_loss(
    new_logp: &Tensor,
    new_value: &Tensor,
    entropy_t: Option<&Tensor>,
    x: &LossInputs,
    cfg: &PpoConfig,
) -> Result<LossParts> {
    let n = x.valid.iter().sum::<f32>().max(1.0) as f64;
    let new_lp = Vec::<f32>::try_from(new_logp.detach())?;
    let value = Vec::<f32>::try_from(new_value.detach())?;
    let m = x.valid.len();
    let (mut pg, mut vf, mut ent, mut kl, mut clipped) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let mut w_pg = vec![0.0f32; m];
    let mut w_vf = vec![0.0f32; m];
    for i in 0..m.min(new_lp.len()).min(value.len()) {
        if x.valid[i] == 0.0 {
            continue;
        }
        let (a, log_r) = (x.adv[i] as f64, (new_lp[i] - x.old_logp[i]) as f64);
        let r = log_r.exp();
        let rc = r.clamp(1.0 - cfg.clip, 1.0 + cfg.clip);
        let (unclipped, clip_term) = (-a * r, -a * rc);
        pg += unclipped.max(clip_term);
        if unclipped >= clip_term {
            w_pg[i] = (-a / n) as f32;
        }
        vf += (value[i] as f64 - x.returns[i] as f64).powi(2);
        w_vf[i] = (cfg.vf_coef / n) as f32;
        ent += x.entropy[i] as f64;
        kl += (r - 1.0) - log_r;
        clipped += ((r - 1.0).abs() > cfg.clip) as u8 as f64;
    }
    let old = Tensor::from_slice(x.old_logp);
    let ratio = (new_logp - old).exp();
    let err = new_value - Tensor::from_slice(x.returns);
    let value_term = err.square().dot(&Tensor::from_slice(&w_vf));
    let mut loss = ratio.dot(&Tensor::from_slice(&w_pg)) + &value_term;
    if let (Some(e), true) = (entropy_t, cfg.ent_coef != 0.0) {
        let w: Vec<f32> = x
            .valid
            .iter()
            .map(|&v| (v as f64 * cfg.ent_coef / n) as f32)
            .collect();
        loss -= e.dot(&Tensor::from_slice(&w));
    }
    Ok(LossParts {
        loss,
        value_term,
        policy: pg / n,
        value: vf / n,
        entropy: ent / n,
        approx_kl: kl / n,
        clip_frac: clipped / n,
    })
}

/// One step of every env in the rollout, row `t * B + b`.
pub struct Rollout {
    pub steps: usize,
    pub envs: usize,
    pub obs_len: usize,
    /// Normalised observations the policy saw.
    pub obs: Vec<f32>,
    pub mask: Vec<u8>,
    pub actions: Vec<i64>,
    pub logp: Vec<f32>,
    /// Values, rewards and episode ends, as GAE reads them.
    pub transitions: Transitions,
    /// Step t is the first of an episode.
    pub starts: Vec<bool>,
    /// LSTM state before each row, `[T][layers][B][H]`, filled at sequence starts (the only rows
    /// the update reads).
    pub h: Vec<f32>,
    pub c: Vec<f32>,
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct UpdateStats {
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub explained_variance: f64,
    pub minibatches: usize,
    pub epochs_run: usize,
    /// Largest |log pi_new - log pi_old| over the first minibatch, before any step: the update
    /// must reproduce the rollout's log-probabilities (same states, masks and inputs), so this
    /// is ~1e-6 unless something is inconsistent.
    pub first_logp_drift: f64,
    /// As `first_logp_drift` for the values, relative to max(1, |v|): the critic must see the
    /// rollout's states too (its own LSTM's with `critic-lstm` heads).
    pub first_value_drift: f64,
    /// Gradient norms on the LSTM's weights of the first minibatch's loss without its value
    /// term (`lstm_grad_policy`) and of the value term alone (`lstm_grad_value`, 0 with a
    /// detached critic): how hard the actor and the critic pull on the features both read.
    pub lstm_grad_policy: f64,
    pub lstm_grad_value: f64,
}

/// The network, its optimiser and normalisers: what a checkpoint holds.
pub struct Agent {
    pub vs: nn::VarStore,
    pub net: Net,
    pub obs_len: usize,
    pub obs_norm: Option<RunningMeanStd>,
}

impl Agent {
    pub fn new(cfg: &PpoConfig, obs_len: usize, seed: u64) -> Self {
        tch::manual_seed(mix(seed) as i64);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = Net::new(
            &vs.root(),
            obs_len as i64,
            cfg.lstm_hidden as i64,
            cfg.lstm_layers as i64,
            cfg.fc_hidden as i64,
            cfg.heads,
        );
        let obs_norm = cfg.norm_obs.then(|| RunningMeanStd::new(obs_len));
        Self {
            vs,
            net,
            obs_len,
            obs_norm,
        }
    }

    /// Normalised copy of the batch's observations.
    pub fn prepare_obs(&self, batch: &StepBatch, clip: f64) -> Vec<f32> {
        let mut obs = batch.obs.clone();
        if let Some(norm) = &self.obs_norm {
            for row in obs.chunks_exact_mut(self.obs_len) {
                norm.apply(row, clip);
            }
        }
        obs
    }

    /// One step for `n` envs: probabilities `[n * 6]`, values `[n]`, new state.
    pub fn step(
        &self,
        obs: &[f32],
        mask_bits: &[u8],
        state: &State,
    ) -> Result<(Vec<f32>, Vec<f32>, State)> {
        let n = mask_bits.len() as i64;
        tch::no_grad(|| {
            let x = Tensor::from_slice(obs).view([n, 1, self.obs_len as i64]);
            let (logits, value, state) = self.net.forward_seq(&x, state);
            let logp =
                model::masked_log_softmax(&logits.view([n, 6]), &model::mask_tensor(mask_bits));
            let p = Vec::<f32>::try_from(logp.exp().view([-1]))?;
            let v = Vec::<f32>::try_from(value.view([-1]))?;
            Ok((p, v, state))
        })
    }
}

/// The optimiser, its network and normalisers, fed by a [`RolloutSource`]: environments in
/// this process ([`LocalEnvs`]) or rollout workers.
pub struct Learner {
    pub cfg: PpoConfig,
    pub agent: Agent,
    pub opt: FlatAdam,
    pub source: Box<dyn RolloutSource>,
    pub seed: u64,
    pub reward_scaler: Option<RewardScaler>,
    /// The rollout no longer updates the observation statistics.
    pub obs_norm_frozen: bool,
    pub episodes_started: u64,
    pub episodes_done: u64,
    pub global_step: u64,
    pub updates: u64,
}

impl Learner {
    /// A learner over `env` in this process (in process, or a bus whose master is here).
    pub fn new(
        cfg: PpoConfig,
        agent: Agent,
        env: impl VecEnv + 'static,
        seed: u64,
    ) -> Result<Self> {
        Self::with_env(cfg, agent, Box::new(env), seed)
    }

    /// [`Learner::new`] for an environment chosen at run time (in process or over a bus).
    pub fn with_env(cfg: PpoConfig, agent: Agent, env: Box<dyn VecEnv>, seed: u64) -> Result<Self> {
        let source = LocalEnvs::new(env, cfg.clone(), seed);
        Ok(Self::with_source(cfg, agent, Box::new(source), seed))
    }

    /// A learner whose rollouts come from `source`.
    pub fn with_source(
        cfg: PpoConfig,
        agent: Agent,
        source: Box<dyn RolloutSource>,
        seed: u64,
    ) -> Self {
        let opt = FlatAdam::new(&agent.vs, cfg.lr, 1e-5);
        let reward_scaler = cfg
            .norm_reward
            .then(|| RewardScaler::new(cfg.envs, cfg.gamma));
        Self {
            cfg,
            agent,
            opt,
            source,
            seed,
            reward_scaler,
            obs_norm_frozen: false,
            episodes_started: 0,
            episodes_done: 0,
            global_step: 0,
            updates: 0,
        }
    }

    /// Starts fresh episodes in every env (also after a resume).
    pub fn reset_envs(&mut self) -> Result<()> {
        Ok(self.source.reset(self.updates)?)
    }

    fn rng(&self, salt: u64) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(mix(mix(self.seed) ^ mix(self.updates) ^ salt))
    }

    /// The policy of the current version as workers receive it.
    pub fn policy_weights(&self) -> Result<PolicyWeights> {
        Ok(PolicyWeights {
            version: self.updates,
            obs_norm: self.agent.obs_norm.clone(),
            safetensors: weights_bytes(&self.agent.vs)?,
        })
    }

    /// Collects one rollout with the current weights, logging the episodes it ends.
    pub fn collect(
        &mut self,
        on_episode: &mut dyn FnMut(&EpisodeLog) -> Result<()>,
    ) -> Result<Rollout> {
        let w = self.policy_weights()?;
        let shards = self.source.collect(&w, self.updates)?;
        let shard = Shard::join(shards).map_err(auv_rollout::Error::from)?;
        self.absorb(shard, w.obs_norm.as_ref(), on_episode)
    }

    /// Takes in one joined shard collected with observation statistics `norm`: logs its
    /// episodes, scales its rewards, and moves the observation statistics on.
    fn absorb(
        &mut self,
        sh: Shard,
        norm: Option<&RunningMeanStd>,
        on_episode: &mut dyn FnMut(&EpisodeLog) -> Result<()>,
    ) -> Result<Rollout> {
        let (t_len, b, l) = (sh.steps as usize, sh.envs as usize, sh.obs_len as usize);
        let rows = t_len * b;
        let mut rewards = Vec::with_capacity(rows);
        for t in 0..t_len {
            let r = t * b..(t + 1) * b;
            let raw = &sh.rewards[r.clone()];
            let learn = match &mut self.reward_scaler {
                Some(s) => {
                    let done: Vec<bool> = sh.terminated[r.clone()]
                        .iter()
                        .zip(&sh.truncated[r])
                        .map(|(&a, &b)| a || b)
                        .collect();
                    s.scale(raw, &done, self.cfg.reward_clip)
                }
                None => raw.to_vec(),
            };
            rewards.extend(learn.iter().map(|r| (r * self.cfg.reward_scale) as f32));
        }
        let start_step = self.global_step;
        for e in &sh.episodes {
            self.episodes_done += 1;
            on_episode(&EpisodeLog {
                episode: self.episodes_done - 1,
                global_step: start_step + (e.t as u64 + 1) * b as u64,
                ret: e.ret,
                length: e.length,
                outcome: e.outcome,
                seed: e.seed,
            })?;
        }
        self.episodes_started += sh.episodes_started as u64;
        self.global_step += rows as u64;
        // The statistics take in the raw observations; the update sees them as the policy did,
        // normalised with the statistics it acted with.
        if let (Some(n), false) = (&mut self.agent.obs_norm, self.obs_norm_frozen) {
            n.update(&sh.obs);
        }
        let mut obs = sh.obs;
        if let Some(n) = norm {
            obs.chunks_exact_mut(l)
                .for_each(|r| n.apply(r, self.cfg.obs_clip));
        }
        let (layers, hidden) = (sh.layers as usize, sh.hidden as usize);
        let width = layers * b * hidden;
        let (mut h, mut c) = (vec![0f32; t_len * width], vec![0f32; t_len * width]);
        for s in &sh.seq_states {
            let (t, e) = (s.row as usize / b, s.row as usize % b);
            for k in 0..layers {
                let at = t * width + (k * b + e) * hidden;
                h[at..at + hidden].copy_from_slice(&s.h[k * hidden..(k + 1) * hidden]);
                c[at..at + hidden].copy_from_slice(&s.c[k * hidden..(k + 1) * hidden]);
            }
        }
        Ok(Rollout {
            steps: t_len,
            envs: b,
            obs_len: l,
            obs,
            mask: sh.mask,
            actions: sh.actions.iter().map(|&a| a as i64).collect(),
            logp: sh.logp,
            transitions: Transitions {
                values: sh.values,
                rewards,
                terminated: sh.terminated,
                truncated: sh.truncated,
                trunc_value: sh.trunc_value,
                last_value: sh.last_value,
            },
            starts: sh.starts,
            h,
            c,
        })
    }

    /// [`UpdateStats::lstm_grad_policy`] and [`UpdateStats::lstm_grad_value`] of `parts`
    /// (autograd's `grad`, so nothing accumulates into the weights' gradients).
    fn lstm_gradient_norms(&self, parts: &LossParts) -> Result<(f64, f64)> {
        let lstm: Vec<Tensor> = self
            .agent
            .vs
            .variables()
            .into_iter()
            .filter(|(name, _)| name.starts_with("lstm."))
            .map(|(_, t)| t)
            .collect();
        // A weight the term does not reach gets an undefined gradient: it contributes 0.
        let norm = |t: &Tensor| -> Result<f64> {
            let grads = Tensor::f_run_backward(&[t], &lstm, true, false)?;
            let mut sq = 0.0;
            for g in grads.iter().filter(|g| g.defined()) {
                sq += f64::try_from(g.square().sum(Kind::Double))?;
            }
            Ok(sq.sqrt())
        };
        Ok((
            norm(&(&parts.loss - &parts.value_term))?,
            norm(&parts.value_term)?,
        ))
    }

    /// The clipped PPO update on one rollout.
    pub fn update(&mut self, ro: &Rollout, lr: f64) -> Result<UpdateStats> {
        let (t_len, b, l) = (ro.steps, ro.envs, ro.obs_len);
        let n_rows = t_len * b;
        let cfg = self.cfg.clone();
        self.opt.set_lr(lr);

        let (adv, ret) = ro.transitions.gae(cfg.gamma as f32, cfg.gae_lambda as f32);

        let seq = cfg.seq_len;
        let chunks = sequences(&ro.starts, t_len, b, seq);
        let (layers, hidden) = (
            self.agent.net.layers as usize,
            self.agent.net.hidden as usize,
        );
        // The recorded LSTM states, row-major [T, layers, B, H].
        let (h_all, c_all) = (&ro.h, &ro.c);

        let n_mb = (n_rows / cfg.minibatch).max(1);
        let per_mb = chunks.len().div_ceil(n_mb);
        let mut rng = self.rng(2);
        let mut order: Vec<usize> = (0..chunks.len()).collect();
        let mut stats = UpdateStats::default();
        let mut sums = [0.0f64; 5];
        let mut count = 0usize;
        let mut mb_data = Minibatch {
            h0: vec![Vec::new(); layers],
            c0: vec![Vec::new(); layers],
            ..Minibatch::default()
        };
        'epochs: for epoch in 0..cfg.epochs {
            order.shuffle(&mut rng);
            stats.epochs_run = epoch + 1;
            for mb in order.chunks(per_mb) {
                // Gather on the host: one tensor per input instead of an index_select each.
                let d = &mut mb_data;
                d.clear();
                for &ci in mb {
                    let ch = &chunks[ci];
                    let (t0, e) = (ch[0] / b, ch[0] % b);
                    for k in 0..layers {
                        let at = ((t0 * layers + k) * b + e) * hidden;
                        d.h0[k].extend_from_slice(&h_all[at..at + hidden]);
                        d.c0[k].extend_from_slice(&c_all[at..at + hidden]);
                    }
                    for j in 0..seq {
                        match ch.get(j) {
                            Some(&r) => {
                                d.obs.extend_from_slice(&ro.obs[r * l..(r + 1) * l]);
                                d.blocked.extend((0..6).map(|a| ro.mask[r] & (1 << a) == 0));
                                d.act.push(ro.actions[r]);
                                d.old_logp.push(ro.logp[r]);
                                d.adv.push(adv[r]);
                                d.ret.push(ret[r]);
                                d.valid.push(1.0);
                            }
                            None => {
                                d.obs.extend(std::iter::repeat_n(0.0, l));
                                d.blocked.extend([false; 6]);
                                d.act.push(0);
                                d.old_logp.push(0.0);
                                d.adv.push(0.0);
                                d.ret.push(0.0);
                                d.valid.push(0.0);
                            }
                        }
                    }
                }
                if cfg.norm_adv {
                    normalize_advantages(&mut d.adv, &d.valid);
                }
                let n = mb.len() as i64;
                let state = |v: &[Vec<f32>]| {
                    let flat: Vec<f32> = v.concat();
                    Tensor::from_slice(&flat).view([layers as i64, n, hidden as i64])
                };
                let x = Tensor::from_slice(&d.obs).view([n, seq as i64, l as i64]);
                let (logits, value, _) = self
                    .agent
                    .net
                    .forward_flat(&x, &nn::LSTMState((state(&d.h0), state(&d.c0))));
                // Skip the mask kernel when nothing is masked (always, without the shield).
                let logits = if d.blocked.iter().any(|&b| b) {
                    logits.masked_fill(
                        &Tensor::from_slice(&d.blocked).view([-1, 6]),
                        model::MASKED_LOGIT,
                    )
                } else {
                    logits
                };
                let logp_all = logits.log_softmax(-1, Kind::Float);
                let a = Tensor::from_slice(&d.act).view([-1, 1]);
                let new_logp = logp_all.gather(1, &a, false).squeeze_dim(1);
                // With no entropy bonus (Table 1) the entropy is only logged: computed on the host.
                let ent_t = (cfg.ent_coef != 0.0).then(|| model::entropy(&logp_all));
                let logp_host = Vec::<f32>::try_from(logp_all.detach().view([-1]))?;
                d.entropy.clear();
                d.entropy.extend(
                    logp_host
                        .chunks_exact(6)
                        .map(|lp| -lp.iter().map(|&x| x.exp() * x).sum::<f32>()),
                );
                if count == 0 {
                    let lp = Vec::<f32>::try_from(new_logp.detach())?;
                    stats.first_logp_drift = lp
                        .iter()
                        .zip(&d.old_logp)
                        .zip(&d.valid)
                        .filter(|(_, &v)| v > 0.0)
                        .map(|((a, b), _)| (a - b).abs() as f64)
                        .fold(0.0, f64::max);
                    let v = Vec::<f32>::try_from(value.detach())?;
                    let rollout = &ro.transitions.values;
                    stats.first_value_drift = mb
                        .iter()
                        .enumerate()
                        .flat_map(|(i, &ci)| {
                            chunks[ci]
                                .iter()
                                .enumerate()
                                .map(move |(j, &r)| (i * seq + j, r))
                        })
                        .map(|(at, r)| {
                            ((v[at] - rollout[r]).abs() / rollout[r].abs().max(1.0)) as f64
                        })
                        .fold(0.0, f64::max);
                }
                let parts = ppo_loss(
                    &new_logp,
                    &value,
                    ent_t.as_ref(),
                    &LossInputs {
                        old_logp: &d.old_logp,
                        adv: &d.adv,
                        returns: &d.ret,
                        entropy: &d.entropy,
                        valid: &d.valid,
                    },
                    &cfg,
                )?;
                if count == 0 {
                    (stats.lstm_grad_policy, stats.lstm_grad_value) =
                        self.lstm_gradient_norms(&parts)?;
                }
                self.opt.zero_grad();
                parts.loss.backward();
                self.opt.clip_grad_norm(cfg.max_grad_norm)?;
                self.opt.step();
                for (s, v) in sums.iter_mut().zip([
                    parts.policy,
                    parts.value,
                    parts.entropy,
                    parts.approx_kl,
                    parts.clip_frac,
                ]) {
                    *s += v;
                }
                count += 1;
                if cfg.target_kl.is_some_and(|k| parts.approx_kl > 1.5 * k) {
                    break 'epochs;
                }
            }
        }
        let c = count.max(1) as f64;
        stats.policy_loss = sums[0] / c;
        stats.value_loss = sums[1] / c;
        stats.entropy = sums[2] / c;
        stats.approx_kl = sums[3] / c;
        stats.clip_fraction = sums[4] / c;
        stats.minibatches = count;
        stats.explained_variance = explained_variance(&ro.transitions.values, &ret);
        self.updates += 1;
        Ok(stats)
    }
}

/// Host buffers of one minibatch, `[N, seq]` row-major, reused across minibatches.
#[derive(Default)]
struct Minibatch {
    obs: Vec<f32>,
    /// True where the action is masked out.
    blocked: Vec<bool>,
    act: Vec<i64>,
    old_logp: Vec<f32>,
    adv: Vec<f32>,
    ret: Vec<f32>,
    valid: Vec<f32>,
    entropy: Vec<f32>,
    /// Initial LSTM state per layer, `[N, H]` each.
    h0: Vec<Vec<f32>>,
    c0: Vec<Vec<f32>>,
}

impl Minibatch {
    fn clear(&mut self) {
        self.obs.clear();
        self.blocked.clear();
        self.act.clear();
        self.old_logp.clear();
        self.adv.clear();
        self.ret.clear();
        self.valid.clear();
        for v in self.h0.iter_mut().chain(self.c0.iter_mut()) {
            v.clear();
        }
    }
}

/// 1 - Var(returns - values) / Var(returns); NaN when the returns are constant.
pub fn explained_variance(values: &[f32], returns: &[f32]) -> f64 {
    let n = returns.len() as f64;
    if n == 0.0 {
        return f64::NAN;
    }
    let var = |x: &mut dyn Iterator<Item = f64>| {
        let v: Vec<f64> = x.collect();
        let m = v.iter().sum::<f64>() / n;
        v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n
    };
    let vr = var(&mut returns.iter().map(|&x| x as f64));
    if vr == 0.0 {
        return f64::NAN;
    }
    1.0 - var(&mut returns.iter().zip(values).map(|(&r, &v)| (r - v) as f64)) / vr
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg_loss() -> PpoConfig {
        PpoConfig {
            norm_adv: false,
            vf_coef: 0.5,
            ent_coef: 0.01,
            clip: 0.2,
            ..PpoConfig::default()
        }
    }

    #[test]
    fn clipped_loss_matches_hand_computation() {
        let cfg = cfg_loss();
        // ratios 1.5 (clipped for A>0), 0.5 (clipped for A<0 -> max picks the clipped), 1.1, padding.
        let new = Tensor::from_slice(&[1.5f32.ln(), 0.5f32.ln(), 1.1f32.ln(), 3.0]);
        let value = Tensor::from_slice(&[1.0f32, 0.0, 2.0, 50.0]);
        let x = LossInputs {
            old_logp: &[0.0, 0.0, 0.0, 0.0],
            adv: &[2.0, -1.0, 1.0, 100.0],
            returns: &[0.0, 1.0, 2.0, 0.0],
            entropy: &[1.0, 1.0, 1.0, 9.0],
            valid: &[1.0, 1.0, 1.0, 0.0],
        };
        let p = ppo_loss(&new, &value, None, &x, &cfg).unwrap();
        // pg per step: max(-A r, -A clip(r)) = max(-3, -2.4) = -2.4; max(0.5, 0.8) = 0.8; -1.1.
        let pg = (-2.4 + 0.8 - 1.1) / 3.0;
        assert!((p.policy - pg).abs() < 1e-5, "{}", p.policy);
        assert!((p.value - 2.0 / 3.0).abs() < 1e-6);
        assert!((p.entropy - 1.0).abs() < 1e-6);
        assert!((p.clip_frac - 2.0 / 3.0).abs() < 1e-6);
        let kl = ((0.5 - 1.5f64.ln()) + (-0.5 - 0.5f64.ln()) + (0.1 - 1.1f64.ln())) / 3.0;
        assert!((p.approx_kl - kl).abs() < 1e-5);
    }

    /// The reduced graph must give exactly the gradients of the textbook clipped loss.
    #[test]
    fn clipped_loss_gradient_equals_the_textbook_formulation() {
        let cfg = cfg_loss();
        tch::manual_seed(5);
        let m = 64;
        let opts = (Kind::Float, tch::Device::Cpu);
        let new0 = Tensor::randn([m], opts) * 0.3;
        let val0 = Tensor::randn([m], opts);
        let ent0 = Tensor::rand([m], opts);
        let old = Tensor::randn([m], opts) * 0.3;
        let adv = Tensor::randn([m], opts);
        let ret = Tensor::randn([m], opts);
        let valid = Tensor::rand([m], opts).gt(0.2).to_kind(Kind::Float);
        let host = |t: &Tensor| Vec::<f32>::try_from(t).unwrap();
        let leaf = |t: &Tensor| t.copy().set_requires_grad(true);

        // Ours.
        let (new_a, val_a, ent_a) = (leaf(&new0), leaf(&val0), leaf(&ent0));
        let (old_h, adv_h, ret_h, ent_h, valid_h) = (
            host(&old),
            host(&adv),
            host(&ret),
            host(&ent0),
            host(&valid),
        );
        let x = LossInputs {
            old_logp: &old_h,
            adv: &adv_h,
            returns: &ret_h,
            entropy: &ent_h,
            valid: &valid_h,
        };
        let ours = ppo_loss(&new_a, &val_a, Some(&ent_a), &x, &cfg).unwrap();
        ours.loss.backward();

        // Textbook: masked means of max(-A r, -A clip(r)), (v - R)^2 and the entropy.
        let (new_b, val_b, ent_b) = (leaf(&new0), leaf(&val0), leaf(&ent0));
        let n = valid.sum(Kind::Float);
        let mean = |t: &Tensor| (t * &valid).sum(Kind::Float) / &n;
        let r = (&new_b - &old).exp();
        let pg = mean(&(-&adv * &r).maximum(&(-&adv * r.clamp(0.8, 1.2))));
        let vf = mean(&(&val_b - &ret).square());
        let loss: Tensor = &pg + vf * 0.5 - mean(&ent_b) * 0.01;
        loss.backward();

        let close = |a: &Tensor, b: &Tensor| f64::try_from((a - b).abs().max()).unwrap();
        assert!(close(&new_a.grad(), &new_b.grad()) < 1e-6);
        assert!(close(&val_a.grad(), &val_b.grad()) < 1e-6);
        assert!(close(&ent_a.grad(), &ent_b.grad()) < 1e-6);
        assert!((ours.policy - f64::try_from(&pg).unwrap()).abs() < 1e-5);
        assert!(ours.clip_frac > 0.0, "the case should exercise clipping");
        assert!(f64::try_from(new_a.grad().abs().sum(Kind::Float)).unwrap() > 0.0);
    }

    #[test]
    fn advantages_normalise_over_valid_steps_only() {
        let mut adv = [1.0f32, 3.0, 100.0, 5.0];
        normalize_advantages(&mut adv, &[1.0, 1.0, 0.0, 1.0]);
        // Valid values 1, 3, 5: mean 3, population std sqrt(8/3).
        let s = (8.0f32 / 3.0).sqrt();
        for (got, want) in adv.iter().zip([-2.0 / s, 0.0, 100.0, 2.0 / s]) {
            assert!((got - want).abs() < 1e-5, "{adv:?}");
        }
    }
}

#[cfg(test)]
mod env_tests {
    use super::*;
    use crate::config::Heads;
    use auv_bridge::env::InProcessEnv;
    use auv_plugins::scene::Scene;

    const OPEN: &str = r#"
name = "open"
description = "no obstacle"
[world]
min = [-6, -1, 0]
max = [6, 13, 10]
start = [0, 0, 5]
target = [0, 10, 5]
auv_radius = 0.5
step_limit = 200
"#;

    /// A learner of `cfg` on `scene` and its first rollout.
    fn first_rollout(cfg: PpoConfig, scene: Scene) -> (Learner, Rollout) {
        let sim = cfg.sim_config(scene);
        let agent = Agent::new(&cfg, sim.obs.len(), 5);
        let n = cfg.envs;
        let mut l = Learner::new(cfg, agent, InProcessEnv::new(sim, n), 5).unwrap();
        l.reset_envs().unwrap();
        let ro = l.collect(&mut |_| Ok(())).unwrap();
        (l, ro)
    }

    /// The update must see exactly what the rollout saw: same LSTM states at sequence starts,
    /// same masks and inputs, hence the same log-probabilities before its first step.
    #[test]
    fn update_reproduces_the_rollout_log_probabilities() {
        let scene = Scene::load("corridor").unwrap();
        let cfg = PpoConfig {
            envs: 4,
            rollout_steps: 1024,
            ..PpoConfig::preset("cpm-lstm-ppo+").unwrap()
        };
        let (mut l, ro) = first_rollout(cfg, scene);
        assert!(
            ro.mask.iter().any(|&m| m != 0b11_1111),
            "the shield should mask some moves"
        );
        assert!(
            ro.starts.iter().skip(4).any(|&s| s),
            "no episode ended in the rollout"
        );
        let stats = l.update(&ro, 1e-4).unwrap();
        assert!(stats.first_logp_drift < 1e-5, "{}", stats.first_logp_drift);
        assert!(
            stats.first_value_drift < 1e-5,
            "{}",
            stats.first_value_drift
        );
        // Both losses reach the LSTM of `separate` heads.
        assert!(stats.lstm_grad_policy > 0.0 && stats.lstm_grad_policy.is_finite());
        assert!(stats.lstm_grad_value > 0.0 && stats.lstm_grad_value.is_finite());
    }

    /// The gradient diagnostic: with a detached critic the value sends nothing into the LSTM.
    #[test]
    fn a_detached_critic_reports_no_value_gradient_on_the_lstm() {
        let scene = Scene::load("corridor").unwrap();
        let cfg = PpoConfig {
            envs: 2,
            rollout_steps: 256,
            epochs: 1,
            heads: Heads::Detached,
            ..PpoConfig::preset("cpm-lstm-ppo").unwrap()
        };
        let (mut l, ro) = first_rollout(cfg, scene);
        let stats = l.update(&ro, 1e-4).unwrap();
        assert_eq!(stats.lstm_grad_value, 0.0);
        assert!(stats.lstm_grad_policy > 0.0 && stats.lstm_grad_policy.is_finite());
    }

    /// With a critic LSTM the rollout's states hold both LSTMs' layers and the update restores
    /// them: the log-probabilities are the rollout's, and the value's loss leaves the actor's
    /// LSTM alone.
    #[test]
    fn a_critic_lstm_update_restores_the_rollouts_states() {
        let scene = Scene::load("corridor").unwrap();
        let cfg = PpoConfig {
            envs: 4,
            rollout_steps: 1024,
            epochs: 1,
            heads: Heads::CriticLstm,
            ..PpoConfig::preset("lstm-ppo").unwrap()
        };
        let (mut l, ro) = first_rollout(cfg, scene);
        assert!(
            ro.starts.iter().skip(4).any(|&s| s),
            "no episode ended in the rollout"
        );
        let stats = l.update(&ro, 1e-4).unwrap();
        assert!(stats.first_logp_drift < 1e-5, "{}", stats.first_logp_drift);
        assert!(
            stats.first_value_drift < 1e-5,
            "{}",
            stats.first_value_drift
        );
        assert_eq!(stats.lstm_grad_value, 0.0);
        assert!(stats.lstm_grad_policy > 0.0 && stats.lstm_grad_policy.is_finite());
    }

    /// A frozen normaliser keeps its statistics through a rollout; an unfrozen one takes them in.
    #[test]
    fn frozen_observation_statistics_do_not_move() {
        let scene = Scene::load("corridor").unwrap();
        let cfg = PpoConfig {
            envs: 2,
            rollout_steps: 64,
            ..PpoConfig::preset("cpm-lstm-ppo+").unwrap()
        };
        let sim = cfg.sim_config(scene);
        let stats_after_rollout = |frozen: bool| {
            let agent = Agent::new(&cfg, sim.obs.len(), 5);
            let env = InProcessEnv::new(sim.clone(), 2);
            let mut l = Learner::new(cfg.clone(), agent, env, 5).unwrap();
            l.obs_norm_frozen = frozen;
            l.reset_envs().unwrap();
            let before = l.agent.obs_norm.clone().unwrap();
            l.collect(&mut |_| Ok(())).unwrap();
            (before, l.agent.obs_norm.clone().unwrap())
        };
        let (before, after) = stats_after_rollout(true);
        assert_eq!(before, after);
        let (before, after) = stats_after_rollout(false);
        assert!(
            after.count > before.count + 60.0,
            "{} -> {}",
            before.count,
            after.count
        );
        assert_ne!(before.mean, after.mean);
    }

    #[test]
    fn rollout_rows_pair_each_action_with_its_reward() {
        let scene = Scene::parse(OPEN, "open.toml").unwrap();
        let cfg = PpoConfig {
            envs: 2,
            rollout_steps: 200,
            reward_scale: 1.0,
            ..PpoConfig::preset("cpm-lstm-ppo").unwrap()
        };
        let sim = cfg.sim_config(scene);
        let agent = Agent::new(&cfg, sim.obs.len(), 3);
        let mut l = Learner::new(cfg, agent, InProcessEnv::new(sim, 2), 3).unwrap();
        l.reset_envs().unwrap();
        let ro = l.collect(&mut |_| Ok(())).unwrap();
        let mut checked = 0;
        for row in 0..ro.steps * ro.envs {
            if ro.transitions.terminated[row] || ro.transitions.truncated[row] {
                continue;
            }
            // In the open box, +y (action 2) always gets closer from the start line y = 0.
            let (a, r) = (ro.actions[row], ro.transitions.rewards[row]);
            let y_obs = ro.obs[row * ro.obs_len + 1];
            if a == 2 && y_obs < 0.0 {
                assert_eq!(r, 3.0, "row {row}");
                checked += 1;
            }
            if a == 3 && y_obs < 0.0 {
                assert_eq!(r, -4.0, "row {row}");
                checked += 1;
            }
        }
        assert!(checked > 20, "{checked}");
    }
}
