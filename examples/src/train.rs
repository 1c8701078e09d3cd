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
//! | `policy.safetensors` | the trained policy (weights, normalizer, config), written at the end |

use std::path::{Path, PathBuf};

use policies::{
    Architecture, CondRange, ConditioningSpec, ForwardBackend, Policy, PolicyConfig, ValueConfig,
    ValueNet,
};
use quadsim::{ConditioningKind, ConditioningSampling, EnvConfig, RaceVecEnv};
use rl::{PpoConfig, TrainOptions, TrainSummary, Trainer, VecEnv, CHECKPOINT_FILE};
use serde::{Deserialize, Serialize};

use crate::adapter::RlRaceEnv;

/// Everything that defines a training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Policy architecture (paper names: `fixed`, `naive-c`, ..., `film*-c`). Default `film*-c`.
    pub architecture: Architecture,
    /// Hidden width of the policy's two layers. Default 128 (paper Sec. IV-D).
    pub hidden: usize,
    /// Hidden width of the value network's two layers. Default 512 (4x, paper Sec. IV-D).
    pub value_hidden: usize,
    /// One-hot bins per conditioning dimension for the `-d` architectures. Default 14.
    pub bins: usize,
    /// Initial log-std of the Gaussian policy. Default -0.5 (DESIGN.md section 6).
    pub log_std_init: f32,
    /// Parallel environments. Default 100 (paper Sec. III-B.4).
    pub num_envs: usize,
    /// Environment steps to train for (all envs together). Default 10,000,000.
    pub total_steps: u64,
    /// Seed of network init, env resets, action noise and minibatch order. Default 0.
    pub seed: u64,
    /// Checkpoint every this many PPO updates (and at the end). Default 10.
    pub checkpoint_every: u64,
    /// How the policy's mean is computed in training: `fused` (default; the fused trunk of
    /// `policies::fused`, the same function, faster learner: `BENCHMARKS.md`) or `candle`
    /// (layer by layer; the shipped default policy was trained this way). Not saved with the
    /// policy: evaluation and deployment use their own paths.
    pub policy_backend: ForwardBackend,
    /// How the value network is computed in training: `fused` (default) or `candle`. With
    /// both backends `fused` the learner runs its whole update on raw buffers (`rl`'s flat
    /// path: no candle autograd, `BENCHMARKS.md`); any other choice runs through candle.
    pub value_backend: ForwardBackend,
    /// Start from this trained policy (a policy file, or a run folder holding
    /// `policy.safetensors`) instead of a fresh one: fine-tuning, e.g. with domain
    /// randomization. Its network config must equal this run's (log-std init aside); its
    /// observation normalizer seeds the running statistics with weight
    /// [`INIT_POLICY_OBS_COUNT`]. The value network starts fresh: see
    /// `ppo.policy_warmup_updates`. A relative path is relative to the working directory.
    /// Default none.
    pub init_policy: Option<PathBuf>,
    /// The racing task.
    pub env: EnvConfig,
    /// The learner.
    pub ppo: PpoConfig,
}

/// Weight (in observations) of the statistics a fine-tuned policy's normalizer brings: the
/// new run's observations move them at the rate of a run that had already seen ten million.
pub const INIT_POLICY_OBS_COUNT: f64 = 1e7;

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            architecture: Architecture::FilmStarC,
            hidden: 128,
            value_hidden: 512,
            bins: 14,
            log_std_init: -0.5,
            num_envs: 100,
            total_steps: 10_000_000,
            seed: 0,
            checkpoint_every: 10,
            policy_backend: ForwardBackend::Fused,
            value_backend: ForwardBackend::Fused,
            init_policy: None,
            env: default_training_env(),
            ppo: PpoConfig::default(),
        }
    }
}

/// Overwrites `base` with `over`, recursing into tables present in both that share a key
/// (a struct given in part). Tables with no key in common replace each other: they are
/// different variants of an enum (`track = { file = ... }` over `{ builtin = ... }`).
fn merge_toml(base: &mut toml::Value, over: toml::Value) {
    match (base, over) {
        (toml::Value::Table(b), toml::Value::Table(o)) if o.keys().any(|k| b.contains_key(k)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(slot) => merge_toml(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

/// The simulator's default task with the thrust limit enforced by the clamp alone.
///
/// Why no `r_twr` penalty by default: an untrained policy commands about `c_max / 2`, above the
/// limit at low TWR, and the exponential penalty then makes crashing at once the cheapest
/// behaviour. Measured on Split-S, film*-c, seed 1, 100 envs: with the penalty
/// (`twr_exponent = 2`) the mean episode length fell from 71 to 37 steps over the first 500k
/// steps; with the clamp alone it rose from 71 to 362 steps by 775k steps. With the clamp,
/// thrust above the user's limit buys nothing, so the knob acts through the dynamics; the
/// penalty stays available (`env.thrust_limit = "penalty_and_clamp"`).
pub fn default_training_env() -> EnvConfig {
    EnvConfig {
        thrust_limit: quadsim::ThrustLimitMode::Clamp,
        ..EnvConfig::default()
    }
}

/// A failure of a training run (bad config, I/O, learner or simulator error).
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The config is inconsistent.
    #[error("invalid training config: {0}")]
    Config(String),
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

fn io_err(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

impl TrainConfig {
    /// Reads a TOML config (unknown fields are errors) and validates it.
    pub fn from_toml_file(path: &Path) -> Result<Self, TrainError> {
        let s = std::fs::read_to_string(path).map_err(|e| io_err(path, e))?;
        let c = Self::parse_toml(&s).map_err(|e| io_err(path, e))?;
        c.validate()?;
        Ok(c)
    }

    /// Parses TOML. The fields an `[env]` table leaves out take the values of
    /// [`default_training_env`] (not of the simulator's `EnvConfig::default`), exactly as when
    /// the whole table is left out.
    ///
    /// Regression: a config with any `[env.*]` table (e.g. `[env.reset]`) used to fall back to
    /// the simulator's defaults for the rest of the env, silently switching the thrust limit
    /// from `clamp` to `penalty_and_clamp`.
    pub fn parse_toml(s: &str) -> Result<Self, toml::de::Error> {
        // first for its error messages (with line numbers), then over the training defaults
        let plain: Self = toml::from_str(s)?;
        let mut table: toml::Table = toml::from_str(s)?;
        let Some(user_env) = table.remove("env") else {
            return Ok(plain);
        };
        let mut env = toml::Value::try_from(default_training_env())
            .map_err(|e| <toml::de::Error as serde::de::Error>::custom(e.to_string()))?;
        merge_toml(&mut env, user_env);
        table.insert("env".into(), env);
        Self::deserialize(toml::Value::Table(table))
    }

    /// Serializes to TOML.
    pub fn to_toml(&self) -> Result<String, TrainError> {
        toml::to_string(self).map_err(|e| TrainError::Config(e.to_string()))
    }

    /// Checks the pieces and their agreement.
    pub fn validate(&self) -> Result<(), TrainError> {
        self.env.validate()?;
        self.ppo.validate_for(self.num_envs)?;
        if self.num_envs == 0 || self.hidden == 0 || self.value_hidden == 0 || self.bins == 0 {
            return Err(TrainError::Config(
                "num_envs, hidden, value_hidden and bins must be >= 1".into(),
            ));
        }
        if self.total_steps == 0 {
            return Err(TrainError::Config("total_steps must be >= 1".into()));
        }
        if self.architecture != Architecture::Fixed
            && self.env.conditioning.kind == ConditioningKind::None
        {
            return Err(TrainError::Config(format!(
                "architecture {} needs a conditioning kind (twr, view or twr_view), got none",
                self.architecture
            )));
        }
        self.policy_config(1)?.validate()?;
        Ok(())
    }

    /// Whether the policy sees the conditioning (every architecture but `fixed`).
    pub fn policy_sees_conditioning(&self) -> bool {
        self.architecture != Architecture::Fixed
    }

    /// Declared conditioning ranges of the env's conditioning kind, in vector order.
    pub fn cond_ranges(&self) -> Vec<CondRange> {
        let c = &self.env.conditioning;
        let twr = CondRange::new(c.twr_range[0] as f32, c.twr_range[1] as f32);
        let view = CondRange::new(c.view_range_deg[0] as f32, c.view_range_deg[1] as f32);
        match c.kind {
            ConditioningKind::None => vec![],
            ConditioningKind::Twr => vec![twr],
            ConditioningKind::View => vec![view],
            ConditioningKind::TwrView => vec![twr, view],
        }
    }

    /// The policy network config for an observation of length `obs_dim`.
    pub fn policy_config(&self, obs_dim: usize) -> Result<PolicyConfig, TrainError> {
        let mut p = PolicyConfig::new(self.architecture, obs_dim, 4);
        p.hidden = self.hidden;
        p.log_std_init = self.log_std_init;
        p.conditioning = if self.policy_sees_conditioning() {
            let ranges = self.cond_ranges();
            ConditioningSpec {
                bins: vec![self.bins; ranges.len()],
                ranges,
            }
        } else {
            ConditioningSpec::none()
        };
        Ok(p)
    }

    /// The value network config (same inputs as the policy, no FiLM).
    pub fn value_config(&self, obs_dim: usize) -> Result<ValueConfig, TrainError> {
        let p = self.policy_config(obs_dim)?;
        let mut v = ValueConfig::for_policy(&p);
        v.hidden = self.value_hidden;
        Ok(v)
    }

    /// A fixed-value reference config: `fixed` architecture trained at one TWR.
    pub fn fixed_twr_reference(&self, twr: f64) -> Self {
        let mut c = self.clone();
        c.architecture = Architecture::Fixed;
        c.env.conditioning.kind = ConditioningKind::Twr;
        c.env.conditioning.sampling = ConditioningSampling::Fixed {
            twr,
            view_offset_deg: 0.0,
        };
        c
    }
}

/// Builds the batched training environment for `cfg` (conditioning hidden from `fixed`).
pub fn make_env(cfg: &TrainConfig) -> Result<RlRaceEnv, TrainError> {
    let venv = RaceVecEnv::new(cfg.env.clone(), cfg.num_envs)?;
    Ok(if cfg.policy_sees_conditioning() {
        RlRaceEnv::new(venv)
    } else {
        RlRaceEnv::without_conditioning(venv)
    })
}

/// Writes `text` to `path` atomically (temp file in the same folder + rename).
pub fn write_atomic(path: &Path, text: &[u8]) -> Result<(), TrainError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).map_err(|e| io_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io_err(path, e))
}

/// Options of [`run_training`] that are not part of the run's identity.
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

/// What a finished (or paused) training call produced.
#[derive(Debug)]
pub struct RunResult {
    /// The learner's summary of this call.
    pub summary: TrainSummary,
    /// Where the policy was written (only when the run reached `total_steps`).
    pub policy_path: Option<PathBuf>,
    /// Environment steps done so far in the run.
    pub global_step: u64,
}

/// Trains `cfg` into the folder `out` (see the module docs for the files).
pub fn run_training(
    cfg: &TrainConfig,
    out: &Path,
    opts: &RunOptions,
) -> Result<RunResult, TrainError> {
    cfg.validate()?;
    std::fs::create_dir_all(out).map_err(|e| io_err(out, e))?;
    let cfg_path = out.join("train.toml");
    let ckpt = out.join(CHECKPOINT_FILE);
    let text = cfg.to_toml()?;
    if opts.resume {
        let old = TrainConfig::from_toml_file(&cfg_path)?;
        if old != *cfg {
            return Err(TrainError::Config(format!(
                "--resume: the config differs from the run's {}; resume with the same config",
                cfg_path.display()
            )));
        }
    } else if ckpt.exists() && !opts.overwrite {
        return Err(TrainError::Config(format!(
            "{} already holds a run; pass --resume to continue it or --overwrite to replace it",
            out.display()
        )));
    }
    write_atomic(&cfg_path, text.as_bytes())?;
    let env_text = toml::to_string(&cfg.env).map_err(|e| TrainError::Config(e.to_string()))?;
    write_atomic(&out.join("env.toml"), env_text.as_bytes())?;

    let metrics_path = out.join("metrics.jsonl");
    if !opts.resume && metrics_path.exists() {
        // A fresh run (a replaced one, or one that died before its first checkpoint) starts a
        // fresh log instead of appending to the old run's lines.
        std::fs::remove_file(&metrics_path).map_err(|e| io_err(&metrics_path, e))?;
    }
    let mut env = make_env(cfg)?;
    let spec = env.spec();
    let mut policy = match &cfg.init_policy {
        Some(p) => initial_policy(p, &cfg.policy_config(spec.obs_dim)?)?,
        None => Policy::new(&cfg.policy_config(spec.obs_dim)?, cfg.seed)?,
    };
    policy.set_forward_backend(cfg.policy_backend);
    let value_seed = cfg.seed.wrapping_add(1);
    let topts = TrainOptions {
        checkpoint_dir: Some(out.to_path_buf()),
        checkpoint_every: cfg.checkpoint_every,
        metrics_path: Some(metrics_path),
        progress_bar: opts.progress_bar,
        overwrite_checkpoint: opts.overwrite || opts.resume,
        max_updates: opts.max_updates,
    };
    let value = value_net(cfg, spec.obs_dim, value_seed)?;
    let (summary, global_step, policy) =
        train_with(cfg, &ckpt, opts.resume, policy, value, &mut env, &topts)?;
    let policy_path = if global_step >= cfg.total_steps {
        let p = out.join("policy.safetensors");
        policy.save(&p)?;
        Some(p)
    } else {
        None
    };
    Ok(RunResult {
        summary,
        policy_path,
        global_step,
    })
}

/// Loads the policy a fine-tuning run starts from and checks it fits the run's config.
fn initial_policy(path: &Path, want: &policies::PolicyConfig) -> Result<Policy, TrainError> {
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
        return Err(TrainError::Config(format!(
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

/// The run's value network on its configured backend.
fn value_net(cfg: &TrainConfig, obs_dim: usize, seed: u64) -> Result<ValueNet, TrainError> {
    let mut value = ValueNet::new(&cfg.value_config(obs_dim)?, seed)?;
    value.set_forward_backend(cfg.value_backend);
    Ok(value)
}

/// Builds (or resumes) the trainer and trains.
fn train_with(
    cfg: &TrainConfig,
    ckpt: &Path,
    resume: bool,
    policy: Policy,
    value: ValueNet,
    env: &mut RlRaceEnv,
    topts: &TrainOptions,
) -> Result<(TrainSummary, u64, Policy), TrainError> {
    let spec = env.spec();
    let mut trainer = if resume {
        Trainer::resume(ckpt, policy, value, spec)?
    } else {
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
    if resume {
        if let Some(p) = &topts.metrics_path {
            trim_metrics(p, trainer.updates())?;
        }
    }
    let summary = trainer.train(env, cfg.total_steps, topts)?;
    let step = trainer.global_step();
    let (policy, _) = trainer.into_parts();
    Ok((summary, step, policy))
}

/// Keeps the lines of the metrics log `path` up to update `last_update` (the checkpoint a run
/// resumes from) and drops the rest: updates after the last checkpoint are run again on resume,
/// and a line torn by a kill is not valid JSON. No file: nothing to do.
pub fn trim_metrics(path: &Path, last_update: u64) -> Result<(), TrainError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(io_err(path, e)),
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

/// Writes the policy held in the run folder's checkpoint (weights and observation normalizer)
/// to `out_file`, e.g. to evaluate a run that is still training. Returns the run's step count.
pub fn export_checkpoint_policy(run: &Path, out_file: &Path) -> Result<u64, TrainError> {
    let cfg = TrainConfig::from_toml_file(&run.join("train.toml"))?;
    let ckpt = run.join(CHECKPOINT_FILE);
    let env = make_env(&cfg)?;
    let spec = env.spec();
    let policy = Policy::new(&cfg.policy_config(spec.obs_dim)?, cfg.seed)?;
    let value = value_net(&cfg, spec.obs_dim, 0)?;
    let mut tr = Trainer::resume(&ckpt, policy, value, spec)?;
    tr.push_normalizer()?;
    tr.policy().save(out_file)?;
    Ok(tr.global_step())
}
