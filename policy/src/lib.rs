//! Trained policies without libtorch.
//!
//! A checkpoint written by `auv-agents` (a directory with `meta.json` and `model.safetensors`)
//! is read here, and its network runs as plain Rust over contiguous weights, so evaluation,
//! the vehicle agent and rollout workers need no libtorch. Every network the project trains
//! runs: PPO's LSTM with either head layout, its observation normaliser and the shield's
//! action mask; DQN's Q-network; TRPO's policy. The probabilities agree with tch's within a
//! few 1e-6 (the `policy_equality` test of `auv-agents` checks every shipped model), and a
//! decision takes about 5 µs at batch 1 for the 64-unit LSTM and three layers of 64 (`auv
//! bench policy` times both paths).
//!
//! ```no_run
//! use auv_bridge::eval::run_episodes;
//! use auv_bridge::env::InProcessEnv;
//! let ck = auv_policy::Trained::load("models/cpm-lstm-ppo-plus_multi-dynamic".as_ref())?;
//! // The world the checkpoint was trained for (its observation, shield and reward settings).
//! let sim = ck.sim_config(auv_policy::eval::load_scene(&ck.scene)?);
//! let mut env = InProcessEnv::new(sim, 8);
//! let mut policy = ck.into_policy(8, false);
//! let results = run_episodes(&mut env, policy.as_mut(), 100, 1_000_003, |_| {})?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! - [`checkpoint`]: the checkpoint format (`meta.json` of every algorithm, its versions and
//!   their migration), read without any learner; [`config`]: every algorithm's configuration
//!   and presets; [`normalize`]: the normalisers a checkpoint stores.
//! - [`eval`]: a checkpoint on a scene in the world it was trained for ([`Trained`]), and its
//!   evaluation (`auv eval --checkpoint`).
//! - [`Checkpoint`]: loads a checkpoint directory; [`Checkpoint::into_policy`] gives the
//!   evaluation policy ([`RecurrentPolicy`] for PPO, [`FeedForwardPolicy`] for DQN and TRPO).
//! - [`net`]: the forward passes, over a batch of environments, with the LSTM state kept per
//!   environment ([`net::RecurrentState`]) and no allocation per step.
//! - [`act`]: masking, probabilities, argmax and sampling.
//! - [`arch`]: what the network needs from `meta.json`.
//! - [`PolicyError`]: why a checkpoint did not load, naming the file and the tensor.

pub mod act;
pub mod arch;
pub mod checkpoint;
pub mod config;
mod error;
pub mod eval;
mod kernel;
pub mod net;
pub mod normalize;
mod policy;
pub mod weights;

pub use arch::{Algo, Arch};
pub use config::Heads;
pub use error::{PolicyError, Result};
pub use eval::Trained;
pub use policy::{Checkpoint, FeedForwardPolicy, Network, Pick, RecurrentPolicy};
