//! `auv eval --checkpoint` evaluates on the scene the checkpoint was trained on unless `--scene`
//! says otherwise, and refuses world flags that the checkpoint already fixes.

use std::path::PathBuf;
use std::process::{Command, Output, Stdio};

const AUV: &str = env!("CARGO_BIN_EXE_auv");

fn auv(args: &[&str]) -> Output {
    Command::new(AUV)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

fn ok(args: &[&str]) -> String {
    let out = auv(args);
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn corridor_checkpoint() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("auv-cli-eval-ck-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    ok(&[
        "train",
        "--algo",
        "lstm-ppo",
        "--scene",
        "corridor",
        "--steps",
        "512",
        "--envs",
        "4",
        "--set",
        "rollout_steps=256",
        "--quiet",
        "--out",
        dir.to_str().unwrap(),
    ]);
    dir
}

#[test]
fn checkpoint_eval_defaults_to_the_training_scene_and_rejects_fixed_flags() {
    let ck = corridor_checkpoint();
    let ck = ck.to_str().unwrap();
    let eval = |extra: &[&str]| {
        let mut a = vec![
            "eval",
            "--checkpoint",
            ck,
            "--episodes",
            "8",
            "--seed",
            "5",
            "--json",
        ];
        a.extend_from_slice(extra);
        ok(&a)
    };
    let default = eval(&[]);
    assert_eq!(default, eval(&["--scene", "corridor"]));
    // multi-dynamic's step limit (1386) and start differ: the same policy gives another result.
    assert_ne!(default, eval(&["--scene", "multi-dynamic"]));

    let out = auv(&[
        "eval",
        "--checkpoint",
        ck,
        "--episodes",
        "2",
        "--realistic-sonar",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--realistic-sonar cannot be combined with --checkpoint"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(ck);
}
