//! Where a learner's rollouts come from: its own environments ([`LocalEnvs`]) or rollout
//! workers (`crate::link::WorkerPool`), behind one trait.

use crate::collect::{Collector, Snapshot};
use crate::shard::Shard;
use crate::Error;
use auv_bridge::env::VecEnv;
use auv_policy::config::PpoConfig;
use auv_policy::normalize::RunningMeanStd;
use auv_policy::weights::Weights;
use auv_policy::Arch;
use serde::{Deserialize, Serialize};

/// The policy of one version as the learner hands it out: `model.safetensors` bytes and the
/// observation statistics to act with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyWeights {
    pub version: u64,
    pub obs_norm: Option<RunningMeanStd>,
    #[serde(with = "serde_bytes")]
    pub safetensors: Vec<u8>,
}

impl PolicyWeights {
    /// The policy these weights give, for `cfg`'s network over observations of `obs_len`.
    pub fn snapshot(&self, cfg: &PpoConfig, obs_len: usize) -> Result<Snapshot, Error> {
        let arch = Arch::of_ppo_config(cfg, obs_len, self.obs_norm.clone());
        let w = Weights::from_bytes(
            &format!("weights version {}", self.version),
            self.safetensors.clone(),
        )?;
        Ok(Snapshot::new(&arch, &w, self.version)?)
    }
}

/// A learner's supply of rollouts.
pub trait RolloutSource {
    /// Every environment begins a fresh episode, as begun in `update` (a new run or a resume).
    fn reset(&mut self, update: u64) -> Result<(), Error>;
    /// The shards of update `update`, collected with `weights`, in environment order.
    fn collect(&mut self, weights: &PolicyWeights, update: u64) -> Result<Vec<Shard>, Error>;
    /// The run is over (workers serving it may exit).
    fn finish(&mut self, _global_step: u64) {}
    /// The exchange's counters, for a source that has workers.
    fn status(&self) -> Option<crate::wire::Status> {
        None
    }
}

/// All of the run's environments in this process, one collector.
pub struct LocalEnvs {
    collector: Collector,
    cfg: PpoConfig,
    obs_len: usize,
}

impl LocalEnvs {
    /// `env` hosts every environment of a run with `seed` and configuration `cfg`.
    pub fn new(env: Box<dyn VecEnv>, cfg: PpoConfig, seed: u64) -> Self {
        let obs_len = env.obs_len();
        Self {
            collector: Collector::new(env, 0, seed),
            cfg,
            obs_len,
        }
    }
}

impl RolloutSource for LocalEnvs {
    fn reset(&mut self, update: u64) -> Result<(), Error> {
        Ok(self.collector.reset(update)?)
    }

    fn collect(&mut self, weights: &PolicyWeights, update: u64) -> Result<Vec<Shard>, Error> {
        let snap = weights.snapshot(&self.cfg, self.obs_len)?;
        let shard =
            self.collector
                .collect(&snap, update, self.cfg.steps_per_env(), self.cfg.seq_len)?;
        Ok(vec![shard])
    }
}
