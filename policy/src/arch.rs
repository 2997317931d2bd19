//! What the forward pass needs from a checkpoint's `meta.json`: which network, its sizes, the
//! observation normaliser. Read through a private serde view that ignores every other field,
//! with the defaults `auv-agents` gives fields that older files lack.

use crate::error::{PolicyError, Result};
use serde::Deserialize;
use std::path::Path;

pub const PPO_FORMAT: &str = "auv-agents-checkpoint";
pub const BASELINE_FORMAT: &str = "auv-agents-baseline";
/// The `meta.json` versions whose network fields this crate reads.
pub const VERSIONS: [u32; 2] = [1, 2];
pub const META: &str = "meta.json";
pub const WEIGHTS: &str = "model.safetensors";

/// One LSTM layer stack and tanh heads (PPO), or a feed-forward network (the baselines).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Heads {
    /// One tanh stack, one output layer of the logits and the value.
    Shared,
    /// A tanh stack each for the actor and the critic.
    Separate,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Algo {
    Ppo,
    /// DQN's Q-network, `q.*`.
    Dqn,
    /// TRPO's policy network, `pi.*` (its value network is not needed to act).
    Trpo,
}

/// Running mean and variance of the observations, applied as `auv-agents` does:
/// `clamp((x - mean) / sqrt(var + 1e-8), -clip, clip)` in f64, stored as f32.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct ObsNorm {
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    pub count: f64,
}

impl ObsNorm {
    /// Normalises one row in place.
    pub fn apply(&self, row: &mut [f32], clip: f64) {
        for ((x, m), v) in row.iter_mut().zip(&self.mean).zip(&self.var) {
            *x = ((*x as f64 - m) / (v + 1e-8).sqrt()).clamp(-clip, clip) as f32;
        }
    }
}

/// The network of a checkpoint and how its inputs are prepared.
#[derive(Debug, Clone, PartialEq)]
pub struct Arch {
    pub algo: Algo,
    /// The preset that trained it (`cpm-lstm-ppo+`, `dqn`, ...).
    pub name: String,
    pub obs_len: usize,
    pub lstm_hidden: usize,
    pub lstm_layers: usize,
    pub fc_hidden: usize,
    pub heads: Heads,
    pub obs_clip: f64,
    /// Present when the checkpoint normalises its observations (PPO only).
    pub obs_norm: Option<ObsNorm>,
    /// DQN's final exploration rate: its stochastic evaluation is ε-greedy at this ε.
    pub eps_end: f64,
}

#[derive(Deserialize)]
struct RawMeta {
    format: String,
    version: u32,
    #[serde(default)]
    algo: Option<String>,
    obs_layout_version: u32,
    obs_len: usize,
    #[serde(default)]
    config: RawConfig,
    #[serde(default)]
    obs_norm: Option<ObsNorm>,
}

/// The network fields of `PpoConfig`, `DqnConfig` and `TrpoConfig`, with their defaults.
#[derive(Deserialize)]
#[serde(default)]
struct RawConfig {
    algo: String,
    lstm_hidden: usize,
    lstm_layers: usize,
    fc_hidden: usize,
    /// Checkpoints from before the option are `separate`.
    heads: Heads,
    obs_clip: f64,
    eps_end: f64,
}

impl Default for RawConfig {
    fn default() -> Self {
        Self {
            algo: "cpm-lstm-ppo".into(),
            lstm_hidden: 64,
            lstm_layers: 1,
            fc_hidden: 64,
            heads: Heads::Separate,
            obs_clip: 10.0,
            eps_end: 0.05,
        }
    }
}

impl Arch {
    /// Reads `dir/meta.json`.
    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join(META);
        let text = std::fs::read_to_string(&path).map_err(|source| PolicyError::Io {
            path: path.clone(),
            source,
        })?;
        Self::parse(&text).map_err(|msg| PolicyError::Meta { path, msg })
    }

    /// Parses the text of a `meta.json`; the error says what is wrong with it.
    pub fn parse(text: &str) -> Result<Self, String> {
        let raw: RawMeta = serde_json::from_str(text).map_err(|e| format!("bad meta.json: {e}"))?;
        if !VERSIONS.contains(&raw.version) {
            return Err(format!(
                "{} v{} is not a version this build reads ({VERSIONS:?})",
                raw.format, raw.version
            ));
        }
        let layout = auv_plugins::observation::OBS_LAYOUT_VERSION;
        if raw.obs_layout_version != layout {
            return Err(format!(
                "observation layout v{} (this build has v{layout})",
                raw.obs_layout_version
            ));
        }
        let c = raw.config;
        let (algo, name) = match (raw.format.as_str(), raw.algo) {
            (PPO_FORMAT, _) => (Algo::Ppo, c.algo),
            (BASELINE_FORMAT, Some(a)) => match a.trim_end_matches('+') {
                "dqn" => (Algo::Dqn, a),
                "trpo" => (Algo::Trpo, a),
                _ => return Err(format!("unknown algorithm `{a}`")),
            },
            (BASELINE_FORMAT, None) => return Err("a baseline checkpoint names no algo".into()),
            (other, _) => return Err(format!("unknown format `{other}`")),
        };
        let arch = Arch {
            algo,
            name,
            obs_len: raw.obs_len,
            lstm_hidden: c.lstm_hidden,
            lstm_layers: c.lstm_layers,
            fc_hidden: c.fc_hidden,
            heads: c.heads,
            obs_clip: c.obs_clip,
            // Only PPO normalises; `auv-agents` applies the statistics whenever they are stored.
            obs_norm: if algo == Algo::Ppo {
                raw.obs_norm
            } else {
                None
            },
            eps_end: c.eps_end,
        };
        arch.validate()?;
        Ok(arch)
    }

    fn validate(&self) -> Result<(), String> {
        let lstm = self.algo == Algo::Ppo;
        if self.obs_len == 0
            || self.fc_hidden == 0
            || lstm && self.lstm_hidden * self.lstm_layers == 0
        {
            return Err("obs_len, network widths and layers must be positive".into());
        }
        if let Some(n) = &self.obs_norm {
            if n.mean.len() != self.obs_len || n.var.len() != self.obs_len {
                return Err("observation normaliser has the wrong size".into());
            }
        }
        if self.obs_clip.is_nan() || self.obs_clip < 0.0 {
            return Err("obs_clip must be >= 0".into());
        }
        Ok(())
    }
}
