#![doc = include_str!("../README.md")]
//! Conditioned policies for user-steerable control (Bauersfeld, Kaufmann, Scaramuzza,
//! "User-Conditioned Neural Control Policies for Mobile Robotics", ICRA 2023).
//!
//! - [`ConditionedPolicy`] / [`ValueFunction`]: the traits a learner (`rl`) programs against.
//! - [`Policy`]: the seven architectures of the paper ([`Architecture`]) as one type, wired by
//!   the architecture's row of the table [`Architecture::wiring`] ([`Wiring`]: which encoding,
//!   whether it is concatenated to the input, whether a FiLM layer modulates the first hidden
//!   layer, one head or one per joint bin), built from a [`PolicyConfig`] and a seed:
//!   `Policy::new(&cfg, seed)`. (The names [`Fixed`], [`NaiveC`], [`NaiveD`], [`MultiheadD`],
//!   [`FilmC`], [`FilmStarC`], [`FilmStarD`] are aliases of [`Policy`].) The config types are
//!   `ucnc-deploy`'s, defined once for the trainer and the robot ([`config`]).
//! - [`ValueNet`]: the 4x wider value network without FiLM, `ValueNet::new(&ValueConfig, seed)`.
//! - Save/load: [`Policy::save`] / [`Policy::load`] / [`Policy::load_expecting`], same for
//!   [`ValueNet`]; raw named tensors (e.g. optimizer moments): [`save_tensors`] / [`load_tensors`].
//! - [`mlp`]: an MLP policy / value of any depth on the same traits (tests, reference tasks).
//! - Your own network ([`custom`]): build it from `ucnc-film` layers directly, save and load
//!   it with [`save_net`] / [`load_net`], deploy any [`ConditionedPolicy`] with
//!   [`CandleDeploy`]. `film` layers take the *encoded* conditioning (e.g.
//!   `film::ContinuousEncoder`, ranges mapped to `[-1, 1]`); [`Policy`], [`ConditionedPolicy`]
//!   and both deploy paths take *raw* values in physical units.
//! - [`DeployPolicy`]: the plain-Rust forward for the robot (no candle call and no allocation
//!   per call; `load` reads the file through candle), one row ([`DeployPolicy::act`]) or a
//!   batch ([`DeployPolicy::act_batch`]); a wrapper over the `no_std` crate `ucnc-deploy`
//!   (folder `deploy/`), which reads the same file on a microcontroller.
//! - Training speed: [`Policy::set_forward_backend`]`(`[`ForwardBackend::Fused`]`)` (and the
//!   same on [`ValueNet`]) computes the same function through [`fused`] (the compute kernels
//!   live in [`kernels`]: [`fused`], [`amx`], [`simd`]), one differentiable op
//!   for the whole `fc1 -> FiLM -> fc2 -> out` trunk on hand-blocked `gemm` calls (every
//!   architecture but `multihead-d`, ReLU / leaky ReLU, linear FiLM generator), and gives
//!   learners the raw-buffer view [`flat::FlatNet`] ([`ConditionedPolicy::flat_net`],
//!   [`ValueFunction::flat_net`]): packed parameters, forward and backward without candle's
//!   autograd, as `rl`'s fast PPO update uses them; [`fused::fused_mlp`] is the op itself,
//!   reusable for other MLPs. [`flat::FlatNet::set_matmul`]`(`[`fused::Matmul::Bf16`]`)` runs
//!   its products in `bf16` on Intel AMX tiles ([`amx`], `f32` accumulation; opt-in, where the
//!   CPU has AMX-BF16). The kernels' elementwise passes run at the CPU's widest vectors
//!   (AVX-512 or AVX2, chosen at run time; [`simd`]), with the baseline build's bits.
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use ucnc_policies::{
//!     Architecture, CondRange, ConditionedPolicy, ConditioningSpec, Policy, PolicyConfig,
//!     ValueConfig, ValueFunction, ValueNet,
//! };
//!
//! // film*-c, obs 18, action 4, one continuous knob (max TWR in [1.6, 4.5]), width 128
//! let twr = ConditioningSpec::continuous(vec![CondRange::new(1.6, 4.5)]);
//! let cfg = PolicyConfig::new(Architecture::FilmStarC, 18, 4, twr);
//! let pi = Policy::new(&cfg, 0).unwrap();
//! let v = ValueNet::new(&ValueConfig::for_policy(&cfg), 1).unwrap();
//! let obs = Tensor::zeros((5, 18), candle_core::DType::F32, &Device::Cpu).unwrap();
//! let twr = Tensor::full(3.2f32, (5, 1), &Device::Cpu).unwrap(); // raw, physical units
//! let dist = pi.distribution(&obs, &twr).unwrap();
//! assert_eq!(dist.mean.dims(), &[5, 4]);
//! assert_eq!(v.value(&obs, &twr).unwrap().dims(), &[5]);
//! ```
//!
//! # Rebuilding a saved network elsewhere (e.g. in PyTorch)
//!
//! A file written by [`Policy::save`] is a safetensors file; all tensors are `F32`. Its
//! metadata holds `format = "policies/v1"`, `kind = "policy"` (or `"value"`), and `config`,
//! the JSON of the [`PolicyConfig`] (or [`ValueConfig`]), e.g.
//! `{"architecture":"film*-c","obs_dim":18,"action_dim":4,"conditioning":{"ranges":[{"lo":1.6,"hi":4.5}],"bins":[14]},"hidden":128,"activation":{"kind":"leaky_relu","negative_slope":0.2},"log_std_init":-0.5,"film_generator":{"kind":"linear"}}`.
//!
//! Notation: `n = obs_dim`, `a = action_dim`, `w = hidden`, `d` = number of conditioning
//! dimensions (`conditioning.ranges`), `K_i = conditioning.bins[i]`, `K = sum K_i`,
//! `H = prod K_i`. A linear layer `L` with tensors `L.weight (out, in)` and `L.bias (out,)`
//! computes `L(u) = u @ L.weight.T + L.bias` (exactly `torch.nn.Linear`). `f` is the
//! activation of `config.activation`: `leaky_relu` with `negative_slope` (default 0.2,
//! `torch.nn.functional.leaky_relu`), `relu`, `tanh` or `identity`. `[u, v]` is
//! concatenation along the feature axis (`torch.cat([u, v], dim=1)`).
//!
//! **Inputs.** `o (b, n)`: raw observation; `z (b, d)`: raw conditioning in physical units.
//!
//! 1. Observation normalizer (all architectures and the value net):
//!    `x = (o - obs_norm.mean) / obs_norm.std` with `obs_norm.mean (n,)`, `obs_norm.std (n,)`.
//! 2. Conditioning encodings, from the declared ranges `[lo_i, hi_i]`:
//!    - continuous `c(z)_i = z_i * s_i + t_i` with `s_i = 2 / (hi_i - lo_i)` and
//!      `t_i = -lo_i * s_i - 1` (maps the range to `[-1, 1]`, no clamping), shape `(b, d)`;
//!    - one-hot `h(z)`: per dimension the bin `k_i = clamp(floor((z_i - lo_i) / (hi_i - lo_i) * K_i), 0, K_i - 1)`
//!      (NaN -> 0), one-hot over `K_i`, concatenated over dimensions, shape `(b, K)`;
//!    - joint bin (multihead): `j = sum_i k_i * prod_{i' > i} K_{i'}` (first dimension most significant).
//! 3. The networks (`e` = `c(z)` for `-c`, `h(z)` for `-d`):
//!
//! | architecture | forward | tensors (besides `log_std (a,)`) |
//! |---|---|---|
//! | `fixed` | `m = out(f(fc2(f(fc1(x)))))` (z ignored) | `fc1 (w, n)`, `fc2 (w, w)`, `out (a, w)` |
//! | `naive-c` | `m = out(f(fc2(f(fc1([x, c(z)])))))` | `fc1 (w, n + d)`, `fc2 (w, w)`, `out (a, w)` |
//! | `naive-d` | `m = out(f(fc2(f(fc1([x, h(z)])))))` | `fc1 (w, n + K)`, `fc2 (w, w)`, `out (a, w)` |
//! | `multihead-d` | `t = f(fc2(f(fc1(x))))`, `m = t @ heads.weight[j].T + heads.bias[j]` | `fc1 (w, n)`, `fc2 (w, w)`, `heads.weight (H, a, w)`, `heads.bias (H, a)` |
//! | `film-c` | `h1 = f(fc1(x))`, `g = G(c(z))`, `h1' = (1 + g[:, :w]) * h1 + g[:, w:]`, `m = out(f(fc2(h1')))` | `fc1 (w, n)`, `film.generator.out (2w, d)`, `fc2 (w, w)`, `out (a, w)` |
//! | `film*-c` | `h1 = f(fc1([x, c(z)]))`, `g = G(c(z))`, `h1' = (1 + g[:, :w]) * h1 + g[:, w:]`, `m = out(f(fc2(h1')))` | `fc1 (w, n + d)`, `film.generator.out (2w, d)`, `fc2 (w, w)`, `out (a, w)` |
//! | `film*-d` | as `film*-c` with `h(z)` for `c(z)` | `fc1 (w, n + K)`, `film.generator.out (2w, K)`, `fc2 (w, w)`, `out (a, w)` |
//!
//! (`fc1 (w, n)` means `fc1.weight (w, n)` and `fc1.bias (w,)`.) The FiLM generator `G` is
//! `film.generator.out` for the default linear generator; with
//! `film_generator = {"kind":"mlp","hidden":u,"hidden_layers":L,"activation":..}` it is
//! `G = out(f_g(hidden{L-1}(... f_g(hidden0(e)))))` with extra tensors
//! `film.generator.hidden{i}.weight (u, d or u)`, `.bias (u,)`.
//!
//! 4. The action distribution is `N(m, diag(exp(log_std))^2)`; the deployed action is the mean `m`.
//!    With `"log_std":"conditioned"` in the config ([`LogStdMode::Conditioned`]; absent means
//!    shared) the log-std of a row is `log_std + log_std_cond @ e` with the extra tensor
//!    `log_std_cond (a, enc)` (`enc` the width of `e`, created last, initialized to 0).
//!
//! **Value network** ([`ValueNet`], `kind = "value"`): `V = out(f(fc2(f(fc1([x, c(z)])))))`
//! squeezed to `(b,)`, tensors `fc1 (W, n + d)`, `fc2 (W, W)`, `out (1, W)`, `obs_norm.*`,
//! where `W = hidden` (default 512) and `[x, c(z)] = x` when `cond_ranges` is empty.
//!
//! **Initialization** (from `ChaCha8Rng::seed_from_u64(seed)` via [`film::SeededVarMap`],
//! variables drawn in the order listed by `named_vars()`, which is also the order above:
//! `fc1`, `film.*`, `fc2`, `out`/`heads`, `log_std`): hidden weights `N(0, 2 / in)`, hidden
//! biases `U(-1/sqrt(in), 1/sqrt(in))`; policy output (`out`, `heads`) weights
//! `N(0, 0.01^2 / w)`, biases 0; value output weight `N(0, 1 / W)`, bias 0; FiLM generator
//! output weight and bias 0 (a fresh FiLM layer is the identity); `log_std = log_std_init`.
//!
//! A loader that reads the tensors by these names, applies the normalizer and encoder as in
//! steps 1-2 and the table in step 3 reproduces the actions of [`DeployPolicy::act`] and of the
//! candle forward up to float rounding. `policies/tools/reference_forward.py` is such a loader in pure
//! Python; run against files from the `export_reference` example it matched
//! [`DeployPolicy::act`] to 1.11e-6 over 35 cases (all architectures; see `policies/BENCHMARKS.md`).
//!
//! Errors are [`PolicyError`]; the alias `policies::error::Result` is not re-exported at the
//! root, so glob imports of several toolkit crates do not bring colliding `Result`s; the one
//! [`Activation`] is `film`'s, re-exported.

pub mod arch;
pub mod config;
pub mod custom;
pub mod deploy;
pub mod distribution;
pub mod error;
pub mod flat;
pub mod io;
pub mod kernels;
pub mod layers;
pub mod mlp;
pub mod policy;
mod trunk;
pub mod value;

pub use ::deploy::Kernel;
pub use arch::{
    FilmC, FilmStarC, FilmStarD, Fixed, ForwardBackend, MultiheadD, NaiveC, NaiveD, Policy,
    PolicyCore, LOG_STD_COND,
};
pub use config::{
    Architecture, ConditioningSpec, Encoding, LogStdMode, PolicyConfig, ValueConfig, Wiring,
};
pub use custom::{load_net, save_net, CandleDeploy};
pub use deploy::DeployPolicy;
pub use distribution::DiagGaussian;
pub use error::PolicyError;
pub use film::{Activation, CondRange, GeneratorConfig, Warp};
pub use io::{
    load_tensors, load_tensors_from_bytes, remove_stale_temporaries, save_tensors,
    serialize_tensors, temp_path_for, write_atomic, TensorFile,
};
pub use kernels::{amx, fused, simd};
pub use layers::ObsNormalizer;
pub use policy::{ConditionedPolicy, ValueFunction};
pub use value::ValueNet;
