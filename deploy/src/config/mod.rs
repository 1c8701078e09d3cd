//! The policy configuration stored in a file's metadata (`config`, JSON), and its checks: the
//! one definition of the toolkit's config types (`ucnc-policies` and `ucnc-film` re-export
//! them), with no_std + alloc serde.
//!
//! The JSON is what `ucnc-policies`' `Policy::save` writes, read with the same field names,
//! defaults and strictness (unknown fields are errors), e.g.
//! `{"architecture":"film*-c","obs_dim":46,"action_dim":4,"conditioning":{"ranges":[{"lo":1.6,"hi":4.5}],"bins":[14]},"hidden":128,"activation":{"kind":"leaky_relu","negative_slope":0.2},"log_std_init":-0.5,"film_generator":{"kind":"linear"}}`.

mod arch;
mod knobs;
mod layers;

use alloc::format;
use alloc::string::ToString;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::limits::{
    check_params, check_size, mlp_params, MAX_ACTION_DIM, MAX_GENERATOR_LAYERS, MAX_HEADS,
    MAX_OBS_DIM, MAX_WIDTH,
};

pub use arch::{Architecture, Encoding, Wiring};
pub use knobs::{CondRange, ConditioningSpec, Warp};
pub use layers::{Activation, GeneratorConfig};

/// How the policy's log standard deviation is parameterized in training (the forward computes
/// the mean and only checks the extra tensor's shape).
///
/// - `Shared`: one learned vector `s (a,)` for every state and conditioning, the usual PPO
///   Gaussian.
/// - `Conditioned`: `ln sigma(c) = s + S e(c)`, with `e(c)` the encoded conditioning the
///   architecture sees (`encoded_cond_dim` wide: the normalized knob of a `-c` network, the
///   one-hot bins of a `-d` one) and `S (a, enc)` learned (tensor `log_std_cond`), initialized
///   to 0 (so a fresh policy is the shared one). A shared `s` is one exploration noise for
///   every knob setting; a family of fixed-knob policies would each learn its own, and this
///   lets a conditioned policy do the same. Not for `fixed` (it has no conditioning).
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

/// Configuration of a policy network (two hidden layers, docs/DESIGN.md section 2), as stored
/// in a policy file's `config` metadata.
///
/// The architecture, the sizes and the conditioning are required ([`PolicyConfig::new`]); the
/// rest has the paper's defaults and `with_*` setters. In a file, `architecture`, `obs_dim`,
/// `action_dim` and `conditioning` must be present.
///
/// ```
/// use ucnc_deploy::{Architecture, CondRange, ConditioningSpec, PolicyConfig};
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
    /// Initial value of every entry of the learned log-std (training; docs/DESIGN.md
    /// section 6). Default -0.5.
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

impl PolicyConfig {
    /// A config with the required fields and the paper's defaults: width 128, LeakyReLU(0.2),
    /// initial log-std -0.5, a linear FiLM generator, a shared log-std.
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

    /// Parses the `config` JSON of a policy file and checks it ([`PolicyConfig::validate`]).
    pub fn from_json(json: &str) -> Result<Self> {
        let cfg: PolicyConfig = serde_json::from_str(json).map_err(|e| Error::Metadata {
            key: "config",
            reason: e.to_string(),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// This config with hidden width `hidden`.
    pub fn with_hidden(self, hidden: usize) -> Self {
        Self { hidden, ..self }
    }

    /// This config with hidden-layer nonlinearity `activation`.
    pub fn with_activation(self, activation: Activation) -> Self {
        Self { activation, ..self }
    }

    /// This config with initial log-std `log_std_init`.
    pub fn with_log_std_init(self, log_std_init: f32) -> Self {
        Self {
            log_std_init,
            ..self
        }
    }

    /// This config with log-std parameterization `log_std`.
    pub fn with_log_std(self, log_std: LogStdMode) -> Self {
        Self { log_std, ..self }
    }

    /// This config with FiLM generator `film_generator`.
    pub fn with_film_generator(self, film_generator: GeneratorConfig) -> Self {
        Self {
            film_generator,
            ..self
        }
    }

    /// Raw conditioning length `d` (number of knobs).
    pub fn cond_dim(&self) -> usize {
        self.conditioning.dim()
    }

    /// Width of the encoded conditioning the network sees: `d` (continuous), `sum K_i`
    /// (one-hot) or 0 (`fixed`).
    pub fn encoded_cond_dim(&self) -> usize {
        match self.architecture.wiring().encoding {
            None => 0,
            Some(Encoding::OneHot) => self.conditioning.bins.iter().sum(),
            Some(Encoding::Continuous) => self.conditioning.dim(),
        }
    }

    /// Number of output heads: `H = prod K_i` for `multihead-d`, else 1 (call on a validated
    /// config).
    pub fn heads(&self) -> usize {
        if self.architecture.wiring().multihead {
            self.conditioning.bins.iter().product()
        } else {
            1
        }
    }

    /// Checks every field, with the limits of [`crate::limits`]; `fixed` accepts
    /// `cond_dim = 0`, the others need `cond_dim >= 1`.
    pub fn validate(&self) -> Result<()> {
        let spec = &self.conditioning;
        let wiring = self.architecture.wiring();
        spec.validate()?;
        if self.architecture.is_discrete() && !spec.has_bins() {
            return Err(Error::InvalidConfig(format!(
                "{} one-hot encodes the conditioning and needs one bin count per dimension \
                 ({} ranges, {} bin counts): use ConditioningSpec::discrete(ranges, bins) \
                 (`conditioning.bins` in a file)",
                self.architecture,
                spec.ranges.len(),
                spec.bins.len()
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
        let (w, a, e) = (
            self.hidden as u128,
            self.action_dim as u128,
            self.encoded_cond_dim() as u128,
        );
        // Trunk `(n + e) -> w -> w` (the encoding concatenated at most), the output heads
        // (multihead-d: one `w -> a` head per joint bin) and the FiLM generator `e -> 2w`.
        let heads = if wiring.multihead {
            spec.bins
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
                check_size(
                    "film_generator.hidden_layers",
                    hidden_layers,
                    MAX_GENERATOR_LAYERS,
                )?;
                let h = hidden as u128;
                e * h
                    + h
                    + (hidden_layers as u128).saturating_sub(1) * (h * h + h)
                    + h * 2 * w
                    + 2 * w
            }
        };
        check_params(
            "network",
            mlp_params(self.obs_dim + self.encoded_cond_dim(), self.hidden, 0)
                + heads * (w * a + a)
                + generator,
        )?;
        if self.architecture.uses_conditioning() && self.cond_dim() == 0 {
            return Err(Error::InvalidConfig(format!(
                "{} needs at least one conditioning dimension",
                self.architecture
            )));
        }
        if !self.log_std_init.is_finite() {
            return Err(Error::InvalidConfig("log_std_init must be finite".into()));
        }
        if self.log_std == LogStdMode::Conditioned && self.encoded_cond_dim() == 0 {
            return Err(Error::InvalidConfig(format!(
                "log_std = \"conditioned\" needs an architecture that sees the conditioning, \
                 not {}",
                self.architecture
            )));
        }
        if wiring.film {
            // (width and encoded width are >= 1 here: checked above)
            self.film_generator.validate()?;
        }
        if wiring.multihead && heads > MAX_HEADS as u128 {
            return Err(Error::InvalidConfig(format!(
                "multihead-d would need {heads} heads (product of bins); at most {MAX_HEADS}"
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use alloc::vec;

    #[test]
    fn reads_the_files_config() {
        let j = r#"{"architecture":"film*-c","obs_dim":46,"action_dim":4,"conditioning":{"ranges":[{"lo":1.6,"hi":4.5}],"bins":[14]},"hidden":128,"activation":{"kind":"leaky_relu","negative_slope":0.2},"log_std_init":-0.5,"film_generator":{"kind":"linear"}}"#;
        let c = PolicyConfig::from_json(j).expect("config");
        assert_eq!(c.architecture, Architecture::FilmStarC);
        assert_eq!((c.obs_dim, c.action_dim, c.hidden), (46, 4, 128));
        assert_eq!(c.conditioning.ranges, [CondRange::new(1.6, 4.5)]);
        assert_eq!(c.conditioning.bins, [14]);
        assert_eq!(c.encoded_cond_dim(), 1);
        // written back byte for byte (the shared log-std is not written)
        assert_eq!(serde_json::to_string(&c).ok().as_deref(), Some(j));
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

    #[test]
    fn config_serde_and_validate() {
        let c = PolicyConfig::new(
            Architecture::FilmStarC,
            18,
            4,
            ConditioningSpec::discrete(vec![CondRange::new(1.6, 4.5)], vec![14]),
        );
        assert!(c.validate().is_ok());
        let j = serde_json::to_string(&c).unwrap_or_default();
        assert_eq!(serde_json::from_str::<PolicyConfig>(&j).ok(), Some(c));
        assert!(serde_json::from_str::<PolicyConfig>(r#"{"hiden": 3}"#).is_err());
        let mut bad = PolicyConfig::new(Architecture::FilmC, 3, 2, ConditioningSpec::none());
        assert!(bad.validate().is_err());
        bad.architecture = Architecture::Fixed;
        assert!(bad.validate().is_ok());
    }

    /// What broke: `PolicyConfig::new` kept a hidden TWR range and 14 bins, so two continuous
    /// knobs failed with "2 ranges but 1 bin counts" unless bins were invented.
    #[test]
    fn continuous_spec_needs_no_bins_and_discrete_arch_says_it_needs_them() {
        let two =
            ConditioningSpec::continuous(vec![CondRange::new(0.0, 1.0), CondRange::new(-2.0, 2.0)]);
        for a in Architecture::ALL {
            let cfg = PolicyConfig::new(a, 5, 2, two.clone());
            if !a.is_discrete() {
                assert!(cfg.validate().is_ok(), "{a}");
                continue;
            }
            let e = cfg
                .validate()
                .map_err(|e| e.to_string())
                .err()
                .unwrap_or_default();
            assert!(e.contains("needs one bin count per dimension"), "{a}: {e}");
            let ok = PolicyConfig::new(a, 5, 2, two.clone().with_bins(vec![3, 4]));
            assert!(ok.validate().is_ok(), "{a}");
        }
        assert!(two.with_bins(vec![3]).validate().is_err());
    }
}
