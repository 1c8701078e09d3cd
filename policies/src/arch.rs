//! The seven policy architectures (paper Sec. III-B.2, Fig. 2), each its own type, and the
//! [`Policy`] enum over them.
//!
//! Notation: `o` raw observation `(b, n)`, `z` raw conditioning `(b, d)`, `x = (o - mu) / sigma`
//! the normalized observation, `e(z)` the encoding of `z` (continuous `c(z)`, `d` wide, or
//! one-hot `h(z)`, `sum K_i` wide), `f` the activation, `[u, v]` concatenation along features.
//! Every architecture ends in the linear mean head `out` and shares the learned state-independent
//! `log_std (a,)`; the action distribution is `N(mean, diag(exp(log_std))^2)`.

use candle_core::{DType, Device, Module, Result, Tensor, Var};
use candle_nn::Linear;
use film::{
    film as film_layer, film_star, ConditionedModule, ContinuousEncoder, Film, FilmConfig,
    FilmStar, MultiHead, MultiHeadConfig, OneHotEncoder, SeededVarMap,
};

use crate::config::{Architecture, LogStdMode, PolicyConfig};
use crate::flat::{FlatEncoder, FlatNet};
use crate::layers::{check_2d, output_linear, Dense, ObsNormalizer};
use crate::policy::ConditionedPolicy;
use crate::trunk::{FlatContext, Trunk};
use crate::PolicyError;

/// The tensor name of `S` in a [`LogStdMode::Conditioned`] log-std `s + S e(c)`.
pub const LOG_STD_COND: &str = "log_std_cond";

/// Gain of the policy's output layer init (see [`output_linear`]).
pub const POLICY_OUT_GAIN: f64 = 0.01;

/// How a policy computes [`ConditionedPolicy::mean`]. Both give the same function (within
/// `1e-5`, the summation order differs) and both are differentiable by candle's autograd.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ForwardBackend {
    /// candle ops, layer by layer: the reference, any activation and dtype.
    #[default]
    Candle,
    /// The fused trunk of [`crate::fused`] (`gemm` on cache-sized row blocks, one op for
    /// the whole `fc1 -> FiLM -> fc2 -> out` chain; with the fused value net the PPO update of
    /// the racing recipe is 1.2x faster than with this policy on candle, `BENCHMARKS.md`).
    /// Used where it applies: CPU, `f32`, ReLU / leaky-ReLU activation, every architecture but
    /// `multihead-d`; elsewhere the candle path runs. The FiLM generator still runs in candle.
    Fused,
}

/// State shared by every architecture: config, normalizer, log-std, the variable store and
/// the encoders.
#[derive(Debug, Clone)]
pub struct PolicyCore {
    cfg: PolicyConfig,
    norm: ObsNormalizer,
    log_std: Var,
    /// `S (a, enc)` of a [`LogStdMode::Conditioned`] log-std, else `None`.
    log_std_cond: Option<Var>,
    vars: SeededVarMap,
    cont: ContinuousEncoder,
    onehot: OneHotEncoder,
    backend: ForwardBackend,
}

impl PolicyCore {
    fn new(cfg: &PolicyConfig, vars: SeededVarMap) -> crate::error::Result<Self> {
        cfg.validate()?;
        // A continuous spec has no bins; its architectures (`fixed`, `-c`) never one-hot
        // encode, so that encoder gets one bin per dimension and stays unused.
        let spec = &cfg.conditioning;
        let bins = if spec.has_bins() {
            spec.bins.clone()
        } else {
            vec![1; spec.dim()]
        };
        Ok(Self {
            cfg: cfg.clone(),
            norm: ObsNormalizer::identity(cfg.obs_dim)?,
            // created last by `finish`; placeholder replaced there
            log_std: Var::zeros(cfg.action_dim, DType::F32, &Device::Cpu)?,
            log_std_cond: None,
            vars,
            cont: ContinuousEncoder::new(&cfg.conditioning.ranges)?,
            onehot: OneHotEncoder::new(&spec.ranges, &bins)?,
            backend: ForwardBackend::Candle,
        })
    }

    fn finish(mut self) -> crate::error::Result<Self> {
        let vb = self.vars.var_builder(DType::F32, &Device::Cpu);
        let t = vb.get_with_hints(
            self.cfg.action_dim,
            "log_std",
            candle_nn::Init::Const(f64::from(self.cfg.log_std_init)),
        )?;
        self.log_std = self
            .vars
            .get_var("log_std")
            .ok_or_else(|| PolicyError::InvalidConfig("log_std not created".into()))?;
        debug_assert_eq!(t.dims(), &[self.cfg.action_dim]);
        if self.cfg.log_std == LogStdMode::Conditioned {
            let shape = (self.cfg.action_dim, self.cfg.encoded_cond_dim());
            vb.get_with_hints(shape, LOG_STD_COND, candle_nn::Init::Const(0.0))?;
            self.log_std_cond = Some(self.vars.get_var(LOG_STD_COND).ok_or_else(|| {
                PolicyError::InvalidConfig(format!("{LOG_STD_COND} not created"))
            })?);
        }
        Ok(self)
    }

    /// `ln sigma(c) = s + S e(c)` per row for a [`LogStdMode::Conditioned`] log-std, `None`
    /// for a shared one.
    ///
    /// # Shapes
    /// `cond: (b, cond_dim)` -> `(b, a)`
    fn conditioned_log_std(&self, cond: &Tensor) -> Result<Option<Tensor>> {
        let Some(s_cond) = &self.log_std_cond else {
            return Ok(None);
        };
        check_2d(cond, self.cfg.cond_dim(), "policy cond")?;
        let e = self.encode(cond)?.to_dtype(DType::F32)?;
        let rows = e.matmul(&s_cond.as_tensor().t()?)?;
        rows.broadcast_add(self.log_std.as_tensor()).map(Some)
    }

    /// The configuration.
    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    /// The frozen observation normalizer.
    pub fn normalizer(&self) -> &ObsNormalizer {
        &self.norm
    }

    /// How [`ConditionedPolicy::mean`] is computed.
    pub fn forward_backend(&self) -> ForwardBackend {
        self.backend
    }

    /// The continuous encoder of the conditioning.
    pub fn continuous_encoder(&self) -> &ContinuousEncoder {
        &self.cont
    }

    /// The one-hot encoder of the conditioning.
    pub fn one_hot_encoder(&self) -> &OneHotEncoder {
        &self.onehot
    }

    /// The encoder and normalizer as the raw-buffer view needs them.
    fn flat_context(&self) -> FlatContext<'_> {
        let encoder = match self.cfg.architecture {
            Architecture::Fixed => None,
            a if a.is_discrete() => Some(FlatEncoder::OneHot(self.onehot.clone())),
            _ => Some(FlatEncoder::Continuous(self.cont.clone())),
        };
        FlatContext {
            obs_dim: self.cfg.obs_dim,
            cond_dim: self.cfg.cond_dim(),
            encoder,
            norm: &self.norm,
            log_std: Some(&self.log_std),
            log_std_cond: self.log_std_cond.as_ref(),
        }
    }

    fn inputs(&self, obs: &Tensor, cond: &Tensor) -> Result<(Tensor, Tensor)> {
        let b = check_2d(obs, self.cfg.obs_dim, "policy obs")?;
        let x = self.norm.forward(obs)?;
        if !self.cfg.architecture.uses_conditioning() {
            // `fixed` ignores the conditioning; any `(b, k)` (including `(b, 0)`) is accepted.
            return Ok((x, cond.clone()));
        }
        let bc = check_2d(cond, self.cfg.cond_dim(), "policy cond")?;
        if bc != b {
            return Err(PolicyError::Shape {
                what: "policy cond batch",
                expected: b,
                got: bc,
            }
            .into());
        }
        let e = self.encode(cond)?.to_dtype(x.dtype())?;
        Ok((x, e))
    }

    /// The conditioning as this architecture encodes it: one-hot for `-d`, continuous else.
    fn encode(&self, cond: &Tensor) -> Result<Tensor> {
        if self.cfg.architecture.is_discrete() {
            self.onehot.encode(cond)
        } else {
            self.cont.encode(cond)
        }
    }
}

macro_rules! impl_policy_common {
    ($t:ty) => {
        impl $t {
            /// The shared state (config, normalizer, encoders).
            pub fn core(&self) -> &PolicyCore {
                &self.core
            }

            /// Chooses how [`ConditionedPolicy::mean`] is computed (default
            /// [`ForwardBackend::Candle`]).
            pub fn set_forward_backend(&mut self, backend: ForwardBackend) {
                self.core.backend = backend;
            }
        }
        impl ConditionedPolicy for $t {
            fn obs_dim(&self) -> usize {
                self.core.cfg.obs_dim
            }
            fn cond_dim(&self) -> usize {
                self.core.cfg.cond_dim()
            }
            fn action_dim(&self) -> usize {
                self.core.cfg.action_dim
            }
            fn mean(&self, obs: &Tensor, cond: &Tensor) -> Result<Tensor> {
                let (x, e) = self.core.inputs(obs, cond)?;
                if self.core.backend == ForwardBackend::Fused {
                    if let Some(y) = self
                        .trunk()
                        .and_then(|t| t.fused_forward(&x, &e).transpose())
                    {
                        return y;
                    }
                }
                self.forward_encoded(&x, &e, cond)
            }
            fn log_std(&self) -> Tensor {
                self.core.log_std.as_tensor().clone()
            }
            fn conditioned_log_std(&self, cond: &Tensor) -> Result<Option<Tensor>> {
                self.core.conditioned_log_std(cond)
            }
            fn named_vars(&self) -> Vec<(String, Var)> {
                self.core.vars.vars()
            }
            fn set_obs_normalizer(&mut self, mean: &[f32], std: &[f32]) -> Result<()> {
                self.core.norm = ObsNormalizer::new(self.core.cfg.obs_dim, mean, std)?;
                Ok(())
            }
            fn flat_net(&self) -> Result<Option<FlatNet>> {
                if self.core.backend != ForwardBackend::Fused {
                    return Ok(None);
                }
                match self.trunk() {
                    Some(t) => t.flat_net(self.core.flat_context()),
                    None => Ok(None),
                }
            }
        }
    };
}

/// `fixed`: `mean = out(f(fc2(f(fc1(x)))))`; the conditioning is ignored.
///
/// Tensors: `fc1.weight (w, n)`, `fc1.bias (w,)`, `fc2.weight (w, w)`, `fc2.bias (w,)`,
/// `out.weight (a, w)`, `out.bias (a,)`, `log_std (a,)`.
#[derive(Debug, Clone)]
pub struct Fixed {
    core: PolicyCore,
    fc1: Dense,
    fc2: Dense,
    out: Linear,
}

impl Fixed {
    /// Builds a fresh network; weights from `ChaCha8(seed)`.
    pub fn new(cfg: &PolicyConfig, seed: u64) -> crate::error::Result<Self> {
        let core = PolicyCore::new(cfg, SeededVarMap::new(seed))?;
        let vb = core.vars.var_builder(DType::F32, &Device::Cpu);
        let (n, w, a) = (cfg.obs_dim, cfg.hidden, cfg.action_dim);
        let fc1 = Dense::new(n, w, cfg.activation, vb.pp("fc1"))?;
        let fc2 = Dense::new(w, w, cfg.activation, vb.pp("fc2"))?;
        let out = output_linear(w, a, POLICY_OUT_GAIN, vb.pp("out"))?;
        Ok(Self {
            core: core.finish()?,
            fc1,
            fc2,
            out,
        })
    }

    fn trunk(&self) -> Option<Trunk<'_>> {
        Some(Trunk {
            fc1: &self.fc1,
            concat_cond: Architecture::Fixed.concatenates_conditioning(),
            film: None,
            fc2: &self.fc2,
            out: &self.out,
        })
    }

    fn forward_encoded(&self, x: &Tensor, _e: &Tensor, _z: &Tensor) -> Result<Tensor> {
        film::ops::linear(&self.out, &self.fc2.forward(&self.fc1.forward(x)?)?)
    }
}
impl_policy_common!(Fixed);

/// `naive-c`: `mean = out(f(fc2(f(fc1([x, c(z)])))))`.
///
/// Tensors: as [`Fixed`] but `fc1.weight (w, n + d)`.
#[derive(Debug, Clone)]
pub struct NaiveC {
    core: PolicyCore,
    fc1: Dense,
    fc2: Dense,
    out: Linear,
}

impl NaiveC {
    /// Builds a fresh network; weights from `ChaCha8(seed)`.
    pub fn new(cfg: &PolicyConfig, seed: u64) -> crate::error::Result<Self> {
        let core = PolicyCore::new(cfg, SeededVarMap::new(seed))?;
        let vb = core.vars.var_builder(DType::F32, &Device::Cpu);
        let (n, c, w, a) = (
            cfg.obs_dim,
            cfg.encoded_cond_dim(),
            cfg.hidden,
            cfg.action_dim,
        );
        let fc1 = Dense::new(n + c, w, cfg.activation, vb.pp("fc1"))?;
        let fc2 = Dense::new(w, w, cfg.activation, vb.pp("fc2"))?;
        let out = output_linear(w, a, POLICY_OUT_GAIN, vb.pp("out"))?;
        Ok(Self {
            core: core.finish()?,
            fc1,
            fc2,
            out,
        })
    }

    fn trunk(&self) -> Option<Trunk<'_>> {
        Some(Trunk {
            fc1: &self.fc1,
            concat_cond: Architecture::NaiveC.concatenates_conditioning(),
            film: None,
            fc2: &self.fc2,
            out: &self.out,
        })
    }

    fn forward_encoded(&self, x: &Tensor, e: &Tensor, _z: &Tensor) -> Result<Tensor> {
        let xe = Tensor::cat(&[x, e], 1)?;
        film::ops::linear(&self.out, &self.fc2.forward(&self.fc1.forward(&xe)?)?)
    }
}
impl_policy_common!(NaiveC);

/// `naive-d`: `mean = out(f(fc2(f(fc1([x, h(z)])))))`.
///
/// Tensors: as [`Fixed`] but `fc1.weight (w, n + sum K_i)`.
#[derive(Debug, Clone)]
pub struct NaiveD {
    core: PolicyCore,
    fc1: Dense,
    fc2: Dense,
    out: Linear,
}

impl NaiveD {
    /// Builds a fresh network; weights from `ChaCha8(seed)`.
    pub fn new(cfg: &PolicyConfig, seed: u64) -> crate::error::Result<Self> {
        let core = PolicyCore::new(cfg, SeededVarMap::new(seed))?;
        let vb = core.vars.var_builder(DType::F32, &Device::Cpu);
        let (n, c, w, a) = (
            cfg.obs_dim,
            cfg.encoded_cond_dim(),
            cfg.hidden,
            cfg.action_dim,
        );
        let fc1 = Dense::new(n + c, w, cfg.activation, vb.pp("fc1"))?;
        let fc2 = Dense::new(w, w, cfg.activation, vb.pp("fc2"))?;
        let out = output_linear(w, a, POLICY_OUT_GAIN, vb.pp("out"))?;
        Ok(Self {
            core: core.finish()?,
            fc1,
            fc2,
            out,
        })
    }

    fn trunk(&self) -> Option<Trunk<'_>> {
        Some(Trunk {
            fc1: &self.fc1,
            concat_cond: Architecture::NaiveD.concatenates_conditioning(),
            film: None,
            fc2: &self.fc2,
            out: &self.out,
        })
    }

    fn forward_encoded(&self, x: &Tensor, e: &Tensor, _z: &Tensor) -> Result<Tensor> {
        let xe = Tensor::cat(&[x, e], 1)?;
        film::ops::linear(&self.out, &self.fc2.forward(&self.fc1.forward(&xe)?)?)
    }
}
impl_policy_common!(NaiveD);

/// `multihead-d`: shared trunk `t = f(fc2(f(fc1(x))))`, then head `j(z)` (the joint one-hot
/// bin, see `film::OneHotEncoder`): `mean = heads.weight[j] t + heads.bias[j]`.
///
/// Tensors: `fc1.* (w, n)`, `fc2.* (w, w)`, `heads.weight (H, a, w)`, `heads.bias (H, a)` with
/// `H = prod K_i`, `log_std (a,)`. Head weights init `N(0, 0.01^2 / w)`, biases 0.
#[derive(Debug, Clone)]
pub struct MultiheadD {
    core: PolicyCore,
    fc1: Dense,
    fc2: Dense,
    heads: MultiHead,
}

impl MultiheadD {
    /// Builds a fresh network; weights from `ChaCha8(seed)`.
    pub fn new(cfg: &PolicyConfig, seed: u64) -> crate::error::Result<Self> {
        let core = PolicyCore::new(cfg, SeededVarMap::new(seed))?;
        let vb = core.vars.var_builder(DType::F32, &Device::Cpu);
        let (n, w, a) = (cfg.obs_dim, cfg.hidden, cfg.action_dim);
        let fc1 = Dense::new(n, w, cfg.activation, vb.pp("fc1"))?;
        let fc2 = Dense::new(w, w, cfg.activation, vb.pp("fc2"))?;
        let h = core.onehot.num_joint_bins();
        let heads = film::multihead_with_init(
            MultiHeadConfig::new(w, a, h),
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: POLICY_OUT_GAIN / (w as f64).sqrt(),
            },
            candle_nn::Init::Const(0.0),
            vb.pp("heads"),
        )?;
        Ok(Self {
            core: core.finish()?,
            fc1,
            fc2,
            heads,
        })
    }

    /// The head bank.
    pub fn heads(&self) -> &MultiHead {
        &self.heads
    }

    /// The per-bin heads are not a single output layer: no fused trunk.
    fn trunk(&self) -> Option<Trunk<'_>> {
        None
    }

    fn forward_encoded(&self, x: &Tensor, _e: &Tensor, z: &Tensor) -> Result<Tensor> {
        let t = self.fc2.forward(&self.fc1.forward(x)?)?;
        let idx = self.core.onehot.joint_bins(z)?;
        self.heads.forward_heads(&t, &idx)
    }
}
impl_policy_common!(MultiheadD);

/// `film-c`: `h1 = f(fc1(x))`, `[d, beta] = G(c(z))`, `h1' = (1 + d) * h1 + beta`,
/// `mean = out(f(fc2(h1')))`.
///
/// Tensors: `fc1.* (w, n)`, `film.generator.out.weight (2w, d)`, `film.generator.out.bias (2w,)`
/// (zero init: fresh FiLM = identity; an MLP generator adds `film.generator.hidden{i}.*`),
/// `fc2.*`, `out.*`, `log_std`.
#[derive(Debug, Clone)]
pub struct FilmC {
    core: PolicyCore,
    fc1: Dense,
    film: Film,
    fc2: Dense,
    out: Linear,
}

impl FilmC {
    /// Builds a fresh network; weights from `ChaCha8(seed)`.
    pub fn new(cfg: &PolicyConfig, seed: u64) -> crate::error::Result<Self> {
        let core = PolicyCore::new(cfg, SeededVarMap::new(seed))?;
        let vb = core.vars.var_builder(DType::F32, &Device::Cpu);
        let (n, c, w, a) = (
            cfg.obs_dim,
            cfg.encoded_cond_dim(),
            cfg.hidden,
            cfg.action_dim,
        );
        let fc1 = Dense::new(n, w, cfg.activation, vb.pp("fc1"))?;
        let film = film_layer(
            FilmConfig::new(w, c).with_generator(cfg.film_generator),
            vb.pp("film"),
        )?;
        let fc2 = Dense::new(w, w, cfg.activation, vb.pp("fc2"))?;
        let out = output_linear(w, a, POLICY_OUT_GAIN, vb.pp("out"))?;
        Ok(Self {
            core: core.finish()?,
            fc1,
            film,
            fc2,
            out,
        })
    }

    /// The FiLM layer.
    pub fn film(&self) -> &Film {
        &self.film
    }

    fn trunk(&self) -> Option<Trunk<'_>> {
        Some(Trunk {
            fc1: &self.fc1,
            concat_cond: Architecture::FilmC.concatenates_conditioning(),
            film: Some(&self.film),
            fc2: &self.fc2,
            out: &self.out,
        })
    }

    fn forward_encoded(&self, x: &Tensor, e: &Tensor, _z: &Tensor) -> Result<Tensor> {
        let h1 = self.film.forward_cond(&self.fc1.forward(x)?, e)?;
        film::ops::linear(&self.out, &self.fc2.forward(&h1)?)
    }
}
impl_policy_common!(FilmC);

macro_rules! film_star_arch {
    ($(#[$m:meta])* $name:ident) => {
        $(#[$m])*
        #[derive(Debug, Clone)]
        pub struct $name {
            core: PolicyCore,
            block1: FilmStar<Dense>,
            fc2: Dense,
            out: Linear,
        }

        impl $name {
            /// Builds a fresh network; weights from `ChaCha8(seed)`.
            pub fn new(cfg: &PolicyConfig, seed: u64) -> crate::error::Result<Self> {
                let core = PolicyCore::new(cfg, SeededVarMap::new(seed))?;
                let vb = core.vars.var_builder(DType::F32, &Device::Cpu);
                let (n, c, w, a) = (cfg.obs_dim, cfg.encoded_cond_dim(), cfg.hidden, cfg.action_dim);
                let fc1 = Dense::new(n + c, w, cfg.activation, vb.pp("fc1"))?;
                let block1 = film_star(
                    fc1,
                    FilmConfig::new(w, c).with_generator(cfg.film_generator),
                    vb.pp("film"),
                )?;
                let fc2 = Dense::new(w, w, cfg.activation, vb.pp("fc2"))?;
                let out = output_linear(w, a, POLICY_OUT_GAIN, vb.pp("out"))?;
                Ok(Self {
                    core: core.finish()?,
                    block1,
                    fc2,
                    out,
                })
            }

            /// The FiLM layer.
            pub fn film(&self) -> &Film {
                self.block1.film()
            }

            fn trunk(&self) -> Option<Trunk<'_>> {
                Some(Trunk {
                    fc1: self.block1.pre(),
                    concat_cond: Architecture::$name.concatenates_conditioning(),
                    film: Some(self.block1.film()),
                    fc2: &self.fc2,
                    out: &self.out,
                })
            }

            fn forward_encoded(&self, x: &Tensor, e: &Tensor, _z: &Tensor) -> Result<Tensor> {
                let h1 = self.block1.forward_cond(x, e)?;
                film::ops::linear(&self.out, &self.fc2.forward(&h1)?)
            }
        }
        impl_policy_common!($name);
    };
}

film_star_arch!(
    /// `film*-c` (the paper's choice): `h1 = f(fc1([x, c(z)]))`, `[d, beta] = G(c(z))`,
    /// `h1' = (1 + d) * h1 + beta`, `mean = out(f(fc2(h1')))`.
    ///
    /// Tensors: `fc1.* (w, n + d)`, `film.generator.out.* (2w, d)`, `fc2.*`, `out.*`, `log_std`.
    FilmStarC
);
film_star_arch!(
    /// `film*-d`: as [`FilmStarC`] with the one-hot encoding `h(z)` in both places.
    ///
    /// Tensors: `fc1.* (w, n + sum K_i)`, `film.generator.out.* (2w, sum K_i)`, `fc2.*`,
    /// `out.*`, `log_std`.
    FilmStarD
);

/// Any of the seven architectures (what a learner or a deployment loader holds).
///
/// `clone()` is shallow, like a candle `Var`: the clone shares the weights (an optimizer step
/// on one is seen by the other); the normalizer is copied. For an independent copy, save and
/// load, or build a new policy and `set` its variables from this one's `named_vars()`.
#[derive(Debug, Clone)]
pub enum Policy {
    /// `fixed`
    Fixed(Fixed),
    /// `naive-c`
    NaiveC(NaiveC),
    /// `naive-d`
    NaiveD(NaiveD),
    /// `multihead-d`
    MultiheadD(MultiheadD),
    /// `film-c`
    FilmC(FilmC),
    /// `film*-c`
    FilmStarC(FilmStarC),
    /// `film*-d`
    FilmStarD(FilmStarD),
}

macro_rules! dispatch {
    ($s:expr, $p:ident => $e:expr) => {
        match $s {
            Policy::Fixed($p) => $e,
            Policy::NaiveC($p) => $e,
            Policy::NaiveD($p) => $e,
            Policy::MultiheadD($p) => $e,
            Policy::FilmC($p) => $e,
            Policy::FilmStarC($p) => $e,
            Policy::FilmStarD($p) => $e,
        }
    };
}

impl Policy {
    /// Builds a fresh policy of `cfg.architecture`; all weights are drawn from
    /// `ChaCha8Rng::seed_from_u64(seed)` (equal seeds give bit-equal weights).
    pub fn new(cfg: &PolicyConfig, seed: u64) -> crate::error::Result<Self> {
        Ok(match cfg.architecture {
            Architecture::Fixed => Policy::Fixed(Fixed::new(cfg, seed)?),
            Architecture::NaiveC => Policy::NaiveC(NaiveC::new(cfg, seed)?),
            Architecture::NaiveD => Policy::NaiveD(NaiveD::new(cfg, seed)?),
            Architecture::MultiheadD => Policy::MultiheadD(MultiheadD::new(cfg, seed)?),
            Architecture::FilmC => Policy::FilmC(FilmC::new(cfg, seed)?),
            Architecture::FilmStarC => Policy::FilmStarC(FilmStarC::new(cfg, seed)?),
            Architecture::FilmStarD => Policy::FilmStarD(FilmStarD::new(cfg, seed)?),
        })
    }

    /// The shared state (config, normalizer, encoders).
    pub fn core(&self) -> &PolicyCore {
        dispatch!(self, p => p.core())
    }

    /// The configuration.
    pub fn config(&self) -> &PolicyConfig {
        self.core().config()
    }

    /// Chooses how [`ConditionedPolicy::mean`] is computed (default
    /// [`ForwardBackend::Candle`]); see [`ForwardBackend`].
    pub fn set_forward_backend(&mut self, backend: ForwardBackend) {
        dispatch!(self, p => p.set_forward_backend(backend))
    }

    /// The architecture.
    pub fn architecture(&self) -> Architecture {
        self.config().architecture
    }

    /// The current value of the variable `name` (see the crate docs for the names).
    pub fn tensor(&self, name: &str) -> Option<Tensor> {
        self.core()
            .vars
            .get_var(name)
            .map(|v| v.as_tensor().clone())
    }
}

impl ConditionedPolicy for Policy {
    fn obs_dim(&self) -> usize {
        dispatch!(self, p => p.obs_dim())
    }
    fn cond_dim(&self) -> usize {
        dispatch!(self, p => p.cond_dim())
    }
    fn action_dim(&self) -> usize {
        dispatch!(self, p => p.action_dim())
    }
    fn mean(&self, obs: &Tensor, cond: &Tensor) -> Result<Tensor> {
        dispatch!(self, p => p.mean(obs, cond))
    }
    fn log_std(&self) -> Tensor {
        dispatch!(self, p => p.log_std())
    }
    fn conditioned_log_std(&self, cond: &Tensor) -> Result<Option<Tensor>> {
        dispatch!(self, p => p.conditioned_log_std(cond))
    }
    fn named_vars(&self) -> Vec<(String, Var)> {
        dispatch!(self, p => p.named_vars())
    }
    fn set_obs_normalizer(&mut self, mean: &[f32], std: &[f32]) -> Result<()> {
        dispatch!(self, p => p.set_obs_normalizer(mean, std))
    }
    fn flat_net(&self) -> Result<Option<FlatNet>> {
        dispatch!(self, p => p.flat_net())
    }
}
