//! # auv-bridge: the co-simulation master
//!
//! The bridge composes the plugins of [`auv_plugins`] into environments and drives them in
//! lockstep. It offers one environment interface, [`env::VecEnv`]: `reset(seeds)` and
//! `step(actions)` over a batch of environments, with Gymnasium's terminated/truncated
//! semantics. Agents program against that trait; whether the plugins run in this process or as
//! peers on a bus is the bridge's business.
//!
//! - [`sim`]: one environment, the plugins in tick order, every message of a tick in [`sim::Tick`].
//! - [`env`](mod@env): the batched interface and [`env::InProcessEnv`], the in-process implementation.
//! - [`eval`]: running episodes with a [`eval::Policy`], outcome counts, Wilson intervals.
//! - [`episode`]: one recorded episode (paths and obstacle tracks) for `auv run` and plots.
//! - [`bus`]: the co-simulation bus over Zenoh, iceoryx2 or in-process queues; start with its
//!   user guide. [`master`] (lockstep [`master::BusEnv`]), [`peer`] (plugins as peers),
//!   [`cosim`] (start-up), [`hil`] (external sonar), [`record`] (MCAP), [`bench`](mod@bench), [`cli`],
//!   [`agent`] (the policy as its own peer).

pub mod agent;
pub mod bench;
pub mod bus;
pub mod cli;
pub mod cosim;
pub mod env;
pub mod episode;
pub mod eval;
pub mod hil;
pub mod master;
pub mod peer;
pub mod record;
pub mod sim;
pub mod stoppable;

pub use env::{InProcessEnv, StepBatch, StepInfo, VecEnv};
pub use sim::{Sim, SimConfig, Tick};
