//! The autograd backend of the update loop: the minibatch's loss
//! `L = L_clip + vf_coef L_V - ent_coef H` built from candle tensors
//! ([`crate::loss::clipped_surrogate`], [`crate::loss::value_loss`],
//! [`crate::loss::gaussian_entropy`]), its gradients by `backward`, global-norm clipping
//! ([`crate::optim::clip_grad_norm`]) and the trainer's [`crate::AdamW`] on the variables.
//! When kickstarting, the imitation term's gradient at the mean is the raw-buffer path's
//! ([`crate::kickstart::add_imitation_grad`]), entered into the graph as `sum(mu * g)` with
//! `g` held constant, so both paths train the same function.

use candle_core::{Device, Tensor};
use policies::{ConditionedPolicy, ValueFunction};

use super::minibatch::{KickSums, Minibatch};
use super::state::Trainer;
use super::update::Learner;
use crate::error::Result;
use crate::loss::{clipped_surrogate, gaussian_entropy, gaussian_log_prob, value_loss, PpoTerms};
use crate::metrics::UpdateMetrics;
use crate::optim::clip_grad_norm;

/// The minibatch's inputs and the loss of the last [`Learner::loss`].
pub(super) struct CandleLearner {
    /// The minibatch's observations and conditioning, row-major.
    o: Vec<f32>,
    c: Vec<f32>,
    /// The total loss whose step [`Learner::step`] takes.
    loss: Option<Tensor>,
    /// Kickstarting's minibatch labels and weights, and its loss over the update.
    kick: KickSums,
    /// The imitation term's value `L_k` of the last [`Learner::loss`].
    kick_loss: Option<f64>,
}

impl CandleLearner {
    /// Buffers for the minibatches of `tr`'s config.
    pub(super) fn new<P: ConditionedPolicy, V: ValueFunction>(tr: &Trainer<P, V>) -> Self {
        let mb = tr.cfg.n_steps * tr.spec.num_envs / tr.cfg.num_minibatches;
        Self {
            o: vec![0.0f32; mb * tr.spec.obs_dim],
            c: vec![0.0f32; mb * tr.spec.cond_dim],
            loss: None,
            kick: KickSums::default(),
            kick_loss: None,
        }
    }
}

impl<P: ConditionedPolicy, V: ValueFunction> Learner<P, V> for CandleLearner {
    /// Both networks' forward on the minibatch and the loss's graph; the approximate KL
    /// (Schulman's k3 estimator) and the clip fraction from the ratios.
    fn loss(&mut self, tr: &Trainer<P, V>, batch: Minibatch<'_>) -> Result<PpoTerms> {
        let Minibatch { buf, idx, tg } = batch;
        let (obs_dim, cond_dim, ad) = (tr.spec.obs_dim, tr.spec.cond_dim, tr.spec.action_dim);
        let mb = idx.len();
        let (o, c) = (&mut self.o, &mut self.c);
        for (k, &i) in idx.iter().enumerate() {
            o[k * obs_dim..(k + 1) * obs_dim]
                .copy_from_slice(&buf.obs[i * obs_dim..(i + 1) * obs_dim]);
            c[k * cond_dim..(k + 1) * cond_dim]
                .copy_from_slice(&buf.cond[i * cond_dim..(i + 1) * cond_dim]);
        }
        let clip = tr.cfg.clip_range as f64;
        let dev = Device::Cpu;
        let obs_t = Tensor::from_slice(o, (mb, obs_dim), &dev)?;
        let cond_t = Tensor::from_slice(c, (mb, cond_dim), &dev)?;
        let act_t = Tensor::from_slice(&tg.actions, (mb, ad), &dev)?;
        let old_lp_t = Tensor::from_slice(&tg.old_logp, mb, &dev)?;
        let adv_t = Tensor::from_slice(&tg.advantages, mb, &dev)?;
        let ret_t = Tensor::from_slice(&tg.returns, mb, &dev)?;
        let ov_t = Tensor::from_slice(&tg.old_values, mb, &dev)?;

        let mean = tr.policy.mean(&obs_t, &cond_t)?;
        let log_std = match tr.policy.conditioned_log_std(&cond_t)? {
            Some(rows) => rows,
            None => tr.policy.log_std(),
        };
        let logp = gaussian_log_prob(&act_t, &mean, &log_std)?;
        let (pg_loss, ratio) = clipped_surrogate(&logp, &old_lp_t, &adv_t, clip)?;
        let r = ratio.to_vec1::<f32>()?;
        let kl = r
            .iter()
            .map(|&x| (x as f64 - 1.0) - (x as f64).ln())
            .sum::<f64>()
            / mb as f64;
        let cf = r.iter().filter(|&&x| (x as f64 - 1.0).abs() > clip).count() as f64 / mb as f64;
        let values = tr.value.value(&obs_t, &cond_t)?;
        let v_loss = value_loss(
            &values,
            &ov_t,
            &ret_t,
            tr.cfg.clip_range_vf.map(|x| x as f64),
        )?;
        let entropy = gaussian_entropy(&log_std)?;
        let mut loss = ((&pg_loss + (&v_loss * tr.cfg.vf_coef as f64)?)?
            - (&entropy * tr.cfg.ent_coef as f64)?)?;
        self.kick_loss = None;
        if let Some(k) = &tr.kickstart {
            let mu = mean.flatten_all()?.to_vec1::<f32>()?;
            let mut g = vec![0.0f32; mu.len()];
            let lk = self.kick.minibatch_term(k, buf, idx, ad, &mu, &mut g);
            // d/dmu sum(mu * g) = g = dL_k/dmu (the term's value is not L_k: that is `lk`)
            let g = Tensor::from_vec(g, (mb, ad), &dev)?;
            loss = (loss + (&mean * &g)?.sum_all()?)?;
            self.kick_loss = Some(lk);
        }
        self.loss = Some(loss);
        Ok(PpoTerms {
            policy_loss: pg_loss.to_scalar::<f32>()? as f64,
            value_loss: v_loss.to_scalar::<f32>()? as f64,
            approx_kl: kl,
            clip_fraction: cf,
        })
    }

    /// `backward` of the loss, the gradients of the optimizer's variables (0 where a
    /// variable has none), clipping, and the AdamW step.
    fn step(&mut self, tr: &mut Trainer<P, V>, lr_policy: f64, lr: f64) -> Result<f32> {
        let loss = self
            .loss
            .take()
            .expect("Learner::step follows Learner::loss");
        self.kick.add(self.kick_loss.take());
        let grads = loss.backward()?;
        let mut flat = Vec::with_capacity(tr.opt.vars().len());
        for var in tr.opt.vars() {
            flat.push(match grads.get(var.as_tensor()) {
                Some(g) => g.flatten_all()?.to_vec1::<f32>()?,
                None => vec![0.0; var.elem_count()],
            });
        }
        let gn = clip_grad_norm(&mut flat, tr.cfg.max_grad_norm);
        let n_p = tr.n_policy_vars;
        tr.opt
            .step_with(&flat, |i| if i < n_p { lr_policy } else { lr })?;
        Ok(gn)
    }

    /// The imitation term's mean over the minibatches (the variables are the parameters).
    fn finish(&mut self, _tr: &mut Trainer<P, V>, m: &mut UpdateMetrics) -> Result<()> {
        self.kick.write_mean(m);
        Ok(())
    }

    fn shared_log_std(&self, tr: &Trainer<P, V>) -> Result<(f64, Vec<f32>)> {
        let log_std = tr.policy.log_std();
        let entropy = gaussian_entropy(&log_std)?.to_scalar::<f32>()? as f64;
        Ok((entropy, log_std.to_vec1::<f32>()?))
    }
}
