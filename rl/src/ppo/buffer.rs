//! The rollout buffer: what one rollout records per row (step-major, `(n_steps, num_envs,
//! ...)`), filled by the collection (`rollout`, `parts`) and read by the optimization
//! (`update`, `minibatch` and the learners).

/// Flat rollout storage, row-major `(n_steps, num_envs, ...)`.
#[derive(Default)]
pub(super) struct Rollout {
    pub(super) obs: Vec<f32>,
    pub(super) cond: Vec<f32>,
    pub(super) actions: Vec<f32>,
    pub(super) logp: Vec<f32>,
    pub(super) values: Vec<f32>,
    pub(super) rewards: Vec<f32>,
    pub(super) terminated: Vec<bool>,
    pub(super) truncated: Vec<bool>,
    pub(super) final_values: Vec<f32>,
    /// Flat path: the rows (`step * num_envs + env`) whose final observation is still to be
    /// valued, and those observations and their conditioning.
    pub(super) final_rows: Vec<usize>,
    pub(super) final_obs: Vec<f32>,
    pub(super) final_cond: Vec<f32>,
    pub(super) last_values: Vec<f32>,
    pub(super) advantages: Vec<f32>,
    pub(super) returns: Vec<f32>,
    /// Kickstarting: the teacher's action per row and the row's imitation weight.
    pub(super) kick_labels: Vec<f32>,
    pub(super) kick_weights: Vec<f32>,
}

impl Rollout {
    /// Flat path: the final observation `obs` (with `cond`) of rollout row `row`, to be
    /// valued after the rollout in one batch.
    pub(super) fn defer_final_value(&mut self, row: usize, obs: &[f32], cond: &[f32]) {
        self.final_rows.push(row);
        self.final_obs.extend_from_slice(obs);
        self.final_cond.extend_from_slice(cond);
    }

    /// Empties the per-step records for the next rollout (the GAE and kickstarting
    /// buffers are resized where they are filled).
    pub(super) fn clear(&mut self) {
        self.obs.clear();
        self.cond.clear();
        self.actions.clear();
        self.logp.clear();
        self.values.clear();
        self.rewards.clear();
        self.terminated.clear();
        self.truncated.clear();
        self.final_values.clear();
        self.final_rows.clear();
        self.final_obs.clear();
        self.final_cond.clear();
    }
}
