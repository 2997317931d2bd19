//! Criterion bench of the bus: one lockstep tick (batch 1 and 64) over in-process queues,
//! iceoryx2 and Zenoh, with the raw 64 B round trip of each transport as the baseline in the
//! same run, the plugins called directly as the floor, and the CBOR share of a batch-64 tick.
//!
//! `cargo bench -p auv-bridge --bench bus`. Plugin peers of iceoryx2 and Zenoh are `auv-peer`
//! processes, as in `auv bench bus`; in-process peers are threads.

use auv_bridge::bench::echo;
use auv_bridge::bus::zenoh_bus::{reserve_port, ZenohOptions, ZenohTransport};
use auv_bridge::bus::{
    inproc::InProcess, iox::Iceoryx2Transport, Backoff, Bus, BusKind, Qos, Transport,
};
use auv_bridge::cosim::{Cosim, CosimOptions, Hosting};
use auv_bridge::{InProcessEnv, SimConfig, VecEnv};
use auv_plugins::scene::Scene;
use auv_plugins::seed::episode_seed;
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

const KINDS: [BusKind; 3] = [BusKind::InProcess, BusKind::Iceoryx2, BusKind::Zenoh];

fn config() -> SimConfig {
    let mut c = SimConfig::new(Scene::load("multi-dynamic").expect("built-in scene"));
    c.cpm.action_conditioned = true;
    c
}

fn sim(tag: &str) -> String {
    format!("crit-{tag}-{}", std::process::id())
}

/// Two handles that reach each other: the pinger's and the echo's.
fn pair(kind: BusKind, sim: &str) -> (Bus, Bus) {
    let (a, b): (Arc<dyn Transport>, Arc<dyn Transport>) = match kind {
        BusKind::InProcess => {
            let t: Arc<dyn Transport> = Arc::new(InProcess::new());
            (t.clone(), t)
        }
        BusKind::Iceoryx2 => (
            Arc::new(Iceoryx2Transport::open().expect("iceoryx2")),
            Arc::new(Iceoryx2Transport::open().expect("iceoryx2")),
        ),
        BusKind::Zenoh => {
            let reserved = reserve_port().expect("port");
            let port = reserved.port();
            (
                Arc::new(ZenohTransport::open(&ZenohOptions::listen_on(port)).expect("zenoh")),
                Arc::new(ZenohTransport::open(&ZenohOptions::connect_to(port)).expect("zenoh")),
            )
        }
    };
    (Bus::new(a, sim).unwrap(), Bus::new(b, sim).unwrap())
}

/// The baseline: a 64 B ping to an echo peer and back, on the raw transport.
fn raw_round_trip(c: &mut Criterion) {
    let mut g = c.benchmark_group("raw_round_trip_64B");
    g.sample_size(30).measurement_time(Duration::from_secs(3));
    for kind in KINDS {
        let s = sim(&format!("rtt-{}", kind.name()));
        let (master, peer) = pair(kind, &s);
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let h = std::thread::spawn(move || echo(&peer, &st));
        let t = master.transport().clone();
        let mut sub = t
            .subscriber(&master.key("bench/pong"), Qos::Lockstep, master.signal())
            .unwrap();
        let mut publ = t
            .publisher(&master.key("bench/ping"), Qos::Lockstep)
            .unwrap();
        master
            .wait_for(&["echo"], false, Duration::from_secs(20))
            .unwrap();
        let payload = [7u8; 64];
        let mut ping = || {
            if t.carries_values() {
                publ.put_value(Arc::new(payload)).unwrap();
            } else {
                publ.put_bytes(&payload).unwrap();
            }
            let mut idle = Backoff::default();
            loop {
                let epoch = master.epoch();
                if sub.try_recv().unwrap().is_some() {
                    return;
                }
                master.wait(epoch, Duration::from_millis(50), &mut idle);
            }
        };
        // The echo subscribes before it announces, but the first pongs still warm up routes.
        for _ in 0..100 {
            ping();
        }
        g.bench_function(kind.name(), |b| b.iter(&mut ping));
        stop.store(true, Ordering::Relaxed);
        h.join().unwrap().unwrap();
    }
    g.finish();
}

/// Steps the batch `iters` times; done environments are reset outside the timed part.
fn timed_ticks(env: &mut dyn VecEnv, iters: u64, t: &mut u64) -> Duration {
    let n = env.num_envs();
    let mut busy = Duration::ZERO;
    for _ in 0..iters {
        for i in 0..n {
            if env.batch().done(i) {
                *t += 1;
                env.reset_one(i, episode_seed(1, *t)).unwrap();
            }
        }
        // +x/-x near the start: episodes run long and every environment steps.
        let a = vec![(*t % 2) as u8; n];
        *t += 1;
        let t0 = Instant::now();
        env.step(&a).unwrap();
        busy += t0.elapsed();
    }
    busy
}

/// One lockstep tick through the bus, batch 1 and 64, with six plugin peers (`per-plugin`) and
/// with four (`sim-group`: vehicle, obstacles and sonar in one).
fn tick(c: &mut Criterion) {
    let cfg = config();
    let mut g = c.benchmark_group("tick");
    g.sample_size(20).measurement_time(Duration::from_secs(4));
    for batch in [1usize, 64] {
        g.throughput(Throughput::Elements(batch as u64));
        let mut direct = InProcessEnv::new(cfg.clone(), batch);
        let seeds: Vec<u64> = (0..batch as u64).map(|i| episode_seed(1, i)).collect();
        direct.reset(&seeds).unwrap();
        let mut t = 1000;
        g.bench_with_input(BenchmarkId::new("direct-calls", batch), &batch, |b, _| {
            b.iter_custom(|iters| timed_ticks(&mut direct, iters, &mut t))
        });
        for (kind, layout) in KINDS
            .iter()
            .flat_map(|&k| [(k, "per-plugin"), (k, "sim-group")])
        {
            let name = format!("{}/{layout}", kind.name());
            let mut o = CosimOptions::new(
                kind,
                &sim(&format!("tick-{}-{layout}-{batch}", kind.name())),
                batch,
            );
            o.layout = auv_bridge::cli::parse_peers(layout).expect("a named layout");
            if kind != BusKind::InProcess {
                o.hosting = Hosting::Processes {
                    exe: env!("CARGO_BIN_EXE_auv-peer").into(),
                    extra: vec![
                        "--scene".into(),
                        "multi-dynamic".into(),
                        "--action-conditioned".into(),
                    ],
                };
            }
            let mut cosim = Cosim::start(&cfg, o).expect("starting the peers");
            cosim.env.reset(&seeds).unwrap();
            let mut t = 1000;
            g.bench_with_input(BenchmarkId::new(&name, batch), &batch, |b, _| {
                b.iter_custom(|iters| timed_ticks(&mut cosim.env, iters, &mut t))
            });
        }
    }
    g.finish();
}

/// CBOR cost of one tick at batch 64: every batch encoded once and decoded by each of its
/// subscribers (the fan-out of the six plugin peers and the master), no transport; then the
/// same in the compact layout.
fn cbor_tick(c: &mut Criterion) {
    use auv_schemas::{decode, encode_into, ActionMsg, Batch, Control, ControlKind, Message};
    let cfg = config();
    let n = 64;
    let mut env = InProcessEnv::new(cfg, n);
    let seeds: Vec<u64> = (0..n as u64).map(|i| episode_seed(1, i)).collect();
    env.reset(&seeds).unwrap();
    for t in 0..20u8 {
        env.step(&vec![t % 2; n]).unwrap();
    }
    let ticks: Vec<_> = (0..n).map(|i| env.last_tick(i).unwrap().clone()).collect();
    let control = Batch::new(
        ticks
            .iter()
            .map(|t| Control {
                stamp: t.pose().stamp,
                kind: ControlKind::Step,
                seed: 0,
            })
            .collect(),
    );
    let action = Batch::new(
        ticks
            .iter()
            .map(|t| ActionMsg {
                stamp: t.pose().stamp,
                action: 0,
            })
            .collect(),
    );
    let pose = Batch::new(ticks.iter().map(|t| *t.pose()).collect());
    let truth = Batch::new(ticks.iter().filter_map(|t| t.truth().cloned()).collect());
    let frame = Batch::new(ticks.iter().filter_map(|t| t.frame().cloned()).collect());
    let ratings = Batch::new(ticks.iter().filter_map(|t| t.ratings().cloned()).collect());
    let reward = Batch::new(ticks.iter().filter_map(|t| t.reward().copied()).collect());
    let obs = Batch::new(ticks.iter().map(|t| t.obs().clone()).collect());
    fn round<T: Message>(b: &Batch<T>, fan_out: usize, buf: &mut Vec<u8>) -> usize {
        encode_into(b, buf);
        for _ in 0..fan_out {
            std::hint::black_box(decode::<T>(buf).unwrap());
        }
        buf.len()
    }
    let mut buf = Vec::new();
    let mut g = c.benchmark_group("cbor_tick_batch64");
    g.sample_size(20).measurement_time(Duration::from_secs(2));
    g.throughput(Throughput::Elements(n as u64));
    g.bench_function("all_channels_with_fan_out", |b| {
        b.iter(|| {
            round(&control, 6, &mut buf)
                + round(&action, 1, &mut buf)
                + round(&pose, 5, &mut buf)
                + round(&truth, 3, &mut buf)
                + round(&frame, 3, &mut buf)
                + round(&ratings, 3, &mut buf)
                + round(&reward, 1, &mut buf)
                + round(&obs, 1, &mut buf)
        })
    });
    // Per channel, with its fan-out, to see where the CBOR time goes.
    g.bench_function("control_x6", |b| b.iter(|| round(&control, 6, &mut buf)));
    g.bench_function("action_x1", |b| b.iter(|| round(&action, 1, &mut buf)));
    g.bench_function("pose_x5", |b| b.iter(|| round(&pose, 5, &mut buf)));
    g.bench_function("truth_x3", |b| b.iter(|| round(&truth, 3, &mut buf)));
    g.bench_function("frame_x3", |b| b.iter(|| round(&frame, 3, &mut buf)));
    g.bench_function("ratings_x3", |b| b.iter(|| round(&ratings, 3, &mut buf)));
    g.bench_function("reward_x1", |b| b.iter(|| round(&reward, 1, &mut buf)));
    g.bench_function("obs_x1", |b| b.iter(|| round(&obs, 1, &mut buf)));
    g.finish();
    // The same tick in the compact layout of the iceoryx2 fast path.
    fn compact<T: Message>(b: &Batch<T>, fan_out: usize, buf: &mut Vec<u8>) -> usize {
        auv_schemas::encode_compact_into(b, buf);
        for _ in 0..fan_out {
            std::hint::black_box(decode::<T>(buf).unwrap());
        }
        buf.len()
    }
    let mut g = c.benchmark_group("compact_tick_batch64");
    g.sample_size(20).measurement_time(Duration::from_secs(2));
    g.throughput(Throughput::Elements(n as u64));
    g.bench_function("all_channels_with_fan_out", |b| {
        b.iter(|| {
            compact(&control, 6, &mut buf)
                + compact(&action, 1, &mut buf)
                + compact(&pose, 5, &mut buf)
                + compact(&truth, 3, &mut buf)
                + compact(&frame, 3, &mut buf)
                + compact(&ratings, 3, &mut buf)
                + compact(&reward, 1, &mut buf)
                + compact(&obs, 1, &mut buf)
        })
    });
    g.bench_function("truth_x3", |b| b.iter(|| compact(&truth, 3, &mut buf)));
    g.finish();
}

criterion_group!(benches, raw_round_trip, tick, cbor_tick);
criterion_main!(benches);
