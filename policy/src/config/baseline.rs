//! The feed-forward baselines' configurations (DQN, TRPO), their demonstrations and their
//! `+` presets.

use super::{apply_overrides, ConfigError};
use auv_bridge::SimConfig;
use auv_plugins::scene::Scene;
use auv_plugins::world::WorldSettings;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// The `+` presets' changes to a baseline's defaults, as overrides.
const PLUS: [&str; 3] = [
    "world.obs.mode=rich",
    "world.obs.shield=true",
    "demos.episodes=64",
];

/// A baseline's defaults `base` (the paper's comparison, for `dqn` and `trpo`), with [`PLUS`]
/// for `dqn+` and `trpo+`.
pub fn plus_preset<T: Serialize + DeserializeOwned>(base: T, algo: &str) -> Result<T, ConfigError> {
    if algo.ends_with('+') {
        let plus: Vec<String> = PLUS.iter().map(|s| s.to_string()).collect();
        apply_overrides(&base, None, &plus)
    } else {
        Ok(base)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DqnConfig {
    pub envs: usize,
    pub lr: f64,
    pub gamma: f64,
    pub buffer_size: usize,
    pub batch_size: usize,
    /// Transitions stored before the first gradient step.
    pub learning_starts: usize,
    /// Transitions collected per gradient step.
    pub train_freq: usize,
    /// Gradient steps between target-network updates.
    pub target_update: usize,
    /// Polyak factor of the target update (1.0 = hard copy).
    pub tau: f64,
    pub eps_start: f64,
    pub eps_end: f64,
    /// Fraction of the run's steps over which ε decays linearly to `eps_end`.
    pub eps_fraction: f64,
    /// Threshold of the Huber loss (smooth L1).
    pub huber_delta: f64,
    pub max_grad_norm: f64,
    pub double: bool,
    /// Rewards are multiplied by this before learning (logs keep the raw return). Q-values are
    /// not normalised like TRPO's advantages: at 1e-3 the R1 term (±0.003) drowned in the
    /// network's initial output noise and DQN did not even learn the open corridor; at 1e-2 it
    /// did (and at 1e-1).
    pub reward_scale: f64,
    pub fc_hidden: usize,
    /// Learning from demonstrations (DQfD; ours, off in the paper's comparison): a planner's
    /// episodes kept in a replay of their own, a share of every minibatch, with a
    /// large-margin loss that ranks the demonstrated action first.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub demos: Option<DemoConfig>,
    pub torch_threads: usize,
    /// Transitions between lines of `updates.jsonl` (and the unit of `checkpoint_every`).
    pub log_every: usize,
    /// Log lines between periodic checkpoints (0: final only).
    pub checkpoint_every: usize,
    /// The world it trains in, less the scene (see `PpoConfig::world`). The `+` preset turns
    /// on the rich observation and the shield of `cpm-lstm-ppo+` (SPEC §8).
    pub world: WorldSettings,
}

impl Default for DqnConfig {
    fn default() -> Self {
        Self {
            envs: 8,
            lr: 5e-4,
            gamma: 0.99,
            buffer_size: 100_000,
            batch_size: 64,
            learning_starts: 2_000,
            train_freq: 4,
            target_update: 250,
            tau: 1.0,
            eps_start: 1.0,
            eps_end: 0.05,
            eps_fraction: 0.3,
            huber_delta: 1.0,
            max_grad_norm: 10.0,
            double: false,
            reward_scale: 1e-2,
            fc_hidden: 64,
            demos: None,
            torch_threads: 1,
            log_every: 2048,
            checkpoint_every: 20,
            world: WorldSettings::default(),
        }
    }
}

impl DqnConfig {
    /// `dqn` (the paper's comparison) or `dqn+`.
    pub fn preset(algo: &str) -> Result<Self, ConfigError> {
        plus_preset(Self::default(), algo)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |m: &str| Err(ConfigError::Invalid(format!("dqn: {m}")));
        if self.envs == 0 || self.batch_size == 0 || self.train_freq == 0 || self.log_every == 0 {
            return bad("envs, batch_size, train_freq and log_every must be positive");
        }
        if self.buffer_size < self.batch_size || self.target_update == 0 || self.fc_hidden == 0 {
            return bad("need buffer_size >= batch_size, target_update and fc_hidden > 0");
        }
        if self.lr <= 0.0 || !self.lr.is_finite() || !(0.0..=1.0).contains(&self.gamma) {
            return bad("lr must be positive and gamma in [0, 1]");
        }
        if !(0.0..=1.0).contains(&self.eps_start)
            || !(0.0..=1.0).contains(&self.eps_end)
            || !(0.0..=1.0).contains(&self.eps_fraction)
            || self.tau.is_nan()
            || self.tau <= 0.0
            || self.tau > 1.0
        {
            return bad("eps_start, eps_end, eps_fraction in [0, 1]; tau in (0, 1]");
        }
        if self.huber_delta <= 0.0 || self.max_grad_norm <= 0.0 || self.reward_scale <= 0.0 {
            return bad("huber_delta, max_grad_norm and reward_scale must be positive");
        }
        if let Some(d) = &self.demos {
            d.validate("dqn")?;
        }
        self.world
            .validate()
            .map_err(|e| ConfigError::Invalid(format!("dqn: {e}")))?;
        Ok(())
    }

    pub fn sim_config(&self, scene: Scene) -> SimConfig {
        self.world.on(scene)
    }

    /// ε after `step` of `total` transitions: linear from `eps_start` to `eps_end`.
    pub fn epsilon(&self, step: u64, total: u64) -> f64 {
        let span = (self.eps_fraction * total as f64).max(1.0);
        let f = (step as f64 / span).min(1.0);
        self.eps_start + f * (self.eps_end - self.eps_start)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrpoConfig {
    pub envs: usize,
    /// Transitions per update, over all environments.
    pub rollout_steps: usize,
    pub gamma: f64,
    pub gae_lambda: f64,
    /// The trust region: bound on the mean KL(old || new) of one update.
    pub max_kl: f64,
    pub cg_iters: usize,
    /// Added to the Fisher-vector product (F + damping I) for a well-conditioned solve.
    pub cg_damping: f64,
    pub backtrack_iters: usize,
    pub backtrack_coef: f64,
    /// Minimum ratio of actual to expected surrogate improvement for a step to be accepted.
    pub accept_ratio: f64,
    pub vf_lr: f64,
    pub vf_epochs: usize,
    pub vf_minibatch: usize,
    pub norm_adv: bool,
    /// Rewards are multiplied by this before learning (logs keep the raw return).
    pub reward_scale: f64,
    pub fc_hidden: usize,
    /// Behaviour-cloning warm start from a planner's episodes (ours; off in the paper's
    /// comparison): the policy is fitted to them, the value function to their returns.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub demos: Option<DemoConfig>,
    pub torch_threads: usize,
    /// Updates between periodic checkpoints (0: final only).
    pub checkpoint_every: usize,
    /// The world it trains in, less the scene (see `PpoConfig::world`). The `+` preset turns
    /// on the rich observation and the shield of `cpm-lstm-ppo+` (SPEC §8).
    pub world: WorldSettings,
}

impl Default for TrpoConfig {
    fn default() -> Self {
        Self {
            envs: 8,
            rollout_steps: 2048,
            gamma: 0.99,
            gae_lambda: 0.95,
            max_kl: 0.01,
            cg_iters: 10,
            cg_damping: 0.1,
            backtrack_iters: 10,
            backtrack_coef: 0.5,
            accept_ratio: 0.1,
            vf_lr: 1e-3,
            vf_epochs: 5,
            vf_minibatch: 64,
            norm_adv: true,
            reward_scale: 1e-3,
            fc_hidden: 64,
            demos: None,
            torch_threads: 1,
            checkpoint_every: 20,
            world: WorldSettings::default(),
        }
    }
}

impl TrpoConfig {
    /// `trpo` (the paper's comparison) or `trpo+`.
    pub fn preset(algo: &str) -> Result<Self, ConfigError> {
        plus_preset(Self::default(), algo)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |m: &str| Err(ConfigError::Invalid(format!("trpo: {m}")));
        if self.envs == 0 || self.rollout_steps < self.envs || self.fc_hidden == 0 {
            return bad("need envs >= 1, rollout_steps >= envs and fc_hidden > 0");
        }
        if !(self.max_kl > 0.0 && self.max_kl.is_finite()) || self.cg_iters == 0 {
            return bad("max_kl must be positive and cg_iters >= 1");
        }
        if self.cg_damping < 0.0 || !(0.0..1.0).contains(&self.backtrack_coef) {
            return bad("cg_damping >= 0 and backtrack_coef in [0, 1)");
        }
        if self.vf_lr.is_nan()
            || self.vf_lr <= 0.0
            || self.vf_minibatch == 0
            || self.reward_scale <= 0.0
        {
            return bad("vf_lr, vf_minibatch and reward_scale must be positive");
        }
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.gae_lambda) {
            return bad("gamma and gae_lambda must lie in [0, 1]");
        }
        if let Some(d) = &self.demos {
            d.validate("trpo")?;
        }
        self.world
            .validate()
            .map_err(|e| ConfigError::Invalid(format!("trpo: {e}")))?;
        Ok(())
    }

    pub fn steps_per_env(&self) -> usize {
        super::steps_per_env(self.rollout_steps, self.envs)
    }

    pub fn sim_config(&self, scene: Scene) -> SimConfig {
        self.world.on(scene)
    }
}

/// Teacher demonstrations for a baseline: `episodes` episodes of the scripted `teacher`
/// (`auv_agents::bc::demos`) before learning starts. Off (`None`) in the paper's comparison.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DemoConfig {
    pub episodes: usize,
    /// A scripted policy (`auv_bridge::eval::POLICY_NAMES`): `cpm-greedy` (the planner PPO
    /// clones), `shield-greedy`, `cpm-lookahead`, `oracle`...
    pub teacher: String,
    /// TRPO: epochs of cross-entropy on the demonstrations before the first rollout. DQN:
    /// gradient steps on demonstrations alone before the first transition of its own.
    pub pretrain: usize,
    pub lr: f64,
    /// DQN only: share of every minibatch drawn from the demonstrations, which are never
    /// overwritten (DQfD).
    pub fraction: f64,
    /// DQN only: the large-margin loss `max_a [Q(s,a) + margin (a != a_E)] - Q(s,a_E)` on the
    /// demonstrated transitions, weighted by `margin_weight` (0 turns it off).
    pub margin: f64,
    pub margin_weight: f64,
}

impl Default for DemoConfig {
    fn default() -> Self {
        Self {
            episodes: 64,
            teacher: "cpm-greedy".into(),
            pretrain: 50,
            lr: 1e-3,
            fraction: 0.25,
            margin: 0.8,
            margin_weight: 1.0,
        }
    }
}

impl DemoConfig {
    pub fn validate(&self, algo: &str) -> Result<(), ConfigError> {
        let ok = self.episodes > 0
            && self.lr > 0.0
            && self.lr.is_finite()
            && (0.0..1.0).contains(&self.fraction)
            && self.margin >= 0.0
            && self.margin_weight >= 0.0;
        if ok {
            Ok(())
        } else {
            Err(ConfigError::Invalid(format!(
                "{algo}: demos need episodes > 0, lr > 0, fraction in [0, 1), margin and \
                 margin_weight >= 0"
            )))
        }
    }
}
