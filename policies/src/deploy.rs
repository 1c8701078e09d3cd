//! The deployment path: a plain-Rust forward of a loaded policy.
//!
//! [`DeployPolicy`] is a std wrapper over [`ucnc_deploy::Policy`](dp::Policy), the `no_std` forward a
//! flight controller runs (crate `ucnc-deploy`, folder `deploy/`): one forward
//! implementation for the host and the robot. It copies the weights out of a [`Policy`] once,
//! into padded row-major `f32` buffers, and preallocates every intermediate buffer.
//! [`DeployPolicy::act`] then computes the **mean action** for one observation with no candle
//! call and no heap allocation (checked by the `deploy_alloc` test with a counting global
//! allocator); [`DeployPolicy::act_batch`] does the same for a batch of rows (e.g. several
//! robots, or a sweep of the knob). It evaluates exactly the equations of the candle forward
//! (see [`crate::arch`]), in `f32`; results agree with candle within `1e-5` (the
//! `deploy_equivalence` property test), differences coming only from the summation order
//! inside dot products. Its outputs are the bits the implementation before `ucnc-deploy` gave
//! (the `deploy_bits` test against a recorded fixture).
//!
//! [`DeployPolicy::act`] is the raw mean, unclamped and unchecked beyond lengths, as training
//! and distillation use it; [`DeployPolicy::act_checked`] is `ucnc_deploy`'s checked call
//! (finite inputs, knobs clamped to their trained range, actions clamped to `[-1, 1]`) for a
//! controller. [`DeployPolicy::load`] reads the file with [`Policy::load`] (candle and
//! safetensors); a robot without candle reads the same file with
//! [`ucnc_deploy::Policy::from_bytes`](dp::Policy::from_bytes).

use std::path::Path;

use candle_core::Var;

use crate::arch::Policy;
use crate::config::Architecture;
use crate::error::{PolicyError, Result};
use crate::policy::ConditionedPolicy;
use ::deploy as dp;
use ::deploy::{Kernel, OBS_NORM_MEAN, OBS_NORM_STD};

/// A policy ready for the robot: `&[f32]` in, mean action out, no allocation per call.
///
/// ```
/// use ucnc_policies::{Architecture, CondRange, ConditioningSpec, DeployPolicy, Policy, PolicyConfig};
/// let twr = ConditioningSpec::continuous(vec![CondRange::new(1.6, 4.5)]);
/// let p = Policy::new(&PolicyConfig::new(Architecture::FilmStarC, 18, 4, twr), 0).unwrap();
/// let mut d = DeployPolicy::from_policy(&p).unwrap();
/// let mut action = [0f32; 4];
/// d.act(&[0.0; 18], &[3.0], &mut action).unwrap();
/// ```
#[derive(Debug, Clone)]
pub struct DeployPolicy {
    arch: Architecture,
    inner: dp::Policy,
}

/// A `ucnc-deploy` error as a [`PolicyError`]: wrong lengths as [`PolicyError::Shape`] under
/// the names `DeployPolicy` always used, the rest as its `From` conversion does.
fn policy_error(e: dp::Error) -> PolicyError {
    match e {
        dp::Error::Length {
            what,
            expected,
            got,
        } => PolicyError::Shape {
            what: match what {
                "observation" => "deploy obs",
                "conditioning" => "deploy cond",
                "action" => "deploy action",
                other => other,
            },
            expected,
            got,
        },
        other => PolicyError::from(other),
    }
}

impl DeployPolicy {
    /// Copies the weights, normalizer and encoders out of `p`.
    pub fn from_policy(p: &Policy) -> Result<Self> {
        let cfg = p.config();
        let vars: Vec<(String, Var)> = p.named_vars();
        let mut owned: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::with_capacity(vars.len() + 2);
        for (name, v) in &vars {
            let t = v.as_tensor();
            owned.push((
                name.clone(),
                t.dims().to_vec(),
                t.flatten_all()?.to_vec1::<f32>()?,
            ));
        }
        let norm = p.core().normalizer();
        let n = cfg.obs_dim;
        owned.push((OBS_NORM_MEAN.into(), vec![n], norm.mean().to_vec()));
        owned.push((OBS_NORM_STD.into(), vec![n], norm.std().to_vec()));
        let refs: Vec<dp::TensorRef<'_>> = owned
            .iter()
            .map(|(name, shape, data)| dp::TensorRef {
                name,
                shape,
                data: dp::TensorData::F32(data),
            })
            .collect();
        let inner = dp::Policy::from_tensors(cfg.clone(), &refs).map_err(policy_error)?;
        Ok(Self {
            arch: cfg.architecture,
            inner,
        })
    }

    /// Loads a policy file ([`Policy::load`], candle is used here only) and prepares it.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        Self::from_policy(&Policy::load(path)?)
    }

    /// The architecture.
    pub fn architecture(&self) -> Architecture {
        self.arch
    }

    /// Observation length.
    pub fn obs_dim(&self) -> usize {
        self.inner.obs_dim()
    }

    /// Raw conditioning length (`fixed` ignores its conditioning; any length is accepted).
    pub fn cond_dim(&self) -> usize {
        self.inner.cond_dim()
    }

    /// Action length.
    pub fn action_dim(&self) -> usize {
        self.inner.action_dim()
    }

    /// The matrix kernel in use (the fastest one the CPU supports, unless set).
    pub fn kernel(&self) -> Kernel {
        self.inner.kernel()
    }

    /// Selects the matrix kernel (for testing and timing). Errors if the CPU lacks it.
    pub fn set_kernel(&mut self, kernel: Kernel) -> Result<()> {
        self.inner.set_kernel(kernel).map_err(|_| {
            PolicyError::InvalidConfig(format!("{kernel:?} kernel not supported by this CPU"))
        })
    }

    /// The `ucnc-deploy` policy underneath (its settings: action bounds, out-of-range knobs).
    pub fn inner(&self) -> &dp::Policy {
        &self.inner
    }

    /// The `ucnc-deploy` policy underneath, mutably.
    pub fn inner_mut(&mut self) -> &mut dp::Policy {
        &mut self.inner
    }

    /// Mean action for one raw observation and raw conditioning row: the raw network output,
    /// **unclamped**, values unchecked (a NaN input gives a NaN action; an out-of-range knob
    /// extrapolates), as training and distillation use it ([`ucnc_deploy::Policy::mean`](dp::Policy::mean)).
    /// For a controller, [`DeployPolicy::act_checked`].
    ///
    /// Errors (without allocating) if `obs.len() != obs_dim`, `cond.len() != cond_dim` (not
    /// checked for `fixed`) or `action_out.len() != action_dim`.
    pub fn act(&mut self, obs: &[f32], cond: &[f32], action_out: &mut [f32]) -> Result<()> {
        self.inner.mean(obs, cond, action_out).map_err(policy_error)
    }

    /// The checked action of [`ucnc_deploy::Policy::act`](dp::Policy::act): errors on non-finite inputs and
    /// wrong lengths, knobs outside their trained range clamped (by default; see
    /// [`DeployPolicy::inner_mut`]), every component clamped to the action bounds (default
    /// `[-1, 1]`). Equal to [`DeployPolicy::act`] for in-range inputs and actions.
    pub fn act_checked(&mut self, obs: &[f32], cond: &[f32], action_out: &mut [f32]) -> Result<()> {
        self.inner.act(obs, cond, action_out).map_err(policy_error)
    }

    /// Mean actions for a batch of `b` rows: row `r` of `actions_out` is
    /// [`DeployPolicy::act`] of row `r` of `obs` and `cond` (the same kernels, row by row, so
    /// the results are bitwise those of `b` calls to `act`); no allocation.
    ///
    /// # Shapes
    /// `obs: (b, obs_dim)`, `cond: (b, cond_dim)` (ignored by `fixed`: any length),
    /// `actions_out: (b, action_dim)`, all flat row-major; `b = obs.len() / obs_dim`, `b = 0`
    /// allowed.
    ///
    /// # Errors
    /// [`PolicyError::Shape`] (before any row is computed) if `obs.len()` is not a multiple of
    /// `obs_dim`, or `cond` / `actions_out` do not have `b` rows.
    pub fn act_batch(&mut self, obs: &[f32], cond: &[f32], actions_out: &mut [f32]) -> Result<()> {
        let (n, c, a) = (self.obs_dim(), self.cond_dim(), self.action_dim());
        let b = obs.len() / n;
        let shape = |what, expected, got| PolicyError::Shape {
            what,
            expected,
            got,
        };
        if b * n != obs.len() {
            return Err(shape(
                "deploy batch obs (a multiple of obs_dim)",
                (b + 1) * n,
                obs.len(),
            ));
        }
        if actions_out.len() != b * a {
            return Err(shape(
                "deploy batch actions (b * action_dim)",
                b * a,
                actions_out.len(),
            ));
        }
        let uses_cond = self.arch.uses_conditioning();
        if uses_cond && cond.len() != b * c {
            return Err(shape("deploy batch cond (b * cond_dim)", b * c, cond.len()));
        }
        for (r, (o, out)) in obs
            .chunks_exact(n)
            .zip(actions_out.chunks_exact_mut(a))
            .enumerate()
        {
            let z = if uses_cond {
                &cond[r * c..(r + 1) * c]
            } else {
                &[][..]
            };
            self.act(o, z, out)?;
        }
        Ok(())
    }
}
