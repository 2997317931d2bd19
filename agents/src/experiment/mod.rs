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
//!
//! The parts, in the order a run goes through them: `spec` (the file and its checks), `plan`
//! (the steps), `cache` (step markers and hashes: skip, resume or rerun), `execute` (running
//! the steps through the library's train / eval / plot functions) and `report`
//! (experiment.json and table.md).

mod cache;
mod execute;
mod plan;
mod report;
mod spec;

pub use cache::{status, Marker, StepStatus};
pub use execute::run;
pub use plan::{config_hash, plan, CurveMember, EvalSource, Options, Step, StepKind};
pub use report::{mean_sd, Row, RunSummary, StepOutcome, ThresholdRow};
pub use spec::{
    default_dir, find, list, CurveSpec, Defaults, EvalSpec, Experiment, ExperimentFile, InitSpec,
    PathSpec, PlotSpec, ReferenceSpec, ReportSpec, RunSpec, SmokeSpec, SonarCondition, SonarParam,
};

use crate::error::AgentError;
use std::path::Path;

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

/// A name as a file or directory name: anything but `[A-Za-z0-9-_+.]` becomes `_`.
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
