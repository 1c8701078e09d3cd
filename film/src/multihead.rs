//! A bank of K linear heads with per-row head selection (paper Fig. 2b, "multihead").

use candle_core::{DType, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::error::FilmError;

/// Configuration of a [`MultiHead`] layer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MultiHeadConfig {
    /// Input features `n` (the shared trunk's output width).
    pub in_dim: usize,
    /// Output features `m` of each head.
    pub out_dim: usize,
    /// Number of heads `K`.
    pub num_heads: usize,
}

impl MultiHeadConfig {
    /// A config with `num_heads` heads `in_dim -> out_dim`.
    pub fn new(in_dim: usize, out_dim: usize, num_heads: usize) -> Self {
        Self {
            in_dim,
            out_dim,
            num_heads,
        }
    }

    /// Checks all sizes are `>= 1`.
    pub fn validate(&self) -> crate::error::Result<()> {
        if self.in_dim == 0 || self.out_dim == 0 || self.num_heads == 0 {
            return Err(FilmError::InvalidConfig(format!(
                "multihead sizes must be >= 1, got {self:?}"
            )));
        }
        Ok(())
    }
}

/// K linear heads; row `r` of a batch goes through head `k_r`:
/// `y_r = W[k_r] x_r + b[k_r]`.
///
/// Implemented as one matmul against all heads followed by a `gather` of the selected head, so
/// rows of one batch may select different heads and the gradient reaches only the heads that
/// were selected (the `gather` backward scatters into the selected slots, the rest get 0).
///
/// Tensor names: `weight (K, m, n)`, `bias (K, m)`. Default init (like a PyTorch `Linear` per
/// head): both `U(-1/sqrt(n), 1/sqrt(n))`; see [`multihead_with_init`].
///
/// # Shapes
/// `x: (b, n)`, `heads: (b,)` (`u32`) -> `(b, m)`
#[derive(Debug, Clone)]
pub struct MultiHead {
    weight: Tensor,
    bias: Tensor,
    cfg: MultiHeadConfig,
}

/// Builds (or loads) a [`MultiHead`] with the default init.
pub fn multihead(cfg: MultiHeadConfig, vb: VarBuilder) -> Result<MultiHead> {
    let bound = 1.0 / (cfg.in_dim.max(1) as f64).sqrt();
    let u = Init::Uniform {
        lo: -bound,
        up: bound,
    };
    multihead_with_init(cfg, u, u, vb)
}

/// Builds (or loads) a [`MultiHead`] with the given weight and bias init hints.
pub fn multihead_with_init(
    cfg: MultiHeadConfig,
    weight_init: Init,
    bias_init: Init,
    vb: VarBuilder,
) -> Result<MultiHead> {
    cfg.validate()?;
    let weight = vb.get_with_hints(
        (cfg.num_heads, cfg.out_dim, cfg.in_dim),
        "weight",
        weight_init,
    )?;
    let bias = vb.get_with_hints((cfg.num_heads, cfg.out_dim), "bias", bias_init)?;
    Ok(MultiHead { weight, bias, cfg })
}

impl MultiHead {
    /// The configuration.
    pub fn config(&self) -> MultiHeadConfig {
        self.cfg
    }

    /// All head weights, `(K, m, n)`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// All head biases, `(K, m)`.
    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    /// Every head applied to every row.
    ///
    /// # Shapes
    /// `x: (b, n)` -> `(b, K, m)`
    pub fn forward_all(&self, x: &Tensor) -> Result<Tensor> {
        let MultiHeadConfig {
            in_dim,
            out_dim,
            num_heads,
        } = self.cfg;
        let b = x.dim(0)?;
        let w = self.weight.reshape((num_heads * out_dim, in_dim))?;
        let y = x.matmul(&w.t()?)?;
        let bias = self.bias.reshape(num_heads * out_dim)?;
        crate::ops::bias_add(&y, &bias)?.reshape((b, num_heads, out_dim))
    }

    /// Row `r` through head `heads[r]`. Errors if an index is `>= K`.
    ///
    /// # Shapes
    /// `x: (b, n)`, `heads: (b,)` -> `(b, m)`
    pub fn forward_heads(&self, x: &Tensor, heads: &Tensor) -> Result<Tensor> {
        let b = x.dim(0)?;
        let idx = heads.to_dtype(DType::U32)?;
        if idx.dims() != [b] {
            return Err(FilmError::Shape {
                what: "multihead indices",
                expected: format!("({b},)"),
                got: format!("{:?}", idx.dims()),
            }
            .into());
        }
        if b > 0 {
            let max = idx.max(0)?.to_scalar::<u32>()? as usize;
            if max >= self.cfg.num_heads {
                return Err(FilmError::Shape {
                    what: "multihead index",
                    expected: format!("< {}", self.cfg.num_heads),
                    got: max.to_string(),
                }
                .into());
            }
        }
        let all = self.forward_all(x)?;
        let m = self.cfg.out_dim;
        let gidx = idx
            .reshape((b, 1, 1))?
            .broadcast_as((b, 1, m))?
            .contiguous()?;
        all.gather(&gidx, 1)?.squeeze(1)
    }

    /// [`Self::forward_heads`] with the indices given as a slice.
    pub fn forward_select(&self, x: &Tensor, heads: &[u32]) -> Result<Tensor> {
        let idx = Tensor::from_slice(heads, heads.len(), x.device())?;
        self.forward_heads(x, &idx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::SeededVarMap;
    use candle_core::{Device, Module};

    /// Four heads `3 -> 2` from seed 5.
    fn four_heads() -> Result<(SeededVarMap, MultiHead)> {
        let m = SeededVarMap::new(5);
        let mh = multihead(
            MultiHeadConfig::new(3, 2, 4),
            m.var_builder(DType::F32, &Device::Cpu),
        )?;
        Ok((m, mh))
    }

    #[test]
    fn row_routing_equals_each_head_alone() -> Result<()> {
        let dev = Device::Cpu;
        let (_, mh) = four_heads()?;
        let x = Tensor::new(
            &[
                [1.0f32, 2.0, 3.0],
                [-1.0, 0.5, 0.0],
                [0.2, 0.2, 0.2],
                [4.0, -3.0, 1.0],
            ],
            &dev,
        )?;
        let heads = [2u32, 0, 3, 2];
        let y = mh.forward_select(&x, &heads)?.to_vec2::<f32>()?;
        for (r, &k) in heads.iter().enumerate() {
            let w = mh.weight().get(k as usize)?;
            let b = mh.bias().get(k as usize)?;
            let lone = candle_nn::Linear::new(w, Some(b)).forward(&x.narrow(0, r, 1)?)?;
            let lone = lone.to_vec2::<f32>()?;
            for (a, e) in y[r].iter().zip(&lone[0]) {
                approx::assert_abs_diff_eq!(*a, *e, epsilon = 1e-6);
            }
        }
        Ok(())
    }

    #[test]
    fn gradients_only_reach_selected_heads() -> Result<()> {
        let dev = Device::Cpu;
        let (_, mh) = four_heads()?;
        let x = Tensor::new(&[[1.0f32, 2.0, 3.0], [-1.0, 0.5, 0.0]], &dev)?;
        let g = mh.forward_select(&x, &[1, 3])?.sum_all()?.backward()?;
        let gw = g
            .get(mh.weight())
            .ok_or_else(|| candle_core::Error::Msg("no grad".into()))?;
        let norms = gw.sqr()?.sum((1, 2))?.to_vec1::<f32>()?;
        assert_eq!(norms[0], 0.0);
        assert_eq!(norms[2], 0.0);
        assert!(norms[1] > 0.0 && norms[3] > 0.0);
        Ok(())
    }

    #[test]
    fn out_of_range_head_errors() -> Result<()> {
        let (_, mh) = four_heads()?;
        let x = Tensor::zeros((1, 3), DType::F32, &Device::Cpu)?;
        assert!(mh.forward_select(&x, &[4]).is_err());
        Ok(())
    }
}
