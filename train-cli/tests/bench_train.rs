//! `auv bench train` times the baselines too (a short real training run each).

use std::process::{Command, Stdio};

#[test]
fn bench_train_reports_the_baselines() {
    for algo in ["dqn", "trpo"] {
        let out = Command::new(env!("CARGO_BIN_EXE_auv-train"))
            .args(["bench", "train", "--algo", algo, "--baseline-steps", "3000"])
            .args(["--scene", "corridor", "--json"])
            .stdin(Stdio::null())
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{algo}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(r["algo"], algo);
        assert!(r["env_steps"].as_u64().unwrap() >= 3000, "{r}");
        assert!(r["env_steps_per_s"].as_f64().unwrap() > 0.0, "{r}");
        assert!(r.get("epochs").is_none(), "{algo} has no PPO epochs: {r}");
    }
}
