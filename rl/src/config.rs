//! PPO hyper-parameters.

use serde::{Deserialize, Serialize};

use crate::error::{Result, RlError};
use crate::optim::AdamWConfig;

/// Learning-rate schedule over the training run.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LrSchedule {
    /// `lr(t) = learning_rate`.
    Constant,
    /// Linear annealing to zero: `lr(t) = learning_rate * (1 - steps_done / total_steps)`,
    /// evaluated at the start of each update (as Stable-Baselines3 / CleanRL).
    Linear,
    /// KL-adaptive (as rsl_rl's `adaptive` schedule, used by legged_gym): starts at
    /// `learning_rate`; after each minibatch's approximate KL `k` (the k3 estimator of
    /// [`crate::loss::PpoTerms::approx_kl`], before its step) the rate is divided by 1.5 when
    /// `k > 2 target_kl` and multiplied by 1.5 when `k < target_kl / 2`, kept in
    /// `[1e-5, 1e-2]`. The current rate is part of the checkpoint.
    /// TOML: `lr_schedule = { adaptive-kl = { target_kl = 0.01 } }`.
    AdaptiveKl {
        /// The KL the rate steers to, > 0.
        target_kl: f32,
    },
}

impl LrSchedule {
    /// Smallest and largest rate of [`LrSchedule::AdaptiveKl`].
    pub const ADAPTIVE_BOUNDS: (f64, f64) = (1e-5, 1e-2);

    /// The adaptive rate after a minibatch with approximate KL `kl` (unchanged for the other
    /// schedules).
    pub fn adapt(&self, lr: f64, kl: f64) -> f64 {
        match *self {
            LrSchedule::AdaptiveKl { target_kl } => {
                let t = target_kl as f64;
                let (lo, hi) = Self::ADAPTIVE_BOUNDS;
                if kl > 2.0 * t {
                    (lr / 1.5).max(lo)
                } else if kl < 0.5 * t {
                    (lr * 1.5).min(hi)
                } else {
                    lr
                }
            }
            _ => lr,
        }
    }
}

/// PPO configuration (Schulman et al. 2017, clipped surrogate objective).
///
/// Defaults are the common PPO defaults for continuous control, task-independent: CleanRL's
/// `ppo_continuous_action` script (github.com/vwxyzjn/cleanrl; Huang et al. 2022, "The 37 Implementation Details of PPO":
/// 2048 steps, 32 minibatches, 10 epochs, lr 3e-4 annealed linearly, Adam eps 1e-5, gamma
/// 0.99, GAE 0.95, clip 0.2, value coefficient 0.5, no entropy bonus, max_grad_norm 0.5,
/// advantage and observation normalization), which are also Stable-Baselines3's `PPO`
/// defaults where both define the setting (SB3 leaves the value loss unclipped, as here, and
/// the rewards unscaled). A task's own recipe overrides fields, e.g. the racing recipe of the
/// `racing` crate (250 steps per env, 8 minibatches). The rollout batch is
/// `n_steps * num_envs` samples, split into `num_minibatches` equal minibatches per epoch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Steps collected per env per rollout. Default 2048 (CleanRL `num_steps`, SB3 `n_steps`).
    pub n_steps: usize,
    /// Passes over each rollout batch. Default 10.
    pub n_epochs: usize,
    /// Minibatches per epoch; must divide `n_steps * num_envs`. Default 32 (CleanRL
    /// `num_minibatches`; SB3's 64-sample minibatches of one env's 2048 steps).
    pub num_minibatches: usize,
    /// Discount factor `gamma` per step, in `[0, 1]`. Default 0.99.
    pub gamma: f32,
    /// GAE `lambda` in `[0, 1]`. Default 0.95.
    pub gae_lambda: f32,
    /// Probability-ratio clip `epsilon` (ratio kept in `[1 - eps, 1 + eps]`), > 0. Default 0.2.
    pub clip_range: f32,
    /// Value clip: if set, `V` may move at most this far from the rollout's value estimate
    /// (loss is the max of the clipped and unclipped squared errors). Default `None`.
    pub clip_range_vf: Option<f32>,
    /// Weight of the value loss `0.5 (V - R)^2`. Default 0.5.
    pub vf_coef: f32,
    /// Weight of the entropy bonus. Default 0.0.
    pub ent_coef: f32,
    /// Global gradient-norm bound over policy and value parameters together. Default 0.5.
    pub max_grad_norm: f32,
    /// Initial learning rate of AdamW. Default 3e-4.
    pub learning_rate: f64,
    /// Learning-rate schedule. Default [`LrSchedule::Linear`].
    pub lr_schedule: LrSchedule,
    /// AdamW moments / weight decay. Default beta (0.9, 0.999), eps 1e-5, no decay.
    pub adam: AdamWConfig,
    /// Stop an update's remaining epochs once a minibatch's approximate KL
    /// `mean((r - 1) - ln r)` exceeds `1.5 * target_kl` (SB3 convention). Default `None`.
    pub target_kl: Option<f32>,
    /// Normalize advantages per minibatch to zero mean, unit std. Default true.
    pub normalize_advantage: bool,
    /// Keep running observation statistics and freeze them into the networks before every
    /// rollout. Default true.
    pub normalize_obs: bool,
    /// Added to the running variance before the square root: `std = sqrt(var + eps)`. Default 1e-8.
    pub obs_norm_eps: f64,
    /// Divide rewards by the running std of the discounted return
    /// ([`crate::normalize::RewardScaler`]). Default false.
    pub scale_rewards: bool,
    /// For the first this many updates of a run only the value network learns (the policy's
    /// learning rate is 0): for fine-tuning a trained policy with a fresh value network, whose
    /// first, poor value estimates would otherwise give the policy noisy advantages. Default 0.
    pub policy_warmup_updates: u64,
    /// Arithmetic of the raw-buffer learner's matrix products
    /// ([`policies::fused::Matmul`]): `"f32"` (default) or `"bf16"` (AMX tiles, `f32`
    /// accumulation; needs a CPU with AMX-BF16, [`policies::amx::available`]). The rollout's
    /// inference stays `f32`.
    pub matmul: policies::fused::Matmul,
    /// The value network's arithmetic when it should differ from the policy's `matmul`
    /// (e.g. `"f32"` beside a `"bf16"` policy, or the reverse). Default none: `matmul`.
    pub value_matmul: Option<policies::fused::Matmul>,
    /// With `normalize_advantage`, normalize within this many groups of each minibatch
    /// instead of over the whole: the rows sorted by their first conditioning value and cut
    /// into groups of equal count (quantiles; ties in row order), each brought to zero mean
    /// and unit std on its own. So every part of the conditioning range weighs the same in
    /// the policy gradient whatever the scale of its returns (e.g. a slow setting of the knob
    /// earning less progress reward per step). Default 1 (the whole minibatch); ignored
    /// without conditioning. Not written to config files while 1.
    #[serde(skip_serializing_if = "is_one")]
    pub advantage_groups: usize,
}

fn is_one(x: &usize) -> bool {
    *x == 1
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            n_steps: 2048,
            n_epochs: 10,
            num_minibatches: 32,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_range: 0.2,
            clip_range_vf: None,
            vf_coef: 0.5,
            ent_coef: 0.0,
            max_grad_norm: 0.5,
            learning_rate: 3e-4,
            lr_schedule: LrSchedule::Linear,
            adam: AdamWConfig::default(),
            target_kl: None,
            normalize_advantage: true,
            normalize_obs: true,
            obs_norm_eps: 1e-8,
            scale_rewards: false,
            policy_warmup_updates: 0,
            matmul: policies::fused::Matmul::F32,
            value_matmul: None,
            advantage_groups: 1,
        }
    }
}

fn finite_pos(field: &'static str, x: f64) -> Result<()> {
    RlError::require(x > 0.0 && x.is_finite(), field, "> 0 and finite", x)
}

fn finite_nonneg(field: &'static str, x: f64) -> Result<()> {
    RlError::require(x >= 0.0 && x.is_finite(), field, ">= 0 and finite", x)
}

fn unit(field: &'static str, x: f64) -> Result<()> {
    RlError::require((0.0..=1.0).contains(&x), field, "in [0, 1]", x)
}

impl PpoConfig {
    /// Check every field on its own (sizes that depend on the env are checked by
    /// [`PpoConfig::validate_for`]). Nothing here depends on the machine: a config valid on one
    /// machine is valid on all; whether this one can run it is [`PpoConfig::check_machine`].
    pub fn validate(&self) -> Result<()> {
        if self.n_steps == 0 {
            return Err(RlError::config("n_steps", "must be >= 1"));
        }
        if self.n_epochs == 0 {
            return Err(RlError::config("n_epochs", "must be >= 1"));
        }
        if self.num_minibatches == 0 {
            return Err(RlError::config("num_minibatches", "must be >= 1"));
        }
        if self.advantage_groups == 0 {
            return Err(RlError::config("advantage_groups", "must be >= 1"));
        }
        unit("gamma", self.gamma as f64)?;
        unit("gae_lambda", self.gae_lambda as f64)?;
        finite_pos("clip_range", self.clip_range as f64)?;
        if let Some(c) = self.clip_range_vf {
            finite_pos("clip_range_vf", c as f64)?;
        }
        finite_nonneg("vf_coef", self.vf_coef as f64)?;
        finite_nonneg("ent_coef", self.ent_coef as f64)?;
        finite_pos("max_grad_norm", self.max_grad_norm as f64)?;
        finite_pos("learning_rate", self.learning_rate)?;
        if let Some(k) = self.target_kl {
            finite_pos("target_kl", k as f64)?;
        }
        if let LrSchedule::AdaptiveKl { target_kl } = self.lr_schedule {
            finite_pos("lr_schedule.adaptive-kl.target_kl", target_kl as f64)?;
        }
        finite_pos("obs_norm_eps", self.obs_norm_eps)?;
        self.adam.validate()
    }

    /// Whether this machine can run the config: `bf16` products ([`PpoConfig::matmul`],
    /// [`PpoConfig::value_matmul`]) need AMX-BF16 ([`policies::amx::available`]). Checked by
    /// [`crate::Trainer::new`], apart from [`PpoConfig::validate`], so that a config written on
    /// one machine still parses on another, which refuses only to train it.
    pub fn check_machine(&self) -> Result<()> {
        let bf16 = policies::fused::Matmul::Bf16;
        if (self.matmul == bf16 || self.value_matmul == Some(bf16)) && !policies::amx::available() {
            return Err(RlError::config(
                if self.matmul == bf16 {
                    "matmul"
                } else {
                    "value_matmul"
                },
                "\"bf16\" needs a CPU with AMX-BF16 (Intel Xeon 4th generation or later) and \
                 Linux granting the tile state; this machine has neither or refused: use \"f32\"",
            ));
        }
        Ok(())
    }

    /// [`PpoConfig::validate`] plus the checks that need the number of envs: the rollout batch
    /// `n_steps * num_envs` must split into `num_minibatches` equal, non-empty minibatches.
    pub fn validate_for(&self, num_envs: usize) -> Result<()> {
        self.validate()?;
        if num_envs == 0 {
            return Err(RlError::config("num_envs", "the environment has no envs"));
        }
        let batch = self.n_steps * num_envs;
        if !batch.is_multiple_of(self.num_minibatches) || batch < self.num_minibatches {
            return Err(RlError::config(
                "num_minibatches",
                format!(
                    "must divide the rollout batch n_steps * num_envs = {} * {} = {batch}, got {}",
                    self.n_steps, num_envs, self.num_minibatches
                ),
            ));
        }
        Ok(())
    }

    /// Parse a TOML document (unknown keys are errors, missing keys take their defaults) and
    /// [`PpoConfig::validate`] it.
    pub fn from_toml_str(text: &str) -> Result<Self> {
        let cfg: PpoConfig =
            toml::from_str(text).map_err(|e| RlError::config("toml", e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Samples per rollout, `n_steps * num_envs`.
    pub fn batch_size(&self, num_envs: usize) -> usize {
        self.n_steps * num_envs
    }

    /// Learning rate at the start of an update, after `steps_done` of `total_steps` env steps.
    pub fn lr_at(&self, steps_done: u64, total_steps: u64) -> f64 {
        match self.lr_schedule {
            // The adaptive rate is the trainer's state; this is its start.
            LrSchedule::Constant | LrSchedule::AdaptiveKl { .. } => self.learning_rate,
            LrSchedule::Linear => {
                let frac = if total_steps == 0 {
                    1.0
                } else {
                    1.0 - (steps_done as f64 / total_steps as f64).min(1.0)
                };
                self.learning_rate * frac
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid() {
        PpoConfig::default().validate_for(100).unwrap();
        PpoConfig::default().check_machine().unwrap();
    }

    /// A `bf16` config is a valid config on every machine (it parses and validates where it
    /// cannot run); only `check_machine` asks for AMX-BF16, naming the field that needs it.
    #[test]
    fn bf16_configs_validate_everywhere_and_run_only_with_amx() {
        use policies::fused::Matmul::Bf16;
        let amx = policies::amx::available();
        for (cfg, field) in [
            (
                PpoConfig {
                    matmul: Bf16,
                    ..PpoConfig::default()
                },
                "matmul",
            ),
            (
                PpoConfig {
                    value_matmul: Some(Bf16),
                    ..PpoConfig::default()
                },
                "value_matmul",
            ),
        ] {
            cfg.validate_for(100).unwrap();
            match cfg.check_machine() {
                Ok(()) => assert!(amx, "{field}: bf16 accepted without AMX-BF16"),
                Err(e) => {
                    assert!(!amx, "{field}: refused with AMX-BF16 present: {e}");
                    assert_eq!(field_of(e), field);
                }
            }
        }
        let text = "matmul = \"bf16\"\n";
        assert_eq!(PpoConfig::from_toml_str(text).unwrap().matmul, Bf16);
    }

    fn field_of(e: RlError) -> &'static str {
        match e {
            RlError::InvalidConfig { field, .. } => field,
            other => panic!("expected InvalidConfig, got {other}"),
        }
    }

    #[test]
    fn bad_values_are_rejected_by_name() {
        let d = PpoConfig::default();
        let cases: Vec<(PpoConfig, &str)> = vec![
            (
                PpoConfig {
                    num_minibatches: 0,
                    ..d.clone()
                },
                "num_minibatches",
            ),
            (
                PpoConfig {
                    n_steps: 0,
                    ..d.clone()
                },
                "n_steps",
            ),
            (
                PpoConfig {
                    n_epochs: 0,
                    ..d.clone()
                },
                "n_epochs",
            ),
            (
                PpoConfig {
                    learning_rate: -1e-3,
                    ..d.clone()
                },
                "learning_rate",
            ),
            (
                PpoConfig {
                    learning_rate: f64::NAN,
                    ..d.clone()
                },
                "learning_rate",
            ),
            (
                PpoConfig {
                    gamma: 1.5,
                    ..d.clone()
                },
                "gamma",
            ),
            (
                PpoConfig {
                    gae_lambda: -0.1,
                    ..d.clone()
                },
                "gae_lambda",
            ),
            (
                PpoConfig {
                    clip_range: 0.0,
                    ..d.clone()
                },
                "clip_range",
            ),
            (
                PpoConfig {
                    clip_range_vf: Some(-1.0),
                    ..d.clone()
                },
                "clip_range_vf",
            ),
            (
                PpoConfig {
                    max_grad_norm: 0.0,
                    ..d.clone()
                },
                "max_grad_norm",
            ),
            (
                PpoConfig {
                    ent_coef: -0.1,
                    ..d.clone()
                },
                "ent_coef",
            ),
            (
                PpoConfig {
                    target_kl: Some(0.0),
                    ..d.clone()
                },
                "target_kl",
            ),
            (
                PpoConfig {
                    advantage_groups: 0,
                    ..d.clone()
                },
                "advantage_groups",
            ),
        ];
        for (cfg, field) in cases {
            assert_eq!(field_of(cfg.validate().unwrap_err()), field);
        }
    }

    #[test]
    fn batch_must_divide_into_minibatches() {
        let cfg = PpoConfig {
            n_steps: 10,
            num_minibatches: 3,
            ..Default::default()
        };
        let e = cfg.validate_for(4).unwrap_err();
        assert_eq!(field_of(e), "num_minibatches");
        cfg.validate_for(3).unwrap();
        assert_eq!(
            field_of(PpoConfig::default().validate_for(0).unwrap_err()),
            "num_envs"
        );
    }

    /// `advantage_groups` is written only where it differs from 1, so configs that do not use
    /// it read the same in builds without it.
    #[test]
    fn advantage_groups_are_written_only_when_set() {
        let d = PpoConfig::default();
        assert!(!toml::to_string(&d).unwrap().contains("advantage_groups"));
        let g = PpoConfig {
            advantage_groups: 7,
            ..d
        };
        let text = toml::to_string(&g).unwrap();
        assert!(text.contains("advantage_groups = 7"), "{text}");
        assert_eq!(PpoConfig::from_toml_str(&text).unwrap(), g);
    }

    #[test]
    fn unknown_fields_are_rejected() {
        let e = serde_json::from_str::<PpoConfig>(r#"{"n_stepz": 3}"#).unwrap_err();
        assert!(e.to_string().contains("n_stepz"), "{e}");
        let ok: PpoConfig =
            serde_json::from_str(r#"{"n_steps": 3, "lr_schedule": "constant"}"#).unwrap();
        assert_eq!(ok.n_steps, 3);
        assert_eq!(ok.lr_schedule, LrSchedule::Constant);
        assert_eq!(ok.n_epochs, 10);
    }

    #[test]
    fn toml_round_trip_and_errors() {
        let cfg = PpoConfig::from_toml_str(
            "n_steps = 64\ntarget_kl = 0.02\n[adam]\nweight_decay = 0.01\n",
        )
        .unwrap();
        assert_eq!(cfg.n_steps, 64);
        assert_eq!(cfg.target_kl, Some(0.02));
        assert_eq!(cfg.adam.weight_decay, 0.01);
        assert_eq!(cfg.gamma, 0.99);
        assert!(matches!(
            PpoConfig::from_toml_str("gama = 0.9"),
            Err(RlError::InvalidConfig { field: "toml", .. })
        ));
        assert!(matches!(
            PpoConfig::from_toml_str("learning_rate = -1.0"),
            Err(RlError::InvalidConfig {
                field: "learning_rate",
                ..
            })
        ));
    }

    #[test]
    fn linear_schedule_hand_values() {
        let cfg = PpoConfig {
            learning_rate: 1e-3,
            ..Default::default()
        };
        assert_eq!(cfg.lr_at(0, 100), 1e-3);
        assert!((cfg.lr_at(25, 100) - 7.5e-4).abs() < 1e-12);
        assert_eq!(cfg.lr_at(200, 100), 0.0);
    }

    /// target 0.01: KL 0.03 > 0.02 divides by 1.5, KL 0.004 < 0.005 multiplies, KL 0.01
    /// keeps; the bounds hold; the TOML form parses.
    #[test]
    fn adaptive_kl_schedule_hand_values() {
        let s = LrSchedule::AdaptiveKl { target_kl: 0.01 };
        assert!((s.adapt(3e-4, 0.03) - 2e-4).abs() < 1e-15);
        assert!((s.adapt(2e-4, 0.004) - 3e-4).abs() < 1e-15);
        assert_eq!(s.adapt(3e-4, 0.01), 3e-4);
        assert_eq!(s.adapt(1e-5, 1.0), 1e-5);
        assert_eq!(s.adapt(9e-3, 0.0), 1e-2);
        assert_eq!(LrSchedule::Linear.adapt(3e-4, 1.0), 3e-4);
        let cfg = PpoConfig::from_toml_str("lr_schedule = { adaptive-kl = { target_kl = 0.02 } }")
            .unwrap();
        assert_eq!(cfg.lr_schedule, LrSchedule::AdaptiveKl { target_kl: 0.02 });
        assert_eq!(cfg.lr_at(500, 1000), cfg.learning_rate);
        assert!(
            PpoConfig::from_toml_str("lr_schedule = { adaptive-kl = { target_kl = -1.0 } }")
                .is_err()
        );
    }
}
