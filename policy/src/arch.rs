//! What the forward pass needs from a checkpoint's `meta.json` ([`crate::checkpoint`]): which
//! network, its sizes, the observation normaliser.

use crate::checkpoint::{AnyMeta, BaselineMeta, Meta};
pub use crate::config::Heads;
use crate::config::{DqnConfig, PpoConfig, TrpoConfig};
use crate::error::{PolicyError, Result};
use crate::normalize::RunningMeanStd;
use std::path::Path;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Algo {
    Ppo,
    /// DQN's Q-network, `q.*`.
    Dqn,
    /// TRPO's policy network, `pi.*` (its value network is not needed to act).
    Trpo,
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
    /// Present when the checkpoint normalises its observations (PPO only), applied as
    /// [`RunningMeanStd::apply`].
    pub obs_norm: Option<RunningMeanStd>,
    /// DQN's final exploration rate: its stochastic evaluation is ε-greedy at this ε.
    pub eps_end: f64,
}

impl Arch {
    /// Reads the checkpoint directory `dir`'s `meta.json`.
    pub fn read(dir: &Path) -> Result<Self> {
        let (path, meta) = AnyMeta::parse(dir)?;
        Self::of(&meta).map_err(|msg| PolicyError::Meta { path, msg })
    }

    /// The network `meta` describes; the error says what is wrong with it.
    pub fn of(meta: &AnyMeta) -> Result<Self, String> {
        let arch = match meta {
            AnyMeta::Ppo(m) => Self::of_ppo(m),
            AnyMeta::Baseline(m) => Self::of_baseline(m)?,
        };
        arch.validate()?;
        Ok(arch)
    }

    fn of_ppo(m: &Meta) -> Self {
        Self::of_ppo_config(&m.config, m.obs_len, m.obs_norm.clone())
    }

    /// The network a PPO configuration trains, for observations of `obs_len`.
    pub fn of_ppo_config(c: &PpoConfig, obs_len: usize, obs_norm: Option<RunningMeanStd>) -> Self {
        Arch {
            algo: Algo::Ppo,
            name: c.algo.clone(),
            obs_len,
            lstm_hidden: c.lstm_hidden,
            lstm_layers: c.lstm_layers,
            fc_hidden: c.fc_hidden,
            heads: c.heads,
            obs_clip: c.obs_clip,
            obs_norm,
            eps_end: DqnConfig::default().eps_end,
        }
    }

    /// Only the network's keys of the configuration are read (with the configuration's
    /// defaults): [`BaselineMeta::config`] checks the rest where the world matters.
    fn of_baseline(m: &BaselineMeta) -> Result<Self, String> {
        let (algo, fc_default) = match m.algo.trim_end_matches('+') {
            "dqn" => (Algo::Dqn, DqnConfig::default().fc_hidden),
            "trpo" => (Algo::Trpo, TrpoConfig::default().fc_hidden),
            other => return Err(format!("unknown algorithm `{other}`")),
        };
        let key = |k: &str| m.config.get(k).filter(|v| !v.is_null());
        let fc_hidden = match key("fc_hidden") {
            None => fc_default,
            Some(v) => v
                .as_u64()
                .ok_or_else(|| format!("bad config: fc_hidden is {v}"))?
                as usize,
        };
        let eps_end = match key("eps_end") {
            None => DqnConfig::default().eps_end,
            Some(v) => v
                .as_f64()
                .ok_or_else(|| format!("bad config: eps_end is {v}"))?,
        };
        let ppo = PpoConfig::default();
        Ok(Arch {
            algo,
            name: m.algo.clone(),
            obs_len: m.obs_len,
            lstm_hidden: ppo.lstm_hidden,
            lstm_layers: ppo.lstm_layers,
            fc_hidden,
            heads: Heads::Separate,
            obs_clip: ppo.obs_clip,
            obs_norm: None,
            eps_end,
        })
    }

    /// The layers of the recurrent state ([`Heads::state_layers`]).
    pub fn state_layers(&self) -> usize {
        self.heads.state_layers(self.lstm_layers)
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
