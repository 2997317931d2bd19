//! `--protocol paper`: one fixed scene, so a deterministic policy lives the same episode every
//! time; a checkpoint samples its actions, so its episodes differ only through the policy.

use std::process::{Command, Stdio};

const AUV: &str = env!("CARGO_BIN_EXE_auv");

fn auv(args: &[&str]) -> (serde_json::Value, Vec<serde_json::Value>) {
    let file = std::env::temp_dir().join(format!(
        "auv-protocol-{}-{}.jsonl",
        std::process::id(),
        args.join("_").replace(['/', ' '], "-")
    ));
    let out = Command::new(AUV)
        .args(args)
        .args(["--json", "--episodes-out"])
        .arg(&file)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let episodes = std::fs::read_to_string(&file)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let _ = std::fs::remove_file(&file);
    (serde_json::from_slice(&out.stdout).unwrap(), episodes)
}

fn steps(episodes: &[serde_json::Value]) -> Vec<u64> {
    episodes
        .iter()
        .map(|e| e["steps"].as_u64().unwrap())
        .collect()
}

#[test]
fn a_scripted_policy_lives_one_episode_under_the_paper_protocol() {
    let base = ["eval", "--policy", "cpm-greedy", "--scene", "multi-dynamic"];
    let args = |extra: &[&'static str]| [&base[..], &["--episodes", "6"], extra].concat();
    let (paper, eps) = auv(&args(&["--protocol", "paper"]));
    assert_eq!(paper["protocol"], "paper");
    let s = steps(&eps);
    assert!(s.iter().all(|&x| x == s[0]), "{s:?}");
    let (held_out, eps) = auv(&args(&[]));
    assert!(held_out.get("protocol").is_none(), "{held_out}");
    let s = steps(&eps);
    assert!(
        s.iter().any(|&x| x != s[0]),
        "seeded phases give other episodes: {s:?}"
    );
}

#[test]
fn a_checkpoint_samples_its_actions_under_the_paper_protocol() {
    let ck = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../models/dqn_multi-dynamic_seed0"
    );
    let base = ["eval", "--checkpoint", ck, "--episodes", "8"];
    let (_, argmax) = auv(&[&base[..], &["--fixed-phase"]].concat());
    let (_, sampled) = auv(&[&base[..], &["--protocol", "paper"]].concat());
    // In the fixed scene the argmax policy repeats one episode; sampling varies it.
    let a = steps(&argmax);
    assert!(a.iter().all(|&x| x == a[0]), "{a:?}");
    let s = steps(&sampled);
    assert!(s.iter().any(|&x| x != s[0]), "{s:?}");
}
