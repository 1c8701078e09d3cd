//! The value network: two wide hidden layers, no FiLM (paper Sec. III-B.1, IV-D).

use candle_core::{DType, Device, Module, Result, Tensor, Var};
use candle_nn::Linear;
use film::{ContinuousEncoder, SeededVarMap};

use crate::arch::ForwardBackend;
use crate::config::ValueConfig;
use crate::flat::{FlatEncoder, FlatNet};
use crate::layers::{check_2d, check_cond_batch, output_linear, Dense, ObsNormalizer};
use crate::policy::ValueFunction;
use crate::trunk::{FlatContext, Trunk};

/// `V(o, z) = out(f(fc2(f(fc1([x, c(z)])))))` with `x = (o - mu) / sigma` and `c(z)` the
/// continuous encoding (omitted when `cond_dim = 0`).
///
/// Tensors: `fc1.weight (W, n + d)`, `fc1.bias (W,)`, `fc2.weight (W, W)`, `fc2.bias (W,)`,
/// `out.weight (1, W)` (init `N(0, 1/W)`), `out.bias (1,)` (0), plus the non-trainable
/// `obs_norm.mean (n,)`, `obs_norm.std (n,)` in saved files.
///
/// [`ValueNet::set_forward_backend`]`(`[`ForwardBackend::Fused`]`)` computes the same function
/// on the fused kernels (ReLU / leaky ReLU; training only, not saved) and gives learners its
/// raw-buffer view ([`ValueFunction::flat_net`]).
///
/// # Shapes
/// `obs: (b, n)`, `cond: (b, d)` -> `(b,)`
#[derive(Debug, Clone)]
pub struct ValueNet {
    cfg: ValueConfig,
    backend: ForwardBackend,
    norm: ObsNormalizer,
    vars: SeededVarMap,
    cont: ContinuousEncoder,
    fc1: Dense,
    fc2: Dense,
    out: Linear,
}

impl ValueNet {
    /// Builds a fresh value network; weights from `ChaCha8Rng::seed_from_u64(seed)`.
    pub fn new(cfg: &ValueConfig, seed: u64) -> crate::error::Result<Self> {
        cfg.validate()?;
        let vars = SeededVarMap::new(seed);
        let vb = vars.var_builder(DType::F32, &Device::Cpu);
        let (n, d, w) = (cfg.obs_dim, cfg.cond_dim(), cfg.hidden);
        let fc1 = Dense::new(n + d, w, cfg.activation, vb.pp("fc1"))?;
        let fc2 = Dense::new(w, w, cfg.activation, vb.pp("fc2"))?;
        let out = output_linear(w, 1, 1.0, vb.pp("out"))?;
        Ok(Self {
            cfg: cfg.clone(),
            backend: ForwardBackend::default(),
            norm: ObsNormalizer::identity(n)?,
            vars,
            cont: ContinuousEncoder::new(&cfg.cond_ranges)?,
            fc1,
            fc2,
            out,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ValueConfig {
        &self.cfg
    }

    /// The frozen observation normalizer.
    pub fn normalizer(&self) -> &ObsNormalizer {
        &self.norm
    }

    /// Chooses how [`ValueFunction::value`] is computed (default [`ForwardBackend::Fused`],
    /// candle where it does not apply).
    pub fn set_forward_backend(&mut self, backend: ForwardBackend) {
        self.backend = backend;
    }

    /// How [`ValueFunction::value`] is computed.
    pub fn forward_backend(&self) -> ForwardBackend {
        self.backend
    }

    fn trunk(&self) -> Trunk<'_> {
        Trunk {
            fc1: &self.fc1,
            concat_cond: self.cfg.cond_dim() > 0,
            film: None,
            fc2: &self.fc2,
            out: &self.out,
        }
    }

    pub(crate) fn var_store(&self) -> &SeededVarMap {
        &self.vars
    }

    pub(crate) fn set_normalizer(&mut self, n: ObsNormalizer) {
        self.norm = n;
    }
}

impl ValueFunction for ValueNet {
    fn value(&self, obs: &Tensor, cond: &Tensor) -> Result<Tensor> {
        let b = check_2d(obs, self.cfg.obs_dim, "value obs")?;
        let x = self.norm.forward(obs)?;
        let e = if self.cfg.cond_dim() == 0 {
            None
        } else {
            let names = ("value cond", "value cond batch");
            check_cond_batch(cond, self.cfg.cond_dim(), b, names)?;
            Some(self.cont.encode(cond)?.to_dtype(x.dtype())?)
        };
        if self.backend == ForwardBackend::Fused {
            let e_or_empty = match &e {
                Some(e) => e.clone(),
                None => Tensor::zeros((b, 0), x.dtype(), x.device())?,
            };
            if let Some(v) = self.trunk().fused_forward(&x, &e_or_empty)? {
                return v.squeeze(1);
            }
        }
        let input = match e {
            Some(e) => Tensor::cat(&[&x, &e], 1)?,
            None => x,
        };
        film::ops::linear(&self.out, &self.fc2.forward(&self.fc1.forward(&input)?)?)?.squeeze(1)
    }

    fn named_vars(&self) -> Vec<(String, Var)> {
        self.vars.vars()
    }

    fn set_obs_normalizer(&mut self, mean: &[f32], std: &[f32]) -> Result<()> {
        self.norm = ObsNormalizer::new(self.cfg.obs_dim, mean, std)?;
        Ok(())
    }

    fn flat_net(&self) -> Result<Option<FlatNet>> {
        if self.backend != ForwardBackend::Fused {
            return Ok(None);
        }
        let encoder = (self.cfg.cond_dim() > 0).then(|| FlatEncoder::Continuous(self.cont.clone()));
        self.trunk().flat_net(FlatContext {
            obs_dim: self.cfg.obs_dim,
            cond_dim: self.cfg.cond_dim(),
            encoder,
            norm: &self.norm,
            log_std: None,
            log_std_cond: None,
        })
    }
}
