use crate::shard::ShardError;

/// Why collecting or exchanging rollouts failed.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("environment: {0}")]
    Env(#[from] auv_bridge::env::EnvError),
    #[error("policy weights: {0}")]
    Policy(#[from] auv_policy::PolicyError),
    #[error("rollout: {0}")]
    Shard(#[from] ShardError),
    #[error("{0}")]
    Protocol(String),
}
