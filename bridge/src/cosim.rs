//! Starting a co-simulation over a bus: the master's [`BusEnv`] plus its plugin peers, hosted
//! as threads of this process, as child processes, or already running elsewhere.

use crate::bus::inproc::InProcess;
use crate::bus::iox::Iceoryx2Transport;
use crate::bus::zenoh_bus::{reserve_port, PortReservation, ZenohOptions, ZenohTransport};
use crate::bus::{Bus, BusError, BusKind, Transport};
use crate::hil::{ExternalSource, SourceOptions};
use crate::master::{BusEnv, MasterError, MasterOptions};
use crate::peer::{Layout, LayoutError, PeerGroup, PeerOptions, PeerThread};
use crate::sim::SimConfig;
use auv_plugins::graph::{self, Graph, GraphError};
use auv_schemas::keys;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;

/// Where the plugin peers run.
#[derive(Debug, Clone)]
pub enum Hosting {
    /// One thread per peer group in this process, each with its own session or node.
    Threads,
    /// One child process per peer group: `exe plugin <group> --bus <kind> --sim <sim>
    /// [--connect E] <extra...>`; `extra` carries the world options (see
    /// [`crate::cli::PeerWorld`]).
    Processes { exe: PathBuf, extra: Vec<String> },
    /// The peers are already running (or will be started by someone else); just wait for them.
    Join,
}

#[derive(Debug, Clone)]
pub struct CosimOptions {
    pub kind: BusKind,
    pub sim: String,
    pub num_envs: usize,
    pub hosting: Hosting,
    /// Zenoh options of the master session (listen defaults to a reserved loopback port,
    /// see [`PortReservation`]).
    pub zenoh: ZenohOptions,
    pub master: MasterOptions,
    /// Which nodes of the graph share a peer, each group in one process or thread (default:
    /// every node alone). A node fed from outside is left out.
    pub layout: Layout,
    /// Nodes nobody hosts and the master does not wait for (fault tests: a peer that never
    /// comes).
    pub unhosted: Vec<String>,
    /// HIL: the node publishing `sonar/frame` is not run; a relay takes external frames with
    /// this staleness bound (a shorthand for `external` with the sonar's node).
    pub external_sonar: Option<std::time::Duration>,
    /// HIL: nodes of the graph fed from outside (e.g. `vehicle`): none is run, a relay per
    /// node takes the driver's batches (staleness bound `source.staleness`).
    pub external: Vec<String>,
    /// HIL: how long the master waits for the drivers, and what a tick without its input
    /// does.
    pub source: SourceOptions,
    /// A graph of your own instead of the world's ([`hosted_graph`]): nodes added by a user
    /// crate run as thread peers, or in any process that calls [`crate::peer::run_group`]
    /// with the same graph (`auv plugin` builds the world's).
    pub graph: Option<Arc<Graph>>,
}

impl CosimOptions {
    pub fn new(kind: BusKind, sim: &str, num_envs: usize) -> Self {
        Self {
            kind,
            sim: sim.into(),
            num_envs,
            hosting: Hosting::Threads,
            zenoh: ZenohOptions::default(),
            master: MasterOptions::default(),
            layout: Layout::PerPlugin,
            unhosted: Vec::new(),
            external_sonar: None,
            external: Vec::new(),
            source: SourceOptions::default(),
            graph: None,
        }
    }
}

/// A running co-simulation. Dropping it stops thread peers and kills child peers.
pub struct Cosim {
    pub env: BusEnv,
    threads: Vec<PeerThread>,
    pub children: Vec<(PeerGroup, Child)>,
    /// The relays of the nodes fed from outside (`--sonar external`, `--external NODE`), in
    /// the order given.
    pub relays: Vec<(String, crate::hil::RelayThread)>,
    /// Zenoh endpoint the peers connect to, if any.
    pub endpoint: Option<String>,
    /// Spawns (and re-spawns) peer processes, with [`Hosting::Processes`].
    pub spawner: Option<PeerSpawner>,
    /// Zenoh: every listen endpoint of the mesh (master first), for extra sessions to join.
    pub mesh: Vec<String>,
}

/// Starts `plugin` peer processes that join this co-simulation. Zenoh peers connect to the
/// master and to every peer spawned before them, and listen on a port of their own, reserved
/// here ([`PortReservation`]) for as long as the spawner lives, so no parallel process can
/// take it before the peer binds it.
#[derive(Debug, Clone)]
pub struct PeerSpawner {
    pub exe: PathBuf,
    pub kind: BusKind,
    pub sim: String,
    /// Endpoints a new Zenoh peer connects to.
    pub mesh: Vec<String>,
    pub wait_for: Vec<String>,
    /// The master's world ([`SimConfig::to_json`]), handed to every peer as `--world-json`.
    pub world: String,
    pub extra: Vec<String>,
    /// The listen endpoint of each spawned peer (dropped from `mesh` when it is re-spawned).
    pub own: Vec<(PeerGroup, String)>,
    /// The reserved ports of `own`.
    ports: Vec<(PeerGroup, Arc<PortReservation>)>,
    /// Gossip scouting stays on (an external driver that connects to one peer learns the
    /// others' endpoints); off, only the explicit mesh exists.
    pub gossip: bool,
}

impl PeerSpawner {
    pub fn spawn(&mut self, k: &PeerGroup) -> Result<Child, CosimError> {
        let mut cmd = Command::new(&self.exe);
        cmd.arg("plugin")
            .arg(k.name())
            .arg("--bus")
            .arg(self.kind.name())
            .arg("--sim")
            .arg(&self.sim);
        if self.kind == BusKind::Zenoh {
            let port = reserve_port().map_err(|e| BusError::Open {
                transport: "zenoh",
                detail: e.to_string(),
            })?;
            let own = port.endpoint();
            if let Some(i) = self.own.iter().position(|(p, _)| p == k) {
                let (_, old) = self.own.remove(i);
                self.mesh.retain(|e| *e != old);
            }
            // The previous incarnation's port is no longer needed.
            self.ports.retain(|(p, _)| p != k);
            self.ports.push((k.clone(), Arc::new(port)));
            self.own.push((k.clone(), own.clone()));
            for e in &self.mesh {
                cmd.arg("--connect").arg(e);
            }
            cmd.arg("--listen").arg(&own);
            if !self.gossip {
                cmd.arg("--no-gossip");
            }
            self.mesh.push(own);
        }
        for w in &self.wait_for {
            cmd.arg("--wait-for").arg(w);
        }
        cmd.args(&self.extra)
            .arg("--world-json")
            .arg(&self.world)
            .stdin(Stdio::null());
        if std::env::var_os("AUV_LOG").is_none() {
            // zenoh warns about every gossip-less mesh link; keep the peers' stderr readable.
            cmd.env("AUV_LOG", "warn,zenoh=error");
        }
        cmd.spawn().map_err(|source| CosimError::Spawn {
            peer: k.name(),
            exe: self.exe.display().to_string(),
            source,
        })
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CosimError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(transparent)]
    Master(#[from] MasterError),
    #[error(transparent)]
    Layout(#[from] LayoutError),
    #[error(transparent)]
    Graph(#[from] GraphError),
    #[error("cannot spawn peer `{peer}` from {exe}: {source}")]
    Spawn {
        peer: String,
        exe: String,
        source: std::io::Error,
    },
}

/// Opens a peer-side transport of `kind` (Zenoh: with `zenoh`'s endpoints).
pub fn peer_transport(
    kind: BusKind,
    inproc: Option<&Arc<dyn Transport>>,
    zenoh: &ZenohOptions,
) -> Result<Arc<dyn Transport>, BusError> {
    Ok(match kind {
        BusKind::InProcess => inproc
            .cloned()
            .unwrap_or_else(|| Arc::new(InProcess::new())),
        BusKind::Zenoh => Arc::new(ZenohTransport::open(zenoh)?),
        BusKind::Iceoryx2 => Arc::new(Iceoryx2Transport::open()?),
    })
}

/// The graph a co-simulation of `config` runs: the world's, with each node fed from outside
/// (`external`, node names) rerouted to its relay's lockstep channel, and in wall-clock mode
/// (`wall`) the readers of `action` reading the master's decision on `action/lockstep`.
/// Master, thread peers and peer processes (`auv plugin ... --external NODE --clock wall`) all
/// build it here.
pub fn hosted_graph(
    config: &SimConfig,
    external: &[String],
    wall: bool,
) -> Result<Graph, GraphError> {
    reroute(graph::from_world(config), external, wall)
}

/// `g` with `external` rerouted to their relays, and the actions relayed when `wall`.
pub fn reroute(mut g: Graph, external: &[String], wall: bool) -> Result<Graph, GraphError> {
    for node in external {
        let channel = g.node(node)?.output.channel.clone();
        if crate::bus::source_channel(&channel) != channel {
            continue; // already rerouted
        }
        g = g.rerouted(node, &crate::bus::lockstep_channel(&channel))?;
    }
    if wall {
        let relayed = crate::bus::lockstep_channel(keys::ACTION);
        let mut nodes = g.nodes().to_vec();
        for n in &mut nodes {
            for p in &mut n.inputs {
                if p.channel == keys::ACTION {
                    p.channel = relayed.clone();
                }
            }
        }
        g = Graph::new(nodes)?;
    }
    Ok(g)
}

/// The node an external sonar replaces: the one publishing `sonar/frame`.
pub fn external_node(g: &Graph) -> Result<String, GraphError> {
    producer_of(g, keys::SONAR)
}

/// The node publishing `channel` (or its relay's lockstep channel).
pub fn producer_of(g: &Graph, channel: &str) -> Result<String, GraphError> {
    g.producer(channel)
        .or_else(|| g.producer(&crate::bus::lockstep_channel(channel)))
        .map(|n| n.name.clone())
        .ok_or_else(|| GraphError::UnknownNode(channel.into(), g.names().join(", ")))
}

/// The nodes (not the master) whose outputs node `node` reads.
fn upstream(g: &Graph, node: &str) -> Result<Vec<String>, GraphError> {
    let mut v: Vec<String> = Vec::new();
    for p in &g.node(node)?.inputs {
        if let Some(n) = g.producer(&p.channel) {
            if !v.contains(&n.name) {
                v.push(n.name.clone());
            }
        }
    }
    Ok(v)
}

/// Where the master of `kind` is reachable, for error messages.
fn endpoints(kind: BusKind, z: &ZenohOptions) -> String {
    match kind {
        BusKind::Zenoh => {
            let list = |v: &[String]| {
                if v.is_empty() {
                    "nothing".to_string()
                } else {
                    v.join(", ")
                }
            };
            let mut s = format!(
                "the master listens on {} and connects to {}",
                list(&z.listen),
                list(&z.connect)
            );
            if let Some(f) = &z.config_file {
                s.push_str(&format!(" (zenoh config {})", f.display()));
            }
            s
        }
        BusKind::Iceoryx2 => "iceoryx2 services on this host".into(),
        BusKind::InProcess => "the in-process bus (no outside driver can join)".into(),
    }
}

impl Cosim {
    pub fn start(config: &SimConfig, mut o: CosimOptions) -> Result<Cosim, CosimError> {
        let mut endpoint = None;
        // Held until the session that listens on it is open.
        let port = || {
            reserve_port().map_err(|e| BusError::Open {
                transport: "zenoh",
                detail: e.to_string(),
            })
        };
        let spawning = !matches!(o.hosting, Hosting::Join);
        // An external driver may connect to the master alone: gossip then tells it the
        // peers whose outputs it reads (Zenoh peers route only their own data).
        if let Some(staleness) = o.external_sonar {
            let sonar = external_node(&match &o.graph {
                Some(g) => (**g).clone(),
                None => graph::from_world(config),
            })?;
            if !o.external.contains(&sonar) {
                o.external.insert(0, sonar);
            }
            o.source.staleness = staleness;
        }
        let wall = o.master.clock.is_some();
        if let Some(c) = o.master.clock {
            // An external source must answer within the period.
            o.source.staleness = c.staleness(o.source.staleness);
        }
        let gossip = !o.external.is_empty();
        // Spawned Zenoh peers form an explicit full mesh on loopback: the master listens first,
        // peer i listens on its own port and connects to the master and to peers 0..i.
        let mut mesh: Vec<String> = Vec::new();
        let master_t: Arc<dyn Transport> = match o.kind {
            BusKind::InProcess => Arc::new(InProcess::new()),
            BusKind::Zenoh => {
                let mut reserved = None;
                if o.zenoh.listen.is_empty() && o.zenoh.config_file.is_none() {
                    let p = port()?;
                    o.zenoh.listen = vec![p.endpoint()];
                    reserved = Some(p);
                }
                if spawning && !gossip {
                    o.zenoh.no_gossip = true;
                }
                endpoint = o.zenoh.listen.first().cloned();
                mesh.extend(endpoint.clone());
                // Endpoints the master connects to (e.g. an agent peer's) join the mesh too.
                mesh.extend(o.zenoh.connect.iter().cloned());
                let t = Arc::new(ZenohTransport::open(&o.zenoh)?);
                drop(reserved);
                t
            }
            BusKind::Iceoryx2 => Arc::new(Iceoryx2Transport::open()?),
        };
        let master_bus = Bus::new(master_t.clone(), &o.sim)?;
        let base = match &o.graph {
            Some(g) => (**g).clone(),
            None => graph::from_world(config),
        };
        let graph = Arc::new(reroute(base, &o.external, wall)?);
        let mut groups = o.layout.groups(&graph)?;
        let mut mo = o.master.clone();
        for n in &o.unhosted {
            graph.node(n)?;
            groups = groups.iter().filter_map(|g| g.without(n)).collect();
            mo.absent.push(n.clone());
        }
        let mut peer_opts = PeerOptions::new(&graph);
        peer_opts.wait_for.retain(|n| !o.unhosted.contains(n));
        if o.master.external_agent {
            // The plugins publishing what the agent reads must know its subscribers.
            peer_opts.wait_for.push(crate::agent::AGENT.to_string());
        }
        let mut threads = Vec::new();
        let mut spawner: Option<PeerSpawner> = None;
        let mut children = Vec::new();
        let mut relays = Vec::new();
        let mut hosting = o.hosting.clone();
        for node in &o.external {
            // The relay answers for the replaced node and runs in this process.
            groups = groups.iter().filter_map(|g| g.without(node)).collect();
            let relayed = crate::hil::RelayedNode::of(&graph, node)?;
            let r = crate::hil::RelayThread::spawn(
                master_bus.fork(),
                relayed.clone(),
                peer_opts.clone(),
                o.source,
            );
            let mut up = upstream(&graph, node)?;
            if mo.external_agent
                && !wall
                && graph
                    .node(node)?
                    .inputs
                    .iter()
                    .any(|p| p.channel == keys::ACTION)
            {
                // The agent publishes the actions this driver reads.
                up.push(crate::agent::AGENT.to_string());
            }
            mo.sources.push(ExternalSource {
                driver: crate::hil::driver_name(node),
                upstream: up,
                key: master_bus.key(&relayed.channel),
                endpoints: endpoints(o.kind, &o.zenoh),
                node: node.clone(),
                opts: o.source,
                state: r.state.clone(),
            });
            relays.push((node.clone(), r));
            if let Hosting::Processes { extra, .. } = &mut hosting {
                extra.extend(["--external".to_string(), node.clone()]);
            }
        }
        if !o.external.is_empty() {
            // A relay gives up on a tick after `staleness`: its lapse, not a timeout, must
            // reach the master first.
            mo.tick_timeout += o.source.staleness;
        }
        if wall {
            if let Hosting::Processes { extra, .. } = &mut hosting {
                extra.extend(["--clock".to_string(), "wall".to_string()]);
            }
        }
        match &hosting {
            Hosting::Threads => {
                for k in &groups {
                    let mut reserved = None;
                    let z = if o.kind == BusKind::Zenoh {
                        let p = port()?;
                        let own = p.endpoint();
                        reserved = Some(p);
                        let z = ZenohOptions {
                            listen: vec![own.clone()],
                            connect: mesh.clone(),
                            no_gossip: !gossip,
                            config_file: None,
                        };
                        mesh.push(own);
                        z
                    } else {
                        ZenohOptions::default()
                    };
                    let t = peer_transport(o.kind, Some(&master_t), &z)?;
                    drop(reserved);
                    threads.push(PeerThread::spawn(
                        k.clone(),
                        Bus::new(t, &o.sim)?,
                        graph.clone(),
                        peer_opts.clone(),
                    ));
                }
            }
            Hosting::Processes { exe, extra } => {
                let sp = PeerSpawner {
                    exe: exe.clone(),
                    kind: o.kind,
                    sim: o.sim.clone(),
                    mesh: mesh.clone(),
                    wait_for: if !o.unhosted.is_empty() || mo.external_agent {
                        peer_opts.wait_for.clone()
                    } else {
                        Vec::new()
                    },
                    world: config.to_json(),
                    extra: extra.clone(),
                    own: Vec::new(),
                    ports: Vec::new(),
                    gossip,
                };
                spawner = Some(sp);
                for k in &groups {
                    let sp = spawner.as_mut().expect("set above");
                    children.push((k.clone(), sp.spawn(k)?));
                }
            }
            Hosting::Join => {}
        }
        let env = match BusEnv::connect(master_bus, config, graph, o.num_envs, mo) {
            Ok(e) => e,
            Err(e) => {
                for (_, c) in children.iter_mut() {
                    let _ = c.kill();
                    let _ = c.wait();
                }
                return Err(e.into());
            }
        };
        let mesh = spawner.as_ref().map(|s| s.mesh.clone()).unwrap_or(mesh);
        Ok(Cosim {
            env,
            threads,
            children,
            relays,
            endpoint,
            spawner,
            mesh,
        })
    }

    /// Stops the first relay (the external sonar's with `--sonar external`) and returns its
    /// report.
    pub fn stop_relay(&mut self) -> Option<Result<crate::hil::RelayReport, BusError>> {
        if self.relays.is_empty() {
            return None;
        }
        Some(self.relays.remove(0).1.stop())
    }

    /// Stops every relay and returns their reports by node.
    pub fn stop_relays(&mut self) -> Result<Vec<(String, crate::hil::RelayReport)>, BusError> {
        self.relays
            .drain(..)
            .map(|(n, r)| r.stop().map(|rep| (n, rep)))
            .collect()
    }

    /// Stops thread peers and returns their reports.
    pub fn stop_threads(&mut self) -> Vec<(PeerGroup, Result<crate::peer::PeerReport, BusError>)> {
        self.threads
            .drain(..)
            .map(|t| (t.group.clone(), t.stop()))
            .collect()
    }
}

impl Drop for Cosim {
    fn drop(&mut self) {
        for (_, c) in self.children.iter_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A running co-simulation is an environment: its master's, with the peers kept alive for as
/// long as it lives (a learner can own it, `auv train --bus`).
impl crate::env::VecEnv for Cosim {
    fn num_envs(&self) -> usize {
        self.env.num_envs()
    }
    fn obs_len(&self) -> usize {
        self.env.obs_len()
    }
    fn reset(&mut self, seeds: &[u64]) -> Result<&crate::env::StepBatch, crate::env::EnvError> {
        self.env.reset(seeds)
    }
    fn reset_one(
        &mut self,
        i: usize,
        seed: u64,
    ) -> Result<&crate::env::StepBatch, crate::env::EnvError> {
        self.env.reset_one(i, seed)
    }
    fn step(&mut self, actions: &[u8]) -> Result<&crate::env::StepBatch, crate::env::EnvError> {
        self.env.step(actions)
    }
    fn batch(&self) -> &crate::env::StepBatch {
        self.env.batch()
    }
}
