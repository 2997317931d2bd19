//! One environment: the nodes of a tick graph ([`auv_plugins::graph`]) stepped in order, in
//! this process.
//!
//! [`Tick`] holds every message of one tick, one per node, so that a recorder or a transport
//! can sit between any two plugins without a plugin changing. The bridge names no plugin: it
//! reads the messages the environment interface needs by their type.

use auv_plugins::graph::{self, Graph};
use auv_plugins::plugin::{Inputs, Plugin, PluginError};
pub use auv_plugins::world::{WorldConfig, WorldError};
use auv_schemas::{
    keys, Action, ActionMsg, AnyMessage, Control, ControlKind, CpmRatings, Message, ObservationMsg,
    ObstacleTruth, Outcome, Pose, RewardMsg, SonarFrame, Stamp,
};
use std::sync::Arc;

/// The world configuration, under the name the bridge's API and its callers use.
pub type SimConfig = WorldConfig;

/// The most inputs a node may declare (inputs are gathered on the stack).
pub const MAX_INPUTS: usize = 8;

/// Why a graph cannot serve as an environment, or a tick failed.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("node `{node}` declares {n} inputs; at most {MAX_INPUTS} are supported")]
    TooManyInputs { node: String, n: usize },
    #[error("the graph publishes no {0}, which the environment interface reads")]
    Missing(&'static str),
    #[error("node `{node}`: {source}")]
    Plugin { node: String, source: PluginError },
}

/// All messages of one tick, one per node of the graph in its order; `None` for a node that
/// published nothing (the reward at a reset).
#[derive(Debug, Clone, PartialEq)]
pub struct Tick {
    pub messages: Vec<Option<AnyMessage>>,
}

impl Tick {
    /// The first message of type `T`.
    pub fn get<T: Message>(&self) -> Option<&T> {
        self.messages.iter().flatten().find_map(T::from_any)
    }

    /// The message published on `channel` of `graph`.
    pub fn on<T: Message>(&self, graph: &Graph, channel: &str) -> Option<&T> {
        let i = graph
            .nodes()
            .iter()
            .position(|n| n.output.channel == channel)?;
        self.messages.get(i)?.as_ref().and_then(T::from_any)
    }

    pub fn pose(&self) -> &Pose {
        self.get()
            .expect("checked by `check_graph`: every tick has a pose")
    }

    pub fn obs(&self) -> &ObservationMsg {
        self.get()
            .expect("checked by `check_graph`: every tick has an observation")
    }

    /// `None` at a reset.
    pub fn reward(&self) -> Option<&RewardMsg> {
        self.get()
    }

    pub fn truth(&self) -> Option<&ObstacleTruth> {
        self.get()
    }

    pub fn frame(&self) -> Option<&SonarFrame> {
        self.get()
    }

    pub fn ratings(&self) -> Option<&CpmRatings> {
        self.get()
    }

    pub fn outcome(&self) -> Outcome {
        self.reward().map(|r| r.outcome).unwrap_or(Outcome::Running)
    }
}

/// The graph serves the environment interface: a pose, an observation and a reward.
pub fn check_graph(graph: &Graph) -> Result<(), SimError> {
    let has = |k| graph.nodes().iter().any(|n| n.output.kind == k);
    for kind in [Pose::KIND, ObservationMsg::KIND, RewardMsg::KIND] {
        if !has(kind) {
            return Err(SimError::Missing(kind.type_name()));
        }
    }
    for n in graph.nodes() {
        if n.inputs.len() > MAX_INPUTS {
            return Err(SimError::TooManyInputs {
                node: n.name.clone(),
                n: n.inputs.len(),
            });
        }
    }
    Ok(())
}

/// Where a node's input comes from.
#[derive(Debug, Clone, Copy)]
enum Source {
    Node(usize),
    Action,
    Control,
}

/// The plugins of one environment, stepped in lockstep.
#[derive(Clone)]
pub struct Sim {
    env: u32,
    episode: u64,
    tick: u32,
    graph: Arc<Graph>,
    wiring: Arc<Vec<Vec<Source>>>,
    plugins: Vec<Box<dyn Plugin>>,
    master: [AnyMessage; 2],
    pub(crate) last: Option<Tick>,
}

impl Sim {
    /// The environment of `config`'s graph ([`graph::from_world`]).
    pub fn new(config: &WorldConfig, env: u32) -> Self {
        Self::from_graph(Arc::new(graph::from_world(config)), env)
            .expect("the graph of a world serves the environment interface")
    }

    pub fn from_graph(graph: Arc<Graph>, env: u32) -> Result<Self, SimError> {
        check_graph(&graph)?;
        let nodes = graph.nodes();
        let wiring = nodes
            .iter()
            .map(|n| {
                n.inputs
                    .iter()
                    .map(|p| match p.channel.as_str() {
                        c if c == keys::ACTION => Source::Action,
                        c if c == keys::CONTROL => Source::Control,
                        c => Source::Node(
                            nodes
                                .iter()
                                .position(|m| m.output.channel == c)
                                .expect("a graph's inputs have producers"),
                        ),
                    })
                    .collect()
            })
            .collect();
        Ok(Self {
            env,
            episode: 0,
            tick: 0,
            plugins: nodes.iter().map(|n| n.instantiate()).collect(),
            wiring: Arc::new(wiring),
            graph,
            master: [
                ActionMsg {
                    stamp: Stamp::default(),
                    action: 0,
                }
                .into_any(),
                Control {
                    stamp: Stamp::default(),
                    kind: ControlKind::Reset,
                    seed: 0,
                }
                .into_any(),
            ],
            last: None,
        })
    }

    pub fn graph(&self) -> &Arc<Graph> {
        &self.graph
    }

    pub fn stamp(&self) -> Stamp {
        Stamp::new(self.env, self.episode, self.tick)
    }

    /// Starts episode `episode` from `seed`: the tick-0 messages. For the world's own graph,
    /// whose plugins do not fail; a graph with plugins of your own uses [`Sim::try_reset`].
    pub fn reset(&mut self, episode: u64, seed: u64) -> &Tick {
        self.try_reset(episode, seed)
            .unwrap_or_else(|e| panic!("a built-in plugin failed at a reset: {e}"))
    }

    /// One tick with `action` (see [`Sim::reset`]; [`Sim::try_step`] returns the error).
    pub fn step(&mut self, action: Action) -> &Tick {
        self.try_step(action)
            .unwrap_or_else(|e| panic!("a built-in plugin failed at a step: {e}"))
    }

    /// As [`Sim::reset`]; a plugin's error names its node and aborts the tick.
    pub fn try_reset(&mut self, episode: u64, seed: u64) -> Result<&Tick, SimError> {
        self.episode = episode;
        self.tick = 0;
        self.master[1] = Control {
            stamp: self.stamp(),
            kind: ControlKind::Reset,
            seed,
        }
        .into_any();
        self.run(Some(seed))
    }

    /// As [`Sim::step`]; a plugin's error names its node and aborts the tick.
    pub fn try_step(&mut self, action: Action) -> Result<&Tick, SimError> {
        self.tick += 1;
        let stamp = self.stamp();
        // Rewritten in place: no message is built or dropped per tick.
        if let AnyMessage::Action(a) = &mut self.master[0] {
            *a = ActionMsg {
                stamp,
                action: action.index(),
            };
        }
        if let AnyMessage::Control(c) = &mut self.master[1] {
            *c = Control {
                stamp,
                kind: ControlKind::Step,
                seed: 0,
            };
        }
        self.run(None)
    }

    /// Steps every node in graph order; `seed` for a reset.
    fn run(&mut self, seed: Option<u64>) -> Result<&Tick, SimError> {
        let stamp = self.stamp();
        let n = self.plugins.len();
        let mut tick = self.last.take().unwrap_or_else(|| Tick {
            messages: vec![None; n],
        });
        let nodes = self.graph.nodes();
        for i in 0..n {
            let (done, rest) = tick.messages.split_at_mut(i);
            let wiring = &self.wiring[i];
            let mut buf: [Option<&AnyMessage>; MAX_INPUTS] = [None; MAX_INPUTS];
            for (slot, src) in buf.iter_mut().zip(wiring) {
                *slot = match *src {
                    Source::Node(j) => done[j].as_ref(),
                    Source::Action if seed.is_some() => None,
                    Source::Action => Some(&self.master[0]),
                    Source::Control => Some(&self.master[1]),
                };
            }
            let inputs = Inputs::new(&nodes[i].inputs, &buf[..wiring.len()]);
            let plugin = &mut self.plugins[i];
            let out = &mut rest[0];
            let r = match seed {
                Some(seed) => plugin.reset(stamp, seed, &inputs, out),
                None => plugin.step(stamp, &inputs, out),
            };
            r.map_err(|source| SimError::Plugin {
                node: nodes[i].name.clone(),
                source,
            })?;
        }
        Ok(self.last.insert(tick))
    }

    pub fn last(&self) -> Option<&Tick> {
        self.last.as_ref()
    }
}

impl std::fmt::Debug for Sim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sim")
            .field("env", &self.env)
            .field("stamp", &self.stamp())
            .field("nodes", &self.graph.names())
            .finish()
    }
}
