//! # auv-agents: recurrent PPO in tch
//!
//! - [`config`]: the named presets (`cpm-lstm-ppo`, `lstm-ppo`, `cpm-lstm-ppo+`) and every
//!   hyper-parameter.
//! - [`model`]: the LSTM actor-critic and masked categorical distribution.
//! - [`ppo`]: GAE, the clipped loss, rollout collection and the update, in one file.
//! - [`optim`]: Adam over one flat parameter buffer (few kernels per step; state checkpointed).
//! - [`normalize`]: observation and reward normalisers (saved with checkpoints).
//! - [`train`]: a training run's logs, checkpoints, resume and transfer; throughput bench.
//! - [`checkpoint`]: the checkpoint format and the evaluation policy.
//! - [`plot`]: figures from run logs and recorded episodes.
//! - [`dqn`], [`trpo`]: the paper's feed-forward baselines; [`baseline`]: what they share
//!   (run files, checkpoints, evaluation policy).
//! - [`cli`]: clap argument structs and entry points for the `auv` binary.

pub mod baseline;
pub mod bc;
pub mod checkpoint;
pub mod cli;
pub mod config;
pub mod dqn;
pub mod error;
pub mod experiment;
pub mod model;
pub mod normalize;
pub mod optim;
pub mod plot;
pub mod ppo;
pub mod train;
pub mod trpo;

pub use checkpoint::{Checkpoint, CheckpointPolicy};
pub use config::PpoConfig;
pub use error::AgentError;
