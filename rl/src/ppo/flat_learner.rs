//! The raw-buffer backend of the update loop ([`crate::flat`]): the loss's closed-form
//! gradients at the networks' outputs ([`crate::loss::ppo_output_grads`]) plus kickstarting's
//! imitation gradient ([`crate::kickstart`]), backward through the fused kernels, global-norm
//! clipping and AdamW on the packed parameters; the parameters and moments are copied back
//! into the variables and the optimizer at the end of the update.

use std::ops::Range;

use candle_core::Tensor;
use policies::{ConditionedPolicy, ValueFunction};

use super::buffer::Rollout;
use super::minibatch::{KickSums, Minibatch};
use super::state::Trainer;
use super::update::Learner;
use crate::error::{Result, RlError};
use crate::flat::{clip_global_norm, FlatBuffers, FlatNets};
use crate::loss::{ppo_output_grads, LogStd, PpoCoefs, PpoOutputGrads, PpoTerms};
use crate::metrics::UpdateMetrics;
use crate::optim::{adamw_update, AdamWConfig};

/// The flat views of both networks and the update's buffers (the trainer's, taken for the
/// update and given back by [`Learner::finish`]).
pub(super) struct FlatLearner<'a> {
    nets: &'a mut FlatNets,
    fb: FlatBuffers,
    /// Where the shared log-std sits in the policy's packed parameters.
    log_std_range: Range<usize>,
    /// A log-std per row where it depends on the conditioning (`log_std_cond`).
    per_row_std: bool,
    /// Rows of a minibatch.
    mb: usize,
    coefs: PpoCoefs,
    adam: AdamWConfig,
    /// The minibatch's conditioning and per-row log-std (with `per_row_std`).
    mb_cond: Vec<f32>,
    mb_ls: Vec<f32>,
    kick: KickSums,
    /// The imitation term of the last [`Learner::loss`], summed when its step is taken.
    kick_loss: Option<f64>,
}

impl<'a> FlatLearner<'a> {
    /// Checks the flat views, loads the optimizer's moments into the packed layouts and
    /// prepares the policy's inputs of the whole rollout `buf` (the value's were prepared by
    /// the rollout).
    pub(super) fn new<P: ConditionedPolicy, V: ValueFunction>(
        tr: &mut Trainer<P, V>,
        nets: &'a mut FlatNets,
        buf: &Rollout,
    ) -> Result<Self> {
        let ad = tr.spec.action_dim;
        let batch = tr.cfg.n_steps * tr.spec.num_envs;
        let mb = batch / tr.cfg.num_minibatches;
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
        let mut fb = std::mem::take(&mut tr.flat);
        fb.load_moments(nets, &tr.opt.m, &tr.opt.v);
        nets.policy
            .prepare(&buf.obs, &buf.cond, batch, &mut fb.full_p);
        // `fb.full_v` holds the value inputs of this rollout (prepared by `rollout`).
        if fb.full_v.rows != batch {
            return Err(RlError::ShapeMismatch(format!(
                "flat update: {} prepared value rows for a batch of {batch}",
                fb.full_v.rows
            )));
        }
        let per_row_std = nets.policy.log_std_cond_range().is_some();
        fb.d_mean.resize(mb * ad, 0.0);
        fb.d_log_std
            .resize(if per_row_std { mb * ad } else { ad }, 0.0);
        fb.d_values.resize(mb, 0.0);
        let coefs = PpoCoefs {
            clip: tr.cfg.clip_range,
            clip_vf: tr.cfg.clip_range_vf,
            vf_coef: tr.cfg.vf_coef,
            ent_coef: tr.cfg.ent_coef,
        };
        Ok(Self {
            nets,
            fb,
            log_std_range,
            per_row_std,
            mb,
            coefs,
            adam: *tr.opt.config(),
            mb_cond: Vec::new(),
            mb_ls: Vec::new(),
            kick: KickSums::default(),
            kick_loss: None,
        })
    }
}

impl<P: ConditionedPolicy, V: ValueFunction> Learner<P, V> for FlatLearner<'_> {
    /// Forward of both networks on the minibatch, the loss terms and their gradients at the
    /// outputs (into `d_mean`, `d_log_std`, `d_values`), and, when kickstarting, the
    /// imitation term's gradient added to `d_mean`.
    fn loss(&mut self, tr: &Trainer<P, V>, batch: Minibatch<'_>) -> Result<PpoTerms> {
        let Minibatch { buf, idx, tg } = batch;
        let (ad, cd, mb) = (tr.spec.action_dim, tr.spec.cond_dim, self.mb);
        let (nets, fb) = (&*self.nets, &mut self.fb);
        fb.mb_p.gather(&fb.full_p, idx);
        fb.mb_v.gather(&fb.full_v, idx);
        let mean = nets.policy.forward(&fb.mb_p, &mut fb.ws_p);
        let values = nets.value.forward(&fb.mb_v, &mut fb.ws_v);
        let log_std = if self.per_row_std {
            self.mb_cond.clear();
            for &i in idx {
                self.mb_cond
                    .extend_from_slice(&buf.cond[i * cd..(i + 1) * cd]);
            }
            nets.policy.log_std_rows(&self.mb_cond, mb, &mut self.mb_ls);
            LogStd::PerRow(&self.mb_ls)
        } else {
            LogStd::Shared(&nets.policy.params()[self.log_std_range.clone()])
        };
        let terms = ppo_output_grads(
            &tg.as_targets(),
            mean,
            log_std,
            values,
            &self.coefs,
            PpoOutputGrads {
                d_mean: &mut fb.d_mean,
                d_log_std: &mut fb.d_log_std,
                d_values: &mut fb.d_values,
            },
        );
        self.kick_loss = tr.kickstart.as_ref().map(|k| {
            self.kick
                .minibatch_term(k, buf, idx, ad, mean, &mut fb.d_mean)
        });
        Ok(terms)
    }

    /// Backward through the fused kernels (the shared log-std's gradient is its output
    /// gradient), clipping over both networks, AdamW on the packed parameters.
    fn step(&mut self, tr: &mut Trainer<P, V>, lr_policy: f64, lr: f64) -> Result<f32> {
        self.kick.add(self.kick_loss.take());
        let (nets, fb) = (&mut *self.nets, &mut self.fb);
        nets.policy
            .backward(&fb.mb_p, &fb.d_mean, &mut fb.ws_p, &mut fb.grad_p);
        if self.per_row_std {
            nets.policy
                .log_std_backward(&self.mb_cond, &fb.d_log_std, self.mb, &mut fb.grad_p);
        } else {
            fb.grad_p[self.log_std_range.clone()].copy_from_slice(&fb.d_log_std);
        }
        nets.value
            .backward(&fb.mb_v, &fb.d_values, &mut fb.ws_v, &mut fb.grad_v);
        let gn = clip_global_norm(&mut fb.grad_p, &mut fb.grad_v, tr.cfg.max_grad_norm);
        tr.opt.step += 1;
        let step = tr.opt.step;
        let FlatBuffers {
            grad_p,
            grad_v,
            m_p,
            v_p,
            m_v,
            v_v,
            ..
        } = fb;
        let adam = &self.adam;
        nets.policy
            .update_params(|w| adamw_update(w, grad_p, m_p, v_p, step, lr_policy, adam));
        nets.value
            .update_params(|w| adamw_update(w, grad_v, m_v, v_v, step, lr, adam));
        Ok(gn)
    }

    /// The imitation term's mean, the packed parameters and moments back into the variables
    /// and the optimizer, and the buffers back into the trainer.
    fn finish(&mut self, tr: &mut Trainer<P, V>, m: &mut UpdateMetrics) -> Result<()> {
        self.kick.write_mean(m);
        let nets = &*self.nets;
        for (i, (net, seg)) in nets.slots.iter().enumerate() {
            let var = &tr.opt.vars()[i];
            let mut data = vec![0.0f32; seg.len()];
            seg.packed_to_var(&nets.net(*net).params()[seg.range()], &mut data);
            var.set(&Tensor::from_vec(data, var.shape(), var.device())?)?;
        }
        self.fb.store_moments(nets, &mut tr.opt.m, &mut tr.opt.v);
        tr.flat = std::mem::take(&mut self.fb);
        Ok(())
    }

    fn shared_log_std(&self, _tr: &Trainer<P, V>) -> Result<(f64, Vec<f32>)> {
        let ls = &self.nets.policy.params()[self.log_std_range.clone()];
        Ok((
            policies::distribution::gaussian_entropy_of_log_std(ls),
            ls.to_vec(),
        ))
    }
}
