//! Glue between `quadsim` and `rl`, shared by the example binaries: the vector-environment
//! adapter, evaluation over conditioning grids, conditioning schedules and plots.
pub mod plot;
pub mod schedule;
