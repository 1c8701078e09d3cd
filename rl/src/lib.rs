//! PPO for conditioned policies (being written).
pub mod env;
pub use env::{EnvSpec, EpisodeInfo, VecEnv};
