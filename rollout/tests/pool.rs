//! The learner's side of the protocol over real Zenoh sessions on loopback: a worker thread
//! serves the jobs, while a rogue session floods the worker's rollout key with garbage,
//! malformed shards and stale ones, and puts the worker's own shard on a wildcard and on
//! another worker's key. Every bad message is refused and counted, and the update gets
//! exactly the shard an in-process collector makes.

use auv_bridge::bus::zenoh_bus::{reserve_port, ZenohOptions, ZenohTransport};
use auv_bridge::env::InProcessEnv;
use auv_policy::checkpoint::read_meta;
use auv_rollout::link::{PoolOptions, WorkerPool};
use auv_rollout::wire::{self, Rollout, RunSpec, PROTOCOL};
use auv_rollout::worker::{self, WorkerOptions};
use auv_rollout::{Collector, LocalEnvs, PolicyWeights, RolloutSource};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use zenoh::Wait;

const MODEL: &str = "../models/cpm-lstm-ppo-plus_multi-dynamic";

#[test]
fn bad_rollouts_are_refused_and_counted_and_the_update_gets_the_real_one() {
    let dir = Path::new(MODEL);
    let meta = read_meta(dir).unwrap();
    let mut cfg = meta.config.clone();
    cfg.envs = 2;
    cfg.rollout_steps = 2 * 24;
    let weights = PolicyWeights {
        version: 0,
        obs_norm: meta.obs_norm.clone(),
        safetensors: std::fs::read(dir.join("model.safetensors")).unwrap(),
    };
    let name = format!("pool-{}", std::process::id());
    let spec = RunSpec {
        run: "test-run".into(),
        seed: 5,
        scene: "multi-dynamic".into(),
        scene_toml: auv_plugins::scene::BUILTIN
            .iter()
            .find(|(n, _)| *n == "multi-dynamic")
            .unwrap()
            .1
            .into(),
        config: cfg.clone(),
        obs_len: meta.obs_len as u32,
        // Slow steps keep the update open for 2 envs × 24 steps × 3 ms, so the flood lands in
        // it even on a loaded machine (what arrives between updates counts as stale).
        step_delay_us: 3000,
    };
    let port = reserve_port().unwrap();
    let endpoint = port.endpoint();
    let mut pool = WorkerPool::open(
        PoolOptions {
            name: name.clone(),
            zenoh: ZenohOptions {
                listen: vec![endpoint.clone()],
                ..ZenohOptions::default()
            },
            workers_min: 1,
            deadline: Duration::from_secs(60),
            verbose: false,
        },
        spec.clone(),
    )
    .unwrap();
    drop(port);

    let stop = Arc::new(AtomicBool::new(false));
    let w_opts = WorkerOptions {
        name: name.clone(),
        id: "a".into(),
        envs: 2,
        zenoh: ZenohOptions::connect_to(endpoint.rsplit(':').next().unwrap().parse().unwrap()),
        stay: true,
        verbose: false,
        bus: None,
    };
    let w_stop = stop.clone();
    let w = std::thread::spawn(move || worker::run(&w_opts, w_stop));

    // The rogue: garbage, a shard with a NaN, a stale one, all under worker a's key.
    let rogue = ZenohTransport::open(&ZenohOptions::connect_to(
        endpoint.rsplit(':').next().unwrap().parse().unwrap(),
    ))
    .unwrap();
    let scene = auv_policy::eval::load_scene("multi-dynamic").unwrap();
    let snap = weights.snapshot(&cfg, meta.obs_len).unwrap();
    let mut c = Collector::new(
        Box::new(InProcessEnv::new(cfg.sim_config(scene.clone()), 2)),
        0,
        5,
    );
    c.reset(0).unwrap();
    let real = c
        .collect(&snap, 0, cfg.steps_per_env(), cfg.seq_len)
        .unwrap();
    let mut nan = real.clone();
    nan.values[3] = f32::NAN;
    let msg = |shard, update| {
        wire::encode(&Rollout {
            protocol: PROTOCOL,
            run: "test-run".into(),
            worker: "a".into(),
            update,
            shard,
        })
    };
    let key = wire::rollout_key(&name, "a");
    // Worker a's very shard, put on a wildcard and on worker b's key: refused by the key.
    let bad = [
        (key.clone(), b"not cbor".to_vec()),
        (key.clone(), msg(nan, 0)),
        (key.clone(), msg(real.clone(), 9)),
        (format!("auv/{name}/train/rollout/*"), msg(real.clone(), 0)),
        (wire::rollout_key(&name, "b"), msg(real.clone(), 0)),
    ];
    let flood_stop = stop.clone();
    let flood = std::thread::spawn(move || {
        while !flood_stop.load(Ordering::Relaxed) {
            for (k, b) in &bad {
                let _ = rogue.session().put(k.clone(), b.clone()).wait();
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    });

    std::thread::sleep(Duration::from_millis(300));
    pool.reset(0).unwrap();
    let got = pool.collect(&weights, 0).unwrap();
    std::thread::sleep(Duration::from_millis(100));
    let status = pool.status().unwrap();
    stop.store(true, Ordering::Relaxed);
    flood.join().unwrap();
    w.join().unwrap().unwrap();

    assert_eq!(got.len(), 1);
    assert_eq!(
        got[0], real,
        "the update must get the worker's shard, bit for bit"
    );
    assert!(status.rejected >= 2, "{status:?}");
    assert!(status.stale >= 1, "{status:?}");
    assert!(status.wrong_key >= 2, "{status:?}");
    assert_eq!(status.lost, 0, "{status:?}");

    // The same update in process gives the same shard.
    let mut local = LocalEnvs::new(
        Box::new(InProcessEnv::new(cfg.sim_config(scene), 2)),
        cfg,
        5,
    );
    local.reset(0).unwrap();
    assert_eq!(local.collect(&weights, 0).unwrap()[0], real);
}
