//! Configurations: the architecture choice, the conditioning spec, policy and value sizes.

use std::fmt;
use std::str::FromStr;

use film::{Activation, CondRange, GeneratorConfig};
use serde::{Deserialize, Serialize};

use crate::PolicyError;

/// The seven conditioning architectures of the paper (Sec. III-B.2, Fig. 2; docs/DESIGN.md section 2).
///
/// Parsed from and printed as the paper's names; serde uses the same strings.
///
/// ```
/// use ucnc_policies::Architecture;
/// let a: Architecture = "film*-c".parse().unwrap();
/// assert_eq!(a, Architecture::FilmStarC);
/// assert_eq!(a.to_string(), "film*-c");
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Architecture {
    /// `fixed`: a plain MLP that ignores the conditioning (trained for one value).
    #[serde(rename = "fixed")]
    Fixed,
    /// `naive-c`: continuous-encoded conditioning concatenated to the observation.
    #[serde(rename = "naive-c")]
    NaiveC,
    /// `naive-d`: one-hot conditioning concatenated to the observation.
    #[serde(rename = "naive-d")]
    NaiveD,
    /// `multihead-d`: shared trunk on the observation, one output head per (joint) bin.
    #[serde(rename = "multihead-d")]
    MultiheadD,
    /// `film-c`: FiLM between the hidden layers, generated from the continuous encoding.
    #[serde(rename = "film-c")]
    FilmC,
    /// `film*-c`: FiLM plus the continuous encoding concatenated to the input (the paper's pick).
    #[serde(rename = "film*-c")]
    FilmStarC,
    /// `film*-d`: FiLM* with the one-hot encoding.
    #[serde(rename = "film*-d")]
    FilmStarD,
}

impl Architecture {
    /// All seven, in the paper's order.
    pub const ALL: [Architecture; 7] = [
        Architecture::Fixed,
        Architecture::NaiveC,
        Architecture::NaiveD,
        Architecture::MultiheadD,
        Architecture::FilmC,
        Architecture::FilmStarC,
        Architecture::FilmStarD,
    ];

    /// The paper's name.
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

    /// Whether the conditioning is one-hot encoded (`-d` variants).
    pub fn is_discrete(&self) -> bool {
        matches!(
            self,
            Architecture::NaiveD | Architecture::MultiheadD | Architecture::FilmStarD
        )
    }

    /// Whether the network uses the conditioning at all (all but `fixed`).
    pub fn uses_conditioning(&self) -> bool {
        !matches!(self, Architecture::Fixed)
    }

    /// Whether the encoded conditioning is concatenated to the network input, `u = [x, e]`
    /// (`naive-c`, `naive-d`, `film*-c`, `film*-d`; paper Fig. 2b, 2e).
    pub fn concatenates_conditioning(&self) -> bool {
        matches!(
            self,
            Architecture::NaiveC
                | Architecture::NaiveD
                | Architecture::FilmStarC
                | Architecture::FilmStarD
        )
    }

    /// Whether a FiLM layer modulates the first hidden layer from the encoded conditioning
    /// (`film-c`, `film*-c`, `film*-d`; paper Fig. 2d, 2e).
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

impl FromStr for Architecture {
    type Err = PolicyError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let t = s.trim().to_ascii_lowercase();
        Architecture::ALL
            .into_iter()
            .find(|a| a.name() == t)
            .ok_or_else(|| {
                PolicyError::InvalidConfig(format!(
                    "unknown architecture `{s}`; expected one of fixed, naive-c, naive-d, multihead-d, film-c, film*-c, film*-d"
                ))
            })
    }
}

/// The user conditioning: one declared range per raw dimension and, for the one-hot (`-d`)
/// architectures, the bin count per dimension.
///
/// A continuous spec ([`ConditioningSpec::continuous`]) has no bins and serves `fixed` and the
/// `-c` architectures; a discrete spec ([`ConditioningSpec::discrete`]) gives one bin count per
/// range and serves every architecture (`-c` ones ignore the bins). [`PolicyConfig::validate`]
/// refuses a `-d` architecture whose spec has no bins. Default: no conditioning.
///
/// ```
/// use ucnc_policies::{CondRange, ConditioningSpec};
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

    /// Number of raw conditioning dimensions.
    pub fn dim(&self) -> usize {
        self.ranges.len()
    }

    /// Whether the spec gives bin counts (one per range), as the `-d` architectures need.
    pub fn has_bins(&self) -> bool {
        !self.ranges.is_empty() && self.bins.len() == self.ranges.len()
    }

    /// Checks ranges and bin counts (none, or one `>= 1` per range).
    pub fn validate(&self) -> crate::error::Result<()> {
        if !self.bins.is_empty() && self.ranges.len() != self.bins.len() {
            return Err(PolicyError::InvalidConfig(format!(
                "conditioning has {} ranges but {} bin counts (give one per range, or none for a continuous spec)",
                self.ranges.len(),
                self.bins.len()
            )));
        }
        for r in &self.ranges {
            r.validate()?;
        }
        if self.bins.contains(&0) {
            return Err(PolicyError::InvalidConfig("bin counts must be >= 1".into()));
        }
        check_size("conditioning dimensions", self.ranges.len(), MAX_COND_DIM)?;
        for (i, &b) in self.bins.iter().enumerate() {
            check_size(&format!("conditioning.bins[{i}]"), b, MAX_BINS)?;
        }
        Ok(())
    }
}

/// Largest hidden width a config may ask for (the paper uses 128 / 512). Checked by
/// [`PolicyConfig::validate`] and [`ValueConfig::validate`] before anything is allocated, so a
/// file whose metadata claims a width of 2e9 is an error, not an allocation abort.
pub const MAX_WIDTH: usize = 16_384;
/// Largest observation length a config may ask for.
pub const MAX_OBS_DIM: usize = 16_384;
/// Largest action length a config may ask for.
pub const MAX_ACTION_DIM: usize = 1_024;
/// Largest number of raw conditioning dimensions.
pub const MAX_COND_DIM: usize = 64;
/// Largest one-hot bin count of one conditioning dimension.
pub const MAX_BINS: usize = 4_096;
/// Largest total parameter count of one network (about 1 GB of `f32` with its gradient and
/// AdamW moments); the networks of this workspace have about 0.3 M.
pub const MAX_PARAMS: usize = 64_000_000;

/// Checks `value <= max` for a size field.
fn check_size(field: &str, value: usize, max: usize) -> crate::error::Result<()> {
    if value > max {
        return Err(PolicyError::InvalidConfig(format!(
            "{field} = {value} is larger than the limit {max}"
        )));
    }
    Ok(())
}

/// Parameter count of a two-hidden-layer MLP `n -> w -> w -> out` (weights and biases), in
/// `u128` so no size can overflow it.
fn mlp_params(n: usize, w: usize, out: usize) -> u128 {
    let (n, w, out) = (n as u128, w as u128, out as u128);
    n * w + w + w * w + w + w * out + out
}

/// Configuration of a policy network (two hidden layers, docs/DESIGN.md section 2).
///
/// The architecture, the sizes and the conditioning are required ([`PolicyConfig::new`]); the
/// rest has the paper's defaults and `with_*` setters. In a file, `architecture`, `obs_dim`,
/// `action_dim` and `conditioning` must be present.
///
/// ```
/// use ucnc_policies::{Architecture, CondRange, ConditioningSpec, PolicyConfig};
/// let knob = ConditioningSpec::continuous(vec![CondRange::new(0.5, 2.0)]);
/// let cfg = PolicyConfig::new(Architecture::FilmStarC, 6, 2, knob.clone()).with_hidden(64);
/// assert!(cfg.validate().is_ok());
/// // a one-hot architecture needs bins
/// let d = PolicyConfig::new(Architecture::NaiveD, 6, 2, knob.clone());
/// assert!(d.validate().unwrap_err().to_string().contains("bins"));
/// assert!(PolicyConfig::new(Architecture::NaiveD, 6, 2, knob.with_bins(vec![8])).validate().is_ok());
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// Which of the seven architectures.
    pub architecture: Architecture,
    /// Observation length `n` (raw, before the frozen normalizer).
    pub obs_dim: usize,
    /// Action length `a`.
    pub action_dim: usize,
    /// The conditioning spec; `cond_dim = conditioning.dim()`.
    pub conditioning: ConditioningSpec,
    /// Hidden width `w` of both hidden layers. Default 128 (paper Sec. IV-D).
    #[serde(default = "default_policy_hidden")]
    pub hidden: usize,
    /// Hidden-layer nonlinearity. Default LeakyReLU(0.2).
    #[serde(default)]
    pub activation: Activation,
    /// Initial value of every entry of the learned log-std. Default -0.5 (docs/DESIGN.md section 6).
    #[serde(default = "default_log_std_init")]
    pub log_std_init: f32,
    /// FiLM generator (FiLM architectures only). Default linear.
    #[serde(default)]
    pub film_generator: GeneratorConfig,
    /// Whether the log-std depends on the conditioning. Default [`LogStdMode::Shared`]
    /// (not written to files while shared, so older files read and write unchanged).
    #[serde(default, skip_serializing_if = "LogStdMode::is_shared")]
    pub log_std: LogStdMode,
}

/// How the policy's log standard deviation is parameterized.
///
/// - `Shared`: one learned vector `s (a,)` for every state and conditioning, the usual PPO
///   Gaussian.
/// - `Conditioned`: `ln sigma(c) = s + S e(c)`, with `e(c)` the encoded conditioning the
///   architecture sees (`encoded_cond_dim` wide: the normalized knob of a `-c` network, the
///   one-hot bins of a `-d` one) and `S (a, enc)` learned, initialized to 0 (so a fresh
///   policy is the shared one). A shared `s` is one exploration noise for every knob
///   setting; a family of fixed-knob policies would each learn its own, and this lets a
///   conditioned policy do the same. Not for `fixed` (it has no conditioning).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LogStdMode {
    /// One log-std vector for every input.
    #[default]
    Shared,
    /// A log-std affine in the encoded conditioning.
    Conditioned,
}

impl LogStdMode {
    /// Whether this is [`LogStdMode::Shared`].
    pub fn is_shared(&self) -> bool {
        *self == LogStdMode::Shared
    }
}

fn default_policy_hidden() -> usize {
    128
}

fn default_log_std_init() -> f32 {
    -0.5
}

fn default_value_hidden() -> usize {
    512
}

impl PolicyConfig {
    /// A config for `architecture` with the given observation and action sizes and
    /// conditioning, the other fields at their defaults (width 128, LeakyReLU(0.2), log-std
    /// -0.5, linear FiLM generator).
    pub fn new(
        architecture: Architecture,
        obs_dim: usize,
        action_dim: usize,
        conditioning: ConditioningSpec,
    ) -> Self {
        Self {
            architecture,
            obs_dim,
            action_dim,
            conditioning,
            hidden: default_policy_hidden(),
            activation: Activation::default(),
            log_std_init: default_log_std_init(),
            film_generator: GeneratorConfig::Linear,
            log_std: LogStdMode::Shared,
        }
    }

    /// This config with hidden width `hidden`.
    pub fn with_hidden(mut self, hidden: usize) -> Self {
        self.hidden = hidden;
        self
    }

    /// This config with hidden-layer nonlinearity `activation`.
    pub fn with_activation(mut self, activation: Activation) -> Self {
        self.activation = activation;
        self
    }

    /// This config with initial log-std `log_std_init`.
    pub fn with_log_std_init(mut self, log_std_init: f32) -> Self {
        self.log_std_init = log_std_init;
        self
    }

    /// This config with log-std parameterization `log_std`.
    pub fn with_log_std(mut self, log_std: LogStdMode) -> Self {
        self.log_std = log_std;
        self
    }

    /// This config with FiLM generator `film_generator`.
    pub fn with_film_generator(mut self, film_generator: GeneratorConfig) -> Self {
        self.film_generator = film_generator;
        self
    }

    /// Raw conditioning length.
    pub fn cond_dim(&self) -> usize {
        self.conditioning.dim()
    }

    /// Width of the encoded conditioning the network sees: `d` (continuous), `sum K_i`
    /// (one-hot) or 0 (`fixed`).
    pub fn encoded_cond_dim(&self) -> usize {
        match self.architecture {
            Architecture::Fixed => 0,
            a if a.is_discrete() => self.conditioning.bins.iter().sum(),
            _ => self.conditioning.dim(),
        }
    }

    /// Checks every field; `fixed` accepts `cond_dim = 0`, the others need `cond_dim >= 1`.
    pub fn validate(&self) -> crate::error::Result<()> {
        self.conditioning.validate()?;
        if self.architecture.is_discrete() && !self.conditioning.has_bins() {
            return Err(PolicyError::InvalidConfig(format!(
                "{} one-hot encodes the conditioning and needs one bin count per dimension \
                 ({} ranges, {} bin counts): use ConditioningSpec::discrete(ranges, bins) \
                 (`conditioning.bins` in a file)",
                self.architecture,
                self.conditioning.ranges.len(),
                self.conditioning.bins.len()
            )));
        }
        self.activation.validate()?;
        if self.obs_dim == 0 || self.action_dim == 0 || self.hidden == 0 {
            return Err(PolicyError::InvalidConfig(format!(
                "obs_dim, action_dim and hidden must be >= 1 (got {}, {}, {})",
                self.obs_dim, self.action_dim, self.hidden
            )));
        }
        check_size("obs_dim", self.obs_dim, MAX_OBS_DIM)?;
        check_size("action_dim", self.action_dim, MAX_ACTION_DIM)?;
        check_size("hidden", self.hidden, MAX_WIDTH)?;
        let (w, a, e) = (
            self.hidden as u128,
            self.action_dim as u128,
            self.encoded_cond_dim() as u128,
        );
        // Trunk `(n + e) -> w -> w` (the encoding concatenated at most), the output heads
        // (multihead-d: one `w -> a` head per joint bin) and the FiLM generator `e -> 2w`.
        let heads = if self.architecture == Architecture::MultiheadD {
            self.conditioning
                .bins
                .iter()
                .fold(1u128, |acc, &b| acc.saturating_mul(b as u128))
        } else {
            1
        };
        let generator = match self.film_generator {
            GeneratorConfig::Linear => e * 2 * w + 2 * w,
            GeneratorConfig::Mlp {
                hidden,
                hidden_layers,
                ..
            } => {
                check_size("film_generator.hidden", hidden, MAX_WIDTH)?;
                check_size("film_generator.hidden_layers", hidden_layers, 64)?;
                let h = hidden as u128;
                e * h
                    + h
                    + (hidden_layers as u128).saturating_sub(1) * (h * h + h)
                    + h * 2 * w
                    + 2 * w
            }
        };
        let params = mlp_params(self.obs_dim + self.encoded_cond_dim(), self.hidden, 0)
            + heads * (w * a + a)
            + generator;
        if params > MAX_PARAMS as u128 {
            return Err(PolicyError::InvalidConfig(format!(
                "the network would have about {params} parameters, more than the limit {MAX_PARAMS}"
            )));
        }
        if self.architecture.uses_conditioning() && self.cond_dim() == 0 {
            return Err(PolicyError::InvalidConfig(format!(
                "{} needs at least one conditioning dimension",
                self.architecture
            )));
        }
        if !self.log_std_init.is_finite() {
            return Err(PolicyError::InvalidConfig(
                "log_std_init must be finite".into(),
            ));
        }
        if self.log_std == LogStdMode::Conditioned && self.encoded_cond_dim() == 0 {
            return Err(PolicyError::InvalidConfig(format!(
                "log_std = \"conditioned\" needs an architecture that sees the conditioning, \
                 not {}",
                self.architecture
            )));
        }
        if matches!(
            self.architecture,
            Architecture::FilmC | Architecture::FilmStarC | Architecture::FilmStarD
        ) {
            film::FilmConfig::new(self.hidden, self.encoded_cond_dim())
                .with_generator(self.film_generator)
                .validate()?;
        }
        if self.architecture == Architecture::MultiheadD && heads > 4096 {
            return Err(PolicyError::InvalidConfig(format!(
                "multihead-d would need {heads} heads (product of bins); at most 4096"
            )));
        }
        Ok(())
    }
}

/// Configuration of a value network: two hidden layers, no FiLM; input is the observation
/// (through its frozen normalizer) concatenated with the continuous encoding of the
/// conditioning (paper Sec. III-B.1: same inputs as the policy).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValueConfig {
    /// Observation length `n`.
    pub obs_dim: usize,
    /// Declared conditioning ranges (continuous encoding); empty = obs only.
    #[serde(default)]
    pub cond_ranges: Vec<CondRange>,
    /// Hidden width. Default 512 (4x the policy, paper Sec. IV-D).
    #[serde(default = "default_value_hidden")]
    pub hidden: usize,
    /// Hidden-layer nonlinearity. Default LeakyReLU(0.2).
    #[serde(default)]
    pub activation: Activation,
}

impl ValueConfig {
    /// A value config for `obs_dim` observations and conditioning declared over `cond_ranges`
    /// (empty: observation only), width 512, LeakyReLU(0.2).
    pub fn new(obs_dim: usize, cond_ranges: Vec<CondRange>) -> Self {
        Self {
            obs_dim,
            cond_ranges,
            hidden: default_value_hidden(),
            activation: Activation::default(),
        }
    }

    /// This config with hidden width `hidden`.
    pub fn with_hidden(mut self, hidden: usize) -> Self {
        self.hidden = hidden;
        self
    }

    /// This config with hidden-layer nonlinearity `activation`.
    pub fn with_activation(mut self, activation: Activation) -> Self {
        self.activation = activation;
        self
    }

    /// The value config matching a policy: same observation and conditioning, width 4x.
    pub fn for_policy(p: &PolicyConfig) -> Self {
        Self {
            obs_dim: p.obs_dim,
            cond_ranges: p.conditioning.ranges.clone(),
            hidden: 4 * p.hidden,
            activation: p.activation,
        }
    }

    /// Raw conditioning length.
    pub fn cond_dim(&self) -> usize {
        self.cond_ranges.len()
    }

    /// Checks every field.
    pub fn validate(&self) -> crate::error::Result<()> {
        for r in &self.cond_ranges {
            r.validate()?;
        }
        self.activation.validate()?;
        if self.obs_dim == 0 || self.hidden == 0 {
            return Err(PolicyError::InvalidConfig(format!(
                "obs_dim and hidden must be >= 1 (got {}, {})",
                self.obs_dim, self.hidden
            )));
        }
        check_size("obs_dim", self.obs_dim, MAX_OBS_DIM)?;
        check_size("hidden", self.hidden, MAX_WIDTH)?;
        check_size("cond_ranges", self.cond_ranges.len(), MAX_COND_DIM)?;
        let params = mlp_params(self.obs_dim + self.cond_dim(), self.hidden, 1);
        if params > MAX_PARAMS as u128 {
            return Err(PolicyError::InvalidConfig(format!(
                "the value network would have about {params} parameters, more than the limit {MAX_PARAMS}"
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The wiring of paper Fig. 2, one row per architecture: (concatenates, FiLM, uses).
    #[test]
    fn architecture_facts_follow_the_paper_figure() {
        use Architecture::*;
        let table = [
            (Fixed, false, false, false),
            (NaiveC, true, false, true),
            (NaiveD, true, false, true),
            (MultiheadD, false, false, true),
            (FilmC, false, true, true),
            (FilmStarC, true, true, true),
            (FilmStarD, true, true, true),
        ];
        for (a, concat, film, uses) in table {
            assert_eq!(a.concatenates_conditioning(), concat, "{a}");
            assert_eq!(a.has_film(), film, "{a}");
            assert_eq!(a.uses_conditioning(), uses, "{a}");
        }
    }

    #[test]
    fn names_round_trip() {
        for a in Architecture::ALL {
            assert_eq!(a.to_string().parse::<Architecture>().ok(), Some(a));
            let j = serde_json::to_string(&a).unwrap_or_default();
            assert_eq!(j, format!("\"{}\"", a.name()));
        }
        assert!("film".parse::<Architecture>().is_err());
    }

    #[test]
    fn config_serde_and_validate() {
        let c = PolicyConfig::new(
            Architecture::FilmStarC,
            18,
            4,
            ConditioningSpec::discrete(vec![CondRange::new(1.6, 4.5)], vec![14]),
        );
        assert!(c.validate().is_ok());
        let j = serde_json::to_string(&c).expect("serialize");
        let back: PolicyConfig = serde_json::from_str(&j).expect("deserialize");
        assert_eq!(back, c);
        assert!(serde_json::from_str::<PolicyConfig>(r#"{"hiden": 3}"#).is_err());
        let mut bad = PolicyConfig::new(Architecture::FilmC, 3, 2, ConditioningSpec::none());
        bad.conditioning = ConditioningSpec::none();
        assert!(bad.validate().is_err());
        bad.architecture = Architecture::Fixed;
        assert!(bad.validate().is_ok());
        assert_eq!(ValueConfig::for_policy(&c).hidden, 512);
    }

    /// What broke: `PolicyConfig::new` kept a hidden TWR range and 14 bins, so two continuous
    /// knobs failed with "2 ranges but 1 bin counts" unless bins were invented.
    #[test]
    fn continuous_spec_needs_no_bins_and_discrete_arch_says_it_needs_them() {
        let two =
            ConditioningSpec::continuous(vec![CondRange::new(0.0, 1.0), CondRange::new(-2.0, 2.0)]);
        for a in [
            Architecture::NaiveC,
            Architecture::FilmC,
            Architecture::FilmStarC,
        ] {
            assert!(
                PolicyConfig::new(a, 5, 2, two.clone()).validate().is_ok(),
                "{a}"
            );
        }
        for a in [
            Architecture::NaiveD,
            Architecture::MultiheadD,
            Architecture::FilmStarD,
        ] {
            let e = PolicyConfig::new(a, 5, 2, two.clone())
                .validate()
                .unwrap_err()
                .to_string();
            assert!(e.contains("needs one bin count per dimension"), "{a}: {e}");
            let ok = PolicyConfig::new(a, 5, 2, two.clone().with_bins(vec![3, 4]));
            assert!(ok.validate().is_ok(), "{a}");
        }
        assert!(two.with_bins(vec![3]).validate().is_err());
    }

    /// Files written before the explicit spec (every field present, bins on a `-c` policy) load.
    #[test]
    fn config_of_files_written_before_loads() {
        let j = r#"{"architecture":"film*-c","obs_dim":18,"action_dim":4,"conditioning":{"ranges":[{"lo":1.6,"hi":4.5}],"bins":[14]},"hidden":128,"activation":{"kind":"leaky_relu","negative_slope":0.2},"log_std_init":-0.5,"film_generator":{"kind":"linear"}}"#;
        let c: PolicyConfig = serde_json::from_str(j).expect("old config");
        assert_eq!(c.conditioning.bins, [14]);
        assert!(c.validate().is_ok());
    }
}
