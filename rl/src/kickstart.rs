//! Kickstarting: PPO with an imitation term toward teachers on part of the knob's range
//! (Schmitt et al. 2018, "Kickstarting deep reinforcement learning").
//!
//! Distillation ([`crate::distill`](mod@crate::distill)) copies teachers into a student by
//! supervised learning alone, so where two teachers' behaviours cannot be blended (two lines
//! through a track that pass a gate on either side of its frame) a student that is continuous
//! in the knob flies their average there and crashes. PPO on the whole range makes every knob
//! value fly, but settles on one behaviour family. Kickstarting joins the two: every PPO update
//! adds to the loss
//!
//! `L_k = c / B sum_i w(c_i) / d sum_j e_ij^2`
//!
//! over the rollout's rows `i` (batch `B`, actions `d` wide), where `w(c_i)` in `[0, 1]` is the
//! row's imitation weight (0 where no teacher answers its knob, so pure PPO there), `c` the
//! coefficient [`Kickstart::coef`], and `e_ij = mu_ij - clamp(mu_ij, L_ij, U_ij)` the distance
//! of the policy's mean from the teacher's action `y_ij` after the env's action clip (as in
//! [distillation](mod@crate::distill): a label at a bound asks only for a mean beyond it). The
//! labels are the teacher's answers on the states the policy itself visits (DAgger's states),
//! computed once per rollout. Where imitation and reward disagree (the handover between a
//! teacher's behaviour and PPO's own) the reward decides, so a crash there is learned away
//! instead of being copied.
//!
//! The term's gradient at the mean, `dL_k/dmu_ij = 2 c w_i e_ij / (B d)`, is added to PPO's
//! own ([`add_imitation_grad`]), on the trainer's raw-buffer path and on its autograd path
//! alike.

use crate::distill::Teacher;
use crate::error::{Result, RlError};
use crate::loss::{check_action_bounds, label_bounds};

/// The imitation weight of a row from its conditioning: `w(c)` in `[0, 1]`.
pub type WeightFn = dyn Fn(&[f32]) -> f32 + Send;

/// Teachers and the weight of their imitation term in a PPO run ([`crate::Trainer::set_kickstart`]).
pub struct Kickstart {
    teacher: Box<dyn Teacher + Send>,
    weight: Box<WeightFn>,
    /// Coefficient `c` of the imitation term.
    pub coef: f32,
    /// The bounds the env clips actions to (`[lo, hi]`), or none.
    pub action_bounds: Option<[f32; 2]>,
    rows: Vec<usize>,
    obs: Vec<f32>,
    cond: Vec<f32>,
    answers: Vec<f32>,
}

impl Kickstart {
    /// `teacher` answers every row whose `weight(cond)` is above 0 (and is never asked about
    /// the others). Errors unless `coef` is finite and at least 0 and the bounds are ordered.
    pub fn new(
        teacher: Box<dyn Teacher + Send>,
        weight: Box<WeightFn>,
        coef: f32,
        action_bounds: Option<[f32; 2]>,
    ) -> Result<Self> {
        let ok = coef.is_finite() && coef >= 0.0;
        RlError::require(ok, "kickstart.coef", "finite and >= 0", coef)?;
        check_action_bounds("kickstart.action_bounds", action_bounds)?;
        Ok(Self {
            teacher,
            weight,
            coef,
            action_bounds,
            rows: Vec::new(),
            obs: Vec::new(),
            cond: Vec::new(),
            answers: Vec::new(),
        })
    }

    /// Labels a rollout of `weights.len()` rows: `weights[i] = w(cond_i)` (clamped into
    /// `[0, 1]`), and the teacher's actions, clipped into the action bounds, in `labels[i]`
    /// where the weight is above 0 (the other rows' labels are left as they are). The teacher
    /// is asked once, about the weighted rows only.
    ///
    /// # Errors
    /// A non-finite weight or label, or the teacher's own error.
    pub fn label(
        &mut self,
        obs: &[f32],
        cond: &[f32],
        dims: (usize, usize, usize),
        labels: &mut [f32],
        weights: &mut [f32],
    ) -> Result<()> {
        let (od, cd, ad) = dims;
        let n = weights.len();
        if obs.len() != n * od || cond.len() != n * cd || labels.len() != n * ad {
            return Err(RlError::ShapeMismatch(format!(
                "kickstart: {} observations, {} conditioning values and {} labels for {n} rows",
                obs.len(),
                cond.len(),
                labels.len()
            )));
        }
        self.rows.clear();
        self.obs.clear();
        self.cond.clear();
        for i in 0..n {
            let c = &cond[i * cd..(i + 1) * cd];
            let w = (self.weight)(c);
            if !w.is_finite() {
                return Err(RlError::config(
                    "kickstart.weight",
                    format!("is {w} for the conditioning {c:?}"),
                ));
            }
            weights[i] = w.clamp(0.0, 1.0);
            if weights[i] > 0.0 {
                self.rows.push(i);
                self.obs.extend_from_slice(&obs[i * od..(i + 1) * od]);
                self.cond.extend_from_slice(c);
            }
        }
        if self.rows.is_empty() {
            return Ok(());
        }
        self.answers.resize(self.rows.len() * ad, 0.0);
        self.teacher
            .act_batch(&self.obs, &self.cond, &mut self.answers)?;
        for (k, &i) in self.rows.iter().enumerate() {
            let a = &self.answers[k * ad..(k + 1) * ad];
            if a.iter().any(|x| !x.is_finite()) {
                return Err(RlError::ShapeMismatch(format!(
                    "kickstart: the teacher answered {a:?} (not finite) for row {i}"
                )));
            }
            let dst = &mut labels[i * ad..(i + 1) * ad];
            dst.copy_from_slice(a);
            if let Some([lo, hi]) = self.action_bounds {
                dst.iter_mut().for_each(|y| *y = y.clamp(lo, hi));
            }
        }
        Ok(())
    }

    /// Tells the teacher which rows' episodes ended ([`Teacher::episodes_ended`]).
    pub fn episodes_ended(&mut self, ended: &[bool]) {
        self.teacher.episodes_ended(ended);
    }
}

/// Adds the gradient of the imitation term (module docs) over a minibatch of `B` rows to
/// `d_mean` and returns the term's value `L_k`.
///
/// # Shapes
/// `mean`, `labels`, `d_mean`: `(B, d)`; `weights`: `(B,)`.
///
/// # Panics
/// If the slices do not have the lengths of the shapes above.
pub fn add_imitation_grad(
    mean: &[f32],
    labels: &[f32],
    weights: &[f32],
    coef: f32,
    bounds: Option<[f32; 2]>,
    d_mean: &mut [f32],
) -> f64 {
    let b = weights.len();
    assert!(
        b > 0
            && mean.len() == labels.len()
            && mean.len() == d_mean.len()
            && mean.len().is_multiple_of(b),
        "add_imitation_grad: {} means, {} labels, {} gradients for {b} rows",
        mean.len(),
        labels.len(),
        d_mean.len()
    );
    let d = mean.len() / b;
    let scale = coef / (b * d) as f32;
    let mut loss = 0.0f64;
    for (i, &w) in weights.iter().enumerate() {
        if w <= 0.0 {
            continue;
        }
        for j in i * d..(i + 1) * d {
            let (mu, y) = (mean[j], labels[j]);
            let (lo, hi) = label_bounds(y, bounds);
            let e = mu - mu.clamp(lo, hi);
            loss += (scale * w * e * e) as f64;
            d_mean[j] += 2.0 * scale * w * e;
        }
    }
    loss
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Echo;
    impl Teacher for Echo {
        /// answers each row with its first observation, times 10 (so the clip shows)
        fn act_batch(&mut self, obs: &[f32], _cond: &[f32], actions: &mut [f32]) -> Result<()> {
            for (a, o) in actions.iter_mut().zip(obs) {
                *a = 10.0 * o;
            }
            Ok(())
        }
    }

    #[test]
    fn the_gradient_is_the_finite_difference_of_the_loss() {
        let mean = [0.3f32, -0.2, 0.9, 1.4, -0.7, 0.1];
        let labels = [0.1f32, 1.0, 0.5, 1.0, -1.0, 0.2];
        let weights = [1.0f32, 0.5, 0.0];
        let bounds = Some([-1.0, 1.0]);
        let mut g = [0.0f32; 6];
        let l = add_imitation_grad(&mean, &labels, &weights, 3.0, bounds, &mut g);
        // hand value: rows of 2, B = 3, d = 2, scale = 3 / 6 = 0.5
        // row 0: e = (0.2, -1.2 -> mu -0.2 < label 1.0 at the bound: e = -0.2 - 1.0)
        //   label 1.0 sits at hi: only mu >= 1 is asked, mu = -0.2: e = -1.2
        // row 1 (w 0.5): mu 0.9 vs 0.5: e = 0.4; mu 1.4 vs label 1.0 at hi: inside, e = 0
        let want = 0.5 * (0.2f64 * 0.2 + 1.2 * 1.2) + 0.5 * 0.5 * (0.4 * 0.4);
        approx::assert_abs_diff_eq!(l, want, epsilon = 1e-5);
        for j in 0..6 {
            let h = 1e-3f32;
            let mut up = mean;
            up[j] += h;
            let mut dn = mean;
            dn[j] -= h;
            let f =
                |m: &[f32]| add_imitation_grad(m, &labels, &weights, 3.0, bounds, &mut [0.0; 6]);
            let fd = (f(&up) - f(&dn)) / (2.0 * h as f64);
            approx::assert_abs_diff_eq!(g[j] as f64, fd, epsilon = 1e-3);
        }
        // the row of weight 0 gets nothing
        assert_eq!(&g[4..6], &[0.0, 0.0]);
    }

    #[test]
    fn only_weighted_rows_are_labelled_and_labels_are_clipped() {
        let weight = |c: &[f32]| if c[0] < 2.0 { 1.0 } else { 0.0 };
        let mut k =
            Kickstart::new(Box::new(Echo), Box::new(weight), 1.0, Some([-1.0, 1.0])).unwrap();
        let obs = [0.05f32, 0.5, -0.02];
        let cond = [1.5f32, 2.5, 1.9];
        let mut labels = [7.0f32; 3];
        let mut w = [0.0f32; 3];
        k.label(&obs, &cond, (1, 1, 1), &mut labels, &mut w)
            .unwrap();
        assert_eq!(w, [1.0, 0.0, 1.0]);
        // 10 * 0.05 = 0.5; the unweighted row keeps its old value; 10 * -0.02 = -0.2
        approx::assert_abs_diff_eq!(labels[0], 0.5, epsilon = 1e-6);
        assert_eq!(labels[1], 7.0);
        approx::assert_abs_diff_eq!(labels[2], -0.2, epsilon = 1e-6);
        let obs = [0.5f32, 0.5, 0.5];
        k.label(&obs, &cond, (1, 1, 1), &mut labels, &mut w)
            .unwrap();
        assert_eq!(labels[0], 1.0, "10 * 0.5 = 5 is clipped to the bound");
        assert!(k
            .label(&obs, &cond[..2], (1, 1, 1), &mut labels, &mut w)
            .is_err());
    }

    #[test]
    fn bad_settings_are_refused() {
        let w = || Box::new(|_: &[f32]| 1.0f32);
        assert!(Kickstart::new(Box::new(Echo), w(), -1.0, None).is_err());
        assert!(Kickstart::new(Box::new(Echo), w(), f32::NAN, None).is_err());
        assert!(Kickstart::new(Box::new(Echo), w(), 1.0, Some([1.0, -1.0])).is_err());
        let mut k =
            Kickstart::new(Box::new(Echo), Box::new(|_: &[f32]| f32::NAN), 1.0, None).unwrap();
        let (mut l, mut wt) = ([0.0f32], [0.0f32]);
        assert!(k.label(&[0.0], &[0.0], (1, 1, 1), &mut l, &mut wt).is_err());
    }
}
