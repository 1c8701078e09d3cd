//! The policy configuration stored in a file's metadata (`config`, JSON), as far as the
//! forward needs it, and its checks.
//!
//! The JSON is the one `ucnc-policies` writes (`PolicyConfig`), read with the same field names,
//! defaults and strictness (unknown fields are errors), e.g.
//! `{"architecture":"film*-c","obs_dim":46,"action_dim":4,"conditioning":{"ranges":[{"lo":1.6,"hi":4.5}],"bins":[14]},"hidden":128,"activation":{"kind":"leaky_relu","negative_slope":0.2},"log_std_init":-0.5,"film_generator":{"kind":"linear"}}`.

use alloc::format;
use alloc::string::{String, ToString};
use alloc::vec::Vec;
use core::fmt;

use serde::Deserialize;

use crate::error::{Error, Result};
use crate::math;

/// The seven conditioning architectures (the paper's names in files).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize)]
pub enum Architecture {
    /// `fixed`: a plain MLP that ignores the conditioning.
    #[serde(rename = "fixed")]
    Fixed,
    /// `naive-c`: the continuous encoding concatenated to the observation.
    #[serde(rename = "naive-c")]
    NaiveC,
    /// `naive-d`: the one-hot encoding concatenated to the observation.
    #[serde(rename = "naive-d")]
    NaiveD,
    /// `multihead-d`: a shared trunk on the observation, one output head per joint bin.
    #[serde(rename = "multihead-d")]
    MultiheadD,
    /// `film-c`: FiLM on the first hidden layer from the continuous encoding.
    #[serde(rename = "film-c")]
    FilmC,
    /// `film*-c`: FiLM plus the continuous encoding concatenated to the input.
    #[serde(rename = "film*-c")]
    FilmStarC,
    /// `film*-d`: FiLM* with the one-hot encoding.
    #[serde(rename = "film*-d")]
    FilmStarD,
}

impl Architecture {
    /// All seven.
    pub const ALL: [Architecture; 7] = [
        Architecture::Fixed,
        Architecture::NaiveC,
        Architecture::NaiveD,
        Architecture::MultiheadD,
        Architecture::FilmC,
        Architecture::FilmStarC,
        Architecture::FilmStarD,
    ];

    /// The name in files.
    pub fn name(&self) -> &'static str {
        match self {
            Architecture::Fixed => "fixed",
            Architecture::NaiveC => "naive-c",
            Architecture::NaiveD => "naive-d",
            Architecture::MultiheadD => "multihead-d",
            Architecture::FilmC => "film-c",
            Architecture::FilmStarC => "film*-c",
            Architecture::FilmStarD => "film*-d",
        }
    }

    /// Whether the conditioning is one-hot encoded (`-d`).
    pub fn is_discrete(&self) -> bool {
        matches!(
            self,
            Architecture::NaiveD | Architecture::MultiheadD | Architecture::FilmStarD
        )
    }

    /// Whether the network reads the conditioning (all but `fixed`).
    pub fn uses_conditioning(&self) -> bool {
        !matches!(self, Architecture::Fixed)
    }

    /// Whether the encoding is concatenated to the network input.
    pub fn concatenates_conditioning(&self) -> bool {
        matches!(
            self,
            Architecture::NaiveC
                | Architecture::NaiveD
                | Architecture::FilmStarC
                | Architecture::FilmStarD
        )
    }

    /// Whether a FiLM layer modulates the first hidden layer.
    pub fn has_film(&self) -> bool {
        matches!(
            self,
            Architecture::FilmC | Architecture::FilmStarC | Architecture::FilmStarD
        )
    }
}

impl fmt::Display for Architecture {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An element-wise nonlinearity, `{"kind": "leaky_relu", "negative_slope": 0.2}` etc.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Activation {
    /// `max(x, 0)`.
    Relu,
    /// `max(x, s x)` with `s = negative_slope` in `[0, 1]`.
    LeakyRelu {
        /// Slope for negative inputs.
        negative_slope: f32,
    },
    /// `tanh(x)`.
    Tanh,
    /// `x`.
    Identity,
}

impl Default for Activation {
    /// `LeakyRelu { negative_slope: 0.2 }`, the file format's default.
    fn default() -> Self {
        Activation::LeakyRelu {
            negative_slope: 0.2,
        }
    }
}

impl Activation {
    /// Applies the activation in place (the same `f32` operations as `ucnc-film`'s).
    #[inline]
    pub fn apply_slice(&self, xs: &mut [f32]) {
        match *self {
            Activation::Relu => xs.iter_mut().for_each(|x| *x = x.max(0.0)),
            Activation::LeakyRelu { negative_slope } => {
                xs.iter_mut().for_each(|x| *x = x.max(negative_slope * *x))
            }
            Activation::Tanh => xs.iter_mut().for_each(|x| *x = math::tanh(*x)),
            Activation::Identity => {}
        }
    }

    fn validate(&self) -> Result<()> {
        if let Activation::LeakyRelu { negative_slope } = self {
            if !(0.0..=1.0).contains(negative_slope) {
                return Err(Error::InvalidConfig(format!(
                    "leaky_relu negative_slope must be in [0, 1], got {negative_slope}"
                )));
            }
        }
        Ok(())
    }
}

/// The scale a knob is read on: `"linear"` or `{"log": {"shift": s}}` (`w(x) = ln(x - s)`,
/// a value at or below `s` read as `s + (lo - s) / 100`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Warp {
    /// `w(x) = x`.
    #[default]
    Linear,
    /// `w(x) = ln(x - shift)`.
    Log {
        /// The value the logarithm is taken from.
        shift: f32,
    },
}

/// The trained range of one knob, `{"lo": 1.6, "hi": 4.5}` (with `"warp"` when not linear)
/// or the pair `[1.6, 4.5]`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(try_from = "CondRangeRepr")]
pub struct CondRange {
    /// Lower end (encodes to -1, the first bin).
    pub lo: f32,
    /// Upper end (encodes to +1, the last bin).
    pub hi: f32,
    /// The scale the range is divided on.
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
            CondRangeRepr::Map(m) => CondRange {
                lo: m.lo,
                hi: m.hi,
                warp: m.warp,
            },
        })
    }
}

impl CondRange {
    /// `[lo, hi]` on a linear scale.
    pub const fn new(lo: f32, hi: f32) -> Self {
        Self {
            lo,
            hi,
            warp: Warp::Linear,
        }
    }

    /// `w(x)` of the warp (the same `f32` operations as `ucnc-film`'s `CondRange::warped`).
    #[inline]
    pub fn warped(&self, x: f32) -> f32 {
        match self.warp {
            Warp::Linear => x,
            Warp::Log { shift } => math::ln((x - shift).max((self.lo - shift) * 0.01)),
        }
    }

    /// `(w(lo), w(hi))`.
    pub(crate) fn warped_ends(&self) -> (f32, f32) {
        (self.warped(self.lo), self.warped(self.hi))
    }

    fn validate(&self) -> Result<()> {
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
}

/// The conditioning: one trained range per knob and, for the `-d` architectures, one-hot
/// bins per knob.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConditioningSpec {
    /// Trained range per knob (physical units). Empty: no conditioning.
    pub ranges: Vec<CondRange>,
    /// Bins per knob (empty, or one count `>= 1` per range).
    pub bins: Vec<usize>,
}

/// The FiLM generator: `{"kind": "linear"}` or
/// `{"kind": "mlp", "hidden": u, "hidden_layers": L, "activation": {..}}`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum GeneratorConfig {
    /// One linear map `e -> 2w`.
    #[default]
    Linear,
    /// `hidden_layers` layers of `hidden` units with `activation`, then the linear map.
    Mlp {
        /// Width of each hidden layer.
        hidden: usize,
        /// Number of hidden layers (`>= 1`).
        hidden_layers: usize,
        /// Nonlinearity after each hidden layer.
        activation: Activation,
    },
}

/// How the training distribution's log-std was parameterized (`"shared"` or
/// `"conditioned"`); the forward computes the mean and only checks the extra tensor's shape.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LogStdMode {
    /// One log-std vector.
    #[default]
    Shared,
    /// A log-std affine in the encoded conditioning (`log_std_cond (a, enc)`).
    Conditioned,
}

/// Largest hidden width, observation length, action length, knob count and bin count a
/// config may declare (the limits of `ucnc-policies`), checked before anything is allocated.
pub const MAX_WIDTH: usize = 16_384;
/// See [`MAX_WIDTH`].
pub const MAX_OBS_DIM: usize = 16_384;
/// See [`MAX_WIDTH`].
pub const MAX_ACTION_DIM: usize = 1_024;
/// See [`MAX_WIDTH`].
pub const MAX_COND_DIM: usize = 64;
/// See [`MAX_WIDTH`].
pub const MAX_BINS: usize = 4_096;
/// Most heads (joint bins) a `multihead-d` policy may have.
pub const MAX_HEADS: usize = 4_096;

fn default_hidden() -> usize {
    128
}

fn default_log_std_init() -> f32 {
    -0.5
}

/// A policy's configuration, as stored in the file's `config` metadata.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// The architecture.
    pub architecture: Architecture,
    /// Observation length `n`.
    pub obs_dim: usize,
    /// Action length `a`.
    pub action_dim: usize,
    /// The knobs.
    pub conditioning: ConditioningSpec,
    /// Hidden width `w` (default 128).
    #[serde(default = "default_hidden")]
    pub hidden: usize,
    /// Hidden-layer nonlinearity (default leaky ReLU 0.2).
    #[serde(default)]
    pub activation: Activation,
    /// Initial log-std of training (not used by the forward).
    #[serde(default = "default_log_std_init")]
    pub log_std_init: f32,
    /// The FiLM generator (FiLM architectures).
    #[serde(default)]
    pub film_generator: GeneratorConfig,
    /// The log-std parameterization (not used by the forward).
    #[serde(default)]
    pub log_std: LogStdMode,
}

fn check_size(field: &str, value: usize, max: usize) -> Result<()> {
    if value > max {
        return Err(Error::InvalidConfig(format!(
            "{field} = {value} is larger than the limit {max}"
        )));
    }
    Ok(())
}

impl PolicyConfig {
    /// Parses the `config` JSON of a policy file and checks it ([`PolicyConfig::validate`]).
    pub fn from_json(json: &str) -> Result<Self> {
        let cfg: PolicyConfig = serde_json::from_str(json).map_err(|e| Error::Metadata {
            key: "config",
            reason: e.to_string(),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Number of knobs `d`.
    pub fn cond_dim(&self) -> usize {
        self.conditioning.ranges.len()
    }

    /// Width of the encoded conditioning the network reads: `d` (`-c`), `sum K_i` (`-d`),
    /// 0 (`fixed`).
    pub fn encoded_cond_dim(&self) -> usize {
        match self.architecture {
            Architecture::Fixed => 0,
            a if a.is_discrete() => self.conditioning.bins.iter().sum(),
            _ => self.cond_dim(),
        }
    }

    /// Number of output heads: `prod K_i` for `multihead-d`, else 1.
    pub fn heads(&self) -> usize {
        if self.architecture == Architecture::MultiheadD {
            self.conditioning.bins.iter().product()
        } else {
            1
        }
    }

    /// Checks every field the forward relies on, with the limits of `ucnc-policies`.
    pub fn validate(&self) -> Result<()> {
        let spec = &self.conditioning;
        if !spec.bins.is_empty() && spec.bins.len() != spec.ranges.len() {
            return Err(Error::InvalidConfig(format!(
                "conditioning has {} ranges but {} bin counts",
                spec.ranges.len(),
                spec.bins.len()
            )));
        }
        for r in &spec.ranges {
            r.validate()?;
        }
        if spec.bins.contains(&0) {
            return Err(Error::InvalidConfig("bin counts must be >= 1".into()));
        }
        check_size("conditioning dimensions", spec.ranges.len(), MAX_COND_DIM)?;
        for &b in &spec.bins {
            check_size("conditioning bins", b, MAX_BINS)?;
        }
        if self.architecture.is_discrete()
            && (spec.ranges.is_empty() || spec.bins.len() != spec.ranges.len())
        {
            return Err(Error::InvalidConfig(format!(
                "{} one-hot encodes the conditioning and needs one bin count per range",
                self.architecture
            )));
        }
        self.activation.validate()?;
        if self.obs_dim == 0 || self.action_dim == 0 || self.hidden == 0 {
            return Err(Error::InvalidConfig(format!(
                "obs_dim, action_dim and hidden must be >= 1 (got {}, {}, {})",
                self.obs_dim, self.action_dim, self.hidden
            )));
        }
        check_size("obs_dim", self.obs_dim, MAX_OBS_DIM)?;
        check_size("action_dim", self.action_dim, MAX_ACTION_DIM)?;
        check_size("hidden", self.hidden, MAX_WIDTH)?;
        if self.architecture.uses_conditioning() && self.cond_dim() == 0 {
            return Err(Error::InvalidConfig(format!(
                "{} needs at least one conditioning dimension",
                self.architecture
            )));
        }
        if self.architecture == Architecture::MultiheadD {
            let heads = spec
                .bins
                .iter()
                .try_fold(1usize, |acc, &b| acc.checked_mul(b))
                .filter(|&h| h <= MAX_HEADS);
            if heads.is_none() {
                return Err(Error::InvalidConfig(format!(
                    "multihead-d would need more than {MAX_HEADS} heads (product of bins)"
                )));
            }
        }
        if self.architecture.has_film() {
            if let GeneratorConfig::Mlp {
                hidden,
                hidden_layers,
                activation,
            } = self.film_generator
            {
                if hidden == 0 || hidden_layers == 0 {
                    return Err(Error::InvalidConfig(
                        "FiLM MLP generator needs hidden >= 1 and hidden_layers >= 1".into(),
                    ));
                }
                check_size("film_generator.hidden", hidden, MAX_WIDTH)?;
                check_size("film_generator.hidden_layers", hidden_layers, 64)?;
                activation.validate()?;
            }
        }
        if self.log_std == LogStdMode::Conditioned && self.encoded_cond_dim() == 0 {
            return Err(Error::InvalidConfig(format!(
                "log_std = \"conditioned\" needs an architecture that sees the conditioning, not {}",
                self.architecture
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_files_config() {
        let j = r#"{"architecture":"film*-c","obs_dim":46,"action_dim":4,"conditioning":{"ranges":[{"lo":1.6,"hi":4.5}],"bins":[14]},"hidden":128,"activation":{"kind":"leaky_relu","negative_slope":0.2},"log_std_init":-0.5,"film_generator":{"kind":"linear"}}"#;
        let c = PolicyConfig::from_json(j).expect("config");
        assert_eq!(c.architecture, Architecture::FilmStarC);
        assert_eq!((c.obs_dim, c.action_dim, c.hidden), (46, 4, 128));
        assert_eq!(c.conditioning.ranges, [CondRange::new(1.6, 4.5)]);
        assert_eq!(c.conditioning.bins, [14]);
        assert_eq!(c.encoded_cond_dim(), 1);
    }

    #[test]
    fn defaults_pairs_warps_and_generators() {
        let j = r#"{"architecture":"multihead-d","obs_dim":3,"action_dim":2,"conditioning":{"ranges":[[0,1],{"lo":2,"hi":5,"warp":{"log":{"shift":1}}}],"bins":[2,3]},"film_generator":{"kind":"mlp","hidden":4,"hidden_layers":2,"activation":{"kind":"tanh"}},"log_std":"conditioned"}"#;
        let c = PolicyConfig::from_json(j).expect("config");
        assert_eq!(c.hidden, 128);
        assert_eq!(c.activation, Activation::default());
        assert_eq!(c.conditioning.ranges[0], CondRange::new(0.0, 1.0));
        assert_eq!(c.conditioning.ranges[1].warp, Warp::Log { shift: 1.0 });
        assert_eq!((c.encoded_cond_dim(), c.heads()), (5, 6));
        assert_eq!(c.log_std, LogStdMode::Conditioned);
    }

    #[test]
    fn refuses_what_policies_refuses() {
        let base = |s: &str| {
            alloc::format!(
                r#"{{"architecture":"naive-d","obs_dim":3,"action_dim":2,"conditioning":{s}}}"#
            )
        };
        for bad in [
            base(r#"{"ranges":[[0,1]]}"#),                  // -d without bins
            base(r#"{"ranges":[[1,0]],"bins":[2]}"#),        // lo > hi
            base(r#"{"ranges":[[0,1]],"bins":[0]}"#),        // zero bins
            base(r#"{"ranges":[[0,1]],"bins":[2,2]}"#),      // bins per range
            base(r#"{"ranges":[[0,1]],"bins":[2],"x":1}"#),  // unknown field
            base(r#"{"ranges":[{"lo":0,"hi":1,"warp":{"log":{"shift":0}}}],"bins":[2]}"#),
            r#"{"architecture":"film","obs_dim":3,"action_dim":2,"conditioning":{}}"#.into(),
            r#"{"architecture":"naive-c","obs_dim":3,"action_dim":2,"conditioning":{}}"#.into(),
            r#"{"architecture":"fixed","obs_dim":0,"action_dim":2,"conditioning":{}}"#.into(),
            r#"{"architecture":"fixed","obs_dim":3,"action_dim":2,"conditioning":{},"hidden":99999}"#.into(),
            r#"{"architecture":"fixed","obs_dim":3,"action_dim":2,"conditioning":{},"activation":{"kind":"leaky_relu","negative_slope":2}}"#.into(),
        ] {
            assert!(PolicyConfig::from_json(&bad).is_err(), "accepted {bad}");
        }
        let ok = r#"{"architecture":"fixed","obs_dim":3,"action_dim":2,"conditioning":{}}"#;
        assert!(PolicyConfig::from_json(ok).is_ok());
    }
}
