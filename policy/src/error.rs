//! Why a checkpoint could not be loaded or evaluated. Every error about a file names it, and
//! tensor errors name the tensor.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("{path}: {source}", path = path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// `meta.json` does not parse, or describes something this crate does not run.
    #[error("{path}: {msg}", path = path.display())]
    Meta { path: PathBuf, msg: String },
    /// `model.safetensors` is not a readable safetensors file (truncated, garbage header...).
    #[error("{path}: unreadable weights: {msg}", path = path.display())]
    Weights { path: PathBuf, msg: String },
    #[error("{path}: tensor `{name}` is missing", path = path.display())]
    MissingTensor { path: PathBuf, name: String },
    #[error(
        "{path}: tensor `{name}` has shape {got:?} ({dtype}), expected shape {want:?} (F32)",
        path = path.display()
    )]
    Shape {
        path: PathBuf,
        name: String,
        got: Vec<usize>,
        dtype: String,
        want: Vec<usize>,
    },
    /// The configuration in `meta.json` (or given to a learner) is invalid.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    #[error("scene: {0}")]
    Scene(String),
    #[error("environment: {0}")]
    Env(#[from] auv_bridge::env::EnvError),
}

pub type Result<T, E = PolicyError> = std::result::Result<T, E>;
