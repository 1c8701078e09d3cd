//! The PPO loss terms, as differentiable candle expressions.

use candle_core::{Result, Tensor};

/// `0.5 ln(2 pi)`.
pub const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;

/// Log-density of a diagonal Gaussian, summed over action dimensions:
/// `ln p(a) = -0.5 sum_j ((a_j - mu_j) / sigma_j)^2 - sum_j ln sigma_j - 0.5 D ln(2 pi)`.
///
/// # Shapes
/// `actions: (b, d)`, `mean: (b, d)`, `log_std: (d,)` -> `(b,)`
pub fn gaussian_log_prob(actions: &Tensor, mean: &Tensor, log_std: &Tensor) -> Result<Tensor> {
    let d = log_std.dim(0)?;
    let z = (actions - mean)?.broadcast_div(&log_std.exp()?)?;
    let quad = (z.sqr()?.sum(1)? * -0.5)?;
    quad.broadcast_sub(&(log_std.sum_all()? + d as f64 * HALF_LN_2PI)?)
}

/// Entropy of a diagonal Gaussian, `sum_j ln sigma_j + 0.5 D (1 + ln(2 pi))` (a scalar: the
/// std is state independent).
///
/// # Shapes
/// `log_std: (d,)` -> `()`
pub fn gaussian_entropy(log_std: &Tensor) -> Result<Tensor> {
    let d = log_std.dim(0)?;
    log_std.sum_all()? + d as f64 * (0.5 + HALF_LN_2PI)
}

/// Log-density of one sample on plain slices (used during rollouts, where actions are drawn as
/// `a = mu + sigma z`): `-0.5 |z|^2 - sum ln sigma - 0.5 D ln(2 pi)`.
pub fn gaussian_log_prob_from_noise(z: &[f32], log_std: &[f32]) -> f32 {
    let quad: f32 = z.iter().map(|x| x * x).sum();
    let ls: f32 = log_std.iter().sum();
    -0.5 * quad - ls - z.len() as f32 * HALF_LN_2PI as f32
}

/// PPO's clipped surrogate loss (to be minimized):
/// `L = -mean_i min(r_i A_i, clip(r_i, 1 - eps, 1 + eps) A_i)` with `r_i = exp(logp_i - old_logp_i)`.
///
/// Its gradient w.r.t. `logp_i` is zero where the ratio is clipped in the direction the advantage
/// pushes (`r > 1 + eps, A > 0` or `r < 1 - eps, A < 0`), and `-r_i A_i / b` elsewhere.
/// Returns `(loss, ratio)`.
///
/// # Shapes
/// `logp, old_logp, adv: (b,)` -> `(())`, `(b,)`
pub fn clipped_surrogate(
    logp: &Tensor,
    old_logp: &Tensor,
    adv: &Tensor,
    clip: f64,
) -> Result<(Tensor, Tensor)> {
    let ratio = (logp - old_logp)?.exp()?;
    let surr1 = (&ratio * adv)?;
    let surr2 = (ratio.clamp(1.0 - clip, 1.0 + clip)? * adv)?;
    let loss = surr1.minimum(&surr2)?.mean_all()?.neg()?;
    Ok((loss, ratio))
}

/// Value loss `0.5 mean (V - R)^2`; with `clip = Some(c)`, the clipped variant
/// `0.5 mean max((V - R)^2, (V_old + clip(V - V_old, -c, c) - R)^2)`.
///
/// # Shapes
/// `values, old_values, returns: (b,)` -> `()`
pub fn value_loss(
    values: &Tensor,
    old_values: &Tensor,
    returns: &Tensor,
    clip: Option<f64>,
) -> Result<Tensor> {
    let unclipped = (values - returns)?.sqr()?;
    let sq = match clip {
        None => unclipped,
        Some(c) => {
            let v_clip = (old_values + (values - old_values)?.clamp(-c, c)?)?;
            unclipped.maximum(&(v_clip - returns)?.sqr()?)?
        }
    };
    sq.mean_all()? * 0.5
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use candle_core::{Device, Var};

    fn grad_wrt_logp(ratios: &[f32], adv: &[f32], clip: f64) -> (Vec<f32>, f32) {
        let dev = Device::Cpu;
        let logp =
            Var::from_vec(ratios.iter().map(|r| r.ln()).collect(), ratios.len(), &dev).unwrap();
        let old = Tensor::zeros(ratios.len(), candle_core::DType::F32, &dev).unwrap();
        let adv = Tensor::from_slice(adv, adv.len(), &dev).unwrap();
        let (loss, _) = clipped_surrogate(logp.as_tensor(), &old, &adv, clip).unwrap();
        let g = loss.backward().unwrap();
        (
            g.get(logp.as_tensor()).unwrap().to_vec1::<f32>().unwrap(),
            loss.to_scalar::<f32>().unwrap(),
        )
    }

    /// eps = 0.2, 4 samples (so each gradient is `-r A / 4` where not clipped):
    /// - r = 1.5, A = +1: clipped, pushes outward -> gradient 0;
    /// - r = 0.5, A = -1: clipped, pushes outward -> gradient 0;
    /// - r = 1.5, A = -1: min picks the unclipped term -> gradient -(1.5)(-1)/4 = 0.375;
    /// - r = 1.1, A = +2: inside the interval -> gradient -(1.1)(2)/4 = -0.55.
    ///
    /// loss = -(1.2 + (-0.5)... ) : terms min(rA, clip(r)A) = 1.2, -0.8, -1.5, 2.2, mean 0.275,
    /// loss = -0.275.
    #[test]
    fn gradient_zero_where_clipped_outward() {
        let (g, loss) = grad_wrt_logp(&[1.5, 0.5, 1.5, 1.1], &[1.0, -1.0, -1.0, 2.0], 0.2);
        assert_relative_eq!(g[0], 0.0);
        assert_relative_eq!(g[1], 0.0);
        assert_relative_eq!(g[2], 0.375, epsilon = 1e-6);
        assert_relative_eq!(g[3], -0.55, epsilon = 1e-6);
        assert_relative_eq!(loss, -0.275, epsilon = 1e-6);
    }

    #[test]
    fn log_prob_matches_closed_form() {
        // 1-D standard normal at a = 1: -0.5 - 0.5 ln(2 pi) = -1.4189385.
        let dev = Device::Cpu;
        let a = Tensor::new(&[[1.0f32]], &dev).unwrap();
        let m = Tensor::new(&[[0.0f32]], &dev).unwrap();
        let ls = Tensor::new(&[0.0f32], &dev).unwrap();
        let lp = gaussian_log_prob(&a, &m, &ls)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_relative_eq!(lp[0], -1.418_938_5, epsilon = 1e-6);
        // sigma = e: z = (3 - 1) / e; ln p = -0.5 z^2 - 1 - 0.9189385.
        let a = Tensor::new(&[[3.0f32]], &dev).unwrap();
        let m = Tensor::new(&[[1.0f32]], &dev).unwrap();
        let ls = Tensor::new(&[1.0f32], &dev).unwrap();
        let lp = gaussian_log_prob(&a, &m, &ls)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let z = 2.0 / std::f32::consts::E;
        assert_relative_eq!(lp[0], -0.5 * z * z - 1.0 - 0.918_938_5, epsilon = 1e-6);
        assert_relative_eq!(
            gaussian_log_prob_from_noise(&[z], &[1.0]),
            lp[0],
            epsilon = 1e-6
        );
        // entropy of N(0, 1) = 0.5 ln(2 pi e) = 1.4189385.
        let h = gaussian_entropy(&Tensor::new(&[0.0f32], &dev).unwrap()).unwrap();
        assert_relative_eq!(h.to_scalar::<f32>().unwrap(), 1.418_938_5, epsilon = 1e-6);
    }

    /// V_old = 0, c = 0.5, R = 2: V = 1 -> clipped V = 0.5, max((1-2)^2, (0.5-2)^2) = 2.25;
    /// V = 3 -> clipped 0.5, max(1, 2.25) = 2.25. Mean 2.25, times 0.5 = 1.125.
    #[test]
    fn clipped_value_loss_hand_values() {
        let dev = Device::Cpu;
        let v = Tensor::new(&[1.0f32, 3.0], &dev).unwrap();
        let old = Tensor::new(&[0.0f32, 0.0], &dev).unwrap();
        let r = Tensor::new(&[2.0f32, 2.0], &dev).unwrap();
        let l = value_loss(&v, &old, &r, Some(0.5))
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_relative_eq!(l, 1.125, epsilon = 1e-6);
        let l = value_loss(&v, &old, &r, None)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_relative_eq!(l, 0.5, epsilon = 1e-6);
    }
}
