//! Running mean / variance estimates (observation normalization, reward scaling).

use serde::{Deserialize, Serialize};

/// Per-dimension running mean and (population) variance in `f64`, merged batch by batch with
/// the parallel algorithm of Chan, Golub and LeVeque (1979):
///
/// with batch statistics `(mean_b, var_b, n_b)` and running `(mean_a, var_a, n_a)`,
/// `delta = mean_b - mean_a`, `n = n_a + n_b`,
/// `mean = mean_a + delta n_b / n`,
/// `M2 = var_a n_a + var_b n_b + delta^2 n_a n_b / n`, `var = M2 / n`.
///
/// Starts from `mean = 0`, `var = 1` and a pseudo count `epsilon = 1e-4` (as Stable-Baselines3's
/// `RunningMeanStd`), so the first batch practically replaces the prior.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    /// Running mean of each dimension.
    pub mean: Vec<f64>,
    /// Running population variance of each dimension.
    pub var: Vec<f64>,
    /// Number of samples seen (plus the initial pseudo count).
    pub count: f64,
}

impl RunningMeanStd {
    /// Initial pseudo count.
    pub const EPSILON_COUNT: f64 = 1e-4;

    /// A fresh estimate for `dim` dimensions: mean 0, variance 1, count 1e-4.
    pub fn new(dim: usize) -> Self {
        Self {
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
            count: Self::EPSILON_COUNT,
        }
    }

    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Merge a batch of `data.len() / dim` rows (row-major). Empty batches are ignored.
    ///
    /// # Shapes
    /// `data: (rows * dim,)`
    pub fn update(&mut self, data: &[f32]) {
        let dim = self.dim();
        if dim == 0 || data.is_empty() {
            return;
        }
        let rows = data.len() / dim;
        let mut mean_b = vec![0.0f64; dim];
        for row in data.chunks_exact(dim) {
            for (m, &x) in mean_b.iter_mut().zip(row) {
                *m += x as f64;
            }
        }
        mean_b.iter_mut().for_each(|m| *m /= rows as f64);
        let mut var_b = vec![0.0f64; dim];
        for row in data.chunks_exact(dim) {
            for ((v, &x), m) in var_b.iter_mut().zip(row).zip(&mean_b) {
                let d = x as f64 - m;
                *v += d * d;
            }
        }
        var_b.iter_mut().for_each(|v| *v /= rows as f64);
        self.merge_moments(&mean_b, &var_b, rows as f64);
    }

    /// Merge another estimate's moments (Chan et al.), e.g. from another worker.
    pub fn merge(&mut self, other: &RunningMeanStd) {
        self.merge_moments(&other.mean, &other.var, other.count);
    }

    fn merge_moments(&mut self, mean_b: &[f64], var_b: &[f64], n_b: f64) {
        let n_a = self.count;
        let n = n_a + n_b;
        for i in 0..self.dim() {
            let delta = mean_b[i] - self.mean[i];
            let m2 = self.var[i] * n_a + var_b[i] * n_b + delta * delta * n_a * n_b / n;
            self.mean[i] += delta * n_b / n;
            self.var[i] = m2 / n;
        }
        self.count = n;
    }

    /// The mean as `f32`, for [`policies::ConditionedPolicy::set_obs_normalizer`].
    pub fn mean_f32(&self) -> Vec<f32> {
        self.mean.iter().map(|&m| m as f32).collect()
    }

    /// `sqrt(var + eps)` as `f32`.
    pub fn std_f32(&self, eps: f64) -> Vec<f32> {
        self.var.iter().map(|&v| (v + eps).sqrt() as f32).collect()
    }
}

/// Reward scaling by the running standard deviation of the discounted return
/// (Engstrom et al. 2020, "Implementation matters"; SB3 `VecNormalize(norm_reward=True)`):
/// per env `R <- gamma R + r`, the running variance of `R` is updated each step, the learner sees
/// `r / sqrt(var(R) + 1e-8)`, and `R` restarts at 0 when an episode ends.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardScaler {
    /// Running variance estimate of the discounted return.
    pub rms: RunningMeanStd,
    /// Discounted return of each env's current episode.
    pub returns: Vec<f64>,
    /// Discount factor of the tracked return.
    pub gamma: f64,
}

impl RewardScaler {
    /// A fresh scaler for `num_envs` environments.
    pub fn new(num_envs: usize, gamma: f64) -> Self {
        Self {
            rms: RunningMeanStd::new(1),
            returns: vec![0.0; num_envs],
            gamma,
        }
    }

    /// Update with one step's raw rewards and episode-end flags; write the scaled rewards into `out`.
    pub fn scale(&mut self, rewards: &[f32], done: &[bool], out: &mut [f32]) {
        let mut ret32 = Vec::with_capacity(rewards.len());
        for (r, &x) in self.returns.iter_mut().zip(rewards) {
            *r = *r * self.gamma + x as f64;
            ret32.push(*r as f32);
        }
        self.rms.update(&ret32);
        let std = (self.rms.var[0] + 1e-8).sqrt();
        for ((o, &x), (r, &d)) in out
            .iter_mut()
            .zip(rewards)
            .zip(self.returns.iter_mut().zip(done))
        {
            *o = (x as f64 / std) as f32;
            if d {
                *r = 0.0;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    fn two_pass(data: &[f32], dim: usize) -> (Vec<f64>, Vec<f64>) {
        let rows = data.len() / dim;
        let mut mean = vec![0.0; dim];
        for r in data.chunks(dim) {
            for i in 0..dim {
                mean[i] += r[i] as f64 / rows as f64;
            }
        }
        let mut var = vec![0.0; dim];
        for r in data.chunks(dim) {
            for i in 0..dim {
                var[i] += (r[i] as f64 - mean[i]).powi(2) / rows as f64;
            }
        }
        (mean, var)
    }

    #[test]
    fn hand_checked_two_batches() {
        // Rows 1, 2, 3 then 4, 5: mean 3, population variance 2.
        let mut rms = RunningMeanStd::new(1);
        rms.update(&[1.0, 2.0, 3.0]);
        rms.update(&[4.0, 5.0]);
        assert_relative_eq!(rms.mean[0], 3.0, epsilon = 1e-4);
        assert_relative_eq!(rms.var[0], 2.0, epsilon = 1e-3);
    }

    proptest! {
        #[test]
        fn matches_two_pass(
            data in proptest::collection::vec(-100.0f32..100.0, 6..120),
            split in 1usize..20,
        ) {
            let dim = 3;
            let n = data.len() / dim * dim;
            let data = &data[..n];
            let (mean, var) = two_pass(data, dim);
            let mut rms = RunningMeanStd::new(dim);
            rms.count = 0.0; // exact: no prior
            let cut = (split * dim).min(n);
            rms.update(&data[..cut]);
            rms.update(&data[cut..]);
            for i in 0..dim {
                prop_assert!((rms.mean[i] - mean[i]).abs() < 1e-9 * (1.0 + mean[i].abs()));
                prop_assert!((rms.var[i] - var[i]).abs() < 1e-9 * (1.0 + var[i]));
            }
        }

        #[test]
        fn merge_equals_sequential(
            a in proptest::collection::vec(-10.0f32..10.0, 2..40),
            b in proptest::collection::vec(-10.0f32..10.0, 2..40),
        ) {
            let mut seq = RunningMeanStd::new(1);
            seq.update(&a);
            seq.update(&b);
            let mut left = RunningMeanStd::new(1);
            left.update(&a);
            let mut right = RunningMeanStd::new(1);
            right.count = 0.0;
            right.update(&b);
            left.merge(&right);
            prop_assert!((left.mean[0] - seq.mean[0]).abs() < 1e-9);
            prop_assert!((left.var[0] - seq.var[0]).abs() < 1e-9);
        }
    }

    #[test]
    fn reward_scaler_resets_on_done() {
        let mut s = RewardScaler::new(2, 0.5);
        let mut out = [0.0; 2];
        s.scale(&[1.0, 2.0], &[false, true], &mut out);
        assert_eq!(s.returns, vec![1.0, 0.0]);
        s.scale(&[1.0, 2.0], &[false, false], &mut out);
        assert_eq!(s.returns, vec![1.5, 2.0]);
        let std = (s.rms.var[0] + 1e-8).sqrt();
        assert_relative_eq!(out[1] as f64, 2.0 / std, epsilon = 1e-5);
    }
}
