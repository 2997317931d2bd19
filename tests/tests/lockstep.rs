//! The same seeds give bit-identical trajectories in-process and over every bus.

use auv_bridge::bus::BusKind;
use auv_bridge::cosim::{Cosim, CosimOptions};
use auv_bridge::episode::record_episode;
use auv_bridge::eval::{run_episodes, ScriptedPolicy};
use auv_bridge::master::record_episode_on;
use auv_bridge::peer::layouts;
use auv_bridge::{InProcessEnv, SimConfig, VecEnv};
use auv_plugins::policy::ScriptedKind;
use auv_plugins::scene::Scene;
use auv_tests::unique_sim;

/// `scene`; a scene name ending in `+tracker` adds the realistic sonar and the alpha-beta
/// tracker, which joins the graph as a seventh node between sonar and CPM.
fn config(scene: &str) -> SimConfig {
    let (name, tracker) = match scene.strip_suffix("+tracker") {
        Some(n) => (n, true),
        None => (scene, false),
    };
    let mut c = SimConfig::new(Scene::load(name).unwrap());
    c.cpm.action_conditioned = true;
    if tracker {
        c.sonar = auv_plugins::sonar::SonarConfig::realistic();
        c.cpm.tracker = auv_plugins::cpm::Tracker::FILTERED;
    }
    c
}

fn bits(p: &[[f64; 3]]) -> Vec<[u64; 3]> {
    p.iter().map(|v| v.map(f64::to_bits)).collect()
}

fn options(kind: BusKind, name: &str, n: usize, layout: &str) -> CosimOptions {
    let mut o = CosimOptions::new(kind, &unique_sim(name), n);
    o.layout = layout.parse().unwrap();
    o
}

/// One recorded episode per seed, then a batched run stepped side by side with the
/// in-process env, comparing every message of every tick. `layout` groups the plugins into
/// peers (one thread each).
fn identical(kind: BusKind, scene: &str, layout: &str) {
    let cfg = config(scene);
    let mut one = Cosim::start(&cfg, options(kind, "lock1", 1, layout)).unwrap();
    for seed in [1u64, 2] {
        let mut p1 = ScriptedPolicy::new(ScriptedKind::CpmGreedy, &cfg, 1).unwrap();
        let mut p2 = ScriptedPolicy::new(ScriptedKind::CpmGreedy, &cfg, 1).unwrap();
        let a = record_episode(&cfg, seed, &mut p1, true).unwrap();
        let b = record_episode_on(&mut one.env, seed, &mut p2, true).unwrap();
        assert_eq!(
            (a.outcome, a.steps, a.ret.to_bits()),
            (b.outcome, b.steps, b.ret.to_bits()),
            "{} seed {seed}",
            kind.name()
        );
        assert_eq!(bits(&a.path), bits(&b.path));
        assert_eq!(a.obstacles.len(), b.obstacles.len());
        for (x, y) in a.obstacles.iter().zip(&b.obstacles) {
            assert_eq!(bits(&x.centers), bits(&y.centers));
        }
        eprintln!(
            "{} {scene} ({layout}) seed {seed}: {} after {} steps, identical",
            kind.name(),
            a.outcome.as_str(),
            a.steps
        );
    }
    drop(one);
    let mut cosim = Cosim::start(&cfg, options(kind, "lock4", 4, layout)).unwrap();
    // Side by side, four environments, random policy (varied actions), 120 ticks.
    let mut inproc = InProcessEnv::new(cfg.clone(), 4);
    let seeds = [11, 12, 13, 14];
    inproc.reset(&seeds).unwrap();
    cosim.env.reset(&seeds).unwrap();
    let mut pa = ScriptedPolicy::new(ScriptedKind::Random, &cfg, 4).unwrap();
    let mut pb = ScriptedPolicy::new(ScriptedKind::Random, &cfg, 4).unwrap();
    for (i, s) in seeds.iter().enumerate() {
        use auv_bridge::eval::Policy;
        pa.begin(i, *s);
        pb.begin(i, *s);
    }
    let (mut aa, mut ab) = ([0u8; 4], [0u8; 4]);
    for t in 0..120 {
        use auv_bridge::eval::Policy;
        pa.act(inproc.batch(), &mut aa);
        pb.act(cosim.env.batch(), &mut ab);
        assert_eq!(aa, ab, "tick {t}");
        inproc.step(&aa).unwrap();
        cosim.env.step(&ab).unwrap();
        for i in 0..4 {
            assert_eq!(
                inproc.last_tick(i),
                cosim.env.last_tick(i),
                "env {i} tick {t}"
            );
        }
        assert_eq!(inproc.batch().obs, cosim.env.batch().obs);
        assert_eq!(inproc.batch().reward, cosim.env.batch().reward);
    }
    // Batched evaluation: same results whatever carries the plugins.
    let mut pa = ScriptedPolicy::new(ScriptedKind::CpmGreedy, &cfg, 4).unwrap();
    let mut pb = ScriptedPolicy::new(ScriptedKind::CpmGreedy, &cfg, 4).unwrap();
    let mut inproc = InProcessEnv::new(cfg.clone(), 4);
    let ra = run_episodes(&mut inproc, &mut pa, 6, 77, |_| {}).unwrap();
    let rb = run_episodes(&mut cosim.env, &mut pb, 6, 77, |_| {}).unwrap();
    let key = |r: &auv_bridge::eval::EpisodeResult| {
        (r.index, r.seed, r.outcome, r.steps, r.ret.to_bits())
    };
    assert_eq!(
        ra.iter().map(key).collect::<Vec<_>>(),
        rb.iter().map(key).collect::<Vec<_>>()
    );
    assert_eq!(cosim.env.drops().total(), 0, "{:?}", cosim.env.drops());
    let nodes = cosim.env.graph().names().len();
    assert_eq!(nodes, if scene.ends_with("+tracker") { 7 } else { 6 });
    let reports = cosim.stop_threads();
    let hosted: usize = reports.iter().map(|(g, _)| g.members().len()).sum();
    assert_eq!(hosted, nodes, "every node of the graph ran as a peer");
    for (k, r) in reports {
        let r = r.unwrap();
        assert_eq!(r.drops.total(), 0, "{k:?} {r:?}");
        assert_eq!(r.bad_control, 0, "{k:?}");
    }
}

#[test]
fn in_process_multi_dynamic() {
    identical(BusKind::InProcess, "multi-dynamic", layouts::PER_PLUGIN);
}
#[test]
fn in_process_random() {
    identical(BusKind::InProcess, "random", layouts::PER_PLUGIN);
}
#[test]
fn zenoh_multi_dynamic() {
    identical(BusKind::Zenoh, "multi-dynamic", layouts::PER_PLUGIN);
}
#[test]
fn zenoh_random() {
    identical(BusKind::Zenoh, "random", layouts::PER_PLUGIN);
}
#[test]
fn iceoryx2_multi_dynamic() {
    identical(BusKind::Iceoryx2, "multi-dynamic", layouts::PER_PLUGIN);
}
#[test]
fn iceoryx2_random() {
    identical(BusKind::Iceoryx2, "random", layouts::PER_PLUGIN);
}

// Co-hosted plugins: vehicle, obstacles and sonar in one peer; then all six in one.
#[test]
fn zenoh_multi_dynamic_sim_group() {
    identical(BusKind::Zenoh, "multi-dynamic", layouts::SIM_GROUP);
}
#[test]
fn iceoryx2_random_sim_group() {
    identical(BusKind::Iceoryx2, "random", layouts::SIM_GROUP);
}
#[test]
fn in_process_multi_dynamic_sim_group() {
    identical(BusKind::InProcess, "multi-dynamic", layouts::SIM_GROUP);
}
#[test]
fn zenoh_random_all_plugins_in_one_peer() {
    identical(
        BusKind::Zenoh,
        "random",
        "vehicle+obstacles+sonar+cpm+reward+observation",
    );
}

// The graph with the tracker as a seventh plugin, on its own key (`tracker/tracks`).
#[test]
fn in_process_random_with_the_tracker() {
    identical(BusKind::InProcess, "random+tracker", layouts::PER_PLUGIN);
}
#[test]
fn zenoh_random_with_the_tracker() {
    identical(BusKind::Zenoh, "random+tracker", layouts::PER_PLUGIN);
}
#[test]
fn iceoryx2_multi_dynamic_with_the_tracker() {
    identical(
        BusKind::Iceoryx2,
        "multi-dynamic+tracker",
        layouts::PER_PLUGIN,
    );
}
#[test]
fn zenoh_multi_dynamic_sim_group_with_the_tracker() {
    identical(BusKind::Zenoh, "multi-dynamic+tracker", layouts::SIM_GROUP);
}
