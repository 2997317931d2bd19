//! Rollouts of the recurrent PPO agent, collected without libtorch, and the protocol that
//! carries them from rollout workers to a learner over Zenoh.
//!
//! # Collecting a rollout
//!
//! A [`Collector`] hosts a batch of environments and steps them with a [`Snapshot`] of the
//! policy: the plain-Rust forward pass of `auv-policy`, which gives the same bits at any batch
//! size. It returns a [`Shard`]: what each environment saw and did, with the LSTM state at
//! each sequence start. Episode seeds and sampling streams depend only on the run seed, the
//! environment's global index and the update, so a collector that hosts environments `2..4` of
//! a run makes exactly the columns `2..4` of what one collector hosting all of them makes:
//!
//! ```no_run
//! use auv_bridge::env::InProcessEnv;
//! use auv_policy::{checkpoint, weights::Weights, Arch};
//! use auv_rollout::{Collector, Shard, Snapshot};
//! let dir = std::path::Path::new("models/cpm-lstm-ppo-plus_multi-dynamic");
//! let meta = checkpoint::read_meta(dir)?;
//! let w = Weights::read(&dir.join("model.safetensors"))?;
//! let snap = Snapshot::new(&Arch::read(dir)?, &w, 0)?;
//! let scene = auv_policy::eval::load_scene("multi-dynamic")?;
//! let env = |n| Box::new(InProcessEnv::new(meta.config.sim_config(scene.clone()), n));
//! let (mut all, mut low, mut high) = (
//!     Collector::new(env(4), 0, 7),
//!     Collector::new(env(2), 0, 7),
//!     Collector::new(env(2), 2, 7),
//! );
//! for c in [&mut all, &mut low, &mut high] {
//!     c.reset(0)?;
//! }
//! let whole = all.collect(&snap, 0, 64, 16)?;
//! let parts = vec![low.collect(&snap, 0, 64, 16)?, high.collect(&snap, 0, 64, 16)?];
//! assert_eq!(Shard::join(parts)?, whole);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! # Distributed training
//!
//! The learner (`auv learner`, or `auv train --workers N`) draws its rollouts from a
//! [`link::WorkerPool`], a [`RolloutSource`] like the in-process [`LocalEnvs`]. Each update it
//! waits for `--workers-min` workers, assigns the run's environments over those alive (in id
//! order, as many as each hosts), publishes a [`wire::Job`] with the weights, and waits for
//! one [`wire::Rollout`] per assigned worker. Workers ([`worker::run`], `auv worker`) build
//! the run's environments from the job itself (configuration and scene text), so a worker
//! host needs neither the scene files nor libtorch. The keys:
//!
//! ```text
//! auv/<name>/train/job                         learner -> workers (and the newest by query)
//! auv/<name>/train/rollout/<worker>            worker -> learner
//! auv/<name>/train/status                      learner -> anyone
//! auv/<name>/train/@alive/worker/<id>/<envs>   a worker's liveliness token
//! ```
//!
//! The payloads are CBOR, described in `schemas/schema.cddl`; every shard is checked
//! ([`Shard::check`]) before it is used, and refused ones are counted in the
//! [`wire::Status`]. Behind `auv router` with `bridge/zenoh-router.json5`, access control lets
//! only the learner put jobs and only workers put rollouts.
//!
//! # Modules
//!
//! - [`collect`]: [`Collector`], [`Snapshot`] and the training episodes' seeds.
//! - [`shard`]: the rollout of some of a run's environments, its checks and how the shards of
//!   one update join ([`Shard::join`]).
//! - [`source`]: where a learner's rollouts come from ([`RolloutSource`]).
//! - [`wire`]: the keys and messages; [`link`]: the learner's side; [`worker`]: a worker.
//! - [`slow`]: an environment made slow on purpose, to measure distributed collection.
//! - [`sequences`]: how a rollout is cut into the sequences the update replays.

pub mod bus;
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
