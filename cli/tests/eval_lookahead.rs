//! `auv eval --policy cpm-lookahead`: the receding-horizon planner on the CPM's predictions
//! clears `corridor` and takes shorter paths than `cpm-greedy` on the same episodes; and
//! `--policy shield-greedy` evaluates behind the shield.

use std::process::{Command, Stdio};

const AUV: &str = env!("CARGO_BIN_EXE_auv");

/// `auv eval --policy P --scene S --episodes 40 --seed 77 --json EXTRA...`.
fn eval(policy: &str, scene: &str, extra: &[&str]) -> serde_json::Value {
    let out = Command::new(AUV)
        .args(["eval", "--policy", policy, "--scene", scene])
        .args(["--episodes", "40", "--seed", "77", "--json"])
        .args(extra)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{policy}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn lookahead_clears_the_corridor_on_shorter_paths_than_cpm_greedy() {
    let look = eval("cpm-lookahead", "corridor", &[]);
    let greedy = eval("cpm-greedy", "corridor", &[]);
    assert_eq!(look["success"], 40, "{look}");
    let eff = |v: &serde_json::Value| v["path_efficiency"].as_f64().unwrap();
    assert!(eff(&look) < eff(&greedy), "{look} vs {greedy}");
    assert!(eff(&look) < 1.2, "{look}");
}

/// `--policy shield-greedy` turns the shield on: greedy moves among the allowed ones clear
/// multi-dynamic, where plain greedy mostly collides (4.6 % of 1000 episodes, docs/RESULTS.md, "Scripted yardsticks").
#[test]
fn shield_greedy_is_greedy_behind_the_shield() {
    let shielded = eval("shield-greedy", "multi-dynamic", &["--shield-g", "-0.7"]);
    let greedy = eval("greedy", "multi-dynamic", &["--shield-g", "-0.7"]);
    assert!(shielded["success"].as_u64().unwrap() >= 36, "{shielded}");
    assert_eq!(shielded["collision"], 0, "{shielded}");
    assert!(greedy["collision"].as_u64().unwrap() >= 20, "{greedy}");
}
