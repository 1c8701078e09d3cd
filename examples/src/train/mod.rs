//! Training a conditioned racing policy: one TOML-serializable [`TrainConfig`] joining the
//! simulator's [`EnvConfig`], the learner's [`PpoConfig`] and the network's architecture, and
//! [`run_training`], which trains (or resumes) into a run folder:
//!
//! | file | what |
//! |---|---|
//! | `train.toml` | the full config of the run (written first, checked on resume) |
//! | `env.toml` | the environment config, read by `eval` / `fly` to rebuild the observation |
//! | `metrics.jsonl` | one line of `rl::UpdateMetrics` per PPO update |
//! | `checkpoint.safetensors` | full learner state, written atomically every `checkpoint_every` updates |
//! | `policy.safetensors` | the trained policy (weights, normalizer, config), written at the end: the last update's, or with `[eval]` the best one evaluated ([`select`]) |
//! | `policy-last.safetensors`, `policy-best.safetensors`, `evals.jsonl` | with `[eval]` only: see [`select`] |
//! | `.lock` | the pid of the trainer working in the folder; held locked while it runs ([`crate::lock`]) |
//!
//! Every file is written atomically ([`policies::write_atomic`]); the temporaries a killed
//! trainer leaves are removed when the next one takes the folder's lock. A relative track file is
//! stored as an absolute path, so `eval` and `--resume` work from any folder. On resume only
//! [`RESUMABLE_FIELDS`] may change; any other difference between the run's config (as recorded
//! in its checkpoint) and the one given is refused, naming the fields.
//!
//! One job per file: `config.rs` (the config, its TOML and validation), `run_folder.rs` (what a
//! run folder may hold, its files beside the checkpoint, resume checks), `run.rs` (the training
//! call), `select.rs` (evaluation during training), `export.rs` (a policy out of a checkpoint); this file holds the error type.

mod config;
mod export;
pub mod kickstart;
mod run;
mod run_folder;
pub mod select;

pub use config::{
    config_diff, default_training_env, TrainConfig, INIT_POLICY_OBS_COUNT, MAX_NUM_ENVS,
    RESUMABLE_FIELDS,
};
pub use export::export_checkpoint_policy;
pub use run::{make_env, run_training, RunOptions, RunResult};
pub use run_folder::trim_metrics;

use std::path::{Path, PathBuf};

/// A failure of a training run (bad config, I/O, learner or simulator error).
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The config is inconsistent.
    #[error("invalid training config: {0}")]
    Config(String),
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
    /// Reading or writing a run file failed.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The simulator rejected its config.
    #[error(transparent)]
    Sim(Box<quadsim::QuadsimError>),
    /// The networks rejected their config or a file.
    #[error(transparent)]
    Policy(Box<policies::PolicyError>),
    /// The learner failed.
    #[error(transparent)]
    Rl(Box<rl::RlError>),
}

impl From<quadsim::QuadsimError> for TrainError {
    fn from(e: quadsim::QuadsimError) -> Self {
        Self::Sim(Box::new(e))
    }
}

impl From<policies::PolicyError> for TrainError {
    fn from(e: policies::PolicyError) -> Self {
        Self::Policy(Box::new(e))
    }
}

impl From<rl::RlError> for TrainError {
    fn from(e: rl::RlError) -> Self {
        Self::Rl(Box::new(e))
    }
}

/// A [`TrainError::Io`] naming `path`.
fn io_err(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}
