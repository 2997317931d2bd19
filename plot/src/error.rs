//! Why a figure could not be drawn. Every error about a file names it.

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    /// Serialising or parsing JSON; `what` is the file or the value.
    #[error("{what}: {source}")]
    Json {
        what: String,
        source: serde_json::Error,
    },
    /// A scripted policy by name.
    #[error("{what}: {source}")]
    Policy {
        what: &'static str,
        source: auv_bridge::eval::PolicyError,
    },
    /// Loading a checkpoint or a scene.
    #[error(transparent)]
    Checkpoint(#[from] auv_policy::PolicyError),
    #[error("environment: {0}")]
    Env(#[from] auv_bridge::env::EnvError),
    /// The drawing backend failed, or the input has nothing to draw.
    #[error("{0}")]
    Other(String),
}

impl PlotError {
    pub fn io(path: impl AsRef<std::path::Path>, source: std::io::Error) -> Self {
        PlotError::Io {
            path: path.as_ref().display().to_string(),
            source,
        }
    }

    pub fn json(what: impl AsRef<std::path::Path>, source: serde_json::Error) -> Self {
        PlotError::Json {
            what: what.as_ref().display().to_string(),
            source,
        }
    }

    /// Context for a [`auv_bridge::eval::PolicyError`].
    pub fn policy(what: &'static str) -> impl FnOnce(auv_bridge::eval::PolicyError) -> Self {
        move |source| PlotError::Policy { what, source }
    }
}

pub type Result<T, E = PlotError> = std::result::Result<T, E>;
