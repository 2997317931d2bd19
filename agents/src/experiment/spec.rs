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
    #[serde(default, rename = "curve")]
    pub curves: Vec<CurveSpec>,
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

/// The sonar of an evaluation: `"ideal"`, `"realistic"`, or its parameters as a table of
/// [`SonarConfig`]'s fields (`{ noise_std = 0.2, detection_probability = 0.9, occlusion = true }`;
/// fields not given keep the ideal sonar's values).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub enum SonarCondition {
    /// The default sonar: exact positions, every obstacle in range detected.
    #[default]
    Ideal,
    /// `SonarConfig::realistic()`: σ = 0.1 m noise, detection probability 0.95, occlusion.
    Realistic,
    /// A sonar given by its parameters.
    Custom(SonarConfig),
}

impl SonarCondition {
    /// The label of this sonar in tables and `eval.json`.
    pub fn name(&self) -> String {
        match self {
            Self::Ideal => "ideal".into(),
            Self::Realistic => "realistic".into(),
            Self::Custom(c) => {
                let mut s = format!(
                    "σ {} m, detection {}, {}",
                    c.noise_std,
                    c.detection_probability,
                    if c.occlusion {
                        "occlusion"
                    } else {
                        "no occlusion"
                    }
                );
                if c.occlusion && !c.overlaps_occlude {
                    s.push_str(" (overlaps seen)");
                }
                let d = SonarConfig::default();
                if c.range != d.range {
                    s.push_str(&format!(", range {} m", c.range));
                }
                if let Some(a) = c.fov_half_angle_deg {
                    s.push_str(&format!(", field of view ±{a}°"));
                }
                s
            }
        }
    }

    /// The sonar this condition stands for.
    pub fn config(&self) -> SonarConfig {
        match self {
            Self::Ideal => SonarConfig::default(),
            Self::Realistic => SonarConfig::realistic(),
            Self::Custom(c) => *c,
        }
    }

    /// Explicit both ways: a checkpoint trained with the realistic sonar still meets the ideal
    /// one when the condition says so.
    pub(super) fn apply(&self, sim: &mut SimConfig) {
        sim.sonar = self.config();
    }
}

/// `"ideal"` and `"realistic"` serialise as before (the step hashes of existing evaluations
/// do not move); a custom sonar as the table of its fields.
impl Serialize for SonarCondition {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            Self::Ideal => s.serialize_str("ideal"),
            Self::Realistic => s.serialize_str("realistic"),
            Self::Custom(c) => c.serialize(s),
        }
    }
}

impl<'de> Deserialize<'de> for SonarCondition {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = SonarCondition;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str(
                    "\"ideal\", \"realistic\" or a table of sonar parameters (range, \
                     fov_half_angle_deg, noise_std, detection_probability, occlusion, \
                     overlaps_occlude)",
                )
            }
            fn visit_str<E: serde::de::Error>(
                self,
                v: &str,
            ) -> std::result::Result<Self::Value, E> {
                match v {
                    "ideal" => Ok(SonarCondition::Ideal),
                    "realistic" => Ok(SonarCondition::Realistic),
                    _ => Err(E::invalid_value(serde::de::Unexpected::Str(v), &self)),
                }
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                map: A,
            ) -> std::result::Result<Self::Value, A::Error> {
                SonarConfig::deserialize(serde::de::value::MapAccessDeserializer::new(map))
                    .map(SonarCondition::Custom)
            }
        }
        d.deserialize_any(V)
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
    /// ...or a checkpoint directory (e.g. a shipped model)...
    pub checkpoint: Option<String>,
    /// ...or several checkpoints (e.g. one per training seed), pooled into one row as a
    /// run's seeds are.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub checkpoints: Vec<String>,
    /// Default: the run's scene, else `defaults.scene`.
    pub scene: Option<String>,
    pub episodes: Option<u64>,
    /// Episodes of this row at `--smoke`, in place of `[smoke] eval_episodes`: for a row whose
    /// policy is slow (cpm-lookahead plans an A* every step).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub smoke_episodes: Option<u64>,
    pub seed: Option<u64>,
    #[serde(default)]
    pub sonar: SonarCondition,
    /// One evaluation row per sonar, in this order, in place of `sonar` (a sweep).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sonars: Vec<SonarCondition>,
    /// The CPM's velocity estimate for this evaluation (`paper`, `filtered`, ...), over the
    /// checkpoint's own. Default: the checkpoint's, or the paper's for a scripted policy.
    pub cpm_tracker: Option<Tracker>,
    /// The tracker's coasting tracks in the action-conditioned CPM (`--cpm-coasting`).
    #[serde(default)]
    pub cpm_coasting: bool,
    /// The action-conditioned CPM's contact guard (`--cpm-guard STEPS,MARGIN`), as
    /// `{ steps = 2, margin = 0.2 }`, over the checkpoint's own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpm_guard: Option<auv_plugins::cpm::Guard>,
    /// What the shield allows when no move clears its threshold (`--shield-fallback`: `inside`
    /// or `best`), over the checkpoint's own. Only for rows whose world has a shield.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shield_fallback: Option<auv_plugins::observation::ShieldFallback>,
    /// The shield threshold (`--shield-g`): mask at worst G <= this fraction of G_max. For
    /// `policy = "shield-greedy"`, or over a run's or checkpoint's own shield.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shield_g: Option<f64>,
    #[serde(default)]
    pub stochastic: bool,
    pub envs: Option<usize>,
}

/// The sonar parameter a [`CurveSpec`] varies.
pub use auv_plugins::sonar::SonarParam;

/// A robustness figure: success and collision rate of every evaluation row whose sonar differs
/// from `sonar` only in `x`, one line per row label, against `x`, with Wilson 95 % intervals.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CurveSpec {
    pub name: String,
    /// The sonar parameter on the x axis.
    pub x: SonarParam,
    /// The other sonar parameters (its own value of `x` is ignored); default: the ideal sonar's.
    #[serde(default)]
    pub sonar: SonarConfig,
    /// Only rows on this scene (default: every row that matches).
    pub scene: Option<String>,
}

impl CurveSpec {
    /// The sonar parameters held fixed along the curve, for its title.
    pub fn fixed_label(&self) -> String {
        let varied = match self.x {
            SonarParam::NoiseStd => "σ ",
            SonarParam::DetectionProbability => "detection ",
        };
        SonarCondition::Custom(self.sonar)
            .name()
            .split(", ")
            .filter(|part| !part.starts_with(varied))
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// Whether a row with sonar `c` lies on this curve.
    pub fn holds(&self, c: &SonarConfig) -> bool {
        self.x.with(c, 0.0) == self.x.with(&self.sonar, 0.0)
    }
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
        let mut spec: ExperimentFile = toml::from_str(text).map_err(|e| ExperimentError::File {
            file: fname.clone(),
            msg: e.to_string().trim_end().to_string(),
        })?;
        spec.evals = expand_sonars(spec.evals).map_err(|msg| ExperimentError::File {
            file: fname.clone(),
            msg,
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
        let mut v = self.protocol().with_sets(&r.set);
        if smoke {
            if let Some(extra) = self.spec.smoke.as_ref().and_then(|s| s.set.get(&r.algo)) {
                v.extend(extra.iter().cloned());
            }
        }
        v
    }

    pub(super) fn eval_episodes(&self, e: &EvalSpec, smoke: bool) -> u64 {
        if smoke {
            let file = self.spec.smoke.as_ref().and_then(|s| s.eval_episodes);
            if let Some(n) = e.smoke_episodes.or(file) {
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
            .or_else(|| (!e.checkpoints.is_empty()).then(|| e.checkpoints.join(", ")))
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
                .count()
                + usize::from(!e.checkpoints.is_empty());
            if given != 1 {
                return Err(self.err(format!(
                    "{at}: give exactly one of `run`, `policy`, `checkpoint`, `checkpoints`"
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
            let loaded = load_scene(&scene).map_err(|m| self.err(format!("{at}.scene: {m}")))?;
            if let Some(g) = e.shield_g {
                match e.policy.as_deref() {
                    Some("shield-greedy") => {
                        let mut sim = SimConfig::new(loaded);
                        sim.obs.shield = true;
                        sim.obs.shield_g = Some(g);
                        // Below -1 the threshold is valid only with the row's guard below the
                        // floor.
                        sim.cpm.guard = e.cpm_guard;
                        sim.validate()
                            .map_err(|m| self.err(format!("{at}.shield_g: {m}")))?;
                    }
                    Some(_) => {
                        return Err(self.err(format!(
                            "{at}.shield_g: among the scripted policies only `shield-greedy` reads the shield (or give a run or checkpoint with a shield)"
                        )))
                    }
                    // A run's or checkpoint's world is checked when the step runs.
                    None if (-2.0..=1.0).contains(&g) => {}
                    None => {
                        return Err(self.err(format!(
                            "{at}.shield_g = {g}: must lie in [-2, 1] (a fraction of G_max)"
                        )))
                    }
                }
            }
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
            e.sonar
                .config()
                .validate()
                .map_err(|m| self.err(format!("{at}.sonar: {m}")))?;
        }
        let mut curve_names = Vec::new();
        for (i, c) in s.curves.iter().enumerate() {
            let at = format!("curve[{i}] (`{}`)", c.name);
            if c.name.is_empty() || curve_names.contains(&&c.name) {
                return Err(self.err(format!("{at}.name: must be non-empty and unique")));
            }
            curve_names.push(&c.name);
            c.sonar
                .validate()
                .map_err(|m| self.err(format!("{at}.sonar: {m}")))?;
            let points = s
                .evals
                .iter()
                .filter(|e| {
                    c.holds(&e.sonar.config())
                        && c.scene
                            .as_ref()
                            .is_none_or(|sc| self.eval_scene(e).as_ref() == Some(sc))
                })
                .count();
            if points == 0 {
                return Err(self.err(format!(
                    "{at}: no [[eval]] row has this sonar (apart from `{}`)",
                    serde_json::to_value(c.x)
                        .ok()
                        .and_then(|v| v.as_str().map(str::to_string))
                        .unwrap_or_default()
                )));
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
            r.sonar
                .config()
                .validate()
                .map_err(|m| self.err(format!("reference[{i}] (`{}`).sonar: {m}", r.name)))?;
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

/// Each row with a `sonars` list becomes one row per sonar, in place.
fn expand_sonars(evals: Vec<EvalSpec>) -> Result<Vec<EvalSpec>, String> {
    let mut out = Vec::with_capacity(evals.len());
    for (i, e) in evals.into_iter().enumerate() {
        if e.sonars.is_empty() {
            out.push(e);
            continue;
        }
        if e.sonar != SonarCondition::default() {
            return Err(format!(
                "eval[{i}] (`{}`): give `sonar` or `sonars`, not both",
                Experiment::eval_label(&e)
            ));
        }
        for s in &e.sonars {
            out.push(EvalSpec {
                sonar: *s,
                sonars: Vec::new(),
                ..e.clone()
            });
        }
    }
    Ok(out)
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
        let c = SonarConfig {
            noise_std: 0.2,
            ..SonarConfig::default()
        };
        SonarCondition::Custom(c).apply(&mut sim);
        assert_eq!(sim.sonar, c);
    }

    /// The named sonars serialise as before (what the step hashes of the shipped files cover);
    /// a custom one as its parameters, which read back to the same sonar.
    #[test]
    fn sonar_conditions_serialise_by_name_or_by_parameters() {
        let json = |c: &SonarCondition| serde_json::to_value(c).unwrap();
        assert_eq!(json(&SonarCondition::Ideal), serde_json::json!("ideal"));
        assert_eq!(
            json(&SonarCondition::Realistic),
            serde_json::json!("realistic")
        );
        #[derive(Deserialize)]
        struct T {
            sonar: SonarCondition,
        }
        let t: T = toml::from_str("sonar = { noise_std = 0.3, occlusion = true }").unwrap();
        let want = SonarConfig {
            noise_std: 0.3,
            occlusion: true,
            ..SonarConfig::default()
        };
        assert_eq!(t.sonar, SonarCondition::Custom(want));
        assert_eq!(t.sonar.name(), "σ 0.3 m, detection 1, occlusion");
        let back: SonarCondition = serde_json::from_value(json(&t.sonar)).unwrap();
        assert_eq!(back, t.sonar);
        let t: T = toml::from_str("sonar = \"realistic\"").unwrap();
        assert_eq!(t.sonar, SonarCondition::Realistic);
    }

    #[test]
    fn a_curve_holds_the_rows_that_differ_only_in_its_parameter() {
        let c = CurveSpec {
            name: "n".into(),
            x: SonarParam::NoiseStd,
            sonar: SonarConfig::realistic(),
            scene: None,
        };
        let with = |n: f64, p: f64| SonarConfig {
            noise_std: n,
            detection_probability: p,
            ..SonarConfig::realistic()
        };
        assert!(c.holds(&with(0.3, 0.95)));
        assert!(c.holds(&with(0.0, 0.95)));
        assert!(!c.holds(&with(0.1, 0.9)));
        assert!(!c.holds(&SonarConfig::default()));
        assert_eq!(c.fixed_label(), "detection 0.95, occlusion");
    }
}
