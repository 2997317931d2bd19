//! `auv run --policy P` takes every scripted policy `auv eval` takes, giving the world what the
//! policy reads (the shield for `shield-greedy`, the rich observation for `cpm-lookahead`); an
//! unknown name is an error that lists them.

use auv_bridge::eval::POLICY_NAMES;
use std::process::{Command, Output, Stdio};

const AUV: &str = env!("CARGO_BIN_EXE_auv");

fn run(args: &[&str]) -> Output {
    Command::new(AUV)
        .arg("run")
        .args(args)
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

#[test]
fn every_scripted_policy_runs_an_episode_in_process() {
    for policy in POLICY_NAMES {
        let out = run(&[
            "--policy",
            policy,
            "--scene",
            "multi-dynamic",
            "--seed",
            "3",
        ]);
        assert!(
            out.status.success(),
            "{policy}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            text.starts_with(&format!("{policy} on multi-dynamic (seed 3): ")),
            "{text}"
        );
    }
}

/// The planners that read more than the paper's world reach the target where they can.
#[test]
fn lookahead_clears_the_corridor_and_shield_greedy_multi_dynamic() {
    for (policy, scene, extra) in [
        ("cpm-lookahead", "corridor", &[][..]),
        (
            "shield-greedy",
            "multi-dynamic",
            &["--shield-g", "-0.7"][..],
        ),
    ] {
        let mut args = vec![
            "--policy", policy, "--scene", scene, "--seed", "1", "--json",
        ];
        args.extend(extra);
        let out = run(&args);
        assert!(
            out.status.success(),
            "{policy}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["outcome"], "success", "{policy} on {scene}: {v}");
    }
}

#[test]
fn an_unknown_policy_is_an_error_listing_the_six() {
    let out = run(&["--policy", "bogus"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    for name in POLICY_NAMES {
        assert!(err.contains(name), "{err}");
    }
    assert!(err.contains("bogus") && !err.contains("panicked"), "{err}");
}

/// `cpm-lookahead` gives up before `basic`'s first pillar with its default node budget and
/// stalls there; with `cpm-lookahead:200000` it gets through the whole scene.
#[test]
fn the_lookahead_with_a_larger_budget_gets_through_basic() {
    let out = run(&[
        "--policy",
        "cpm-lookahead:200000",
        "--scene",
        "basic",
        "--fixed-phase",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["outcome"], "success", "{v}");
    let out = run(&["--policy", "cpm-lookahead:0"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("cpm-lookahead:EXPANSIONS") && !err.contains("panicked"),
        "{err}"
    );
}
