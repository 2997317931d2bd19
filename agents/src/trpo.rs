//! TRPO, the paper's second baseline: a feed-forward policy and a separate value function (GAE),
//! on the paper observation with the full reward. Read top to bottom:
//!
//! 1. [`conjugate_gradient`]: solves `F x = g` with only Fisher-vector products, never forming
//!    `F`.
//! 2. [`line_search`]: backtracks from the largest step the quadratic KL model allows, and
//!    accepts the first fraction whose *measured* KL is within `max_kl` and whose surrogate
//!    improves; if none does, the policy is left unchanged.
//! 3. [`Trpo::update`]: the natural-gradient step (surrogate gradient, Fisher-vector product
//!    as the Hessian of the mean KL by double back-propagation, CG, step scaling to the KL
//!    bound, line search), then a few Adam epochs on the value function.
//! 4. [`train`]: rollouts on a [`VecEnv`] like PPO's (truncation bootstraps the value of the
//!    final observation; termination does not), GAE from [`crate::advantage`].
//! 5. With `demos` (the `trpo+` preset, beyond the paper), [`Trpo::warm_start`] clones a
//!    planner's episodes into the policy before the first rollout.

use crate::advantage::Transitions;
use crate::baseline::{self, rows_tensor, DemoConfig, Progress};
use crate::error::{AgentError, Result};
use crate::model::{self, mask_tensor, masked_log_softmax};
use crate::ppo::{explained_variance, sample};
use crate::run::{self, TrainOptions, TrainReport, UpdateLine};
use auv_bridge::env::VecEnv;
use auv_bridge::SimConfig;
use auv_plugins::seed::mix;
use auv_schemas::{Outcome, NUM_ACTIONS};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::time::Instant;
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

pub use auv_policy::config::TrpoConfig;

/// The policy: observation -> 3 tanh layers -> logits over the six actions (small initial
/// logits: a near-uniform start).
pub fn policy_net(p: &nn::Path, obs_len: usize, cfg: &TrpoConfig) -> nn::Sequential {
    let (l, h) = (obs_len as i64, cfg.fc_hidden as i64);
    baseline::mlp(p / "pi", l, h, NUM_ACTIONS as i64, 0.01)
}

pub fn value_net(p: &nn::Path, obs_len: usize, cfg: &TrpoConfig) -> nn::Sequential {
    baseline::mlp(p / "vf", obs_len as i64, cfg.fc_hidden as i64, 1, 1.0)
}

fn flat(ts: &[Tensor]) -> Tensor {
    Tensor::cat(&ts.iter().map(|t| t.reshape([-1])).collect::<Vec<_>>(), 0)
}

/// Writes the flat vector `x` into `params`, in order.
fn set_flat(params: &[Tensor], x: &Tensor) {
    tch::no_grad(|| {
        let mut off = 0;
        for p in params {
            let n = p.numel() as i64;
            let mut p = p.shallow_clone();
            p.copy_(&x.narrow(0, off, n).view_as(&p));
            off += n;
        }
    });
}

fn dot(a: &Tensor, b: &Tensor) -> Result<f64> {
    Ok(f64::try_from(a.dot(b))?)
}

/// Conjugate gradient for `A x = b` with `A` symmetric positive definite, given only
/// `avp(v) = A v`; stops after `iters` iterations or when the residual's squared norm falls
/// below `tol`. Starts from x = 0.
pub fn conjugate_gradient(
    mut avp: impl FnMut(&Tensor) -> Result<Tensor>,
    b: &Tensor,
    iters: usize,
    tol: f64,
) -> Result<Tensor> {
    let mut x = b.zeros_like();
    let mut r = b.copy();
    let mut p = b.copy();
    let mut rr = dot(&r, &r)?;
    for _ in 0..iters {
        if rr < tol {
            break;
        }
        let ap = avp(&p)?;
        let pap = dot(&p, &ap)?;
        if pap.is_nan() || pap <= 0.0 {
            // Not positive definite along p (or NaN): keep what we have.
            break;
        }
        let alpha = rr / pap;
        x += &p * alpha;
        r -= &ap * alpha;
        let rr_new = dot(&r, &r)?;
        p = &r + &p * (rr_new / rr);
        rr = rr_new;
    }
    Ok(x)
}

/// Outcome of a [`line_search`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LineSearch {
    pub accepted: bool,
    /// Fraction of the full step taken (0 when rejected).
    pub fraction: f64,
    pub steps: usize,
    pub kl: f64,
    pub improvement: f64,
}

/// Backtracking line search on fractions `coef^k`, k = 0..iters, of the full step. `eval(frac)`
/// puts the policy at `x0 + frac * full_step` and returns (surrogate improvement, mean KL).
/// A fraction is accepted only if its KL is at most `max_kl`, its improvement is positive and
/// at least `accept_ratio` of the linear prediction `frac * expected_improve`. Returns the
/// rejection when no fraction passes; the caller must then restore `x0`.
pub fn line_search(
    mut eval: impl FnMut(f64) -> Result<(f64, f64)>,
    expected_improve: f64,
    max_kl: f64,
    iters: usize,
    coef: f64,
    accept_ratio: f64,
) -> Result<LineSearch> {
    let mut frac = 1.0;
    let mut last = (f64::NAN, f64::NAN);
    for k in 0..iters.max(1) {
        let (improve, kl) = eval(frac)?;
        last = (improve, kl);
        let ratio = improve / (frac * expected_improve).max(1e-12);
        if kl.is_finite() && kl <= max_kl && improve > 0.0 && ratio >= accept_ratio {
            return Ok(LineSearch {
                accepted: true,
                fraction: frac,
                steps: k + 1,
                kl,
                improvement: improve,
            });
        }
        frac *= coef;
    }
    Ok(LineSearch {
        accepted: false,
        fraction: 0.0,
        steps: iters.max(1),
        kl: last.1,
        improvement: last.0,
    })
}

/// Statistics of one update (the `update` of `updates.jsonl`).
#[derive(Debug, Clone, Default, Serialize)]
pub struct TrpoStats {
    /// Surrogate `-mean(ratio * adv)` after the step (PPO's name for its policy loss).
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    /// Measured mean KL(old || new) of the accepted step (0 if rejected).
    pub approx_kl: f64,
    pub explained_variance: f64,
    pub expected_improve: f64,
    pub step_fraction: f64,
    pub line_search_steps: usize,
    pub step_accepted: bool,
}

/// One rollout, rows `t * B + b`.
pub struct Rollout {
    pub steps: usize,
    pub envs: usize,
    pub obs: Vec<f32>,
    pub mask: Vec<u8>,
    pub actions: Vec<i64>,
    /// Values, rewards and episode ends, as GAE reads them.
    pub transitions: Transitions,
}

pub struct Trpo {
    pub cfg: TrpoConfig,
    pub obs_len: usize,
    pub pi_vs: nn::VarStore,
    pub pi: nn::Sequential,
    pub vf_vs: nn::VarStore,
    pub vf: nn::Sequential,
    pub vf_opt: nn::Optimizer,
    pub updates: u64,
}

impl Trpo {
    pub fn new(cfg: &TrpoConfig, obs_len: usize, seed: u64) -> Result<Self> {
        tch::manual_seed(mix(seed ^ 0x7472_706f) as i64);
        let pi_vs = nn::VarStore::new(Device::Cpu);
        let pi = policy_net(&pi_vs.root(), obs_len, cfg);
        let vf_vs = nn::VarStore::new(Device::Cpu);
        let vf = value_net(&vf_vs.root(), obs_len, cfg);
        let vf_opt = nn::Adam::default().build(&vf_vs, cfg.vf_lr)?;
        Ok(Self {
            cfg: cfg.clone(),
            obs_len,
            pi_vs,
            pi,
            vf_vs,
            vf,
            vf_opt,
            updates: 0,
        })
    }

    /// Clones the demonstrations into the policy and fits the value function to their
    /// discounted (scaled) returns; returns the cloning's final (loss, accuracy).
    pub fn warm_start(
        &mut self,
        d: &DemoConfig,
        sim: &SimConfig,
        seed: u64,
        rng: &mut impl Rng,
    ) -> Result<(f64, f64)> {
        let demos = baseline::record_demos(d, sim, seed, self.cfg.envs)?;
        let (loss, acc) =
            baseline::clone_policy(&self.pi, &self.pi_vs, &demos, d.pretrain, d.lr, rng)?;
        let (mut obs, mut ret) = (Vec::new(), Vec::new());
        for demo in demos.iter().filter(|x| x.outcome == Outcome::Success) {
            obs.extend_from_slice(&demo.obs);
            ret.extend(demo.returns(self.cfg.reward_scale, self.cfg.gamma));
        }
        let x = rows_tensor(&obs, self.obs_len);
        self.fit_value(&x, &Tensor::from_slice(&ret), d.pretrain, rng)?;
        Ok((loss, acc))
    }

    /// `epochs` of Adam on the value function's squared error to `ret` `[rows]`, in
    /// minibatches of `vf_minibatch`; returns the mean loss.
    fn fit_value(
        &mut self,
        obs: &Tensor,
        ret: &Tensor,
        epochs: usize,
        rng: &mut impl Rng,
    ) -> Result<f64> {
        let mut order: Vec<i64> = (0..ret.size()[0]).collect();
        let (mut sum, mut n) = (0.0, 0);
        for _ in 0..epochs {
            order.shuffle(rng);
            for mb in order.chunks(self.cfg.vf_minibatch) {
                let idx = Tensor::from_slice(mb);
                let v = self.vf.forward(&obs.index_select(0, &idx)).squeeze_dim(-1);
                let loss = (v - ret.index_select(0, &idx)).square().mean(Kind::Float);
                self.vf_opt.zero_grad();
                loss.backward();
                self.vf_opt.step();
                sum += f64::try_from(loss.detach())?;
                n += 1;
            }
        }
        Ok(sum / n.max(1) as f64)
    }

    /// Probabilities `[n * 6]` and values `[n]` of a batch of observations.
    pub fn step(&self, obs: &[f32], masks: &[u8]) -> Result<(Vec<f32>, Vec<f32>)> {
        tch::no_grad(|| {
            let x = rows_tensor(obs, self.obs_len);
            let logp = masked_log_softmax(&self.pi.forward(&x), &mask_tensor(masks));
            let p = Vec::<f32>::try_from(logp.exp().view([-1]))?;
            let v = Vec::<f32>::try_from(self.vf.forward(&x).view([-1]))?;
            Ok((p, v))
        })
    }

    fn values(&self, obs: &[f32]) -> Result<Vec<f32>> {
        tch::no_grad(|| {
            let v = self.vf.forward(&rows_tensor(obs, self.obs_len));
            Ok(Vec::<f32>::try_from(v.view([-1]))?)
        })
    }

    /// The natural-gradient policy step and the value fit on one rollout.
    pub fn update(&mut self, ro: &Rollout, rng: &mut ChaCha8Rng) -> Result<TrpoStats> {
        let cfg = self.cfg.clone();
        let (adv, ret) = ro.transitions.gae(cfg.gamma as f32, cfg.gae_lambda as f32);
        let obs = rows_tensor(&ro.obs, self.obs_len);
        let mask = mask_tensor(&ro.mask);
        let act = Tensor::from_slice(&ro.actions).unsqueeze(-1);
        let mut adv_t = Tensor::from_slice(&adv);
        if cfg.norm_adv {
            adv_t = (&adv_t - adv_t.mean(Kind::Float)) / (adv_t.std(true) + 1e-8);
        }

        // Policy step.
        let params = self.pi_vs.trainable_variables();
        let logp_of = |pi: &nn::Sequential| masked_log_softmax(&pi.forward(&obs), &mask);
        let old_logp_all = tch::no_grad(|| logp_of(&self.pi));
        let old_logp = old_logp_all.gather(-1, &act, false).squeeze_dim(-1);
        let old_p = old_logp_all.exp();
        let surrogate = |logp_all: &Tensor| {
            let logp = logp_all.gather(-1, &act, false).squeeze_dim(-1);
            ((logp - &old_logp).exp() * &adv_t).mean(Kind::Float)
        };
        let mean_kl = |logp_all: &Tensor| {
            (&old_p * (&old_logp_all - logp_all))
                .sum_dim_intlist(-1, false, Kind::Float)
                .mean(Kind::Float)
        };
        let logp_all = logp_of(&self.pi);
        let surr0 = surrogate(&logp_all);
        let g = flat(&Tensor::f_run_backward(&[&surr0], &params, true, false)?);
        let surr0 = f64::try_from(surr0.detach())?;
        let kl = mean_kl(&logp_all);
        let grad_kl = flat(&Tensor::f_run_backward(&[&kl], &params, true, true)?);
        let damping = cfg.cg_damping;
        let fvp = |v: &Tensor| -> Result<Tensor> {
            let gv = (&grad_kl * v.detach()).sum(Kind::Float);
            let hv = flat(&Tensor::f_run_backward(&[&gv], &params, true, false)?);
            Ok(hv + v * damping)
        };
        let step_dir = conjugate_gradient(&fvp, &g, cfg.cg_iters, 1e-10)?;
        // Scale to the KL bound of the quadratic model: 0.5 s^T F s = max_kl.
        let shs = 0.5 * dot(&step_dir, &fvp(&step_dir)?)?;
        let x0 = flat(&params).detach();
        let mut ls = LineSearch {
            accepted: false,
            fraction: 0.0,
            steps: 0,
            kl: 0.0,
            improvement: 0.0,
        };
        let mut expected = f64::NAN;
        if shs.is_finite() && shs > 0.0 {
            let full_step = &step_dir * (cfg.max_kl / shs).sqrt();
            expected = dot(&g, &full_step)?;
            let pi = &self.pi;
            ls = line_search(
                |frac| {
                    set_flat(&params, &(&x0 + &full_step * frac));
                    tch::no_grad(|| {
                        let la = logp_of(pi);
                        let s = f64::try_from(surrogate(&la)).map_err(AgentError::from)?;
                        let k = f64::try_from(mean_kl(&la)).map_err(AgentError::from)?;
                        Ok((s - surr0, k))
                    })
                },
                expected,
                cfg.max_kl,
                cfg.backtrack_iters,
                cfg.backtrack_coef,
                cfg.accept_ratio,
            )?;
        }
        if !ls.accepted {
            set_flat(&params, &x0);
        }
        let (policy_loss, entropy) = tch::no_grad(|| -> Result<(f64, f64)> {
            let la = logp_of(&self.pi);
            let s = f64::try_from(surrogate(&la))?;
            let ent = f64::try_from(model::entropy(&la).mean(Kind::Float))?;
            Ok((-s, ent))
        })?;

        // Value function: a few epochs of Adam on the squared error to the GAE returns.
        let value_loss = self.fit_value(&obs, &Tensor::from_slice(&ret), cfg.vf_epochs, rng)?;
        self.updates += 1;
        Ok(TrpoStats {
            policy_loss,
            value_loss,
            entropy,
            approx_kl: if ls.accepted { ls.kl } else { 0.0 },
            explained_variance: explained_variance(&ro.transitions.values, &ret),
            expected_improve: expected,
            step_fraction: ls.fraction,
            line_search_steps: ls.steps,
            step_accepted: ls.accepted,
        })
    }
}

/// Collects `steps_per_env` steps of every env with the current stochastic policy.
fn collect(
    trpo: &Trpo,
    run: &mut baseline::RunSetup,
    rng: &mut ChaCha8Rng,
    global_step: &mut u64,
) -> Result<Rollout> {
    let cfg = &trpo.cfg;
    let (t_len, b, l) = (cfg.steps_per_env(), cfg.envs, trpo.obs_len);
    let mut ro = Rollout {
        steps: t_len,
        envs: b,
        obs: Vec::with_capacity(t_len * b * l),
        mask: Vec::with_capacity(t_len * b),
        actions: Vec::with_capacity(t_len * b),
        transitions: Transitions::with_capacity(t_len, b),
    };
    let mut actions = vec![0u8; b];
    for t in 0..t_len {
        let obs = run.env.batch().obs.clone();
        let mask = run.env.batch().action_mask.clone();
        let (p, v) = trpo.step(&obs, &mask)?;
        for i in 0..b {
            let a = sample(
                &p[i * NUM_ACTIONS..(i + 1) * NUM_ACTIONS],
                rng.random::<f32>(),
            );
            actions[i] = a as u8;
            ro.actions.push(a as i64);
        }
        ro.obs.extend_from_slice(&obs);
        ro.mask.extend_from_slice(&mask);
        ro.transitions.values.extend_from_slice(&v);
        let batch = run.env.step(&actions)?.clone();
        *global_step += b as u64;
        for i in 0..b {
            ro.transitions
                .rewards
                .push((batch.reward[i] * cfg.reward_scale) as f32);
            ro.transitions.terminated.push(batch.terminated[i]);
            ro.transitions.truncated.push(batch.truncated[i]);
        }
        // Time limit: bootstrap from the value of the final observation, before the reset.
        let trunc: Vec<usize> = (0..b).filter(|&i| batch.truncated[i]).collect();
        if !trunc.is_empty() {
            let fobs: Vec<f32> = trunc
                .iter()
                .flat_map(|&i| batch.obs_row(i).to_vec())
                .collect();
            for (k, v) in trpo.values(&fobs)?.into_iter().enumerate() {
                ro.transitions.trunc_value[t * b + trunc[k]] = v;
            }
        }
        let logs = &mut run.logs;
        run.episodes
            .finish_step(&mut run.env, &batch, *global_step, &mut |e| logs.episode(e))?;
    }
    ro.transitions.last_value = trpo.values(&run.env.batch().obs)?;
    Ok(ro)
}

/// Trains TRPO on `opts.scene` for `opts.total_steps` transitions; writes the same run
/// directory as PPO.
pub fn train(cfg: &TrpoConfig, opts: &TrainOptions) -> Result<TrainReport> {
    train_as("trpo", cfg, opts)
}

/// [`train`] under the name of a preset (`trpo+`), which the run's files and checkpoints carry.
pub fn train_as(algo: &str, cfg: &TrpoConfig, opts: &TrainOptions) -> Result<TrainReport> {
    cfg.validate()?;
    tch::set_num_threads(cfg.torch_threads as i32);
    let mut run = baseline::setup_run(algo, cfg, |s| cfg.sim_config(s), cfg.envs, opts)?;
    let mut trpo = Trpo::new(cfg, run.obs_len, opts.seed)?;
    let mut rng = ChaCha8Rng::seed_from_u64(mix(opts.seed ^ 0x726f_6c6c));
    if let Some(d) = &cfg.demos {
        let (loss, acc) = trpo.warm_start(d, &run.sim, opts.seed, &mut rng)?;
        if opts.progress {
            eprintln!(
                "trpo: cloned {} {} episodes (loss {loss:.3}, accuracy {acc:.3})",
                d.episodes, d.teacher
            );
        }
    }
    let start = Instant::now();
    let (mut rollout_total, mut update_total, mut global_step) = (0.0, 0.0, 0u64);
    while global_step < opts.total_steps {
        let t0 = Instant::now();
        let ro = collect(&trpo, &mut run, &mut rng, &mut global_step)?;
        let t1 = Instant::now();
        let stats = trpo.update(&ro, &mut rng)?;
        let (rs, us) = ((t1 - t0).as_secs_f64(), t1.elapsed().as_secs_f64());
        rollout_total += rs;
        update_total += us;
        let (sr, mr, ml) = run.logs.recent();
        run.logs.update(&UpdateLine {
            update: trpo.updates,
            global_step,
            episodes: run.episodes.done,
            lr: cfg.vf_lr,
            stats,
            env_steps_per_s: (ro.steps * ro.envs) as f64 / (rs + us).max(1e-9),
            rollout_s: rs,
            update_s: us,
            recent_success_rate: sr,
            recent_mean_return: mr,
            recent_mean_length: ml,
        })?;
        if cfg.checkpoint_every > 0 && trpo.updates % cfg.checkpoint_every as u64 == 0 {
            let progress = Progress {
                global_step,
                updates: trpo.updates,
                episodes_done: run.episodes.done,
                train_seconds: start.elapsed().as_secs_f64(),
            };
            let dir = run::checkpoint_dir(&opts.out, trpo.updates);
            run.save(&dir, opts, &[&trpo.pi_vs, &trpo.vf_vs], progress)?;
        }
    }
    let progress = Progress {
        global_step,
        updates: trpo.updates,
        episodes_done: run.episodes.done,
        train_seconds: start.elapsed().as_secs_f64(),
    };
    let stores = [&trpo.pi_vs, &trpo.vf_vs];
    run.save(&opts.out.join("final"), opts, &stores, progress)?;
    Ok(run.report(opts, progress, rollout_total, update_total))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conjugate_gradient_solves_a_known_spd_system() {
        // A = [[4, 1, 0], [1, 3, 1], [0, 1, 2]] is SPD; b = A [1, -2, 3] = [2, -2, 4].
        let a = Tensor::from_slice(&[4.0f64, 1.0, 0.0, 1.0, 3.0, 1.0, 0.0, 1.0, 2.0]).view([3, 3]);
        let b = Tensor::from_slice(&[2.0f64, -2.0, 4.0]);
        let mut calls = 0;
        let x = conjugate_gradient(
            |v| {
                calls += 1;
                Ok(a.mv(v))
            },
            &b,
            10,
            1e-20,
        )
        .unwrap();
        let x: Vec<f64> = Vec::try_from(x).unwrap();
        for (got, want) in x.iter().zip([1.0, -2.0, 3.0]) {
            assert!((got - want).abs() < 1e-9, "{x:?}");
        }
        // In exact arithmetic CG converges in at most n = 3 iterations.
        assert!(calls <= 4, "{calls} products");
        // Fewer iterations than n give a worse, but finite, answer.
        let x1 = conjugate_gradient(|v| Ok(a.mv(v)), &b, 1, 0.0).unwrap();
        let err = f64::try_from((x1 - Tensor::from_slice(&[1.0f64, -2.0, 3.0])).norm()).unwrap();
        assert!(err > 1e-3 && err.is_finite());
    }

    #[test]
    fn line_search_rejects_steps_that_break_the_kl_bound() {
        // Toy trust region: KL grows as 0.04 * frac^2, improvement as frac; max_kl 0.01.
        // frac 1 (KL 0.04) and 0.5 (KL 0.01 exactly: allowed) -> accepts 0.5 on the 2nd step.
        let mut tried = Vec::new();
        let ls = line_search(
            |f| {
                tried.push(f);
                Ok((f, 0.04 * f * f))
            },
            1.0,
            0.01,
            10,
            0.5,
            0.1,
        )
        .unwrap();
        assert!(ls.accepted);
        assert_eq!((ls.fraction, ls.steps), (0.5, 2));
        assert_eq!(tried, vec![1.0, 0.5]);
        assert!(ls.kl <= 0.01);
        // A tighter bound moves the accepted step further back: 0.04 f^2 <= 0.001 -> f = 0.125.
        let ls = line_search(|f| Ok((f, 0.04 * f * f)), 1.0, 0.001, 10, 0.5, 0.1).unwrap();
        assert_eq!((ls.accepted, ls.fraction), (true, 0.125));
        // Every step violates the bound (KL never small enough within 3 halvings): rejected.
        let ls = line_search(|f| Ok((f, 0.04 * f * f)), 1.0, 1e-6, 3, 0.5, 0.1).unwrap();
        assert!(!ls.accepted && ls.fraction == 0.0 && ls.steps == 3);
        // Within the bound but making the surrogate worse: rejected too.
        let ls = line_search(|f| Ok((-f, 0.0)), 1.0, 0.01, 4, 0.5, 0.1).unwrap();
        assert!(!ls.accepted);
        // A NaN KL is never accepted.
        let ls = line_search(|f| Ok((f, f64::NAN)), 1.0, 0.01, 4, 0.5, 0.1).unwrap();
        assert!(!ls.accepted);
    }

    #[test]
    fn update_step_honours_the_kl_bound_on_a_real_network() {
        // One update on a synthetic rollout: the accepted step's KL, re-measured here from the
        // policy before and after, is within max_kl.
        let cfg = TrpoConfig {
            envs: 2,
            rollout_steps: 64,
            max_kl: 0.005,
            ..TrpoConfig::default()
        };
        let mut t = Trpo::new(&cfg, 6, 1).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let n = 64;
        let obs: Vec<f32> = (0..n * 6)
            .map(|_| rng.random::<f32>() * 2.0 - 1.0)
            .collect();
        // Reward action 2 only; action 5 is masked everywhere.
        let mask = vec![0b01_1111u8; n];
        let (p, _) = t.step(&obs, &mask).unwrap();
        let actions: Vec<i64> = (0..n)
            .map(|i| sample(&p[i * 6..(i + 1) * 6], rng.random::<f32>()) as i64)
            .collect();
        let rewards: Vec<f32> = actions.iter().map(|&a| (a == 2) as u8 as f32).collect();
        let ro = Rollout {
            steps: n / 2,
            envs: 2,
            obs: obs.clone(),
            mask: mask.clone(),
            actions: actions.clone(),
            transitions: Transitions {
                values: vec![0.0; n],
                rewards,
                terminated: vec![true; n],
                truncated: vec![false; n],
                trunc_value: vec![0.0; n],
                last_value: vec![0.0; 2],
            },
        };
        let before = p.clone();
        let stats = t.update(&ro, &mut rng).unwrap();
        let (after, _) = t.step(&obs, &mask).unwrap();
        let mut kl = 0.0;
        for i in 0..n {
            for a in 0..6 {
                let (p0, p1) = (before[i * 6 + a] as f64, after[i * 6 + a] as f64);
                if p0 > 0.0 {
                    kl += p0 * (p0.ln() - p1.ln());
                }
            }
            assert_eq!(after[i * 6 + 5], 0.0, "masked action got probability");
        }
        kl /= n as f64;
        assert!(stats.step_accepted, "{stats:?}");
        assert!(kl <= cfg.max_kl * 1.0001 && kl > 0.0, "kl {kl}, {stats:?}");
        // The step moves probability toward the rewarded action.
        let m0: f64 = (0..n).map(|i| before[i * 6 + 2] as f64).sum();
        let m1: f64 = (0..n).map(|i| after[i * 6 + 2] as f64).sum();
        assert!(m1 > m0, "{m0} -> {m1}");
    }
}
