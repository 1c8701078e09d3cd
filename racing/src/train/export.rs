//! Export of the policy held in a run's checkpoint, e.g. to evaluate a run that is still
//! training.

use crate::RacingError;
use std::path::Path;

use policies::Policy;
use rl::{Trainer, VecEnv, CHECKPOINT_FILE};

use super::config::TrainConfig;
use super::run::{make_env, value_net};

/// Writes the policy held in the run folder's checkpoint (weights and observation normalizer)
/// to `out_file`, e.g. to evaluate a run that is still training. Returns the run's step count.
///
/// `out_file` must be a policy output path: named `*.safetensors`, not the run's checkpoint,
/// and, if it exists, a policy file (so an export never overwrites a checkpoint, a value
/// network or any other file).
pub fn export_checkpoint_policy(run: &Path, out_file: &Path) -> Result<u64, RacingError> {
    let ckpt = run.join(CHECKPOINT_FILE);
    check_policy_output_path(out_file, &ckpt)?;
    let cfg = TrainConfig::from_toml_file(&run.join("train.toml"))?;
    let env = make_env(&cfg)?;
    let spec = env.spec();
    let policy = Policy::new(&cfg.policy_config(spec.obs_dim)?, cfg.seed)?;
    let value = value_net(&cfg, spec.obs_dim, 0)?;
    let mut tr = Trainer::resume(&ckpt, policy, value, spec)?;
    tr.push_normalizer()?;
    tr.policy().save(out_file)?;
    Ok(tr.global_step())
}

/// Errors unless `out_file` may receive an exported policy (see [`export_checkpoint_policy`]).
fn check_policy_output_path(out_file: &Path, ckpt: &Path) -> Result<(), RacingError> {
    let refuse = |why: String| {
        Err(RacingError::Mismatch(format!(
            "--export-policy {}: {why}",
            out_file.display()
        )))
    };
    if out_file.extension().and_then(|e| e.to_str()) != Some("safetensors") {
        return refuse("a policy file must be named *.safetensors".into());
    }
    let same = |a: &Path, b: &Path| match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    };
    if same(out_file, ckpt) || out_file.file_name() == ckpt.file_name() {
        return refuse(format!(
            "that is the run's checkpoint name ({CHECKPOINT_FILE}); overwriting it would end the run"
        ));
    }
    if out_file.is_dir() {
        return refuse("is a folder".into());
    }
    if out_file.exists() {
        let kind = policies::load_tensors(out_file)
            .ok()
            .and_then(|f| f.metadata.get("kind").cloned());
        if kind.as_deref() != Some("policy") {
            return refuse("exists and is not a policy file; refusing to overwrite it".into());
        }
    }
    Ok(())
}
