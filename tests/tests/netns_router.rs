//! Four "hosts" on one machine: network namespaces this test creates and removes, joined by
//! veth pairs to the router's namespace. The router runs `bridge/zenoh-router.json5` (mutual
//! TLS, access control); the plugins (one client each), the agent and the master each run in
//! a namespace of their own as its clients (`bridge/zenoh-client.json5`), with certificates
//! generated here.
//! One lockstep episode through the router prints exactly the JSON of the in-process episode.
//!
//! Needs root (`ip netns`); skips with a message where namespaces cannot be created.

use auv_tests::netns::{client_config, Hosts};
use auv_tests::pki::{temp_dir, Pki};
use auv_tests::{unique_sim, wait_output};
use std::process::{Command, Stdio};
use std::time::Duration;

const PEER: &str = env!("CARGO_BIN_EXE_auv-test-peer");
const SCENE: &str = "multi-dynamic";
const POLICY: &str = "cpm-greedy";
const SEED: &str = "3";

#[test]
fn an_episode_across_four_namespaces_through_the_secured_router_is_the_in_process_one() {
    let Some(mut hosts) = Hosts::create(3) else {
        return;
    };
    let tmp = temp_dir("netns");
    let pki = Pki::new(&tmp.0, "auv");
    hosts.start_router(PEER, &pki, &tmp.0);

    let sim = unique_sim("netns");
    let [(plugins_ns, plugins_r, _), (agent_ns, agent_r, _), (master_ns, master_r, _)] =
        <[_; 3]>::try_from(hosts.clients.clone()).unwrap();
    let plugins_cfg = client_config(&pki, "sim", &plugins_r, &tmp.0, "plugins");
    let agent_cfg = client_config(&pki, "agent", &agent_r, &tmp.0, "agent");
    let master_cfg = client_config(&pki, "sim", &master_r, &tmp.0, "master");
    let bus = |cfg: &str| -> Vec<String> {
        ["--bus", "zenoh", "--sim", &sim, "--zenoh-config", cfg]
            .map(String::from)
            .to_vec()
    };
    let with = |v: Vec<String>, more: &[&str]| -> Vec<String> {
        v.into_iter()
            .chain(more.iter().map(|s| s.to_string()))
            .collect()
    };
    let plugins = with(
        bus(&plugins_cfg),
        &["--scene", SCENE, "--action-conditioned"],
    );
    // One client per plugin, as `auv run` spawns them. AUV_TEST_GROUPS=a+b,c,... groups them
    // otherwise (tests/tests/router_groupings.rs runs every grouping on loopback).
    for group in std::env::var("AUV_TEST_GROUPS")
        .unwrap_or_else(|_| "vehicle,obstacles,sonar,cpm,reward,observation".into())
        .split(',')
    {
        let mut args = vec!["plugin", group];
        args.extend(plugins.iter().map(String::as_str));
        hosts.spawn(PEER, &plugins_ns, &args, Stdio::null());
    }
    let agent = with(
        bus(&agent_cfg),
        &["--scene", SCENE, "--action-conditioned", "--policy", POLICY],
    );
    let mut args = vec!["agent"];
    args.extend(agent.iter().map(String::as_str));
    hosts.spawn(PEER, &agent_ns, &args, Stdio::null());
    let master = with(
        bus(&master_cfg),
        &[
            "--join",
            "--agent",
            "external",
            "--scene",
            SCENE,
            "--action-conditioned",
            "--seed",
            SEED,
            "--json",
            "--tracks",
        ],
    );
    let mut args = vec!["run"];
    args.extend(master.iter().map(String::as_str));
    let m = hosts.spawn(PEER, &master_ns, &args, Stdio::piped());
    let master = hosts.children.remove(m);
    let got = wait_output(master, Duration::from_secs(120));
    if !got.status.success() {
        panic!(
            "the master across namespaces failed: {}\nthe other processes said: {}",
            String::from_utf8_lossy(&got.stderr),
            hosts.logs()
        );
    }

    let want = Command::new(PEER)
        .args([
            "run", "--scene", SCENE, "--policy", POLICY, "--seed", SEED, "--json", "--tracks",
        ])
        .output()
        .unwrap();
    assert!(
        want.status.success(),
        "{}",
        String::from_utf8_lossy(&want.stderr)
    );
    assert!(!want.stdout.is_empty());
    assert_eq!(
        String::from_utf8_lossy(&want.stdout),
        String::from_utf8_lossy(&got.stdout),
        "the episode through the router differs from the in-process one"
    );
    let v: serde_json::Value = serde_json::from_slice(&got.stdout).unwrap();
    eprintln!(
        "{SCENE} {POLICY} seed {SEED} across 4 namespaces via the secured router: {} after {} \
         steps, same JSON",
        v["outcome"], v["steps"]
    );
}
