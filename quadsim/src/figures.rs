//! Airframe figures: a few numbers that say how an airframe flies, for a policy that takes
//! the airframe as an input (`observation.airframe = "on"`, [`crate::ObservationConfig`]).
//!
//! A correct description of the robot in `[params]` (mass, inertia, rotors, motors, drag) is
//! known to the flight stack: the rate controller maps thrust and torque with it, so mass and
//! thrust coefficient alone change nothing the policy sees below the thrust ceiling. What
//! still changes the flight is the ceiling itself, how fast the body turns and the motors
//! answer, and the drag. Those are the figures, in this order ([`AIRFRAME_FIGURES`] floats),
//! as RAPTOR (Eschmann et al. 2025) gives one policy many quadrotors through such numbers:
//!
//! | k | figure | unit of the quantity | defaults |
//! |---|---|---|---|
//! | 0 | `ln(c_max / g)`, the log of the maximum thrust-to-weight ratio | - | ln 4.55 = 1.515 |
//! | 1..4 | `ln(J_k / m)`, per body axis | m^2 | ln(0.0025 / 0.807) = -5.78, ln(0.0021 / 0.807) = -5.95, ln(0.0043 / 0.807) = -5.23 |
//! | 4 | `ln(k_mot)`, the motor time constant | s | ln 0.033 = -3.41 |
//! | 5 | `kappa / 0.01`, yaw torque per newton of thrust | m | 2.2 |
//! | 6..9 | `f_res,k(V e_k, Omega_hover^2) / (m V)`, the residual force along body axis `k` at `V = 10 m/s` along it, per mass and speed | 1/s | -0.322, -0.347, -0.520 |
//!
//! The drag figures read the residual polynomial ([`crate::ResidualCoeffs`]) at one speed
//! and the hover rotor speed, so they are defined for any polynomial (another airframe's
//! quadratic terms included), not only for scaled copies of the default's. The residual
//! torques are left out. The logs make a 10 % heavier or lighter airframe the same step
//! either way; the policy's observation normalizer (running mean and deviation) scales them
//! further, so no reference airframe is needed.

use crate::params::QuadParams;
use nalgebra::Vector3;

/// Number of airframe figures ([`airframe_figures`]).
pub const AIRFRAME_FIGURES: usize = 9;

/// The speed at which the drag figures read the residual (m/s).
pub const DRAG_FIGURE_SPEED: f64 = 10.0;

/// The figures of airframe `p` (see the module docs), in order.
pub fn airframe_figures(p: &QuadParams) -> [f64; AIRFRAME_FIGURES] {
    let m = p.mass;
    let hover = p.hover_motor_speed();
    let drag = |k: usize| {
        let mut v = Vector3::zeros();
        v[k] = DRAG_FIGURE_SPEED;
        let (f, _) = p.residual.evaluate(&v, hover * hover);
        f[k] / (m * DRAG_FIGURE_SPEED)
    };
    [
        (p.c_max() / p.gravity).ln(),
        (p.inertia[0] / m).ln(),
        (p.inertia[1] / m).ln(),
        (p.inertia[2] / m).ln(),
        p.motor_time_constant.ln(),
        p.kappa / 0.01,
        drag(0),
        drag(1),
        drag(2),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn the_default_airframe_figures_by_hand() {
        let p = QuadParams::default();
        let f = airframe_figures(&p);
        // c_max = 36 N / 0.807 kg = 44.61 m/s^2, over g = 9.81: 4.547
        assert_relative_eq!(f[0], (36.0 / 0.807 / 9.81f64).ln(), epsilon = 1e-3);
        assert_relative_eq!(f[1], (p.inertia[0] / 0.807).ln(), epsilon = 1e-12);
        assert_relative_eq!(f[3], (p.inertia[2] / 0.807).ln(), epsilon = 1e-12);
        assert_relative_eq!(f[4], 0.033f64.ln(), epsilon = 1e-12);
        assert_relative_eq!(f[5], 2.2, epsilon = 1e-12);
        // linear drag only on x and y: -0.26 N s/m * 10 m/s / (0.807 kg * 10 m/s)
        assert_relative_eq!(f[6], -0.26 / 0.807, epsilon = 1e-12);
        assert_relative_eq!(f[7], -0.28 / 0.807, epsilon = 1e-12);
        // z: -0.42 vz, and the induced lift 0.01 vhor^2 is 0 with vhor = 0
        assert_relative_eq!(f[8], -0.42 / 0.807, epsilon = 1e-12);
    }

    #[test]
    fn a_heavier_airframe_moves_the_mass_figures_by_the_log_of_the_factor() {
        let p = QuadParams::default();
        let heavy = QuadParams {
            mass: p.mass * 1.1,
            ..p.clone()
        };
        let (a, b) = (airframe_figures(&p), airframe_figures(&heavy));
        let l = 1.1f64.ln();
        assert_relative_eq!(b[0], a[0] - l, epsilon = 1e-12);
        for k in 1..4 {
            assert_relative_eq!(b[k], a[k] - l, epsilon = 1e-12);
        }
        assert_eq!((a[4], a[5]), (b[4], b[5]));
        for k in 6..9 {
            assert_relative_eq!(b[k], a[k] / 1.1, epsilon = 1e-12);
        }
    }
}
