//! The racing recipe's PPO settings: where they differ from `rl`'s task-independent defaults.

use rl::PpoConfig;

/// PPO for the racing task: [`PpoConfig::default`] (the common CleanRL / Stable-Baselines3
/// defaults) with the rollout of the UZH racing setup (DESIGN.md section 6): 250 steps per env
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
}
