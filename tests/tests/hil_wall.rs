//! Wall-clock mode (`run --clock wall --rate HZ`) and a vehicle fed from outside
//! (`run --vehicle external`), over real Zenoh sessions on loopback:
//! - an agent peer that answers one tick 5× the period late gets the hold fallback for it,
//!   counted, and the run completes; its late answer is dropped and counted, never applied;
//! - with the reference Python sonar driver, a wall-clock run is the in-process episode;
//! - the reference Python vehicle driver in place of the vehicle reproduces the in-process
//!   episode in lockstep.
//!
//! Behaviour, not timing: the margins are large (a 100–200 ms period against a driver answering in
//! milliseconds, an agent 500 ms late), and missed deadlines are allowed (`--max-missed`), as a
//! loaded machine may miss one; the timing goals live in `auv bench wall`. Needs eclipse-zenoh
//! and cbor2 for the Python drivers (`scripts/setup-python.sh`); those tests skip without them.

use auv_tests::hil::{finish, port, python, python_ready};
use auv_tests::unique_sim;
use serde_json::Value;
use std::process::{Child, Command, Output, Stdio};

const PEER: &str = env!("CARGO_BIN_EXE_auv-test-peer");

/// 50 steps to the target, a pillar beside the straight line (the sonar sees it), a step
/// limit of 100.
const SCENE: &str = r#"
name = "wall-short"
description = "50 steps to the target, one pillar beside the line, step limit 100"
[world]
min = [-9, -2, 0]
max = [9, 13, 14]
start = [0, 0, 6]
target = [0, 10, 6]
step_limit = 100
[[obstacle]]
center = [2.5, 5, 7]
half_extents = [1.0, 1.0, 7.0]
"#;

fn scene() -> String {
    let dir = std::env::temp_dir().join(unique_sim("hilwall"));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("wall-short.toml");
    std::fs::write(&p, SCENE).unwrap();
    p.to_str().unwrap().to_string()
}

fn master(args: &[&str]) -> Child {
    Command::new(PEER)
        .arg("run")
        .args(args)
        .env("AUV_LOG", "warn,zenoh=error")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn json(out: &Output) -> Value {
    assert!(
        out.status.success(),
        "exit {:?}: {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    auv_tests::hil::json(out)
}

/// The in-process episode's JSON.
fn in_process(args: &[&str]) -> Value {
    json(
        &Command::new(PEER)
            .arg("run")
            .args(args)
            .args(["--json"])
            .stdin(Stdio::null())
            .output()
            .unwrap(),
    )
}

#[test]
fn late_agent_gets_the_hold_fallback_counted_and_its_late_action_is_dropped() {
    let sim = unique_sim("hilwall");
    let scene = scene();
    let (_p, e) = port();
    // The agent listens; it answers the step to tick 10 after 500 ms, 5 periods at 10 Hz.
    let agent = Command::new(PEER)
        .args(["agent", "--bus", "zenoh", "--sim", &sim, "--scene", &scene])
        .args(["--policy", "greedy", "--listen", &e, "--no-gossip"])
        .args(["--delay-ms", "500", "--delay-ticks", "10"])
        .env("AUV_LOG", "warn,zenoh=error")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let m = master(&[
        "--scene",
        &scene,
        "--seed",
        "1",
        "--json",
        "--bus",
        "zenoh",
        "--sim",
        &sim,
        "--connect",
        &e,
        "--agent",
        "external",
        "--clock",
        "wall",
        "--rate",
        "10",
        "--max-missed",
        "20",
    ]);
    let v = json(&finish(agent, m));
    let clock = &v["clock"];
    assert_eq!(clock["mode"], "wall", "{v}");
    let late = clock["late_agent"].as_u64().unwrap();
    assert!(late >= 1, "the 500 ms answer got no fallback: {clock}");
    assert!(
        clock["late_dropped"].as_u64().unwrap() >= 1,
        "the late answer was not dropped and counted: {clock}"
    );
    // Greedy goes straight: 50 moves, plus one held tick per late answer (the vehicle kept
    // station, so no late action moved it).
    assert_eq!(v["outcome"], "success", "{v}");
    assert_eq!(v["steps"].as_u64(), Some(50 + late), "{v}");
    let path = v["path"].as_array().unwrap();
    assert_eq!(path.len() as u64, 50 + late + 1, "{v}");
    let held = path.windows(2).filter(|w| w[0] == w[1]).count() as u64;
    assert_eq!(held, late, "one repeated point per held tick: {v}");
    assert_eq!(clock["ticks"].as_u64(), Some(50 + late + 1), "{clock}");
}

#[test]
fn wall_clock_with_the_python_sonar_driver_is_the_in_process_episode() {
    if !python_ready() {
        return;
    }
    let sim = unique_sim("hilwall");
    let scene = scene();
    let (_p, e) = port();
    let base = ["--scene", scene.as_str(), "--seed", "2"];
    let want = in_process(&base);
    let d = python("auv_driver.exact_sonar", &sim, &["--connect", &e]);
    let mut args: Vec<&str> = base.to_vec();
    args.extend([
        "--json",
        "--bus",
        "zenoh",
        "--sim",
        &sim,
        "--listen",
        &e,
        "--sonar",
        "external",
        "--source-timeout",
        "120",
        "--clock",
        "wall",
        // 5 Hz: the driver's frame may take up to 150 ms (3/4 of the period) on a busy machine.
        "--rate",
        "5",
        "--max-missed",
        "20",
    ]);
    let mut got = json(&finish(d, master(&args)));
    let o = got.as_object_mut().unwrap();
    let relay = o.remove("relay").expect("relay report");
    let clock = o.remove("clock").expect("clock report");
    assert_eq!(
        got, want,
        "the wall-clock episode differs from the in-process one"
    );
    let steps = got["steps"].as_u64().unwrap();
    assert_eq!(relay["fresh"].as_u64(), Some(steps + 1), "{relay}");
    assert_eq!(relay["stale"].as_u64(), Some(0), "{relay}");
    assert_eq!(relay["missing"].as_u64(), Some(0), "{relay}");
    assert_eq!(clock["ticks"].as_u64(), Some(steps + 1), "{clock}");
    assert_eq!(clock["late_agent"].as_u64(), Some(0), "{clock}");
}

/// Lockstep, the vehicle replaced by `auv_driver.vehicle`: byte for byte the in-process run.
#[test]
fn python_vehicle_driver_reproduces_the_in_process_episode() {
    if !python_ready() {
        return;
    }
    let sim = unique_sim("hilveh");
    let (_p, e) = port();
    let base = ["--scene", "multi-dynamic", "--seed", "4"];
    let want = in_process(&base);
    let d = python(
        "auv_driver.vehicle",
        &sim,
        &["--connect", &e, "--start", "0,0,6"],
    );
    let mut args: Vec<&str> = base.to_vec();
    args.extend([
        "--json",
        "--bus",
        "zenoh",
        "--sim",
        &sim,
        "--listen",
        &e,
        "--vehicle",
        "external",
        "--source-timeout",
        "120",
    ]);
    let mut got = json(&finish(d, master(&args)));
    let relay = got
        .as_object_mut()
        .unwrap()
        .remove("relay")
        .expect("relay report");
    assert_eq!(got, want, "the external vehicle's episode differs");
    let steps = got["steps"].as_u64().unwrap();
    assert_eq!(relay["fresh"].as_u64(), Some(steps + 1), "{relay}");
    assert_eq!(relay["stale"].as_u64(), Some(0), "{relay}");
    assert!(got.get("clock").is_none(), "lockstep reports no clock");
}

/// No driver for `--external vehicle`: the error names the vehicle's driver token.
#[test]
fn missing_vehicle_driver_is_an_error_naming_it() {
    let sim = unique_sim("hilveh");
    let (_p, e) = port();
    let out = master(&[
        "--scene",
        "multi-dynamic",
        "--json",
        "--bus",
        "zenoh",
        "--sim",
        &sim,
        "--listen",
        &e,
        "--external",
        "vehicle",
        "--source-timeout",
        "1",
    ])
    .wait_with_output()
    .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains(&format!("auv/{sim}/@alive/vehicle-driver")),
        "{err}"
    );
}
