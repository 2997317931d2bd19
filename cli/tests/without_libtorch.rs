//! The everyday `auv` needs no libtorch: it links none, its commands run with libtorch out of
//! reach (no `LD_LIBRARY_PATH`, no `LIBTORCH`), a shipped model evaluates to its published
//! episodes, and the commands that train hand their arguments to the `auv-train` companion.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

const AUV: &str = env!("CARGO_BIN_EXE_auv");

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("auv-no-torch-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `auv` with every way to libtorch removed from its environment.
fn auv(args: &[&str], stdin: Option<&str>) -> Output {
    use std::io::Write;
    let mut c = Command::new(AUV);
    c.current_dir(repo())
        .args(args)
        .env_remove("LD_LIBRARY_PATH")
        .env_remove("LIBTORCH")
        .env_remove("LIBTORCH_LIB")
        .env_remove("AUV_TRAIN_EXE")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .stdin(if stdin.is_some() {
            Stdio::piped()
        } else {
            Stdio::null()
        });
    let mut child = c.spawn().unwrap();
    if let Some(text) = stdin {
        child
            .stdin
            .take()
            .unwrap()
            .write_all(text.as_bytes())
            .unwrap();
    }
    child.wait_with_output().unwrap()
}

fn ok(args: &[&str], stdin: Option<&str>) -> String {
    let o = auv(args, stdin);
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

#[cfg(target_os = "linux")]
#[test]
fn the_binary_links_no_libtorch() {
    let o = Command::new("ldd").arg(AUV).output().expect("ldd runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let libs = String::from_utf8_lossy(&o.stdout);
    for lib in ["libtorch", "libc10", "not found"] {
        assert!(!libs.contains(lib), "auv needs {lib}:\n{libs}");
    }
}

#[test]
fn everyday_commands_run_without_libtorch() {
    assert!(ok(&["--version"], None).starts_with("auv "));
    assert!(ok(&["scene", "list"], None).contains("multi-dynamic"));
    let cpm = ok(
        &["cpm"],
        Some(
            r#"{"auv": [0,0,0], "action": 2, "obstacles": [{"prev": [6,0,0], "cur": [5,0,0], "half_extents": [1,1,1]}]}"#,
        ),
    );
    assert!(cpm.contains("\"rating\""), "{cpm}");
    let bench = ok(
        &[
            "bench",
            "env",
            "--scene",
            "corridor",
            "--batch",
            "2",
            "--seconds",
            "0.1",
            "--json",
        ],
        None,
    );
    let v: serde_json::Value = serde_json::from_str(&bench).unwrap();
    assert!(v["env_steps"].as_u64().unwrap() > 0, "{v}");

    // Figures: a run's log and a checkpoint's path.
    let run = tmp("run");
    let line = |i: u32| {
        format!(
            "{{\"episode\":{i},\"global_step\":{},\"return\":{}.5,\"length\":{},\"outcome\":\"success\"}}\n",
            100 * i,
            i,
            50 + i
        )
    };
    std::fs::write(
        run.join("episodes.jsonl"),
        (0..30).map(line).collect::<String>(),
    )
    .unwrap();
    let out = tmp("plots");
    let files = ok(
        &[
            "plot",
            run.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        None,
    );
    assert!(files.lines().count() >= 2, "{files}");
    let files = ok(
        &[
            "plot",
            "path",
            "--checkpoint",
            "models/cpm-lstm-ppo-plus_multi-dynamic",
            "--out",
            out.to_str().unwrap(),
        ],
        None,
    );
    for f in files.lines() {
        assert!(Path::new(f).is_file(), "{f}");
    }
    let _ = std::fs::remove_dir_all(&run);
    let _ = std::fs::remove_dir_all(&out);
}

/// The first episodes of the published evaluation of the shipped model, through `auv eval`.
#[test]
fn a_shipped_model_evaluates_to_its_published_episodes() {
    let model = "models/cpm-lstm-ppo-plus_multi-dynamic";
    let dir = tmp("eval");
    let episodes = dir.join("episodes.jsonl");
    let summary = ok(
        &[
            "eval",
            "--checkpoint",
            model,
            "--scene",
            "multi-dynamic",
            "--episodes",
            "3",
            "--seed",
            "1000003",
            "--episodes-out",
            episodes.to_str().unwrap(),
            "--json",
        ],
        None,
    );
    let summary: serde_json::Value = serde_json::from_str(&summary).unwrap();
    assert_eq!(summary["episodes"], 3, "{summary}");
    let lines = |p: &Path| -> Vec<serde_json::Value> {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let got = lines(&episodes);
    let want = lines(&repo().join(model).join("published-episodes.jsonl"));
    assert_eq!(got.len(), 3);
    for (g, w) in got.iter().zip(&want) {
        for k in ["index", "seed", "outcome", "steps", "return"] {
            assert_eq!(g[k], w[k], "{k}: got {g}, published {w}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn training_help_is_auv_own_and_a_missing_companion_is_named() {
    // The arguments of `train` are parsed by auv itself: help and errors need no companion.
    let help = ok(&["train", "--help"], None);
    assert!(
        help.contains("--resume") && help.contains("--algo"),
        "{help}"
    );
    assert!(ok(&["--help"], None).contains("experiment"));
    let bad = auv(&["train", "--no-such-flag"], None);
    assert_eq!(bad.status.code(), Some(2));

    let o = Command::new(AUV)
        .args(["train", "--out", "/nonexistent/run", "--steps", "1"])
        .env("AUV_TRAIN_EXE", "/nonexistent/auv-train")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("auv-train") && err.contains("/nonexistent/auv-train"),
        "{err}"
    );
}

/// `auv train|experiment|bench train|bench policy` become the companion, arguments, output and
/// exit code alike.
#[cfg(unix)]
#[test]
fn training_commands_run_the_companion_with_the_same_arguments() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tmp("companion");
    let fake = dir.join("auv-train");
    std::fs::write(&fake, "#!/bin/sh\necho \"$@\"\nexit 7\n").unwrap();
    std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).unwrap();
    for args in [
        &["train", "--algo", "dqn", "--out", "x y", "--steps", "5"][..],
        &["experiment", "list"][..],
        &["bench", "train", "--algo", "trpo"][..],
        &["bench", "policy", "--decisions", "3"][..],
    ] {
        let o = Command::new(AUV)
            .args(args)
            .env("AUV_TRAIN_EXE", &fake)
            .stdin(Stdio::null())
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(7), "{args:?}: {o:?}");
        assert_eq!(
            String::from_utf8_lossy(&o.stdout).trim_end(),
            args.join(" ")
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
