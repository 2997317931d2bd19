//! The cache of step outputs: each step's marker (`step.json`, its hash and state) decides
//! whether it is skipped, resumed or rerun.

use super::plan::{Step, StepKind};
use super::{io, Result};
use crate::checkpoint;
use crate::config::is_baseline_algo;
use crate::error::AgentError;
use serde::{Deserialize, Serialize};
use std::path::Path;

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

/// The version of what PPO training computes from its configuration. A PPO train step whose
/// marker names another version reruns: its hash is of the configuration, which is the same,
/// but the bytes it would train are not.
pub const PPO_TRAINING: u32 = 2;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Marker {
    pub format: u32,
    /// [`PPO_TRAINING`] when the step was written (markers without it are version 1).
    #[serde(default = "first_training")]
    pub training: u32,
    pub id: String,
    pub hash: String,
    /// `running` or `done`.
    pub status: String,
    pub identity: serde_json::Value,
    pub wall_s: f64,
    pub result: serde_json::Value,
}

const MARKER: &str = "step.json";

fn first_training() -> u32 {
    1
}

/// A marker of a PPO train step written by other training code than this build's.
fn other_training(step: &Step, m: &Marker) -> bool {
    matches!(&step.kind, StepKind::Train { algo, .. } if !is_baseline_algo(algo))
        && m.training != PPO_TRAINING
}

/// The step marker in `dir`: none when the step never started, or when the marker is of a
/// shape this build does not read (a stale step, rerun like one whose hash differs).
pub(super) fn read_marker(dir: &Path) -> Result<Option<Marker>> {
    let p = dir.join(MARKER);
    match std::fs::read_to_string(&p) {
        Ok(text) => match serde_json::from_str(&text) {
            Ok(m) => Ok(Some(m)),
            Err(_) => Ok(None),
        },
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(io(&p, e)),
    }
}

pub(super) fn write_marker(dir: &Path, m: &Marker) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let p = dir.join(MARKER);
    let tmp = dir.join(format!("{MARKER}.tmp"));
    let text = serde_json::to_string_pretty(m).map_err(|e| AgentError::json(&p, e))?;
    std::fs::write(&tmp, text).map_err(|e| io(&tmp, e))?;
    // Rename so an interrupted write never leaves a half marker.
    std::fs::rename(&tmp, &p).map_err(|e| io(&p, e))
}

fn outputs_exist(step: &Step, m: &Marker) -> bool {
    match &step.kind {
        StepKind::Train { .. } => step.dir.join("final").join(checkpoint::META).is_file(),
        StepKind::Eval { .. } => step.dir.join("eval.json").is_file(),
        StepKind::Plot { .. } | StepKind::Path { .. } | StepKind::Curve { .. } => {
            m.result["files"].as_array().is_some_and(|f| {
                !f.is_empty()
                    && f.iter()
                        .all(|p| p.as_str().is_some_and(|p| Path::new(p).is_file()))
            })
        }
    }
}

/// What a step would do now: skip, resume or (re)run.
pub fn status(step: &Step) -> Result<StepStatus> {
    Ok(match read_marker(&step.dir)? {
        Some(m) if other_training(step, &m) => StepStatus::Ran,
        Some(m) if m.hash == step.hash && m.status == "done" && outputs_exist(step, &m) => {
            StepStatus::Skipped
        }
        Some(m) if m.hash == step.hash && can_resume(step) && m.status == "running" => {
            StepStatus::Resumed
        }
        _ => StepStatus::Ran,
    })
}

fn can_resume(step: &Step) -> bool {
    match &step.kind {
        StepKind::Train { algo, .. } => {
            // The baselines have no --resume: an interrupted baseline run restarts.
            !is_baseline_algo(algo) && checkpoint::resolve(&step.dir).is_ok()
        }
        _ => false,
    }
}

/// The ids of the train steps a step reads (every `"run": ID` in its identity).
pub(super) fn upstream_ids(v: &serde_json::Value, out: &mut Vec<String>) {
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
