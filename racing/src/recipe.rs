//! The racing recipe's PPO settings: where they differ from `rl`'s task-independent defaults.

use rl::PpoConfig;

/// PPO for the racing task: [`PpoConfig::default`] (the common CleanRL / Stable-Baselines3
/// defaults) with the rollout of the UZH racing setup (docs/DESIGN.md section 6): 250 steps per env
/// (5 s at 50 Hz; with 100 envs a 25,000-sample batch) in 8 minibatches. The default of
/// [`crate::train::TrainConfig::ppo`]; a `[ppo]` table in a training config overrides fields of
/// this, not of [`PpoConfig::default`].
pub fn racing_ppo() -> PpoConfig {
    PpoConfig {
        n_steps: 250,
        num_minibatches: 8,
        ..PpoConfig::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The recipe every racing run so far was trained with (the shipped default policy
    /// included): `PpoConfig::default()` before it became task-independent.
    #[test]
    fn racing_recipe_is_the_one_runs_were_trained_with() {
        let r = racing_ppo();
        assert_eq!((r.n_steps, r.n_epochs, r.num_minibatches), (250, 10, 8));
        assert_eq!((r.gamma, r.gae_lambda, r.clip_range), (0.99, 0.95, 0.2));
        assert_eq!(
            (r.learning_rate, r.lr_schedule),
            (3e-4, rl::LrSchedule::Linear)
        );
        assert_eq!((r.vf_coef, r.ent_coef, r.max_grad_norm), (0.5, 0.0, 0.5));
        assert!(r.normalize_obs && r.normalize_advantage && !r.scale_rewards);
        assert_eq!((r.clip_range_vf, r.target_kl), (None, None));
        r.validate_for(100).expect("valid for 100 envs");
    }

    /// What would have broken: with `PpoConfig::default()` task-independent, a `[ppo]` table
    /// that sets one field would silently take the other fields from it (2048 steps, 32
    /// minibatches) instead of the racing recipe.
    #[test]
    fn a_partial_ppo_table_keeps_the_racing_recipe() {
        use crate::train::TrainConfig;
        let c = TrainConfig::parse_toml("[ppo]\nn_epochs = 5\n").expect("parse");
        let want = PpoConfig {
            n_epochs: 5,
            ..racing_ppo()
        };
        assert_eq!(c.ppo, want);
        let c = TrainConfig::parse_toml("[ppo.adam]\neps = 1e-8\n").expect("parse");
        assert_eq!(
            (c.ppo.n_steps, c.ppo.num_minibatches, c.ppo.adam.eps),
            (250, 8, 1e-8)
        );
        let c = TrainConfig::parse_toml("seed = 3\n").expect("parse");
        assert_eq!(c.ppo, racing_ppo());
        assert!(TrainConfig::parse_toml("[ppo]\nn_stepz = 5\n").is_err());
    }
}
