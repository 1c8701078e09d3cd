//! FiLM and augmented FiLM (FiLM*) layers.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::activation::{Activation, ActivationExt};
use crate::error::FilmError;

/// A layer with a second, conditioning input (the two-input analogue of `candle_core::Module`).
pub trait ConditionedModule {
    /// Forward pass of `x` under conditioning `cond`.
    fn forward_cond(&self, x: &Tensor, cond: &Tensor) -> Result<Tensor>;
}

/// The network producing `(gamma - 1, beta)` from the conditioning: one linear map or an MLP
/// (`ucnc-deploy`'s type, the one definition; serialized as `{"kind": "linear"}` or
/// `{"kind": "mlp", "hidden": u, "hidden_layers": L, "activation": {..}}`).
pub use deploy::GeneratorConfig;

/// Configuration of a [`Film`] layer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FilmConfig {
    /// Number of modulated features `w` (width of `h`).
    pub width: usize,
    /// Number of (already encoded) conditioning features `c`.
    pub cond_dim: usize,
    /// The generator network.
    pub generator: GeneratorConfig,
}

impl Default for FilmConfig {
    fn default() -> Self {
        Self {
            width: 128,
            cond_dim: 1,
            generator: GeneratorConfig::Linear,
        }
    }
}

impl FilmConfig {
    /// A config with a linear generator.
    pub fn new(width: usize, cond_dim: usize) -> Self {
        Self {
            width,
            cond_dim,
            generator: GeneratorConfig::Linear,
        }
    }

    /// Replaces the generator.
    pub fn with_generator(mut self, generator: GeneratorConfig) -> Self {
        self.generator = generator;
        self
    }

    /// Checks `width >= 1`, `cond_dim >= 1` and the generator's sizes.
    pub fn validate(&self) -> crate::error::Result<()> {
        if self.width == 0 || self.cond_dim == 0 {
            return Err(FilmError::InvalidConfig(format!(
                "FiLM needs width >= 1 and cond_dim >= 1, got width {} cond_dim {}",
                self.width, self.cond_dim
            )));
        }
        Ok(self.generator.validate()?)
    }
}

/// Feature-wise linear modulation (Perez et al. 2018; paper Sec. III-B.2, Fig. 2d).
///
/// `[d, beta] = g(z)` (first `w` outputs `d`, last `w` outputs `beta`), `gamma = 1 + d`,
/// `y = gamma * h + beta` element-wise.
///
/// The generator's output layer is **zero-initialized** (weight and bias), so a fresh layer is
/// the identity `y = h` (docs/DESIGN.md section 2). Hidden layers of an MLP generator use candle's
/// default Kaiming-normal weights and `U(-1/sqrt(in), 1/sqrt(in))` biases.
///
/// Tensor names (relative to the `VarBuilder` prefix):
/// - linear generator: `generator.out.weight (2w, c)`, `generator.out.bias (2w,)`
/// - MLP generator adds `generator.hidden{i}.weight (hidden, c or hidden)`, `generator.hidden{i}.bias (hidden,)`
///
/// # Shapes
/// `h: (b, w)`, `z: (b, c)` -> `(b, w)`
#[derive(Debug, Clone)]
pub struct Film {
    hidden: Vec<Linear>,
    activation: Activation,
    out: Linear,
    width: usize,
    cond_dim: usize,
}

/// Builds (or loads) a [`Film`] layer.
pub fn film(cfg: FilmConfig, vb: VarBuilder) -> Result<Film> {
    cfg.validate()?;
    let vb = vb.pp("generator");
    // hidden layers `hidden{i}` (candle's default init), then `out` (zero init)
    let (activation, layers) = cfg.generator.layers(cfg.cond_dim, cfg.width);
    let ((name, o, i), inner) = layers
        .split_last()
        .ok_or_else(|| candle_core::Error::Msg("FiLM generator without layers".into()))?;
    let hidden = inner
        .iter()
        .map(|(name, o, i)| candle_nn::linear(*i, *o, vb.pp(name)))
        .collect::<Result<Vec<_>>>()?;
    let vo = vb.pp(name);
    let w = vo.get_with_hints((*o, *i), "weight", Init::Const(0.0))?;
    let b = vo.get_with_hints(*o, "bias", Init::Const(0.0))?;
    Ok(Film {
        hidden,
        activation,
        out: Linear::new(w, Some(b)),
        width: cfg.width,
        cond_dim: cfg.cond_dim,
    })
}

impl Film {
    /// Number of modulated features.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Number of conditioning features.
    pub fn cond_dim(&self) -> usize {
        self.cond_dim
    }

    /// The generator's hidden layers (empty for a linear generator) and their activation.
    pub fn generator_hidden(&self) -> (&[Linear], Activation) {
        (&self.hidden, self.activation)
    }

    /// The generator's output layer `(2w, in)`.
    pub fn generator_out(&self) -> &Linear {
        &self.out
    }

    /// The generator's raw output `[gamma - 1 | beta]` for a batch of conditioning (one
    /// contiguous `(b, 2w)` tensor: what a fused kernel consumes, see `policies::fused`).
    ///
    /// # Shapes
    /// `z: (b, c)` -> `(b, 2w)`
    pub fn generator_output(&self, z: &Tensor) -> Result<Tensor> {
        crate::ops::linear(&self.out, &self.generator_features(z)?)
    }

    /// The input of the generator's output layer: `z` through the hidden layers (`z` itself
    /// for a linear generator).
    fn generator_features(&self, z: &Tensor) -> Result<Tensor> {
        let mut g = z.clone();
        for l in &self.hidden {
            g = self.activation.forward(&crate::ops::linear(l, &g)?)?;
        }
        Ok(g)
    }

    /// `(gamma, beta)` for a batch of conditioning.
    ///
    /// # Shapes
    /// `z: (b, c)` -> `((b, w), (b, w))`
    pub fn gamma_beta(&self, z: &Tensor) -> Result<(Tensor, Tensor)> {
        let g = self.generator_features(z)?;
        // The output layer's rows `0..w` give `gamma - 1`, rows `w..2w` give `beta`. Splitting
        // the (row-major, hence contiguous) weight instead of the `(b, 2w)` output keeps every
        // large intermediate contiguous: candle's strided element-wise paths are ~10x slower.
        let w = self.width;
        let weight = self.out.weight();
        let bias = self
            .out
            .bias()
            .ok_or_else(|| candle_core::Error::Msg("FiLM generator output has no bias".into()))?;
        let lin = |r0: usize| -> Result<Tensor> {
            crate::ops::bias_add(
                &g.matmul(&weight.narrow(0, r0, w)?.t()?)?,
                &bias.narrow(0, r0, w)?,
            )
        };
        let gamma = (lin(0)? + 1.0)?;
        let beta = lin(w)?;
        Ok((gamma, beta))
    }
}

impl ConditionedModule for Film {
    fn forward_cond(&self, h: &Tensor, z: &Tensor) -> Result<Tensor> {
        let (gamma, beta) = self.gamma_beta(z)?;
        h.mul(&gamma)?.add(&beta)
    }
}

/// Augmented FiLM (FiLM*, paper Fig. 2e): the conditioning is also concatenated to the input
/// of the network part `pi_1` before the FiLM layer.
///
/// `y = FiLM(pi_1([x, z]), z)`. `pi_1` is any `Module` mapping `(b, n + c) -> (b, w)` (in the
/// paper's policies: one linear layer and its activation); the FiLM layer's tensors are
/// created under the `VarBuilder` passed to [`film_star`].
///
/// # Shapes
/// `x: (b, n)`, `z: (b, c)` -> `(b, w)`
#[derive(Debug, Clone)]
pub struct FilmStar<M> {
    pre: M,
    film: Film,
}

/// Builds a [`FilmStar`] from the part before the FiLM layer and the FiLM config.
pub fn film_star<M: Module>(pre: M, cfg: FilmConfig, vb: VarBuilder) -> Result<FilmStar<M>> {
    Ok(FilmStar {
        pre,
        film: film(cfg, vb)?,
    })
}

impl<M> FilmStar<M> {
    /// The part before the FiLM layer.
    pub fn pre(&self) -> &M {
        &self.pre
    }

    /// The FiLM layer.
    pub fn film(&self) -> &Film {
        &self.film
    }
}

impl<M: Module> ConditionedModule for FilmStar<M> {
    fn forward_cond(&self, x: &Tensor, z: &Tensor) -> Result<Tensor> {
        let xz = Tensor::cat(&[x, z], 1)?;
        self.film.forward_cond(&self.pre.forward(&xz)?, z)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::SeededVarMap;
    use candle_core::{DType, Device, Var};

    fn setup(width: usize, cond: usize, dtype: DType) -> Result<(SeededVarMap, Film)> {
        let m = SeededVarMap::new(3);
        let f = film(
            FilmConfig::new(width, cond),
            m.var_builder(dtype, &Device::Cpu),
        )?;
        Ok((m, f))
    }

    #[test]
    fn fresh_film_is_identity() -> Result<()> {
        let (_, f) = setup(5, 2, DType::F32)?;
        let h = Tensor::new(
            &[[1.0f32, -2.0, 3.0, 0.5, 0.0], [4.0, 5.0, -6.0, 7.0, 8.0]],
            &Device::Cpu,
        )?;
        let z = Tensor::new(&[[0.3f32, -0.7], [1.0, 2.0]], &Device::Cpu)?;
        assert_eq!(
            f.forward_cond(&h, &z)?.to_vec2::<f32>()?,
            h.to_vec2::<f32>()?
        );
        Ok(())
    }

    /// Generator weight 0 and bias (-1 .. -1, b): gamma = 0, beta = b, so y = b for any h.
    #[test]
    fn gamma_zero_outputs_beta() -> Result<()> {
        let (m, f) = setup(3, 1, DType::F32)?;
        let bias = m
            .get_var("generator.out.bias")
            .ok_or_else(|| candle_core::Error::Msg("no bias".into()))?;
        bias.set(&Tensor::new(
            &[-1.0f32, -1.0, -1.0, 0.5, -2.0, 3.0],
            &Device::Cpu,
        )?)?;
        let h = Tensor::new(&[[9.0f32, -9.0, 1.0], [2.0, 2.0, 2.0]], &Device::Cpu)?;
        let z = Tensor::new(&[[0.1f32], [-4.0]], &Device::Cpu)?;
        let y = f.forward_cond(&h, &z)?.to_vec2::<f32>()?;
        assert_eq!(y, vec![vec![0.5, -2.0, 3.0]; 2]);
        Ok(())
    }

    /// d loss / d generator params from autograd vs central finite differences, in f64.
    #[test]
    fn generator_gradients_match_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        for generator in [
            GeneratorConfig::Linear,
            GeneratorConfig::Mlp {
                hidden: 4,
                hidden_layers: 1,
                activation: Activation::Tanh,
            },
        ] {
            let m = SeededVarMap::new(11);
            let f = film(
                FilmConfig::new(3, 2).with_generator(generator),
                m.var_builder(DType::F64, &dev),
            )?;
            // Give the zero-initialized output layer nonzero values so every path is exercised.
            for (name, v) in m.vars() {
                let n = v.elem_count();
                let vals: Vec<f64> = (0..n)
                    .map(|i| 0.3 * ((i as f64) * 1.7 + name.len() as f64).sin())
                    .collect();
                v.set(&Tensor::from_vec(vals, v.shape(), &dev)?)?;
            }
            let h = Tensor::new(&[[0.5f64, -1.0, 2.0], [1.5, 0.2, -0.3]], &dev)?;
            let z = Tensor::new(&[[0.4f64, -0.6], [1.1, 0.9]], &dev)?;
            let r = Tensor::new(&[[1.0f64, -2.0, 0.5], [0.3, 0.7, -1.2]], &dev)?;
            let loss = |f: &Film| -> Result<Tensor> { f.forward_cond(&h, &z)?.mul(&r)?.sum_all() };
            let grads = loss(&f)?.backward()?;
            for (name, v) in m.vars() {
                let g = grads
                    .get(v.as_tensor())
                    .ok_or_else(|| candle_core::Error::Msg(format!("no grad for {name}")))?
                    .flatten_all()?
                    .to_vec1::<f64>()?;
                let base = v.as_tensor().flatten_all()?.to_vec1::<f64>()?;
                let eps = 1e-6;
                for i in 0..base.len() {
                    let mut p = base.clone();
                    p[i] += eps;
                    v.set(&Tensor::from_vec(p.clone(), v.shape(), &dev)?)?;
                    let lp = loss(&f)?.to_scalar::<f64>()?;
                    p[i] -= 2.0 * eps;
                    v.set(&Tensor::from_vec(p, v.shape(), &dev)?)?;
                    let lm = loss(&f)?.to_scalar::<f64>()?;
                    v.set(&Tensor::from_vec(base.clone(), v.shape(), &dev)?)?;
                    let fd = (lp - lm) / (2.0 * eps);
                    approx::assert_abs_diff_eq!(g[i], fd, epsilon = 1e-6);
                }
            }
        }
        Ok(())
    }

    #[test]
    fn film_star_concatenates_cond() -> Result<()> {
        let dev = Device::Cpu;
        let m = SeededVarMap::new(0);
        let vb = m.var_builder(DType::F32, &dev);
        // pi_1 = identity-like linear on [x, z] of width 3 (sum of inputs), fixed by hand.
        let w = Tensor::new(&[[1.0f32, 0.0, 1.0], [0.0, 1.0, 1.0]], &dev)?;
        let pre = Linear::new(w, None);
        let fs = film_star(pre, FilmConfig::new(2, 1), vb.pp("film"))?;
        let x = Tensor::new(&[[1.0f32, 2.0]], &dev)?;
        let z = Tensor::new(&[[10.0f32]], &dev)?;
        // fresh FiLM = identity, so y = pi_1([x, z]) = [1 + 10, 2 + 10]
        assert_eq!(
            fs.forward_cond(&x, &z)?.to_vec2::<f32>()?,
            vec![vec![11.0, 12.0]]
        );
        let _unused: Option<Var> = m.get_var("film.generator.out.weight");
        assert_eq!(
            m.names(),
            vec!["film.generator.out.weight", "film.generator.out.bias"]
        );
        Ok(())
    }

    #[test]
    fn bad_config_errors() {
        assert!(FilmConfig::new(0, 1).validate().is_err());
        assert!(FilmConfig::new(4, 0).validate().is_err());
    }
}
