//! A minibatch's targets and the sums over an update's minibatches: [`MinibatchTargets`]
//! gathers the rollout rows of a minibatch (normalizing its advantages as configured,
//! [`AdvantageNorm`]), [`MinibatchSums`] averages the loss terms and gradient norms into the
//! update's metrics, and [`KickSums`] holds kickstarting's imitation term.

use super::buffer::Rollout;
use crate::kickstart::{add_imitation_grad, Kickstart};
use crate::loss::{PpoTargets, PpoTerms};
use crate::metrics::UpdateMetrics;

/// One minibatch's rows of the rollout's targets (reused across minibatches).
#[derive(Default)]
pub(super) struct MinibatchTargets {
    pub(super) actions: Vec<f32>,
    pub(super) old_logp: Vec<f32>,
    pub(super) advantages: Vec<f32>,
    pub(super) returns: Vec<f32>,
    pub(super) old_values: Vec<f32>,
    /// Scratch of the grouped normalization: minibatch rows by conditioning, one group.
    order: Vec<usize>,
    group: Vec<f32>,
}

/// One minibatch as a learner (`update::Learner`) sees it: the rollout, its rows `idx` (in the
/// epoch's shuffled order) and their targets.
#[derive(Clone, Copy)]
pub(super) struct Minibatch<'a> {
    pub(super) buf: &'a Rollout,
    pub(super) idx: &'a [usize],
    pub(super) tg: &'a MinibatchTargets,
}

/// How a minibatch's advantages are normalized ([`crate::PpoConfig::normalize_advantage`],
/// [`crate::PpoConfig::advantage_groups`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum AdvantageNorm {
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
    pub(super) fn gather(&mut self, buf: &Rollout, idx: &[usize], ad: usize, norm: AdvantageNorm) {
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

    pub(super) fn as_targets(&self) -> PpoTargets<'_> {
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
pub(super) struct KickSums {
    pub(super) labels: Vec<f32>,
    pub(super) weights: Vec<f32>,
    pub(super) loss: f64,
    pub(super) minibatches: usize,
}

impl KickSums {
    /// The imitation term of `k` over the minibatch rows `idx` of `buf` at the policy's means
    /// `mean` (`(B, ad)`): returns its value and adds its gradient to `d_mean`.
    pub(super) fn minibatch_term(
        &mut self,
        k: &Kickstart,
        buf: &Rollout,
        idx: &[usize],
        ad: usize,
        mean: &[f32],
        d_mean: &mut [f32],
    ) -> f64 {
        self.labels.clear();
        self.weights.clear();
        for &i in idx {
            self.labels
                .extend_from_slice(&buf.kick_labels[i * ad..(i + 1) * ad]);
            self.weights.push(buf.kick_weights[i]);
        }
        add_imitation_grad(
            mean,
            &self.labels,
            &self.weights,
            k.coef,
            k.action_bounds,
            d_mean,
        )
    }

    /// Counts the value of a minibatch's term once its step is taken.
    pub(super) fn add(&mut self, loss: Option<f64>) {
        if let Some(l) = loss {
            self.loss += l;
            self.minibatches += 1;
        }
    }

    /// The term's mean over the update's minibatches into `m` (nothing when none ran).
    pub(super) fn write_mean(&self, m: &mut UpdateMetrics) {
        if self.minibatches > 0 {
            m.kickstart_loss = Some(self.loss / self.minibatches as f64);
        }
    }
}

/// Sums of the per-minibatch loss terms of one update, averaged into its metrics.
#[derive(Default)]
pub(super) struct MinibatchSums {
    n: usize,
    terms: PpoTerms,
    grad_norm: f64,
}

impl MinibatchSums {
    pub(super) fn add(&mut self, t: &PpoTerms, grad_norm: f32) {
        self.n += 1;
        self.terms.policy_loss += t.policy_loss;
        self.terms.value_loss += t.value_loss;
        self.terms.approx_kl += t.approx_kl;
        self.terms.clip_fraction += t.clip_fraction;
        self.grad_norm += grad_norm as f64;
    }

    /// Writes the means over the minibatches (nothing when none ran).
    pub(super) fn write_means(&self, m: &mut UpdateMetrics) {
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

#[cfg(test)]
mod tests {
    use super::*;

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
