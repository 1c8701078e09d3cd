//! PPO (Schulman et al. 2017) for user-conditioned policies, over a tensor-free batched
//! vector-environment trait.
//!
//! - [`env`](mod@env): the [`VecEnv`] trait any simulator implements (flat `f32` buffers, separate
//!   `terminated` / `truncated`, same-step autoreset with final observations, per-env
//!   conditioning).
//! - [`Trainer`]: rollouts, [`gae::compute_gae`], the clipped surrogate ([`loss`]), AdamW with
//!   exportable moments and global gradient-norm clipping ([`optim`]), learning-rate schedule,
//!   optional KL early stop, running observation normalization ([`normalize`]), optional reward
//!   scaling, atomic checkpoints ([`checkpoint`]) and JSONL metrics ([`metrics`]).
//!   When both networks give a raw-buffer view (`policies::flat::FlatNet`, e.g. `policies`
//!   networks on `ForwardBackend::Fused`) the whole update runs on raw buffers: closed-form
//!   loss gradients at the outputs ([`loss::ppo_output_grads`]), backward through the fused
//!   kernels, clipping and AdamW on the packed parameters, and the rollout's inference on the
//!   same kernels ([`Trainer::uses_flat_path`]); otherwise through candle's autograd. Both
//!   paths compute the same update (tested to 1e-4 for every architecture) and share the
//!   checkpoint format.
//! - [`evaluate`]: deterministic or stochastic evaluation over whole episodes.
//! - [`mlp`]: a small MLP policy / value implementing the `policies` traits, for tests and the
//!   Pendulum reference task (`cargo run --release -p ucnc-rl --example pendulum`).
//!
//! `rl` knows nothing of quadrotors.
//!
//! ```no_run
//! use ucnc_rl::{evaluate, PpoConfig, TrainOptions, Trainer, VecEnv};
//! # fn demo<E: VecEnv>(mut env: E) -> Result<(), ucnc_rl::RlError> {
//! let spec = env.spec();
//! let policy = ucnc_rl::mlp::MlpPolicy::new(spec.obs_dim, spec.cond_dim, spec.action_dim,
//!     &[64, 64], ucnc_rl::mlp::Activation::Tanh, 0.0, 1)?;
//! let value = ucnc_rl::mlp::MlpValue::new(spec.obs_dim, spec.cond_dim, &[64, 64],
//!     ucnc_rl::mlp::Activation::Tanh, 2)?;
//! let mut trainer = Trainer::new(PpoConfig::default(), policy, value, spec, 0)?;
//! trainer.train(&mut env, 100_000, &TrainOptions::default())?;
//! let stats = evaluate(trainer.policy(), &mut env, 10, true, 123)?;
//! println!("{}", stats.mean_return);
//! # Ok(()) }
//! ```
#![warn(missing_docs)]

pub mod checkpoint;
pub mod config;
pub mod env;
pub mod error;
pub mod eval;
pub(crate) mod flat;
pub mod gae;
pub mod loss;
pub mod metrics;
pub mod mlp;
pub mod normalize;
pub mod optim;
pub mod ppo;

pub use config::{LrSchedule, PpoConfig};
pub use env::{EnvSpec, EnvStateError, EpisodeInfo, VecEnv};
pub use error::{Result, RlError};
pub use eval::{evaluate, EvalStats};
pub use metrics::UpdateMetrics;
pub use normalize::RunningMeanStd;
pub use optim::{AdamW, AdamWConfig};
pub use ppo::{TrainOptions, TrainSummary, Trainer, CHECKPOINT_FILE};
