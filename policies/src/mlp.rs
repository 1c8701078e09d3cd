//! A small MLP policy and value function of any depth implementing [`ConditionedPolicy`] and
//! [`ValueFunction`], with the raw conditioning concatenated to the normalized observation.
//!
//! For tests, reference tasks (the Pendulum of `rl`) and quick experiments: constant weights
//! ([`Mlp::fill`]) give hand-checkable outputs. The paper's architectures are [`crate::Policy`];
//! its `fixed` is the two-hidden-layer special case without conditioning.

use candle_core::{DType, Device, Tensor, Var};
use film::{Activation, ActivationExt};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::policy::{ConditionedPolicy, ValueFunction};

/// A dense MLP `x -> act(x W1 + b1) -> ... -> x Wn + bn` with weights stored `(in, out)`,
/// applied to `concat((obs - mean) / std, cond)`.
///
/// Init: weights uniform in `+-sqrt(1 / fan_in)` times a per-layer gain, biases 0, from a
/// seeded ChaCha8 stream (candle's CPU RNG cannot be seeded).
pub struct Mlp {
    layers: Vec<(Var, Var)>,
    act: Activation,
    obs_mean: Tensor,
    obs_std: Tensor,
    obs_dim: usize,
    cond_dim: usize,
}

impl Mlp {
    /// Build with `sizes = [in, h1, ..., out]` (`in = obs_dim + cond_dim`), the gain of the last
    /// layer's init, and a seed.
    pub fn new(
        obs_dim: usize,
        cond_dim: usize,
        hidden: &[usize],
        out: usize,
        act: Activation,
        last_gain: f32,
        seed: u64,
    ) -> candle_core::Result<Self> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut sizes = vec![obs_dim + cond_dim];
        sizes.extend_from_slice(hidden);
        sizes.push(out);
        let mut layers = Vec::new();
        for (k, w) in sizes.windows(2).enumerate() {
            let (fan_in, fan_out) = (w[0], w[1]);
            let gain = if k + 2 == sizes.len() { last_gain } else { 1.0 };
            let bound = gain * (1.0 / fan_in as f32).sqrt();
            let data: Vec<f32> = (0..fan_in * fan_out)
                .map(|_| rng.gen_range(-1.0f32..1.0) * bound)
                .collect();
            let wv = Var::from_vec(data, (fan_in, fan_out), &Device::Cpu)?;
            let bv = Var::zeros(fan_out, DType::F32, &Device::Cpu)?;
            layers.push((wv, bv));
        }
        Ok(Self {
            layers,
            act,
            obs_mean: Tensor::zeros(obs_dim, DType::F32, &Device::Cpu)?,
            obs_std: Tensor::ones(obs_dim, DType::F32, &Device::Cpu)?,
            obs_dim,
            cond_dim,
        })
    }

    /// Overwrite every weight and bias with the constant `c` (hand-checkable tests).
    pub fn fill(&self, c: f32) -> candle_core::Result<()> {
        for (w, b) in &self.layers {
            w.set(&Tensor::full(c, w.shape(), &Device::Cpu)?)?;
            b.set(&Tensor::full(c, b.shape(), &Device::Cpu)?)?;
        }
        Ok(())
    }

    /// Forward pass.
    ///
    /// # Shapes
    /// `obs: (b, obs_dim)`, `cond: (b, cond_dim)` -> `(b, out)`
    pub fn forward(&self, obs: &Tensor, cond: &Tensor) -> candle_core::Result<Tensor> {
        let x = obs
            .broadcast_sub(&self.obs_mean)?
            .broadcast_div(&self.obs_std)?;
        let mut x = if self.cond_dim > 0 {
            Tensor::cat(&[&x, cond], 1)?
        } else {
            x
        };
        let n = self.layers.len();
        for (k, (w, b)) in self.layers.iter().enumerate() {
            x = x.matmul(w.as_tensor())?.broadcast_add(b.as_tensor())?;
            if k + 1 < n {
                x = self.act.forward(&x)?;
            }
        }
        Ok(x)
    }

    fn named(&self, prefix: &str) -> Vec<(String, Var)> {
        let mut out = Vec::new();
        for (k, (w, b)) in self.layers.iter().enumerate() {
            out.push((format!("{prefix}fc{k}.weight"), w.clone()));
            out.push((format!("{prefix}fc{k}.bias"), b.clone()));
        }
        out
    }

    fn set_norm(&mut self, mean: &[f32], std: &[f32]) -> candle_core::Result<()> {
        if mean.len() != self.obs_dim || std.len() != self.obs_dim {
            candle_core::bail!(
                "normalizer of length {}/{} for obs_dim {}",
                mean.len(),
                std.len(),
                self.obs_dim
            );
        }
        self.obs_mean = Tensor::from_slice(mean, self.obs_dim, &Device::Cpu)?;
        self.obs_std = Tensor::from_slice(std, self.obs_dim, &Device::Cpu)?;
        Ok(())
    }
}

/// Gaussian MLP policy: mean from an [`Mlp`], state-independent learned `log_std`.
pub struct MlpPolicy {
    /// The mean network.
    pub net: Mlp,
    /// Learned log standard deviation, `(action_dim,)`.
    pub log_std: Var,
    action_dim: usize,
}

impl MlpPolicy {
    /// A policy with the given hidden sizes; output layer gain 0.01 (near-zero initial mean,
    /// as CleanRL / SB3 orthogonal init with gain 0.01) and `log_std = log_std_init`.
    pub fn new(
        obs_dim: usize,
        cond_dim: usize,
        action_dim: usize,
        hidden: &[usize],
        act: Activation,
        log_std_init: f32,
        seed: u64,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            net: Mlp::new(obs_dim, cond_dim, hidden, action_dim, act, 0.01, seed)?,
            log_std: Var::from_vec(vec![log_std_init; action_dim], action_dim, &Device::Cpu)?,
            action_dim,
        })
    }
}

impl ConditionedPolicy for MlpPolicy {
    fn obs_dim(&self) -> usize {
        self.net.obs_dim
    }
    fn cond_dim(&self) -> usize {
        self.net.cond_dim
    }
    fn action_dim(&self) -> usize {
        self.action_dim
    }
    fn mean(&self, obs: &Tensor, cond: &Tensor) -> candle_core::Result<Tensor> {
        self.net.forward(obs, cond)
    }
    fn log_std(&self) -> Tensor {
        self.log_std.as_tensor().clone()
    }
    fn named_vars(&self) -> Vec<(String, Var)> {
        let mut v = self.net.named("");
        v.push(("log_std".to_string(), self.log_std.clone()));
        v
    }
    fn set_obs_normalizer(&mut self, mean: &[f32], std: &[f32]) -> candle_core::Result<()> {
        self.net.set_norm(mean, std)
    }
}

/// MLP state-value function with a scalar output (output gain 1).
pub struct MlpValue {
    /// The network, output width 1.
    pub net: Mlp,
}

impl MlpValue {
    /// A value network with the given hidden sizes.
    pub fn new(
        obs_dim: usize,
        cond_dim: usize,
        hidden: &[usize],
        act: Activation,
        seed: u64,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            net: Mlp::new(obs_dim, cond_dim, hidden, 1, act, 1.0, seed)?,
        })
    }
}

impl ValueFunction for MlpValue {
    fn value(&self, obs: &Tensor, cond: &Tensor) -> candle_core::Result<Tensor> {
        self.net.forward(obs, cond)?.squeeze(1)
    }
    fn named_vars(&self) -> Vec<(String, Var)> {
        self.net.named("")
    }
    fn set_obs_normalizer(&mut self, mean: &[f32], std: &[f32]) -> candle_core::Result<()> {
        self.net.set_norm(mean, std)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Constant weights 0.5, 2 -> 2 -> 1 relu: h = relu(0.5 (x0 + x1) + 0.5) per unit,
    /// y = 0.5 (h + h) + 0.5 = h + 0.5. For x = (1, 3): h = 2.5, y = 3.0.
    #[test]
    fn hand_checked_forward() {
        let v = MlpValue::new(2, 0, &[2], Activation::Relu, 0).unwrap();
        v.net.fill(0.5).unwrap();
        let obs = Tensor::new(&[[1.0f32, 3.0]], &Device::Cpu).unwrap();
        let cond = Tensor::zeros((1, 0), DType::F32, &Device::Cpu).unwrap();
        let y = v.value(&obs, &cond).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(y, vec![3.0]);
    }

    #[test]
    fn same_seed_same_weights() {
        let a = MlpPolicy::new(3, 1, 2, &[8], Activation::Tanh, 0.0, 7).unwrap();
        let b = MlpPolicy::new(3, 1, 2, &[8], Activation::Tanh, 0.0, 7).unwrap();
        let values = |v: &Var| v.as_tensor().flatten_all()?.to_vec1::<f32>();
        for ((na, va), (nb, vb)) in a.named_vars().iter().zip(b.named_vars()) {
            assert_eq!(na, &nb);
            assert_eq!(values(va).unwrap(), values(&vb).unwrap());
        }
    }
}
