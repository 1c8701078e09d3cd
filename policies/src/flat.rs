//! Conditioned two-hidden-layer networks on raw `f32` buffers: the training view of
//! [`crate::Policy`] and [`crate::ValueNet`] for learners that run their own forward, backward
//! and optimizer step without candle's autograd (`rl`'s fast PPO update does).
//!
//! For a raw observation `o (b, n)` and raw conditioning `z (b, d)` a [`FlatNet`] computes
//!
//! - `x = (o - mu) / sigma` (the network's frozen observation normalizer),
//! - `e = enc(z)`: the continuous or one-hot encoding of the crate docs (absent for `fixed`
//!   and for a value net without conditioning),
//! - `u = [x, e]` where the architecture concatenates the conditioning, else `u = x`,
//! - `[dg | beta] = q G + g` with `q = e` (the linear FiLM generator) or `q = a_L` of an MLP
//!   generator, `a_0 = e`, `a_i = s(a_{i-1} V_i + c_i)` (its activation `s`: ReLU, leaky
//!   ReLU, tanh or identity), where the architecture has one,
//! - `y = W3^T f(W2^T m + b2) + b3` with `m = (1 + dg) * f(W1^T u + b1) + beta` (or
//!   `m = f(W1^T u + b1)` without FiLM): the fused trunk of [`crate::kernels::fused::FusedMlp`].
//!
//! All trainable numbers live in one packed vector ([`FlatNet::params`]):
//! `[W1, b1, W2, b2, W3, b3, V_1, c_1, .., V_L, c_L, G, g, log_std]` (the generator and
//! `log_std` only where the network has them), weights row-major `(in, out)`, the transpose of the candle `Linear.weight`. Each
//! [`ParamSegment`] names the candle variable a range of it comes from, so a learner can copy
//! results back into the variables and optimizer moments kept by name.
//!
//! `log_std` is carried, not used: [`FlatNet::forward`] returns the mean and
//! [`FlatNet::backward`] leaves the `log_std` range of the gradient untouched (its gradient
//! is the learner's, in closed form).
//!
//! Built by [`crate::ConditionedPolicy::flat_net`] / [`crate::ValueFunction::flat_net`] for
//! every architecture but `multihead-d`, with ReLU or leaky-ReLU hidden layers and a linear or
//! MLP FiLM generator, when the network's forward backend is [`crate::ForwardBackend::Fused`];
//! checked against candle's autograd for every parameter in `tests/flat.rs`.

use std::ops::Range;

use candle_core::{Result, Tensor, Var};
use film::{Activation, ContinuousEncoder, OneHotEncoder};
use rayon::prelude::*;

use crate::kernels::fused::{
    matmul_f32, packed_len, transpose_into, FusedMlp, Matmul, MlpGrads, Workspace, CHUNK_ROWS,
};

/// The conditioning encoding of a [`FlatNet`].
#[derive(Debug, Clone)]
pub enum FlatEncoder {
    /// `c(z)_i = z_i s_i + t_i` (maps each declared range to `[-1, 1]`).
    Continuous(ContinuousEncoder),
    /// One-hot over equal-width bins of each range.
    OneHot(OneHotEncoder),
}

impl FlatEncoder {
    fn out_dim(&self) -> usize {
        match self {
            FlatEncoder::Continuous(c) => c.out_dim(),
            FlatEncoder::OneHot(h) => h.out_dim(),
        }
    }

    fn encode_row(&self, z: &[f32], out: &mut [f32]) {
        match self {
            FlatEncoder::Continuous(c) => c.encode_row(z, out),
            FlatEncoder::OneHot(h) => h.encode_row(z, out),
        }
    }
}

/// Where one named variable lives in [`FlatNet::params`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParamSegment {
    /// The variable's name in `named_vars()` (e.g. `fc1.weight`).
    pub name: String,
    /// First element in the packed vector.
    pub offset: usize,
    /// The variable's shape (candle layout).
    pub var_dims: Vec<usize>,
    /// Whether the packed copy is the transpose of the `(rows, cols)` variable (weights are).
    pub transposed: bool,
}

impl ParamSegment {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.var_dims.iter().product()
    }

    /// Whether the segment has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The range of the packed vector.
    pub fn range(&self) -> Range<usize> {
        self.offset..self.offset + self.len()
    }

    /// Writes the variable-layout values `var` (row-major `var_dims`) into the packed layout
    /// `packed` (the segment's own range, `len()` elements).
    pub fn var_to_packed(&self, var: &[f32], packed: &mut [f32]) {
        if self.transposed {
            transpose_into(var, self.var_dims[0], self.var_dims[1], packed);
        } else {
            packed.copy_from_slice(var);
        }
    }

    /// The inverse of [`ParamSegment::var_to_packed`].
    pub fn packed_to_var(&self, packed: &[f32], var: &mut [f32]) {
        if self.transposed {
            // The packed copy is `(cols, rows)`: transposing it back gives the variable.
            transpose_into(packed, self.var_dims[1], self.var_dims[0], var);
        } else {
            var.copy_from_slice(packed);
        }
    }
}

/// Network inputs prepared from raw observations and conditioning: `u (rows, in)` and, for
/// FiLM, `e (rows, enc)`. Buffers are reused across calls.
#[derive(Debug, Clone, Default)]
pub struct FlatInputs {
    /// Trunk input rows `u`.
    pub u: Vec<f32>,
    /// Encoded conditioning rows `e` (empty without FiLM).
    pub e: Vec<f32>,
    /// Number of rows.
    pub rows: usize,
}

impl FlatInputs {
    /// Copies the rows `idx` of `src` into `self` (a minibatch).
    ///
    /// # Panics
    /// If an index is not a row of `src`.
    pub fn gather(&mut self, src: &FlatInputs, idx: &[usize]) {
        let ucols = src.u.len().checked_div(src.rows).unwrap_or(0);
        let ecols = src.e.len().checked_div(src.rows).unwrap_or(0);
        self.rows = idx.len();
        gather_rows(&src.u, ucols, idx, &mut self.u);
        gather_rows(&src.e, ecols, idx, &mut self.e);
    }
}

fn gather_rows(src: &[f32], cols: usize, idx: &[usize], dst: &mut Vec<f32>) {
    dst.resize(idx.len() * cols, 0.0);
    if cols == 0 {
        return;
    }
    for (d, &i) in dst.chunks_exact_mut(cols).zip(idx) {
        d.copy_from_slice(&src[i * cols..(i + 1) * cols]);
    }
}

/// Activations and scratch of a [`FlatNet`] between forward and backward (reused: after the
/// first call at a batch size nothing is allocated).
#[derive(Debug, Clone, Default)]
pub struct FlatWorkspace {
    trunk: Workspace,
    modulation: Vec<f32>,
    grads: MlpGrads,
    /// An MLP generator's hidden activations `a_1 .. a_L`, `(rows, u_i)` each.
    gen_act: Vec<Vec<f32>>,
    /// `dL/da_i` of the generator's backward, and its next layer's.
    gen_d: Vec<f32>,
    gen_d_next: Vec<f32>,
    /// Per row block partial `dL/dG` and `dL/dg` of an MLP generator's output layer.
    gen_partial: Vec<(Vec<f32>, Vec<f32>)>,
}

/// One hidden layer of an MLP FiLM generator in [`FlatNet::params`]: `V (in, out)` at
/// `offset`, then `c (out,)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct GenLayer {
    in_dim: usize,
    out_dim: usize,
    offset: usize,
}

impl GenLayer {
    fn weight<'p>(&self, params: &'p [f32]) -> &'p [f32] {
        &params[self.offset..self.offset + self.in_dim * self.out_dim]
    }

    fn bias<'p>(&self, params: &'p [f32]) -> &'p [f32] {
        let start = self.offset + self.in_dim * self.out_dim;
        &params[start..start + self.out_dim]
    }
}

/// A conditioned two-hidden-layer network on raw buffers (see the module docs).
#[derive(Debug, Clone)]
pub struct FlatNet {
    obs_dim: usize,
    cond_dim: usize,
    encoder: Option<FlatEncoder>,
    concat_cond: bool,
    film: bool,
    enc_dim: usize,
    /// An MLP generator's hidden layers (empty: the linear generator) and their activation.
    gen_hidden: Vec<GenLayer>,
    gen_activation: Activation,
    /// Where the generator's output layer `G, g` starts in `params`.
    gen_out: usize,
    obs_mean: Vec<f32>,
    obs_std: Vec<f32>,
    sizes: [usize; 4],
    slope: f32,
    params: Vec<f32>,
    segments: Vec<ParamSegment>,
    log_std: Option<Range<usize>>,
    log_std_cond: Option<Range<usize>>,
    trunk: FusedMlp,
}

/// What a network hands to [`FlatNet::from_parts`]: its layers as candle tensors, by the
/// names of its variables.
pub struct FlatNetParts<'a> {
    /// Raw observation width `n`.
    pub obs_dim: usize,
    /// Raw conditioning width `d` (rows of `cond` have this many values; ignored when
    /// `encoder` is `None`).
    pub cond_dim: usize,
    /// The conditioning encoding (`None`: conditioning ignored).
    pub encoder: Option<FlatEncoder>,
    /// Whether `e` is concatenated to the trunk input.
    pub concat_cond: bool,
    /// Observation normalizer mean and std (`n` each).
    pub obs_mean: &'a [f32],
    /// See `obs_mean`.
    pub obs_std: &'a [f32],
    /// Negative slope of the hidden activation (0: ReLU).
    pub slope: f32,
    /// `(name prefix, weight (out, in), bias (out,))` of `fc1`, `fc2`, `out`.
    pub layers: [(&'a str, &'a Tensor, &'a Tensor); 3],
    /// The FiLM generator, where the network has one.
    pub film: Option<FlatFilmParts<'a>>,
    /// `(name, log_std (a,))`, carried in the packed vector.
    pub log_std: Option<(&'a str, &'a Tensor)>,
    /// `(name, S (a, enc))` of a log-std `s + S e(c)` that depends on the conditioning
    /// (needs `log_std` and an `encoder`), carried after `log_std`.
    pub log_std_cond: Option<(&'a str, &'a Tensor)>,
}

/// The FiLM generator of a [`FlatNetParts`]: `[dg | beta] = q G + g`, `q` the encoded
/// conditioning through the hidden layers (none: the linear generator).
pub struct FlatFilmParts<'a> {
    /// `(name prefix, weight (u_i, in), bias (u_i,))` of each hidden layer, input first.
    pub hidden: Vec<(String, &'a Tensor, &'a Tensor)>,
    /// The hidden layers' activation (unused without hidden layers).
    pub activation: Activation,
    /// `(name prefix, weight (2 h1, u_L or enc), bias (2 h1,))` of the output layer.
    pub out: (&'a str, &'a Tensor, &'a Tensor),
}

fn dims2(t: &Tensor) -> Result<(usize, usize)> {
    t.dims2()
}

impl FlatNet {
    /// Packs a network from its candle tensors. Errors if the shapes do not chain
    /// (`fc1` takes `n` or `n + enc` inputs, `fc2` takes `fc1`'s outputs, ...).
    pub fn from_parts(p: FlatNetParts<'_>) -> Result<Self> {
        let enc_dim = p.encoder.as_ref().map_or(0, FlatEncoder::out_dim);
        if p.obs_mean.len() != p.obs_dim || p.obs_std.len() != p.obs_dim {
            candle_core::bail!(
                "flat net: normalizer length differs from obs_dim {}",
                p.obs_dim
            );
        }
        let in_dim = p.obs_dim + if p.concat_cond { enc_dim } else { 0 };
        let mut sizes = [in_dim, 0, 0, 0];
        let mut params = Vec::new();
        let mut segments = Vec::new();
        let push = |params: &mut Vec<f32>,
                    segments: &mut Vec<ParamSegment>,
                    name: String,
                    t: &Tensor,
                    transposed: bool|
         -> Result<()> {
            let data = t.flatten_all()?.to_vec1::<f32>()?;
            let seg = ParamSegment {
                name,
                offset: params.len(),
                var_dims: t.dims().to_vec(),
                transposed,
            };
            params.resize(params.len() + data.len(), 0.0);
            let r = seg.range();
            seg.var_to_packed(&data, &mut params[r]);
            segments.push(seg);
            Ok(())
        };
        // a linear layer: `name.weight` held transposed, `(in, out)`, then `name.bias`
        let push_layer = |params: &mut Vec<f32>,
                          segments: &mut Vec<ParamSegment>,
                          name: &str,
                          w: &Tensor,
                          b: &Tensor|
         -> Result<()> {
            push(params, segments, format!("{name}.weight"), w, true)?;
            push(params, segments, format!("{name}.bias"), b, false)
        };
        for (k, (name, w, b)) in p.layers.iter().enumerate() {
            let (out, inp) = dims2(w)?;
            if inp != sizes[k] || b.dims() != [out] {
                candle_core::bail!(
                    "flat net: layer {name} is {out}x{inp} with bias {:?}, expected {} inputs",
                    b.dims(),
                    sizes[k]
                );
            }
            sizes[k + 1] = out;
            push_layer(&mut params, &mut segments, name, w, b)?;
        }
        let mut gen_hidden = Vec::new();
        let mut gen_activation = Activation::Identity;
        let mut gen_out = params.len();
        if let Some(f) = &p.film {
            if enc_dim == 0 {
                candle_core::bail!("flat net: a FiLM generator needs a conditioning encoder");
            }
            gen_activation = f.activation;
            let mut width = enc_dim;
            for (name, w, b) in &f.hidden {
                let (out, inp) = dims2(w)?;
                if inp != width || out == 0 || b.dims() != [out] {
                    candle_core::bail!(
                        "flat net: FiLM generator layer {name} is {out}x{inp} with bias {:?}, \
                         expected {width} inputs",
                        b.dims()
                    );
                }
                gen_hidden.push(GenLayer {
                    in_dim: inp,
                    out_dim: out,
                    offset: params.len(),
                });
                push_layer(&mut params, &mut segments, name, w, b)?;
                width = out;
            }
            let (name, w, b) = f.out;
            let (out, inp) = dims2(w)?;
            if out != 2 * sizes[1] || inp != width || b.dims() != [out] {
                candle_core::bail!(
                    "flat net: FiLM generator {name} is {out}x{inp}, expected {}x{width}",
                    2 * sizes[1]
                );
            }
            gen_out = params.len();
            push_layer(&mut params, &mut segments, name, w, b)?;
        }
        let log_std = match p.log_std {
            Some((name, t)) => {
                let start = params.len();
                push(&mut params, &mut segments, name.to_string(), t, false)?;
                Some(start..params.len())
            }
            None => None,
        };
        let log_std_cond = match p.log_std_cond {
            Some((name, t)) => {
                let a = sizes[3];
                if log_std.is_none() || enc_dim == 0 || t.dims() != [a, enc_dim] {
                    candle_core::bail!(
                        "flat net: {name} is {:?}, expected ({a}, {enc_dim}) beside a log_std \
                         and an encoder",
                        t.dims()
                    );
                }
                let start = params.len();
                push(&mut params, &mut segments, name.to_string(), t, false)?;
                Some(start..params.len())
            }
            None => None,
        };
        let trunk = FusedMlp::from_packed(sizes, p.slope, &params[..packed_len(sizes)]);
        Ok(Self {
            obs_dim: p.obs_dim,
            cond_dim: p.cond_dim,
            encoder: p.encoder,
            concat_cond: p.concat_cond,
            film: p.film.is_some(),
            enc_dim,
            gen_hidden,
            gen_activation,
            gen_out,
            obs_mean: p.obs_mean.to_vec(),
            obs_std: p.obs_std.to_vec(),
            sizes,
            slope: p.slope,
            params,
            segments,
            log_std,
            log_std_cond,
            trunk,
        })
    }

    /// The packed parameters (see the module docs for the layout).
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// Changes the packed parameters in place through `f` (e.g. an optimizer step), then
    /// refreshes the trunk's copy.
    pub fn update_params(&mut self, f: impl FnOnce(&mut [f32])) {
        f(&mut self.params);
        let n = packed_len(self.sizes);
        self.trunk
            .load_packed(self.sizes, self.slope, &self.params[..n]);
    }

    /// Sets the arithmetic of the trunk's matrix products (default [`Matmul::F32`]).
    pub fn set_matmul(&mut self, matmul: Matmul) {
        self.trunk.matmul = matmul;
    }

    /// The arithmetic of the trunk's matrix products.
    pub fn matmul(&self) -> Matmul {
        self.trunk.matmul
    }

    /// Where each named variable lives in [`FlatNet::params`], in packing order.
    pub fn segments(&self) -> &[ParamSegment] {
        &self.segments
    }

    /// The range of `log_std` in the packed vector, if carried.
    pub fn log_std_range(&self) -> Option<Range<usize>> {
        self.log_std.clone()
    }

    /// The range of the conditioned log-std's `S (a, enc)` in the packed vector, if carried.
    pub fn log_std_cond_range(&self) -> Option<Range<usize>> {
        self.log_std_cond.clone()
    }

    /// `ln sigma` of each of `rows` raw conditioning rows (`cond (rows, d)`) into
    /// `out (rows, a)`: `s_j + sum_q S_jq e_q(c)` with a conditioned log-std, `s_j` on every
    /// row without one.
    ///
    /// # Panics
    /// If the network carries no `log_std`, or `cond` holds fewer than `rows` rows while the
    /// log-std is conditioned.
    pub fn log_std_rows(&self, cond: &[f32], rows: usize, out: &mut Vec<f32>) {
        let ls = &self.params[self.log_std.clone().expect("flat net: no log_std")];
        let a = ls.len();
        out.clear();
        let (Some(sr), Some(enc)) = (self.log_std_cond.clone(), self.encoder.as_ref()) else {
            for _ in 0..rows {
                out.extend_from_slice(ls);
            }
            return;
        };
        let (k, d) = (self.enc_dim, self.cond_dim);
        assert!(
            cond.len() >= rows * d,
            "flat net: cond holds fewer than rows"
        );
        let s_cond = &self.params[sr];
        let mut e = vec![0.0f32; k];
        for r in 0..rows {
            enc.encode_row(&cond[r * d..(r + 1) * d], &mut e);
            for j in 0..a {
                let w = &s_cond[j * k..(j + 1) * k];
                out.push(ls[j] + w.iter().zip(&e).map(|(w, e)| w * e).sum::<f32>());
            }
        }
    }

    /// The gradient of the log-std parameters from `d_ls = dL/d ln sigma (rows, a)` of
    /// [`FlatNet::log_std_rows`]'s rows, written over `grad`'s log-std ranges:
    /// `dL/ds_j = sum_r d_ls_rj` and `dL/dS_jq = sum_r d_ls_rj e_q(c_r)`. Other ranges of
    /// `grad` are left as they were.
    ///
    /// # Panics
    /// If the network carries no `log_std`, or a slice is shorter than its shape.
    pub fn log_std_backward(&self, cond: &[f32], d_ls: &[f32], rows: usize, grad: &mut [f32]) {
        let lr = self.log_std.clone().expect("flat net: no log_std");
        let a = lr.len();
        assert!(
            d_ls.len() >= rows * a,
            "flat net: d_ls holds fewer than rows"
        );
        let gs = &mut grad[lr];
        gs.iter_mut().for_each(|g| *g = 0.0);
        for row in d_ls[..rows * a].chunks_exact(a) {
            gs.iter_mut().zip(row).for_each(|(g, d)| *g += d);
        }
        let (Some(sr), Some(enc)) = (self.log_std_cond.clone(), self.encoder.as_ref()) else {
            return;
        };
        let (k, d) = (self.enc_dim, self.cond_dim);
        assert!(
            cond.len() >= rows * d,
            "flat net: cond holds fewer than rows"
        );
        let gw = &mut grad[sr];
        gw.iter_mut().for_each(|g| *g = 0.0);
        let mut e = vec![0.0f32; k];
        for (r, row) in d_ls[..rows * a].chunks_exact(a).enumerate() {
            enc.encode_row(&cond[r * d..(r + 1) * d], &mut e);
            for (j, &dj) in row.iter().enumerate() {
                for (g, &eq) in gw[j * k..(j + 1) * k].iter_mut().zip(&e) {
                    *g += dj * eq;
                }
            }
        }
    }

    /// `[in, h1, h2, out]` of the trunk.
    pub fn sizes(&self) -> [usize; 4] {
        self.sizes
    }

    /// Output width (action dimension of a policy, 1 for a value net).
    pub fn output_dim(&self) -> usize {
        self.sizes[3]
    }

    /// Raw observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Raw conditioning width.
    pub fn cond_dim(&self) -> usize {
        self.cond_dim
    }

    /// Multiply-adds of one forward per row (for throughput figures).
    pub fn forward_macs_per_row(&self) -> usize {
        let [i, a, b, o] = self.sizes;
        i * a + a * b + b * o
    }

    /// Normalizes and encodes `rows` raw rows (`obs (rows, n)`, `cond (rows, d)`) into `out`.
    ///
    /// # Panics
    /// If `obs` or `cond` hold fewer than `rows` rows.
    pub fn prepare(&self, obs: &[f32], cond: &[f32], rows: usize, out: &mut FlatInputs) {
        let n = self.obs_dim;
        let d = self.cond_dim;
        let enc = self.encoder.as_ref();
        let k = enc.map_or(0, FlatEncoder::out_dim);
        assert!(obs.len() >= rows * n, "flat net: obs holds fewer than rows");
        if enc.is_some() {
            assert!(
                cond.len() >= rows * d,
                "flat net: cond holds fewer than rows"
            );
        }
        let in_dim = self.sizes[0];
        out.rows = rows;
        out.u.resize(rows * in_dim, 0.0);
        out.e.resize(if self.film { rows * k } else { 0 }, 0.0);
        for r in 0..rows {
            let ur = &mut out.u[r * in_dim..(r + 1) * in_dim];
            for ((u, &o), (&m, &s)) in ur[..n]
                .iter_mut()
                .zip(&obs[r * n..(r + 1) * n])
                .zip(self.obs_mean.iter().zip(&self.obs_std))
            {
                *u = (o - m) / s;
            }
            if let Some(enc) = enc {
                let z = &cond[r * d..(r + 1) * d];
                if self.concat_cond {
                    enc.encode_row(z, &mut ur[n..]);
                }
                if self.film {
                    enc.encode_row(z, &mut out.e[r * k..(r + 1) * k]);
                }
            }
        }
    }

    /// Forward pass; returns the outputs `(rows, out)` (kept in `ws` for the backward).
    ///
    /// # Shapes
    /// `inp.u: (rows, in)`, `inp.e: (rows, enc)` -> `(rows, out)`
    pub fn forward<'w>(&self, inp: &FlatInputs, ws: &'w mut FlatWorkspace) -> &'w [f32] {
        let rows = inp.rows;
        let modulation = if self.film {
            self.modulation(inp, ws);
            Some(&ws.modulation[..])
        } else {
            None
        };
        self.trunk
            .forward_modulated(&inp.u, rows, modulation, &mut ws.trunk);
        &ws.trunk.y
    }

    /// `[dg | beta] = q G + g` for every row (`q = e` or the MLP generator's last hidden
    /// activation, kept in `ws.gen_act`).
    fn modulation(&self, inp: &FlatInputs, ws: &mut FlatWorkspace) {
        let (g_w, g_b) = self.generator();
        let w2 = g_b.len();
        let rows = inp.rows;
        ws.modulation.resize(rows * w2, 0.0);
        if self.gen_hidden.is_empty() {
            film_generate(&mut ws.modulation, &inp.e, g_w, g_b, self.enc_dim);
            return;
        }
        ws.gen_act.resize_with(self.gen_hidden.len(), Vec::new);
        for (i, l) in self.gen_hidden.iter().enumerate() {
            let (done, rest) = ws.gen_act.split_at_mut(i);
            let q = if i == 0 { &inp.e[..] } else { &done[i - 1][..] };
            let a = &mut rest[0];
            a.resize(rows * l.out_dim, 0.0);
            // (no rows: `matmul_f32` writes nothing)
            let (w, b) = (l.weight(&self.params), l.bias(&self.params));
            matmul_f32(
                rows, l.out_dim, l.in_dim, a, false, q, l.in_dim, 1, w, l.out_dim, 1,
            );
            generator_bias_act(a, b, self.gen_activation);
        }
        let u = self.gen_hidden.last().map_or(self.enc_dim, |l| l.out_dim);
        let q = &ws.gen_act[self.gen_hidden.len() - 1];
        // The output layer (`u x 2 h1` per row, the generator's largest product), by row blocks
        // on the rayon pool.
        ws.modulation
            .par_chunks_mut(CHUNK_ROWS * w2)
            .zip(q.par_chunks(CHUNK_ROWS * u))
            .for_each(|(m, q)| {
                let n = m.len() / w2;
                matmul_f32(n, w2, u, m, false, q, u, 1, g_w, w2, 1);
                for row in m.chunks_exact_mut(w2) {
                    row.iter_mut().zip(g_b).for_each(|(v, &c)| *v += c);
                }
            });
    }

    /// The generator's packed `(G (u, 2 h1), g (2 h1))`, `u` its input width.
    fn generator(&self) -> (&[f32], &[f32]) {
        let start = self.gen_out;
        let w2 = 2 * self.sizes[1];
        let u = self.gen_hidden.last().map_or(self.enc_dim, |l| l.out_dim);
        let g_w = &self.params[start..start + u * w2];
        let g_b = &self.params[start + u * w2..start + u * w2 + w2];
        (g_w, g_b)
    }

    /// The generator's backward from `ws.trunk.d_modulation` into `grad` (its ranges
    /// overwritten): `dG = q^T dm`, `dg = sum_r dm`, and through each hidden layer `i` from the
    /// last, `dz = da_i * s'(a_i)`, `dV_i = a_{i-1}^T dz`, `dc_i = sum_r dz`,
    /// `da_{i-1} = dz V_i^T`. Partial sums run in fixed row blocks and are added in block order,
    /// so the bits do not depend on the number of threads.
    fn generator_backward(&self, inp: &FlatInputs, ws: &mut FlatWorkspace, grad: &mut [f32]) {
        let w2 = 2 * self.sizes[1];
        let start = self.gen_out;
        if self.gen_hidden.is_empty() {
            let k = self.enc_dim;
            let (d_w, rest) = grad[start..].split_at_mut(k * w2);
            film_generator_backward(d_w, &mut rest[..w2], &ws.trunk.d_modulation, &inp.e, k);
            return;
        }
        let rows = inp.rows;
        let (g_w, _) = self.generator();
        let u = self.gen_hidden.last().map_or(self.enc_dim, |l| l.out_dim);
        let last = self.gen_hidden.len() - 1;
        let dm = &ws.trunk.d_modulation[..rows * w2];
        let q = &ws.gen_act[last][..rows * u];
        let blocks = rows.div_ceil(CHUNK_ROWS);
        ws.gen_partial
            .resize_with(blocks, || (Vec::new(), Vec::new()));
        ws.gen_d.resize(rows * u, 0.0);
        ws.gen_partial[..blocks]
            .par_iter_mut()
            .zip(dm.par_chunks(CHUNK_ROWS * w2))
            .zip(q.par_chunks(CHUNK_ROWS * u))
            .zip(ws.gen_d.par_chunks_mut(CHUNK_ROWS * u))
            .for_each(|((((pw, pb), dm), q), dq)| {
                let n = dm.len() / w2;
                pw.resize(u * w2, 0.0);
                // dG (u, 2 h1) = q^T dm
                matmul_f32(u, w2, n, pw, false, q, 1, u, dm, w2, 1);
                pb.clear();
                pb.resize(w2, 0.0);
                for row in dm.chunks_exact(w2) {
                    pb.iter_mut().zip(row).for_each(|(s, &v)| *s += v);
                }
                // dq (n, u) = dm G^T
                matmul_f32(n, u, w2, dq, false, dm, w2, 1, g_w, 1, w2);
            });
        {
            let (d_w, rest) = grad[start..].split_at_mut(u * w2);
            let d_b = &mut rest[..w2];
            d_w.iter_mut().for_each(|v| *v = 0.0);
            d_b.iter_mut().for_each(|v| *v = 0.0);
            for (pw, pb) in &ws.gen_partial[..blocks] {
                d_w.iter_mut().zip(pw).for_each(|(s, &v)| *s += v);
                d_b.iter_mut().zip(pb).for_each(|(s, &v)| *s += v);
            }
        }
        let act = self.gen_activation;
        for i in (0..=last).rev() {
            let l = self.gen_hidden[i];
            let a = &ws.gen_act[i][..rows * l.out_dim];
            // dz = da * s'(a), in place
            for (d, &y) in ws.gen_d.iter_mut().zip(a) {
                *d *= activation_grad_from_output(act, y);
            }
            let q = if i == 0 {
                &inp.e[..]
            } else {
                &ws.gen_act[i - 1][..]
            };
            let (d_w, rest) = grad[l.offset..].split_at_mut(l.in_dim * l.out_dim);
            let d_b = &mut rest[..l.out_dim];
            // (no rows: `matmul_f32` zeroes `d_w`)
            matmul_f32(
                l.in_dim, l.out_dim, rows, d_w, false, q, 1, l.in_dim, &ws.gen_d, l.out_dim, 1,
            );
            d_b.iter_mut().for_each(|v| *v = 0.0);
            for row in ws.gen_d.chunks_exact(l.out_dim) {
                d_b.iter_mut().zip(row).for_each(|(s, &v)| *s += v);
            }
            if i > 0 {
                ws.gen_d_next.resize(rows * l.in_dim, 0.0);
                let w = l.weight(&self.params);
                matmul_f32(
                    rows,
                    l.in_dim,
                    l.out_dim,
                    &mut ws.gen_d_next,
                    false,
                    &ws.gen_d,
                    l.out_dim,
                    1,
                    w,
                    1,
                    l.out_dim,
                );
                std::mem::swap(&mut ws.gen_d, &mut ws.gen_d_next);
            }
        }
    }

    /// Backward pass of the last [`FlatNet::forward`] on the same `inp`, given `dy = dL/dy`
    /// `(rows, out)`; overwrites `grad` (the packed layout, [`FlatNet::params`]'s length) with
    /// `dL/dparams`, except its `log_std` ranges (`log_std`, `log_std_cond`), which are left as
    /// they were ([`FlatNet::log_std_backward`] fills them).
    ///
    /// # Panics
    /// If `grad` is not as long as the packed parameters, or `ws` does not hold the forward of
    /// `inp`.
    pub fn backward(&self, inp: &FlatInputs, dy: &[f32], ws: &mut FlatWorkspace, grad: &mut [f32]) {
        assert_eq!(grad.len(), self.params.len(), "flat net: gradient length");
        let rows = inp.rows;
        let modulation = self.film.then_some(&ws.modulation[..]);
        self.trunk
            .backward_modulated(&inp.u, rows, modulation, dy, &mut ws.trunk, &mut ws.grads);
        let mut off = 0;
        for k in 0..3 {
            for src in [&ws.grads.w[k], &ws.grads.b[k]] {
                grad[off..off + src.len()].copy_from_slice(src);
                off += src.len();
            }
        }
        debug_assert!(
            !self.film || self.gen_hidden.first().map_or(self.gen_out, |l| l.offset) == off
        );
        if self.film {
            self.generator_backward(inp, ws, grad);
        }
    }

    /// Copies the packed parameters into the candle variables of the same names (`vars` as
    /// `named_vars()` lists them). Errors if a segment has no variable of its name and shape.
    pub fn write_to_vars(&self, vars: &[(String, Var)]) -> Result<()> {
        for seg in &self.segments {
            let Some((_, var)) = vars.iter().find(|(n, _)| *n == seg.name) else {
                candle_core::bail!("flat net: no variable named {}", seg.name);
            };
            if var.dims() != seg.var_dims.as_slice() {
                candle_core::bail!(
                    "flat net: variable {} is {:?}, the packed copy {:?}",
                    seg.name,
                    var.dims(),
                    seg.var_dims
                );
            }
            let mut data = vec![0.0f32; seg.len()];
            seg.packed_to_var(&self.params[seg.range()], &mut data);
            var.set(&Tensor::from_vec(
                data,
                seg.var_dims.as_slice(),
                var.device(),
            )?)?;
        }
        Ok(())
    }
}

crate::kernels::simd::wide_fn! {
    /// `a[r] = s(a[r] + c)` for every row of `a` (`c.len()` wide): an MLP generator's hidden
    /// layer after its product (tanh: [`deploy::math::tanh`], the deployment forward's).
    fn generator_bias_act(a: &mut [f32], c: &[f32], act: Activation) {
        for row in a.chunks_exact_mut(c.len().max(1)) {
            match act {
                Activation::Tanh => {
                    for (v, &b) in row.iter_mut().zip(c) {
                        *v = deploy::math::tanh(*v + b);
                    }
                }
                other => {
                    for (v, &b) in row.iter_mut().zip(c) {
                        *v = other.apply(*v + b);
                    }
                }
            }
        }
    }
}

/// `s'(x)` of an activation, read off its output `y = s(x)`: 1 or 0 / the slope by the sign
/// of `y` for (leaky) ReLU, `1 - y^2` for tanh.
fn activation_grad_from_output(act: Activation, y: f32) -> f32 {
    match act {
        Activation::Relu => f32::from(y > 0.0),
        Activation::LeakyRelu { negative_slope } => {
            if y > 0.0 {
                1.0
            } else {
                negative_slope
            }
        }
        Activation::Tanh => 1.0 - y * y,
        Activation::Identity => 1.0,
    }
}

crate::kernels::simd::wide_fn! {
    /// The linear FiLM generator for every row: `out[r] = g + sum_j e[r, j] G[j]`, `e` (`(rows,
    /// k)`), `G` (`(k, 2 h1)`), `g` and every row of `out` `2 h1` wide. Codes `e[r, j] = 0`
    /// (one-hot) are skipped.
    fn film_generate(out: &mut [f32], e: &[f32], g_w: &[f32], g_b: &[f32], k: usize) {
        let w2 = g_b.len();
        for (row, e) in out.chunks_exact_mut(w2).zip(e.chunks_exact(k.max(1))) {
            row.copy_from_slice(g_b);
            for (j, &ej) in e.iter().enumerate().take(k) {
                if ej != 0.0 {
                    for (r, &gw) in row.iter_mut().zip(&g_w[j * w2..(j + 1) * w2]) {
                        *r += ej * gw;
                    }
                }
            }
        }
    }
}

crate::kernels::simd::wide_fn! {
    /// The backward of [`film_generate`] given `dm = dL/d[dg | beta]`: `dL/dg = sum_r dm[r]`
    /// into `d_b`, `dL/dG[j] = sum_r e[r, j] dm[r]` into `d_w` (both overwritten), summed in
    /// row order.
    fn film_generator_backward(d_w: &mut [f32], d_b: &mut [f32], dm: &[f32], e: &[f32], k: usize) {
        let w2 = d_b.len();
        d_w.iter_mut().for_each(|v| *v = 0.0);
        d_b.iter_mut().for_each(|v| *v = 0.0);
        for (dm, e) in dm.chunks_exact(w2).zip(e.chunks_exact(k.max(1))) {
            for (s, &v) in d_b.iter_mut().zip(dm) {
                *s += v;
            }
            for (j, &ej) in e.iter().enumerate().take(k) {
                if ej != 0.0 {
                    for (s, &v) in d_w[j * w2..(j + 1) * w2].iter_mut().zip(dm) {
                        *s += ej * v;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_transpose_round_trip() {
        let seg = ParamSegment {
            name: "w".into(),
            offset: 0,
            var_dims: vec![2, 3],
            transposed: true,
        };
        let var = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let mut packed = [0.0; 6];
        seg.var_to_packed(&var, &mut packed);
        // (2, 3) row-major -> its transpose (3, 2) row-major.
        assert_eq!(packed, [1.0, 4.0, 2.0, 5.0, 3.0, 6.0]);
        let mut back = [0.0; 6];
        seg.packed_to_var(&packed, &mut back);
        assert_eq!(back, var);
    }

    #[test]
    fn gather_copies_rows() {
        let src = FlatInputs {
            u: vec![0.0, 1.0, 10.0, 11.0, 20.0, 21.0],
            e: vec![0.5, 1.5, 2.5],
            rows: 3,
        };
        let mut dst = FlatInputs::default();
        dst.gather(&src, &[2, 0]);
        assert_eq!(dst.rows, 2);
        assert_eq!(dst.u, vec![20.0, 21.0, 0.0, 1.0]);
        assert_eq!(dst.e, vec![2.5, 0.5]);
    }
}
