#![doc = include_str!("../README.md")]
//! Conditioning layers for candle-nn networks: FiLM, augmented FiLM (FiLM*), a multihead
//! bank with per-row routing, conditioning encoders, and seeded initialization.
//!
//! Any candle network can be conditioned on a user input `z` (e.g. a robot's maximum
//! thrust-to-weight ratio, paper: Bauersfeld et al., ICRA 2023):
//!
//! ```
//! use candle_core::{DType, Device, Module, Tensor};
//! use ucnc_film::{film, ConditionedModule, ContinuousEncoder, CondRange, FilmConfig, SeededVarMap};
//!
//! let vars = SeededVarMap::new(42); // reproducible init (candle's CPU RNG cannot be seeded)
//! let vb = vars.var_builder(DType::F32, &Device::Cpu);
//! let fc1 = candle_nn::linear(10, 64, vb.pp("fc1")).unwrap();
//! let mod1 = film(FilmConfig::new(64, 1), vb.pp("film")).unwrap();
//! let enc = ContinuousEncoder::new(&[CondRange::new(1.6, 4.5)]).unwrap();
//!
//! let obs = Tensor::zeros((8, 10), DType::F32, &Device::Cpu).unwrap();
//! let twr = Tensor::full(3.0f32, (8, 1), &Device::Cpu).unwrap();
//! let h = fc1.forward(&obs).unwrap().relu().unwrap();
//! let h = mod1.forward_cond(&h, &enc.encode(&twr).unwrap()).unwrap();
//! assert_eq!(h.dims(), &[8, 64]);
//! ```
//!
//! **Encoded, not raw.** The layers take the *encoded* conditioning: encode the raw knob with
//! [`ContinuousEncoder`] (each declared range mapped to `[-1, 1]`) or [`OneHotEncoder`] first,
//! as above. (`ucnc-policies`' `Policy` takes raw values and encodes inside.) A custom network
//! is built from these layers directly; `ucnc-policies` saves, loads and deploys it
//! (`save_net`, `load_net`, `CandleDeploy`), and `cargo run --release -p ucnc-film --example
//! custom_net` trains, saves, loads and checks one.
//!
//! Layers follow candle-nn: a config struct plus a constructor taking a `VarBuilder`
//! ([`film()`], [`film_star`], [`multihead()`]); single-input parts implement
//! `candle_core::Module`, two-input layers implement [`ConditionedModule`].
//!
//! [`ops`] holds fused CPU ops with cheap backward passes ([`ops::bias_add`], [`ops::linear`];
//! the leaky ReLU of [`Activation`] is fused too), used by the layers here; candle's
//! broadcast-bias backward and `maximum`-based leaky ReLU were the measured bottlenecks of a
//! training step (see `policies/BENCHMARKS.md`).
//!
//! The plain config types [`Activation`], [`CondRange`], [`Warp`] and [`GeneratorConfig`] are
//! `ucnc-deploy`'s (the `no_std` forward reads the same JSON), re-exported here; an
//! [`Activation`] runs on tensors through [`ActivationExt::forward`].
//!
//! Errors are [`FilmError`]; the alias `film::error::Result` is not re-exported at the root,
//! so glob imports of several toolkit crates do not bring colliding `Result`s.

pub mod activation;
pub mod encoding;
pub mod error;
pub mod init;
pub mod modulation;
pub mod multihead;
pub mod ops;

pub use activation::{Activation, ActivationExt};
pub use encoding::{CondRange, ContinuousEncoder, OneHotEncoder, Warp};
pub use error::FilmError;
pub use init::SeededVarMap;
pub use modulation::{
    film, film_star, ConditionedModule, Film, FilmConfig, FilmStar, GeneratorConfig,
};
pub use multihead::{multihead, multihead_with_init, MultiHead, MultiHeadConfig};
