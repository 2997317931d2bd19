//! HIL: the sonar emulator is removed (`--sonar external`) and an external driver written in
//! Python (examples/hil_sonar.py, eclipse-zenoh + cbor2) supplies every frame. The scene has no
//! obstacles at all, so the agent knows the scripted obstacles only from that feed; it must
//! reach the target without touching them, while the straight line would hit them.
//!
//! Needs `pip install eclipse-zenoh cbor2`; skips with a message when they are missing.

use auv_bridge::bus::BusKind;
use auv_bridge::cosim::{Cosim, CosimOptions};
use auv_bridge::eval::ScriptedPolicy;
use auv_bridge::master::record_episode_on;
use auv_bridge::peer::layouts;
use auv_bridge::SimConfig;
use auv_plugins::policy::ScriptedKind;
use auv_plugins::scene::Scene;
use auv_schemas::Outcome;
use auv_tests::unique_sim;
use std::process::{Command, Stdio};
use std::time::Duration;

const EMPTY: &str = r#"
name = "hil-empty"
description = "the default box without obstacles: everything comes from the external sonar"
[world]
min = [-9, -2, 0]
max = [9, 53, 14]
start = [0, 0, 6]
target = [0, 50, 6]
auv_radius = 0.5
lambda = 0.1
"#;

/// The scenario of examples/hil_sonar.py, for checking the path.
fn scenario(tick: u32) -> Vec<([f64; 3], [f64; 3])> {
    let x = |speed: f64, phase: f64| 5.0 - (((speed * tick as f64 + phase) % 20.0) - 10.0).abs();
    [
        (0.10, 0.0, 12.0),
        (0.06, 7.0, 22.0),
        (0.08, 3.0, 31.0),
        (0.12, 12.0, 40.0),
    ]
    .iter()
    .map(|&(v, ph, y)| ([x(v, ph), y, 6.0], [1.0, 1.0, 1.0]))
    .collect()
}

/// Closest surface-to-surface approach of a path to the scripted obstacles.
fn closest(path: &[[f64; 3]], r: f64) -> (f64, usize) {
    let mut best = (f64::INFINITY, 0);
    for (t, p) in path.iter().enumerate() {
        for (c, h) in scenario(t as u32) {
            let d = surface(*p, c, h) - r;
            if d < best.0 {
                best = (d, t);
            }
        }
    }
    best
}

fn surface(p: [f64; 3], c: [f64; 3], h: [f64; 3]) -> f64 {
    (0..3)
        .map(|i| ((p[i] - c[i]).abs() - h[i]).max(0.0).powi(2))
        .sum::<f64>()
        .sqrt()
}

fn python_ready() -> bool {
    Command::new("python3")
        .args(["-c", "import zenoh, cbor2"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

#[test]
fn agent_avoids_obstacles_known_only_from_the_external_feed() {
    hil(layouts::PER_PLUGIN);
}

/// The sim group without its sonar: vehicle and obstacles in one peer, frames from outside.
#[test]
fn external_feed_with_vehicle_and_obstacles_in_one_peer() {
    hil(layouts::SIM_GROUP);
}

fn hil(layout: &str) {
    if !python_ready() {
        eprintln!("SKIPPED: python3 with eclipse-zenoh and cbor2 is needed: pip install eclipse-zenoh cbor2");
        return;
    }
    let mut cfg = SimConfig::new(Scene::parse(EMPTY, "<hil test>").unwrap());
    cfg.cpm.action_conditioned = true;
    let sim = unique_sim("hil");
    let mut o = CosimOptions::new(BusKind::Zenoh, &sim, 1);
    // Generous: under the default `abort` policy a tick without its frame ends the episode.
    o.external_sonar = Some(Duration::from_secs(5));
    o.layout = layout.parse().unwrap();
    let mut cosim = Cosim::start(&cfg, o).unwrap();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../examples/hil_sonar.py");
    let mut cmd = Command::new("python3");
    cmd.arg(script)
        .args(["--sim", &sim, "--max-seconds", "120"]);
    for e in &cosim.mesh {
        cmd.arg("--connect").arg(e);
    }
    let mut driver = cmd.stdin(Stdio::null()).spawn().expect("python3 runs");
    cosim
        .env
        .bus()
        .wait_for(&["sonar-driver"], false, Duration::from_secs(30))
        .unwrap();

    // Without the CPM the straight run hits the scripted obstacles: avoidance is needed.
    let mut greedy = ScriptedPolicy::new(ScriptedKind::Greedy, &cfg, 1).unwrap();
    let blind = record_episode_on(&mut cosim.env, 3, &mut greedy, false).unwrap();
    let r = cfg.scene.auv_radius;
    let (d_blind, t_blind) = closest(&blind.path, r);
    eprintln!("HIL: greedy (ignores the CPM): closest approach {d_blind:.2} m at tick {t_blind}");
    assert!(
        d_blind <= 0.0,
        "the scenario must put obstacles in the straight path"
    );

    let mut policy = ScriptedPolicy::new(ScriptedKind::CpmGreedy, &cfg, 1).unwrap();
    let rec = record_episode_on(&mut cosim.env, 3, &mut policy, false).unwrap();
    let relay = cosim.stop_relay().unwrap().unwrap();
    let _ = driver.kill();
    let _ = driver.wait();
    eprintln!(
        "HIL: cpm-greedy: {} after {} steps; relay {:?}",
        rec.outcome.as_str(),
        rec.steps,
        relay
    );
    assert_eq!(rec.outcome, Outcome::Success);
    assert!(
        relay.fresh as u32 >= rec.steps + blind.steps,
        "frames came from the driver: {relay:?}"
    );
    let (d, t) = closest(&rec.path, r);
    eprintln!("HIL: cpm-greedy: closest approach {d:.2} m at tick {t} (surface to surface)");
    assert!(d > 0.0, "tick {t}: the AUV touched a scripted obstacle");
}
