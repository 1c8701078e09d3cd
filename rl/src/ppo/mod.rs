//! The PPO trainer: rollouts, GAE, clipped-surrogate optimization, checkpoints, metrics.
//!
//! This file holds [`Trainer`]'s public API and the `train` loop, [`TrainOptions`] and
//! [`TrainSummary`], and picks the backend of each update's optimization; the work of one
//! update is split by job, each file depending only on those below it:
//!
//! - `rollout`: collecting `n_steps` per env into the rollout buffer (policy inference,
//!   action noise, env steps, bootstrapped final values) and GAE; `parts`: the flat path's
//!   collection with the env split into one part per thread.
//! - `flat_learner` (raw buffers on the fused kernels) and `candle_learner` (candle's
//!   autograd): the two minibatch-step backends, kickstarting's imitation term in both, of
//! - `update`: the one optimization loop of an update (epochs, minibatch shuffles, KL early
//!   stop, adaptive learning rate, entropy / std statistics, metric means), which knows a
//!   backend only by its `Learner` trait.
//! - `minibatch`: a minibatch's targets (advantage normalization) and the sums of its terms.
//! - `state`: the [`Trainer`] struct and the per-step bookkeeping both collections share
//!   (normalizer, episode trackers, reward scaling); `sample`: the per-row action sampling
//!   and flat forward they share; `buffer`: the rollout buffer.
//! - `progress`: the progress bar, [`explained_variance`], finiteness and length checks.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::Var;
use policies::{ConditionedPolicy, ValueFunction};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::config::PpoConfig;
use crate::env::{EnvSpec, VecEnv};
use crate::error::{Result, RlError};
use crate::flat::{FlatBuffers, FlatNets};
use crate::kickstart::Kickstart;
use crate::metrics::{MetricsWriter, UpdateMetrics};
use crate::normalize::{RewardScaler, RunningMeanStd};
use crate::optim::AdamW;

mod buffer;
mod candle_learner;
mod flat_learner;
mod minibatch;
mod parts;
mod progress;
mod rollout;
mod sample;
mod state;
mod update;

use buffer::Rollout;
use candle_learner::CandleLearner;
use flat_learner::FlatLearner;
pub use progress::explained_variance;
use progress::{check_finite_metrics, progress_bar};
pub use state::{Trainer, EPISODE_WINDOW};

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
    /// kickstarted sets it again before training on. Both update paths (raw buffers and
    /// candle's autograd) add the same gradient.
    pub fn set_kickstart(&mut self, kickstart: Option<Kickstart>) {
        self.kickstart = kickstart;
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
        let mut m = self.optimize(nets.as_mut(), lr)?;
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

    /// `n_epochs` passes of shuffled minibatches over the rollout buffer at rate `lr`
    /// ([`Trainer::optimize_with`]): on raw buffers where `nets` are the flat views of both
    /// networks, else through candle's autograd.
    fn optimize(&mut self, nets: Option<&mut FlatNets>, lr: f64) -> Result<UpdateMetrics> {
        let buf = std::mem::take(&mut self.buf);
        let m = match nets {
            Some(nets) => FlatLearner::new(self, nets, &buf)
                .and_then(|mut l| self.optimize_with(&mut l, &buf, lr)),
            None => {
                let mut l = CandleLearner::new(self);
                self.optimize_with(&mut l, &buf, lr)
            }
        };
        self.buf = buf;
        m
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
