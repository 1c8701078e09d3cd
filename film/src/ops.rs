//! Fused CPU ops with cheap backward passes.
//!
//! candle's `broadcast_add` of a bias `(n,)` to a batch `(b, n)` is fine forward, but its
//! backward reduces the gradient over the batch dimension with the strided (non-last-dim)
//! reduction, which costs about 8 ns per element on this project's machine (4 ms for a
//! 4096 x 128 gradient). [`bias_add`] computes the same sum row by row (contiguous).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Module, Result, Shape, Tensor};
use candle_nn::Linear;

/// `y = x + bias` broadcast over rows.
///
/// On CPU with `f32`/`f64` a fused op whose backward gives `dx = g` and `dbias = sum_rows(g)`
/// (row-major accumulation); elsewhere `x.broadcast_add(bias)`.
///
/// # Shapes
/// `x: (b, n)`, `bias: (n,)` -> `(b, n)`
pub fn bias_add(x: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let fused = x.device().is_cpu()
        && matches!(x.dtype(), DType::F32 | DType::F64)
        && x.dtype() == bias.dtype()
        && x.rank() == 2
        && bias.dims() == [x.dim(1)?];
    if fused {
        x.contiguous()?.apply_op2(&bias.contiguous()?, BiasAdd)
    } else {
        x.broadcast_add(bias)
    }
}

/// `y = x W^T + b` for a candle-nn `Linear`, with [`bias_add`] for the bias.
///
/// # Shapes
/// `x: (b, in)` -> `(b, out)` (other ranks fall back to `Linear::forward`)
pub fn linear(l: &Linear, x: &Tensor) -> Result<Tensor> {
    if x.rank() != 2 {
        return l.forward(x);
    }
    let y = x.matmul(&l.weight().t()?)?;
    match l.bias() {
        Some(b) => bias_add(&y, b),
        None => Ok(y),
    }
}

struct BiasAdd;
struct ColSum;

/// The contiguous data of a custom op's input, or an error for a strided one.
pub(crate) fn contiguous<'a, T>(v: &'a [T], l: &Layout) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("fused op needs a contiguous input"),
    }
}

fn add_rows<T: Copy + std::ops::Add<Output = T>>(x: &[T], b: &[T]) -> Vec<T> {
    let n = b.len();
    let mut out = Vec::with_capacity(x.len());
    for row in x.chunks_exact(n) {
        out.extend(row.iter().zip(b).map(|(&a, &c)| a + c));
    }
    out
}

fn col_sum<T: Copy + Default + std::ops::AddAssign>(g: &[T], n: usize) -> Vec<T> {
    let mut acc = vec![T::default(); n];
    for row in g.chunks_exact(n) {
        for (a, &v) in acc.iter_mut().zip(row) {
            *a += v;
        }
    }
    acc
}

impl CustomOp2 for BiasAdd {
    fn name(&self) -> &'static str {
        "bias_add_fused"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let out = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(b)) => {
                CpuStorage::F32(add_rows(contiguous(x, l1)?, contiguous(b, l2)?))
            }
            (CpuStorage::F64(x), CpuStorage::F64(b)) => {
                CpuStorage::F64(add_rows(contiguous(x, l1)?, contiguous(b, l2)?))
            }
            _ => candle_core::bail!("bias_add needs matching f32/f64 inputs"),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let db = grad.contiguous()?.apply_op1_no_bwd(&ColSum)?;
        Ok((Some(grad.clone()), Some(db)))
    }
}

impl CustomOp1 for ColSum {
    fn name(&self) -> &'static str {
        "col_sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (_, n) = l.shape().dims2()?;
        let out = match s {
            CpuStorage::F32(g) => CpuStorage::F32(col_sum(contiguous(g, l)?, n)),
            CpuStorage::F64(g) => CpuStorage::F64(col_sum(contiguous(g, l)?, n)),
            _ => candle_core::bail!("col_sum supports f32 and f64"),
        };
        Ok((out, Shape::from(n)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// x = [[1, 2], [3, 4], [5, 6]], b = [10, 20]: y = x + b; d(sum(y * r))/db = column sums of r.
    #[test]
    fn bias_add_forward_and_gradients_match_broadcast_add() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::new(&[[1.0f32, 2.0], [3.0, 4.0], [5.0, 6.0]], &dev)?;
        let b = Var::new(&[10.0f32, 20.0], &dev)?;
        let r = Tensor::new(&[[1.0f32, -1.0], [2.0, 0.5], [0.0, 3.0]], &dev)?;
        let y = bias_add(x.as_tensor(), b.as_tensor())?;
        assert_eq!(
            y.to_vec2::<f32>()?,
            vec![vec![11.0, 22.0], vec![13.0, 24.0], vec![15.0, 26.0]]
        );
        let g = y.mul(&r)?.sum_all()?.backward()?;
        let gb = g
            .get(b.as_tensor())
            .map(|t| t.to_vec1::<f32>())
            .transpose()?;
        assert_eq!(gb, Some(vec![3.0, 2.5]));
        let gx = g
            .get(x.as_tensor())
            .map(|t| t.to_vec2::<f32>())
            .transpose()?;
        assert_eq!(gx, Some(r.to_vec2::<f32>()?));
        // Same as candle's broadcast_add.
        let g2 = x
            .as_tensor()
            .broadcast_add(b.as_tensor())?
            .mul(&r)?
            .sum_all()?
            .backward()?;
        let gb2 = g2
            .get(b.as_tensor())
            .map(|t| t.to_vec1::<f32>())
            .transpose()?;
        assert_eq!(gb, gb2);
        Ok(())
    }
}
