//! The plugin contract: what every plugin of the tick graph implements, and nothing about
//! transports.
//!
//! A plugin declares its ports (the channels it reads, in order, and the one it writes) in a
//! [`NodeSpec`], and implements [`Plugin`]: `reset` at tick 0 of an episode, `step` at every
//! later tick. One instance serves one environment; a host keeps one instance per environment
//! and steps them over the batch (in process, `auv_bridge::Sim`; on a bus, the bridge's peers).
//! Inputs arrive as [`AnyMessage`]s in the order of the declared ports and are read back typed
//! with [`Inputs::get`]; the output goes into a slot the host owns (`process(input, output)`).
//!
//! ```
//! use auv_plugins::plugin::{Inputs, NodeSpec, Plugin, PluginError, Port};
//! use auv_schemas::{AnyMessage, Message, Pose, Stamp};
//!
//! /// Echoes the pose it reads (a stand-in for a navigation filter).
//! #[derive(Clone)]
//! struct Echo;
//!
//! impl Plugin for Echo {
//!     fn step(&mut self, stamp: Stamp, i: &Inputs, out: &mut Option<AnyMessage>) -> Result<(), PluginError> {
//!         *out = Some(i.get::<Pose>(0)?.clone().with_stamp(stamp).into_any());
//!         Ok(())
//!     }
//! }
//!
//! let spec = NodeSpec::new("echo", vec![Port::of::<Pose>()], Port::on::<Pose>("echo/pose"), || Box::new(Echo));
//! assert_eq!(spec.inputs[0].channel, "vehicle/pose");
//! assert!(!spec.reads_control, "driven by its input's stamps");
//! ```

use auv_schemas::{AnyMessage, Message, MessageKind, Stamp};
use std::sync::Arc;

/// Stores `msg` in `out`: in place when `out` already holds a `T` (every tick but the first).
pub fn put<T: Message>(out: &mut Option<AnyMessage>, msg: T) {
    match out.as_mut().and_then(T::from_any_mut) {
        Some(m) => *m = msg,
        None => *out = Some(msg.into_any()),
    }
}

/// The message of type `T` in `out`, to overwrite in place: the one the node wrote on the
/// previous tick, whose buffers keep their capacity, or else a new default one. A plugin fills
/// every field, so nothing of the previous tick survives.
pub fn refill<T: Message + Default>(out: &mut Option<AnyMessage>) -> &mut T {
    if out.as_ref().map(AnyMessage::kind) != Some(T::KIND) {
        *out = Some(T::default().into_any());
    }
    match out.as_mut().and_then(T::from_any_mut) {
        Some(m) => m,
        None => unreachable!("`out` was just given a message of kind T"),
    }
}

/// A channel a plugin reads or writes, with the message type it carries.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Port {
    pub channel: String,
    pub kind: MessageKind,
    /// Present on steps only, not at a reset (the agent's action).
    pub steps_only: bool,
}

impl Port {
    /// `T` on its default channel (`T::CHANNEL`).
    pub fn of<T: Message>() -> Self {
        Self::on::<T>(T::CHANNEL)
    }

    /// `T` on `channel`.
    pub fn on<T: Message>(channel: &str) -> Self {
        Self {
            channel: channel.to_string(),
            kind: T::KIND,
            steps_only: false,
        }
    }

    /// Present on steps only.
    pub fn steps_only(self) -> Self {
        Self {
            steps_only: true,
            ..self
        }
    }
}

/// Why a plugin could not step.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PluginError {
    #[error("input {index} (`{channel}`) is missing")]
    MissingInput { index: usize, channel: String },
    #[error("input {index} (`{channel}`) holds a {found:?} message, not a {expected}")]
    WrongType {
        index: usize,
        channel: String,
        found: MessageKind,
        expected: &'static str,
    },
    #[error("action {0} is not one of 0..=5")]
    BadAction(u8),
}

/// One environment's inputs at one tick, in the order of the plugin's input ports. A
/// `steps_only` input is `None` at a reset.
pub struct Inputs<'a> {
    msgs: Msgs<'a>,
    ports: &'a [Port],
}

enum Msgs<'a> {
    /// One message (or none) per port.
    Gathered(&'a [Option<&'a AnyMessage>]),
    /// Port `i` reads `slots[wiring[i]]`: a host that keeps every message of a tick in one
    /// array wires its nodes once and gathers nothing per tick.
    Indexed {
        wiring: &'a [usize],
        slots: &'a [Option<AnyMessage>],
    },
}

impl<'a> Inputs<'a> {
    /// Message `i` (or none) for port `i`.
    pub fn new(ports: &'a [Port], msgs: &'a [Option<&'a AnyMessage>]) -> Self {
        Self {
            msgs: Msgs::Gathered(msgs),
            ports,
        }
    }

    /// Port `i` reads `slots[wiring[i]]`.
    pub fn indexed(
        ports: &'a [Port],
        wiring: &'a [usize],
        slots: &'a [Option<AnyMessage>],
    ) -> Self {
        Self {
            msgs: Msgs::Indexed { wiring, slots },
            ports,
        }
    }

    #[inline]
    fn slot(&self, index: usize) -> Option<&'a AnyMessage> {
        match self.msgs {
            Msgs::Gathered(m) => m.get(index).copied().flatten(),
            Msgs::Indexed { wiring, slots } => {
                slots.get(*wiring.get(index)?).and_then(Option::as_ref)
            }
        }
    }

    #[cold]
    fn missing(&self, index: usize) -> PluginError {
        PluginError::MissingInput {
            index,
            channel: self.channel(index),
        }
    }

    #[cold]
    fn wrong_type<T>(&self, index: usize, found: &AnyMessage) -> PluginError {
        PluginError::WrongType {
            index,
            channel: self.channel(index),
            found: found.kind(),
            expected: std::any::type_name::<T>(),
        }
    }

    fn channel(&self, index: usize) -> String {
        self.ports
            .get(index)
            .map(|p| p.channel.clone())
            .unwrap_or_default()
    }

    /// Input `index` as it arrived, for a plugin that reads one of several types there.
    #[inline]
    pub fn any(&self, index: usize) -> Result<&'a AnyMessage, PluginError> {
        self.slot(index).ok_or_else(|| self.missing(index))
    }

    /// Input `index`, typed.
    #[inline]
    pub fn get<T: Message>(&self, index: usize) -> Result<&'a T, PluginError> {
        let m = self.any(index)?;
        T::from_any(m).ok_or_else(|| self.wrong_type::<T>(index, m))
    }
}

/// One plugin instance, serving one environment.
pub trait Plugin: PluginClone + Send {
    /// Starts an episode at tick 0 (`stamp.tick == 0`) from its seed and writes its output to
    /// `out`; `None` when the plugin has nothing to publish at a reset (the reward of no
    /// move). By default a plugin without episode state steps.
    fn reset(
        &mut self,
        stamp: Stamp,
        _seed: u64,
        inputs: &Inputs,
        out: &mut Option<AnyMessage>,
    ) -> Result<(), PluginError> {
        self.step(stamp, inputs, out)
    }

    /// Advances to `stamp.tick` and writes its output to `out`. The host owns the slot, so
    /// the message is written once, where its readers find it.
    fn step(
        &mut self,
        stamp: Stamp,
        inputs: &Inputs,
        out: &mut Option<AnyMessage>,
    ) -> Result<(), PluginError>;

    /// Advances to `stamp.tick` while the vehicle keeps station (a `hold` control: no action,
    /// see `auv_schemas::ControlKind::Hold`). Time passes for everything else, so by default
    /// this steps; the vehicle stays where it is.
    fn hold(
        &mut self,
        stamp: Stamp,
        inputs: &Inputs,
        out: &mut Option<AnyMessage>,
    ) -> Result<(), PluginError> {
        self.step(stamp, inputs, out)
    }
}

/// A copy with the same state (environments are cloned by planners that look ahead); every
/// `Clone` plugin has it.
pub trait PluginClone {
    fn box_clone(&self) -> Box<dyn Plugin>;
}

impl<P: Plugin + Clone + 'static> PluginClone for P {
    fn box_clone(&self) -> Box<dyn Plugin> {
        Box::new(self.clone())
    }
}

impl Clone for Box<dyn Plugin> {
    fn clone(&self) -> Self {
        self.box_clone()
    }
}

type Factory = Arc<dyn Fn() -> Box<dyn Plugin> + Send + Sync>;

/// A node of the tick graph: a plugin's name, ports and constructor.
#[derive(Clone)]
pub struct NodeSpec {
    pub name: String,
    pub inputs: Vec<Port>,
    pub output: Port,
    /// Reads the master's `control`: the node needs the episode seed at a reset, or no input
    /// of it is present at every tick to give it the tick (a source). Every other node steps
    /// on the stamps of its inputs.
    pub reads_control: bool,
    /// Publishes nothing at a reset ([`Plugin::reset`] returns `None`): its batch of a reset
    /// round is empty.
    pub silent_at_reset: bool,
    make: Factory,
}

impl NodeSpec {
    /// A node that reads control only when it is a source (see [`NodeSpec::seeded`]).
    pub fn new(
        name: &str,
        inputs: Vec<Port>,
        output: Port,
        make: impl Fn() -> Box<dyn Plugin> + Send + Sync + 'static,
    ) -> Self {
        let reads_control = !inputs.iter().any(|p| !p.steps_only);
        Self {
            name: name.to_string(),
            inputs,
            output,
            reads_control,
            silent_at_reset: false,
            make: Arc::new(make),
        }
    }

    /// Publishes nothing at a reset.
    pub fn silent_at_reset(self) -> Self {
        Self {
            silent_at_reset: true,
            ..self
        }
    }

    /// Reads `control` for the episode seed of its resets.
    pub fn seeded(self) -> Self {
        Self {
            reads_control: true,
            ..self
        }
    }

    /// A fresh instance for one environment.
    pub fn instantiate(&self) -> Box<dyn Plugin> {
        (self.make)()
    }

    /// The input that gives an input-driven node its tick: the first present at every tick.
    pub fn driving_input(&self) -> Option<usize> {
        self.inputs.iter().position(|p| !p.steps_only)
    }
}

impl std::fmt::Debug for NodeSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NodeSpec")
            .field("name", &self.name)
            .field("inputs", &self.inputs)
            .field("output", &self.output)
            .field("reads_control", &self.reads_control)
            .field("silent_at_reset", &self.silent_at_reset)
            .finish()
    }
}

impl PartialEq for NodeSpec {
    /// Equal ports and names; the constructors are not compared.
    fn eq(&self, o: &Self) -> bool {
        self.name == o.name
            && self.inputs == o.inputs
            && self.output == o.output
            && self.reads_control == o.reads_control
            && self.silent_at_reset == o.silent_at_reset
    }
}
