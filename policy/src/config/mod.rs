//! Training configuration of every algorithm: the named presets (SPEC §8) and every
//! hyper-parameter, serialisable so that the effective configuration is written next to each
//! run and read back from each checkpoint. No learner is needed to read one.

mod baseline;
pub mod format1;

use auv_bridge::SimConfig;
use auv_plugins::observation::ObsConfig;
use auv_plugins::scene::Scene;
use auv_plugins::world::WorldSettings;
use auv_schemas::ObsMode;
pub use baseline::{plus_preset, DemoConfig, DqnConfig, TrpoConfig};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The network after the LSTM: one tanh stack for the logits and the value, or one each.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Heads {
    /// One tanh stack, one output layer of the logits and the value.
    Shared,
    /// A tanh stack each for the actor and the critic.
    Separate,
    /// As `separate`, with the critic's gradient stopped at the LSTM: only the actor's loss
    /// trains the LSTM (sb3-contrib RecurrentPPO's `shared_lstm`). The weights are `separate`'s.
    Detached,
    /// As `separate`, with an LSTM of the critic's own (`critic_lstm.*`) between the
    /// observations and its tanh stack: neither loss reaches the other's LSTM (sb3-contrib
    /// RecurrentPPO's default).
    CriticLstm,
}

impl Heads {
    /// The layers of the recurrent state: the actor's LSTM's, then as many of the critic's if
    /// it has its own.
    pub fn state_layers(self, lstm_layers: usize) -> usize {
        match self {
            Heads::CriticLstm => 2 * lstm_layers,
            Heads::Shared | Heads::Separate | Heads::Detached => lstm_layers,
        }
    }
}

fn legacy_heads() -> Heads {
    Heads::Separate
}

/// The PPO presets.
pub const ALGOS: [&str; 3] = ["cpm-lstm-ppo", "lstm-ppo", "cpm-lstm-ppo+"];
/// The paper's feed-forward baselines, and ours (`+`): the same learners with what
/// `cpm-lstm-ppo+` adds to PPO (the rich observation, the shield, a warm start from
/// `cpm-greedy`'s episodes).
pub const BASELINE_ALGOS: [&str; 4] = ["dqn", "trpo", "dqn+", "trpo+"];

pub fn is_baseline_algo(algo: &str) -> bool {
    BASELINE_ALGOS.contains(&algo)
}

/// Applies a TOML file and then `key=value` overrides (TOML value syntax, bare words as
/// strings) on top of any configuration `base`. Tables merge key by key, so `demos.episodes`
/// and `demos.teacher` given apart both apply; unknown keys are errors through the
/// configuration's `deny_unknown_fields`.
pub fn apply_overrides<T: Serialize + DeserializeOwned>(
    base: &T,
    file: Option<&Path>,
    sets: &[String],
) -> Result<T, ConfigError> {
    let mut layers = Vec::with_capacity(sets.len() + 1);
    if let Some(p) = file {
        let origin = p.display().to_string();
        let text = std::fs::read_to_string(p).map_err(|e| ConfigError::File {
            path: origin.clone(),
            msg: e.to_string(),
        })?;
        layers.push((origin, text));
    }
    for kv in sets {
        layers.push(("--set".to_string(), set_line(kv)?));
    }
    merge_layers(base, &layers)
}

/// `key=value` as a TOML line: the value as written when it is TOML, else quoted.
fn set_line(kv: &str) -> Result<String, ConfigError> {
    let (k, v) = kv
        .split_once('=')
        .ok_or_else(|| ConfigError::Invalid(format!("`{kv}` is not key=value")))?;
    let (k, v) = (k.trim(), v.trim());
    let is_toml = v.parse::<toml::Value>().is_ok()
        || toml::from_str::<toml::Table>(&format!("x = {v}")).is_ok();
    Ok(if is_toml {
        format!("{k} = {v}")
    } else {
        format!("{k} = \"{v}\"")
    })
}

/// Merges each `(origin, TOML text)` layer into `base` in order.
fn merge_layers<T: Serialize + DeserializeOwned>(
    base: &T,
    layers: &[(String, String)],
) -> Result<T, ConfigError> {
    let err = |origin: &str, msg: String| ConfigError::File {
        path: origin.to_string(),
        msg,
    };
    let last = layers.last().map_or("configuration", |(o, _)| o.as_str());
    let mut table = toml::Table::try_from(base).map_err(|e| err(last, e.to_string()))?;
    for (origin, text) in layers {
        let top: toml::Table = toml::from_str(text).map_err(|e| err(origin, e.to_string()))?;
        merge_tables(
            &mut table,
            migrate_table(top).map_err(|e| err(origin, e.to_string()))?,
        );
    }
    toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| err(last, e.to_string()))
}

/// A layer written with format 1's flat world keys, in format 2.
fn migrate_table(top: toml::Table) -> Result<toml::Table, ConfigError> {
    let bad = |e: String| ConfigError::Invalid(e);
    let serde_json::Value::Object(mut json) =
        serde_json::to_value(&top).map_err(|e| bad(e.to_string()))?
    else {
        unreachable!("a TOML table is a JSON object")
    };
    format1::migrate(&mut json)?;
    toml::Table::try_from(json).map_err(|e| bad(e.to_string()))
}

fn merge_tables(base: &mut toml::Table, top: toml::Table) {
    for (k, v) in top {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(t)) => merge_tables(b, t),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    pub algo: String,
    /// Total transitions collected per update, over all environments (Table 1: 2048).
    pub rollout_steps: usize,
    pub envs: usize,
    /// Transitions per minibatch (Table 1: 64); sequences are packed up to this many steps.
    pub minibatch: usize,
    /// Longest sequence fed to the LSTM in one call during the update (truncated BPTT).
    pub seq_len: usize,
    pub epochs: usize,
    pub lr: f64,
    /// Linear decay of the learning rate to 0 over the run.
    pub anneal_lr: bool,
    pub gamma: f64,
    pub gae_lambda: f64,
    pub clip: f64,
    pub ent_coef: f64,
    pub vf_coef: f64,
    pub max_grad_norm: f64,
    pub norm_adv: bool,
    /// Stop an update's epochs early when approx KL exceeds this (None: never).
    pub target_kl: Option<f64>,
    /// Multiply rewards by this before learning.
    pub reward_scale: f64,
    /// Divide rewards by a running std of the discounted return (CleanRL NormalizeReward).
    pub norm_reward: bool,
    pub reward_clip: f64,
    /// Running mean/std normalisation of observations.
    pub norm_obs: bool,
    /// Stop updating the observation statistics once a policy has been fitted to them (by
    /// behaviour cloning or `--init`). Moving statistics change what a fitted policy does even
    /// when no weight moves: with them, a cloned policy fell from 100 % to 0 % on `corridor`
    /// at lr = 1e-9. A run from scratch keeps updating them.
    pub freeze_obs_norm: bool,
    pub obs_clip: f64,
    pub lstm_hidden: usize,
    pub lstm_layers: usize,
    /// Width of each of the three tanh layers.
    pub fc_hidden: usize,
    /// One tanh stack for both heads (`shared`), one each (`separate`), one each with the
    /// critic's gradient stopped at the LSTM (`detached`), or one each with an LSTM of the
    /// critic's own (`critic-lstm`). Checkpoints written before this option existed are
    /// `separate`.
    #[serde(default = "legacy_heads")]
    pub heads: Heads,
    pub torch_threads: usize,
    pub checkpoint_every: usize,
    /// Behaviour-cloning warm start: `cpm-greedy` episodes to imitate before PPO (0 = off).
    pub bc_episodes: usize,
    pub bc_epochs: usize,
    pub bc_lr: f64,
    /// A scripted policy (`auv_bridge::eval::POLICY_NAMES`): `cpm-greedy`, `shield-greedy`
    /// (greedy among the moves the shield allows; needs the shield), `cpm-lookahead` (A* on the
    /// CPM's predictions of the detections in the observation; needs the rich observation),
    /// `oracle` (the ground-truth planner: a privileged teacher), `greedy` or `random`.
    pub bc_teacher: String,
    /// DAgger rounds after cloning (teacher `oracle` or `cpm-lookahead`): the learner drives,
    /// the teacher labels, the learner is refitted on all labels so far.
    pub dagger_rounds: usize,
    pub dagger_episodes: usize,
    pub dagger_epochs: usize,
    /// Oracle re-plans per DAgger episode before it is cut short (each costs an A* search).
    pub dagger_max_replans: usize,
    /// The world it trains in, less the scene: `world.obs` (mode, `k`, `shield`,
    /// `shield_g`), `world.sonar`, `world.cpm` (incl. `tracker`), `world.reward`.
    pub world: WorldSettings,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            algo: "cpm-lstm-ppo".into(),
            rollout_steps: 2048,
            envs: 8,
            minibatch: 64,
            seq_len: 16,
            epochs: 10,
            lr: 3e-4,
            anneal_lr: false,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            norm_adv: true,
            target_kl: None,
            reward_scale: 1.0,
            norm_reward: false,
            reward_clip: 10.0,
            norm_obs: false,
            freeze_obs_norm: false,
            obs_clip: 10.0,
            lstm_hidden: 64,
            lstm_layers: 1,
            fc_hidden: 64,
            heads: Heads::Shared,
            torch_threads: 1,
            checkpoint_every: 20,
            bc_episodes: 0,
            bc_epochs: 20,
            bc_lr: 1e-3,
            bc_teacher: "cpm-greedy".into(),
            dagger_rounds: 0,
            dagger_episodes: 64,
            dagger_epochs: 20,
            dagger_max_replans: 30,
            world: WorldSettings::default(),
        }
    }
}

/// Transitions each of `envs` environments contributes to a rollout of `rollout_steps`.
pub fn steps_per_env(rollout_steps: usize, envs: usize) -> usize {
    rollout_steps.div_ceil(envs)
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("unknown algorithm `{0}` (expected one of cpm-lstm-ppo, lstm-ppo, cpm-lstm-ppo+, dqn, trpo, dqn+, trpo+)")]
    UnknownAlgo(String),
    #[error("invalid configuration: {0}")]
    Invalid(String),
    #[error("config file {path}: {msg}")]
    File { path: String, msg: String },
}

impl PpoConfig {
    /// The preset of a named algorithm.
    pub fn preset(algo: &str) -> Result<Self, ConfigError> {
        let base = Self {
            algo: algo.to_string(),
            ..Self::default()
        };
        match algo {
            // The paper's method: paper observation, full reward, Table-1 PPO.
            "cpm-lstm-ppo" => Ok(base),
            // Same without the CPM reward term.
            "lstm-ppo" => {
                let mut c = base;
                c.world.reward.use_cpm = false;
                Ok(c)
            }
            // Ours: rich observation, the safety shield in the distribution, normalisation.
            "cpm-lstm-ppo+" => Ok(Self {
                world: WorldSettings {
                    obs: ObsConfig {
                        mode: ObsMode::Rich,
                        shield: true,
                        // Mask only moves whose roll-out is mostly within 2-3.5 m of an
                        // obstacle. At rating D (0.2) the direct line is often forbidden:
                        // shield-greedy succeeds in 121 of 200 multi-dynamic episodes at 0.2,
                        // 200 of 200 at -0.7, and collides in 26 of 200 at -0.8.
                        shield_g: Some(-0.7),
                        ..ObsConfig::default()
                    },
                    ..WorldSettings::default()
                },
                norm_obs: true,
                freeze_obs_norm: true,
                heads: Heads::Separate,
                // A fixed scale keeps the paper's reward proportions (a running-std scaler with
                // clipping squashes the success bonus below the CPM penalties).
                reward_scale: 1e-3,
                gamma: 0.995,
                envs: 16,
                rollout_steps: 4096,
                minibatch: 512,
                epochs: 4,
                seq_len: 32,
                // Warm start by cloning cpm-greedy, then gentle PPO fine-tuning so that the
                // cloned successes are not unlearned before the paths shorten.
                bc_episodes: 64,
                bc_epochs: 100,
                lr: 1e-4,
                target_kl: Some(0.01),
                ..base
            }),
            other => Err(ConfigError::UnknownAlgo(other.to_string())),
        }
    }

    /// Applies the `key = value` pairs of a TOML table on top of `self`.
    pub fn merge_toml(&self, text: &str, path: &str) -> Result<Self, ConfigError> {
        merge_layers(self, &[(path.to_string(), text.to_string())])
    }

    /// Applies one `key=value` override (the `--set` flag), value in TOML syntax.
    pub fn set(&self, kv: &str) -> Result<Self, ConfigError> {
        apply_overrides(self, None, &[kv.to_string()])
    }

    /// The preset `algo` with a TOML file, `--set` overrides and an environment count on top;
    /// validated. The preset's name stays the algorithm whatever the overrides say.
    pub fn resolve(
        algo: &str,
        file: Option<&Path>,
        sets: &[String],
        envs: Option<usize>,
    ) -> Result<Self, ConfigError> {
        let mut cfg = apply_overrides(&Self::preset(algo)?, file, sets)?;
        if let Some(e) = envs {
            cfg.envs = e;
        }
        cfg.algo = algo.to_string();
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |m: &str| Err(ConfigError::Invalid(m.to_string()));
        if !ALGOS.contains(&self.algo.as_str()) {
            return Err(ConfigError::UnknownAlgo(self.algo.clone()));
        }
        if self.envs == 0 || self.rollout_steps < self.envs {
            return bad("need envs >= 1 and rollout_steps >= envs");
        }
        if self.minibatch == 0 || self.seq_len == 0 || self.epochs == 0 {
            return bad("minibatch, seq_len and epochs must be positive");
        }
        if self.lstm_hidden == 0 || self.fc_hidden == 0 || self.lstm_layers == 0 {
            return bad("network widths and layers must be positive");
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad("lr must be positive");
        }
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.gae_lambda) {
            return bad("gamma and gae_lambda must lie in [0, 1]");
        }
        if self.clip <= 0.0 || self.max_grad_norm <= 0.0 {
            return bad("clip and max_grad_norm must be positive");
        }
        self.world
            .validate()
            .map_err(|e| ConfigError::Invalid(e.to_string()))
    }

    pub fn steps_per_env(&self) -> usize {
        steps_per_env(self.rollout_steps, self.envs)
    }

    /// The environment this configuration trains on, for `scene`.
    pub fn sim_config(&self, scene: Scene) -> SimConfig {
        self.world.on(scene)
    }

    /// The configuration as JSON in the form whose hash names an experiment step.
    pub fn hash_view(&self) -> Result<serde_json::Value, serde_json::Error> {
        Ok(format1::hash_view(
            serde_json::to_value(self)?,
            format1::Flavour::Ppo,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use auv_plugins::cpm::Tracker;
    use auv_plugins::sonar::SonarConfig;

    #[test]
    fn world_settings_reach_the_training_world_under_either_spelling() {
        let scene = Scene::load("corridor").unwrap();
        let p = PpoConfig::preset("cpm-lstm-ppo+").unwrap();
        assert_eq!(p.sim_config(scene.clone()).sonar, SonarConfig::default());
        let r = p.set("realistic_sonar=true").unwrap();
        assert_eq!(r.sim_config(scene.clone()).sonar, SonarConfig::realistic());
        let n = p.set("world.sonar.noise_std=0.05").unwrap();
        assert_eq!(n.world.sonar.noise_std, 0.05);
        assert_eq!(n.world.sonar.detection_probability, 1.0);
        let q = p.set("r2_ratings=[0.0, 0.0, -10.0, -30.0]").unwrap();
        assert_eq!(
            q.sim_config(scene.clone()).reward.rating,
            [0.0, 0.0, -10.0, -30.0]
        );
        assert_eq!(
            q,
            p.set("world.reward.rating=[0.0, 0.0, -10.0, -30.0]")
                .unwrap()
        );
        let f = p.set("cpm_tracker=filtered").unwrap();
        assert_eq!(f.sim_config(scene.clone()).cpm.tracker, Tracker::FILTERED);
        assert_eq!(f.sim_config(scene.clone()).cpm.auv_radius, scene.auv_radius);
        let back: PpoConfig = serde_json::from_str(&serde_json::to_string(&f).unwrap()).unwrap();
        assert_eq!(back, f);
        let e = p.set("cpm_tracker=kalman").unwrap_err().to_string();
        assert!(e.contains("kalman"), "{e}");
        let e = p.set("world.cpm.auv_radius=1.0").unwrap_err().to_string();
        assert!(e.contains("auv_radius"), "{e}");
    }

    #[test]
    fn presets_and_overrides() {
        let p = PpoConfig::preset("cpm-lstm-ppo+").unwrap();
        assert!(p.world.obs.shield && p.norm_obs && p.world.obs.mode == ObsMode::Rich);
        assert_eq!(p.world.obs.shield_g, Some(-0.7));
        assert!(!PpoConfig::preset("lstm-ppo").unwrap().world.reward.use_cpm);
        assert!(matches!(
            PpoConfig::preset("dqn++"),
            Err(ConfigError::UnknownAlgo(_))
        ));
        let q = p
            .set("lr=1e-3")
            .unwrap()
            .set("envs = 4")
            .unwrap()
            .set("target_kl=0.02")
            .unwrap();
        assert_eq!((q.lr, q.envs, q.target_kl), (1e-3, 4, Some(0.02)));
        assert!(p.set("nonsense=1").is_err());
        assert!(p.set("lr=abc").is_err());
        assert!(p.set("obs_mode=\"paper\"").unwrap().world.obs.mode == ObsMode::Paper);
        let bad = PpoConfig::resolve("cpm-lstm-ppo+", None, &["shield_g=-2".into()], None);
        assert!(bad.unwrap_err().to_string().contains("shield_g"));
    }
}
