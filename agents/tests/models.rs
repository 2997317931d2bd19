//! The shipped models load and reproduce what was published from them.
//!
//! Every `models/NAME/` that holds `published-episodes.jsonl` (the first episodes of the
//! published evaluation, written by `auv eval --episodes-out`, with its scene and base seed in
//! `published.json`) is re-evaluated here: the same episodes must end the same way, in the same
//! number of steps, with the same return.

use auv_bridge::env::StepBatch;
use auv_bridge::eval::{EpisodeResult, EvalSummary, Policy};
use std::path::{Path, PathBuf};

#[derive(serde::Deserialize)]
struct Published {
    scene: String,
    seed: u64,
    /// `argmax` (unset) or `sampled`: how the published evaluation chose actions.
    #[serde(default)]
    policy: Option<String>,
    /// `held-out` (unset) or `paper`: the paper protocol evaluates in the fixed scene.
    #[serde(default)]
    protocol: Option<String>,
    /// The sonar of the evaluation when it is not the checkpoint's own (a model trained under
    /// randomised sonars is published at one of them); unset: the checkpoint's.
    #[serde(default)]
    eval_sonar: Option<auv_plugins::sonar::SonarConfig>,
    /// What `auv eval --json` printed for the whole published evaluation.
    summary: serde_json::Value,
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

/// The model directories that hold `file`, sorted.
fn models_with(file: &str) -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(models_dir())
        .expect("models/ exists")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join(file).is_file())
        .collect();
    dirs.sort();
    dirs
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
impl Published {
    fn sampled(&self) -> bool {
        self.policy.as_deref() == Some("sampled")
    }
    fn fixed_phase(&self) -> bool {
        self.protocol.as_deref() == Some("paper")
    }
}

/// How a published evaluation is reproduced: its scene, episodes, base seed, and whether
/// actions are sampled and the scene fixed.
type EvalFn<'a> = dyn Fn(&Path, &Published, u64) -> Vec<EpisodeResult> + 'a;

fn check_published(path: &str, eval: &EvalFn) {
    let mut checked = Vec::new();
    let dirs = models_with("published-episodes.jsonl");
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
        let got = eval(dir, &p, want.len() as u64);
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
    check_published("tch", &|dir, p, episodes| {
        let setup = published_setup(dir, p);
        auv_agents::algo::evaluate(setup, episodes, p.seed, 8, p.fixed_phase())
            .unwrap()
            .1
    });
}

/// The model at `dir` (tch choosing) in the world of its published evaluation: its scene and
/// how it chose actions, and `eval_sonar` over its own sonar when given.
fn published_setup(dir: &Path, p: &Published) -> auv_agents::algo::EvalSetup {
    let mut setup = auv_agents::algo::eval_setup(dir, Some(&p.scene), 8, p.sampled())
        .unwrap_or_else(|e| panic!("{} does not load: {e}", dir.display()));
    if let Some(sonar) = p.eval_sonar {
        setup.sim.sonar = sonar;
    }
    setup
}

/// `episodes` of the model at `dir` on `scene` with the libtorch-free forward pass of
/// `auv-policy` choosing, in the world `auv-agents` builds for the checkpoint.
fn eval_without_libtorch(
    dir: &Path,
    p: &Published,
    episodes: u64,
) -> (EvalSummary, Vec<EpisodeResult>) {
    let mut setup = published_setup(dir, p);
    setup.policy = auv_policy::Checkpoint::load(dir)
        .unwrap_or_else(|e| panic!("{e}"))
        .into_policy(8, p.sampled());
    auv_agents::algo::evaluate(setup, episodes, p.seed, 8, p.fixed_phase()).unwrap()
}

/// The same episodes with the libtorch-free forward pass of `auv-policy` choosing.
#[test]
fn shipped_models_reproduce_their_published_episodes_without_libtorch() {
    check_published("auv-policy", &|dir, p, episodes| {
        eval_without_libtorch(dir, p, episodes).1
    });
}

/// tch chooses; `auv-policy` decides every batch too, and the live decisions where the two
/// differ are counted with the gap between our top two entries there.
struct Lockstep {
    tch: Box<dyn Policy>,
    ours: Ours,
    mine: Vec<u8>,
    decisions: u64,
    flips: Vec<f32>,
}

enum Ours {
    Recurrent(auv_policy::RecurrentPolicy),
    FeedForward(auv_policy::FeedForwardPolicy),
}

impl Policy for Lockstep {
    fn begin(&mut self, env: usize, seed: u64) {
        self.tch.begin(env, seed);
        match &mut self.ours {
            Ours::Recurrent(p) => p.begin(env, seed),
            Ours::FeedForward(p) => p.begin(env, seed),
        }
    }

    fn act(&mut self, batch: &StepBatch, actions: &mut [u8]) {
        self.tch.act(batch, actions);
        self.mine.resize(actions.len(), 0);
        let out = match &mut self.ours {
            Ours::Recurrent(p) => {
                p.act(batch, &mut self.mine);
                p.probs()
            }
            Ours::FeedForward(p) => {
                p.act(batch, &mut self.mine);
                p.outputs()
            }
        };
        for (i, row) in out
            .chunks_exact(6)
            .enumerate()
            .filter(|(i, _)| !batch.done(*i))
        {
            self.decisions += 1;
            if actions[i] != self.mine[i] {
                let mut r = row.to_vec();
                r.sort_by(|a, b| b.total_cmp(a));
                self.flips.push(r[0] - r[1]);
            }
        }
    }
}

/// The decisions of tch's run of an evaluation that `auv-policy` takes otherwise:
/// (decisions, the top-two gaps at the flips).
fn flipped_decisions(dir: &Path, p: &Published, episodes: u64) -> (u64, Vec<f32>) {
    let seed = p.seed;
    let mut setup = published_setup(dir, p);
    let ck = auv_policy::Checkpoint::load(dir).unwrap();
    let ours =
        match ck.net {
            auv_policy::Network::Recurrent(net) => Ours::Recurrent(
                auv_policy::RecurrentPolicy::new(net, ck.arch.obs_norm, ck.arch.obs_clip, 8, false),
            ),
            auv_policy::Network::FeedForward(net) => Ours::FeedForward(
                auv_policy::FeedForwardPolicy::new(net, auv_policy::Pick::Argmax),
            ),
        };
    let mut lock = Lockstep {
        tch: setup.policy,
        ours,
        mine: Vec::new(),
        decisions: 0,
        flips: Vec::new(),
    };
    setup.policy = Box::new(NoPolicy);
    let mut env = auv_bridge::env::InProcessEnv::new(setup.sim, 8);
    auv_bridge::eval::run_episodes(&mut env, &mut lock, episodes, seed, |_| {}).unwrap();
    (lock.decisions, lock.flips)
}

struct NoPolicy;

impl Policy for NoPolicy {
    fn begin(&mut self, _: usize, _: u64) {}
    fn act(&mut self, _: &StepBatch, _: &mut [u8]) {}
}

/// The fields of `got` that differ from `published`: counts exactly, rates and means to 1e-12
/// relative (serde_json reads a float to within an ulp of the one written; a changed episode
/// moves them by far more).
fn summary_differences(got: &serde_json::Value, published: &serde_json::Value) -> Vec<String> {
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
    let fields = got.as_object().into_iter().flatten();
    fields
        .filter(|(k, v)| !same(v, &published[k.as_str()]))
        .map(|(k, v)| format!("{k} {v} (published {})", published[k.as_str()]))
        .collect()
}

/// Every published evaluation in full through `auv-policy`: the summary `auv eval --json`
/// printed comes out the same, or differs only through decisions at near ties (the top two
/// probabilities within 1e-6), which are counted on tch's trajectories and printed with the
/// figures. `AUV_MODELS=a,b` runs only those models.
#[test]
#[ignore = "the full evaluations take minutes: run with --run-ignored only"]
fn full_published_evaluations_come_out_identical_without_libtorch() {
    let only = std::env::var("AUV_MODELS").ok();
    let mut unexplained = Vec::new();
    let dirs = models_with("published.json");
    for dir in &dirs {
        let name = dir.file_name().unwrap().to_string_lossy().to_string();
        if only
            .as_ref()
            .is_some_and(|o| !o.split(',').any(|m| m == name))
        {
            continue;
        }
        let p: Published =
            serde_json::from_str(&std::fs::read_to_string(dir.join("published.json")).unwrap())
                .unwrap();
        let episodes = p.summary["episodes"].as_u64().expect("summary.episodes");
        let (summary, _) = eval_without_libtorch(dir, &p, episodes);
        let got = serde_json::to_value(&summary).unwrap();
        let fields = summary_differences(&got, &p.summary);
        if fields.is_empty() {
            eprintln!("{name}: the same");
            continue;
        }
        if p.sampled() {
            // Sampled actions have no argmax flips to explain a difference with.
            unexplained.push(format!("{name} (sampled): {}", fields.join(", ")));
            continue;
        }
        let (decisions, gaps) = flipped_decisions(dir, &p, episodes);
        let line = format!(
            "{name}: {}; {} of {decisions} decisions flipped (top-two gaps {gaps:?})",
            fields.join(", "),
            gaps.len()
        );
        eprintln!("{line}");
        if gaps.is_empty() || gaps.iter().any(|&g| g > 1e-6) {
            unexplained.push(line);
        }
    }
    assert!(unexplained.is_empty(), "{unexplained:#?}");
}

/// The shipped models written before format 2 are checkpoint format 1 (flat world keys). They
/// load as format 2, with each flat key read as its `world` key, and a checkpoint written now
/// is format 2.
#[test]
fn format_1_checkpoints_load_with_their_world_nested() {
    use auv_agents::checkpoint::{self, Kind};
    let mut format_1 = 0;
    for entry in std::fs::read_dir(models_dir()).unwrap() {
        let dir = entry.unwrap().path();
        let text = std::fs::read_to_string(dir.join("meta.json")).unwrap();
        let v1: serde_json::Value = serde_json::from_str(&text).unwrap();
        if v1["version"] != 1 {
            assert_eq!(
                v1["version"],
                checkpoint::FORMAT_VERSION,
                "{}",
                dir.display()
            );
            continue;
        }
        format_1 += 1;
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
    assert!(
        format_1 >= 20,
        "only {format_1} format-1 models were checked"
    );
}
