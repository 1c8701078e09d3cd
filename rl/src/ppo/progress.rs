//! Small helpers of the training loop: the progress bar, [`explained_variance`] of the
//! rollout's value estimates, and the checks that stop a run (non-finite metrics, env buffers
//! of the wrong length).

use crate::error::{Result, RlError};
use crate::metrics::UpdateMetrics;

/// Errors with [`RlError::Diverged`] if a loss or the gradient norm of `m` is not finite.
pub(super) fn check_finite_metrics(m: &UpdateMetrics) -> Result<()> {
    for (what, x) in [
        ("policy_loss", m.policy_loss),
        ("value_loss", m.value_loss),
        ("entropy", m.entropy),
        ("approx_kl", m.approx_kl),
        ("grad_norm", m.grad_norm),
    ] {
        if !x.is_finite() {
            return Err(RlError::Diverged {
                update: m.update,
                what: format!("{what} = {x}"),
            });
        }
    }
    Ok(())
}

/// Errors with [`RlError::ShapeMismatch`] unless the env gave `want` `what` values (`got`).
pub(super) fn check_len(what: &str, got: usize, want: usize) -> Result<()> {
    if got == want {
        Ok(())
    } else {
        Err(RlError::ShapeMismatch(format!(
            "env returned {got} {what} values, expected {want}"
        )))
    }
}

/// `1 - Var(y - y_pred) / Var(y)`; `None` if `Var(y) = 0` or `y` is empty.
pub fn explained_variance(y_pred: &[f32], y: &[f32]) -> Option<f64> {
    let n = y.len() as f64;
    let var = |v: &mut dyn Iterator<Item = f64>| {
        let xs: Vec<f64> = v.collect();
        let m = xs.iter().sum::<f64>() / n;
        xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n
    };
    let vy = var(&mut y.iter().map(|&v| v as f64));
    let vr = var(&mut y.iter().zip(y_pred).map(|(&a, &b)| a as f64 - b as f64));
    if vy == 0.0 || !vy.is_finite() {
        None
    } else {
        Some(1.0 - vr / vy)
    }
}

/// The run's progress bar on stderr (hidden unless `enabled`), at `pos` of `total` steps.
pub(super) fn progress_bar(enabled: bool, total: u64, pos: u64) -> indicatif::ProgressBar {
    if !enabled {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::with_draw_target(
        Some(total),
        indicatif::ProgressDrawTarget::stderr(),
    );
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "{elapsed_precise} [{bar:30}] {pos}/{len} steps ({per_sec}, ETA {eta}) {msg}",
    ) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_position(pos);
    bar
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explained_variance_hand_values() {
        let y = [1.0, 2.0, 3.0];
        assert_eq!(explained_variance(&y, &y), Some(1.0));
        // Predicting the mean explains nothing.
        assert_eq!(explained_variance(&[2.0, 2.0, 2.0], &y), Some(0.0));
        // Var(y) = 8, Var(y - pred) = 2 (neither sum of squares a multiple of n = 3)
        let ev = explained_variance(&[0.0, 0.0, 3.0], &[0.0, 0.0, 6.0]).unwrap();
        assert!((ev - 0.75).abs() < 1e-12, "{ev}");
        assert_eq!(explained_variance(&[0.0, 0.0], &[5.0, 5.0]), None);
        assert_eq!(explained_variance(&[], &[]), None);
    }
}
