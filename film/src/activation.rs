//! Element-wise activation functions on candle tensors ([`ActivationExt::forward`]) for
//! [`Activation`], the one definition of which is `ucnc-deploy`'s (it applies them to plain
//! `f32` slices with the same operations: [`Activation::apply`], [`Activation::apply_slice`]).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor};

use crate::ops::contiguous;

/// An element-wise nonlinearity: `relu`, `leaky_relu` (`max(x, s x)`), `tanh` or `identity`.
///
/// Serialized as e.g. `{"kind": "leaky_relu", "negative_slope": 0.2}`, `{"kind": "relu"}`.
/// Prefer the ReLU family on CPU: candle's `tanh` is scalar libm without the `mkl` feature
/// (docs/DESIGN.md section 7: 17-35 ms on a 4096x512 tensor vs 0.3 ms for relu).
pub use deploy::Activation;

/// The candle forward of an [`Activation`] (the type is `ucnc-deploy`'s, so this is an
/// extension trait: `use ucnc_film::ActivationExt`).
pub trait ActivationExt {
    /// Applies the activation to a tensor (differentiable).
    ///
    /// Leaky ReLU on CPU `f32`/`f64` is one fused custom op (one pass forward, one pass
    /// backward: `dy/dx = 1` for `x >= 0`, `s` elsewhere). candle-nn's `leaky_relu` and a
    /// `maximum(x, s x)` form cost 2-4 passes forward and ~10 full-size ops backward
    /// (measured in `policies/benches/micro_ops.rs`).
    ///
    /// # Shapes
    /// any -> same
    fn forward(&self, xs: &Tensor) -> Result<Tensor>;
}

impl ActivationExt for Activation {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        match *self {
            Activation::Relu => xs.relu(),
            Activation::LeakyRelu { negative_slope } => {
                if xs.device().is_cpu() && matches!(xs.dtype(), DType::F32 | DType::F64) {
                    xs.contiguous()?.apply_op1(LeakyReluOp(negative_slope))
                } else {
                    // Generic form: x * m with the constant mask m = (x >= 0 ? 1 : s).
                    let s = f64::from(negative_slope);
                    let m = xs.ge(0.0)?.to_dtype(xs.dtype())?.affine(1.0 - s, s)?;
                    xs.mul(&m.detach())
                }
            }
            Activation::Tanh => xs.tanh(),
            Activation::Identity => Ok(xs.clone()),
        }
    }
}

/// Fused leaky ReLU `y = x >= 0 ? x : s x` (contiguous CPU input).
struct LeakyReluOp(f32);

/// Its gradient: `(grad, x) -> grad * (x >= 0 ? 1 : s)` (contiguous CPU inputs).
struct LeakyReluGrad(f32);

impl CustomOp1 for LeakyReluOp {
    fn name(&self) -> &'static str {
        "leaky_relu_fused"
    }

    fn cpu_fwd(&self, st: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let s = self.0;
        let out = match st {
            CpuStorage::F32(v) => CpuStorage::F32(
                contiguous(v, l)?
                    .iter()
                    .map(|&x| if x >= 0.0 { x } else { s * x })
                    .collect(),
            ),
            CpuStorage::F64(v) => {
                let s = f64::from(s);
                CpuStorage::F64(
                    contiguous(v, l)?
                        .iter()
                        .map(|&x| if x >= 0.0 { x } else { s * x })
                        .collect(),
                )
            }
            _ => candle_core::bail!("leaky_relu custom op supports f32 and f64"),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let g = grad_res
            .contiguous()?
            .apply_op2_no_bwd(&arg.contiguous()?, &LeakyReluGrad(self.0))?;
        Ok(Some(g))
    }
}

impl CustomOp2 for LeakyReluGrad {
    fn name(&self) -> &'static str {
        "leaky_relu_fused_grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let s = self.0;
        let out = match (s1, s2) {
            (CpuStorage::F32(g), CpuStorage::F32(x)) => CpuStorage::F32(
                contiguous(g, l1)?
                    .iter()
                    .zip(contiguous(x, l2)?)
                    .map(|(&g, &x)| if x >= 0.0 { g } else { s * g })
                    .collect(),
            ),
            (CpuStorage::F64(g), CpuStorage::F64(x)) => {
                let s = f64::from(s);
                CpuStorage::F64(
                    contiguous(g, l1)?
                        .iter()
                        .zip(contiguous(x, l2)?)
                        .map(|(&g, &x)| if x >= 0.0 { g } else { s * g })
                        .collect(),
                )
            }
            _ => candle_core::bail!("leaky_relu grad needs matching f32/f64 inputs"),
        };
        Ok((out, l1.shape().clone()))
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

    /// Gradient of the fused op: 1 for x >= 0, s for x < 0 (f32 and f64).
    #[test]
    fn leaky_relu_gradient() -> Result<()> {
        let a = Activation::LeakyRelu {
            negative_slope: 0.25,
        };
        let x = candle_core::Var::new(&[-2.0f64, -0.5, 0.0, 1.5], &Device::Cpu)?;
        let g = a.forward(x.as_tensor())?.sum_all()?.backward()?;
        let gx = g.get(x.as_tensor()).map(|t| t.to_vec1::<f64>());
        assert_eq!(gx.transpose()?, Some(vec![0.25, 0.25, 1.0, 1.0]));
        // Non-contiguous input (a transpose) takes the same path.
        let m = Tensor::new(&[[-1.0f32, 2.0], [3.0, -4.0]], &Device::Cpu)?.t()?;
        assert_eq!(
            a.forward(&m)?.to_vec2::<f32>()?,
            vec![vec![-0.25, 3.0], vec![2.0, -1.0]]
        );
        Ok(())
    }

    /// The tensor forward and the slice forward of `ucnc-deploy` agree: bit for bit for the
    /// piecewise-linear ones, within rounding for `tanh` (candle's own `tanh` kernel vs std's).
    #[test]
    fn tensor_and_slice_paths_agree() -> Result<()> {
        let xs = [-2.0f32, -0.5, 0.0, 0.3, 1.5];
        for a in [
            Activation::Relu,
            Activation::default(),
            Activation::Tanh,
            Activation::Identity,
        ] {
            let t = a
                .forward(&Tensor::new(&xs, &Device::Cpu)?)?
                .to_vec1::<f32>()?;
            let mut v = xs;
            a.apply_slice(&mut v);
            if a == Activation::Tanh {
                for (x, y) in t.iter().zip(v) {
                    approx::assert_abs_diff_eq!(*x, y, epsilon = 1e-6);
                }
            } else {
                assert_eq!(t, v.to_vec(), "{a:?}");
            }
        }
        Ok(())
    }
}
