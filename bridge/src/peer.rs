//! Plugin peers: the nodes of a tick graph ([`auv_plugins::graph`]) hosted on the bus,
//! unchanged.
//!
//! A peer hosts one node, or a [`PeerGroup`] of them, for every environment of the batch.
//! Per tick each node waits for its input batches carrying the same stamps, steps once per
//! environment exactly as [`crate::sim::Sim`] does, and publishes one output batch. The peer
//! reads its ports from the graph and names no plugin.
//! - The sources (nodes that read `control`, [`auv_plugins::plugin::NodeSpec::reads_control`])
//!   take the tick from the master's `control` batch, which carries the reset seeds. The others
//!   take it from the stamps of their inputs; a stamp at tick 0 is a reset. So `control`
//!   reaches only the peers that need it, and those on the critical path get it sooner.
//! - Inputs with other stamps are held back (they may belong to the next tick) and dropped
//!   once a newer tick supersedes them. Bad payloads are dropped by the subscribers.
//! - Nodes of one group hand their batches to each other in memory and publish them for
//!   everyone else, the next hop's inputs first. The group declares one token per node, so
//!   the master and the other peers cannot tell a group from separate peers.
//! - On Zenoh a peer steps on the Zenoh thread that delivered the input completing the tick
//!   ([`run_group`]).
//!
//! The nodes run in parallel wherever the graph allows. In the graph of a world without a
//! tracker the critical path is 5 hops with one node per peer, 4 in the [`Layout::SimGroup`]
//! layout.

use crate::bus::{
    AnyBatch, AnyPublisher, AnySubscriber, Backoff, Bus, BusError, DropCounts, DropLog, Qos,
    Subscriber, Token,
};
use crate::sim::MAX_INPUTS;
use crate::stoppable::StoppableThread;
use auv_plugins::graph::Graph;
use auv_plugins::plugin::{Inputs, NodeSpec, Plugin, PluginError};
use auv_schemas::{keys, AnyMessage, Batch, Control, ControlKind, Stamp};
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Why a layout does not fit a graph.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LayoutError {
    #[error("empty plugin group in `{0}`")]
    EmptyGroup(String),
    #[error("plugin group `{0}` names a plugin twice")]
    Repeated(String),
    #[error("layout `{layout}`: no plugin `{name}` in this world (plugins: {known})")]
    Unknown {
        layout: String,
        name: String,
        known: String,
    },
    #[error("layout `{layout}` hosts no `{name}`")]
    Missing { layout: String, name: String },
    #[error("layout `{layout}` hosts `{name}` twice")]
    Twice { layout: String, name: String },
}

/// Nodes hosted together by one peer: one process (or thread) steps them in turn, so a message
/// between two of them never leaves the process, and the tick's critical path loses a hop for
/// each co-hosted link on it. Every member still publishes its own channel and declares its
/// own tokens, so the master and the other peers see no difference.
///
/// Written `vehicle+obstacles+sonar`; a layout of groups is written
/// `vehicle+obstacles+sonar,cpm,reward,observation` ([`Layout`]).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct PeerGroup(Vec<String>);

impl PeerGroup {
    /// One node alone.
    pub fn single(name: &str) -> Self {
        Self(vec![name.to_string()])
    }

    /// Members in `graph`'s order; unknown names are an error.
    pub fn of(names: &[&str], graph: &Graph, layout: &str) -> Result<Self, LayoutError> {
        let mut v = Vec::new();
        for n in names {
            let i = graph.index(n).ok_or_else(|| LayoutError::Unknown {
                layout: layout.to_string(),
                name: n.to_string(),
                known: graph.names().join(", "),
            })?;
            v.push((i, n.to_string()));
        }
        v.sort();
        v.dedup();
        if v.len() != names.len() {
            return Err(LayoutError::Repeated(names.join("+")));
        }
        if v.is_empty() {
            return Err(LayoutError::EmptyGroup(layout.to_string()));
        }
        Ok(Self(v.into_iter().map(|(_, n)| n).collect()))
    }

    pub fn members(&self) -> &[String] {
        &self.0
    }

    pub fn hosts(&self, name: &str) -> bool {
        self.0.iter().any(|m| m == name)
    }

    /// The group without `name`; `None` when nothing is left.
    pub fn without(&self, name: &str) -> Option<PeerGroup> {
        let v: Vec<String> = self.0.iter().filter(|m| *m != name).cloned().collect();
        (!v.is_empty()).then_some(Self(v))
    }

    pub fn name(&self) -> String {
        self.0.join("+")
    }
}

impl std::fmt::Display for PeerGroup {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

/// Which nodes share a peer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Layout {
    /// Each node its own peer.
    PerPlugin,
    /// The sources (the nodes that read `control`: what a real vehicle provides) in one peer,
    /// every other node alone.
    SimGroup,
    /// Groups written `a+b,c,...`: together they host every node of the graph once.
    Groups(String),
}

/// Named layouts, as written on the command line.
pub mod layouts {
    pub const PER_PLUGIN: &str = "per-plugin";
    pub const SIM_GROUP: &str = "sim-group";
}

impl std::str::FromStr for Layout {
    type Err = LayoutError;
    fn from_str(s: &str) -> Result<Self, LayoutError> {
        Ok(match s.trim() {
            layouts::PER_PLUGIN => Layout::PerPlugin,
            layouts::SIM_GROUP => Layout::SimGroup,
            spec => {
                for g in spec.split(',') {
                    if g.split('+').any(|m| m.trim().is_empty()) {
                        return Err(LayoutError::EmptyGroup(spec.to_string()));
                    }
                }
                Layout::Groups(spec.to_string())
            }
        })
    }
}

impl std::fmt::Display for Layout {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Layout::PerPlugin => f.write_str(layouts::PER_PLUGIN),
            Layout::SimGroup => f.write_str(layouts::SIM_GROUP),
            Layout::Groups(s) => f.write_str(s),
        }
    }
}

impl Layout {
    /// The peer groups of `graph` under this layout.
    pub fn groups(&self, graph: &Graph) -> Result<Vec<PeerGroup>, LayoutError> {
        let names = graph.names();
        let layout = self.to_string();
        let groups: Vec<PeerGroup> = match self {
            Layout::PerPlugin => names.iter().map(|n| PeerGroup::single(n)).collect(),
            Layout::SimGroup => {
                let sources = graph.sources();
                let mut v = vec![PeerGroup::of(&sources, graph, &layout)?];
                v.extend(
                    names
                        .iter()
                        .filter(|n| !sources.contains(n))
                        .map(|n| PeerGroup::single(n)),
                );
                v
            }
            Layout::Groups(spec) => spec
                .split(',')
                .map(|g| {
                    let members: Vec<&str> = g.split('+').map(str::trim).collect();
                    PeerGroup::of(&members, graph, &layout)
                })
                .collect::<Result<_, _>>()?,
        };
        for n in names {
            match groups.iter().filter(|g| g.hosts(n)).count() {
                1 => {}
                0 => {
                    return Err(LayoutError::Missing {
                        layout,
                        name: n.to_string(),
                    })
                }
                _ => {
                    return Err(LayoutError::Twice {
                        layout,
                        name: n.to_string(),
                    })
                }
            }
        }
        Ok(groups)
    }
}

/// The name under which the master announces itself.
pub const MASTER: &str = "master";

/// How long a peer goes without work before it checks that its master is still there (a
/// read of presence lists every node on the host on iceoryx2).
const MASTER_CHECK: Duration = Duration::from_millis(500);

/// Input batches of one channel waiting for their tick.
struct Inbox {
    /// `None` when a co-hosted node produces the channel: its batches are handed over in
    /// memory ([`Core::feed`]), and the bus's copy is not subscribed to.
    sub: Option<AnySubscriber>,
    channel: String,
    /// Drops of a co-hosted channel (a subscriber counts its own).
    log: DropLog,
    pending: VecDeque<AnyBatch>,
}

impl Inbox {
    /// Subscribed on `bus` unless `local` (a co-hosted node produces the channel).
    fn on(bus: &Bus, port: &auv_plugins::plugin::Port, local: bool) -> Result<Self, BusError> {
        Ok(Self {
            sub: if local {
                None
            } else {
                Some(bus.any_subscriber(
                    &port.channel,
                    port.kind,
                    Qos::for_channel(&port.channel),
                )?)
            },
            channel: port.channel.clone(),
            log: DropLog::default(),
            pending: VecDeque::new(),
        })
    }

    fn note_duplicate(&mut self) {
        match self.sub.as_mut() {
            Some(s) => s.note_duplicate(),
            None => self.log.duplicate(&self.channel),
        }
    }

    fn note_wrong_stamp(&mut self, detail: &str) {
        match self.sub.as_mut() {
            Some(s) => s.note_wrong_stamp(detail),
            None => self.log.wrong_stamp(&self.channel, detail),
        }
    }

    fn drops(&self) -> DropCounts {
        let mut d = self.log.counts;
        if let Some(s) = &self.sub {
            d.add(&s.drops());
        }
        d
    }

    fn poll(&mut self) -> Result<bool, BusError> {
        let mut got = false;
        while let Some(b) = match self.sub.as_mut() {
            Some(sub) => sub.try_recv()?,
            None => None,
        } {
            self.push(b);
            got = true;
        }
        Ok(got)
    }

    /// Queues a batch for its tick; a backlog beyond 16 batches loses its oldest.
    fn push(&mut self, b: AnyBatch) {
        self.pending.push_back(b);
        if self.pending.len() > 16 {
            self.pending.pop_front();
            self.note_wrong_stamp("too many batches ahead of their tick");
        }
    }

    fn holds(&self, s: &[Stamp]) -> bool {
        self.pending.iter().any(|b| b.has_stamps(s))
    }

    /// Removes and returns the batch whose stamps are `want`; older mismatching ones are dropped.
    fn take(&mut self, want: &[Stamp], done: &[Stamp]) -> Option<AnyBatch> {
        let pos = self.pending.iter().position(|b| b.has_stamps(want))?;
        for b in self.pending.drain(..pos).collect::<Vec<_>>() {
            if b.has_stamps(done) {
                self.note_duplicate();
            } else {
                self.note_wrong_stamp(&format!(
                    "{:?} while assembling {:?}",
                    b.items.first().map(AnyMessage::stamp),
                    want.first()
                ));
            }
        }
        self.pending.pop_front()
    }

    /// After a tick is done nothing of a later tick can be queued yet (lockstep): whatever is
    /// left is a duplicate or a stray.
    fn clear_after(&mut self, done: &[Stamp]) {
        for b in std::mem::take(&mut self.pending) {
            if b.has_stamps(done) {
                self.note_duplicate();
            } else {
                self.note_wrong_stamp("batch matches no tick");
            }
        }
    }
}

/// The control batches of a node that reads them, handed out by the host.
#[derive(Default)]
struct ControlInbox {
    log: DropLog,
    pending: VecDeque<Batch<Control>>,
}

/// What a peer saw while it ran.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct PeerReport {
    pub ticks: u64,
    pub drops: DropCounts,
    /// Control batches rejected (unknown environment, tick out of sequence, duplicate).
    pub bad_control: u64,
}

impl PeerReport {
    /// Folds in a co-hosted member's report (the members step the same ticks).
    fn add(&mut self, o: &PeerReport) {
        self.ticks = self.ticks.max(o.ticks);
        self.drops.add(&o.drops);
        self.bad_control += o.bad_control;
    }
}

/// Options of a peer.
#[derive(Debug, Clone)]
pub struct PeerOptions {
    /// Everyone this peer must see before it declares itself ready.
    pub wait_for: Vec<String>,
    pub ready_timeout: Duration,
    /// Exit when the master's `@alive` token goes (peer processes: no orphans).
    pub exit_without_master: bool,
    /// The world this peer was started with: once it sees the master, it checks it against
    /// the one the master serves and refuses to start on a difference ([`crate::world`]).
    pub world: Option<crate::sim::SimConfig>,
}

impl PeerOptions {
    /// Waits for every node of `graph` and the master.
    pub fn new(graph: &Graph) -> Self {
        let mut wait_for: Vec<String> = graph.names().iter().map(|n| n.to_string()).collect();
        wait_for.push(MASTER.into());
        Self {
            wait_for,
            ready_timeout: Duration::from_secs(30),
            exit_without_master: false,
            world: None,
        }
    }
}

/// Why a node rejected a tick.
#[derive(Debug, thiserror::Error)]
enum Rejected {
    #[error("{0}")]
    Control(String),
    #[error(transparent)]
    Plugin(#[from] PluginError),
}

/// The inputs, state and output of one node: everything but the waiting.
struct Core {
    node: NodeSpec,
    /// `None` for nodes driven by their inputs ([`NodeSpec::reads_control`]).
    control: Option<ControlInbox>,
    /// One per input port, in port order.
    inputs: Vec<Inbox>,
    out: AnyPublisher,
    built: Vec<AnyMessage>,
    /// Publication order within a pass ([`pass`]).
    rank: (usize, std::cmp::Reverse<usize>),
    states: HashMap<u32, (Box<dyn Plugin>, Stamp)>,
    report: PeerReport,
    current: Option<Batch<Control>>,
    done: Vec<Stamp>,
    /// The outputs of `done` were published (not rejected).
    answered: bool,
    /// The output of the tick just stepped, for the host to hand to co-hosted nodes and
    /// publish ([`pass`]).
    staged: Option<AnyBatch>,
    /// An input arrived since the last look (by bus or from a co-hosted node).
    fresh: bool,
}

impl Core {
    /// Node `index` of `graph`; inputs produced by a node in `co_hosted` come in memory.
    fn new(graph: &Graph, index: usize, bus: &Bus, co_hosted: &[String]) -> Result<Self, BusError> {
        let node = graph.nodes()[index].clone();
        let local = |channel: &str| {
            graph
                .producer(channel)
                .is_some_and(|p| co_hosted.contains(&p.name))
        };
        let inputs = node
            .inputs
            .iter()
            .map(|p| Inbox::on(bus, p, local(&p.channel)))
            .collect::<Result<Vec<_>, _>>()?;
        let out = bus.any_publisher(
            &node.output.channel,
            node.output.kind,
            Qos::for_channel(&node.output.channel),
        )?;
        // What the next hop outside this peer waits for goes first; on a tie, the later
        // node's output (the one its reader waited on longest).
        let first_reader = graph
            .nodes()
            .iter()
            .enumerate()
            .filter(|(_, n)| !co_hosted.contains(&n.name))
            .find(|(_, n)| n.inputs.iter().any(|p| p.channel == node.output.channel))
            .map_or(usize::MAX, |(i, _)| i);
        Ok(Self {
            control: node.reads_control.then(ControlInbox::default),
            inputs,
            out,
            built: Vec::new(),
            rank: (first_reader, std::cmp::Reverse(index)),
            node,
            states: HashMap::new(),
            report: PeerReport::default(),
            current: None,
            done: Vec::new(),
            answered: false,
            staged: None,
            fresh: false,
        })
    }

    /// Takes in whatever arrived and steps every tick whose inputs are complete. True when it
    /// stepped (or rejected) a tick.
    fn pump(&mut self) -> Result<bool, BusError> {
        let mut progressed = false;
        while self.pump_once()? {
            progressed = true;
        }
        Ok(progressed)
    }

    /// The stamps an input must carry at a tick of `all` stamps, `steps` of them steps.
    fn wanted<'a>(port_steps_only: bool, all: &'a [Stamp], steps: &'a [Stamp]) -> &'a [Stamp] {
        if port_steps_only {
            steps
        } else {
            all
        }
    }

    fn pump_once(&mut self) -> Result<bool, BusError> {
        for inbox in &mut self.inputs {
            self.fresh |= inbox.poll()?;
        }
        match self.control.as_mut() {
            Some(control) => {
                // The master sends tick t+1 only after all outputs of t: a newer control means
                // the older one was abandoned (peer loss), so only the newest counts.
                while let Some(c) = control.pending.pop_front() {
                    let s = crate::bus::stamps(&c);
                    if s == self.done
                        && self.answered
                        && c.items.iter().any(|i| i.kind == ControlKind::Hold)
                    {
                        // Wall-clock fallback: a hold superseding a step this node already
                        // answered; the step's output stands (only the vehicle holds otherwise,
                        // and it cannot have stepped without the action). No repeat: it would
                        // reach every reader as a duplicate.
                        tracing::debug!(
                            plugin = self.node.name,
                            "hold after the step: output stands"
                        );
                        continue;
                    }
                    if s == self.done {
                        // The master re-sends a control whose outputs it lacks (the first tick
                        // after readiness, see `crate::master`): answer with the same outputs.
                        control.log.duplicate(keys::CONTROL);
                        if self.answered {
                            self.out.republish()?;
                        }
                        continue;
                    }
                    if let Err(why) = check_control(&self.states, &c, false) {
                        control.log.wrong_stamp(keys::CONTROL, &why);
                        continue;
                    }
                    if self.current.is_some() {
                        tracing::debug!(
                            plugin = self.node.name,
                            "tick superseded before its inputs were complete"
                        );
                    }
                    self.current = Some(c);
                }
            }
            // Nothing new, nothing to derive: spinning peers do not re-scan their inboxes.
            None if std::mem::take(&mut self.fresh) => self.derive_control()?,
            None => {}
        }
        let Some(c) = self.current.as_ref() else {
            return Ok(false);
        };
        let all = crate::bus::stamps(c);
        let steps: Vec<Stamp> = c
            .items
            .iter()
            .filter(|i| i.kind == ControlKind::Step)
            .map(|i| i.stamp)
            .collect();
        let ready = self
            .node
            .inputs
            .iter()
            .zip(&self.inputs)
            .all(|(p, ib)| ib.holds(Self::wanted(p.steps_only, &all, &steps)));
        if !ready {
            return Ok(false);
        }
        let c = self.current.take().expect("checked above");
        let done = &self.done;
        let batches: Vec<Option<AnyBatch>> = self
            .node
            .inputs
            .iter()
            .zip(&mut self.inputs)
            .map(|(p, ib)| ib.take(Self::wanted(p.steps_only, &all, &steps), done))
            .collect();
        match step_node(&self.node, &mut self.states, &c, &batches, &mut self.built) {
            Ok(()) => {
                self.staged = Some(AnyBatch::new(
                    self.node.output.kind,
                    std::mem::take(&mut self.built),
                ));
                self.report.ticks += 1;
                self.answered = true;
            }
            Err(why) => {
                self.report.bad_control += 1;
                if self.report.bad_control == 1 {
                    tracing::warn!(
                        plugin = self.node.name,
                        "rejected a control batch: {why} (further rejections are only counted)"
                    );
                }
                self.built.clear();
                self.answered = false;
            }
        }
        self.done = all;
        for (p, ib) in self.node.inputs.iter().zip(&mut self.inputs) {
            ib.clear_after(Self::wanted(p.steps_only, &self.done, &steps));
        }
        Ok(true)
    }

    /// A control batch from the host's subscription, if this node reads control.
    fn feed_control(&mut self, b: &Batch<Control>) {
        if let Some(i) = self.control.as_mut() {
            i.pending.push_back(b.clone());
            self.fresh = true;
        }
    }

    /// Hands a co-hosted node's output on `channel` to the inboxes waiting for it in memory.
    fn feed(&mut self, channel: &str, b: &AnyBatch) {
        for i in self
            .inputs
            .iter_mut()
            .filter(|i| i.sub.is_none() && i.channel == channel)
        {
            i.push(b.clone());
            self.fresh = true;
        }
    }

    /// The tick of a node driven by its inputs: the newest batch of its driving input whose
    /// stamps every other input has too. Repeats of the last tick are answered again (the
    /// master re-sends the first round after readiness, and the sources repeat their outputs);
    /// batches out of sequence are dropped.
    fn derive_control(&mut self) -> Result<(), BusError> {
        let Some(d) = self.node.driving_input() else {
            return Ok(());
        };
        let mut i = 0;
        while i < self.inputs[d].pending.len() {
            let s = self.inputs[d].pending[i].stamps();
            if s == self.done {
                self.inputs[d].pending.remove(i);
                self.inputs[d].note_duplicate();
                if self.answered {
                    self.out.republish()?;
                }
                continue;
            }
            if let Err(why) = check_control(&self.states, &control_of(&s), true) {
                self.inputs[d].pending.remove(i);
                self.inputs[d].note_wrong_stamp(&why);
                continue;
            }
            i += 1;
        }
        self.current = None;
        for b in self.inputs[d].pending.iter().rev() {
            let s = b.stamps();
            let complete = self
                .node
                .inputs
                .iter()
                .zip(&self.inputs)
                .enumerate()
                .all(|(j, (p, ib))| j == d || p.steps_only || ib.holds(&s));
            if complete {
                self.current = Some(control_of(&s));
                break;
            }
        }
        Ok(())
    }

    fn finish(self) -> PeerReport {
        let mut report = self.report;
        let mut drops = DropCounts::default();
        if let Some(c) = &self.control {
            drops.add(&c.log.counts);
        }
        for i in &self.inputs {
            drops.add(&i.drops());
        }
        report.drops = drops;
        report
    }
}

/// The [`Core`]s of one peer, shared with the transport's threads when the peer steps inline.
#[derive(Default)]
struct Shared {
    cores: Vec<Core>,
    /// The one `control` subscription of the peer, whose batches go to every member that reads
    /// control: one delivery and one decoding however many plugins the peer hosts.
    control: Option<Subscriber<Control>>,
    /// The first error of an inline step; the peer's own thread returns it.
    error: Option<BusError>,
}

/// Whoever holds `shared` pumps; an arrival while it is held only sets `dirty`, and the holder
/// pumps again before it lets go. So no transport thread waits for the lock.
#[derive(Default)]
struct Host {
    shared: Mutex<Shared>,
    dirty: AtomicBool,
}

impl Host {
    fn lock(&self) -> std::sync::MutexGuard<'_, Shared> {
        self.shared.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Steps every core whose inputs are complete, until none can; true when one did. Returns
    /// false at once when another thread is pumping (it will see what arrived).
    fn kick(&self) -> bool {
        self.dirty.store(true, Ordering::SeqCst);
        let mut progressed = false;
        loop {
            let mut g = match self.shared.try_lock() {
                Ok(g) => g,
                Err(std::sync::TryLockError::Poisoned(p)) => p.into_inner(),
                Err(std::sync::TryLockError::WouldBlock) => return progressed,
            };
            while self.dirty.swap(false, Ordering::SeqCst) {
                if g.error.is_some() {
                    return progressed;
                }
                let Shared { cores, control, .. } = &mut *g;
                match pass(cores, control) {
                    Ok(p) => {
                        if p && cores.len() > 1 {
                            // One member's output may complete another's inputs: pass again.
                            self.dirty.store(true, Ordering::SeqCst);
                        }
                        progressed |= p;
                    }
                    Err(e) => {
                        g.error = Some(e);
                        return progressed;
                    }
                }
            }
            drop(g);
            if !self.dirty.load(Ordering::SeqCst) {
                return progressed;
            }
        }
    }
}

/// One pass over a peer's nodes: hands out the arrived control batches, steps every node
/// whose inputs are complete, gives each output to the other members and publishes it.
/// True when a node stepped.
fn pass(cores: &mut [Core], control: &mut Option<Subscriber<Control>>) -> Result<bool, BusError> {
    if let Some(sub) = control.as_mut() {
        while let Some(b) = sub.try_recv()? {
            cores.iter_mut().for_each(|c| c.feed_control(&b));
        }
    }
    let mut stepped = false;
    let mut out: Vec<(usize, AnyBatch)> = Vec::new();
    for i in 0..cores.len() {
        stepped |= cores[i].pump()?;
        if let Some(p) = cores[i].staged.take() {
            let channel = cores[i].node.output.channel.clone();
            for (j, c) in cores.iter_mut().enumerate() {
                if j != i {
                    c.feed(&channel, &p);
                }
            }
            out.push((i, p));
        }
    }
    // The next hop's inputs first (see `Core::rank`).
    out.sort_by_key(|(i, _)| cores[*i].rank);
    for (i, p) in out {
        cores[i].out.publish(p)?;
    }
    Ok(stepped)
}

/// Runs the nodes of `group` (nodes of `graph`) on `bus` until `stop` is set. Declares `@alive/<name>` for each
/// once subscribed, `@ready/<name>` once everyone in `opts.wait_for` is alive.
///
/// On transports that notify from their I/O threads (Zenoh, and the in-process bus, whose
/// "I/O thread" is the publisher's), the plugins step and publish
/// right on the thread that delivered the last input ([`Bus::with_hook`]): one thread
/// hand-over less per hop of the tick. The peer's own thread then only watches for the master
/// and `stop`.
pub fn run_group(
    group: &PeerGroup,
    bus: &Bus,
    graph: &Graph,
    opts: &PeerOptions,
    stop: &AtomicBool,
) -> Result<PeerReport, BusError> {
    crate::sim::check_graph(graph).map_err(|e| BusError::Graph(e.to_string()))?;
    let host: Arc<Host> = Arc::default();
    let weak = Arc::downgrade(&host);
    let inline = bus.with_hook(move || {
        if let Some(host) = weak.upgrade() {
            host.kick();
        }
    });
    let data_bus = inline.as_ref().unwrap_or(bus);
    let cores = group
        .members()
        .iter()
        .map(|name| {
            let i = graph.index(name).ok_or_else(|| {
                BusError::Graph(format!(
                    "no node `{name}` (nodes: {})",
                    graph.names().join(", ")
                ))
            })?;
            Core::new(graph, i, data_bus, group.members())
        })
        .collect::<Result<Vec<_>, _>>()?;
    let control = cores
        .iter()
        .any(|c| c.node.reads_control)
        .then(|| data_bus.subscriber::<Control>())
        .transpose()?;
    {
        let mut g = host.lock();
        g.cores = cores;
        g.control = control;
    }
    let name = group.name();

    let mut master_watch = opts
        .exit_without_master
        .then(|| bus.presence(false))
        .transpose()?;
    let mut tokens: Vec<Token> = Vec::new();
    let mut acks = Vec::new();
    for k in group.members() {
        tokens.push(bus.alive_token(k)?);
        acks.push(bus.acknowledge(k)?);
    }
    let names: Vec<&str> = opts.wait_for.iter().map(String::as_str).collect();
    bus.wait_for(&names, false, opts.ready_timeout)?;
    if let Some(world) = &opts.world {
        crate::world::verify(
            bus,
            world,
            &format!("plugin peer {name}"),
            opts.ready_timeout,
        )?;
    }
    for k in group.members() {
        tokens.push(bus.ready_token(k)?);
    }
    tracing::info!(
        plugins = name,
        bus = bus.kind().name(),
        sim = bus.sim(),
        inline = inline.is_some(),
        "peer ready"
    );

    let mut idle = Backoff::default();
    let mut next_master_check = std::time::Instant::now();
    let mut seen_master = false;
    let result = loop {
        if stop.load(Ordering::Relaxed) {
            break Ok(());
        }
        let epoch = data_bus.epoch();
        if let Some(w) = master_watch.as_mut() {
            if std::time::Instant::now() >= next_master_check {
                next_master_check = std::time::Instant::now() + MASTER_CHECK;
                let here = match w.names() {
                    Ok(n) => n.contains(MASTER),
                    Err(e) => break Err(e),
                };
                seen_master |= here;
                if seen_master && !here {
                    tracing::info!(plugins = name, "master gone, exiting");
                    break Ok(());
                }
            }
        }
        let progressed = host.kick();
        if let Some(e) = host.lock().error.take() {
            break Err(e);
        }
        if progressed {
            // While work flows, look for a master already seen only after a quiet spell.
            if seen_master {
                next_master_check = std::time::Instant::now() + MASTER_CHECK;
            }
            idle.reset();
            continue;
        }
        // Inline: arrivals run the hook, not this thread; the wait only bounds the checks.
        data_bus.wait(epoch, Duration::from_millis(50), &mut idle);
    };
    // Dropped here, on this thread, not on a transport thread running the hook.
    let (cores, control) = {
        let mut g = host.lock();
        (std::mem::take(&mut g.cores), g.control.take())
    };
    drop(acks);
    drop(tokens);
    result?;
    let mut report = PeerReport::default();
    if let Some(c) = control {
        report.drops.add(&c.drops());
    }
    for c in cores {
        report.add(&c.finish());
    }
    Ok(report)
}

/// The control an input-driven plugin infers from its inputs' stamps: a reset at tick 0.
fn control_of(stamps: &[Stamp]) -> Batch<Control> {
    Batch::new(
        stamps
            .iter()
            .map(|&stamp| Control {
                stamp,
                kind: if stamp.tick == 0 {
                    ControlKind::Reset
                } else {
                    ControlKind::Step
                },
                seed: 0,
            })
            .collect(),
    )
}

/// A control batch fits the plugin's state: steps follow the last tick of the same episode,
/// resets start a later episode at tick 0. Checked on arrival, so a stray control never
/// displaces the master's.
/// `gaps`: a node driven by its inputs may skip ticks (those a held external source left
/// without input, see [`crate::hil`]); one reading control sees every tick.
fn check_control(
    states: &HashMap<u32, (Box<dyn Plugin>, Stamp)>,
    c: &Batch<Control>,
    gaps: bool,
) -> Result<(), String> {
    for item in &c.items {
        let s = item.stamp;
        let last = states.get(&s.env).map(|(_, l)| *l);
        match (item.kind, last) {
            (ControlKind::Reset, _) if s.tick != 0 => {
                return Err(format!("reset of env {} at tick {}", s.env, s.tick))
            }
            (ControlKind::Reset, Some(l)) if s.episode <= l.episode => {
                return Err(format!(
                    "reset of env {} to episode {} after {}",
                    s.env, s.episode, l.episode
                ))
            }
            (ControlKind::Reset, _) => {}
            (ControlKind::Step | ControlKind::Hold, Some(l))
                if l.episode == s.episode
                    && (l.tick + 1 == s.tick || (gaps && l.tick < s.tick)) => {}
            (ControlKind::Step | ControlKind::Hold, Some(l)) => {
                return Err(format!("env {} step to {:?} after {:?}", s.env, s, l))
            }
            (ControlKind::Step | ControlKind::Hold, None) => {
                return Err(format!("env {} stepped before its reset", s.env))
            }
            (ControlKind::Close, _) => {}
        }
    }
    Ok(())
}

/// Steps the node for every item of control batch `c`, mirroring [`crate::sim::Sim`];
/// `batches` holds one batch per input port.
fn step_node(
    node: &NodeSpec,
    states: &mut HashMap<u32, (Box<dyn Plugin>, Stamp)>,
    c: &Batch<Control>,
    batches: &[Option<AnyBatch>],
    out: &mut Vec<AnyMessage>,
) -> Result<(), Rejected> {
    check_control(states, c, !node.reads_control).map_err(Rejected::Control)?;
    // Inputs present on steps only hold the stepped environments, in order.
    let mut cursor = [0usize; MAX_INPUTS];
    for (k, item) in c.items.iter().enumerate() {
        let s = item.stamp;
        if item.kind == ControlKind::Close {
            states.remove(&s.env);
            continue;
        }
        let reset = item.kind == ControlKind::Reset;
        // Neither a reset nor a held tick has an action.
        let no_step = reset || item.kind == ControlKind::Hold;
        let entry = states
            .entry(s.env)
            .or_insert_with(|| (node.instantiate(), s));
        entry.1 = s;
        let mut buf: [Option<&AnyMessage>; MAX_INPUTS] = [None; MAX_INPUTS];
        for (j, (p, b)) in node.inputs.iter().zip(batches).enumerate() {
            buf[j] = match b {
                None => None,
                Some(_) if p.steps_only && no_step => None,
                Some(b) if p.steps_only => {
                    cursor[j] += 1;
                    b.items.get(cursor[j] - 1)
                }
                Some(b) => b.items.get(k),
            };
        }
        let inputs = Inputs::new(&node.inputs, &buf[..node.inputs.len()]);
        let mut slot = None;
        match item.kind {
            ControlKind::Reset => entry.0.reset(s, item.seed, &inputs, &mut slot)?,
            ControlKind::Hold => entry.0.hold(s, &inputs, &mut slot)?,
            _ => entry.0.step(s, &inputs, &mut slot)?,
        }
        out.extend(slot);
    }
    Ok(())
}

/// A peer running on its own thread (tests, `auv run` without spawned processes).
pub struct PeerThread {
    pub group: PeerGroup,
    thread: StoppableThread<Result<PeerReport, BusError>>,
}

impl PeerThread {
    pub fn spawn(group: PeerGroup, bus: Bus, graph: Arc<Graph>, opts: PeerOptions) -> Self {
        let g = group.clone();
        let thread = StoppableThread::spawn(format!("peer-{}", group.name()), move |stop| {
            run_group(&g, &bus, &graph, &opts, stop)
        });
        Self { group, thread }
    }

    /// Stops the peer and returns what it saw.
    pub fn stop(self) -> Result<PeerReport, BusError> {
        self.thread.stop().unwrap_or_else(|| {
            Err(BusError::Receive {
                key: "peer".into(),
                detail: "peer thread panicked".into(),
            })
        })
    }
}
