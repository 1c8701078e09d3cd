//! # quadsim: a fast quadrotor racing simulator
//!
//! (crate docs: see the module list; full docs below are being written.)

pub mod control;
pub mod dynamics;
pub mod error;
pub mod math;
pub mod params;
pub mod residual;
pub mod track;

pub use control::RateController;
pub use dynamics::{QuadState, Quadrotor};
pub use error::{QuadsimError, Result};
pub use params::{InitialState, QuadParams};
pub use residual::ResidualCoeffs;
pub use track::{BuiltinTrack, Crossing, Gate, GateGeom, StartPose, Track, WorldBox};
