//! The error type of the `rl` crate.

use std::path::PathBuf;

/// Everything that can go wrong in `rl`. Bad user input (configs, checkpoints, mismatched
/// environments) is reported here, never by a panic.
#[derive(Debug, thiserror::Error)]
pub enum RlError {
    /// A configuration value is out of its valid range.
    #[error("invalid config: `{field}` {reason}")]
    InvalidConfig {
        /// Name of the offending field.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// The environment, policy and value function disagree on sizes.
    #[error("shape mismatch: {0}")]
    ShapeMismatch(String),
    /// A checkpoint file could not be parsed (truncated, not safetensors, missing entries).
    #[error("corrupt checkpoint {path}: {reason}")]
    CorruptCheckpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A checkpoint is well formed but does not belong to this policy / value / env.
    #[error("checkpoint {path} does not match this run: {reason}")]
    CheckpointMismatch {
        /// The checkpoint file.
        path: PathBuf,
        /// Which part differs.
        reason: String,
    },
    /// A fresh (not resumed) run would overwrite an existing checkpoint.
    #[error("refusing to overwrite existing checkpoint {0} from a fresh run (resume it, or set `overwrite_checkpoint`)")]
    CheckpointExists(PathBuf),
    /// Training diverged: a loss, gradient or parameter became NaN or infinite. The run stops;
    /// its checkpoint (if any) is the last one written before the divergence.
    #[error("training diverged at update {update}: {what}; the last good checkpoint is kept (lower the learning rate or check the environment's rewards, then resume or restart)")]
    Diverged {
        /// The update (1-based) whose result was not finite.
        update: u64,
        /// Which quantity was not finite.
        what: String,
    },
    /// An error from the `policies` crate (saving or writing a file).
    #[error(transparent)]
    Policy(Box<policies::PolicyError>),
    /// The environment refused a step or a state restore.
    #[error("environment: {0}")]
    Env(#[from] crate::env::EnvError),
    /// A file-system operation failed.
    #[error("i/o error on {path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// JSON (de)serialization failed.
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
    /// A tensor operation failed.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// The caller's per-update hook of [`crate::Trainer::train_with`] failed (training stops
    /// there; the checkpoint on disk is the last one written).
    #[error("after update {update}: {source}")]
    Hook {
        /// The update after which the hook ran.
        update: u64,
        /// The hook's own error.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

impl From<policies::PolicyError> for RlError {
    fn from(e: policies::PolicyError) -> Self {
        RlError::Policy(Box::new(e))
    }
}

/// `Result` with [`RlError`].
pub type Result<T> = std::result::Result<T, RlError>;

impl RlError {
    /// Shorthand for [`RlError::InvalidConfig`].
    pub(crate) fn config(field: &'static str, reason: impl Into<String>) -> Self {
        RlError::InvalidConfig {
            field,
            reason: reason.into(),
        }
    }

    /// `Ok` where `ok`, else [`RlError::InvalidConfig`] of `field` with the reason
    /// "must be {rule}, got {got}".
    pub(crate) fn require(
        ok: bool,
        field: &'static str,
        rule: &str,
        got: impl std::fmt::Display,
    ) -> Result<()> {
        if ok {
            Ok(())
        } else {
            Err(RlError::config(field, format!("must be {rule}, got {got}")))
        }
    }

    /// Shorthand for [`RlError::Io`].
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        RlError::Io {
            path: path.into(),
            source,
        }
    }
}
