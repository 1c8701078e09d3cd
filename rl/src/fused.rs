//! A fused, allocation-free forward / backward for two-hidden-layer MLPs on raw `f32` buffers,
//! and the closed-form PPO loss gradients at the network outputs.
//!
//! candle's autograd spends most of a 512-wide backward pass in elementwise passes and fresh
//! allocations (see `rl/BENCHMARKS.md`). This path works on row blocks of [`CHUNK_ROWS`] rows:
//! each block runs on one rayon worker, calls the single-threaded `gemm` kernels directly, and
//! applies bias and activation while the block is still in that core's cache; each block writes
//! its own partial weight gradient, and the partials are summed in block order. The blocking
//! does not depend on the number of threads, so results are bit-identical for any
//! `RAYON_NUM_THREADS`. Narrow output layers (`out <= 16`, the policy mean and the value) use
//! plain loops instead of `gemm`, which is slow for a matrix-vector product. After the first
//! call at a given batch size no memory is allocated. It is checked against candle's autograd
//! in the tests below.

use candle_core::Tensor;
use gemm::Parallelism;
use rayon::prelude::*;

/// Rows per block of [`FusedMlp::forward`] / [`FusedMlp::backward`] (a 512-row block of a
/// 512-wide layer is 1 MiB, within one core's L2 cache).
pub const CHUNK_ROWS: usize = 512;

/// Widest output layer computed with plain loops rather than `gemm`.
const NARROW_OUT: usize = 16;

/// `y = x W + b` layers with `LeakyReLU(slope)` between them (`slope = 0`: ReLU):
/// `h1 = f(x W1 + b1)`, `h2 = f(h1 W2 + b2)`, `y = h2 W3 + b3`. Weights are row-major `(in, out)`.
///
/// The backward uses `f'(h) = 1` for `h > 0`, else `slope`, read off the stored activation
/// (the sign of `f(u)` is the sign of `u` for `slope > 0`; for ReLU `h = 0` iff `u <= 0`).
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

impl MlpGrads {
    fn resize_like(&mut self, net: &FusedMlp) {
        for k in 0..3 {
            self.w[k].resize(net.w[k].len(), 0.0);
            self.b[k].resize(net.b[k].len(), 0.0);
        }
    }
}

/// Activations kept between forward and backward, and the backward's scratch (reused across
/// calls).
#[derive(Clone, Debug, Default)]
pub struct Workspace {
    h1: Vec<f32>,
    h2: Vec<f32>,
    /// Network output of the last forward, `(batch, out)`.
    pub y: Vec<f32>,
    d2: Vec<f32>,
    d1: Vec<f32>,
    /// One partial gradient per row block (for a narrow output layer its `w[2]` is held
    /// transposed, `(out, h2)`).
    partial: Vec<MlpGrads>,
    /// `W3^T`, `(out, h2)`, for a narrow output layer.
    w3t: Vec<f32>,
    /// The summed `dW3^T` of a narrow output layer.
    g3t: Vec<f32>,
}

/// `dst (m, n) = [dst +] lhs (m, k) @ rhs (k, n)` with explicit row / column strides, on the
/// calling thread.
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
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].iter_mut().for_each(|v| *v = 0.0);
        }
        return;
    }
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
            Parallelism::None,
        );
    }
}

/// `h = f(x W + b)` for the `rows` rows of `x` (`(rows, k)`), `W: (k, n)`.
fn dense_act(x: &[f32], rows: usize, k: usize, w: &[f32], b: &[f32], slope: f32, h: &mut [f32]) {
    let n = b.len();
    for row in h.chunks_exact_mut(n) {
        row.copy_from_slice(b);
    }
    mm(rows, n, k, h, true, x, k, 1, w, n, 1);
    for v in h.iter_mut() {
        // Branch-free so that it vectorizes.
        *v = if *v < 0.0 { *v * slope } else { *v };
    }
}

/// `out[j] = sum_r d[r, j]` over the rows of `d` (`(rows, out.len())`).
fn colsum(d: &[f32], out: &mut [f32]) {
    out.iter_mut().for_each(|v| *v = 0.0);
    for row in d.chunks_exact(out.len()) {
        for (s, &v) in out.iter_mut().zip(row) {
            *s += v;
        }
    }
}

/// `sum_j a[j] b[j]` with 16 independent partial sums (so that it vectorizes).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..16 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// `y += alpha x`.
fn axpy(y: &mut [f32], alpha: f32, x: &[f32]) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y += alpha * x;
    }
}

/// `dst (cols, rows) = src (rows, cols)^T`, both row-major.
fn transpose(src: &[f32], rows: usize, cols: usize, dst: &mut Vec<f32>) {
    dst.resize(rows * cols, 0.0);
    for r in 0..rows {
        for c in 0..cols {
            dst[c * rows + r] = src[r * cols + c];
        }
    }
}

/// `d *= f'(h)` elementwise: `1` where `h > 0`, else `slope`.
fn times_act_grad(d: &mut [f32], h: &[f32], slope: f32) {
    for (d, &h) in d.iter_mut().zip(h) {
        *d *= if h > 0.0 { 1.0 } else { slope };
    }
}

impl FusedMlp {
    /// Forward pass for `batch` rows of `x` (row-major `(batch, sizes[0])`); the output is left
    /// in `ws.y` (`(batch, sizes[3])`). Row blocks run in parallel on rayon's pool.
    ///
    /// # Shapes
    /// `x: (batch, in)` -> `ws.y: (batch, out)`
    pub fn forward(&self, x: &[f32], batch: usize, ws: &mut Workspace) {
        let [i, a, b, o] = self.sizes;
        assert!(
            x.len() >= batch * i,
            "fused mlp: x holds fewer than batch rows"
        );
        ws.h1.resize(batch * a, 0.0);
        ws.h2.resize(batch * b, 0.0);
        ws.y.resize(batch * o, 0.0);
        let slope = self.slope;
        let (w, bias) = (&self.w, &self.b);
        if o <= NARROW_OUT {
            transpose(&w[2], b, o, &mut ws.w3t);
        }
        let w3t = &ws.w3t;
        ws.h1
            .par_chunks_mut(CHUNK_ROWS * a)
            .zip(ws.h2.par_chunks_mut(CHUNK_ROWS * b))
            .zip(ws.y.par_chunks_mut(CHUNK_ROWS * o))
            .zip(x[..batch * i].par_chunks(CHUNK_ROWS * i))
            .for_each(|(((h1, h2), y), x)| {
                let rows = x.len() / i;
                dense_act(x, rows, i, &w[0], &bias[0], slope, h1);
                dense_act(h1, rows, a, &w[1], &bias[1], slope, h2);
                if o <= NARROW_OUT {
                    // y[r, k] = b3[k] + h2[r, :] . W3[:, k]
                    for (yr, hr) in y.chunks_exact_mut(o).zip(h2.chunks_exact(b)) {
                        for ((yk, &bk), wk) in yr.iter_mut().zip(&bias[2]).zip(w3t.chunks_exact(b))
                        {
                            *yk = bk + dot(hr, wk);
                        }
                    }
                } else {
                    for yr in y.chunks_exact_mut(o) {
                        yr.copy_from_slice(&bias[2]);
                    }
                    mm(rows, o, b, y, true, h2, b, 1, &w[2], o, 1);
                }
            });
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
        assert!(
            x.len() >= batch * i,
            "fused mlp: x holds fewer than batch rows"
        );
        assert!(
            dy.len() >= batch * o,
            "fused mlp: dy holds fewer than batch rows"
        );
        assert!(
            ws.h1.len() == batch * a && ws.y.len() == batch * o,
            "fused mlp: backward needs the forward of the same batch"
        );
        grads.resize_like(self);
        let blocks = batch.div_ceil(CHUNK_ROWS);
        if ws.partial.len() < blocks {
            ws.partial.resize_with(blocks, MlpGrads::default);
        }
        for p in &mut ws.partial[..blocks] {
            p.resize_like(self);
        }
        ws.d2.resize(batch * b, 0.0);
        ws.d1.resize(batch * a, 0.0);
        let slope = self.slope;
        let w = &self.w;
        let narrow = o <= NARROW_OUT;
        if narrow {
            transpose(&w[2], b, o, &mut ws.w3t);
        }
        let w3t = &ws.w3t;
        ws.partial[..blocks]
            .par_iter_mut()
            .zip(ws.d2.par_chunks_mut(CHUNK_ROWS * b))
            .zip(ws.d1.par_chunks_mut(CHUNK_ROWS * a))
            .zip(ws.h1.par_chunks(CHUNK_ROWS * a))
            .zip(ws.h2.par_chunks(CHUNK_ROWS * b))
            .zip(x[..batch * i].par_chunks(CHUNK_ROWS * i))
            .zip(dy[..batch * o].par_chunks(CHUNK_ROWS * o))
            .for_each(|((((((p, d2), d1), h1), h2), x), dy)| {
                let rows = x.len() / i;
                // Layer 3: dW3 = h2^T dy, db3 = colsum dy, d2 = (dy W3^T) * f'(h2).
                if narrow {
                    // dW3^T[k, :] += dy[r, k] h2[r, :], d2[r, :] = sum_k dy[r, k] W3^T[k, :].
                    p.w[2].iter_mut().for_each(|v| *v = 0.0);
                    for ((hr, dyr), d2r) in h2
                        .chunks_exact(b)
                        .zip(dy.chunks_exact(o))
                        .zip(d2.chunks_exact_mut(b))
                    {
                        d2r.iter_mut().for_each(|v| *v = 0.0);
                        for ((&g, gk), wk) in dyr
                            .iter()
                            .zip(p.w[2].chunks_exact_mut(b))
                            .zip(w3t.chunks_exact(b))
                        {
                            axpy(gk, g, hr);
                            axpy(d2r, g, wk);
                        }
                    }
                    times_act_grad(d2, h2, slope);
                } else {
                    mm(b, o, rows, &mut p.w[2], false, h2, 1, b, dy, o, 1);
                    mm(rows, b, o, d2, false, dy, o, 1, &w[2], 1, o);
                    times_act_grad(d2, h2, slope);
                }
                colsum(dy, &mut p.b[2]);
                // Layer 2.
                mm(a, b, rows, &mut p.w[1], false, h1, 1, a, d2, b, 1);
                colsum(d2, &mut p.b[1]);
                mm(rows, a, b, d1, false, d2, b, 1, &w[1], 1, b);
                times_act_grad(d1, h1, slope);
                // Layer 1 (no input gradient needed).
                mm(i, a, rows, &mut p.w[0], false, x, 1, i, d1, a, 1);
                colsum(d1, &mut p.b[0]);
            });
        // Sum the partials in block order (each element independently: deterministic).
        let partial = &ws.partial[..blocks];
        for k in 0..3 {
            let sum_into = |dst: &mut [f32], pick: &dyn Fn(&MlpGrads) -> &[f32], off: usize| {
                let n = dst.len();
                dst.copy_from_slice(&pick(&partial[0])[off..off + n]);
                for p in &partial[1..] {
                    for (d, &s) in dst.iter_mut().zip(&pick(p)[off..off + n]) {
                        *d += s;
                    }
                }
            };
            let dst = if k == 2 && narrow {
                ws.g3t.resize(grads.w[2].len(), 0.0);
                &mut ws.g3t
            } else {
                &mut grads.w[k]
            };
            dst.par_chunks_mut(4096)
                .enumerate()
                .for_each(|(c, dst)| sum_into(dst, &|g| &g.w[k], c * 4096));
            sum_into(&mut grads.b[k], &|g| &g.b[k], 0);
        }
        if narrow {
            transpose(&ws.g3t, o, b, &mut grads.w[2]);
        }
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
    fn check_against_candle(sizes: [usize; 4], batch: usize, slope: f32) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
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

    #[test]
    fn matches_candle_autograd() {
        check_against_candle([5, 7, 6, 3], 9, 0.2);
        check_against_candle([5, 7, 6, 3], 9, 0.0);
    }

    /// Several row blocks, the last one partial, and the `gemm` output-layer path (out > 16).
    #[test]
    fn matches_candle_autograd_across_blocks() {
        check_against_candle([5, 7, 6, 1], 2 * CHUNK_ROWS + 77, 0.2);
        check_against_candle([4, 9, 8, 20], CHUNK_ROWS + 3, 0.1);
    }

    /// The row blocking does not depend on the thread count: bit-identical results.
    #[test]
    fn bit_identical_for_any_thread_count() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let sizes = [6, 32, 24, 2];
        let batch = 3 * CHUNK_ROWS + 5;
        let net = FusedMlp {
            sizes,
            w: std::array::from_fn(|k| rand_vec(&mut rng, sizes[k] * sizes[k + 1], 0.5)),
            b: std::array::from_fn(|k| rand_vec(&mut rng, sizes[k + 1], 0.2)),
            slope: 0.2,
        };
        let x = rand_vec(&mut rng, batch * sizes[0], 1.0);
        let dy = rand_vec(&mut rng, batch * sizes[3], 1.0);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut ws = Workspace::default();
                let mut g = MlpGrads::default();
                net.forward(&x, batch, &mut ws);
                net.backward(&x, batch, &dy, &mut ws, &mut g);
                (ws.y.clone(), g.packed())
            })
        };
        let one = run(1);
        assert_eq!(one, run(3));
        assert_eq!(one, run(2));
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

/// The fused MLP as a candle custom op: `x.apply_op2(params, op)` with all weights packed in
/// one flat `params` tensor `[W1, b1, W2, b2, W3, b3]`; differentiable w.r.t. `params` (the
/// forward's activations are kept in the op for its backward).
struct FusedMlpOp {
    sizes: [usize; 4],
    slope: f32,
    cache: std::sync::Mutex<Option<(FusedMlp, Workspace)>>,
}

/// Number of parameters of a packed two-hidden-layer MLP with `sizes = [in, h1, h2, out]`.
pub fn packed_len(sizes: [usize; 4]) -> usize {
    (0..3).map(|k| sizes[k] * sizes[k + 1] + sizes[k + 1]).sum()
}

impl FusedMlp {
    /// Unpack from the flat layout `[W1, b1, W2, b2, W3, b3]`.
    pub fn from_packed(sizes: [usize; 4], slope: f32, p: &[f32]) -> Self {
        let mut off = 0;
        let mut take = |n: usize| {
            let v = p[off..off + n].to_vec();
            off += n;
            v
        };
        let mut w: [Vec<f32>; 3] = Default::default();
        let mut b: [Vec<f32>; 3] = Default::default();
        for k in 0..3 {
            w[k] = take(sizes[k] * sizes[k + 1]);
            b[k] = take(sizes[k + 1]);
        }
        Self { sizes, w, b, slope }
    }
}

impl MlpGrads {
    /// Pack into the flat layout `[W1, b1, W2, b2, W3, b3]`.
    pub fn packed(&self) -> Vec<f32> {
        let mut out = Vec::new();
        for k in 0..3 {
            out.extend_from_slice(&self.w[k]);
            out.extend_from_slice(&self.b[k]);
        }
        out
    }
}

fn contiguous_f32<'a>(
    s: &'a candle_core::CpuStorage,
    l: &candle_core::Layout,
) -> candle_core::Result<&'a [f32]> {
    let data = match s {
        candle_core::CpuStorage::F32(v) => v.as_slice(),
        _ => candle_core::bail!("fused mlp: f32 only"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("fused mlp: input must be contiguous"),
    }
}

impl candle_core::CustomOp2 for FusedMlpOp {
    fn name(&self) -> &'static str {
        "fused-mlp2"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let x = contiguous_f32(s1, l1)?;
        let p = contiguous_f32(s2, l2)?;
        let (batch, inp) = l1.shape().dims2()?;
        if inp != self.sizes[0] || p.len() != packed_len(self.sizes) {
            candle_core::bail!(
                "fused mlp: input {inp} / params {} do not match {:?}",
                p.len(),
                self.sizes
            );
        }
        let net = FusedMlp::from_packed(self.sizes, self.slope, p);
        let mut ws = Workspace::default();
        net.forward(x, batch, &mut ws);
        let y = ws.y.clone();
        if let Ok(mut c) = self.cache.lock() {
            *c = Some((net, ws));
        }
        Ok((
            candle_core::CpuStorage::F32(y),
            (batch, self.sizes[3]).into(),
        ))
    }

    fn bwd(
        &self,
        arg1: &Tensor,
        _arg2: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let x = arg1.flatten_all()?.to_vec1::<f32>()?;
        let dy = grad_res.flatten_all()?.to_vec1::<f32>()?;
        let batch = arg1.dim(0)?;
        let mut guard = self
            .cache
            .lock()
            .map_err(|_| candle_core::Error::Msg("fused mlp: poisoned cache".into()))?;
        let Some((net, ws)) = guard.as_mut() else {
            candle_core::bail!("fused mlp: backward without forward")
        };
        let mut g = MlpGrads::default();
        net.backward(&x, batch, &dy, ws, &mut g);
        let gp = Tensor::from_vec(g.packed(), packed_len(self.sizes), arg1.device())?;
        Ok((None, Some(gp)))
    }
}

/// A state-value function `V = MLP(concat((obs - mean) / std, enc(cond)))` on the fused
/// two-hidden-layer kernels, LeakyReLU(`slope`) hidden activations, implementing
/// [`policies::ValueFunction`] (a drop-in for `policies::ValueNet` in the trainer, about 2x
/// faster at width 512; see `rl/BENCHMARKS.md`).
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
        let op = FusedMlpOp {
            sizes: self.sizes,
            slope: self.slope,
            cache: std::sync::Mutex::new(None),
        };
        x.apply_op2(self.params.as_tensor(), op)?.squeeze(1)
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
