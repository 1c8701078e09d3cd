//! Configurations: the architecture choice, the conditioning spec, policy and value sizes.
//!
//! The policy's configuration types ([`Architecture`], [`ConditioningSpec`], [`PolicyConfig`],
//! [`LogStdMode`]) and the size limits are `ucnc-deploy`'s, re-exported: one definition for
//! the trainer, which writes a file's `config` metadata, and the robot, which reads it (the
//! `no_std` crate cannot depend on this one). Their checks return `ucnc_deploy::Error`, which
//! `?` turns into a [`PolicyError`] (a config error into [`PolicyError::InvalidConfig`], with
//! the same message). [`ValueConfig`] is this crate's.

use ::deploy::limits::{check_params, check_size, mlp_params};
use film::{Activation, CondRange};
use serde::{Deserialize, Serialize};

use crate::error::PolicyError;

pub use ::deploy::limits::{
    MAX_ACTION_DIM, MAX_BINS, MAX_COND_DIM, MAX_HEADS, MAX_OBS_DIM, MAX_PARAMS, MAX_WIDTH,
};
pub use ::deploy::{Architecture, ConditioningSpec, Encoding, LogStdMode, PolicyConfig, Wiring};

fn default_value_hidden() -> usize {
    512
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
        check_params(
            "value network",
            mlp_params(self.obs_dim + self.cond_dim(), self.hidden, 1),
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn value_config_follows_the_policy_and_validates() {
        // two knobs, width 64: the value net sees both, 4x wider
        let knobs = vec![CondRange::new(1.6, 4.5), CondRange::new(-45.0, 45.0)];
        let c = PolicyConfig::new(
            Architecture::NaiveC,
            6,
            2,
            ConditioningSpec::continuous(knobs),
        )
        .with_hidden(64);
        let v = ValueConfig::for_policy(&c);
        assert_eq!((v.obs_dim, v.cond_dim(), v.hidden), (6, 2, 256));
        assert!(v.validate().is_ok());
        let j = serde_json::to_string(&v).unwrap_or_default();
        assert_eq!(
            serde_json::from_str::<ValueConfig>(&j).ok(),
            Some(v.clone())
        );
        assert!(v.clone().with_hidden(MAX_WIDTH + 1).validate().is_err());
        assert!(ValueConfig::new(3, vec![CondRange::new(1.0, 1.0)])
            .validate()
            .is_err());
        // a config error of `ucnc-deploy` is this crate's `InvalidConfig`, same message
        let e = PolicyError::from(
            PolicyConfig::new(Architecture::NaiveD, 3, 2, ConditioningSpec::none())
                .validate()
                .unwrap_err(),
        );
        assert!(matches!(e, PolicyError::InvalidConfig(_)), "{e:?}");
        assert!(e.to_string().starts_with("invalid configuration: "), "{e}");
    }

    /// Files written before the explicit spec (every field present, bins on a `-c` policy) load.
    #[test]
    fn config_of_files_written_before_loads() {
        let j = r#"{"architecture":"film*-c","obs_dim":18,"action_dim":4,"conditioning":{"ranges":[{"lo":1.6,"hi":4.5}],"bins":[14]},"hidden":128,"activation":{"kind":"leaky_relu","negative_slope":0.2},"log_std_init":-0.5,"film_generator":{"kind":"linear"}}"#;
        let c: PolicyConfig = serde_json::from_str(j).expect("old config");
        assert_eq!(c.conditioning.bins, [14]);
        assert!(c.validate().is_ok());
        assert_eq!(serde_json::to_string(&c).ok().as_deref(), Some(j));
    }
}
