#![doc = include_str!("../README.md")]
//! The drone-racing application: the crate that joins the simulator (`quadsim`) to the learner
//! (`rl`) and the networks (`policies`): training runs in run folders ([`train`], [`lock`]),
//! evaluation flights over knob grids ([`eval`]), knob schedules and walks ([`schedule`],
//! [`knob_walk`]), robustness sweeps ([`robustness`]), distillation ([`distill`]), aiming the
//! body ([`aim`]), loading policy folders ([`run`]), the ONNX export ([`onnx`]), the shipped policies embedded in the library
//! ([`shipped`]) and the parsers of the text forms users type ([`parse`]). The simulator's batch is itself
//! the learner's environment (`quadsim::RaceVecEnv` implements `rl::VecEnv`, with
//! `RaceVecEnv::without_conditioning` for `fixed` policies), so no adapter sits between them.
//! Every fallible call returns [`RacingError`] ([`error`]).
pub mod aim;
pub mod airframe;
pub mod distill;
pub mod error;
pub mod eval;
pub mod knob_walk;
pub mod lock;
pub mod onnx;
pub mod parse;
pub mod recipe;
pub mod robustness;
pub mod run;
pub mod schedule;
pub mod shipped;
pub mod train;

pub use error::{RacingError, Result};
