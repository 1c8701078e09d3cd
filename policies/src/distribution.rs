//! The diagonal Gaussian action distribution with a state-independent log-std, and the
//! workspace's one log-density and entropy of it (used by [`DiagGaussian`] and by the PPO
//! learner in `rl`, on tensors and on plain slices).

use candle_core::{Result, Tensor};
use rand::Rng;
use rand_distr::StandardNormal;

/// `ln(2 pi)`.
pub const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// `0.5 ln(2 pi)`.
pub const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;

/// Log-density of a diagonal Gaussian, summed over action dimensions:
/// `ln p(a) = -0.5 sum_j ((a_j - mu_j) / sigma_j)^2 - sum_j ln sigma_j - 0.5 D ln(2 pi)`
/// (differentiable in `mean` and `log_std`).
///
/// # Shapes
/// `actions: (b, d)`, `mean: (b, d)`, `log_std: (d,)` (shared) or `(b, d)` (one per row) -> `(b,)`
pub fn gaussian_log_prob(actions: &Tensor, mean: &Tensor, log_std: &Tensor) -> Result<Tensor> {
    let d = log_std.dim(candle_core::D::Minus1)?;
    let z = (actions - mean)?.broadcast_div(&log_std.exp()?)?;
    let quad = (z.sqr()?.sum(1)? * -0.5)?;
    if log_std.rank() == 2 {
        return quad - (log_std.sum(1)? + d as f64 * HALF_LN_2PI)?;
    }
    quad.broadcast_sub(&(log_std.sum_all()? + d as f64 * HALF_LN_2PI)?)
}

/// Entropy of a diagonal Gaussian, `sum_j ln sigma_j + 0.5 D (1 + ln(2 pi))` (a scalar: the
/// std is state independent); for a log-std per row, the mean of the rows' entropies.
///
/// # Shapes
/// `log_std: (d,)` or `(b, d)` -> `()`
pub fn gaussian_entropy(log_std: &Tensor) -> Result<Tensor> {
    let d = log_std.dim(candle_core::D::Minus1)?;
    if log_std.rank() == 2 {
        return log_std.sum(1)?.mean_all()? + d as f64 * (0.5 + HALF_LN_2PI);
    }
    log_std.sum_all()? + d as f64 * (0.5 + HALF_LN_2PI)
}

/// [`gaussian_log_prob`] of one sample on plain slices, given its standard-normal noise `z`
/// (rollouts draw actions as `a = mu + sigma z`): `-0.5 |z|^2 - sum ln sigma - 0.5 D ln(2 pi)`.
///
/// # Shapes
/// `z: (d,)`, `log_std: (d,)`
pub fn gaussian_log_prob_from_noise(z: &[f32], log_std: &[f32]) -> f32 {
    let quad: f32 = z.iter().map(|x| x * x).sum();
    let ls: f32 = log_std.iter().sum();
    -0.5 * quad - ls - z.len() as f32 * HALF_LN_2PI as f32
}

/// [`gaussian_entropy`] on a plain slice, accumulated in `f64`.
///
/// # Shapes
/// `log_std: (d,)`
pub fn gaussian_entropy_of_log_std(log_std: &[f32]) -> f64 {
    log_std.iter().map(|&l| l as f64).sum::<f64>() + log_std.len() as f64 * (0.5 + HALF_LN_2PI)
}

/// `N(mean, diag(exp(log_std))^2)` for a batch.
///
/// # Shapes
/// `mean: (b, a)`, `log_std: (a,)` (shared by the rows) or `(b, a)`
#[derive(Debug, Clone)]
pub struct DiagGaussian {
    /// Mean action `(b, a)`.
    pub mean: Tensor,
    /// Log standard deviation `(a,)` or `(b, a)`.
    pub log_std: Tensor,
}

impl DiagGaussian {
    /// Bundles a mean and a log-std.
    pub fn new(mean: Tensor, log_std: Tensor) -> Self {
        Self { mean, log_std }
    }

    /// `log p(x) = -1/2 sum_i [((x_i - mu_i) / sigma_i)^2 + 2 log sigma_i + ln(2 pi)]`
    /// (differentiable in `mean` and `log_std`; [`gaussian_log_prob`]).
    ///
    /// # Shapes
    /// `actions: (b, a)` -> `(b,)`
    pub fn log_prob(&self, actions: &Tensor) -> Result<Tensor> {
        gaussian_log_prob(actions, &self.mean, &self.log_std)
    }

    /// Entropy `H = sum_i (log sigma_i + 1/2 ln(2 pi e))`, the same for every row (scalar;
    /// with a log-std per row, the mean over rows; [`gaussian_entropy`]).
    pub fn entropy(&self) -> Result<Tensor> {
        gaussian_entropy(&self.log_std)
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
