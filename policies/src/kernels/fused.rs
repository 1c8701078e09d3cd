//! A fused forward / backward for the two-hidden-layer trunk every architecture but
//! `multihead-d` shares, optionally with a FiLM modulation between the hidden layers, on raw
//! `f32` buffers, and as a differentiable candle op.
//!
//! `h1 = f(x W1 + b1)`, `m = (1 + d) * h1 + beta` (or `m = h1` without modulation; `[d | beta]`
//! is the FiLM generator's output, `gamma = 1 + d`), `h2 = f(m W2 + b2)`, `y = h2 W3 + b3`,
//! with `f` a leaky ReLU (slope 0: ReLU).
//!
//! Why: candle's autograd spends most of a training step of these small networks in
//! elementwise passes and fresh allocations (`rl/BENCHMARKS.md`). This path works on row
//! blocks of [`CHUNK_ROWS`] rows: each block runs on one rayon worker, calls the
//! single-threaded `gemm` kernels directly and applies bias, activation and modulation while
//! the block is still in that core's cache; each block writes its own partial weight gradient,
//! and the partials are summed in block order. The blocking does not depend on the number of
//! threads, so results are bit-identical for any `RAYON_NUM_THREADS`. Narrow output layers
//! (`out <= 16`: a policy mean, a value) use plain loops instead of `gemm`, which is slow for a
//! matrix-vector product. Checked against candle's autograd in the tests below.
//!
//! In candle: [`fused_mlp`] (`x`, packed parameters, optional `[d | beta]`) -> `y`,
//! differentiable w.r.t. the parameters and the modulation (the input is treated as data).

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

use crate::kernels::amx;

/// Rows per block of [`FusedMlp::forward`] / [`FusedMlp::backward`] (a 512-row block of a
/// 512-wide layer is 1 MiB, within one core's L2 cache).
pub const CHUNK_ROWS: usize = 512;

/// Widest output layer computed with plain loops rather than `gemm`.
const NARROW_OUT: usize = 16;

/// The arithmetic of a [`FusedMlp`]'s matrix products.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Matmul {
    /// `f32` throughout (`gemm`): the reference.
    #[default]
    F32,
    /// The forward products and the backward's input gradients (`dy W^T`) with both operands
    /// rounded to `bf16` and `f32` accumulation on Intel AMX tiles ([`crate::amx`]: a relative
    /// error of about `2^-7` of `sum |a_i b_i|` per output); the weight gradients (`x^T dy`),
    /// biases, activations and everything else stay `f32`. Where AMX-BF16 is not available
    /// ([`amx::available`]) it computes as [`Matmul::F32`].
    Bf16,
}

/// The trunk's weights: `h1 = f(x W1 + b1)`, `m = (1 + d) * h1 + beta` (optional),
/// `h2 = f(m W2 + b2)`, `y = h2 W3 + b3`, `f(u) = u` for `u >= 0`, else `slope * u`. Weights are
/// row-major `(in, out)` (the transpose of a candle / PyTorch `Linear.weight`).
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
    /// The arithmetic of its matrix products.
    pub matmul: Matmul,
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

/// Activations kept between forward and backward, and the backward's scratch (reused across
/// calls: after the first call at a given batch size nothing is allocated).
#[derive(Clone, Debug, Default)]
pub struct Workspace {
    h1: Vec<f32>,
    /// `(1 + d) * h1 + beta` (empty without modulation).
    m: Vec<f32>,
    h2: Vec<f32>,
    /// Network output of the last forward, `(batch, out)`.
    pub y: Vec<f32>,
    d2: Vec<f32>,
    d1: Vec<f32>,
    /// `dL/d[d | beta]` of the last modulated backward, `(batch, 2 h1)`.
    pub d_modulation: Vec<f32>,
    /// Copies of the op's inputs kept for its backward (see [`fused_mlp`]).
    x: Vec<f32>,
    modulation: Vec<f32>,
    /// One partial gradient per row block (for a narrow output layer its `w[2]` is held
    /// transposed, `(out, h2)`).
    partial: Vec<MlpGrads>,
    /// [`Matmul::Bf16`]: `W1, W2, W3` rounded for the forward, `W2^T, W3^T` for the backward.
    packed: [amx::PackedRhs; 3],
    packed_t: [amx::PackedRhs; 2],
    /// `W3^T`, `(out, h2)`, for a narrow output layer.
    w3t: Vec<f32>,
    /// The summed `dW3^T` of a narrow output layer.
    g3t: Vec<f32>,
}

/// `dst (m, n) = [dst +] lhs (m, k) @ rhs (k, n)` in `f32` (`gemm`) with explicit row /
/// column strides, `lhs[i * lhs_rs + p * lhs_cs]`, `rhs[p * rhs_rs + j * rhs_cs]`, `dst`
/// row-major, on the calling thread: the products of [`Matmul::F32`] (the `f32` counterpart
/// of [`crate::kernels::amx::matmul_bf16`], same arguments).
///
/// # Panics
/// If an operand is too small for its shape and strides.
#[allow(clippy::too_many_arguments)]
pub fn matmul_f32(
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
    if !amx::begin_product(
        "matmul_f32",
        (m, n, k),
        dst,
        accumulate,
        lhs,
        (lhs_rs, lhs_cs),
    ) {
        return;
    }
    assert!(
        rhs.len() > (k - 1) * rhs_rs + (n - 1) * rhs_cs,
        "matmul_f32: rhs too small"
    );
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

/// `h = f(x W + b)` for the `rows` rows of `x` (`(rows, k)`), `W: (k, n)` (in `bf16` when
/// `packed` holds it rounded).
#[allow(clippy::too_many_arguments)]
fn dense_act(
    x: &[f32],
    rows: usize,
    k: usize,
    w: &[f32],
    b: &[f32],
    slope: f32,
    h: &mut [f32],
    packed: Option<&amx::PackedRhs>,
) {
    let n = b.len();
    match packed {
        Some(p) => amx::matmul_packed(rows, h, false, x, k, 1, p),
        None => matmul_f32(rows, n, k, h, false, x, k, 1, w, n, 1),
    }
    bias_act(h, b, slope);
}

crate::kernels::simd::wide_fn! {
    /// `h = f(h + b)` row by row, `f` leaky ReLU of `slope`: bias and activation in one pass
    /// (`x W + b`: one addition, the same as adding `x W` to a bias-initialized destination).
    /// Branch-free so that it vectorizes.
    fn bias_act(h: &mut [f32], b: &[f32], slope: f32) {
        for row in h.chunks_exact_mut(b.len()) {
            for (v, &bj) in row.iter_mut().zip(b) {
                let u = *v + bj;
                *v = if u < 0.0 { u * slope } else { u };
            }
        }
    }
}

crate::kernels::simd::wide_fn! {
    /// FiLM: `m = (1 + d) h + beta` row by row, `gb` one row `[d | beta]` (2 `a` wide) per row
    /// of `h` (`a` wide).
    fn film_modulate(m: &mut [f32], h: &[f32], gb: &[f32], a: usize) {
        for ((mr, hr), gbr) in m
            .chunks_exact_mut(a)
            .zip(h.chunks_exact(a))
            .zip(gb.chunks_exact(2 * a))
        {
            let (g, be) = gbr.split_at(a);
            for (((mv, &h), &g), &be) in mr.iter_mut().zip(hr).zip(g).zip(be) {
                *mv = (1.0 + g) * h + be;
            }
        }
    }
}

crate::kernels::simd::wide_fn! {
    /// The backward of [`film_modulate`] given `d = dL/dm` (overwritten with `dL/dh`):
    /// `dL/dd = d h`, `dL/dbeta = d`, `dL/dh = d (1 + d_gen)`, into `dgb` (`[dd | dbeta]` rows).
    fn film_backward(d: &mut [f32], h: &[f32], gb: &[f32], dgb: &mut [f32], a: usize) {
        for (((dr, hr), gbr), dgbr) in d
            .chunks_exact_mut(a)
            .zip(h.chunks_exact(a))
            .zip(gb.chunks_exact(2 * a))
            .zip(dgb.chunks_exact_mut(2 * a))
        {
            let (dg, dbe) = dgbr.split_at_mut(a);
            for ((((dv, &h), &g), dg), dbe) in dr
                .iter_mut()
                .zip(hr)
                .zip(&gbr[..a])
                .zip(dg.iter_mut())
                .zip(dbe.iter_mut())
            {
                *dg = *dv * h;
                *dbe = *dv;
                *dv *= 1.0 + g;
            }
        }
    }
}

crate::kernels::simd::wide_fn! {
    /// A narrow output layer: `y[r, k] = b3[k] + h[r, :] . W3[:, k]`, `w3t = W3^T` (`(o, b)`).
    fn narrow_forward(y: &mut [f32], h: &[f32], b3: &[f32], w3t: &[f32], b: usize) {
        let o = b3.len();
        for (yr, hr) in y.chunks_exact_mut(o).zip(h.chunks_exact(b)) {
            for ((yk, &bk), wk) in yr.iter_mut().zip(b3).zip(w3t.chunks_exact(b)) {
                *yk = bk + dot(hr, wk);
            }
        }
    }
}

crate::kernels::simd::wide_fn! {
    /// The backward of [`narrow_forward`] given `dy` (`(rows, o)`): `dW3^T[k, :] = sum_r
    /// dy[r, k] h[r, :]` into `gw3t` and `d[r, :] = sum_k dy[r, k] W3^T[k, :]`.
    fn narrow_backward(gw3t: &mut [f32], d: &mut [f32], h: &[f32], dy: &[f32], w3t: &[f32], b: usize) {
        let o = w3t.len() / b;
        gw3t.iter_mut().for_each(|v| *v = 0.0);
        for ((hr, dyr), dr) in h.chunks_exact(b).zip(dy.chunks_exact(o)).zip(d.chunks_exact_mut(b)) {
            dr.iter_mut().for_each(|v| *v = 0.0);
            for ((&g, gk), wk) in dyr.iter().zip(gw3t.chunks_exact_mut(b)).zip(w3t.chunks_exact(b)) {
                axpy(gk, g, hr);
                axpy(dr, g, wk);
            }
        }
    }
}

crate::kernels::simd::wide_fn! {
    /// `dst += src` elementwise.
    fn add_assign(dst: &mut [f32], src: &[f32]) {
        for (d, &s) in dst.iter_mut().zip(src) {
            *d += s;
        }
    }
}

crate::kernels::simd::wide_fn! {
    /// `out[j] = sum_r d[r, j]` over the rows of `d` (`(rows, out.len())`).
    fn colsum(d: &[f32], out: &mut [f32]) {
        out.iter_mut().for_each(|v| *v = 0.0);
        for row in d.chunks_exact(out.len()) {
            for (s, &v) in out.iter_mut().zip(row) {
                *s += v;
            }
        }
    }
}

/// `sum_j a[j] b[j]` with 16 independent partial sums (so that it vectorizes).
#[inline(always)]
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
#[inline(always)]
fn axpy(y: &mut [f32], alpha: f32, x: &[f32]) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y += alpha * x;
    }
}

/// `dst (cols, rows) = src (rows, cols)^T`, both row-major.
fn transpose(src: &[f32], rows: usize, cols: usize, dst: &mut Vec<f32>) {
    dst.resize(rows * cols, 0.0);
    transpose_into(src, rows, cols, dst);
}

/// [`transpose`] into a slice of exactly `rows * cols` elements.
pub(crate) fn transpose_into(src: &[f32], rows: usize, cols: usize, dst: &mut [f32]) {
    for r in 0..rows {
        for c in 0..cols {
            dst[c * rows + r] = src[r * cols + c];
        }
    }
}

crate::kernels::simd::wide_fn! {
    /// `d *= f'(h)` elementwise, and `out[j] = sum_r d[r, j]` of the result, in one pass.
    fn times_act_grad_colsum(d: &mut [f32], h: &[f32], slope: f32, out: &mut [f32]) {
        out.iter_mut().for_each(|v| *v = 0.0);
        let n = out.len();
        for (dr, hr) in d.chunks_exact_mut(n).zip(h.chunks_exact(n)) {
            for ((dv, &hv), s) in dr.iter_mut().zip(hr).zip(out.iter_mut()) {
                *dv *= if hv > 0.0 { 1.0 } else { slope };
                *s += *dv;
            }
        }
    }
}

/// The row blocks of a `(batch, cols)` buffer, or empty blocks when the buffer is unused
/// (no modulation).
fn blocks_or_empty(v: &[f32], cols: usize, blocks: usize) -> Vec<&[f32]> {
    if v.is_empty() {
        vec![&[][..]; blocks]
    } else {
        v.chunks(CHUNK_ROWS * cols).collect()
    }
}

impl FusedMlp {
    /// Unpack from the flat layout `[W1, b1, W2, b2, W3, b3]`.
    ///
    /// # Panics
    /// If `p.len() != packed_len(sizes)`.
    pub fn from_packed(sizes: [usize; 4], slope: f32, p: &[f32]) -> Self {
        let mut net = Self::empty();
        net.load_packed(sizes, slope, p);
        net
    }

    /// A network with no layers (sizes 0), to be filled by [`FusedMlp::load_packed`].
    fn empty() -> Self {
        Self {
            sizes: [0; 4],
            w: Default::default(),
            b: Default::default(),
            slope: 0.0,
            matmul: Matmul::F32,
        }
    }

    /// Whether the products run on the AMX `bf16` kernel.
    fn on_amx(&self) -> bool {
        self.matmul == Matmul::Bf16 && amx::available()
    }

    /// [`FusedMlp::from_packed`] into this network's buffers (no allocation once sized).
    ///
    /// # Panics
    /// If `p.len() != packed_len(sizes)`.
    pub fn load_packed(&mut self, sizes: [usize; 4], slope: f32, p: &[f32]) {
        assert_eq!(p.len(), packed_len(sizes), "packed parameter length");
        let mut off = 0;
        for k in 0..3 {
            let nw = sizes[k] * sizes[k + 1];
            copy_into(&mut self.w[k], &p[off..off + nw]);
            off += nw;
            copy_into(&mut self.b[k], &p[off..off + sizes[k + 1]]);
            off += sizes[k + 1];
        }
        self.sizes = sizes;
        self.slope = slope;
    }

    /// Forward pass for `batch` rows of `x` (row-major `(batch, sizes[0])`); the output is left
    /// in `ws.y` (`(batch, sizes[3])`). Row blocks run in parallel on rayon's pool.
    ///
    /// # Shapes
    /// `x: (batch, in)` -> `ws.y: (batch, out)`
    pub fn forward(&self, x: &[f32], batch: usize, ws: &mut Workspace) {
        self.forward_modulated(x, batch, None, ws);
    }

    /// [`FusedMlp::forward`] with the FiLM modulation `m = (1 + d) * h1 + beta` between the
    /// hidden layers; `modulation` holds one row `[d (h1) | beta (h1)]` per sample (the FiLM
    /// generator's output, `gamma = 1 + d`).
    ///
    /// # Shapes
    /// `x: (batch, in)`, `modulation: (batch, 2 h1)` -> `ws.y: (batch, out)`
    ///
    /// # Panics
    /// If `x` or `modulation` hold fewer than `batch` rows.
    pub fn forward_modulated(
        &self,
        x: &[f32],
        batch: usize,
        modulation: Option<&[f32]>,
        ws: &mut Workspace,
    ) {
        let [i, a, b, o] = self.sizes;
        assert!(
            x.len() >= batch * i,
            "fused mlp: x holds fewer than batch rows"
        );
        if let Some(gb) = modulation {
            assert!(gb.len() >= batch * 2 * a, "fused mlp: modulation too short");
        }
        ws.h1.resize(batch * a, 0.0);
        ws.m.resize(if modulation.is_some() { batch * a } else { 0 }, 0.0);
        ws.h2.resize(batch * b, 0.0);
        ws.y.resize(batch * o, 0.0);
        let slope = self.slope;
        let (w, bias) = (&self.w, &self.b);
        if o <= NARROW_OUT {
            transpose(&w[2], b, o, &mut ws.w3t);
        }
        let amx = self.on_amx();
        if amx {
            ws.packed[0].pack(i, a, &w[0], a, 1);
            ws.packed[1].pack(a, b, &w[1], b, 1);
            if o > NARROW_OUT {
                ws.packed[2].pack(b, o, &w[2], o, 1);
            }
        }
        let packed = amx.then_some(&ws.packed);
        let w3t = &ws.w3t;
        let blocks = batch.div_ceil(CHUNK_ROWS);
        let mut m_blocks: Vec<&mut [f32]> = if ws.m.is_empty() {
            (0..blocks).map(|_| &mut [][..]).collect()
        } else {
            ws.m.chunks_mut(CHUNK_ROWS * a).collect()
        };
        let gb_blocks = blocks_or_empty(modulation.unwrap_or(&[]), 2 * a, blocks);
        ws.h1
            .par_chunks_mut(CHUNK_ROWS * a)
            .zip(m_blocks.par_iter_mut())
            .zip(ws.h2.par_chunks_mut(CHUNK_ROWS * b))
            .zip(ws.y.par_chunks_mut(CHUNK_ROWS * o))
            .zip(x[..batch * i].par_chunks(CHUNK_ROWS * i))
            .zip(gb_blocks.par_iter())
            .for_each(|(((((h1, m), h2), y), x), gb)| {
                let rows = x.len() / i;
                dense_act(
                    x,
                    rows,
                    i,
                    &w[0],
                    &bias[0],
                    slope,
                    h1,
                    packed.map(|p| &p[0]),
                );
                let layer2_in: &[f32] = if m.is_empty() {
                    h1
                } else {
                    film_modulate(m, h1, gb, a);
                    m
                };
                dense_act(
                    layer2_in,
                    rows,
                    a,
                    &w[1],
                    &bias[1],
                    slope,
                    h2,
                    packed.map(|p| &p[1]),
                );
                if o <= NARROW_OUT {
                    narrow_forward(y, h2, &bias[2], w3t, b);
                } else {
                    for yr in y.chunks_exact_mut(o) {
                        yr.copy_from_slice(&bias[2]);
                    }
                    match packed {
                        Some(p) => amx::matmul_packed(rows, y, true, h2, b, 1, &p[2]),
                        None => matmul_f32(rows, o, b, y, true, h2, b, 1, &w[2], o, 1),
                    }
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
        self.backward_modulated(x, batch, None, dy, ws, grads);
    }

    /// Backward pass of the last [`FusedMlp::forward_modulated`] with the same `x` and
    /// `modulation`; writes `grads` and, when modulated, `ws.d_modulation`
    /// (`dL/dd = dm * h1`, `dL/dbeta = dm`).
    ///
    /// # Shapes
    /// `x: (batch, in)`, `modulation: (batch, 2 h1)`, `dy: (batch, out)`
    ///
    /// # Panics
    /// If a buffer holds fewer than `batch` rows, or `ws` does not hold the forward of the same
    /// batch size and modulation.
    pub fn backward_modulated(
        &self,
        x: &[f32],
        batch: usize,
        modulation: Option<&[f32]>,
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
            ws.h1.len() == batch * a
                && ws.y.len() == batch * o
                && ws.m.is_empty() == modulation.is_none(),
            "fused mlp: backward needs the forward of the same batch and modulation"
        );
        if let Some(gb) = modulation {
            assert!(gb.len() >= batch * 2 * a, "fused mlp: modulation too short");
        }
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
        ws.d_modulation.resize(
            if modulation.is_some() {
                batch * 2 * a
            } else {
                0
            },
            0.0,
        );
        let slope = self.slope;
        let w = &self.w;
        let narrow = o <= NARROW_OUT;
        if narrow {
            transpose(&w[2], b, o, &mut ws.w3t);
        }
        let amx = self.on_amx();
        if amx {
            // d1 = d2 W2^T, d2 = dy W3^T: B = W^T, read from the row-major W
            ws.packed_t[0].pack(b, a, &w[1], 1, b);
            if !narrow {
                ws.packed_t[1].pack(o, b, &w[2], 1, o);
            }
        }
        let packed_t = amx.then_some(&ws.packed_t);
        let w3t = &ws.w3t;
        let m_blocks = blocks_or_empty(&ws.m, a, blocks);
        let gb_blocks = blocks_or_empty(modulation.unwrap_or(&[]), 2 * a, blocks);
        let mut dgb_blocks: Vec<&mut [f32]> = if ws.d_modulation.is_empty() {
            (0..blocks).map(|_| &mut [][..]).collect()
        } else {
            ws.d_modulation.chunks_mut(CHUNK_ROWS * 2 * a).collect()
        };
        ws.partial[..blocks]
            .par_iter_mut()
            .zip(ws.d2.par_chunks_mut(CHUNK_ROWS * b))
            .zip(ws.d1.par_chunks_mut(CHUNK_ROWS * a))
            .zip(ws.h1.par_chunks(CHUNK_ROWS * a))
            .zip(m_blocks.par_iter())
            .zip(ws.h2.par_chunks(CHUNK_ROWS * b))
            .zip(x[..batch * i].par_chunks(CHUNK_ROWS * i))
            .zip(dy[..batch * o].par_chunks(CHUNK_ROWS * o))
            .zip(gb_blocks.par_iter().zip(dgb_blocks.par_iter_mut()))
            .for_each(|((((((((p, d2), d1), h1), m), h2), x), dy), (gb, dgb))| {
                let rows = x.len() / i;
                // Layer 3: dW3 = h2^T dy, db3 = colsum dy, d2 = (dy W3^T) * f'(h2).
                if narrow {
                    // dW3^T[k, :] = sum_r dy[r, k] h2[r, :], d2[r, :] = sum_k dy[r, k] W3^T[k, :].
                    narrow_backward(&mut p.w[2], d2, h2, dy, w3t, b);
                } else {
                    matmul_f32(b, o, rows, &mut p.w[2], false, h2, 1, b, dy, o, 1);
                    match packed_t {
                        Some(p) => amx::matmul_packed(rows, d2, false, dy, o, 1, &p[1]),
                        None => matmul_f32(rows, b, o, d2, false, dy, o, 1, &w[2], 1, o),
                    }
                }
                colsum(dy, &mut p.b[2]);
                times_act_grad_colsum(d2, h2, slope, &mut p.b[1]);
                // Layer 2: its input is m (modulated) or h1.
                let layer2_in: &[f32] = if m.is_empty() { h1 } else { m };
                matmul_f32(a, b, rows, &mut p.w[1], false, layer2_in, 1, a, d2, b, 1);
                // d1 = dL/d(layer-2 input)
                match packed_t {
                    Some(p) => amx::matmul_packed(rows, d1, false, d2, b, 1, &p[0]),
                    None => matmul_f32(rows, a, b, d1, false, d2, b, 1, &w[1], 1, b),
                }
                if !m.is_empty() {
                    // m = (1 + d) h1 + beta: dd = d1 h1, dbeta = d1, dh1 = d1 (1 + d).
                    film_backward(d1, h1, gb, dgb, a);
                }
                times_act_grad_colsum(d1, h1, slope, &mut p.b[0]);
                // Layer 1 (no input gradient needed).
                matmul_f32(i, a, rows, &mut p.w[0], false, x, 1, i, d1, a, 1);
            });
        drop(dgb_blocks);
        // Sum the partials in block order (each element independently: deterministic).
        let partial = &ws.partial[..blocks];
        for k in 0..3 {
            let sum_into = |dst: &mut [f32], pick: &dyn Fn(&MlpGrads) -> &[f32], off: usize| {
                let n = dst.len();
                dst.copy_from_slice(&pick(&partial[0])[off..off + n]);
                for p in &partial[1..] {
                    add_assign(dst, &pick(p)[off..off + n]);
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

/// Number of parameters of a packed two-hidden-layer MLP with `sizes = [in, h1, h2, out]`.
pub fn packed_len(sizes: [usize; 4]) -> usize {
    (0..3).map(|k| sizes[k] * sizes[k + 1] + sizes[k + 1]).sum()
}

/// Networks and workspaces of finished ops, reused by later ones (so that a training loop
/// neither allocates nor faults in fresh pages for every minibatch). At most 4 entries: one
/// entry of a 512-wide trunk at batch 4096 holds about 45 MiB, and a PPO minibatch has two
/// ops, policy and value, alive at a time.
static POOL: BufferPool = BufferPool::new(4);

/// A bounded stack of reusable (network, workspace) pairs.
struct BufferPool {
    entries: Mutex<Vec<(FusedMlp, Workspace)>>,
    cap: usize,
}

impl BufferPool {
    const fn new(cap: usize) -> Self {
        Self {
            entries: Mutex::new(Vec::new()),
            cap,
        }
    }

    /// The most recently returned pair, or a fresh empty one.
    fn take(&self) -> (FusedMlp, Workspace) {
        self.entries
            .lock()
            .ok()
            .and_then(|mut p| p.pop())
            .unwrap_or_else(|| (FusedMlp::empty(), Workspace::default()))
    }

    /// Keeps `entry` for a later op, unless the pool is full (then it is dropped).
    fn put(&self, entry: (FusedMlp, Workspace)) {
        if let Ok(mut pool) = self.entries.lock() {
            if pool.len() < self.cap {
                pool.push(entry);
            }
        }
    }
}

/// The fused trunk as a candle op; keeps its network, activations and input copies for its
/// backward and returns them to [`POOL`] when candle drops the graph.
struct TrunkOp {
    sizes: [usize; 4],
    slope: f32,
    cache: Mutex<Option<(FusedMlp, Workspace)>>,
}

impl Drop for TrunkOp {
    fn drop(&mut self) {
        if let Some(entry) = self.cache.get_mut().ok().and_then(|c| c.take()) {
            POOL.put(entry);
        }
    }
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => candle_core::bail!("fused mlp: f32 only"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("fused mlp: inputs must be contiguous"),
    }
}

fn copy_into(dst: &mut Vec<f32>, src: &[f32]) {
    dst.clear();
    dst.extend_from_slice(src);
}

impl TrunkOp {
    fn forward(
        &self,
        x: (&CpuStorage, &Layout),
        p: (&CpuStorage, &Layout),
        modulation: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let (batch, inp) = x.1.shape().dims2()?;
        let xs = contiguous_f32(x.0, x.1)?;
        let ps = contiguous_f32(p.0, p.1)?;
        if inp != self.sizes[0] || ps.len() != packed_len(self.sizes) {
            candle_core::bail!(
                "fused mlp: input width {inp} / {} parameters do not match sizes {:?}",
                ps.len(),
                self.sizes
            );
        }
        let ms = match modulation {
            Some((s, l)) => {
                if l.shape().dims2()? != (batch, 2 * self.sizes[1]) {
                    candle_core::bail!(
                        "fused mlp: modulation {:?} is not ({batch}, {})",
                        l.shape(),
                        2 * self.sizes[1]
                    );
                }
                Some(contiguous_f32(s, l)?)
            }
            None => None,
        };
        let (mut net, mut ws) = POOL.take();
        net.load_packed(self.sizes, self.slope, ps);
        net.forward_modulated(xs, batch, ms, &mut ws);
        copy_into(&mut ws.x, xs);
        copy_into(&mut ws.modulation, ms.unwrap_or(&[]));
        let y = ws.y.clone();
        if let Ok(mut c) = self.cache.lock() {
            *c = Some((net, ws));
        }
        Ok((CpuStorage::F32(y), (batch, self.sizes[3]).into()))
    }

    /// `(dL/dparams, dL/dmodulation)`.
    fn backward(&self, modulated: bool, grad_y: &Tensor) -> Result<(Tensor, Option<Tensor>)> {
        let dy = grad_y.flatten_all()?.to_vec1::<f32>()?;
        let batch = grad_y.dim(0)?;
        let mut guard = self
            .cache
            .lock()
            .map_err(|_| candle_core::Error::Msg("fused mlp: poisoned cache".into()))?;
        let Some((net, ws)) = guard.as_mut() else {
            candle_core::bail!("fused mlp: backward without forward")
        };
        let mut g = MlpGrads::default();
        let x = std::mem::take(&mut ws.x);
        let m = std::mem::take(&mut ws.modulation);
        net.backward_modulated(&x, batch, modulated.then_some(&m[..]), &dy, ws, &mut g);
        ws.x = x;
        ws.modulation = m;
        let dev = grad_y.device();
        let gp = Tensor::from_vec(g.packed(), packed_len(self.sizes), dev)?;
        let dm = if modulated {
            Some(Tensor::from_slice(
                &ws.d_modulation,
                (batch, 2 * self.sizes[1]),
                dev,
            )?)
        } else {
            None
        };
        Ok((gp, dm))
    }
}

impl CustomOp2 for TrunkOp {
    fn name(&self) -> &'static str {
        "fused-mlp2"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.forward((s1, l1), (s2, l2), None)
    }

    fn bwd(
        &self,
        _arg1: &Tensor,
        _arg2: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (gp, _) = self.backward(false, grad_res)?;
        Ok((None, Some(gp)))
    }
}

impl CustomOp3 for TrunkOp {
    fn name(&self) -> &'static str {
        "fused-film-mlp2"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.forward((s1, l1), (s2, l2), Some((s3, l3)))
    }

    fn bwd(
        &self,
        _arg1: &Tensor,
        _arg2: &Tensor,
        _arg3: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (gp, dm) = self.backward(true, grad_res)?;
        Ok((None, Some(gp), dm))
    }
}

/// The fused trunk in candle: `y = h2 W3 + b3`, `h2 = f(m W2 + b2)` with
/// `m = (1 + d) * f(x W1 + b1) + beta` (or `m = f(x W1 + b1)` when `modulation` is `None`);
/// `params` is the flat `[W1, b1, W2, b2, W3, b3]` (`W` row-major `(in, out)`), `modulation` is
/// `[d | beta]` (the FiLM generator's output, [`film::Film::generator_output`]).
/// Differentiable w.r.t. `params` and `modulation`; `x` is treated as data (no gradient).
/// CPU, `f32` only.
///
/// # Shapes
/// `x: (b, sizes[0])`, `params: (packed_len(sizes),)`, `modulation: (b, 2 sizes[1])` ->
/// `(b, sizes[3])`
pub fn fused_mlp(
    x: &Tensor,
    params: &Tensor,
    modulation: Option<&Tensor>,
    sizes: [usize; 4],
    slope: f32,
) -> Result<Tensor> {
    let op = TrunkOp {
        sizes,
        slope,
        cache: Mutex::new(None),
    };
    let x = x.contiguous()?;
    let params = params.contiguous()?;
    match modulation {
        Some(m) => x.apply_op3(&params, &m.contiguous()?, op),
        None => x.apply_op2(&params, op),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};

    fn rand_vec(rng: &mut rand_chacha::ChaCha8Rng, n: usize, s: f32) -> Vec<f32> {
        (0..n).map(|_| rng.gen_range(-s..s)).collect()
    }

    /// Forward and all gradients (weights and, when modulated, `[d | beta]`) equal
    /// candle's autograd of `sum(y * r)` through the same network written with candle ops.
    fn check_against_candle(sizes: [usize; 4], batch: usize, slope: f32, modulated: bool) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let a = sizes[1];
        let w: [Vec<f32>; 3] =
            std::array::from_fn(|k| rand_vec(&mut rng, sizes[k] * sizes[k + 1], 0.8));
        let b: [Vec<f32>; 3] = std::array::from_fn(|k| rand_vec(&mut rng, sizes[k + 1], 0.3));
        let x = rand_vec(&mut rng, batch * sizes[0], 1.0);
        let r = rand_vec(&mut rng, batch * sizes[3], 1.0);
        let gb = rand_vec(&mut rng, batch * 2 * a, 1.5);
        let gb_opt = modulated.then_some(gb.as_slice());
        let net = FusedMlp {
            sizes,
            w: w.clone(),
            b: b.clone(),
            slope,
            matmul: Matmul::F32,
        };
        let mut ws = Workspace::default();
        let mut g = MlpGrads::default();
        if modulated {
            net.forward_modulated(&x, batch, gb_opt, &mut ws);
            net.backward_modulated(&x, batch, gb_opt, &r, &mut ws, &mut g);
        } else {
            // The unmodulated entry points.
            net.forward(&x, batch, &mut ws);
            net.backward(&x, batch, &r, &mut ws, &mut g);
        }

        let dev = Device::Cpu;
        let wv: Vec<Var> = (0..3)
            .map(|k| Var::from_slice(&w[k], (sizes[k], sizes[k + 1]), &dev).unwrap())
            .collect();
        let bv: Vec<Var> = (0..3)
            .map(|k| Var::from_slice(&b[k], sizes[k + 1], &dev).unwrap())
            .collect();
        let gbv = Var::from_slice(&gb, (batch, 2 * a), &dev).unwrap();
        let leaky = |h: Tensor| h.maximum(&(&h * slope as f64).unwrap()).unwrap();
        let mut h = Tensor::from_slice(&x, (batch, sizes[0]), &dev).unwrap();
        for k in 0..3 {
            h = h
                .matmul(wv[k].as_tensor())
                .unwrap()
                .broadcast_add(bv[k].as_tensor())
                .unwrap();
            if k < 2 {
                h = leaky(h);
            }
            if k == 0 && modulated {
                let gamma = (gbv.as_tensor().narrow(1, 0, a).unwrap() + 1.0).unwrap();
                let beta = gbv.as_tensor().narrow(1, a, a).unwrap();
                h = ((h * gamma).unwrap() + beta).unwrap();
            }
        }
        let y = h.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (p, q) in y.iter().zip(&ws.y) {
            assert_relative_eq!(p, q, epsilon = 1e-4, max_relative = 1e-4);
        }
        let rt = Tensor::from_slice(&r, (batch, sizes[3]), &dev).unwrap();
        let loss = (h * rt).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let close = |want: &Tensor, got: &[f32]| {
            let want = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(want.len(), got.len());
            for (p, q) in want.iter().zip(got) {
                assert_relative_eq!(p, q, epsilon = 1e-3, max_relative = 1e-4);
            }
        };
        for k in 0..3 {
            close(grads.get(wv[k].as_tensor()).unwrap(), &g.w[k]);
            close(grads.get(bv[k].as_tensor()).unwrap(), &g.b[k]);
        }
        if modulated {
            close(grads.get(gbv.as_tensor()).unwrap(), &ws.d_modulation);
        }
    }

    #[test]
    fn matches_candle_autograd() {
        for modulated in [false, true] {
            check_against_candle([5, 7, 6, 3], 9, 0.2, modulated);
            check_against_candle([5, 7, 6, 3], 9, 0.0, modulated);
        }
    }

    /// Several row blocks, the last one partial, and the `gemm` output-layer path (out > 16).
    #[test]
    fn matches_candle_autograd_across_blocks() {
        for modulated in [false, true] {
            check_against_candle([5, 7, 6, 1], 2 * CHUNK_ROWS + 77, 0.2, modulated);
            check_against_candle([4, 9, 8, 20], CHUNK_ROWS + 3, 0.1, modulated);
            // A hidden layer of more than 4096 weights: its gradient is summed over the row
            // blocks in 4096-element chunks.
            check_against_candle([3, 70, 65, 2], CHUNK_ROWS + 9, 0.1, modulated);
        }
    }

    #[test]
    fn the_buffer_pool_is_a_bounded_stack() {
        let pool = BufferPool::new(2);
        assert_eq!(pool.take().0.sizes, [0; 4], "empty: a fresh pair");
        let entry = |k: usize| {
            (
                FusedMlp::from_packed([1, 1, 1, k], 0.0, &vec![0.0; 4 + 2 * k]),
                Workspace::default(),
            )
        };
        for k in 1..=3 {
            pool.put(entry(k));
        }
        assert_eq!(
            pool.entries.lock().unwrap().len(),
            2,
            "the third is dropped"
        );
        assert_eq!(pool.take().0.sizes, [1, 1, 1, 2], "last in, first out");
        assert_eq!(pool.take().0.sizes, [1, 1, 1, 1]);
        assert_eq!(pool.take().0.sizes, [0; 4]);
    }

    /// A random modulated network of `sizes` and its inputs `x`, `dy` and FiLM `gb` at `batch`.
    fn random_case(sizes: [usize; 4], batch: usize, seed: u64) -> RandomCase {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        random_case_scaled(sizes, batch, &mut rng, |_| 0.5, [0.2, 1.0])
    }

    /// [`random_case`] drawn from `rng` with weights of layer `k` in `±w_scale(k)`, biases in
    /// `±b_gb[0]` and the FiLM `gb` in `±b_gb[1]` (draw order: weights, biases, `x`, `dy`, `gb`).
    fn random_case_scaled(
        sizes: [usize; 4],
        batch: usize,
        rng: &mut rand_chacha::ChaCha8Rng,
        w_scale: impl Fn(usize) -> f32,
        b_gb: [f32; 2],
    ) -> RandomCase {
        let net = FusedMlp {
            sizes,
            w: std::array::from_fn(|k| rand_vec(rng, sizes[k] * sizes[k + 1], w_scale(k))),
            b: std::array::from_fn(|k| rand_vec(rng, sizes[k + 1], b_gb[0])),
            slope: 0.2,
            matmul: Matmul::F32,
        };
        let x = rand_vec(rng, batch * sizes[0], 1.0);
        let dy = rand_vec(rng, batch * sizes[3], 1.0);
        let gb = rand_vec(rng, batch * 2 * sizes[1], b_gb[1]);
        RandomCase {
            net,
            batch,
            x,
            dy,
            gb,
        }
    }

    struct RandomCase {
        net: FusedMlp,
        batch: usize,
        x: Vec<f32>,
        dy: Vec<f32>,
        gb: Vec<f32>,
    }

    impl RandomCase {
        /// Output, packed parameter gradients and modulation gradient of one forward and
        /// backward.
        fn run(&self) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
            let mut ws = Workspace::default();
            let mut g = MlpGrads::default();
            let (net, batch) = (&self.net, self.batch);
            net.forward_modulated(&self.x, batch, Some(&self.gb), &mut ws);
            net.backward_modulated(&self.x, batch, Some(&self.gb), &self.dy, &mut ws, &mut g);
            (ws.y.clone(), g.packed(), ws.d_modulation.clone())
        }
    }

    /// The row blocking does not depend on the thread count: bit-identical results.
    #[test]
    fn bit_identical_for_any_thread_count() {
        let case = random_case([6, 32, 24, 2], 3 * CHUNK_ROWS + 5, 7);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| case.run())
        };
        let one = run(1);
        assert_eq!(one, run(3));
        assert_eq!(one, run(2));
    }

    /// The passes compiled for wider vectors (`crate::simd`) give the baseline's bits, for a
    /// narrow and a wide output layer, with a row-block remainder and rows of odd widths.
    #[test]
    fn wide_passes_change_no_bit() {
        use crate::kernels::simd::{detect, set_level, VectorLevel};
        let cases = [([46, 128, 128, 4], 3), ([7, 41, 23, 2 * NARROW_OUT + 3], 4)];
        for (sizes, seed) in cases {
            let case = random_case(sizes, 2 * CHUNK_ROWS + 37, seed);
            set_level(VectorLevel::Baseline);
            let base = case.run();
            for level in [VectorLevel::Avx2, VectorLevel::Avx512] {
                set_level(level);
                assert_eq!(
                    case.run(),
                    base,
                    "{sizes:?} at {level:?} (CPU: {:?})",
                    detect()
                );
            }
            set_level(detect());
        }
    }

    /// `|a - b| / |b|` over all elements.
    fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
        assert_eq!(a.len(), b.len());
        let d: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
        let n: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
        (d / n).sqrt()
    }

    /// `bf16` products against `f32` on the racing trunk's shapes, across row blocks, narrow
    /// and wide outputs, with and without modulation: outputs within the rounding's size
    /// (relative L2 error about `2^-8`: measured 0.25 %), gradients within what the rounding
    /// does to the activations' kinks, and still bit-identical for any thread count.
    #[test]
    fn bf16_products_agree_with_f32_within_the_rounding() {
        if !amx::available() {
            eprintln!("AMX-BF16 not available here: the bf16 path is not tested");
            return;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for (sizes, modulated) in [
            ([46, 128, 128, 4], true),
            ([46, 256, 256, 1], false),
            ([30, 64, 96, 40], true),
        ] {
            let w_scale = |k: usize| 1.0 / (sizes[k] as f32).sqrt();
            let RandomCase {
                mut net,
                batch,
                x,
                dy,
                gb,
            } = random_case_scaled(sizes, 2 * CHUNK_ROWS + 77, &mut rng, w_scale, [0.1, 0.3]);
            let gb = modulated.then_some(gb.as_slice());
            let run = |net: &FusedMlp, threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                pool.install(|| {
                    let mut ws = Workspace::default();
                    let mut g = MlpGrads::default();
                    net.forward_modulated(&x, batch, gb, &mut ws);
                    net.backward_modulated(&x, batch, gb, &dy, &mut ws, &mut g);
                    (ws.y.clone(), g, ws.d_modulation.clone())
                })
            };
            let (y32, g32, dm32) = run(&net, 1);
            net.matmul = Matmul::Bf16;
            let (y16, g16, dm16) = run(&net, 1);
            let ctx = format!("{sizes:?} modulated {modulated}");
            assert_ne!(y16, y32, "{ctx}: the bf16 path did not run");
            assert!(rel_l2(&y16, &y32) < 1e-2, "{ctx}: y {}", rel_l2(&y16, &y32));
            for k in 0..3 {
                let (ew, eb) = (rel_l2(&g16.w[k], &g32.w[k]), rel_l2(&g16.b[k], &g32.b[k]));
                // Below the output layer the gradient passes f'(h), which flips between 1 and
                // the slope for the units whose pre-activation is within the rounding of 0
                // (about 0.3 % of them): measured 4-6 % there, 0.3 % at the output layer.
                let bound = if k == 2 { 1e-2 } else { 0.1 };
                assert!(
                    ew < bound && eb < bound,
                    "{ctx}: layer {k}: dW {ew}, db {eb}"
                );
            }
            if modulated {
                assert!(rel_l2(&dm16, &dm32) < 0.1, "{ctx}: d_modulation");
            }
            let again = run(&net, 3);
            assert_eq!(
                (again.0, again.1.packed(), again.2),
                (y16, g16.packed(), dm16),
                "{ctx}"
            );
        }
    }

    /// The candle op gives the kernel's output and its gradients reach `params` and
    /// `modulation` through candle's autograd.
    #[test]
    fn candle_op_matches_kernel() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let sizes = [3, 5, 4, 2];
        let batch = 6;
        let p = rand_vec(&mut rng, packed_len(sizes), 0.7);
        let x = rand_vec(&mut rng, batch * 3, 1.0);
        let gb = rand_vec(&mut rng, batch * 10, 1.0);
        let r = rand_vec(&mut rng, batch * 2, 1.0);
        let dev = Device::Cpu;
        let pv = Var::from_slice(&p, p.len(), &dev).unwrap();
        let gbv = Var::from_slice(&gb, (batch, 10), &dev).unwrap();
        let xt = Tensor::from_slice(&x, (batch, 3), &dev).unwrap();
        let y = fused_mlp(&xt, pv.as_tensor(), Some(gbv.as_tensor()), sizes, 0.2).unwrap();
        let rt = Tensor::from_slice(&r, (batch, 2), &dev).unwrap();
        let grads = (&y * &rt).unwrap().sum_all().unwrap().backward().unwrap();

        let net = FusedMlp::from_packed(sizes, 0.2, &p);
        let mut ws = Workspace::default();
        let mut g = MlpGrads::default();
        net.forward_modulated(&x, batch, Some(&gb), &mut ws);
        net.backward_modulated(&x, batch, Some(&gb), &r, &mut ws, &mut g);
        assert_eq!(y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), ws.y);
        let gp = grads.get(pv.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(gp, g.packed());
        let dgb = grads
            .get(gbv.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(dgb, ws.d_modulation);
    }

    #[test]
    fn candle_op_rejects_mismatched_inputs() {
        let dev = Device::Cpu;
        let sizes = [3, 5, 4, 2];
        let x = Tensor::zeros((4, 3), candle_core::DType::F32, &dev).unwrap();
        let short = Tensor::zeros(packed_len(sizes) - 1, candle_core::DType::F32, &dev).unwrap();
        assert!(fused_mlp(&x, &short, None, sizes, 0.2).is_err());
        let p = Tensor::zeros(packed_len(sizes), candle_core::DType::F32, &dev).unwrap();
        let bad_gb = Tensor::zeros((4, 9), candle_core::DType::F32, &dev).unwrap();
        assert!(fused_mlp(&x, &p, Some(&bad_gb), sizes, 0.2).is_err());
        let wide = Tensor::zeros((4, 4), candle_core::DType::F32, &dev).unwrap();
        assert!(fused_mlp(&wide, &p, None, sizes, 0.2).is_err());
    }
}
