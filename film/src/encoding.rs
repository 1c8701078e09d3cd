//! Conditioning encoders: raw user input in physical units -> network input features.
//!
//! Both encoders work on vector conditioning: one declared range `[lo, hi]` per dimension
//! (e.g. max TWR in `[1.6, 4.5]` and viewing offset in `[-45, 45]` deg, docs/DESIGN.md section 5).
//! Each has a candle path (`encode`, batched tensors) and a plain slice path (`encode_row`,
//! no allocation) that give identical values. A range may be read on a log scale
//! ([`Warp`]) for knobs whose effect goes by ratio.

use candle_core::{DType, Result, Tensor};

use crate::error::FilmError;

/// The declared range of one conditioning dimension, in its physical unit, and the scale on
/// which the encoders read it (`lo`, `hi`, [`Warp`]; `ucnc-deploy`'s type, the one definition).
///
/// Serialized as `{"lo": 1.6, "hi": 4.5}` (with `"warp"` when it is not linear);
/// deserialization also accepts the pair `[1.6, 4.5]`.
pub use deploy::CondRange;

/// The scale on which a conditioning dimension is encoded: `w(x) = x` (`Linear`) or
/// `w(x) = ln(x - shift)` (`Log { shift }`, needs `lo > shift`; a value at or below `shift`
/// reads as `shift + (lo - shift) / 100`). `ucnc-deploy`'s type, the one definition.
pub use deploy::Warp;

fn check_cols(x: &Tensor, cols: usize, what: &'static str) -> Result<usize> {
    match x.dims() {
        [b, c] if *c == cols => Ok(*b),
        d => Err(FilmError::Shape {
            what,
            expected: format!("(b, {cols})"),
            got: format!("{d:?}"),
        }
        .into()),
    }
}

/// Continuous encoding: the affine map of each declared range onto `[-1, 1]`.
///
/// `e_i = 2 (x_i - lo_i) / (hi_i - lo_i) - 1`, or with a [`Warp`] `w`,
/// `e_i = 2 (w(x_i) - w(lo_i)) / (w(hi_i) - w(lo_i)) - 1`. Values outside the range are **not**
/// clamped: they extrapolate (e.g. `x = hi + (hi - lo) / 2` gives `e = 2` on a linear scale).
#[derive(Debug, Clone, PartialEq)]
pub struct ContinuousEncoder {
    ranges: Vec<CondRange>,
    scale: Vec<f32>,
    offset: Vec<f32>,
}

impl ContinuousEncoder {
    /// An encoder over `ranges` (one per conditioning dimension; may be empty).
    pub fn new(ranges: &[CondRange]) -> crate::error::Result<Self> {
        for r in ranges {
            r.validate()?;
        }
        let (scale, offset) = ranges.iter().map(CondRange::continuous_affine).unzip();
        Ok(Self {
            ranges: ranges.to_vec(),
            scale,
            offset,
        })
    }

    /// Number of raw conditioning dimensions (= encoded dimensions).
    pub fn in_dim(&self) -> usize {
        self.ranges.len()
    }

    /// Number of encoded features (= `in_dim`).
    pub fn out_dim(&self) -> usize {
        self.ranges.len()
    }

    /// The declared ranges.
    pub fn ranges(&self) -> &[CondRange] {
        &self.ranges
    }

    /// Encodes a batch. Computed as `x * scale + offset` with `scale = 2 / (hi - lo)` and
    /// `offset = -lo * scale - 1` (the same `f32` operations as [`Self::encode_row`]).
    ///
    /// # Shapes
    /// `(b, d) -> (b, d)`
    pub fn encode(&self, x: &Tensor) -> Result<Tensor> {
        let d = self.in_dim();
        let b = check_cols(x, d, "continuous encoder input")?;
        if d == 0 {
            return Ok(x.clone());
        }
        let dev = x.device();
        if self.ranges.iter().any(|r| !r.warp.is_linear()) {
            // row by row, the same operations as `encode_row` (not differentiable)
            let v = x.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            let mut out = vec![0f32; b * d];
            for (o, xr) in out.chunks_exact_mut(d).zip(v.chunks_exact(d)) {
                self.encode_row(xr, o);
            }
            return Tensor::from_vec(out, (b, d), dev)?.to_dtype(x.dtype());
        }
        let s = Tensor::from_slice(&self.scale, (1, d), dev)?.to_dtype(x.dtype())?;
        let o = Tensor::from_slice(&self.offset, (1, d), dev)?.to_dtype(x.dtype())?;
        x.broadcast_mul(&s)?.broadcast_add(&o)
    }

    /// Encodes one row into `out` (both of length `in_dim`). No allocation.
    pub fn encode_row(&self, x: &[f32], out: &mut [f32]) {
        for ((((o, &xi), s), b), r) in out
            .iter_mut()
            .zip(x)
            .zip(&self.scale)
            .zip(&self.offset)
            .zip(&self.ranges)
        {
            *o = r.warped(xi) * s + b;
        }
    }
}

/// One-hot encoding over `K` equal-width bins of each declared range.
///
/// Bin edges of dimension `i`: `e_k = lo + k (hi - lo) / K`, `k = 0..=K`. Bin `k` is
/// `[e_k, e_{k+1})`, the last bin is closed (`x = hi` is in bin `K - 1`). The bin index is
/// `k = clamp(floor((x - lo) / (hi - lo) * K), 0, K - 1)` (with a [`Warp`] `w`, of `w(x)`
/// between `w(lo)` and `w(hi)`: equal bins on the warped scale): values below `lo` fall in the
/// first bin, above `hi` in the last; NaN falls in bin 0. A vector conditioning is encoded
/// as the concatenation of the per-dimension one-hot vectors (width `sum K_i`), and its
/// *joint* bin (for multihead routing) is the mixed-radix index
/// `j = sum_i k_i prod_{i' > i} K_{i'}` (first dimension most significant).
#[derive(Debug, Clone, PartialEq)]
pub struct OneHotEncoder {
    ranges: Vec<CondRange>,
    bins: Vec<usize>,
}

impl OneHotEncoder {
    /// An encoder with `bins[i]` bins over `ranges[i]`.
    pub fn new(ranges: &[CondRange], bins: &[usize]) -> crate::error::Result<Self> {
        if ranges.len() != bins.len() {
            return Err(FilmError::InvalidConfig(format!(
                "{} ranges but {} bin counts",
                ranges.len(),
                bins.len()
            )));
        }
        for r in ranges {
            r.validate()?;
        }
        if bins.contains(&0) {
            return Err(FilmError::InvalidConfig("bin counts must be >= 1".into()));
        }
        Ok(Self {
            ranges: ranges.to_vec(),
            bins: bins.to_vec(),
        })
    }

    /// Number of raw conditioning dimensions.
    pub fn in_dim(&self) -> usize {
        self.ranges.len()
    }

    /// Number of encoded features, `sum K_i`.
    pub fn out_dim(&self) -> usize {
        self.bins.iter().sum()
    }

    /// Number of joint bins, `prod K_i` (the number of heads of a multihead network).
    pub fn num_joint_bins(&self) -> usize {
        self.bins.iter().product()
    }

    /// Bin counts per dimension.
    pub fn bins(&self) -> &[usize] {
        &self.bins
    }

    /// The declared ranges.
    pub fn ranges(&self) -> &[CondRange] {
        &self.ranges
    }

    /// Bin index of value `x` in dimension `dim` (see the type docs for edges;
    /// [`CondRange::bin`]).
    ///
    /// # Panics
    /// If `dim >= in_dim()` (an internal indexing contract, not user input).
    #[inline]
    pub fn bin(&self, dim: usize, x: f32) -> usize {
        self.ranges[dim].bin(x, self.bins[dim])
    }

    /// Joint (mixed-radix) bin index of one raw conditioning row.
    #[inline]
    pub fn joint_bin(&self, x: &[f32]) -> usize {
        let mut j = 0;
        for (d, &xi) in x.iter().enumerate().take(self.in_dim()) {
            j = j * self.bins[d] + self.bin(d, xi);
        }
        j
    }

    /// Encodes one row into `out` (length `out_dim`). No allocation.
    pub fn encode_row(&self, x: &[f32], out: &mut [f32]) {
        out.iter_mut().for_each(|o| *o = 0.0);
        let mut base = 0;
        for (d, &xi) in x.iter().enumerate().take(self.in_dim()) {
            out[base + self.bin(d, xi)] = 1.0;
            base += self.bins[d];
        }
    }

    fn rows(&self, x: &Tensor) -> Result<(usize, Vec<f32>)> {
        let b = check_cols(x, self.in_dim(), "one-hot encoder input")?;
        let v = x.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        Ok((b, v))
    }

    /// Encodes a batch (not differentiable: the output is a constant).
    ///
    /// # Shapes
    /// `(b, d) -> (b, sum K_i)`, same dtype as the input
    pub fn encode(&self, x: &Tensor) -> Result<Tensor> {
        let (b, v) = self.rows(x)?;
        let (d, w) = (self.in_dim(), self.out_dim());
        let mut out = vec![0f32; b * w];
        for r in 0..b {
            self.encode_row(&v[r * d..(r + 1) * d], &mut out[r * w..(r + 1) * w]);
        }
        Tensor::from_vec(out, (b, w), x.device())?.to_dtype(x.dtype())
    }

    /// Joint bin index of each row, as `u32`.
    ///
    /// # Shapes
    /// `(b, d) -> (b,)`
    pub fn joint_bins(&self, x: &Tensor) -> Result<Tensor> {
        let (b, v) = self.rows(x)?;
        let d = self.in_dim();
        let idx: Vec<u32> = (0..b)
            .map(|r| self.joint_bin(&v[r * d..(r + 1) * d]) as u32)
            .collect();
        Tensor::from_vec(idx, b, x.device())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn continuous_maps_range_to_unit_interval() -> Result<()> {
        let e = ContinuousEncoder::new(&[CondRange::new(1.6, 4.5), CondRange::new(-45.0, 45.0)])
            .map_err(candle_core::Error::from)?;
        let x = Tensor::new(
            &[[1.6f32, -45.0], [4.5, 45.0], [3.05, 0.0], [5.95, 90.0]],
            &Device::Cpu,
        )?;
        let y = e.encode(&x)?.to_vec2::<f32>()?;
        let want = [[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [2.0, 2.0]];
        for (r, w) in y.iter().zip(want) {
            for (a, b) in r.iter().zip(w) {
                approx::assert_abs_diff_eq!(*a, b, epsilon = 1e-5);
            }
        }
        let mut row = [0f32; 2];
        e.encode_row(&[3.05, 0.0], &mut row);
        assert_eq!(row.to_vec(), y[2]);
        Ok(())
    }

    /// `Log { shift: 1 }` on [1.6, 4.5]: `w = ln(TWR - 1)`, so the ends map to -1 and +1 and
    /// the TWR whose excess is the geometric mean of the ends' (`1 + sqrt(0.6 * 3.5)`) to 0;
    /// TWR 1.82 (7.6 % of the linear range) lands at `2 ln(0.82 / 0.6) / ln(3.5 / 0.6) - 1`
    /// = -0.6458; with two bins the edge is that geometric mean. Candle and row paths agree,
    /// values at or below the shift are read at `shift + (lo - shift) / 100`.
    #[test]
    fn log_warp_spreads_the_low_end() -> Result<()> {
        let r = CondRange::new(1.6, 4.5).with_warp(Warp::Log { shift: 1.0 });
        let e = ContinuousEncoder::new(&[r]).map_err(candle_core::Error::from)?;
        let mid = 1.0 + (0.6f32 * 3.5).sqrt();
        let x = Tensor::new(
            &[[1.6f32], [4.5], [mid], [1.82], [1.0], [0.5]],
            &Device::Cpu,
        )?;
        let y: Vec<f32> = e.encode(&x)?.flatten_all()?.to_vec1()?;
        let floor = 2.0 * (0.006f32 / 0.6).ln() / (3.5f32 / 0.6).ln() - 1.0;
        let want = [-1.0, 1.0, 0.0, -0.645_75, floor, floor];
        for (a, b) in y.iter().zip(want) {
            approx::assert_abs_diff_eq!(*a, b, epsilon = 2e-4);
        }
        let mut row = [0f32];
        e.encode_row(&[1.82], &mut row);
        assert_eq!(row[0], y[3]);
        let h = OneHotEncoder::new(&[r], &[2]).map_err(candle_core::Error::from)?;
        assert_eq!(h.bin(0, mid - 0.01), 0);
        assert_eq!(h.bin(0, mid + 0.01), 1);
        // linear bins would split at 3.05
        assert_eq!(h.bin(0, 2.9), 1);
        assert!(CondRange::new(1.0, 2.0)
            .with_warp(Warp::Log { shift: 1.0 })
            .validate()
            .is_err());
        // written only when not linear, read back either way
        let j = serde_json::to_string(&r).unwrap();
        assert_eq!(j, r#"{"lo":1.6,"hi":4.5,"warp":{"log":{"shift":1.0}}}"#);
        assert_eq!(serde_json::from_str::<CondRange>(&j).unwrap(), r);
        let lin = CondRange::new(1.6, 4.5);
        assert_eq!(
            serde_json::to_string(&lin).unwrap(),
            r#"{"lo":1.6,"hi":4.5}"#
        );
        Ok(())
    }

    /// Range [0, 1] with K = 4: edges 0, 0.25, 0.5, 0.75, 1.
    #[test]
    fn one_hot_bin_edges() -> Result<()> {
        let e = OneHotEncoder::new(&[CondRange::new(0.0, 1.0)], &[4])
            .map_err(candle_core::Error::from)?;
        // (every edge and the non-finite values: `ucnc-deploy`'s `CondRange::bin` tests)
        let bins: Vec<usize> = [-5.0, 0.2499, 0.25, 0.7499, 1.0, 7.0, f32::NAN]
            .map(|x| e.bin(0, x))
            .to_vec();
        assert_eq!(bins, [0, 0, 1, 2, 3, 3, 0]);
        let t = Tensor::new(&[[0.3f32], [1.0]], &Device::Cpu)?;
        assert_eq!(
            e.encode(&t)?.to_vec2::<f32>()?,
            vec![vec![0.0, 1.0, 0.0, 0.0], vec![0.0, 0.0, 0.0, 1.0]]
        );
        Ok(())
    }

    #[test]
    fn one_hot_vector_and_joint_bins() -> Result<()> {
        let e = OneHotEncoder::new(
            &[CondRange::new(0.0, 1.0), CondRange::new(-1.0, 1.0)],
            &[2, 3],
        )
        .map_err(candle_core::Error::from)?;
        assert_eq!((e.out_dim(), e.num_joint_bins()), (5, 6));
        let t = Tensor::new(&[[0.9f32, -1.0], [0.1, 0.9]], &Device::Cpu)?;
        assert_eq!(
            e.encode(&t)?.to_vec2::<f32>()?,
            vec![vec![0.0, 1.0, 1.0, 0.0, 0.0], vec![1.0, 0.0, 0.0, 0.0, 1.0]]
        );
        // joint = k0 * 3 + k1
        assert_eq!(e.joint_bins(&t)?.to_vec1::<u32>()?, vec![3, 2]);
        Ok(())
    }

    #[test]
    fn bad_inputs_error() {
        assert!(ContinuousEncoder::new(&[CondRange::new(1.0, 1.0)]).is_err());
        assert!(OneHotEncoder::new(&[CondRange::new(0.0, 1.0)], &[0]).is_err());
        assert!(OneHotEncoder::new(&[CondRange::new(0.0, 1.0)], &[2, 2]).is_err());
        let e = OneHotEncoder::new(&[CondRange::new(0.0, 1.0)], &[2]).ok();
        let t = Tensor::zeros((3, 2), DType::F32, &Device::Cpu).ok();
        if let (Some(e), Some(t)) = (e, t) {
            assert!(e.encode(&t).is_err());
        }
    }
}
