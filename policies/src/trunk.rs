//! The shape every architecture but `multihead-d` shares, and the value network too:
//! `h1 = f(fc1(u))` with `u = x` or `[x, e]`, an optional FiLM `h1' = gamma(e) * h1 + beta(e)`,
//! `y = out(f(fc2(h1')))`. One place answers "can this network run on the fused kernels?"
//! for both fast paths: the differentiable candle op ([`crate::kernels::fused::fused_mlp`])
//! and the raw-buffer training view ([`crate::flat::FlatNet`]).

use ::deploy::{LOG_STD, LOG_STD_COND};
use candle_core::{DType, Result, Tensor, Var};
use candle_nn::Linear;
use film::{Activation, Film};

use crate::flat::{FlatEncoder, FlatFilmParts, FlatNet, FlatNetParts};
use crate::kernels::fused::fused_mlp;
use crate::layers::{Dense, ObsNormalizer};

/// Borrowed layers of a two-hidden-layer network (see the module docs).
pub(crate) struct Trunk<'a> {
    pub fc1: &'a Dense,
    pub concat_cond: bool,
    pub film: Option<&'a Film>,
    pub fc2: &'a Dense,
    pub out: &'a Linear,
}

/// What the raw-buffer view needs besides the layers.
pub(crate) struct FlatContext<'a> {
    pub obs_dim: usize,
    pub cond_dim: usize,
    pub encoder: Option<FlatEncoder>,
    pub norm: &'a ObsNormalizer,
    pub log_std: Option<&'a Var>,
    pub log_std_cond: Option<&'a Var>,
}

impl Trunk<'_> {
    /// The negative slope shared by both hidden layers, or `None` where the fused kernels do
    /// not apply (an activation other than ReLU / leaky ReLU, or two different ones).
    fn slope(&self) -> Option<f32> {
        match (self.fc1.activation, self.fc2.activation) {
            (Activation::Relu, Activation::Relu) => Some(0.0),
            (
                Activation::LeakyRelu { negative_slope: s1 },
                Activation::LeakyRelu { negative_slope: s2 },
            ) if s1 == s2 => Some(s1),
            _ => None,
        }
    }

    /// The output through [`fused_mlp`] for normalized observations `x` and encoded
    /// conditioning `e`, or `None` where the fused path does not apply (activation other than
    /// ReLU / leaky ReLU, not CPU `f32`).
    pub fn fused_forward(&self, x: &Tensor, e: &Tensor) -> Result<Option<Tensor>> {
        let Some(slope) = self.slope() else {
            return Ok(None);
        };
        if !x.device().is_cpu() || x.dtype() != DType::F32 {
            return Ok(None);
        }
        let u = if self.concat_cond {
            Tensor::cat(&[x, e], 1)?
        } else {
            x.clone()
        };
        let linears = [&self.fc1.linear, &self.fc2.linear, self.out];
        let mut parts = Vec::with_capacity(6);
        let mut sizes = [u.dim(1)?, 0, 0, 0];
        for (k, l) in linears.iter().enumerate() {
            let (out_dim, in_dim) = l.weight().dims2()?;
            if in_dim != sizes[k] {
                candle_core::bail!(
                    "fused trunk: layer {k} takes {in_dim} inputs, not {}",
                    sizes[k]
                );
            }
            sizes[k + 1] = out_dim;
            parts.push(l.weight().t()?.flatten_all()?);
            parts.push(match l.bias() {
                Some(b) => b.clone(),
                None => Tensor::zeros(out_dim, DType::F32, x.device())?,
            });
        }
        let params = Tensor::cat(&parts, 0)?;
        let modulation = match self.film {
            Some(f) => Some(f.generator_output(e)?),
            None => None,
        };
        fused_mlp(&u, &params, modulation.as_ref(), sizes, slope).map(Some)
    }

    /// The raw-buffer training view, or `None` where the kernels do not apply (the trunk's
    /// activation, a layer without bias, weights not `f32` on the CPU). Linear and MLP FiLM
    /// generators both have one.
    pub fn flat_net(&self, ctx: FlatContext<'_>) -> Result<Option<FlatNet>> {
        let Some(slope) = self.slope() else {
            return Ok(None);
        };
        let w = self.fc1.linear.weight();
        if !w.device().is_cpu() || w.dtype() != DType::F32 {
            return Ok(None);
        }
        let (Some(b1), Some(b2), Some(b3)) = (
            self.fc1.linear.bias(),
            self.fc2.linear.bias(),
            self.out.bias(),
        ) else {
            return Ok(None);
        };
        let film = match self.film {
            Some(f) => {
                let (layers, activation) = f.generator_hidden();
                let mut hidden = Vec::with_capacity(layers.len());
                for (i, l) in layers.iter().enumerate() {
                    let Some(b) = l.bias() else {
                        return Ok(None);
                    };
                    hidden.push((format!("film.generator.hidden{i}"), l.weight(), b));
                }
                let Some(b) = f.generator_out().bias() else {
                    return Ok(None);
                };
                Some(FlatFilmParts {
                    hidden,
                    activation,
                    out: ("film.generator.out", f.generator_out().weight(), b),
                })
            }
            None => None,
        };
        let log_std = ctx.log_std.map(|v| v.as_tensor().clone());
        let log_std_cond = ctx.log_std_cond.map(|v| v.as_tensor().clone());
        FlatNet::from_parts(FlatNetParts {
            obs_dim: ctx.obs_dim,
            cond_dim: ctx.cond_dim,
            encoder: ctx.encoder,
            concat_cond: self.concat_cond,
            obs_mean: ctx.norm.mean(),
            obs_std: ctx.norm.std(),
            slope,
            layers: [
                ("fc1", self.fc1.linear.weight(), b1),
                ("fc2", self.fc2.linear.weight(), b2),
                ("out", self.out.weight(), b3),
            ],
            film,
            log_std: log_std.as_ref().map(|t| (LOG_STD, t)),
            log_std_cond: log_std_cond.as_ref().map(|t| (LOG_STD_COND, t)),
        })
        .map(Some)
    }
}
