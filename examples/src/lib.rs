//! Glue between `quadsim` and `rl`, shared by the example binaries: the vector-environment
//! adapter, evaluation flights over conditioning grids, conditioning schedules and plots.
pub mod adapter;
pub mod cli;
pub mod eval;
pub mod lock;
pub mod plot;
pub mod run;
pub mod schedule;
pub mod train;

pub use adapter::RlRaceEnv;
