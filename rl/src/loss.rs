//! The PPO loss terms, as differentiable candle expressions, their closed-form gradients at
//! the networks' outputs, and the label interval of the imitation terms.

use candle_core::{Result, Tensor};

/// The Gaussian log-density and entropy live in one place, [`policies::distribution`];
/// re-exported here beside the other loss terms.
pub use policies::distribution::{
    gaussian_entropy, gaussian_log_prob, gaussian_log_prob_from_noise, HALF_LN_2PI,
};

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

/// The interval `[L, U]` one label `y` asks the mean to lie in: `[y, y]`, opened to infinity on
/// the side of a bound of `bounds` that `y` sits at. The imitation terms of distillation and
/// kickstarting measure the mean's distance from it: a label at the env's action clip asks
/// only for a mean beyond it.
pub(crate) fn label_bounds(y: f32, bounds: Option<[f32; 2]>) -> (f32, f32) {
    match bounds {
        None => (y, y),
        Some([lo, hi]) => (
            if y <= lo { f32::NEG_INFINITY } else { y },
            if y >= hi { f32::INFINITY } else { y },
        ),
    }
}

/// Errors ([`crate::RlError::InvalidConfig`] of `field`) unless `bounds`, where given, are
/// finite with `lo < hi`: the action bounds [`label_bounds`] takes.
pub(crate) fn check_action_bounds(
    field: &'static str,
    bounds: Option<[f32; 2]>,
) -> crate::error::Result<()> {
    match bounds {
        Some([lo, hi]) => crate::RlError::require(
            lo.is_finite() && hi.is_finite() && lo < hi,
            field,
            "finite with lo < hi",
            format_args!("[{lo}, {hi}]"),
        ),
        None => Ok(()),
    }
}

/// One minibatch of rollout data as [`ppo_output_grads`] reads it.
///
/// # Shapes
/// `actions: (B, d)`, `old_logp, advantages, old_values, returns: (B,)`
#[derive(Clone, Copy, Debug)]
pub struct PpoTargets<'a> {
    /// Actions taken in the rollout.
    pub actions: &'a [f32],
    /// Their log-probability under the rollout's policy.
    pub old_logp: &'a [f32],
    /// Advantages (already normalized if the config asks for it).
    pub advantages: &'a [f32],
    /// The rollout's value estimates (for the clipped value loss).
    pub old_values: &'a [f32],
    /// Value targets.
    pub returns: &'a [f32],
}

/// The coefficients of PPO's loss.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PpoCoefs {
    /// Ratio clip `eps`.
    pub clip: f32,
    /// Value clip `c` (`None`: unclipped value loss).
    pub clip_vf: Option<f32>,
    /// Value-loss weight `c_v`.
    pub vf_coef: f32,
    /// Entropy weight `c_e`.
    pub ent_coef: f32,
}

/// Where [`ppo_output_grads`] writes the gradients at the network outputs.
///
/// # Shapes
/// `d_mean: (B, d)`, `d_log_std: (d,)` (shared log-std) or `(B, d)` (one per row),
/// `d_values: (B,)`
#[derive(Debug)]
pub struct PpoOutputGrads<'a> {
    /// `dL/dmu`.
    pub d_mean: &'a mut [f32],
    /// `dL/d ln sigma`.
    pub d_log_std: &'a mut [f32],
    /// `dL/dV`.
    pub d_values: &'a mut [f32],
}

/// The loss terms and statistics of one minibatch (from [`ppo_output_grads`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PpoTerms {
    /// Clipped surrogate loss `-mean min(r A, clip(r) A)`.
    pub policy_loss: f64,
    /// Value loss `0.5 mean (V - R)^2` (or its clipped form).
    pub value_loss: f64,
    /// Approximate KL `mean((r - 1) - ln r)` (Schulman's k3 estimator).
    pub approx_kl: f64,
    /// Fraction of samples with `|r - 1| > eps`.
    pub clip_fraction: f64,
}

/// The log-std a minibatch was drawn with.
///
/// # Shapes
/// `Shared: (d,)`, `PerRow: (B, d)`
#[derive(Clone, Copy, Debug)]
pub enum LogStd<'a> {
    /// One vector for every row (the usual PPO Gaussian).
    Shared(&'a [f32]),
    /// One vector per row (a log-std that depends on the conditioning).
    PerRow(&'a [f32]),
}

/// The gradients of PPO's loss at the network outputs, in closed form, for a minibatch of
/// size `B`: `L = -mean min(r A, clip(r) A) + c_v value_loss - c_e H` with the diagonal
/// Gaussian `ln p = -0.5 |z|^2 - sum ln sigma - 0.5 d ln(2 pi)`, `z = (a - mu) / sigma`,
/// `r = exp(ln p - ln p_old)`.
///
/// - `g_i = dL/d ln p_i = -A_i r_i / B` where the unclipped term is the minimum (see
///   [`clipped_surrogate`]), else 0;
/// - `dL/dmu_ij = g_i z_ij / sigma_j`;
/// - a shared log-std: `dL/d ln sigma_j = sum_i g_i (z_ij^2 - 1) - c_e`; one per row (`H` the
///   mean of the rows' entropies): `dL/d ln sigma_ij = g_i (z_ij^2 - 1) - c_e / B`;
/// - `dL/dV_i = c_v (V_i - R_i) / B`; with the value clip `c`, `0` where the clipped error
///   `V_old + clip(V - V_old, -c, c) - R` is the larger one (there `V` is outside the clip
///   interval and the clipped term does not depend on it).
///
/// The same function as the candle expressions above, differentiated by hand (checked against
/// candle's autograd in the tests) into `g`.
///
/// # Shapes
/// `mean: (B, d)`, `log_std` and `g.d_log_std` as [`LogStd`] says, `values: (B,)`; `t` and
/// `g` as their types say
///
/// # Panics
/// If the slices do not have the lengths of the shapes above.
pub fn ppo_output_grads(
    t: &PpoTargets<'_>,
    mean: &[f32],
    log_std: LogStd<'_>,
    values: &[f32],
    c: &PpoCoefs,
    g: PpoOutputGrads<'_>,
) -> PpoTerms {
    let PpoOutputGrads {
        d_mean,
        d_log_std,
        d_values,
    } = g;
    let bsz = t.old_logp.len();
    let (d, per_row) = match log_std {
        LogStd::Shared(ls) => (ls.len(), false),
        LogStd::PerRow(ls) => (ls.len() / bsz.max(1), true),
    };
    let ls_all = match log_std {
        LogStd::Shared(ls) | LogStd::PerRow(ls) => ls,
    };
    let ls_rows = if per_row { bsz } else { 1 };
    assert!(
        mean.len() == bsz * d
            && t.actions.len() == bsz * d
            && d_mean.len() == bsz * d
            && ls_all.len() == ls_rows * d
            && d_log_std.len() == ls_rows * d
            && [t.advantages.len(), t.old_values.len(), t.returns.len()]
                .iter()
                .chain([values.len(), d_values.len()].iter())
                .all(|&n| n == bsz),
        "ppo_output_grads: slice lengths do not match B = {bsz}, d = {d}"
    );
    let inv_b = 1.0 / bsz.max(1) as f32;
    // `1 / sigma` and `sum ln sigma + 0.5 d ln(2 pi)` of one log-std row.
    let fill = |ls: &[f32], inv: &mut [f32]| -> f32 {
        for (s, l) in inv.iter_mut().zip(ls) {
            *s = (-l).exp();
        }
        ls.iter().sum::<f32>() + d as f32 * HALF_LN_2PI as f32
    };
    let mut inv_sigma = vec![0f32; d];
    let mut log_norm = fill(&ls_all[..d], &mut inv_sigma);
    if per_row {
        d_log_std.iter_mut().for_each(|g| *g = -c.ent_coef * inv_b);
    } else {
        d_log_std.iter_mut().for_each(|g| *g = -c.ent_coef);
    }
    let (mut pg, mut vl, mut kl, mut clipped) = (0.0f64, 0.0f64, 0.0f64, 0usize);
    for i in 0..bsz {
        let row = i * d..(i + 1) * d;
        if per_row && i > 0 {
            log_norm = fill(&ls_all[row.clone()], &mut inv_sigma);
        }
        let mut q = 0.0f32;
        for ((z, &a), (&m, &is)) in d_mean[row.clone()]
            .iter_mut()
            .zip(&t.actions[row.clone()])
            .zip(mean[row.clone()].iter().zip(&inv_sigma))
        {
            *z = (a - m) * is; // holds z until the gradient replaces it
            q += *z * *z;
        }
        let log_ratio = -0.5 * q - log_norm - t.old_logp[i];
        let r = log_ratio.exp();
        let a = t.advantages[i];
        let unclipped_is_min = if a >= 0.0 {
            r <= 1.0 + c.clip
        } else {
            r >= 1.0 - c.clip
        };
        let rc = r.clamp(1.0 - c.clip, 1.0 + c.clip);
        pg -= (r * a).min(rc * a) as f64;
        kl += (r as f64 - 1.0) - log_ratio as f64;
        if (r - 1.0).abs() > c.clip {
            clipped += 1;
        }
        let g = if unclipped_is_min {
            -a * r * inv_b
        } else {
            0.0
        };
        let d_ls_row = if per_row { row.clone() } else { 0..d };
        for ((dm, gl), &is) in d_mean[row]
            .iter_mut()
            .zip(d_log_std[d_ls_row].iter_mut())
            .zip(&inv_sigma)
        {
            let z = *dm;
            *dm = g * z * is;
            *gl += g * (z * z - 1.0);
        }
        let err = values[i] - t.returns[i];
        let (sq, grad_err) = match c.clip_vf {
            None => (err * err, err),
            Some(cv) => {
                let v_old = t.old_values[i];
                let err_c = v_old + (values[i] - v_old).clamp(-cv, cv) - t.returns[i];
                if err * err >= err_c * err_c {
                    (err * err, err)
                } else {
                    (err_c * err_c, 0.0)
                }
            }
        };
        vl += sq as f64;
        d_values[i] = c.vf_coef * grad_err * inv_b;
    }
    let n = bsz.max(1) as f64;
    PpoTerms {
        policy_loss: pg / n,
        value_loss: 0.5 * vl / n,
        approx_kl: kl / n,
        clip_fraction: clipped as f64 / n,
    }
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

    fn rand_vec(rng: &mut rand_chacha::ChaCha8Rng, n: usize, s: f32) -> Vec<f32> {
        use rand::Rng;
        (0..n).map(|_| rng.gen_range(-s..s)).collect()
    }

    /// The closed-form output gradients equal candle's autograd through [`clipped_surrogate`],
    /// [`value_loss`] (with and without the value clip) and the entropy, and the loss terms
    /// equal the candle ones; for an action of 3 dimensions and of 17, with a shared log-std
    /// and with one per row (the entropy then the mean of the rows').
    #[test]
    fn output_grads_match_candle_autograd() {
        use rand::SeedableRng;
        let cases = [
            (3, None, false),
            (3, Some(0.3f32), false),
            (17, None, false),
            (3, None, true),
            (5, Some(0.3f32), true),
        ];
        for (d, clip_vf, per_row) in cases {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
            let bsz = 64;
            let mean = rand_vec(&mut rng, bsz * d, 1.0);
            let ls_rows = if per_row { bsz } else { 1 };
            let ls = rand_vec(&mut rng, ls_rows * d, 0.5);
            let ls_shape: Vec<usize> = if per_row { vec![bsz, d] } else { vec![d] };
            let act = rand_vec(&mut rng, bsz * d, 1.5);
            let old: Vec<f32> = if d == 3 {
                rand_vec(&mut rng, bsz, 1.0)
                    .iter()
                    .map(|v| v - 3.0)
                    .collect()
            } else {
                // near the current log-density, so that some ratios are clipped and some not
                let dev = Device::Cpu;
                let lp = gaussian_log_prob(
                    &Tensor::from_slice(&act, (bsz, d), &dev).unwrap(),
                    &Tensor::from_slice(&mean, (bsz, d), &dev).unwrap(),
                    &Tensor::from_slice(&ls, ls_shape.as_slice(), &dev).unwrap(),
                )
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
                let noise = rand_vec(&mut rng, bsz, 0.5);
                lp.iter().zip(&noise).map(|(l, n)| l + n).collect()
            };
            let adv = rand_vec(&mut rng, bsz, 2.0);
            let val = rand_vec(&mut rng, bsz, 1.0);
            let old_val = rand_vec(&mut rng, bsz, 1.0);
            let ret = rand_vec(&mut rng, bsz, 1.0);
            let c = PpoCoefs {
                clip: 0.2,
                clip_vf,
                vf_coef: 0.5,
                ent_coef: 0.01,
            };
            let t = PpoTargets {
                actions: &act,
                old_logp: &old,
                advantages: &adv,
                old_values: &old_val,
                returns: &ret,
            };
            let (mut dm, mut dls, mut dv) =
                (vec![0.0; bsz * d], vec![0.0; ls_rows * d], vec![0.0; bsz]);
            let grads = PpoOutputGrads {
                d_mean: &mut dm,
                d_log_std: &mut dls,
                d_values: &mut dv,
            };
            let log_std = if per_row {
                LogStd::PerRow(&ls)
            } else {
                LogStd::Shared(&ls)
            };
            let terms = ppo_output_grads(&t, &mean, log_std, &val, &c, grads);

            let dev = Device::Cpu;
            let mv = Var::from_slice(&mean, (bsz, d), &dev).unwrap();
            let lv = Var::from_slice(&ls, ls_shape.as_slice(), &dev).unwrap();
            let vv = Var::from_slice(&val, bsz, &dev).unwrap();
            let t1 = |x: &[f32]| Tensor::from_slice(x, x.len(), &dev).unwrap();
            let at = Tensor::from_slice(&act, (bsz, d), &dev).unwrap();
            let lp = gaussian_log_prob(&at, mv.as_tensor(), lv.as_tensor()).unwrap();
            let (pg, ratio) = clipped_surrogate(&lp, &t1(&old), &t1(&adv), 0.2).unwrap();
            let vl = value_loss(
                vv.as_tensor(),
                &t1(&old_val),
                &t1(&ret),
                clip_vf.map(f64::from),
            )
            .unwrap();
            let ent = gaussian_entropy(lv.as_tensor()).unwrap();
            let loss = ((&pg + (&vl * 0.5).unwrap()).unwrap() - (ent * 0.01).unwrap()).unwrap();
            assert_relative_eq!(
                pg.to_scalar::<f32>().unwrap() as f64,
                terms.policy_loss,
                epsilon = 1e-5
            );
            assert_relative_eq!(
                vl.to_scalar::<f32>().unwrap() as f64,
                terms.value_loss,
                epsilon = 1e-5
            );
            let r = ratio.to_vec1::<f32>().unwrap();
            let kl = r
                .iter()
                .map(|&x| (x as f64 - 1.0) - (x as f64).ln())
                .sum::<f64>()
                / bsz as f64;
            assert_relative_eq!(kl, terms.approx_kl, epsilon = 1e-5);
            let cf = r.iter().filter(|&&x| (x - 1.0).abs() > 0.2).count() as f64 / bsz as f64;
            assert_relative_eq!(cf, terms.clip_fraction);
            assert!(
                terms.clip_fraction > 0.0 && terms.clip_fraction < 1.0,
                "both branches hit"
            );
            let g = loss.backward().unwrap();
            let flat = |v: &Var| {
                g.get(v.as_tensor())
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            };
            for (p, q) in flat(&mv).iter().zip(&dm) {
                assert_relative_eq!(p, q, epsilon = 1e-5);
            }
            for (p, q) in flat(&lv).iter().zip(&dls) {
                assert_relative_eq!(p, q, epsilon = 1e-4);
            }
            let gv = flat(&vv);
            for (p, q) in gv.iter().zip(&dv) {
                assert_relative_eq!(p, q, epsilon = 1e-6);
            }
            if clip_vf.is_some() {
                assert!(dv.contains(&0.0), "some values clipped");
            }
        }
    }

    #[test]
    fn log_prob_matches_closed_form() {
        // 1-D standard normal at a = 1: -0.5 - 0.5 ln(2 pi) = -1.4189385.
        let dev = Device::Cpu;
        let log_prob = |a: f32, m: f32, ls: f32| {
            let a = Tensor::new(&[[a]], &dev).unwrap();
            let m = Tensor::new(&[[m]], &dev).unwrap();
            let ls = Tensor::new(&[ls], &dev).unwrap();
            gaussian_log_prob(&a, &m, &ls)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()[0]
        };
        assert_relative_eq!(log_prob(1.0, 0.0, 0.0), -1.418_938_5, epsilon = 1e-6);
        // sigma = e: z = (3 - 1) / e; ln p = -0.5 z^2 - 1 - 0.9189385.
        let lp = log_prob(3.0, 1.0, 1.0);
        let z = 2.0 / std::f32::consts::E;
        assert_relative_eq!(lp, -0.5 * z * z - 1.0 - 0.918_938_5, epsilon = 1e-6);
        assert_relative_eq!(
            gaussian_log_prob_from_noise(&[z], &[1.0]),
            lp,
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
