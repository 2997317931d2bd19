use crate::config::ConfigError;

#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("environment: {0}")]
    Env(#[from] auv_bridge::env::EnvError),
    #[error("scene: {0}")]
    Scene(String),
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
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
    /// A scripted policy by name; `what` says where it was named (`bc_teacher`, `--policy`).
    #[error("{what}: {source}")]
    Policy {
        what: &'static str,
        source: auv_bridge::eval::PolicyError,
    },
    #[error("checkpoint {path}: {msg}")]
    Checkpoint { path: String, msg: String },
    #[error(transparent)]
    Rollout(#[from] auv_rollout::Error),
    #[error("{0}")]
    Other(String),
}

impl AgentError {
    pub fn io(path: impl AsRef<std::path::Path>, source: std::io::Error) -> Self {
        AgentError::Io {
            path: path.as_ref().display().to_string(),
            source,
        }
    }

    pub fn json(what: impl AsRef<std::path::Path>, source: serde_json::Error) -> Self {
        AgentError::Json {
            what: what.as_ref().display().to_string(),
            source,
        }
    }

    /// Context for a [`auv_bridge::eval::PolicyError`].
    pub fn policy(what: &'static str) -> impl FnOnce(auv_bridge::eval::PolicyError) -> Self {
        move |source| AgentError::Policy { what, source }
    }

    pub fn ckpt(path: impl AsRef<std::path::Path>, msg: impl Into<String>) -> Self {
        AgentError::Checkpoint {
            path: path.as_ref().display().to_string(),
            msg: msg.into(),
        }
    }
}

/// The checkpoint reader's errors, as the variants `auv-agents` has always given them.
impl From<auv_policy::PolicyError> for AgentError {
    fn from(e: auv_policy::PolicyError) -> Self {
        use auv_policy::PolicyError as P;
        match e {
            P::Io { path, source } => AgentError::io(path, source),
            P::Meta { path, msg } => AgentError::ckpt(path, msg),
            P::Config(c) => AgentError::Config(c),
            P::Scene(s) => AgentError::Scene(s),
            P::Env(e) => AgentError::Env(e),
            e @ (P::Weights { .. } | P::MissingTensor { .. } | P::Shape { .. }) => {
                AgentError::Other(e.to_string())
            }
        }
    }
}

/// The figures' errors, as the variants `auv-agents` has always given them (and as small).
impl From<auv_plot::PlotError> for AgentError {
    fn from(e: auv_plot::PlotError) -> Self {
        use auv_plot::PlotError as P;
        match e {
            P::Io { path, source } => AgentError::Io { path, source },
            P::Json { what, source } => AgentError::Json { what, source },
            P::Policy { what, source } => AgentError::Policy { what, source },
            P::Checkpoint(e) => e.into(),
            P::Env(e) => AgentError::Env(e),
            P::Other(msg) => AgentError::Other(msg),
        }
    }
}

pub type Result<T, E = AgentError> = std::result::Result<T, E>;
