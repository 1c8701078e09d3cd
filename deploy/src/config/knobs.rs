//! The knobs: the trained range of each conditioning dimension, the scale it is read on, the
//! one-hot bins, and the two encodings computed from them.

use alloc::format;
use alloc::string::String;
use alloc::vec;
use alloc::vec::Vec;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::limits::{check_size, MAX_BINS, MAX_COND_DIM};
use crate::math;

/// The scale on which a conditioning dimension is encoded: its value `x` is read as `w(x)`,
/// and the range `[w(lo), w(hi)]` is what the continuous encoding maps onto `[-1, 1]` and the
/// one-hot bins divide equally.
///
/// - `Linear`: `w(x) = x`.
/// - `Log { shift }`: `w(x) = ln(x - shift)`, for knobs whose effect grows with their distance
///   from `shift` in ratio rather than in difference (e.g. a thrust-to-weight ratio, whose
///   excess over hover `TWR - 1` sets the climb margin: `shift = 1`). Needs `lo > shift`;
///   a value at or below `shift` reads as `shift + (lo - shift) / 100`.
///
/// Serialized as `"linear"` or `{"log": {"shift": s}}`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Warp {
    /// The value itself.
    #[default]
    Linear,
    /// `ln(x - shift)`.
    Log {
        /// The value the logarithm is taken from.
        shift: f32,
    },
}

impl Warp {
    /// Whether this is [`Warp::Linear`].
    pub fn is_linear(&self) -> bool {
        *self == Warp::Linear
    }
}

/// The declared (trained) range of one conditioning dimension, in its physical unit, and the
/// scale on which the encoders read it.
///
/// Serialized as `{"lo": 1.6, "hi": 4.5}` (with `"warp"` when it is not linear);
/// deserialization also accepts the pair `[1.6, 4.5]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "CondRangeRepr")]
pub struct CondRange {
    /// Lower end (maps to -1 in the continuous encoding, to the first bin in one-hot).
    pub lo: f32,
    /// Upper end (maps to +1, to the last bin); must be `> lo`.
    pub hi: f32,
    /// The scale the range is divided on. Default [`Warp::Linear`].
    #[serde(default, skip_serializing_if = "Warp::is_linear")]
    pub warp: Warp,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum CondRangeRepr {
    Pair([f32; 2]),
    Map(CondRangeMap),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CondRangeMap {
    lo: f32,
    hi: f32,
    #[serde(default)]
    warp: Warp,
}

impl TryFrom<CondRangeRepr> for CondRange {
    type Error = String;
    fn try_from(r: CondRangeRepr) -> core::result::Result<Self, String> {
        Ok(match r {
            CondRangeRepr::Pair([lo, hi]) => CondRange::new(lo, hi),
            CondRangeRepr::Map(m) => CondRange::new(m.lo, m.hi).with_warp(m.warp),
        })
    }
}

impl CondRange {
    /// A range `[lo, hi]`, read on a linear scale.
    pub const fn new(lo: f32, hi: f32) -> Self {
        Self {
            lo,
            hi,
            warp: Warp::Linear,
        }
    }

    /// This range read on the scale `warp`.
    pub const fn with_warp(mut self, warp: Warp) -> Self {
        self.warp = warp;
        self
    }

    /// Checks `lo < hi`, both finite, and a warp defined on the whole range.
    pub fn validate(&self) -> Result<()> {
        if !(self.lo.is_finite() && self.hi.is_finite() && self.lo < self.hi) {
            return Err(Error::InvalidConfig(format!(
                "conditioning range needs finite lo < hi, got [{}, {}]",
                self.lo, self.hi
            )));
        }
        if let Warp::Log { shift } = self.warp {
            if !(shift.is_finite() && self.lo > shift) {
                return Err(Error::InvalidConfig(format!(
                    "a log warp needs a finite shift below the range, got shift {shift} for [{}, {}]",
                    self.lo, self.hi
                )));
            }
        }
        Ok(())
    }

    /// `w(x)` of [`Warp`] (`x` itself on a linear scale): `ln(max(x - shift, (lo - shift) / 100))`
    /// on a log scale.
    #[inline]
    pub fn warped(&self, x: f32) -> f32 {
        match self.warp {
            Warp::Linear => x,
            Warp::Log { shift } => math::ln((x - shift).max((self.lo - shift) * 0.01)),
        }
    }

    /// `(w(lo), w(hi))`.
    #[inline]
    pub fn warped_ends(&self) -> (f32, f32) {
        (self.warped(self.lo), self.warped(self.hi))
    }

    /// `(s, t)` of the continuous encoding `c(x) = w(x) * s + t`: `s = 2 / (w(hi) - w(lo))`,
    /// `t = -w(lo) * s - 1`, so the range maps onto `[-1, 1]` (values outside extrapolate).
    /// Every encoder of the toolkit computes `c` with these two `f32` numbers.
    pub fn continuous_affine(&self) -> (f32, f32) {
        let (lo, hi) = self.warped_ends();
        let s = 2.0 / (hi - lo);
        (s, -lo * s - 1.0)
    }

    /// The one-hot bin of `x` among `bins` equal bins of `[w(lo), w(hi)]`:
    /// `k = min(floor((w(x) - w(lo)) / (w(hi) - w(lo)) * K), K - 1)`, negative values and NaN
    /// in bin 0 (`x = hi` in the last bin, values above it too). On a linear scale the
    /// fraction is `(x - lo) / (hi - lo)` as written. `bins >= 1`.
    #[inline]
    pub fn bin(&self, x: f32, bins: usize) -> usize {
        let t = match self.warp {
            Warp::Linear => (x - self.lo) / (self.hi - self.lo) * bins as f32,
            Warp::Log { .. } => {
                let (lo, hi) = self.warped_ends();
                (self.warped(x) - lo) / (hi - lo) * bins as f32
            }
        };
        // The `floor` of a non-negative value is its truncation, and `as usize` saturates
        // negative values and NaN to 0 (and +inf to `usize::MAX`).
        (t as usize).min(bins - 1)
    }
}

/// The user conditioning: one declared range per raw dimension and, for the one-hot (`-d`)
/// architectures, the bin count per dimension.
///
/// A continuous spec ([`ConditioningSpec::continuous`]) has no bins and serves `fixed` and the
/// `-c` architectures; a discrete spec ([`ConditioningSpec::discrete`]) gives one bin count per
/// range and serves every architecture (`-c` ones ignore the bins). `PolicyConfig::validate`
/// refuses a `-d` architecture whose spec has no bins. Default: no conditioning.
///
/// ```
/// use ucnc_deploy::{CondRange, ConditioningSpec};
/// // two continuous knobs: a target speed in m/s and a stiffness in [0, 1]
/// let knobs = ConditioningSpec::continuous(vec![CondRange::new(0.5, 2.0), CondRange::new(0.0, 1.0)]);
/// assert_eq!(knobs.dim(), 2);
/// assert!(knobs.validate().is_ok());
/// // the same knobs one-hot encoded with 8 and 4 bins, for the `-d` architectures
/// let binned = knobs.with_bins(vec![8, 4]);
/// assert_eq!(binned.bins, [8, 4]);
/// ```
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConditioningSpec {
    /// Declared range per raw conditioning dimension (physical units). Empty = no conditioning.
    pub ranges: Vec<CondRange>,
    /// One-hot bins per dimension for the `-d` architectures: empty (a continuous spec) or one
    /// count `>= 1` per range. Ignored by `fixed` and the `-c` architectures.
    pub bins: Vec<usize>,
}

impl ConditioningSpec {
    /// No conditioning (`cond_dim = 0`, for `fixed`).
    pub fn none() -> Self {
        Self::default()
    }

    /// Continuous conditioning over `ranges`, no bins (for `fixed` and the `-c` architectures).
    pub fn continuous(ranges: Vec<CondRange>) -> Self {
        Self {
            ranges,
            bins: vec![],
        }
    }

    /// Conditioning over `ranges` with `bins[i]` one-hot bins on dimension `i` (for every
    /// architecture; required by the `-d` ones).
    pub fn discrete(ranges: Vec<CondRange>, bins: Vec<usize>) -> Self {
        Self { ranges, bins }
    }

    /// This spec with the bin counts replaced by `bins`.
    pub fn with_bins(mut self, bins: Vec<usize>) -> Self {
        self.bins = bins;
        self
    }

    /// Number of raw conditioning dimensions `d`.
    pub fn dim(&self) -> usize {
        self.ranges.len()
    }

    /// Whether the spec gives bin counts (one per range), as the `-d` architectures need.
    pub fn has_bins(&self) -> bool {
        !self.ranges.is_empty() && self.bins.len() == self.ranges.len()
    }

    /// The bin counts where the spec has them, else one bin per dimension (the one-hot
    /// encoding of a continuous spec, which its architectures never compute).
    pub fn bins_or_ones(&self) -> Vec<usize> {
        if self.has_bins() {
            self.bins.clone()
        } else {
            vec![1; self.dim()]
        }
    }

    /// Checks ranges and bin counts (none, or one `>= 1` per range) and their limits.
    pub fn validate(&self) -> Result<()> {
        if !self.bins.is_empty() && self.ranges.len() != self.bins.len() {
            return Err(Error::InvalidConfig(format!(
                "conditioning has {} ranges but {} bin counts (give one per range, or none for a continuous spec)",
                self.ranges.len(),
                self.bins.len()
            )));
        }
        for r in &self.ranges {
            r.validate()?;
        }
        if self.bins.contains(&0) {
            return Err(Error::InvalidConfig("bin counts must be >= 1".into()));
        }
        check_size("conditioning dimensions", self.ranges.len(), MAX_COND_DIM)?;
        for (i, &b) in self.bins.iter().enumerate() {
            check_size(&format!("conditioning.bins[{i}]"), b, MAX_BINS)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_serde_forms() {
        let a: Option<CondRange> = serde_json::from_str(r#"{"lo": 1.6, "hi": 4.5}"#).ok();
        let b: Option<CondRange> = serde_json::from_str("[1.6, 4.5]").ok();
        assert_eq!(a, Some(CondRange::new(1.6, 4.5)));
        assert_eq!(a, b);
        assert!(serde_json::from_str::<CondRange>(r#"{"lo": 1, "hi": 2, "x": 3}"#).is_err());
        assert_eq!(
            serde_json::to_string(&CondRange::new(1.0, 2.0))
                .ok()
                .as_deref(),
            Some(r#"{"lo":1.0,"hi":2.0}"#)
        );
        // the warp is written only when not linear, and read back either way
        let r = CondRange::new(1.6, 4.5).with_warp(Warp::Log { shift: 1.0 });
        let j = serde_json::to_string(&r).unwrap_or_default();
        assert_eq!(j, r#"{"lo":1.6,"hi":4.5,"warp":{"log":{"shift":1.0}}}"#);
        assert_eq!(serde_json::from_str::<CondRange>(&j).ok(), Some(r));
    }

    /// Range [0, 1] with K = 4: edges 0, 0.25, 0.5, 0.75, 1.
    #[test]
    fn bin_edges() {
        let r = CondRange::new(0.0, 1.0);
        let cases = [
            (-5.0, 0),
            (0.0, 0),
            (0.2499, 0),
            (0.25, 1),
            (0.5, 2),
            (0.75, 3),
            (1.0, 3),
            (7.0, 3),
            (f32::NAN, 0),
            (f32::INFINITY, 3),
            (f32::NEG_INFINITY, 0),
        ];
        for (x, k) in cases {
            assert_eq!(r.bin(x, 4), k, "x = {x}");
        }
        assert_eq!(r.continuous_affine(), (2.0, -1.0));
    }
}
