//! # auv-bridge: the co-simulation master
//!
//! The bridge hosts the nodes of a tick graph ([`auv_plugins::graph`]) and drives them in
//! lockstep. It offers one environment interface, [`env::VecEnv`]: `reset(seeds)` and
//! `step(actions)` over a batch of environments, with Gymnasium's terminated/truncated
//! semantics. Agents program against that trait; whether the plugins run in this process or as
//! peers on a bus is the bridge's business. The bridge names no plugin: the in-process
//! [`Sim`], the bus master and every peer walk the same graph.
//!
//! - [`sim`]: one environment, the graph's nodes in order, every message of a tick in [`sim::Tick`].
//! - [`env`](mod@env): the batched interface and [`env::InProcessEnv`], the in-process implementation.
//! - [`eval`]: running episodes with a [`eval::Policy`], outcome counts, Wilson intervals.
//! - [`episode`]: one recorded episode (paths and obstacle tracks) for `auv run` and plots.
//! - [`bus`]: the co-simulation bus over Zenoh, iceoryx2 or in-process queues; start with its
//!   user guide. [`master`] (lockstep [`master::BusEnv`]), [`peer`] (nodes as peers),
//!   [`cosim`] (start-up), [`hil`] (external sonar), [`record`] (MCAP), [`bench`](mod@bench), [`cli`],
//!   [`agent`] (the policy as its own peer).
//!
//! ## Writing a plugin
//!
//! A plugin is one small type implementing [`auv_plugins::plugin::Plugin`]: `reset` at tick 0
//! of an episode, `step` at every later tick, one instance per environment. Its
//! [`NodeSpec`](auv_plugins::plugin::NodeSpec) names it and declares its ports: the channels it
//! reads, in order, and the one it writes. Add the node to a graph and every host runs it:
//! in process, or as a peer on Zenoh or iceoryx2, with no change to the bridge.
//!
//! Below, a depth sensor that reports the vehicle's depth with a fixed bias, published on
//! `dvl/depth` as a [`auv_schemas::Pose`], runs as a Zenoh peer of its own beside the six
//! plugins of the world, and the master collects its output every tick:
//!
//! ```
//! use auv_bridge::bus::BusKind;
//! use auv_bridge::cosim::{Cosim, CosimOptions};
//! use auv_bridge::{SimConfig, VecEnv};
//! use auv_plugins::graph::from_world;
//! use auv_plugins::plugin::{Inputs, NodeSpec, Plugin, PluginError, Port};
//! use auv_plugins::scene::Scene;
//! use auv_schemas::{AnyMessage, Message, Pose, Stamp};
//! use std::sync::Arc;
//!
//! /// Reads the pose, publishes it with the depth (z) biased by `bias` metres.
//! #[derive(Clone)]
//! struct Depth {
//!     bias: f64,
//! }
//!
//! // `reset` (tick 0) defaults to a step: this plugin keeps no episode state.
//! impl Plugin for Depth {
//!     fn step(&mut self, stamp: Stamp, i: &Inputs, out: &mut Option<AnyMessage>) -> Result<(), PluginError> {
//!         let mut p = *i.get::<Pose>(0)?;
//!         p.position[2] += self.bias;
//!         *out = Some(p.with_stamp(stamp).into_any());
//!         Ok(())
//!     }
//! }
//!
//! let world = SimConfig::new(Scene::load("corridor").unwrap());
//! let node = NodeSpec::new("dvl", vec![Port::of::<Pose>()], Port::on::<Pose>("dvl/depth"), || {
//!     Box::new(Depth { bias: 0.5 })
//! });
//! let graph = Arc::new(from_world(&world).with(node).unwrap());
//!
//! // In process.
//! let mut sim = auv_bridge::Sim::from_graph(graph.clone(), 0).unwrap();
//! let t = sim.reset(0, 7);
//! let depth = t.on::<Pose>(&graph, "dvl/depth").unwrap().position[2];
//! assert_eq!(depth, t.pose().position[2] + 0.5);
//!
//! // As Zenoh peers on loopback, one per node (threads of this process).
//! let mut o = CosimOptions::new(BusKind::Zenoh, &format!("doc-{}", std::process::id()), 1);
//! o.graph = Some(graph.clone());
//! let mut cosim = Cosim::start(&world, o).unwrap();
//! cosim.env.reset(&[7]).unwrap();
//! cosim.env.step(&[2]).unwrap();
//! let tick = cosim.env.last_tick(0).unwrap();
//! let depth = tick.on::<Pose>(&graph, "dvl/depth").unwrap().position[2];
//! assert_eq!(depth, tick.pose().position[2] + 0.5);
//! let peers: Vec<String> = cosim.stop_threads().into_iter().map(|(g, _)| g.name()).collect();
//! assert!(peers.contains(&"dvl".to_string()), "{peers:?}");
//! ```
//!
//! A node of your own runs in peer processes too when the process calls
//! [`peer::run_group`] with the same graph; `auv plugin` hosts the world's nodes.

pub mod agent;
pub mod bench;
pub mod bench_wall;
pub mod bus;
pub mod cli;
pub mod clock;
pub mod cosim;
pub mod env;
pub mod episode;
pub mod eval;
pub mod hil;
pub mod master;
pub mod peer;
pub mod record;
pub mod router;
pub mod sim;
pub mod stoppable;
pub mod world;
pub mod world_args;

pub use env::{InProcessEnv, StepBatch, StepInfo, VecEnv};
pub use sim::{Sim, SimConfig, Tick};
