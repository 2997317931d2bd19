//! End-to-end: training, checkpoints and evaluation through the public API.

use auv_agents::checkpoint::{self, Checkpoint};
use auv_agents::cli::eval_checkpoint;
use auv_agents::optim::OPTIMIZER_FILE;
use auv_agents::train::{train, TrainOptions};
use auv_agents::PpoConfig;
use std::path::PathBuf;

/// libtorch's RNG (`tch::manual_seed`) is process-global: tests that train take turns.
static TORCH: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    TORCH.lock().unwrap_or_else(|e| e.into_inner())
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("auv-agents-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn opts(out: &PathBuf, steps: u64, seed: u64) -> TrainOptions {
    TrainOptions::fresh("corridor", seed, out.clone(), steps)
}

/// The improved configuration learns the corridor: >= 75 % success over 200 held-out episodes.
/// Over training seeds 7-13 it scored 196-200 of 200 (docs/RESULTS.md, "Frozen observation
/// statistics"): the bar sits far below the worst seed, so that a CPU whose float kernels move
/// this seed's run elsewhere in that spread still passes.
#[test]
fn cpm_lstm_ppo_plus_learns_the_corridor() {
    let _g = serial();
    let out = tmp("learn");
    let t = std::time::Instant::now();
    let cfg = PpoConfig::preset("cpm-lstm-ppo+").unwrap();
    let report = train(cfg, &opts(&out, 40_000, 7)).unwrap();
    let (summary, _) =
        eval_checkpoint(&report.final_checkpoint, None, 200, 99, 8, false, false).unwrap();
    eprintln!(
        "corridor: {summary:?} after {} steps in {:.1} s",
        report.global_step,
        t.elapsed().as_secs_f64()
    );
    assert!(summary.success_rate >= 0.75, "{summary:?}");
    let _ = std::fs::remove_dir_all(&out);
}

fn small() -> PpoConfig {
    let mut c = PpoConfig::preset("cpm-lstm-ppo+").unwrap();
    c.bc_episodes = 8;
    c.bc_epochs = 2;
    c.envs = 4;
    c.rollout_steps = 512;
    c.minibatch = 128;
    c.checkpoint_every = 1;
    c
}

#[test]
fn same_seed_same_run_and_resume_continues() {
    let _g = serial();
    let (a, b) = (tmp("det-a"), tmp("det-b"));
    train(small(), &opts(&a, 1024, 3)).unwrap();
    train(small(), &opts(&b, 1024, 3)).unwrap();
    let read = |d: &PathBuf, f: &str| std::fs::read_to_string(d.join(f)).unwrap();
    assert_eq!(read(&a, "episodes.jsonl"), read(&b, "episodes.jsonl"));
    let w = |d: &PathBuf| std::fs::read(d.join("final").join(checkpoint::WEIGHTS)).unwrap();
    assert_eq!(w(&a), w(&b), "same seed gave different weights");
    // A second run in the same directory is refused; --resume continues from the checkpoint.
    assert!(train(small(), &opts(&a, 2048, 3)).is_err());
    let adam_steps = |d: &PathBuf| {
        let t = tch::Tensor::read_safetensors(d.join("final").join(OPTIMIZER_FILE)).unwrap();
        let step = t.into_iter().find(|(k, _)| k == "step").unwrap().1;
        i64::try_from(step).unwrap()
    };
    let before = adam_steps(&a);
    assert!(before > 0);
    let mut o = opts(&a, 2048, 3);
    o.resume = true;
    let r = train(small(), &o).unwrap();
    assert_eq!(r.global_step, 2048);
    assert_eq!(r.updates, 4);
    let ups = read(&a, "updates.jsonl");
    assert_eq!(ups.lines().count(), 4, "{ups}");
    // Adam's state was restored, not restarted: its step count carries on from the checkpoint.
    let resumed_minibatches: i64 = ups
        .lines()
        .skip(2)
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["minibatches"]
                .as_i64()
                .unwrap()
        })
        .sum();
    assert_eq!(adam_steps(&a), before + resumed_minibatches);
    // Transfer: --init from a checkpoint.
    let c = tmp("det-c");
    let mut o = opts(&c, 512, 4);
    o.init = Some(a.clone());
    train(small(), &o).unwrap();
    for d in [a, b, c] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn bad_checkpoints_are_errors() {
    let _g = serial();
    let a = tmp("bad");
    train(small(), &opts(&a, 512, 1)).unwrap();
    let ck = a.join("final");
    assert!(Checkpoint::load(&ck).is_ok());
    assert!(Checkpoint::load(&a.join("nothing-here")).is_err());
    // Corrupt meta.json.
    let meta = std::fs::read_to_string(ck.join(checkpoint::META)).unwrap();
    std::fs::write(ck.join(checkpoint::META), "{not json").unwrap();
    assert!(Checkpoint::load(&ck).is_err());
    // Meta of another network width: the weights no longer fit.
    std::fs::write(
        ck.join(checkpoint::META),
        meta.replace("\"lstm_hidden\": 64", "\"lstm_hidden\": 32"),
    )
    .unwrap();
    let e = Checkpoint::load(&ck)
        .err()
        .expect("shape mismatch must fail");
    assert!(e.to_string().contains("shape"), "{e}");
    // Truncated weights.
    std::fs::write(ck.join(checkpoint::META), &meta).unwrap();
    let w = std::fs::read(ck.join(checkpoint::WEIGHTS)).unwrap();
    std::fs::write(ck.join(checkpoint::WEIGHTS), &w[..w.len() / 2]).unwrap();
    assert!(Checkpoint::load(&ck).is_err());
    std::fs::remove_file(ck.join(checkpoint::WEIGHTS)).unwrap();
    assert!(Checkpoint::load(&ck).is_err());
    let _ = std::fs::remove_dir_all(&a);
}
