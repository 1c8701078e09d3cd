//! The training call: [`run_training`] takes the run folder, builds the environment and the
//! networks (fresh, fine-tuned from [`TrainConfig::init_policy`], or resumed from the
//! checkpoint) and runs the learner.

use crate::RacingError;
use std::path::{Path, PathBuf};

use policies::{Policy, ValueNet};
use quadsim::RaceVecEnv;
use rl::{TrainOptions, TrainSummary, Trainer, VecEnv, CHECKPOINT_FILE};

use super::config::{TrainConfig, INIT_POLICY_OBS_COUNT};
use super::run_folder::{
    check_folder, check_resumed, remove_stale_files, write_run_files, RunOptions,
};
use super::select::{EvalRecord, Selector};

use crate::lock::RunLock;

/// Builds the batched training environment for `cfg` (conditioning hidden from `fixed`).
pub fn make_env(cfg: &TrainConfig) -> Result<RaceVecEnv, RacingError> {
    let venv = RaceVecEnv::new(cfg.env.clone(), cfg.num_envs)?;
    Ok(if cfg.policy_sees_conditioning() {
        venv
    } else {
        venv.without_conditioning()
    })
}

/// What a finished (or paused) training call produced.
#[derive(Debug)]
pub struct RunResult {
    /// The learner's summary of this call.
    pub summary: TrainSummary,
    /// Where the policy was written (only when the run reached `total_steps`).
    pub policy_path: Option<PathBuf>,
    /// Environment steps done so far in the run.
    pub global_step: u64,
    /// Seconds this call spent evaluating during training (`None` without `[eval]`).
    pub eval_wall_s: Option<f64>,
    /// The best evaluation so far (`None` without `[eval]` or before the first).
    pub best: Option<EvalRecord>,
}

/// Trains `cfg` into the folder `out` (see the module docs for the files).
///
/// Takes the folder's lock first ([`RunLock`]: a second trainer on the same folder gets
/// [`RacingError::Locked`]) and removes temporaries a killed trainer left. On resume, `cfg` may
/// differ from the run's `train.toml` and from the config recorded in its checkpoint only in
/// [`RESUMABLE_FIELDS`](super::RESUMABLE_FIELDS); a changed `total_steps` is applied (and written to `train.toml`).
pub fn run_training(
    cfg: &TrainConfig,
    out: &Path,
    opts: &RunOptions,
) -> Result<RunResult, RacingError> {
    let cfg = &cfg.clone().with_absolute_paths()?;
    cfg.validate()?;
    std::fs::create_dir_all(out).map_err(|e| RacingError::io(out, e))?;
    let _lock = RunLock::acquire(out)?;
    remove_stale_files(out)?;
    let ckpt = out.join(CHECKPOINT_FILE);
    let text = cfg.to_toml()?;
    check_folder(cfg, out, opts)?;
    // stage 1 of a kickstarted run: its teachers (trained here, resumed, or found finished)
    let teacher_paths = super::kickstart::prepare_teachers(
        cfg,
        out,
        opts.overwrite && !opts.resume,
        &|c, d, o| run_training(c, d, o).map(|_| ()),
    )?;
    // a kickstarted run resumed before its own first checkpoint (killed while its teachers
    // trained) starts its PPO stage afresh
    let opts = &RunOptions {
        resume: opts.resume && ckpt.exists(),
        overwrite: opts.overwrite || (opts.resume && !ckpt.exists()),
        ..opts.clone()
    };

    let mut env = make_env(cfg)?;
    let spec = env.spec();
    let needed = cfg.memory_estimate_bytes(spec.obs_dim);
    if let Some(avail) = available_memory_bytes() {
        if needed > avail as u128 {
            return Err(RacingError::Config(format!(
                "num_envs = {} with ppo.n_steps = {} needs about {:.1} GiB for its rollout, more \
                 than the {:.1} GiB of memory available; use fewer envs or steps",
                cfg.num_envs,
                cfg.ppo.n_steps,
                needed as f64 / 1073741824.0,
                avail as f64 / 1073741824.0
            )));
        }
    }
    let mut policy = match (&cfg.init_policy, opts.resume) {
        (Some(p), false) => initial_policy(p, &cfg.policy_config(spec.obs_dim)?)?,
        _ => Policy::new(&cfg.policy_config(spec.obs_dim)?, cfg.seed)?,
    };
    policy.set_forward_backend(cfg.policy_backend);
    // the policy file records what its observation holds, so that a reader with another
    // layout is refused (`LoadedPolicy::load`)
    policy.set_observation_layout(Some(crate::run::layout_json(&cfg.env.observation.layout())));
    let value_seed = cfg.seed.wrapping_add(1);
    let value = value_net(cfg, spec.obs_dim, value_seed)?;
    if let (Some(from), false) = (&cfg.init_value, opts.resume) {
        initial_value(from, &value)?;
    }
    let mut trainer = if opts.resume {
        let tr = Trainer::resume(&ckpt, policy, value, spec)?;
        check_resumed(cfg, &tr, &ckpt)?;
        tr
    } else {
        // a fine-tuned policy brings its normalizer: the running statistics start from it
        let init_norm = cfg.init_policy.as_ref().map(|_| {
            let n = policy.core().normalizer();
            let mean: Vec<f64> = n.mean().iter().map(|&m| m as f64).collect();
            let eps = cfg.ppo.obs_norm_eps;
            let var: Vec<f64> = n
                .std()
                .iter()
                .map(|&s| ((s as f64).powi(2) - eps).max(0.0))
                .collect();
            (mean, var)
        });
        let mut t = Trainer::new(cfg.ppo.clone(), policy, value, spec, cfg.seed)?;
        if let Some((mean, var)) = &init_norm {
            t.seed_obs_statistics(mean, var, INIT_POLICY_OBS_COUNT)?;
        }
        t
    };

    if let Some(k) = &cfg.kickstart {
        let action_dim = spec.action_dim;
        let built = k.build(&cfg.env, spec.obs_dim, action_dim, &teacher_paths)?;
        trainer.set_kickstart(Some(built));
    }
    let metrics_path = write_run_files(cfg, out, &text, opts.resume, trainer.updates())?;
    let topts = TrainOptions {
        checkpoint_dir: Some(out.to_path_buf()),
        checkpoint_every: cfg.checkpoint_every,
        metrics_path: Some(metrics_path),
        progress_bar: opts.progress_bar,
        overwrite_checkpoint: opts.overwrite || opts.resume,
        max_updates: opts.max_updates,
    };
    trainer.set_run_config(text);
    let mut selector = match &cfg.eval {
        Some(e) => Some(Selector::new(
            cfg,
            e,
            out,
            opts.resume.then_some(trainer.updates()),
        )?),
        None => None,
    };
    let mut hook_error: Option<RacingError> = None;
    let trained = trainer.train_with(&mut env, cfg.total_steps, &topts, &mut |tr, m| {
        let Some(sel) = selector.as_mut() else {
            return Ok(());
        };
        match sel.after_update(tr.policy(), m.update, m.global_step) {
            Ok(_) => Ok(()),
            Err(e) => {
                let msg = e.to_string();
                hook_error = Some(e);
                Err(rl::RlError::Hook {
                    update: m.update,
                    source: msg.into(),
                })
            }
        }
    });
    let summary = match (trained, hook_error) {
        (Err(_), Some(e)) => return Err(e),
        (r, _) => r?,
    };
    let global_step = trainer.global_step();
    let (policy, _) = trainer.into_parts();
    let policy_path = if global_step >= cfg.total_steps {
        Some(match &selector {
            Some(sel) => sel.finish(&policy)?,
            None => {
                let p = out.join("policy.safetensors");
                policy.save(&p)?;
                p
            }
        })
    } else {
        None
    };
    Ok(RunResult {
        summary,
        policy_path,
        global_step,
        eval_wall_s: selector.as_ref().map(|s| s.wall_s),
        best: selector.as_ref().and_then(|s| s.best().cloned()),
    })
}

/// Loads the policy a fine-tuning run starts from and checks it fits the run's config.
fn initial_policy(path: &Path, want: &policies::PolicyConfig) -> Result<Policy, RacingError> {
    let file = if path.is_dir() {
        path.join("policy.safetensors")
    } else {
        path.to_path_buf()
    };
    let p = Policy::load(&file)?;
    let got = p.config();
    let same = policies::PolicyConfig {
        log_std_init: got.log_std_init,
        ..want.clone()
    };
    if *got != same {
        return Err(RacingError::Config(format!(
            "init_policy {}: its network ({} {}x, {:?}) differs from this run's ({} {}x, {:?})",
            file.display(),
            got.architecture,
            got.hidden,
            got.conditioning,
            want.architecture,
            want.hidden,
            want.conditioning
        )));
    }
    Ok(p)
}

/// Copies the value network of the run folder or checkpoint file `path` into `value`.
fn initial_value(path: &Path, value: &ValueNet) -> Result<(), RacingError> {
    use policies::ValueFunction;
    let file = if path.is_dir() {
        path.join(CHECKPOINT_FILE)
    } else {
        path.to_path_buf()
    };
    rl::checkpoint::load_network_weights(
        &file,
        rl::checkpoint::CheckpointNet::Value,
        &value.named_vars(),
    )
    .map_err(|e| RacingError::Config(format!("init_value {}: {e}", file.display())))
}

/// `MemAvailable` of `/proc/meminfo` (bytes); `None` where it cannot be read.
fn available_memory_bytes() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// The run's value network on its configured backend.
pub(super) fn value_net(
    cfg: &TrainConfig,
    obs_dim: usize,
    seed: u64,
) -> Result<ValueNet, RacingError> {
    let mut value = ValueNet::new(&cfg.value_config(obs_dim)?, seed)?;
    value.set_forward_backend(cfg.value_backend);
    Ok(value)
}
