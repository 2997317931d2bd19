//! The agent as its own bus peer: the same JSON and the same results as with the policy inside
//! the master, and a lost agent is a clear error, not a hang.

use auv_bridge::agent::{AgentOptions, AgentThread, ExternalAgent};
use auv_bridge::bus::zenoh_bus::{reserve_port, PortReservation, ZenohOptions, ZenohTransport};
use auv_bridge::bus::{iox::Iceoryx2Transport, Bus, BusKind, Transport};
use auv_bridge::cosim::{Cosim, CosimOptions, Hosting};
use auv_bridge::eval::{run_episodes, EpisodeResult, OraclePolicy, Policy, ScriptedPolicy};
use auv_bridge::{InProcessEnv, SimConfig, VecEnv};
use auv_plugins::policy::ScriptedKind;
use auv_plugins::scene::Scene;
use auv_tests::unique_sim;
use std::process::{Child, Command, Output, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

const PEER: &str = env!("CARGO_BIN_EXE_auv-test-peer");

fn config(scene: &str) -> SimConfig {
    let mut c = SimConfig::new(Scene::load(scene).unwrap());
    c.cpm.action_conditioned = true;
    c
}

fn key(r: &EpisodeResult) -> (u64, u64, auv_schemas::Outcome, u32, u64) {
    (r.index, r.seed, r.outcome, r.steps, r.ret.to_bits())
}

/// The agent's bus handle and the options that make the master (and its peers) reach it.
fn agent_bus(kind: BusKind, sim: &str) -> (Bus, ZenohOptions) {
    match kind {
        BusKind::Zenoh => {
            let reserved = reserve_port().unwrap();
            let port = reserved.port();
            let t: Arc<dyn Transport> = Arc::new(
                ZenohTransport::open(&ZenohOptions {
                    no_gossip: true,
                    ..ZenohOptions::listen_on(port)
                })
                .unwrap(),
            );
            let master = ZenohOptions {
                connect: vec![format!("tcp/127.0.0.1:{port}")],
                ..ZenohOptions::default()
            };
            (Bus::new(t, sim).unwrap(), master)
        }
        BusKind::Iceoryx2 => (
            Bus::new(Arc::new(Iceoryx2Transport::open().unwrap()), sim).unwrap(),
            ZenohOptions::default(),
        ),
        BusKind::InProcess => unreachable!("the agent peer is for shared buses"),
    }
}

/// Batched evaluation (four environments, episodes finishing at different ticks, so resets
/// and steps interleave): the agent as a peer gives the in-process results exactly.
fn batched_evaluation(
    kind: BusKind,
    scene: &str,
    name: &str,
    episodes: u64,
    make: impl Fn(&SimConfig) -> Box<dyn Policy + Send>,
) {
    let cfg = config(scene);
    let sim = unique_sim("agent");
    let (bus, zenoh) = agent_bus(kind, &sim);
    let agent = AgentThread::spawn(
        bus,
        cfg.clone(),
        make(&cfg),
        AgentOptions {
            num_envs: 4,
            needs_action_g: name == "cpm-greedy",
            ..AgentOptions::default()
        },
    );
    let mut o = CosimOptions::new(kind, &sim, 4);
    o.zenoh = zenoh;
    o.master.external_agent = true;
    let mut cosim = Cosim::start(&cfg, o).unwrap();
    let mut inproc = InProcessEnv::new(cfg.clone(), 4);
    let want = run_episodes(&mut inproc, make(&cfg).as_mut(), episodes, 31, |_| {}).unwrap();
    let got = run_episodes(&mut cosim.env, &mut ExternalAgent, episodes, 31, |_| {}).unwrap();
    assert_eq!(
        want.iter().map(key).collect::<Vec<_>>(),
        got.iter().map(key).collect::<Vec<_>>(),
        "{} {scene} {name}",
        kind.name(),
    );
    assert_eq!(cosim.env.drops().total(), 0, "{:?}", cosim.env.drops());
    let steps: u32 = got.iter().map(|r| r.steps).sum();
    drop(cosim);
    // The agent leaves by itself once the master is gone.
    let report = agent.join().unwrap();
    assert_eq!(report.episodes, episodes);
    assert_eq!(report.superseded, 0);
    eprintln!(
        "{} {scene} {name}: {episodes} episodes, {steps} steps, {} act calls, identical",
        kind.name(),
        report.acts
    );
}

fn scripted(kind: ScriptedKind) -> impl Fn(&SimConfig) -> Box<dyn Policy + Send> {
    move |cfg| Box::new(ScriptedPolicy::new(kind, cfg, 4).unwrap())
}

#[test]
fn agent_thread_batched_zenoh_multi_dynamic() {
    let p = scripted(ScriptedKind::CpmGreedy);
    batched_evaluation(BusKind::Zenoh, "multi-dynamic", "cpm-greedy", 10, p);
}

#[test]
fn agent_thread_batched_iceoryx2_random() {
    let p = scripted(ScriptedKind::Random);
    batched_evaluation(BusKind::Iceoryx2, "random", "random", 10, p);
}

#[test]
fn agent_thread_batched_iceoryx2_oracle() {
    let p = |cfg: &SimConfig| Box::new(OraclePolicy::new(cfg, 4)) as Box<dyn Policy + Send>;
    batched_evaluation(BusKind::Iceoryx2, "multi-dynamic", "oracle", 5, p);
}

fn run_cli(args: &[&str]) -> Output {
    let out = Command::new(PEER)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Starts `auv-test-peer agent ...`; Zenoh agents listen on a reserved port, returned for the
/// master with its reservation (keep it while the agent runs).
fn spawn_agent(
    kind: BusKind,
    sim: &str,
    extra: &[&str],
) -> (Child, Vec<String>, Option<PortReservation>) {
    let mut cmd = Command::new(PEER);
    cmd.args(["agent", "--bus", kind.name(), "--sim", sim])
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .env("AUV_LOG", "warn,zenoh=error");
    let mut master = Vec::new();
    let mut reserved = None;
    if kind == BusKind::Zenoh {
        let r = reserve_port().unwrap();
        let e = r.endpoint();
        reserved = Some(r);
        cmd.args(["--listen", &e, "--no-gossip"]);
        master = vec!["--connect".to_string(), e];
    }
    (cmd.spawn().unwrap(), master, reserved)
}

/// Waits for a child's exit for at most `limit` (on a thread; no polling sleeps).
fn wait_exit(mut c: Child, limit: Duration) -> std::process::ExitStatus {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(c.wait());
    });
    rx.recv_timeout(limit)
        .expect("process did not exit in time")
        .unwrap()
}

/// `run --agent external` with `agent --policy P` as its own process prints exactly the JSON
/// of the in-process `run --policy P`.
fn same_json(kind: BusKind, scene: &str, policy: &str, seed: &str) {
    let sim = unique_sim("agentcli");
    let want = run_cli(&[
        "run", "--scene", scene, "--policy", policy, "--seed", seed, "--json", "--tracks",
    ]);
    let (agent, connect, _port) = spawn_agent(kind, &sim, &["--scene", scene, "--policy", policy]);
    let mut args = vec![
        "run",
        "--bus",
        kind.name(),
        "--sim",
        &sim,
        "--scene",
        scene,
        "--agent",
        "external",
        "--seed",
        seed,
        "--json",
        "--tracks",
    ];
    if policy == "cpm-greedy" {
        args.push("--action-conditioned");
    }
    args.extend(connect.iter().map(String::as_str));
    let got = run_cli(&args);
    assert!(!want.stdout.is_empty());
    assert_eq!(
        String::from_utf8_lossy(&want.stdout),
        String::from_utf8_lossy(&got.stdout),
        "{} {scene} {policy} seed {seed}",
        kind.name()
    );
    // The agent exits by itself once the master is gone.
    assert!(wait_exit(agent, Duration::from_secs(10)).success());
    let v: serde_json::Value = serde_json::from_slice(&got.stdout).unwrap();
    eprintln!(
        "{} {scene} {policy} seed {seed}: {} after {} steps, same JSON",
        kind.name(),
        v["outcome"],
        v["steps"]
    );
}

#[test]
fn agent_process_same_json_zenoh() {
    same_json(BusKind::Zenoh, "multi-dynamic", "cpm-greedy", "3");
}

#[test]
fn agent_process_same_json_iceoryx2() {
    same_json(BusKind::Iceoryx2, "random", "greedy", "5");
}

/// SIGKILL of the agent process mid-episode: the next tick fails within 1 s naming the agent.
fn agent_killed(kind: BusKind) {
    let cfg = config("multi-dynamic");
    let sim = unique_sim("agentkill");
    let (agent, connect, _port) = spawn_agent(kind, &sim, &["--policy", "greedy", "--envs", "2"]);
    let mut o = CosimOptions::new(kind, &sim, 2);
    o.hosting = Hosting::Processes {
        exe: PEER.into(),
        extra: vec!["--scene".into(), "multi-dynamic".into()],
    };
    o.zenoh.connect = connect.into_iter().skip(1).collect();
    o.master.external_agent = true;
    let mut cosim = Cosim::start(&cfg, o).unwrap();
    cosim.env.reset(&[5, 6]).unwrap();
    for _ in 0..5 {
        cosim.env.step(&[0, 0]).unwrap();
    }
    let mut agent = agent;
    agent.kill().unwrap(); // SIGKILL
    agent.wait().unwrap();
    let t0 = Instant::now();
    let err = cosim
        .env
        .step(&[0, 0])
        .expect_err("a tick without the agent must fail");
    let noticed = t0.elapsed();
    assert!(noticed < Duration::from_secs(1), "{noticed:?}");
    assert!(err.to_string().contains("agent"), "{err}");
    assert_eq!(cosim.env.aborted(), Some("agent"));
    eprintln!(
        "{}: SIGKILL of the agent noticed after {noticed:?}: {err}",
        kind.name()
    );
}

#[test]
fn agent_killed_zenoh() {
    agent_killed(BusKind::Zenoh);
}

#[test]
fn agent_killed_iceoryx2() {
    agent_killed(BusKind::Iceoryx2);
}

/// No agent at all: `run --agent external` fails after `--agent-timeout` naming the agent.
#[test]
fn agent_missing_is_a_clear_error() {
    let sim = unique_sim("noagent");
    let t0 = Instant::now();
    let out = Command::new(PEER)
        .args([
            "run",
            "--bus",
            "iceoryx2",
            "--sim",
            &sim,
            "--agent",
            "external",
            "--agent-timeout",
            "3",
        ])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    // Slow plugin peers may be named too; the agent always is.
    assert!(
        err.contains("@ready tokens of") && err.contains("agent"),
        "{err}"
    );
    assert!(t0.elapsed() < Duration::from_secs(20), "{:?}", t0.elapsed());
}

/// An agent started with other world settings than the master's (the R2 of `--r2-ratings`
/// here) refuses to start and names the field; the master, whose agent never gets ready,
/// prints no episode.
#[test]
fn an_agent_with_another_world_exits_naming_the_field() {
    let sim = unique_sim("agentworld");
    let r = reserve_port().unwrap();
    let endpoint = r.endpoint();
    let agent = Command::new(PEER)
        .args([
            "agent", "--bus", "zenoh", "--sim", &sim, "--policy", "greedy",
        ])
        .args(["--scene", "multi-dynamic", "--r2-ratings=0.2,0.1,-1,-3"])
        .args([
            "--listen",
            &endpoint,
            "--no-gossip",
            "--ready-timeout",
            "30",
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .env("AUV_LOG", "warn,zenoh=error")
        .spawn()
        .unwrap();
    // The master's output goes to a file: the peers it spawned outlive it for their ready
    // timeout and would hold a pipe open.
    let tmp = auv_tests::pki::temp_dir("agentworld");
    let out = tmp.0.join("master.json");
    let mut master = Command::new(PEER)
        .args([
            "run",
            "--bus",
            "zenoh",
            "--sim",
            &sim,
            "--scene",
            "multi-dynamic",
        ])
        .args(["--agent", "external", "--agent-timeout", "30", "--json"])
        .args(["--connect", &endpoint])
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out).unwrap())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let agent = auv_tests::wait_output(agent, Duration::from_secs(40));
    drop(r);
    // The master waits for an agent that never gets ready: stop it.
    let _ = master.kill();
    let _ = master.wait();
    let err = String::from_utf8_lossy(&agent.stderr);
    assert!(!agent.status.success(), "the agent must refuse: {err}");
    assert!(
        err.contains("another world than the master runs")
            && err.contains(
                "`reward.rating` is [0.2,0.1,-1.0,-3.0] here and [0.2,0.1,-10.0,-30.0] on the \
                 master"
            ),
        "{err}"
    );
    assert!(
        std::fs::read(&out).unwrap().is_empty(),
        "no episode is printed"
    );
}

/// An agent started without world flags flies the master's world (here the random scene
/// with the action-conditioned CPM that cpm-greedy reads) and reproduces the in-process
/// episode byte for byte.
#[test]
fn an_agent_without_world_flags_flies_the_masters_world() {
    let sim = unique_sim("agentadopt");
    let want = run_cli(&[
        "run",
        "--scene",
        "random",
        "--policy",
        "cpm-greedy",
        "--seed",
        "11",
        "--json",
    ]);
    let r = reserve_port().unwrap();
    let endpoint = r.endpoint();
    let agent = Command::new(PEER)
        .args([
            "agent",
            "--bus",
            "zenoh",
            "--sim",
            &sim,
            "--policy",
            "cpm-greedy",
        ])
        .args(["--listen", &endpoint, "--no-gossip"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .env("AUV_LOG", "warn,zenoh=error")
        .spawn()
        .unwrap();
    let got = run_cli(&[
        "run",
        "--bus",
        "zenoh",
        "--sim",
        &sim,
        "--scene",
        "random",
        "--action-conditioned",
        "--agent",
        "external",
        "--seed",
        "11",
        "--json",
        "--connect",
        &endpoint,
    ]);
    drop(r);
    let agent = auv_tests::wait_output(agent, Duration::from_secs(20));
    let err = String::from_utf8_lossy(&agent.stderr);
    assert!(agent.status.success(), "{err}");
    assert!(
        err.contains("flying the master's world (scene random"),
        "{err}"
    );
    assert!(!want.stdout.is_empty());
    assert_eq!(
        String::from_utf8_lossy(&want.stdout),
        String::from_utf8_lossy(&got.stdout)
    );
}
