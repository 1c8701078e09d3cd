//! The batched, tensor-free vector-environment interface that PPO consumes.
//!
//! The workspace has one such contract, defined in the `ucnc-vecenv` crate (whose docs give
//! the buffer table, the units and the same-step autoreset semantics) and re-exported here, so
//! that `rl::env::VecEnv`, `rl::VecEnv` and `vecenv::VecEnv` are one trait: a simulator
//! implements it by depending on `ucnc-vecenv` alone, without this crate or candle
//! (`ucnc-quadsim`'s `RaceVecEnv` does). For a simulator of one environment implement
//! [`crate::Env`] instead and batch it with [`crate::VecEnvAdapter`].
//!
//! In short, every buffer is a flat, row-major slice (`observations`, `conditioning`,
//! `final_observations`, `final_conditioning`: `num_envs` rows of `obs_dim` / `cond_dim`;
//! `rewards`, `terminated`, `truncated`: one per env); an env whose episode ends in `step` is
//! reset in that call, its last observation kept in `final_observations`.

pub use vecenv::{collect_episode_infos, EnvError, EnvSpec, EpisodeInfo, VecEnv, VecEnvPart};
