//! The compute kernels of the training fast path: the fused trunk forward / backward on raw
//! `f32` buffers and its candle op ([`fused`]), the `bf16` products on Intel AMX tiles
//! ([`amx`]), and the run-time choice of vector width for their elementwise passes
//! ([`simd`]). Re-exported at the crate root as `ucnc_policies::{fused, amx, simd}`.

pub mod amx;
pub mod fused;
pub mod simd;
