//! `auv bench policy` times both paths on a shipped model and reports every figure.

use std::process::{Command, Stdio};

#[test]
fn bench_policy_reports_both_paths() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let out = Command::new(env!("CARGO_BIN_EXE_auv-train"))
        .current_dir(&root)
        .args(["bench", "policy", "--json", "--decisions", "300"])
        .args(["--batches", "3,8", "--seconds", "0.05"])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let models = r["models"].as_array().unwrap();
    // The default checkpoints: the headline PPO model and a DQN one.
    assert_eq!(models.len(), 2, "{r}");
    assert_eq!(models[0]["algo"], "cpm-lstm-ppo+");
    assert_eq!(models[1]["algo"], "dqn");
    for m in models {
        for path in ["auv_policy", "tch"] {
            let b1 = &m[path]["batch1"];
            assert_eq!(b1["decisions"], 300, "{m}");
            let (p50, p99) = (
                b1["p50_us"].as_f64().unwrap(),
                b1["p99_us"].as_f64().unwrap(),
            );
            assert!(p50 > 0.0 && p99 >= p50, "{path}: {b1}");
            let thr = m[path]["throughput"].as_array().unwrap();
            let batches: Vec<u64> = thr.iter().map(|t| t["batch"].as_u64().unwrap()).collect();
            assert_eq!(batches, [3, 8]);
            for t in thr {
                assert!(t["decisions_per_s"].as_f64().unwrap() > 0.0, "{t}");
                assert_eq!(
                    t["decisions"].as_u64().unwrap() % t["batch"].as_u64().unwrap(),
                    0
                );
            }
        }
        assert!(m["speedup_p50"].as_f64().unwrap() > 0.0);
    }
}
