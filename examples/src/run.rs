//! Loading trained policies for evaluation and flight: a policy file plus the environment
//! config it was trained with (`env.toml` beside it), so the observation is rebuilt exactly.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use policies::{ConditionedPolicy, Policy};
use quadsim::EnvConfig;

use crate::eval::Actor;
use crate::train::TrainError;

/// The shipped default run folder (`examples/assets/default`): a film*-c Split-S policy
/// conditioned on max TWR in `[1.6, 4.5]` (README.md).
pub const DEFAULT_POLICY_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/default");

/// A trained policy ready to fly.
pub struct LoadedPolicy {
    /// Display name (the run folder or file stem, or a user label).
    pub label: String,
    /// The file it came from.
    pub path: PathBuf,
    /// The network.
    pub policy: Policy,
    /// The environment it was trained in, without the training-only randomization
    /// ([`EnvConfig::without_randomization`]): what evaluation and flight use.
    pub env: EnvConfig,
}

impl LoadedPolicy {
    /// Loads `path`: a run folder (holding `policy.safetensors` and `env.toml`) or a policy
    /// file with `env.toml` in the same folder.
    pub fn load(path: &Path) -> Result<Self, TrainError> {
        let (file, dir) = if path.is_dir() {
            (path.join("policy.safetensors"), path.to_path_buf())
        } else {
            (
                path.to_path_buf(),
                path.parent().map(Path::to_path_buf).unwrap_or_default(),
            )
        };
        let policy = Policy::load(&file)?;
        let env_path = dir.join("env.toml");
        let env = EnvConfig::from_toml_file(&env_path)
            .map_err(|e| TrainError::Io {
                path: env_path.clone(),
                message: format!("the environment config of this policy: {e}"),
            })?
            .without_randomization();
        let expect = env.observation.dim();
        if policy.obs_dim() != expect {
            return Err(TrainError::Config(format!(
                "{}: the policy takes {} observations but {} describes {}",
                file.display(),
                policy.obs_dim(),
                env_path.display(),
                expect
            )));
        }
        let label = if path.is_dir() {
            path.file_name()
        } else {
            path.file_stem()
        }
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "policy".into());
        Ok(Self {
            label,
            path: file,
            policy,
            env,
        })
    }

    /// Loads `path` as [`Self::load`] does, or the shipped default ([`DEFAULT_POLICY_DIR`])
    /// when `None`.
    pub fn load_or_default(path: Option<&Path>) -> Result<Self, TrainError> {
        Self::load(path.unwrap_or_else(|| Path::new(DEFAULT_POLICY_DIR)))
    }

    /// Whether the network reads the conditioning (all but `fixed`).
    pub fn sees_conditioning(&self) -> bool {
        self.policy.cond_dim() > 0
    }

    /// A deterministic actor (mean action, clipped to `[-1, 1]`).
    pub fn actor(&self) -> PolicyActor<'_> {
        PolicyActor {
            policy: &self.policy,
        }
    }
}

/// Deterministic actor over a candle [`Policy`] (batch 1).
pub struct PolicyActor<'a> {
    policy: &'a Policy,
}

impl Actor for PolicyActor<'_> {
    fn act(&mut self, obs: &[f32], cond: &[f32], action: &mut [f32]) {
        let d = self.policy.cond_dim();
        let cond = &cond[..d.min(cond.len())];
        let run = || -> candle_core::Result<Vec<f32>> {
            let o = Tensor::from_slice(obs, (1, obs.len()), &Device::Cpu)?;
            let c = Tensor::from_slice(cond, (1, cond.len()), &Device::Cpu)?;
            self.policy.mean(&o, &c)?.flatten_all()?.to_vec1::<f32>()
        };
        match run() {
            Ok(a) => {
                for (dst, src) in action.iter_mut().zip(a) {
                    *dst = src.clamp(-1.0, 1.0);
                }
            }
            // Sizes are checked at load time; a failure here leaves a hover-ish zero action.
            Err(_) => action.iter_mut().for_each(|x| *x = 0.0),
        }
    }
}
