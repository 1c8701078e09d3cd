//! A fused, allocation-free forward / backward for two-hidden-layer MLPs on raw `f32` buffers,
//! and the closed-form PPO loss gradients at the network outputs.
//!
//! candle's autograd spends most of a 512-wide backward pass in elementwise passes and fresh
//! allocations (see `rl/BENCHMARKS.md`); this path calls the `gemm` kernels directly, fuses bias
//! and activation into one pass, and reuses its workspace. It is checked against candle's
//! autograd in the tests below. It is a building block measured by `benches/learner.rs`; the
//! [`crate::Trainer`] itself goes through the `policies` traits (candle autograd).

use gemm::Parallelism;

/// `y = x W + b` layers with `LeakyReLU(slope)` between them (`slope = 0`: ReLU):
/// `h1 = f(x W1 + b1)`, `h2 = f(h1 W2 + b2)`, `y = h2 W3 + b3`. Weights are row-major `(in, out)`.
#[derive(Clone, Debug)]
pub struct FusedMlp {
    /// `[in, h1, h2, out]`.
    pub sizes: [usize; 4],
    /// Weights `W_k`, row-major `(sizes[k], sizes[k+1])`.
    pub w: [Vec<f32>; 3],
    /// Biases `b_k`, `(sizes[k+1],)`.
    pub b: [Vec<f32>; 3],
    /// Negative slope of the leaky ReLU (0 = ReLU).
    pub slope: f32,
}

/// Gradients of a [`FusedMlp`], same layout as its weights.
#[derive(Clone, Debug, Default)]
pub struct MlpGrads {
    /// `dL/dW_k`.
    pub w: [Vec<f32>; 3],
    /// `dL/db_k`.
    pub b: [Vec<f32>; 3],
}

/// Activations kept between forward and backward (reused across calls).
#[derive(Clone, Debug, Default)]
pub struct Workspace {
    h1: Vec<f32>,
    h2: Vec<f32>,
    /// Network output of the last forward, `(batch, out)`.
    pub y: Vec<f32>,
    d2: Vec<f32>,
    d1: Vec<f32>,
}

fn par() -> Parallelism {
    Parallelism::Rayon(0)
}

/// `dst (m, n) = [dst +] lhs (m, k) @ rhs (k, n)` with explicit row / column strides.
#[allow(clippy::too_many_arguments)]
fn mm(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    lhs: &[f32],
    lhs_rs: usize,
    lhs_cs: usize,
    rhs: &[f32],
    rhs_rs: usize,
    rhs_cs: usize,
) {
    assert!(dst.len() >= m * n, "mm dst too small");
    assert!(m == 0 || k == 0 || lhs.len() > (m - 1) * lhs_rs + (k - 1) * lhs_cs);
    assert!(n == 0 || k == 0 || rhs.len() > (k - 1) * rhs_rs + (n - 1) * rhs_cs);
    // SAFETY: the asserts above keep every accessed element in bounds; dst does not alias
    // lhs / rhs (distinct borrows).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par(),
        );
    }
}

impl FusedMlp {
    /// Forward pass for `batch` rows of `x` (row-major `(batch, sizes[0])`); the output is left
    /// in `ws.y` (`(batch, sizes[3])`).
    ///
    /// # Shapes
    /// `x: (batch, in)` -> `ws.y: (batch, out)`
    pub fn forward(&self, x: &[f32], batch: usize, ws: &mut Workspace) {
        let [i, a, b, o] = self.sizes;
        ws.h1.resize(batch * a, 0.0);
        ws.h2.resize(batch * b, 0.0);
        ws.y.resize(batch * o, 0.0);
        let slope = self.slope;
        let layer = |dst: &mut Vec<f32>, inp: &[f32], k: usize, n: usize, l: usize, act: bool| {
            for row in dst.chunks_exact_mut(n) {
                row.copy_from_slice(&self.b[l]);
            }
            mm(batch, n, k, dst, true, inp, k, 1, &self.w[l], n, 1);
            if act {
                for v in dst.iter_mut() {
                    if *v < 0.0 {
                        *v *= slope;
                    }
                }
            }
        };
        let mut h1 = std::mem::take(&mut ws.h1);
        let mut h2 = std::mem::take(&mut ws.h2);
        let mut y = std::mem::take(&mut ws.y);
        layer(&mut h1, x, i, a, 0, true);
        layer(&mut h2, &h1, a, b, 1, true);
        layer(&mut y, &h2, b, o, 2, false);
        ws.h1 = h1;
        ws.h2 = h2;
        ws.y = y;
    }

    /// Backward pass of the last [`FusedMlp::forward`] on the same `x`, given `dy = dL/dy`;
    /// writes (overwrites) `grads`.
    ///
    /// # Shapes
    /// `x: (batch, in)`, `dy: (batch, out)`
    pub fn backward(
        &self,
        x: &[f32],
        batch: usize,
        dy: &[f32],
        ws: &mut Workspace,
        grads: &mut MlpGrads,
    ) {
        let [i, a, b, o] = self.sizes;
        for k in 0..3 {
            grads.w[k].resize(self.w[k].len(), 0.0);
            grads.b[k].resize(self.b[k].len(), 0.0);
        }
        let slope = self.slope;
        let colsum = |d: &[f32], n: usize, out: &mut [f32]| {
            out.iter_mut().for_each(|v| *v = 0.0);
            for row in d.chunks_exact(n) {
                for (s, &v) in out.iter_mut().zip(row) {
                    *s += v;
                }
            }
        };
        // Layer 3: dW3 = h2^T dy, db3 = colsum dy, d2 = (dy W3^T) * f'(h2).
        mm(b, o, batch, &mut grads.w[2], false, &ws.h2, 1, b, dy, o, 1);
        colsum(dy, o, &mut grads.b[2]);
        ws.d2.resize(batch * b, 0.0);
        mm(batch, b, o, &mut ws.d2, false, dy, o, 1, &self.w[2], 1, o);
        for (d, &h) in ws.d2.iter_mut().zip(&ws.h2) {
            if h < 0.0 || (h == 0.0 && slope == 0.0) {
                *d *= slope;
            }
        }
        // Layer 2.
        mm(
            a,
            b,
            batch,
            &mut grads.w[1],
            false,
            &ws.h1,
            1,
            a,
            &ws.d2,
            b,
            1,
        );
        colsum(&ws.d2, b, &mut grads.b[1]);
        ws.d1.resize(batch * a, 0.0);
        mm(
            batch, a, b, &mut ws.d1, false, &ws.d2, b, 1, &self.w[1], 1, b,
        );
        for (d, &h) in ws.d1.iter_mut().zip(&ws.h1) {
            if h < 0.0 || (h == 0.0 && slope == 0.0) {
                *d *= slope;
            }
        }
        // Layer 1 (no input gradient needed).
        mm(i, a, batch, &mut grads.w[0], false, x, 1, i, &ws.d1, a, 1);
        colsum(&ws.d1, a, &mut grads.b[0]);
    }
}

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

    /// Forward and all weight gradients equal candle's autograd of `sum(y * r)`.
    #[test]
    fn matches_candle_autograd() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let sizes = [5, 7, 6, 3];
        let batch = 9;
        let slope = 0.2;
        let w: [Vec<f32>; 3] =
            std::array::from_fn(|k| rand_vec(&mut rng, sizes[k] * sizes[k + 1], 0.8));
        let b: [Vec<f32>; 3] = std::array::from_fn(|k| rand_vec(&mut rng, sizes[k + 1], 0.3));
        let x = rand_vec(&mut rng, batch * sizes[0], 1.0);
        let r = rand_vec(&mut rng, batch * sizes[3], 1.0);
        let net = FusedMlp {
            sizes,
            w: w.clone(),
            b: b.clone(),
            slope,
        };
        let mut ws = Workspace::default();
        net.forward(&x, batch, &mut ws);
        let mut g = MlpGrads::default();
        net.backward(&x, batch, &r, &mut ws, &mut g);

        let dev = Device::Cpu;
        let wv: Vec<Var> = (0..3)
            .map(|k| Var::from_slice(&w[k], (sizes[k], sizes[k + 1]), &dev).unwrap())
            .collect();
        let bv: Vec<Var> = (0..3)
            .map(|k| Var::from_slice(&b[k], sizes[k + 1], &dev).unwrap())
            .collect();
        let mut h = Tensor::from_slice(&x, (batch, sizes[0]), &dev).unwrap();
        for k in 0..3 {
            h = h
                .matmul(wv[k].as_tensor())
                .unwrap()
                .broadcast_add(bv[k].as_tensor())
                .unwrap();
            if k < 2 {
                // leaky relu = max(x, slope x)
                h = h.maximum(&(&h * slope as f64).unwrap()).unwrap();
            }
        }
        let y = h.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (p, q) in y.iter().zip(&ws.y) {
            assert_relative_eq!(p, q, epsilon = 1e-5);
        }
        let rt = Tensor::from_slice(&r, (batch, sizes[3]), &dev).unwrap();
        let loss = (h * rt).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        for k in 0..3 {
            let gw = grads
                .get(wv[k].as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let gb = grads
                .get(bv[k].as_tensor())
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            for (p, q) in gw.iter().zip(&g.w[k]) {
                assert_relative_eq!(p, q, epsilon = 1e-4);
            }
            for (p, q) in gb.iter().zip(&g.b[k]) {
                assert_relative_eq!(p, q, epsilon = 1e-4);
            }
        }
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
