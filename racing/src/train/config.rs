//! The run's identity: [`TrainConfig`] (TOML, unknown fields refused, the `[env]` table merged
//! over [`default_training_env`]), its validation, the networks' configs it implies, and
//! [`config_diff`], the field-by-field comparison a resume is checked with.

use crate::RacingError;
use std::path::PathBuf;

use policies::{
    Architecture, CondRange, ConditioningSpec, ForwardBackend, GeneratorConfig, LogStdMode,
    PolicyConfig, ValueConfig, Warp,
};
use quadsim::{BuiltinTrack, ConditioningKind, ConditioningSampling, EnvConfig, TrackSource};
use rl::PpoConfig;
use serde::{Deserialize, Serialize};

use super::sections::{EvalDuringTraining, KickstartConfig};

use std::path::Path;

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
    /// Initial log-std of the Gaussian policy. Default -0.5 (docs/DESIGN.md section 6).
    pub log_std_init: f32,
    /// `shared` (default: one log-std for every knob setting) or `conditioned` (a log-std
    /// affine in the encoded knob, `policies::LogStdMode`). Not written while shared.
    #[serde(skip_serializing_if = "LogStdMode::is_shared")]
    pub log_std: LogStdMode,
    /// The scale on which both networks read the TWR knob: linear (default) or e.g.
    /// `{ log = { shift = 1.0 } }`, `ln(TWR - 1)`, which spreads the slow end, where a step of
    /// TWR changes the climb margin `(TWR - 1) g` the most (`policies::Warp`). Not written
    /// while linear.
    #[serde(skip_serializing_if = "Warp::is_linear")]
    pub twr_warp: Warp,
    /// The FiLM generator of the `film` architectures, the map from the encoded knob to the
    /// modulation `(gamma - 1, beta)`: `{ kind = "linear" }` (default, the paper's; the
    /// modulation is affine in the knob) or e.g. `{ kind = "mlp", hidden = 32, hidden_layers
    /// = 1, activation = { kind = "tanh" } }` (a modulation that can bend along the range,
    /// `policies::GeneratorConfig`). Both train on the raw-buffer path (the generator's
    /// products beside the fused trunk). Not written while linear.
    #[serde(skip_serializing_if = "is_linear_generator")]
    pub film_generator: GeneratorConfig,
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
    /// Start the value network from the one an earlier run trained: a run folder (its
    /// `checkpoint.safetensors`) or a checkpoint file; its width, inputs and conditioning
    /// ranges must equal this run's. Only the weights are read
    /// (`rl::checkpoint::load_network_weights`), so it needs [`TrainConfig::init_policy`]: the
    /// value network sees the observations through the fine-tuned policy's normalizer. With
    /// both from the same run, a fine-tune starts from both trained networks; a fresh value
    /// network's first estimates otherwise move a trained policy away from its line
    /// (RESULTS.md exp25). A relative path is relative to the working directory. Default none
    /// (a fresh value network).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_value: Option<PathBuf>,
    /// Evaluation during training and the choice of the policy the run writes
    /// ([`super::select`]): `[eval]` in TOML. Default none: the run writes its last policy.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub eval: Option<EvalDuringTraining>,
    /// An imitation term toward trained teachers on parts of the TWR range, added to PPO's
    /// loss ([`super::kickstart`]): `[kickstart]` in TOML. Default none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kickstart: Option<KickstartConfig>,
    /// The racing task.
    pub env: EnvConfig,
    /// The learner. Default [`crate::recipe::racing_ppo`]; fields a `[ppo]` table leaves out
    /// keep the racing recipe's values.
    pub ppo: PpoConfig,
}

fn is_linear_generator(g: &GeneratorConfig) -> bool {
    *g == GeneratorConfig::Linear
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
            log_std: LogStdMode::Shared,
            twr_warp: Warp::Linear,
            film_generator: GeneratorConfig::Linear,
            num_envs: 100,
            total_steps: 10_000_000,
            seed: 0,
            checkpoint_every: 10,
            policy_backend: ForwardBackend::Fused,
            value_backend: ForwardBackend::Fused,
            init_policy: None,
            init_value: None,
            eval: None,
            kickstart: None,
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
pub const RESUMABLE_FIELDS: [&str; 5] = [
    "total_steps",
    "checkpoint_every",
    "policy_backend",
    "value_backend",
    "eval",
];

impl TrainConfig {
    /// A config that trains in about a second, for smoke tests and examples: `num_envs`
    /// Square-track envs, `updates` PPO updates of 32 steps each (2 epochs of 2 minibatches),
    /// a 16 / 32-wide film*-c policy and value network, a checkpoint every update; the rest is
    /// [`TrainConfig::default`].
    pub fn tiny(num_envs: usize, updates: u64) -> Self {
        let mut c = TrainConfig {
            hidden: 16,
            value_hidden: 32,
            num_envs,
            total_steps: updates * num_envs as u64 * 32,
            checkpoint_every: 1,
            ..TrainConfig::default()
        };
        c.env.track = TrackSource::Builtin(BuiltinTrack::Square);
        c.ppo.n_steps = 32;
        c.ppo.n_epochs = 2;
        c.ppo.num_minibatches = 2;
        c
    }

    /// Reads a TOML config (unknown fields are errors) and validates it. A relative
    /// `track = { file = ... }` is taken relative to the folder of this file (as in
    /// [`EnvConfig::from_toml_file`]) and made absolute.
    pub fn from_toml_file(path: &Path) -> Result<Self, RacingError> {
        let s = std::fs::read_to_string(path).map_err(|e| RacingError::io(path, e))?;
        let mut c = Self::parse_toml(&s).map_err(|e| RacingError::io(path, e))?;
        if let TrackSource::File(t) = &c.env.track {
            if t.is_relative() {
                if let Some(dir) = path.parent() {
                    c.env.track = TrackSource::File(dir.join(t));
                }
            }
        }
        let c = c.with_absolute_paths()?;
        c.validate().map_err(|e| match e {
            RacingError::Config(m) => RacingError::Config(format!("{}: {m}", path.display())),
            other => RacingError::Io {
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
    pub fn to_toml(&self) -> Result<String, RacingError> {
        toml::to_string(self).map_err(|e| RacingError::Config(e.to_string()))
    }

    /// Checks the pieces and their agreement.
    pub fn validate(&self) -> Result<(), RacingError> {
        if self.num_envs == 0 || self.hidden == 0 || self.value_hidden == 0 || self.bins == 0 {
            return Err(RacingError::Config(
                "num_envs, hidden, value_hidden and bins must be >= 1".into(),
            ));
        }
        if self.num_envs > MAX_NUM_ENVS {
            return Err(RacingError::Config(format!(
                "num_envs = {} is more than the limit {MAX_NUM_ENVS} (the paper uses 100)",
                self.num_envs
            )));
        }
        if self.init_value.is_some() && self.init_policy.is_none() {
            return Err(RacingError::Config(
                "init_value needs init_policy: the value network reads the observations through \
                 the fine-tuned policy's normalizer"
                    .into(),
            ));
        }
        self.env.validate()?;
        self.ppo.validate_for(self.num_envs)?;
        if self.total_steps == 0 {
            return Err(RacingError::Config("total_steps must be >= 1".into()));
        }
        if self.architecture.uses_conditioning()
            && self.env.conditioning.kind == ConditioningKind::None
        {
            return Err(RacingError::Config(format!(
                "architecture {} needs a conditioning kind (twr, view or twr_view), got none",
                self.architecture
            )));
        }
        self.policy_config(1)?.validate()?;
        if !is_linear_generator(&self.film_generator) && !self.architecture.has_film() {
            return Err(RacingError::Config(format!(
                "film_generator is for the film architectures (film-c, film*-c, film*-d), got {}",
                self.architecture
            )));
        }
        if let Some(e) = &self.eval {
            e.validate()?;
        }
        if let Some(k) = &self.kickstart {
            k.validate()?;
            if self.env.conditioning.kind.dim() == 0 || !self.policy_sees_conditioning() {
                return Err(RacingError::Config(
                    "kickstart needs a policy that reads a knob: its teachers answer intervals of \
                     the TWR"
                        .into(),
                ));
            }
        }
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
    pub fn with_absolute_paths(mut self) -> Result<Self, RacingError> {
        if let TrackSource::File(p) = &self.env.track {
            if p.is_relative() {
                let abs = std::path::absolute(p).map_err(|e| RacingError::io(p, e))?;
                self.env.track = TrackSource::File(abs);
            }
        }
        if let Some(p) = &self.init_policy {
            if p.is_relative() {
                self.init_policy = Some(std::path::absolute(p).map_err(|e| RacingError::io(p, e))?);
            }
        }
        if let Some(p) = &self.init_value {
            if p.is_relative() {
                self.init_value = Some(std::path::absolute(p).map_err(|e| RacingError::io(p, e))?);
            }
        }
        if let Some(k) = &mut self.kickstart {
            for t in &mut k.teacher {
                if let Some(p) = &t.path {
                    if p.is_relative() {
                        t.path = Some(std::path::absolute(p).map_err(|e| RacingError::io(p, e))?);
                    }
                }
            }
        }
        Ok(self)
    }

    /// Whether the policy sees the conditioning (every architecture but `fixed`).
    pub fn policy_sees_conditioning(&self) -> bool {
        self.architecture.uses_conditioning()
    }

    /// Declared conditioning ranges of the env's conditioning kind, in vector order.
    pub fn cond_ranges(&self) -> Vec<CondRange> {
        let c = &self.env.conditioning;
        let twr =
            CondRange::new(c.twr_range[0] as f32, c.twr_range[1] as f32).with_warp(self.twr_warp);
        let view = CondRange::new(c.view_range_deg[0] as f32, c.view_range_deg[1] as f32);
        match c.kind {
            ConditioningKind::None => vec![],
            ConditioningKind::Twr => vec![twr],
            ConditioningKind::View => vec![view],
            ConditioningKind::TwrView => vec![twr, view],
        }
    }

    /// The policy network config for an observation of length `obs_dim`.
    pub fn policy_config(&self, obs_dim: usize) -> Result<PolicyConfig, RacingError> {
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
                .with_log_std_init(self.log_std_init)
                .with_log_std(self.log_std)
                .with_film_generator(self.film_generator),
        )
    }

    /// The value network config (same inputs as the policy, no FiLM).
    pub fn value_config(&self, obs_dim: usize) -> Result<ValueConfig, RacingError> {
        let p = self.policy_config(obs_dim)?;
        let mut v = ValueConfig::for_policy(&p);
        v.hidden = self.value_hidden;
        Ok(v)
    }

    /// The same config for architecture `arch`: a FiLM generator other than the linear one
    /// is kept where `arch` has FiLM (film-c, film*-c, film*-d) and reset to linear (not
    /// written) where it has none, so that one recipe trains every architecture.
    pub fn with_architecture(mut self, arch: Architecture) -> Self {
        self.architecture = arch;
        if !arch.has_film() {
            self.film_generator = GeneratorConfig::Linear;
        }
        self
    }

    /// A fixed-value reference config: `fixed` architecture trained at one TWR.
    pub fn fixed_twr_reference(&self, twr: f64) -> Self {
        // a fixed policy reads no knob: nothing to kickstart by interval
        let mut c = self.clone().with_architecture(Architecture::Fixed);
        c.kickstart = None;
        c.env.conditioning.kind = ConditioningKind::Twr;
        c.env.conditioning.sampling = ConditioningSampling::Fixed {
            twr,
            view_offset_deg: 0.0,
        };
        c
    }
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
