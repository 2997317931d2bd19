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

#[test]
fn shipped_models_reproduce_their_published_episodes() {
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
        let (_, got) = auv_agents::cli::eval_checkpoint(
            dir,
            Some(&p.scene),
            want.len() as u64,
            p.seed,
            8,
            false,
            false,
        )
        .unwrap_or_else(|e| panic!("{name} does not load: {e}"));
        assert_eq!(got.len(), want.len(), "{name}");
        for (g, w) in got.iter().zip(&want) {
            let same = g.index == w.index
                && g.seed == w.seed
                && outcome_name(g) == w.outcome
                && g.steps == w.steps
                && (g.ret - w.ret).abs() <= 1e-6 * w.ret.abs().max(1.0);
            assert!(
                same,
                "{name}, episode {}: got {} in {} steps (return {}), published {} in {} steps \
                 (return {})",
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
    eprintln!("re-evaluated {} models: {checked:?}", checked.len());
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

/// The shipped models are checkpoint format 1 (flat world keys). They load as format 2, with
/// each flat key read as its `world` key, and a checkpoint written now is format 2.
#[test]
fn format_1_checkpoints_load_with_their_world_nested() {
    use auv_agents::checkpoint::{self, Kind};
    for entry in std::fs::read_dir(models_dir()).unwrap() {
        let dir = entry.unwrap().path();
        let text = std::fs::read_to_string(dir.join("meta.json")).unwrap();
        let v1: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v1["version"], 1, "{}", dir.display());
        let flat = &v1["config"];
        match checkpoint::kind(&dir).unwrap() {
            Kind::Ppo => {
                let meta = checkpoint::read_meta(&dir).unwrap();
                assert_eq!(meta.version, checkpoint::FORMAT_VERSION);
                let w = &meta.config.world;
                assert_eq!(serde_json::to_value(w.obs.mode).unwrap(), flat["obs_mode"]);
                assert_eq!(w.obs.shield, flat["shield"].as_bool().unwrap());
                assert_eq!(w.obs.shield_g, flat["shield_g"].as_f64());
                assert_eq!(w.reward.use_cpm, flat["use_cpm_reward"].as_bool().unwrap());
                if let Some(r) = flat.get("r2_ratings") {
                    assert_eq!(serde_json::to_value(w.reward.rating).unwrap(), *r);
                }
                let realistic = flat.get("realistic_sonar") == Some(&true.into());
                assert_eq!(
                    w.sonar == auv_plugins::sonar::SonarConfig::realistic(),
                    realistic
                );
                // Written back, it is format 2 and reads the same.
                let out = std::env::temp_dir().join(format!(
                    "auv-format2-{}-{}",
                    std::process::id(),
                    dir.file_name().unwrap().to_string_lossy()
                ));
                checkpoint::save_dir(&out, &meta, |tmp| {
                    std::fs::copy(dir.join("model.safetensors"), tmp.join("model.safetensors"))
                        .map(drop)
                        .map_err(|e| auv_agents::error::AgentError::io(tmp, e))
                })
                .unwrap();
                let v2: serde_json::Value =
                    serde_json::from_str(&std::fs::read_to_string(out.join("meta.json")).unwrap())
                        .unwrap();
                assert_eq!(v2["version"], 2);
                assert!(
                    v2["config"]["world"]["cpm"]["m"] == 30 && v2["config"].get("shield").is_none()
                );
                assert_eq!(checkpoint::read_meta(&out).unwrap().config, meta.config);
                std::fs::remove_dir_all(&out).unwrap();
            }
            Kind::Baseline => {
                let meta = checkpoint::read_baseline_meta(&dir).unwrap();
                assert_eq!(meta.version, checkpoint::BASELINE_FORMAT_VERSION);
                let w = &meta.config["world"];
                assert_eq!(w["obs"]["mode"], flat["obs_mode"]);
                assert_eq!(w["reward"]["use_cpm"], flat["use_cpm_reward"]);
                assert!(meta.config.get("obs_mode").is_none());
            }
        }
    }
}
