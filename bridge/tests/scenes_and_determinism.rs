//! Scene feasibility, and determinism of the whole tick pipeline: the same seed gives the same
//! bytes on every channel, and replaying recorded actions reproduces the recording.

use auv_bridge::eval::{Policy, ScriptedPolicy};
use auv_bridge::{InProcessEnv, SimConfig, Tick, VecEnv};
use auv_plugins::oracle::shortest_path;
use auv_plugins::policy::ScriptedKind;
use auv_plugins::scene::Scene;
use auv_schemas::Outcome;

fn config(scene: &str) -> SimConfig {
    let mut c = SimConfig::new(Scene::load(scene).unwrap());
    c.cpm.action_conditioned = true;
    c
}

/// Every message of a tick, CBOR-encoded in graph order.
fn encode_tick(t: &Tick, out: &mut Vec<Vec<u8>>) {
    for m in t.messages().iter().flatten() {
        out.push(auv_schemas::encode_any(m.kind(), std::slice::from_ref(m)).unwrap());
    }
}

/// Runs one episode with `policy` (or the given actions) and returns (actions, CBOR stream).
fn record(
    config: &SimConfig,
    seed: u64,
    scripted: Option<ScriptedKind>,
    replay: &[u8],
) -> (Vec<u8>, Vec<Vec<u8>>) {
    let mut env = InProcessEnv::new(config.clone(), 1);
    env.reset_one(0, seed).unwrap();
    let mut policy = scripted.map(|k| ScriptedPolicy::new(k, config, 1).unwrap());
    if let Some(p) = policy.as_mut() {
        p.begin(0, seed);
    }
    let mut stream = Vec::new();
    encode_tick(env.last_tick(0).unwrap(), &mut stream);
    let mut actions = Vec::new();
    let mut a = [0u8];
    loop {
        match policy.as_mut() {
            Some(p) => p.act(env.batch(), &mut a),
            None => a[0] = replay[actions.len()],
        }
        actions.push(a[0]);
        let done = env.step(&a).unwrap().done(0);
        encode_tick(env.last_tick(0).unwrap(), &mut stream);
        if done || (policy.is_none() && actions.len() == replay.len()) {
            return (actions, stream);
        }
    }
}

#[test]
fn same_seed_gives_byte_identical_message_streams_and_replay_reproduces_them() {
    for scene in ["multi-dynamic", "random", "basic"] {
        let mut c = config(scene);
        c.sonar = auv_plugins::sonar::SonarConfig::realistic(); // exercise the noise stream too
        for kind in [ScriptedKind::CpmGreedy, ScriptedKind::Random] {
            let (actions, a) = record(&c, 11, Some(kind), &[]);
            let (_, b) = record(&c, 11, Some(kind), &[]);
            assert_eq!(a, b, "{scene}/{kind:?}: same seed, different bytes");
            let (_, replayed) = record(&c, 11, None, &actions);
            assert_eq!(
                a, replayed,
                "{scene}/{kind:?}: replaying the actions diverged"
            );
            let (_, other) = record(&c, 12, Some(kind), &[]);
            assert_ne!(
                a, other,
                "{scene}/{kind:?}: different seeds gave the same episode"
            );
        }
    }
}

#[test]
fn fixed_phase_makes_every_seed_the_same_scene() {
    let mut c = config("multi-dynamic");
    c.scene.fixed_phase = true;
    let (_, a) = record(&c, 1, Some(ScriptedKind::Greedy), &[]);
    let (_, b) = record(&c, 2, Some(ScriptedKind::Greedy), &[]);
    assert_eq!(a, b);
}

/// The ground-truth planner finds a path, and the environment agrees that it succeeds.
#[test]
fn basic_and_multi_dynamic_are_feasible_and_need_avoidance() {
    for scene in ["basic", "multi-dynamic"] {
        let c = config(scene);
        let mut found = 0;
        for seed in 0..3 {
            let Ok(plan) = shortest_path(&c.scene, seed, 3_000_000) else {
                continue;
            };
            let actions: Vec<u8> = plan.iter().map(|a| a.index()).collect();
            let mut env = InProcessEnv::new(c.clone(), 1);
            env.reset_one(0, seed).unwrap();
            let mut outcome = Outcome::Running;
            for a in &actions {
                outcome = env.step(&[*a]).unwrap().info[0].outcome;
            }
            assert_eq!(
                outcome,
                Outcome::Success,
                "{scene} seed {seed}: the plan does not succeed"
            );
            found += 1;
        }
        assert!(found > 0, "{scene}: no feasible seed among 0..3");
    }
    // Going straight ahead collides in `basic`: the pillar is on the line.
    let c = config("basic");
    let mut env = InProcessEnv::new(c, 1);
    env.reset_one(0, 0).unwrap();
    let mut outcome = Outcome::Running;
    while outcome == Outcome::Running {
        outcome = env.step(&[2]).unwrap().info[0].outcome;
    }
    assert_eq!(outcome, Outcome::Collision);
}

#[test]
fn cpm_greedy_clears_multi_dynamic_where_greedy_collides() {
    let c = config("multi-dynamic");
    let mut env = InProcessEnv::new(c.clone(), 4);
    let run = |kind, env: &mut InProcessEnv| {
        let mut p = ScriptedPolicy::new(kind, &c, 4).unwrap();
        let r = auv_bridge::eval::run_episodes(env, &mut p, 20, 99, |_| {}).unwrap();
        r.iter().filter(|r| r.outcome == Outcome::Success).count()
    };
    let greedy = run(ScriptedKind::Greedy, &mut env);
    let cpm = run(ScriptedKind::CpmGreedy, &mut env);
    assert!(cpm >= 18, "cpm-greedy succeeded {cpm}/20");
    assert!(greedy < cpm, "greedy {greedy} vs cpm-greedy {cpm}");
}

#[test]
fn results_do_not_depend_on_the_batch_size() {
    let c = config("random");
    let run = |b: usize| {
        let mut env = InProcessEnv::new(c.clone(), b);
        let mut p = ScriptedPolicy::new(ScriptedKind::CpmGreedy, &c, b).unwrap();
        auv_bridge::eval::run_episodes(&mut env, &mut p, 12, 5, |_| {})
            .unwrap()
            .iter()
            .map(|r| (r.seed, r.outcome, r.steps))
            .collect::<Vec<_>>()
    };
    assert_eq!(run(1), run(5));
    // More environments than episodes: the spare ones idle, the results are the same.
    assert_eq!(run(1), run(16));
}

#[test]
fn bad_batches_are_errors_not_panics() {
    let mut env = InProcessEnv::new(config("corridor"), 2);
    assert!(env.step(&[0, 0]).is_err(), "stepping before reset");
    env.reset(&[1, 2]).unwrap();
    assert!(env.step(&[0]).is_err());
    assert!(env.step(&[0, 6]).is_err());
    assert!(env.reset_one(5, 0).is_err());
}
