//! Hardware in the loop: a node of the tick graph fed from outside (`--external NODE`, e.g.
//! `--sonar external`: the sonar emulator is replaced by frames of a driver, or `--vehicle
//! external`: the poses come from a real vehicle's navigation; the contract is
//! `docs/drivers.md`).
//!
//! The driver publishes the node's batches on the node's channel (`auv/<sim>/sonar/frame`,
//! `auv/<sim>/vehicle/pose`), each item stamped with the stamp of the tick it belongs to. The relay below stands in the
//! replaced node's place in the lockstep (it announces itself under that node's name): for each
//! tick it waits at most `staleness` for frames stamped with this tick's stamps and passes them
//! on to the node's readers on `<channel>/lockstep` ([`crate::bus::lockstep_channel`]).
//!
//! Fail safe: a tick without its frames is never served an empty or an older frame. The relay
//! reports the lapse to the master ([`SourceState`]), which applies the declared policy
//! ([`OnMissing`]): `abort` ends the episode with outcome `sensor_fault`; `hold` keeps the
//! vehicle on station until frames come back ([`crate::master`]). The driver announces itself
//! with the liveliness token `auv/<sim>/@alive/<node>-driver` ([`driver_name`]); the master
//! waits for it before the first tick, up to [`SourceOptions::timeout`].

use crate::bus::{lockstep_channel, AnyBatch, AnySubscriber, Backoff, Bus, BusError, Qos};
use crate::peer::PeerOptions;
use crate::stoppable::StoppableThread;
use auv_plugins::graph::{Graph, GraphError};
use auv_schemas::{AnyMessage, Control, ControlKind, MessageKind, Stamp};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// What happens to a tick whose external input is missing or stale.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum OnMissing {
    /// The episode ends with outcome `sensor_fault`; `auv run` exits non-zero.
    #[default]
    Abort,
    /// The vehicle keeps station (a `hold` control, no policy action) until input comes back;
    /// held ticks count toward the time limit and are counted.
    Hold,
}

impl OnMissing {
    pub fn as_str(self) -> &'static str {
        match self {
            OnMissing::Abort => "abort",
            OnMissing::Hold => "hold",
        }
    }
}

/// How the master treats an external source.
#[derive(Debug, Clone, Copy)]
pub struct SourceOptions {
    /// The longest wait for a tick's input once the tick's control is out.
    pub staleness: Duration,
    /// The longest wait for the driver's announcement before the first tick.
    pub timeout: Duration,
    pub on_missing: OnMissing,
}

impl Default for SourceOptions {
    fn default() -> Self {
        Self {
            staleness: Duration::from_secs(1),
            timeout: Duration::from_secs(10),
            on_missing: OnMissing::Abort,
        }
    }
}

/// The liveliness name a driver of node `node` announces: `<node>-driver`, i.e. the token
/// `auv/<sim>/@alive/<node>-driver` (an extra `/<anything>` segment is allowed).
pub fn driver_name(node: &str) -> String {
    format!("{node}-driver")
}

/// What the relay did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RelayReport {
    /// External batches received.
    pub frames_in: u64,
    /// Ticks served with frames stamped for that tick.
    pub fresh: u64,
    /// Ticks without their frames although older frames had come.
    pub stale: u64,
    /// Ticks without their frames and no frame received before.
    pub missing: u64,
    /// Ticks the vehicle held station for (policy `hold`).
    pub held: u64,
    pub policy: OnMissing,
    /// Bad input on the driver's key, dropped (written only when something was).
    #[serde(skip_serializing_if = "crate::bus::DropCounts::is_zero")]
    pub drops: crate::bus::DropCounts,
}

impl RelayReport {
    /// Ticks the source failed to serve.
    pub fn lapses(&self) -> u64 {
        self.stale + self.missing
    }
}

/// Why a tick got no external input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Lapse {
    /// Frames came, but none stamped for this tick within the staleness bound.
    Stale,
    /// No frame came at all.
    Missing,
}

impl std::fmt::Display for Lapse {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Lapse::Stale => "stale (no frame stamped for this tick)",
            Lapse::Missing => "missing (no frame received yet)",
        })
    }
}

/// The relay's report and its lapse of the current tick, shared with the master.
#[derive(Debug, Default)]
pub struct SourceState {
    inner: Mutex<Shared>,
}

/// The report, and the stamps of the tick the relay gave up on.
#[derive(Debug, Default)]
struct Shared(RelayReport, Option<(Vec<Stamp>, Lapse)>);

impl SourceState {
    fn lock(&self) -> std::sync::MutexGuard<'_, Shared> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The lapse of the tick with stamps `stamps`, if the relay gave up on it.
    pub fn lapse(&self, stamps: &[Stamp]) -> Option<Lapse> {
        match &self.lock().1 {
            Some((s, l)) if s == stamps => Some(*l),
            _ => None,
        }
    }

    /// Counts `n` held ticks (the master holds, the relay does not know).
    pub fn add_held(&self, n: u64) {
        self.lock().0.held += n;
    }

    pub fn report(&self) -> RelayReport {
        self.lock().0.clone()
    }
}

/// An external source as the master sees it.
#[derive(Debug, Clone)]
pub struct ExternalSource {
    /// The graph node it replaces.
    pub node: String,
    /// The key the driver publishes on.
    pub key: String,
    /// The driver's liveliness name ([`driver_name`]).
    pub driver: String,
    /// Nodes whose outputs the driver may read: on Zenoh each must acknowledge the driver's
    /// token (proof that it routes to the driver) before the first tick.
    pub upstream: Vec<String>,
    /// Where the master is reachable, for the error when the driver never comes.
    pub endpoints: String,
    pub opts: SourceOptions,
    pub state: Arc<SourceState>,
}

/// What a relay stands in for: a node of the graph whose data comes from outside.
#[derive(Debug, Clone)]
pub struct RelayedNode {
    pub name: String,
    /// The channel the driver publishes on (the node's own, e.g. `sonar/frame`); the relay
    /// passes it on to `<channel>/lockstep`.
    pub channel: String,
    pub kind: MessageKind,
    /// The node publishes nothing at a reset: the relay answers a reset with an empty batch.
    pub silent_at_reset: bool,
}

impl RelayedNode {
    /// Node `name` of `graph` (already rerouted or not).
    pub fn of(graph: &Graph, name: &str) -> Result<Self, GraphError> {
        let n = graph.node(name)?;
        Ok(Self {
            name: n.name.clone(),
            channel: crate::bus::source_channel(&n.output.channel).to_string(),
            kind: n.output.kind,
            silent_at_reset: n.silent_at_reset,
        })
    }
}

/// Runs the relay for `node` until `stop`. Announces `@alive/<node>` and `@ready/<node>`.
pub fn run_relay(
    bus: &Bus,
    node: &RelayedNode,
    opts: &PeerOptions,
    staleness: Duration,
    state: &SourceState,
    stop: &AtomicBool,
) -> Result<(), BusError> {
    let name = node.name.as_str();
    let mut control = bus.subscriber::<Control>()?;
    let mut external = bus.any_subscriber(&node.channel, node.kind, Qos::Newest)?;
    let mut out = bus.any_publisher(&lockstep_channel(&node.channel), node.kind, Qos::Reliable)?;
    let _alive = bus.alive_token(name)?;
    let _acks = bus.acknowledge(name)?;
    let names: Vec<&str> = opts.wait_for.iter().map(String::as_str).collect();
    bus.wait_for(&names, false, opts.ready_timeout)?;
    let _ready = bus.ready_token(name)?;
    // The newest message of each environment; a newer batch replaces an environment's.
    let mut latest: HashMap<u32, AnyMessage> = HashMap::new();
    let mut received = false;
    let mut idle = Backoff::default();
    let mut warned = false;
    // The stamps of the last tick and whether it was answered (the master may re-send it).
    let mut last: Option<(Vec<Stamp>, bool)> = None;
    while !stop.load(Ordering::Relaxed) {
        let epoch = bus.epoch();
        let mut ctl = None;
        while let Some(c) = control.try_recv()? {
            ctl = Some(c);
        }
        received |= drain(&mut external, &mut latest, state)?;
        let Some(c) = ctl else {
            bus.wait(epoch, Duration::from_millis(50), &mut idle);
            continue;
        };
        idle.reset();
        let want: Vec<Stamp> = c
            .items
            .iter()
            .filter(|i| i.kind != ControlKind::Close)
            .filter(|i| !(node.silent_at_reset && i.kind == ControlKind::Reset))
            .map(|i| i.stamp)
            .collect();
        if want.is_empty() {
            if c.items.iter().any(|i| i.kind != ControlKind::Close) {
                // A reset round of a node silent at resets: its empty batch.
                out.publish(AnyBatch::new(node.kind, Vec::new()))?;
            }
            continue;
        }
        let repeat = last.as_ref().filter(|(s, _)| *s == want).map(|(_, a)| *a);
        if repeat == Some(true) && c.items.iter().any(|i| i.kind == ControlKind::Hold) {
            // A hold superseding the step just answered (wall-clock fallback): the input
            // stands, and a repeat would reach every reader as a duplicate.
            continue;
        }
        if repeat == Some(true) {
            out.republish()?;
            continue;
        }
        let fresh = |latest: &HashMap<u32, AnyMessage>| {
            want.iter()
                .all(|s| latest.get(&s.env).is_some_and(|f| f.stamp() == *s))
        };
        let deadline = Instant::now() + staleness;
        while !fresh(&latest) && Instant::now() < deadline && !stop.load(Ordering::Relaxed) {
            let epoch = bus.epoch();
            received |= drain(&mut external, &mut latest, state)?;
            if !fresh(&latest) {
                bus.wait(
                    epoch,
                    deadline
                        .saturating_duration_since(Instant::now())
                        .min(Duration::from_millis(5)),
                    &mut idle,
                );
            }
        }
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let counted = repeat.is_none();
        if fresh(&latest) {
            let items = want.iter().map(|s| latest[&s.env].clone()).collect();
            out.publish(AnyBatch::new(node.kind, items))?;
            let mut st = state.lock();
            st.0.fresh += counted as u64;
            st.1 = None;
            last = Some((want, true));
            continue;
        }
        let lapse = if received {
            Lapse::Stale
        } else {
            Lapse::Missing
        };
        {
            let mut st = state.lock();
            if counted {
                match lapse {
                    Lapse::Stale => st.0.stale += 1,
                    Lapse::Missing => st.0.missing += 1,
                }
            }
            st.1 = Some((want.clone(), lapse));
        }
        if !warned {
            warned = true;
            tracing::warn!(
                node = name,
                tick = want[0].tick,
                ?staleness,
                "external source: {lapse} within the staleness bound (further lapses are only counted)"
            );
        }
        last = Some((want, false));
    }
    Ok(())
}

/// Takes every queued external batch into `latest`; true when one came. Data stamped for a
/// tick already given up on is never passed on later: `latest` only serves a tick whose
/// stamps it carries.
fn drain(
    external: &mut AnySubscriber,
    latest: &mut HashMap<u32, AnyMessage>,
    state: &SourceState,
) -> Result<bool, BusError> {
    let mut any = false;
    while let Some(b) = external.try_recv()? {
        state.lock().0.frames_in += 1;
        any = true;
        for f in b.items {
            latest.insert(f.stamp().env, f);
        }
    }
    let drops = external.drops();
    if !drops.is_zero() {
        state.lock().0.drops = drops;
    }
    Ok(any)
}

/// The relay on its own thread.
pub struct RelayThread {
    thread: StoppableThread<Result<(), BusError>>,
    pub state: Arc<SourceState>,
}

impl RelayThread {
    pub fn spawn(bus: Bus, node: RelayedNode, opts: PeerOptions, source: SourceOptions) -> Self {
        let state = Arc::new(SourceState::default());
        state.lock().0.policy = source.on_missing;
        let staleness = source.staleness;
        let s = state.clone();
        Self {
            thread: StoppableThread::spawn(format!("{}-relay", node.name), move |stop| {
                run_relay(&bus, &node, &opts, staleness, &s, stop)
            }),
            state,
        }
    }

    pub fn stop(self) -> Result<RelayReport, BusError> {
        let state = self.state.clone();
        self.thread.stop().unwrap_or_else(|| {
            Err(BusError::Receive {
                key: "relay".into(),
                detail: "thread panicked".into(),
            })
        })?;
        Ok(state.report())
    }
}
