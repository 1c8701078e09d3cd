//! Building blocks shared by the architectures: a dense layer with activation, the frozen
//! observation normalizer, and the init conventions.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder};
use film::{Activation, ActivationExt};

use crate::error::PolicyError;

/// `y = act(x W^T + b)`.
///
/// Init (candle-nn `linear`): `W ~ N(0, 2 / in)` (Kaiming normal, ReLU gain),
/// `b ~ U(-1/sqrt(in), 1/sqrt(in))`.
///
/// # Shapes
/// `(b, in) -> (b, out)`
#[derive(Debug, Clone)]
pub struct Dense {
    /// The affine part.
    pub linear: Linear,
    /// The nonlinearity.
    pub activation: Activation,
}

impl Dense {
    /// Builds (or loads) `weight (out, in)`, `bias (out,)` under `vb`.
    pub fn new(
        in_dim: usize,
        out_dim: usize,
        activation: Activation,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            linear: candle_nn::linear(in_dim, out_dim, vb)?,
            activation,
        })
    }
}

impl Module for Dense {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.activation
            .forward(&film::ops::linear(&self.linear, xs)?)
    }
}

/// An output layer `y = x W^T + b` with `W ~ N(0, (gain^2) / in)`, `b = 0`.
///
/// Policies use `gain = 0.01` (small initial actions, like the orthogonal init with gain 0.01
/// of Stable-Baselines3 PPO); value networks use `gain = 1`.
pub fn output_linear(in_dim: usize, out_dim: usize, gain: f64, vb: VarBuilder) -> Result<Linear> {
    let w = vb.get_with_hints(
        (out_dim, in_dim),
        "weight",
        Init::Randn {
            mean: 0.0,
            stdev: gain / (in_dim.max(1) as f64).sqrt(),
        },
    )?;
    let b = vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?;
    Ok(Linear::new(w, Some(b)))
}

/// The frozen observation normalizer `(obs - mean) / std` (identity until set).
///
/// Saved as `obs_norm.mean (n,)` and `obs_norm.std (n,)`; not trainable.
#[derive(Debug, Clone)]
pub struct ObsNormalizer {
    mean: Vec<f32>,
    std: Vec<f32>,
    mean_t: Tensor,
    std_t: Tensor,
}

impl ObsNormalizer {
    /// The identity normalizer (`mean = 0`, `std = 1`) for `n` features.
    pub fn identity(n: usize) -> Result<Self> {
        Self::from_vecs(vec![0.0; n], vec![1.0; n])
    }

    fn from_vecs(mean: Vec<f32>, std: Vec<f32>) -> Result<Self> {
        let n = mean.len();
        let mean_t = Tensor::from_slice(&mean, (1, n), &Device::Cpu)?;
        let std_t = Tensor::from_slice(&std, (1, n), &Device::Cpu)?;
        Ok(Self {
            mean,
            std,
            mean_t,
            std_t,
        })
    }

    /// A normalizer with the given statistics. Errors unless both have length `n`, every
    /// mean is finite and every std is finite and `> 0`.
    pub fn new(n: usize, mean: &[f32], std: &[f32]) -> crate::error::Result<Self> {
        if mean.len() != n {
            return Err(PolicyError::Shape {
                what: "normalizer mean",
                expected: n,
                got: mean.len(),
            });
        }
        if std.len() != n {
            return Err(PolicyError::Shape {
                what: "normalizer std",
                expected: n,
                got: std.len(),
            });
        }
        if mean.iter().any(|m| !m.is_finite()) || std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(PolicyError::InvalidConfig(
                "normalizer needs finite means and finite std > 0".into(),
            ));
        }
        Ok(Self::from_vecs(mean.to_vec(), std.to_vec())?)
    }

    /// Per-feature means.
    pub fn mean(&self) -> &[f32] {
        &self.mean
    }

    /// Per-feature standard deviations.
    pub fn std(&self) -> &[f32] {
        &self.std
    }

    /// `(obs - mean) / std`.
    ///
    /// # Shapes
    /// `(b, n) -> (b, n)`
    pub fn forward(&self, obs: &Tensor) -> Result<Tensor> {
        let (m, s) = if obs.dtype() == DType::F32 {
            (self.mean_t.clone(), self.std_t.clone())
        } else {
            (
                self.mean_t.to_dtype(obs.dtype())?,
                self.std_t.to_dtype(obs.dtype())?,
            )
        };
        obs.broadcast_sub(&m)?.broadcast_div(&s)
    }
}

/// Checks that the conditioning `cond` is `(b, cols)` for the observation batch `b`; `what`
/// names the input (`"policy cond"`), `what_batch` its batch size in the error.
pub(crate) fn check_cond_batch(
    cond: &Tensor,
    cols: usize,
    b: usize,
    (what, what_batch): (&'static str, &'static str),
) -> crate::error::Result<()> {
    let bc = check_2d(cond, cols, what)?;
    if bc != b {
        return Err(PolicyError::Shape {
            what: what_batch,
            expected: b,
            got: bc,
        });
    }
    Ok(())
}

/// Checks that `t` is `(b, cols)` and returns `b`.
pub(crate) fn check_2d(t: &Tensor, cols: usize, what: &'static str) -> crate::error::Result<usize> {
    match t.dims() {
        [b, c] if *c == cols => Ok(*b),
        [_, c] => Err(PolicyError::Shape {
            what,
            expected: cols,
            got: *c,
        }),
        d => Err(PolicyError::Shape {
            what,
            expected: 2,
            got: d.len(),
        }),
    }
}
