//! The PPO trainer: rollouts, GAE, clipped-surrogate optimization, checkpoints, metrics.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor, Var};
use policies::{ConditionedPolicy, ValueFunction};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::config::PpoConfig;
use crate::env::{EnvSpec, VecEnv};
use crate::error::{Result, RlError};
use crate::flat::{clip_global_norm, FlatBuffers, FlatNets};
use crate::gae::compute_gae;
use crate::kickstart::{add_imitation_grad, Kickstart};
use crate::loss::{
    clipped_surrogate, gaussian_entropy, gaussian_log_prob, gaussian_log_prob_from_noise,
    ppo_output_grads, value_loss, LogStd, PpoCoefs, PpoOutputGrads, PpoTargets, PpoTerms,
};
use crate::metrics::{MetricsWriter, UpdateMetrics};
use crate::normalize::{RewardScaler, RunningMeanStd};
use crate::optim::{adamw_update, clip_grad_norm, AdamW};

/// How many finished episodes the running return / length means cover.
pub const EPISODE_WINDOW: usize = 100;

/// File name of the checkpoint inside [`TrainOptions::checkpoint_dir`].
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";

/// Side effects of [`Trainer::train`]: checkpoints, metrics, progress bar.
#[derive(Clone, Debug, Default)]
pub struct TrainOptions {
    /// Folder for `checkpoint.safetensors` (written atomically: temp file + rename). `None`: no
    /// checkpoints.
    pub checkpoint_dir: Option<PathBuf>,
    /// Write a checkpoint every this many updates (0: only at the end). Default 0.
    pub checkpoint_every: u64,
    /// Append one JSON line of [`UpdateMetrics`] per update to this file.
    pub metrics_path: Option<PathBuf>,
    /// Show an indicatif progress bar on stderr (drawn only when stderr is a terminal).
    pub progress_bar: bool,
    /// Allow a fresh (not resumed) run to replace an existing checkpoint file. Default false.
    pub overwrite_checkpoint: bool,
    /// Stop after this many updates of this call (the checkpoint is still written), e.g. to test
    /// resume. `None`: run to `total_steps`.
    pub max_updates: Option<u64>,
}

/// What [`Trainer::train`] returns.
#[derive(Clone, Debug, Default)]
pub struct TrainSummary {
    /// Metrics of the last update of this call (`None` if no update ran).
    pub last: Option<UpdateMetrics>,
    /// Updates run by this call.
    pub updates: u64,
    /// Wall-clock seconds of this call.
    pub wall_s: f64,
}

/// Flat rollout storage, row-major `(n_steps, num_envs, ...)`.
#[derive(Default)]
struct Rollout {
    obs: Vec<f32>,
    cond: Vec<f32>,
    actions: Vec<f32>,
    logp: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    final_values: Vec<f32>,
    /// Flat path: the rows (`step * num_envs + env`) whose final observation is still to be
    /// valued, and those observations and their conditioning.
    final_rows: Vec<usize>,
    final_obs: Vec<f32>,
    final_cond: Vec<f32>,
    last_values: Vec<f32>,
    advantages: Vec<f32>,
    returns: Vec<f32>,
    /// Kickstarting: the teacher's action per row and the row's imitation weight.
    kick_labels: Vec<f32>,
    kick_weights: Vec<f32>,
}

impl Rollout {
    /// Flat path: the final observation `obs` (with `cond`) of rollout row `row`, to be
    /// valued after the rollout in one batch.
    fn defer_final_value(&mut self, row: usize, obs: &[f32], cond: &[f32]) {
        self.final_rows.push(row);
        self.final_obs.extend_from_slice(obs);
        self.final_cond.extend_from_slice(cond);
    }

    fn clear(&mut self) {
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

/// PPO over a [`ConditionedPolicy`] and a [`ValueFunction`], one AdamW over both.
///
/// State that makes a run reproducible and resumable (all of it is in the checkpoint):
/// network weights, AdamW moments and step, observation / reward normalizers, the ChaCha8 RNG
/// (action noise and minibatch shuffles), per-env episode trackers, counters, and the env's own
/// state when it supports [`VecEnv::save_state`].
pub struct Trainer<P: ConditionedPolicy, V: ValueFunction> {
    pub(crate) cfg: PpoConfig,
    pub(crate) policy: P,
    pub(crate) value: V,
    pub(crate) spec: EnvSpec,
    pub(crate) seed: u64,
    pub(crate) rng: ChaCha8Rng,
    pub(crate) opt: AdamW,
    /// Names of the optimizer's variables: `policy.<name>` then `value.<name>`.
    pub(crate) var_names: Vec<String>,
    pub(crate) n_policy_vars: usize,
    pub(crate) obs_rms: RunningMeanStd,
    pub(crate) reward_scaler: Option<RewardScaler>,
    pub(crate) global_step: u64,
    pub(crate) updates: u64,
    pub(crate) ep_return: Vec<f64>,
    pub(crate) ep_length: Vec<u32>,
    pub(crate) recent: VecDeque<(f64, u32)>,
    /// Whether the env has been reset (or restored) for this trainer.
    pub(crate) env_ready: bool,
    /// Env state waiting to be restored into the env at the next `train` call.
    pub(crate) pending_env_state: Option<Vec<u8>>,
    pub(crate) resumed_from: Option<PathBuf>,
    /// The current rate of [`crate::LrSchedule::AdaptiveKl`] (unused by other schedules).
    pub(crate) adaptive_lr: f64,
    /// The caller's description of the run, stored verbatim in the checkpoint.
    pub(crate) run_config: Option<String>,
    buf: Rollout,
    flat: FlatBuffers,
    /// Teachers of an imitation term ([`Trainer::set_kickstart`]); not in the checkpoint.
    kickstart: Option<Kickstart>,
}

impl<P: ConditionedPolicy, V: ValueFunction> Trainer<P, V> {
    /// A fresh trainer. Checks the config against the env sizes and the networks' dimensions.
    /// `seed` drives the env reset, action noise and minibatch shuffles.
    pub fn new(cfg: PpoConfig, policy: P, value: V, spec: EnvSpec, seed: u64) -> Result<Self> {
        cfg.validate_for(spec.num_envs)?;
        cfg.check_machine()?;
        if policy.obs_dim() != spec.obs_dim
            || policy.cond_dim() != spec.cond_dim
            || policy.action_dim() != spec.action_dim
        {
            return Err(RlError::ShapeMismatch(format!(
                "policy (obs {}, cond {}, action {}) vs env (obs {}, cond {}, action {})",
                policy.obs_dim(),
                policy.cond_dim(),
                policy.action_dim(),
                spec.obs_dim,
                spec.cond_dim,
                spec.action_dim
            )));
        }
        let mut vars: Vec<Var> = Vec::new();
        let mut var_names = Vec::new();
        let pv = policy.named_vars();
        let n_policy_vars = pv.len();
        for (n, v) in pv {
            var_names.push(format!("policy.{n}"));
            vars.push(v);
        }
        for (n, v) in value.named_vars() {
            var_names.push(format!("value.{n}"));
            vars.push(v);
        }
        let mut seen = std::collections::HashSet::new();
        for n in &var_names {
            if !seen.insert(n) {
                return Err(RlError::ShapeMismatch(format!(
                    "duplicate variable name {n}"
                )));
            }
        }
        let opt = AdamW::new(vars, cfg.adam)?;
        let adaptive_lr = cfg.learning_rate;
        let reward_scaler = cfg
            .scale_rewards
            .then(|| RewardScaler::new(spec.num_envs, cfg.gamma as f64));
        Ok(Self {
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5050_4f5f_726c_0001),
            obs_rms: RunningMeanStd::new(spec.obs_dim),
            reward_scaler,
            ep_return: vec![0.0; spec.num_envs],
            ep_length: vec![0; spec.num_envs],
            cfg,
            policy,
            value,
            spec,
            seed,
            opt,
            var_names,
            n_policy_vars,
            global_step: 0,
            updates: 0,
            recent: VecDeque::new(),
            env_ready: false,
            pending_env_state: None,
            resumed_from: None,
            run_config: None,
            adaptive_lr,
            buf: Rollout::default(),
            flat: FlatBuffers::default(),
            kickstart: None,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &PpoConfig {
        &self.cfg
    }
    /// The current policy (its frozen observation normalizer is the one of the last rollout, or
    /// the latest statistics after [`Trainer::train`] returns).
    pub fn policy(&self) -> &P {
        &self.policy
    }
    /// The current value function.
    pub fn value(&self) -> &V {
        &self.value
    }
    /// Give back the networks.
    pub fn into_parts(self) -> (P, V) {
        (self.policy, self.value)
    }
    /// Running observation statistics.
    pub fn obs_normalizer(&self) -> &RunningMeanStd {
        &self.obs_rms
    }
    /// Env steps collected so far.
    pub fn global_step(&self) -> u64 {
        self.global_step
    }
    /// Updates done so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }
    /// The env sizes this trainer was built for.
    pub fn env_spec(&self) -> EnvSpec {
        self.spec
    }
    /// The seed given to [`Trainer::new`].
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Starts the running observation statistics at `mean`, `var` with weight `count` instead
    /// of nothing: for fine-tuning a policy whose normalizer came from an earlier run (the
    /// next rollout freezes these statistics into both networks, so the policy sees its
    /// inputs scaled as it was trained). Only before the first rollout.
    pub fn seed_obs_statistics(&mut self, mean: &[f64], var: &[f64], count: f64) -> Result<()> {
        let n = self.spec.obs_dim;
        // every update starts with a rollout, which counts its steps
        if self.global_step > 0 {
            return Err(RlError::config(
                "obs statistics",
                "can only be seeded before the first update",
            ));
        }
        if mean.len() != n || var.len() != n {
            return Err(RlError::ShapeMismatch(format!(
                "obs statistics of length {} / {} for {n} observations",
                mean.len(),
                var.len()
            )));
        }
        if mean.iter().any(|m| !m.is_finite())
            || var.iter().any(|v| !(v.is_finite() && *v >= 0.0))
            || !(count.is_finite() && count > 0.0)
        {
            return Err(RlError::config(
                "obs statistics",
                "need finite means, finite variances >= 0 and a count > 0",
            ));
        }
        self.obs_rms.mean = mean.to_vec();
        self.obs_rms.var = var.to_vec();
        self.obs_rms.count = count;
        Ok(())
    }

    /// Freeze the current running observation statistics into both networks
    /// (`set_obs_normalizer(mean, sqrt(var + eps))`). No-op when `normalize_obs` is off.
    pub fn push_normalizer(&mut self) -> Result<()> {
        if !self.cfg.normalize_obs {
            return Ok(());
        }
        let mean = self.obs_rms.mean_f32();
        let std = self.obs_rms.std_f32(self.cfg.obs_norm_eps);
        self.policy.set_obs_normalizer(&mean, &std)?;
        self.value.set_obs_normalizer(&mean, &std)?;
        Ok(())
    }

    fn prepare_env<E: VecEnv>(&mut self, env: &mut E) -> Result<()> {
        if env.spec() != self.spec {
            return Err(RlError::ShapeMismatch(format!(
                "env spec {:?} differs from the trainer's {:?}",
                env.spec(),
                self.spec
            )));
        }
        if self.env_ready {
            return Ok(());
        }
        match self.pending_env_state.take() {
            Some(state) => env.load_state(&state)?,
            // Fresh run, or a resumed run whose env could not save its state: reset with a seed
            // derived from the run seed and the update count.
            None => env.reset(
                self.seed
                    .wrapping_add(self.updates.wrapping_mul(0x9E37_79B9)),
            ),
        }
        self.env_ready = true;
        Ok(())
    }

    /// Train until `total_steps` env steps have been collected in total (counting steps of
    /// earlier calls and of the run a checkpoint was resumed from). The last update may overshoot
    /// by less than one rollout. The learning-rate schedule runs over `total_steps`.
    pub fn train<E: VecEnv>(
        &mut self,
        env: &mut E,
        total_steps: u64,
        opts: &TrainOptions,
    ) -> Result<TrainSummary> {
        self.train_with(env, total_steps, opts, &mut |_, _| Ok(()))
    }

    /// [`Trainer::train`] with `after_update(trainer, metrics)` called after every update of
    /// this call, once its checkpoint (when one is due) is on disk: the place for evaluation
    /// during training (as Stable-Baselines3's `EvalCallback`), early stopping, or custom
    /// logging. The hook sees the trainer with the observation normalizer already pushed into
    /// both networks ([`Trainer::push_normalizer`], which the next update repeats anyway), so
    /// `trainer.policy()` is the policy as it would be saved now. It must not change the
    /// networks or the trainer's state if the run is to stay the run its config describes.
    /// An error stops training with [`RlError::Hook`].
    pub fn train_with<E: VecEnv>(
        &mut self,
        env: &mut E,
        total_steps: u64,
        opts: &TrainOptions,
        after_update: &mut dyn FnMut(&mut Self, &UpdateMetrics) -> Result<()>,
    ) -> Result<TrainSummary> {
        let t0 = Instant::now();
        self.prepare_env(env)?;
        let ckpt_path = opts
            .checkpoint_dir
            .as_ref()
            .map(|d| d.join(CHECKPOINT_FILE));
        if let Some(p) = &ckpt_path {
            let ours = self.resumed_from.as_deref() == Some(p.as_path());
            if p.exists() && !ours && !opts.overwrite_checkpoint && self.updates == 0 {
                return Err(RlError::CheckpointExists(p.clone()));
            }
        }
        let mut metrics = match &opts.metrics_path {
            Some(p) => Some(MetricsWriter::append(p)?),
            None => None,
        };
        let bar = progress_bar(opts.progress_bar, total_steps, self.global_step);
        let mut summary = TrainSummary::default();
        while self.global_step < total_steps {
            if let Some(k) = opts.max_updates {
                if summary.updates >= k {
                    break;
                }
            }
            let m = self.update(env, total_steps)?;
            summary.updates += 1;
            if let Some(w) = metrics.as_mut() {
                w.write(&m)?;
            }
            // Stop at the first non-finite update: its line is logged (as `null`s), the
            // checkpoint on disk stays the last good one, and the caller gets an error.
            check_finite_metrics(&m)?;
            self.check_finite_state()?;
            bar.set_position(self.global_step.min(total_steps));
            if let Some(r) = m.ep_return_mean {
                bar.set_message(format!("return {r:.1}"));
            }
            if let Some(p) = &ckpt_path {
                // `is_multiple_of(0)` is `updates == 0`, never true here: 0 means at the end only
                if self.updates.is_multiple_of(opts.checkpoint_every) {
                    self.save_checkpoint(p, env)?;
                }
            }
            self.push_normalizer()?;
            after_update(self, &m)?;
            summary.last = Some(m);
        }
        bar.finish_and_clear();
        if let Some(p) = &ckpt_path {
            self.save_checkpoint(p, env)?;
            self.resumed_from = Some(p.clone());
        }
        self.push_normalizer()?;
        summary.wall_s = t0.elapsed().as_secs_f64();
        Ok(summary)
    }

    /// Adds an imitation term toward teachers to every later update ([`crate::kickstart`]), or
    /// removes it (`None`). It is not part of the checkpoint: a resumed run that was
    /// kickstarted sets it again before training on.
    ///
    /// # Errors
    /// [`RlError::InvalidConfig`] unless the updates run on raw buffers
    /// ([`Trainer::uses_flat_path`]): the term's gradient is added there.
    pub fn set_kickstart(&mut self, kickstart: Option<Kickstart>) -> Result<()> {
        if kickstart.is_some() && !self.uses_flat_path()? {
            return Err(RlError::config(
                "kickstart",
                "needs the raw-buffer learner: both networks on the fused backend",
            ));
        }
        self.kickstart = kickstart;
        Ok(())
    }

    /// Whether updates run on raw buffers (see the crate docs): both networks give a flat view
    /// (`policies::flat::FlatNet`).
    /// Otherwise they run through candle's autograd.
    pub fn uses_flat_path(&self) -> Result<bool> {
        Ok(self.flat_nets()?.is_some())
    }

    /// The flat views of both networks, matched to the optimizer's variables, or `None` where
    /// either network has none.
    fn flat_nets(&self) -> Result<Option<FlatNets>> {
        let (Some(p), Some(v)) = (self.policy.flat_net()?, self.value.flat_net()?) else {
            return Ok(None);
        };
        let (mut p, mut v) = (p, v);
        p.set_matmul(self.cfg.matmul);
        v.set_matmul(self.cfg.value_matmul.unwrap_or(self.cfg.matmul));
        let lens: Vec<usize> = self.opt.vars().iter().map(|v| v.elem_count()).collect();
        Ok(Some(FlatNets::new(p, v, &self.var_names, &lens)?))
    }

    /// One rollout of `n_steps` per env followed by `n_epochs` of minibatch optimization.
    fn update<E: VecEnv>(&mut self, env: &mut E, total_steps: u64) -> Result<UpdateMetrics> {
        let lr = match self.cfg.lr_schedule {
            crate::LrSchedule::AdaptiveKl { .. } => self.adaptive_lr,
            _ => self.cfg.lr_at(self.global_step, total_steps),
        };
        self.push_normalizer()?;
        let mut nets = self.flat_nets()?;
        let t_roll = Instant::now();
        let episodes = self.rollout(env, nets.as_ref())?;
        let kick_rows = self.label_rollout()?;
        let rollout_s = t_roll.elapsed().as_secs_f64();
        let t_upd = Instant::now();
        let mut m = match nets.as_mut() {
            Some(nets) => self.optimize_flat(nets, lr)?,
            None => self.optimize(lr)?,
        };
        m.update_s = t_upd.elapsed().as_secs_f64();
        m.kickstart_rows = kick_rows;
        self.updates += 1;
        m.update = self.updates;
        m.global_step = self.global_step;
        m.episodes = episodes;
        m.rollout_s = rollout_s;
        let batch = self.cfg.batch_size(self.spec.num_envs) as f64;
        m.env_steps_per_s = batch / rollout_s.max(1e-12);
        m.learner_samples_per_s = batch * m.epochs as f64 / m.update_s.max(1e-12);
        if !self.recent.is_empty() {
            let n = self.recent.len() as f64;
            m.ep_return_mean = Some(self.recent.iter().map(|e| e.0).sum::<f64>() / n);
            m.ep_length_mean = Some(self.recent.iter().map(|e| e.1 as f64).sum::<f64>() / n);
        }
        Ok(m)
    }

    /// Kickstarting: the teacher's labels and the weights of this rollout's rows. Returns the
    /// number of weighted rows (`None` without a teacher).
    fn label_rollout(&mut self) -> Result<Option<u64>> {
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
    fn rollout<E: VecEnv>(&mut self, env: &mut E, nets: Option<&FlatNets>) -> Result<u64> {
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

    /// The bookkeeping of one rollout step, in step order whichever way the step was
    /// collected: the observation normalizer (on the step's rows of `buf.obs`), episode
    /// returns and lengths, the step's rewards (scaled where configured) and flags into
    /// `buf`. Returns the number of episodes that ended.
    fn account_step(
        &mut self,
        rewards: &[f32],
        term: &[bool],
        trunc: &[bool],
        scaled: &mut [f32],
        buf: &mut Rollout,
    ) -> u64 {
        let EnvSpec {
            num_envs: n,
            obs_dim,
            ..
        } = self.spec;
        if self.cfg.normalize_obs {
            let t = buf.rewards.len() / n;
            self.obs_rms
                .update(&buf.obs[t * n * obs_dim..(t + 1) * n * obs_dim]);
        }
        let done: Vec<bool> = term.iter().zip(trunc).map(|(a, b)| *a || *b).collect();
        let mut episodes = 0;
        for i in 0..n {
            self.ep_return[i] += rewards[i] as f64;
            self.ep_length[i] += 1;
            if done[i] {
                episodes += 1;
                if self.recent.len() == EPISODE_WINDOW {
                    self.recent.pop_front();
                }
                self.recent
                    .push_back((self.ep_return[i], self.ep_length[i]));
                self.ep_return[i] = 0.0;
                self.ep_length[i] = 0;
            }
        }
        match self.reward_scaler.as_mut() {
            Some(s) => {
                s.scale(rewards, &done, scaled);
                buf.rewards.extend_from_slice(scaled);
            }
            None => buf.rewards.extend_from_slice(rewards),
        }
        buf.terminated.extend_from_slice(term);
        buf.truncated.extend_from_slice(trunc);
        episodes
    }

    /// The flat path's collection with the env split into `parts` of `sizes` envs: each part
    /// runs the whole rollout on its own thread (policy forward at the part's batch, the
    /// action noise of its envs, its steps), with no synchronization between steps; then the
    /// steps are merged in step and env order and accounted as the whole-batch loop does. The
    /// noise is drawn up front in the whole loop's order (step, env, action), and the forward
    /// of a row does not depend on the other rows of its batch, so the result is the
    /// whole-batch loop's, bit for bit, for any number of parts. Returns the episodes ended.
    fn collect_in_parts(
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
    /// The rate for the next minibatch step after one with approximate KL `kl` (the
    /// adaptive schedule's state follows it; other schedules keep `lr`).
    /// The policy's learning rate: 0 during the configured warm-up updates.
    fn policy_lr(&self, lr: f64) -> f64 {
        if self.updates < self.cfg.policy_warmup_updates {
            0.0
        } else {
            lr
        }
    }

    /// The advantage normalization of this trainer's minibatches.
    fn advantage_norm(&self) -> AdvantageNorm {
        let cond_dim = self.spec.cond_dim;
        match (self.cfg.normalize_advantage, self.cfg.advantage_groups) {
            (false, _) => AdvantageNorm::None,
            (true, groups) if groups > 1 && cond_dim > 0 => {
                AdvantageNorm::Groups { groups, cond_dim }
            }
            (true, _) => AdvantageNorm::Whole,
        }
    }

    fn adapt_lr(&mut self, lr: f64, kl: f64) -> f64 {
        if let crate::LrSchedule::AdaptiveKl { .. } = self.cfg.lr_schedule {
            self.adaptive_lr = self.cfg.lr_schedule.adapt(lr, kl);
            self.adaptive_lr
        } else {
            lr
        }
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

    /// [`Trainer::optimize`] on raw buffers ([`crate::flat`]): the same loss, minibatches and
    /// AdamW, with the packed parameters and moments copied back into the variables and the
    /// optimizer at the end.
    fn optimize_flat(&mut self, nets: &mut FlatNets, mut lr: f64) -> Result<UpdateMetrics> {
        let EnvSpec {
            num_envs: n,
            action_dim: ad,
            ..
        } = self.spec;
        let batch = self.cfg.n_steps * n;
        let mb = batch / self.cfg.num_minibatches;
        let buf = std::mem::take(&mut self.buf);
        let mut fb = std::mem::take(&mut self.flat);
        let log_std_range = nets.policy.log_std_range().ok_or_else(|| {
            RlError::ShapeMismatch("the policy's flat view carries no log_std".into())
        })?;
        if log_std_range.len() != ad
            || nets.policy.output_dim() != ad
            || nets.value.output_dim() != 1
        {
            return Err(RlError::ShapeMismatch(format!(
                "flat views: policy output {} / log_std {} / value output {}, expected {ad} / {ad} / 1",
                nets.policy.output_dim(),
                log_std_range.len(),
                nets.value.output_dim()
            )));
        }
        fb.load_moments(nets, &self.opt.m, &self.opt.v);
        nets.policy
            .prepare(&buf.obs, &buf.cond, batch, &mut fb.full_p);
        // `fb.full_v` holds the value inputs of this rollout (prepared by `rollout`).
        if fb.full_v.rows != batch {
            return Err(RlError::ShapeMismatch(format!(
                "flat update: {} prepared value rows for a batch of {batch}",
                fb.full_v.rows
            )));
        }
        let mut idx: Vec<usize> = (0..batch).collect();
        let mut m = UpdateMetrics {
            learning_rate: lr,
            explained_variance: explained_variance(&buf.values, &buf.returns),
            ..Default::default()
        };
        let mut sums = MinibatchSums::default();
        let mut tg = MinibatchTargets::default();
        // A log-std per row where it depends on the conditioning (`log_std_cond`).
        let per_row_std = nets.policy.log_std_cond_range().is_some();
        let cd = self.spec.cond_dim;
        let (mut mb_cond, mut mb_ls) = (Vec::new(), Vec::new());
        fb.d_mean.resize(mb * ad, 0.0);
        fb.d_log_std
            .resize(if per_row_std { mb * ad } else { ad }, 0.0);
        fb.d_values.resize(mb, 0.0);
        let coefs = PpoCoefs {
            clip: self.cfg.clip_range,
            clip_vf: self.cfg.clip_range_vf,
            vf_coef: self.cfg.vf_coef,
            ent_coef: self.cfg.ent_coef,
        };
        let adam = *self.opt.config();
        let mut kick = KickSums::default();
        'epochs: for _epoch in 0..self.cfg.n_epochs {
            idx.shuffle(&mut self.rng);
            for chunk in idx.chunks_exact(mb) {
                tg.gather(&buf, chunk, ad, self.advantage_norm());
                fb.mb_p.gather(&fb.full_p, chunk);
                fb.mb_v.gather(&fb.full_v, chunk);
                let mean = nets.policy.forward(&fb.mb_p, &mut fb.ws_p);
                let values = nets.value.forward(&fb.mb_v, &mut fb.ws_v);
                let log_std = if per_row_std {
                    mb_cond.clear();
                    for &i in chunk {
                        mb_cond.extend_from_slice(&buf.cond[i * cd..(i + 1) * cd]);
                    }
                    nets.policy.log_std_rows(&mb_cond, mb, &mut mb_ls);
                    LogStd::PerRow(&mb_ls)
                } else {
                    LogStd::Shared(&nets.policy.params()[log_std_range.clone()])
                };
                let terms = ppo_output_grads(
                    &tg.as_targets(),
                    mean,
                    log_std,
                    values,
                    &coefs,
                    PpoOutputGrads {
                        d_mean: &mut fb.d_mean,
                        d_log_std: &mut fb.d_log_std,
                        d_values: &mut fb.d_values,
                    },
                );
                if let Some(t) = self.cfg.target_kl {
                    if terms.approx_kl > 1.5 * t as f64 {
                        break 'epochs;
                    }
                }
                if let Some(k) = &self.kickstart {
                    kick.labels.clear();
                    kick.weights.clear();
                    for &i in chunk {
                        kick.labels
                            .extend_from_slice(&buf.kick_labels[i * ad..(i + 1) * ad]);
                        kick.weights.push(buf.kick_weights[i]);
                    }
                    kick.loss += add_imitation_grad(
                        mean,
                        &kick.labels,
                        &kick.weights,
                        k.coef,
                        k.action_bounds,
                        &mut fb.d_mean,
                    );
                    kick.minibatches += 1;
                }
                lr = self.adapt_lr(lr, terms.approx_kl);
                nets.policy
                    .backward(&fb.mb_p, &fb.d_mean, &mut fb.ws_p, &mut fb.grad_p);
                if per_row_std {
                    nets.policy
                        .log_std_backward(&mb_cond, &fb.d_log_std, mb, &mut fb.grad_p);
                } else {
                    fb.grad_p[log_std_range.clone()].copy_from_slice(&fb.d_log_std);
                }
                nets.value
                    .backward(&fb.mb_v, &fb.d_values, &mut fb.ws_v, &mut fb.grad_v);
                let gn = clip_global_norm(&mut fb.grad_p, &mut fb.grad_v, self.cfg.max_grad_norm);
                self.opt.step += 1;
                let step = self.opt.step;
                let FlatBuffers {
                    grad_p,
                    grad_v,
                    m_p,
                    v_p,
                    m_v,
                    v_v,
                    ..
                } = &mut fb;
                let lr_p = self.policy_lr(lr);
                nets.policy
                    .update_params(|w| adamw_update(w, grad_p, m_p, v_p, step, lr_p, &adam));
                nets.value
                    .update_params(|w| adamw_update(w, grad_v, m_v, v_v, step, lr, &adam));
                sums.add(&terms, gn);
            }
            m.epochs += 1;
        }
        sums.write_means(&mut m);
        if self.kickstart.is_some() && kick.minibatches > 0 {
            m.kickstart_loss = Some(kick.loss / kick.minibatches as f64);
        }
        // Back into the variables and the optimizer's per-variable moments.
        for (i, (net, seg)) in nets.slots.iter().enumerate() {
            let var = &self.opt.vars()[i];
            let mut data = vec![0.0f32; seg.len()];
            seg.packed_to_var(&nets.net(*net).params()[seg.range()], &mut data);
            var.set(&Tensor::from_vec(data, var.shape(), var.device())?)?;
        }
        fb.store_moments(nets, &mut self.opt.m, &mut self.opt.v);
        if !self.conditioned_std_stats(&buf, &mut m)? {
            let ls = &nets.policy.params()[log_std_range];
            m.entropy = policies::distribution::gaussian_entropy_of_log_std(ls);
            m.action_std = ls.iter().map(|l| l.exp() as f64).sum::<f64>() / ls.len().max(1) as f64;
        }
        self.buf = buf;
        self.flat = fb;
        Ok(m)
    }

    /// `n_epochs` passes of shuffled minibatches over the rollout buffer.
    fn optimize(&mut self, mut lr: f64) -> Result<UpdateMetrics> {
        let EnvSpec {
            num_envs: n,
            obs_dim,
            action_dim: ad,
            cond_dim,
        } = self.spec;
        let batch = self.cfg.n_steps * n;
        let mb = batch / self.cfg.num_minibatches;
        let buf = std::mem::take(&mut self.buf);
        let mut idx: Vec<usize> = (0..batch).collect();
        let mut m = UpdateMetrics {
            learning_rate: lr,
            explained_variance: explained_variance(&buf.values, &buf.returns),
            ..Default::default()
        };
        let mut sums = MinibatchSums::default();
        let mut tg = MinibatchTargets::default();
        let mut o = vec![0.0f32; mb * obs_dim];
        let mut c = vec![0.0f32; mb * cond_dim];
        let clip = self.cfg.clip_range as f64;
        'epochs: for _epoch in 0..self.cfg.n_epochs {
            idx.shuffle(&mut self.rng);
            for chunk in idx.chunks_exact(mb) {
                for (k, &i) in chunk.iter().enumerate() {
                    o[k * obs_dim..(k + 1) * obs_dim]
                        .copy_from_slice(&buf.obs[i * obs_dim..(i + 1) * obs_dim]);
                    c[k * cond_dim..(k + 1) * cond_dim]
                        .copy_from_slice(&buf.cond[i * cond_dim..(i + 1) * cond_dim]);
                }
                tg.gather(&buf, chunk, ad, self.advantage_norm());
                let (a, lp, adv, ret, ov) = (
                    &tg.actions,
                    &tg.old_logp,
                    &tg.advantages,
                    &tg.returns,
                    &tg.old_values,
                );
                let dev = Device::Cpu;
                let obs_t = Tensor::from_slice(&o, (mb, obs_dim), &dev)?;
                let cond_t = Tensor::from_slice(&c, (mb, cond_dim), &dev)?;
                let act_t = Tensor::from_slice(a, (mb, ad), &dev)?;
                let old_lp_t = Tensor::from_slice(lp, mb, &dev)?;
                let adv_t = Tensor::from_slice(adv, mb, &dev)?;
                let ret_t = Tensor::from_slice(ret, mb, &dev)?;
                let ov_t = Tensor::from_slice(ov, mb, &dev)?;

                let mean = self.policy.mean(&obs_t, &cond_t)?;
                let log_std = match self.policy.conditioned_log_std(&cond_t)? {
                    Some(rows) => rows,
                    None => self.policy.log_std(),
                };
                let logp = gaussian_log_prob(&act_t, &mean, &log_std)?;
                let (pg_loss, ratio) = clipped_surrogate(&logp, &old_lp_t, &adv_t, clip)?;
                // approx KL (Schulman's k3 estimator) and clip fraction, from the ratios.
                let r = ratio.to_vec1::<f32>()?;
                let kl = r
                    .iter()
                    .map(|&x| (x as f64 - 1.0) - (x as f64).ln())
                    .sum::<f64>()
                    / mb as f64;
                let cf =
                    r.iter().filter(|&&x| (x as f64 - 1.0).abs() > clip).count() as f64 / mb as f64;
                if let Some(t) = self.cfg.target_kl {
                    if kl > 1.5 * t as f64 {
                        break 'epochs;
                    }
                }
                lr = self.adapt_lr(lr, kl);
                let values = self.value.value(&obs_t, &cond_t)?;
                let v_loss = value_loss(
                    &values,
                    &ov_t,
                    &ret_t,
                    self.cfg.clip_range_vf.map(|x| x as f64),
                )?;
                let entropy = gaussian_entropy(&log_std)?;
                let loss = ((&pg_loss + (&v_loss * self.cfg.vf_coef as f64)?)?
                    - (&entropy * self.cfg.ent_coef as f64)?)?;
                let grads = loss.backward()?;
                let mut flat = Vec::with_capacity(self.opt.vars().len());
                for var in self.opt.vars() {
                    flat.push(match grads.get(var.as_tensor()) {
                        Some(g) => g.flatten_all()?.to_vec1::<f32>()?,
                        None => vec![0.0; var.elem_count()],
                    });
                }
                let gn = clip_grad_norm(&mut flat, self.cfg.max_grad_norm);
                let (lr_p, n_p) = (self.policy_lr(lr), self.n_policy_vars);
                self.opt
                    .step_with(&flat, |i| if i < n_p { lr_p } else { lr })?;
                let terms = PpoTerms {
                    policy_loss: pg_loss.to_scalar::<f32>()? as f64,
                    value_loss: v_loss.to_scalar::<f32>()? as f64,
                    approx_kl: kl,
                    clip_fraction: cf,
                };
                sums.add(&terms, gn);
            }
            m.epochs += 1;
        }
        sums.write_means(&mut m);
        if !self.conditioned_std_stats(&buf, &mut m)? {
            let log_std = self.policy.log_std();
            m.entropy = gaussian_entropy(&log_std)?.to_scalar::<f32>()? as f64;
            let ls = log_std.to_vec1::<f32>()?;
            m.action_std = ls.iter().map(|l| l.exp() as f64).sum::<f64>() / ls.len().max(1) as f64;
        }
        self.buf = buf;
        Ok(m)
    }

    /// Where the policy's log-std depends on the conditioning: `m.entropy` and `m.action_std`
    /// as means over the rollout's rows (at the updated parameters), and `true`; `false`
    /// (nothing written) for a shared log-std.
    fn conditioned_std_stats(&self, buf: &Rollout, m: &mut UpdateMetrics) -> Result<bool> {
        let rows = buf.logp.len();
        let cd = self.spec.cond_dim;
        let cond = Tensor::from_slice(&buf.cond[..rows * cd], (rows, cd), &Device::Cpu)?;
        let Some(ls) = self.policy.conditioned_log_std(&cond)? else {
            return Ok(false);
        };
        m.entropy = gaussian_entropy(&ls)?.to_scalar::<f32>()? as f64;
        m.action_std = ls.exp()?.mean_all()?.to_scalar::<f32>()? as f64;
        Ok(true)
    }

    /// Attaches the caller's description of the run (e.g. its full config as TOML): stored
    /// verbatim in every checkpoint, and given back by [`Trainer::resumed_run_config`] after a
    /// resume, so the caller can refuse a resume whose config was edited.
    pub fn set_run_config(&mut self, text: impl Into<String>) {
        self.run_config = Some(text.into());
    }

    /// The run description of [`Trainer::set_run_config`]: after [`Trainer::resume`], the one
    /// stored in the checkpoint (`None` if the writer set none).
    pub fn resumed_run_config(&self) -> Option<&str> {
        self.run_config.as_deref()
    }

    /// Errors with [`RlError::Diverged`] unless every parameter and AdamW moment is finite.
    pub fn check_finite_state(&self) -> Result<()> {
        for (i, var) in self.opt.vars().iter().enumerate() {
            let v = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            let moments = [
                ("", v.as_slice()),
                ("AdamW first moment of ", &self.opt.m[i]),
                ("AdamW second moment of ", &self.opt.v[i]),
            ];
            for (what, xs) in moments {
                if let Some(j) = xs.iter().position(|x| !x.is_finite()) {
                    return Err(RlError::Diverged {
                        update: self.updates,
                        what: format!(
                            "{what}parameter `{}` is {} at flat index {j}",
                            self.var_names[i], xs[j]
                        ),
                    });
                }
            }
        }
        Ok(())
    }

    /// Path this trainer was resumed from or last checkpointed to, if any.
    pub fn checkpoint_path(&self) -> Option<&Path> {
        self.resumed_from.as_deref()
    }
}

/// One minibatch's rows of the rollout's targets (reused across minibatches).
#[derive(Default)]
struct MinibatchTargets {
    actions: Vec<f32>,
    old_logp: Vec<f32>,
    advantages: Vec<f32>,
    returns: Vec<f32>,
    old_values: Vec<f32>,
    /// Scratch of the grouped normalization: minibatch rows by conditioning, one group.
    order: Vec<usize>,
    group: Vec<f32>,
}

/// How a minibatch's advantages are normalized ([`PpoConfig::normalize_advantage`],
/// [`PpoConfig::advantage_groups`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum AdvantageNorm {
    None,
    Whole,
    /// Within `groups` quantile groups of the first conditioning value (rows `cond_dim` wide).
    Groups {
        groups: usize,
        cond_dim: usize,
    },
}

impl MinibatchTargets {
    /// Copies rows `idx` of the rollout (actions `ad` wide), normalizing the advantages as
    /// `norm` says (a minibatch or group of one row is left as it is).
    fn gather(&mut self, buf: &Rollout, idx: &[usize], ad: usize, norm: AdvantageNorm) {
        let mb = idx.len();
        self.actions.resize(mb * ad, 0.0);
        for v in [
            &mut self.old_logp,
            &mut self.advantages,
            &mut self.returns,
            &mut self.old_values,
        ] {
            v.resize(mb, 0.0);
        }
        for (k, &i) in idx.iter().enumerate() {
            self.actions[k * ad..(k + 1) * ad].copy_from_slice(&buf.actions[i * ad..(i + 1) * ad]);
            self.old_logp[k] = buf.logp[i];
            self.advantages[k] = buf.advantages[i];
            self.returns[k] = buf.returns[i];
            self.old_values[k] = buf.values[i];
        }
        match norm {
            AdvantageNorm::None => {}
            AdvantageNorm::Whole => {
                if mb > 1 {
                    normalize_in_place(&mut self.advantages);
                }
            }
            AdvantageNorm::Groups { groups, cond_dim } => {
                // Rows in order of their first conditioning value (ties by position).
                let key = |k: usize| buf.cond[idx[k] * cond_dim];
                self.order.clear();
                self.order.extend(0..mb);
                self.order
                    .sort_by(|&a, &b| key(a).total_cmp(&key(b)).then(a.cmp(&b)));
                for g in 0..groups {
                    let rows = &self.order[g * mb / groups..(g + 1) * mb / groups];
                    if rows.len() < 2 {
                        continue;
                    }
                    self.group.clear();
                    self.group.extend(rows.iter().map(|&k| self.advantages[k]));
                    normalize_in_place(&mut self.group);
                    for (&k, &a) in rows.iter().zip(&self.group) {
                        self.advantages[k] = a;
                    }
                }
            }
        }
    }

    fn as_targets(&self) -> PpoTargets<'_> {
        PpoTargets {
            actions: &self.actions,
            old_logp: &self.old_logp,
            advantages: &self.advantages,
            old_values: &self.old_values,
            returns: &self.returns,
        }
    }
}

/// The imitation term's minibatch buffers and sums over one update (kickstarting).
#[derive(Default)]
struct KickSums {
    labels: Vec<f32>,
    weights: Vec<f32>,
    loss: f64,
    minibatches: usize,
}

/// Sums of the per-minibatch loss terms of one update, averaged into its metrics.
#[derive(Default)]
struct MinibatchSums {
    n: usize,
    terms: PpoTerms,
    grad_norm: f64,
}

impl MinibatchSums {
    fn add(&mut self, t: &PpoTerms, grad_norm: f32) {
        self.n += 1;
        self.terms.policy_loss += t.policy_loss;
        self.terms.value_loss += t.value_loss;
        self.terms.approx_kl += t.approx_kl;
        self.terms.clip_fraction += t.clip_fraction;
        self.grad_norm += grad_norm as f64;
    }

    /// Writes the means over the minibatches (nothing when none ran).
    fn write_means(&self, m: &mut UpdateMetrics) {
        if self.n > 0 {
            let k = self.n as f64;
            m.policy_loss = self.terms.policy_loss / k;
            m.value_loss = self.terms.value_loss / k;
            m.grad_norm = self.grad_norm / k;
            m.approx_kl = self.terms.approx_kl / k;
            m.clip_fraction = self.terms.clip_fraction / k;
        }
    }
}

/// The log-std of one rollout row: the policy's shared one (with its `exp`), or the row's own.
#[derive(Clone, Copy)]
enum RowStd<'a> {
    Shared { log_std: &'a [f32], std: &'a [f32] },
    Own(&'a [f32]),
}

/// Row `i`'s log-std: its own where `row_ls (rows, a)` holds one per row, else the shared
/// `log_std (a,)` with `std = exp(log_std)`.
fn row_log_std<'a>(row_ls: &'a [f32], log_std: &'a [f32], std: &'a [f32], i: usize) -> RowStd<'a> {
    let ad = log_std.len();
    if row_ls.is_empty() {
        RowStd::Shared { log_std, std }
    } else {
        RowStd::Own(&row_ls[i * ad..(i + 1) * ad])
    }
}

/// One row's action `a = mu + sigma z` into `out`; returns the row's log-std.
fn sample_row<'a>(mean: &[f32], z: &[f32], s: RowStd<'a>, out: &mut [f32]) -> &'a [f32] {
    match s {
        RowStd::Shared { log_std, std } => {
            for ((a, (&m, &z)), &sd) in out.iter_mut().zip(mean.iter().zip(z)).zip(std) {
                *a = m + sd * z;
            }
            log_std
        }
        RowStd::Own(ls) => {
            for ((a, (&m, &z)), &l) in out.iter_mut().zip(mean.iter().zip(z)).zip(ls) {
                *a = m + l.exp() * z;
            }
            ls
        }
    }
}

/// Prepares `rows` raw rows for `net` and runs its forward; the outputs land in `out`.
fn flat_forward(
    net: &policies::flat::FlatNet,
    obs: &[f32],
    cond: &[f32],
    rows: usize,
    inp: &mut policies::flat::FlatInputs,
    ws: &mut policies::flat::FlatWorkspace,
    out: &mut Vec<f32>,
) {
    net.prepare(obs, cond, rows, inp);
    let y = net.forward(inp, ws);
    out.clear();
    out.extend_from_slice(y);
}

/// `parts` sizes of consecutive env ranges covering `n` envs, as equal as they can be (the
/// first `n % parts` one env larger).
fn part_sizes(n: usize, parts: usize) -> Vec<usize> {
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

/// The envs whose episode was cut short by a time limit rather than ended by a terminal state:
/// their return is bootstrapped from the value of their final observation.
fn bootstrapped_rows(truncated: &[bool], terminated: &[bool]) -> Vec<usize> {
    (0..truncated.len())
        .filter(|&i| truncated[i] && !terminated[i])
        .collect()
}

/// Errors with [`RlError::Diverged`] if a loss or the gradient norm of `m` is not finite.
fn check_finite_metrics(m: &UpdateMetrics) -> Result<()> {
    for (what, x) in [
        ("policy_loss", m.policy_loss),
        ("value_loss", m.value_loss),
        ("entropy", m.entropy),
        ("approx_kl", m.approx_kl),
        ("grad_norm", m.grad_norm),
    ] {
        if !x.is_finite() {
            return Err(RlError::Diverged {
                update: m.update,
                what: format!("{what} = {x}"),
            });
        }
    }
    Ok(())
}

fn check_len(what: &str, got: usize, want: usize) -> Result<()> {
    if got == want {
        Ok(())
    } else {
        Err(RlError::ShapeMismatch(format!(
            "env returned {got} {what} values, expected {want}"
        )))
    }
}

/// `(x - mean) / (std + 1e-8)` with the population std.
fn normalize_in_place(x: &mut [f32]) {
    let n = x.len() as f64;
    let mean = x.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = x.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    let s = var.sqrt() + 1e-8;
    for v in x.iter_mut() {
        *v = ((*v as f64 - mean) / s) as f32;
    }
}

/// `1 - Var(y - y_pred) / Var(y)`; `None` if `Var(y) = 0` or `y` is empty.
pub fn explained_variance(y_pred: &[f32], y: &[f32]) -> Option<f64> {
    let n = y.len() as f64;
    let var = |v: &mut dyn Iterator<Item = f64>| {
        let xs: Vec<f64> = v.collect();
        let m = xs.iter().sum::<f64>() / n;
        xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n
    };
    let vy = var(&mut y.iter().map(|&v| v as f64));
    let vr = var(&mut y.iter().zip(y_pred).map(|(&a, &b)| a as f64 - b as f64));
    if vy == 0.0 || !vy.is_finite() {
        None
    } else {
        Some(1.0 - vr / vy)
    }
}

fn progress_bar(enabled: bool, total: u64, pos: u64) -> indicatif::ProgressBar {
    if !enabled {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::with_draw_target(
        Some(total),
        indicatif::ProgressDrawTarget::stderr(),
    );
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "{elapsed_precise} [{bar:30}] {pos}/{len} steps ({per_sec}, ETA {eta}) {msg}",
    ) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_position(pos);
    bar
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explained_variance_hand_values() {
        let y = [1.0, 2.0, 3.0];
        assert_eq!(explained_variance(&y, &y), Some(1.0));
        // Predicting the mean explains nothing.
        assert_eq!(explained_variance(&[2.0, 2.0, 2.0], &y), Some(0.0));
        // Var(y) = 8, Var(y - pred) = 2 (neither sum of squares a multiple of n = 3)
        let ev = explained_variance(&[0.0, 0.0, 3.0], &[0.0, 0.0, 6.0]).unwrap();
        assert!((ev - 0.75).abs() < 1e-12, "{ev}");
        assert_eq!(explained_variance(&[0.0, 0.0], &[5.0, 5.0]), None);
        assert_eq!(explained_variance(&[], &[]), None);
    }

    #[test]
    fn only_truncated_unterminated_rows_are_bootstrapped() {
        let trunc = [true, true, false, false, true];
        let term = [false, true, true, false, false];
        assert_eq!(bootstrapped_rows(&trunc, &term), vec![0, 4]);
        assert!(bootstrapped_rows(&[], &[]).is_empty());
    }

    fn rollout_with_advantages(adv: &[f32]) -> Rollout {
        let n = adv.len();
        Rollout {
            actions: (0..2 * n).map(|k| k as f32).collect(),
            logp: (0..n).map(|k| -(k as f32)).collect(),
            advantages: adv.to_vec(),
            returns: (0..n).map(|k| 10.0 + k as f32).collect(),
            values: (0..n).map(|k| 20.0 + k as f32).collect(),
            ..Rollout::default()
        }
    }

    #[test]
    fn minibatch_gather_copies_rows_and_normalizes_only_when_asked() {
        let buf = rollout_with_advantages(&[1.0, 2.0, 3.0, 6.0]);
        let mut t = MinibatchTargets::default();
        // Rows 3 and 1, two action dimensions, no normalization.
        t.gather(&buf, &[3, 1], 2, AdvantageNorm::None);
        assert_eq!(t.actions, vec![6.0, 7.0, 2.0, 3.0]);
        assert_eq!(t.old_logp, vec![-3.0, -1.0]);
        assert_eq!(t.advantages, vec![6.0, 2.0]);
        assert_eq!(t.returns, vec![13.0, 11.0]);
        assert_eq!(t.old_values, vec![23.0, 21.0]);
        // Normalized: (6 - 4) / 2 = 1 and (2 - 4) / 2 = -1 (std 2, plus 1e-8).
        t.gather(&buf, &[3, 1], 2, AdvantageNorm::Whole);
        assert!((t.advantages[0] - 1.0).abs() < 1e-6 && (t.advantages[1] + 1.0).abs() < 1e-6);
        // A single row is left as it is (normalizing it would give 0).
        t.gather(&buf, &[2], 2, AdvantageNorm::Whole);
        assert_eq!(t.advantages, vec![3.0]);
        assert_eq!(t.actions, vec![4.0, 5.0]);
    }

    /// By hand: six rows whose conditioning (one value each) puts rows 4, 0, 2 in the low
    /// half and 5, 1, 3 in the high half. Low advantages 1, 2, 3 (mean 2, std sqrt(2/3)), high
    /// 10, 20, 30 (mean 20, std sqrt(200/3)): each half becomes -1.2247, 0, 1.2247 on its own,
    /// where the whole minibatch's normalization would leave the low half near -0.9.
    #[test]
    fn grouped_normalization_works_within_conditioning_quantiles() {
        let mut buf = rollout_with_advantages(&[2.0, 20.0, 3.0, 30.0, 1.0, 10.0]);
        buf.cond = vec![0.1, 5.0, 0.2, 6.0, 0.0, 4.0];
        let mut t = MinibatchTargets::default();
        let groups = AdvantageNorm::Groups {
            groups: 2,
            cond_dim: 1,
        };
        t.gather(&buf, &[0, 1, 2, 3, 4, 5], 2, groups);
        let z = 1.5f32.sqrt();
        for (got, want) in t.advantages.iter().zip([0.0, 0.0, z, z, -z, -z]) {
            assert!((got - want).abs() < 1e-5, "{:?}", t.advantages);
        }
        // One group is the whole minibatch's normalization.
        let one = AdvantageNorm::Groups {
            groups: 1,
            cond_dim: 1,
        };
        t.gather(&buf, &[0, 1, 2, 3, 4, 5], 2, one);
        let grouped = t.advantages.clone();
        t.gather(&buf, &[0, 1, 2, 3, 4, 5], 2, AdvantageNorm::Whole);
        assert_eq!(grouped, t.advantages);
        // Groups of one row are left as they are: three groups of 2 rows of a 3-row batch.
        t.gather(
            &buf,
            &[1, 3, 5],
            2,
            AdvantageNorm::Groups {
                groups: 3,
                cond_dim: 1,
            },
        );
        assert_eq!(t.advantages, vec![20.0, 30.0, 10.0]);
    }

    #[test]
    fn logged_figures_are_the_means_over_minibatches() {
        let mut sums = MinibatchSums::default();
        let mut m = UpdateMetrics {
            policy_loss: 7.0,
            ..UpdateMetrics::default()
        };
        // None ran: nothing written.
        sums.write_means(&mut m);
        assert_eq!(m.policy_loss, 7.0);
        let terms = |a: f64| PpoTerms {
            policy_loss: a,
            value_loss: 10.0 * a,
            approx_kl: 0.01 * a,
            clip_fraction: 0.1 * a,
        };
        sums.add(&terms(1.0), 3.0);
        sums.add(&terms(2.0), 5.0);
        sums.add(&terms(6.0), 10.0);
        sums.write_means(&mut m);
        assert!((m.policy_loss - 3.0).abs() < 1e-12, "{}", m.policy_loss);
        assert!((m.value_loss - 30.0).abs() < 1e-12, "{}", m.value_loss);
        assert!((m.approx_kl - 0.03).abs() < 1e-12, "{}", m.approx_kl);
        assert!((m.clip_fraction - 0.3).abs() < 1e-12, "{}", m.clip_fraction);
        assert!((m.grad_norm - 6.0).abs() < 1e-12, "{}", m.grad_norm);
    }

    #[test]
    fn advantage_normalization_is_zero_mean_unit_std() {
        let mut x = [1.0f32, 2.0, 3.0, 6.0];
        normalize_in_place(&mut x);
        let mean: f32 = x.iter().sum::<f32>() / 4.0;
        let var: f32 = x.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / 4.0;
        assert!(mean.abs() < 1e-6);
        assert!((var - 1.0).abs() < 1e-5);
    }
}
