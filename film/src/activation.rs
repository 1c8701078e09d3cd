//! Element-wise activation functions with a candle path and a plain `f32` path that agree.

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

/// An element-wise nonlinearity.
///
/// Serialized as e.g. `{"kind": "leaky_relu", "negative_slope": 0.2}`, `{"kind": "relu"}`.
/// Prefer the ReLU family on CPU: candle's `tanh` is scalar libm without the `mkl` feature
/// (DESIGN.md section 7: 17-35 ms on a 4096x512 tensor vs 0.3 ms for relu).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Activation {
    /// `f(x) = max(x, 0)`.
    Relu,
    /// `f(x) = x` for `x >= 0`, `negative_slope * x` otherwise; `negative_slope` in `[0, 1]`.
    LeakyRelu {
        /// Slope for negative inputs (the paper's setup, DESIGN.md section 6: 0.2).
        negative_slope: f32,
    },
    /// `f(x) = tanh(x)`.
    Tanh,
    /// `f(x) = x` (no nonlinearity).
    Identity,
}

impl Default for Activation {
    /// `LeakyRelu { negative_slope: 0.2 }` (Swift-style setup, DESIGN.md section 6).
    fn default() -> Self {
        Activation::LeakyRelu {
            negative_slope: 0.2,
        }
    }
}

impl Activation {
    /// Checks that the parameters are in their domain (`negative_slope` finite in `[0, 1]`).
    pub fn validate(&self) -> crate::Result<()> {
        if let Activation::LeakyRelu { negative_slope } = self {
            if !(0.0..=1.0).contains(negative_slope) {
                return Err(crate::FilmError::InvalidConfig(format!(
                    "leaky_relu negative_slope must be in [0, 1], got {negative_slope}"
                )));
            }
        }
        Ok(())
    }

    /// Applies the activation to a tensor (differentiable).
    ///
    /// Leaky ReLU is computed as `x * m`, `m = 1` where `x >= 0` and `s` elsewhere, with the
    /// mask treated as a constant (its derivative is zero almost everywhere).
    ///
    /// # Shapes
    /// any -> same
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        match *self {
            Activation::Relu => xs.relu(),
            Activation::LeakyRelu { negative_slope } => {
                // y = x * m with the constant slope mask m = (x >= 0 ? 1 : s). The mask is
                // detached, so the backward pass is the single product `grad * m` (a
                // `maximum`-based form costs ~10 full-size ops in candle's backward).
                let s = f64::from(negative_slope);
                let m = xs.ge(0.0)?.to_dtype(xs.dtype())?.affine(1.0 - s, s)?;
                xs.mul(&m.detach())
            }
            Activation::Tanh => xs.tanh(),
            Activation::Identity => Ok(xs.clone()),
        }
    }

    /// Applies the activation to one scalar (the plain-Rust deployment path).
    #[inline(always)]
    pub fn apply(&self, x: f32) -> f32 {
        match *self {
            Activation::Relu => x.max(0.0),
            Activation::LeakyRelu { negative_slope } => x.max(negative_slope * x),
            Activation::Tanh => x.tanh(),
            Activation::Identity => x,
        }
    }

    /// Applies the activation in place to a slice.
    #[inline]
    pub fn apply_slice(&self, xs: &mut [f32]) {
        match *self {
            Activation::Relu => xs.iter_mut().for_each(|x| *x = x.max(0.0)),
            Activation::LeakyRelu { negative_slope } => {
                xs.iter_mut().for_each(|x| *x = x.max(negative_slope * *x))
            }
            Activation::Tanh => xs.iter_mut().for_each(|x| *x = x.tanh()),
            Activation::Identity => {}
        }
    }
}

impl candle_core::Module for Activation {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        Activation::forward(self, xs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn leaky_relu_hand_values() -> Result<()> {
        let a = Activation::default();
        let x = Tensor::new(&[-2.0f32, -0.5, 0.0, 1.5], &Device::Cpu)?;
        let y = a.forward(&x)?.to_vec1::<f32>()?;
        assert_eq!(y, vec![-0.4, -0.1, 0.0, 1.5]);
        assert_eq!(a.apply(-2.0), -0.4);
        Ok(())
    }

    #[test]
    fn serde_names() {
        let s = serde_json::to_string(&Activation::default()).unwrap_or_default();
        assert_eq!(s, r#"{"kind":"leaky_relu","negative_slope":0.2}"#);
    }
}
