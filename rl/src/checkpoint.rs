//! Trainer checkpoints: one safetensors file, written atomically.
//!
//! Tensors in the file:
//! - `policy.<name>` / `value.<name>`: every variable of the networks (`named_vars()` names);
//! - `adam.m.<var>` / `adam.v.<var>`: AdamW moments of each of those variables;
//! - `obs_rms.mean`, `obs_rms.var` (f64), and `ret_rms.mean`, `ret_rms.var`, `ret_rms.returns`
//!   (f64) when reward scaling is on;
//! - `env_state` (u8): the env's [`VecEnv::save_state`] bytes, if it supports it;
//! - `meta` (u8): UTF-8 JSON of [`CheckpointMeta`] (config, env sizes, counters, RNG state);
//! - `run_config` (u8): the caller's UTF-8 run description ([`Trainer::set_run_config`]), if set.
//!
//! The file is written with [`policies::write_atomic`] (a hidden temporary file renamed over
//! `<path>`), so a crash never leaves a half-written checkpoint; a temporary left by a kill is
//! removed by [`policies::remove_stale_temporaries`]. Saving refuses a state with a non-finite
//! parameter or moment ([`RlError::Diverged`]), so the file on disk stays the last good one.
//! Loading checks the format tag, env sizes, every variable's name and shape, and that every
//! float is finite, and reports a [`RlError::CorruptCheckpoint`] or
//! [`RlError::CheckpointMismatch`]; loading never writes.

use std::collections::{HashMap, VecDeque};
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use policies::{ConditionedPolicy, ValueFunction};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::PpoConfig;
use crate::env::{EnvSpec, VecEnv};
use crate::error::{Result, RlError};
use crate::normalize::{RewardScaler, RunningMeanStd};
use crate::ppo::Trainer;

/// Format tag stored in every checkpoint.
pub const FORMAT: &str = "rl-ppo-checkpoint";
/// Format version.
pub const VERSION: u32 = 1;

/// JSON metadata of a checkpoint.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointMeta {
    /// Always [`FORMAT`].
    pub format: String,
    /// [`VERSION`] of the writer.
    pub version: u32,
    /// The run's PPO config.
    pub config: PpoConfig,
    /// `(num_envs, obs_dim, action_dim, cond_dim)` of the env.
    pub env: (usize, usize, usize, usize),
    /// Seed given to `Trainer::new`.
    pub seed: u64,
    /// Env steps so far.
    pub global_step: u64,
    /// Updates so far.
    pub updates: u64,
    /// AdamW step count.
    pub adam_step: u64,
    /// The trainer's RNG (ChaCha8: key, stream and word position).
    pub rng: ChaCha8Rng,
    /// Sample count of the observation normalizer.
    pub obs_rms_count: f64,
    /// Sample count and discount of the reward scaler, when reward scaling is on.
    pub ret_rms: Option<(f64, f64)>,
    /// Per-env return of the running episode.
    pub ep_return: Vec<f64>,
    /// Per-env length of the running episode.
    pub ep_length: Vec<u32>,
    /// Last finished episodes `(return, length)`.
    pub recent: Vec<(f64, u32)>,
    /// Names of the optimized variables (`policy.*` then `value.*`).
    pub var_names: Vec<String>,
    /// How many of `var_names` belong to the policy.
    pub n_policy_vars: usize,
    /// The current rate of [`crate::LrSchedule::AdaptiveKl`] (absent for other schedules and
    /// in checkpoints written before it existed).
    #[serde(default)]
    pub adaptive_lr: Option<f64>,
}

/// Every tensor of the safetensors file at `path`, by name; an unreadable file is an I/O
/// error, one that does not parse a [`RlError::CorruptCheckpoint`].
fn read_tensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    let bytes = std::fs::read(path).map_err(|e| RlError::io(path, e))?;
    candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(|e| {
        RlError::CorruptCheckpoint {
            path: path.to_path_buf(),
            reason: format!("not a readable safetensors file: {e}"),
        }
    })
}

/// Which network of a checkpoint [`load_network_weights`] reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CheckpointNet {
    /// The policy's variables (`policy.<name>` tensors).
    Policy,
    /// The value network's variables (`value.<name>` tensors).
    Value,
}

impl CheckpointNet {
    fn prefix(self) -> &'static str {
        match self {
            Self::Policy => "policy",
            Self::Value => "value",
        }
    }
}

/// Copies one network's weights out of a checkpoint written by [`Trainer::save_checkpoint`]
/// into `vars` (that network's `named_vars()`, e.g. of a fresh [`policies::ValueNet`] built with
/// the checkpointed run's config): for fine-tuning with the value network an earlier run
/// trained, instead of a fresh one whose first estimates push a trained policy around.
///
/// Reads only the weights: not the optimizer's moments, the normalizers or the counters.
/// Every variable needs a tensor `<policy|value>.<name>` of its shape and dtype, and every
/// float must be finite; everything is checked before the first variable is written, so on an
/// error `vars` keep their values.
pub fn load_network_weights(path: &Path, net: CheckpointNet, vars: &[(String, Var)]) -> Result<()> {
    let (corrupt, mismatch) = read_errors(path);
    let tensors = read_tensors(path)?;
    if !tensors.contains_key("meta") {
        return Err(corrupt(
            "no `meta` tensor: not a trainer checkpoint (a saved policy or value file is not one)"
                .into(),
        ));
    }
    let mut loaded = Vec::with_capacity(vars.len());
    for (name, var) in vars {
        let key = format!("{}.{name}", net.prefix());
        let t = tensors
            .get(&key)
            .ok_or_else(|| mismatch(format!("missing tensor `{key}`")))?;
        fits(&key, t, var).map_err(&mismatch)?;
        if let Some((index, value)) = first_non_finite(t)? {
            return Err(corrupt(format!(
                "tensor `{key}` holds a non-finite value ({value} at flat index {index})"
            )));
        }
        loaded.push(t);
    }
    for ((_, var), t) in vars.iter().zip(loaded) {
        var.set(t)?;
    }
    Ok(())
}

/// The two ways reading the checkpoint at `path` fails, from their reason: its contents are
/// not a consistent checkpoint ([`RlError::CorruptCheckpoint`]), or it does not fit the
/// networks or env it is loaded for ([`RlError::CheckpointMismatch`]).
fn read_errors(
    path: &Path,
) -> (
    impl Fn(String) -> RlError + '_,
    impl Fn(String) -> RlError + '_,
) {
    let corrupt = move |reason| RlError::CorruptCheckpoint {
        path: path.to_path_buf(),
        reason,
    };
    let mismatch = move |reason| RlError::CheckpointMismatch {
        path: path.to_path_buf(),
        reason,
    };
    (corrupt, mismatch)
}

/// Why tensor `key` of a checkpoint cannot be loaded into `var`, unless it has its shape and
/// dtype.
fn fits(key: &str, t: &Tensor, var: &Var) -> std::result::Result<(), String> {
    if t.shape() == var.shape() && t.dtype() == var.dtype() {
        Ok(())
    } else {
        Err(format!(
            "`{key}` is {:?} {:?}, the network's variable is {:?} {:?}",
            t.dtype(),
            t.shape(),
            var.dtype(),
            var.shape()
        ))
    }
}

/// The first NaN / infinite entry of a float tensor (`None` for other dtypes or all finite).
fn first_non_finite(t: &Tensor) -> Result<Option<(usize, f64)>> {
    let v: Vec<f64> = match t.dtype() {
        DType::F32 | DType::F64 => t.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?,
        _ => return Ok(None),
    };
    Ok(v.iter().copied().enumerate().find(|(_, x)| !x.is_finite()))
}

fn spec_tuple(s: EnvSpec) -> (usize, usize, usize, usize) {
    (s.num_envs, s.obs_dim, s.action_dim, s.cond_dim)
}

fn f64_tensor(x: &[f64]) -> Result<Tensor> {
    Ok(Tensor::from_slice(x, x.len(), &Device::Cpu)?)
}

fn u8_tensor(x: &[u8]) -> Result<Tensor> {
    Ok(Tensor::from_slice(x, x.len(), &Device::Cpu)?)
}

impl<P: ConditionedPolicy, V: ValueFunction> Trainer<P, V> {
    /// Write a checkpoint of the whole training state to `path` (temp file + rename). The
    /// parent folder is created if needed.
    pub fn save_checkpoint<E: VecEnv>(&self, path: &Path, env: &E) -> Result<()> {
        // A checkpoint is the last good state of a run: never overwrite it with a diverged one.
        self.check_finite_state()?;
        let mut t: HashMap<String, Tensor> = HashMap::new();
        let (ms, vs) = self.opt.moments_as_tensors()?;
        for (i, name) in self.var_names.iter().enumerate() {
            t.insert(name.clone(), self.opt.vars()[i].as_tensor().copy()?);
            t.insert(format!("adam.m.{name}"), ms[i].clone());
            t.insert(format!("adam.v.{name}"), vs[i].clone());
        }
        t.insert("obs_rms.mean".into(), f64_tensor(&self.obs_rms.mean)?);
        t.insert("obs_rms.var".into(), f64_tensor(&self.obs_rms.var)?);
        if let Some(s) = &self.reward_scaler {
            t.insert("ret_rms.mean".into(), f64_tensor(&s.rms.mean)?);
            t.insert("ret_rms.var".into(), f64_tensor(&s.rms.var)?);
            t.insert("ret_rms.returns".into(), f64_tensor(&s.returns)?);
        }
        if self.env_ready {
            if let Some(state) = env.save_state() {
                if !state.is_empty() {
                    t.insert("env_state".into(), u8_tensor(&state)?);
                }
            }
        }
        let meta = CheckpointMeta {
            format: FORMAT.into(),
            version: VERSION,
            config: self.cfg.clone(),
            env: spec_tuple(self.spec),
            seed: self.seed,
            global_step: self.global_step,
            updates: self.updates,
            adam_step: self.opt.step,
            rng: self.rng.clone(),
            obs_rms_count: self.obs_rms.count,
            ret_rms: self.reward_scaler.as_ref().map(|s| (s.rms.count, s.gamma)),
            ep_return: self.ep_return.clone(),
            ep_length: self.ep_length.clone(),
            recent: self.recent.iter().copied().collect(),
            var_names: self.var_names.clone(),
            n_policy_vars: self.n_policy_vars,
            adaptive_lr: matches!(self.cfg.lr_schedule, crate::LrSchedule::AdaptiveKl { .. })
                .then_some(self.adaptive_lr),
        };
        t.insert("meta".into(), u8_tensor(&serde_json::to_vec(&meta)?)?);
        if let Some(text) = &self.run_config {
            t.insert("run_config".into(), u8_tensor(text.as_bytes())?);
        }
        if let Some(dir) = path.parent() {
            if !dir.as_os_str().is_empty() {
                std::fs::create_dir_all(dir).map_err(|e| RlError::io(dir, e))?;
            }
        }
        let mut named: Vec<(String, Tensor)> = t.into_iter().collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let data = policies::serialize_tensors(path, &named, None)?;
        policies::write_atomic(path, &data)?;
        Ok(())
    }

    /// Continue a run from a checkpoint written by [`Trainer::save_checkpoint`]. `policy` and
    /// `value` must be built with the same architecture as the checkpointed ones (their weights
    /// are overwritten) and `spec` must equal the checkpointed env's sizes. The config comes from
    /// the checkpoint. At the next [`Trainer::train`] the env is restored from the saved env
    /// state (exact resume) or, if there is none, reset with a seed derived from the update count.
    pub fn resume(path: &Path, policy: P, value: V, spec: EnvSpec) -> Result<Self> {
        let (corrupt, mismatch) = read_errors(path);
        let tensors = read_tensors(path)?;
        let get = |name: &str| -> Result<&Tensor> {
            tensors
                .get(name)
                .ok_or_else(|| corrupt(format!("missing tensor `{name}`")))
        };
        let mut names: Vec<&String> = tensors.keys().collect();
        names.sort();
        for name in names {
            if let Some((index, value)) = first_non_finite(&tensors[name])? {
                return Err(corrupt(format!(
                    "tensor `{name}` holds a non-finite value ({value} at flat index {index}); \
                     a checkpoint of a diverged run cannot be resumed"
                )));
            }
        }
        let meta_t = get("meta")?;
        if meta_t.dtype() != DType::U8 {
            return Err(corrupt("`meta` is not u8".into()));
        }
        let meta: CheckpointMeta = serde_json::from_slice(&meta_t.to_vec1::<u8>()?)
            .map_err(|e| corrupt(format!("bad metadata: {e}")))?;
        if meta.format != FORMAT || meta.version != VERSION {
            return Err(mismatch(format!(
                "format {} v{} (this build reads {FORMAT} v{VERSION})",
                meta.format, meta.version
            )));
        }
        if meta.env != spec_tuple(spec) {
            return Err(mismatch(format!(
                "env sizes (num_envs, obs, action, cond) = {:?} in the checkpoint, {:?} here",
                meta.env,
                spec_tuple(spec)
            )));
        }
        let mut tr = Trainer::new(meta.config.clone(), policy, value, spec, meta.seed)
            .map_err(|e| mismatch(format!("checkpointed config/networks rejected: {e}")))?;
        if tr.var_names != meta.var_names || tr.n_policy_vars != meta.n_policy_vars {
            return Err(mismatch(format!(
                "network variables differ: checkpoint has {:?}, networks have {:?}",
                meta.var_names, tr.var_names
            )));
        }
        let f64s = |name: &str, len: usize| -> Result<Vec<f64>> {
            let t = get(name)?;
            if t.dtype() != DType::F64 || t.elem_count() != len {
                return Err(corrupt(format!("`{name}` is not f64 of length {len}")));
            }
            Ok(t.to_vec1::<f64>()?)
        };
        // Validate everything before touching the networks.
        let mut loaded = Vec::new();
        for (i, name) in tr.var_names.iter().enumerate() {
            let var = &tr.opt.vars()[i];
            let mut three = Vec::new();
            for key in [
                name.clone(),
                format!("adam.m.{name}"),
                format!("adam.v.{name}"),
            ] {
                let t = get(&key)?;
                fits(&key, t, var).map_err(&mismatch)?;
                three.push(t.clone());
            }
            loaded.push(three);
        }
        let obs_mean = f64s("obs_rms.mean", spec.obs_dim)?;
        let obs_var = f64s("obs_rms.var", spec.obs_dim)?;
        let scaler = match meta.ret_rms {
            Some((count, gamma)) => Some(RewardScaler {
                rms: RunningMeanStd {
                    mean: f64s("ret_rms.mean", 1)?,
                    var: f64s("ret_rms.var", 1)?,
                    count,
                },
                returns: f64s("ret_rms.returns", spec.num_envs)?,
                gamma,
            }),
            None => None,
        };
        if meta.ep_return.len() != spec.num_envs || meta.ep_length.len() != spec.num_envs {
            return Err(corrupt("episode trackers have the wrong length".into()));
        }
        let run_config = match tensors.get("run_config") {
            Some(t) if t.dtype() == DType::U8 => Some(
                String::from_utf8(t.to_vec1::<u8>()?)
                    .map_err(|_| corrupt("`run_config` is not UTF-8".into()))?,
            ),
            Some(_) => return Err(corrupt("`run_config` is not u8".into())),
            None => None,
        };
        let env_state = match tensors.get("env_state") {
            Some(t) if t.dtype() == DType::U8 => Some(t.to_vec1::<u8>()?),
            Some(_) => return Err(corrupt("`env_state` is not u8".into())),
            None => None,
        };
        for (i, three) in loaded.iter().enumerate() {
            tr.opt.vars()[i].set(&three[0])?;
            tr.opt.m[i] = three[1].flatten_all()?.to_vec1::<f32>()?;
            tr.opt.v[i] = three[2].flatten_all()?.to_vec1::<f32>()?;
        }
        tr.opt.step = meta.adam_step;
        if let Some(lr) = meta.adaptive_lr {
            tr.adaptive_lr = lr;
        }
        tr.obs_rms = RunningMeanStd {
            mean: obs_mean,
            var: obs_var,
            count: meta.obs_rms_count,
        };
        tr.reward_scaler = scaler;
        tr.rng = meta.rng;
        tr.global_step = meta.global_step;
        tr.updates = meta.updates;
        tr.ep_return = meta.ep_return;
        tr.ep_length = meta.ep_length;
        tr.recent = VecDeque::from(meta.recent);
        tr.pending_env_state = env_state;
        tr.run_config = run_config;
        tr.env_ready = false;
        tr.resumed_from = Some(path.to_path_buf());
        tr.push_normalizer()?;
        Ok(tr)
    }
}
