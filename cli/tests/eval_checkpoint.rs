//! `auv eval --checkpoint` evaluates on the scene the checkpoint was trained on unless `--scene`
//! says otherwise, refuses world flags that the checkpoint already fixes, and takes the sonar
//! flags over the checkpoint's own sonar.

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

    let out = auv(&["eval", "--checkpoint", ck, "--episodes", "2", "--shield"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--shield cannot be combined with --checkpoint"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(ck);
}

fn shipped_dense_model() -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../models/cpm-lstm-ppo-plus_dense_seed0")
        .to_string_lossy()
        .into_owned()
}

#[test]
fn sonar_flags_change_the_checkpoints_own_sonar() {
    let ck = shipped_dense_model();
    let eval = |extra: &[&str]| {
        let mut a = vec![
            "eval",
            "--checkpoint",
            &ck,
            "--episodes",
            "12",
            "--seed",
            "1000003",
            "--json",
        ];
        a.extend_from_slice(extra);
        ok(&a)
    };
    // The model was trained under the realistic sonar and evaluates under it by default.
    let own = eval(&[]);
    assert_eq!(own, eval(&["--realistic-sonar"]));
    assert_eq!(
        own,
        eval(&[
            "--sonar-noise",
            "0.1",
            "--sonar-pd",
            "0.95",
            "--sonar-occlusion",
            "true"
        ])
    );
    // A much worse sonar is another evaluation.
    let worse = eval(&["--sonar-noise", "0.3", "--sonar-pd", "0.8"]);
    assert_ne!(own, worse);
    let summary: serde_json::Value = serde_json::from_str(&worse).unwrap();
    assert_eq!(summary["episodes"], 12);
    // Out-of-range parameters are clear errors, not panics.
    for (flag, says) in [
        (
            "--sonar-pd=1.5",
            "detection probability 1.5 must be in [0, 1]",
        ),
        ("--sonar-noise=-0.1", "sonar noise -0.1 must be >= 0"),
    ] {
        let out = auv(&["eval", "--checkpoint", &ck, "--episodes", "2", flag]);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(says), "{err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}

/// One episode of the shipped guarded dense model `seed` at the realistic sonar with
/// `--shield-g -0.5` and `extra`: its outcome and steps.
fn guarded_dense_run(seed: u32, episode: &str, extra: &[&str]) -> (String, u64) {
    let ck = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join(format!(
            "../models/cpm-lstm-ppo-plus_dense-guard_seed{seed}"
        ))
        .to_string_lossy()
        .into_owned();
    let mut a = vec![
        "run",
        "--checkpoint",
        &ck,
        "--scene",
        "dense",
        "--realistic-sonar",
        "--shield-g",
        "-0.5",
        "--seed",
        episode,
        "--json",
    ];
    a.extend_from_slice(extra);
    let v: serde_json::Value = serde_json::from_str(&ok(&a)).unwrap();
    (
        v["outcome"].as_str().unwrap().to_string(),
        v["steps"].as_u64().unwrap(),
    )
}

/// The shipped guarded dense model (seed 0) on two episodes that end in a collision at the
/// realistic sonar with the 2.5 m gate and `--shield-g -0.5` (docs/RESULTS.md, "Where the last
/// collisions come from"), each saved by the option that targets its cause.
#[test]
fn the_guarded_dense_model_is_saved_by_the_option_for_each_cause() {
    let run = |episode: &str, extra: &[&str]| guarded_dense_run(0, episode, extra);
    let gate = ["--cpm-tracker", "alpha-beta:0.3,0.1,2.5,15"];
    // Two overlapping cubes hide each other from the occlusion model; the vehicle meets them
    // 17 steps out. Seen, they are avoided.
    let hidden = "3058901632895568088";
    assert_eq!(run(hidden, &gate), ("collision".into(), 17));
    let (outcome, _) = run(
        hidden,
        &[&gate[..], &["--sonar-overlaps-occlude", "false"]].concat(),
    );
    assert_ne!(outcome, "collision");
    // A cube bounces off the floor and rises under the vehicle faster than it climbs while its
    // track lags the bounce; a tracker that knows the walls follows it at once.
    let bounce = "4812839222539555390";
    let apart = [
        "--sonar-overlaps-occlude",
        "false",
        "--cpm-guard",
        "8,0.2,escape",
    ];
    assert_eq!(
        run(bounce, &[&gate[..], &apart].concat()),
        ("collision".into(), 282)
    );
    let walls = ["--cpm-tracker", "alpha-beta:0.3,0.1,2.5,15,walls"];
    assert_eq!(run(bounce, &[&walls[..], &apart].concat()).0, "success");
}

#[test]
fn a_long_coast_keeps_a_lost_obstacle_in_the_guarded_models_shield() {
    let outcome = |tracker: &str| {
        let extra = ["--cpm-guard", "8,0.2,escape", "--cpm-tracker", tracker];
        guarded_dense_run(1, "789817375283139128", &extra).0
    };
    // The cube the vehicle meets is hidden for 25 ticks (behind another, then overlapping it)
    // and seen again 15 ticks before contact: a 15-frame coast has dropped its track and
    // starts it anew, a 1000-frame one carries it through.
    assert_eq!(outcome("alpha-beta:0.3,0.1,2.5,15,walls"), "collision");
    assert_ne!(outcome("alpha-beta:0.3,0.1,2.5,1000,walls"), "collision");
}
