//! Rollouts of the recurrent PPO agent, collected without libtorch, and the protocol that
//! carries them from rollout workers to a learner over Zenoh.
//!
//! - [`collect`]: a [`Collector`] steps a batch of environments with a [`Snapshot`] of the
//!   policy (the plain-Rust forward pass of `auv-policy`) and returns a [`Shard`]. The learner
//!   in process and every worker of a distributed run collect through it, so both train the
//!   same bytes.
//! - [`shard`]: the rollout of some of a run's environments, its checks ([`Shard::check`]) and
//!   how the shards of one update join ([`Shard::join`]).
//! - [`source`]: where a learner's rollouts come from ([`RolloutSource`]): its own
//!   environments ([`LocalEnvs`]) or workers.
//! - [`wire`]: the keys and messages of the learner/worker protocol; [`link`]: the learner's
//!   side ([`link::WorkerPool`], a [`RolloutSource`]); [`worker`]: a rollout worker.
//! - [`sequences`]: how a rollout is cut into the sequences the update replays.

pub mod collect;
mod error;
pub mod link;
pub mod sequences;
pub mod shard;
pub mod slow;
pub mod source;
pub mod wire;
pub mod worker;

pub use collect::{train_episode_seed, Collector, Snapshot};
pub use error::Error;
pub use sequences::sequences;
pub use shard::{EpisodeEnd, Expect, SeqState, Shard, ShardError};
pub use source::{LocalEnvs, PolicyWeights, RolloutSource};
