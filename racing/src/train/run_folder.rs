//! The run folder: what a call may find there ([`check_folder`]), the files written beside the
//! learner's checkpoint (`train.toml`, `env.toml`, the metrics log), the config recorded in a
//! checkpoint against the one given ([`check_resumed`]), and the temporaries a killed trainer
//! left ([`remove_stale_files`]). Every file is written atomically ([`policies::write_atomic`]).

use crate::RacingError;
use std::path::{Path, PathBuf};

use policies::{write_atomic, Policy, ValueNet};
use rl::{Trainer, CHECKPOINT_FILE};

use super::config::{config_diff, TrainConfig, RESUMABLE_FIELDS};

/// Options of a training call ([`super::run_training`]) that are not part of the run's
/// identity: how it treats the run folder it finds.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Continue from `out/checkpoint.safetensors` (its config must equal this one).
    pub resume: bool,
    /// Show a progress bar.
    pub progress_bar: bool,
    /// Stop after this many updates of this call (the checkpoint is still written).
    pub max_updates: Option<u64>,
    /// Replace an existing run in `out` instead of refusing.
    pub overwrite: bool,
}

/// Refuses to start in `out` unless the call fits what the folder holds: a resume needs the
/// run's `train.toml` to agree with `cfg` outside [`RESUMABLE_FIELDS`] and a checkpoint; a
/// fresh run needs an empty folder or `opts.overwrite`.
pub(super) fn check_folder(
    cfg: &TrainConfig,
    out: &Path,
    opts: &RunOptions,
) -> Result<(), RacingError> {
    let cfg_path = out.join("train.toml");
    let ckpt = out.join(CHECKPOINT_FILE);
    if opts.resume {
        let old = TrainConfig::from_toml_file(&cfg_path)?;
        let diff = config_diff(&old, cfg, &RESUMABLE_FIELDS);
        if !diff.is_empty() {
            return Err(RacingError::Config(format!(
                "--resume: the config differs from the run's {} in {}; a resumed run may change \
                 only {}",
                cfg_path.display(),
                diff.join(", "),
                RESUMABLE_FIELDS.join(", ")
            )));
        }
        // a kickstarted run killed while its teachers trained has their checkpoints only
        if !ckpt.exists() && !out.join("teachers").is_dir() {
            return Err(RacingError::Config(format!(
                "--resume: {} has no checkpoint yet (the run stopped before its first); start it \
                 again with --overwrite",
                out.display()
            )));
        }
    } else if ckpt.exists() && !opts.overwrite {
        return Err(RacingError::Config(format!(
            "{} already holds a run; pass --resume to continue it or --overwrite to replace it",
            out.display()
        )));
    }
    Ok(())
}

/// Writes the run's `train.toml` (the config text `text`) and `env.toml`, and prepares the
/// metrics log: on resume its lines after update `updates` (the checkpoint's) are dropped, a
/// fresh run starts a fresh log. Returns the log's path.
pub(super) fn write_run_files(
    cfg: &TrainConfig,
    out: &Path,
    text: &str,
    resume: bool,
    updates: u64,
) -> Result<PathBuf, RacingError> {
    write_atomic(out.join("train.toml"), text.as_bytes())?;
    // the action's thrust scale is recorded, so that a later description of another airframe
    // beside the policy keeps what its actions mean (`EnvConfig::thrust_action_max`)
    let env_text = toml::to_string(&cfg.env.recorded_for_policy())
        .map_err(|e| RacingError::Config(e.to_string()))?;
    write_atomic(out.join("env.toml"), env_text.as_bytes())?;
    let metrics_path = out.join("metrics.jsonl");
    if resume {
        trim_metrics(&metrics_path, updates)?;
    } else if metrics_path.exists() {
        // A fresh run (a replaced one, or one that died before its first checkpoint) starts a
        // fresh log instead of appending to the old run's lines.
        std::fs::remove_file(&metrics_path).map_err(|e| RacingError::io(&metrics_path, e))?;
    }
    Ok(metrics_path)
}

/// Refuses a resume whose config differs from the one recorded in the checkpoint (a hand-edited
/// `train.toml`) outside [`RESUMABLE_FIELDS`]. Checkpoints that predate the record are checked
/// on what they hold: the PPO settings and the seed.
pub(super) fn check_resumed(
    cfg: &TrainConfig,
    tr: &Trainer<Policy, ValueNet>,
    ckpt: &Path,
) -> Result<(), RacingError> {
    let diff = match tr.resumed_run_config() {
        Some(text) => {
            let recorded = TrainConfig::parse_toml(text).map_err(|e| RacingError::Io {
                path: ckpt.to_path_buf(),
                message: format!("the run config recorded in the checkpoint: {e}"),
            })?;
            config_diff(&recorded, cfg, &RESUMABLE_FIELDS)
        }
        None => {
            let mut recorded = cfg.clone();
            recorded.ppo = tr.config().clone();
            recorded.seed = tr.seed();
            config_diff(&recorded, cfg, &RESUMABLE_FIELDS)
        }
    };
    if diff.is_empty() {
        Ok(())
    } else {
        Err(RacingError::Config(format!(
            "--resume: the run's config was changed after it started ({} differ from the config \
             recorded in {}); a resumed run may change only {}: undo the edit, or start a new run",
            diff.join(", "),
            ckpt.display(),
            RESUMABLE_FIELDS.join(", ")
        )))
    }
}

/// Removes what an interrupted write left in a locked run folder: temporaries of
/// [`policies::write_atomic`] and those of earlier versions (`checkpoint.safetensors.tmp`,
/// `train.tmp`, `env.tmp`, `metrics.tmp`).
pub(super) fn remove_stale_files(out: &Path) -> Result<(), RacingError> {
    policies::remove_stale_temporaries(out)?;
    for name in [
        "checkpoint.safetensors.tmp",
        "train.tmp",
        "env.tmp",
        "metrics.tmp",
    ] {
        let p = out.join(name);
        if p.is_file() {
            std::fs::remove_file(&p).map_err(|e| RacingError::io(&p, e))?;
        }
    }
    Ok(())
}

/// Keeps the lines of the metrics log `path` up to update `last_update` (the checkpoint a run
/// resumes from) and drops the rest: updates after the last checkpoint are run again on resume,
/// and a line torn by a kill is not valid JSON. No file: nothing to do.
pub fn trim_metrics(path: &Path, last_update: u64) -> Result<(), RacingError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(RacingError::io(path, e)),
    };
    let mut kept = String::with_capacity(text.len());
    for line in text.lines() {
        let update = serde_json::from_str::<serde_json::Value>(line)
            .ok()
            .and_then(|v| v.get("update").and_then(|u| u.as_u64()));
        if update.is_some_and(|u| u <= last_update) {
            kept.push_str(line);
            kept.push('\n');
        }
    }
    if kept.len() != text.len() {
        write_atomic(path, kept.as_bytes())?;
    }
    Ok(())
}
