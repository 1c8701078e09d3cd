//! Shared helpers and proptest strategies for the integration tests.
#![allow(dead_code)]

use candle_core::{Device, Tensor};
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;
use ucnc_policies::{
    Activation, Architecture, ConditionedPolicy, ConditioningSpec, GeneratorConfig, Policy,
    PolicyConfig,
};

/// A small config (fast tests) of `arch` with TWR-and-yaw vector conditioning.
pub fn small_cfg(arch: Architecture, hidden: usize) -> PolicyConfig {
    let cond = ConditioningSpec::discrete(
        vec![
            ucnc_policies::CondRange::new(1.6, 4.5),
            ucnc_policies::CondRange::new(-45.0, 45.0),
        ],
        vec![5, 3],
    );
    PolicyConfig::new(arch, 7, 3, cond).with_hidden(hidden)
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

/// Adds `U(-0.5, 0.5)` noise to every variable of `p` (so that FiLM layers are not the
/// identity and outputs are not tiny) and sets a random observation normalizer.
pub fn randomize(p: &mut Policy, seed: u64, obs_dim: usize) -> candle_core::Result<()> {
    for (i, (_, v)) in p.named_vars().into_iter().enumerate() {
        let noise =
            pseudo(1, v.elem_count(), -0.5, 0.5, seed ^ (i as u64 * 7919)).reshape(v.shape())?;
        v.set(&(v.as_tensor() + noise)?)?;
    }
    let mean = pseudo(1, obs_dim, -1.0, 1.0, seed ^ 1)
        .flatten_all()?
        .to_vec1::<f32>()?;
    let std = pseudo(1, obs_dim, 0.2, 3.0, seed ^ 2)
        .flatten_all()?
        .to_vec1::<f32>()?;
    p.set_obs_normalizer(&mean, &std)
}

/// [`small_cfg`] varied as the property tests vary it: `obs_dim` observations, hidden
/// activation `[leaky ReLU 0.2, ReLU, tanh][act_i]` and, if `mlp_gen`, an MLP FiLM generator
/// (11 units, 2 layers, tanh; used by the FiLM architectures only).
pub fn varied_cfg(
    arch: Architecture,
    hidden: usize,
    obs_dim: usize,
    act_i: usize,
    mlp_gen: bool,
) -> PolicyConfig {
    let mut cfg = small_cfg(arch, hidden);
    cfg.obs_dim = obs_dim;
    cfg.activation = [Activation::default(), Activation::Relu, Activation::Tanh][act_i];
    if mlp_gen {
        cfg.film_generator = GeneratorConfig::Mlp {
            hidden: 11,
            hidden_layers: 2,
            activation: Activation::Tanh,
        };
    }
    cfg
}

/// `(config, seed)` over every architecture, the widths `hiddens`, 1 to 19 observations,
/// the three activations and both FiLM generators ([`varied_cfg`]).
pub fn cfg_strategy(hiddens: &'static [usize]) -> impl Strategy<Value = (PolicyConfig, u64)> {
    (
        0usize..Architecture::ALL.len(),
        0..hiddens.len(),
        1usize..20,
        0usize..3,
        any::<bool>(),
        any::<u64>(),
    )
        .prop_map(move |(a, h, n, act, mlp, seed)| {
            (
                varied_cfg(Architecture::ALL[a], hiddens[h], n, act, mlp),
                seed,
            )
        })
}

/// A fresh policy of `cfg` from `seed`, [`randomize`]d, for a property test.
pub fn random_policy(cfg: &PolicyConfig, seed: u64) -> Result<Policy, TestCaseError> {
    let fail = |e: String| TestCaseError::fail(e);
    let mut p = Policy::new(cfg, seed).map_err(|e| fail(e.to_string()))?;
    randomize(&mut p, seed, cfg.obs_dim).map_err(|e| fail(e.to_string()))?;
    Ok(p)
}
