//! The shipped models' published evaluations reproduce through the default path, the one
//! `auv eval --checkpoint` runs: `auv_policy::eval`, without libtorch.
//!
//! Every `models/NAME/published.json` holds the scene, the base seed and the summary `auv eval
//! --json` printed; `published-episodes.jsonl` holds the first episodes of that evaluation.

use auv_bridge::eval::EpisodeResult;
use std::path::{Path, PathBuf};

#[derive(serde::Deserialize)]
struct Published {
    scene: String,
    seed: u64,
    command: String,
    summary: serde_json::Value,
    /// `argmax` (unset) or `sampled`.
    #[serde(default)]
    policy: Option<String>,
    /// `held-out` (unset) or `paper`: the fixed scene, with sampled actions.
    #[serde(default)]
    protocol: Option<String>,
    /// The sonar of the evaluation when it is not the checkpoint's own (`--realistic-sonar`
    /// for a model trained under randomised sonars); unset: the checkpoint's.
    #[serde(default)]
    eval_sonar: Option<auv_plugins::sonar::SonarConfig>,
}

impl Published {
    fn paper(&self) -> bool {
        self.protocol.as_deref() == Some("paper")
    }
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

/// `auv eval`'s default number of environments (the published commands give none).
const ENVS: usize = 16;

fn models_with(file: &str) -> Vec<PathBuf> {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(models)
        .expect("models/ exists")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join(file).is_file())
        .collect();
    dirs.sort();
    dirs
}

fn published(dir: &Path) -> Published {
    let text = std::fs::read_to_string(dir.join("published.json")).unwrap();
    let p: Published = serde_json::from_str(&text).unwrap();
    // The evaluation below is the command's: argmax and seeded phases, or the paper protocol
    // (`--protocol paper`: the fixed scene, sampled actions), and `--realistic-sonar` when the
    // evaluation's sonar is not the checkpoint's own; no other flag.
    assert!(
        p.command.ends_with(&format!(
            "--scene {} --episodes {} --seed {} --json",
            p.scene, p.summary["episodes"], p.seed
        )),
        "{}: {}",
        dir.display(),
        p.command
    );
    assert_eq!(
        p.command.contains("--protocol paper"),
        p.paper(),
        "{}: {}",
        dir.display(),
        p.command
    );
    assert_eq!(
        p.policy.as_deref() == Some("sampled"),
        p.paper(),
        "{}",
        dir.display()
    );
    assert_eq!(
        p.command.contains("--realistic-sonar"),
        p.eval_sonar.is_some(),
        "{}: {}",
        dir.display(),
        p.command
    );
    if let Some(sonar) = p.eval_sonar {
        assert_eq!(
            sonar,
            auv_plugins::sonar::SonarConfig::realistic(),
            "{}",
            dir.display()
        );
    }
    p
}

fn eval(dir: &Path, p: &Published, episodes: u64) -> (serde_json::Value, Vec<EpisodeResult>) {
    let mut setup = auv_policy::eval::eval_setup(dir, Some(&p.scene), ENVS, p.paper())
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    if let Some(sonar) = p.eval_sonar {
        setup.sim.sonar = sonar;
    }
    let (summary, results) =
        auv_policy::eval::evaluate(setup, episodes, p.seed, ENVS, p.paper()).unwrap();
    (serde_json::to_value(summary).unwrap(), results)
}

#[test]
fn published_episodes_reproduce_through_the_default_path() {
    let dirs = models_with("published-episodes.jsonl");
    assert!(dirs.len() >= 20, "{dirs:?}");
    for dir in &dirs {
        let p = published(dir);
        let want: Vec<Episode> = std::fs::read_to_string(dir.join("published-episodes.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let (_, got) = eval(dir, &p, want.len() as u64);
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            let outcome = serde_json::to_value(g.outcome).unwrap();
            assert!(
                g.index == w.index
                    && g.seed == w.seed
                    && outcome == w.outcome.as_str()
                    && g.steps == w.steps
                    && (g.ret - w.ret).abs() <= 1e-6 * w.ret.abs().max(1.0),
                "{}, episode {}: got {outcome} in {} steps (return {}), published {} in {} \
                 steps (return {})",
                dir.display(),
                w.index,
                g.steps,
                g.ret,
                w.outcome,
                w.steps,
                w.ret
            );
        }
    }
}

/// Counts exactly, rates and means to 1e-12 relative (a float read back from JSON is within
/// an ulp of the one written; a changed episode moves them by far more).
fn same(a: &serde_json::Value, b: &serde_json::Value) -> bool {
    match (a, b) {
        (serde_json::Value::Array(a), serde_json::Value::Array(b)) => {
            a.len() == b.len() && a.iter().zip(b).all(|(a, b)| same(a, b))
        }
        (a, b) if a.is_f64() || b.is_f64() => match (a.as_f64(), b.as_f64()) {
            (Some(a), Some(b)) => (a - b).abs() <= 1e-12 * b.abs().max(1.0),
            _ => false,
        },
        (a, b) => a == b,
    }
}

/// Every published summary in full through the default path. `AUV_MODELS=a,b` runs only those.
#[test]
#[ignore = "the full evaluations take minutes: run with --run-ignored only"]
fn full_published_summaries_reproduce_through_the_default_path() {
    let only = std::env::var("AUV_MODELS").ok();
    let mut differ = Vec::new();
    for dir in models_with("published.json") {
        let name = dir.file_name().unwrap().to_string_lossy().to_string();
        if only
            .as_ref()
            .is_some_and(|o| !o.split(',').any(|m| m == name))
        {
            continue;
        }
        let p = published(&dir);
        let episodes = p.summary["episodes"].as_u64().expect("summary.episodes");
        let (got, _) = eval(&dir, &p, episodes);
        let fields: Vec<String> = got
            .as_object()
            .unwrap()
            .iter()
            .filter(|(k, v)| !same(v, &p.summary[k.as_str()]))
            .map(|(k, v)| format!("{k} {v} (published {})", p.summary[k.as_str()]))
            .collect();
        eprintln!(
            "{name}: {}",
            if fields.is_empty() {
                "the same".into()
            } else {
                fields.join(", ")
            }
        );
        if !fields.is_empty() {
            differ.push(name);
        }
    }
    assert!(differ.is_empty(), "{differ:?}");
}
