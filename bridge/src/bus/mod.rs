//! # The co-simulation bus: a user guide
//!
//! The plugins of one environment (vehicle, obstacles, sonar, CPM, reward, observation) can run
//! as separate **peers** exchanging the `auv-schemas` messages on a bus, with the master
//! ([`crate::master::BusEnv`], a [`crate::VecEnv`]) driving them in lockstep. The plugins are
//! the same pure structs as in-process; only their hosting changes ([`crate::peer`]).
//!
//! ```text
//! auv run --bus zenoh --scene random --seed 7 --json      # spawns six `auv plugin` processes
//! auv run --bus iceoryx2 --seed 7 --json                  # same JSON as plain `auv run`
//! auv run --bus zenoh --peers sim-group --seed 7 --json   # 4 peers: vehicle+obstacles+sonar in one
//! auv plugin vehicle+obstacles+sonar --bus iceoryx2       # a group of plugins as one peer
//! auv plugin sonar --bus zenoh --sim s1 --connect tcp/127.0.0.1:7447   # one peer by hand
//! auv run --bus zenoh --sim s1 --listen tcp/127.0.0.1:7447 --join      # ... and its master
//! auv run --seed 7 --record run.mcap                      # MCAP recording of every batch
//! auv replay run.mcap --sonar-only --bus zenoh ...        # recorded frames as the "sonar"
//! auv bench bus --json                                    # tick latency vs raw round trip
//! auv agent --policy greedy --bus zenoh --listen tcp/127.0.0.1:7450 --no-gossip   # the agent as a peer
//! auv run --bus zenoh --agent external --connect tcp/127.0.0.1:7450 --json        # ... and its master
//! ```
//! (`auv-peer` offers `plugin`, `run`, `replay`, `agent` (scripted) and `bench bus` without
//! libtorch.)
//!
//! **Agent peer** ([`crate::agent`]): with `--agent external` the master does not run the
//! policy; an `agent` peer answers every `control` batch with the `action` batch the vehicle
//! uses, and its loss aborts the tick like a plugin's.
//!
//! **Lockstep.** Per tick the master publishes `action` and `control` batches (one item per
//! environment, stamped `(env, episode, tick)`), and collects one output batch per plugin
//! with exactly those stamps. Only the sources (vehicle, obstacles, sonar) read `control`;
//! the CPM, reward and observation follow the stamps of their inputs ([`crate::peer`]). A missing output fails the tick after `tick_timeout` with an
//! error naming the peer and key; a peer whose liveliness token goes aborts the tick at once
//! ([`crate::master::MasterError::PeerLost`]). [`crate::master::run_episodes_resilient`]
//! drops the aborted episodes (never counted, never returned) and re-runs them once the peer
//! is back. The same seeds give bit-identical trajectories on every transport. On Zenoh a
//! plugin peer steps on the thread that delivered its last input ([`Bus::with_hook`]), so a
//! hop of the tick costs no hand-over to a waiting thread. The master takes the outputs as
//! they arrive, so decoding the early ones overlaps the later plugins' work.
//!
//! **Layouts** (`--peers`): which plugins share a peer process. `per-plugin` (the default)
//! gives six peers and a 5-hop critical path; `sim-group`
//! (`vehicle+obstacles+sonar,cpm,reward,observation`) gives four peers and 4 hops, and the
//! group is what a real vehicle replaces (with `--sonar external` it keeps vehicle and
//! obstacles). Any grouping that hosts each plugin once is accepted
//! ([`crate::peer::Layout`]); the trajectories are the same bit for bit.
//!
//! **Bad input** on any key (truncated or garbage CBOR, wrong schema version, NaN or
//! out-of-range fields, stamps of another tick or episode, duplicates) is dropped, counted in
//! [`DropCounts`] and logged once per kind and key. Nothing panics.
//!
//! **HIL** (`CosimOptions::external_sonar`, `auv plugin ... --sonar external`): the sonar
//! emulator is replaced by frames any process publishes on `auv/<sim>/sonar/frame` following
//! `schemas/schema.cddl` (see `docs/drivers.md`, `drivers/python`); [`crate::hil`] relays the
//! frame of each tick into the lockstep, and a tick without one follows the declared policy
//! (abort with `sensor_fault`, or hold the vehicle), never an empty or older frame.
//!
//! ## Transports
//!
//! A [`Bus`] carries batched, stamped schema messages ([`auv_schemas::Batch`]) on channels named
//! by [`auv_schemas::keys`]. Three transports implement [`Transport`]:
//!
//! | transport | module | payload | readiness and peer loss |
//! |---|---|---|---|
//! | in-process | [`inproc`] | the `Batch<T>` itself, behind an `Arc` (no serialisation) | token registry |
//! | Zenoh | [`zenoh_bus`] | CBOR on `auv/<sim>/<channel>` | liveliness tokens |
//! | iceoryx2 | [`iox`] | the compact layout ([`auv_schemas::compact`]) in a `[u8]` shared-memory slice; CBOR from other publishers is accepted too | iceoryx2 nodes named after the token |
//!
//! Typed access goes through [`Publisher`] and [`Subscriber`]. A subscriber never panics on bad
//! input: a payload that fails [`auv_schemas::decode`] is dropped, counted in [`DropCounts`] and
//! logged once per kind and key.
//!
//! Readiness is never a sleep: a peer declares `auv/<sim>/@alive/<name>` once its subscribers
//! exist, waits until it sees the tokens of everyone it talks to, then declares
//! `auv/<sim>/@ready/<name>` (see [`Presence`]). On Zenoh, declarations travel per link, so a
//! token seen by the master says nothing about what the other peers have taken in; every peer
//! therefore acknowledges each `@alive` token it sees with `auv/<sim>/@seen/<name>/<token>`
//! ([`Bus::acknowledge`]), and the master starts (or resumes after a re-spawn) only once every
//! peer has acknowledged every other ([`Bus::wait_seen`]): the subscriptions declared before a
//! token are then known to everyone. Under load a route was still seen to lag its acknowledged
//! token, so the first round after readiness also re-sends its inputs while outputs are missing
//! ([`crate::master::RESEND_FIRST`]); peers answer a repeated control with the same outputs.

pub mod any;
pub mod inproc;
pub mod iox;
pub mod zenoh_bus;

pub use any::{AnyBatch, AnyPublisher, AnySubscriber};
use auv_schemas::{decode, encode_compact_into, encode_into, Batch, DecodeError, Message, Stamp};
use serde::Serialize;
use std::any::Any;
use std::collections::BTreeSet;
use std::marker::PhantomData;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// Which transport carries the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BusKind {
    InProcess,
    Zenoh,
    Iceoryx2,
}

impl BusKind {
    pub fn name(self) -> &'static str {
        match self {
            BusKind::InProcess => "in-process",
            BusKind::Zenoh => "zenoh",
            BusKind::Iceoryx2 => "iceoryx2",
        }
    }
}

impl std::str::FromStr for BusKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "in-process" | "inprocess" | "inproc" => Ok(BusKind::InProcess),
            "zenoh" => Ok(BusKind::Zenoh),
            "iceoryx2" | "iox2" => Ok(BusKind::Iceoryx2),
            _ => Err(format!("unknown bus `{s}` (in-process, zenoh, iceoryx2)")),
        }
    }
}

/// Per-channel delivery policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Qos {
    /// Reliable, blocking on congestion, express (no batching delay), high priority: lockstep
    /// control, actions and rewards.
    Lockstep,
    /// Reliable and blocking, normal priority: the other plugin outputs.
    Reliable,
    /// Newest wins: the subscriber keeps only the latest sample and the publisher drops on
    /// congestion (external sonar frames).
    Newest,
}

impl Qos {
    /// The default policy of a channel.
    pub fn for_channel(channel: &str) -> Qos {
        use auv_schemas::keys::*;
        match channel {
            c if c == CONTROL || c == ACTION || c == REWARD => Qos::Lockstep,
            _ => Qos::Reliable,
        }
    }
}

/// Why a bus operation failed.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("cannot open the {transport} transport: {detail}")]
    Open {
        transport: &'static str,
        detail: String,
    },
    #[error("cannot declare `{key}` on {transport}: {detail}")]
    Declare {
        transport: &'static str,
        key: String,
        detail: String,
    },
    #[error("cannot send on `{key}`: {detail}")]
    Send { key: String, detail: String },
    #[error("cannot receive on `{key}`: {detail}")]
    Receive { key: String, detail: String },
    #[error("simulation name `{0}` is not usable in a key (letters, digits, - and _ only)")]
    BadSimName(String),
    #[error("timed out after {waited:?} waiting for {what}")]
    Timeout { what: String, waited: Duration },
    #[error("the tick graph cannot be hosted: {0}")]
    Graph(String),
    #[error(transparent)]
    World(Box<crate::world::WorldCheckError>),
}

impl From<crate::world::WorldCheckError> for BusError {
    fn from(e: crate::world::WorldCheckError) -> Self {
        match e {
            crate::world::WorldCheckError::Bus(b) => b,
            e => BusError::World(Box::new(e)),
        }
    }
}

/// A received payload: bytes from a wire transport, or the value itself in-process.
pub enum Payload {
    Bytes(Vec<u8>),
    Value(Arc<dyn Any + Send + Sync>),
}

/// Wakes a thread waiting on several subscribers at once, or, with a hook
/// ([`Bus::with_hook`]), runs the hook on the notifying thread instead.
#[derive(Default)]
pub struct Signal {
    epoch: Mutex<u64>,
    cv: Condvar,
    hook: Option<Box<dyn Fn() + Send + Sync>>,
}

impl Signal {
    pub fn notify(&self) {
        if let Some(h) = &self.hook {
            h();
            return;
        }
        let mut e = self.epoch.lock().unwrap_or_else(|p| p.into_inner());
        *e = e.wrapping_add(1);
        self.cv.notify_all();
    }

    pub fn epoch(&self) -> u64 {
        *self.epoch.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Waits until the epoch differs from `seen` or `timeout` passes.
    pub fn wait(&self, seen: u64, timeout: Duration) {
        let guard = self.epoch.lock().unwrap_or_else(|p| p.into_inner());
        let _ = self.cv.wait_timeout_while(guard, timeout, |e| *e == seen);
    }
}

/// Raw sending side of one key.
pub trait RawPublisher: Send {
    fn put_bytes(&mut self, bytes: &[u8]) -> Result<(), BusError>;
    /// In-process transports take the value itself; others never see this call.
    fn put_value(&mut self, _value: Arc<dyn Any + Send + Sync>) -> Result<(), BusError> {
        unreachable!("only value-carrying transports receive values")
    }
}

/// Raw receiving side of one key. Arrivals notify the [`Signal`] it was created with (except
/// on polled transports, see [`Transport::polled`]).
pub trait RawSubscriber: Send {
    fn try_recv(&mut self) -> Result<Option<Payload>, BusError>;
    /// Samples dropped since the last call because their key expression was not exactly this
    /// subscriber's key (a put on a wildcard such as `auv/<sim>/*` matches a subscription
    /// without naming its key), with the first such key. Transports whose keys cannot hold
    /// wildcards never drop any.
    fn take_foreign(&mut self) -> Option<(u64, String)> {
        None
    }
}

/// Which tokens under a prefix are alive now.
pub trait Presence: Send {
    /// The full keys of the live tokens under the prefix.
    fn alive(&mut self) -> Result<BTreeSet<String>, BusError>;
}

/// A declared token; dropping it withdraws it.
pub type Token = Box<dyn Any + Send>;

/// One transport. Implementations: [`inproc::InProcess`], [`zenoh_bus::ZenohTransport`],
/// [`iox::Iceoryx2Transport`].
pub trait Transport: Send + Sync {
    fn kind(&self) -> BusKind;
    /// True when payloads travel as values, without serialisation.
    fn carries_values(&self) -> bool {
        false
    }
    /// True when arrivals do not notify and waiting means polling.
    fn polled(&self) -> bool {
        false
    }
    /// Polled transports that can still block until an arrival on one of the subscribers made
    /// with `signal` (or `timeout`): true when they did, false to fall back to polling.
    fn wait(&self, _signal: &Arc<Signal>, _timeout: Duration) -> bool {
        false
    }
    /// True when this crate's publishers send the compact binary layout
    /// ([`auv_schemas::compact`]) instead of CBOR; subscribers accept both.
    fn compact(&self) -> bool {
        false
    }
    /// True when arrivals are notified from the transport's own I/O threads, outside any lock
    /// of the transport, so that a subscriber may do its work there ([`Bus::with_hook`]): a
    /// peer then steps and publishes on the thread that received its last input, without a
    /// hand-over to a waiting thread (Zenoh; in process, the publishing thread).
    fn notifies_from_io_threads(&self) -> bool {
        false
    }
    /// True when declarations travel per link, so that a token can be seen by one peer
    /// before another peer knows the subscriptions declared ahead of it (Zenoh). Peers then
    /// acknowledge every token they see ([`Bus::acknowledge`]) and the master waits for those
    /// acknowledgements ([`Bus::wait_seen`]).
    fn declarations_per_link(&self) -> bool {
        false
    }
    fn publisher(&self, key: &str, qos: Qos) -> Result<Box<dyn RawPublisher>, BusError>;
    fn subscriber(
        &self,
        key: &str,
        qos: Qos,
        signal: Arc<Signal>,
    ) -> Result<Box<dyn RawSubscriber>, BusError>;
    fn declare_token(&self, key: &str) -> Result<Token, BusError>;
    /// Answers every [`Transport::fetch`] of `key` with `bytes` until the token is dropped
    /// (Zenoh: a queryable; iceoryx2: a service whose history holds the value).
    fn serve(&self, key: &str, bytes: Vec<u8>) -> Result<Token, BusError>;
    /// The bytes served on `key`, waiting up to `timeout` for a server to answer; `None`
    /// when none did.
    fn fetch(&self, key: &str, timeout: Duration) -> Result<Option<Vec<u8>>, BusError>;
    /// Watches the tokens whose keys start with `prefix` (which ends with `/`).
    fn presence(&self, prefix: &str, signal: Arc<Signal>) -> Result<Box<dyn Presence>, BusError>;
}

/// Opens a transport of `kind` with default options (Zenoh: peer on loopback, see
/// [`zenoh_bus::ZenohOptions`]).
pub fn open_transport(
    kind: BusKind,
    zenoh: &zenoh_bus::ZenohOptions,
) -> Result<Arc<dyn Transport>, BusError> {
    Ok(match kind {
        BusKind::InProcess => Arc::new(inproc::InProcess::new()),
        BusKind::Zenoh => Arc::new(zenoh_bus::ZenohTransport::open(zenoh)?),
        BusKind::Iceoryx2 => Arc::new(iox::Iceoryx2Transport::open()?),
    })
}

/// Bad input dropped by a subscriber or the lockstep logic, by kind.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct DropCounts {
    pub truncated: u64,
    pub malformed: u64,
    pub wrong_version: u64,
    pub non_finite: u64,
    pub out_of_range: u64,
    /// A batch whose stamps are not those of the tick being assembled.
    pub wrong_stamp: u64,
    /// A batch already consumed.
    pub duplicate: u64,
    /// A sample whose key expression was not the subscriber's own key: a put on a wildcard
    /// (`auv/<sim>/*`, `auv/**`) that matched the subscription.
    pub wrong_key: u64,
}

impl DropCounts {
    /// True when nothing was dropped (reports leave the counts out then).
    pub fn is_zero(&self) -> bool {
        self.total() == 0
    }

    pub fn total(&self) -> u64 {
        self.truncated
            + self.malformed
            + self.wrong_version
            + self.non_finite
            + self.out_of_range
            + self.wrong_stamp
            + self.duplicate
            + self.wrong_key
    }

    pub fn add(&mut self, o: &DropCounts) {
        self.truncated += o.truncated;
        self.malformed += o.malformed;
        self.wrong_version += o.wrong_version;
        self.non_finite += o.non_finite;
        self.out_of_range += o.out_of_range;
        self.wrong_stamp += o.wrong_stamp;
        self.duplicate += o.duplicate;
        self.wrong_key += o.wrong_key;
    }
}

/// What a [`DropLog`] counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DropKind {
    Decode,
    WrongStamp,
    Duplicate,
}

/// Counts drops and logs the first of each kind per key.
#[derive(Debug, Default)]
pub struct DropLog {
    pub counts: DropCounts,
    logged: u8,
}

impl DropLog {
    fn once(&mut self, bit: u8, key: &str, what: &dyn std::fmt::Display) {
        if self.logged & (1 << bit) == 0 {
            self.logged |= 1 << bit;
            tracing::warn!(key, "dropped bad input: {what} (further drops of this kind on this key are only counted)");
        }
    }

    pub fn decode_error(&mut self, key: &str, e: &DecodeError) {
        let (slot, bit) = match e {
            DecodeError::Truncated(_) => (&mut self.counts.truncated, 0),
            DecodeError::Malformed(_) => (&mut self.counts.malformed, 1),
            DecodeError::WrongVersion { .. } => (&mut self.counts.wrong_version, 2),
            DecodeError::NonFinite { .. } => (&mut self.counts.non_finite, 3),
            DecodeError::OutOfRange { .. } => (&mut self.counts.out_of_range, 4),
        };
        *slot += 1;
        self.once(bit, key, e);
    }

    pub fn wrong_stamp(&mut self, key: &str, detail: &str) {
        self.counts.wrong_stamp += 1;
        self.once(5, key, &format!("wrong stamp: {detail}"));
    }

    pub fn duplicate(&mut self, key: &str) {
        self.counts.duplicate += 1;
        self.once(6, key, &"duplicate batch");
    }

    /// `n` samples put on `foreign` (a wildcard) that matched the subscription on `key`.
    pub fn wrong_key(&mut self, key: &str, n: u64, foreign: &str) {
        self.counts.wrong_key += n;
        self.once(
            7,
            key,
            &format!("sample put on `{foreign}`, not on this key"),
        );
    }
}

/// A handle on the bus of one simulation: typed publishers and subscribers, tokens, presence.
/// Cheap to clone; every clone shares the transport and the wake-up signal.
#[derive(Clone)]
pub struct Bus {
    transport: Arc<dyn Transport>,
    sim: String,
    signal: Arc<Signal>,
}

impl Bus {
    pub fn new(transport: Arc<dyn Transport>, sim: &str) -> Result<Self, BusError> {
        if !auv_schemas::keys::is_valid_sim_name(sim) {
            return Err(BusError::BadSimName(sim.into()));
        }
        Ok(Self {
            transport,
            sim: sim.into(),
            signal: Arc::new(Signal::default()),
        })
    }

    /// A handle sharing the transport but with its own wake-up signal (one per thread).
    pub fn fork(&self) -> Bus {
        Bus {
            transport: self.transport.clone(),
            sim: self.sim.clone(),
            signal: Arc::new(Signal::default()),
        }
    }

    /// A handle sharing the transport whose subscribers, on every arrival, run `hook` on the
    /// transport's thread instead of waking a waiting one. `None` unless the transport
    /// [notifies from its I/O threads](Transport::notifies_from_io_threads). The hook must not
    /// block for long; waits on this handle then only end by their timeouts.
    pub fn with_hook(&self, hook: impl Fn() + Send + Sync + 'static) -> Option<Bus> {
        self.transport.notifies_from_io_threads().then(|| Bus {
            transport: self.transport.clone(),
            sim: self.sim.clone(),
            signal: Arc::new(Signal {
                hook: Some(Box::new(hook)),
                ..Signal::default()
            }),
        })
    }

    pub fn sim(&self) -> &str {
        &self.sim
    }

    pub fn kind(&self) -> BusKind {
        self.transport.kind()
    }

    pub fn transport(&self) -> &Arc<dyn Transport> {
        &self.transport
    }

    pub fn key(&self, channel: &str) -> String {
        auv_schemas::keys::key(&self.sim, channel)
    }

    pub fn publisher<T: Message>(&self) -> Result<Publisher<T>, BusError> {
        self.publisher_with::<T>(Qos::for_channel(T::CHANNEL))
    }

    pub fn publisher_with<T: Message>(&self, qos: Qos) -> Result<Publisher<T>, BusError> {
        self.publisher_on(T::CHANNEL, qos)
    }

    /// Bytes on a channel, for drivers and bad-input tests (in-process: unsupported, the
    /// in-process bus never serialises).
    pub fn raw_publisher(&self, channel: &str) -> Result<Box<dyn RawPublisher>, BusError> {
        self.transport
            .publisher(&self.key(channel), Qos::for_channel(channel))
    }

    /// A publisher of `T` on another channel than `T::CHANNEL`.
    pub fn publisher_on<T: Message>(
        &self,
        channel: &str,
        qos: Qos,
    ) -> Result<Publisher<T>, BusError> {
        let key = self.key(channel);
        let raw = self.transport.publisher(&key, qos)?;
        Ok(Publisher {
            raw,
            key,
            values: self.transport.carries_values(),
            compact: self.transport.compact(),
            buf: Vec::new(),
            last_value: None,
            _t: PhantomData,
        })
    }

    /// A subscriber of `T` on another channel than `T::CHANNEL`.
    pub fn subscriber_on<T: Message>(
        &self,
        channel: &str,
        qos: Qos,
    ) -> Result<Subscriber<T>, BusError> {
        let key = self.key(channel);
        let raw = self.transport.subscriber(&key, qos, self.signal.clone())?;
        Ok(Subscriber {
            raw,
            key,
            log: DropLog::default(),
            _t: PhantomData,
        })
    }

    pub fn subscriber<T: Message>(&self) -> Result<Subscriber<T>, BusError> {
        self.subscriber_with::<T>(Qos::for_channel(T::CHANNEL))
    }

    pub fn subscriber_with<T: Message>(&self, qos: Qos) -> Result<Subscriber<T>, BusError> {
        let key = self.key(T::CHANNEL);
        let raw = self.transport.subscriber(&key, qos, self.signal.clone())?;
        Ok(Subscriber {
            raw,
            key,
            log: DropLog::default(),
            _t: PhantomData,
        })
    }

    /// Declares `auv/<sim>/@alive/<name>/<incarnation>`: a restarted peer is a new incarnation,
    /// so its predecessor's loss is seen even if the restart is quick. Tokens without the
    /// incarnation part (e.g. from a Python driver) count too.
    pub fn alive_token(&self, name: &str) -> Result<Token, BusError> {
        self.transport.declare_token(&format!(
            "{}/{}",
            auv_schemas::keys::alive(&self.sim, name),
            incarnation()
        ))
    }

    /// Declares `auv/<sim>/@ready/<name>/<incarnation>`.
    pub fn ready_token(&self, name: &str) -> Result<Token, BusError> {
        self.transport
            .declare_token(&format!("{}/{}", ready_key(&self.sim, name), incarnation()))
    }

    /// Acknowledges, on transports whose declarations travel per link, every `@alive` token
    /// this handle sees: `auv/<sim>/@seen/<me>/<name>/<incarnation>` exists while the token
    /// `auv/<sim>/@alive/<name>/<incarnation>` is visible here. A peer declares its
    /// subscriptions before its `@alive` token, on every link in that order, so an
    /// acknowledgement from `me` proves that `me` routes to `<name>`'s subscriptions. `None`
    /// elsewhere (in-process and iceoryx2 connect publishers to subscribers on send).
    pub fn acknowledge(&self, me: &str) -> Result<Option<Acknowledger>, BusError> {
        if !self.transport.declarations_per_link() {
            return Ok(None);
        }
        let bus = self.fork();
        let mut watch = bus.presence(false)?;
        // The first set of acknowledgements is declared before this returns.
        let mut acks = std::collections::BTreeMap::new();
        let prefix = format!("auv/{}/@seen/{me}/", self.sim);
        let me = me.to_string();
        let update = move |bus: &Bus,
                           watch: &mut PresenceWatch,
                           acks: &mut std::collections::BTreeMap<String, Token>|
              -> Result<(), BusError> {
            let now = watch.incarnations()?;
            acks.retain(|k, _| now.contains(k));
            for k in now {
                if k.split('/').next() != Some(me.as_str()) && !acks.contains_key(&k) {
                    let t = bus.transport.declare_token(&format!("{prefix}{k}"))?;
                    acks.insert(k, t);
                }
            }
            Ok(())
        };
        update(&bus, &mut watch, &mut acks)?;
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let signal = bus.signal.clone();
        let s = stop.clone();
        let handle = std::thread::Builder::new()
            .name("auv-acks".into())
            .spawn(move || {
                while !s.load(std::sync::atomic::Ordering::Relaxed) {
                    let epoch = bus.epoch();
                    if let Err(e) = update(&bus, &mut watch, &mut acks) {
                        tracing::warn!("acknowledging tokens: {e}");
                    }
                    // Woken by every token change and by `Acknowledger::drop`.
                    bus.signal.wait(epoch, Duration::from_secs(1));
                }
            })
            .map_err(|e| BusError::Open {
                transport: "acknowledger thread",
                detail: e.to_string(),
            })?;
        Ok(Some(Acknowledger {
            stop,
            signal,
            handle: Some(handle),
        }))
    }

    /// On transports whose declarations travel per link, waits until every peer in `names`
    /// acknowledges ([`Bus::acknowledge`]) every live `@alive` token of `names` and of
    /// `me` other than its own: then every subscription of each of them is known to every
    /// publisher among them. Returns at once elsewhere.
    pub fn wait_seen(&self, me: &str, names: &[&str], timeout: Duration) -> Result<(), BusError> {
        if !self.transport.declarations_per_link() {
            return Ok(());
        }
        let mut alive = self.presence(false)?;
        let mut seen = self.presence_under("@seen")?;
        let start = Instant::now();
        loop {
            let epoch = self.epoch();
            let live = alive.incarnations()?;
            let acks = seen.incarnations()?;
            let mut missing = Vec::new();
            for p in names {
                for k in &live {
                    let name = k.split('/').next().unwrap_or_default();
                    if name != *p
                        && (name == me || names.contains(&name))
                        && !acks.contains(&format!("{p}/{k}"))
                    {
                        missing.push(format!("{p} of {k}"));
                    }
                }
            }
            if missing.is_empty() {
                return Ok(());
            }
            let waited = start.elapsed();
            if waited >= timeout {
                return Err(BusError::Timeout {
                    what: format!("acknowledgements ({})", missing.join(", ")),
                    waited,
                });
            }
            self.signal
                .wait(epoch, (timeout - waited).min(Duration::from_millis(100)));
        }
    }

    /// Waits until `name` (an external driver) has an `@alive` token and, on transports whose
    /// declarations travel per link, every peer in `by` acknowledges that token
    /// ([`Bus::acknowledge`]): then each of them routes its outputs to the driver. The timeout
    /// error says which of the two is missing.
    pub fn wait_announced(
        &self,
        name: &str,
        by: &[&str],
        timeout: Duration,
    ) -> Result<(), BusError> {
        let mut alive = self.presence(false)?;
        let mut seen = if self.transport.declarations_per_link() {
            Some(self.presence_under("@seen")?)
        } else {
            None
        };
        let start = Instant::now();
        let mut idle = Backoff::default();
        loop {
            let epoch = self.epoch();
            let tokens: Vec<String> = alive
                .incarnations()?
                .into_iter()
                .filter(|k| k.split('/').next() == Some(name))
                .collect();
            let mut unacked: Vec<&str> = Vec::new();
            if let (false, Some(seen)) = (tokens.is_empty(), seen.as_mut()) {
                let acks = seen.incarnations()?;
                unacked = by
                    .iter()
                    .copied()
                    .filter(|p| !tokens.iter().any(|t| acks.contains(&format!("{p}/{t}"))))
                    .collect();
            }
            if !tokens.is_empty() && unacked.is_empty() {
                return Ok(());
            }
            let waited = start.elapsed();
            if waited >= timeout {
                let what = if tokens.is_empty() {
                    format!(
                        "its liveliness token auv/{}/@alive/{name} (none seen)",
                        self.sim
                    )
                } else {
                    format!(
                        "the peers of {} to see its token (only the master sees it: the driver \
                         has no link to them; connect it to them or to a router, or leave \
                         gossip scouting on in the driver)",
                        unacked.join(", ")
                    )
                };
                return Err(BusError::Timeout { what, waited });
            }
            let slice = Duration::from_millis(if self.transport.polled() { 5 } else { 100 });
            self.wait(epoch, slice.min(timeout - waited), &mut idle);
            if self.transport.polled() {
                std::thread::sleep(slice);
            }
        }
    }

    /// Watches the tokens under `auv/<sim>/<dir>/`.
    fn presence_under(&self, dir: &str) -> Result<PresenceWatch, BusError> {
        let prefix = format!("auv/{}/{dir}/", self.sim);
        let inner = self.transport.presence(&prefix, self.signal.clone())?;
        Ok(PresenceWatch { inner, prefix })
    }

    /// Watches `@alive` (`ready == false`) or `@ready` tokens; yields bare names.
    pub fn presence(&self, ready: bool) -> Result<PresenceWatch, BusError> {
        self.presence_under(if ready { "@ready" } else { "@alive" })
    }

    /// Blocks until something arrives on one of this handle's subscribers, or `timeout`.
    /// `epoch` comes from [`Bus::epoch`], read before the last poll.
    pub fn wait(&self, epoch: u64, timeout: Duration, idle: &mut Backoff) {
        if self.transport.polled() {
            idle.pause_or_block(timeout, |t| self.transport.wait(&self.signal, t));
        } else {
            self.signal.wait(epoch, timeout);
        }
    }

    pub fn epoch(&self) -> u64 {
        self.signal.epoch()
    }

    /// The wake-up signal of this handle, for raw subscribers.
    pub fn signal(&self) -> Arc<Signal> {
        self.signal.clone()
    }

    /// Waits until every name in `names` has a token (alive or ready), or fails after `timeout`.
    pub fn wait_for(&self, names: &[&str], ready: bool, timeout: Duration) -> Result<(), BusError> {
        let mut watch = self.presence(ready)?;
        let start = Instant::now();
        let mut idle = Backoff::default();
        loop {
            let epoch = self.epoch();
            let alive = watch.names()?;
            let missing: Vec<&str> = names
                .iter()
                .copied()
                .filter(|n| !alive.contains(*n))
                .collect();
            if missing.is_empty() {
                return Ok(());
            }
            let waited = start.elapsed();
            if waited >= timeout {
                let kind = if ready { "@ready" } else { "@alive" };
                return Err(BusError::Timeout {
                    what: format!("{kind} tokens of {}", missing.join(", ")),
                    waited,
                });
            }
            // Presence on polled transports is polled too; don't hammer it.
            let slice = if self.transport.polled() {
                Duration::from_millis(5)
            } else {
                Duration::from_millis(100)
            };
            self.wait(epoch, slice.min(timeout - waited), &mut idle);
            if self.transport.polled() {
                std::thread::sleep(slice);
            }
        }
    }
}

/// The acknowledgements of one peer ([`Bus::acknowledge`]); dropping it withdraws them.
pub struct Acknowledger {
    stop: Arc<std::sync::atomic::AtomicBool>,
    signal: Arc<Signal>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Acknowledger {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.signal.notify();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// A node fed from outside (HIL) publishes on `<channel>/lockstep` through its relay; its
/// own channel is then the input from the external source ([`crate::hil`]).
pub fn lockstep_channel(channel: &str) -> String {
    format!("{channel}{LOCKSTEP}")
}

/// The external source's channel of a relay's lockstep channel (itself for any other).
pub fn source_channel(channel: &str) -> &str {
    channel.strip_suffix(LOCKSTEP).unwrap_or(channel)
}

const LOCKSTEP: &str = "/lockstep";

pub fn ready_key(sim: &str, name: &str) -> String {
    format!("auv/{sim}/@ready/{name}")
}

/// Live tokens of a simulation, as bare names.
pub struct PresenceWatch {
    inner: Box<dyn Presence>,
    prefix: String,
}

impl PresenceWatch {
    /// Names with at least one live token.
    pub fn names(&mut self) -> Result<BTreeSet<String>, BusError> {
        Ok(self
            .incarnations()?
            .into_iter()
            .map(|k| k.split('/').next().unwrap_or_default().to_owned())
            .collect())
    }

    /// Live tokens as `<name>/<incarnation>` (or `<name>`).
    pub fn incarnations(&mut self) -> Result<BTreeSet<String>, BusError> {
        Ok(self
            .inner
            .alive()?
            .into_iter()
            .filter_map(|k| k.strip_prefix(&self.prefix).map(str::to_owned))
            .collect())
    }
}

/// A token suffix unique to this process and call.
fn incarnation() -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    format!(
        "{:x}-{:x}-{}",
        std::process::id(),
        nanos,
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// Pauses that only yield before [`Backoff`] sleeps or blocks.
const YIELDS: u32 = 1000;

/// Polling pause for transports without notifications: yield first, then short sleeps (or a
/// blocking wait where the transport offers one, see [`Transport::wait`]).
#[derive(Debug, Default)]
pub struct Backoff {
    idle: u32,
}

impl Backoff {
    pub fn reset(&mut self) {
        self.idle = 0;
    }

    pub fn pause(&mut self, max: Duration) {
        self.pause_or_block(max, |_| false)
    }

    /// Like [`Backoff::pause`], but once yielding is over, `block(max)` waits for an arrival
    /// instead of sleeping (it returns false when it cannot).
    pub fn pause_or_block(&mut self, max: Duration, block: impl FnOnce(Duration) -> bool) {
        self.idle = self.idle.saturating_add(1);
        if self.idle < YIELDS {
            std::thread::yield_now();
        } else if !block(max) {
            let us = (self.idle as u64 - YIELDS as u64 + 1).min(50) * 2;
            std::thread::sleep(Duration::from_micros(us).min(max));
        }
    }
}

/// Typed sending side of a channel.
pub struct Publisher<T> {
    raw: Box<dyn RawPublisher>,
    key: String,
    values: bool,
    compact: bool,
    /// The last payload sent: encoded in `buf`, or here on transports that carry values.
    buf: Vec<u8>,
    last_value: Option<Arc<dyn Any + Send + Sync>>,
    _t: PhantomData<fn(T)>,
}

impl<T: Message> Publisher<T> {
    pub fn key(&self) -> &str {
        &self.key
    }

    pub fn publish(&mut self, batch: Batch<T>) -> Result<(), BusError> {
        if self.values {
            let value: Arc<dyn Any + Send + Sync> = Arc::new(batch);
            self.last_value = Some(value.clone());
            self.raw.put_value(value)
        } else if self.compact {
            encode_compact_into(&batch, &mut self.buf);
            self.raw.put_bytes(&self.buf)
        } else {
            encode_into(&batch, &mut self.buf);
            self.raw.put_bytes(&self.buf)
        }
    }

    /// Sends the last batch again, unchanged (nothing if nothing was published yet). The
    /// lockstep's retransmission ([`crate::master`]) uses it; the copy costs nothing on
    /// serialising transports, whose encoding buffer still holds the payload.
    pub fn republish(&mut self) -> Result<(), BusError> {
        if self.values {
            match &self.last_value {
                Some(v) => self.raw.put_value(v.clone()),
                None => Ok(()),
            }
        } else if self.buf.is_empty() {
            Ok(())
        } else {
            self.raw.put_bytes(&self.buf)
        }
    }
}

/// Typed receiving side of a channel. Bad payloads are dropped and counted, never returned.
pub struct Subscriber<T> {
    raw: Box<dyn RawSubscriber>,
    key: String,
    pub log: DropLog,
    _t: PhantomData<fn() -> T>,
}

impl<T: Message> Subscriber<T> {
    pub fn key(&self) -> &str {
        &self.key
    }

    pub fn drops(&self) -> DropCounts {
        self.log.counts
    }

    pub fn note_duplicate(&mut self) {
        self.log.duplicate(&self.key);
    }

    pub fn note_wrong_stamp(&mut self, detail: &str) {
        self.log.wrong_stamp(&self.key, detail);
    }

    /// The next good batch, if one is queued.
    pub fn try_recv(&mut self) -> Result<Option<Batch<T>>, BusError> {
        if let Some((n, foreign)) = self.raw.take_foreign() {
            self.log.wrong_key(&self.key, n, &foreign);
        }
        loop {
            match self.raw.try_recv()? {
                None => return Ok(None),
                Some(Payload::Bytes(b)) => match decode::<T>(&b) {
                    Ok(batch) => return Ok(Some(batch)),
                    Err(e) => self.log.decode_error(&self.key, &e),
                },
                Some(Payload::Value(v)) => match v.downcast::<Batch<T>>() {
                    Ok(b) => return Ok(Some(Arc::try_unwrap(b).unwrap_or_else(|a| (*a).clone()))),
                    Err(_) => self.log.decode_error(
                        &self.key,
                        &DecodeError::Malformed("value of another type".into()),
                    ),
                },
            }
        }
    }

    /// Blocks until a good batch arrives or `timeout` passes. Needs the [`Bus`] that made it.
    pub fn recv_timeout(
        &mut self,
        bus: &Bus,
        timeout: Duration,
    ) -> Result<Option<Batch<T>>, BusError> {
        let deadline = Instant::now() + timeout;
        let mut idle = Backoff::default();
        loop {
            let epoch = bus.epoch();
            if let Some(b) = self.try_recv()? {
                return Ok(Some(b));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            bus.wait(epoch, deadline - now, &mut idle);
        }
    }
}

/// The stamps of a batch, for matching the outputs of one tick.
pub fn stamps<T: Message>(batch: &Batch<T>) -> Vec<Stamp> {
    batch.items.iter().map(|m| m.stamp()).collect()
}
