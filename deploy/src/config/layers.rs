//! The layer settings of a config: the hidden-layer nonlinearity and the FiLM generator.

use alloc::format;
use alloc::string::String;
use alloc::vec::Vec;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::math;

/// An element-wise nonlinearity.
///
/// Serialized as e.g. `{"kind": "leaky_relu", "negative_slope": 0.2}`, `{"kind": "relu"}`.
/// `ucnc-film` applies it to candle tensors (its `ActivationExt::forward`), this crate to
/// slices ([`Activation::apply_slice`]), with the same `f32` operations.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Activation {
    /// `f(x) = max(x, 0)`.
    Relu,
    /// `f(x) = x` for `x >= 0`, `negative_slope * x` otherwise (computed `max(x, s x)`);
    /// `negative_slope` in `[0, 1]`.
    LeakyRelu {
        /// Slope for negative inputs (the paper's setup, docs/DESIGN.md section 6: 0.2).
        negative_slope: f32,
    },
    /// `f(x) = tanh(x)`.
    Tanh,
    /// `f(x) = x` (no nonlinearity).
    Identity,
}

impl Default for Activation {
    /// `LeakyRelu { negative_slope: 0.2 }` (the file format's default, docs/DESIGN.md section 6).
    fn default() -> Self {
        Activation::LeakyRelu {
            negative_slope: 0.2,
        }
    }
}

impl Activation {
    /// Checks that the parameters are in their domain (`negative_slope` finite in `[0, 1]`).
    pub fn validate(&self) -> Result<()> {
        if let Activation::LeakyRelu { negative_slope } = self {
            if !(0.0..=1.0).contains(negative_slope) {
                return Err(Error::InvalidConfig(format!(
                    "leaky_relu negative_slope must be in [0, 1], got {negative_slope}"
                )));
            }
        }
        Ok(())
    }

    /// Applies the activation to one scalar.
    #[inline(always)]
    pub fn apply(&self, x: f32) -> f32 {
        match *self {
            Activation::Relu => x.max(0.0),
            Activation::LeakyRelu { negative_slope } => x.max(negative_slope * x),
            Activation::Tanh => math::tanh(x),
            Activation::Identity => x,
        }
    }

    /// Applies the activation in place to a slice (the same operations as
    /// [`Activation::apply`], one variant dispatch for the slice).
    #[inline]
    pub fn apply_slice(&self, xs: &mut [f32]) {
        match *self {
            Activation::Relu => xs.iter_mut().for_each(|x| *x = x.max(0.0)),
            Activation::LeakyRelu { negative_slope } => {
                xs.iter_mut().for_each(|x| *x = x.max(negative_slope * *x))
            }
            Activation::Tanh => xs.iter_mut().for_each(|x| *x = math::tanh(*x)),
            Activation::Identity => {}
        }
    }
}

/// The network producing `(gamma - 1, beta)` of a FiLM layer from the encoded conditioning:
/// `{"kind": "linear"}` or `{"kind": "mlp", "hidden": u, "hidden_layers": L, "activation": {..}}`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum GeneratorConfig {
    /// One linear map `cond_dim -> 2 width` (the reference implementation, ethanjperez/film).
    #[default]
    Linear,
    /// An MLP: `hidden_layers` layers of `hidden` units with `activation`, then the linear
    /// output layer `hidden -> 2 width`.
    Mlp {
        /// Width of each hidden layer.
        hidden: usize,
        /// Number of hidden layers (>= 1).
        hidden_layers: usize,
        /// Nonlinearity after each hidden layer.
        activation: Activation,
    },
}

impl GeneratorConfig {
    /// The generator's linear layers for `in_dim` encoded inputs and a FiLM layer of `width`
    /// features, in order (the order their tensors are created and read), as
    /// `(name, out, in)` with names relative to the generator's prefix (`film.generator.` in a
    /// policy file): the hidden layers `hidden{i}` (`u` outputs; `in_dim`, then `u`
    /// inputs) of an MLP, then `out` (`2 width` outputs: `[gamma - 1 | beta]`); and the
    /// activation after each hidden layer (`Identity` for a linear generator, which has none).
    pub fn layers(&self, in_dim: usize, width: usize) -> (Activation, Vec<(String, usize, usize)>) {
        let (activation, mut layers, mut last) = (Activation::Identity, Vec::new(), in_dim);
        let activation = match *self {
            GeneratorConfig::Linear => activation,
            GeneratorConfig::Mlp {
                hidden,
                hidden_layers,
                activation,
            } => {
                for i in 0..hidden_layers {
                    layers.push((format!("hidden{i}"), hidden, last));
                    last = hidden;
                }
                activation
            }
        };
        layers.push(("out".into(), 2 * width, last));
        (activation, layers)
    }

    /// Checks an MLP generator's `hidden >= 1`, `hidden_layers >= 1` and its activation (a
    /// linear generator has nothing to check).
    pub fn validate(&self) -> Result<()> {
        if let GeneratorConfig::Mlp {
            hidden,
            hidden_layers,
            activation,
        } = self
        {
            if *hidden == 0 || *hidden_layers == 0 {
                return Err(Error::InvalidConfig(
                    "FiLM MLP generator needs hidden >= 1 and hidden_layers >= 1".into(),
                ));
            }
            activation.validate()?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serde_names_and_values() {
        let s = serde_json::to_string(&Activation::default()).unwrap_or_default();
        assert_eq!(s, r#"{"kind":"leaky_relu","negative_slope":0.2}"#);
        let a = Activation::default();
        assert_eq!(a.apply(-2.0), -0.4);
        let mut xs = [-2.0f32, 1.5];
        a.apply_slice(&mut xs);
        assert_eq!(xs, [-0.4, 1.5]);
        assert!(Activation::LeakyRelu {
            negative_slope: 2.0
        }
        .validate()
        .is_err());
        let g = GeneratorConfig::Mlp {
            hidden: 0,
            hidden_layers: 1,
            activation: Activation::Tanh,
        };
        assert!(g.validate().is_err());
        assert!(GeneratorConfig::Linear.validate().is_ok());
    }
}
