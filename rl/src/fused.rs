//! PPO on raw buffers: the closed-form loss gradients at the network outputs, and
//! [`FusedValueNet`], a value function on the fused two-hidden-layer kernels of
//! [`policies::fused`] (re-exported here: [`FusedMlp`], [`MlpGrads`], [`Workspace`]).
//!
//! candle's autograd spends most of a 512-wide backward pass in elementwise passes and fresh
//! allocations (see `rl/BENCHMARKS.md`); the kernels call `gemm` directly on cache-sized row
//! blocks and are checked against candle's autograd in `policies::fused`.

use candle_core::Tensor;
pub use policies::fused::{fused_mlp, packed_len, FusedMlp, MlpGrads, Workspace, CHUNK_ROWS};

/// Gradients of PPO's loss at the network outputs, for minibatch size `B`:
/// `L = -mean min(r A, clip(r) A) + c_v 0.5 mean (V - R)^2 - c_e H` with the diagonal Gaussian
/// `ln p = -0.5 |z|^2 - sum ln sigma - const`, `z = (a - mu) / sigma`, `r = exp(ln p - ln p_old)`.
///
/// `g_i = dL/d ln p_i = -A_i r_i / B` where the unclipped term is the minimum, else 0; then
/// `dL/dmu_ij = g_i z_ij / sigma_j`, `dL/d ln sigma_j = sum_i g_i (z_ij^2 - 1) - c_e`,
/// `dL/dV_i = c_v (V_i - R_i) / B`. Returns the policy loss.
///
/// # Shapes
/// `mean, actions, d_mean: (B, d)`, `log_std, d_log_std: (d,)`, `old_logp, adv, values,
/// returns, d_values: (B,)`
#[allow(clippy::too_many_arguments)]
pub fn ppo_output_grads(
    mean: &[f32],
    log_std: &[f32],
    actions: &[f32],
    old_logp: &[f32],
    adv: &[f32],
    values: &[f32],
    returns: &[f32],
    clip: f32,
    vf_coef: f32,
    ent_coef: f32,
    d_mean: &mut [f32],
    d_log_std: &mut [f32],
    d_values: &mut [f32],
) -> f32 {
    let d = log_std.len();
    let bsz = old_logp.len();
    let inv_b = 1.0 / bsz as f32;
    let inv_sigma: Vec<f32> = log_std.iter().map(|l| (-l).exp()).collect();
    let ls_sum: f32 = log_std.iter().sum();
    d_log_std.iter_mut().for_each(|g| *g = -ent_coef);
    let mut loss = 0.0f64;
    for i in 0..bsz {
        let mut q = 0.0f32;
        for j in 0..d {
            let z = (actions[i * d + j] - mean[i * d + j]) * inv_sigma[j];
            d_mean[i * d + j] = z; // temporarily z
            q += z * z;
        }
        let logp = -0.5 * q - ls_sum - d as f32 * crate::loss::HALF_LN_2PI as f32;
        let r = (logp - old_logp[i]).exp();
        let a = adv[i];
        let unclipped_is_min = if a >= 0.0 {
            r <= 1.0 + clip
        } else {
            r >= 1.0 - clip
        };
        let rc = r.clamp(1.0 - clip, 1.0 + clip);
        loss -= (r * a).min(rc * a) as f64;
        let g = if unclipped_is_min {
            -a * r * inv_b
        } else {
            0.0
        };
        for j in 0..d {
            let z = d_mean[i * d + j];
            d_mean[i * d + j] = g * z * inv_sigma[j];
            d_log_std[j] += g * (z * z - 1.0);
        }
        d_values[i] = vf_coef * (values[i] - returns[i]) * inv_b;
    }
    (loss / bsz as f64) as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use candle_core::{Device, Tensor, Var};
    use rand::{Rng, SeedableRng};

    fn rand_vec(rng: &mut rand_chacha::ChaCha8Rng, n: usize, s: f32) -> Vec<f32> {
        (0..n).map(|_| rng.gen_range(-s..s)).collect()
    }

    /// The closed-form output gradients equal candle's autograd through
    /// [`crate::loss::clipped_surrogate`], [`crate::loss::value_loss`] and the entropy.
    #[test]
    fn output_grads_match_candle() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let (bsz, d) = (16, 3);
        let mean = rand_vec(&mut rng, bsz * d, 1.0);
        let ls = rand_vec(&mut rng, d, 0.5);
        let act = rand_vec(&mut rng, bsz * d, 1.5);
        let old = rand_vec(&mut rng, bsz, 1.0)
            .iter()
            .map(|v| v - 3.0)
            .collect::<Vec<_>>();
        let adv = rand_vec(&mut rng, bsz, 2.0);
        let val = rand_vec(&mut rng, bsz, 1.0);
        let ret = rand_vec(&mut rng, bsz, 1.0);
        let (clip, cv, ce) = (0.2, 0.5, 0.01);
        let (mut dm, mut dls, mut dv) = (vec![0.0; bsz * d], vec![0.0; d], vec![0.0; bsz]);
        let l = ppo_output_grads(
            &mean, &ls, &act, &old, &adv, &val, &ret, clip, cv, ce, &mut dm, &mut dls, &mut dv,
        );

        let dev = Device::Cpu;
        let mv = Var::from_slice(&mean, (bsz, d), &dev).unwrap();
        let lv = Var::from_slice(&ls, d, &dev).unwrap();
        let vv = Var::from_slice(&val, bsz, &dev).unwrap();
        let t = |x: &[f32]| Tensor::from_slice(x, x.len(), &dev).unwrap();
        let at = Tensor::from_slice(&act, (bsz, d), &dev).unwrap();
        let lp = crate::loss::gaussian_log_prob(&at, mv.as_tensor(), lv.as_tensor()).unwrap();
        let (pg, _) = crate::loss::clipped_surrogate(&lp, &t(&old), &t(&adv), clip as f64).unwrap();
        let vl = crate::loss::value_loss(vv.as_tensor(), &t(&val), &t(&ret), None).unwrap();
        let ent = crate::loss::gaussian_entropy(lv.as_tensor()).unwrap();
        let loss =
            ((&pg + (vl * cv as f64).unwrap()).unwrap() - (ent * ce as f64).unwrap()).unwrap();
        assert_relative_eq!(pg.to_scalar::<f32>().unwrap(), l, epsilon = 1e-5);
        let g = loss.backward().unwrap();
        let gm = g
            .get(mv.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let gl = g.get(lv.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        let gv = g.get(vv.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        for (p, q) in gm.iter().zip(&dm) {
            assert_relative_eq!(p, q, epsilon = 1e-5);
        }
        for (p, q) in gl.iter().zip(&dls) {
            assert_relative_eq!(p, q, epsilon = 1e-4);
        }
        for (p, q) in gv.iter().zip(&dv) {
            assert_relative_eq!(p, q, epsilon = 1e-6);
        }
    }
}

/// A state-value function `V = MLP(concat((obs - mean) / std, enc(cond)))` on the fused
/// two-hidden-layer kernels, LeakyReLU(`slope`) hidden activations, implementing
/// [`policies::ValueFunction`] (a drop-in for `policies::ValueNet` in the trainer: with a
/// candle policy the trainer's update is 1.4-1.6x faster at width 512, `BENCHMARKS.md`).
///
/// `enc(cond)_j = 2 (cond_j - lo_j) / (hi_j - lo_j) - 1` (the continuous encoding of
/// `policies`). All weights live in one variable `packed` (`[W1, b1, W2, b2, W3, b3]`, `W`
/// row-major `(in, out)`), initialized uniform `+-sqrt(1 / fan_in)`, biases 0, from ChaCha8(seed).
/// The input gradient is not computed (inputs are data).
pub struct FusedValueNet {
    params: candle_core::Var,
    sizes: [usize; 4],
    slope: f32,
    obs_dim: usize,
    cond_lo: Tensor,
    cond_scale: Tensor,
    cond_dim: usize,
    obs_mean: Tensor,
    obs_std: Tensor,
}

impl FusedValueNet {
    /// A value net over `obs_dim` observations and conditioning with ranges `cond_ranges`
    /// (`(lo, hi)`, `hi > lo`), hidden width `hidden`.
    pub fn new(
        obs_dim: usize,
        cond_ranges: &[(f32, f32)],
        hidden: usize,
        slope: f32,
        seed: u64,
    ) -> candle_core::Result<Self> {
        use rand::{Rng, SeedableRng};
        if cond_ranges
            .iter()
            .any(|&(lo, hi)| hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater))
        {
            candle_core::bail!("FusedValueNet: every conditioning range needs hi > lo");
        }
        let cond_dim = cond_ranges.len();
        let sizes = [obs_dim + cond_dim, hidden, hidden, 1];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut p = Vec::with_capacity(packed_len(sizes));
        for k in 0..3 {
            let bound = (1.0 / sizes[k] as f32).sqrt();
            p.extend((0..sizes[k] * sizes[k + 1]).map(|_| rng.gen_range(-1.0f32..1.0) * bound));
            p.extend(std::iter::repeat_n(0.0f32, sizes[k + 1]));
        }
        let dev = candle_core::Device::Cpu;
        let lo: Vec<f32> = cond_ranges.iter().map(|r| r.0).collect();
        let sc: Vec<f32> = cond_ranges.iter().map(|r| 2.0 / (r.1 - r.0)).collect();
        Ok(Self {
            params: candle_core::Var::from_vec(p, packed_len(sizes), &dev)?,
            sizes,
            slope,
            obs_dim,
            cond_lo: Tensor::from_vec(lo, cond_dim, &dev)?,
            cond_scale: Tensor::from_vec(sc, cond_dim, &dev)?,
            cond_dim,
            obs_mean: Tensor::zeros(obs_dim, candle_core::DType::F32, &dev)?,
            obs_std: Tensor::ones(obs_dim, candle_core::DType::F32, &dev)?,
        })
    }

    /// The network input `concat((obs - mean) / std, enc(cond))`.
    ///
    /// # Shapes
    /// `obs: (b, obs_dim)`, `cond: (b, cond_dim)` -> `(b, obs_dim + cond_dim)`
    pub fn input(&self, obs: &Tensor, cond: &Tensor) -> candle_core::Result<Tensor> {
        let x = obs
            .broadcast_sub(&self.obs_mean)?
            .broadcast_div(&self.obs_std)?;
        if self.cond_dim == 0 {
            return x.contiguous();
        }
        let c = (cond
            .broadcast_sub(&self.cond_lo)?
            .broadcast_mul(&self.cond_scale)?
            - 1.0)?;
        Tensor::cat(&[&x, &c], 1)?.contiguous()
    }

    /// The packed parameters, `[W1, b1, W2, b2, W3, b3]`.
    pub fn params(&self) -> &candle_core::Var {
        &self.params
    }

    /// `[in, hidden, hidden, 1]`.
    pub fn sizes(&self) -> [usize; 4] {
        self.sizes
    }
}

impl policies::ValueFunction for FusedValueNet {
    fn value(&self, obs: &Tensor, cond: &Tensor) -> candle_core::Result<Tensor> {
        let x = self.input(obs, cond)?;
        fused_mlp(&x, self.params.as_tensor(), None, self.sizes, self.slope)?.squeeze(1)
    }
    fn named_vars(&self) -> Vec<(String, candle_core::Var)> {
        vec![("packed".to_string(), self.params.clone())]
    }
    fn set_obs_normalizer(&mut self, mean: &[f32], std: &[f32]) -> candle_core::Result<()> {
        if mean.len() != self.obs_dim || std.len() != self.obs_dim {
            candle_core::bail!("normalizer length does not match obs_dim {}", self.obs_dim);
        }
        self.obs_mean = Tensor::from_slice(mean, self.obs_dim, &candle_core::Device::Cpu)?;
        self.obs_std = Tensor::from_slice(std, self.obs_dim, &candle_core::Device::Cpu)?;
        Ok(())
    }
}

#[cfg(test)]
mod value_tests {
    use super::*;
    use approx::assert_relative_eq;
    use candle_core::Device;
    use policies::ValueFunction;

    /// Value and the gradient of `sum(V * r)` w.r.t. the packed parameters equal the same
    /// network written with candle ops and differentiated by candle's autograd.
    #[test]
    fn fused_value_net_matches_candle() {
        let dev = Device::Cpu;
        let mut net = FusedValueNet::new(3, &[(1.0, 3.0)], 6, 0.2, 5).unwrap();
        net.set_obs_normalizer(&[0.5, -1.0, 0.0], &[2.0, 1.0, 0.5])
            .unwrap();
        let obs = Tensor::new(
            &[
                [1.0f32, 2.0, -1.0],
                [0.0, -3.0, 0.5],
                [2.0, 0.1, 0.2],
                [-1.0, 1.0, 1.0],
            ],
            &dev,
        )
        .unwrap();
        let cond = Tensor::new(&[[1.5f32], [2.0], [3.0], [1.0]], &dev).unwrap();
        let r = Tensor::new(&[1.0f32, -2.0, 0.5, 3.0], &dev).unwrap();
        let v = net.value(&obs, &cond).unwrap();
        let g = (&v * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let gp = g
            .get(net.params().as_tensor())
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();

        // Reference with candle ops on a copy of the parameters.
        let p = net.params().as_tensor().to_vec1::<f32>().unwrap();
        let pv = candle_core::Var::from_vec(p, packed_len(net.sizes()), &dev).unwrap();
        let x = net.input(&obs, &cond).unwrap();
        let s = net.sizes();
        let mut off = 0;
        let mut h = x;
        for k in 0..3 {
            let w = pv
                .as_tensor()
                .narrow(0, off, s[k] * s[k + 1])
                .unwrap()
                .reshape((s[k], s[k + 1]))
                .unwrap();
            off += s[k] * s[k + 1];
            let b = pv.as_tensor().narrow(0, off, s[k + 1]).unwrap();
            off += s[k + 1];
            h = h.matmul(&w).unwrap().broadcast_add(&b).unwrap();
            if k < 2 {
                h = h.maximum(&(&h * 0.2).unwrap()).unwrap();
            }
        }
        let v_ref = h.squeeze(1).unwrap();
        for (a, b) in v
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .zip(v_ref.to_vec1::<f32>().unwrap())
        {
            assert_relative_eq!(*a, b, epsilon = 1e-5);
        }
        let g_ref = (&v_ref * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let gp_ref = g_ref.get(pv.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(gp.len(), gp_ref.len());
        for (a, b) in gp.iter().zip(&gp_ref) {
            assert_relative_eq!(*a, *b, epsilon = 1e-4);
        }
    }
}
