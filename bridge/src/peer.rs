//! Plugin peers: one pure plugin of [`auv_plugins`] hosted on the bus, unchanged.
//!
//! A peer hosts its plugin for every environment of the batch. Per tick it waits for the
//! master's `control` batch and for its input batches carrying the same stamps, steps the
//! plugin once per environment exactly as [`crate::sim::Sim`] does, and publishes one output
//! batch. Inputs with other stamps are held back (they may belong to the next tick) and dropped
//! when a newer control supersedes them; bad payloads are dropped by the subscribers. On Zenoh
//! this happens on the Zenoh thread that delivered the input that completes the tick
//! ([`run_peer`]). The plugins run in parallel wherever the data flow allows: vehicle and
//! obstacles on `control`, then sonar, then CPM, then reward and observation.

use crate::bus::{stamps, Backoff, Bus, BusError, DropCounts, Qos, Subscriber, Token};
use crate::sim::SimConfig;
use crate::stoppable::StoppableThread;
use auv_plugins::cpm::Cpm;
use auv_plugins::observation::Observer;
use auv_plugins::obstacles::Obstacles;
use auv_plugins::reward::Reward;
use auv_plugins::sonar::Sonar;
use auv_plugins::vehicle::Vehicle;
use auv_schemas::{
    Action, ActionMsg, Batch, Control, ControlKind, CpmRatings, Message, ObservationMsg,
    ObstacleTruth, Pose, RewardMsg, SonarFrame, Stamp,
};
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The plugins that can run as peers, in tick order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PluginKind {
    Vehicle,
    Obstacles,
    Sonar,
    Cpm,
    Reward,
    Observation,
}

impl PluginKind {
    pub const ALL: [PluginKind; 6] = [
        PluginKind::Vehicle,
        PluginKind::Obstacles,
        PluginKind::Sonar,
        PluginKind::Cpm,
        PluginKind::Reward,
        PluginKind::Observation,
    ];

    pub fn name(self) -> &'static str {
        match self {
            PluginKind::Vehicle => "vehicle",
            PluginKind::Obstacles => "obstacles",
            PluginKind::Sonar => "sonar",
            PluginKind::Cpm => "cpm",
            PluginKind::Reward => "reward",
            PluginKind::Observation => "observation",
        }
    }

    /// The channel this plugin publishes.
    pub fn output(self) -> &'static str {
        use auv_schemas::keys::*;
        match self {
            PluginKind::Vehicle => POSE,
            PluginKind::Obstacles => TRUTH,
            PluginKind::Sonar => SONAR,
            PluginKind::Cpm => CPM,
            PluginKind::Reward => REWARD,
            PluginKind::Observation => OBS,
        }
    }

    /// Who publishes `channel`, for error messages.
    pub fn of_channel(channel: &str) -> Option<PluginKind> {
        Self::ALL.into_iter().find(|k| k.output() == channel)
    }
}

impl std::str::FromStr for PluginKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                format!(
                    "unknown plugin `{s}` (vehicle, obstacles, sonar, cpm, reward, observation)"
                )
            })
    }
}

/// Plugins hosted together by one peer: one process (or thread) steps them in turn, so a
/// message between two of them never leaves the process, and the tick's critical path loses
/// a hop for each co-hosted link on it. Every member still publishes its own channel and
/// declares its own tokens, so the master and the other peers see no difference.
///
/// Written `vehicle+obstacles+sonar`; a layout of groups is written
/// `vehicle+obstacles+sonar,cpm,reward,observation` ([`parse_layout`]).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct PeerGroup(Vec<PluginKind>);

impl PeerGroup {
    /// Members in tick order, without repeats; `None` when empty.
    pub fn new(kinds: impl IntoIterator<Item = PluginKind>) -> Option<Self> {
        let mut v: Vec<PluginKind> = kinds.into_iter().collect();
        v.sort_by_key(|k| PluginKind::ALL.iter().position(|a| a == k));
        v.dedup();
        (!v.is_empty()).then_some(Self(v))
    }

    /// One plugin per peer: the layout where every plugin is its own process.
    pub fn each(kinds: &[PluginKind]) -> Vec<PeerGroup> {
        kinds.iter().map(|&k| PeerGroup::from(k)).collect()
    }

    pub fn kinds(&self) -> &[PluginKind] {
        &self.0
    }

    pub fn hosts(&self, k: PluginKind) -> bool {
        self.0.contains(&k)
    }

    /// The group without `k`; `None` when nothing is left.
    pub fn without(&self, k: PluginKind) -> Option<PeerGroup> {
        PeerGroup::new(self.0.iter().copied().filter(|&m| m != k))
    }

    pub fn name(&self) -> String {
        let names: Vec<&str> = self.0.iter().map(|k| k.name()).collect();
        names.join("+")
    }
}

impl From<PluginKind> for PeerGroup {
    fn from(k: PluginKind) -> Self {
        Self(vec![k])
    }
}

impl std::fmt::Display for PeerGroup {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

impl std::str::FromStr for PeerGroup {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let kinds = s
            .split('+')
            .map(|m| m.trim().parse::<PluginKind>())
            .collect::<Result<Vec<_>, _>>()?;
        let n = kinds.len();
        let g = PeerGroup::new(kinds).ok_or_else(|| format!("empty plugin group `{s}`"))?;
        if g.0.len() != n {
            return Err(format!("plugin group `{s}` names a plugin twice"));
        }
        Ok(g)
    }
}

/// Parses a layout such as `vehicle+obstacles+sonar,cpm,reward,observation`: comma-separated
/// groups that together host each of the six plugins exactly once.
pub fn parse_layout(s: &str) -> Result<Vec<PeerGroup>, String> {
    let groups = s
        .split(',')
        .map(str::parse::<PeerGroup>)
        .collect::<Result<Vec<_>, _>>()?;
    for k in PluginKind::ALL {
        match groups.iter().filter(|g| g.hosts(k)).count() {
            1 => {}
            0 => return Err(format!("layout `{s}` hosts no `{}`", k.name())),
            _ => return Err(format!("layout `{s}` hosts `{}` twice", k.name())),
        }
    }
    Ok(groups)
}

/// Named layouts of [`parse_layout`].
pub mod layouts {
    /// Each plugin its own peer: 6 processes, a critical path of 5 hops.
    pub const PER_PLUGIN: &str = "vehicle,obstacles,sonar,cpm,reward,observation";
    /// What a real vehicle provides (pose, obstacles, sonar) in one peer: 4 processes, a
    /// critical path of 4 hops (master, sim group, CPM, reward and observation in parallel).
    pub const SIM_GROUP: &str = "vehicle+obstacles+sonar,cpm,reward,observation";
}

/// The name under which the master announces itself.
pub const MASTER: &str = "master";

/// Input batches of one channel waiting for their tick.
struct Inbox<T: Message> {
    sub: Subscriber<T>,
    pending: VecDeque<Batch<T>>,
}

impl<T: Message> Inbox<T> {
    fn new(bus: &Bus) -> Result<Self, BusError> {
        Ok(Self {
            sub: bus.subscriber::<T>()?,
            pending: VecDeque::new(),
        })
    }

    fn with_qos_on(bus: &Bus, channel: &str) -> Result<Self, BusError> {
        Ok(Self {
            sub: bus.subscriber_on::<T>(channel, Qos::for_channel(channel))?,
            pending: VecDeque::new(),
        })
    }

    fn poll(&mut self) -> Result<bool, BusError> {
        let mut got = false;
        while let Some(b) = self.sub.try_recv()? {
            self.pending.push_back(b);
            got = true;
            if self.pending.len() > 16 {
                self.pending.pop_front();
                self.sub
                    .note_wrong_stamp("too many batches ahead of their tick");
            }
        }
        Ok(got)
    }

    /// Removes and returns the batch whose stamps are `want`; older mismatching ones are dropped.
    fn take(&mut self, want: &[Stamp], done: &[Stamp]) -> Option<Batch<T>> {
        let pos = self.pending.iter().position(|b| stamps(b) == want)?;
        for b in self.pending.drain(..pos).collect::<Vec<_>>() {
            let s = stamps(&b);
            if s == done {
                self.sub.note_duplicate();
            } else {
                self.sub.note_wrong_stamp(&format!(
                    "{:?} while assembling {:?}",
                    s.first(),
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
            if stamps(&b) == done {
                self.sub.note_duplicate();
            } else {
                self.sub.note_wrong_stamp("batch matches no tick");
            }
        }
    }
}

/// Per-environment plugin state, created on the first reset of that environment.
enum State {
    Vehicle(Vehicle),
    Obstacles(Obstacles),
    Sonar(Sonar),
    Cpm(Cpm),
    Reward(Reward),
    Observation(Observer),
}

fn new_state(kind: PluginKind, config: &SimConfig) -> State {
    let scene = &config.scene;
    match kind {
        PluginKind::Vehicle => State::Vehicle(Vehicle::new(scene)),
        PluginKind::Obstacles => State::Obstacles(Obstacles::new(scene)),
        PluginKind::Sonar => State::Sonar(Sonar::new(config.sonar)),
        PluginKind::Cpm => {
            // As `Sim::new`: the action-conditioned CPM runs whenever something reads it.
            let cpm = auv_plugins::cpm::CpmParams {
                action_conditioned: config.action_conditioned_cpm(),
                ..config.cpm.clone()
            };
            State::Cpm(Cpm::new(cpm))
        }
        PluginKind::Reward => State::Reward(Reward::new(scene, config.reward.clone())),
        PluginKind::Observation => State::Observation(Observer::new(
            scene,
            config.obs,
            config.sonar.range,
            config.cpm.clone(),
        )),
    }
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
    /// Channel of the lockstep sonar frames ([`crate::bus::SONAR_LOCKSTEP`] with an external sonar).
    pub sonar_channel: String,
}

impl Default for PeerOptions {
    fn default() -> Self {
        let mut wait_for: Vec<String> = PluginKind::ALL
            .iter()
            .map(|k| k.name().to_string())
            .collect();
        wait_for.push(MASTER.into());
        Self {
            wait_for,
            ready_timeout: Duration::from_secs(30),
            exit_without_master: false,
            sonar_channel: auv_schemas::keys::SONAR.to_string(),
        }
    }
}

/// The inputs, state and output of one plugin peer: everything but the waiting.
struct Core {
    kind: PluginKind,
    config: SimConfig,
    control: Inbox<Control>,
    action: Option<Inbox<ActionMsg>>,
    pose: Option<Inbox<Pose>>,
    truth: Option<Inbox<ObstacleTruth>>,
    frame: Option<Inbox<SonarFrame>>,
    ratings: Option<Inbox<CpmRatings>>,
    out: Outputs,
    states: HashMap<u32, (State, Stamp)>,
    report: PeerReport,
    current: Option<Batch<Control>>,
    done: Vec<Stamp>,
    /// The outputs of `done` were published (not rejected).
    answered: bool,
}

impl Core {
    fn new(
        kind: PluginKind,
        bus: &Bus,
        config: &SimConfig,
        opts: &PeerOptions,
    ) -> Result<Self, BusError> {
        let control = Inbox::<Control>::new(bus)?;
        let action = (kind == PluginKind::Vehicle)
            .then(|| Inbox::<ActionMsg>::new(bus))
            .transpose()?;
        let needs_pose = matches!(
            kind,
            PluginKind::Sonar | PluginKind::Cpm | PluginKind::Reward | PluginKind::Observation
        );
        let pose = needs_pose.then(|| Inbox::<Pose>::new(bus)).transpose()?;
        let truth = matches!(kind, PluginKind::Sonar | PluginKind::Reward)
            .then(|| Inbox::<ObstacleTruth>::new(bus))
            .transpose()?;
        let frame = matches!(kind, PluginKind::Cpm | PluginKind::Observation)
            .then(|| Inbox::<SonarFrame>::with_qos_on(bus, &opts.sonar_channel))
            .transpose()?;
        let ratings = matches!(kind, PluginKind::Reward | PluginKind::Observation)
            .then(|| Inbox::<CpmRatings>::new(bus))
            .transpose()?;
        let out = Outputs::new(kind, bus, &opts.sonar_channel)?;
        Ok(Self {
            kind,
            config: config.clone(),
            control,
            action,
            pose,
            truth,
            frame,
            ratings,
            out,
            states: HashMap::new(),
            report: PeerReport::default(),
            current: None,
            done: Vec::new(),
            answered: false,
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

    fn pump_once(&mut self) -> Result<bool, BusError> {
        let kind = self.kind;
        self.control.poll()?;
        if let Some(a) = self.action.as_mut() {
            a.poll()?;
        }
        if let Some(x) = self.pose.as_mut() {
            x.poll()?;
        }
        if let Some(x) = self.truth.as_mut() {
            x.poll()?;
        }
        if let Some(x) = self.frame.as_mut() {
            x.poll()?;
        }
        if let Some(x) = self.ratings.as_mut() {
            x.poll()?;
        }
        // The master sends tick t+1 only after all outputs of t: a newer control means the older
        // one was abandoned (peer loss), so only the newest counts.
        while let Some(c) = self.control.pending.pop_front() {
            let s = stamps(&c);
            if s == self.done {
                // The master re-sends a control whose outputs it lacks (the first tick after
                // readiness, see `crate::master`): answer with the same outputs again.
                self.control.sub.note_duplicate();
                if self.answered {
                    self.out.republish()?;
                }
                continue;
            }
            if let Err(why) = check_control(&self.states, &c) {
                self.control.sub.note_wrong_stamp(&why);
                continue;
            }
            if self.current.is_some() {
                tracing::debug!(
                    plugin = kind.name(),
                    "tick superseded before its inputs were complete"
                );
            }
            self.current = Some(c);
        }
        let Some(c) = self.current.as_ref() else {
            return Ok(false);
        };
        let all = stamps(c);
        let steps: Vec<Stamp> = c
            .items
            .iter()
            .filter(|i| i.kind == ControlKind::Step)
            .map(|i| i.stamp)
            .collect();
        let ready = self
            .action
            .as_ref()
            .is_none_or(|a| a.pending.iter().any(|b| stamps(b) == steps))
            && self
                .pose
                .as_ref()
                .is_none_or(|a| a.pending.iter().any(|b| stamps(b) == all))
            && self
                .truth
                .as_ref()
                .is_none_or(|a| a.pending.iter().any(|b| stamps(b) == all))
            && self
                .frame
                .as_ref()
                .is_none_or(|a| a.pending.iter().any(|b| stamps(b) == all))
            && self
                .ratings
                .as_ref()
                .is_none_or(|a| a.pending.iter().any(|b| stamps(b) == all));
        if !ready {
            return Ok(false);
        }
        let c = self.current.take().expect("checked above");
        let done = &self.done;
        let acts = self.action.as_mut().and_then(|a| a.take(&steps, done));
        let poses = self.pose.as_mut().and_then(|a| a.take(&all, done));
        let truths = self.truth.as_mut().and_then(|a| a.take(&all, done));
        let frames = self.frame.as_mut().and_then(|a| a.take(&all, done));
        let rates = self.ratings.as_mut().and_then(|a| a.take(&all, done));
        match step_plugin(
            kind,
            &self.config,
            &mut self.states,
            &c,
            acts.as_ref(),
            poses.as_ref(),
            truths.as_ref(),
            frames.as_ref(),
            rates.as_ref(),
            &mut self.out,
        ) {
            Ok(()) => {
                self.out.publish()?;
                self.report.ticks += 1;
                self.answered = true;
            }
            Err(why) => {
                self.report.bad_control += 1;
                if self.report.bad_control == 1 {
                    tracing::warn!(
                        plugin = kind.name(),
                        "rejected a control batch: {why} (further rejections are only counted)"
                    );
                }
                self.out.clear();
                self.answered = false;
            }
        }
        self.done = all;
        let done = &self.done;
        if let Some(a) = self.action.as_mut() {
            a.clear_after(&steps);
        }
        if let Some(x) = self.pose.as_mut() {
            x.clear_after(done);
        }
        if let Some(x) = self.truth.as_mut() {
            x.clear_after(done);
        }
        if let Some(x) = self.frame.as_mut() {
            x.clear_after(done);
        }
        if let Some(x) = self.ratings.as_mut() {
            x.clear_after(done);
        }
        Ok(true)
    }

    fn finish(self) -> PeerReport {
        let mut report = self.report;
        let mut drops = self.control.sub.drops();
        for d in [
            self.action.map(|a| a.sub.drops()),
            self.pose.map(|a| a.sub.drops()),
            self.truth.map(|a| a.sub.drops()),
            self.frame.map(|a| a.sub.drops()),
            self.ratings.map(|a| a.sub.drops()),
        ]
        .into_iter()
        .flatten()
        {
            drops.add(&d);
        }
        report.drops = drops;
        report
    }
}

/// The [`Core`]s of one peer, shared with the transport's threads when the peer steps inline.
#[derive(Default)]
struct Shared {
    cores: Vec<Core>,
    /// The first error of an inline step; the peer's own thread returns it.
    error: Option<BusError>,
}

/// Whoever holds `shared` pumps; an arrival while it is held only sets `dirty`, and the holder
/// pumps again before it lets go. So nothing waits for the lock, and a co-hosted plugin's
/// publication, which Zenoh delivers to the same session on the publishing thread, never
/// re-enters it.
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
                let Shared { cores, error } = &mut *g;
                let mut pass = false;
                for c in cores.iter_mut() {
                    match c.pump() {
                        Ok(p) => pass |= p,
                        Err(e) => {
                            *error = Some(e);
                            return progressed;
                        }
                    }
                }
                if pass && cores.len() > 1 {
                    // One member's output may complete another's inputs: pass again.
                    self.dirty.store(true, Ordering::SeqCst);
                }
                progressed |= pass;
            }
            drop(g);
            if !self.dirty.load(Ordering::SeqCst) {
                return progressed;
            }
        }
    }
}

/// Runs plugin `kind` on `bus` until `stop` is set: [`run_group`] with one member.
pub fn run_peer(
    kind: PluginKind,
    bus: &Bus,
    config: &SimConfig,
    opts: &PeerOptions,
    stop: &AtomicBool,
) -> Result<PeerReport, BusError> {
    run_group(&PeerGroup::from(kind), bus, config, opts, stop)
}

/// Runs the plugins of `group` on `bus` until `stop` is set. Declares `@alive/<name>` for each
/// once subscribed, `@ready/<name>` once everyone in `opts.wait_for` is alive.
///
/// On transports that notify from their I/O threads (Zenoh), the plugins step and publish
/// right on the thread that delivered the last input ([`Bus::with_hook`]): one thread
/// hand-over less per hop of the tick. The peer's own thread then only watches for the master
/// and `stop`.
pub fn run_group(
    group: &PeerGroup,
    bus: &Bus,
    config: &SimConfig,
    opts: &PeerOptions,
    stop: &AtomicBool,
) -> Result<PeerReport, BusError> {
    let host: Arc<Host> = Arc::default();
    let weak = Arc::downgrade(&host);
    let inline = bus.with_hook(move || {
        if let Some(host) = weak.upgrade() {
            host.kick();
        }
    });
    let data_bus = inline.as_ref().unwrap_or(bus);
    let cores = group
        .kinds()
        .iter()
        .map(|&k| Core::new(k, data_bus, config, opts))
        .collect::<Result<Vec<_>, _>>()?;
    host.lock().cores = cores;
    let name = group.name();

    let mut master_watch = opts
        .exit_without_master
        .then(|| bus.presence(false))
        .transpose()?;
    let mut tokens: Vec<Token> = Vec::new();
    let mut acks = Vec::new();
    for k in group.kinds() {
        tokens.push(bus.alive_token(k.name())?);
        acks.push(bus.acknowledge(k.name())?);
    }
    let names: Vec<&str> = opts.wait_for.iter().map(String::as_str).collect();
    bus.wait_for(&names, false, opts.ready_timeout)?;
    for k in group.kinds() {
        tokens.push(bus.ready_token(k.name())?);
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
                next_master_check = std::time::Instant::now() + Duration::from_millis(500);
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
            idle.reset();
            continue;
        }
        // Inline: arrivals run the hook, not this thread; the wait only bounds the checks.
        data_bus.wait(epoch, Duration::from_millis(50), &mut idle);
    };
    // Dropped here, on this thread, not on a transport thread running the hook.
    let cores = std::mem::take(&mut host.lock().cores);
    drop(acks);
    drop(tokens);
    result?;
    let mut report = PeerReport::default();
    for c in cores {
        report.add(&c.finish());
    }
    Ok(report)
}

/// The one output channel of a peer, with its batch under construction.
enum Outputs {
    Pose(crate::bus::Publisher<Pose>, Vec<Pose>),
    Truth(crate::bus::Publisher<ObstacleTruth>, Vec<ObstacleTruth>),
    Frame(crate::bus::Publisher<SonarFrame>, Vec<SonarFrame>),
    Ratings(crate::bus::Publisher<CpmRatings>, Vec<CpmRatings>),
    Reward(crate::bus::Publisher<RewardMsg>, Vec<RewardMsg>),
    Obs(crate::bus::Publisher<ObservationMsg>, Vec<ObservationMsg>),
}

impl Outputs {
    fn new(kind: PluginKind, bus: &Bus, sonar_channel: &str) -> Result<Self, BusError> {
        Ok(match kind {
            PluginKind::Vehicle => Outputs::Pose(bus.publisher()?, Vec::new()),
            PluginKind::Obstacles => Outputs::Truth(bus.publisher()?, Vec::new()),
            PluginKind::Sonar => {
                Outputs::Frame(bus.publisher_on(sonar_channel, Qos::Reliable)?, Vec::new())
            }
            PluginKind::Cpm => Outputs::Ratings(bus.publisher()?, Vec::new()),
            PluginKind::Reward => Outputs::Reward(bus.publisher()?, Vec::new()),
            PluginKind::Observation => Outputs::Obs(bus.publisher()?, Vec::new()),
        })
    }

    fn publish(&mut self) -> Result<(), BusError> {
        match self {
            Outputs::Pose(p, v) => p.publish(Batch::new(std::mem::take(v))),
            Outputs::Truth(p, v) => p.publish(Batch::new(std::mem::take(v))),
            Outputs::Frame(p, v) => p.publish(Batch::new(std::mem::take(v))),
            Outputs::Ratings(p, v) => p.publish(Batch::new(std::mem::take(v))),
            Outputs::Reward(p, v) => p.publish(Batch::new(std::mem::take(v))),
            Outputs::Obs(p, v) => p.publish(Batch::new(std::mem::take(v))),
        }
    }

    fn republish(&mut self) -> Result<(), BusError> {
        match self {
            Outputs::Pose(p, _) => p.republish(),
            Outputs::Truth(p, _) => p.republish(),
            Outputs::Frame(p, _) => p.republish(),
            Outputs::Ratings(p, _) => p.republish(),
            Outputs::Reward(p, _) => p.republish(),
            Outputs::Obs(p, _) => p.republish(),
        }
    }

    fn clear(&mut self) {
        match self {
            Outputs::Pose(_, v) => v.clear(),
            Outputs::Truth(_, v) => v.clear(),
            Outputs::Frame(_, v) => v.clear(),
            Outputs::Ratings(_, v) => v.clear(),
            Outputs::Reward(_, v) => v.clear(),
            Outputs::Obs(_, v) => v.clear(),
        }
    }
}

/// A control batch fits the plugin's state: steps follow the last tick of the same episode,
/// resets start a later episode at tick 0. Checked on arrival, so a stray control never
/// displaces the master's.
fn check_control(states: &HashMap<u32, (State, Stamp)>, c: &Batch<Control>) -> Result<(), String> {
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
            (ControlKind::Step, Some(l)) if l.episode == s.episode && l.tick + 1 == s.tick => {}
            (ControlKind::Step, Some(l)) => {
                return Err(format!("env {} step to {:?} after {:?}", s.env, s, l))
            }
            (ControlKind::Step, None) => {
                return Err(format!("env {} stepped before its reset", s.env))
            }
            (ControlKind::Close, _) => {}
        }
    }
    Ok(())
}

/// Steps the plugin for every item of control batch `c`, mirroring [`crate::sim::Sim`].
#[allow(clippy::too_many_arguments)]
fn step_plugin(
    kind: PluginKind,
    config: &SimConfig,
    states: &mut HashMap<u32, (State, Stamp)>,
    c: &Batch<Control>,
    acts: Option<&Batch<ActionMsg>>,
    poses: Option<&Batch<Pose>>,
    truths: Option<&Batch<ObstacleTruth>>,
    frames: Option<&Batch<SonarFrame>>,
    rates: Option<&Batch<CpmRatings>>,
    out: &mut Outputs,
) -> Result<(), String> {
    check_control(states, c)?;
    let mut a_iter = acts.map(|b| b.items.iter());
    for (k, item) in c.items.iter().enumerate() {
        let s = item.stamp;
        if item.kind == ControlKind::Close {
            states.remove(&s.env);
            continue;
        }
        let reset = item.kind == ControlKind::Reset;
        let entry = states
            .entry(s.env)
            .or_insert_with(|| (new_state(kind, config), s));
        entry.1 = s;
        let pose = poses.map(|b| &b.items[k]);
        let truth = truths.map(|b| &b.items[k]);
        let frame = frames.map(|b| &b.items[k]);
        let rating = rates.map(|b| &b.items[k]);
        match (&mut entry.0, &mut *out) {
            (State::Vehicle(v), Outputs::Pose(_, o)) => {
                if reset {
                    o.push(v.reset(s));
                } else {
                    let a = a_iter
                        .as_mut()
                        .and_then(|i| i.next())
                        .ok_or("missing action")?;
                    o.push(v.step(s, Action::from_index(a.action).ok_or("bad action")?));
                }
            }
            (State::Obstacles(ob), Outputs::Truth(_, o)) => o.push(if reset {
                ob.reset(s, item.seed)
            } else {
                ob.step(s)
            }),
            (State::Sonar(so), Outputs::Frame(_, o)) => {
                if reset {
                    so.reset(item.seed);
                }
                o.push(so.step(pose.ok_or("no pose")?, truth.ok_or("no truth")?));
            }
            (State::Cpm(cp), Outputs::Ratings(_, o)) => {
                if reset {
                    cp.reset();
                }
                o.push(cp.step(pose.ok_or("no pose")?, frame.ok_or("no frame")?));
            }
            (State::Reward(r), Outputs::Reward(_, o)) => {
                if reset {
                    r.reset(pose.ok_or("no pose")?);
                } else {
                    o.push(r.step(
                        pose.ok_or("no pose")?,
                        truth.ok_or("no truth")?,
                        rating.ok_or("no ratings")?,
                    ));
                }
            }
            (State::Observation(ob), Outputs::Obs(_, o)) => o.push(ob.step(
                pose.ok_or("no pose")?,
                frame.ok_or("no frame")?,
                rating.ok_or("no ratings")?,
            )),
            _ => unreachable!("state and output are made for the same plugin"),
        }
    }
    Ok(())
}

/// A peer running on its own thread (tests, `auv run` without spawned processes).
pub struct PeerThread {
    pub group: PeerGroup,
    thread: StoppableThread<Result<PeerReport, BusError>>,
}

impl PeerThread {
    pub fn spawn(group: PeerGroup, bus: Bus, config: SimConfig, opts: PeerOptions) -> Self {
        let g = group.clone();
        let thread = StoppableThread::spawn(format!("peer-{}", group.name()), move |stop| {
            run_group(&g, &bus, &config, &opts, stop)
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
