//! AdamW with exportable state, and global gradient-norm clipping.
//!
//! candle-nn's `AdamW` cannot save its moments, so this is a small re-implementation over
//! plain `f32` buffers (one fused pass per variable, no temporaries).

use candle_core::{Device, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::error::{Result, RlError};

/// AdamW hyper-parameters (Loshchilov & Hutter 2019, decoupled weight decay).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamWConfig {
    /// First-moment decay `beta1`. Default 0.9.
    pub beta1: f64,
    /// Second-moment decay `beta2`. Default 0.999.
    pub beta2: f64,
    /// Denominator guard `eps`. Default 1e-5 (as PyTorch PPO implementations use).
    pub eps: f64,
    /// Decoupled weight decay per unit learning rate. Default 0 (PPO usually has none;
    /// note candle-nn's default is 0.01).
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-5,
            weight_decay: 0.0,
        }
    }
}

impl AdamWConfig {
    /// Reject out-of-range values.
    pub fn validate(&self) -> Result<()> {
        let AdamWConfig {
            beta1,
            beta2,
            eps,
            weight_decay,
        } = *self;
        RlError::require(
            (0.0..1.0).contains(&beta1),
            "adam.beta1",
            "in [0, 1)",
            beta1,
        )?;
        RlError::require(
            (0.0..1.0).contains(&beta2),
            "adam.beta2",
            "in [0, 1)",
            beta2,
        )?;
        RlError::require(eps > 0.0 && eps.is_finite(), "adam.eps", "> 0", eps)?;
        let ok = weight_decay >= 0.0 && weight_decay.is_finite();
        RlError::require(ok, "adam.weight_decay", ">= 0", weight_decay)?;
        Ok(())
    }
}

/// AdamW over a fixed, ordered list of variables.
///
/// With gradient `g`, step count `t` (starting at 1), learning rate `lr`:
/// `m <- b1 m + (1 - b1) g`, `v <- b2 v + (1 - b2) g^2`,
/// `w <- w - lr (wd w + (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps))`.
pub struct AdamW {
    vars: Vec<Var>,
    /// First moments, one flat buffer per variable (same order as the variables).
    pub m: Vec<Vec<f32>>,
    /// Second moments, one flat buffer per variable.
    pub v: Vec<Vec<f32>>,
    /// Number of steps taken so far.
    pub step: u64,
    cfg: AdamWConfig,
}

impl AdamW {
    /// A fresh optimizer (zero moments) over `vars`, in the given order.
    pub fn new(vars: Vec<Var>, cfg: AdamWConfig) -> Result<Self> {
        cfg.validate()?;
        let m = vars
            .iter()
            .map(|v| vec![0.0; v.elem_count()])
            .collect::<Vec<_>>();
        Ok(Self {
            v: m.clone(),
            m,
            vars,
            step: 0,
            cfg,
        })
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &AdamWConfig {
        &self.cfg
    }

    /// The optimized variables, in order.
    pub fn vars(&self) -> &[Var] {
        &self.vars
    }

    /// Apply one update with the flat gradients `grads[i]` of `vars[i]` at learning rate `lr`.
    pub fn step(&mut self, grads: &[Vec<f32>], lr: f64) -> Result<()> {
        self.step_with(grads, |_| lr)
    }

    /// Like [`Self::step`] with a learning rate per variable, `lr_of(i)` for `vars[i]` (0
    /// freezes a variable; its moments still follow its gradients).
    pub fn step_with(&mut self, grads: &[Vec<f32>], lr_of: impl Fn(usize) -> f64) -> Result<()> {
        if grads.len() != self.vars.len() {
            return Err(RlError::ShapeMismatch(format!(
                "AdamW got {} gradients for {} variables",
                grads.len(),
                self.vars.len()
            )));
        }
        for (i, g) in grads.iter().enumerate() {
            if g.len() != self.m[i].len() {
                return Err(RlError::ShapeMismatch(format!(
                    "AdamW gradient {i} has {} elements, variable has {}",
                    g.len(),
                    self.m[i].len()
                )));
            }
        }
        self.step += 1;
        for (i, var) in self.vars.iter().enumerate() {
            let g = &grads[i];
            let mut w = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            adamw_update(
                &mut w,
                g,
                &mut self.m[i],
                &mut self.v[i],
                self.step,
                lr_of(i),
                &self.cfg,
            );
            let new = Tensor::from_vec(w, var.shape(), var.device())?;
            var.set(&new)?;
        }
        Ok(())
    }

    /// The moments as tensors shaped like their variables (for checkpoints).
    pub fn moments_as_tensors(&self) -> Result<(Vec<Tensor>, Vec<Tensor>)> {
        let mut ms = Vec::new();
        let mut vs = Vec::new();
        for (i, var) in self.vars.iter().enumerate() {
            ms.push(Tensor::from_slice(&self.m[i], var.shape(), &Device::Cpu)?);
            vs.push(Tensor::from_slice(&self.v[i], var.shape(), &Device::Cpu)?);
        }
        Ok((ms, vs))
    }
}

/// One AdamW update of a flat parameter buffer `w` with gradient `g` and moments `m`, `v`, at
/// step `step` (1-based, already incremented) and learning rate `lr` (the formula of [`AdamW`]).
/// All four slices must have the same length.
pub fn adamw_update(
    w: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    step: u64,
    lr: f64,
    cfg: &AdamWConfig,
) {
    let t = step.min(i32::MAX as u64) as i32;
    let (b1, b2) = (cfg.beta1 as f32, cfg.beta2 as f32);
    let bc1 = 1.0 - cfg.beta1.powi(t);
    let bc2 = 1.0 - cfg.beta2.powi(t);
    // lr / bc1 * m / (sqrt(v) / sqrt(bc2) + eps)
    let step_size = (lr / bc1) as f32;
    let inv_sqrt_bc2 = (1.0 / bc2.sqrt()) as f32;
    let eps = cfg.eps as f32;
    let decay = (1.0 - lr * cfg.weight_decay) as f32;
    for k in 0..w.len() {
        let gk = g[k];
        m[k] = b1 * m[k] + (1.0 - b1) * gk;
        v[k] = b2 * v[k] + (1.0 - b2) * gk * gk;
        w[k] = w[k] * decay - step_size * m[k] / (v[k].sqrt() * inv_sqrt_bc2 + eps);
    }
}

/// Scale `grads` in place so that their global L2 norm `sqrt(sum_i |g_i|^2)` is at most
/// `max_norm`, and return the norm before clipping. As PyTorch's `clip_grad_norm_`, the scale is
/// `max_norm / (norm + 1e-6)` when `norm > max_norm`.
pub fn clip_grad_norm(grads: &mut [Vec<f32>], max_norm: f32) -> f32 {
    let sq: f64 = grads
        .iter()
        .flat_map(|g| g.iter())
        .map(|&x| (x as f64) * (x as f64))
        .sum();
    let norm = sq.sqrt() as f32;
    if norm > max_norm {
        let scale = max_norm / (norm + 1e-6);
        grads
            .iter_mut()
            .flat_map(|g| g.iter_mut())
            .for_each(|x| *x *= scale);
    }
    norm
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    #[test]
    fn clip_leaves_norm_at_bound() {
        // 3-4-12 gives norm 13.
        let mut g = vec![vec![3.0, 4.0], vec![12.0]];
        let n = clip_grad_norm(&mut g, 1.0);
        assert_relative_eq!(n, 13.0);
        let after: f32 = g.iter().flatten().map(|x| x * x).sum::<f32>().sqrt();
        assert_relative_eq!(after, 1.0, epsilon = 1e-5);
        assert_relative_eq!(g[0][0] / g[1][0], 3.0 / 12.0, epsilon = 1e-6);
    }

    #[test]
    fn clip_keeps_small_gradients() {
        let mut g = vec![vec![0.3, 0.4]];
        assert_relative_eq!(clip_grad_norm(&mut g, 1.0), 0.5);
        assert_eq!(g, vec![vec![0.3, 0.4]]);
    }

    proptest! {
        #[test]
        fn clipped_norm_never_exceeds_bound(
            g in proptest::collection::vec(-50.0f32..50.0, 1..64),
            max in 0.01f32..10.0,
        ) {
            let mut gs = vec![g];
            let before = clip_grad_norm(&mut gs, max);
            let after: f32 = gs[0].iter().map(|x| x * x).sum::<f32>().sqrt();
            prop_assert!(after <= max * (1.0 + 1e-5) + 1e-6);
            if before > max { prop_assert!((after - max).abs() < 1e-3 * max.max(1.0)); }
        }
    }

    /// First step of Adam moves every weight by `lr * sign(g)` (bias correction makes
    /// `m_hat = g`, `v_hat = g^2`; eps is negligible here).
    #[test]
    fn first_step_is_lr_times_sign() {
        let w = Var::from_slice(&[1.0f32, -2.0, 0.5], 3, &Device::Cpu).unwrap();
        let cfg = AdamWConfig {
            eps: 1e-12,
            ..Default::default()
        };
        let mut opt = AdamW::new(vec![w.clone()], cfg).unwrap();
        opt.step(&[vec![0.3, -7.0, 2.0]], 0.1).unwrap();
        let got = w.as_tensor().to_vec1::<f32>().unwrap();
        assert_relative_eq!(got[0], 0.9, epsilon = 1e-6);
        assert_relative_eq!(got[1], -1.9, epsilon = 1e-6);
        assert_relative_eq!(got[2], 0.4, epsilon = 1e-6);
    }

    /// Decoupled decay: zero gradient, weight decay 0.1, lr 0.5 multiplies w by 0.95.
    #[test]
    fn weight_decay_is_decoupled() {
        let w = Var::from_slice(&[2.0f32], 1, &Device::Cpu).unwrap();
        let cfg = AdamWConfig {
            weight_decay: 0.1,
            ..Default::default()
        };
        let mut opt = AdamW::new(vec![w.clone()], cfg).unwrap();
        opt.step(&[vec![0.0]], 0.5).unwrap();
        assert_relative_eq!(
            w.as_tensor().to_vec1::<f32>().unwrap()[0],
            1.9,
            epsilon = 1e-6
        );
    }
}
