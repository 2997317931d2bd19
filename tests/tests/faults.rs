//! Faults: a plugin peer process is SIGKILLed mid-episode; bad input on every key.

use auv_bridge::bus::{BusKind, Token};
use auv_bridge::cosim::{Cosim, CosimOptions, Hosting};
use auv_bridge::eval::{run_episodes, Policy, ScriptedPolicy};
use auv_bridge::master::run_episodes_resilient;
use auv_bridge::peer::{layouts, PeerGroup};
use auv_bridge::{InProcessEnv, SimConfig, StepBatch, VecEnv};
use auv_plugins::policy::ScriptedKind;
use auv_plugins::scene::Scene;
use auv_tests::unique_sim;
use std::time::{Duration, Instant};

fn config() -> SimConfig {
    let mut c = SimConfig::new(Scene::load("multi-dynamic").unwrap());
    c.cpm.action_conditioned = true;
    c
}

fn processes(kind: BusKind, num_envs: usize, layout: &str) -> Cosim {
    let mut o = CosimOptions::new(kind, &unique_sim("kill"), num_envs);
    o.layout = layout.parse().unwrap();
    o.hosting = Hosting::Processes {
        exe: env!("CARGO_BIN_EXE_auv-test-peer").into(),
        extra: vec![
            "--scene".into(),
            "multi-dynamic".into(),
            "--action-conditioned".into(),
        ],
    };
    Cosim::start(&config(), o).unwrap()
}

/// The peer process hosting the sonar (alone or with others).
fn hosts_sonar(g: &PeerGroup) -> bool {
    g.hosts("sonar")
}

/// Kills the sonar's peer with SIGKILL after `after` actions, then starts a new one.
struct KillingPolicy {
    inner: ScriptedPolicy,
    acts: u32,
    after: u32,
    cosim_children: Vec<(PeerGroup, std::process::Child)>,
    spawner: auv_bridge::cosim::PeerSpawner,
    killed: u32,
}

impl Policy for KillingPolicy {
    fn begin(&mut self, env: usize, seed: u64) {
        self.inner.begin(env, seed)
    }
    fn act(&mut self, batch: &StepBatch, actions: &mut [u8]) {
        self.acts += 1;
        if self.acts == self.after {
            let i = self
                .cosim_children
                .iter()
                .position(|(g, _)| hosts_sonar(g))
                .unwrap();
            let (g, mut c) = self.cosim_children.remove(i);
            c.kill().unwrap(); // SIGKILL
            c.wait().unwrap();
            self.killed += 1;
            let new = self.spawner.spawn(&g).unwrap();
            self.cosim_children.push((g, new));
        }
        self.inner.act(batch, actions)
    }
}

fn kill_a_peer(kind: BusKind, layout: &str) {
    let cfg = config();
    let mut cosim = processes(kind, 2, layout);
    // Part 1: the kill is seen within 1 s as an aborted tick naming the peer.
    cosim.env.reset(&[5, 6]).unwrap();
    for _ in 0..20 {
        cosim.env.step(&[2, 2]).unwrap();
    }
    let i = cosim
        .children
        .iter()
        .position(|(g, _)| hosts_sonar(g))
        .unwrap();
    let (victim, mut sonar) = cosim.children.remove(i);
    let named = |s: &str| victim.members().iter().any(|k| s.contains(k.as_str()));
    sonar.kill().unwrap();
    let t0 = Instant::now();
    let err = loop {
        match cosim.env.step(&[2, 2]) {
            Err(e) => break e,
            Ok(_) => assert!(
                t0.elapsed() < Duration::from_secs(1),
                "kill not noticed within 1 s"
            ),
        }
    };
    let noticed = t0.elapsed();
    sonar.wait().unwrap();
    assert!(noticed < Duration::from_secs(1), "{noticed:?}");
    assert!(named(&err.to_string()), "{err}");
    assert!(
        cosim.env.aborted().is_some_and(named),
        "{:?}",
        cosim.env.aborted()
    );
    assert!(
        cosim.env.step(&[2, 2]).is_err(),
        "aborted episodes must be reset before stepping again"
    );
    eprintln!(
        "{}: SIGKILL of {victim} noticed after {noticed:?}: {err}",
        kind.name()
    );
    // Resumption: a new sonar, and the run goes on.
    let mut sp = cosim.spawner.clone().unwrap();
    let new = sp.spawn(&victim).unwrap();
    cosim.children.push((victim.clone(), new));
    cosim.spawner = Some(sp);
    cosim.env.wait_ready(Duration::from_secs(20)).unwrap();
    // The first tick after resumption goes through: the master re-sends it while outputs are
    // missing (a fresh route can lag its acknowledged token).
    let resends = cosim.env.resends;
    cosim.env.reset(&[5, 6]).unwrap();
    cosim.env.step(&[2, 2]).unwrap();
    eprintln!(
        "{}: first tick after resumption re-sent {} times",
        kind.name(),
        cosim.env.resends - resends
    );

    // Part 2: a kill in the middle of an evaluation aborts the running episodes, which are not
    // counted, and re-runs them when the peer is back: the results equal an undisturbed run.
    let mut reference = InProcessEnv::new(cfg.clone(), 2);
    let mut p = ScriptedPolicy::new(ScriptedKind::CpmGreedy, &cfg, 2).unwrap();
    let want = run_episodes(&mut reference, &mut p, 4, 99, |_| {}).unwrap();
    let mut killing = KillingPolicy {
        inner: ScriptedPolicy::new(ScriptedKind::CpmGreedy, &cfg, 2).unwrap(),
        acts: 0,
        after: 150,
        cosim_children: std::mem::take(&mut cosim.children),
        spawner: cosim.spawner.clone().unwrap(),
        killed: 0,
    };
    let run = run_episodes_resilient(
        &mut cosim.env,
        &mut killing,
        4,
        99,
        Duration::from_secs(20),
        |_| {},
    )
    .unwrap();
    cosim.children = std::mem::take(&mut killing.cosim_children);
    assert_eq!(killing.killed, 1);
    assert!(
        !run.peer_losses.is_empty() && run.peer_losses.iter().all(|p| named(p)),
        "{:?}",
        run.peer_losses
    );
    assert!(!run.aborted.is_empty(), "the running episodes were aborted");
    let key = |r: &auv_bridge::eval::EpisodeResult| {
        (r.index, r.seed, r.outcome, r.steps, r.ret.to_bits())
    };
    assert_eq!(
        run.results.iter().map(key).collect::<Vec<_>>(),
        want.iter().map(key).collect::<Vec<_>>()
    );
    eprintln!(
        "{}: aborted episodes {:?}, then all {} episodes matched the undisturbed run",
        kind.name(),
        run.aborted,
        run.results.len()
    );
}

#[test]
fn sigkill_a_zenoh_peer() {
    kill_a_peer(BusKind::Zenoh, layouts::PER_PLUGIN);
}

/// The process hosting vehicle, obstacles and sonar together goes at once.
#[test]
fn sigkill_a_zenoh_peer_hosting_three_plugins() {
    kill_a_peer(BusKind::Zenoh, layouts::SIM_GROUP);
}

#[test]
fn sigkill_an_iceoryx2_peer() {
    kill_a_peer(BusKind::Iceoryx2, layouts::PER_PLUGIN);
}

/// A missing peer (it never answers) fails the tick with an error naming it and its key.
#[test]
fn tick_timeout_names_the_missing_peer() {
    let cfg = config();
    let mut o = CosimOptions::new(BusKind::InProcess, &unique_sim("mute"), 1);
    o.master.tick_timeout = Duration::from_millis(300);
    o.unhosted = vec!["sonar".into()];
    let mut cosim = Cosim::start(&cfg, o).unwrap();
    let err = cosim.env.reset(&[1]).unwrap_err().to_string();
    assert!(
        err.contains("`sonar`") && err.contains("sonar/frame"),
        "{err}"
    );
    let _: Option<Token> = None;
}
