//! Reproducible variable initialization.
//!
//! candle's CPU RNG cannot be seeded (`Device::set_seed` errors, docs/DESIGN.md section 7), so
//! `candle_nn::VarMap` gives different weights every run. [`SeededVarMap`] is a drop-in
//! `VarBuilder` backend that draws every initial value from its own ChaCha8 stream seeded by
//! the user and remembers the variables **in creation order** (a `VarMap` lists them in
//! `HashMap` order).
//!
//! The init hints are honoured like candle-nn's `Init::var`: `Const(c)`; `Uniform {lo, up}`;
//! `Randn {mean, stdev}`; `Kaiming` with `std = gain / sqrt(fan)` (uniform bound `sqrt(3) std`).
//! Values are drawn in `f64` then cast to the requested dtype, in row-major order, one
//! variable after another in the order the layers ask for them.

use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

struct Inner {
    rng: ChaCha8Rng,
    vars: Vec<(String, Var)>,
}

/// A seeded, ordered store of trainable variables; a `VarBuilder` backend.
///
/// Cloning shares the same store (like `VarMap`).
///
/// ```
/// use candle_core::{DType, Device};
/// let a = ucnc_film::SeededVarMap::new(7);
/// let la = candle_nn::linear(3, 2, a.var_builder(DType::F32, &Device::Cpu)).unwrap();
/// let b = ucnc_film::SeededVarMap::new(7);
/// let lb = candle_nn::linear(3, 2, b.var_builder(DType::F32, &Device::Cpu)).unwrap();
/// assert_eq!(
///     la.weight().to_vec2::<f32>().unwrap(),
///     lb.weight().to_vec2::<f32>().unwrap()
/// );
/// assert_eq!(a.names(), vec!["weight".to_string(), "bias".to_string()]);
/// ```
#[derive(Clone)]
pub struct SeededVarMap {
    inner: Arc<Mutex<Inner>>,
}

impl std::fmt::Debug for SeededVarMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SeededVarMap")
            .field("names", &self.names())
            .finish()
    }
}

impl SeededVarMap {
    /// An empty store whose initial values come from `ChaCha8Rng::seed_from_u64(seed)`.
    pub fn new(seed: u64) -> Self {
        Self {
            inner: Arc::new(Mutex::new(Inner {
                rng: ChaCha8Rng::seed_from_u64(seed),
                vars: Vec::new(),
            })),
        }
    }

    /// A `VarBuilder` creating its variables in this store.
    pub fn var_builder(&self, dtype: DType, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), dtype, device.clone())
    }

    /// All variables with their full names, in creation order.
    pub fn vars(&self) -> Vec<(String, Var)> {
        match self.inner.lock() {
            Ok(g) => g.vars.clone(),
            Err(p) => p.into_inner().vars.clone(),
        }
    }

    /// All variable names, in creation order.
    pub fn names(&self) -> Vec<String> {
        self.vars().into_iter().map(|(n, _)| n).collect()
    }

    /// The variable called `name`, if any.
    pub fn get_var(&self, name: &str) -> Option<Var> {
        self.vars()
            .into_iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v)
    }
}

fn sample(rng: &mut ChaCha8Rng, init: Init, shape: &Shape) -> Vec<f64> {
    let n = shape.elem_count();
    match init {
        Init::Const(c) => vec![c; n],
        Init::Uniform { lo, up } => (0..n).map(|_| rng.gen_range(lo..=up)).collect(),
        Init::Randn { mean, stdev } => (0..n)
            .map(|_| {
                let z: f64 = StandardNormal.sample(rng);
                mean + stdev * z
            })
            .collect(),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let fan = fan.for_shape(shape).max(1);
            let std = non_linearity.gain() / (fan as f64).sqrt();
            match dist {
                candle_nn::init::NormalOrUniform::Uniform => {
                    let b = 3f64.sqrt() * std;
                    (0..n).map(|_| rng.gen_range(-b..=b)).collect()
                }
                candle_nn::init::NormalOrUniform::Normal => (0..n)
                    .map(|_| {
                        let z: f64 = StandardNormal.sample(rng);
                        std * z
                    })
                    .collect(),
            }
        }
    }
}

impl SimpleBackend for SeededVarMap {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut g = self
            .inner
            .lock()
            .map_err(|_| candle_core::Error::Msg("SeededVarMap lock poisoned".into()))?;
        if let Some((_, v)) = g.vars.iter().find(|(n, _)| n == name) {
            if v.shape() != &s {
                candle_core::bail!(
                    "variable {name} exists with shape {:?}, requested {:?}",
                    v.shape(),
                    s
                );
            }
            return Ok(v.as_tensor().clone());
        }
        let data = sample(&mut g.rng, h, &s);
        let t = Tensor::from_vec(data, s, dev)?.to_dtype(dtype)?;
        let v = Var::from_tensor(&t)?;
        g.vars.push((name.to_string(), v.clone()));
        Ok(v.as_tensor().clone())
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        self.get_var(name)
            .map(|v| v.as_tensor().clone())
            .ok_or_else(|| candle_core::Error::CannotFindTensor {
                path: name.to_string(),
            })
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.get_var(name).is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_values_different_seed_different() -> Result<()> {
        let dev = Device::Cpu;
        let w = |seed| -> Result<Vec<Vec<f32>>> {
            let m = SeededVarMap::new(seed);
            let l = candle_nn::linear(4, 3, m.var_builder(DType::F32, &dev))?;
            l.weight().to_vec2::<f32>()
        };
        assert_eq!(w(1)?, w(1)?);
        assert_ne!(w(1)?, w(2)?);
        Ok(())
    }

    #[test]
    fn const_and_order() -> Result<()> {
        let m = SeededVarMap::new(0);
        let vb = m.var_builder(DType::F32, &Device::Cpu);
        let a = vb.pp("z").get_with_hints(3, "a", Init::Const(0.5))?;
        let _b = vb.get_with_hints((2, 2), "b", Init::Const(0.0))?;
        assert_eq!(a.to_vec1::<f32>()?, vec![0.5; 3]);
        assert_eq!(m.names(), vec!["z.a".to_string(), "b".to_string()]);
        Ok(())
    }
}
