//! Per-update training metrics and their JSONL sink.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Result, RlError};

/// Statistics of one PPO update (one rollout plus its optimization epochs); one JSON object per
/// line in the metrics file.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateMetrics {
    /// 1-based update index.
    pub update: u64,
    /// Environment steps collected so far (all envs).
    pub global_step: u64,
    /// Mean undiscounted return of the last (up to) 100 finished episodes; `None` before the first.
    pub ep_return_mean: Option<f64>,
    /// Mean length (steps) of the same episodes.
    pub ep_length_mean: Option<f64>,
    /// Episodes that ended during this rollout.
    pub episodes: u64,
    /// Mean clipped-surrogate loss over the minibatches of this update.
    pub policy_loss: f64,
    /// Mean value loss `0.5 (V - R)^2` (clipped variant if configured).
    pub value_loss: f64,
    /// Entropy of the action distribution (nats) after the update.
    pub entropy: f64,
    /// Mean approximate KL `mean((r - 1) - ln r)` of the minibatches.
    pub approx_kl: f64,
    /// Fraction of samples with `|r - 1| > clip_range`.
    pub clip_fraction: f64,
    /// `1 - Var(R - V) / Var(R)` of the rollout's value estimates; `None` when `Var(R) = 0`.
    pub explained_variance: Option<f64>,
    /// Mean global gradient norm before clipping.
    pub grad_norm: f64,
    /// Learning rate used in this update.
    pub learning_rate: f64,
    /// Mean action standard deviation `exp(log_std)` after the update.
    pub action_std: f64,
    /// Epochs completed (less than `n_epochs` after a KL early stop).
    pub epochs: u64,
    /// Rollout speed: env steps per second of rollout wall time (includes policy inference).
    pub env_steps_per_s: f64,
    /// Learner speed: sample-epochs (forward, backward, AdamW) per second of update wall time.
    pub learner_samples_per_s: f64,
    /// Wall time of the rollout, seconds.
    pub rollout_s: f64,
    /// Wall time of the optimization, seconds.
    pub update_s: f64,
    /// Kickstarting: the imitation term's mean over the minibatches (`rl::kickstart`);
    /// absent without a teacher.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kickstart_loss: Option<f64>,
    /// Kickstarting: the rollout's rows with an imitation weight above 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kickstart_rows: Option<u64>,
}

/// Appends [`UpdateMetrics`] as JSON lines, flushing after every line.
pub struct MetricsWriter {
    out: BufWriter<File>,
    path: std::path::PathBuf,
}

impl MetricsWriter {
    /// Open `path` for appending (created if missing, with its parent folders).
    pub fn append(path: &Path) -> Result<Self> {
        if let Some(dir) = path.parent() {
            if !dir.as_os_str().is_empty() {
                std::fs::create_dir_all(dir).map_err(|e| RlError::io(dir, e))?;
            }
        }
        let f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| RlError::io(path, e))?;
        Ok(Self {
            out: BufWriter::new(f),
            path: path.to_path_buf(),
        })
    }

    /// Write one line.
    pub fn write(&mut self, m: &UpdateMetrics) -> Result<()> {
        serde_json::to_writer(&mut self.out, m)?;
        self.out
            .write_all(b"\n")
            .and_then(|_| self.out.flush())
            .map_err(|e| RlError::io(&self.path, e))
    }
}
