//! The shipped cpm-lstm-ppo+ checkpoint as an agent peer process (`auv agent --checkpoint`)
//! gives exactly the JSON of the in-process `auv run --checkpoint`.

use std::process::{Command, Output, Stdio};
use std::time::Duration;

const AUV: &str = env!("CARGO_BIN_EXE_auv");
const MODEL: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../models/cpm-lstm-ppo-plus_multi-dynamic"
);

fn run(args: &[&str]) -> Output {
    let out = Command::new(AUV)
        .args(args)
        .stdin(Stdio::null())
        .env("AUV_LOG", "warn,zenoh=error")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn sim(tag: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    format!("{tag}-{}-{nanos}", std::process::id())
}

/// The world flags of the shipped model's configuration (rich observation, shield, its
/// threshold and R2 constants).
fn checkpoint_world_flags() -> Vec<String> {
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(format!("{MODEL}/meta.json")).unwrap())
            .unwrap();
    let c = &meta["config"];
    assert_eq!(c["obs_mode"], "rich");
    assert_eq!(c["shield"], true);
    let mut flags = vec!["--obs".to_string(), "rich".into(), "--shield".into()];
    if let Some(g) = c["shield_g"].as_f64() {
        flags.push(format!("--shield-g={g}"));
    }
    if let Some(r) = c["r2_ratings"].as_array() {
        let r: Vec<String> = r.iter().map(|v| v.as_f64().unwrap().to_string()).collect();
        flags.push(format!("--r2-ratings={}", r.join(",")));
    }
    flags
}

fn checkpoint_over(bus: &str, seed: &str) {
    let want = run(&[
        "run",
        "--checkpoint",
        MODEL,
        "--seed",
        seed,
        "--json",
        "--tracks",
    ]);
    let sim = sim("ckagent");
    let mut agent = Command::new(AUV);
    agent
        .args(["agent", "--checkpoint", MODEL, "--bus", bus, "--sim", &sim])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .env("AUV_LOG", "warn,zenoh=error");
    // The master's world comes from its flags: give it the checkpoint's.
    let world = checkpoint_world_flags();
    let mut master = vec![
        "run", "--bus", bus, "--sim", &sim, "--agent", "external", "--seed", seed, "--json",
        "--tracks",
    ];
    master.extend(world.iter().map(String::as_str));
    let endpoint;
    // Held (not freed) while the agent runs, so no parallel test can take the port.
    let _reserved;
    if bus == "zenoh" {
        let r = auv_bridge::bus::zenoh_bus::reserve_port().unwrap();
        endpoint = r.endpoint();
        _reserved = r;
        agent.args(["--listen", &endpoint, "--no-gossip"]);
        master.extend(["--connect", &endpoint]);
    }
    let mut agent = agent.spawn().unwrap();
    let got = run(&master);
    assert_eq!(
        String::from_utf8_lossy(&want.stdout),
        String::from_utf8_lossy(&got.stdout),
        "{bus} seed {seed}"
    );
    // The agent leaves by itself once the master is gone.
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(agent.wait());
    });
    let status = rx.recv_timeout(Duration::from_secs(10)).unwrap().unwrap();
    assert!(status.success());
    let v: serde_json::Value = serde_json::from_slice(&got.stdout).unwrap();
    eprintln!(
        "checkpoint over {bus}, seed {seed}: {} after {} steps, same JSON",
        v["outcome"], v["steps"]
    );
}

#[test]
fn checkpoint_agent_peer_zenoh() {
    checkpoint_over("zenoh", "3");
}

#[test]
fn checkpoint_agent_peer_iceoryx2() {
    checkpoint_over("iceoryx2", "8");
}

/// A checkpoint whose world no flags can say (a randomised sonar, the contact guard, the `best`
/// fallback) runs over spawned Zenoh peers exactly as in process, and the conditions given on
/// the command line (a sonar parameter, the fallback) reach the peers too.
#[test]
fn a_randomised_sonar_checkpoint_runs_over_spawned_peers_as_in_process() {
    let model = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../models/cpm-lstm-ppo-plus_dense-guard_seed0"
    );
    for extra in [
        &[][..],
        &["--sonar-noise", "0.05", "--shield-fallback", "inside"][..],
    ] {
        let mut common = vec!["run", "--checkpoint", model, "--seed", "5", "--json"];
        common.extend(extra);
        let want = run(&common);
        let sim = sim("ckrandom");
        let mut over_bus = common.clone();
        over_bus.extend(["--bus", "zenoh", "--sim", &sim, "--peers", "per-plugin"]);
        let got = run(&over_bus);
        assert!(!want.stdout.is_empty());
        assert_eq!(
            String::from_utf8_lossy(&want.stdout),
            String::from_utf8_lossy(&got.stdout),
            "{extra:?}"
        );
    }
}
