//! The racing application's one error type, [`RacingError`]: whatever a training run, a
//! flight, an evaluation, an export or a policy folder can fail with, each naming the file,
//! the field or the flight time it concerns.

use std::path::PathBuf;

/// A failure of the racing application: a bad config or input, a run folder's file, a policy
/// that does not fit its environment, the simulator, the networks, the learner, or a flight.
#[derive(Debug, thiserror::Error)]
pub enum RacingError {
    /// A config or a value the user gave is inconsistent or malformed.
    #[error("invalid training config: {0}")]
    Config(String),
    /// Something the user gave outside a training config is malformed or inconsistent: a text
    /// form typed on the command line (a track, a range, a list, a knob kind), a perturbation
    /// set, aim settings. Shown as it is, without a prefix.
    #[error("{0}")]
    Input(String),
    /// A policy file and what it is used with disagree (its `env.toml`, a conditioning value,
    /// the architecture slot it was placed in).
    #[error("{0}")]
    Mismatch(String),
    /// Another process holds the run folder's lock.
    #[error("run folder {} is in use by another trainer ({holder}); wait for it to finish or stop it, or choose another --out", dir.display())]
    Locked {
        /// The run folder.
        dir: PathBuf,
        /// What the lock file says about its holder (`pid N`).
        holder: String,
    },
    /// Reading or writing a file failed, or its content is not what it should be.
    #[error("{}: {message}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The file is not a policy file the deploy forward accepts.
    #[error("{}: not a usable policy file: {source}", path.display())]
    Deploy {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: deploy::Error,
    },
    /// The simulator rejected its config or a conditioning value.
    #[error(transparent)]
    Sim(Box<quadsim::QuadsimError>),
    /// The networks rejected their config or a file.
    #[error(transparent)]
    Policy(Box<policies::PolicyError>),
    /// The learner failed.
    #[error(transparent)]
    Rl(Box<rl::RlError>),
    /// The policy failed to compute an action in flight.
    #[error("policy inference failed at t = {t:.3} s: {message}")]
    Inference {
        /// Flight time of the failed step (s).
        t: f64,
        /// What the network said.
        message: String,
    },
    /// The policy produced a non-finite action.
    #[error("the policy's action is not finite at t = {t:.3} s ({action:?}); the policy file is corrupt or diverged")]
    NonFiniteAction {
        /// Flight time (s).
        t: f64,
        /// The action.
        action: Vec<f32>,
    },
    /// The flight settings are out of range.
    #[error("invalid flight settings: {0}")]
    Settings(String),
}

impl RacingError {
    /// A [`RacingError::Io`] naming `path`.
    pub fn io(path: impl Into<PathBuf>, e: impl std::fmt::Display) -> Self {
        Self::Io {
            path: path.into(),
            message: e.to_string(),
        }
    }
}

impl From<quadsim::QuadsimError> for RacingError {
    fn from(e: quadsim::QuadsimError) -> Self {
        Self::Sim(Box::new(e))
    }
}

impl From<policies::PolicyError> for RacingError {
    fn from(e: policies::PolicyError) -> Self {
        Self::Policy(Box::new(e))
    }
}

impl From<deploy::Error> for RacingError {
    /// A policy config the deploy checks refuse (its sizes, encoding or ranges).
    fn from(e: deploy::Error) -> Self {
        Self::Policy(Box::new(policies::PolicyError::from(e)))
    }
}

impl From<rl::RlError> for RacingError {
    fn from(e: rl::RlError) -> Self {
        Self::Rl(Box::new(e))
    }
}

/// `Result` with [`RacingError`].
pub type Result<T, E = RacingError> = std::result::Result<T, E>;
