//! The PPO update on raw buffers: the policy's and value's [`FlatNet`] views, the closed-form
//! loss gradients at their outputs ([`crate::loss::ppo_output_grads`]), backward through the
//! fused kernels, global gradient-norm clipping and AdamW on the packed parameters. No candle
//! tensor is made between the first and the last minibatch of an update.
//!
//! The [`crate::Trainer`] takes this path when both networks give a flat view
//! ([`policies::ConditionedPolicy::flat_net`], [`policies::ValueFunction::flat_net`]); the
//! candle variables and the optimizer's per-variable moments stay the state that is
//! checkpointed: an update copies them into the packed layout first and back at the end, so
//! checkpoints and resume do not depend on which path ran. The same path runs the rollout's
//! forward passes at batch = number of envs.

use policies::flat::{FlatInputs, FlatNet, FlatWorkspace, ParamSegment};

use crate::error::{Result, RlError};

/// Which network a variable belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Net {
    Policy,
    Value,
}

/// The two flat networks of one update and where each optimizer variable lives in them.
pub(crate) struct FlatNets {
    pub policy: FlatNet,
    pub value: FlatNet,
    /// For optimizer variable `i` (the trainer's `var_names` order): its network and segment.
    pub slots: Vec<(Net, ParamSegment)>,
}

impl FlatNets {
    /// Matches the trainer's variable names (`policy.<name>`, `value.<name>`) to the
    /// segments of the two views. Errors unless every variable has exactly one segment of its
    /// size and every segment is used.
    pub fn new(
        policy: FlatNet,
        value: FlatNet,
        var_names: &[String],
        var_lens: &[usize],
    ) -> Result<Self> {
        let mut slots = Vec::with_capacity(var_names.len());
        let mut used = 0usize;
        for (name, &len) in var_names.iter().zip(var_lens) {
            let (net, short, segs) = if let Some(s) = name.strip_prefix("policy.") {
                (Net::Policy, s, policy.segments())
            } else if let Some(s) = name.strip_prefix("value.") {
                (Net::Value, s, value.segments())
            } else {
                return Err(RlError::ShapeMismatch(format!(
                    "variable {name} has no network prefix"
                )));
            };
            let seg = segs.iter().find(|s| s.name == short).ok_or_else(|| {
                RlError::ShapeMismatch(format!("the flat view has no segment for {name}"))
            })?;
            if seg.len() != len {
                return Err(RlError::ShapeMismatch(format!(
                    "{name}: {len} elements, its flat segment {}",
                    seg.len()
                )));
            }
            used += 1;
            slots.push((net, seg.clone()));
        }
        let total = policy.segments().len() + value.segments().len();
        if used != total {
            return Err(RlError::ShapeMismatch(format!(
                "{used} variables for {total} flat segments"
            )));
        }
        Ok(Self {
            policy,
            value,
            slots,
        })
    }

    pub fn net(&self, n: Net) -> &FlatNet {
        match n {
            Net::Policy => &self.policy,
            Net::Value => &self.value,
        }
    }
}

/// Buffers of the flat path, kept across updates so that a training run allocates them once.
#[derive(Default)]
pub(crate) struct FlatBuffers {
    /// Prepared inputs of the whole rollout, per network.
    pub full_p: FlatInputs,
    pub full_v: FlatInputs,
    /// One minibatch, per network.
    pub mb_p: FlatInputs,
    pub mb_v: FlatInputs,
    /// The rollout's per-step inputs.
    pub step_p: FlatInputs,
    pub step_v: FlatInputs,
    pub ws_p: FlatWorkspace,
    pub ws_v: FlatWorkspace,
    /// Gradients and AdamW moments in the packed layouts.
    pub grad_p: Vec<f32>,
    pub grad_v: Vec<f32>,
    pub m_p: Vec<f32>,
    pub v_p: Vec<f32>,
    pub m_v: Vec<f32>,
    pub v_v: Vec<f32>,
    pub d_mean: Vec<f32>,
    pub d_log_std: Vec<f32>,
    pub d_values: Vec<f32>,
}

impl FlatBuffers {
    /// Copies the optimizer's per-variable moments into the packed layouts.
    pub fn load_moments(&mut self, nets: &FlatNets, m: &[Vec<f32>], v: &[Vec<f32>]) {
        let (lp, lv) = (nets.policy.params().len(), nets.value.params().len());
        for buf in [&mut self.m_p, &mut self.v_p, &mut self.grad_p] {
            buf.resize(lp, 0.0);
        }
        for buf in [&mut self.m_v, &mut self.v_v, &mut self.grad_v] {
            buf.resize(lv, 0.0);
        }
        for (i, (net, seg)) in nets.slots.iter().enumerate() {
            let (mb, vb) = match net {
                Net::Policy => (&mut self.m_p, &mut self.v_p),
                Net::Value => (&mut self.m_v, &mut self.v_v),
            };
            seg.var_to_packed(&m[i], &mut mb[seg.range()]);
            seg.var_to_packed(&v[i], &mut vb[seg.range()]);
        }
    }

    /// Copies the packed moments back into the optimizer's per-variable buffers.
    pub fn store_moments(&self, nets: &FlatNets, m: &mut [Vec<f32>], v: &mut [Vec<f32>]) {
        for (i, (net, seg)) in nets.slots.iter().enumerate() {
            let (mb, vb) = match net {
                Net::Policy => (&self.m_p, &self.v_p),
                Net::Value => (&self.m_v, &self.v_v),
            };
            seg.packed_to_var(&mb[seg.range()], &mut m[i]);
            seg.packed_to_var(&vb[seg.range()], &mut v[i]);
        }
    }
}

/// The global L2 norm of both gradients (summed in `f64`) and, when it exceeds `max_norm`, the
/// scale `max_norm / (norm + 1e-6)` applied to both (PyTorch's `clip_grad_norm_`). Returns the
/// norm before clipping.
pub(crate) fn clip_global_norm(a: &mut [f32], b: &mut [f32], max_norm: f32) -> f32 {
    let sq = |g: &[f32]| {
        // Eight partial sums in f64, so that the loop vectorizes and stays accurate.
        let mut acc = [0f64; 8];
        let chunks = g.chunks_exact(8);
        let tail: f64 = chunks
            .remainder()
            .iter()
            .map(|&x| (x as f64) * (x as f64))
            .sum();
        for c in chunks {
            for l in 0..8 {
                acc[l] += (c[l] as f64) * (c[l] as f64);
            }
        }
        acc.iter().sum::<f64>() + tail
    };
    let norm = (sq(a) + sq(b)).sqrt() as f32;
    if norm > max_norm {
        let scale = max_norm / (norm + 1e-6);
        a.iter_mut().chain(b.iter_mut()).for_each(|x| *x *= scale);
    }
    norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clip_global_norm_hand_values() {
        // |(3, 4)| = 5 over both buffers; clipped to 1: scale 1 / (5 + 1e-6).
        let (mut a, mut b) = (vec![3.0f32], vec![4.0f32]);
        let n = clip_global_norm(&mut a, &mut b, 1.0);
        assert_eq!(n, 5.0);
        approx::assert_relative_eq!(a[0], 0.6, epsilon = 1e-6);
        approx::assert_relative_eq!(b[0], 0.8, epsilon = 1e-6);
        let (mut a, mut b) = (vec![0.3f32], vec![0.4f32]);
        assert!((clip_global_norm(&mut a, &mut b, 1.0) - 0.5).abs() < 1e-7);
        assert_eq!((a[0], b[0]), (0.3, 0.4), "below the bound: unchanged");
    }
}
