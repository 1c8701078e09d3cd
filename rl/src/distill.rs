//! Distilling teachers into one conditioned policy: DAgger (Ross, Gordon and Bagnell 2011).
//!
//! A conditioned policy trained on a whole knob range settles on one behaviour family, and
//! where the best behaviour changes abruptly along the knob (a different line through the
//! same track at the low end of the range, say), PPO on the range does not find or keep the
//! second family. Experts trained on parts of the range do. [`distill`] copies them into one
//! student network by supervised learning on the states the student itself visits:
//!
//! 1. Roll out the vector env for [`DistillConfig::steps_per_iteration`] steps. At each step
//!    each env acts with the teacher's action with probability `beta_i =
//!    teacher_probability * teacher_decay^i` and with the student's mean action otherwise, plus
//!    Gaussian noise of standard deviation [`DistillConfig::exploration_std`]; every visited
//!    `(obs, cond)` is stored with the teacher's action there as its label.
//! 2. Aggregate with the data of earlier iterations (at most
//!    [`DistillConfig::max_samples`], the oldest dropped first).
//! 3. Fit the student's mean action to the labels: [`DistillConfig::epochs`] passes of
//!    AdamW over shuffled minibatches of the mean squared error
//!    `L = 1 / (b A) sum_r sum_j (mu_j(o_r, c_r) - y_rj)^2`, through candle's autograd.
//!    With [`DistillConfig::action_bounds`] `[lo, hi]` (the env clips actions there) the error
//!    is measured after the clip: a label at `hi` asks only for `mu >= hi`, one at `lo` for
//!    `mu <= lo`, one inside for `mu = y`, i.e. `e = mu - clamp(mu, L, U)` with `L = -inf` where
//!    `y = lo` (else `y`) and `U = +inf` where `y = hi` (else `y`). A teacher whose raw means
//!    lie far outside the bounds then costs the student nothing it would not see.
//!
//! Step 1 with `beta = 0` is what makes it DAgger rather than behaviour cloning: the labels
//! come from the states the student's own mistakes lead to, so errors do not compound over an
//! episode. The student's observation normalizer is used as it is (a student that starts from
//! a trained policy keeps that policy's); its log-std is not trained. A teacher is anything
//! that maps a batch of raw observations and conditioning to actions ([`Teacher`]); a
//! [`KnobSwitch`] gives each part of a knob's range its own teacher.

use candle_core::{Device, Tensor, Var};
use policies::ConditionedPolicy;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::env::VecEnv;
use crate::error::{Result, RlError};
use crate::loss::{check_action_bounds, label_bounds};
use crate::optim::{AdamW, AdamWConfig};

/// An expert whose actions the student learns.
pub trait Teacher {
    /// Actions for a batch of rows.
    ///
    /// # Shapes
    /// `obs: (b, obs_dim)`, `cond: (b, cond_dim)`, `actions: (b, action_dim)`, flat row-major.
    fn act_batch(&mut self, obs: &[f32], cond: &[f32], actions: &mut [f32]) -> Result<()>;

    /// Told after every env step which rows' episodes ended in it (`ended[r]`: terminated or
    /// truncated, so row `r`'s next observation starts a new episode). A teacher that keeps
    /// state per row (a filter, an integrator) resets those rows here; [`distill`] calls it
    /// with one flag per env, in env order, the rows of [`Teacher::act_batch`]. Default:
    /// nothing (a memoryless teacher).
    fn episodes_ended(&mut self, ended: &[bool]) {
        let _ = ended;
    }
}

/// One teacher per interval of one conditioning component: row `r` is answered by the first
/// teacher whose interval `[lo, hi)` holds `cond[r][component]` (the last interval also holds
/// its upper end), and a row outside every interval is an error.
///
/// With a blend width `w` ([`KnobSwitch::with_blend`]) the handover between neighbouring
/// intervals is a ramp instead of a step: within `w / 2` of a boundary `b` between teachers
/// `k` and `k + 1` the answer is `(1 - s) a_k + s a_{k+1}` with `s = (c - b + w / 2) / w`, so
/// the labels are continuous in the knob and a student continuous in the knob can fit them
/// there. Whether the teachers' blend flies is the caller's to check: fly the switch itself
/// as a policy.
pub struct KnobSwitch<T> {
    component: usize,
    cond_dim: usize,
    obs_dim: usize,
    action_dim: usize,
    parts: Vec<(f32, f32, T)>,
    blend: f32,
    scratch: Vec<f32>,
}

impl<T: Teacher> KnobSwitch<T> {
    /// Teachers `parts[k] = (lo, hi, teacher)` keyed on conditioning component `component`
    /// of rows `cond_dim` long, with observations `obs_dim` and actions `action_dim` long.
    pub fn new(
        component: usize,
        cond_dim: usize,
        obs_dim: usize,
        action_dim: usize,
        parts: Vec<(f32, f32, T)>,
    ) -> Result<Self> {
        if component >= cond_dim {
            return Err(RlError::config(
                "knob_switch.component",
                format!("is {component}, but the conditioning has {cond_dim} components"),
            ));
        }
        if parts.is_empty() {
            return Err(RlError::config(
                "knob_switch.parts",
                "needs one teacher at least",
            ));
        }
        for (k, (lo, hi, _)) in parts.iter().enumerate() {
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(RlError::config(
                    "knob_switch.parts",
                    format!("interval {k} is [{lo}, {hi}): it must be finite and lo < hi"),
                ));
            }
        }
        Ok(Self {
            component,
            cond_dim,
            obs_dim,
            action_dim,
            parts,
            blend: 0.0,
            scratch: vec![0.0; action_dim],
        })
    }

    /// Ramps the handover over `width` of the knob around every inner boundary (see the type's
    /// docs); 0 is a step. Errors unless `width` is finite, at least 0, and no wider than the
    /// narrowest interval (a ramp must not reach past a neighbour's own interval).
    pub fn with_blend(mut self, width: f32) -> Result<Self> {
        let narrowest = self
            .parts
            .iter()
            .map(|(lo, hi, _)| hi - lo)
            .fold(f32::INFINITY, f32::min);
        if !(width.is_finite() && width >= 0.0 && (self.parts.len() == 1 || width <= narrowest)) {
            return Err(RlError::config(
                "knob_switch.blend",
                format!(
                    "is {width}: it must be finite, at least 0 and at most the narrowest \
                     interval ({narrowest})"
                ),
            ));
        }
        self.blend = width;
        Ok(self)
    }

    /// The blend width (0: a step at each boundary).
    pub fn blend(&self) -> f32 {
        self.blend
    }

    /// The teachers answering knob value `c` and the weight of the second: `(k, None)` for
    /// teacher `k` alone, `(k, Some((k + 1, s)))` on a ramp.
    fn weights_of(&self, c: f32) -> Option<(usize, Option<(usize, f32)>)> {
        let k = self.part_of(c)?;
        if self.blend > 0.0 {
            let h = 0.5 * self.blend;
            if k + 1 < self.parts.len() {
                let b = self.parts[k].1;
                if c > b - h {
                    return Some((k, Some((k + 1, (c - b + h) / self.blend))));
                }
            }
            if k > 0 {
                let b = self.parts[k].0;
                if c < b + h {
                    return Some((k - 1, Some((k, (c - b + h) / self.blend))));
                }
            }
        }
        Some((k, None))
    }

    /// Which teacher answers the knob value `c`, if any.
    pub fn part_of(&self, c: f32) -> Option<usize> {
        let last = self.parts.len() - 1;
        self.parts
            .iter()
            .enumerate()
            .position(|(k, (lo, hi, _))| c >= *lo && (c < *hi || (k == last && c == *hi)))
    }
}

impl<T: Teacher> Teacher for KnobSwitch<T> {
    fn act_batch(&mut self, obs: &[f32], cond: &[f32], actions: &mut [f32]) -> Result<()> {
        let (o, c, a) = (self.obs_dim, self.cond_dim, self.action_dim);
        let b = obs.len() / o.max(1);
        if obs.len() != b * o || cond.len() != b * c || actions.len() != b * a {
            return Err(RlError::ShapeMismatch(format!(
                "knob switch: {} observations, {} conditioning values and {} actions are not \
                 {b} rows of {o}, {c} and {a}",
                obs.len(),
                cond.len(),
                actions.len()
            )));
        }
        for r in 0..b {
            let knob = cond[r * c + self.component];
            let (k, ramp) = self.weights_of(knob).ok_or_else(|| {
                RlError::ShapeMismatch(format!(
                    "knob switch: conditioning component {} = {knob} lies in no teacher's interval",
                    self.component
                ))
            })?;
            let (orow, crow) = (&obs[r * o..(r + 1) * o], &cond[r * c..(r + 1) * c]);
            let arow = &mut actions[r * a..(r + 1) * a];
            self.parts[k].2.act_batch(orow, crow, arow)?;
            if let Some((k2, s)) = ramp {
                let mut other = std::mem::take(&mut self.scratch);
                let res = self.parts[k2].2.act_batch(orow, crow, &mut other);
                for (x, y) in arow.iter_mut().zip(&other) {
                    *x = (1.0 - s) * *x + s * y;
                }
                self.scratch = other;
                res?;
            }
        }
        Ok(())
    }

    /// Rows reach the parts one at a time, so a part cannot keep per-row state; the call is
    /// passed on to every part unchanged for those that keep other state.
    fn episodes_ended(&mut self, ended: &[bool]) {
        for (_, _, t) in &mut self.parts {
            t.episodes_ended(ended);
        }
    }
}

/// Settings of [`distill`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DistillConfig {
    /// DAgger iterations (rollout, aggregate, fit). Default 10.
    pub iterations: usize,
    /// Vector-env steps per iteration (each gives `num_envs` samples). Default 250.
    pub steps_per_iteration: usize,
    /// Passes over the aggregated data per iteration. Default 4.
    pub epochs: usize,
    /// Rows per AdamW step. Default 5000.
    pub minibatch_size: usize,
    /// AdamW learning rate. Default 3e-4.
    pub learning_rate: f64,
    /// Probability that the teacher acts, per env and step, at iteration 0. Default 1.
    pub teacher_probability: f64,
    /// Factor on that probability per iteration (`beta_i = p d^i`). Default 0.5.
    pub teacher_decay: f64,
    /// Standard deviation of the Gaussian noise added to the acting action (not to the
    /// labels), in action units. Default 0.
    pub exploration_std: f32,
    /// Most samples kept over iterations; the oldest are dropped first. Default 2,000,000.
    pub max_samples: usize,
    /// Bounds `[lo, hi]` the env clips actions to: labels and acting actions are clipped into
    /// them, so the student is not asked to match what the env never sees. Default none.
    pub action_bounds: Option<[f32; 2]>,
    /// Seed of the env reset, the teacher-or-student draws, the noise and the shuffles.
    /// Default 0.
    pub seed: u64,
    /// AdamW moments and weight decay.
    pub adam: AdamWConfig,
}

impl Default for DistillConfig {
    fn default() -> Self {
        Self {
            iterations: 10,
            steps_per_iteration: 250,
            epochs: 4,
            minibatch_size: 5000,
            learning_rate: 3e-4,
            teacher_probability: 1.0,
            teacher_decay: 0.5,
            exploration_std: 0.0,
            max_samples: 2_000_000,
            action_bounds: None,
            seed: 0,
            adam: AdamWConfig::default(),
        }
    }
}

impl DistillConfig {
    /// Rejects settings that cannot run.
    pub fn validate(&self) -> Result<()> {
        let positive = |field: &'static str, v: usize| {
            if v == 0 {
                Err(RlError::config(field, "must be at least 1"))
            } else {
                Ok(())
            }
        };
        positive("distill.iterations", self.iterations)?;
        positive("distill.steps_per_iteration", self.steps_per_iteration)?;
        positive("distill.epochs", self.epochs)?;
        positive("distill.minibatch_size", self.minibatch_size)?;
        positive("distill.max_samples", self.max_samples)?;
        let DistillConfig {
            learning_rate: lr,
            teacher_probability: p,
            teacher_decay: decay,
            exploration_std: std,
            ..
        } = *self;
        let ok = lr > 0.0 && lr.is_finite();
        RlError::require(ok, "distill.learning_rate", "> 0", lr)?;
        let unit = |x: f64| (0.0..=1.0).contains(&x);
        RlError::require(unit(p), "distill.teacher_probability", "in [0, 1]", p)?;
        RlError::require(unit(decay), "distill.teacher_decay", "in [0, 1]", decay)?;
        let ok = std >= 0.0 && std.is_finite();
        RlError::require(ok, "distill.exploration_std", ">= 0", std)?;
        check_action_bounds("distill.action_bounds", self.action_bounds)?;
        self.adam.validate()
    }

    /// The probability that the teacher acts in iteration `i`.
    pub fn beta(&self, i: usize) -> f64 {
        self.teacher_probability * self.teacher_decay.powi(i as i32)
    }
}

/// What one iteration of [`distill`] did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DistillIteration {
    /// Iteration index, from 0.
    pub iteration: usize,
    /// Probability that the teacher acted.
    pub beta: f64,
    /// Samples collected in this iteration.
    pub new_samples: usize,
    /// Samples in the aggregated data set after this iteration's collection.
    pub samples: usize,
    /// The student's mean squared error on this iteration's new samples before fitting: how
    /// far it was from the teachers on the states it (and the teachers) led to.
    pub loss_on_new: f64,
    /// Mean minibatch loss of the last epoch.
    pub train_loss: f64,
    /// Episodes that ended during the rollout.
    pub episodes: usize,
    /// Their mean return (NaN if none ended).
    pub mean_episode_return: f64,
    /// Their share ended by termination (a crash, for a racing task).
    pub terminated_share: f64,
}

/// The aggregated data set: rows of observation, conditioning and label.
struct Dataset {
    obs: Vec<f32>,
    cond: Vec<f32>,
    label: Vec<f32>,
    dims: (usize, usize, usize),
}

impl Dataset {
    fn rows(&self) -> usize {
        self.label.len() / self.dims.2
    }

    fn push(&mut self, obs: &[f32], cond: &[f32], label: &[f32]) {
        self.obs.extend_from_slice(obs);
        self.cond.extend_from_slice(cond);
        self.label.extend_from_slice(label);
    }

    /// Drops the oldest rows beyond `cap`.
    fn keep_newest(&mut self, cap: usize) {
        let rows = self.rows();
        if rows > cap {
            let drop = rows - cap;
            let (o, c, a) = self.dims;
            self.obs.drain(..drop * o);
            self.cond.drain(..drop * c);
            self.label.drain(..drop * a);
        }
    }

    /// The rows `idx` as tensors `(obs, cond, (lower, upper))`, the label intervals of
    /// [`label_interval`] under `bounds`.
    fn gather(
        &self,
        idx: &[usize],
        bounds: Option<[f32; 2]>,
    ) -> Result<(Tensor, Tensor, (Tensor, Tensor))> {
        let (o, c, a) = self.dims;
        let pick = |src: &[f32], w: usize| -> Vec<f32> {
            let mut out = Vec::with_capacity(idx.len() * w);
            for &i in idx {
                out.extend_from_slice(&src[i * w..(i + 1) * w]);
            }
            out
        };
        let b = idx.len();
        let (lower, upper) = label_interval(&pick(&self.label, a), bounds);
        Ok((
            Tensor::from_vec(pick(&self.obs, o), (b, o), &Device::Cpu)?,
            Tensor::from_vec(pick(&self.cond, c), (b, c), &Device::Cpu)?,
            (
                Tensor::from_vec(lower, (b, a), &Device::Cpu)?,
                Tensor::from_vec(upper, (b, a), &Device::Cpu)?,
            ),
        ))
    }
}

/// The interval `[L, U]` each label asks the student's mean to lie in (module docs): the
/// label itself, opened to infinity on the side of a bound it sits at.
fn label_interval(label: &[f32], bounds: Option<[f32; 2]>) -> (Vec<f32>, Vec<f32>) {
    label.iter().map(|&y| label_bounds(y, bounds)).unzip()
}

/// Mean squared distance of the policy's mean action from the intervals `[lower, upper]`
/// ([`label_interval`]), as a scalar tensor.
fn mse<P: ConditionedPolicy>(
    policy: &P,
    obs: &Tensor,
    cond: &Tensor,
    (lower, upper): &(Tensor, Tensor),
) -> Result<Tensor> {
    let mu = policy.mean(obs, cond)?;
    let inside = mu.broadcast_maximum(lower)?.broadcast_minimum(upper)?;
    Ok((mu - inside)?.sqr()?.mean_all()?)
}

fn clip_into(x: &mut [f32], bounds: Option<[f32; 2]>) {
    if let Some([lo, hi]) = bounds {
        for v in x {
            *v = v.clamp(lo, hi);
        }
    }
}

/// Distils `teacher` into `student` on `env` (module docs). `on_iteration` sees each
/// iteration's record and the student after its fit (to save it, print, or stop early by
/// returning an error). Returns every iteration's record.
///
/// # Errors
/// A bad config, sizes that differ between the env and the student, a teacher or env error,
/// or a non-finite loss (the student is then left as the last finite step made it).
pub fn distill<E, P, T>(
    env: &mut E,
    student: &mut P,
    teacher: &mut T,
    cfg: &DistillConfig,
    mut on_iteration: impl FnMut(&DistillIteration, &P) -> Result<()>,
) -> Result<Vec<DistillIteration>>
where
    E: VecEnv,
    P: ConditionedPolicy,
    T: Teacher,
{
    cfg.validate()?;
    let spec = env.spec();
    if student.obs_dim() != spec.obs_dim
        || student.action_dim() != spec.action_dim
        || student.cond_dim() > spec.cond_dim
    {
        return Err(RlError::ShapeMismatch(format!(
            "student takes {} observations, {} conditioning values and gives {} actions; the \
             env has {}, {} and {}",
            student.obs_dim(),
            student.cond_dim(),
            student.action_dim(),
            spec.obs_dim,
            spec.cond_dim,
            spec.action_dim
        )));
    }
    let (n, o, c, a) = (spec.num_envs, spec.obs_dim, spec.cond_dim, spec.action_dim);
    // A student may read fewer conditioning components than the env gives (none, for a
    // fixed policy); it reads the first ones.
    let cs = student.cond_dim();
    let student_cond = |cond: &[f32]| -> Vec<f32> {
        cond.chunks(c.max(1))
            .take(n)
            .flat_map(|row| row[..cs].iter().copied())
            .collect()
    };
    let vars: Vec<Var> = student.named_vars().into_iter().map(|(_, v)| v).collect();
    let mut opt = AdamW::new(vars.clone(), cfg.adam)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let noise = Normal::new(0.0f32, cfg.exploration_std.max(f32::MIN_POSITIVE))
        .map_err(|e| RlError::config("distill.exploration_std", e.to_string()))?;
    let mut data = Dataset {
        obs: Vec::new(),
        cond: Vec::new(),
        label: Vec::new(),
        dims: (o, cs, a),
    };
    env.reset(cfg.seed);
    let mut records = Vec::with_capacity(cfg.iterations);
    let mut labels = vec![0.0f32; n * a];
    let mut acting = vec![0.0f32; n * a];
    let mut ended = vec![false; n];
    for it in 0..cfg.iterations {
        let beta = cfg.beta(it);
        let first_new = data.rows();
        let (mut episodes, mut ret_sum, mut terminated) = (0usize, 0.0f64, 0usize);
        for _ in 0..cfg.steps_per_iteration {
            let obs = env.observations().to_vec();
            let cond = env.conditioning().to_vec();
            teacher.act_batch(&obs, &cond, &mut labels)?;
            clip_into(&mut labels, cfg.action_bounds);
            let sc = student_cond(&cond);
            let mean = student
                .mean(
                    &Tensor::from_slice(&obs, (n, o), &Device::Cpu)?,
                    &Tensor::from_slice(&sc, (n, cs), &Device::Cpu)?,
                )?
                .flatten_all()?
                .to_vec1::<f32>()?;
            for r in 0..n {
                let from_teacher = beta > 0.0 && rng.gen::<f64>() < beta;
                let src = if from_teacher { &labels } else { &mean };
                acting[r * a..(r + 1) * a].copy_from_slice(&src[r * a..(r + 1) * a]);
            }
            if cfg.exploration_std > 0.0 {
                for x in acting.iter_mut() {
                    *x += noise.sample(&mut rng);
                }
            }
            clip_into(&mut acting, cfg.action_bounds);
            data.push(&obs, &sc, &labels);
            env.step(&acting)?;
            for (e, (&term, &trunc)) in ended
                .iter_mut()
                .zip(env.terminated().iter().zip(env.truncated()))
            {
                *e = term || trunc;
            }
            teacher.episodes_ended(&ended);
            for info in env.episode_infos() {
                episodes += 1;
                ret_sum += f64::from(info.episode_return);
                terminated += usize::from(info.terminated);
            }
        }
        let new_rows: Vec<usize> = (first_new..data.rows()).collect();
        let loss_on_new = mean_loss(student, &data, &new_rows, cfg)?;
        data.keep_newest(cfg.max_samples);
        let mut order: Vec<usize> = (0..data.rows()).collect();
        let mut train_loss = f64::NAN;
        for _ in 0..cfg.epochs {
            order.shuffle(&mut rng);
            let (mut sum, mut count) = (0.0f64, 0usize);
            for batch in order.chunks(cfg.minibatch_size) {
                let (bo, bc, bl) = data.gather(batch, cfg.action_bounds)?;
                let loss = mse(student, &bo, &bc, &bl)?;
                let value = f64::from(loss.to_scalar::<f32>()?);
                if !value.is_finite() {
                    return Err(RlError::Diverged {
                        update: it as u64 + 1,
                        what: format!("distillation loss {value} (iteration {})", it + 1),
                    });
                }
                let grads = loss.backward()?;
                // Variables the mean does not depend on (the log-std) get no gradient and a
                // rate of 0, so that not even weight decay moves them.
                let has_grad: Vec<bool> = vars
                    .iter()
                    .map(|v| grads.get(v.as_tensor()).is_some())
                    .collect();
                let flat = vars
                    .iter()
                    .map(|v| match grads.get(v.as_tensor()) {
                        Some(g) => g.flatten_all()?.to_vec1::<f32>(),
                        None => Ok(vec![0.0; v.elem_count()]),
                    })
                    .collect::<candle_core::Result<Vec<_>>>()?;
                let lr = cfg.learning_rate;
                opt.step_with(&flat, |i| if has_grad[i] { lr } else { 0.0 })?;
                sum += value * batch.len() as f64;
                count += batch.len();
            }
            train_loss = sum / count.max(1) as f64;
        }
        let record = DistillIteration {
            iteration: it,
            beta,
            new_samples: new_rows.len(),
            samples: data.rows(),
            loss_on_new,
            train_loss,
            episodes,
            mean_episode_return: if episodes > 0 {
                ret_sum / episodes as f64
            } else {
                f64::NAN
            },
            terminated_share: if episodes > 0 {
                terminated as f64 / episodes as f64
            } else {
                f64::NAN
            },
        };
        on_iteration(&record, student)?;
        records.push(record);
    }
    Ok(records)
}

/// The student's mean squared error over the rows `rows` of `data`, in chunks.
fn mean_loss<P: ConditionedPolicy>(
    student: &P,
    data: &Dataset,
    rows: &[usize],
    cfg: &DistillConfig,
) -> Result<f64> {
    let (mut sum, mut count) = (0.0f64, 0usize);
    for part in rows.chunks(cfg.minibatch_size) {
        let (bo, bc, bl) = data.gather(part, cfg.action_bounds)?;
        let v = f64::from(mse(student, &bo, &bc, &bl)?.to_scalar::<f32>()?);
        sum += v * part.len() as f64;
        count += part.len();
    }
    Ok(if count > 0 {
        sum / count as f64
    } else {
        f64::NAN
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Answers every row with a constant.
    struct Constant(f32);
    impl Teacher for Constant {
        fn act_batch(&mut self, _obs: &[f32], _cond: &[f32], actions: &mut [f32]) -> Result<()> {
            actions.fill(self.0);
            Ok(())
        }
    }

    #[test]
    fn knob_switch_routes_each_row_by_its_knob() {
        let parts = vec![(1.0, 2.0, Constant(-1.0)), (2.0, 3.0, Constant(1.0))];
        let mut s = KnobSwitch::new(1, 2, 1, 1, parts).unwrap();
        assert_eq!(s.part_of(1.0), Some(0));
        assert_eq!(s.part_of(1.999), Some(0));
        assert_eq!(s.part_of(2.0), Some(1));
        assert_eq!(
            s.part_of(3.0),
            Some(1),
            "the last interval holds its upper end"
        );
        assert_eq!(s.part_of(0.5), None);
        assert_eq!(s.part_of(3.5), None);
        let mut out = [0.0; 3];
        // Component 1 is the knob; component 0 is ignored.
        s.act_batch(&[0.0; 3], &[9.0, 1.5, 9.0, 2.5, 9.0, 2.0], &mut out)
            .unwrap();
        assert_eq!(out, [-1.0, 1.0, 1.0]);
        let err = s.act_batch(&[0.0], &[0.0, 3.5], &mut [0.0]).unwrap_err();
        assert!(err.to_string().contains("no teacher's interval"), "{err}");
        assert!(s.act_batch(&[0.0; 2], &[0.0, 1.5], &mut [0.0]).is_err());
    }

    #[test]
    fn a_blended_switch_ramps_linearly_across_each_boundary() {
        // teachers -1 on [1, 2), +1 on [2, 3), 5 on [3, 4]; ramps of width 0.4
        let parts = vec![
            (1.0, 2.0, Constant(-1.0)),
            (2.0, 3.0, Constant(1.0)),
            (3.0, 4.0, Constant(5.0)),
        ];
        let mut s = KnobSwitch::new(0, 1, 1, 1, parts)
            .unwrap()
            .with_blend(0.4)
            .unwrap();
        let at = |s: &mut KnobSwitch<Constant>, c: f32| {
            let mut out = [0.0];
            s.act_batch(&[0.0], &[c], &mut out).unwrap();
            out[0]
        };
        for (c, want) in [
            (1.0, -1.0),
            (1.79, -1.0),
            (1.8, -1.0),
            (1.9, -0.5),
            (2.0, 0.0),
            (2.1, 0.5),
            (2.2, 1.0),
            (2.5, 1.0),
            (2.9, 2.0),
            (3.0, 3.0),
            (3.1, 4.0),
            (4.0, 5.0),
        ] {
            approx::assert_abs_diff_eq!(at(&mut s, c), want, epsilon = 1e-5);
        }
        // continuous: no jump over a fine sweep
        let mut prev = at(&mut s, 1.0);
        for i in 1..=3000 {
            let v = at(&mut s, 1.0 + i as f32 * 0.001);
            assert!(
                (v - prev).abs() < 0.03,
                "jump at {}",
                1.0 + i as f32 * 0.001
            );
            prev = v;
        }
        // a ramp wider than the narrowest interval, or not finite, is refused
        let two = || vec![(1.0, 2.0, Constant(0.0)), (2.0, 2.5, Constant(1.0))];
        assert!(KnobSwitch::new(0, 1, 1, 1, two())
            .unwrap()
            .with_blend(0.6)
            .is_err());
        assert!(KnobSwitch::new(0, 1, 1, 1, two())
            .unwrap()
            .with_blend(-0.1)
            .is_err());
        assert!(KnobSwitch::new(0, 1, 1, 1, two())
            .unwrap()
            .with_blend(f32::NAN)
            .is_err());
        assert_eq!(
            KnobSwitch::new(0, 1, 1, 1, two())
                .unwrap()
                .with_blend(0.5)
                .unwrap()
                .blend(),
            0.5
        );
    }

    #[test]
    fn knob_switch_refuses_bad_intervals() {
        assert!(KnobSwitch::new(1, 1, 1, 1, vec![(0.0, 1.0, Constant(0.0))]).is_err());
        assert!(KnobSwitch::<Constant>::new(0, 1, 1, 1, vec![]).is_err());
        assert!(KnobSwitch::new(0, 1, 1, 1, vec![(1.0, 1.0, Constant(0.0))]).is_err());
        assert!(KnobSwitch::new(0, 1, 1, 1, vec![(f32::NAN, 1.0, Constant(0.0))]).is_err());
    }

    #[test]
    fn config_validation_names_the_field() {
        let bad = [
            DistillConfig {
                iterations: 0,
                ..Default::default()
            },
            DistillConfig {
                learning_rate: 0.0,
                ..Default::default()
            },
            DistillConfig {
                teacher_probability: 1.5,
                ..Default::default()
            },
            DistillConfig {
                exploration_std: -0.1,
                ..Default::default()
            },
            DistillConfig {
                action_bounds: Some([1.0, -1.0]),
                ..Default::default()
            },
        ];
        for cfg in bad {
            let e = cfg.validate().unwrap_err().to_string();
            assert!(e.contains("distill."), "{e}");
        }
        DistillConfig::default().validate().unwrap();
        let cfg = DistillConfig {
            teacher_probability: 0.8,
            teacher_decay: 0.5,
            ..Default::default()
        };
        assert_eq!(cfg.beta(0), 0.8);
        assert_eq!(cfg.beta(2), 0.2);
    }

    #[test]
    fn the_data_set_keeps_the_newest_rows() {
        let mut d = Dataset {
            obs: Vec::new(),
            cond: Vec::new(),
            label: Vec::new(),
            dims: (2, 1, 1),
        };
        for r in 0..5 {
            let x = r as f32;
            d.push(&[x, x], &[x], &[x]);
        }
        d.keep_newest(3);
        assert_eq!(d.rows(), 3);
        assert_eq!(d.label, [2.0, 3.0, 4.0]);
        assert_eq!(d.obs, [2.0, 2.0, 3.0, 3.0, 4.0, 4.0]);
        let (o, c, (lo, hi)) = d.gather(&[2, 0], None).unwrap();
        assert_eq!(o.to_vec2::<f32>().unwrap(), [[4.0, 4.0], [2.0, 2.0]]);
        assert_eq!(c.to_vec2::<f32>().unwrap(), [[4.0], [2.0]]);
        assert_eq!(lo.to_vec2::<f32>().unwrap(), [[4.0], [2.0]]);
        assert_eq!(hi.to_vec2::<f32>().unwrap(), [[4.0], [2.0]]);
    }

    /// A one-output policy whose mean is its input `obs[0]`.
    struct Echo;
    impl ConditionedPolicy for Echo {
        fn obs_dim(&self) -> usize {
            1
        }
        fn cond_dim(&self) -> usize {
            0
        }
        fn action_dim(&self) -> usize {
            1
        }
        fn mean(&self, obs: &Tensor, _cond: &Tensor) -> candle_core::Result<Tensor> {
            Ok(obs.clone())
        }
        fn log_std(&self) -> Tensor {
            Tensor::zeros(1, candle_core::DType::F32, &Device::Cpu).unwrap()
        }
        fn named_vars(&self) -> Vec<(String, Var)> {
            Vec::new()
        }
        fn set_obs_normalizer(&mut self, _m: &[f32], _s: &[f32]) -> candle_core::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn a_label_at_a_bound_only_asks_for_the_right_side_of_it() {
        let (lo, hi) = label_interval(&[-1.0, 0.25, 1.0], Some([-1.0, 1.0]));
        assert_eq!(lo, [f32::NEG_INFINITY, 0.25, 1.0]);
        assert_eq!(hi, [-1.0, 0.25, f32::INFINITY]);
        assert_eq!(label_interval(&[1.0], None), (vec![1.0], vec![1.0]));
        // The error of a mean `mu` against the label `y`, by hand.
        let err = |mu: f32, y: f32| -> f32 {
            let obs = Tensor::from_slice(&[mu], (1, 1), &Device::Cpu).unwrap();
            let cond = Tensor::zeros((1, 0), candle_core::DType::F32, &Device::Cpu).unwrap();
            let (l, u) = label_interval(&[y], Some([-1.0, 1.0]));
            let bounds = (
                Tensor::from_vec(l, (1, 1), &Device::Cpu).unwrap(),
                Tensor::from_vec(u, (1, 1), &Device::Cpu).unwrap(),
            );
            mse(&Echo, &obs, &cond, &bounds)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        assert_eq!(
            err(4.0, 1.0),
            0.0,
            "beyond the bound the label sits at: no error"
        );
        assert_eq!(
            err(0.5, 1.0),
            0.25,
            "short of it: the distance to the bound"
        );
        assert_eq!(err(-3.0, -1.0), 0.0);
        assert_eq!(err(-0.5, -1.0), 0.25);
        assert_eq!(err(2.0, 0.5), 2.25, "a label inside: plain squared error");
        assert_eq!(err(0.0, 0.5), 0.25);
    }
}
