//! The lockstep co-simulation master and [`BusEnv`], the [`VecEnv`] whose plugins are bus peers.
//!
//! Per tick the master publishes the agent's `action` batch and a `control` batch (one item per
//! environment being reset or stepped), then collects exactly one batch per node of the tick
//! graph with the same stamps (a node silent at resets answers a reset with an empty batch). A missing output fails the tick after `tick_timeout` with an error naming
//! the peer and key; a peer whose `@alive` token disappears aborts the tick at once
//! ([`MasterError::PeerLost`]) and every running episode with it.

use crate::bus::{
    AnyBatch, AnySubscriber, Backoff, Bus, BusError, DropCounts, DropLog, PresenceWatch, Publisher,
    Qos, Token,
};
use crate::env::{EnvError, StepBatch, VecEnv};
pub use crate::episode::{record_episode_on, LastTick};
use crate::eval::{EpisodeResult, Policy};
use crate::peer::MASTER;
use crate::sim::{SimConfig, Tick};
use auv_plugins::graph::Graph;
use auv_plugins::seed::episode_seed;
use auv_schemas::{
    keys, Action, ActionMsg, AnyMessage, Batch, Control, ControlKind, Message, Stamp,
};
use std::collections::BTreeSet;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Why a tick failed.
#[derive(Debug, thiserror::Error)]
pub enum MasterError {
    #[error("tick {tick}: no output from peer `{peer}` on `{key}` within {waited:?}")]
    Timeout {
        peer: String,
        key: String,
        tick: u32,
        waited: Duration,
    },
    #[error("peer `{peer}` is gone (its liveliness token disappeared); running episodes aborted")]
    PeerLost { peer: String },
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("recording: {0}")]
    Record(String),
    #[error("the agent peer sent action {action} for env {env} (actions are 0..=5)")]
    BadAgentAction { env: u32, action: u8 },
    #[error(transparent)]
    SourceMissing(Box<SourceMissing>),
    #[error("external source `{driver}` on `{key}`: tick {tick} input {lapse}")]
    SourceLapse {
        driver: String,
        key: String,
        tick: u32,
        lapse: crate::hil::Lapse,
    },
}

/// An external source that was not ready before an episode.
#[derive(Debug, thiserror::Error)]
#[error(
    "external source `{driver}` (the driver publishing `{key}` in place of node `{node}`) was \
     not ready after {:.1} s: the master waited for {detail}; {endpoints}",
    waited.as_secs_f64()
)]
pub struct SourceMissing {
    pub driver: String,
    pub node: String,
    pub key: String,
    pub detail: String,
    pub endpoints: String,
    pub waited: Duration,
}

impl From<MasterError> for EnvError {
    fn from(e: MasterError) -> Self {
        EnvError::Transport(e.to_string())
    }
}

#[derive(Debug, Clone)]
pub struct MasterOptions {
    pub tick_timeout: Duration,
    pub ready_timeout: Duration,
    /// How long a round waits before it reads presence, and how often after that (bounds the
    /// peer-loss detection delay). Peers that answer are alive, so a flowing run never reads
    /// it: on iceoryx2 a read lists every node on the host.
    pub presence_period: Duration,
    /// The actions come from an agent peer ([`crate::agent`]): the master waits for its
    /// `@ready/agent` token, does not publish `action` itself (the actions given to
    /// [`VecEnv::step`] are ignored), collects the agent's batch after each `control`, and
    /// aborts when the agent's token goes.
    pub external_agent: bool,
    /// Nodes the master does not wait for at start-up (fault tests: a peer that never comes).
    pub absent: Vec<String>,
    /// Nodes fed from outside (HIL): their drivers must announce themselves before each
    /// episode, and a tick they leave without input follows their policy.
    pub sources: Vec<crate::hil::ExternalSource>,
    /// Wall-clock mode ([`crate::clock`]); `None`: lockstep, as fast as the peers answer. The
    /// graph's readers of `action` must read `action/lockstep` ([`crate::cosim::reroute`]).
    pub clock: Option<crate::clock::WallClock>,
}

impl Default for MasterOptions {
    fn default() -> Self {
        Self {
            tick_timeout: Duration::from_secs(5),
            ready_timeout: Duration::from_secs(30),
            presence_period: Duration::from_millis(50),
            external_agent: false,
            absent: Vec::new(),
            sources: Vec::new(),
            clock: None,
        }
    }
}

/// A [`VecEnv`] over the bus: the same rows as [`crate::InProcessEnv`], bit for bit.
pub struct BusEnv {
    bus: Bus,
    opts: MasterOptions,
    n: usize,
    ctl: Publisher<Control>,
    /// `None` with an external agent, which publishes the actions itself.
    act: Option<Publisher<ActionMsg>>,
    /// The external agent's actions, as the vehicle receives them.
    agent_act: Option<AnySubscriber>,
    graph: Arc<Graph>,
    /// One per node of the graph, in its order.
    outputs: Vec<AnySubscriber>,
    presence: PresenceWatch,
    _alive: Token,
    /// The world served on `auv/<sim>/world` ([`crate::world`]).
    _world: Token,
    log: DropLog,
    ticks: Vec<Option<Tick>>,
    /// [`crate::sim::kind_slots`] of the graph, shared by every tick.
    by_kind: Arc<[Option<usize>]>,
    stamps: Vec<Stamp>,
    episodes: Vec<u64>,
    started: Vec<bool>,
    batch: StepBatch,
    last_done: Vec<Stamp>,
    aborted: Option<String>,
    /// Ticks completed, for benchmarks.
    pub rounds: u64,
    /// Re-sent rounds ([`RESEND_FIRST`]).
    pub resends: u64,
    recorder: Option<crate::record::Recorder>,
    /// The incarnations of the plugins this master works with; losing one aborts.
    serving: Vec<(String, BTreeSet<String>)>,
    /// Set by readiness, cleared by the next good round, which re-sends its inputs while
    /// outputs are missing (see [`RESEND_FIRST`]).
    first_round: bool,
    /// The last round was re-sent: duplicates of its outputs are expected, not bad input.
    resent: bool,
    /// The scene's step limit, for episodes held past it ([`crate::hil::OnMissing::Hold`]).
    step_limit: u32,
    /// Ticks the vehicle held station for, over all environments.
    pub held: u64,
    /// Wall-clock mode: the clock and its counts.
    clock: Option<crate::clock::ClockState>,
    /// Wall-clock mode with an external agent: the master's decision (the agent's actions, or
    /// none on a held tick) on `action/lockstep`, the only actions the vehicle reads.
    relay_act: Option<Publisher<ActionMsg>>,
    /// Stamps of the agent's steps given up on (late), to tell their answers from strays.
    abandoned: std::collections::VecDeque<Vec<Stamp>>,
}

/// How many given-up agent ticks are remembered to recognise their late answers.
const ABANDONED_KEPT: usize = 64;

/// When the first round after readiness re-sends its action and control batches (then at
/// twice the previous wait, until `tick_timeout`).
///
/// Readiness on Zenoh rests on acknowledged `@alive` tokens ([`Bus::wait_seen`]), but under
/// load a publisher was seen to route to a re-spawned peer's subscriptions only after it had
/// acknowledged the peer's token, by up to about a second: the first tick's output never
/// reached the new peer (`sigkill_a_zenoh_peer`, 7 failures in 40 runs beside two CPU hogs;
/// none in 60 with the re-send). The first round proves every route of the lockstep end to end, and a peer
/// answers a repeated control with the outputs it already sent, so re-sending is safe.
pub const RESEND_FIRST: Duration = Duration::from_millis(500);

impl BusEnv {
    /// Subscribes to every node of `graph` (the graph of `config`, possibly with nodes fed
    /// from outside), announces `@alive/master` and waits until every peer is ready.
    pub fn connect(
        bus: Bus,
        config: &SimConfig,
        graph: Arc<Graph>,
        num_envs: usize,
        opts: MasterOptions,
    ) -> Result<Self, MasterError> {
        crate::sim::check_graph(&graph).map_err(|e| BusError::Graph(e.to_string()))?;
        let outputs = graph
            .nodes()
            .iter()
            .map(|n| {
                let c = &n.output.channel;
                bus.any_subscriber(c, n.output.kind, Qos::for_channel(c))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let ctl = bus.publisher()?;
        // In wall-clock mode the vehicle reads only what the master decides.
        let relayed = crate::bus::lockstep_channel(keys::ACTION);
        let act_publisher = |bus: &Bus| -> Result<Publisher<ActionMsg>, BusError> {
            if opts.clock.is_some() {
                bus.publisher_on(&relayed, Qos::for_channel(&relayed))
            } else {
                bus.publisher()
            }
        };
        let (act, agent_act) = if opts.external_agent {
            (
                None,
                Some(bus.any_subscriber(
                    keys::ACTION,
                    ActionMsg::KIND,
                    Qos::for_channel(keys::ACTION),
                )?),
            )
        } else {
            (Some(act_publisher(&bus)?), None)
        };
        let relay_act = (opts.external_agent && opts.clock.is_some())
            .then(|| act_publisher(&bus))
            .transpose()?;
        let presence = bus.presence(false)?;
        // Served before the token: a peer that sees the master can fetch it.
        let world = crate::world::serve(&bus, config)?;
        let alive = bus.alive_token(MASTER)?;
        let peers = peers(&graph, &opts);
        bus.wait_for(&peers, true, opts.ready_timeout)?;
        bus.wait_seen(MASTER, &peers, opts.ready_timeout)?;
        let ready_timeout = opts.ready_timeout;
        let mut env = Self {
            bus,
            n: num_envs,
            ctl,
            act,
            agent_act,
            by_kind: crate::sim::kind_slots(&graph),
            graph,
            outputs,
            presence,
            _world: world,
            _alive: alive,
            log: DropLog::default(),
            ticks: vec![None; num_envs],
            stamps: vec![Stamp::default(); num_envs],
            episodes: vec![0; num_envs],
            started: vec![false; num_envs],
            batch: StepBatch::blank(config, num_envs),
            last_done: Vec::new(),
            aborted: None,
            rounds: 0,
            resends: 0,
            recorder: None,
            serving: Vec::new(),
            first_round: true,
            resent: false,
            step_limit: config.scene.step_limit,
            held: 0,
            clock: opts.clock.map(crate::clock::ClockState::new),
            relay_act,
            abandoned: Default::default(),
            opts,
        };
        env.snapshot(ready_timeout)?;
        Ok(env)
    }

    pub fn bus(&self) -> &Bus {
        &self.bus
    }

    /// Wall-clock mode: what the clock saw so far.
    pub fn clock_report(&self) -> Option<crate::clock::ClockReport> {
        self.clock.as_ref().map(|c| c.report())
    }

    /// Records every batch of every later tick (see [`crate::record`]).
    pub fn set_recorder(&mut self, r: crate::record::Recorder) {
        self.recorder = Some(r);
    }

    pub fn take_recorder(&mut self) -> Option<crate::record::Recorder> {
        self.recorder.take()
    }

    fn record<T: Message>(&mut self, channel: &str, b: &Batch<T>) -> Result<(), MasterError> {
        if let Some(r) = self.recorder.as_mut() {
            r.record(channel, &auv_schemas::encode(b))
                .map_err(|e| MasterError::Record(e.to_string()))?;
        }
        Ok(())
    }

    /// Records a node's batch under the channel its data belongs to (a relay's lockstep
    /// channel is recorded as the source's own, so a recording replays as that source).
    fn record_any(&mut self, channel: &str, b: &AnyBatch) -> Result<(), MasterError> {
        if let Some(r) = self.recorder.as_mut() {
            let bytes = b.encode().map_err(|e| MasterError::Record(e.to_string()))?;
            let channel = crate::bus::source_channel(channel);
            r.record(channel, &bytes)
                .map_err(|e| MasterError::Record(e.to_string()))?;
        }
        Ok(())
    }

    /// The graph whose nodes this master collects.
    pub fn graph(&self) -> &Arc<Graph> {
        &self.graph
    }

    /// All messages of environment `i`'s last tick.
    pub fn last_tick(&self, i: usize) -> Option<&Tick> {
        self.ticks.get(i).and_then(Option::as_ref)
    }

    /// Set when the last tick was aborted by a lost peer (its name); cleared by a good tick.
    pub fn aborted(&self) -> Option<&str> {
        self.aborted.as_deref()
    }

    /// Bad input the master dropped (decode failures, wrong stamps, duplicates).
    pub fn drops(&self) -> DropCounts {
        let mut d = self.log.counts;
        for s in &self.outputs {
            d.add(&s.drops());
        }
        if let Some(a) = &self.agent_act {
            d.add(&a.drops());
        }
        d
    }

    /// Waits until every plugin is ready again (after [`MasterError::PeerLost`]), and on
    /// Zenoh until every peer routes to the new one's subscriptions ([`Bus::wait_seen`]).
    pub fn wait_ready(&mut self, timeout: Duration) -> Result<(), MasterError> {
        let start = Instant::now();
        let peers = peers(&self.graph, &self.opts);
        self.bus.wait_for(&peers, true, timeout)?;
        self.bus
            .wait_seen(MASTER, &peers, timeout.saturating_sub(start.elapsed()))?;
        self.snapshot(timeout)?;
        self.aborted = None;
        self.first_round = true;
        Ok(())
    }

    /// Remembers which incarnation of each plugin this master now works with.
    fn snapshot(&mut self, timeout: Duration) -> Result<(), MasterError> {
        let start = Instant::now();
        loop {
            let now = self.presence.incarnations()?;
            let serving: Vec<(String, BTreeSet<String>)> = peers(&self.graph, &self.opts)
                .into_iter()
                .map(|name| {
                    (
                        name.to_string(),
                        now.iter()
                            .filter(|i| i.split('/').next() == Some(name))
                            .cloned()
                            .collect(),
                    )
                })
                .collect();
            if serving
                .iter()
                .all(|(_, i): &(String, BTreeSet<String>)| !i.is_empty())
            {
                self.log_unexpected(&now);
                self.serving = serving;
                return Ok(());
            }
            if start.elapsed() > timeout {
                return Err(BusError::Timeout {
                    what: "@alive tokens of the ready peers".into(),
                    waited: start.elapsed(),
                }
                .into());
            }
            let epoch = self.bus.epoch();
            self.bus
                .wait(epoch, Duration::from_millis(20), &mut Backoff::default());
        }
    }

    /// Logs every `@alive` token of a name this master neither hosts nor waits for (a peer of
    /// another run under the same sim name, or a node that should not be there): it is not
    /// counted as any peer. The router's access control decides who may declare which name.
    fn log_unexpected(&self, tokens: &BTreeSet<String>) {
        let expected = peers(&self.graph, &self.opts);
        for t in tokens {
            let name = t.split('/').next().unwrap_or_default();
            let known = name == MASTER
                || expected.contains(&name)
                || self.opts.sources.iter().any(|s| s.driver == name);
            if !known {
                tracing::warn!(
                    token = format!("auv/{}/@alive/{t}", self.bus.sim()),
                    "a liveliness token this master did not expect: not counted as any peer"
                );
            }
        }
    }

    /// Waits until every external driver is announced and routed to ([`Bus::wait_announced`]).
    fn wait_sources(&self) -> Result<(), MasterError> {
        for s in &self.opts.sources {
            let by: Vec<&str> = s.upstream.iter().map(String::as_str).collect();
            match self.bus.wait_announced(&s.driver, &by, s.opts.timeout) {
                Ok(()) => {}
                Err(BusError::Timeout { what, waited }) => {
                    return Err(MasterError::SourceMissing(Box::new(SourceMissing {
                        driver: s.driver.clone(),
                        node: s.node.clone(),
                        key: s.key.clone(),
                        detail: what,
                        endpoints: s.endpoints.clone(),
                        waited,
                    })))
                }
                Err(e) => return Err(e.into()),
            }
        }
        Ok(())
    }

    /// The first external source that gave up on the tick of stamps `all`.
    fn check_sources(&self, all: &[Stamp]) -> Result<(), MasterError> {
        for s in &self.opts.sources {
            if let Some(lapse) = s.state.lapse(all) {
                return Err(MasterError::SourceLapse {
                    driver: s.driver.clone(),
                    key: s.key.clone(),
                    tick: all.iter().map(|s| s.tick).max().unwrap_or(0),
                    lapse,
                });
            }
        }
        Ok(())
    }

    /// Ends the episodes of `stamps`, a tick a source left without input, with `outcome`
    /// (`sensor_fault`, or `time_limit` when held past it); their rows keep the last
    /// observation.
    fn end_unevaluated(&mut self, stamps: Vec<Stamp>, outcome: auv_schemas::Outcome) {
        for s in &stamps {
            let i = s.env as usize;
            self.batch.reward[i] = 0.0;
            self.batch.terminated[i] = false;
            self.batch.truncated[i] = true;
            self.batch.info[i].outcome = outcome;
            self.batch.info[i].tick = s.tick;
        }
        // Outputs of the abandoned tick may still come: expected, not bad input.
        self.last_done = stamps;
        self.resent = true;
    }

    fn check_presence(&mut self) -> Result<(), MasterError> {
        if let Some(peer) = lost_peer(&mut self.presence, &self.serving)? {
            self.aborted = Some(peer.clone());
            for s in self.started.iter_mut() {
                *s = false;
            }
            return Err(MasterError::PeerLost { peer });
        }
        Ok(())
    }

    fn collect(
        bus: &Bus,
        sub: &mut AnySubscriber,
        log: &mut DropLog,
        want: &[Stamp],
        done: &[Stamp],
        count_duplicates: bool,
        deadline: Instant,
        tick: u32,
        mut presence: impl FnMut() -> Result<(), MasterError>,
        period: Duration,
    ) -> Result<AnyBatch, MasterError> {
        let start = Instant::now();
        let mut idle = Backoff::default();
        let mut next_check = Instant::now() + period;
        loop {
            let epoch = bus.epoch();
            let mut got = None;
            take_any(&mut got, sub, want, done, count_duplicates, log)?;
            if let Some(b) = got {
                return Ok(b);
            }
            let now = Instant::now();
            if now >= next_check {
                presence()?;
                next_check = now + period;
            }
            if now >= deadline {
                return Err(MasterError::Timeout {
                    peer: peer_of(bus, sub.key()),
                    key: sub.key().into(),
                    tick,
                    waited: now - start,
                });
            }
            bus.wait(epoch, (deadline - now).min(period), &mut idle);
        }
    }

    /// One lockstep round: publish, then collect every output of these stamps.
    fn round(&mut self, items: Vec<Control>, actions: Vec<ActionMsg>) -> Result<(), MasterError> {
        // Wall-clock mode: the round starts on its slot.
        let slot = self.clock.as_mut().map(|c| c.wait_slot());
        let all: Vec<Stamp> = items.iter().map(|c| c.stamp).collect();
        let mut steps: Vec<Stamp> = items
            .iter()
            .filter(|c| c.kind == ControlKind::Step)
            .map(|c| c.stamp)
            .collect();
        let tick = all.iter().map(|s| s.tick).max().unwrap_or(0);
        let (actions, mut items) = (Batch::new(actions), Batch::new(items));
        // Nodes silent at resets answer held ticks too: with a hold in the round they are
        // evaluated at every stamp but the resets (decided before the batch is sent away).
        let answering = |items: &Batch<Control>| -> Vec<Stamp> {
            items
                .items
                .iter()
                .filter(|c| c.kind != ControlKind::Reset)
                .map(|c| c.stamp)
                .collect()
        };
        let mut held = items
            .items
            .iter()
            .any(|c| c.kind == ControlKind::Hold)
            .then(|| answering(&items));
        let mut fell_back = false;
        let tick_deadline = Instant::now() + self.opts.tick_timeout;
        let period = self.opts.presence_period;
        let done = std::mem::take(&mut self.last_done);
        let count_duplicates = !std::mem::take(&mut self.resent);
        macro_rules! get {
            ($sub:expr, $want:expr) => {
                get!(&self.bus, $sub, $want, tick_deadline)?
            };
            ($bus:expr, $sub:expr, $want:expr, $deadline:expr) => {{
                let deadline = $deadline;
                let (bus, sub, log) = ($bus, $sub, &mut self.log);
                let presence = &mut self.presence;
                let serving = &self.serving;
                let mut lost: Option<String> = None;
                let r = Self::collect(
                    bus,
                    sub,
                    log,
                    $want,
                    &done,
                    count_duplicates,
                    deadline,
                    tick,
                    || {
                        if let Some(peer) = lost_peer(presence, serving)? {
                            lost = Some(peer.clone());
                            return Err(MasterError::PeerLost { peer });
                        }
                        Ok(())
                    },
                    period,
                );
                if let Some(peer) = lost {
                    self.aborted = Some(peer);
                    for s in self.started.iter_mut() {
                        *s = false;
                    }
                }
                r
            }};
        }
        if let (Some(slot), true) = (slot, self.relay_act.is_some()) {
            // Wall-clock mode with an external agent: the agent's actions within its budget,
            // or the hold fallback; the vehicle gets the master's decision only.
            self.ctl.publish(items.clone())?;
            let budget = self.clock.as_ref().expect("slot").clock.agent_budget();
            let answer = if steps.is_empty() {
                Some(Batch::new(Vec::new()))
            } else {
                self.agent_in_time(&steps, slot + budget)?
            };
            let decided = match answer {
                Some(a) => a,
                None => {
                    tracing::debug!(tick, "agent late: the vehicle holds station");
                    let c = self.clock.as_mut().expect("slot");
                    c.report.late_agent += 1;
                    self.abandoned.push_back(steps.clone());
                    if self.abandoned.len() > ABANDONED_KEPT {
                        self.abandoned.pop_front();
                    }
                    for i in items.items.iter_mut() {
                        if i.kind == ControlKind::Step {
                            i.kind = ControlKind::Hold;
                        }
                    }
                    // Supersedes the step control of the same stamps.
                    self.ctl.publish(items.clone())?;
                    held = Some(answering(&items));
                    steps.clear();
                    fell_back = true;
                    Batch::new(Vec::new())
                }
            };
            self.relay_act
                .as_mut()
                .expect("checked")
                .publish(decided.clone())?;
            self.record(keys::ACTION, &decided)?;
            self.record(keys::CONTROL, &items)?;
        } else if self.act.is_some() {
            self.record(keys::ACTION, &actions)?;
            self.record(keys::CONTROL, &items)?;
            self.act.as_mut().expect("checked").publish(actions)?;
            self.ctl.publish(items)?;
        } else {
            // The agent answers the control; record in the same order as above.
            let record = self.recorder.is_some().then(|| items.clone());
            self.ctl.publish(items)?;
            // The agent answers every control, with an empty batch when nothing steps.
            let _ = actions;
            let actions = get!(
                self.agent_act.as_mut().expect("set with external_agent"),
                &steps
            );
            // The subscriber carries only actions.
            let actions = Batch::new(
                actions
                    .items
                    .into_iter()
                    .filter_map(|m| ActionMsg::from_any_owned(m).ok())
                    .collect(),
            );
            if let Some(a) = actions
                .items
                .iter()
                .find(|a| auv_schemas::Action::from_index(a.action).is_none())
            {
                return Err(MasterError::BadAgentAction {
                    env: a.stamp.env,
                    action: a.action,
                });
            }
            self.record(keys::ACTION, &actions)?;
            if let Some(items) = record {
                self.record(keys::CONTROL, &items)?;
            }
        }
        // No allocation on plain steps.
        let evaluated: std::borrow::Cow<[Stamp]> = match held {
            Some(stamps) => std::borrow::Cow::Owned(stamps),
            None => std::borrow::Cow::Borrowed(&steps),
        };
        // Every output as it arrives, so that decoding the early ones (the sources') overlaps
        // the later nodes' work.
        let mut wait = RESEND_FIRST;
        let mut resend_at = (self.first_round && self.act.is_some()).then(|| Instant::now() + wait);
        let k = self.outputs.len();
        let wall_sources = self.clock.is_some() && !self.opts.sources.is_empty();
        let mut got: Vec<Option<AnyBatch>> = vec![None; k];
        let mut idle = Backoff::default();
        let mut next_check = Instant::now() + period;
        let start = Instant::now();
        loop {
            let epoch = self.bus.epoch();
            let log = &mut self.log;
            for ((slot, sub), node) in got
                .iter_mut()
                .zip(&mut self.outputs)
                .zip(self.graph.nodes())
            {
                let want = if node.silent_at_reset {
                    &evaluated[..]
                } else {
                    &all[..]
                };
                take_any(slot, sub, want, &done, count_duplicates, log)?;
            }
            if got.iter().all(Option::is_some) {
                break;
            }
            let now = Instant::now();
            if wall_sources {
                // A lapse must be seen at once, not on the presence period: the hold round
                // has to start on the next slot.
                self.check_sources(&all)?;
            }
            if now >= next_check {
                self.check_presence()?;
                self.check_sources(&all)?;
                next_check = now + period;
            }
            if now >= tick_deadline {
                // Name the first missing output in graph order.
                let i = got
                    .iter()
                    .position(Option::is_none)
                    .expect("one is missing");
                return Err(MasterError::Timeout {
                    peer: self.graph.nodes()[i].name.clone(),
                    key: self.outputs[i].key().into(),
                    tick,
                    waited: now - start,
                });
            }
            if resend_at.is_some_and(|at| now >= at) {
                let act = self.act.as_mut().expect("resend_at needs it");
                act.republish()?;
                self.ctl.republish()?;
                self.resent = true;
                self.resends += 1;
                tracing::info!(
                    tick,
                    "re-sent the first round after readiness: outputs missing"
                );
                wait *= 2;
                resend_at = Some(now + wait);
            }
            let until = resend_at.map_or(tick_deadline, |r| r.min(tick_deadline));
            let nap = if wall_sources {
                period.min(Duration::from_millis(2))
            } else {
                period
            };
            self.bus.wait(
                epoch,
                until.saturating_duration_since(now).min(nap),
                &mut idle,
            );
        }
        let got: Vec<AnyBatch> = got.into_iter().map(|b| b.expect("complete")).collect();
        if self.recorder.is_some() {
            let channels: Vec<String> = self
                .graph
                .nodes()
                .iter()
                .map(|n| n.output.channel.clone())
                .collect();
            for (c, b) in channels.iter().zip(&got) {
                self.record_any(c, b)?;
            }
        }
        self.last_done = all.clone();
        self.aborted = None;
        self.first_round = false;
        self.rounds += 1;
        if let Some(c) = self.clock.as_mut() {
            c.round_done();
        }
        // Sources that answered the superseded step answer the hold again: expected repeats.
        self.resent |= fell_back;
        // One tick per environment of the round, one message per node; each env's previous
        // tick is cleared and refilled.
        let mut ticks: Vec<Tick> = Vec::with_capacity(all.len());
        for s in &all {
            let mut t = match self.ticks[s.env as usize].take() {
                Some(t) => t,
                None => Tick::blank(k, self.by_kind.clone()),
            };
            t.clear();
            ticks.push(t);
        }
        for (i, b) in got.into_iter().enumerate() {
            for m in b.items {
                let env = m.stamp().env;
                if let Some(r) = all.iter().position(|s| s.env == env) {
                    ticks[r].set(i, m);
                }
            }
        }
        for (stamp, t) in all.iter().zip(ticks) {
            let i = stamp.env as usize;
            self.batch.write_row(i, &t);
            self.ticks[i] = Some(t);
        }
        Ok(())
    }
}

impl BusEnv {
    /// Wall-clock mode: the external agent's batch for `want` if it comes by `deadline`,
    /// else `None`. Late answers to ticks given up on are dropped and counted; the agent's
    /// empty answers to resets and held ticks (which the master does not wait for) are
    /// dropped silently.
    fn agent_in_time(
        &mut self,
        want: &[Stamp],
        deadline: Instant,
    ) -> Result<Option<Batch<ActionMsg>>, MasterError> {
        let period = self.opts.presence_period;
        let mut next_check = Instant::now() + period;
        let mut idle = Backoff::default();
        loop {
            let epoch = self.bus.epoch();
            let sub = self.agent_act.as_mut().expect("external agent");
            while let Some(b) = sub.try_recv()? {
                if b.has_stamps(want) {
                    let a = Batch::new(
                        b.items
                            .into_iter()
                            .filter_map(|m| ActionMsg::from_any_owned(m).ok())
                            .collect::<Vec<_>>(),
                    );
                    if let Some(x) = a
                        .items
                        .iter()
                        .find(|a| Action::from_index(a.action).is_none())
                    {
                        return Err(MasterError::BadAgentAction {
                            env: x.stamp.env,
                            action: x.action,
                        });
                    }
                    return Ok(Some(a));
                }
                if b.items.is_empty() {
                    continue;
                }
                if self.abandoned.iter().any(|s| b.has_stamps(s)) {
                    self.clock.as_mut().expect("wall").report.late_dropped += 1;
                } else {
                    sub.note_wrong_stamp(&format!(
                        "{:?} while waiting for the agent's {:?}",
                        b.items.first().map(AnyMessage::stamp),
                        want.first()
                    ));
                }
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            if now >= next_check {
                self.check_presence()?;
                next_check = now + period;
            }
            self.bus
                .wait(epoch, (deadline - now).min(period), &mut idle);
        }
    }
}

/// Moves the batch with stamps `want` from `sub` into `slot` once it is there; drops and
/// counts the others (a repeat of the last tick, `done`, only when `count_duplicates`).
fn take_any(
    slot: &mut Option<AnyBatch>,
    sub: &mut AnySubscriber,
    want: &[Stamp],
    done: &[Stamp],
    count_duplicates: bool,
    log: &mut DropLog,
) -> Result<(), MasterError> {
    if slot.is_some() {
        return Ok(());
    }
    while let Some(b) = sub.try_recv()? {
        if b.has_stamps(want) {
            *slot = Some(b);
            return Ok(());
        }
        if b.has_stamps(done) {
            if count_duplicates {
                log.duplicate(sub.key());
            }
        } else {
            log.wrong_stamp(
                sub.key(),
                &format!(
                    "{:?} while assembling {:?}",
                    b.items.first().map(AnyMessage::stamp),
                    want.first()
                ),
            );
        }
    }
    Ok(())
}

/// Every peer a master needs: the graph's nodes, and the agent when it is external.
fn peers<'a>(graph: &'a Graph, opts: &MasterOptions) -> Vec<&'a str> {
    let mut v: Vec<&str> = graph
        .names()
        .into_iter()
        .filter(|n| !opts.absent.iter().any(|a| a == n))
        .collect();
    if opts.external_agent {
        v.push(crate::agent::AGENT);
    }
    v
}

/// The peer that publishes on `key` (the agent's actions), for error messages.
fn peer_of(bus: &Bus, key: &str) -> String {
    let channel = key
        .rsplit_once(&format!("auv/{}/", bus.sim()))
        .map(|(_, c)| c.to_string())
        .unwrap_or_default();
    if channel == keys::ACTION {
        crate::agent::AGENT.to_string()
    } else {
        channel
    }
}

impl VecEnv for BusEnv {
    fn num_envs(&self) -> usize {
        self.n
    }

    fn obs_len(&self) -> usize {
        self.batch.obs_len
    }

    fn reset(&mut self, seeds: &[u64]) -> Result<&StepBatch, EnvError> {
        if seeds.len() != self.n {
            return Err(EnvError::BatchSize {
                expected: self.n,
                got: seeds.len(),
            });
        }
        self.wait_sources()?;
        let items = (0..self.n).map(|i| self.reset_item(i, seeds[i])).collect();
        self.round(items, Vec::new())?;
        self.started.iter_mut().for_each(|s| *s = true);
        Ok(&self.batch)
    }

    fn reset_one(&mut self, i: usize, seed: u64) -> Result<&StepBatch, EnvError> {
        if i >= self.n {
            return Err(EnvError::Index(i));
        }
        self.wait_sources()?;
        let item = self.reset_item(i, seed);
        self.round(vec![item], Vec::new())?;
        self.started[i] = true;
        Ok(&self.batch)
    }

    fn step(&mut self, actions: &[u8]) -> Result<&StepBatch, EnvError> {
        if actions.len() != self.n {
            return Err(EnvError::BatchSize {
                expected: self.n,
                got: actions.len(),
            });
        }
        for (i, &a) in actions.iter().enumerate() {
            if !self.started[i] {
                return Err(EnvError::NotReset(i));
            }
            if Action::from_index(a).is_none() {
                return Err(EnvError::BadAction { env: i, action: a });
            }
        }
        let mut items = Vec::new();
        let mut acts = Vec::new();
        for (i, &a) in actions.iter().enumerate() {
            if self.batch.done(i) {
                continue;
            }
            let s = &mut self.stamps[i];
            s.tick += 1;
            items.push(Control {
                stamp: *s,
                kind: ControlKind::Step,
                seed: 0,
            });
            acts.push(ActionMsg {
                stamp: *s,
                action: a,
            });
        }
        if items.is_empty() {
            return Ok(&self.batch);
        }
        let stepped: Vec<usize> = items.iter().map(|c| c.stamp.env as usize).collect();
        if let Err(e) = self.round(items, acts) {
            if matches!(e, MasterError::SourceLapse { .. }) {
                // The stamps of the lapsed tick (built here: no allocation on good ticks).
                let stamps: Vec<Stamp> = stepped.iter().map(|&i| self.stamps[i]).collect();
                if self.abort_on_lapse() {
                    tracing::warn!("{e}: episode ended (sensor_fault)");
                    self.end_unevaluated(stamps, auv_schemas::Outcome::SensorFault);
                    return Ok(&self.batch);
                }
                return self.hold(stamps).map(|()| &self.batch).map_err(Into::into);
            }
            for i in stepped {
                self.stamps[i].tick -= 1;
            }
            return Err(e.into());
        }
        Ok(&self.batch)
    }

    fn batch(&self) -> &StepBatch {
        &self.batch
    }
}

impl BusEnv {
    /// Every external source aborts on a lapse (the default policy).
    fn abort_on_lapse(&self) -> bool {
        self.opts
            .sources
            .iter()
            .all(|s| s.opts.on_missing == crate::hil::OnMissing::Abort)
    }

    /// Policy `hold`: the tick of `stamps` moved the vehicle but got no external input, so it
    /// is not evaluated; the vehicle keeps station tick after tick (a `hold` control, counted)
    /// until a tick is complete again, whose row the agent gets. Past the step limit the
    /// episode ends with `time_limit`.
    fn hold(&mut self, mut stamps: Vec<Stamp>) -> Result<(), MasterError> {
        // Outputs of the unevaluated tick may still come: expected, not bad input.
        self.last_done = stamps.clone();
        self.resent = true;
        loop {
            if stamps.iter().any(|s| s.tick >= self.step_limit) {
                self.end_unevaluated(stamps, auv_schemas::Outcome::TimeLimit);
                return Ok(());
            }
            for s in stamps.iter_mut() {
                s.tick += 1;
                self.stamps[s.env as usize].tick = s.tick;
            }
            self.held += stamps.len() as u64;
            for src in &self.opts.sources {
                src.state.add_held(stamps.len() as u64);
            }
            let items = stamps
                .iter()
                .map(|&stamp| Control {
                    stamp,
                    kind: ControlKind::Hold,
                    seed: 0,
                })
                .collect();
            match self.round(items, Vec::new()) {
                Ok(()) => return Ok(()),
                Err(MasterError::SourceLapse { .. }) => {
                    // Outputs of the unevaluated tick may still come.
                    self.last_done = stamps.clone();
                    self.resent = true;
                }
                Err(e) => return Err(e),
            }
        }
    }

    fn reset_item(&mut self, i: usize, seed: u64) -> Control {
        let stamp = Stamp::new(i as u32, self.episodes[i], 0);
        self.episodes[i] += 1;
        self.stamps[i] = stamp;
        Control {
            stamp,
            kind: ControlKind::Reset,
            seed,
        }
    }
}

/// The first plugin none of whose remembered incarnations is alive any more.
fn lost_peer(
    presence: &mut PresenceWatch,
    serving: &[(String, BTreeSet<String>)],
) -> Result<Option<String>, MasterError> {
    let now = presence.incarnations()?;
    Ok(serving
        .iter()
        .find(|(_, incs)| incs.is_disjoint(&now))
        .map(|(n, _)| n.clone()))
}

impl LastTick for BusEnv {
    fn last_tick(&self, i: usize) -> Option<&Tick> {
        BusEnv::last_tick(self, i)
    }
}

/// Results of [`run_episodes_resilient`]: finished episodes in order, and aborted attempts.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ResilientRun {
    pub results: Vec<EpisodeResult>,
    /// Episode indices whose attempt was aborted by a lost peer (re-run from their seed).
    pub aborted: Vec<u64>,
    pub peer_losses: Vec<String>,
}

/// Like [`crate::eval::run_episodes`], but a lost peer aborts the running episodes (never
/// counted, never returned as results), waits up to `resume_timeout` for the peer to come
/// back and re-runs them from their seeds.
pub fn run_episodes_resilient(
    env: &mut BusEnv,
    policy: &mut dyn Policy,
    episodes: u64,
    base_seed: u64,
    resume_timeout: Duration,
    mut on_episode: impl FnMut(&EpisodeResult),
) -> Result<ResilientRun, EnvError> {
    let b = env.num_envs();
    let mut out = ResilientRun::default();
    let mut queue: std::collections::VecDeque<u64> = (0..episodes).collect();
    let mut running: Vec<Option<(u64, u64, f64)>> = vec![None; b];
    let mut actions = vec![0u8; b];
    'outer: loop {
        for i in 0..b {
            if running[i].is_none() {
                if let Some(idx) = queue.pop_front() {
                    let seed = episode_seed(base_seed, idx);
                    match env.reset_one(i, seed) {
                        Ok(_) => {}
                        Err(e) => {
                            queue.push_front(idx);
                            recover(env, &mut running, &mut queue, &mut out, resume_timeout, e)?;
                            continue 'outer;
                        }
                    }
                    policy.begin(i, seed);
                    running[i] = Some((idx, seed, 0.0));
                }
            }
        }
        if running.iter().all(Option::is_none) {
            break;
        }
        policy.act(env.batch(), &mut actions);
        if let Err(e) = env.step(&actions) {
            recover(env, &mut running, &mut queue, &mut out, resume_timeout, e)?;
            continue;
        }
        let batch = env.batch();
        for (i, slot) in running.iter_mut().enumerate() {
            if let Some((index, seed, ret)) = slot {
                *ret += batch.reward[i];
                if batch.done(i) {
                    let r = EpisodeResult {
                        index: *index,
                        seed: *seed,
                        outcome: batch.info[i].outcome,
                        steps: batch.info[i].tick,
                        ret: *ret,
                        fallback_moves: policy.fallback_moves(i),
                    };
                    on_episode(&r);
                    out.results.push(r);
                    *slot = None;
                }
            }
        }
    }
    out.results.sort_by_key(|r| r.index);
    Ok(out)
}

fn recover(
    env: &mut BusEnv,
    running: &mut [Option<(u64, u64, f64)>],
    queue: &mut std::collections::VecDeque<u64>,
    out: &mut ResilientRun,
    resume_timeout: Duration,
    e: EnvError,
) -> Result<(), EnvError> {
    let Some(peer) = env.aborted().map(str::to_owned) else {
        return Err(e);
    };
    tracing::warn!(
        peer,
        "peer lost: aborting running episodes and waiting for it to come back"
    );
    out.peer_losses.push(peer);
    let mut lost: Vec<u64> = running
        .iter_mut()
        .filter_map(|s| s.take().map(|(i, _, _)| i))
        .collect();
    lost.sort_unstable();
    for &i in lost.iter().rev() {
        queue.push_front(i);
    }
    out.aborted.extend(lost);
    env.wait_ready(resume_timeout)?;
    // Done envs keep their final row; the next reset overwrites it.
    Ok(())
}
