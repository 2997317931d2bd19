//! `run --bus B --peers L`, which spawns the plugin peers as processes in layout `L`, prints
//! exactly the JSON of the in-process `run`, also for policies that change the world (the
//! shield, the rich observation); a bad layout or policy name is a clear error.

use auv_tests::unique_sim;
use std::process::{Command, Output, Stdio};

const PEER: &str = env!("CARGO_BIN_EXE_auv-test-peer");

fn run(args: &[&str]) -> Output {
    Command::new(PEER)
        .args(args)
        .stdin(Stdio::null())
        .env("AUV_LOG", "warn,zenoh=error")
        .output()
        .unwrap()
}

fn same_json(bus: &str, peers: &str, scene: &str, seed: &str) {
    same_json_with(bus, peers, scene, seed, &[]);
}

fn same_json_with(bus: &str, peers: &str, scene: &str, seed: &str, extra: &[&str]) {
    let mut common = vec![
        "run", "--scene", scene, "--seed", seed, "--json", "--tracks",
    ];
    common.extend(extra);
    let want = run(&common);
    assert!(
        want.status.success(),
        "{common:?}: {}",
        String::from_utf8_lossy(&want.stderr)
    );
    let sim = unique_sim("runcli");
    let mut args = common.to_vec();
    args.extend(["--bus", bus, "--sim", &sim, "--peers", peers]);
    let got = run(&args);
    assert!(
        got.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&got.stderr)
    );
    assert!(!want.stdout.is_empty());
    assert_eq!(
        String::from_utf8_lossy(&want.stdout),
        String::from_utf8_lossy(&got.stdout),
        "{bus} {peers} {scene} seed {seed}"
    );
}

#[test]
fn zenoh_sim_group_prints_the_in_process_json() {
    same_json("zenoh", "sim-group", "multi-dynamic", "4");
}

#[test]
fn iceoryx2_sim_group_prints_the_in_process_json() {
    same_json("iceoryx2", "sim-group", "random", "5");
}

#[test]
fn zenoh_custom_layout_prints_the_in_process_json() {
    same_json(
        "zenoh",
        "vehicle+obstacles,sonar+cpm,reward+observation",
        "random",
        "6",
    );
}

/// The spawned peers get the world the policy reads: with the flags alone they would run
/// without the shield or with the paper observation.
#[test]
fn zenoh_peers_get_the_world_of_the_policy() {
    for policy in ["shield-greedy", "cpm-lookahead"] {
        same_json_with(
            "zenoh",
            "sim-group",
            "multi-dynamic",
            "3",
            &["--policy", policy],
        );
    }
}

#[test]
fn an_unknown_policy_is_a_clear_error_listing_the_known_ones() {
    let out = run(&["run", "--policy", "bogus", "--json"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    for name in auv_bridge::eval::POLICY_NAMES {
        assert!(err.contains(name), "{err}");
    }
    assert!(err.contains("bogus") && !err.contains("panicked"), "{err}");
}

#[test]
fn bad_layouts_are_clear_errors() {
    for (peers, says) in [
        (
            "vehicle+obstacles+sonar,cpm,reward",
            "hosts no `observation`",
        ),
        (
            "vehicle,vehicle+obstacles,sonar,cpm,reward,observation",
            "hosts `vehicle` twice",
        ),
        (
            "vehicle+sonr,obstacles,cpm,reward,observation",
            "no plugin `sonr` in this world",
        ),
        (
            "vehicle+vehicle,obstacles,sonar,cpm,reward,observation",
            "names a plugin twice",
        ),
    ] {
        let out = run(&["run", "--bus", "zenoh", "--peers", peers, "--json"]);
        assert!(!out.status.success(), "{peers}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(says), "{peers}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}
