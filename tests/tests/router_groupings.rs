//! Episodes through the reference router (`bridge/zenoh-router.json5`: mutual TLS, access
//! control) on loopback, for every way of grouping the plugins into client processes: one
//! client per plugin, the sim group, and all six in one client. Each episode (plugins, agent
//! and master started afresh, `auv run --join --agent external`) must print exactly the JSON
//! of the in-process episode of its seed, and none may stall.
//!
//! `AUV_ROUTER_EPISODES=34` runs 34 episodes per grouping (102 in all); CI runs 10 (30).

use auv_tests::pki::{path, temp_dir, Pki};
use auv_tests::{unique_sim, wait_output};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const PEER: &str = env!("CARGO_BIN_EXE_auv-test-peer");
const SCENE: &str = "multi-dynamic";

const GROUPINGS: [(&str, &str); 3] = [
    (
        "per-plugin",
        "vehicle,obstacles,sonar,cpm,reward,observation",
    ),
    (
        "sim-group",
        "vehicle+obstacles+sonar,cpm,reward,observation",
    ),
    (
        "one client",
        "vehicle+obstacles+sonar+cpm+reward+observation",
    ),
];

fn episodes() -> u64 {
    std::env::var("AUV_ROUTER_EPISODES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10)
}

/// The shipped client config for role `cn`, reaching the router on `port`.
fn client(pki: &Pki, cn: &str, port: u16, dir: &Path, name: &str) -> String {
    let endpoint = format!("tls/localhost:{port}");
    path(&auv_tests::pki::client_config_at(
        pki, cn, &endpoint, dir, name,
    ))
}

fn spawn(args: &[&str]) -> Child {
    Command::new(PEER)
        .args(args)
        .env("AUV_LOG", "warn,zenoh=error")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn in_process(seed: &str) -> String {
    let out = Command::new(PEER)
        .args([
            "run",
            "--scene",
            SCENE,
            "--policy",
            "cpm-greedy",
            "--seed",
            seed,
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn every_grouping_of_the_plugins_behind_the_secured_router_runs_the_in_process_episodes() {
    let tmp = temp_dir("groupings");
    let pki = Pki::new(&tmp.0, "auv");
    let (_router, port) = auv_tests::pki::reference_router(&pki, &tmp.0);
    let sim_cfg = client(&pki, "sim", port, &tmp.0, "sim");
    let agent_cfg = client(&pki, "agent", port, &tmp.0, "agent");
    let world = ["--scene", SCENE, "--action-conditioned"];
    let n = episodes();
    let start = Instant::now();
    for (name, groups) in GROUPINGS {
        for e in 0..n {
            let seed = (3 + e).to_string();
            let sim = unique_sim("grp");
            let bus = ["--bus", "zenoh", "--sim", &sim, "--zenoh-config"];
            let mut peers: Vec<Child> = groups
                .split(',')
                .map(|g| {
                    let mut a = vec!["plugin", g];
                    a.extend(bus);
                    a.push(&sim_cfg);
                    a.extend(world);
                    spawn(&a)
                })
                .collect();
            let mut a = vec!["agent"];
            a.extend(bus);
            a.extend([agent_cfg.as_str(), "--policy", "cpm-greedy"]);
            peers.push(spawn(&a));
            let mut a = vec!["run"];
            a.extend(bus);
            a.push(&sim_cfg);
            a.extend(world);
            a.extend(["--join", "--agent", "external", "--seed", &seed, "--json"]);
            let master = Command::new(PEER)
                .args(&a)
                .env("AUV_LOG", "warn,zenoh=error")
                .stdin(Stdio::null())
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap();
            let got = wait_output(master, Duration::from_secs(90));
            let mut logs = String::new();
            for mut p in peers {
                let _ = p.kill();
                if let Ok(o) = p.wait_with_output() {
                    logs.push_str(&String::from_utf8_lossy(&o.stderr));
                }
            }
            assert!(
                got.status.success(),
                "{name}, episode {e} (seed {seed}) failed: {}\nthe peers said: {logs}",
                String::from_utf8_lossy(&got.stderr)
            );
            assert_eq!(
                in_process(&seed),
                String::from_utf8_lossy(&got.stdout),
                "{name}, seed {seed}: the episode through the router differs"
            );
        }
        eprintln!("{name}: {n} episodes through the secured router, each the in-process one");
    }
    eprintln!(
        "{} episodes in {:.1} s",
        n * GROUPINGS.len() as u64,
        start.elapsed().as_secs_f64()
    );
}
