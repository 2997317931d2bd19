//! Command-line pieces of the bus: `plugin <name>` (one plugin as its own peer process) and
//! `run --bus ...` (one episode over a bus). The `auv` binary mounts them; `auv-peer` is the
//! same without libtorch.

use crate::agent::{run_agent, AgentOptions, ExternalAgent};
use crate::bus::zenoh_bus::{ZenohOptions, ZenohTransport};
use crate::bus::{iox::Iceoryx2Transport, Bus, BusKind, Transport};
use crate::cosim::{Cosim, CosimOptions, Hosting};
use crate::episode::{record_episode, EpisodeRecord};
use crate::eval::{policy_by_name, prepare_world, reads_action_g, Policy, PolicyName};
use crate::master::record_episode_on;
use crate::peer::{run_group, Layout, PeerGroup, PeerOptions};
use crate::sim::SimConfig;
use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

pub use crate::world_args::{parse_peers, DistanceArg, ObsArg, PeerWorld, DEFAULT_SCENE};

#[derive(Args, Clone, Debug)]
pub struct BusArgs {
    /// Transport: in-process, zenoh or iceoryx2.
    #[arg(long, default_value = "in-process")]
    pub bus: BusKind,
    /// Simulation name, the `<sim>` of every key (letters, digits, - and _).
    #[arg(long, default_value = "auv")]
    pub sim: String,
    /// Zenoh: endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447.
    #[arg(long)]
    pub connect: Vec<String>,
    /// Zenoh: endpoint to listen on (repeatable). Default tcp/127.0.0.1:0 (peers) or a
    /// reserved loopback port (master).
    #[arg(long)]
    pub listen: Vec<String>,
    /// Zenoh: JSON5 config file (router/client mode, TLS...); see bridge/zenoh.json5.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Zenoh: no gossip scouting, only the explicit endpoints.
    #[arg(long)]
    pub no_gossip: bool,
    /// Record every batch of the run to this MCAP file (runs the bus even in-process).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// `external` (HIL): no sonar emulator; frames come from outside on `auv/<sim>/sonar/frame`
    /// and the master relays the newest one into the lockstep.
    #[arg(long, default_value = "emulated")]
    pub sonar: SonarSource,
    /// `external` (HIL): no vehicle peer; poses come from outside on `auv/<sim>/vehicle/pose`
    /// (a real vehicle's navigation, driver token `auv/<sim>/@alive/vehicle-driver`).
    #[arg(long, default_value = "emulated")]
    pub vehicle: SonarSource,
    /// Any node of the graph fed from outside (repeatable): its driver publishes the node's
    /// channel and announces `auv/<sim>/@alive/<NODE>-driver`. `--external sonar` is
    /// `--sonar external`.
    #[arg(long, value_name = "NODE")]
    pub external: Vec<String>,
    /// With an external source: the longest wait for its input of the current tick, ms (in
    /// wall-clock mode at most 3/4 of the period); a tick without it then follows
    /// --on-missing.
    #[arg(long, default_value_t = 1000)]
    pub staleness_ms: u64,
    /// With an external source: seconds to wait before the first tick for the driver's
    /// liveliness token `auv/<sim>/@alive/<node>-driver` (and, on Zenoh, for the peers whose
    /// outputs it reads to see it); then fail naming the driver and the endpoints.
    #[arg(long, default_value_t = 10.0)]
    pub source_timeout: f64,
    /// With an external source: what a tick without its input does. `abort` ends the episode
    /// with outcome sensor_fault and a non-zero exit; `hold` keeps the vehicle on station
    /// (counted, toward the time limit) until input comes back. Never an empty or old input.
    #[arg(long, value_enum, default_value_t = crate::hil::OnMissing::Abort)]
    pub on_missing: crate::hil::OnMissing,
    /// How `run` groups the plugins into peers it spawns: comma-separated groups, members
    /// joined by `+`. Co-hosted plugins exchange their messages inside one process (they still
    /// publish them), so the tick has fewer hops. `per-plugin` (6 peers) or `sim-group`
    /// (`vehicle+obstacles+sonar,cpm,reward,observation`, 4 peers) name the two usual ones.
    #[arg(long, default_value = "per-plugin", value_parser = parse_peers)]
    pub peers: Layout,
    /// `lockstep`: each tick as soon as the last one is complete (simulation). `wall`: ticks
    /// on the wall clock at --rate (a real vehicle cannot be paused); a late agent gets the
    /// hold fallback, late data is dropped and counted (docs/guide/hil.md).
    #[arg(long, value_enum, default_value_t = ClockMode::Lockstep)]
    pub clock: ClockMode,
    /// With --clock wall: ticks per second.
    #[arg(long, default_value_t = 10.0)]
    pub rate: f64,
    /// With --clock wall: `run` exits non-zero when more rounds than this end after the next
    /// tick's deadline (the count is in the JSON either way).
    #[arg(long, default_value_t = 0)]
    pub max_missed: u64,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq, Default)]
pub enum ClockMode {
    #[default]
    Lockstep,
    Wall,
}

impl BusArgs {
    pub fn sonar_key(&self) -> String {
        auv_schemas::keys::key(&self.sim, auv_schemas::keys::SONAR)
    }

    /// The nodes of `graph` (the world's) fed from outside: `--sonar external`, `--vehicle
    /// external` and every `--external NODE`, each once, in that order.
    pub fn externals(&self, graph: &auv_plugins::graph::Graph) -> Result<Vec<String>> {
        let mut v: Vec<String> = Vec::new();
        if self.sonar == SonarSource::External {
            v.push(crate::cosim::external_node(graph)?);
        }
        if self.vehicle == SonarSource::External {
            v.push(crate::cosim::producer_of(graph, auv_schemas::keys::POSE)?);
        }
        for n in &self.external {
            graph.node(n)?;
            v.push(n.clone());
        }
        let mut seen = std::collections::BTreeSet::new();
        v.retain(|n| seen.insert(n.clone()));
        Ok(v)
    }

    /// The wall clock of `--clock wall --rate HZ`; `None` in lockstep.
    pub fn wall_clock(&self) -> Result<Option<crate::clock::WallClock>> {
        match self.clock {
            ClockMode::Lockstep => Ok(None),
            ClockMode::Wall => Ok(Some(
                crate::clock::WallClock::from_rate(self.rate).map_err(anyhow::Error::msg)?,
            )),
        }
    }

    pub fn zenoh(&self) -> ZenohOptions {
        ZenohOptions {
            config_file: self.zenoh_config.clone(),
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            no_gossip: self.no_gossip,
        }
    }

    pub fn open(&self) -> Result<Arc<dyn Transport>> {
        Ok(match self.bus {
            BusKind::InProcess => bail!("the in-process bus cannot be shared with another process"),
            BusKind::Zenoh => Arc::new(ZenohTransport::open(&self.zenoh())?),
            BusKind::Iceoryx2 => Arc::new(Iceoryx2Transport::open()?),
        })
    }
}

/// `plugin <name>`: host one plugin (or a group of them) as a peer until killed or until the
/// master is gone.
#[derive(Args, Clone, Debug)]
pub struct PluginArgs {
    /// vehicle, obstacles, sonar, cpm, reward or observation; several joined by `+` run in
    /// one process (e.g. `vehicle+obstacles+sonar`); or `echo`, the raw round-trip peer of
    /// `bench bus`, or `df-s`, `df-c`, `df-r`, `df-o`, its raw data-flow relays.
    pub name: PeerRole,
    #[command(flatten)]
    pub bus: BusArgs,
    #[command(flatten)]
    pub world: PeerWorld,
    /// The whole world as one JSON value (`WorldConfig::to_json`), instead of the world flags:
    /// how a master hands its exact configuration to the peers it spawns.
    #[arg(long, value_name = "JSON")]
    pub world_json: Option<String>,
    /// Peers to see before declaring ready (default: every node of the world's graph and the
    /// master).
    #[arg(long)]
    pub wait_for: Vec<String>,
    /// Seconds to wait for the others at start-up.
    #[arg(long, default_value_t = 30.0)]
    pub ready_timeout: f64,
    /// Keep running after the master's token goes (default: exit, so no orphans are left).
    #[arg(long)]
    pub stay: bool,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum SonarSource {
    Emulated,
    External,
}

/// What a `plugin` process hosts.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PeerRole {
    /// Nodes of the world's graph, checked when the peer starts.
    Plugins(Vec<String>),
    Echo,
    /// A stage of `bench bus`'s raw data flow ([`crate::bench::DATAFLOW`]).
    Relay(&'static str, &'static [&'static str]),
}

impl std::str::FromStr for PeerRole {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "echo" {
            Ok(PeerRole::Echo)
        } else if let Some((name, inputs)) = crate::bench::DATAFLOW.iter().find(|(n, _)| *n == s) {
            Ok(PeerRole::Relay(name, inputs))
        } else if s.split('+').any(|m| m.trim().is_empty()) {
            Err(format!("empty plugin name in `{s}`"))
        } else {
            Ok(PeerRole::Plugins(
                s.split('+').map(|m| m.trim().to_string()).collect(),
            ))
        }
    }
}

pub fn plugin(a: PluginArgs) -> Result<()> {
    let config = match &a.world_json {
        Some(j) => SimConfig::from_json(j)?,
        None => a.world.config()?,
    };
    let bus = Bus::new(a.bus.open()?, &a.bus.sim)?;
    let group = match a.name {
        PeerRole::Echo => return crate::bench::echo(&bus, &AtomicBool::new(false)),
        PeerRole::Relay(name, inputs) => {
            return crate::bench::relay(&bus, name, inputs, name, &AtomicBool::new(false))
        }
        PeerRole::Plugins(names) => names,
    };
    let externals = a.bus.externals(&auv_plugins::graph::from_world(&config))?;
    let graph = crate::cosim::hosted_graph(&config, &externals, a.bus.clock == ClockMode::Wall)?;
    let names: Vec<&str> = group.iter().map(String::as_str).collect();
    let group = PeerGroup::of(&names, &graph, &group.join("+"))?;
    let mut opts = PeerOptions {
        ready_timeout: Duration::from_secs_f64(a.ready_timeout),
        exit_without_master: !a.stay,
        world: Some(config.clone()),
        ..PeerOptions::new(&graph)
    };
    if !a.wait_for.is_empty() {
        opts.wait_for = a.wait_for.clone();
    }
    let stop = AtomicBool::new(false);
    let report =
        run_group(&group, &bus, &graph, &opts, &stop).with_context(|| format!("plugin {group}"))?;
    eprintln!("{}", serde_json::to_string(&report)?);
    Ok(())
}

/// `run --bus ...`: one episode, printed exactly as the in-process `auv run`.
#[derive(Args, Clone, Debug)]
pub struct RunArgs {
    #[command(flatten)]
    pub world: PeerWorld,
    #[command(flatten)]
    pub bus: BusArgs,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scripted policy: greedy, cpm-greedy, random, shield-greedy, cpm-lookahead or oracle; the
    /// world gets what it reads (the shield, the rich observation, the action-conditioned CPM).
    #[arg(long, default_value = "cpm-greedy")]
    pub policy: PolicyName,
    #[arg(long)]
    pub tracks: bool,
    #[arg(long)]
    pub json: bool,
    /// Join plugin peers started elsewhere instead of spawning them.
    #[arg(long)]
    pub join: bool,
    /// Host the plugin peers as threads of this process instead of child processes.
    #[arg(long)]
    pub threads: bool,
    /// Seconds a tick may take before it fails naming the missing peer.
    #[arg(long, default_value_t = 5.0)]
    pub tick_timeout: f64,
    #[command(flatten)]
    pub agent: AgentSideArgs,
}

/// Where the policy of `run` runs.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq, Default)]
pub enum AgentSide {
    /// In the master process (`--policy`).
    #[default]
    InProcess,
    /// In an `agent` peer process started separately; `--policy` is then ignored.
    External,
}

/// `--agent` of `run`.
#[derive(Args, Clone, Debug)]
pub struct AgentSideArgs {
    /// `external`: wait for an `agent` peer (`auv agent --bus ...`) and take its actions. With
    /// Zenoh, start the agent listening (`--listen E`) and give the master `--connect E`: the
    /// spawned plugin peers then connect to it too.
    #[arg(long, value_enum, default_value = "in-process")]
    pub agent: AgentSide,
    /// Seconds to wait for the agent peer (and the plugin peers) to be ready.
    #[arg(long, default_value_t = 30.0)]
    pub agent_timeout: f64,
}

/// The JSON line of `auv run --json`.
pub fn episode_json(rec: &EpisodeRecord, tracks: bool) -> Result<serde_json::Value> {
    let mut v = serde_json::json!({"outcome": rec.outcome.as_str(), "steps": rec.steps, "return": rec.ret, "path": rec.path});
    if tracks {
        v["obstacles"] = serde_json::to_value(&rec.obstacles)?;
    }
    Ok(v)
}

/// One episode over a bus, with the external sources' relay reports (HIL) and the clock's
/// (wall-clock mode).
#[derive(Debug, Clone)]
pub struct BusEpisode {
    pub rec: EpisodeRecord,
    /// One per node fed from outside, by node.
    pub relays: Vec<(String, crate::hil::RelayReport)>,
    pub clock: Option<crate::clock::ClockReport>,
    /// With the clock: how many missed deadlines `check` lets pass.
    pub max_missed: u64,
    /// Bad input the master dropped (`drops` in the JSON when anything was).
    pub drops: crate::bus::DropCounts,
}

impl BusEpisode {
    /// [`episode_json`], plus `relay` with one external source (`relays`, by node, with
    /// several) and `clock` in wall-clock mode.
    pub fn json(&self, tracks: bool) -> Result<serde_json::Value> {
        let mut v = episode_json(&self.rec, tracks)?;
        match self.relays.as_slice() {
            [] => {}
            [(_, r)] => v["relay"] = serde_json::to_value(r)?,
            many => {
                let mut m = serde_json::Map::new();
                for (n, r) in many {
                    m.insert(n.clone(), serde_json::to_value(r)?);
                }
                v["relays"] = serde_json::Value::Object(m);
            }
        }
        if let Some(c) = &self.clock {
            v["clock"] = serde_json::to_value(c)?;
        }
        if !self.drops.is_zero() {
            v["drops"] = serde_json::to_value(self.drops)?;
        }
        Ok(v)
    }

    /// An error when an external source ended the episode (policy `abort`), or when more
    /// rounds than allowed missed their deadline: `auv run` exits non-zero after printing
    /// the result.
    pub fn check(&self) -> Result<()> {
        if self.rec.outcome == auv_schemas::Outcome::SensorFault {
            let reports: Vec<String> = self
                .relays
                .iter()
                .map(|(n, r)| {
                    format!(
                        "{n}: {} fresh, {} stale, {} missing",
                        r.fresh, r.stale, r.missing
                    )
                })
                .collect();
            bail!(
                "an external source left tick {} without input (sensor_fault; relay {})",
                self.rec.steps,
                reports.join("; ")
            );
        }
        if let Some(c) = &self.clock {
            if c.missed_deadlines > self.max_missed {
                bail!(
                    "wall clock at {} Hz: {} of {} rounds ended after the next tick's deadline \
                     (allowed: {}, --max-missed)",
                    c.rate_hz,
                    c.missed_deadlines,
                    c.ticks,
                    self.max_missed
                );
            }
        }
        Ok(())
    }
}

/// Runs one episode over the bus given by `bus` and returns its record (and the relay's
/// report with an external source). Peers are spawned from
/// `exe` (which must understand `plugin`) unless `join` or `threads`.
#[allow(clippy::too_many_arguments)]
pub fn record_over_bus(
    config: &SimConfig,
    bus: &BusArgs,
    hosting: Hosting,
    seed: u64,
    policy: PolicyName,
    tracks: bool,
    tick_timeout: Duration,
) -> Result<BusEpisode> {
    let mut policy = policy_by_name(policy.as_str(), config, 1)?;
    record_over_bus_with(
        config,
        bus,
        hosting,
        seed,
        Some(policy.as_mut()),
        tracks,
        tick_timeout,
        Duration::from_secs(30),
    )
}

/// [`record_over_bus`] with any policy; `None` waits up to `agent_timeout` for an external
/// agent peer ([`crate::agent`]) and takes its actions.
#[allow(clippy::too_many_arguments)]
pub fn record_over_bus_with(
    config: &SimConfig,
    bus: &BusArgs,
    hosting: Hosting,
    seed: u64,
    policy: Option<&mut dyn Policy>,
    tracks: bool,
    tick_timeout: Duration,
    agent_timeout: Duration,
) -> Result<BusEpisode> {
    let external = policy.is_none();
    let mut placeholder = ExternalAgent;
    let policy: &mut dyn Policy = match policy {
        Some(p) => p,
        None => &mut placeholder,
    };
    if external && bus.bus == BusKind::InProcess {
        bail!("--agent external needs a bus another process can join (--bus zenoh or iceoryx2)");
    }
    let externals = bus.externals(&auv_plugins::graph::from_world(config))?;
    let clock = bus.wall_clock()?;
    if bus.bus == BusKind::InProcess
        && bus.record.is_none()
        && externals.is_empty()
        && clock.is_none()
    {
        return Ok(BusEpisode {
            rec: record_episode(config, seed, policy, tracks)?,
            relays: Vec::new(),
            clock: None,
            max_missed: bus.max_missed,
            drops: Default::default(),
        });
    }
    // Spawned peers get the world whole as `--world-json`.
    let hosting = match hosting {
        _ if bus.bus == BusKind::InProcess => Hosting::Threads,
        h => h,
    };
    let mut o = CosimOptions::new(bus.bus, &bus.sim, 1);
    o.hosting = hosting;
    o.layout = bus.peers.clone();
    o.zenoh = bus.zenoh();
    o.master.tick_timeout = tick_timeout;
    if external {
        o.master.external_agent = true;
        o.master.ready_timeout = agent_timeout;
    }
    o.master.clock = clock;
    o.external = externals.clone();
    o.source.staleness = Duration::from_millis(bus.staleness_ms);
    o.source.timeout = Duration::from_secs_f64(bus.source_timeout);
    o.source.on_missing = bus.on_missing;
    let mut cosim = Cosim::start(config, o)?;
    let graph = cosim.env.graph().clone();
    for n in &externals {
        let channel = crate::bus::source_channel(&graph.node(n)?.output.channel).to_string();
        eprintln!(
            "waiting up to {}s for the external {n} driver (token {}), input on {} \
             (zenoh endpoints: {})",
            bus.source_timeout,
            auv_schemas::keys::alive(&bus.sim, &crate::hil::driver_name(n)),
            auv_schemas::keys::key(&bus.sim, &channel),
            cosim.mesh.join(" ")
        );
    }
    if let Some(path) = &bus.record {
        cosim
            .env
            .set_recorder(crate::record::Recorder::create(path, &bus.sim)?);
    }
    let rec = record_episode_on(&mut cosim.env, seed, policy, tracks)?;
    if let Some(r) = cosim.env.take_recorder() {
        let n = r.finish()?;
        tracing::info!(batches = n, "recorded");
    }
    let clock = cosim.env.clock_report();
    let drops = cosim.env.drops();
    let relays = cosim.stop_relays()?;
    Ok(BusEpisode {
        rec,
        relays,
        clock,
        max_missed: bus.max_missed,
        drops,
    })
}

pub fn run(a: RunArgs) -> Result<()> {
    let external = a.agent.agent == AgentSide::External;
    // With an external agent the world is exactly what the flags say (`--action-conditioned`
    // for a cpm-greedy agent).
    let mut config = a.world.config()?;
    if !external {
        prepare_world(a.policy.as_str(), &mut config)?;
    }
    let hosting = if a.join {
        Hosting::Join
    } else if a.threads {
        Hosting::Threads
    } else {
        Hosting::Processes {
            exe: std::env::current_exe()?,
            extra: Vec::new(),
        }
    };
    let mut policy = if external {
        None
    } else {
        Some(policy_by_name(a.policy.as_str(), &config, 1)?)
    };
    let run = record_over_bus_with(
        &config,
        &a.bus,
        hosting,
        a.seed,
        policy.as_deref_mut().map(|p| p as &mut dyn Policy),
        a.tracks,
        Duration::from_secs_f64(a.tick_timeout),
        Duration::from_secs_f64(a.agent.agent_timeout),
    )?;
    let rec = &run.rec;
    if a.json {
        println!("{}", serde_json::to_string(&run.json(a.tracks)?)?);
    } else {
        println!(
            "{} on {} (seed {}) over {}: {} after {} steps, return {:.1}",
            if external {
                "external agent"
            } else {
                a.policy.as_str()
            },
            config.scene.name,
            a.seed,
            a.bus.bus.name(),
            rec.outcome.as_str(),
            rec.steps,
            rec.ret
        );
    }
    run.check()
}

/// `agent`: a policy as its own bus peer (see [`crate::agent`]).
#[derive(Args, Clone, Debug)]
pub struct AgentArgs {
    /// Scripted policy: greedy, cpm-greedy, random, shield-greedy (greedy among the moves the
    /// observation's shield allows: give the run `--shield`), cpm-lookahead (give the run
    /// `--obs rich`) or oracle.
    #[arg(long)]
    pub policy: Option<PolicyName>,
    #[command(flatten)]
    pub bus: BusArgs,
    /// The world of the master (the policy is built for it; its scene and CPM settings).
    #[command(flatten)]
    pub world: PeerWorld,
    /// Environments of the master's batch (`auv run`: 1).
    #[arg(long, default_value_t = 1)]
    pub envs: usize,
    /// Seconds to wait for the master and the vehicle peer.
    #[arg(long, default_value_t = 30.0)]
    pub ready_timeout: f64,
    /// Keep running after the master's token goes (default: exit).
    #[arg(long)]
    pub stay: bool,
    /// Fault injection (tests of wall-clock mode): sleep this many ms before answering the
    /// steps to the ticks of --delay-ticks.
    #[arg(long, hide = true, default_value_t = 0)]
    pub delay_ms: u64,
    #[arg(long, hide = true, value_delimiter = ',')]
    pub delay_ticks: Vec<u32>,
}

/// A policy that answers late on chosen ticks (fault injection, [`AgentArgs::delay_ms`]).
struct Delayed<'a> {
    inner: &'a mut dyn Policy,
    delay: Duration,
    /// Ticks still to delay (each once).
    ticks: std::collections::BTreeSet<u32>,
}

impl Policy for Delayed<'_> {
    fn begin(&mut self, env: usize, seed: u64) {
        self.inner.begin(env, seed);
    }
    fn act(&mut self, batch: &crate::env::StepBatch, actions: &mut [u8]) {
        // The step answers the tick after the row's.
        if batch.info.iter().any(|i| self.ticks.remove(&(i.tick + 1))) {
            std::thread::sleep(self.delay);
        }
        self.inner.act(batch, actions);
    }
}

impl AgentArgs {
    /// The agent's options for a policy that does (or does not) read the action-conditioned CPM.
    pub fn options(&self, needs_action_g: bool) -> AgentOptions {
        AgentOptions {
            num_envs: self.envs.max(1),
            ready_timeout: Duration::from_secs_f64(self.ready_timeout),
            exit_without_master: !self.stay,
            needs_action_g,
            ..AgentOptions::default()
        }
    }

    /// The bus the agent joins (one another process can reach).
    pub fn open_bus(&self) -> Result<Bus> {
        if self.bus.bus == BusKind::InProcess {
            bail!("an agent peer needs a bus another process can join (--bus zenoh or iceoryx2)");
        }
        Ok(Bus::new(self.bus.open()?, &self.bus.sim)?)
    }

    /// The world of the world flags; with none given, the one the master serves on `bus`
    /// ([`crate::world`]), waiting up to `--ready-timeout` for it.
    pub fn world_or_masters(&self, bus: &Bus) -> Result<SimConfig> {
        if self.world.given() {
            return self.world.config();
        }
        let world = crate::world::fetch(bus, Duration::from_secs_f64(self.ready_timeout))
            .context("no world flags given, so the agent takes the master's")?;
        eprintln!(
            "agent: no world flags, flying the master's world (scene {}, digest {})",
            world.scene.name,
            crate::world::digest(&world)
        );
        Ok(world)
    }

    /// The world and the scripted policy of `--policy`, and whether it reads the
    /// action-conditioned CPM.
    pub fn scripted(&self, bus: &Bus) -> Result<(SimConfig, Box<dyn Policy + Send>, bool)> {
        let Some(p) = &self.policy else {
            bail!(
                "give --policy ({}) or, with `auv`, --checkpoint",
                crate::eval::POLICY_NAMES.join(", ")
            );
        };
        let mut config = self.world_or_masters(bus)?;
        prepare_world(p.as_str(), &mut config)?;
        let policy = policy_by_name(p.as_str(), &config, self.envs.max(1))?;
        Ok((config, policy, reads_action_g(p.as_str())))
    }
}

/// Runs `policy` as the agent peer described by `a` on `bus` until the master goes. The
/// agent checks `config` against the world the master serves before it declares itself
/// ready.
pub fn agent_with(
    a: &AgentArgs,
    bus: &Bus,
    config: &SimConfig,
    policy: &mut dyn Policy,
    needs_action_g: bool,
) -> Result<()> {
    let mut delayed = Delayed {
        inner: policy,
        delay: Duration::from_millis(a.delay_ms),
        ticks: a.delay_ticks.iter().copied().collect(),
    };
    let report = run_agent(
        bus,
        config,
        &mut delayed,
        &a.options(needs_action_g),
        &AtomicBool::new(false),
    )
    .context("agent")?;
    eprintln!("{}", serde_json::to_string(&report)?);
    Ok(())
}

/// `agent --policy P`: a scripted policy as the agent peer.
pub fn agent(a: AgentArgs) -> Result<()> {
    let bus = a.open_bus()?;
    let (config, mut policy, needs) = a.scripted(&bus)?;
    agent_with(&a, &bus, &config, policy.as_mut(), needs)
}

/// `replay FILE`: republish a recording, whole or only its sonar frames.
#[derive(Args, Clone, Debug)]
pub struct ReplayArgs {
    /// An MCAP file written by `run --record`.
    pub file: PathBuf,
    /// Only the sonar frames, one per pose seen on the bus (stands in for a vehicle's sonar
    /// with `--sonar external`); runs until killed.
    #[arg(long)]
    pub sonar_only: bool,
    #[command(flatten)]
    pub bus: BusArgs,
}

pub fn replay(a: ReplayArgs) -> Result<()> {
    let rec = crate::record::read(&a.file)?;
    let bus = Bus::new(a.bus.open()?, &a.bus.sim)?;
    if a.sonar_only {
        let n = crate::record::replay_sonar(&bus, &rec, &AtomicBool::new(false))?;
        eprintln!("replayed {n} sonar frames");
    } else {
        let n = crate::record::replay_all(&bus, &rec)?;
        eprintln!("replayed {n} batches");
    }
    Ok(())
}

/// The subcommands of `auv-peer`.
#[derive(Subcommand)]
pub enum PeerCommand {
    /// Host one plugin, or several joined by `+`, as a peer process.
    Plugin(PluginArgs),
    /// Run one episode over a bus (spawning the plugin peers) and print it like `auv run`.
    Run(RunArgs),
    /// Republish a recording (whole, or only its sonar frames).
    Replay(ReplayArgs),
    /// Host a scripted policy as the agent peer (subscribes to observations, publishes actions).
    Agent(AgentArgs),
    /// Tick latency and throughput over each bus, beside its raw round trip.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// A Zenoh router for set-ups across hosts (TLS and access control from its config).
    Router(crate::router::RouterArgs),
}

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Lockstep ticks over in-process, iceoryx2 and Zenoh with peer processes; JSON out.
    Bus(crate::bench::BenchBusArgs),
    /// Wall-clock mode: tick jitter and deadline misses per rate and bus, with an external
    /// sonar driver; `--soak SECS` for the long run with a faulty driver.
    Wall(crate::bench_wall::BenchWallArgs),
}

#[derive(Parser)]
#[command(
    name = "auv-peer",
    version,
    about = "Bus peers of the AUV co-simulation (the bus part of `auv`, without libtorch)"
)]
pub struct PeerCli {
    #[command(subcommand)]
    pub command: PeerCommand,
}

/// `main` of the `auv-peer` binary.
/// Lets a closed standard output (`auv eval ... | head`) end the process quietly, as it ends
/// other Unix tools, instead of panicking in `println!`. Rust ignores SIGPIPE by default. The
/// bus should be unaffected (std's TCP sends on Linux pass `MSG_NOSIGNAL`; iceoryx2 notifies
/// by datagram), and the SIGKILL fault tests pass with it.
pub fn default_sigpipe() {
    // SAFETY: called first thing in `main`, before any other thread exists; `SIG_DFL` is a
    // valid disposition for SIGPIPE.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

pub fn peer_main() -> std::process::ExitCode {
    default_sigpipe();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("AUV_LOG")
                .unwrap_or_else(|_| "warn,zenoh=error".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = PeerCli::parse();
    let r = match cli.command {
        PeerCommand::Plugin(a) => plugin(a),
        PeerCommand::Run(a) => run(a),
        PeerCommand::Replay(a) => replay(a),
        PeerCommand::Agent(a) => agent(a),
        PeerCommand::Bench(BenchCommand::Bus(a)) => crate::bench::run(a),
        PeerCommand::Bench(BenchCommand::Wall(a)) => crate::bench_wall::run(a),
        PeerCommand::Router(a) => crate::router::run(&a),
    };
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(1)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use auv_plugins::scene::Scene;

    #[derive(Parser)]
    struct Flags {
        #[command(flatten)]
        world: PeerWorld,
        #[arg(long)]
        world_json: Option<String>,
    }

    /// A world the flags cannot say (an occluding sonar with its other settings at the
    /// defaults) reaches a peer whole as `--world-json`.
    #[test]
    fn a_peer_rebuilds_the_masters_world_from_one_json_value() {
        let mut sim = SimConfig::new(Scene::load("multi-dynamic").unwrap());
        sim.sonar.occlusion = true;
        sim.cpm.tracker = auv_plugins::cpm::Tracker::FILTERED;
        let args = ["peer".to_string(), "--world-json".into(), sim.to_json()];
        let parsed = Flags::parse_from(args);
        let back = SimConfig::from_json(parsed.world_json.as_deref().unwrap()).unwrap();
        assert_eq!(back, sim);
        assert_ne!(
            parsed.world.config().unwrap(),
            sim,
            "the flags alone cannot say it"
        );
    }
}
