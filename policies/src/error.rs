//! The error type of the `policies` crate.

/// Errors from building, running, saving or loading policies and value networks.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// A configuration value is out of its documented domain.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    /// An input has the wrong length or shape.
    #[error("shape mismatch in {what}: expected {expected}, got {got}")]
    Shape {
        /// Which input was wrong.
        what: &'static str,
        /// The expected size.
        expected: usize,
        /// The size that was passed.
        got: usize,
    },
    /// Reading or writing a file failed.
    #[error("i/o error on {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The file is not a valid safetensors file (e.g. truncated).
    #[error("{path} is not a valid safetensors file: {reason}")]
    Format {
        /// The file.
        path: String,
        /// What the parser said.
        reason: String,
    },
    /// The file's metadata lacks a key or holds an unreadable value.
    #[error("{path}: bad metadata `{key}`: {reason}")]
    Metadata {
        /// The file.
        path: String,
        /// The metadata key.
        key: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The file holds a different kind of network (e.g. a value net loaded as a policy).
    #[error("{path} holds a `{found}`, expected a `{expected}`")]
    WrongKind {
        /// The file.
        path: String,
        /// What the caller asked for.
        expected: String,
        /// What the file holds.
        found: String,
    },
    /// The file's configuration differs from the one the caller required.
    #[error("{path}: configuration mismatch: expected {expected}, file has {found}")]
    ConfigMismatch {
        /// The file.
        path: String,
        /// The required configuration (JSON).
        expected: String,
        /// The file's configuration (JSON).
        found: String,
    },
    /// A tensor the configuration needs is not in the file.
    #[error("{path}: missing tensor `{name}`")]
    MissingTensor {
        /// The file.
        path: String,
        /// The tensor name.
        name: String,
    },
    /// A tensor in the file is not used by the configuration.
    #[error("{path}: unexpected tensor `{name}` (file written by another architecture?)")]
    UnexpectedTensor {
        /// The file.
        path: String,
        /// The tensor name.
        name: String,
    },
    /// A tensor has another shape or dtype than the configuration needs.
    #[error("{path}: tensor `{name}` has shape {found:?} {dtype}, expected {expected:?} F32")]
    TensorShape {
        /// The file.
        path: String,
        /// The tensor name.
        name: String,
        /// The shape the configuration needs.
        expected: Vec<usize>,
        /// The shape in the file.
        found: Vec<usize>,
        /// The dtype in the file.
        dtype: String,
    },
    /// A tensor in the file holds a NaN or infinite entry (a diverged or corrupted network).
    #[error("{path}: tensor `{name}` holds a non-finite value ({value} at flat index {index}); the file is corrupt or the training that wrote it diverged")]
    NonFinite {
        /// The file.
        path: String,
        /// The tensor name.
        name: String,
        /// Flat (row-major) index of the first non-finite entry.
        index: usize,
        /// That entry.
        value: f32,
    },
    /// An error from the `film` layers.
    #[error(transparent)]
    Film(#[from] film::FilmError),
    /// An error from candle.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// An error from the deployment forward (`ucnc-deploy`), e.g. a non-finite input to
    /// [`crate::deploy::DeployPolicy::act_checked`]. (Its config errors, from the config
    /// types `ucnc-deploy` defines, convert to [`PolicyError::InvalidConfig`].)
    #[error(transparent)]
    Deploy(::deploy::Error),
}

/// `ucnc-deploy`'s [`InvalidConfig`](::deploy::Error::InvalidConfig) (the checks of the shared
/// config types) as [`PolicyError::InvalidConfig`] with the same message; the rest as
/// [`PolicyError::Deploy`].
impl From<::deploy::Error> for PolicyError {
    fn from(e: ::deploy::Error) -> Self {
        match e {
            ::deploy::Error::InvalidConfig(reason) => PolicyError::InvalidConfig(reason),
            other => PolicyError::Deploy(other),
        }
    }
}

impl From<PolicyError> for candle_core::Error {
    fn from(e: PolicyError) -> Self {
        match e {
            PolicyError::Candle(c) => c,
            other => candle_core::Error::Msg(other.to_string()),
        }
    }
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, PolicyError>;
