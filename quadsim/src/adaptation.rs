//! Online thrust-scale adaptation in the low-level controller: the flight stack learns how
//! much acceleration a unit of commanded thrust really buys and rescales its commands, as a
//! real flight controller's hover-thrust estimator does. Off by default.
//!
//! The rate controller maps a mass-normalized thrust `c` (m/s^2) to rotor speeds with the
//! **model**'s mass `m` and thrust coefficient `c_l` ([`crate::perturb`]). On a plant with mass
//! `s_m m` and coefficient `s_cl c_l` the same rotor speeds give `k = s_cl / s_m` times the
//! acceleration the model predicts, so a heavier or weaker robot falls short of every command.
//! The estimator measures `k` in flight and divides the command by its estimate `k_hat`:
//!
//! ```text
//! over one policy step of n physics ticks (length T = n dt):
//!   a_meas = (v(T) - v(0)) / T                      mean acceleration (world, m/s^2): what a
//!                                                   noise-free accelerometer averaged over the
//!                                                   step reads, plus gravity
//!   t_pred = mean over ticks of R z_b c_l sum(Omega_i^2) / m     the model's thrust acceleration
//!                                                   at the rotor speeds reached (telemetry)
//!   o_pred = mean over ticks of g + R f_res(v_b, Omega) / m      the model's other accelerations
//!   k_obs  = (a_meas - o_pred) . t_pred / |t_pred|^2             least squares for k
//!   k_hat <- k_hat + (1 - exp(-T / tau)) (k_obs - k_hat),  clamped to scale_range
//!            (only while |t_pred| >= min_thrust, so free fall teaches nothing)
//! the controller then receives c / k_hat instead of c.
//! ```
//!
//! So with `k_hat = k` the plant's thrust acceleration is the commanded `c` again, and the TWR
//! knob keeps its physical meaning (the thrust clamp `c <= twr g` applies to the acceleration
//! the robot reaches) up to what the motors can give: a weaker plant still saturates sooner.
//! What it cannot learn: an error in the drag model (it enters `o_pred` and biases `k_obs` by
//! its component along the thrust axis), inertia, motor lag or latency. `k_hat` starts at 1
//! every episode.
//!
//! **The reference drag.** `o_pred` uses the residual in
//! [`ThrustAdaptation::reference_residual`] when it is set, the airframe's otherwise. A
//! policy trained with the adaptation on and the plant's drag randomized learns to fly a
//! robot whose drag along the thrust axis the estimator pulls back to the *training*
//! airframe's: with the estimator's drag taken from a newly described airframe instead, the
//! same robot stops being pulled back and flies worse described than unmodelled (measured:
//! `racing/assets/robust` with the residual off crashed at TWR 1.6-2.49 described, raced every
//! point unmodelled; RESULTS.md "Your own airframe"). So the reference belongs to the policy:
//! `train` records the training airframe's residual in the run's `env.toml`.

use crate::error::{check_finite, check_positive, invalid, prefix, Result};
use crate::residual::ResidualCoeffs;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Thrust-scale adaptation settings (`EnvConfig::thrust_adaptation`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ThrustAdaptation {
    /// Switch. Default false (commands pass unchanged).
    pub enabled: bool,
    /// Time constant `tau` of the estimate's low-pass filter (s). Default 0.1.
    pub time_constant: f64,
    /// Smallest predicted thrust acceleration `|t_pred|` at which a step updates the estimate
    /// (m/s^2). Default 2.
    pub min_thrust: f64,
    /// Range the estimate is clamped to. Default [0.5, 2].
    pub scale_range: [f64; 2],
    /// The residual aerodynamics `o_pred` predicts with (see the module docs, "The reference
    /// drag"). Default (absent): the airframe's (`params.residual`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reference_residual: Option<ResidualCoeffs>,
}

impl Default for ThrustAdaptation {
    fn default() -> Self {
        Self {
            enabled: false,
            time_constant: 0.1,
            min_thrust: 2.0,
            scale_range: [0.5, 2.0],
            reference_residual: None,
        }
    }
}

impl ThrustAdaptation {
    /// Finite, positive time constant and range, `0 < lo <= 1 <= hi`.
    pub fn validate(&self) -> Result<()> {
        check_positive("thrust_adaptation.time_constant", self.time_constant)?;
        check_finite("thrust_adaptation.min_thrust", self.min_thrust)?;
        if self.min_thrust < 0.0 {
            return Err(invalid(
                "thrust_adaptation.min_thrust",
                format!("must be >= 0, got {}", self.min_thrust),
            ));
        }
        let [lo, hi] = self.scale_range;
        check_finite("thrust_adaptation.scale_range[0]", lo)?;
        check_finite("thrust_adaptation.scale_range[1]", hi)?;
        if !(lo > 0.0 && lo <= 1.0 && hi >= 1.0) {
            return Err(invalid(
                "thrust_adaptation.scale_range",
                format!("need 0 < lo <= 1 <= hi, got [{lo}, {hi}]"),
            ));
        }
        if let Some(r) = &self.reference_residual {
            r.validate()
                .map_err(|e| prefix(e, "thrust_adaptation.reference_residual."))?;
        }
        Ok(())
    }

    /// One update of the estimate `k_hat` from a policy step of length `step_time` (s) with
    /// mean measured acceleration `a_meas` and the model's mean thrust and other accelerations
    /// `t_pred`, `o_pred` (world frame, m/s^2). See the module docs.
    pub fn update(
        &self,
        k_hat: f64,
        step_time: f64,
        a_meas: &Vector3<f64>,
        t_pred: &Vector3<f64>,
        o_pred: &Vector3<f64>,
    ) -> f64 {
        let t2 = t_pred.norm_squared();
        let enough = t2.sqrt() >= self.min_thrust.max(1e-9);
        if !enough {
            return k_hat;
        }
        let k_obs = (a_meas - o_pred).dot(t_pred) / t2;
        if !k_obs.is_finite() {
            return k_hat;
        }
        let alpha = 1.0 - (-step_time / self.time_constant).exp();
        (k_hat + alpha * (k_obs - k_hat)).clamp(self.scale_range[0], self.scale_range[1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn on() -> ThrustAdaptation {
        ThrustAdaptation {
            enabled: true,
            ..Default::default()
        }
    }

    #[test]
    fn one_update_moves_by_the_filter_gain_toward_the_observed_scale() {
        let a = on();
        let g = Vector3::new(0.0, 0.0, -9.81);
        let t = Vector3::new(3.0, 0.0, 12.0);
        // the plant gives 0.9 of the predicted thrust acceleration, no other error
        let meas = g + 0.9 * t;
        let k = a.update(1.0, 0.02, &meas, &t, &g);
        let alpha = 1.0 - (-0.2f64).exp();
        assert_relative_eq!(k, 1.0 + alpha * (0.9 - 1.0), epsilon = 1e-12);
    }

    #[test]
    fn repeated_updates_converge_to_the_plants_scale_and_respect_the_clamp() {
        let a = on();
        let g = Vector3::new(0.0, 0.0, -9.81);
        let t = Vector3::new(0.0, -5.0, 15.0);
        let mut k = 1.0;
        for _ in 0..200 {
            k = a.update(k, 0.02, &(g + 1.1 / 0.9 * t), &t, &g);
        }
        assert_relative_eq!(k, 1.1 / 0.9, epsilon = 1e-9);
        for _ in 0..200 {
            k = a.update(k, 0.02, &(g + 5.0 * t), &t, &g);
        }
        assert_eq!(k, 2.0);
    }

    #[test]
    fn too_little_thrust_or_non_finite_input_leaves_the_estimate() {
        let a = on();
        let g = Vector3::new(0.0, 0.0, -9.81);
        let small = Vector3::new(0.0, 0.0, 1.0);
        assert_eq!(a.update(0.8, 0.02, &(g + small), &small, &g), 0.8);
        let t = Vector3::new(0.0, 0.0, 10.0);
        let nan = Vector3::new(f64::NAN, 0.0, 0.0);
        assert_eq!(a.update(0.8, 0.02, &nan, &t, &g), 0.8);
    }

    #[test]
    fn bad_settings_name_their_field() {
        for (cfg, field) in [
            (
                ThrustAdaptation {
                    time_constant: 0.0,
                    ..on()
                },
                "time_constant",
            ),
            (
                ThrustAdaptation {
                    min_thrust: -1.0,
                    ..on()
                },
                "min_thrust",
            ),
            (
                ThrustAdaptation {
                    scale_range: [1.2, 2.0],
                    ..on()
                },
                "scale_range",
            ),
            (
                ThrustAdaptation {
                    scale_range: [0.5, f64::INFINITY],
                    ..on()
                },
                "scale_range",
            ),
        ] {
            let e = cfg.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        }
    }
}
