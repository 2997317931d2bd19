//! `auv train --bus`: PPO whose environments are plugin peer processes over iceoryx2 or Zenoh
//! trains exactly what the in-process run trains, byte for byte: the episodes, the weights and
//! the optimiser state.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

fn train(name: &str, bus: &[&str]) -> PathBuf {
    train_with(name, bus, &[])
}

fn train_with(name: &str, bus: &[&str], world: &[&str]) -> PathBuf {
    let out = std::env::temp_dir().join(format!("auv-train-bus-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let o = Command::new(env!("CARGO_BIN_EXE_auv-train"))
        .args(["train", "--algo", "cpm-lstm-ppo", "--scene", "corridor"])
        .args(["--steps", "8192", "--seed", "3", "--quiet", "--out"])
        .arg(&out)
        .args(bus)
        .args(world)
        .env("AUV_LOG", "warn,zenoh=error")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{bus:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

fn read(dir: &Path, file: &str) -> Vec<u8> {
    std::fs::read(dir.join(file)).unwrap_or_else(|e| panic!("{}: {e}", dir.join(file).display()))
}

#[test]
fn training_over_the_bus_trains_the_in_process_policy() {
    let reference = train("in-process", &[]);
    let episodes = read(&reference, "episodes.jsonl");
    assert!(
        episodes.iter().filter(|&&b| b == b'\n').count() > 10,
        "too few episodes to compare"
    );
    for (name, bus) in [
        ("iox", &["--bus", "iceoryx2"][..]),
        ("zenoh", &["--bus", "zenoh", "--peers", "per-plugin"][..]),
    ] {
        let run = train(name, bus);
        assert!(
            read(&run, "episodes.jsonl") == episodes,
            "{bus:?}: episodes differ"
        );
        for f in ["final/model.safetensors", "final/optimizer.safetensors"] {
            assert!(read(&run, f) == read(&reference, f), "{bus:?}: {f} differs");
        }
        let _ = std::fs::remove_dir_all(&run);
    }
    let _ = std::fs::remove_dir_all(&reference);
}

/// With the tracker as a seventh plugin (a noisy sonar, the alpha-beta filter), spawned peer
/// processes get the world as one value and train the same bytes.
#[test]
fn training_with_the_tracker_over_the_bus_trains_the_in_process_policy() {
    let world = [
        "--set",
        "world.cpm.tracker=\"filtered\"",
        "--set",
        "realistic_sonar=true",
    ];
    let reference = train_with("tracker-in-process", &[], &world);
    let run = train_with(
        "tracker-iox",
        &["--bus", "iceoryx2", "--peers", "per-plugin"],
        &world,
    );
    let config = String::from_utf8(read(&reference, "config.json")).unwrap();
    let written: serde_json::Value = serde_json::from_str(&config).unwrap();
    assert_eq!(
        written["config"]["world"]["cpm"]["tracker"], "filtered",
        "{config}"
    );
    assert_eq!(
        written["config"]["world"]["sonar"]["noise_std"], 0.1,
        "{config}"
    );
    assert!(read(&run, "episodes.jsonl") == read(&reference, "episodes.jsonl"));
    for f in ["final/model.safetensors", "final/optimizer.safetensors"] {
        assert!(read(&run, f) == read(&reference, f), "{f} differs");
    }
    let _ = std::fs::remove_dir_all(&run);
    let _ = std::fs::remove_dir_all(&reference);
}

#[test]
fn bus_flags_are_checked() {
    let run = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_auv-train"))
            .args(["train", "--scene", "corridor", "--steps", "100", "--quiet"])
            .args(args)
            .stdin(Stdio::null())
            .output()
            .unwrap()
    };
    let o = run(&[
        "--algo",
        "dqn",
        "--bus",
        "zenoh",
        "--out",
        "/nonexistent/never",
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--bus trains PPO only"), "{err}");
    let o = run(&["--peers", "sim-group", "--out", "/nonexistent/never"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--bus"), "{err}");
}
