//! The shipped models load and reproduce what was published from them.
//!
//! Every `models/NAME/` that holds `published-episodes.jsonl` (the first episodes of the
//! published evaluation, written by `auv eval --episodes-out`, with its scene and base seed in
//! `published.json`) is re-evaluated here: the same episodes must end the same way, in the same
//! number of steps, with the same return.

use auv_bridge::eval::EpisodeResult;
use std::path::{Path, PathBuf};

#[derive(serde::Deserialize)]
struct Published {
    scene: String,
    seed: u64,
}

#[derive(serde::Deserialize)]
struct Episode {
    index: u64,
    seed: u64,
    outcome: String,
    steps: u32,
    #[serde(rename = "return")]
    ret: f64,
}

fn models_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models")
}

fn outcome_name(r: &EpisodeResult) -> String {
    serde_json::to_value(r.outcome)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default()
}

/// Re-evaluates every model with published episodes through `eval` (the model's directory,
/// scene, episode count and base seed in; the episodes out) and checks them against the
/// published ones.
fn check_published(path: &str, eval: impl Fn(&Path, &str, u64, u64) -> Vec<EpisodeResult>) {
    let mut checked = Vec::new();
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(models_dir())
        .expect("models/ exists")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("published-episodes.jsonl").is_file())
        .collect();
    dirs.sort();
    for dir in &dirs {
        let name = dir.file_name().unwrap().to_string_lossy().to_string();
        let p: Published = serde_json::from_str(
            &std::fs::read_to_string(dir.join("published.json"))
                .unwrap_or_else(|e| panic!("{name}: published.json: {e}")),
        )
        .unwrap_or_else(|e| panic!("{name}: published.json: {e}"));
        let want: Vec<Episode> = std::fs::read_to_string(dir.join("published-episodes.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let got = eval(dir, &p.scene, want.len() as u64, p.seed);
        assert_eq!(got.len(), want.len(), "{name}");
        for (g, w) in got.iter().zip(&want) {
            let same = g.index == w.index
                && g.seed == w.seed
                && outcome_name(g) == w.outcome
                && g.steps == w.steps
                && (g.ret - w.ret).abs() <= 1e-6 * w.ret.abs().max(1.0);
            assert!(
                same,
                "{name} ({path}), episode {}: got {} in {} steps (return {}), published {} in \
                 {} steps (return {})",
                w.index,
                outcome_name(g),
                g.steps,
                g.ret,
                w.outcome,
                w.steps,
                w.ret
            );
        }
        checked.push(name);
    }
    assert!(
        checked
            .iter()
            .any(|n| n == "cpm-lstm-ppo-plus_multi-dynamic"),
        "the headline model was not checked: {checked:?}"
    );
    eprintln!(
        "re-evaluated {} models ({path}): {checked:?}",
        checked.len()
    );
}

#[test]
fn shipped_models_reproduce_their_published_episodes() {
    check_published("tch", |dir, scene, episodes, seed| {
        let (_, got) =
            auv_agents::cli::eval_checkpoint(dir, Some(scene), episodes, seed, 8, false, false)
                .unwrap_or_else(|e| panic!("{} does not load: {e}", dir.display()));
        got
    });
}

/// The same episodes with the libtorch-free forward pass of `auv-policy` choosing.
#[test]
fn shipped_models_reproduce_their_published_episodes_without_libtorch() {
    check_published("auv-policy", |dir, scene, episodes, seed| {
        let mut setup = auv_agents::algo::eval_setup(dir, Some(scene), 8, false)
            .unwrap_or_else(|e| panic!("{} does not load: {e}", dir.display()));
        setup.policy = auv_policy::Checkpoint::load(dir)
            .unwrap_or_else(|e| panic!("{e}"))
            .into_policy(8, false);
        let (_, got) = auv_agents::algo::evaluate(setup, episodes, seed, 8, false).unwrap();
        got
    });
}

#[test]
fn shipped_multi_dynamic_model_clears_other_held_out_episodes() {
    let ck = models_dir().join("cpm-lstm-ppo-plus_multi-dynamic");
    // Seeds disjoint from the published evaluation (base 1000003) and from training.
    let (summary, results) = auv_agents::cli::eval_checkpoint(
        &ck,
        Some("multi-dynamic"),
        100,
        7_000_001,
        8,
        false,
        false,
    )
    .expect("the shipped checkpoint loads");
    assert_eq!(results.len(), 100);
    // Published: 5000/5000 at efficiency 1.241; allow a little for other seeds.
    assert!(summary.success >= 97, "{summary:?}");
    let eff = summary.path_efficiency.expect("successes");
    assert!(eff < 1.4, "path efficiency {eff}");
}
