//! DQN, the paper's first baseline: a feed-forward Q-network on the paper observation with the
//! full reward, a replay buffer, a target network, an ε-greedy schedule and the Huber loss;
//! double DQN as an option. Read top to bottom:
//!
//! 1. [`td_targets`]: `r + γ (1 - terminated) Q_target(s', a*)`. Only termination cuts the
//!    bootstrap: a time-limit truncation still bootstraps from the final observation `s'`.
//!    `a*` is the argmax of the target net, or of the online net with double DQN; masked
//!    actions of `s'` are never `a*`.
//! 2. [`Replay`]: a ring buffer of transitions, sampled uniformly with a seeded RNG.
//! 3. [`train`]: steps every env of a [`VecEnv`] once per iteration (ε-greedy over allowed
//!    actions), stores the transitions, and makes one gradient step per `train_freq`
//!    transitions once `learning_starts` transitions are stored.
//! 4. With `demos` (the `dqn+` preset, beyond the paper), DQfD: [`DemoReplay`] holds a planner's
//!    successful episodes for the whole run, part of every minibatch comes from it, and
//!    [`margin_loss`] on those rows ranks the demonstrated action first.

use crate::baseline::{self, masked, random_allowed, rows_tensor, Progress};
use crate::error::{AgentError, Result};
use crate::ppo::argmax;
use crate::run::{self, TrainOptions, TrainReport, UpdateLine};
use auv_bridge::env::VecEnv;
use auv_plugins::seed::mix;
use auv_schemas::{Outcome, NUM_ACTIONS};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::time::Instant;
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Reduction, Tensor};

pub use auv_policy::config::DqnConfig;

/// The Q-network: observation -> 3 tanh layers -> one value per action.
pub fn q_net(p: &nn::Path, obs_len: usize, cfg: &DqnConfig) -> nn::Sequential {
    baseline::mlp(
        p / "q",
        obs_len as i64,
        cfg.fc_hidden as i64,
        NUM_ACTIONS as i64,
        1.0,
    )
}

/// TD targets `[N]` from rewards `[N]`, terminated flags `[N]` (1.0 = no bootstrap), the target
/// net's values of the next observations `[N, 6]`, optionally the online net's (double DQN:
/// it picks the action, the target net rates it), and the next observations' action masks
/// (bool `[N, 6]`). Truncated transitions are not flagged here: they bootstrap.
pub fn td_targets(
    reward: &Tensor,
    terminated: &Tensor,
    q_next_target: &Tensor,
    q_next_online: Option<&Tensor>,
    next_mask: &Tensor,
    gamma: f64,
) -> Tensor {
    let not_allowed = next_mask.logical_not();
    let chooser = q_next_online.unwrap_or(q_next_target);
    let a_star = chooser
        .masked_fill(&not_allowed, f64::NEG_INFINITY)
        .argmax(-1, true);
    let next_v = q_next_target.gather(-1, &a_star, false).squeeze_dim(-1);
    reward + gamma * (terminated.ones_like() - terminated) * next_v
}

/// The large-margin loss of DQfD, mean over rows: `max_a [Q(s,a) + margin (a != a_E)] -
/// Q(s,a_E)` over the allowed actions (`mask`, bool `[N, 6]`); zero when the demonstrated
/// action `a_E` `[N]` leads every other by at least `margin`.
pub fn margin_loss(q: &Tensor, a_e: &Tensor, mask: &Tensor, margin: f64) -> Tensor {
    let expert = a_e.unsqueeze(-1);
    let bonus = q.ones_like().scatter_value(-1, &expert, 0.0) * margin;
    let best = (q + bonus)
        .masked_fill(&mask.logical_not(), f64::NEG_INFINITY)
        .amax([-1].as_slice(), false);
    (best - q.gather(-1, &expert, false).squeeze_dim(-1)).mean(Kind::Float)
}

/// The demonstrations' transitions and the action masks of their observations.
pub struct DemoReplay {
    pub replay: Replay,
    pub mask: Vec<u8>,
}

impl DemoReplay {
    /// The labelled steps of the successful demonstrations (`reward_scale` applied), as
    /// [`baseline::demo_steps`] takes them; the last step of each ends the episode, so it is
    /// terminal and needs no next observation.
    pub fn new(demos: &[crate::bc::Demo], obs_len: usize, reward_scale: f64) -> Self {
        let good: Vec<_> = demos
            .iter()
            .filter(|d| d.outcome == Outcome::Success)
            .collect();
        let n: usize = good
            .iter()
            .map(|d| (0..d.actions.len()).filter(|&t| d.labelled(t)).count())
            .sum();
        let mut replay = Replay::new(n.max(1), obs_len);
        let mut mask = Vec::with_capacity(n);
        let zeros = vec![0f32; obs_len];
        for d in good {
            let t_len = d.actions.len();
            for t in (0..t_len).filter(|&t| d.labelled(t)) {
                let last = t + 1 == t_len;
                let next = if last {
                    &zeros[..]
                } else {
                    &d.obs[(t + 1) * obs_len..(t + 2) * obs_len]
                };
                let next_mask = if last { 0b11_1111 } else { d.mask[t + 1] };
                replay.push(
                    &d.obs[t * obs_len..(t + 1) * obs_len],
                    d.actions[t] as usize,
                    (d.rewards[t] * reward_scale) as f32,
                    next,
                    last,
                    next_mask,
                );
                mask.push(d.mask[t]);
            }
        }
        Self { replay, mask }
    }

    /// A minibatch and the masks of its observations (bool `[n, 6]`).
    pub fn sample(&self, n: usize, rng: &mut impl Rng) -> (Sample, Tensor) {
        let idx: Vec<usize> = (0..n)
            .map(|_| rng.random_range(0..self.replay.len()))
            .collect();
        let masks: Vec<u8> = idx.iter().map(|&i| self.mask[i]).collect();
        (self.replay.gather(&idx), crate::model::mask_tensor(&masks))
    }
}

/// Uniform replay of transitions, stored flat.
pub struct Replay {
    pub cap: usize,
    pub obs_len: usize,
    len: usize,
    next: usize,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    action: Vec<i64>,
    reward: Vec<f32>,
    terminated: Vec<f32>,
    next_mask: Vec<u8>,
}

/// A sampled minibatch as tensors.
pub struct Sample {
    pub obs: Tensor,
    pub next_obs: Tensor,
    pub action: Tensor,
    pub reward: Tensor,
    pub terminated: Tensor,
    pub next_mask: Tensor,
}

impl Sample {
    /// The rows of `self`, then those of `other`.
    pub fn cat(&self, other: &Sample) -> Sample {
        let c = |a: &Tensor, b: &Tensor| Tensor::cat(&[a, b], 0);
        Sample {
            obs: c(&self.obs, &other.obs),
            next_obs: c(&self.next_obs, &other.next_obs),
            action: c(&self.action, &other.action),
            reward: c(&self.reward, &other.reward),
            terminated: c(&self.terminated, &other.terminated),
            next_mask: c(&self.next_mask, &other.next_mask),
        }
    }
}

impl Replay {
    pub fn new(cap: usize, obs_len: usize) -> Self {
        Self {
            cap,
            obs_len,
            len: 0,
            next: 0,
            obs: vec![0.0; cap * obs_len],
            next_obs: vec![0.0; cap * obs_len],
            action: vec![0; cap],
            reward: vec![0.0; cap],
            terminated: vec![0.0; cap],
            next_mask: vec![0; cap],
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    #[allow(clippy::too_many_arguments)]
    pub fn push(
        &mut self,
        obs: &[f32],
        action: usize,
        reward: f32,
        next_obs: &[f32],
        terminated: bool,
        next_mask: u8,
    ) {
        let (i, l) = (self.next, self.obs_len);
        self.obs[i * l..(i + 1) * l].copy_from_slice(obs);
        self.next_obs[i * l..(i + 1) * l].copy_from_slice(next_obs);
        self.action[i] = action as i64;
        self.reward[i] = reward;
        self.terminated[i] = terminated as u8 as f32;
        self.next_mask[i] = next_mask;
        self.next = (i + 1) % self.cap;
        self.len = (self.len + 1).min(self.cap);
    }

    pub fn sample(&self, n: usize, rng: &mut impl Rng) -> Sample {
        let idx: Vec<usize> = (0..n).map(|_| rng.random_range(0..self.len)).collect();
        self.gather(&idx)
    }

    /// The transitions at `idx` as tensors.
    pub fn gather(&self, idx: &[usize]) -> Sample {
        let (l, n) = (self.obs_len, idx.len());
        let gather = |src: &[f32]| {
            let mut v = Vec::with_capacity(n * l);
            for &i in idx {
                v.extend_from_slice(&src[i * l..(i + 1) * l]);
            }
            rows_tensor(&v, l)
        };
        let masks: Vec<u8> = idx.iter().map(|&i| self.next_mask[i]).collect();
        let idx = idx.iter();
        Sample {
            obs: gather(&self.obs),
            next_obs: gather(&self.next_obs),
            action: Tensor::from_slice(&idx.clone().map(|&i| self.action[i]).collect::<Vec<_>>()),
            reward: Tensor::from_slice(&idx.clone().map(|&i| self.reward[i]).collect::<Vec<_>>()),
            terminated: Tensor::from_slice(&idx.map(|&i| self.terminated[i]).collect::<Vec<_>>()),
            next_mask: crate::model::mask_tensor(&masks),
        }
    }
}

/// Mean statistics over one log interval (the `update` of `updates.jsonl`).
#[derive(Debug, Clone, Default, Serialize)]
pub struct DqnStats {
    /// Huber TD loss (under the name PPO uses for its value loss, so plots can share it).
    pub value_loss: f64,
    pub q_mean: f64,
    pub epsilon: f64,
    pub grad_steps: u64,
    pub buffer: usize,
}

/// Online net, target net and optimiser.
pub struct Dqn {
    pub cfg: DqnConfig,
    pub vs: nn::VarStore,
    pub q: nn::Sequential,
    pub target_vs: nn::VarStore,
    pub target: nn::Sequential,
    pub opt: nn::Optimizer,
    pub grad_steps: u64,
}

impl Dqn {
    pub fn new(cfg: &DqnConfig, obs_len: usize, seed: u64) -> Result<Self> {
        tch::manual_seed(mix(seed ^ 0x0064_716e) as i64);
        let vs = nn::VarStore::new(Device::Cpu);
        let q = q_net(&vs.root(), obs_len, cfg);
        let mut target_vs = nn::VarStore::new(Device::Cpu);
        let target = q_net(&target_vs.root(), obs_len, cfg);
        target_vs.copy(&vs)?;
        target_vs.freeze();
        let opt = nn::Adam::default().build(&vs, cfg.lr)?;
        Ok(Self {
            cfg: cfg.clone(),
            vs,
            q,
            target_vs,
            target,
            opt,
            grad_steps: 0,
        })
    }

    /// One gradient step on a sampled minibatch whose first rows are demonstrations if
    /// `demo_mask` (bool `[rows, 6]`, their observations' masks) is given: TD loss on all rows,
    /// plus the margin loss on the demonstrated ones. Returns (TD loss, mean Q of the taken
    /// actions).
    pub fn learn(&mut self, s: &Sample, demo_mask: Option<&Tensor>) -> Result<(f64, f64)> {
        let y = tch::no_grad(|| {
            let qt = self.target.forward(&s.next_obs);
            let qo = self.cfg.double.then(|| self.q.forward(&s.next_obs));
            td_targets(
                &s.reward,
                &s.terminated,
                &qt,
                qo.as_ref(),
                &s.next_mask,
                self.cfg.gamma,
            )
        });
        let q_all = self.q.forward(&s.obs);
        let q = q_all
            .gather(-1, &s.action.unsqueeze(-1), false)
            .squeeze_dim(-1);
        let loss = q.huber_loss(&y, Reduction::Mean, self.cfg.huber_delta);
        let mut total = loss.shallow_clone();
        if let (Some(mask), Some(d)) = (demo_mask, &self.cfg.demos) {
            let n_demo = mask.size()[0];
            if n_demo > 0 && d.margin_weight > 0.0 {
                let qd = q_all.narrow(0, 0, n_demo);
                let ad = s.action.narrow(0, 0, n_demo);
                total = total + margin_loss(&qd, &ad, mask, d.margin) * d.margin_weight;
            }
        }
        self.opt.zero_grad();
        total.backward();
        self.opt.clip_grad_norm(self.cfg.max_grad_norm);
        self.opt.step();
        self.grad_steps += 1;
        if self
            .grad_steps
            .is_multiple_of(self.cfg.target_update as u64)
        {
            self.sync_target();
        }
        let mean = |t: &Tensor| f64::try_from(t.detach().mean(Kind::Float));
        Ok((mean(&loss)?, mean(&q)?))
    }

    /// `target <- tau * online + (1 - tau) * target`.
    pub fn sync_target(&mut self) {
        let online = self.vs.variables();
        tch::no_grad(|| {
            for (name, t) in self.target_vs.variables() {
                if let Some(o) = online.get(&name) {
                    let mut t = t;
                    let mixed = o * self.cfg.tau + &t * (1.0 - self.cfg.tau);
                    t.copy_(&mixed);
                }
            }
        });
    }

    /// ε-greedy actions over the allowed actions of every env's row.
    pub fn act(&self, obs: &[f32], masks: &[u8], eps: f64, rng: &mut impl Rng) -> Result<Vec<u8>> {
        let n = masks.len();
        let q: Vec<f32> = tch::no_grad(|| {
            let q = masked(&self.q.forward(&rows_tensor(obs, obs.len() / n)), masks);
            Vec::<f32>::try_from(q.view([-1]))
        })?;
        Ok((0..n)
            .map(|i| {
                if rng.random::<f64>() < eps {
                    random_allowed(masks[i], rng) as u8
                } else {
                    argmax(&q[i * NUM_ACTIONS..(i + 1) * NUM_ACTIONS]) as u8
                }
            })
            .collect())
    }
}

/// Trains DQN on `opts.scene` for `opts.total_steps` transitions; writes the same run directory
/// as PPO (`config.json`, `episodes.jsonl`, `updates.jsonl`, `checkpoints/`, `final/`).
pub fn train(cfg: &DqnConfig, opts: &TrainOptions) -> Result<TrainReport> {
    train_as("dqn", cfg, opts)
}

/// [`train`] under the name of a preset (`dqn+`), which the run's files and checkpoints carry.
pub fn train_as(algo: &str, cfg: &DqnConfig, opts: &TrainOptions) -> Result<TrainReport> {
    cfg.validate()?;
    tch::set_num_threads(cfg.torch_threads as i32);
    let mut run = baseline::setup_run(algo, cfg, |s| cfg.sim_config(s), cfg.envs, opts)?;
    let (b, l) = (cfg.envs, run.obs_len);
    let mut dqn = Dqn::new(cfg, l, opts.seed)?;
    let mut replay = Replay::new(cfg.buffer_size, l);
    let mut rng = ChaCha8Rng::seed_from_u64(mix(opts.seed ^ 0x7265_706c_6179));
    let start = Instant::now();
    let demos = match &cfg.demos {
        Some(d) => {
            let demos = baseline::record_demos(d, &run.sim, opts.seed, cfg.envs)?;
            let dr = DemoReplay::new(&demos, l, cfg.reward_scale);
            if dr.replay.is_empty() {
                return Err(AgentError::Other(
                    "demos: no step of the teacher's successful episodes is one to imitate".into(),
                ));
            }
            for _ in 0..d.pretrain {
                let (ds, dm) = dr.sample(cfg.batch_size, &mut rng);
                dqn.learn(&ds, Some(&dm))?;
            }
            Some(dr)
        }
        None => None,
    };
    let (mut act_s, mut learn_s) = (0.0, 0.0);
    let (mut global_step, mut updates, mut pending) = (0u64, 0u64, 0usize);
    let (mut since_log, mut loss_sum, mut q_sum, mut n_learn) = (0usize, 0.0, 0.0, 0u64);
    let mut interval = Instant::now();
    let (mut int_act, mut int_learn) = (0.0, 0.0);
    while global_step < opts.total_steps {
        let t0 = Instant::now();
        let eps = cfg.epsilon(global_step, opts.total_steps);
        let obs = run.env.batch().obs.clone();
        let actions = dqn.act(&obs, &run.env.batch().action_mask, eps, &mut rng)?;
        let batch = run.env.step(&actions)?.clone();
        global_step += b as u64;
        for i in 0..b {
            replay.push(
                &obs[i * l..(i + 1) * l],
                actions[i] as usize,
                (batch.reward[i] * cfg.reward_scale) as f32,
                batch.obs_row(i),
                batch.terminated[i],
                batch.action_mask[i],
            );
        }
        let logs = &mut run.logs;
        run.episodes
            .finish_step(&mut run.env, &batch, global_step, &mut |e| logs.episode(e))?;
        let t1 = Instant::now();
        pending += b;
        if replay.len() >= cfg.learning_starts.max(cfg.batch_size) {
            while pending >= cfg.train_freq {
                pending -= cfg.train_freq;
                // Demonstration rows of this minibatch; at least one agent row stays.
                let k = cfg.demos.as_ref().map_or(0, |d| {
                    ((cfg.batch_size as f64 * d.fraction).round() as usize).min(cfg.batch_size - 1)
                });
                let (loss, q) = match &demos {
                    Some(dr) if k > 0 => {
                        let (ds, dm) = dr.sample(k, &mut rng);
                        let s = ds.cat(&replay.sample(cfg.batch_size - k, &mut rng));
                        dqn.learn(&s, Some(&dm))?
                    }
                    _ => dqn.learn(&replay.sample(cfg.batch_size, &mut rng), None)?,
                };
                loss_sum += loss;
                q_sum += q;
                n_learn += 1;
            }
        } else {
            pending = 0;
        }
        let t2 = Instant::now();
        let (a, u) = ((t1 - t0).as_secs_f64(), (t2 - t1).as_secs_f64());
        act_s += a;
        learn_s += u;
        int_act += a;
        int_learn += u;
        since_log += b;
        if since_log >= cfg.log_every || global_step >= opts.total_steps {
            updates += 1;
            let (sr, mr, ml) = run.logs.recent();
            let n = n_learn.max(1) as f64;
            run.logs.update(&UpdateLine {
                update: updates,
                global_step,
                episodes: run.episodes.done,
                lr: cfg.lr,
                stats: DqnStats {
                    value_loss: if n_learn > 0 { loss_sum / n } else { f64::NAN },
                    q_mean: if n_learn > 0 { q_sum / n } else { f64::NAN },
                    epsilon: eps,
                    grad_steps: dqn.grad_steps,
                    buffer: replay.len(),
                },
                env_steps_per_s: since_log as f64 / interval.elapsed().as_secs_f64().max(1e-9),
                rollout_s: int_act,
                update_s: int_learn,
                recent_success_rate: sr,
                recent_mean_return: mr,
                recent_mean_length: ml,
            })?;
            (since_log, loss_sum, q_sum, n_learn) = (0, 0.0, 0.0, 0);
            (int_act, int_learn) = (0.0, 0.0);
            interval = Instant::now();
            if cfg.checkpoint_every > 0 && updates % cfg.checkpoint_every as u64 == 0 {
                let progress = Progress {
                    global_step,
                    updates,
                    episodes_done: run.episodes.done,
                    train_seconds: start.elapsed().as_secs_f64(),
                };
                run.save(
                    &run::checkpoint_dir(&opts.out, updates),
                    opts,
                    &[&dqn.vs],
                    progress,
                )?;
            }
        }
    }
    let progress = Progress {
        global_step,
        updates,
        episodes_done: run.episodes.done,
        train_seconds: start.elapsed().as_secs_f64(),
    };
    run.save(&opts.out.join("final"), opts, &[&dqn.vs], progress)?;
    Ok(run.report(opts, progress, act_s, learn_s))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t2(v: &[f32], cols: i64) -> Tensor {
        Tensor::from_slice(v).view([-1, cols])
    }

    fn vec(t: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(t.view([-1])).unwrap()
    }

    #[test]
    fn td_target_bootstraps_truncation_but_not_termination() {
        // Three transitions: ordinary, terminated, truncated (a truncation is not flagged as
        // terminated, so it bootstraps from the final observation's value).
        let r = Tensor::from_slice(&[1.0f32, 2.0, 3.0]);
        let term = Tensor::from_slice(&[0.0f32, 1.0, 0.0]);
        let qt = t2(
            &[
                0.0, 5.0, 1.0, 0.0, 0.0, 0.0, // max 5
                9.0, 9.0, 9.0, 9.0, 9.0, 9.0, // ignored: terminated
                1.0, 2.0, 7.0, 3.0, 0.0, 0.0, // max 7
            ],
            6,
        );
        let all = crate::model::mask_tensor(&[0b11_1111; 3]);
        let y = vec(&td_targets(&r, &term, &qt, None, &all, 0.9));
        let want = [1.0 + 0.9 * 5.0, 2.0, 3.0 + 0.9 * 7.0];
        for (a, b) in y.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{y:?}");
        }
        // A masked action of s' is never the bootstrap action: mask action 1 of row 0 and
        // action 2 of row 2.
        let m = crate::model::mask_tensor(&[0b11_1101, 0b11_1111, 0b11_1011]);
        let y = vec(&td_targets(&r, &term, &qt, None, &m, 0.9));
        let want = [1.0 + 0.9 * 1.0, 2.0, 3.0 + 0.9 * 3.0];
        for (a, b) in y.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{y:?}");
        }
    }

    #[test]
    fn double_dqn_lets_the_online_net_choose_and_the_target_net_rate() {
        let r = Tensor::from_slice(&[0.0f32]);
        let term = Tensor::from_slice(&[0.0f32]);
        let qt = t2(&[10.0, 1.0, 0.0, 0.0, 0.0, 0.0], 6);
        let qo = t2(&[0.0, 4.0, 0.0, 0.0, 0.0, 0.0], 6);
        let all = crate::model::mask_tensor(&[0b11_1111]);
        // Vanilla: max of target = 10. Double: online picks action 1, target rates it 1.
        assert!((vec(&td_targets(&r, &term, &qt, None, &all, 0.5))[0] - 5.0).abs() < 1e-6);
        assert!((vec(&td_targets(&r, &term, &qt, Some(&qo), &all, 0.5))[0] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn epsilon_schedule_and_replay_ring() {
        let cfg = DqnConfig {
            eps_start: 1.0,
            eps_end: 0.1,
            eps_fraction: 0.5,
            ..DqnConfig::default()
        };
        assert!((cfg.epsilon(0, 1000) - 1.0).abs() < 1e-12);
        assert!((cfg.epsilon(250, 1000) - 0.55).abs() < 1e-12);
        assert!((cfg.epsilon(900, 1000) - 0.1).abs() < 1e-12);
        let mut rb = Replay::new(3, 2);
        for k in 0..5 {
            let x = k as f32;
            rb.push(&[x, x], k % 6, x, &[x + 1.0, x + 1.0], k == 4, 0b11_1111);
        }
        assert_eq!(rb.len(), 3);
        // Only transitions 2, 3, 4 remain: rewards are in {2, 3, 4}, next obs = obs + 1.
        let s = rb.sample(50, &mut ChaCha8Rng::seed_from_u64(1));
        let rewards = vec(&s.reward);
        let obs = vec(&s.obs);
        let next = vec(&s.next_obs);
        let term = vec(&s.terminated);
        for k in 0..50 {
            assert!([2.0, 3.0, 4.0].contains(&rewards[k]));
            assert_eq!(obs[2 * k], rewards[k]);
            assert_eq!(next[2 * k], rewards[k] + 1.0);
            assert_eq!(term[k], (rewards[k] == 4.0) as u8 as f32);
        }
    }

    #[test]
    fn margin_loss_ranks_the_demonstrated_action_first_among_the_allowed() {
        let all = crate::model::mask_tensor(&[0b11_1111; 2]);
        let q = t2(
            &[
                1.0, 2.0, 0.0, 0.0, 0.0, 0.0, // a_E = 1 leads by 1.0 >= 0.8: no loss
                1.0, 1.5, 0.0, 0.0, 0.0, 0.0, // a_E = 1: max(1 + 0.8, 1.5) - 1.5 = 0.3
            ],
            6,
        );
        let a = Tensor::from_slice(&[1i64, 1]);
        let l = f64::try_from(margin_loss(&q, &a, &all, 0.8)).unwrap();
        assert!((l - 0.15).abs() < 1e-6, "{l}");
        // A masked action never counts, however high its value.
        let q = t2(&[5.0, 1.0, 0.0, 0.0, 0.0, 0.0], 6);
        let m = crate::model::mask_tensor(&[0b11_1110]);
        let l = f64::try_from(margin_loss(&q, &Tensor::from_slice(&[1i64]), &m, 0.8)).unwrap();
        assert!(l.abs() < 1e-6, "{l}");
    }

    #[test]
    fn demonstrations_end_in_a_terminal_step() {
        let l = 2;
        let demo = |outcome| crate::bc::Demo {
            obs: vec![0.0, 0.1, 1.0, 1.1, 2.0, 2.1],
            mask: vec![0b11_1111, 0b01_1111, 0b11_1110],
            actions: vec![3, 1, 2],
            rewards: vec![3.0, -4.0, 30000.0],
            outcome,
            relabelled: false,
        };
        // Failed demonstrations are not imitated.
        let d = DemoReplay::new(&[demo(Outcome::Success), demo(Outcome::Collision)], l, 1e-2);
        assert_eq!((d.replay.len(), d.mask.len()), (3, 3));
        let s = d.replay.gather(&[0, 1, 2]);
        assert_eq!(vec(&s.terminated), [0.0, 0.0, 1.0]);
        assert_eq!(vec(&s.reward), [0.03, -0.04, 300.0]);
        assert_eq!(vec(&s.next_obs)[..4], [1.0, 1.1, 2.0, 2.1]);
        assert_eq!(Vec::<i64>::try_from(&s.action).unwrap(), [3, 1, 2]);
        // A teacher's move the shield forbids is not a demonstration.
        let mut masked = demo(Outcome::Success);
        masked.actions[1] = 5;
        let d = DemoReplay::new(&[masked], l, 1e-2);
        let s = d.replay.gather(&[0, 1]);
        assert_eq!(d.replay.len(), 2);
        assert_eq!(Vec::<i64>::try_from(&s.action).unwrap(), [3, 2]);
        assert_eq!(vec(&s.terminated), [0.0, 1.0]);
    }
}
