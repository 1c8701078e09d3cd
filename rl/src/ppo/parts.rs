//! The flat path's rollout on more than one thread: the env split into one part per thread
//! ([`crate::VecEnv::split_mut`]), each part collecting its whole rollout with no
//! synchronization between steps, then the parts' records merged in step and env order, so
//! that the run is the whole-batch loop's, bit for bit.

use policies::{ConditionedPolicy, ValueFunction};
use rand_distr::{Distribution, StandardNormal};

use super::buffer::Rollout;
use super::progress::check_len;
use super::sample::{bootstrapped_rows, flat_forward, row_log_std, sample_row};
use super::state::Trainer;
use crate::env::EnvSpec;
use crate::error::{Result, RlError};
use crate::loss::gaussian_log_prob_from_noise;

impl<P: ConditionedPolicy, V: ValueFunction> Trainer<P, V> {
    /// The flat path's collection with the env split into `parts` of `sizes` envs: each part
    /// runs the whole rollout on its own thread (policy forward at the part's batch, the
    /// action noise of its envs, its steps), with no synchronization between steps; then the
    /// steps are merged in step and env order and accounted as the whole-batch loop does. The
    /// noise is drawn up front in the whole loop's order (step, env, action), and the forward
    /// of a row does not depend on the other rows of its batch, so the result is the
    /// whole-batch loop's, bit for bit, for any number of parts. Returns the episodes ended.
    pub(super) fn collect_in_parts(
        &mut self,
        mut parts: Vec<Box<dyn crate::env::VecEnvPart + '_>>,
        sizes: &[usize],
        policy: &policies::flat::FlatNet,
        log_std: &[f32],
        buf: &mut Rollout,
    ) -> Result<u64> {
        use rayon::prelude::*;
        let EnvSpec {
            num_envs: n,
            obs_dim: od,
            action_dim: ad,
            cond_dim: cd,
        } = self.spec;
        let steps = self.cfg.n_steps;
        if parts.len() != sizes.len() {
            return Err(RlError::ShapeMismatch(format!(
                "the env split into {} parts, asked for {}",
                parts.len(),
                sizes.len()
            )));
        }
        let mut noise = vec![0.0f32; steps * n * ad];
        for z in noise.iter_mut() {
            *z = StandardNormal.sample(&mut self.rng);
        }
        let std: Vec<f32> = log_std.iter().map(|l| l.exp()).collect();
        let mut firsts = Vec::with_capacity(sizes.len());
        let mut first = 0;
        for &k in sizes {
            firsts.push(first);
            first += k;
        }
        let records: Vec<Result<PartRecord>> = parts
            .par_iter_mut()
            .zip(sizes.par_iter().zip(firsts.par_iter()))
            .map(|(part, (&k, &first))| {
                let mut rec = PartRecord::with_capacity(steps, k, od, cd, ad);
                let (mut inp, mut ws, mut mean) = Default::default();
                let mut row_ls = Vec::new();
                let mut actions = vec![0.0f32; k * ad];
                for t in 0..steps {
                    let obs = part.observations();
                    let cond = part.conditioning();
                    check_len("observations", obs.len(), k * od)?;
                    check_len("conditioning", cond.len(), k * cd)?;
                    flat_forward(policy, obs, cond, k, &mut inp, &mut ws, &mut mean);
                    check_len("policy mean", mean.len(), k * ad)?;
                    rec.obs.extend_from_slice(obs);
                    rec.cond.extend_from_slice(cond);
                    if policy.log_std_cond_range().is_some() {
                        policy.log_std_rows(cond, k, &mut row_ls);
                    }
                    let z_t = &noise[(t * n + first) * ad..(t * n + first + k) * ad];
                    for (i, z) in z_t.chunks_exact(ad).enumerate() {
                        let ls_i = sample_row(
                            &mean[i * ad..(i + 1) * ad],
                            z,
                            row_log_std(&row_ls, log_std, &std, i),
                            &mut actions[i * ad..(i + 1) * ad],
                        );
                        rec.logp.push(gaussian_log_prob_from_noise(z, ls_i));
                    }
                    rec.actions.extend_from_slice(&actions);
                    part.step(&actions)?;
                    let (rewards, term, trunc) =
                        (part.rewards(), part.terminated(), part.truncated());
                    check_len("rewards", rewards.len(), k)?;
                    check_len("terminated", term.len(), k)?;
                    check_len("truncated", trunc.len(), k)?;
                    rec.rewards.extend_from_slice(rewards);
                    rec.terminated.extend_from_slice(term);
                    rec.truncated.extend_from_slice(trunc);
                    let rows = bootstrapped_rows(trunc, term);
                    if !rows.is_empty() {
                        let (fo, fc) = (part.final_observations(), part.final_conditioning());
                        check_len("final_observations", fo.len(), k * od)?;
                        check_len("final_conditioning", fc.len(), k * cd)?;
                        for i in rows {
                            rec.finals.push((t, i));
                            rec.final_obs.extend_from_slice(&fo[i * od..(i + 1) * od]);
                            rec.final_cond.extend_from_slice(&fc[i * cd..(i + 1) * cd]);
                        }
                    }
                }
                Ok(rec)
            })
            .collect();
        drop(parts);
        let records = records.into_iter().collect::<Result<Vec<_>>>()?;
        // Merge in step order, envs in index order within a step.
        let (mut rewards, mut term, mut trunc) = (
            Vec::with_capacity(n),
            Vec::with_capacity(n),
            Vec::with_capacity(n),
        );
        let mut scaled = vec![0.0f32; n];
        let mut next_final = vec![0usize; records.len()];
        let mut episodes = 0;
        for t in 0..steps {
            rewards.clear();
            term.clear();
            trunc.clear();
            for (rec, &k) in records.iter().zip(sizes) {
                buf.obs
                    .extend_from_slice(&rec.obs[t * k * od..(t + 1) * k * od]);
                buf.cond
                    .extend_from_slice(&rec.cond[t * k * cd..(t + 1) * k * cd]);
                buf.actions
                    .extend_from_slice(&rec.actions[t * k * ad..(t + 1) * k * ad]);
                buf.logp.extend_from_slice(&rec.logp[t * k..(t + 1) * k]);
                rewards.extend_from_slice(&rec.rewards[t * k..(t + 1) * k]);
                term.extend_from_slice(&rec.terminated[t * k..(t + 1) * k]);
                trunc.extend_from_slice(&rec.truncated[t * k..(t + 1) * k]);
            }
            let base = t * n;
            episodes += self.account_step(&rewards, &term, &trunc, &mut scaled, buf);
            for ((rec, next), &first) in records.iter().zip(next_final.iter_mut()).zip(&firsts) {
                while let Some(&(ft, i)) = rec.finals.get(*next) {
                    if ft != t {
                        break;
                    }
                    let j = *next;
                    buf.defer_final_value(
                        base + first + i,
                        &rec.final_obs[j * od..(j + 1) * od],
                        &rec.final_cond[j * cd..(j + 1) * cd],
                    );
                    *next += 1;
                }
            }
            buf.final_values.resize(base + n, 0.0);
            self.global_step += n as u64;
        }
        Ok(episodes)
    }
}

/// `parts` sizes of consecutive env ranges covering `n` envs, as equal as they can be (the
/// first `n % parts` one env larger).
pub(super) fn part_sizes(n: usize, parts: usize) -> Vec<usize> {
    let parts = parts.clamp(1, n.max(1));
    (0..parts)
        .map(|p| n / parts + usize::from(p < n % parts))
        .collect()
}

/// What one part of a split env collected over a rollout ([`Trainer::collect_in_parts`]):
/// step-major rows of its envs, and the final observations of its bootstrapped episodes as
/// `(step, env within the part)`, in step order.
struct PartRecord {
    obs: Vec<f32>,
    cond: Vec<f32>,
    actions: Vec<f32>,
    logp: Vec<f32>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    finals: Vec<(usize, usize)>,
    final_obs: Vec<f32>,
    final_cond: Vec<f32>,
}

impl PartRecord {
    fn with_capacity(steps: usize, envs: usize, od: usize, cd: usize, ad: usize) -> Self {
        let rows = steps * envs;
        Self {
            obs: Vec::with_capacity(rows * od),
            cond: Vec::with_capacity(rows * cd),
            actions: Vec::with_capacity(rows * ad),
            logp: Vec::with_capacity(rows),
            rewards: Vec::with_capacity(rows),
            terminated: Vec::with_capacity(rows),
            truncated: Vec::with_capacity(rows),
            finals: Vec::new(),
            final_obs: Vec::new(),
            final_cond: Vec::new(),
        }
    }
}
