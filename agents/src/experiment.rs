//! Experiments as data: an `experiments/NAME.toml` file lists training runs, evaluations and
//! figures; [`run`] executes them in order through the library's own train / eval / plot
//! functions and writes, under `OUT/NAME/`:
//!
//! ```text
//! train/RUN-seedS/      one training run (the usual run directory) + step.json
//! eval/EVAL[-seedS]/    eval.json (summary) + step.json
//! plots/PLOT/           figures (PNG + SVG) + step.json
//! experiment.json       every step, its config hash, its result; aggregates over seeds
//! table.md              Table 2 style tables, steps-to-threshold, wall times
//! ```
//!
//! Each step's `step.json` records a hash of everything that determines its output (resolved
//! hyper-parameters, scene, seeds, budget, and the hashes of the steps it reads). A step whose
//! marker says `done` with the same hash, and whose outputs exist, is skipped; a PPO run whose
//! marker says `running` with the same hash resumes from its newest checkpoint; anything else
//! is deleted and rerun.

use crate::baseline;
use crate::checkpoint;
use crate::cli::{self, ConfigArgs, PlotArgs, PlotCommand, PlotPathArgs};
use crate::error::AgentError;
use crate::plot;
use crate::train::{self, load_scene, TrainOptions, TrainReport};
use auv_bridge::env::InProcessEnv;
use auv_bridge::eval::{
    run_episodes, wilson95, EvalSummary, LookaheadPolicy, OraclePolicy, Policy, ScriptedPolicy,
};
use auv_bridge::SimConfig;
use auv_plugins::cpm::Tracker;
use auv_plugins::policy::ScriptedKind;
use auv_plugins::sonar::SonarConfig;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The receding-horizon planner on the CPM's predictions, as an `[[eval]] policy`.
const LOOKAHEAD: &str = "cpm-lookahead";

/// Bump when the meaning of a step's outputs changes, so old outputs are not reused.
pub const STEP_FORMAT: u32 = 1;
pub const DEFAULT_EVAL_SEED: u64 = 1_000_003;

#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    /// A problem in an experiment file: the file, then the field, then what is wrong.
    #[error("{file}: {msg}")]
    File { file: String, msg: String },
    #[error("{step}: {source}")]
    Step {
        step: String,
        #[source]
        source: AgentError,
    },
    #[error(transparent)]
    Agent(#[from] AgentError),
}

pub type Result<T, E = ExperimentError> = std::result::Result<T, E>;

fn io(path: &Path, e: std::io::Error) -> ExperimentError {
    AgentError::io(path, e).into()
}

// ---------------------------------------------------------------------------------------------
// The file format.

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
    fn name(self) -> &'static str {
        match self {
            Self::Ideal => "ideal",
            Self::Realistic => "realistic",
        }
    }
    /// Explicit both ways: a checkpoint trained with the realistic sonar still meets the ideal
    /// one when the condition says so.
    fn apply(self, sim: &mut SimConfig) {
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
    /// ...a scripted policy (greedy, cpm-greedy, random, oracle, cpm-lookahead)...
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
    let known = list(dir)
        .map(|l| l.into_iter().map(|(n, _)| n).collect::<Vec<_>>().join(", "))
        .unwrap_or_default();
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
    for entry in rd.flatten() {
        let p = entry.path();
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
        let base = path
            .canonicalize()
            .ok()
            .and_then(|p| p.parent().and_then(Path::parent).map(Path::to_path_buf))
            .unwrap_or_else(|| PathBuf::from("."));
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
    /// given) in place of the file's `[smoke]` section: run it with [`Options::smoke`] set and
    /// an output root of its own. For a reduced budget that still means something, where the
    /// full one does not fit the machine.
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

    fn err(&self, msg: String) -> ExperimentError {
        ExperimentError::File {
            file: self.file.display().to_string(),
            msg,
        }
    }

    fn run_spec(&self, name: &str) -> Option<&RunSpec> {
        self.spec.runs.iter().find(|r| r.name == name)
    }

    fn seeds_of(&self, r: &RunSpec, smoke: bool) -> Vec<u64> {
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

    fn steps_of(&self, r: &RunSpec, smoke: bool) -> Option<u64> {
        if smoke {
            if let Some(s) = self.spec.smoke.as_ref().and_then(|s| s.steps) {
                return Some(s);
            }
        }
        r.steps.or(self.spec.defaults.steps)
    }

    fn scene_of(&self, r: &RunSpec) -> Option<String> {
        r.scene.clone().or_else(|| self.spec.defaults.scene.clone())
    }

    fn sets_of(&self, r: &RunSpec, smoke: bool) -> Vec<String> {
        let mut v = r.set.clone();
        if smoke {
            if let Some(extra) = self.spec.smoke.as_ref().and_then(|s| s.set.get(&r.algo)) {
                v.extend(extra.iter().cloned());
            }
        }
        v
    }

    fn eval_episodes(&self, e: &EvalSpec, smoke: bool) -> u64 {
        if smoke {
            if let Some(n) = self.spec.smoke.as_ref().and_then(|s| s.eval_episodes) {
                return n;
            }
        }
        e.episodes
            .or(self.spec.defaults.eval_episodes)
            .unwrap_or(1000)
    }

    fn eval_seed(&self, e: &EvalSpec) -> u64 {
        e.seed
            .or(self.spec.defaults.eval_seed)
            .unwrap_or(DEFAULT_EVAL_SEED)
    }

    fn eval_scene(&self, e: &EvalSpec) -> Option<String> {
        e.scene.clone().or_else(|| {
            e.run
                .as_deref()
                .and_then(|r| self.run_spec(r))
                .and_then(|r| self.scene_of(r))
                .or_else(|| self.spec.defaults.scene.clone())
        })
    }

    fn eval_label(e: &EvalSpec) -> String {
        e.name
            .clone()
            .or_else(|| e.run.clone())
            .or_else(|| e.policy.clone())
            .or_else(|| e.checkpoint.clone())
            .unwrap_or_default()
    }

    fn resolve_path(&self, p: &str) -> PathBuf {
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
                        crate::config::ALGOS.join(", "),
                        baseline::ALGOS.join(", ")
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
                if baseline::is_baseline_algo(&r.algo) {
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
                if p != "oracle" && p != LOOKAHEAD {
                    p.parse::<ScriptedKind>().map_err(|m| {
                        self.err(format!("{at}.policy: {m}, oracle or {LOOKAHEAD}"))
                    })?;
                }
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
                    pol.parse::<ScriptedKind>()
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
fn resolve_config(algo: &str, sets: &[String]) -> Result<serde_json::Value, AgentError> {
    let json =
        |v: serde_json::Result<serde_json::Value>| v.map_err(|e| AgentError::Other(e.to_string()));
    match algo {
        "dqn" | "dqn+" => {
            let c = baseline::apply_overrides(&baseline::dqn_preset(algo)?, None, sets)?;
            c.validate()?;
            json(serde_json::to_value(c))
        }
        "trpo" | "trpo+" => {
            let c = baseline::apply_overrides(&baseline::trpo_preset(algo)?, None, sets)?;
            c.validate()?;
            json(serde_json::to_value(c))
        }
        _ => {
            let args = ConfigArgs {
                algo: algo.to_string(),
                config: None,
                set: sets.to_vec(),
                envs: None,
            };
            json(serde_json::to_value(args.resolve()?))
        }
    }
}

fn known_algo(algo: &str) -> bool {
    crate::config::ALGOS.contains(&algo) || baseline::is_baseline_algo(algo)
}

/// FNV-1a over canonical JSON (serde_json maps are sorted): stable across builds and
/// platforms, unlike `std`'s hasher.
pub fn config_hash(v: &serde_json::Value) -> String {
    let text = serde_json::to_string(v).unwrap_or_default();
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

// ---------------------------------------------------------------------------------------------
// The plan: the steps an experiment consists of.

#[derive(Debug, Clone)]
pub enum StepKind {
    Train {
        run: String,
        algo: String,
        scene: String,
        seed: u64,
        steps: u64,
        sets: Vec<String>,
        init: Option<PathBuf>,
    },
    Eval {
        row: usize,
        label: String,
        source: EvalSource,
        scene: String,
        episodes: u64,
        seed: u64,
        sonar: SonarCondition,
        cpm_tracker: Option<Tracker>,
        stochastic: bool,
        envs: usize,
        train_seed: Option<u64>,
    },
    Plot {
        name: String,
        runs: Vec<PathBuf>,
    },
    Path {
        name: String,
        checkpoint: Option<PathBuf>,
        policy: Option<String>,
        scene: Option<String>,
        seed: u64,
        episode: u64,
    },
}

#[derive(Debug, Clone, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalSource {
    Run(PathBuf),
    Policy(String),
    Checkpoint(PathBuf),
}

#[derive(Debug, Clone)]
pub struct Step {
    /// `EXPERIMENT/KIND/NAME`, unique across the plan.
    pub id: String,
    pub dir: PathBuf,
    pub hash: String,
    /// What the hash covers, recorded in step.json.
    pub identity: serde_json::Value,
    pub kind: StepKind,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StepStatus {
    /// Outputs exist with a matching hash.
    Skipped,
    Ran,
    /// A PPO run continued from its newest checkpoint.
    Resumed,
    /// Dry run: would run (or resume).
    Pending,
}

#[derive(Debug, Clone)]
pub struct Options {
    /// Root of the outputs; the experiment writes to `out/NAME`.
    pub out: PathBuf,
    pub smoke: bool,
    pub dry_run: bool,
    pub progress: bool,
}

struct Planner<'a> {
    out: &'a Path,
    smoke: bool,
    steps: Vec<Step>,
    /// (experiment, run, seed) -> index of its train step.
    trains: HashMap<(String, String, u64), usize>,
    loaded: HashMap<String, Experiment>,
}

impl Planner<'_> {
    fn exp_dir(&self, exp: &Experiment) -> PathBuf {
        self.out.join(&exp.name)
    }

    fn push(
        &mut self,
        id: String,
        dir: PathBuf,
        identity: serde_json::Value,
        kind: StepKind,
    ) -> usize {
        let identity = serde_json::json!({ "format": STEP_FORMAT, "step": identity });
        let hash = config_hash(&identity);
        self.steps.push(Step {
            id,
            dir,
            hash,
            identity,
            kind,
        });
        self.steps.len() - 1
    }

    /// The train step of (run, seed) in `exp`, planning it (and what it starts from) if needed.
    fn train_step(&mut self, exp: &Experiment, run: &str, seed: u64) -> Result<usize> {
        let key = (exp.name.clone(), run.to_string(), seed);
        if let Some(&i) = self.trains.get(&key) {
            return Ok(i);
        }
        let r = exp
            .run_spec(run)
            .ok_or_else(|| exp.err(format!("no run named `{run}`")))?
            .clone();
        if !exp.seeds_of(&r, self.smoke).contains(&seed) {
            return Err(exp.err(format!(
                "run `{run}` has no training seed {seed}{}",
                if self.smoke {
                    " in its smoke version"
                } else {
                    ""
                }
            )));
        }
        let (init, init_id) = match &r.init {
            None => (None, serde_json::Value::Null),
            Some(InitSpec {
                checkpoint: Some(c),
                ..
            }) => {
                let p = exp.resolve_path(c);
                // The checkpoint's meta pins which model it is; a missing one fails now, not
                // after hours of other steps.
                let d = checkpoint::resolve(&p)
                    .map_err(|e| exp.err(format!("run `{run}`.init.checkpoint: {e}")))?;
                let meta = std::fs::read_to_string(d.join(checkpoint::META)).unwrap_or_default();
                (
                    Some(p.clone()),
                    serde_json::json!({"checkpoint": c, "meta": config_hash(&serde_json::Value::String(meta))}),
                )
            }
            Some(InitSpec {
                run: Some(src),
                experiment,
                seed: src_seed,
                ..
            }) => {
                let src_exp = match experiment {
                    None => exp.clone(),
                    Some(name) => self.sibling(exp, name)?,
                };
                let i = self.train_step(&src_exp, src, src_seed.unwrap_or(seed))?;
                (
                    Some(self.steps[i].dir.join("final")),
                    serde_json::json!({"run": self.steps[i].id, "hash": self.steps[i].hash}),
                )
            }
            Some(_) => return Err(exp.err(format!("run `{run}`.init: incomplete"))),
        };
        let sets = exp.sets_of(&r, self.smoke);
        let scene = exp.scene_of(&r).unwrap_or_default();
        let steps = exp.steps_of(&r, self.smoke).unwrap_or(0);
        let cfg =
            resolve_config(&r.algo, &sets).map_err(|e| exp.err(format!("run `{run}`: {e}")))?;
        let dir_name = format!("{run}-seed{seed}");
        let identity = serde_json::json!({
            "kind": "train", "algo": r.algo, "scene": scene, "seed": seed, "steps": steps,
            "config": cfg, "init": init_id,
        });
        let i = self.push(
            format!("{}/train/{dir_name}", exp.name),
            self.exp_dir(exp).join("train").join(&dir_name),
            identity,
            StepKind::Train {
                run: run.to_string(),
                algo: r.algo.clone(),
                scene,
                seed,
                steps,
                sets,
                init,
            },
        );
        self.trains.insert(key, i);
        Ok(i)
    }

    fn sibling(&mut self, exp: &Experiment, name: &str) -> Result<Experiment> {
        if let Some(e) = self.loaded.get(name) {
            return Ok(e.clone());
        }
        let dir = exp.file.parent().unwrap_or(Path::new("."));
        let path = dir.join(format!("{name}.toml"));
        if !path.is_file() {
            return Err(exp.err(format!(
                "init.experiment: `{name}` not found (looked for {})",
                path.display()
            )));
        }
        let mut e = Experiment::load(&path)?;
        e.base_dir = exp.base_dir.clone();
        if let Some(b) = exp.budget.clone() {
            e = e.with_budget(b)?;
        }
        self.loaded.insert(name.to_string(), e.clone());
        Ok(e)
    }
}

/// The steps of `exp`, in execution order (training first, then evaluations, then figures).
pub fn plan(exp: &Experiment, opts: &Options) -> Result<Vec<Step>> {
    let mut p = Planner {
        out: &opts.out,
        smoke: opts.smoke,
        steps: Vec::new(),
        trains: HashMap::new(),
        loaded: HashMap::new(),
    };
    for r in &exp.spec.runs {
        for seed in exp.seeds_of(r, opts.smoke) {
            p.train_step(exp, &r.name, seed)?;
        }
    }
    let dir = p.exp_dir(exp);
    for (row, e) in exp.spec.evals.iter().enumerate() {
        let label = Experiment::eval_label(e);
        let scene = exp.eval_scene(e).unwrap_or_default();
        let episodes = exp.eval_episodes(e, opts.smoke);
        let seed = exp.eval_seed(e);
        let envs = e
            .envs
            .or(exp.spec.defaults.eval_envs)
            .unwrap_or(8)
            .min(episodes as usize)
            .max(1);
        let mut base = serde_json::json!({
            "kind": "eval", "scene": scene, "episodes": episodes, "seed": seed,
            "sonar": e.sonar, "stochastic": e.stochastic,
        });
        if let Some(t) = e.cpm_tracker {
            // Only when set: the ids of existing evaluations do not move.
            base["cpm_tracker"] = t.spec().into();
        }
        let slug = format!("{row:02}-{}", slug(&label));
        let mut sources = Vec::new();
        if let Some(run) = &e.run {
            for s in run_seeds(exp, run, opts.smoke)? {
                let i = p.train_step(exp, run, s)?;
                let t = &p.steps[i];
                sources.push((
                    Some(s),
                    EvalSource::Run(t.dir.join("final")),
                    serde_json::json!({"run": t.id, "hash": t.hash}),
                ));
            }
        } else if let Some(pol) = &e.policy {
            sources.push((
                None,
                EvalSource::Policy(pol.clone()),
                serde_json::json!({"policy": pol}),
            ));
        } else if let Some(c) = &e.checkpoint {
            let path = exp.resolve_path(c);
            let d = checkpoint::resolve(&path)
                .map_err(|e| exp.err(format!("eval[{row}] (`{label}`).checkpoint: {e}")))?;
            let meta = std::fs::read_to_string(d.join(checkpoint::META)).unwrap_or_default();
            sources.push((
                None,
                EvalSource::Checkpoint(path.clone()),
                serde_json::json!({"checkpoint": c, "meta": config_hash(&serde_json::Value::String(meta))}),
            ));
        }
        for (train_seed, source, src_id) in sources {
            let mut id = base.clone();
            id["source"] = src_id;
            let leaf = match train_seed {
                Some(s) => format!("{slug}-seed{s}"),
                None => slug.clone(),
            };
            p.push(
                format!("{}/eval/{leaf}", exp.name),
                dir.join("eval").join(&leaf),
                id,
                StepKind::Eval {
                    row,
                    label: label.clone(),
                    source,
                    scene: scene.clone(),
                    episodes,
                    seed,
                    sonar: e.sonar,
                    cpm_tracker: e.cpm_tracker,
                    stochastic: e.stochastic,
                    envs,
                    train_seed,
                },
            );
        }
    }
    for pl in &exp.spec.plots {
        let mut runs = Vec::new();
        let mut ids = Vec::new();
        for r in &pl.runs {
            let seed = match pl.seed {
                Some(s) => s,
                None => first_seed(exp, r, opts.smoke)?,
            };
            let i = p.train_step(exp, r, seed)?;
            runs.push(p.steps[i].dir.clone());
            ids.push(serde_json::json!({"run": p.steps[i].id, "hash": p.steps[i].hash}));
        }
        p.push(
            format!("{}/plots/{}", exp.name, pl.name),
            dir.join("plots").join(slug(&pl.name)),
            serde_json::json!({"kind": "plot", "runs": ids}),
            StepKind::Plot {
                name: pl.name.clone(),
                runs,
            },
        );
    }
    for pa in &exp.spec.paths {
        let seed = pa
            .seed
            .unwrap_or(exp.spec.defaults.eval_seed.unwrap_or(DEFAULT_EVAL_SEED));
        let (checkpoint, src_id, scene) = if let Some(r) = &pa.run {
            let ts = match pa.train_seed {
                Some(s) => s,
                None => first_seed(exp, r, opts.smoke)?,
            };
            let i = p.train_step(exp, r, ts)?;
            (
                Some(p.steps[i].dir.join("final")),
                serde_json::json!({"run": p.steps[i].id, "hash": p.steps[i].hash}),
                pa.scene.clone(),
            )
        } else {
            (
                None,
                serde_json::json!({"policy": pa.policy}),
                pa.scene.clone().or_else(|| exp.spec.defaults.scene.clone()),
            )
        };
        p.push(
            format!("{}/plots/{}", exp.name, pa.name),
            dir.join("plots").join(slug(&pa.name)),
            serde_json::json!({"kind": "path", "source": src_id, "scene": scene, "seed": seed, "episode": pa.episode}),
            StepKind::Path {
                name: pa.name.clone(),
                checkpoint,
                policy: pa.policy.clone(),
                scene,
                seed,
                episode: pa.episode,
            },
        );
    }
    // Upstream runs of other experiments were planned on demand; run all training first.
    let (mut train, mut rest): (Vec<_>, Vec<_>) = p
        .steps
        .into_iter()
        .partition(|s| matches!(s.kind, StepKind::Train { .. }));
    order_trains(&mut train);
    train.append(&mut rest);
    Ok(train)
}

/// Train steps that start from another train step must come after it.
fn order_trains(train: &mut Vec<Step>) {
    let mut ordered: Vec<Step> = Vec::with_capacity(train.len());
    let mut pending = std::mem::take(train);
    while !pending.is_empty() {
        let before = pending.len();
        let mut keep = Vec::new();
        for s in pending {
            let needs = s.identity["step"]["init"]["run"]
                .as_str()
                .map(str::to_string);
            match needs {
                Some(id) if !ordered.iter().any(|o| o.id == id) => keep.push(s),
                _ => ordered.push(s),
            }
        }
        pending = keep;
        if pending.len() == before {
            // Cannot happen (init targets are planned first); keep them rather than loop.
            ordered.append(&mut pending);
        }
    }
    *train = ordered;
}

fn run_seeds(exp: &Experiment, run: &str, smoke: bool) -> Result<Vec<u64>> {
    exp.run_spec(run)
        .map(|r| exp.seeds_of(r, smoke))
        .ok_or_else(|| exp.err(format!("no run named `{run}`")))
}

fn first_seed(exp: &Experiment, run: &str, smoke: bool) -> Result<u64> {
    run_seeds(exp, run, smoke)?
        .first()
        .copied()
        .ok_or_else(|| exp.err(format!("run `{run}` has no seeds")))
}

fn slug(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '+' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

// ---------------------------------------------------------------------------------------------
// Execution.

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Marker {
    pub format: u32,
    pub id: String,
    pub hash: String,
    /// `running` or `done`.
    pub status: String,
    pub identity: serde_json::Value,
    pub wall_s: f64,
    pub result: serde_json::Value,
}

const MARKER: &str = "step.json";

fn read_marker(dir: &Path) -> Option<Marker> {
    let text = std::fs::read_to_string(dir.join(MARKER)).ok()?;
    serde_json::from_str(&text).ok()
}

fn write_marker(dir: &Path, m: &Marker) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let p = dir.join(MARKER);
    let tmp = dir.join(format!("{MARKER}.tmp"));
    let text = serde_json::to_string_pretty(m).unwrap_or_default();
    std::fs::write(&tmp, text).map_err(|e| io(&tmp, e))?;
    // Rename so an interrupted write never leaves a half marker.
    std::fs::rename(&tmp, &p).map_err(|e| io(&p, e))
}

fn outputs_exist(step: &Step, m: &Marker) -> bool {
    match &step.kind {
        StepKind::Train { .. } => step.dir.join("final").join(checkpoint::META).is_file(),
        StepKind::Eval { .. } => step.dir.join("eval.json").is_file(),
        StepKind::Plot { .. } | StepKind::Path { .. } => {
            m.result["files"].as_array().is_some_and(|f| {
                !f.is_empty()
                    && f.iter()
                        .all(|p| p.as_str().is_some_and(|p| Path::new(p).is_file()))
            })
        }
    }
}

/// What a step would do now: skip, resume or (re)run.
pub fn status(step: &Step) -> StepStatus {
    match read_marker(&step.dir) {
        Some(m) if m.hash == step.hash && m.status == "done" && outputs_exist(step, &m) => {
            StepStatus::Skipped
        }
        Some(m) if m.hash == step.hash && can_resume(step) && m.status == "running" => {
            StepStatus::Resumed
        }
        _ => StepStatus::Ran,
    }
}

fn can_resume(step: &Step) -> bool {
    match &step.kind {
        StepKind::Train { algo, .. } => {
            // The baselines have no --resume: an interrupted baseline run restarts.
            !baseline::is_baseline_algo(algo) && checkpoint::resolve(&step.dir).is_ok()
        }
        _ => false,
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct StepOutcome {
    pub id: String,
    pub status: StepStatus,
    pub hash: String,
    pub wall_s: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub experiment: String,
    pub file: PathBuf,
    pub out: PathBuf,
    pub smoke: bool,
    pub steps: Vec<StepOutcome>,
    pub wall_s: f64,
}

/// Runs (or, with `dry_run`, lists) every step of `exp`; writes experiment.json and table.md.
pub fn run(exp: &Experiment, opts: &Options) -> Result<RunSummary> {
    let t0 = Instant::now();
    let load_start = loadavg();
    let steps = plan(exp, opts)?;
    let n = steps.len();
    let mut outcomes = Vec::with_capacity(n);
    // Train steps (re)made now: whatever reads them is stale even if its own hash matches.
    let mut refreshed: Vec<String> = Vec::new();
    for (i, step) in steps.iter().enumerate() {
        let mut st = status(step);
        let mut ups = Vec::new();
        upstream_ids(&step.identity, &mut ups);
        if st == StepStatus::Skipped && ups.iter().any(|u| refreshed.contains(u)) {
            st = StepStatus::Ran;
        }
        let verb = match (opts.dry_run, st) {
            (_, StepStatus::Skipped) => "skip",
            (true, StepStatus::Resumed) => "would resume",
            (true, _) => "would run",
            (false, StepStatus::Resumed) => "resume",
            (false, _) => "run",
        };
        if opts.dry_run {
            println!("[{}/{n}] {verb:<12} {} ({})", i + 1, step.id, step.hash);
        } else if opts.progress {
            eprintln!("[{}/{n}] {verb:<6} {} ({})", i + 1, step.id, step.hash);
        }
        if opts.dry_run || st == StepStatus::Skipped {
            if st != StepStatus::Skipped {
                refreshed.push(step.id.clone());
            }
            outcomes.push(StepOutcome {
                id: step.id.clone(),
                status: if opts.dry_run && st != StepStatus::Skipped {
                    StepStatus::Pending
                } else {
                    st
                },
                hash: step.hash.clone(),
                wall_s: 0.0,
            });
            continue;
        }
        let resume = st == StepStatus::Resumed;
        if !resume && step.dir.exists() {
            // Stale or foreign outputs: they were made with another config.
            std::fs::remove_dir_all(&step.dir).map_err(|e| io(&step.dir, e))?;
        }
        let mut marker = Marker {
            format: STEP_FORMAT,
            id: step.id.clone(),
            hash: step.hash.clone(),
            status: "running".into(),
            identity: step.identity.clone(),
            wall_s: 0.0,
            result: serde_json::Value::Null,
        };
        write_marker(&step.dir, &marker)?;
        let ts = Instant::now();
        let result = execute(step, resume, opts).map_err(|source| ExperimentError::Step {
            step: step.id.clone(),
            source,
        })?;
        refreshed.push(step.id.clone());
        marker.status = "done".into();
        marker.wall_s = ts.elapsed().as_secs_f64();
        marker.result = result;
        write_marker(&step.dir, &marker)?;
        outcomes.push(StepOutcome {
            id: step.id.clone(),
            status: st,
            hash: step.hash.clone(),
            wall_s: marker.wall_s,
        });
    }
    let out = opts.out.join(&exp.name);
    let summary = RunSummary {
        experiment: exp.name.clone(),
        file: exp.file.clone(),
        out: out.clone(),
        smoke: opts.smoke,
        steps: outcomes,
        wall_s: t0.elapsed().as_secs_f64(),
    };
    if !opts.dry_run {
        write_report(exp, opts, &steps, &summary, load_start)?;
    }
    Ok(summary)
}

/// The ids of the train steps a step reads (every `"run": ID` in its identity).
fn upstream_ids(v: &serde_json::Value, out: &mut Vec<String>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                match (k.as_str(), x) {
                    ("run", serde_json::Value::String(id)) => out.push(id.clone()),
                    _ => upstream_ids(x, out),
                }
            }
        }
        serde_json::Value::Array(a) => a.iter().for_each(|x| upstream_ids(x, out)),
        _ => {}
    }
}

fn execute(step: &Step, resume: bool, opts: &Options) -> Result<serde_json::Value, AgentError> {
    match &step.kind {
        StepKind::Train {
            algo,
            scene,
            seed,
            steps,
            sets,
            init,
            ..
        } => {
            let topts = TrainOptions {
                scene: scene.clone(),
                seed: *seed,
                out: step.dir.clone(),
                total_steps: *steps,
                resume,
                init: init.clone(),
                progress: opts.progress,
                bus: None,
            };
            let report: TrainReport = if baseline::is_baseline_algo(algo) {
                baseline::train(algo, None, sets, None, &topts)?
            } else {
                let cfg = ConfigArgs {
                    algo: algo.clone(),
                    config: None,
                    set: sets.clone(),
                    envs: None,
                }
                .resolve()?;
                train::train(cfg, &topts)?
            };
            Ok(serde_json::to_value(&report).unwrap_or_default())
        }
        StepKind::Eval {
            label,
            source,
            scene,
            episodes,
            seed,
            sonar,
            cpm_tracker,
            stochastic,
            envs,
            ..
        } => {
            let t = Instant::now();
            let (mut sim, mut policy): (SimConfig, Box<dyn Policy>) = match source {
                EvalSource::Run(ck) | EvalSource::Checkpoint(ck) => {
                    if baseline::is_checkpoint(ck) {
                        let (sim, pol, _, _) = baseline::eval_setup(ck, Some(scene), *stochastic)?;
                        (sim, Box::new(pol))
                    } else {
                        let (sim, pol) =
                            cli::checkpoint_eval_setup(ck, Some(scene), *envs, *stochastic)?;
                        (sim, Box::new(pol))
                    }
                }
                EvalSource::Policy(name) => {
                    let mut sim = SimConfig::new(load_scene(scene)?);
                    sim.cpm.action_conditioned = true;
                    sonar.apply(&mut sim);
                    let pol: Box<dyn Policy> = if name == "oracle" {
                        Box::new(OraclePolicy::new(&sim, *envs))
                    } else if name == LOOKAHEAD {
                        LookaheadPolicy::prepare(&mut sim);
                        Box::new(LookaheadPolicy::new(&sim).map_err(AgentError::Other)?)
                    } else {
                        let kind: ScriptedKind = name.parse().map_err(AgentError::Other)?;
                        Box::new(ScriptedPolicy::new(kind, &sim, *envs).map_err(AgentError::Other)?)
                    };
                    (sim, pol)
                }
            };
            sonar.apply(&mut sim);
            if let Some(t) = cpm_tracker {
                sim.cpm.tracker = *t;
            }
            sim.validate()
                .map_err(|e| AgentError::Other(e.to_string()))?;
            let min_steps = sim.scene.min_steps();
            let mut env = InProcessEnv::new(sim, *envs);
            let bar = if opts.progress {
                let b = indicatif::ProgressBar::new(*episodes);
                b.set_style(
                    indicatif::ProgressStyle::with_template(
                        "{elapsed_precise} [{bar:30}] {pos}/{len} episodes {msg}",
                    )
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
                );
                b.set_message(label.clone());
                b
            } else {
                indicatif::ProgressBar::hidden()
            };
            let results =
                run_episodes(&mut env, policy.as_mut(), *episodes, *seed, |_| bar.inc(1))?;
            bar.finish_and_clear();
            let summary = EvalSummary::from_results(&results, min_steps);
            let value = serde_json::json!({
                "label": label, "scene": scene, "sonar": sonar.name(), "seed": seed,
                "stochastic": stochastic, "wall_s": t.elapsed().as_secs_f64(),
                "source": source, "summary": summary,
            });
            let p = step.dir.join("eval.json");
            std::fs::write(&p, serde_json::to_string_pretty(&value).unwrap_or_default())
                .map_err(|e| AgentError::io(&p, e))?;
            Ok(value)
        }
        StepKind::Plot { runs, .. } => {
            let files = plot::plot_runs(runs, &step.dir)?;
            Ok(serde_json::json!({ "files": files }))
        }
        StepKind::Path {
            name,
            checkpoint,
            policy,
            scene,
            seed,
            episode,
        } => {
            let args = PlotArgs {
                command: Some(PlotCommand::Path(PlotPathArgs {
                    checkpoint: checkpoint.clone(),
                    policy: policy.clone(),
                    record: None,
                    scene: scene.clone(),
                    seed: *seed,
                    episode: *episode,
                    stochastic: false,
                    out: step.dir.clone(),
                    name: slug(name),
                })),
                runs: vec![],
                out: step.dir.clone(),
            };
            let files = cli::plot(&args)?;
            Ok(serde_json::json!({ "files": files }))
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Reports.

fn loadavg() -> Option<String> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
}

/// Mean and sample standard deviation (None for fewer than two values).
pub fn mean_sd(xs: &[f64]) -> (Option<f64>, Option<f64>) {
    if xs.is_empty() {
        return (None, None);
    }
    let n = xs.len() as f64;
    let m = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (Some(m), None);
    }
    let v = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (Some(m), Some(v.sqrt()))
}

/// One row of a Table 2: an evaluation over every training seed of its source.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub label: String,
    pub scene: String,
    pub sonar: String,
    /// Number of evaluated models (training seeds; 1 for a policy or a checkpoint).
    pub models: usize,
    pub episodes_per_model: u64,
    /// Pooled over models.
    pub success: u64,
    pub collision: u64,
    pub out_of_bounds: u64,
    pub time_limit: u64,
    pub episodes: u64,
    /// Wilson 95 % interval of the pooled success rate.
    pub ci95: [f64; 2],
    /// Mean and standard deviation over models.
    pub success_rate_mean: Option<f64>,
    pub success_rate_sd: Option<f64>,
    pub avg_steps_mean: Option<f64>,
    pub avg_steps_sd: Option<f64>,
    pub path_efficiency_mean: Option<f64>,
    pub path_efficiency_sd: Option<f64>,
    /// Models without a single success (excluded from the step means).
    pub models_without_success: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct ThresholdRow {
    pub run: String,
    pub threshold: f64,
    /// First global step whose last-100-episode training success rate reached the threshold,
    /// per seed (None: not within the budget).
    pub per_seed: Vec<(u64, Option<u64>)>,
    pub mean_of_reached: Option<f64>,
    pub budget: u64,
}

fn steps_to_threshold(run_dir: &Path, threshold: f64) -> Option<u64> {
    let text = std::fs::read_to_string(run_dir.join("updates.jsonl")).ok()?;
    text.lines().find_map(|l| {
        let v: serde_json::Value = serde_json::from_str(l).ok()?;
        let sr = v.get("recent_success_rate")?.as_f64()?;
        (sr >= threshold).then(|| v.get("global_step")?.as_u64())?
    })
}

fn fmt_opt(x: Option<f64>, prec: usize) -> String {
    x.map(|v| format!("{v:.prec$}"))
        .unwrap_or_else(|| "–".into())
}

fn fmt_pm(m: Option<f64>, sd: Option<f64>, prec: usize, scale: f64) -> String {
    match (m, sd) {
        (Some(m), Some(s)) => format!("{:.prec$} ± {:.prec$}", m * scale, s * scale),
        (Some(m), None) => format!("{:.prec$}", m * scale),
        _ => "–".into(),
    }
}

fn write_report(
    exp: &Experiment,
    opts: &Options,
    steps: &[Step],
    summary: &RunSummary,
    load_start: Option<String>,
) -> Result<()> {
    let out = opts.out.join(&exp.name);
    std::fs::create_dir_all(&out).map_err(|e| io(&out, e))?;
    let markers: Vec<(&Step, Option<Marker>)> =
        steps.iter().map(|s| (s, read_marker(&s.dir))).collect();

    // Evaluation rows, grouped by (scene, sonar) in file order.
    let mut rows: Vec<Row> = Vec::new();
    for (row_idx, e) in exp.spec.evals.iter().enumerate() {
        let sums: Vec<EvalSummaryLite> = markers
            .iter()
            .filter(|(s, _)| matches!(s.kind, StepKind::Eval { row, .. } if row == row_idx))
            .filter_map(|(_, m)| m.as_ref())
            .filter_map(|m| serde_json::from_value(m.result["summary"].clone()).ok())
            .collect();
        if sums.is_empty() {
            continue;
        }
        let rates: Vec<f64> = sums.iter().map(|s| s.success_rate).collect();
        let avg: Vec<f64> = sums.iter().filter_map(|s| s.avg_steps_success).collect();
        let eff: Vec<f64> = sums.iter().filter_map(|s| s.path_efficiency).collect();
        let sum = |f: fn(&EvalSummaryLite) -> u64| sums.iter().map(f).sum::<u64>();
        let (success, episodes) = (sum(|s| s.success), sum(|s| s.episodes));
        let (rm, rsd) = mean_sd(&rates);
        let (am, asd) = mean_sd(&avg);
        let (em, esd) = mean_sd(&eff);
        rows.push(Row {
            label: Experiment::eval_label(e),
            scene: exp.eval_scene(e).unwrap_or_default(),
            sonar: e.sonar.name().into(),
            models: sums.len(),
            episodes_per_model: sums[0].episodes,
            success,
            collision: sum(|s| s.collision),
            out_of_bounds: sum(|s| s.out_of_bounds),
            time_limit: sum(|s| s.time_limit),
            episodes,
            ci95: wilson95(success, episodes),
            success_rate_mean: rm,
            success_rate_sd: rsd,
            avg_steps_mean: am,
            avg_steps_sd: asd,
            path_efficiency_mean: em,
            path_efficiency_sd: esd,
            models_without_success: sums.iter().filter(|s| s.success == 0).count(),
        });
    }

    // Training runs: wall time and steps-to-threshold.
    let mut train_rows = Vec::new();
    let mut thresholds = Vec::new();
    for r in &exp.spec.runs {
        let mine: Vec<&(&Step, Option<Marker>)> = markers
            .iter()
            .filter(|(s, _)| {
                matches!(&s.kind, StepKind::Train { run, .. } if run == &r.name)
                    && s.id.starts_with(&format!("{}/", exp.name))
            })
            .collect();
        let walls: Vec<f64> = mine
            .iter()
            .filter_map(|(_, m)| m.as_ref()?.result.get("wall_s")?.as_f64())
            .collect();
        let budget = exp.steps_of(r, opts.smoke).unwrap_or(0);
        train_rows.push(serde_json::json!({
            "run": r.name, "algo": r.algo, "scene": exp.scene_of(r), "seeds": exp.seeds_of(r, opts.smoke),
            "steps": budget, "init": r.init, "wall_s_per_seed": walls,
            "dirs": mine.iter().map(|(s, _)| s.dir.clone()).collect::<Vec<_>>(),
        }));
        for &th in &exp.spec.report.thresholds {
            let per_seed: Vec<(u64, Option<u64>)> = mine
                .iter()
                .filter_map(|(s, _)| match &s.kind {
                    StepKind::Train { seed, .. } => Some((*seed, steps_to_threshold(&s.dir, th))),
                    _ => None,
                })
                .collect();
            let reached: Vec<f64> = per_seed
                .iter()
                .filter_map(|(_, x)| x.map(|v| v as f64))
                .collect();
            thresholds.push(ThresholdRow {
                run: r.name.clone(),
                threshold: th,
                per_seed,
                mean_of_reached: mean_sd(&reached).0,
                budget,
            });
        }
    }
    let plots: Vec<serde_json::Value> = markers
        .iter()
        .filter(|(s, _)| matches!(s.kind, StepKind::Plot { .. } | StepKind::Path { .. }))
        .filter_map(|(_, m)| m.as_ref().map(|m| m.result["files"].clone()))
        .collect();
    let machine = serde_json::json!({
        "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        "loadavg_start": load_start, "loadavg_end": loadavg(),
    });
    let doc = serde_json::json!({
        "experiment": exp.name, "description": exp.spec.description, "file": exp.file,
        "smoke": opts.smoke && exp.budget.is_none(), "budget": exp.budget, "wall_s_this_invocation": summary.wall_s, "machine": machine,
        "steps": markers.iter().map(|(s, m)| serde_json::json!({
            "id": s.id, "dir": s.dir, "hash": s.hash,
            "status": m.as_ref().map(|m| m.status.clone()),
            "this_invocation": summary.steps.iter().find(|o| o.id == s.id).map(|o| o.status),
            "wall_s": m.as_ref().map(|m| m.wall_s),
        })).collect::<Vec<_>>(),
        "training": train_rows, "table": rows, "steps_to_threshold": thresholds, "plots": plots,
    });
    let p = out.join("experiment.json");
    std::fs::write(&p, serde_json::to_string_pretty(&doc).unwrap_or_default())
        .map_err(|e| io(&p, e))?;

    let md = markdown(exp, opts, &rows, &train_rows, &thresholds, &plots, &machine);
    let p = out.join("table.md");
    std::fs::write(&p, md).map_err(|e| io(&p, e))
}

#[derive(Debug, Clone, Deserialize)]
struct EvalSummaryLite {
    episodes: u64,
    success: u64,
    collision: u64,
    out_of_bounds: u64,
    time_limit: u64,
    success_rate: f64,
    avg_steps_success: Option<f64>,
    path_efficiency: Option<f64>,
}

fn markdown(
    exp: &Experiment,
    opts: &Options,
    rows: &[Row],
    train_rows: &[serde_json::Value],
    thresholds: &[ThresholdRow],
    plots: &[serde_json::Value],
    machine: &serde_json::Value,
) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    // How the budget reads in the title and in the command line.
    let (title, flags) = match &exp.budget {
        Some(b) => {
            let mut flags = String::new();
            let mut parts = Vec::new();
            if let Some(seeds) = &b.seeds {
                let v: Vec<String> = seeds.iter().map(u64::to_string).collect();
                flags += &format!(" --seeds {}", v.join(","));
                parts.push(format!("seeds {}", v.join(", ")));
            }
            if let Some(n) = b.steps {
                flags += &format!(" --steps {n}");
                parts.push(format!("{n} steps"));
            }
            if let Some(n) = b.eval_episodes {
                flags += &format!(" --eval-episodes {n}");
                parts.push(format!("{n} episodes per evaluation"));
            }
            (format!(" (reduced budget: {})", parts.join(", ")), flags)
        }
        None if opts.smoke => (" (smoke budget)".to_string(), " --smoke".to_string()),
        None => (String::new(), String::new()),
    };
    let _ = writeln!(s, "# {}{title}\n", exp.name);
    if !exp.spec.description.is_empty() {
        let _ = writeln!(s, "{}\n", exp.spec.description.trim());
    }
    let _ = writeln!(
        s,
        "Generated by `auv experiment {}{}` from `{}`. Machine: {} cores, load average {} at the start, {} at the end.\n",
        exp.name,
        flags,
        exp.file.display(),
        machine["cores"],
        machine["loadavg_start"].as_str().unwrap_or("?"),
        machine["loadavg_end"].as_str().unwrap_or("?"),
    );
    let mut groups: Vec<(String, String)> = Vec::new();
    let refs = exp
        .spec
        .references
        .iter()
        .map(|r| (r.scene.clone(), r.sonar.name().to_string()));
    for g in rows
        .iter()
        .map(|r| (r.scene.clone(), r.sonar.clone()))
        .chain(refs)
    {
        if !groups.contains(&g) {
            groups.push(g);
        }
    }
    for (scene, sonar) in &groups {
        let _ = writeln!(s, "## Evaluation: {scene}, {sonar} sonar\n");
        let _ = writeln!(
            s,
            "Success, fail and the outcome split are pooled over the models (one per training seed); \
             the CI is the Wilson 95 % interval of the pooled rate; ± is the standard deviation over models.\n"
        );
        let _ = writeln!(s, "| policy | models × episodes | success | fail | average steps (success) | success rate | 95 % CI | collision | out of bounds | time limit | path efficiency |");
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|");
        for r in rows
            .iter()
            .filter(|r| &r.scene == scene && &r.sonar == sonar)
        {
            let _ = writeln!(
                s,
                "| {} | {} × {} | {} | {} | {}{} | {} % | {:.2}–{:.2} % | {} | {} | {} | {} |",
                r.label,
                r.models,
                r.episodes_per_model,
                r.success,
                r.episodes - r.success,
                fmt_pm(r.avg_steps_mean, r.avg_steps_sd, 1, 1.0),
                if r.models_without_success > 0 && r.models > 1 {
                    format!(
                        " ({} of {} models had no success)",
                        r.models_without_success, r.models
                    )
                } else {
                    String::new()
                },
                fmt_pm(r.success_rate_mean, r.success_rate_sd, 2, 100.0),
                100.0 * r.ci95[0],
                100.0 * r.ci95[1],
                r.collision,
                r.out_of_bounds,
                r.time_limit,
                fmt_pm(r.path_efficiency_mean, r.path_efficiency_sd, 3, 1.0),
            );
        }
        for r in exp
            .spec
            .references
            .iter()
            .filter(|r| &r.scene == scene && r.sonar.name() == sonar)
        {
            let _ = writeln!(
                s,
                "| {} ({}) | {} | – | – | {} | {:.2} % | – | – | – | – | – |",
                r.name,
                r.source,
                r.episodes
                    .map(|n| format!("{n} episodes"))
                    .unwrap_or_else(|| "–".into()),
                fmt_opt(r.avg_steps, 2),
                100.0 * r.success_rate
            );
        }
        let _ = writeln!(s);
    }
    if !thresholds.is_empty() {
        let _ = writeln!(
            s,
            "## Steps to a training success rate (over the last 100 training episodes)\n"
        );
        let _ = writeln!(
            s,
            "| run | threshold | per seed | mean of the seeds that reached it | budget |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|");
        for t in thresholds {
            let per: Vec<String> = t
                .per_seed
                .iter()
                .map(|(seed, x)| {
                    format!(
                        "s{seed}: {}",
                        x.map(|v| v.to_string())
                            .unwrap_or_else(|| "not reached".into())
                    )
                })
                .collect();
            let reached = t.per_seed.iter().filter(|(_, x)| x.is_some()).count();
            let _ = writeln!(
                s,
                "| {} | {:.0} % | {} | {} ({reached} of {}) | {} |",
                t.run,
                100.0 * t.threshold,
                per.join(", "),
                fmt_opt(t.mean_of_reached, 0),
                t.per_seed.len(),
                t.budget
            );
        }
        let _ = writeln!(s);
    }
    if !train_rows.is_empty() {
        let _ = writeln!(s, "## Training runs\n");
        let _ = writeln!(
            s,
            "| run | algo | scene | seeds | steps | init | wall time per seed (s) |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|");
        for t in train_rows {
            let walls: Vec<String> = t["wall_s_per_seed"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|v| v.as_f64())
                        .map(|v| format!("{v:.1}"))
                        .collect()
                })
                .unwrap_or_default();
            let init = match &t["init"] {
                serde_json::Value::Null => "–".to_string(),
                v => {
                    let run = v["run"].as_str().map(|r| match v["experiment"].as_str() {
                        Some(e) => format!("{e}/{r}"),
                        None => r.to_string(),
                    });
                    run.or_else(|| v["checkpoint"].as_str().map(str::to_string))
                        .unwrap_or_default()
                }
            };
            let seeds: Vec<String> = t["seeds"]
                .as_array()
                .map(|a| a.iter().map(|v| v.to_string()).collect())
                .unwrap_or_default();
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} |",
                t["run"].as_str().unwrap_or(""),
                t["algo"].as_str().unwrap_or(""),
                t["scene"].as_str().unwrap_or(""),
                seeds.join(", "),
                t["steps"],
                init,
                walls.join(", ")
            );
        }
        let _ = writeln!(s);
    }
    let files: Vec<String> = plots
        .iter()
        .filter_map(|v| v.as_array())
        .flatten()
        .filter_map(|f| f.as_str())
        .filter(|f| f.ends_with(".png"))
        .map(|f| {
            let rel = Path::new(f)
                .strip_prefix(opts.out.join(&exp.name))
                .map(|p| p.display().to_string())
                .unwrap_or_else(|_| f.to_string());
            format!("- [{rel}]({rel})")
        })
        .collect();
    if !files.is_empty() {
        let _ = writeln!(s, "## Figures\n\n{}\n", files.join("\n"));
    }
    s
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
