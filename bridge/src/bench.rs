//! `bench bus`: lockstep tick latency and throughput over each transport, beside the raw round
//! trip of the same transport measured in the same run, so the overhead is a ratio.

use crate::bus::{Backoff, Bus, BusKind, RawPublisher, RawSubscriber};
use crate::cosim::{Cosim, CosimOptions, Hosting};
use crate::env::VecEnv;
use crate::sim::SimConfig;
use crate::world_args::PeerWorld;
use anyhow::{Context, Result};
use auv_plugins::seed::episode_seed;
use clap::Args;
use serde_json::json;
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(Args, Clone, Debug)]
pub struct BenchBusArgs {
    #[command(flatten)]
    pub world: PeerWorld,
    /// Transports to measure.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "in-process,iceoryx2,zenoh"
    )]
    pub buses: Vec<BusKind>,
    /// Peer layouts to measure (see `run --peers`): `per-plugin` is 6 plugin peer processes,
    /// `sim-group` 4 (vehicle, obstacles and sonar in one).
    #[arg(
        long,
        value_delimiter = ';',
        default_value = "per-plugin;sim-group",
        value_parser = crate::world_args::parse_peers
    )]
    pub layouts: Vec<crate::peer::Layout>,
    /// Batch sizes (environments per tick).
    #[arg(long, value_delimiter = ',', default_value = "1,64")]
    pub batches: Vec<usize>,
    /// Measured ticks per (transport, batch), after 50 warm-up ticks.
    #[arg(long, default_value_t = 1000)]
    pub ticks: usize,
    /// Raw round trips per transport.
    #[arg(long, default_value_t = 5000)]
    pub round_trips: usize,
    /// Executable hosting the peers (`plugin` subcommand); default: this one.
    #[arg(long)]
    pub peer_exe: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

fn pct(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i]
}

/// The median of unsorted samples.
fn p50(xs: &[f64]) -> f64 {
    let mut sorted = xs.to_vec();
    sorted.sort_by(|a, b| a.total_cmp(b));
    pct(&sorted, 0.5)
}

fn summary_us(mut xs: Vec<f64>) -> serde_json::Value {
    xs.sort_by(|a, b| a.total_cmp(b));
    json!({"p50_us": pct(&xs, 0.5), "p99_us": pct(&xs, 0.99), "n": xs.len()})
}

/// The raw stand-in for the tick's data flow in the `sim-group` layout: each stage is a
/// process that answers once it holds one payload from each of its inputs, with one 64 B
/// payload of its own. The master sends `m` and waits for all four stages' outputs, as the
/// learner-view master waits for pose, ratings, reward and observation. No plugin works, no
/// schema is encoded: this is what the transport alone costs for the tick's hops and fan-out.
pub const DATAFLOW: [(&str, &[&str]); 4] = [
    ("df-s", &["df-m"]),
    ("df-c", &["df-s"]),
    ("df-r", &["df-s", "df-c"]),
    ("df-o", &["df-s", "df-c"]),
];

/// A relay's ports; on transports that notify from their I/O threads the hook answers.
///
/// Data-flow payloads carry their round in the first 8 bytes (little endian). A relay answers
/// round r once every input has reached it, and answers a repeat of the round it last
/// answered with its last payload again, so the master's re-send heals a message lost while
/// Zenoh routes were still being set up (see [`crate::master::RESEND_FIRST`]). The echo has
/// one input and answers every payload as it is.
struct RelayPorts {
    subs: Vec<Box<dyn RawSubscriber>>,
    /// The newest round seen per input.
    seen: Vec<u64>,
    answered: u64,
    last: Option<crate::bus::Payload>,
    publ: Box<dyn RawPublisher>,
    echo: bool,
}

fn round_of(p: &crate::bus::Payload) -> u64 {
    let bytes: &[u8] = match p {
        crate::bus::Payload::Bytes(b) => b,
        crate::bus::Payload::Value(v) => v
            .downcast_ref::<[u8; 64]>()
            .map(|a| a.as_slice())
            .unwrap_or(&[]),
    };
    bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
        .unwrap_or(0)
}

impl RelayPorts {
    fn send(&mut self, p: &crate::bus::Payload) -> Result<(), crate::bus::BusError> {
        match p {
            crate::bus::Payload::Bytes(b) => self.publ.put_bytes(b),
            crate::bus::Payload::Value(v) => self.publ.put_value(v.clone()),
        }
    }

    /// Answers whatever the queued payloads complete; true when something arrived.
    fn pump(&mut self) -> Result<bool, crate::bus::BusError> {
        let mut any = false;
        for i in 0..self.subs.len() {
            while let Some(p) = self.subs[i].try_recv()? {
                any = true;
                if self.echo {
                    self.send(&p)?;
                    continue;
                }
                let r = round_of(&p);
                if r == self.answered {
                    if let Some(last) = self.last.take() {
                        self.send(&last)?;
                        self.last = Some(last);
                    }
                }
                self.seen[i] = self.seen[i].max(r);
                let complete = self.seen.iter().copied().min().unwrap_or(0);
                if complete > self.answered {
                    self.answered = complete;
                    self.send(&p)?;
                    self.last = Some(p);
                }
            }
        }
        Ok(any)
    }
}

/// Echoes every payload of `auv/<sim>/bench/ping` onto `auv/<sim>/bench/pong`.
pub fn echo(bus: &Bus, stop: &std::sync::atomic::AtomicBool) -> Result<()> {
    serve(bus, "echo", &["ping"], "pong", true, stop)
}

/// Publishes one payload on `auv/<sim>/bench/<output>` for each set of one payload per input
/// (`auv/<sim>/bench/<input>`), and declares the token `name`. Like the plugin peers
/// ([`crate::peer::run_group`]), it answers on the transport's receiving thread where the
/// transport allows it (Zenoh), so the raw figures have no thread hand-over the ticks lack.
pub fn relay(
    bus: &Bus,
    name: &str,
    inputs: &[&str],
    output: &str,
    stop: &std::sync::atomic::AtomicBool,
) -> Result<()> {
    serve(bus, name, inputs, output, false, stop)
}

/// The echo (`echo`: answer every payload as it is) or a relay (see [`RelayPorts`]).
fn serve(
    bus: &Bus,
    name: &str,
    inputs: &[&str],
    output: &str,
    echo: bool,
    stop: &std::sync::atomic::AtomicBool,
) -> Result<()> {
    use std::sync::{Arc, Mutex};
    let shared: Arc<Mutex<Option<RelayPorts>>> = Arc::default();
    let weak = Arc::downgrade(&shared);
    let inline = bus.with_hook(move || {
        if let Some(s) = weak.upgrade() {
            if let Some(p) = s.lock().unwrap_or_else(|p| p.into_inner()).as_mut() {
                if let Err(e) = p.pump() {
                    tracing::warn!("relay: {e}");
                }
            }
        }
    });
    let data = inline.as_ref().unwrap_or(bus);
    let t = data.transport();
    let subs = inputs
        .iter()
        .map(|i| {
            t.subscriber(
                &data.key(&format!("bench/{i}")),
                crate::bus::Qos::Lockstep,
                data.signal(),
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    let publ = t.publisher(
        &data.key(&format!("bench/{output}")),
        crate::bus::Qos::Lockstep,
    )?;
    *shared.lock().unwrap_or_else(|p| p.into_inner()) = Some(RelayPorts {
        seen: vec![0; subs.len()],
        subs,
        answered: 0,
        last: None,
        publ,
        echo,
    });
    // Zenoh: tell the others which routes this relay sees ([`Bus::wait_seen`]).
    let _acks = bus.acknowledge(name)?;
    let _token = bus.alive_token(name)?;
    let mut idle = Backoff::default();
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        let epoch = data.epoch();
        let any = match shared.lock().unwrap_or_else(|p| p.into_inner()).as_mut() {
            Some(p) => p.pump()?,
            None => false,
        };
        if any {
            idle.reset();
        } else {
            data.wait(epoch, Duration::from_millis(50), &mut idle);
        }
    }
    // Dropped here, not on a transport thread running the hook.
    let ports = shared.lock().unwrap_or_else(|p| p.into_inner()).take();
    drop(ports);
    Ok(())
}

/// Starts the [`DATAFLOW`] relays beside a running co-simulation (threads in-process,
/// processes otherwise, on a Zenoh mesh of their own ports), measures `n` rounds and stops them.
fn dataflow(
    kind: BusKind,
    master: &Bus,
    mesh: &[String],
    exe: &std::path::Path,
    world: &[String],
    n: usize,
) -> Result<(Vec<f64>, u64)> {
    let names: Vec<&str> = DATAFLOW.iter().map(|(name, _)| *name).collect();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut threads = Vec::new();
    let mut children = Vec::new();
    let mut ports = Vec::new();
    let mut endpoints: Vec<String> = mesh.to_vec();
    for (name, inputs) in DATAFLOW {
        if kind == BusKind::InProcess {
            let (b, s) = (master.fork(), stop.clone());
            threads.push(std::thread::spawn(move || {
                relay(&b, name, inputs, name, &s)
            }));
            continue;
        }
        let mut cmd = std::process::Command::new(exe);
        cmd.args(["plugin", name, "--bus", kind.name(), "--sim", master.sim()]);
        if kind == BusKind::Zenoh {
            let port = crate::bus::zenoh_bus::reserve_port()?;
            for e in &endpoints {
                cmd.arg("--connect").arg(e);
            }
            cmd.arg("--listen").arg(port.endpoint()).arg("--no-gossip");
            endpoints.push(port.endpoint());
            ports.push(port);
        }
        children.push(cmd.args(world).spawn()?);
    }
    let measured = master
        .wait_for(&names, false, Duration::from_secs(20))
        .map_err(anyhow::Error::from)
        .and_then(|()| {
            master
                .wait_seen(crate::peer::MASTER, &names, Duration::from_secs(20))
                .map_err(anyhow::Error::from)
        })
        .and_then(|()| dataflow_rounds(master, n));

    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    for h in threads {
        let _ = h.join();
    }
    for mut c in children {
        let _ = c.kill();
        let _ = c.wait();
    }
    drop(ports);
    measured.context("raw data-flow rounds")
}

/// Rounds of the raw [`DATAFLOW`] against its relay peers; wall time per round in
/// microseconds, and how many rounds were re-sent (see [`RelayPorts`]).
fn dataflow_rounds(master: &Bus, n: usize) -> Result<(Vec<f64>, u64)> {
    let t = master.transport();
    let mut subs: Vec<Box<dyn RawSubscriber>> = DATAFLOW
        .iter()
        .map(|(out, _)| {
            t.subscriber(
                &master.key(&format!("bench/{out}")),
                crate::bus::Qos::Lockstep,
                master.signal(),
            )
        })
        .collect::<Result<_, _>>()?;
    let mut publ = t.publisher(&master.key("bench/df-m"), crate::bus::Qos::Lockstep)?;
    let mut out = Vec::with_capacity(n);
    let mut resends = 0;
    for round in 1..=(n + 100) as u64 {
        let mut payload = [0u8; 64];
        payload[..8].copy_from_slice(&round.to_le_bytes());
        let send = |publ: &mut Box<dyn RawPublisher>| {
            if t.carries_values() {
                publ.put_value(std::sync::Arc::new(payload))
            } else {
                publ.put_bytes(&payload)
            }
        };
        let t0 = Instant::now();
        send(&mut publ)?;
        let mut resend_at = t0 + RESEND_AFTER;
        let mut got = vec![false; subs.len()];
        let mut idle = Backoff::default();
        loop {
            let epoch = master.epoch();
            for (s, g) in subs.iter_mut().zip(got.iter_mut()) {
                while let Some(p) = s.try_recv()? {
                    *g |= round_of(&p) == round;
                }
            }
            if got.iter().all(|&g| g) {
                break;
            }
            let now = Instant::now();
            if now - t0 > Duration::from_secs(5) {
                anyhow::bail!("the data-flow relays did not answer round {round} within 5 s");
            }
            if now >= resend_at {
                send(&mut publ)?;
                resends += 1;
                resend_at = now + RESEND_AFTER;
            }
            master.wait(epoch, Duration::from_millis(50), &mut idle);
        }
        if round > 100 {
            out.push(t0.elapsed().as_secs_f64() * 1e6);
        }
    }
    Ok((out, resends))
}

/// When an unanswered data-flow round is sent again.
const RESEND_AFTER: Duration = Duration::from_millis(200);

/// Raw ping-pong of 64 B over `t` against an echo peer; round trips in microseconds.
fn round_trips(master: &Bus, n: usize) -> Result<Vec<f64>> {
    let t = master.transport();
    let mut sub: Box<dyn RawSubscriber> = t.subscriber(
        &master.key("bench/pong"),
        crate::bus::Qos::Lockstep,
        master.signal(),
    )?;
    let mut publ: Box<dyn RawPublisher> =
        t.publisher(&master.key("bench/ping"), crate::bus::Qos::Lockstep)?;
    let payload = [7u8; 64];
    let mut out = Vec::with_capacity(n);
    for i in 0..n + 100 {
        let t0 = Instant::now();
        if t.carries_values() {
            publ.put_value(std::sync::Arc::new(payload))?;
        } else {
            publ.put_bytes(&payload)?;
        }
        let mut idle = Backoff::default();
        loop {
            let epoch = master.epoch();
            if sub.try_recv()?.is_some() {
                break;
            }
            if t0.elapsed() > Duration::from_secs(5) {
                anyhow::bail!("echo peer did not answer within 5 s");
            }
            master.wait(epoch, Duration::from_millis(50), &mut idle);
        }
        if i >= 100 {
            out.push(t0.elapsed().as_secs_f64() * 1e6);
        }
    }
    Ok(out)
}

/// Lockstep ticks: per-tick wall time (µs) and env-steps/s. Actions shuttle +x/-x near the
/// start; an environment whose episode ends (the time limit) is reset between ticks, untimed,
/// so every measured tick steps the whole batch however long the run.
fn ticks(env: &mut impl VecEnv, n: usize, batch: usize) -> Result<(Vec<f64>, f64)> {
    let seeds: Vec<u64> = (0..batch as u64).map(|i| episode_seed(1, i)).collect();
    env.reset(&seeds)?;
    let mut next_episode = batch as u64;
    let mut lat = Vec::with_capacity(n);
    let mut steps = 0u64;
    let mut busy = 0.0;
    for t in 0..n + 50 {
        for i in 0..batch {
            if env.batch().done(i) {
                env.reset_one(i, episode_seed(1, next_episode))?;
                next_episode += 1;
            }
        }
        let a = vec![(t % 2) as u8; batch];
        let live = (0..batch).filter(|&i| !env.batch().done(i)).count();
        let t0 = Instant::now();
        env.step(&a)?;
        let dt = t0.elapsed().as_secs_f64();
        if t >= 50 {
            lat.push(dt * 1e6);
            steps += live as u64;
            busy += dt;
        }
    }
    Ok((lat, steps as f64 / busy))
}

/// The master's thread on one CPU and a peer process's main thread on another, for as long as
/// this lives; the master thread's own mask comes back on drop. `None` with fewer than two
/// CPUs or when refused.
struct Affinity {
    saved: libc::cpu_set_t,
}

impl Affinity {
    fn split(peer: libc::pid_t) -> Option<Self> {
        let size = std::mem::size_of::<libc::cpu_set_t>();
        // SAFETY: cpu_set_t is plain data; every call gets a valid pointer and its size.
        unsafe {
            let mut saved: libc::cpu_set_t = std::mem::zeroed();
            if libc::sched_getaffinity(0, size, &mut saved) != 0 {
                return None;
            }
            let cpus: Vec<usize> = (0..libc::CPU_SETSIZE as usize)
                .filter(|&c| libc::CPU_ISSET(c, &saved))
                .take(2)
                .collect();
            let [mine, theirs] = cpus[..] else {
                return None;
            };
            let one = |c: usize| {
                let mut s: libc::cpu_set_t = std::mem::zeroed();
                libc::CPU_SET(c, &mut s);
                s
            };
            if libc::sched_setaffinity(peer, size, &one(theirs)) != 0 {
                return None;
            }
            if libc::sched_setaffinity(0, size, &one(mine)) != 0 {
                return None;
            }
            Some(Self { saved })
        }
    }
}

impl Drop for Affinity {
    fn drop(&mut self) {
        // SAFETY: restores the mask read in `split`.
        unsafe {
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &self.saved);
        }
    }
}

pub fn bench_bus(a: &BenchBusArgs) -> Result<serde_json::Value> {
    let mut world = a.world.clone();
    world.action_conditioned = true;
    let config: SimConfig = world.config()?;
    let exe = match &a.peer_exe {
        Some(e) => e.clone(),
        None => std::env::current_exe()?,
    };
    let mut results = Vec::new();
    for &kind in &a.buses {
        let sim = format!("bench-{}-{}", std::process::id(), kind.name());
        // Raw round trip first, on the master's own transport, against an echo peer.
        let mut o = CosimOptions::new(kind, &sim, 1);
        o.hosting = if kind == BusKind::InProcess {
            Hosting::Threads
        } else {
            Hosting::Processes {
                exe: exe.clone(),
                extra: world.to_args(),
            }
        };
        let mut rows = Vec::new();
        let (rtt, flow, flow_resends, rtt_pinned, hosting) = {
            let mut cosim = Cosim::start(&config, o.clone())
                .with_context(|| format!("starting peers over {}", kind.name()))?;
            let master = cosim.env.bus().clone();
            let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
            let mut echo_child = None;
            let echo_thread = if kind == BusKind::InProcess {
                let b = master.fork();
                let s = stop.clone();
                Some(std::thread::spawn(move || echo(&b, &s)))
            } else {
                let mut cmd = std::process::Command::new(&exe);
                cmd.args(["plugin", "echo", "--bus", kind.name(), "--sim", &sim]);
                for e in &cosim.mesh {
                    cmd.arg("--connect").arg(e);
                }
                if kind == BusKind::Zenoh {
                    cmd.arg("--no-gossip");
                }
                echo_child = Some(cmd.args(world.to_args()).spawn()?);
                None
            };
            master.wait_for(&["echo"], false, Duration::from_secs(20))?;
            // The raw figure is the transport's: each side polling on a core of its own. Left
            // to the scheduler, both sometimes share one core, and the round trip doubles.
            // Only iceoryx2 polls on the processes' main threads; Zenoh works on its own threads.
            let pinned = match &echo_child {
                Some(c) if kind == BusKind::Iceoryx2 => Affinity::split(c.id() as libc::pid_t),
                _ => None,
            };
            // The echo peer subscribes before it announces; give the pong path one warm-up.
            let rtt = round_trips(&master, a.round_trips);
            let rtt_pinned = pinned.is_some();
            drop(pinned);
            let rtt = rtt?;
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
            if let Some(h) = echo_thread {
                let _ = h.join();
            }
            if let Some(mut c) = echo_child {
                let _ = c.kill();
                let _ = c.wait();
            }
            let (flow, flow_resends) =
                dataflow(kind, &master, &cosim.mesh, &exe, &world.to_args(), a.ticks)?;
            for (l, layout) in a.layouts.iter().enumerate() {
                for &b in &a.batches {
                    drop(cosim);
                    let mut ob = o.clone();
                    ob.num_envs = b;
                    ob.sim = format!("{sim}-l{l}-b{b}");
                    ob.layout = layout.clone();
                    cosim = Cosim::start(&config, ob)
                        .with_context(|| format!("starting peers {layout} over {}", kind.name()))?;
                    let (lat, sps) = ticks(&mut cosim.env, a.ticks, b)?;
                    let median = p50(&lat);
                    let peers = layout.groups(cosim.env.graph())?.len();
                    rows.push((layout, peers, b, summary_us(lat), sps, median));
                }
            }
            (
                rtt,
                flow,
                flow_resends,
                rtt_pinned,
                if kind == BusKind::InProcess {
                    "threads"
                } else {
                    "processes"
                },
            )
        };
        let (rtt50, flow50) = (p50(&rtt), p50(&flow));
        results.push(json!({
            "bus": kind.name(),
            "peers": hosting,
            "raw_round_trip_64B": summary_us(rtt),
            "raw_round_trip_pinned": rtt_pinned,
            "raw_dataflow_64B": summary_us(flow),
            "raw_dataflow_over_raw_rtt_p50": flow50 / rtt50,
            "raw_dataflow_resent_rounds": flow_resends,
            "ticks": rows.iter().map(|(layout, peers, b, s, sps, p50)| json!({
                "layout": layout.to_string(),
                "plugin_peers": peers,
                "batch": b,
                "tick": s,
                "env_steps_per_s": sps,
                "tick_p50_over_raw_rtt_p50": p50 / rtt50,
                "tick_p50_over_raw_dataflow_p50": p50 / flow50,
            })).collect::<Vec<_>>(),
        }));
    }
    // The speed reference: the plugins called directly, no bus, one thread.
    let mut reference = Vec::new();
    for &b in &a.batches {
        let mut env = crate::InProcessEnv::new(config.clone(), b);
        let (lat, sps) = ticks(&mut env, a.ticks, b)?;
        reference.push(json!({"batch": b, "tick": summary_us(lat), "env_steps_per_s": sps}));
    }
    Ok(
        json!({"scene": config.scene.name, "ticks_per_point": a.ticks, "direct_calls": reference, "results": results}),
    )
}

pub fn run(a: BenchBusArgs) -> Result<()> {
    let v = bench_bus(&a)?;
    if a.json {
        println!("{}", serde_json::to_string(&v)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&v)?);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::inproc::InProcess;
    use std::sync::atomic::AtomicBool;
    use std::sync::Arc;

    fn in_process(sim: &str) -> Bus {
        Bus::new(Arc::new(InProcess::new()), sim).unwrap()
    }

    fn round_payload(round: u64) -> Arc<[u8; 64]> {
        let mut p = [0u8; 64];
        p[..8].copy_from_slice(&round.to_le_bytes());
        Arc::new(p)
    }

    /// The rounds answered on `sub` within a short wait.
    fn answers(sub: &mut Box<dyn RawSubscriber>) -> Vec<u64> {
        let deadline = Instant::now() + Duration::from_millis(300);
        let mut out = Vec::new();
        while Instant::now() < deadline {
            while let Some(p) = sub.try_recv().unwrap() {
                out.push(round_of(&p));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        out
    }

    #[test]
    fn a_relay_answers_complete_rounds_and_repeats() {
        let bus = in_process("relay-unit");
        let stop = Arc::new(AtomicBool::new(false));
        let (b, s) = (bus.fork(), stop.clone());
        let h = std::thread::spawn(move || relay(&b, "df-test", &["a", "b"], "x", &s));
        bus.wait_for(&["df-test"], false, Duration::from_secs(5))
            .unwrap();
        let t = bus.transport();
        let mut a = t
            .publisher(&bus.key("bench/a"), crate::bus::Qos::Lockstep)
            .unwrap();
        let mut bp = t
            .publisher(&bus.key("bench/b"), crate::bus::Qos::Lockstep)
            .unwrap();
        let mut x = t
            .subscriber(&bus.key("bench/x"), crate::bus::Qos::Lockstep, bus.signal())
            .unwrap();
        a.put_value(round_payload(1)).unwrap();
        assert_eq!(answers(&mut x), Vec::<u64>::new(), "one input of two");
        bp.put_value(round_payload(1)).unwrap();
        assert_eq!(answers(&mut x), vec![1]);
        // A repeat of the answered round (the master's re-send) is answered again.
        a.put_value(round_payload(1)).unwrap();
        assert_eq!(answers(&mut x), vec![1]);
        a.put_value(round_payload(2)).unwrap();
        bp.put_value(round_payload(2)).unwrap();
        assert_eq!(answers(&mut x), vec![2]);
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        h.join().unwrap().unwrap();
    }

    #[test]
    fn the_raw_data_flow_runs_in_process() {
        let bus = in_process("dataflow-unit");
        let (rounds, resends) = dataflow(
            BusKind::InProcess,
            &bus,
            &[],
            std::path::Path::new("unused"),
            &[],
            50,
        )
        .unwrap();
        assert_eq!(rounds.len(), 50);
        assert!(rounds.iter().all(|&us| us.is_finite() && us > 0.0));
        assert_eq!(resends, 0, "nothing is lost in process");
    }
}
