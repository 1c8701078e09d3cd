//! Rollout collection: `n_steps` steps of every env into the [`Rollout`] buffer (policy
//! inference, action noise, env steps, the per-step bookkeeping of [`Trainer::account_step`],
//! bootstrapped final values), then the values in one batch on the flat path, and GAE. The
//! flat path's collection with the env split into one part per thread is in
//! [`super::parts`]; kickstarting's labels of the rollout's rows are here too.

use candle_core::{Device, Tensor};
use policies::{ConditionedPolicy, ValueFunction};
use rand_distr::{Distribution, StandardNormal};

use super::buffer::Rollout;
use super::parts::part_sizes;
use super::progress::check_len;
use super::sample::{bootstrapped_rows, flat_forward, row_log_std, sample_row};
use super::state::Trainer;
use crate::env::{EnvSpec, VecEnv};
use crate::error::Result;
use crate::flat::{FlatBuffers, FlatNets};
use crate::gae::compute_gae;
use crate::loss::gaussian_log_prob_from_noise;

impl<P: ConditionedPolicy, V: ValueFunction> Trainer<P, V> {
    /// Kickstarting: the teacher's labels and the weights of this rollout's rows. Returns the
    /// number of weighted rows (`None` without a teacher).
    pub(super) fn label_rollout(&mut self) -> Result<Option<u64>> {
        let Some(k) = self.kickstart.as_mut() else {
            return Ok(None);
        };
        let EnvSpec {
            obs_dim,
            cond_dim,
            action_dim,
            ..
        } = self.spec;
        let buf = &mut self.buf;
        let rows = buf.rewards.len();
        buf.kick_labels.resize(rows * action_dim, 0.0);
        buf.kick_weights.resize(rows, 0.0);
        k.label(
            &buf.obs[..rows * obs_dim],
            &buf.cond[..rows * cond_dim],
            (obs_dim, cond_dim, action_dim),
            &mut buf.kick_labels,
            &mut buf.kick_weights,
        )?;
        Ok(Some(
            buf.kick_weights.iter().filter(|w| **w > 0.0).count() as u64
        ))
    }

    fn tensor2(data: &[f32], rows: usize, cols: usize) -> Result<Tensor> {
        Ok(Tensor::from_slice(data, (rows, cols), &Device::Cpu)?)
    }

    /// Collect `n_steps` steps of every env into the rollout buffer and compute GAE. Returns the
    /// number of episodes that ended.
    pub(super) fn rollout<E: VecEnv>(
        &mut self,
        env: &mut E,
        nets: Option<&FlatNets>,
    ) -> Result<u64> {
        let EnvSpec {
            num_envs: n,
            obs_dim,
            action_dim: ad,
            cond_dim,
        } = self.spec;
        let mut buf = std::mem::take(&mut self.buf);
        let mut fb = std::mem::take(&mut self.flat);
        buf.clear();
        let log_std = self.policy.log_std().to_vec1::<f32>()?;
        if let Some(nets) = nets {
            let threads = rayon::current_num_threads().min(n);
            if threads > 1 {
                let sizes = part_sizes(n, threads);
                let collected = env.split_mut(&sizes).map(|parts| {
                    self.collect_in_parts(parts, &sizes, &nets.policy, &log_std, &mut buf)
                });
                if let Some(episodes) = collected {
                    return self.finish_rollout(env, Some(nets), buf, fb, episodes?);
                }
            }
        }
        let (mut mean, mut values) = (Vec::new(), Vec::new());
        let std: Vec<f32> = log_std.iter().map(|l| l.exp()).collect();
        // A log-std per row where the policy's depends on the conditioning, else empty.
        let mut row_ls = Vec::new();
        let mut actions = vec![0.0f32; n * ad];
        let mut z = vec![0.0f32; ad];
        let mut scaled = vec![0.0f32; n];
        let mut episodes = 0u64;
        for _ in 0..self.cfg.n_steps {
            let obs = env.observations();
            let cond = env.conditioning();
            check_len("observations", obs.len(), n * obs_dim)?;
            check_len("conditioning", cond.len(), n * cond_dim)?;
            match nets {
                // The value of every step is computed after the rollout, in one batch.
                Some(nets) => {
                    flat_forward(
                        &nets.policy,
                        obs,
                        cond,
                        n,
                        &mut fb.step_p,
                        &mut fb.ws_p,
                        &mut mean,
                    );
                    if nets.policy.log_std_cond_range().is_some() {
                        nets.policy.log_std_rows(cond, n, &mut row_ls);
                    }
                }
                None => {
                    let obs_t = Self::tensor2(obs, n, obs_dim)?;
                    let cond_t = Self::tensor2(cond, n, cond_dim)?;
                    mean = self
                        .policy
                        .mean(&obs_t, &cond_t)?
                        .flatten_all()?
                        .to_vec1::<f32>()?;
                    if let Some(rows) = self.policy.conditioned_log_std(&cond_t)? {
                        row_ls = rows.flatten_all()?.to_vec1::<f32>()?;
                        check_len("policy log-std rows", row_ls.len(), n * ad)?;
                    }
                    values = self.value.value(&obs_t, &cond_t)?.to_vec1::<f32>()?;
                    check_len("value", values.len(), n)?;
                }
            }
            check_len("policy mean", mean.len(), n * ad)?;
            buf.obs.extend_from_slice(obs);
            buf.cond.extend_from_slice(cond);
            for i in 0..n {
                for zj in z.iter_mut() {
                    *zj = StandardNormal.sample(&mut self.rng);
                }
                let ls_i = sample_row(
                    &mean[i * ad..(i + 1) * ad],
                    &z,
                    row_log_std(&row_ls, &log_std, &std, i),
                    &mut actions[i * ad..(i + 1) * ad],
                );
                buf.logp.push(gaussian_log_prob_from_noise(&z, ls_i));
            }
            buf.actions.extend_from_slice(&actions);
            if nets.is_none() {
                // (the flat path values the whole rollout after the loop)
                buf.values.extend_from_slice(&values);
            }
            env.step(&actions)?;
            let rewards = env.rewards();
            let term = env.terminated();
            let trunc = env.truncated();
            check_len("rewards", rewards.len(), n)?;
            check_len("terminated", term.len(), n)?;
            check_len("truncated", trunc.len(), n)?;
            episodes += self.account_step(rewards, term, trunc, &mut scaled, &mut buf);
            // Bootstrap values of truncated episodes from their final observations.
            let mut fv = vec![0.0f32; n];
            let rows = bootstrapped_rows(trunc, term);
            if !rows.is_empty() {
                let fo = env.final_observations();
                let fc = env.final_conditioning();
                check_len("final_observations", fo.len(), n * obs_dim)?;
                check_len("final_conditioning", fc.len(), n * cond_dim)?;
                if nets.is_some() {
                    // Valued after the rollout, in one batch.
                    let base = buf.final_values.len();
                    for &i in &rows {
                        buf.defer_final_value(
                            base + i,
                            &fo[i * obs_dim..(i + 1) * obs_dim],
                            &fc[i * cond_dim..(i + 1) * cond_dim],
                        );
                    }
                } else {
                    let mut o = Vec::with_capacity(rows.len() * obs_dim);
                    let mut c = Vec::with_capacity(rows.len() * cond_dim);
                    for &i in &rows {
                        o.extend_from_slice(&fo[i * obs_dim..(i + 1) * obs_dim]);
                        c.extend_from_slice(&fc[i * cond_dim..(i + 1) * cond_dim]);
                    }
                    let v = self.values_of(nets, &mut fb, &o, &c, rows.len())?;
                    for (k, &i) in rows.iter().enumerate() {
                        fv[i] = v[k];
                    }
                }
            }
            buf.final_values.extend_from_slice(&fv);
            self.global_step += n as u64;
        }
        self.finish_rollout(env, nets, buf, fb, episodes)
    }

    /// The end of every rollout: the values (in one batch on the flat path), GAE, and the
    /// buffers back in place. Returns `episodes`.
    fn finish_rollout<E: VecEnv>(
        &mut self,
        env: &mut E,
        nets: Option<&FlatNets>,
        mut buf: Rollout,
        mut fb: FlatBuffers,
        episodes: u64,
    ) -> Result<u64> {
        let n = self.spec.num_envs;
        buf.last_values =
            self.values_of(nets, &mut fb, env.observations(), env.conditioning(), n)?;
        if let Some(nets) = nets {
            // The values of all steps in one batched forward (row blocks on every core); the
            // inputs stay in `fb.full_v` for the optimization phase of this update.
            let batch = buf.rewards.len();
            nets.value
                .prepare(&buf.obs, &buf.cond, batch, &mut fb.full_v);
            buf.values.clear();
            buf.values
                .extend_from_slice(nets.value.forward(&fb.full_v, &mut fb.ws_v));
            if !buf.final_rows.is_empty() {
                let k = buf.final_rows.len();
                let v = self.values_of(Some(nets), &mut fb, &buf.final_obs, &buf.final_cond, k)?;
                for (&row, v) in buf.final_rows.iter().zip(v) {
                    buf.final_values[row] = v;
                }
            }
        }
        self.flat = fb;
        let len = buf.rewards.len();
        buf.advantages.resize(len, 0.0);
        buf.returns.resize(len, 0.0);
        compute_gae(
            &buf.rewards,
            &buf.values,
            &buf.terminated,
            &buf.truncated,
            &buf.final_values,
            &buf.last_values,
            self.cfg.gamma,
            self.cfg.gae_lambda,
            &mut buf.advantages,
            &mut buf.returns,
        );
        self.buf = buf;
        Ok(episodes)
    }

    /// Values of `rows` raw rows, on the flat value net where there is one.
    fn values_of(
        &self,
        nets: Option<&FlatNets>,
        fb: &mut FlatBuffers,
        obs: &[f32],
        cond: &[f32],
        rows: usize,
    ) -> Result<Vec<f32>> {
        let (obs_dim, cond_dim) = (self.spec.obs_dim, self.spec.cond_dim);
        check_len("value input observations", obs.len(), rows * obs_dim)?;
        check_len("value input conditioning", cond.len(), rows * cond_dim)?;
        let mut out = Vec::with_capacity(rows);
        match nets {
            Some(nets) => {
                flat_forward(
                    &nets.value,
                    obs,
                    cond,
                    rows,
                    &mut fb.step_v,
                    &mut fb.ws_v,
                    &mut out,
                );
            }
            None => {
                out = self
                    .value
                    .value(
                        &Self::tensor2(obs, rows, obs_dim)?,
                        &Self::tensor2(cond, rows, cond_dim)?,
                    )?
                    .to_vec1::<f32>()?;
            }
        }
        Ok(out)
    }
}
