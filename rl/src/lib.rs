#![doc = include_str!("../README.md")]
//! PPO (Schulman et al. 2017) for user-conditioned policies, over a tensor-free batched
//! vector-environment trait.
//!
//! - [`env`](mod@env): the [`VecEnv`] trait any batched simulator implements (flat `f32`
//!   buffers, separate `terminated` / `truncated`, same-step autoreset with final observations,
//!   per-env conditioning, `step` returning [`EnvError`] on bad input) and the one
//!   [`EpisodeInfo`] record: the workspace's one contract, defined in `ucnc-vecenv` (which a
//!   simulator can implement without depending on this crate) and re-exported here.
//! - [`single`]: the [`Env`] trait for one environment and [`VecEnvAdapter`], which batches
//!   any number of them into a [`VecEnv`] (autoreset, final observation and conditioning,
//!   episode statistics): a new task is its dynamics, reward and observation.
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
//!   checkpoint format. On more than one thread the flat path splits an env that allows it
//!   ([`VecEnv::split_mut`]; [`VecEnvAdapter`] does) into one part per thread, each running
//!   its whole rollout (policy forward, noise, steps) with no synchronization between steps;
//!   the run is bit-identical to the whole-batch loop's.
//! - [`evaluate`]: deterministic or stochastic evaluation over whole episodes.
//! - [`distill`](mod@distill): DAgger distillation of teachers, each owning an interval of the
//!   knob ([`KnobSwitch`]), into one conditioned student, on the states the student visits.
//!
//! The networks come from `ucnc-policies` (here under its workspace alias `policies`): the
//! paper's architectures (`policies::Policy`) or a plain MLP (`policies::mlp`). Examples:
//! `cargo run --release -p ucnc-rl --example speed_knob` (PPO on a 1-D cart whose knob is
//! the target speed) and `--example pendulum` (the Pendulum reference task).
//!
//! `rl` knows nothing of quadrotors.
//!
//! ```no_run
//! use policies::mlp::{MlpPolicy, MlpValue};
//! use policies::Activation;
//! use ucnc_rl::{evaluate, PpoConfig, TrainOptions, Trainer, VecEnv};
//! # fn demo<E: VecEnv>(mut env: E) -> Result<(), ucnc_rl::RlError> {
//! let spec = env.spec();
//! let (o, c, a) = (spec.obs_dim, spec.cond_dim, spec.action_dim);
//! let policy = MlpPolicy::new(o, c, a, &[64, 64], Activation::Tanh, 0.0, 1)?;
//! let value = MlpValue::new(o, c, &[64, 64], Activation::Tanh, 2)?;
//! let mut trainer = Trainer::new(PpoConfig::default(), policy, value, spec, 0)?;
//! trainer.train(&mut env, 100_000, &TrainOptions::default())?;
//! let stats = evaluate(trainer.policy(), &mut env, 10, true, 123)?;
//! println!("{}", stats.mean_return);
//! # Ok(()) }
//! ```
//!
//! Errors are [`RlError`] ([`EnvError`] from environments); the alias `rl::error::Result` is
//! not re-exported at the root, so glob imports of several toolkit crates do not collide.

#![warn(missing_docs)]

pub mod checkpoint;
pub mod config;
pub mod distill;
pub mod env;
pub mod error;
pub mod eval;
pub(crate) mod flat;
pub mod gae;
pub mod kickstart;
pub mod loss;
pub mod metrics;
pub mod normalize;
pub mod optim;
pub mod ppo;
pub mod single;

pub use config::{LrSchedule, PpoConfig};
pub use distill::{distill, DistillConfig, DistillIteration, KnobSwitch, Teacher};
pub use env::{collect_episode_infos, EnvError, EnvSpec, EpisodeInfo, VecEnv, VecEnvPart};
pub use error::RlError;
pub use eval::{evaluate, EvalStats};
pub use kickstart::Kickstart;
pub use metrics::UpdateMetrics;
pub use normalize::RunningMeanStd;
pub use optim::{AdamW, AdamWConfig};
pub use ppo::{TrainOptions, TrainSummary, Trainer, CHECKPOINT_FILE};
pub use single::{Env, Step, VecEnvAdapter};
