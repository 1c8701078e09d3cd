#![doc = include_str!("../README.md")]
//! Glue between `quadsim` and `rl`, shared by the example binaries: the vector-environment
//! adapter, evaluation flights over conditioning grids, conditioning schedules, plots, and
//! the live-flight server of `fly --serve`.
pub mod adapter;
pub mod aim;
pub mod campaign;
pub mod cli;
pub mod distill;
pub mod eval;
pub mod knob_walk;
pub mod lock;
pub mod onnx;
pub mod plot;
pub mod recipe;
pub mod robustness;
pub mod run;
pub mod schedule;
pub mod serve;
pub mod train;

pub use adapter::RlRaceEnv;
