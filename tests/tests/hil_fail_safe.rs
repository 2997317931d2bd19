//! HIL fails loud and safe: `run --sonar external` with the reference Python driver
//! (`drivers/python`, `auv_driver.exact_sonar`, run from the repository via PYTHONPATH).
//! - no driver, or a driver the peers cannot reach: a clear error naming it and the
//!   endpoints, non-zero exit;
//! - a driver started late is waited for, in either connection direction, and the episode is
//!   the in-process one, byte for byte;
//! - a driver that stops mid-episode ends it with `sensor_fault` and a non-zero exit under
//!   `--on-missing abort` (the default), and is held and counted under `hold`.
//!
//! Assertions are on outcomes and counts; waits are generous. Needs eclipse-zenoh and cbor2
//! (`scripts/setup-python.sh`); skips with a message when they are missing.

use auv_tests::hil::{finish, json, port, python, python_ready};
use auv_tests::unique_sim;
use serde_json::Value;
use std::process::{Child, Command, Output, Stdio};
use std::time::Duration;

const PEER: &str = env!("CARGO_BIN_EXE_auv-test-peer");
const SCENE: &str = "multi-dynamic";
const SEED: &str = "4";

/// The reference exact sonar driver with `args`.
fn driver(sim: &str, args: &[&str]) -> Child {
    python("auv_driver.exact_sonar", sim, args)
}

/// `run` over Zenoh with the external sonar (the master's process), not yet waited for.
fn master(sim: &str, args: &[&str]) -> Child {
    master_on(SCENE, SEED, sim, args)
}

fn master_on(scene: &str, seed: &str, sim: &str, args: &[&str]) -> Child {
    Command::new(PEER)
        .args(["run", "--scene", scene, "--seed", seed, "--json"])
        .args(["--bus", "zenoh", "--sim", sim, "--sonar", "external"])
        .args(args)
        .env("AUV_LOG", "warn,zenoh=error")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// The in-process episode's JSON.
fn in_process() -> Value {
    let out = Command::new(PEER)
        .args(["run", "--scene", SCENE, "--seed", SEED, "--json"])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// The run's JSON equals the in-process one (but for the relay report), and every tick had
/// its frame.
fn assert_in_process_episode(out: &Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut got = json(out);
    let relay = got
        .as_object_mut()
        .unwrap()
        .remove("relay")
        .expect("relay report");
    assert_eq!(
        got,
        in_process(),
        "the HIL episode differs from the in-process one"
    );
    let steps = got["steps"].as_u64().unwrap();
    assert_eq!(relay["fresh"].as_u64(), Some(steps + 1), "{relay}");
    assert_eq!(relay["stale"].as_u64(), Some(0), "{relay}");
    assert_eq!(relay["missing"].as_u64(), Some(0), "{relay}");
    assert_eq!(relay["policy"], "abort");
}

#[test]
fn no_driver_is_an_error_naming_it_and_the_endpoint() {
    let sim = unique_sim("hilfs");
    let (_p, e) = port();
    let out = master(&sim, &["--listen", &e, "--source-timeout", "2"])
        .wait_with_output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "no driver, yet success: {err}");
    assert!(out.stdout.is_empty(), "no result without a driver");
    assert!(err.contains("sonar-driver"), "{err}");
    assert!(
        err.contains(&format!("auv/{sim}/@alive/sonar-driver")),
        "{err}"
    );
    assert!(err.contains(&e), "the error names the endpoint: {err}");
}

#[test]
fn driver_the_peers_cannot_reach_is_an_error_naming_them() {
    if !python_ready() {
        return;
    }
    // Gossip off and connected to the master alone: the master sees the driver, the vehicle
    // and obstacles peers (whose outputs it reads) do not.
    let sim = unique_sim("hilfs");
    let (_p, e) = port();
    let m = master(&sim, &["--listen", &e, "--source-timeout", "8"]);
    let d = driver(&sim, &["--connect", &e, "--no-gossip"]);
    let out = finish(d, m);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("sonar-driver"), "{err}");
    assert!(
        err.contains("vehicle") && err.contains("obstacles"),
        "{err}"
    );
    assert!(err.contains(&e), "{err}");
}

#[test]
fn late_driver_connecting_to_the_master_is_waited_for() {
    if !python_ready() {
        return;
    }
    let sim = unique_sim("hilfs");
    let (_p, e) = port();
    let m = master(&sim, &["--listen", &e, "--source-timeout", "120"]);
    // Late on purpose: the master must wait, whatever the delay.
    std::thread::sleep(Duration::from_secs(3));
    let d = driver(&sim, &["--connect", &e]);
    assert_in_process_episode(&finish(d, m));
}

#[test]
fn master_connecting_to_the_driver_reproduces_the_in_process_episode() {
    if !python_ready() {
        return;
    }
    let sim = unique_sim("hilfs");
    // The driver's listener binds the reserved port (both set SO_REUSEADDR).
    let (_p, e) = port();
    let d = driver(&sim, &["--listen", &e]);
    let m = master(&sim, &["--connect", &e, "--source-timeout", "120"]);
    assert_in_process_episode(&finish(d, m));
}

#[test]
fn master_and_driver_both_connecting_to_a_router() {
    if !python_ready() {
        return;
    }
    let sim = unique_sim("hilfs");
    let (_p, e) = port();
    // A Zenoh router in Python (the eclipse-zenoh package embeds one).
    let router = Command::new("python3")
        .args(["-c", ROUTER, &e])
        .stdin(Stdio::null())
        .spawn()
        .expect("python3 runs");
    let d = driver(&sim, &["--connect", &e]);
    let m = master(&sim, &["--connect", &e, "--source-timeout", "120"]);
    let out = finish(d, m);
    let mut router = router;
    let _ = router.kill();
    let _ = router.wait();
    assert_in_process_episode(&out);
}

const ROUTER: &str = r#"
import json, sys, threading, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
s = zenoh.open(c)
threading.Event().wait(300)
"#;

#[test]
fn driver_that_stops_aborts_the_episode_with_sensor_fault() {
    if !python_ready() {
        return;
    }
    let sim = unique_sim("hilfs");
    let (_p, e) = port();
    let m = master(&sim, &["--listen", &e, "--source-timeout", "120"]);
    let d = driver(&sim, &["--connect", &e, "--stop-after", "20"]);
    let out = finish(d, m);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "a sensor fault must exit non-zero: {err}"
    );
    assert!(err.contains("sensor_fault"), "{err}");
    let v = json(&out);
    assert_eq!(v["outcome"], "sensor_fault", "{v}");
    // Frames for the reset and 19 steps; tick 20 has none.
    assert_eq!(v["steps"].as_u64(), Some(20), "{v}");
    let relay = &v["relay"];
    assert_eq!(relay["fresh"].as_u64(), Some(20), "{relay}");
    assert_eq!(relay["stale"].as_u64(), Some(1), "{relay}");
    assert_eq!(relay["missing"].as_u64(), Some(0), "{relay}");
    assert_eq!(relay["policy"], "abort");
}

#[test]
fn driver_that_pauses_is_held_and_counted_under_hold() {
    if !python_ready() {
        return;
    }
    let sim = unique_sim("hilfs");
    let (_p, e) = port();
    let m = master(
        &sim,
        &[
            "--listen",
            &e,
            "--source-timeout",
            "120",
            "--on-missing",
            "hold",
            "--staleness-ms",
            "500",
        ],
    );
    // Ticks 0..=19 answered, 20..=24 not, then every tick again.
    let d = driver(
        &sim,
        &["--connect", &e, "--stop-after", "20", "--skip", "5"],
    );
    let out = finish(d, m);
    assert!(
        out.status.success(),
        "held ticks are a declared fallback: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v = json(&out);
    assert_ne!(v["outcome"], "sensor_fault", "{v}");
    let steps = v["steps"].as_u64().unwrap();
    let relay = &v["relay"];
    assert_eq!(relay["policy"], "hold");
    // Tick 20 moved the vehicle but was not evaluated; it held at 21..=25, 25 had its frame.
    assert_eq!(relay["stale"].as_u64(), Some(5), "{relay}");
    assert_eq!(relay["missing"].as_u64(), Some(0), "{relay}");
    assert_eq!(relay["held"].as_u64(), Some(5), "{relay}");
    assert_eq!(relay["fresh"].as_u64(), Some(steps + 1 - 5), "{relay}");
    // The path has one point per agent step: held ticks are not the agent's.
    let path = v["path"].as_array().unwrap().len() as u64;
    assert_eq!(path, steps + 1 - 5, "{v}");
}

/// A short box without obstacles: 50 lattice steps to the target, a step limit of 60.
const SHORT: &str = r#"
name = "hil-short"
description = "50 steps to the target, step limit 60, no obstacles"
[world]
min = [-9, -2, 0]
max = [9, 13, 14]
start = [0, 0, 6]
target = [0, 10, 6]
step_limit = 60
"#;

#[test]
fn driver_that_stops_is_held_until_the_step_limit_under_hold() {
    if !python_ready() {
        return;
    }
    let dir = std::env::temp_dir().join(unique_sim("hilfs"));
    std::fs::create_dir_all(&dir).unwrap();
    let scene = dir.join("hil-short.toml");
    std::fs::write(&scene, SHORT).unwrap();
    let sim = unique_sim("hilfs");
    let (_p, e) = port();
    let args = [
        "--listen",
        &e,
        "--source-timeout",
        "120",
        "--on-missing",
        "hold",
        "--staleness-ms",
        "200",
    ];
    let m = master_on(scene.to_str().unwrap(), "1", &sim, &args);
    let d = driver(&sim, &["--connect", &e, "--stop-after", "20"]);
    let out = finish(d, m);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v = json(&out);
    // Straight on, the target is 50 steps away; held from tick 21 on, the AUV never gets there.
    assert_eq!(v["outcome"], "time_limit", "{v}");
    assert_eq!(v["steps"].as_u64(), Some(60), "{v}");
    let relay = &v["relay"];
    assert_eq!(relay["fresh"].as_u64(), Some(20), "{relay}");
    assert_eq!(relay["stale"].as_u64(), Some(41), "ticks 20..=60: {relay}");
    assert_eq!(relay["held"].as_u64(), Some(40), "ticks 21..=60: {relay}");
    let path = v["path"].as_array().unwrap();
    assert_eq!(path.len(), 21, "the reset and 20 steps: {v}");
    assert_eq!(
        path[20], path[19],
        "the unevaluated tick keeps the last row: {v}"
    );
}
