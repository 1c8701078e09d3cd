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
//! | `.lock` | the pid of the trainer working in the folder; held locked while it runs ([`crate::lock`]) |
//!
//! Every file is written atomically ([`policies::write_atomic`]); the temporaries a killed
//! trainer leaves are removed when the next one takes the folder's lock. A relative track file is
//! stored as an absolute path, so `eval` and `--resume` work from any folder. On resume only
//! [`RESUMABLE_FIELDS`] may change; any other difference between the run's config (as recorded
//! in its checkpoint) and the one given is refused, naming the fields.

use std::path::{Path, PathBuf};

use policies::{
    Architecture, CondRange, ConditioningSpec, ForwardBackend, Policy, PolicyConfig, ValueConfig,
    ValueNet,
};
use quadsim::{ConditioningKind, ConditioningSampling, EnvConfig, RaceVecEnv, TrackSource};
use rl::{PpoConfig, TrainOptions, TrainSummary, Trainer, VecEnv, CHECKPOINT_FILE};
use serde::{Deserialize, Serialize};

use crate::adapter::RlRaceEnv;
use crate::lock::RunLock;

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
    /// The learner. Default [`crate::recipe::racing_ppo`]; fields a `[ppo]` table leaves out
    /// keep the racing recipe's values.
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
            ppo: crate::recipe::racing_ppo(),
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

/// Most parallel environments a run may ask for (the paper uses 100).
pub const MAX_NUM_ENVS: usize = 100_000;

/// The fields of a [`TrainConfig`] that a resumed run may change: how long it runs, how often it
/// checkpoints and which (equivalent) forward path computes the networks. Everything else
/// defines the run, and a resume that changes it is refused.
pub const RESUMABLE_FIELDS: [&str; 4] = [
    "total_steps",
    "checkpoint_every",
    "policy_backend",
    "value_backend",
];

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

fn io_err(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

impl TrainConfig {
    /// Reads a TOML config (unknown fields are errors) and validates it. A relative
    /// `track = { file = ... }` is taken relative to the folder of this file (as in
    /// [`EnvConfig::from_toml_file`]) and made absolute.
    pub fn from_toml_file(path: &Path) -> Result<Self, TrainError> {
        let s = std::fs::read_to_string(path).map_err(|e| io_err(path, e))?;
        let mut c = Self::parse_toml(&s).map_err(|e| io_err(path, e))?;
        if let TrackSource::File(t) = &c.env.track {
            if t.is_relative() {
                if let Some(dir) = path.parent() {
                    c.env.track = TrackSource::File(dir.join(t));
                }
            }
        }
        let c = c.with_absolute_paths()?;
        c.validate().map_err(|e| match e {
            TrainError::Config(m) => TrainError::Config(format!("{}: {m}", path.display())),
            other => TrainError::Io {
                path: path.to_path_buf(),
                message: other.to_string(),
            },
        })?;
        Ok(c)
    }

    /// Parses TOML. The fields an `[env]` table leaves out take the values of
    /// [`default_training_env`] (not of the simulator's `EnvConfig::default`), and those a
    /// `[ppo]` table leaves out the values of [`crate::recipe::racing_ppo`] (not of
    /// `PpoConfig::default`), exactly as when the whole table is left out.
    ///
    /// Regression: a config with any `[env.*]` table (e.g. `[env.reset]`) used to fall back to
    /// the simulator's defaults for the rest of the env, silently switching the thrust limit
    /// from `clamp` to `penalty_and_clamp`.
    pub fn parse_toml(s: &str) -> Result<Self, toml::de::Error> {
        // first for its error messages (with line numbers), then over the training defaults
        let plain: Self = toml::from_str(s)?;
        let mut table: toml::Table = toml::from_str(s)?;
        let (user_env, user_ppo) = (table.remove("env"), table.remove("ppo"));
        if user_env.is_none() && user_ppo.is_none() {
            return Ok(plain);
        }
        let custom = |e: toml::ser::Error| <toml::de::Error as serde::de::Error>::custom(e);
        if let Some(user_env) = user_env {
            let mut env = toml::Value::try_from(default_training_env()).map_err(custom)?;
            merge_toml(&mut env, user_env);
            table.insert("env".into(), env);
        }
        if let Some(user_ppo) = user_ppo {
            let mut ppo = toml::Value::try_from(crate::recipe::racing_ppo()).map_err(custom)?;
            merge_toml(&mut ppo, user_ppo);
            table.insert("ppo".into(), ppo);
        }
        Self::deserialize(toml::Value::Table(table))
    }

    /// Serializes to TOML.
    pub fn to_toml(&self) -> Result<String, TrainError> {
        toml::to_string(self).map_err(|e| TrainError::Config(e.to_string()))
    }

    /// Checks the pieces and their agreement.
    pub fn validate(&self) -> Result<(), TrainError> {
        if self.num_envs == 0 || self.hidden == 0 || self.value_hidden == 0 || self.bins == 0 {
            return Err(TrainError::Config(
                "num_envs, hidden, value_hidden and bins must be >= 1".into(),
            ));
        }
        if self.num_envs > MAX_NUM_ENVS {
            return Err(TrainError::Config(format!(
                "num_envs = {} is more than the limit {MAX_NUM_ENVS} (the paper uses 100)",
                self.num_envs
            )));
        }
        self.env.validate()?;
        self.ppo.validate_for(self.num_envs)?;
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

    /// Rough peak memory of a training run (bytes) for an observation of length `obs_dim`: the
    /// rollout of `n_steps * num_envs` samples (observation, conditioning, action and six
    /// scalars per sample, the observation and conditioning held three times: raw and as the
    /// two networks' prepared inputs), plus 8 KiB of simulator state per environment.
    pub fn memory_estimate_bytes(&self, obs_dim: usize) -> u128 {
        let samples = self.ppo.n_steps as u128 * self.num_envs as u128;
        let cond = self.cond_ranges().len() as u128;
        let per_sample = 4 * (3 * (obs_dim as u128 + cond) + 4 + 6);
        samples * per_sample + self.num_envs as u128 * 8192
    }

    /// Makes a relative track file path absolute (against the current folder), so the config
    /// means the same file when read from another folder.
    pub fn with_absolute_paths(mut self) -> Result<Self, TrainError> {
        if let TrackSource::File(p) = &self.env.track {
            if p.is_relative() {
                let abs = std::path::absolute(p).map_err(|e| io_err(p, e))?;
                self.env.track = TrackSource::File(abs);
            }
        }
        if let Some(p) = &self.init_policy {
            if p.is_relative() {
                self.init_policy = Some(std::path::absolute(p).map_err(|e| io_err(p, e))?);
            }
        }
        Ok(self)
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
        // bins on every architecture (the `-c` ones ignore them), as in the policy files
        // already written: their configs compare equal
        let conditioning = if self.policy_sees_conditioning() {
            let ranges = self.cond_ranges();
            let bins = vec![self.bins; ranges.len()];
            ConditioningSpec::discrete(ranges, bins)
        } else {
            ConditioningSpec::none()
        };
        Ok(
            PolicyConfig::new(self.architecture, obs_dim, 4, conditioning)
                .with_hidden(self.hidden)
                .with_log_std_init(self.log_std_init),
        )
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

/// Writes `text` to `path` atomically ([`policies::write_atomic`]).
pub fn write_atomic(path: &Path, text: &[u8]) -> Result<(), TrainError> {
    Ok(policies::write_atomic(path, text)?)
}

/// The dotted names of the fields in which two configs differ (`ppo.learning_rate`,
/// `env.track`, ...), leaving out the top-level fields in `ignore`.
pub fn config_diff(a: &TrainConfig, b: &TrainConfig, ignore: &[&str]) -> Vec<String> {
    fn walk(prefix: &str, a: &toml::Value, b: &toml::Value, out: &mut Vec<String>) {
        match (a, b) {
            (toml::Value::Table(x), toml::Value::Table(y)) => {
                let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
                keys.sort();
                keys.dedup();
                for k in keys {
                    let name = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    match (x.get(k), y.get(k)) {
                        (Some(u), Some(v)) => walk(&name, u, v, out),
                        _ => out.push(name),
                    }
                }
            }
            (u, v) if u != v => out.push(prefix.to_string()),
            _ => {}
        }
    }
    let (Ok(x), Ok(y)) = (toml::Value::try_from(a), toml::Value::try_from(b)) else {
        return vec!["<config>".into()];
    };
    let mut out = Vec::new();
    walk("", &x, &y, &mut out);
    out.retain(|f| {
        !ignore
            .iter()
            .any(|i| f == i || f.starts_with(&format!("{i}.")))
    });
    out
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
///
/// Takes the folder's lock first ([`RunLock`]: a second trainer on the same folder gets
/// [`TrainError::Locked`]) and removes temporaries a killed trainer left. On resume, `cfg` may
/// differ from the run's `train.toml` and from the config recorded in its checkpoint only in
/// [`RESUMABLE_FIELDS`]; a changed `total_steps` is applied (and written to `train.toml`).
pub fn run_training(
    cfg: &TrainConfig,
    out: &Path,
    opts: &RunOptions,
) -> Result<RunResult, TrainError> {
    let cfg = &cfg.clone().with_absolute_paths()?;
    cfg.validate()?;
    std::fs::create_dir_all(out).map_err(|e| io_err(out, e))?;
    let _lock = RunLock::acquire(out)?;
    remove_stale_files(out)?;
    let cfg_path = out.join("train.toml");
    let ckpt = out.join(CHECKPOINT_FILE);
    let text = cfg.to_toml()?;
    if opts.resume {
        let old = TrainConfig::from_toml_file(&cfg_path)?;
        let diff = config_diff(&old, cfg, &RESUMABLE_FIELDS);
        if !diff.is_empty() {
            return Err(TrainError::Config(format!(
                "--resume: the config differs from the run's {} in {}; a resumed run may change \
                 only {}",
                cfg_path.display(),
                diff.join(", "),
                RESUMABLE_FIELDS.join(", ")
            )));
        }
        if !ckpt.exists() {
            return Err(TrainError::Config(format!(
                "--resume: {} has no checkpoint yet (the run stopped before its first); start it \
                 again with --overwrite",
                out.display()
            )));
        }
    } else if ckpt.exists() && !opts.overwrite {
        return Err(TrainError::Config(format!(
            "{} already holds a run; pass --resume to continue it or --overwrite to replace it",
            out.display()
        )));
    }

    let mut env = make_env(cfg)?;
    let spec = env.spec();
    let needed = cfg.memory_estimate_bytes(spec.obs_dim);
    if let Some(avail) = available_memory_bytes() {
        if needed > avail as u128 {
            return Err(TrainError::Config(format!(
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
    let value_seed = cfg.seed.wrapping_add(1);
    let value = value_net(cfg, spec.obs_dim, value_seed)?;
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

    write_atomic(&cfg_path, text.as_bytes())?;
    let env_text = toml::to_string(&cfg.env).map_err(|e| TrainError::Config(e.to_string()))?;
    write_atomic(&out.join("env.toml"), env_text.as_bytes())?;
    let metrics_path = out.join("metrics.jsonl");
    if opts.resume {
        trim_metrics(&metrics_path, trainer.updates())?;
    } else if metrics_path.exists() {
        // A fresh run (a replaced one, or one that died before its first checkpoint) starts a
        // fresh log instead of appending to the old run's lines.
        std::fs::remove_file(&metrics_path).map_err(|e| io_err(&metrics_path, e))?;
    }
    let topts = TrainOptions {
        checkpoint_dir: Some(out.to_path_buf()),
        checkpoint_every: cfg.checkpoint_every,
        metrics_path: Some(metrics_path),
        progress_bar: opts.progress_bar,
        overwrite_checkpoint: opts.overwrite || opts.resume,
        max_updates: opts.max_updates,
    };
    trainer.set_run_config(text);
    let summary = trainer.train(&mut env, cfg.total_steps, &topts)?;
    let global_step = trainer.global_step();
    let (policy, _) = trainer.into_parts();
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

/// Refuses a resume whose config differs from the one recorded in the checkpoint (a hand-edited
/// `train.toml`) outside [`RESUMABLE_FIELDS`]. Checkpoints that predate the record are checked
/// on what they hold: the PPO settings and the seed.
fn check_resumed(
    cfg: &TrainConfig,
    tr: &Trainer<Policy, ValueNet>,
    ckpt: &Path,
) -> Result<(), TrainError> {
    let diff = match tr.resumed_run_config() {
        Some(text) => {
            let recorded = TrainConfig::parse_toml(text).map_err(|e| TrainError::Io {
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
        Err(TrainError::Config(format!(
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
fn remove_stale_files(out: &Path) -> Result<(), TrainError> {
    policies::remove_stale_temporaries(out)?;
    for name in [
        "checkpoint.safetensors.tmp",
        "train.tmp",
        "env.tmp",
        "metrics.tmp",
    ] {
        let p = out.join(name);
        if p.is_file() {
            std::fs::remove_file(&p).map_err(|e| io_err(&p, e))?;
        }
    }
    Ok(())
}

/// `MemAvailable` of `/proc/meminfo` (bytes); `None` where it cannot be read.
fn available_memory_bytes() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// The run's value network on its configured backend.
fn value_net(cfg: &TrainConfig, obs_dim: usize, seed: u64) -> Result<ValueNet, TrainError> {
    let mut value = ValueNet::new(&cfg.value_config(obs_dim)?, seed)?;
    value.set_forward_backend(cfg.value_backend);
    Ok(value)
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
///
/// `out_file` must be a policy output path: named `*.safetensors`, not the run's checkpoint,
/// and, if it exists, a policy file (so an export never overwrites a checkpoint, a value
/// network or any other file).
pub fn export_checkpoint_policy(run: &Path, out_file: &Path) -> Result<u64, TrainError> {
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
fn check_policy_output_path(out_file: &Path, ckpt: &Path) -> Result<(), TrainError> {
    let refuse = |why: String| {
        Err(TrainError::Mismatch(format!(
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
