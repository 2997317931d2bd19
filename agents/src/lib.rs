//! # auv-agents: recurrent PPO in tch
//!
//! - [`config`]: the named presets (`cpm-lstm-ppo`, `lstm-ppo`, `cpm-lstm-ppo+`) and every
//!   hyper-parameter (defined in `auv_policy::config`, which reads checkpoints without tch).
//! - [`model`]: the LSTM actor-critic and masked categorical distribution.
//! - [`ppo`]: the clipped loss, rollout collection and the update, in one file.
//! - [`advantage`]: GAE and discounted returns (PPO, TRPO, demonstrations).
//! - [`optim`]: Adam over one flat parameter buffer (few kernels per step; state checkpointed).
//! - [`normalize`]: observation and reward normalisers (saved with checkpoints; defined in
//!   `auv_policy::normalize`).
//! - [`run`]: a training run's directory and logs, the same for every algorithm.
//! - [`train`]: a PPO run's checkpoints, resume and transfer; throughput bench.
//! - [`checkpoint`]: writing checkpoints and loading them into tch; the format and its reader
//!   are `auv_policy::checkpoint`'s.
//! - [`algo`]: the algorithms by name: configuration, training, checkpoint evaluation through
//!   tch (the reference for `auv_policy::eval`).
//! - [`dqn`], [`trpo`]: the paper's feed-forward baselines; [`baseline`]: what they share
//!   (run setup, evaluation policy, demonstrations).
//! - [`experiment`]: experiment files, planned, cached, run and reported.
//! - [`cli`]: the entry points of `auv-train`, the companion binary that serves `auv train`,
//!   `auv experiment` and `auv bench train|policy` (figures are `auv-plot`'s, without tch).

pub mod advantage;
pub mod algo;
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
pub mod ppo;
pub mod run;
pub mod train;
pub mod trpo;

pub use checkpoint::{Checkpoint, CheckpointPolicy};
pub use config::PpoConfig;
pub use error::AgentError;
