//! `bench wall`: wall-clock mode's tick jitter and deadline misses per rate and bus, with an
//! external sonar driver on the other side (the reference Python driver `auv_driver.exact_sonar`
//! on Zenoh; on iceoryx2, which the Python package does not speak, the same exact sonar in Rust
//! on its own iceoryx2 node, [`run_exact_sonar_driver`]). `--soak SECS` runs one long episode
//! stream at 10 Hz with a driver that adds jitter and drops 5 % of its frames.

use crate::bus::{Backoff, Bus, BusKind};
use crate::clock::WallClock;
use crate::cosim::{Cosim, CosimOptions, Hosting};
use crate::env::VecEnv;
use crate::eval::{policy_by_name, prepare_world};
use crate::hil::OnMissing;
use crate::sim::SimConfig;
use anyhow::{bail, Context, Result};
use auv_plugins::seed::episode_seed;
use auv_schemas::{Batch, ObstacleTruth, Pose, SonarFrame, Stamp};
use clap::Args;
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};
use std::collections::HashMap;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[derive(Args, Clone, Debug)]
pub struct BenchWallArgs {
    /// Tick rates, Hz.
    #[arg(long, value_delimiter = ',', default_value = "5,10,50")]
    pub rates: Vec<f64>,
    /// Ticks per (bus, rate): 1000 is 100 s at 10 Hz.
    #[arg(long, default_value_t = 1000)]
    pub ticks: u64,
    /// Transports (zenoh, iceoryx2).
    #[arg(long, value_delimiter = ',', default_value = "zenoh,iceoryx2")]
    pub buses: Vec<BusKind>,
    /// Instead: a soak of this many seconds at 10 Hz on each bus, the driver adding up to 20 ms
    /// of jitter and dropping 5 % of the frames (`--on-missing hold`); reports the counts.
    #[arg(long, value_name = "SECS")]
    pub soak: Option<f64>,
    /// Scene of the episodes (run back to back, seeds 0, 1, ...).
    #[arg(long, default_value = "multi-dynamic")]
    pub scene: String,
    /// The Python package of the drivers (PYTHONPATH for `python3 -m auv_driver...`).
    #[arg(long, default_value = "drivers/python")]
    pub drivers: PathBuf,
    /// Executable hosting the plugin peers (`plugin` subcommand); default: this one.
    #[arg(long)]
    pub peer_exe: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

/// The driver on the other side of one measurement.
enum Driver {
    Python(Child),
    Thread(
        std::thread::JoinHandle<Result<DriverCounts>>,
        std::sync::Arc<AtomicBool>,
    ),
}

impl Driver {
    fn stop(self) -> Result<Option<DriverCounts>> {
        match self {
            Driver::Python(mut c) => {
                let _ = c.kill();
                let _ = c.wait();
                Ok(None)
            }
            Driver::Thread(h, stop) => {
                stop.store(true, Ordering::Relaxed);
                match h.join() {
                    Ok(r) => r.map(Some),
                    Err(_) => bail!("the driver thread panicked"),
                }
            }
        }
    }
}

/// What the Rust driver did.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct DriverCounts {
    pub sent: u64,
    pub dropped: u64,
}

/// Faults a driver injects (soak).
#[derive(Debug, Clone, Copy, Default)]
pub struct Faults {
    pub jitter: Duration,
    pub drop: f64,
    pub seed: u64,
}

/// The exact sonar as an external driver on `bus` (any transport): for each pose and truth of
/// one stamp it publishes the emulator's frame on `sonar/frame`, after the declared token
/// `@alive/sonar-driver`; with `faults`, each frame is delayed by up to `jitter` and a
/// fraction `drop` is never sent.
pub fn run_exact_sonar_driver(
    bus: &Bus,
    config: &SimConfig,
    faults: Faults,
    stop: &AtomicBool,
) -> Result<DriverCounts> {
    let mut poses = bus.subscriber::<Pose>()?;
    let mut truths = bus.subscriber::<ObstacleTruth>()?;
    let mut out = bus.publisher::<SonarFrame>()?;
    let _token = bus.alive_token(&crate::hil::driver_name("sonar"))?;
    let mut sonar = auv_plugins::sonar::Sonar::new(config.sonar);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(faults.seed);
    let mut p: HashMap<Vec<Stamp>, Batch<Pose>> = HashMap::new();
    let mut t: HashMap<Vec<Stamp>, Batch<ObstacleTruth>> = HashMap::new();
    let mut delayed: Vec<(Instant, Batch<SonarFrame>)> = Vec::new();
    let mut counts = DriverCounts::default();
    let mut idle = Backoff::default();
    while !stop.load(Ordering::Relaxed) {
        let epoch = bus.epoch();
        let mut got = false;
        while let Some(b) = poses.try_recv()? {
            p.insert(crate::bus::stamps(&b), b);
            got = true;
        }
        while let Some(b) = truths.try_recv()? {
            t.insert(crate::bus::stamps(&b), b);
            got = true;
        }
        let ready: Vec<Vec<Stamp>> = p.keys().filter(|k| t.contains_key(*k)).cloned().collect();
        for k in ready {
            let (pb, tb) = (p.remove(&k).expect("listed"), t.remove(&k).expect("listed"));
            let frames: Vec<SonarFrame> = pb
                .items
                .iter()
                .zip(&tb.items)
                .map(|(pose, truth)| sonar.step(pose, truth))
                .collect();
            if faults.drop > 0.0 && rng.random_bool(faults.drop.min(1.0)) {
                counts.dropped += 1;
                continue;
            }
            let delay = if faults.jitter > Duration::ZERO {
                faults.jitter.mul_f64(rng.random::<f64>())
            } else {
                Duration::ZERO
            };
            delayed.push((Instant::now() + delay, Batch::new(frames)));
        }
        // Old unmatched halves (a tick given up on) are never answered.
        if p.len() > 64 {
            p.clear();
        }
        if t.len() > 64 {
            t.clear();
        }
        let now = Instant::now();
        let mut i = 0;
        while i < delayed.len() {
            if delayed[i].0 <= now {
                let (_, b) = delayed.remove(i);
                out.publish(b)?;
                counts.sent += 1;
            } else {
                i += 1;
            }
        }
        if got {
            idle.reset();
            continue;
        }
        let wait = delayed
            .iter()
            .map(|(at, _)| at.saturating_duration_since(now))
            .min()
            .unwrap_or(Duration::from_millis(20))
            .min(Duration::from_millis(20));
        bus.wait(epoch, wait, &mut idle);
    }
    Ok(counts)
}

fn loadavg() -> Value {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| {
            let v: Vec<f64> = s
                .split_whitespace()
                .take(3)
                .filter_map(|x| x.parse().ok())
                .collect();
            (v.len() == 3).then(|| json!(v))
        })
        .unwrap_or(Value::Null)
}

fn rss_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines()
        .find(|l| l.starts_with("VmRSS:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

/// One measurement: `ticks` rounds (or `seconds`) at `rate` on `kind`.
fn measure(
    a: &BenchWallArgs,
    kind: BusKind,
    rate: f64,
    ticks: Option<u64>,
    seconds: Option<f64>,
    faults: Faults,
) -> Result<Value> {
    let clock = WallClock::from_rate(rate).map_err(anyhow::Error::msg)?;
    let scene = auv_plugins::scene::Scene::load(&a.scene)?;
    let mut config = SimConfig::new(scene);
    prepare_world("cpm-greedy", &mut config)?;
    let mut policy = policy_by_name("cpm-greedy", &config, 1)?;
    let exe = match &a.peer_exe {
        Some(p) => p.clone(),
        None => std::env::current_exe()?,
    };
    let sim = format!("wall-{}-{}", std::process::id(), kind.name());
    let mut o = CosimOptions::new(kind, &sim, 1);
    o.hosting = Hosting::Processes {
        exe,
        extra: Vec::new(),
    };
    o.master.clock = Some(clock);
    o.external_sonar = Some(Duration::from_secs(1));
    o.source.timeout = Duration::from_secs(60);
    o.source.on_missing = OnMissing::Hold;
    let load_before = loadavg();
    let rss_before = rss_kib();
    let mut cosim = Cosim::start(&config, o).context("starting the co-simulation")?;
    let driver = match kind {
        BusKind::Zenoh => {
            let e = cosim
                .endpoint
                .clone()
                .context("the master's zenoh endpoint")?;
            let mut cmd = Command::new("python3");
            cmd.args([
                "-m",
                "auv_driver.exact_sonar",
                "--sim",
                &sim,
                "--connect",
                &e,
            ])
            .args(["--max-seconds", "100000"])
            .env("PYTHONPATH", &a.drivers)
            .stdin(Stdio::null())
            .stdout(Stdio::null());
            if faults.drop > 0.0 || faults.jitter > Duration::ZERO {
                cmd.args([
                    "--drop",
                    &faults.drop.to_string(),
                    "--jitter-ms",
                    &(faults.jitter.as_secs_f64() * 1e3).to_string(),
                    "--seed",
                    &faults.seed.to_string(),
                ]);
            }
            Driver::Python(cmd.spawn().context("python3 -m auv_driver.exact_sonar")?)
        }
        BusKind::Iceoryx2 => {
            let bus = Bus::new(
                std::sync::Arc::new(crate::bus::iox::Iceoryx2Transport::open()?),
                &sim,
            )?;
            let stop = std::sync::Arc::new(AtomicBool::new(false));
            let (s, c) = (stop.clone(), config.clone());
            Driver::Thread(
                std::thread::spawn(move || run_exact_sonar_driver(&bus, &c, faults, &s)),
                stop,
            )
        }
        BusKind::InProcess => bail!("bench wall measures zenoh and iceoryx2"),
    };
    let started = Instant::now();
    let mut outcomes: std::collections::BTreeMap<&'static str, u64> = Default::default();
    let mut episode = 0u64;
    let mut actions = [0u8];
    let result = (|| -> Result<()> {
        cosim.env.reset_one(0, episode_seed(0, episode))?;
        policy.begin(0, episode_seed(0, episode));
        loop {
            let done_ticks = cosim.env.clock_report().map_or(0, |c| c.ticks);
            if ticks.is_some_and(|n| done_ticks >= n)
                || seconds.is_some_and(|s| started.elapsed().as_secs_f64() >= s)
            {
                return Ok(());
            }
            policy.act(cosim.env.batch(), &mut actions);
            cosim.env.step(&actions)?;
            if cosim.env.batch().done(0) {
                *outcomes
                    .entry(cosim.env.batch().info[0].outcome.as_str())
                    .or_default() += 1;
                episode += 1;
                let seed = episode_seed(0, episode);
                cosim.env.reset_one(0, seed)?;
                policy.begin(0, seed);
            }
        }
    })();
    let secs = started.elapsed().as_secs_f64();
    let clock_report = cosim.env.clock_report().unwrap_or_default();
    let relays = cosim.stop_relays()?;
    let driver_counts = driver.stop()?;
    result?;
    let period_us = clock.period.as_secs_f64() * 1e6;
    let j = clock_report.jitter_us;
    let mut v = json!({
        "bus": kind.name(),
        "driver": if kind == BusKind::Zenoh { "python auv_driver.exact_sonar" } else { "rust exact sonar, own iceoryx2 node (thread)" },
        "rate_hz": rate,
        "period_us": period_us,
        "ticks": clock_report.ticks,
        "seconds": secs,
        "missed_deadlines": clock_report.missed_deadlines,
        "skipped_slots": clock_report.skipped_slots,
        "late_agent": clock_report.late_agent,
        "jitter_us": j,
        "round_us": clock_report.round_us,
        "p99_jitter_pct_of_period": j.p99 as f64 / period_us * 100.0,
        "episodes_done": outcomes.values().sum::<u64>(),
        "outcomes": outcomes,
        "relay": relays.first().map(|(_, r)| r.clone()),
        "drops": cosim.env.drops(),
        "loadavg_before": load_before,
        "loadavg_after": loadavg(),
    });
    if let Some(c) = driver_counts {
        v["driver_counts"] = json!(c);
    }
    if seconds.is_some() {
        v["master_rss_kib"] = json!({"before": rss_before, "after": rss_kib()});
    }
    if (rate - 10.0).abs() < 1e-9 {
        v["goal_10hz_met"] =
            json!(clock_report.missed_deadlines == 0 && (j.p99 as f64) < period_us * 0.1);
    }
    Ok(v)
}

pub fn run(a: BenchWallArgs) -> Result<()> {
    if a.ticks == 0 {
        bail!("--ticks must be at least 1");
    }
    let mut rows = Vec::new();
    for &kind in &a.buses {
        if kind == BusKind::InProcess {
            bail!("bench wall measures zenoh and iceoryx2 (an external driver needs one)");
        }
        if let Some(secs) = a.soak {
            let faults = Faults {
                jitter: Duration::from_millis(20),
                drop: 0.05,
                seed: 1,
            };
            let mut v = measure(&a, kind, 10.0, None, Some(secs), faults)?;
            v["soak"] = json!({"seconds": secs, "driver_jitter_ms": 20, "driver_drop": 0.05});
            eprintln!("{}", serde_json::to_string(&v)?);
            rows.push(v);
            continue;
        }
        for &rate in &a.rates {
            let v = measure(&a, kind, rate, Some(a.ticks), None, Faults::default())?;
            eprintln!("{}", serde_json::to_string(&v)?);
            rows.push(v);
        }
    }
    let out = json!({"bench": "wall", "scene": a.scene, "rows": rows});
    if a.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(())
}
