//! Recurrent PPO, CleanRL-style: collect a rollout, compute GAE, then run the clipped update
//! over minibatches of whole sequences. Read top to bottom:
//!
//! 1. [`gae`]: advantages with termination (no bootstrap) vs truncation (bootstrap the value of
//!    the final observation).
//! 2. [`ppo_loss`]: clipped surrogate, value loss, entropy, approx KL and clip fraction, as
//!    masked means over the valid steps of padded sequences.
//! 3. [`Learner::collect`]: steps the batched env, resetting each env's LSTM state when an
//!    episode starts, and records the state at every step.
//! 4. [`Learner::update`]: cuts each env's trajectory into sequences that start at episode starts
//!    (so none crosses an episode boundary), at most `seq_len` long; each minibatch goes through
//!    the LSTM in one call from the recorded state at its sequences' first steps.

use crate::config::PpoConfig;
use crate::error::Result;
use crate::model::{self, Net, State};
use crate::normalize::{RewardScaler, RunningMeanStd};
use auv_bridge::env::{InProcessEnv, StepBatch, VecEnv};
use auv_plugins::seed::{episode_seed, mix};
use auv_schemas::{Outcome, NUM_ACTIONS};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};

/// GAE(λ) over one environment's trajectory of `T` steps.
///
/// Step t ends an episode if `terminated[t]` (no bootstrap) or `truncated[t]` (bootstrap with
/// `trunc_value[t]`, the value of the final observation). `last_value` is the value of the
/// observation after the last step (used when step `T-1` does not end an episode).
/// Returns (advantages, returns = advantages + values).
#[allow(clippy::too_many_arguments)]
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    terminated: &[bool],
    truncated: &[bool],
    trunc_value: &[f32],
    last_value: f32,
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let t_len = rewards.len();
    let mut adv = vec![0.0; t_len];
    let mut next_adv = 0.0;
    for t in (0..t_len).rev() {
        let next_value = if t + 1 < t_len {
            values[t + 1]
        } else {
            last_value
        };
        let (delta, carry) = if terminated[t] {
            (rewards[t] - values[t], 0.0)
        } else if truncated[t] {
            (rewards[t] + gamma * trunc_value[t] - values[t], 0.0)
        } else {
            (
                rewards[t] + gamma * next_value - values[t],
                gamma * lambda * next_adv,
            )
        };
        adv[t] = delta + carry;
        next_adv = adv[t];
    }
    let ret = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

/// Scalars of one minibatch's loss.
pub struct LossParts {
    pub loss: Tensor,
    pub policy: f64,
    pub value: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_frac: f64,
}

fn masked_mean(x: &Tensor, valid: &Tensor, n: &Tensor) -> Tensor {
    (x * valid).sum(Kind::Float) / n
}

/// The PPO loss (eq 4) on `[N, T]` tensors; `valid` is 1.0 on real steps, 0.0 on padding.
#[allow(clippy::too_many_arguments)]
pub fn ppo_loss(
    new_logp: &Tensor,
    old_logp: &Tensor,
    adv: &Tensor,
    new_value: &Tensor,
    returns: &Tensor,
    entropy: &Tensor,
    valid: &Tensor,
    cfg: &PpoConfig,
) -> LossParts {
    let n = valid.sum(Kind::Float).clamp_min(1.0);
    let adv = if cfg.norm_adv {
        let mean = masked_mean(adv, valid, &n);
        let var = masked_mean(&(adv - &mean).square(), valid, &n);
        (adv - mean) / (var.sqrt() + 1e-8)
    } else {
        adv.shallow_clone()
    };
    let log_ratio = new_logp - old_logp;
    let ratio = log_ratio.exp();
    let pg1 = -&adv * &ratio;
    let pg2 = -&adv * ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip);
    let pg = masked_mean(&pg1.maximum(&pg2), valid, &n);
    let vf = masked_mean(&(new_value - returns).square(), valid, &n);
    let ent = masked_mean(entropy, valid, &n);
    let loss = &pg + cfg.vf_coef * &vf - cfg.ent_coef * &ent;
    let (approx_kl, clip_frac) = tch::no_grad(|| {
        let kl = masked_mean(&((&ratio - 1.0) - &log_ratio), valid, &n);
        let cf = masked_mean(
            &(&ratio - 1.0).abs().gt(cfg.clip).to_kind(Kind::Float),
            valid,
            &n,
        );
        (
            f64::try_from(kl).unwrap_or(f64::NAN),
            f64::try_from(cf).unwrap_or(f64::NAN),
        )
    });
    let scalar = |t: &Tensor| f64::try_from(t.detach()).unwrap_or(f64::NAN);
    LossParts {
        policy: scalar(&pg),
        value: scalar(&vf),
        entropy: scalar(&ent),
        approx_kl,
        clip_frac,
        loss,
    }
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
    pub values: Vec<f32>,
    /// Rewards as learned from (scaled).
    pub rewards: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    pub trunc_value: Vec<f32>,
    /// Step t is the first of an episode.
    pub starts: Vec<bool>,
    /// LSTM state before each step, `[layers, B, H]` per step.
    pub h: Vec<Tensor>,
    pub c: Vec<Tensor>,
    /// Value of the observation after the last step, per env.
    pub last_value: Vec<f32>,
}

/// A finished training episode (raw return).
#[derive(Debug, Clone, serde::Serialize)]
pub struct EpisodeLog {
    pub episode: u64,
    pub global_step: u64,
    #[serde(rename = "return")]
    pub ret: f64,
    pub length: u32,
    pub outcome: Outcome,
    pub seed: u64,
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
}

/// Samples from probabilities `p` (sums to 1) with one uniform draw.
pub fn sample(p: &[f32], u: f32) -> usize {
    let mut acc = 0.0;
    let mut last = 0;
    for (i, &x) in p.iter().enumerate() {
        if x > 0.0 {
            acc += x;
            last = i;
            if u < acc {
                return i;
            }
        }
    }
    last
}

pub fn argmax(p: &[f32]) -> usize {
    p.iter()
        .enumerate()
        .fold(0, |b, (i, &x)| if x > p[b] { i } else { b })
}

/// Seed of training episode `n` of a run with `seed` (disjoint in practice from evaluation
/// seeds, which use `episode_seed(eval_seed, j)` directly).
pub fn train_episode_seed(seed: u64, n: u64) -> u64 {
    episode_seed(mix(seed ^ 0x7472_6169_6e5f_7365), n)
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
    ) -> (Vec<f32>, Vec<f32>, State) {
        let n = mask_bits.len() as i64;
        tch::no_grad(|| {
            let x = Tensor::from_slice(obs).view([n, 1, self.obs_len as i64]);
            let (logits, value, state) = self.net.forward_seq(&x, state);
            let logp =
                model::masked_log_softmax(&logits.view([n, 6]), &model::mask_tensor(mask_bits));
            let p = Vec::<f32>::try_from(logp.exp().view([-1])).unwrap_or_default();
            let v = Vec::<f32>::try_from(value.view([-1])).unwrap_or_default();
            (p, v, state)
        })
    }
}

/// Rollout collection plus the update, over an in-process batched env.
pub struct Learner {
    pub cfg: PpoConfig,
    pub agent: Agent,
    pub opt: nn::Optimizer,
    pub env: InProcessEnv,
    pub seed: u64,
    state: State,
    pub reward_scaler: Option<RewardScaler>,
    /// Training episodes started so far (the next episode's seed index).
    pub episodes_started: u64,
    pub episodes_done: u64,
    pub global_step: u64,
    pub updates: u64,
    ep_return: Vec<f64>,
    ep_seed: Vec<u64>,
    starts: Vec<bool>,
}

impl Learner {
    pub fn new(cfg: PpoConfig, agent: Agent, env: InProcessEnv, seed: u64) -> Result<Self> {
        let opt = nn::Adam::default().eps(1e-5).build(&agent.vs, cfg.lr)?;
        let b = env.num_envs();
        let state = agent.net.zero_state(b as i64);
        let reward_scaler = cfg.norm_reward.then(|| RewardScaler::new(b, cfg.gamma));
        Ok(Self {
            cfg,
            agent,
            opt,
            env,
            seed,
            state,
            reward_scaler,
            episodes_started: 0,
            episodes_done: 0,
            global_step: 0,
            updates: 0,
            ep_return: vec![0.0; b],
            ep_seed: vec![0; b],
            starts: vec![true; b],
        })
    }

    /// Starts fresh episodes in every env (also after a resume).
    pub fn reset_envs(&mut self) -> Result<()> {
        for i in 0..self.env.num_envs() {
            let seed = train_episode_seed(self.seed, self.episodes_started);
            self.episodes_started += 1;
            self.env.reset_one(i, seed)?;
            self.ep_seed[i] = seed;
            self.ep_return[i] = 0.0;
            self.starts[i] = true;
        }
        self.state = self.agent.net.zero_state(self.env.num_envs() as i64);
        Ok(())
    }

    fn rng(&self, salt: u64) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(mix(mix(self.seed) ^ mix(self.updates) ^ salt))
    }

    /// Collects `steps_per_env` steps from every env.
    pub fn collect(&mut self, on_episode: &mut dyn FnMut(&EpisodeLog)) -> Result<Rollout> {
        let b = self.env.num_envs();
        let t_len = self.cfg.steps_per_env();
        let l = self.agent.obs_len;
        let mut rng = self.rng(1);
        let mut ro = Rollout {
            steps: t_len,
            envs: b,
            obs_len: l,
            obs: Vec::with_capacity(t_len * b * l),
            mask: Vec::with_capacity(t_len * b),
            actions: Vec::with_capacity(t_len * b),
            logp: Vec::with_capacity(t_len * b),
            values: Vec::with_capacity(t_len * b),
            rewards: Vec::with_capacity(t_len * b),
            terminated: Vec::with_capacity(t_len * b),
            truncated: Vec::with_capacity(t_len * b),
            trunc_value: vec![0.0; t_len * b],
            starts: Vec::with_capacity(t_len * b),
            h: Vec::with_capacity(t_len),
            c: Vec::with_capacity(t_len),
            last_value: vec![0.0; b],
        };
        let mut actions = vec![0u8; b];
        for t in 0..t_len {
            if let Some(norm) = &mut self.agent.obs_norm {
                norm.update(&self.env.batch().obs);
            }
            let obs = self.agent.prepare_obs(self.env.batch(), self.cfg.obs_clip);
            let mask = self.env.batch().action_mask.clone();
            ro.h.push(self.state.0 .0.shallow_clone());
            ro.c.push(self.state.0 .1.shallow_clone());
            let (p, v, state) = self.agent.step(&obs, &mask, &self.state);
            for i in 0..b {
                let pi = &p[i * NUM_ACTIONS..(i + 1) * NUM_ACTIONS];
                let a = sample(pi, rng.random::<f32>());
                actions[i] = a as u8;
                ro.actions.push(a as i64);
                ro.logp.push(pi[a].max(1e-30).ln());
            }
            ro.obs.extend_from_slice(&obs);
            ro.mask.extend_from_slice(&mask);
            ro.values.extend_from_slice(&v);
            ro.starts.extend_from_slice(&self.starts);
            self.state = state;

            let batch = self.env.step(&actions)?;
            self.global_step += b as u64;
            let raw = batch.reward.clone();
            let done: Vec<bool> = (0..b).map(|i| batch.done(i)).collect();
            let learn_r = match &mut self.reward_scaler {
                Some(s) => s.scale(&raw, &done, self.cfg.reward_clip),
                None => raw.clone(),
            };
            for i in 0..b {
                ro.rewards.push((learn_r[i] * self.cfg.reward_scale) as f32);
                ro.terminated.push(batch.terminated[i]);
                ro.truncated.push(batch.truncated[i]);
                self.ep_return[i] += raw[i];
            }
            // Time limit: bootstrap from the value of the final observation, before the reset.
            let trunc: Vec<usize> = (0..b).filter(|&i| batch.truncated[i]).collect();
            if !trunc.is_empty() {
                let idx = Tensor::from_slice(&trunc.iter().map(|&i| i as i64).collect::<Vec<_>>());
                let mut fobs = Vec::with_capacity(trunc.len() * l);
                let full = self.agent.prepare_obs(batch, self.cfg.obs_clip);
                let fmask: Vec<u8> = trunc.iter().map(|&i| batch.action_mask[i]).collect();
                for &i in &trunc {
                    fobs.extend_from_slice(&full[i * l..(i + 1) * l]);
                }
                let s = nn::LSTMState((
                    self.state.0 .0.index_select(1, &idx),
                    self.state.0 .1.index_select(1, &idx),
                ));
                let (_, fv, _) = self.agent.step(&fobs, &fmask, &s);
                for (k, &i) in trunc.iter().enumerate() {
                    ro.trunc_value[t * b + i] = fv[k];
                }
            }
            let outcomes: Vec<(Outcome, u32)> = (0..b)
                .map(|i| (batch.info[i].outcome, batch.info[i].tick))
                .collect();
            for i in 0..b {
                self.starts[i] = done[i];
                if done[i] {
                    self.episodes_done += 1;
                    on_episode(&EpisodeLog {
                        episode: self.episodes_done - 1,
                        global_step: self.global_step,
                        ret: self.ep_return[i],
                        length: outcomes[i].1,
                        outcome: outcomes[i].0,
                        seed: self.ep_seed[i],
                    });
                    let seed = train_episode_seed(self.seed, self.episodes_started);
                    self.episodes_started += 1;
                    self.env.reset_one(i, seed)?;
                    self.ep_seed[i] = seed;
                    self.ep_return[i] = 0.0;
                }
            }
            // A new episode starts from a zero LSTM state.
            let starts_t = Tensor::from_slice(
                &self
                    .starts
                    .iter()
                    .map(|&s| s as u8 as f32)
                    .collect::<Vec<_>>(),
            );
            self.state = model::reset_state(&self.state, &starts_t);
        }
        let obs = self.agent.prepare_obs(self.env.batch(), self.cfg.obs_clip);
        let (_, v, _) = self
            .agent
            .step(&obs, &self.env.batch().action_mask.clone(), &self.state);
        ro.last_value = v;
        Ok(ro)
    }

    /// The clipped PPO update on one rollout.
    pub fn update(&mut self, ro: &Rollout, lr: f64) -> Result<UpdateStats> {
        let (t_len, b, l) = (ro.steps, ro.envs, ro.obs_len);
        let n_rows = t_len * b;
        let cfg = self.cfg.clone();
        self.opt.set_lr(lr);

        // GAE per env; rows stay in `t * B + b` order.
        let mut adv = vec![0.0f32; n_rows];
        let mut ret = vec![0.0f32; n_rows];
        for e in 0..b {
            let col = |v: &[f32]| (0..t_len).map(|t| v[t * b + e]).collect::<Vec<_>>();
            let colb = |v: &[bool]| (0..t_len).map(|t| v[t * b + e]).collect::<Vec<_>>();
            let (a, r) = gae(
                &col(&ro.rewards),
                &col(&ro.values),
                &colb(&ro.terminated),
                &colb(&ro.truncated),
                &col(&ro.trunc_value),
                ro.last_value[e],
                cfg.gamma as f32,
                cfg.gae_lambda as f32,
            );
            for t in 0..t_len {
                adv[t * b + e] = a[t];
                ret[t * b + e] = r[t];
            }
        }

        let seq = cfg.seq_len;
        let chunks = sequences(&ro.starts, t_len, b, seq);

        // Flat tensors with one padding row at index n_rows.
        let pad = n_rows;
        let mut obs = ro.obs.clone();
        obs.extend(std::iter::repeat_n(0.0, l));
        let obs_t = Tensor::from_slice(&obs).view([n_rows as i64 + 1, l as i64]);
        let mut mask = ro.mask.clone();
        mask.push(0b11_1111);
        let mask_t = model::mask_tensor(&mask);
        let cat = |v: &[f32]| {
            let mut v = v.to_vec();
            v.push(0.0);
            Tensor::from_slice(&v)
        };
        let mut act = ro.actions.clone();
        act.push(0);
        let act_t = Tensor::from_slice(&act);
        let (old_logp_t, adv_t, ret_t) = (cat(&ro.logp), cat(&adv), cat(&ret));
        let mut valid = vec![1.0f32; n_rows];
        valid.push(0.0);
        let valid_t = Tensor::from_slice(&valid);
        // [T, layers, B, H] -> [T * B, layers, H], row t * B + b.
        let h_all = Tensor::stack(&ro.h, 0).permute([0, 2, 1, 3]).reshape([
            n_rows as i64,
            self.agent.net.layers,
            self.agent.net.hidden,
        ]);
        let c_all = Tensor::stack(&ro.c, 0).permute([0, 2, 1, 3]).reshape([
            n_rows as i64,
            self.agent.net.layers,
            self.agent.net.hidden,
        ]);

        let n_mb = (n_rows / cfg.minibatch).max(1);
        let per_mb = chunks.len().div_ceil(n_mb);
        let mut rng = self.rng(2);
        let mut order: Vec<usize> = (0..chunks.len()).collect();
        let mut stats = UpdateStats::default();
        let mut sums = [0.0f64; 5];
        let mut count = 0usize;
        'epochs: for epoch in 0..cfg.epochs {
            order.shuffle(&mut rng);
            stats.epochs_run = epoch + 1;
            for mb in order.chunks(per_mb) {
                let n = mb.len() as i64;
                let mut idx = Vec::with_capacity(mb.len() * seq);
                let mut first = Vec::with_capacity(mb.len());
                for &ci in mb {
                    let ch = &chunks[ci];
                    first.push(ch[0] as i64);
                    idx.extend(ch.iter().map(|&r| r as i64));
                    idx.extend(std::iter::repeat_n(pad as i64, seq - ch.len()));
                }
                let idx = Tensor::from_slice(&idx);
                let first = Tensor::from_slice(&first);
                let h0 = h_all
                    .index_select(0, &first)
                    .permute([1, 0, 2])
                    .contiguous();
                let c0 = c_all
                    .index_select(0, &first)
                    .permute([1, 0, 2])
                    .contiguous();
                let x = obs_t.index_select(0, &idx).view([n, seq as i64, l as i64]);
                let (logits, value, _) = self.agent.net.forward_seq(&x, &nn::LSTMState((h0, c0)));
                let m = mask_t.index_select(0, &idx).view([n, seq as i64, 6]);
                let logp_all = model::masked_log_softmax(&logits, &m);
                let a = act_t.index_select(0, &idx).view([n, seq as i64, 1]);
                let new_logp = logp_all.gather(-1, &a, false).squeeze_dim(-1);
                let ent = model::entropy(&logp_all);
                let shape = [n, seq as i64];
                let parts = ppo_loss(
                    &new_logp,
                    &old_logp_t.index_select(0, &idx).view(shape),
                    &adv_t.index_select(0, &idx).view(shape),
                    &value,
                    &ret_t.index_select(0, &idx).view(shape),
                    &ent,
                    &valid_t.index_select(0, &idx).view(shape),
                    &cfg,
                );
                self.opt.zero_grad();
                parts.loss.backward();
                self.opt.clip_grad_norm(cfg.max_grad_norm);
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
        stats.explained_variance = explained_variance(&ro.values, &ret);
        self.updates += 1;
        Ok(stats)
    }
}

/// Cuts each env's column of rows `t * envs + e` into sequences that begin at episode starts and
/// are at most `seq` long, so no sequence crosses an episode boundary.
pub fn sequences(starts: &[bool], steps: usize, envs: usize, seq: usize) -> Vec<Vec<usize>> {
    let mut chunks = Vec::new();
    for e in 0..envs {
        let mut cur: Vec<usize> = Vec::new();
        for t in 0..steps {
            let row = t * envs + e;
            if !cur.is_empty() && (starts[row] || cur.len() == seq) {
                chunks.push(std::mem::take(&mut cur));
            }
            cur.push(row);
        }
        if !cur.is_empty() {
            chunks.push(cur);
        }
    }
    chunks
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

    #[test]
    fn gae_bootstraps_truncation_but_not_termination() {
        let (g, l) = (0.9f32, 0.5f32);
        let r = [1.0, 2.0, 3.0];
        let v = [0.5, 1.0, 1.5];
        // Terminated at t=1: t=1 has no bootstrap, t=2 is a new episode bootstrapping last_value.
        let (a, ret) = gae(
            &r,
            &v,
            &[false, true, false],
            &[false; 3],
            &[0.0; 3],
            4.0,
            g,
            l,
        );
        let a2 = 3.0 + 0.9 * 4.0 - 1.5;
        let a1 = 2.0 - 1.0;
        let a0 = (1.0 + 0.9 * 1.0 - 0.5) + 0.9 * 0.5 * a1;
        for (x, y) in a.iter().zip([a0, a1, a2]) {
            assert!((x - y).abs() < 1e-6, "{a:?}");
        }
        assert!((ret[1] - 2.0).abs() < 1e-6);
        // Truncated at t=1 with final-observation value 10: bootstrapped, still not carried over.
        let (a, _) = gae(
            &r,
            &v,
            &[false; 3],
            &[false, true, false],
            &[0.0, 10.0, 0.0],
            4.0,
            g,
            l,
        );
        let a1t = 2.0 + 0.9 * 10.0 - 1.0;
        let a0t = (1.0 + 0.9 * 1.0 - 0.5) + 0.9 * 0.5 * a1t;
        assert!(
            (a[1] - a1t).abs() < 1e-5 && (a[0] - a0t).abs() < 1e-5 && (a[2] - a2).abs() < 1e-6,
            "{a:?}"
        );
        // No episode end: plain GAE through to last_value.
        let (a, _) = gae(&r, &v, &[false; 3], &[false; 3], &[0.0; 3], 4.0, g, l);
        let b1 = 2.0 + 0.9 * 1.5 - 1.0 + 0.45 * a2;
        assert!((a[1] - b1).abs() < 1e-5);
    }

    #[test]
    fn clipped_loss_matches_hand_computation() {
        let cfg = PpoConfig {
            norm_adv: false,
            vf_coef: 0.5,
            ent_coef: 0.01,
            clip: 0.2,
            ..PpoConfig::default()
        };
        let t = |v: &[f32]| Tensor::from_slice(v).view([1, v.len() as i64]);
        // ratios 1.5 (clipped for A>0), 0.5 (clipped for A<0 -> max picks the clipped), 1.1, padding.
        let old = t(&[0.0, 0.0, 0.0, 0.0]);
        let new = t(&[1.5f32.ln(), 0.5f32.ln(), 1.1f32.ln(), 3.0]);
        let adv = t(&[2.0, -1.0, 1.0, 100.0]);
        let value = t(&[1.0, 0.0, 2.0, 50.0]);
        let ret = t(&[0.0, 1.0, 2.0, 0.0]);
        let ent = t(&[1.0, 1.0, 1.0, 9.0]);
        let valid = t(&[1.0, 1.0, 1.0, 0.0]);
        let p = ppo_loss(&new, &old, &adv, &value, &ret, &ent, &valid, &cfg);
        // pg per step: max(-A r, -A clip(r)) = max(-3, -2.4) = -2.4; max(0.5, 0.8) = 0.8; -1.1.
        let pg = (-2.4 + 0.8 - 1.1) / 3.0;
        assert!((p.policy - pg).abs() < 1e-5, "{}", p.policy);
        assert!((p.value - 2.0 / 3.0).abs() < 1e-6);
        assert!((p.entropy - 1.0).abs() < 1e-6);
        assert!((p.clip_frac - 2.0 / 3.0).abs() < 1e-6);
        let loss = f64::try_from(&p.loss).unwrap();
        assert!((loss - (pg + 0.5 * 2.0 / 3.0 - 0.01)).abs() < 1e-5);
        let kl = ((0.5 - 1.5f64.ln()) + (-0.5 - 0.5f64.ln()) + (0.1 - 1.1f64.ln())) / 3.0;
        assert!((p.approx_kl - kl).abs() < 1e-5);
    }

    #[test]
    fn sampling_never_picks_zero_probability_actions() {
        let p = [0.0, 0.5, 0.0, 0.5, 0.0, 0.0];
        for k in 0..100 {
            let a = sample(&p, k as f32 / 100.0);
            assert!(a == 1 || a == 3);
        }
        assert_eq!(sample(&p, 0.9999999), 3);
        assert_eq!(argmax(&[0.1, 0.2, 0.7, 0.0, 0.0, 0.0]), 2);
    }

    #[test]
    fn sequences_start_at_episode_starts() {
        // Two envs, rows t * 2 + e. Env 0 starts episodes at t=0 and t=3, env 1 only at t=0.
        let mut starts = vec![false; 14];
        starts[0] = true;
        starts[1] = true;
        starts[6] = true;
        let ch = sequences(&starts, 7, 2, 2);
        assert_eq!(
            ch,
            vec![
                vec![0, 2],
                vec![4],
                vec![6, 8],
                vec![10, 12],
                vec![1, 3],
                vec![5, 7],
                vec![9, 11],
                vec![13]
            ]
        );
    }
}

#[cfg(test)]
mod env_tests {
    use super::*;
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
        let ro = l.collect(&mut |_| {}).unwrap();
        let mut checked = 0;
        for row in 0..ro.steps * ro.envs {
            if ro.terminated[row] || ro.truncated[row] {
                continue;
            }
            // In the open box, +y (action 2) always gets closer from the start line y = 0.
            let (a, r) = (ro.actions[row], ro.rewards[row]);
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
