//! Shared helpers and proptest strategies for the integration tests.
#![allow(dead_code)]

use candle_core::{Device, Tensor};
use policies::{Architecture, ConditioningSpec, PolicyConfig};

/// A small config (fast tests) of `arch` with TWR-and-yaw vector conditioning.
pub fn small_cfg(arch: Architecture, hidden: usize) -> PolicyConfig {
    PolicyConfig {
        architecture: arch,
        obs_dim: 7,
        action_dim: 3,
        conditioning: ConditioningSpec {
            ranges: vec![
                policies::CondRange::new(1.6, 4.5),
                policies::CondRange::new(-45.0, 45.0),
            ],
            bins: vec![5, 3],
        },
        hidden,
        ..PolicyConfig::default()
    }
}

/// Deterministic pseudo-random tensor `(rows, cols)` with entries in `[lo, hi)`.
pub fn pseudo(rows: usize, cols: usize, lo: f32, hi: f32, seed: u64) -> Tensor {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let v: Vec<f32> = (0..rows * cols)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            lo + (hi - lo) * ((s >> 40) as f32 / (1u64 << 24) as f32)
        })
        .collect();
    Tensor::from_vec(v, (rows, cols), &Device::Cpu).expect("shape matches data length")
}

/// Raw conditioning rows for `small_cfg`: TWR in [1.2, 5.0], yaw in [-60, 60] (some outside).
pub fn cond_rows(rows: usize, seed: u64) -> Tensor {
    let a = pseudo(rows, 1, 1.2, 5.0, seed);
    let b = pseudo(rows, 1, -60.0, 60.0, seed ^ 0xabc);
    Tensor::cat(&[&a, &b], 1).expect("same rows")
}
