//! Your own conditioned network: built from `film` layers, saved, loaded and deployed.
//!
//! The seven architectures of [`crate::Policy`] cover the paper; any other network is built
//! directly from the `ucnc-film` crate (`Film`, `FilmStar`, `MultiHead`, the encoders) on
//! candle-nn, as in candle: a config struct and a constructor taking a `VarBuilder`, one
//! constructor for training (a fresh [`film::SeededVarMap`]) and for inference (the tensors of
//! a file). This module gives such a network a file and a deployment call:
//!
//! - [`save_net`]`(path, &config, &vars)`: the variables (`F32`) and the config (JSON, any
//!   serde type) in one safetensors file, written atomically; metadata
//!   `format = "policies/v1"`, `kind = "custom"`, `config`.
//! - [`load_net`]`(path)`: the config and a `VarBuilder` over the file's tensors; call your
//!   constructor with them to get the trained network back.
//! - [`CandleDeploy`]: mean actions of any [`ConditionedPolicy`] (your network, once it
//!   implements the trait, e.g. to train it with `ucnc-rl`) from `&[f32]` rows, one row
//!   ([`CandleDeploy::act`]) or a batch ([`CandleDeploy::act_batch`]), through candle on the
//!   CPU. (The candle-free, allocation-free [`crate::DeployPolicy`] knows only the seven
//!   architectures.)
//!
//! **Raw or encoded conditioning.** `film` layers take the *encoded* conditioning (e.g.
//! [`film::ContinuousEncoder`] maps each declared range to `[-1, 1]`): a custom network encodes
//! the raw knob itself before `forward_cond`. [`crate::Policy`], [`ConditionedPolicy`] and
//! [`CandleDeploy`] take *raw* values in physical units and encode inside.
//!
//! ```
//! use candle_core::{DType, Device, Module, Tensor};
//! use candle_nn::VarBuilder;
//! use film::{film, CondRange, ConditionedModule, ContinuousEncoder, Film, FilmConfig, SeededVarMap};
//! use serde::{Deserialize, Serialize};
//!
//! #[derive(Serialize, Deserialize)]
//! struct NetConfig { input: usize, width: usize, knob: CondRange }
//!
//! struct Net { fc: candle_nn::Linear, film: Film, out: candle_nn::Linear, enc: ContinuousEncoder }
//!
//! impl Net {
//!     fn new(cfg: &NetConfig, vb: VarBuilder) -> candle_core::Result<Self> {
//!         Ok(Self {
//!             fc: candle_nn::linear(cfg.input, cfg.width, vb.pp("fc"))?,
//!             film: film(FilmConfig::new(cfg.width, 1), vb.pp("film"))?,
//!             out: candle_nn::linear(cfg.width, 1, vb.pp("out"))?,
//!             enc: ContinuousEncoder::new(&[cfg.knob]).map_err(candle_core::Error::wrap)?,
//!         })
//!     }
//!     /// `x: (b, input)`, raw knob `z: (b, 1)` -> `(b, 1)`
//!     fn forward(&self, x: &Tensor, z: &Tensor) -> candle_core::Result<Tensor> {
//!         let h = self.fc.forward(x)?.relu()?;
//!         let h = self.film.forward_cond(&h, &self.enc.encode(z)?)?; // film takes the encoding
//!         self.out.forward(&h)
//!     }
//! }
//!
//! let cfg = NetConfig { input: 3, width: 16, knob: CondRange::new(0.5, 2.0) };
//! let vars = SeededVarMap::new(0);
//! let net = Net::new(&cfg, vars.var_builder(DType::F32, &Device::Cpu)).unwrap();
//! // ... train the variables `vars.vars()` with any candle optimizer ...
//! let path = std::env::temp_dir().join(format!("custom_doc_{}.safetensors", std::process::id()));
//! ucnc_policies::save_net(&path, &cfg, &vars.vars()).unwrap();
//!
//! let (cfg2, vb) = ucnc_policies::load_net::<NetConfig>(&path).unwrap();
//! let back = Net::new(&cfg2, vb).unwrap();
//! let x = Tensor::ones((2, 3), DType::F32, &Device::Cpu).unwrap();
//! let z = Tensor::full(1.2f32, (2, 1), &Device::Cpu).unwrap();
//! let (a, b) = (net.forward(&x, &z).unwrap(), back.forward(&x, &z).unwrap());
//! assert_eq!(a.to_vec2::<f32>().unwrap(), b.to_vec2::<f32>().unwrap());
//! # std::fs::remove_file(&path).unwrap();
//! ```

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::error::{PolicyError, Result};
use crate::io::{load_tensors, save_tensors, FORMAT};
use crate::policy::ConditionedPolicy;

/// Value of the `kind` metadata key of a file written by [`save_net`].
pub const CUSTOM_KIND: &str = "custom";

/// Saves a custom network: its variables (as `F32`, under their names) and `config` (as JSON
/// in the `config` metadata key), atomically (temporary file, then rename).
///
/// # Errors
/// A config that does not serialize, a tensor that cannot be converted, or an I/O failure.
pub fn save_net<C: Serialize>(
    path: impl AsRef<Path>,
    config: &C,
    vars: &[(String, Var)],
) -> Result<()> {
    let cfg =
        serde_json::to_string(config).map_err(|e| PolicyError::InvalidConfig(e.to_string()))?;
    let tensors: Vec<(String, Tensor)> = vars
        .iter()
        .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
        .collect();
    let meta = HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        ("kind".to_string(), CUSTOM_KIND.to_string()),
        ("config".to_string(), cfg),
    ]);
    save_tensors(path, &tensors, meta)
}

/// Loads a file written by [`save_net`]: the config and a CPU `F32` `VarBuilder` over its
/// tensors, for the network's own constructor (a tensor the constructor asks for that the file
/// lacks, or of another shape, is the constructor's candle error).
///
/// # Errors
/// An unreadable or invalid file, a non-finite weight, a file of another kind (e.g. a
/// [`crate::Policy`] file), or a config that does not parse as `C`.
pub fn load_net<C: DeserializeOwned>(path: impl AsRef<Path>) -> Result<(C, VarBuilder<'static>)> {
    let path = path.as_ref();
    let f = load_tensors(path)?;
    let show = || path.display().to_string();
    let get = |key: &'static str| {
        f.metadata.get(key).ok_or_else(|| PolicyError::Metadata {
            path: show(),
            key,
            reason: "missing".into(),
        })
    };
    if get("format")? != FORMAT {
        return Err(PolicyError::Metadata {
            path: show(),
            key: "format",
            reason: format!("`{}`, expected `{FORMAT}`", get("format")?),
        });
    }
    let kind = get("kind")?;
    if kind != CUSTOM_KIND {
        return Err(PolicyError::WrongKind {
            path: show(),
            expected: CUSTOM_KIND.into(),
            found: kind.clone(),
        });
    }
    let cfg: C = serde_json::from_str(get("config")?).map_err(|e| PolicyError::Metadata {
        path: show(),
        key: "config",
        reason: e.to_string(),
    })?;
    Ok((
        cfg,
        VarBuilder::from_tensors(f.tensors, DType::F32, &Device::Cpu),
    ))
}

/// Deployment of any [`ConditionedPolicy`] through candle on the CPU: flat `&[f32]` rows of
/// raw observations and raw conditioning in, mean actions out. Allocates its tensors per
/// call; for the seven architectures [`crate::DeployPolicy`] is the allocation-free path.
#[derive(Debug, Clone)]
pub struct CandleDeploy<P> {
    policy: P,
}

impl<P: ConditionedPolicy> CandleDeploy<P> {
    /// Wraps a policy (trained, with its observation normalizer frozen in).
    pub fn new(policy: P) -> Self {
        Self { policy }
    }

    /// The wrapped policy.
    pub fn policy(&self) -> &P {
        &self.policy
    }

    /// Unwraps the policy.
    pub fn into_inner(self) -> P {
        self.policy
    }

    /// Mean action for one row.
    ///
    /// # Shapes
    /// `obs: obs_dim`, `cond: cond_dim`, `action_out: action_dim`.
    pub fn act(&self, obs: &[f32], cond: &[f32], action_out: &mut [f32]) -> Result<()> {
        self.act_batch(obs, cond, action_out)
    }

    /// Mean actions for `b = obs.len() / obs_dim` rows, in one candle forward.
    ///
    /// # Shapes
    /// `obs: (b, obs_dim)`, `cond: (b, cond_dim)`, `actions_out: (b, action_dim)`, flat
    /// row-major.
    ///
    /// # Errors
    /// [`PolicyError::Shape`] for buffers that do not hold `b` rows, or the network's error.
    pub fn act_batch(&self, obs: &[f32], cond: &[f32], actions_out: &mut [f32]) -> Result<()> {
        let p = &self.policy;
        let (n, c, a) = (p.obs_dim(), p.cond_dim(), p.action_dim());
        let b = obs.len().checked_div(n).unwrap_or(0);
        let shape = |what, expected, got| PolicyError::Shape {
            what,
            expected,
            got,
        };
        if b * n != obs.len() {
            return Err(shape("obs (a multiple of obs_dim)", (b + 1) * n, obs.len()));
        }
        if cond.len() != b * c {
            return Err(shape("cond (b * cond_dim)", b * c, cond.len()));
        }
        if actions_out.len() != b * a {
            return Err(shape("actions (b * action_dim)", b * a, actions_out.len()));
        }
        if b == 0 {
            return Ok(());
        }
        let o = Tensor::from_slice(obs, (b, n), &Device::Cpu)?;
        let z = Tensor::from_slice(cond, (b, c), &Device::Cpu)?;
        let m = p.mean(&o, &z)?.flatten_all()?.to_vec1::<f32>()?;
        actions_out.copy_from_slice(&m);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arch::Policy;
    use crate::config::{Architecture, ConditioningSpec, PolicyConfig};
    use crate::deploy::DeployPolicy;
    use crate::mlp::MlpPolicy;
    use film::CondRange;

    #[test]
    fn candle_deploy_matches_deploy_policy_and_per_row_calls() {
        let cond = ConditioningSpec::continuous(vec![CondRange::new(0.0, 1.0)]);
        let p = Policy::new(&PolicyConfig::new(Architecture::FilmStarC, 3, 2, cond), 4)
            .expect("policy");
        let mut d = DeployPolicy::from_policy(&p).expect("deploy");
        let c = CandleDeploy::new(p);
        let obs: Vec<f32> = (0..15).map(|i| (i as f32 * 0.37).sin()).collect();
        let z = [0.1f32, 0.3, 0.5, 0.7, 0.9];
        let mut batch = [0f32; 10];
        c.act_batch(&obs, &z, &mut batch).expect("batch");
        let mut plain = [0f32; 10];
        d.act_batch(&obs, &z, &mut plain).expect("deploy batch");
        for r in 0..5 {
            let mut one = [0f32; 2];
            c.act(&obs[3 * r..3 * r + 3], &z[r..r + 1], &mut one)
                .expect("one");
            for k in 0..2 {
                assert!((one[k] - batch[2 * r + k]).abs() < 1e-6);
                assert!((plain[2 * r + k] - batch[2 * r + k]).abs() < 1e-5);
            }
        }
        assert!(c.act_batch(&obs, &z[..4], &mut batch).is_err());
    }

    #[test]
    fn load_net_refuses_a_policy_file_and_round_trips_its_own() {
        let tmp = tempfile::tempdir().expect("temp dir");
        let dir = tmp.path();
        let p = MlpPolicy::new(2, 1, 1, &[4], film::Activation::Tanh, 0.0, 3).expect("mlp");
        let path = dir.join("net.safetensors");
        save_net(&path, &vec![2usize, 4], &p.named_vars()).expect("save");
        let (cfg, vb) = load_net::<Vec<usize>>(&path).expect("load");
        assert_eq!(cfg, [2, 4]);
        let w = vb.get((3, 4), "fc0.weight").expect("fc0.weight");
        let want = p.named_vars()[0].1.as_tensor().to_vec2::<f32>().expect("w");
        assert_eq!(w.to_vec2::<f32>().expect("w"), want);
        let policy_file = dir.join("policy.safetensors");
        let cond = ConditioningSpec::none();
        Policy::new(&PolicyConfig::new(Architecture::Fixed, 2, 1, cond), 0)
            .expect("policy")
            .save(&policy_file)
            .expect("save policy");
        assert!(matches!(
            load_net::<Vec<usize>>(&policy_file),
            Err(PolicyError::WrongKind { .. })
        ));
    }
}
