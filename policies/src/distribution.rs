//! The diagonal Gaussian action distribution with a state-independent log-std.

use candle_core::{Result, Tensor};
use rand::Rng;
use rand_distr::StandardNormal;

/// `ln(2 pi)`.
pub const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// `N(mean, diag(exp(log_std))^2)` for a batch.
///
/// # Shapes
/// `mean: (b, a)`, `log_std: (a,)`
#[derive(Debug, Clone)]
pub struct DiagGaussian {
    /// Mean action `(b, a)`.
    pub mean: Tensor,
    /// Log standard deviation `(a,)`.
    pub log_std: Tensor,
}

impl DiagGaussian {
    /// Bundles a mean and a log-std.
    pub fn new(mean: Tensor, log_std: Tensor) -> Self {
        Self { mean, log_std }
    }

    /// `log p(x) = -1/2 sum_i [((x_i - mu_i) / sigma_i)^2 + 2 log sigma_i + ln(2 pi)]`
    /// (differentiable in `mean` and `log_std`).
    ///
    /// # Shapes
    /// `actions: (b, a)` -> `(b,)`
    pub fn log_prob(&self, actions: &Tensor) -> Result<Tensor> {
        let a = self.log_std.dim(0)? as f64;
        let inv_std = self.log_std.neg()?.exp()?;
        let zsq = actions
            .sub(&self.mean)?
            .broadcast_mul(&inv_std)?
            .sqr()?
            .sum(1)?;
        let log_det = self.log_std.sum_all()?;
        (zsq * -0.5)?.broadcast_sub(&log_det)? - 0.5 * a * LN_2PI
    }

    /// Entropy `H = sum_i (log sigma_i + 1/2 ln(2 pi e))`, the same for every row (scalar).
    pub fn entropy(&self) -> Result<Tensor> {
        let a = self.log_std.dim(0)? as f64;
        self.log_std.sum_all()? + 0.5 * a * (1.0 + LN_2PI)
    }

    /// A sample `mean + exp(log_std) * eps`, `eps ~ N(0, I)` drawn from `rng` (candle's own RNG
    /// cannot be seeded). Not differentiable.
    ///
    /// # Shapes
    /// -> `(b, a)`
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> Result<Tensor> {
        let shape = self.mean.shape().clone();
        let eps: Vec<f32> = (0..shape.elem_count())
            .map(|_| rng.sample::<f32, _>(StandardNormal))
            .collect();
        let eps = Tensor::from_vec(eps, shape, self.mean.device())?.to_dtype(self.mean.dtype())?;
        self.mean
            .detach()
            .add(&eps.broadcast_mul(&self.log_std.detach().exp()?)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Standard normal in 1-D at x = 1: log p = -0.5 - 0.5 ln(2 pi) = -1.4189385.
    #[test]
    fn log_prob_and_entropy_hand_values() -> Result<()> {
        let d = DiagGaussian::new(
            Tensor::new(&[[0.0f32, 1.0]], &Device::Cpu)?,
            Tensor::new(&[0.0f32, 2.0f32.ln()], &Device::Cpu)?,
        );
        let lp = d
            .log_prob(&Tensor::new(&[[1.0f32, 1.0]], &Device::Cpu)?)?
            .to_vec1::<f32>()?;
        // dim0: -1.4189385; dim1 (sigma 2, x = mu): -ln 2 - 0.9189385
        approx::assert_abs_diff_eq!(
            lp[0],
            -1.418_938_5 - std::f32::consts::LN_2 - 0.918_938_5,
            epsilon = 1e-5
        );
        let h = d.entropy()?.to_scalar::<f32>()?;
        approx::assert_abs_diff_eq!(
            h,
            2.0 * 1.418_938_5 + std::f32::consts::LN_2,
            epsilon = 1e-5
        );
        Ok(())
    }
}
