//! The loaded policy and its forward.

use alloc::borrow::ToOwned;
use alloc::format;
use alloc::string::{String, ToString};
use alloc::vec;
use alloc::vec::Vec;

use crate::config::{Activation, Architecture, CondRange, LogStdMode, PolicyConfig};
use crate::error::{Error, Result};
use crate::kernels::{DenseF32, Kernel};

/// The metadata key of a policy file's recorded observation layout
/// ([`Policy::observation_layout`]).
pub const OBSERVATION_LAYOUT: &str = "observation_layout";

/// Value of the `format` metadata key of a policy file.
pub const FORMAT: &str = "policies/v1";
/// Name of the observation normalizer's mean tensor.
pub const OBS_NORM_MEAN: &str = "obs_norm.mean";
/// Name of the observation normalizer's std tensor.
pub const OBS_NORM_STD: &str = "obs_norm.std";
/// Name of the training distribution's log-std `s (a,)`.
pub const LOG_STD: &str = "log_std";
/// Name of `S (a, enc)` of a conditioned log-std `ln sigma(c) = s + S e(c)`
/// ([`LogStdMode::Conditioned`]).
pub const LOG_STD_COND: &str = "log_std_cond";
/// Action bounds used when none are set: every component clamped to `[-1, 1]` (policy files
/// store no bounds; the networks of this toolkit act in normalized commands).
pub const DEFAULT_ACTION_BOUNDS: (f32, f32) = (-1.0, 1.0);

/// What [`Policy::act`] does with a knob outside its trained range `[lo, hi]`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum OutOfRange {
    /// Use the nearest end of the range (the default): the policy only ever sees knob
    /// values it was trained on.
    #[default]
    Clamp,
    /// Pass the value on: the continuous encoding extrapolates beyond `[-1, 1]` (behaviour
    /// the training never checked); a one-hot encoding puts it in the first or last bin, so
    /// for the `-d` architectures this is the same as `Clamp`.
    Extrapolate,
    /// Return [`Error::KnobOutOfRange`].
    Error,
}

/// The entries of one tensor handed to [`Policy::from_tensors`].
#[derive(Debug, Clone, Copy)]
pub enum TensorData<'a> {
    /// `f32` values, row-major.
    F32(&'a [f32]),
    /// Little-endian `f32` bytes, row-major (a safetensors file's data, any alignment).
    F32Le(&'a [u8]),
}

impl TensorData<'_> {
    fn len(&self) -> usize {
        match self {
            TensorData::F32(v) => v.len(),
            TensorData::F32Le(b) => b.len() / 4,
        }
    }

    /// Entry `i` (in range: checked by the caller).
    #[inline]
    fn get(&self, i: usize) -> f32 {
        match self {
            TensorData::F32(v) => v[i],
            TensorData::F32Le(b) => {
                f32::from_le_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]])
            }
        }
    }
}

/// One named tensor: its name in the file format, its shape and its data.
#[derive(Debug, Clone, Copy)]
pub struct TensorRef<'a> {
    /// The name (e.g. `fc1.weight`).
    pub name: &'a str,
    /// Row-major shape.
    pub shape: &'a [usize],
    /// The entries (`shape`'s product of them).
    pub data: TensorData<'a>,
}

#[derive(Debug, Clone, PartialEq)]
struct Film {
    hidden: Vec<DenseF32>,
    activation: Activation,
    out: DenseF32,
}

/// A policy ready for the robot: a loaded network, its normalizer and encoders, and every
/// buffer the forward needs, allocated once at load time.
///
/// [`Policy::act`] is the checked call for a controller (finite inputs, knobs handled per
/// [`OutOfRange`], actions clamped to the bounds); [`Policy::mean`] is the raw network output,
/// the function training optimized (what `ucnc-policies`' `DeployPolicy::act` returns).
/// Neither allocates. Load with [`Policy::from_bytes`] (a policy file's bytes, e.g. from
/// `include_bytes!`) or [`Policy::from_tensors`] (a config and named tensors).
#[derive(Debug, Clone)]
pub struct Policy {
    cfg: PolicyConfig,
    obs_dim: usize,
    cond_dim: usize,
    action_dim: usize,
    width: usize,
    mean: Vec<f32>,
    std: Vec<f32>,
    /// Continuous encoding `warped(z) * scale + offset`, per knob.
    scale: Vec<f32>,
    offset: Vec<f32>,
    /// One-hot bins per knob (1 for a continuous spec; unused there).
    bins: Vec<usize>,
    fc1: DenseF32,
    film: Option<Film>,
    fc2: DenseF32,
    /// The mean head; `multihead-d` has one per joint bin.
    out: Vec<DenseF32>,
    kernel: Kernel,
    bounds: (f32, f32),
    out_of_range: OutOfRange,
    /// The file's `observation_layout` metadata, if any ([`Policy::observation_layout`]).
    observation_layout: Option<String>,
    // scratch (padded, pads stay zero)
    xin: Vec<f32>,
    enc: Vec<f32>,
    gen_a: Vec<f32>,
    gen_b: Vec<f32>,
    gb: Vec<f32>,
    h1: Vec<f32>,
    h2: Vec<f32>,
    yout: Vec<f32>,
    knob: Vec<f32>,
}

/// The named tensors, looked up by name; every lookup is recorded so that unused tensors can
/// be reported.
struct Tensors<'s, 'a> {
    list: &'s [TensorRef<'a>],
    used: Vec<bool>,
}

impl<'a> Tensors<'_, 'a> {
    fn get(&mut self, name: &str, shape: &[usize]) -> Result<TensorData<'a>> {
        let i = self
            .list
            .iter()
            .position(|t| t.name == name)
            .ok_or_else(|| Error::MissingTensor(name.to_string()))?;
        let t = self.list[i];
        let numel = shape.iter().product::<usize>();
        if t.shape != shape || t.data.len() != numel {
            return Err(Error::TensorShape {
                name: name.to_string(),
                expected: shape.to_vec(),
                found: t.shape.to_vec(),
            });
        }
        if let TensorData::F32Le(b) = t.data {
            if b.len() != 4 * numel {
                return Err(Error::TensorShape {
                    name: name.to_string(),
                    expected: shape.to_vec(),
                    found: t.shape.to_vec(),
                });
            }
        }
        if let Some(index) = (0..numel).find(|&k| !t.data.get(k).is_finite()) {
            return Err(Error::NonFiniteWeight {
                name: name.to_string(),
                index,
                value: t.data.get(index),
            });
        }
        self.used[i] = true;
        Ok(t.data)
    }

    /// `prefix.weight (n_out, n_in)` and `prefix.bias (n_out,)`.
    fn dense(&mut self, prefix: &str, n_out: usize, n_in: usize) -> Result<DenseF32> {
        let w = self.get(&format!("{prefix}.weight"), &[n_out, n_in])?;
        let b = self.get(&format!("{prefix}.bias"), &[n_out])?;
        Ok(DenseF32::from_fn(|k| w.get(k), |r| b.get(r), n_out, n_in))
    }
}

fn length(what: &'static str, expected: usize, got: usize) -> Result<()> {
    if expected != got {
        Err(Error::Length {
            what,
            expected,
            got,
        })
    } else {
        Ok(())
    }
}

impl Policy {
    /// Reads a policy file (`ucnc-policies`' `Policy::save`): safetensors with metadata
    /// `format = "policies/v1"`, `kind = "policy"` and the `config` JSON, every tensor `F32`.
    ///
    /// Errors (never panics) on bytes that are not such a file, a config outside its domain,
    /// a missing, misshapen, extra or non-finite tensor. Allocates the weights (transposed and
    /// padded for the kernels, about the file's size) and the forward's buffers.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let (header_len, meta) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| Error::Format(e.to_string()))?;
        let get = |key: &'static str| -> Result<String> {
            meta.metadata()
                .as_ref()
                .and_then(|m| m.get(key))
                .map(|s| s.to_owned())
                .ok_or_else(|| Error::Metadata {
                    key,
                    reason: "missing".into(),
                })
        };
        let format = get("format")?;
        if format != FORMAT {
            return Err(Error::Metadata {
                key: "format",
                reason: format!("`{format}`, expected `{FORMAT}`"),
            });
        }
        let kind = get("kind")?;
        if kind != "policy" {
            return Err(Error::Metadata {
                key: "kind",
                reason: format!("the file holds a `{kind}`, expected a `policy`"),
            });
        }
        let cfg = PolicyConfig::from_json(&get("config")?)?;
        // `read_metadata` checked that the offsets tile the data exactly; in offset order.
        let data = bytes.get(8 + header_len..).unwrap_or(&[]);
        let names = meta.offset_keys();
        let mut list = Vec::with_capacity(names.len());
        for name in &names {
            let Some(info) = meta.info(name) else {
                return Err(Error::MissingTensor(name.clone()));
            };
            if info.dtype != safetensors::Dtype::F32 {
                return Err(Error::TensorDtype {
                    name: name.clone(),
                    dtype: format!("{:?}", info.dtype),
                });
            }
            let (start, end) = info.data_offsets;
            let Some(raw) = data.get(start..end) else {
                return Err(Error::Format(format!(
                    "tensor `{name}`: data out of bounds"
                )));
            };
            list.push(TensorRef {
                name,
                shape: &info.shape,
                data: TensorData::F32Le(raw),
            });
        }
        let mut p = Self::from_tensors(cfg, &list)?;
        p.observation_layout = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get(OBSERVATION_LAYOUT))
            .cloned();
        Ok(p)
    }

    /// The observation layout the file records (metadata `observation_layout`, JSON
    /// `{"blocks": [{"name", "offset", "size", "frame"}, ...]}` as the training environment
    /// described it), or `None` for a file that records none.
    pub fn observation_layout(&self) -> Option<&str> {
        self.observation_layout.as_deref()
    }

    /// Errors with [`Error::ObservationLayout`], naming the first block that differs, unless
    /// `layout` (the same JSON form, as the caller's sensor pipeline fills the observation)
    /// describes the layout the file records. A file that records none passes: only the
    /// observation length (checked on every call) is known for it.
    pub fn check_observation_layout(&self, layout: &str) -> Result<()> {
        let Some(trained) = &self.observation_layout else {
            return Ok(());
        };
        let parse = |s: &str, whose: &str| -> Result<Vec<serde_json::Value>> {
            let v: serde_json::Value = serde_json::from_str(s).map_err(|e| {
                Error::ObservationLayout(format!("the {whose} layout does not parse: {e}"))
            })?;
            match v.get("blocks").and_then(|b| b.as_array()) {
                Some(b) => Ok(b.clone()),
                None => Err(Error::ObservationLayout(format!(
                    "the {whose} layout has no `blocks` list"
                ))),
            }
        };
        let a = parse(trained, "recorded")?;
        let b = parse(layout, "given")?;
        for i in 0..a.len().max(b.len()) {
            let show = |x: Option<&serde_json::Value>| {
                x.map_or_else(|| "nothing".into(), |v| v.to_string())
            };
            if a.get(i) != b.get(i) {
                return Err(Error::ObservationLayout(format!(
                    "block {i}: the policy was trained on {}, the given layout has {}",
                    show(a.get(i)),
                    show(b.get(i))
                )));
            }
        }
        Ok(())
    }

    /// Builds the policy from its configuration and named tensors (names, shapes and layout
    /// as in a policy file; see the crate docs). `log_std` and, for a conditioned log-std,
    /// `log_std_cond` may be given (their shapes are checked, the mean does not use them);
    /// any other tensor the configuration does not use is an error.
    pub fn from_tensors(cfg: PolicyConfig, tensors: &[TensorRef<'_>]) -> Result<Self> {
        cfg.validate()?;
        let arch = cfg.architecture;
        let (n, w, a, d) = (cfg.obs_dim, cfg.hidden, cfg.action_dim, cfg.cond_dim());
        let c = cfg.encoded_cond_dim();
        let mut t = Tensors {
            list: tensors,
            used: vec![false; tensors.len()],
        };
        let concat = arch.concatenates_conditioning();
        let fc1 = t.dense("fc1", w, n + if concat { c } else { 0 })?;
        let film = if arch.has_film() {
            let (activation, layers) = cfg.film_generator.layers(c, w);
            let mut hidden = layers
                .iter()
                .map(|(name, o, i)| t.dense(&format!("film.generator.{name}"), *o, *i))
                .collect::<Result<Vec<_>>>()?;
            // `layers` ends with the output layer
            let out = hidden
                .pop()
                .ok_or(Error::InvalidSetting("FiLM generator without layers"))?;
            Some(Film {
                hidden,
                activation,
                out,
            })
        } else {
            None
        };
        let fc2 = t.dense("fc2", w, w)?;
        let out = if arch == Architecture::MultiheadD {
            let h = cfg.heads();
            let wt = t.get("heads.weight", &[h, a, w])?;
            let bt = t.get("heads.bias", &[h, a])?;
            (0..h)
                .map(|k| DenseF32::from_fn(|i| wt.get(k * a * w + i), |r| bt.get(k * a + r), a, w))
                .collect()
        } else {
            vec![t.dense("out", a, w)?]
        };
        let mean = t.get(OBS_NORM_MEAN, &[n])?;
        let std = t.get(OBS_NORM_STD, &[n])?;
        let mean: Vec<f32> = (0..n).map(|i| mean.get(i)).collect();
        let std: Vec<f32> = (0..n).map(|i| std.get(i)).collect();
        if std.iter().any(|&s| s <= 0.0) {
            return Err(Error::InvalidConfig(
                "the observation normalizer needs std > 0".into(),
            ));
        }
        if tensors.iter().any(|x| x.name == LOG_STD) {
            t.get(LOG_STD, &[a])?;
        }
        if cfg.log_std == LogStdMode::Conditioned && tensors.iter().any(|x| x.name == LOG_STD_COND)
        {
            t.get(LOG_STD_COND, &[a, c])?;
        }
        if let Some(i) = t.used.iter().position(|u| !u) {
            return Err(Error::UnexpectedTensor(tensors[i].name.to_string()));
        }
        // The continuous encoding, as `ucnc-film`'s `ContinuousEncoder` precomputes it.
        let (scale, offset): (Vec<f32>, Vec<f32>) = cfg
            .conditioning
            .ranges
            .iter()
            .map(CondRange::continuous_affine)
            .unzip();
        let bins = cfg.conditioning.bins_or_ones();
        let gen_pad = film
            .as_ref()
            .and_then(|f| f.hidden.iter().map(|l| l.out_pad()).max())
            .unwrap_or(0);
        let gb_pad = film.as_ref().map(|f| f.out.out_pad()).unwrap_or(0);
        Ok(Self {
            obs_dim: n,
            cond_dim: d,
            action_dim: a,
            width: w,
            mean,
            std,
            scale,
            offset,
            bins,
            xin: vec![0.0; n + if concat { c } else { 0 }],
            h1: vec![0.0; fc1.out_pad()],
            fc1,
            film,
            h2: vec![0.0; fc2.out_pad()],
            fc2,
            yout: vec![0.0; out[0].out_pad()],
            out,
            kernel: Kernel::detect(),
            bounds: DEFAULT_ACTION_BOUNDS,
            out_of_range: OutOfRange::Clamp,
            observation_layout: None,
            enc: vec![0.0; c.max(1)],
            gen_a: vec![0.0; gen_pad],
            gen_b: vec![0.0; gen_pad],
            gb: vec![0.0; gb_pad],
            knob: vec![0.0; d],
            cfg,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    /// The architecture.
    pub fn architecture(&self) -> Architecture {
        self.cfg.architecture
    }

    /// Observation length.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Number of knobs (raw conditioning values).
    pub fn cond_dim(&self) -> usize {
        self.cond_dim
    }

    /// Action length.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// The trained range of each knob.
    pub fn knob_ranges(&self) -> &[CondRange] {
        &self.cfg.conditioning.ranges
    }

    /// The observation normalizer `(mean, std)`, `obs_dim` values each: the network reads
    /// `(obs - mean) / std`.
    pub fn obs_normalizer(&self) -> (&[f32], &[f32]) {
        (&self.mean, &self.std)
    }

    /// The matrix kernel in use: [`Kernel::detect`]'s unless set.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Selects the matrix kernel. Errors with [`Error::InvalidSetting`] if the CPU lacks it
    /// ([`Kernel::is_supported`]).
    pub fn set_kernel(&mut self, kernel: Kernel) -> Result<()> {
        if !kernel.is_supported() {
            return Err(Error::InvalidSetting("kernel not supported by this CPU"));
        }
        self.kernel = kernel;
        Ok(())
    }

    /// The bounds [`Policy::act`] clamps every action component to; default
    /// [`DEFAULT_ACTION_BOUNDS`], `[-1, 1]`.
    pub fn action_bounds(&self) -> (f32, f32) {
        self.bounds
    }

    /// Sets the action bounds (the same for every component). Errors unless both are finite
    /// and `lo <= hi`.
    pub fn set_action_bounds(&mut self, lo: f32, hi: f32) -> Result<()> {
        if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
            return Err(Error::InvalidSetting(
                "action bounds must be finite with lo <= hi",
            ));
        }
        self.bounds = (lo, hi);
        Ok(())
    }

    /// What [`Policy::act`] does with out-of-range knobs (default [`OutOfRange::Clamp`]).
    pub fn out_of_range(&self) -> OutOfRange {
        self.out_of_range
    }

    /// Sets what [`Policy::act`] does with out-of-range knobs.
    pub fn set_out_of_range(&mut self, mode: OutOfRange) {
        self.out_of_range = mode;
    }

    /// The action for one observation and knob row, checked and clamped: the call for a
    /// controller.
    ///
    /// - `obs`: the raw observation, `obs_dim` values; `cond`: the raw knob values in physical
    ///   units, `cond_dim` values (also for `fixed`, which checks but ignores them);
    ///   `action_out`: `action_dim` values.
    /// - Errors, leaving `action_out` unchanged and allocating nothing:
    ///   [`Error::Length`] for a slice of another length; [`Error::NonFiniteInput`] for a NaN
    ///   or infinite observation or knob value; [`Error::KnobOutOfRange`] for a knob outside
    ///   its trained range `[lo, hi]` when [`OutOfRange::Error`] is set;
    ///   [`Error::NonFiniteAction`] if the network's arithmetic overflowed (finite but huge
    ///   inputs). A NaN action is never written.
    /// - A knob outside its trained range is clamped to it by default
    ///   ([`Policy::set_out_of_range`]: clamp, extrapolate or error).
    /// - Each action component is clamped to [`Policy::action_bounds`] (default `[-1, 1]`,
    ///   the file stores none).
    ///
    /// For in-range knobs and outputs inside the bounds this is [`Policy::mean`], bit for bit.
    pub fn act(&mut self, obs: &[f32], cond: &[f32], action_out: &mut [f32]) -> Result<()> {
        length("observation", self.obs_dim, obs.len())?;
        length("conditioning", self.cond_dim, cond.len())?;
        length("action", self.action_dim, action_out.len())?;
        if let Some(index) = obs.iter().position(|x| !x.is_finite()) {
            return Err(Error::NonFiniteInput {
                what: "observation",
                index,
                value: obs[index],
            });
        }
        for (index, (&z, r)) in cond.iter().zip(&self.cfg.conditioning.ranges).enumerate() {
            if !z.is_finite() {
                return Err(Error::NonFiniteInput {
                    what: "conditioning",
                    index,
                    value: z,
                });
            }
            let inside = z >= r.lo && z <= r.hi;
            self.knob[index] = match self.out_of_range {
                _ if inside => z,
                OutOfRange::Clamp => z.clamp(r.lo, r.hi),
                OutOfRange::Extrapolate => z,
                OutOfRange::Error => {
                    return Err(Error::KnobOutOfRange {
                        index,
                        value: z,
                        lo: r.lo,
                        hi: r.hi,
                    })
                }
            };
        }
        let knob = core::mem::take(&mut self.knob);
        self.forward(obs, &knob);
        self.knob = knob;
        let a = self.action_dim;
        if let Some(index) = self.yout[..a].iter().position(|y| !y.is_finite()) {
            return Err(Error::NonFiniteAction { index });
        }
        let (lo, hi) = self.bounds;
        for (o, &y) in action_out.iter_mut().zip(&self.yout[..a]) {
            *o = y.clamp(lo, hi);
        }
        Ok(())
    }

    /// The raw mean action (the network's output, unclamped) for one raw observation and knob
    /// row: the function training optimized, for callers that clip or check themselves.
    ///
    /// Only the lengths are checked ([`Error::Length`]: `obs_dim`, `cond_dim` (not checked
    /// for `fixed`, which ignores its conditioning) and `action_dim`); values are not: a NaN
    /// input gives a NaN action, an out-of-range knob extrapolates (continuous encoding) or
    /// lands in the nearest end bin (one-hot). No allocation.
    pub fn mean(&mut self, obs: &[f32], cond: &[f32], action_out: &mut [f32]) -> Result<()> {
        length("observation", self.obs_dim, obs.len())?;
        length("action", self.action_dim, action_out.len())?;
        if self.cfg.architecture.uses_conditioning() {
            length("conditioning", self.cond_dim, cond.len())?;
        }
        self.forward(obs, cond);
        action_out.copy_from_slice(&self.yout[..self.action_dim]);
        Ok(())
    }

    /// One-hot bin of knob `i` with value `z` ([`CondRange::bin`], as `ucnc-film`'s
    /// `OneHotEncoder::bin`).
    #[inline]
    fn bin(&self, i: usize, z: f32) -> usize {
        self.cfg.conditioning.ranges[i].bin(z, self.bins[i])
    }

    /// The forward into `self.yout` (lengths checked by the caller).
    fn forward(&mut self, obs: &[f32], cond: &[f32]) {
        let arch = self.cfg.architecture;
        let (n, w) = (self.obs_dim, self.width);
        for (((x, &o), &m), &s) in self.xin.iter_mut().zip(obs).zip(&self.mean).zip(&self.std) {
            *x = (o - m) / s;
        }
        let c = if !arch.uses_conditioning() {
            0
        } else if arch.is_discrete() {
            let c: usize = self.bins.iter().sum();
            self.enc[..c].iter_mut().for_each(|e| *e = 0.0);
            let mut base = 0;
            for (i, &z) in cond.iter().enumerate().take(self.cond_dim) {
                let k = self.bin(i, z);
                self.enc[base + k] = 1.0;
                base += self.bins[i];
            }
            c
        } else {
            for (i, (e, &z)) in self.enc.iter_mut().zip(cond).enumerate() {
                *e = self.cfg.conditioning.ranges[i].warped(z) * self.scale[i] + self.offset[i];
            }
            self.cond_dim
        };
        if arch.concatenates_conditioning() {
            self.xin[n..n + c].copy_from_slice(&self.enc[..c]);
        }
        let kernel = self.kernel;
        let act = self.cfg.activation;
        self.fc1.forward(&self.xin, &mut self.h1, kernel);
        act.apply_slice(&mut self.h1[..w]);
        if let Some(f) = &self.film {
            if f.hidden.is_empty() {
                f.out.forward(&self.enc, &mut self.gb, kernel);
            } else {
                let (mut src, mut dst) = (&mut self.gen_a, &mut self.gen_b);
                for (i, l) in f.hidden.iter().enumerate() {
                    let m = l.n_out();
                    if i == 0 {
                        l.forward(&self.enc, dst, kernel);
                    } else {
                        l.forward(src, dst, kernel);
                    }
                    f.activation.apply_slice(&mut dst[..m]);
                    core::mem::swap(&mut src, &mut dst);
                }
                f.out.forward(src, &mut self.gb, kernel);
            }
            for i in 0..w {
                let gamma = self.gb[i] + 1.0;
                self.h1[i] = self.h1[i] * gamma + self.gb[w + i];
            }
        }
        self.fc2.forward(&self.h1, &mut self.h2, kernel);
        act.apply_slice(&mut self.h2[..w]);
        let head = if arch == Architecture::MultiheadD {
            let mut j = 0;
            for (i, &z) in cond.iter().enumerate().take(self.cond_dim) {
                j = j * self.bins[i] + self.bin(i, z);
            }
            j
        } else {
            0
        };
        self.out[head].forward(&self.h2, &mut self.yout, kernel);
    }
}
