//! Plugin peers: pure plugins of [`auv_plugins`] hosted on the bus, unchanged.
//!
//! A peer hosts one plugin, or a [`PeerGroup`] of them, for every environment of the batch.
//! Per tick each plugin waits for its input batches carrying the same stamps, steps once per
//! environment exactly as [`crate::sim::Sim`] does, and publishes one output batch.
//! - The sources (vehicle, obstacles, sonar) take the tick from the master's `control` batch,
//!   which carries the reset seeds. The others (CPM, reward, observation) take it from the
//!   stamps of their inputs; a stamp at tick 0 is a reset. So `control` reaches only the
//!   peers that need it, and those on the critical path get it sooner.
//! - Inputs with other stamps are held back (they may belong to the next tick) and dropped
//!   once a newer tick supersedes them. Bad payloads are dropped by the subscribers.
//! - Plugins of one group hand their batches to each other in memory and publish them for
//!   everyone else, the next hop's inputs first. The group declares one token per plugin, so
//!   the master and the other peers cannot tell a group from separate peers.
//! - On Zenoh a peer steps on the Zenoh thread that delivered the input completing the tick
//!   ([`run_group`]).
//!
//! The plugins run in parallel wherever the data flow allows: vehicle and obstacles on
//! `control`, then sonar, then CPM, then reward and observation. Its critical path is 5 hops
//! with one plugin per peer, 4 in the [`layouts::SIM_GROUP`] layout.

use crate::bus::{stamps, Backoff, Bus, BusError, DropCounts, DropLog, Qos, Subscriber, Token};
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

    /// Plugins that read `control` (for the seeds of resets and the action's tick). The others
    /// (CPM, reward, observation) are driven by their inputs alone: a tick is a reset where its
    /// stamp's tick is 0. So the master's control goes to fewer peers, and the ones on the
    /// critical path get it sooner.
    pub fn reads_control(self) -> bool {
        matches!(
            self,
            PluginKind::Vehicle | PluginKind::Obstacles | PluginKind::Sonar
        )
    }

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

/// How long a peer goes without work before it checks that its master is still there (a
/// read of presence lists every node on the host on iceoryx2).
const MASTER_CHECK: Duration = Duration::from_millis(500);

/// Input batches of one channel waiting for their tick.
struct Inbox<T: Message> {
    /// `None` when a co-hosted plugin produces the channel: its batches are handed over in
    /// memory ([`Core::feed`]), and the bus's copy is not subscribed to.
    sub: Option<Subscriber<T>>,
    /// Drops of a co-hosted channel (a subscriber counts its own).
    log: DropLog,
    pending: VecDeque<Batch<T>>,
}

impl<T: Message> Inbox<T> {
    fn new(bus: &Bus) -> Result<Self, BusError> {
        Ok(Self::of(Some(bus.subscriber::<T>()?)))
    }

    fn of(sub: Option<Subscriber<T>>) -> Self {
        Self {
            sub,
            log: DropLog::default(),
            pending: VecDeque::new(),
        }
    }

    /// Subscribed on `bus` unless `local` (a co-hosted plugin produces the channel).
    fn on(bus: &Bus, channel: &str, local: bool) -> Result<Self, BusError> {
        Ok(Self::of(if local {
            None
        } else {
            Some(bus.subscriber_on::<T>(channel, Qos::for_channel(channel))?)
        }))
    }

    fn note_duplicate(&mut self) {
        match self.sub.as_mut() {
            Some(s) => s.note_duplicate(),
            None => self.log.duplicate(T::CHANNEL),
        }
    }

    fn note_wrong_stamp(&mut self, detail: &str) {
        match self.sub.as_mut() {
            Some(s) => s.note_wrong_stamp(detail),
            None => self.log.wrong_stamp(T::CHANNEL, detail),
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
    fn push(&mut self, b: Batch<T>) {
        self.pending.push_back(b);
        if self.pending.len() > 16 {
            self.pending.pop_front();
            self.note_wrong_stamp("too many batches ahead of their tick");
        }
    }

    /// Removes and returns the batch whose stamps are `want`; older mismatching ones are dropped.
    fn take(&mut self, want: &[Stamp], done: &[Stamp]) -> Option<Batch<T>> {
        let pos = self.pending.iter().position(|b| stamps(b) == want)?;
        for b in self.pending.drain(..pos).collect::<Vec<_>>() {
            let s = stamps(&b);
            if s == done {
                self.note_duplicate();
            } else {
                self.note_wrong_stamp(&format!(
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
                self.note_duplicate();
            } else {
                self.note_wrong_stamp("batch matches no tick");
            }
        }
    }
}

/// True when `inbox` is absent or holds a batch with exactly these stamps.
fn holds<T: Message>(inbox: &Option<Inbox<T>>, s: &[Stamp]) -> bool {
    inbox
        .as_ref()
        .is_none_or(|a| a.pending.iter().any(|b| stamps(b) == s))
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
    /// `None` for plugins driven by their inputs ([`PluginKind::reads_control`]).
    control: Option<Inbox<Control>>,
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
    /// The output of the tick just stepped, for the host to hand to co-hosted plugins and
    /// publish ([`pass`]).
    staged: Option<Produced>,
    /// An input arrived since the last look (by bus or from a co-hosted plugin).
    fresh: bool,
}

impl Core {
    /// `kind`'s core; inputs produced by a plugin in `co_hosted` come in memory, not by bus.
    fn new(
        kind: PluginKind,
        bus: &Bus,
        config: &SimConfig,
        opts: &PeerOptions,
        co_hosted: &[PluginKind],
    ) -> Result<Self, BusError> {
        use auv_schemas::keys;
        let local = |producer: PluginKind| co_hosted.contains(&producer);
        // Filled by the host from its one subscription ([`Shared::control`]).
        let control = kind.reads_control().then(|| Inbox::of(None));
        let action = (kind == PluginKind::Vehicle)
            .then(|| Inbox::<ActionMsg>::new(bus))
            .transpose()?;
        let needs_pose = matches!(
            kind,
            PluginKind::Sonar | PluginKind::Cpm | PluginKind::Reward | PluginKind::Observation
        );
        let pose = needs_pose
            .then(|| Inbox::<Pose>::on(bus, keys::POSE, local(PluginKind::Vehicle)))
            .transpose()?;
        let truth = matches!(kind, PluginKind::Sonar | PluginKind::Reward)
            .then(|| Inbox::<ObstacleTruth>::on(bus, keys::TRUTH, local(PluginKind::Obstacles)))
            .transpose()?;
        let frame = matches!(kind, PluginKind::Cpm | PluginKind::Observation)
            .then(|| Inbox::<SonarFrame>::on(bus, &opts.sonar_channel, local(PluginKind::Sonar)))
            .transpose()?;
        let ratings = matches!(kind, PluginKind::Reward | PluginKind::Observation)
            .then(|| Inbox::<CpmRatings>::on(bus, keys::CPM, local(PluginKind::Cpm)))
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

    fn pump_once(&mut self) -> Result<bool, BusError> {
        let kind = self.kind;
        fn poll<T: Message>(inbox: &mut Option<Inbox<T>>) -> Result<bool, BusError> {
            inbox.as_mut().map_or(Ok(false), Inbox::poll)
        }
        self.fresh |= poll(&mut self.control)?;
        self.fresh |= poll(&mut self.action)?;
        self.fresh |= poll(&mut self.pose)?;
        self.fresh |= poll(&mut self.truth)?;
        self.fresh |= poll(&mut self.frame)?;
        self.fresh |= poll(&mut self.ratings)?;
        match self.control.as_mut() {
            Some(control) => {
                // The master sends tick t+1 only after all outputs of t: a newer control means
                // the older one was abandoned (peer loss), so only the newest counts.
                while let Some(c) = control.pending.pop_front() {
                    let s = stamps(&c);
                    if s == self.done {
                        // The master re-sends a control whose outputs it lacks (the first tick
                        // after readiness, see `crate::master`): answer with the same outputs.
                        control.note_duplicate();
                        if self.answered {
                            self.out.republish()?;
                        }
                        continue;
                    }
                    if let Err(why) = check_control(&self.states, &c) {
                        control.note_wrong_stamp(&why);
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
            }
            // Nothing new, nothing to derive: spinning peers do not re-scan their inboxes.
            None if std::mem::take(&mut self.fresh) => self.derive_control()?,
            None => {}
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
        let ready = holds(&self.action, &steps)
            && holds(&self.pose, &all)
            && holds(&self.truth, &all)
            && holds(&self.frame, &all)
            && holds(&self.ratings, &all);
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
                self.staged = Some(self.out.take());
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

    /// A control batch from the host's subscription, if this plugin reads control.
    fn feed_control(&mut self, b: &Batch<Control>) {
        if let Some(i) = self.control.as_mut() {
            i.push(b.clone());
            self.fresh = true;
        }
    }

    /// Hands a co-hosted plugin's output to the inbox waiting for it in memory, if any.
    fn feed(&mut self, p: &Produced) {
        fn give<T: Message>(inbox: &mut Option<Inbox<T>>, b: &Batch<T>) -> bool {
            match inbox.as_mut().filter(|i| i.sub.is_none()) {
                Some(i) => {
                    i.push(b.clone());
                    true
                }
                None => false,
            }
        }
        self.fresh |= match p {
            Produced::Pose(b) => give(&mut self.pose, b),
            Produced::Truth(b) => give(&mut self.truth, b),
            Produced::Frame(b) => give(&mut self.frame, b),
            Produced::Ratings(b) => give(&mut self.ratings, b),
            Produced::Reward(_) | Produced::Obs(_) => false,
        };
    }

    /// The tick of a plugin driven by its inputs: the newest pose batch whose stamps every other
    /// input has too. Repeats of the last tick are answered again (the master re-sends the
    /// first round after readiness, and the sources repeat their outputs); batches out of
    /// sequence are dropped.
    fn derive_control(&mut self) -> Result<(), BusError> {
        let pose = self
            .pose
            .as_mut()
            .expect("every input-driven plugin reads the pose");
        let mut i = 0;
        while i < pose.pending.len() {
            let s = stamps(&pose.pending[i]);
            if s == self.done {
                pose.pending.remove(i);
                pose.note_duplicate();
                if self.answered {
                    self.out.republish()?;
                }
                continue;
            }
            if let Err(why) = check_control(&self.states, &control_of(&s)) {
                pose.pending.remove(i);
                pose.note_wrong_stamp(&why);
                continue;
            }
            i += 1;
        }
        self.current = None;
        for b in pose.pending.iter().rev() {
            let s = stamps(b);
            let complete =
                holds(&self.truth, &s) && holds(&self.frame, &s) && holds(&self.ratings, &s);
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
        for d in [
            self.control.map(|a| a.drops()),
            self.action.map(|a| a.drops()),
            self.pose.map(|a| a.drops()),
            self.truth.map(|a| a.drops()),
            self.frame.map(|a| a.drops()),
            self.ratings.map(|a| a.drops()),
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

/// One pass over a peer's plugins: hands out the arrived control batches, steps every plugin
/// whose inputs are complete, gives each output to the other members and publishes it.
/// True when a plugin stepped.
fn pass(cores: &mut [Core], control: &mut Option<Subscriber<Control>>) -> Result<bool, BusError> {
    if let Some(sub) = control.as_mut() {
        while let Some(b) = sub.try_recv()? {
            cores.iter_mut().for_each(|c| c.feed_control(&b));
        }
    }
    let mut stepped = false;
    let mut out: Vec<(usize, Produced)> = Vec::new();
    for i in 0..cores.len() {
        stepped |= cores[i].pump()?;
        if let Some(p) = cores[i].staged.take() {
            for (j, c) in cores.iter_mut().enumerate() {
                if j != i {
                    c.feed(&p);
                }
            }
            out.push((i, p));
        }
    }
    // The next hop's inputs first: the sonar frame and the pose feed the CPM.
    out.sort_by_key(|(_, p)| p.rank());
    for (i, p) in out {
        cores[i].out.publish(p)?;
    }
    Ok(stepped)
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
        .map(|&k| Core::new(k, data_bus, config, opts, group.kinds()))
        .collect::<Result<Vec<_>, _>>()?;
    let control = group
        .kinds()
        .iter()
        .any(|k| k.reads_control())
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

/// One output batch of a plugin, on its way to co-hosted plugins and the bus.
enum Produced {
    Pose(Batch<Pose>),
    Truth(Batch<ObstacleTruth>),
    Frame(Batch<SonarFrame>),
    Ratings(Batch<CpmRatings>),
    Reward(Batch<RewardMsg>),
    Obs(Batch<ObservationMsg>),
}

impl Produced {
    /// Publication order within a pass: what the next hop (the CPM) waits for goes first.
    fn rank(&self) -> u8 {
        match self {
            Produced::Frame(_) => 0,
            Produced::Pose(_) => 1,
            Produced::Ratings(_) => 2,
            Produced::Truth(_) => 3,
            Produced::Reward(_) => 4,
            Produced::Obs(_) => 5,
        }
    }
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

    /// The batch of the tick just stepped.
    fn take(&mut self) -> Produced {
        fn batch<T: Message>(v: &mut Vec<T>) -> Batch<T> {
            Batch::new(std::mem::take(v))
        }
        match self {
            Outputs::Pose(_, v) => Produced::Pose(batch(v)),
            Outputs::Truth(_, v) => Produced::Truth(batch(v)),
            Outputs::Frame(_, v) => Produced::Frame(batch(v)),
            Outputs::Ratings(_, v) => Produced::Ratings(batch(v)),
            Outputs::Reward(_, v) => Produced::Reward(batch(v)),
            Outputs::Obs(_, v) => Produced::Obs(batch(v)),
        }
    }

    fn publish(&mut self, p: Produced) -> Result<(), BusError> {
        match (self, p) {
            (Outputs::Pose(p, _), Produced::Pose(b)) => p.publish(b),
            (Outputs::Truth(p, _), Produced::Truth(b)) => p.publish(b),
            (Outputs::Frame(p, _), Produced::Frame(b)) => p.publish(b),
            (Outputs::Ratings(p, _), Produced::Ratings(b)) => p.publish(b),
            (Outputs::Reward(p, _), Produced::Reward(b)) => p.publish(b),
            (Outputs::Obs(p, _), Produced::Obs(b)) => p.publish(b),
            _ => unreachable!("a plugin publishes only what it produces"),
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
