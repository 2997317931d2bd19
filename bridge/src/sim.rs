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
    keys, Action, ActionMsg, AnyMessage, Control, ControlKind, CpmRatings, Message, MessageKind,
    ObservationMsg, ObstacleTruth, Outcome, Pose, RewardMsg, SonarFrame, Stamp,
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
#[derive(Clone)]
pub struct Tick {
    /// The master's action and control, then one slot per node: a node reads only slots
    /// before its own.
    slots: Vec<Option<AnyMessage>>,
    /// The slot of the first node publishing each kind, by [`MessageKind`] index.
    by_kind: Arc<[Option<usize>]>,
}

/// Slots before the first node's: the master's action and control.
const MASTER_SLOTS: usize = 2;

/// The tick slot of the first node of `graph` publishing each kind, by [`MessageKind`] index:
/// computed once per graph, shared by its ticks.
pub(crate) fn kind_slots(graph: &Graph) -> Arc<[Option<usize>]> {
    let mut by_kind = vec![None; MessageKind::ALL.len()];
    for (i, n) in graph.nodes().iter().enumerate() {
        by_kind[n.output.kind as usize].get_or_insert(MASTER_SLOTS + i);
    }
    by_kind.into()
}

/// Two ticks are equal when their nodes published the same messages.
impl PartialEq for Tick {
    fn eq(&self, other: &Self) -> bool {
        self.messages() == other.messages()
    }
}

impl std::fmt::Debug for Tick {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tick")
            .field("messages", &self.messages())
            .finish()
    }
}

impl Tick {
    /// A tick of `nodes` nodes with nothing published; `by_kind` is [`kind_slots`] of their
    /// graph.
    pub(crate) fn blank(nodes: usize, by_kind: Arc<[Option<usize>]>) -> Self {
        Self {
            slots: vec![None; MASTER_SLOTS + nodes],
            by_kind,
        }
    }

    /// Node `node`'s message of this tick.
    pub(crate) fn set(&mut self, node: usize, m: AnyMessage) {
        self.slots[MASTER_SLOTS + node] = Some(m);
    }

    /// Drops every message, so that the tick can hold the next one.
    pub(crate) fn clear(&mut self) {
        self.slots.iter_mut().for_each(|s| *s = None);
    }

    /// One message per node, in graph order.
    pub fn messages(&self) -> &[Option<AnyMessage>] {
        &self.slots[MASTER_SLOTS..]
    }

    /// The message of type `T` of the first node that publishes one.
    pub fn get<T: Message>(&self) -> Option<&T> {
        let i = self.by_kind[T::KIND as usize]?;
        self.slots[i].as_ref().and_then(T::from_any)
    }

    /// The message published on `channel` of `graph`.
    pub fn on<T: Message>(&self, graph: &Graph, channel: &str) -> Option<&T> {
        let i = graph
            .nodes()
            .iter()
            .position(|n| n.output.channel == channel)?;
        self.messages().get(i)?.as_ref().and_then(T::from_any)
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

/// The plugins of one environment, stepped in lockstep.
#[derive(Clone)]
pub struct Sim {
    env: u32,
    episode: u64,
    tick: u32,
    graph: Arc<Graph>,
    /// Every node's inputs as tick slots, node after node; `inputs[i]` is node i's range.
    wiring: Arc<[usize]>,
    inputs: Arc<[std::ops::Range<usize>]>,
    by_kind: Arc<[Option<usize>]>,
    plugins: Vec<Box<dyn Plugin>>,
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
        let (mut wiring, mut inputs) = (Vec::new(), Vec::new());
        for n in nodes {
            let start = wiring.len();
            wiring.extend(n.inputs.iter().map(|p| {
                match p.channel.as_str() {
                    c if c == keys::ACTION => 0,
                    c if c == keys::CONTROL => 1,
                    c => {
                        MASTER_SLOTS
                            + nodes
                                .iter()
                                .position(|m| m.output.channel == c)
                                .expect("a graph's inputs have producers")
                    }
                }
            }));
            inputs.push(start..wiring.len());
        }
        Ok(Self {
            env,
            episode: 0,
            tick: 0,
            plugins: nodes.iter().map(|n| n.instantiate()).collect(),
            wiring: wiring.into(),
            inputs: inputs.into(),
            by_kind: kind_slots(&graph),
            graph,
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
        let control = Control {
            stamp: self.stamp(),
            kind: ControlKind::Reset,
            seed,
        };
        let tick = self.tick_slots();
        // No action has been taken at a reset.
        tick.slots[0] = None;
        tick.slots[1] = Some(control.into_any());
        self.run(Some(seed))
    }

    /// As [`Sim::step`]; a plugin's error names its node and aborts the tick.
    pub fn try_step(&mut self, action: Action) -> Result<&Tick, SimError> {
        self.tick += 1;
        let stamp = self.stamp();
        let tick = self.tick_slots();
        let action = ActionMsg {
            stamp,
            action: action.index(),
        };
        let control = Control {
            stamp,
            kind: ControlKind::Step,
            seed: 0,
        };
        auv_plugins::plugin::put(&mut tick.slots[0], action);
        auv_plugins::plugin::put(&mut tick.slots[1], control);
        self.run(None)
    }

    /// The tick the nodes write into: last tick's, whose messages they overwrite in place.
    fn tick_slots(&mut self) -> &mut Tick {
        let (n, by_kind) = (self.plugins.len(), &self.by_kind);
        self.last
            .get_or_insert_with(|| Tick::blank(n, by_kind.clone()))
    }

    /// Steps every node in graph order; `seed` for a reset.
    fn run(&mut self, seed: Option<u64>) -> Result<&Tick, SimError> {
        let stamp = self.stamp();
        let nodes = self.graph.nodes();
        let Some(tick) = self.last.as_mut() else {
            unreachable!("try_reset and try_step give the tick its slots first")
        };
        for (i, plugin) in self.plugins.iter_mut().enumerate() {
            let (done, rest) = tick.slots.split_at_mut(MASTER_SLOTS + i);
            let wiring = &self.wiring[self.inputs[i].clone()];
            let inputs = Inputs::indexed(&nodes[i].inputs, wiring, done);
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
        Ok(tick)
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
