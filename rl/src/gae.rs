//! Generalized advantage estimation (Schulman et al. 2016) with explicit termination and
//! truncation.

/// Compute GAE(gamma, lambda) advantages and value targets in place.
///
/// For step `t` of env `i` the one-step TD error is
/// `delta_t = r_t + gamma * b_t - V(s_t)`, where the bootstrap value `b_t` is
/// - `0` if step `t` **terminated** the episode (a true terminal state has no future),
/// - `V(s_final)`, the value of the episode's final observation, if step `t` was **truncated**
///   (time limit: the state is not terminal, so the return is bootstrapped),
/// - `V(s_{t+1})` otherwise (`values[t+1]`, or `last_values` for the last step of the rollout).
///
/// Then `A_t = delta_t + gamma * lambda * (1 - done_t) * A_{t+1}` with
/// `done_t = terminated_t || truncated_t` (the recursion never crosses an episode boundary) and
/// the value target is `R_t = A_t + V(s_t)`.
///
/// # Shapes
/// All per-step slices are row-major `(n_steps, num_envs)`: `rewards`, `values`, `terminated`,
/// `truncated`, `final_values` (read only where `truncated`), `advantages` and `returns` (outputs);
/// `last_values: (num_envs,)` is `V` of the observation after the last step.
#[allow(clippy::too_many_arguments)]
pub fn compute_gae(
    rewards: &[f32],
    values: &[f32],
    terminated: &[bool],
    truncated: &[bool],
    final_values: &[f32],
    last_values: &[f32],
    gamma: f32,
    lambda: f32,
    advantages: &mut [f32],
    returns: &mut [f32],
) {
    let n = last_values.len();
    if n == 0 {
        return;
    }
    let steps = rewards.len() / n;
    let mut next_adv = vec![0.0f32; n];
    for t in (0..steps).rev() {
        for i in 0..n {
            let k = t * n + i;
            let bootstrap = if terminated[k] {
                0.0
            } else if truncated[k] {
                final_values[k]
            } else if t + 1 < steps {
                values[k + n]
            } else {
                last_values[i]
            };
            let done = terminated[k] || truncated[k];
            let delta = rewards[k] + gamma * bootstrap - values[k];
            let carry = if done {
                0.0
            } else {
                gamma * lambda * next_adv[i]
            };
            let a = delta + carry;
            advantages[k] = a;
            returns[k] = a + values[k];
            next_adv[i] = a;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    /// [`compute_gae`] into fresh buffers: `(advantages, returns)`.
    fn gae(
        rewards: &[f32],
        values: &[f32],
        (terminated, truncated): (&[bool], &[bool]),
        final_values: &[f32],
        last_values: &[f32],
        gamma: f32,
        lambda: f32,
    ) -> (Vec<f32>, Vec<f32>) {
        let mut adv = vec![0.0; rewards.len()];
        let mut ret = vec![0.0; rewards.len()];
        compute_gae(
            rewards,
            values,
            terminated,
            truncated,
            final_values,
            last_values,
            gamma,
            lambda,
            &mut adv,
            &mut ret,
        );
        (adv, ret)
    }

    /// One env, 5 steps, gamma 0.5, lambda 0.5 (gamma * lambda = 0.25).
    /// Step 1 terminates, step 3 is truncated with V(final) = 8, V(after last step) = 4.
    ///
    /// | t | r | V | bootstrap | delta | A |
    /// |---|---|---|---|---|---|
    /// | 4 | 1 | 2 | last 4 | 1 + 2 - 2 = 1 | 1 |
    /// | 3 | 0 | 2 | final 8 | 0 + 4 - 2 = 2 | 2 (done, no carry) |
    /// | 2 | 1 | 1 | V3 = 2 | 1 + 1 - 1 = 1 | 1 + 0.25 * 2 = 1.5 |
    /// | 1 | 3 | 4 | 0 (terminal) | 3 - 4 = -1 | -1 |
    /// | 0 | 1 | 2 | V1 = 4 | 1 + 2 - 2 = 1 | 1 + 0.25 * -1 = 0.75 |
    #[test]
    fn hand_worked_termination_and_truncation() {
        let rewards = [1.0, 3.0, 1.0, 0.0, 1.0];
        let values = [2.0, 4.0, 1.0, 2.0, 2.0];
        let term = [false, true, false, false, false];
        let trunc = [false, false, false, true, false];
        let finals = [0.0, 99.0, 0.0, 8.0, 0.0]; // 99 must be ignored: terminated
        let (adv, ret) = gae(
            &rewards,
            &values,
            (&term, &trunc),
            &finals,
            &[4.0],
            0.5,
            0.5,
        );
        let expected = [0.75, -1.0, 1.5, 2.0, 1.0];
        for t in 0..5 {
            assert_relative_eq!(adv[t], expected[t], epsilon = 1e-6);
            assert_relative_eq!(ret[t], expected[t] + values[t], epsilon = 1e-6);
        }
    }

    /// Two envs interleaved row-major give the same result as each alone.
    #[test]
    fn envs_are_independent() {
        let r = [1.0, -1.0, 0.5, 2.0, 0.0, 1.0];
        let v = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6];
        let term = [false, false, true, false, false, false];
        let trunc = [false, true, false, false, false, false];
        let fin = [0.0, 3.0, 0.0, 0.0, 0.0, 0.0];
        let last = [0.7, 0.8];
        let (adv, _) = gae(&r, &v, (&term, &trunc), &fin, &last, 0.9, 0.95);
        for env in 0..2 {
            let pick = |x: &[f32]| [x[env], x[2 + env], x[4 + env]];
            let pickb = |x: &[bool]| [x[env], x[2 + env], x[4 + env]];
            let (a1, _) = gae(
                &pick(&r),
                &pick(&v),
                (&pickb(&term), &pickb(&trunc)),
                &pick(&fin),
                &[last[env]],
                0.9,
                0.95,
            );
            assert_eq!(a1, pick(&adv));
        }
    }

    /// lambda = 1 without episode ends gives the discounted Monte-Carlo return bootstrapped at the end.
    #[test]
    fn lambda_one_is_discounted_return() {
        let r = [1.0, 1.0, 1.0];
        let v = [0.0, 0.0, 0.0];
        let f = [false; 3];
        let (_, ret) = gae(&r, &v, (&f, &f), &[0.0; 3], &[2.0], 0.5, 1.0);
        // R2 = 1 + 0.5*2 = 2; R1 = 1 + 0.5*2 = 2; R0 = 2.
        assert_eq!(ret, [2.0, 2.0, 2.0]);
    }
}
