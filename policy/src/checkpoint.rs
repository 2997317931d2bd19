//! The checkpoint format of every algorithm: a directory with `model.safetensors` (weights) and
//! `meta.json` (format, configuration, counters). PPO's `meta.json` also holds the normaliser
//! state, and training adds `optimizer.safetensors` (Adam's state). A baseline's `meta.json` has
//! `format = "auv-agents-baseline"` and names the algorithm, so a loader can tell the two apart
//! before parsing either ([`kind`]).
//!
//! Two levels of checking: [`AnyMeta::parse`] checks what building the network needs (format,
//! version, observation layout); [`read_meta`] and [`BaselineMeta::config`] also check that the
//! configuration is valid and that the network fits the observation of its world.

use crate::config::{format1, is_baseline_algo, ConfigError, DqnConfig, PpoConfig, TrpoConfig};
use crate::error::{PolicyError, Result};
use crate::normalize::{RewardScaler, RunningMeanStd};
use auv_plugins::observation::OBS_LAYOUT_VERSION;
use auv_plugins::world::WorldSettings;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const FORMAT: &str = "auv-agents-checkpoint";
pub const FORMAT_VERSION: u32 = 2;
pub const BASELINE_FORMAT: &str = "auv-agents-baseline";
pub const BASELINE_FORMAT_VERSION: u32 = 2;
pub const WEIGHTS: &str = "model.safetensors";
pub const META: &str = "meta.json";

/// `meta.json` of a PPO checkpoint. The counters default to 0: acting needs none of them.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Meta {
    pub format: String,
    pub version: u32,
    pub obs_layout_version: u32,
    pub obs_len: usize,
    #[serde(default)]
    pub scene: String,
    #[serde(default)]
    pub seed: u64,
    pub config: PpoConfig,
    pub obs_norm: Option<RunningMeanStd>,
    /// The observation statistics are fixed (see `PpoConfig::freeze_obs_norm`).
    #[serde(default)]
    pub obs_norm_frozen: bool,
    pub reward_scaler: Option<RewardScaler>,
    #[serde(default)]
    pub global_step: u64,
    #[serde(default)]
    pub updates: u64,
    #[serde(default)]
    pub episodes_started: u64,
    #[serde(default)]
    pub episodes_done: u64,
    /// Wall-clock seconds of training up to this checkpoint (summed over resumes).
    #[serde(default)]
    pub train_seconds: f64,
}

/// `meta.json` of a DQN or TRPO checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BaselineMeta {
    pub format: String,
    pub version: u32,
    pub algo: String,
    pub obs_layout_version: u32,
    pub obs_len: usize,
    #[serde(default)]
    pub scene: String,
    #[serde(default)]
    pub seed: u64,
    /// The algorithm's configuration (`DqnConfig` or `TrpoConfig`; see [`BaselineMeta::config`]).
    #[serde(default)]
    pub config: serde_json::Value,
    #[serde(default)]
    pub global_step: u64,
    #[serde(default)]
    pub updates: u64,
    #[serde(default)]
    pub episodes_done: u64,
    #[serde(default)]
    pub train_seconds: f64,
}

/// A baseline's configuration, as its algorithm's.
#[derive(Debug, Clone, PartialEq)]
pub enum BaselineConfig {
    Dqn(DqnConfig),
    Trpo(TrpoConfig),
}

impl BaselineConfig {
    pub fn world(&self) -> &WorldSettings {
        match self {
            Self::Dqn(c) => &c.world,
            Self::Trpo(c) => &c.world,
        }
    }
}

/// Which learner wrote a checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Ppo,
    Baseline,
}

/// The `meta.json` of either learner.
#[derive(Debug, Clone)]
pub enum AnyMeta {
    Ppo(Box<Meta>),
    Baseline(BaselineMeta),
}

fn bad_meta(path: &Path, msg: impl Into<String>) -> PolicyError {
    PolicyError::Meta {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> PolicyError + '_ {
    move |source| PolicyError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Finds the checkpoint directory: `path` itself, or a run directory's `final/`, or its newest
/// `checkpoints/*`.
pub fn resolve(path: &Path) -> Result<PathBuf> {
    if path.join(META).is_file() {
        return Ok(path.to_path_buf());
    }
    if path.join("final").join(META).is_file() {
        return Ok(path.join("final"));
    }
    if let Some(p) = latest(path)? {
        return Ok(p);
    }
    Err(bad_meta(
        path,
        "not a checkpoint (no meta.json) nor a run directory with one",
    ))
}

/// The newest periodic checkpoint of a run directory.
pub fn latest(run: &Path) -> Result<Option<PathBuf>> {
    let dir = run.join("checkpoints");
    if !dir.is_dir() {
        return Ok(None);
    }
    let mut found = Vec::new();
    for entry in std::fs::read_dir(&dir).map_err(io(&dir))? {
        let p = entry.map_err(io(&dir))?.path();
        if p.join(META).is_file() {
            found.push(p);
        }
    }
    found.sort();
    Ok(found.pop())
}

/// The learner that wrote the checkpoint at `path` (a checkpoint or run directory), from the
/// `format` of its `meta.json`.
pub fn kind(path: &Path) -> Result<Kind> {
    #[derive(Deserialize)]
    struct Format {
        format: String,
    }
    let (p, f): (_, Format) = read_json(&resolve(path)?)?;
    match f.format.as_str() {
        FORMAT => Ok(Kind::Ppo),
        BASELINE_FORMAT => Ok(Kind::Baseline),
        other => Err(bad_meta(&p, format!("unknown format `{other}`"))),
    }
}

fn read_json<T: DeserializeOwned>(dir: &Path) -> Result<(PathBuf, T)> {
    let p = dir.join(META);
    let text = std::fs::read_to_string(&p).map_err(io(&p))?;
    let bad = |e: String| bad_meta(&p, format!("bad meta.json: {e}"));
    let mut v: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    upgrade(&mut v).map_err(|e| bad(e.to_string()))?;
    let v = serde_json::from_value(v).map_err(|e| bad(e.to_string()))?;
    Ok((p, v))
}

/// Version 1 of either format kept the world settings flat in `config`; version 2 nests them
/// under `config.world`. The one migration: v1 is read as the v2 it stands for.
pub fn upgrade(meta: &mut serde_json::Value) -> std::result::Result<(), ConfigError> {
    if meta["version"] != 1 || !matches!(meta["format"].as_str(), Some(FORMAT | BASELINE_FORMAT)) {
        return Ok(());
    }
    if let Some(config) = meta.get_mut("config").and_then(|c| c.as_object_mut()) {
        format1::migrate(config)?;
    }
    meta["version"] = 2.into();
    Ok(())
}

/// The format, version and observation layout a meta.json must name to be read by this build.
fn check_header(
    p: &Path,
    (format, version): (&str, u32),
    (want_format, want_version): (&str, u32),
    obs_layout_version: u32,
) -> Result<()> {
    if format != want_format || version != want_version {
        return Err(bad_meta(
            p,
            format!("format {format} v{version} is not {want_format} v{want_version}"),
        ));
    }
    if obs_layout_version != OBS_LAYOUT_VERSION {
        return Err(bad_meta(
            p,
            format!(
                "observation layout v{obs_layout_version} (this build has v{OBS_LAYOUT_VERSION})"
            ),
        ));
    }
    Ok(())
}

fn parse_meta(dir: &Path) -> Result<(PathBuf, Meta)> {
    let (p, meta): (_, Meta) = read_json(dir)?;
    check_header(
        &p,
        (&meta.format, meta.version),
        (FORMAT, FORMAT_VERSION),
        meta.obs_layout_version,
    )?;
    Ok((p, meta))
}

impl Meta {
    /// The configuration is valid and the network and normaliser fit its observation.
    fn check(&self, p: &Path) -> Result<()> {
        self.config.validate()?;
        if self.obs_len != self.config.world.obs.len() {
            return Err(bad_meta(
                p,
                format!(
                    "obs_len {} does not match the configured observation",
                    self.obs_len
                ),
            ));
        }
        if let Some(n) = &self.obs_norm {
            if n.dim() != self.obs_len || n.var.len() != self.obs_len {
                return Err(bad_meta(p, "observation normaliser has the wrong size"));
            }
        }
        Ok(())
    }
}

/// A PPO checkpoint's `meta.json`, fully checked.
pub fn read_meta(dir: &Path) -> Result<Meta> {
    let (p, meta) = parse_meta(dir)?;
    meta.check(&p)?;
    Ok(meta)
}

/// A baseline checkpoint's `meta.json`: header and algorithm checked (its configuration by
/// [`BaselineMeta::config`]).
pub fn read_baseline_meta(dir: &Path) -> Result<BaselineMeta> {
    let (p, meta): (_, BaselineMeta) = read_json(dir)?;
    check_header(
        &p,
        (&meta.format, meta.version),
        (BASELINE_FORMAT, BASELINE_FORMAT_VERSION),
        meta.obs_layout_version,
    )?;
    if !is_baseline_algo(&meta.algo) {
        return Err(bad_meta(&p, format!("unknown algorithm `{}`", meta.algo)));
    }
    Ok(meta)
}

impl BaselineMeta {
    /// The configuration as its algorithm's, validated, with `obs_len` that of its observation
    /// (`dir` names the checkpoint in errors).
    pub fn config(&self, dir: &Path) -> Result<BaselineConfig> {
        let p = dir.join(META);
        let bad = |e: serde_json::Error| bad_meta(&p, format!("bad config: {e}"));
        let cfg = match self.algo.trim_end_matches('+') {
            "dqn" => {
                let c: DqnConfig = serde_json::from_value(self.config.clone()).map_err(bad)?;
                c.validate()?;
                BaselineConfig::Dqn(c)
            }
            _ => {
                let c: TrpoConfig = serde_json::from_value(self.config.clone()).map_err(bad)?;
                c.validate()?;
                BaselineConfig::Trpo(c)
            }
        };
        let expect = cfg.world().obs.len();
        if expect != self.obs_len {
            return Err(bad_meta(
                &p,
                format!(
                    "obs_len {} does not match the configured observation ({expect})",
                    self.obs_len
                ),
            ));
        }
        Ok(cfg)
    }
}

impl AnyMeta {
    /// The `meta.json` of the checkpoint directory `dir`, header checked: what building its
    /// network needs. Returns the file's path too.
    pub fn parse(dir: &Path) -> Result<(PathBuf, Self)> {
        let p = dir.join(META);
        Ok(match kind(dir)? {
            Kind::Ppo => (p, Self::Ppo(Box::new(parse_meta(dir)?.1))),
            Kind::Baseline => (p, Self::Baseline(read_baseline_meta(dir)?)),
        })
    }

    /// The preset that trained it (`cpm-lstm-ppo+`, `dqn`, ...).
    pub fn algo(&self) -> &str {
        match self {
            Self::Ppo(m) => &m.config.algo,
            Self::Baseline(m) => &m.algo,
        }
    }

    /// The scene it was trained on.
    pub fn scene(&self) -> &str {
        match self {
            Self::Ppo(m) => &m.scene,
            Self::Baseline(m) => &m.scene,
        }
    }

    /// The world it was trained in, after checking that its configuration is valid and that
    /// the network fits the world's observation.
    pub fn world(&self, dir: &Path) -> Result<WorldSettings> {
        match self {
            Self::Ppo(m) => {
                m.check(&dir.join(META))?;
                Ok(m.config.world.clone())
            }
            Self::Baseline(m) => Ok(m.config(dir)?.world().clone()),
        }
    }
}
