//! The error type of the `film` crate.

/// Errors from building or running the conditioning layers.
#[derive(Debug, thiserror::Error)]
pub enum FilmError {
    /// A configuration value is out of its documented domain.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    /// An input tensor or slice has the wrong shape.
    #[error("shape mismatch in {what}: expected {expected}, got {got}")]
    Shape {
        /// Which input was wrong.
        what: &'static str,
        /// The expected shape, in words.
        expected: String,
        /// The shape that was passed.
        got: String,
    },
    /// An error from candle.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// A config check of `ucnc-deploy` (where the shared config types live: ranges, activations,
/// generators) as a [`FilmError::InvalidConfig`] with the same message.
impl From<deploy::Error> for FilmError {
    fn from(e: deploy::Error) -> Self {
        match e {
            deploy::Error::InvalidConfig(reason) => FilmError::InvalidConfig(reason),
            other => FilmError::InvalidConfig(other.to_string()),
        }
    }
}

impl From<FilmError> for candle_core::Error {
    fn from(e: FilmError) -> Self {
        match e {
            FilmError::Candle(c) => c,
            other => candle_core::Error::Msg(other.to_string()),
        }
    }
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, FilmError>;
