//! Why a checkpoint could not be loaded. Every error names the file it is about, and tensor
//! errors name the tensor.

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
}

pub type Result<T, E = PolicyError> = std::result::Result<T, E>;
