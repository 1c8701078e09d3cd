//! The policy network: one type, [`Policy`], for the seven architectures of the paper
//! (Sec. III-B.2, Fig. 2), wired by the architecture's [`Wiring`] (its row of
//! [`Architecture::wiring`]).
//!
//! Notation: `o` raw observation `(b, n)`, `z` raw conditioning `(b, d)`, `x = (o - mu) / sigma`
//! the normalized observation, `e(z)` the encoding of `z` (continuous `c(z)`, `d` wide, or
//! one-hot `h(z)`, `K = sum K_i` wide; [`Wiring::encoding`]), `f` the activation, `[u, v]`
//! concatenation along features. Every architecture computes
//!
//! - `u = [x, e]` where [`Wiring::concat`] (`naive-*`, `film*-*`), else `u = x`;
//! - `h1 = f(fc1(u))`, then where [`Wiring::film`] (`film-c`, `film*-*`) the FiLM
//!   `h1' = (1 + g[:, :w]) * h1 + g[:, w:]` with `g = G(e)` (else `h1' = h1`);
//! - `t = f(fc2(h1'))` and the mean `m = out(t)`, or for `multihead-d` ([`Wiring::multihead`])
//!   `m = heads.weight[j] t + heads.bias[j]` with `j` the joint one-hot bin of `z`.
//!
//! Every architecture shares the learned state-independent `log_std (a,)` (optionally
//! `+ log_std_cond e`, [`LogStdMode::Conditioned`]); the action distribution is
//! `N(m, diag(exp(log_std))^2)`.

use ::deploy::{Encoding, Wiring, LOG_STD};
use candle_core::{DType, Device, Module, Result, Tensor, Var};
use candle_nn::Linear;
use film::{
    film as film_layer, ConditionedModule, ContinuousEncoder, Film, FilmConfig, MultiHead,
    MultiHeadConfig, OneHotEncoder, SeededVarMap,
};

use crate::config::{Architecture, LogStdMode, PolicyConfig};
use crate::error::PolicyError;
use crate::flat::{FlatEncoder, FlatNet};
use crate::layers::{check_2d, check_cond_batch, output_linear, Dense, ObsNormalizer};
use crate::policy::ConditionedPolicy;
use crate::trunk::{FlatContext, Trunk};

/// The tensor name of `S` in a [`LogStdMode::Conditioned`] log-std `s + S e(c)` (defined in
/// `ucnc-deploy` with the file format's other names).
pub use ::deploy::LOG_STD_COND;

/// Gain of the policy's output layer init (see [`output_linear`]).
pub const POLICY_OUT_GAIN: f64 = 0.01;

/// How a policy computes [`ConditionedPolicy::mean`]. Both give the same function (within
/// `1e-5`, the summation order differs) and both are differentiable by candle's autograd.
/// The default is [`ForwardBackend::Fused`] (new networks start on it): where it applies a
/// PPO update runs without candle's autograd (`BENCHMARKS.md` has the learner's figures for
/// both), and where it does not the candle path runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ForwardBackend {
    /// candle ops, layer by layer: the reference, any activation and dtype.
    Candle,
    /// The fused trunk of [`crate::kernels::fused`] (`gemm` on cache-sized row blocks, one
    /// op for the whole `fc1 -> FiLM -> fc2 -> out` chain; with the fused value net the PPO
    /// update of the racing recipe is 1.2x faster than with this policy on candle,
    /// `BENCHMARKS.md`). Used where it applies: CPU, `f32`, ReLU / leaky-ReLU activation,
    /// every architecture but `multihead-d`; elsewhere the candle path runs. The FiLM
    /// generator still runs in candle. The default.
    #[default]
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
    /// What the observation holds, as the environment that trained the policy described it
    /// (opaque to this crate; see [`Policy::observation_layout`]).
    observation_layout: Option<String>,
}

impl PolicyCore {
    fn new(cfg: &PolicyConfig, vars: SeededVarMap) -> crate::error::Result<Self> {
        cfg.validate()?;
        // A continuous spec has no bins; its architectures (`fixed`, `-c`) never one-hot
        // encode, so that encoder gets one bin per dimension and stays unused.
        let spec = &cfg.conditioning;
        Ok(Self {
            cfg: cfg.clone(),
            norm: ObsNormalizer::identity(cfg.obs_dim)?,
            // created last by `finish`; placeholder replaced there
            log_std: Var::zeros(cfg.action_dim, DType::F32, &Device::Cpu)?,
            log_std_cond: None,
            vars,
            cont: ContinuousEncoder::new(&spec.ranges)?,
            onehot: OneHotEncoder::new(&spec.ranges, &spec.bins_or_ones())?,
            backend: ForwardBackend::default(),
            observation_layout: None,
        })
    }

    /// Creates `log_std (a,)` (and `log_std_cond (a, enc)`), the last variables.
    fn finish(mut self) -> crate::error::Result<Self> {
        let vb = self.vars.var_builder(DType::F32, &Device::Cpu);
        let t = vb.get_with_hints(
            self.cfg.action_dim,
            LOG_STD,
            candle_nn::Init::Const(f64::from(self.cfg.log_std_init)),
        )?;
        self.log_std = self
            .vars
            .get_var(LOG_STD)
            .ok_or_else(|| PolicyError::InvalidConfig(format!("{LOG_STD} not created")))?;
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
        let encoder = match self.cfg.architecture.wiring().encoding {
            None => None,
            Some(Encoding::OneHot) => Some(FlatEncoder::OneHot(self.onehot.clone())),
            Some(Encoding::Continuous) => Some(FlatEncoder::Continuous(self.cont.clone())),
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

    /// `(x, e)`: the normalized observation and the encoded conditioning (the raw `cond` for
    /// `fixed`, which ignores it).
    fn inputs(&self, obs: &Tensor, cond: &Tensor) -> Result<(Tensor, Tensor)> {
        let b = check_2d(obs, self.cfg.obs_dim, "policy obs")?;
        let x = self.norm.forward(obs)?;
        if !self.cfg.architecture.uses_conditioning() {
            // `fixed` ignores the conditioning; any `(b, k)` (including `(b, 0)`) is accepted.
            return Ok((x, cond.clone()));
        }
        let names = ("policy cond", "policy cond batch");
        check_cond_batch(cond, self.cfg.cond_dim(), b, names)?;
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

/// The mean head.
#[derive(Debug, Clone)]
enum Head {
    /// `m = out(t)`: `out.weight (a, w)`, `out.bias (a,)`, init `N(0, 0.01^2 / w)` and 0.
    Linear(Linear),
    /// `multihead-d`: `m = heads.weight[j] t + heads.bias[j]`, `heads.weight (H, a, w)`,
    /// `heads.bias (H, a)` with `H = prod K_i`, init `N(0, 0.01^2 / w)` and 0.
    PerBin(MultiHead),
}

/// A policy of any of the seven architectures (what a learner or a deployment loader holds):
/// the layers of the module docs, present as the architecture's [`Wiring`] says.
///
/// Tensors (besides `log_std (a,)`; `n = obs_dim`, `w = hidden`, `a = action_dim`, `enc` the
/// encoded width `d` or `K`): `fc1.* (w, n)` or `(w, n + enc)` where the encoding is
/// concatenated; `film.generator.out.weight (2w, enc)`, `film.generator.out.bias (2w,)` (zero
/// init: a fresh FiLM layer is the identity; an MLP generator adds `film.generator.hidden{i}.*`)
/// for the FiLM architectures; `fc2.* (w, w)`; `out.* (a, w)`, or `heads.weight (H, a, w)`,
/// `heads.bias (H, a)` for `multihead-d`.
///
/// `clone()` is shallow, like a candle `Var`: the clone shares the weights (an optimizer step
/// on one is seen by the other); the normalizer is copied. For an independent copy, save and
/// load, or build a new policy and `set` its variables from this one's `named_vars()`.
#[derive(Debug, Clone)]
pub struct Policy {
    core: PolicyCore,
    wiring: Wiring,
    fc1: Dense,
    film: Option<Film>,
    fc2: Dense,
    head: Head,
}

/// `fixed` (`m = out(f(fc2(f(fc1(x)))))`, `z` ignored): a [`Policy`] whose config names that
/// architecture. The seven architectures are one type; these names are kept for code that
/// wrote them. `Fixed::new(&cfg, seed)` builds `cfg.architecture`, as [`Policy::new`].
pub type Fixed = Policy;
/// `naive-c` (`m = out(f(fc2(f(fc1([x, c(z)])))))`): a [`Policy`], see [`Fixed`].
pub type NaiveC = Policy;
/// `naive-d` (`m = out(f(fc2(f(fc1([x, h(z)])))))`): a [`Policy`], see [`Fixed`].
pub type NaiveD = Policy;
/// `multihead-d` (one output head per joint bin): a [`Policy`], see [`Fixed`].
pub type MultiheadD = Policy;
/// `film-c` (FiLM from `c(z)` on `f(fc1(x))`): a [`Policy`], see [`Fixed`].
pub type FilmC = Policy;
/// `film*-c` (FiLM from `c(z)` on `f(fc1([x, c(z)]))`, the paper's choice): a [`Policy`], see
/// [`Fixed`].
pub type FilmStarC = Policy;
/// `film*-d` (as `film*-c` with `h(z)`): a [`Policy`], see [`Fixed`].
pub type FilmStarD = Policy;

impl Policy {
    /// Builds a fresh policy of `cfg.architecture`; all weights are drawn from
    /// `ChaCha8Rng::seed_from_u64(seed)` (equal seeds give bit-equal weights), in the order
    /// `fc1`, `film.*`, `fc2`, `out` / `heads`, `log_std` (`log_std_cond`).
    pub fn new(cfg: &PolicyConfig, seed: u64) -> crate::error::Result<Self> {
        let core = PolicyCore::new(cfg, SeededVarMap::new(seed))?;
        let wiring = cfg.architecture.wiring();
        let vb = core.vars.var_builder(DType::F32, &Device::Cpu);
        let (n, e, w, a) = (
            cfg.obs_dim,
            cfg.encoded_cond_dim(),
            cfg.hidden,
            cfg.action_dim,
        );
        let fc1_in = if wiring.concat { n + e } else { n };
        let fc1 = Dense::new(fc1_in, w, cfg.activation, vb.pp("fc1"))?;
        let film = if wiring.film {
            let fcfg = FilmConfig::new(w, e).with_generator(cfg.film_generator);
            Some(film_layer(fcfg, vb.pp("film"))?)
        } else {
            None
        };
        let fc2 = Dense::new(w, w, cfg.activation, vb.pp("fc2"))?;
        let head = if wiring.multihead {
            Head::PerBin(film::multihead_with_init(
                MultiHeadConfig::new(w, a, core.onehot.num_joint_bins()),
                candle_nn::Init::Randn {
                    mean: 0.0,
                    stdev: POLICY_OUT_GAIN / (w as f64).sqrt(),
                },
                candle_nn::Init::Const(0.0),
                vb.pp("heads"),
            )?)
        } else {
            Head::Linear(output_linear(w, a, POLICY_OUT_GAIN, vb.pp("out"))?)
        };
        Ok(Self {
            core: core.finish()?,
            wiring,
            fc1,
            film,
            fc2,
            head,
        })
    }

    /// The shared state (config, normalizer, encoders).
    pub fn core(&self) -> &PolicyCore {
        &self.core
    }

    /// The configuration.
    pub fn config(&self) -> &PolicyConfig {
        self.core.config()
    }

    /// Chooses how [`ConditionedPolicy::mean`] is computed (default
    /// [`ForwardBackend::Fused`], candle where it does not apply); see [`ForwardBackend`].
    pub fn set_forward_backend(&mut self, backend: ForwardBackend) {
        self.core.backend = backend;
    }

    /// How [`ConditionedPolicy::mean`] is computed ([`Self::set_forward_backend`]).
    pub fn forward_backend(&self) -> ForwardBackend {
        self.core.backend
    }

    /// The observation layout recorded with the policy, if any: a description of which
    /// observation entries hold what (blocks, order, sizes, frames), written by the
    /// environment that trained it and saved in the policy file (metadata key
    /// `observation_layout`). This crate stores it and never reads it; an application
    /// compares it with its environment's before flying the policy (the racing application
    /// records a JSON `quadsim::ObservationLayout` and refuses another).
    pub fn observation_layout(&self) -> Option<&str> {
        self.core.observation_layout.as_deref()
    }

    /// Records the observation layout saved with the policy ([`Self::observation_layout`]).
    pub fn set_observation_layout(&mut self, layout: Option<String>) {
        self.core.observation_layout = layout;
    }

    /// The architecture.
    pub fn architecture(&self) -> Architecture {
        self.config().architecture
    }

    /// How the architecture wires the conditioning in.
    pub fn wiring(&self) -> Wiring {
        self.wiring
    }

    /// The FiLM layer of the FiLM architectures (`film-c`, `film*-c`, `film*-d`).
    pub fn film(&self) -> Option<&Film> {
        self.film.as_ref()
    }

    /// The head bank of `multihead-d`.
    pub fn heads(&self) -> Option<&MultiHead> {
        match &self.head {
            Head::PerBin(h) => Some(h),
            Head::Linear(_) => None,
        }
    }

    /// The current value of the variable `name` (see the crate docs for the names).
    pub fn tensor(&self, name: &str) -> Option<Tensor> {
        self.core.vars.get_var(name).map(|v| v.as_tensor().clone())
    }

    /// The layers as the fused kernels see them; `None` for `multihead-d` (its per-bin heads
    /// are not a single output layer).
    fn trunk(&self) -> Option<Trunk<'_>> {
        match &self.head {
            Head::Linear(out) => Some(Trunk {
                fc1: &self.fc1,
                concat_cond: self.wiring.concat,
                film: self.film.as_ref(),
                fc2: &self.fc2,
                out,
            }),
            Head::PerBin(_) => None,
        }
    }

    /// The candle forward of the module docs from `x`, `e` and the raw `z` (for the heads).
    fn forward_encoded(&self, x: &Tensor, e: &Tensor, z: &Tensor) -> Result<Tensor> {
        let u = if self.wiring.concat {
            Tensor::cat(&[x, e], 1)?
        } else {
            x.clone()
        };
        let mut h1 = self.fc1.forward(&u)?;
        if let Some(f) = &self.film {
            h1 = f.forward_cond(&h1, e)?;
        }
        let t = self.fc2.forward(&h1)?;
        match &self.head {
            Head::Linear(out) => film::ops::linear(out, &t),
            Head::PerBin(heads) => heads.forward_heads(&t, &self.core.onehot.joint_bins(z)?),
        }
    }
}

impl ConditionedPolicy for Policy {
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
