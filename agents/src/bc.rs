//! Behaviour-cloning warm start from the scripted `cpm-greedy` planner (ours, beyond the paper).
//!
//! Under the paper's reward a fresh policy never reaches a target 50 m away by chance, and the
//! CPM term makes hovering far from obstacles a strong local optimum; PPO then never sees a
//! success. Cloning the planner first gives PPO successful episodes from the start; PPO then
//! shortens the paths (R1 and discounting reward earlier arrival).

use crate::error::{AgentError, Result};
use crate::model;
use crate::ppo::Learner;
use auv_bridge::env::{InProcessEnv, VecEnv};
/// The shield-respecting greedy teacher lives beside the other scripted policies.
pub use auv_bridge::eval::ShieldGreedy;
use auv_bridge::eval::{lookahead_by_name, policy_by_name, LookaheadPolicy, Policy};
use auv_bridge::SimConfig;
use auv_plugins::oracle::Oracle;
use auv_plugins::seed::{episode_seed, mix};
use auv_schemas::{Action, Outcome, NUM_ACTIONS};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::VecDeque;
use tch::{Kind, Tensor};

/// One demonstrated episode (raw observations).
pub struct Demo {
    pub obs: Vec<f32>,
    pub mask: Vec<u8>,
    /// The teacher's action at each step; -1 where it has none (no plan from that state).
    pub actions: Vec<i64>,
    pub rewards: Vec<f64>,
    pub outcome: Outcome,
    /// Driven by the learner and labelled by the teacher (DAgger): worth imitating even when the
    /// episode failed.
    pub relabelled: bool,
}

impl Demo {
    /// Step `t` has a teacher's action that the mask allows: something to imitate.
    pub fn labelled(&self, t: usize) -> bool {
        let a = self.actions[t];
        a >= 0 && self.mask[t] >> a & 1 == 1
    }

    /// The discounted return from every step, of rewards multiplied by `scale`.
    pub fn returns(&self, scale: f64, gamma: f64) -> Vec<f32> {
        crate::advantage::discounted_returns(&self.rewards, scale, gamma)
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct BcReport {
    pub demos: usize,
    pub demo_successes: usize,
    pub demo_avg_steps: f64,
    pub epochs: usize,
    pub final_loss: f64,
    pub final_accuracy: f64,
    pub seconds: f64,
}

/// Runs the scripted policy `teacher` (any of [`auv_bridge::eval::POLICY_NAMES`]) for
/// `episodes` episodes on `sim` (seeds disjoint from training and evaluation seeds) and records
/// them. `sim` must have what the teacher reads (e.g. the shield for `shield-greedy`).
pub fn demos(
    sim: &SimConfig,
    teacher: &str,
    episodes: usize,
    seed: u64,
    envs: usize,
) -> Result<Vec<Demo>> {
    let envs = envs.clamp(1, episodes.max(1));
    // `oracle` is a privileged teacher: it plans on the true future of the obstacles, which the
    // student only sees through its observation.
    let mut policy =
        policy_by_name(teacher, sim, envs).map_err(AgentError::policy("bc_teacher"))?;
    let mut env = InProcessEnv::new(sim.clone(), envs);
    let l = env.obs_len();
    let base = mix(seed ^ 0x6263_5f64_656d_6f73);
    let mut next = 0u64;
    let mut cur: Vec<Option<Demo>> = Vec::new();
    for i in 0..envs {
        let s = episode_seed(base, next);
        next += 1;
        env.reset_one(i, s)?;
        policy.begin(i, s);
        cur.push(Some(Demo {
            obs: vec![],
            mask: vec![],
            actions: vec![],
            rewards: vec![],
            outcome: Outcome::Running,
            relabelled: false,
        }));
    }
    let mut out = Vec::new();
    let mut actions = vec![0u8; envs];
    while out.len() < episodes {
        policy.act(env.batch(), &mut actions);
        for (i, slot) in cur.iter_mut().enumerate() {
            if let Some(d) = slot {
                d.obs.extend_from_slice(env.batch().obs_row(i));
                d.mask.push(env.batch().action_mask[i]);
                d.actions.push(actions[i] as i64);
            }
        }
        let batch = env.step(&actions)?;
        let mut finished = Vec::new();
        for (i, slot) in cur.iter_mut().enumerate() {
            if let Some(d) = slot {
                d.rewards.push(batch.reward[i]);
                if batch.done(i) {
                    let mut d = slot.take().expect("some");
                    d.outcome = batch.info[i].outcome;
                    debug_assert_eq!(d.obs.len(), d.actions.len() * l);
                    out.push(d);
                    finished.push(i);
                }
            }
        }
        for i in finished {
            let s = episode_seed(base, next);
            next += 1;
            env.reset_one(i, s)?;
            policy.begin(i, s);
            cur[i] = Some(Demo {
                obs: vec![],
                mask: vec![],
                actions: vec![],
                rewards: vec![],
                outcome: Outcome::Running,
                relabelled: false,
            });
        }
    }
    out.truncate(episodes);
    Ok(out)
}

/// Fits the actor to the planner's actions (masked cross-entropy) and the critic to the
/// demonstrations' discounted returns, whole episodes through the LSTM from a zero state.
pub fn pretrain(
    learner: &mut Learner,
    demos: &[Demo],
    epochs: usize,
    lr: f64,
    seed: u64,
) -> Result<BcReport> {
    let t0 = std::time::Instant::now();
    let cfg = learner.cfg.clone();
    let l = learner.agent.obs_len;
    let used: Vec<&Demo> = demos
        .iter()
        .filter(|d| d.outcome == Outcome::Success || d.relabelled)
        .collect();
    if used.is_empty() {
        return Err(AgentError::Other(
            "behaviour cloning: the planner succeeded in no demonstration".into(),
        ));
    }
    if let Some(norm) = &mut learner.agent.obs_norm {
        for d in &used {
            norm.update(&d.obs);
        }
    }
    let prepared: Vec<(Vec<f32>, Vec<f32>)> = used
        .iter()
        .map(|d| {
            let mut obs = d.obs.clone();
            if let Some(norm) = &learner.agent.obs_norm {
                obs.chunks_exact_mut(l)
                    .for_each(|r| norm.apply(r, cfg.obs_clip));
            }
            (obs, d.returns(cfg.reward_scale, cfg.gamma))
        })
        .collect();
    learner.opt.set_lr(lr);
    let mut rng = ChaCha8Rng::seed_from_u64(mix(seed ^ 0xbc));
    let mut order: Vec<usize> = (0..used.len()).collect();
    let per_batch = 8usize;
    let (mut last_loss, mut last_acc) = (f64::NAN, f64::NAN);
    for _ in 0..epochs {
        order.shuffle(&mut rng);
        let (mut sl, mut sa, mut nb) = (0.0, 0.0, 0.0);
        for group in order.chunks(per_batch) {
            let n = group.len() as i64;
            let t_max = group
                .iter()
                .map(|&i| used[i].actions.len())
                .max()
                .unwrap_or(1) as i64;
            let mut x = vec![0f32; (n * t_max) as usize * l];
            let mut acts = vec![0i64; (n * t_max) as usize];
            let mut masks = vec![0b11_1111u8; (n * t_max) as usize];
            let mut valid = vec![0f32; (n * t_max) as usize];
            let mut rets = vec![0f32; (n * t_max) as usize];
            for (k, &i) in group.iter().enumerate() {
                let d = used[i];
                let (obs, ret) = &prepared[i];
                let base = k * t_max as usize;
                x[base * l..base * l + obs.len()].copy_from_slice(obs);
                for t in 0..d.actions.len() {
                    acts[base + t] = d.actions[t];
                    masks[base + t] = d.mask[t];
                    rets[base + t] = ret[t];
                    // No label, or a planner move the shield forbids: nothing to imitate.
                    valid[base + t] = (d.actions[t] >= 0
                        && d.mask[t] >> d.actions[t].max(0) & 1 == 1)
                        as u8 as f32;
                    acts[base + t] = d.actions[t].max(0);
                }
            }
            let xt = Tensor::from_slice(&x).view([n, t_max, l as i64]);
            let (logits, value, _) = learner
                .agent
                .net
                .forward_seq(&xt, &learner.agent.net.zero_state(n));
            let m = model::mask_tensor(&masks).view([n, t_max, 6]);
            let logp = model::masked_log_softmax(&logits, &m);
            let a = Tensor::from_slice(&acts).view([n, t_max, 1]);
            let lp = logp.gather(-1, &a, false).squeeze_dim(-1);
            let v = Tensor::from_slice(&valid).view([n, t_max]);
            let cnt = v.sum(Kind::Float).clamp_min(1.0);
            let ce = -(&lp * &v).sum(Kind::Float) / &cnt;
            let r = Tensor::from_slice(&rets).view([n, t_max]);
            let vl = ((&value - r).square() * &v).sum(Kind::Float) / &cnt;
            let loss = &ce + cfg.vf_coef * vl;
            learner.opt.zero_grad();
            loss.backward();
            learner.opt.clip_grad_norm(cfg.max_grad_norm)?;
            learner.opt.step();
            let acc = tch::no_grad(|| {
                (logp
                    .argmax(-1, false)
                    .eq_tensor(&a.squeeze_dim(-1))
                    .to_kind(Kind::Float)
                    * &v)
                    .sum(Kind::Float)
                    / &cnt
            });
            sl += f64::try_from(&ce)?;
            sa += f64::try_from(&acc)?;
            nb += 1.0;
        }
        last_loss = sl / nb;
        last_acc = sa / nb;
    }
    learner.opt.set_lr(cfg.lr);
    let steps: usize = used.iter().map(|d| d.actions.len()).sum();
    Ok(BcReport {
        demos: demos.len(),
        demo_successes: used.len(),
        demo_avg_steps: steps as f64 / used.len() as f64,
        epochs,
        final_loss: last_loss,
        final_accuracy: last_acc,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// One DAgger round's figures: how the learner drove before this round's labels were added.
#[derive(Debug, Clone, Serialize)]
pub struct DaggerRound {
    pub round: usize,
    pub episodes: usize,
    pub learner_successes: usize,
    pub learner_avg_steps_success: Option<f64>,
    pub labelled_steps: usize,
    pub replans: usize,
    pub bc: BcReport,
}

/// DAgger with the ground-truth planner as the teacher: the learner drives (argmax), the oracle
/// labels every visited state with its next move from there, and the learner is refitted on
/// everything labelled so far. Cloning the oracle's own episodes alone fails: its plans are
/// open-loop, and one wrong step puts the learner in states it never saw labelled. The oracle
/// keeps its plan while the learner follows it and re-plans from the learner's state when it
/// leaves it, at most `max_replans` times per episode (the episode is then cut short).
#[allow(clippy::too_many_arguments)]
pub fn dagger(
    learner: &mut Learner,
    sim: &SimConfig,
    teacher: &str,
    mut data: Vec<Demo>,
    rounds: usize,
    episodes: usize,
    epochs: usize,
    lr: f64,
    max_replans: usize,
    seed: u64,
    on_round: &mut dyn FnMut(&DaggerRound),
) -> Result<Vec<DaggerRound>> {
    let mut report = Vec::new();
    let envs = learner.cfg.envs.clamp(1, episodes.max(1));
    let l = learner.agent.obs_len;
    let clip = learner.cfg.obs_clip;
    const BUDGET: usize = 2_000_000;
    // A closed-loop teacher labels the learner's state directly; the oracle re-plans.
    let mut closed_loop: Option<LookaheadPolicy> = match teacher {
        "oracle" => None,
        other => Some(
            lookahead_by_name(other, sim)
                .map_err(AgentError::policy("bc_teacher"))?
                .ok_or_else(|| {
                    AgentError::Other(format!(
                        "dagger_rounds needs bc_teacher = \"oracle\" or \"cpm-lookahead\", not `{other}`"
                    ))
                })?,
        ),
    };
    let mut labels = vec![0u8; envs];
    for round in 0..rounds {
        let mut env = InProcessEnv::new(sim.clone(), envs);
        let base = mix(seed ^ 0x6461_6767_6572 ^ mix(round as u64));
        let mut next = 0u64;
        let mut oracles: Vec<Oracle> = Vec::with_capacity(envs);
        let mut plans: Vec<VecDeque<Action>> = vec![VecDeque::new(); envs];
        let mut cur: Vec<Demo> = Vec::with_capacity(envs);
        let new_demo = || Demo {
            obs: vec![],
            mask: vec![],
            actions: vec![],
            rewards: vec![],
            outcome: Outcome::Running,
            relabelled: true,
        };
        for i in 0..envs {
            let s = episode_seed(base, next);
            next += 1;
            env.reset_one(i, s)?;
            if closed_loop.is_none() {
                oracles.push(Oracle::new(&sim.scene, s));
            }
            cur.push(new_demo());
        }
        let mut state = learner.agent.net.zero_state(envs as i64);
        let (mut finished, mut successes, mut steps_success, mut replans) = (0, 0usize, 0u64, 0);
        let mut actions = vec![0u8; envs];
        let mut replans_ep = vec![0usize; envs];
        let mut cut = vec![false; envs];
        while finished < episodes {
            let obs = learner.agent.prepare_obs(env.batch(), clip);
            let mask = env.batch().action_mask.clone();
            let (p, _, s) = learner.agent.step(&obs, &mask, &state)?;
            state = s;
            if let Some(t) = closed_loop.as_mut() {
                t.act(env.batch(), &mut labels);
            }
            for i in 0..envs {
                let info = &env.batch().info[i];
                if closed_loop.is_some() {
                    plans[i] = VecDeque::from([Action::ALL[labels[i] as usize]]);
                } else if plans[i].is_empty() {
                    if replans_ep[i] >= max_replans {
                        // Each re-plan is a time-expanded A* of tens of ms far from the target;
                        // a learner that keeps leaving the plan has taught what it can.
                        cut[i] = true;
                    } else {
                        replans += 1;
                        replans_ep[i] += 1;
                        plans[i] = oracles[i]
                            .plan_from(info.pose.lattice, info.tick, BUDGET)
                            .map(VecDeque::from)
                            .unwrap_or_default();
                    }
                }
                let label = plans[i].front().map_or(-1, |a| a.index() as i64);
                let a = crate::ppo::argmax(&p[i * NUM_ACTIONS..(i + 1) * NUM_ACTIONS]) as u8;
                actions[i] = a;
                if label == a as i64 {
                    plans[i].pop_front();
                } else {
                    plans[i].clear();
                }
                let d = &mut cur[i];
                d.obs.extend_from_slice(env.batch().obs_row(i));
                d.mask.push(mask[i]);
                d.actions.push(label);
            }
            let batch = env.step(&actions)?;
            let mut starts = vec![0f32; envs];
            let mut resets = Vec::new();
            for i in 0..envs {
                cur[i].rewards.push(batch.reward[i]);
                if batch.done(i) || cut[i] {
                    resets.push((i, batch.info[i].outcome, batch.info[i].tick));
                }
            }
            for (i, outcome, tick) in resets {
                let mut d = std::mem::replace(&mut cur[i], new_demo());
                d.outcome = outcome;
                if finished < episodes {
                    if outcome == Outcome::Success {
                        successes += 1;
                        steps_success += tick as u64;
                    }
                    debug_assert_eq!(d.obs.len(), d.actions.len() * l);
                    data.push(d);
                    finished += 1;
                }
                let s = episode_seed(base, next);
                next += 1;
                env.reset_one(i, s)?;
                if closed_loop.is_none() {
                    oracles[i] = Oracle::new(&sim.scene, s);
                }
                plans[i].clear();
                replans_ep[i] = 0;
                cut[i] = false;
                starts[i] = 1.0;
            }
            state = model::reset_state(&state, &Tensor::from_slice(&starts));
        }
        let labelled_steps = data
            .iter()
            .filter(|d| d.relabelled)
            .map(|d| d.actions.iter().filter(|&&a| a >= 0).count())
            .sum();
        let bc = pretrain(learner, &data, epochs, lr, mix(seed ^ round as u64))?;
        let r = DaggerRound {
            round,
            episodes: finished,
            learner_successes: successes,
            learner_avg_steps_success: (successes > 0)
                .then(|| steps_success as f64 / successes as f64),
            labelled_steps,
            replans,
            bc,
        };
        on_round(&r);
        report.push(r);
    }
    Ok(report)
}
