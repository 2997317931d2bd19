//! The experiment file: its types, loading and every check that needs no training.

use super::{io, ExperimentError, Result, DEFAULT_EVAL_SEED};
use crate::algo::AlgoConfig;
use crate::config::{is_baseline_algo, ALGOS, BASELINE_ALGOS};
use crate::error::AgentError;
use crate::run::load_scene;
use auv_bridge::eval::PolicyName;
use auv_bridge::SimConfig;
use auv_plugins::cpm::Tracker;
use auv_plugins::sonar::SonarConfig;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentFile {
    /// Output directory name; defaults to the file stem.
    pub name: Option<String>,
    #[serde(default)]
    pub description: String,
    #[serde(default)]
    pub defaults: Defaults,
    #[serde(default, rename = "run")]
    pub runs: Vec<RunSpec>,
    #[serde(default, rename = "eval")]
    pub evals: Vec<EvalSpec>,
    #[serde(default, rename = "plot")]
    pub plots: Vec<PlotSpec>,
    #[serde(default, rename = "path")]
    pub paths: Vec<PathSpec>,
    #[serde(default)]
    pub report: ReportSpec,
    pub smoke: Option<SmokeSpec>,
    /// Published figures shown beside ours (typed in from the paper, never computed).
    #[serde(default, rename = "reference")]
    pub references: Vec<ReferenceSpec>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceSpec {
    pub name: String,
    pub scene: String,
    #[serde(default)]
    pub sonar: SonarCondition,
    pub success_rate: f64,
    pub avg_steps: Option<f64>,
    pub episodes: Option<u64>,
    /// Where the figure comes from, e.g. "paper, Table 2".
    pub source: String,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Defaults {
    /// `paper`: every run trains in the paper's one fixed scene and every evaluation runs in
    /// it with sampled actions (`auv_bridge::eval::Protocol`); unset: the held-out protocol.
    pub protocol: Option<auv_bridge::eval::Protocol>,
    pub scene: Option<String>,
    pub seeds: Option<Vec<u64>>,
    pub steps: Option<u64>,
    pub eval_episodes: Option<u64>,
    pub eval_seed: Option<u64>,
    pub eval_envs: Option<usize>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    pub name: String,
    pub algo: String,
    pub scene: Option<String>,
    pub seeds: Option<Vec<u64>>,
    pub steps: Option<u64>,
    /// Hyper-parameter overrides, `key=value` as for `auv train --set`.
    #[serde(default)]
    pub set: Vec<String>,
    /// Initialise from another run's final checkpoint (transfer learning) or a checkpoint.
    pub init: Option<InitSpec>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitSpec {
    /// A run of this experiment, or of `experiment` (a sibling file) when given.
    pub run: Option<String>,
    pub experiment: Option<String>,
    /// The training seed of that run to start from (default: the same seed as this run).
    pub seed: Option<u64>,
    /// A checkpoint directory instead of a run.
    pub checkpoint: Option<String>,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SonarCondition {
    /// The default sonar: exact positions, every obstacle in range detected.
    #[default]
    Ideal,
    /// `SonarConfig::realistic()`: σ = 0.1 m noise, detection probability 0.95, occlusion.
    Realistic,
}

impl SonarCondition {
    pub(super) fn name(self) -> &'static str {
        match self {
            Self::Ideal => "ideal",
            Self::Realistic => "realistic",
        }
    }
    /// Explicit both ways: a checkpoint trained with the realistic sonar still meets the ideal
    /// one when the condition says so.
    pub(super) fn apply(self, sim: &mut SimConfig) {
        sim.sonar = match self {
            Self::Ideal => SonarConfig::default(),
            Self::Realistic => SonarConfig::realistic(),
        };
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSpec {
    /// Row label (default: the run, policy or checkpoint).
    pub name: Option<String>,
    /// Exactly one of: a run of this experiment (every training seed is evaluated)...
    pub run: Option<String>,
    /// ...a scripted policy (greedy, cpm-greedy, random, shield-greedy, cpm-lookahead,
    /// oracle)...
    pub policy: Option<String>,
    /// ...or a checkpoint directory (e.g. a shipped model).
    pub checkpoint: Option<String>,
    /// Default: the run's scene, else `defaults.scene`.
    pub scene: Option<String>,
    pub episodes: Option<u64>,
    pub seed: Option<u64>,
    #[serde(default)]
    pub sonar: SonarCondition,
    /// The CPM's velocity estimate for this evaluation (`paper`, `filtered`, ...), over the
    /// checkpoint's own. Default: the checkpoint's, or the paper's for a scripted policy.
    pub cpm_tracker: Option<Tracker>,
    #[serde(default)]
    pub stochastic: bool,
    pub envs: Option<usize>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlotSpec {
    pub name: String,
    /// Runs overlaid (one training seed each).
    pub runs: Vec<String>,
    /// Training seed to overlay (default: each run's first seed).
    pub seed: Option<u64>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PathSpec {
    pub name: String,
    /// A run (its first training seed's final checkpoint, or `train_seed`) or a scripted policy.
    pub run: Option<String>,
    pub policy: Option<String>,
    pub train_seed: Option<u64>,
    pub scene: Option<String>,
    /// Evaluation base seed and episode index of the episode drawn.
    pub seed: Option<u64>,
    #[serde(default)]
    pub episode: u64,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReportSpec {
    /// Training success rates (over the last 100 training episodes) for steps-to-threshold.
    #[serde(default)]
    pub thresholds: Vec<f64>,
}

/// The tiny-budget version run by `--smoke` and CI.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SmokeSpec {
    pub steps: Option<u64>,
    pub seeds: Option<Vec<u64>>,
    pub eval_episodes: Option<u64>,
    /// Extra overrides per algorithm, appended after each run's own.
    #[serde(default)]
    pub set: BTreeMap<String, Vec<String>>,
}

/// An experiment file, parsed and checked.
#[derive(Debug, Clone)]
pub struct Experiment {
    pub name: String,
    pub file: PathBuf,
    /// Relative paths in the file (checkpoints) resolve against this directory.
    pub base_dir: PathBuf,
    pub spec: ExperimentFile,
    /// A budget given on the command line ([`Experiment::with_budget`]), also applied to the
    /// experiments this one takes checkpoints from.
    pub budget: Option<SmokeSpec>,
}

/// The directory shipped experiment files live in: `./experiments` if present, else the
/// workspace's.
pub fn default_dir() -> PathBuf {
    let local = PathBuf::from("experiments");
    if local.is_dir() {
        return local;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../experiments")
}

/// `NAME` (looked up in `dir`) or a path to a `.toml` file.
pub fn find(name_or_path: &str, dir: &Path) -> Result<PathBuf> {
    let p = PathBuf::from(name_or_path);
    if p.is_file() {
        return Ok(p);
    }
    let named = dir.join(format!("{name_or_path}.toml"));
    if named.is_file() {
        return Ok(named);
    }
    let known = match list(dir) {
        Ok(l) => l.into_iter().map(|(n, _)| n).collect::<Vec<_>>().join(", "),
        Err(e) => format!("none listed: {e}"),
    };
    Err(ExperimentError::File {
        file: name_or_path.to_string(),
        msg: format!(
            "no such experiment file (looked for {}; known: {known})",
            named.display()
        ),
    })
}

/// The experiments in `dir`: (name, description), sorted.
pub fn list(dir: &Path) -> Result<Vec<(String, String)>> {
    let mut out = Vec::new();
    let rd = std::fs::read_dir(dir).map_err(|e| io(dir, e))?;
    for entry in rd {
        let p = entry.map_err(|e| io(dir, e))?.path();
        if p.extension().is_some_and(|e| e == "toml") {
            // One broken file should not hide the others.
            match Experiment::load(&p) {
                Ok(e) => out.push((e.name, e.spec.description)),
                Err(err) => out.push((
                    p.file_stem()
                        .map(|s| s.to_string_lossy().into_owned())
                        .unwrap_or_default(),
                    format!("(invalid: {err})"),
                )),
            }
        }
    }
    out.sort();
    Ok(out)
}

impl Experiment {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| ExperimentError::File {
            file: path.display().to_string(),
            msg: e.to_string(),
        })?;
        // The directory above the file's folder (`experiments/`): the repository.
        let canonical = path.canonicalize().map_err(|e| io(path, e))?;
        let base = canonical
            .parent()
            .and_then(Path::parent)
            .map_or_else(|| PathBuf::from("."), Path::to_path_buf);
        Self::parse(&text, path, &base)
    }

    /// Parses and checks `text` as if read from `file`.
    pub fn parse(text: &str, file: &Path, base_dir: &Path) -> Result<Self> {
        let fname = file.display().to_string();
        let spec: ExperimentFile = toml::from_str(text).map_err(|e| ExperimentError::File {
            file: fname.clone(),
            msg: e.to_string().trim_end().to_string(),
        })?;
        let name = spec.name.clone().unwrap_or_else(|| {
            file.file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "experiment".into())
        });
        let e = Self {
            name,
            file: file.to_path_buf(),
            base_dir: base_dir.to_path_buf(),
            spec,
            budget: None,
        };
        e.check()?;
        Ok(e)
    }

    /// Runs under `budget` (its `seeds`, `steps` and `eval_episodes` replace the file's where
    /// given) in place of the file's `[smoke]` section: run it with
    /// [`Options::smoke`](super::Options::smoke) set and an output root of its own. For a
    /// reduced budget that still means something, where the full one does not fit the machine.
    pub fn with_budget(mut self, budget: SmokeSpec) -> Result<Self> {
        if budget.seeds.as_ref().is_some_and(|s| s.is_empty()) {
            return Err(self.err("the budget's seed list is empty".into()).into());
        }
        if budget.steps == Some(0) || budget.eval_episodes == Some(0) {
            return Err(self
                .err("the budget's steps and episodes must be positive".into())
                .into());
        }
        self.spec.smoke = Some(budget.clone());
        self.budget = Some(budget);
        Ok(self)
    }

    pub(super) fn err(&self, msg: String) -> ExperimentError {
        ExperimentError::File {
            file: self.file.display().to_string(),
            msg,
        }
    }

    pub(super) fn run_spec(&self, name: &str) -> Option<&RunSpec> {
        self.spec.runs.iter().find(|r| r.name == name)
    }

    pub(super) fn seeds_of(&self, r: &RunSpec, smoke: bool) -> Vec<u64> {
        let s = self.spec.smoke.as_ref();
        if smoke {
            if let Some(seeds) = s.and_then(|s| s.seeds.clone()) {
                return seeds;
            }
        }
        r.seeds
            .clone()
            .or_else(|| self.spec.defaults.seeds.clone())
            .unwrap_or_else(|| vec![0])
    }

    pub(super) fn steps_of(&self, r: &RunSpec, smoke: bool) -> Option<u64> {
        if smoke {
            if let Some(s) = self.spec.smoke.as_ref().and_then(|s| s.steps) {
                return Some(s);
            }
        }
        r.steps.or(self.spec.defaults.steps)
    }

    pub(super) fn scene_of(&self, r: &RunSpec) -> Option<String> {
        r.scene.clone().or_else(|| self.spec.defaults.scene.clone())
    }

    pub(super) fn protocol(&self) -> auv_bridge::eval::Protocol {
        self.spec.defaults.protocol.unwrap_or_default()
    }

    pub(super) fn sets_of(&self, r: &RunSpec, smoke: bool) -> Vec<String> {
        let mut v: Vec<String> = self
            .protocol()
            .train_sets()
            .iter()
            .map(|s| s.to_string())
            .collect();
        v.extend(r.set.iter().cloned());
        if smoke {
            if let Some(extra) = self.spec.smoke.as_ref().and_then(|s| s.set.get(&r.algo)) {
                v.extend(extra.iter().cloned());
            }
        }
        v
    }

    pub(super) fn eval_episodes(&self, e: &EvalSpec, smoke: bool) -> u64 {
        if smoke {
            if let Some(n) = self.spec.smoke.as_ref().and_then(|s| s.eval_episodes) {
                return n;
            }
        }
        e.episodes
            .or(self.spec.defaults.eval_episodes)
            .unwrap_or(1000)
    }

    pub(super) fn eval_seed(&self, e: &EvalSpec) -> u64 {
        e.seed
            .or(self.spec.defaults.eval_seed)
            .unwrap_or(DEFAULT_EVAL_SEED)
    }

    pub(super) fn eval_scene(&self, e: &EvalSpec) -> Option<String> {
        e.scene.clone().or_else(|| {
            e.run
                .as_deref()
                .and_then(|r| self.run_spec(r))
                .and_then(|r| self.scene_of(r))
                .or_else(|| self.spec.defaults.scene.clone())
        })
    }

    pub(super) fn eval_label(e: &EvalSpec) -> String {
        e.name
            .clone()
            .or_else(|| e.run.clone())
            .or_else(|| e.policy.clone())
            .or_else(|| e.checkpoint.clone())
            .unwrap_or_default()
    }

    pub(super) fn resolve_path(&self, p: &str) -> PathBuf {
        let p = PathBuf::from(p);
        if p.is_absolute() {
            p
        } else {
            self.base_dir.join(p)
        }
    }

    /// Every check that needs no training: names, fields, algorithms, overrides, scenes.
    fn check(&self) -> Result<()> {
        let s = &self.spec;
        if s.runs.is_empty() && s.evals.is_empty() {
            return Err(self.err("the file defines no [[run]] and no [[eval]]".into()));
        }
        let mut names = HashMap::new();
        let mut train_seeds = Vec::new();
        for (i, r) in s.runs.iter().enumerate() {
            let at = format!("run[{i}] (`{}`)", r.name);
            if r.name.is_empty() || r.name.contains(['/', '\\']) || r.name.starts_with('.') {
                return Err(self.err(format!(
                    "{at}.name: must be non-empty, without `/` and not start with `.`"
                )));
            }
            if names.insert(r.name.clone(), i).is_some() {
                return Err(self.err(format!("{at}.name: duplicate run name")));
            }
            for smoke in [false, true] {
                let seeds = self.seeds_of(r, smoke);
                let what = if smoke { "smoke.seeds" } else { "seeds" };
                if seeds.is_empty() {
                    return Err(self.err(format!("{at}.{what}: needs at least one seed")));
                }
                let mut sorted = seeds.clone();
                sorted.sort();
                sorted.dedup();
                if sorted.len() != seeds.len() {
                    return Err(self.err(format!("{at}.{what}: duplicate seed")));
                }
                train_seeds.extend(seeds);
                match self.steps_of(r, smoke) {
                    None | Some(0) => {
                        let what = if smoke { "smoke.steps" } else { "steps" };
                        return Err(self.err(format!(
                            "{at}.{what}: a positive step budget is required (here or in [defaults])"
                        )));
                    }
                    Some(_) => {}
                }
                if !known_algo(&r.algo) {
                    return Err(self.err(format!(
                        "{at}.algo: unknown algorithm `{}` (expected one of {}, {})",
                        r.algo,
                        ALGOS.join(", "),
                        BASELINE_ALGOS.join(", ")
                    )));
                }
                resolve_config(&r.algo, &self.sets_of(r, smoke)).map_err(|e| {
                    let field = if smoke { "set (with smoke.set)" } else { "set" };
                    self.err(format!("{at}.{field}: {e}"))
                })?;
            }
            let scene = self
                .scene_of(r)
                .ok_or_else(|| self.err(format!("{at}.scene: no scene (here or in [defaults])")))?;
            load_scene(&scene).map_err(|e| self.err(format!("{at}.scene: {e}")))?;
            if let Some(init) = &r.init {
                if is_baseline_algo(&r.algo) {
                    return Err(self.err(format!(
                        "{at}.init: {} has no --init (PPO presets only)",
                        r.algo
                    )));
                }
                match (&init.run, &init.checkpoint) {
                    (Some(run), None) => {
                        if init.experiment.is_none() {
                            match names.get(run) {
                                Some(_) if run == &r.name => {
                                    return Err(self.err(format!("{at}.init.run: a run cannot start from itself")));
                                }
                                Some(_) => {}
                                None => {
                                    return Err(self.err(format!(
                                        "{at}.init.run: `{run}` is not a run defined above this one"
                                    )))
                                }
                            }
                        }
                    }
                    (None, Some(_)) if init.experiment.is_none() && init.seed.is_none() => {}
                    _ => {
                        return Err(self.err(format!(
                            "{at}.init: give either `run` (with optional `experiment`, `seed`) or `checkpoint`"
                        )))
                    }
                }
            }
        }
        for (i, e) in s.evals.iter().enumerate() {
            let at = format!("eval[{i}] (`{}`)", Self::eval_label(e));
            let given = [&e.run, &e.policy, &e.checkpoint]
                .iter()
                .filter(|x| x.is_some())
                .count();
            if given != 1 {
                return Err(self.err(format!(
                    "{at}: give exactly one of `run`, `policy`, `checkpoint`"
                )));
            }
            if let Some(run) = &e.run {
                if !names.contains_key(run) {
                    return Err(self.err(format!("{at}.run: no run named `{run}`")));
                }
            }
            if let Some(p) = &e.policy {
                p.parse::<PolicyName>()
                    .map_err(|m| self.err(format!("{at}.policy: {m}")))?;
            }
            let scene = self
                .eval_scene(e)
                .ok_or_else(|| self.err(format!("{at}.scene: no scene (here or in [defaults])")))?;
            load_scene(&scene).map_err(|m| self.err(format!("{at}.scene: {m}")))?;
            for smoke in [false, true] {
                if self.eval_episodes(e, smoke) == 0 {
                    return Err(self.err(format!("{at}.episodes: must be at least 1")));
                }
            }
            let seed = self.eval_seed(e);
            if train_seeds.contains(&seed) {
                return Err(self.err(format!(
                    "{at}.seed: evaluation seed {seed} is also a training seed; keep them disjoint"
                )));
            }
            if e.envs == Some(0) {
                return Err(self.err(format!("{at}.envs: must be at least 1")));
            }
        }
        for (i, p) in s.plots.iter().enumerate() {
            let at = format!("plot[{i}] (`{}`)", p.name);
            if p.runs.is_empty() {
                return Err(self.err(format!("{at}.runs: list at least one run")));
            }
            for r in &p.runs {
                if !names.contains_key(r) {
                    return Err(self.err(format!("{at}.runs: no run named `{r}`")));
                }
            }
        }
        for (i, p) in s.paths.iter().enumerate() {
            let at = format!("path[{i}] (`{}`)", p.name);
            match (&p.run, &p.policy) {
                (Some(r), None) if !names.contains_key(r) => {
                    return Err(self.err(format!("{at}.run: no run named `{r}`")));
                }
                (None, Some(pol)) => {
                    pol.parse::<PolicyName>()
                        .map_err(|m| self.err(format!("{at}.policy: {m}")))?;
                    if p.scene.is_none() && s.defaults.scene.is_none() {
                        return Err(self.err(format!("{at}.scene: a policy path needs a scene")));
                    }
                }
                (Some(_), None) => {}
                _ => return Err(self.err(format!("{at}: give exactly one of `run`, `policy`"))),
            }
        }
        for (i, r) in s.references.iter().enumerate() {
            if !(0.0..=1.0).contains(&r.success_rate) {
                return Err(self.err(format!(
                    "reference[{i}] (`{}`).success_rate: {} must lie in [0, 1]",
                    r.name, r.success_rate
                )));
            }
        }
        for t in &s.report.thresholds {
            if !(0.0..=1.0).contains(t) {
                return Err(self.err(format!("report.thresholds: {t} must lie in [0, 1]")));
            }
        }
        if let Some(sm) = &s.smoke {
            for algo in sm.set.keys() {
                if !s.runs.iter().any(|r| &r.algo == algo) {
                    return Err(self.err(format!(
                        "smoke.set.{algo}: no run uses the algorithm `{algo}`"
                    )));
                }
            }
        }
        Ok(())
    }
}

/// A run's resolved hyper-parameters, as JSON (what the hash covers).
pub(super) fn resolve_config(algo: &str, sets: &[String]) -> Result<serde_json::Value, AgentError> {
    AlgoConfig::resolve(algo, None, sets, None)?.hash_view()
}

fn known_algo(algo: &str) -> bool {
    ALGOS.contains(&algo) || is_baseline_algo(algo)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sonar_conditions_set_the_sonar_both_ways() {
        let mut sim = SimConfig::new(auv_plugins::scene::Scene::load("corridor").unwrap());
        SonarCondition::Realistic.apply(&mut sim);
        assert_eq!(sim.sonar, SonarConfig::realistic());
        SonarCondition::Ideal.apply(&mut sim);
        assert_eq!(sim.sonar, SonarConfig::default());
    }
}
