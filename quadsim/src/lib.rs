//! # quadsim: a fast quadrotor racing simulator
//!
//! (crate docs being written.)

pub mod conditioning;
pub mod config;
pub mod control;
pub mod dynamics;
pub mod error;
pub mod math;
pub mod params;
pub mod replay;
pub mod residual;
pub mod task;
pub mod track;
pub mod vec_env;

pub use conditioning::{Conditioning, ConditioningConfig, ConditioningKind, ConditioningSampling};
pub use config::{
    EnvConfig, GateEncoding, ObsFrame, ObservationConfig, ResetConfig, RewardConfig,
    ThrustLimitMode, Toggle, TrackSource,
};
pub use control::RateController;
pub use dynamics::{QuadState, Quadrotor};
pub use error::{QuadsimError, Result};
pub use params::{InitialState, QuadParams};
pub use residual::ResidualCoeffs;
pub use task::{CrashKind, EnvShared, RaceEnv, StepResult};
pub use track::{BuiltinTrack, Crossing, Gate, GateGeom, StartPose, Track, WorldBox};
pub use vec_env::{EpisodeInfo, RaceVecEnv};
