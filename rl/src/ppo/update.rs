//! The optimization phase of an update, written once for both backends: `n_epochs` passes
//! over the rollout in shuffled minibatches, each minibatch's loss terms, the KL early stop,
//! the adaptive learning rate, the entropy / std statistics after the update, and the means
//! of the logged figures.
//!
//! A backend ([`Learner`]) supplies only the minibatch step itself and its per-update setup
//! and teardown: `FlatLearner` on raw buffers (closed-form output gradients, backward
//! through the fused kernels, AdamW on the packed parameters, kickstarting) or
//! `CandleLearner` through candle's autograd; the trainer's update picks one and runs this
//! loop over it, which knows only the trait.
//!
//! Per minibatch `B` of `n_steps * num_envs / num_minibatches` rows (in the order of the
//! epoch's shuffle, drawn from the trainer's RNG):
//!
//! 1. the rows' targets ([`MinibatchTargets::gather`], advantages normalized as configured);
//! 2. [`Learner::loss`]: forward at the current parameters and the terms of
//!    `L = L_clip + vf_coef L_V - ent_coef H` ([`crate::loss`]), with the approximate KL
//!    `k = mean((r - 1) - ln r)`;
//! 3. when `target_kl` is set and `k > 1.5 target_kl`, the update stops here (this
//!    minibatch takes no step and the epoch does not count);
//! 4. the adaptive schedule's rate follows `k` ([`crate::LrSchedule::AdaptiveKl`]);
//! 5. [`Learner::step`]: backward, global gradient-norm clipping to `max_grad_norm`, one
//!    AdamW step (the policy's rate 0 during `policy_warmup_updates`); its gradient norm
//!    before clipping and the terms of 2 are summed into the update's means.

use candle_core::{Device, Tensor};
use policies::{ConditionedPolicy, ValueFunction};
use rand::seq::SliceRandom;

use super::buffer::Rollout;
use super::minibatch::{AdvantageNorm, Minibatch, MinibatchSums, MinibatchTargets};
use super::progress::explained_variance;
use super::state::Trainer;
use crate::error::Result;
use crate::loss::{gaussian_entropy, PpoTerms};
use crate::metrics::UpdateMetrics;

/// One backend of the optimization loop ([`Trainer::optimize_with`]): the minibatch step,
/// split at the KL early stop, and what the update needs after its last step.
pub(super) trait Learner<P: ConditionedPolicy, V: ValueFunction> {
    /// The forward pass of the minibatch `batch` at the current parameters and its loss terms; changes no parameter. [`Learner::step`] then takes the
    /// step of this loss, unless the KL early stop ends the update first.
    fn loss(&mut self, tr: &Trainer<P, V>, batch: Minibatch<'_>) -> Result<PpoTerms>;

    /// Backward of the loss of the last [`Learner::loss`], global gradient-norm clipping and
    /// one AdamW step, at rate `lr_policy` for the policy's parameters and `lr` for the
    /// value's. Returns the gradient norm before clipping.
    fn step(&mut self, tr: &mut Trainer<P, V>, lr_policy: f64, lr: f64) -> Result<f32>;

    /// After the last step: the parameters where the trainer's variables hold them, and
    /// the backend's own figures in `m`.
    fn finish(&mut self, tr: &mut Trainer<P, V>, m: &mut UpdateMetrics) -> Result<()>;

    /// The entropy of the policy's shared log-std (after [`Learner::finish`]) and that
    /// log-std.
    fn shared_log_std(&self, tr: &Trainer<P, V>) -> Result<(f64, Vec<f32>)>;
}

impl<P: ConditionedPolicy, V: ValueFunction> Trainer<P, V> {
    /// The optimization loop of an update (see the module docs) over backend `l`.
    pub(super) fn optimize_with<L: Learner<P, V>>(
        &mut self,
        l: &mut L,
        buf: &Rollout,
        mut lr: f64,
    ) -> Result<UpdateMetrics> {
        let batch = self.cfg.n_steps * self.spec.num_envs;
        let mb = batch / self.cfg.num_minibatches;
        let ad = self.spec.action_dim;
        let mut idx: Vec<usize> = (0..batch).collect();
        let mut m = UpdateMetrics {
            learning_rate: lr,
            explained_variance: explained_variance(&buf.values, &buf.returns),
            ..Default::default()
        };
        let mut sums = MinibatchSums::default();
        let mut tg = MinibatchTargets::default();
        'epochs: for _epoch in 0..self.cfg.n_epochs {
            idx.shuffle(&mut self.rng);
            for chunk in idx.chunks_exact(mb) {
                tg.gather(buf, chunk, ad, self.advantage_norm());
                let terms = l.loss(
                    self,
                    Minibatch {
                        buf,
                        idx: chunk,
                        tg: &tg,
                    },
                )?;
                if let Some(t) = self.cfg.target_kl {
                    if terms.approx_kl > 1.5 * t as f64 {
                        break 'epochs;
                    }
                }
                lr = self.adapt_lr(lr, terms.approx_kl);
                let lr_policy = self.policy_lr(lr);
                let gn = l.step(self, lr_policy, lr)?;
                sums.add(&terms, gn);
            }
            m.epochs += 1;
        }
        sums.write_means(&mut m);
        l.finish(self, &mut m)?;
        if !self.conditioned_std_stats(buf, &mut m)? {
            let (entropy, ls) = l.shared_log_std(self)?;
            m.entropy = entropy;
            m.action_std = ls.iter().map(|x| x.exp() as f64).sum::<f64>() / ls.len().max(1) as f64;
        }
        Ok(m)
    }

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

    /// The rate for the next minibatch step after one with approximate KL `kl` (the
    /// adaptive schedule's state follows it; other schedules keep `lr`).
    fn adapt_lr(&mut self, lr: f64, kl: f64) -> f64 {
        if let crate::LrSchedule::AdaptiveKl { .. } = self.cfg.lr_schedule {
            self.adaptive_lr = self.cfg.lr_schedule.adapt(lr, kl);
            self.adaptive_lr
        } else {
            lr
        }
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
}
