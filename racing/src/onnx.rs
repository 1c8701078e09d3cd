//! ONNX export of a policy file: one graph that computes what `ucnc_deploy`'s checked
//! [`act`](deploy::Policy::act) computes, for Python and C++ stacks that run ONNX models.
//!
//! The graph (opset [`OPSET`], common ops only: `Sub`, `Div`, `Mul`, `Add`, `Max`, `Min`,
//! `Gemm`, `LeakyRelu` / `Relu` / `Tanh`, `Concat`, `Clip`; `Log` and `Where` for a
//! log-warped knob; `Floor`, `MatMul`, `Equal` and `Cast` for the one-hot `-d` encodings;
//! `Reshape` and `ReduceSum` for `multihead-d`):
//!
//! - inputs `obs` float32 `[N, obs_dim]`, the raw (un-normalized) observations, and `cond`
//!   float32 `[N, cond_dim]`, the raw knob values in physical units (present, and ignored,
//!   for `fixed`), with a dynamic batch dimension `N`;
//! - output `action` float32 `[N, action_dim]`: the deterministic mean action, the knobs
//!   first clamped into their trained ranges (the default [`deploy::OutOfRange::Clamp`]),
//!   then the normalizer, the conditioning encoding and the network of the crate docs of
//!   `ucnc-deploy`, and the result clamped to [`deploy::DEFAULT_ACTION_BOUNDS`] (`[-1, 1]`).
//!
//! Unlike `act`, the graph does not check its inputs: a NaN or infinite input gives whatever
//! the ops make of it instead of an error. Every architecture of the deploy crate is covered.
//!
//! The protobuf is written here by hand (the few `onnx.proto` messages the graph needs); the
//! model's `metadata_props` hold the policy's `config` JSON under `ucnc.config`.

use crate::RacingError;
use std::collections::HashMap;
use std::path::Path;

use deploy::{Activation, Architecture, GeneratorConfig, PolicyConfig, Warp};

/// The ONNX opset the graph is written for.
pub const OPSET: i64 = 13;
/// The ONNX IR version of the model (opset 13 needs IR 7 or later).
pub const IR_VERSION: i64 = 8;
/// Names of the graph's inputs and output.
pub const INPUT_OBS: &str = "obs";
/// See [`INPUT_OBS`].
pub const INPUT_COND: &str = "cond";
/// See [`INPUT_OBS`].
pub const OUTPUT_ACTION: &str = "action";

/// A summary of an exported policy.
#[derive(Debug, Clone, PartialEq)]
pub struct Exported {
    /// The architecture.
    pub architecture: Architecture,
    /// Observation length.
    pub obs_dim: usize,
    /// Number of knobs (columns of `cond`).
    pub cond_dim: usize,
    /// Action length.
    pub action_dim: usize,
    /// Size of the model in bytes.
    pub bytes: usize,
}

/// The ONNX model bytes for the policy file `policy_file`, and its summary. The file is
/// checked as `ucnc_deploy::Policy::from_bytes` checks it (format, config, every tensor's
/// shape and finiteness) before anything is built.
pub fn export_policy(policy_file: &Path) -> Result<(Vec<u8>, Exported), RacingError> {
    let path = policy_file.to_path_buf();
    let bytes =
        std::fs::read(policy_file).map_err(|e| RacingError::io(&path, format!("reading: {e}")))?;
    let checked = deploy::Policy::from_bytes(&bytes).map_err(|source| RacingError::Deploy {
        path: path.clone(),
        source,
    })?;
    let cfg = checked.config().clone();
    let file = policies::load_tensors(policy_file)
        .map_err(|e| RacingError::io(path.clone(), e.to_string()))?;
    let config_json = file.metadata.get("config").cloned().unwrap_or_default();
    let mut tensors: HashMap<String, (Vec<usize>, Vec<f32>)> = HashMap::new();
    for (name, t) in &file.tensors {
        let data = t
            .flatten_all()
            .and_then(|f| f.to_vec1::<f32>())
            .map_err(|e| RacingError::io(path.clone(), format!("tensor `{name}`: {e}")))?;
        tensors.insert(name.clone(), (t.dims().to_vec(), data));
    }
    let get = |name: &str, numel: usize| lookup(&tensors, &path, name, numel);
    let model = build_model(&cfg, &config_json, &get)?;
    let summary = Exported {
        architecture: cfg.architecture,
        obs_dim: cfg.obs_dim,
        cond_dim: cfg.cond_dim(),
        action_dim: cfg.action_dim,
        bytes: model.len(),
    };
    Ok((model, summary))
}

/// The entries of tensor `name`, checked to have `numel` of them.
fn lookup<'t>(
    tensors: &'t HashMap<String, (Vec<usize>, Vec<f32>)>,
    path: &Path,
    name: &str,
    numel: usize,
) -> Result<&'t [f32], RacingError> {
    match tensors.get(name) {
        Some((_, v)) if v.len() == numel => Ok(v),
        Some((shape, _)) => Err(RacingError::io(
            path.to_path_buf(),
            format!("tensor `{name}` has shape {shape:?}, expected {numel} values"),
        )),
        None => Err(RacingError::io(
            path.to_path_buf(),
            format!("tensor `{name}` is missing"),
        )),
    }
}

/// [`export_policy`], then writes the model to `onnx_file` atomically
/// ([`policies::write_atomic`]).
pub fn export_to_file(policy_file: &Path, onnx_file: &Path) -> Result<Exported, RacingError> {
    let (model, summary) = export_policy(policy_file)?;
    policies::write_atomic(onnx_file, &model)
        .map_err(|e| RacingError::io(onnx_file, format!("writing: {e}")))?;
    Ok(summary)
}

// ---------------------------------------------------------------------------------------------
// The graph

type Getter<'a> = dyn Fn(&str, usize) -> Result<&'a [f32], RacingError> + 'a;

/// Builds the model for a checked config, reading tensors through `get(name, numel)`.
fn build_model<'a>(
    cfg: &PolicyConfig,
    config_json: &str,
    get: &Getter<'a>,
) -> Result<Vec<u8>, RacingError> {
    let arch = cfg.architecture;
    let (n, w, a, d) = (cfg.obs_dim, cfg.hidden, cfg.action_dim, cfg.cond_dim());
    let c = cfg.encoded_cond_dim();
    let mut g = Graph::default();

    // 1. the normalizer
    let mean = g.init_f32("obs_norm.mean", &[n], get(deploy::OBS_NORM_MEAN, n)?);
    let std = g.init_f32("obs_norm.std", &[n], get(deploy::OBS_NORM_STD, n)?);
    let centered = g.node("Sub", &[INPUT_OBS, &mean], &[]);
    let x = g.node("Div", &[&centered, &std], &[]);

    // 2. the knobs clamped into their ranges, warped, encoded
    let ranges = &cfg.conditioning.ranges;
    let mut enc: Option<String> = None;
    let mut bins_k: Option<String> = None;
    if arch.uses_conditioning() {
        let lo: Vec<f32> = ranges.iter().map(|r| r.lo).collect();
        let hi: Vec<f32> = ranges.iter().map(|r| r.hi).collect();
        let lo_t = g.init_f32("knob.lo", &[d], &lo);
        let hi_t = g.init_f32("knob.hi", &[d], &hi);
        let above = g.node("Max", &[INPUT_COND, &lo_t], &[]);
        let z = g.node("Min", &[&above, &hi_t], &[]);
        let wz = if ranges.iter().any(|r| matches!(r.warp, Warp::Log { .. })) {
            // w(z) = ln(max(z - shift, (lo - shift) / 100)) for the log knobs, z for the others
            let mut shift = vec![0f32; d];
            let mut floor = vec![1f32; d];
            let mut is_log = vec![false; d];
            for (i, r) in ranges.iter().enumerate() {
                if let Warp::Log { shift: s } = r.warp {
                    shift[i] = s;
                    floor[i] = (r.lo - s) * 0.01;
                    is_log[i] = true;
                }
            }
            let shift_t = g.init_f32("knob.warp_shift", &[d], &shift);
            let floor_t = g.init_f32("knob.warp_floor", &[d], &floor);
            let mask_t = g.init_bool("knob.warp_is_log", &[d], &is_log);
            let shifted = g.node("Sub", &[&z, &shift_t], &[]);
            let floored = g.node("Max", &[&shifted, &floor_t], &[]);
            let logged = g.node("Log", &[&floored], &[]);
            g.node("Where", &[&mask_t, &logged, &z], &[])
        } else {
            z
        };
        // warped ends, as the deploy crate computes them
        let ends: Vec<(f32, f32)> = ranges
            .iter()
            .map(|r| (r.warped(r.lo), r.warped(r.hi)))
            .collect();
        if arch.is_discrete() {
            let bins = &cfg.conditioning.bins;
            // t = (w(z) - w(lo)) / (w(hi) - w(lo)) * K, bin = min(floor(t), K - 1), >= 0
            let (wlo, span): (Vec<f32>, Vec<f32>) = ranges
                .iter()
                .zip(&ends)
                .map(|(r, &(l, h))| match r.warp {
                    Warp::Linear => (r.lo, r.hi - r.lo),
                    Warp::Log { .. } => (l, h - l),
                })
                .unzip();
            let k_f: Vec<f32> = bins.iter().map(|&k| k as f32).collect();
            let k_last: Vec<f32> = bins.iter().map(|&k| (k - 1) as f32).collect();
            let wlo_t = g.init_f32("knob.bin_lo", &[d], &wlo);
            let span_t = g.init_f32("knob.bin_span", &[d], &span);
            let k_t = g.init_f32("knob.bins", &[d], &k_f);
            let k_last_t = g.init_f32("knob.last_bin", &[d], &k_last);
            let zero_t = g.init_f32("zero", &[], &[0.0]);
            let from_lo = g.node("Sub", &[&wz, &wlo_t], &[]);
            let frac = g.node("Div", &[&from_lo, &span_t], &[]);
            let t = g.node("Mul", &[&frac, &k_t], &[]);
            let fl = g.node("Floor", &[&t], &[]);
            let nonneg = g.node("Max", &[&fl, &zero_t], &[]);
            let k = g.node("Min", &[&nonneg, &k_last_t], &[]);
            // one-hot: each knob's bin copied onto its K_i columns, compared with 0..K_i
            let total: usize = bins.iter().sum();
            let mut select = vec![0f32; d * total];
            let mut index = Vec::with_capacity(total);
            let mut base = 0;
            for (i, &ki) in bins.iter().enumerate() {
                for j in 0..ki {
                    select[i * total + base + j] = 1.0;
                    index.push(j as f32);
                }
                base += ki;
            }
            let select_t = g.init_f32("knob.onehot_select", &[d, total], &select);
            let index_t = g.init_f32("knob.onehot_index", &[total], &index);
            let spread = g.node("MatMul", &[&k, &select_t], &[]);
            let hot = g.node("Equal", &[&spread, &index_t], &[]);
            enc = Some(g.node("Cast", &[&hot], &[Attr::Int("to", DTYPE_FLOAT)]));
            bins_k = Some(k);
        } else {
            let (scale, offset): (Vec<f32>, Vec<f32>) = ends
                .iter()
                .map(|&(lo, hi)| {
                    let s = 2.0 / (hi - lo);
                    (s, -lo * s - 1.0)
                })
                .unzip();
            let scale_t = g.init_f32("knob.scale", &[d], &scale);
            let offset_t = g.init_f32("knob.offset", &[d], &offset);
            let scaled = g.node("Mul", &[&wz, &scale_t], &[]);
            enc = Some(g.node("Add", &[&scaled, &offset_t], &[]));
        }
    }

    // 3. the network
    let act = cfg.activation;
    let input = match (&enc, arch.concatenates_conditioning()) {
        (Some(e), true) => g.node("Concat", &[&x, e], &[Attr::Int("axis", 1)]),
        _ => x,
    };
    let in1 = n + if arch.concatenates_conditioning() {
        c
    } else {
        0
    };
    let pre1 = g.dense("fc1", w, in1, &input, get)?;
    let mut h1 = g.activation(act, &pre1);
    if arch.has_film() {
        let e = enc
            .clone()
            .expect("film architectures use the conditioning");
        let mut src = e;
        let mut in_dim = c;
        if let GeneratorConfig::Mlp {
            hidden: u,
            hidden_layers,
            activation,
        } = cfg.film_generator
        {
            for i in 0..hidden_layers {
                let pre = g.dense(&format!("film.generator.hidden{i}"), u, in_dim, &src, get)?;
                src = g.activation(activation, &pre);
                in_dim = u;
            }
        }
        // film.generator.out (2w, in): rows [0, w) the scale, [w, 2w) the shift
        let weight = get("film.generator.out.weight", 2 * w * in_dim)?;
        let bias = get("film.generator.out.bias", 2 * w)?;
        let (wg, wb) = weight.split_at(w * in_dim);
        let (bg, bb) = bias.split_at(w);
        let gamma_w = g.init_f32("film.generator.out.weight.gamma", &[w, in_dim], wg);
        let gamma_b = g.init_f32("film.generator.out.bias.gamma", &[w], bg);
        let beta_w = g.init_f32("film.generator.out.weight.beta", &[w, in_dim], wb);
        let beta_b = g.init_f32("film.generator.out.bias.beta", &[w], bb);
        let gamma = g.gemm(&src, &gamma_w, &gamma_b);
        let beta = g.gemm(&src, &beta_w, &beta_b);
        let one = g.init_f32("one", &[], &[1.0]);
        let gamma1 = g.node("Add", &[&gamma, &one], &[]);
        let scaled = g.node("Mul", &[&h1, &gamma1], &[]);
        h1 = g.node("Add", &[&scaled, &beta], &[]);
    }
    let pre2 = g.dense("fc2", w, w, &h1, get)?;
    let h2 = g.activation(act, &pre2);
    let mean_action = if arch == Architecture::MultiheadD {
        let heads = cfg.heads();
        let bins = &cfg.conditioning.bins;
        let k = bins_k.clone().expect("multihead-d bins the knobs");
        // every head at once, (N, H * a) -> (N, H, a), then the joint bin's head kept
        let hw = g.init_f32(
            "heads.weight",
            &[heads * a, w],
            get("heads.weight", heads * a * w)?,
        );
        let hb = g.init_f32("heads.bias", &[heads * a], get("heads.bias", heads * a)?);
        let all = g.gemm(&h2, &hw, &hb);
        let shape3 = g.init_i64("heads.shape", &[3], &[-1, heads as i64, a as i64]);
        let all3 = g.node("Reshape", &[&all, &shape3], &[]);
        // j = sum_i k_i * prod_{i' > i} K_i'
        let mut stride = vec![0f32; d];
        let mut acc = 1usize;
        for i in (0..d).rev() {
            stride[i] = acc as f32;
            acc *= bins[i];
        }
        let stride_t = g.init_f32("heads.stride", &[d, 1], &stride);
        let j = g.node("MatMul", &[&k, &stride_t], &[]);
        let ids: Vec<f32> = (0..heads).map(|h| h as f32).collect();
        let ids_t = g.init_f32("heads.index", &[heads], &ids);
        let is_head = g.node("Equal", &[&j, &ids_t], &[]);
        let mask = g.node("Cast", &[&is_head], &[Attr::Int("to", DTYPE_FLOAT)]);
        let mshape = g.init_i64("heads.mask_shape", &[3], &[-1, heads as i64, 1]);
        let mask3 = g.node("Reshape", &[&mask, &mshape], &[]);
        let picked = g.node("Mul", &[&all3, &mask3], &[]);
        let axes = g.init_i64("heads.axes", &[1], &[1]);
        g.node("ReduceSum", &[&picked, &axes], &[Attr::Int("keepdims", 0)])
    } else {
        g.dense("out", a, w, &h2, get)?
    };

    // 4. the clamp to the action bounds
    let (blo, bhi) = deploy::DEFAULT_ACTION_BOUNDS;
    let blo_t = g.init_f32("action.lo", &[], &[blo]);
    let bhi_t = g.init_f32("action.hi", &[], &[bhi]);
    g.node_to("Clip", &[&mean_action, &blo_t, &bhi_t], &[], OUTPUT_ACTION);

    let graph = g.finish(&format!("ucnc {arch} policy"), n, d, a);
    let mut model = Proto::default();
    model.int(1, IR_VERSION);
    model.string(2, "ucnc-racing-cli");
    model.string(3, env!("CARGO_PKG_VERSION"));
    model.string(
        6,
        &format!(
            "ucnc {arch} policy: action = clip(mean(obs, clamp(cond, trained ranges)), {blo}, {bhi})"
        ),
    );
    model.msg(7, &graph);
    let mut opset = Proto::default();
    opset.string(1, "");
    opset.int(2, OPSET);
    model.msg(8, &opset);
    for (key, value) in [
        ("ucnc.architecture", arch.name().to_string()),
        ("ucnc.config", config_json.to_string()),
    ] {
        let mut kv = Proto::default();
        kv.string(1, key);
        kv.string(2, &value);
        model.msg(14, &kv);
    }
    Ok(model.0)
}

const DTYPE_FLOAT: i64 = 1;
const DTYPE_INT64: i64 = 7;
const DTYPE_BOOL: i64 = 9;

enum Attr<'s> {
    Int(&'s str, i64),
    Float(&'s str, f32),
}

#[derive(Default)]
struct Graph {
    nodes: Vec<Proto>,
    initializers: Vec<Proto>,
    count: usize,
}

impl Graph {
    fn tensor(name: &str, dims: &[usize], dtype: i64, raw: Vec<u8>) -> Proto {
        let mut t = Proto::default();
        for &dim in dims {
            t.int(1, dim as i64);
        }
        t.int(2, dtype);
        t.string(8, name);
        t.bytes(9, &raw);
        t
    }

    fn init_f32(&mut self, name: &str, dims: &[usize], data: &[f32]) -> String {
        let raw = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.initializers
            .push(Self::tensor(name, dims, DTYPE_FLOAT, raw));
        name.to_string()
    }

    fn init_i64(&mut self, name: &str, dims: &[usize], data: &[i64]) -> String {
        let raw = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.initializers
            .push(Self::tensor(name, dims, DTYPE_INT64, raw));
        name.to_string()
    }

    fn init_bool(&mut self, name: &str, dims: &[usize], data: &[bool]) -> String {
        let raw = data.iter().map(|&b| b as u8).collect();
        self.initializers
            .push(Self::tensor(name, dims, DTYPE_BOOL, raw));
        name.to_string()
    }

    /// A node with one output, named after its op and position; returns the output's name.
    fn node(&mut self, op: &str, inputs: &[&str], attrs: &[Attr<'_>]) -> String {
        let out = format!("{}_{}", op.to_lowercase(), self.count);
        self.node_to(op, inputs, attrs, &out);
        out
    }

    fn node_to(&mut self, op: &str, inputs: &[&str], attrs: &[Attr<'_>], out: &str) {
        let mut p = Proto::default();
        for i in inputs {
            p.string(1, i);
        }
        p.string(2, out);
        p.string(3, &format!("n{}_{op}", self.count));
        p.string(4, op);
        for attr in attrs {
            let mut a = Proto::default();
            match *attr {
                Attr::Int(name, v) => {
                    a.string(1, name);
                    a.int(3, v);
                    a.int(20, 2);
                }
                Attr::Float(name, v) => {
                    a.string(1, name);
                    a.float(2, v);
                    a.int(20, 1);
                }
            }
            p.msg(5, &a);
        }
        self.count += 1;
        self.nodes.push(p);
    }

    /// `Gemm(x, weight (out, in), bias (out,))` with `transB = 1`: `x @ weight^T + bias`.
    fn gemm(&mut self, x: &str, weight: &str, bias: &str) -> String {
        self.node("Gemm", &[x, weight, bias], &[Attr::Int("transB", 1)])
    }

    /// The linear layer `prefix` (`prefix.weight (n_out, n_in)`, `prefix.bias (n_out,)`).
    fn dense<'a>(
        &mut self,
        prefix: &str,
        n_out: usize,
        n_in: usize,
        x: &str,
        get: &Getter<'a>,
    ) -> Result<String, RacingError> {
        let wname = format!("{prefix}.weight");
        let bname = format!("{prefix}.bias");
        let wt = self.init_f32(&wname, &[n_out, n_in], get(&wname, n_out * n_in)?);
        let bt = self.init_f32(&bname, &[n_out], get(&bname, n_out)?);
        Ok(self.gemm(x, &wt, &bt))
    }

    fn activation(&mut self, act: Activation, x: &str) -> String {
        match act {
            Activation::Relu => self.node("Relu", &[x], &[]),
            // max(x, s x) with s in [0, 1] is LeakyRelu's x >= 0 ? x : s x
            Activation::LeakyRelu { negative_slope } => {
                self.node("LeakyRelu", &[x], &[Attr::Float("alpha", negative_slope)])
            }
            Activation::Tanh => self.node("Tanh", &[x], &[]),
            Activation::Identity => x.to_string(),
        }
    }

    fn finish(self, name: &str, n: usize, d: usize, a: usize) -> Proto {
        let mut g = Proto::default();
        for node in &self.nodes {
            g.msg(1, node);
        }
        g.string(2, name);
        for init in &self.initializers {
            g.msg(5, init);
        }
        g.msg(11, &value_info(INPUT_OBS, n));
        g.msg(11, &value_info(INPUT_COND, d));
        g.msg(12, &value_info(OUTPUT_ACTION, a));
        g
    }
}

/// A float32 `[N, cols]` value with the symbolic batch dimension `N`.
fn value_info(name: &str, cols: usize) -> Proto {
    let mut batch = Proto::default();
    batch.string(2, "N");
    let mut width = Proto::default();
    width.int(1, cols as i64);
    let mut shape = Proto::default();
    shape.msg(1, &batch);
    shape.msg(1, &width);
    let mut tensor = Proto::default();
    tensor.int(1, DTYPE_FLOAT);
    tensor.msg(2, &shape);
    let mut ty = Proto::default();
    ty.msg(1, &tensor);
    let mut v = Proto::default();
    v.string(1, name);
    v.msg(2, &ty);
    v
}

// ---------------------------------------------------------------------------------------------
// Protobuf wire format: the four field kinds the messages above use

#[derive(Default)]
struct Proto(Vec<u8>);

impl Proto {
    fn varint(&mut self, mut v: u64) {
        while v >= 0x80 {
            self.0.push((v as u8) | 0x80);
            v >>= 7;
        }
        self.0.push(v as u8);
    }

    fn key(&mut self, field: u32, wire: u8) {
        self.varint(((field as u64) << 3) | wire as u64);
    }

    /// An `int64` / `int32` / enum field (negative values as ten-byte varints).
    fn int(&mut self, field: u32, v: i64) {
        self.key(field, 0);
        self.varint(v as u64);
    }

    fn float(&mut self, field: u32, v: f32) {
        self.key(field, 5);
        self.0.extend_from_slice(&v.to_le_bytes());
    }

    fn bytes(&mut self, field: u32, b: &[u8]) {
        self.key(field, 2);
        self.varint(b.len() as u64);
        self.0.extend_from_slice(b);
    }

    fn string(&mut self, field: u32, s: &str) {
        self.bytes(field, s.as_bytes());
    }

    fn msg(&mut self, field: u32, m: &Proto) {
        self.bytes(field, &m.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varints_are_protobuf_varints() {
        let mut p = Proto::default();
        p.int(1, 300);
        assert_eq!(p.0, [0x08, 0xac, 0x02]);
        let mut q = Proto::default();
        q.int(2, -1);
        assert_eq!(q.0.len(), 11);
        let mut s = Proto::default();
        s.string(2, "ab");
        assert_eq!(s.0, [0x12, 2, b'a', b'b']);
    }

    #[test]
    fn a_missing_file_is_a_clear_error() {
        let e = export_policy(Path::new("/nonexistent/policy.safetensors")).unwrap_err();
        assert!(
            e.to_string().contains("/nonexistent/policy.safetensors"),
            "{e}"
        );
    }
}
