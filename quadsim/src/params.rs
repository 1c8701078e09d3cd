//! Physical parameters of the quadrotor ([`QuadParams`]), loadable from TOML.
//!
//! Defaults are the paper's racing quadrotor (Table I: mass 0.807 kg, 36 N max thrust,
//! TWR 4.5, inertia diag(2.5, 2.1, 4.3) g m^2) completed with the public UZH-RPG model of
//! the same class (agile_flight `kingfisher.yaml`, flightmare), see docs/DESIGN.md section 3.
//!
//! Rotor order and spin directions (default, flightmare convention), body x forward,
//! y left, z up:
//!
//! | rotor | position (m) | position | yaw torque sign | spin seen from above |
//! |---|---|---|---|---|
//! | 1 | (+0.0775, -0.10, 0) | front right | +1 | clockwise |
//! | 2 | (-0.0775, +0.10, 0) | rear left | +1 | clockwise |
//! | 3 | (-0.0775, -0.10, 0) | rear right | -1 | counter-clockwise |
//! | 4 | (+0.0775, +0.10, 0) | front left | -1 | counter-clockwise |
//!
//! A rotor spinning clockwise seen from above produces a reaction torque `+c_d Omega^2`
//! about body +z.

use crate::error::{
    check_finite, check_finite_slice, check_non_negative, check_positive, check_range, from_toml,
    invalid, read_toml, validated, Result,
};
use crate::residual::ResidualCoeffs;
use nalgebra::Matrix4;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Largest `|z| = dt |lambda|` on the negative real axis for which classic RK4 is stable:
/// its amplification factor `R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24` has `|R(z)| <= 1` exactly
/// for `z` in `[-2.785, 0]` (Hairer and Wanner, *Solving ODEs II*, Sec. IV.2, Fig. 2.1).
pub const RK4_REAL_STABILITY: f64 = 2.785;

/// Smallest physics step (s) the simulator accepts. Below it the step count, not the physics,
/// decides the run time: 1e-5 s is 2,000 RK4 steps per 50 Hz policy step.
pub const MIN_PHYSICS_DT: f64 = 1e-5;

/// The key of the replay tool's initial state, which older parameter files carry as an
/// `[initial]` table (now [`crate::replay::InitialState`]).
const MOVED_INITIAL: &str = "initial";

/// Physical parameters of the quadrotor and its low-level controller.
///
/// Every field has a default (the paper's platform); a TOML file may override any subset.
/// Unknown fields are rejected, except `initial`: the replay tool's initial state lived here
/// before it moved to [`crate::replay::InitialState`]; a parameter, env or run-folder file
/// that still has an `[initial]` table loads, the table is ignored (the environment never
/// read it), and `quadsim-replay` reads it through [`crate::replay::ReplaySetup`].
///
/// ```
/// let p = ucnc_quadsim::QuadParams::from_toml_str("mass = 1.0").unwrap();
/// assert_eq!(p.mass, 1.0);
/// assert!(ucnc_quadsim::QuadParams::from_toml_str("mass = -1.0").is_err());
/// assert!(ucnc_quadsim::QuadParams::from_toml_str("mas = 1.0").is_err());
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, remote = "Self")]
pub struct QuadParams {
    /// Mass `m` (kg). Default 0.807 (paper Table I).
    pub mass: f64,
    /// Diagonal of the inertia `J` (kg m^2). Default (2.5e-3, 2.1e-3, 4.3e-3) (paper Table I).
    pub inertia: [f64; 3],
    /// Gravity magnitude `g` (m/s^2), acting along world -z. Default 9.81.
    pub gravity: f64,
    /// Rotor positions `r_P,i` in the body frame (m), order in the module docs.
    /// Default (+-0.0775, +-0.10, 0) "cross" (docs/DESIGN.md section 3).
    pub rotor_positions: [[f64; 3]; 4],
    /// Yaw reaction torque sign of each rotor (+1 or -1). Default (+1, +1, -1, -1).
    pub rotor_yaw_signs: [f64; 4],
    /// Thrust coefficient `c_l` (N/(rad/s)^2): `f_i = c_l Omega_i^2`.
    /// Default 1.148e-6 = 36 N / (4 * 2800^2) (docs/DESIGN.md section 3).
    pub thrust_coeff: f64,
    /// Yaw torque per newton of thrust `kappa` (m): `c_d = kappa c_l`. Default 0.022.
    pub kappa: f64,
    /// Motor time constant `k_mot` (s), first-order: `Omega_dot = (Omega_cmd - Omega) / k_mot`.
    /// Default 0.033 (kingfisher.yaml).
    pub motor_time_constant: f64,
    /// Minimum motor speed (rad/s). Default 150.
    pub motor_omega_min: f64,
    /// Maximum motor speed (rad/s). Default 2800.
    pub motor_omega_max: f64,
    /// Per-motor thrust clamp of the allocation (N), `[0, motor_thrust_max]`. Default 9.0
    /// (= c_l 2800^2; docs/DESIGN.md section 3).
    pub motor_thrust_max: f64,
    /// Body-rate limits of the action range (rad/s), roll, pitch, yaw. Default (10, 10, 4).
    pub body_rate_max: [f64; 3],
    /// Proportional gains `K` of the body-rate controller (1/s). Default (20, 20, 41).
    pub rate_gains: [f64; 3],
    /// Gray-box residual aerodynamics coefficients. Default: linear body drag + induced lift.
    pub residual: ResidualCoeffs,
}

impl<'de> Deserialize<'de> for QuadParams {
    /// The derived reader (unknown fields refused) after dropping a legacy `initial` table
    /// (see the type docs).
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let mut table = toml::Table::deserialize(d)?;
        table.remove(MOVED_INITIAL);
        QuadParams::deserialize(toml::Value::Table(table)).map_err(serde::de::Error::custom)
    }
}

impl Serialize for QuadParams {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        QuadParams::serialize(self, s)
    }
}

impl Default for QuadParams {
    fn default() -> Self {
        let (lx, ly) = (0.0775, 0.10);
        Self {
            mass: 0.807,
            inertia: [2.5e-3, 2.1e-3, 4.3e-3],
            gravity: 9.81,
            rotor_positions: [
                [lx, -ly, 0.0],
                [-lx, ly, 0.0],
                [-lx, -ly, 0.0],
                [lx, ly, 0.0],
            ],
            rotor_yaw_signs: [1.0, 1.0, -1.0, -1.0],
            thrust_coeff: 1.148e-6,
            kappa: 0.022,
            motor_time_constant: 0.033,
            motor_omega_min: 150.0,
            motor_omega_max: 2800.0,
            motor_thrust_max: 9.0,
            body_rate_max: [10.0, 10.0, 4.0],
            rate_gains: [20.0, 20.0, 41.0],
            residual: ResidualCoeffs::default(),
        }
    }
}

impl QuadParams {
    /// Parses TOML (any subset of fields) and validates.
    pub fn from_toml_str(s: &str) -> Result<Self> {
        validated(from_toml(s, None)?, Self::validate)
    }

    /// Reads a TOML file and validates.
    pub fn from_toml_file(path: impl AsRef<Path>) -> Result<Self> {
        validated(read_toml(path.as_ref())?, Self::validate)
    }

    /// Maximum collective thrust `4 * motor_thrust_max` capped by `4 c_l Omega_max^2` (N).
    pub fn max_total_thrust(&self) -> f64 {
        4.0 * self
            .motor_thrust_max
            .min(self.thrust_coeff * self.motor_omega_max * self.motor_omega_max)
    }

    /// Maximum mass-normalized collective thrust `c_max` (m/s^2); 44.6 for the defaults.
    pub fn c_max(&self) -> f64 {
        self.max_total_thrust() / self.mass
    }

    /// Maximum thrust-to-weight ratio `c_max / g`; 4.55 for the defaults.
    pub fn max_twr(&self) -> f64 {
        self.c_max() / self.gravity
    }

    /// Motor speed at which the four rotors carry the weight (rad/s): `sqrt(m g / (4 c_l))`.
    pub fn hover_motor_speed(&self) -> f64 {
        (self.mass * self.gravity / (4.0 * self.thrust_coeff)).sqrt()
    }

    /// Largest physics step (s) that the model integrates stably with RK4, halved as a margin:
    ///
    /// ```text
    /// dt_max = 1/2 min( 2.785 k_mot,            motor lag, lambda = -1 / k_mot
    ///                   2 / max_i K_i,           rate loop, controller sampled once per step
    ///                   2.785 m / max|d_lin| )   linear drag, lambda = -d_lin / m
    /// ```
    ///
    /// `2.785` is [`RK4_REAL_STABILITY`]. The rate-loop term: per axis the controller holds
    /// `omega_dot_cmd = K (omega_ref - omega)` over a step, and the sampled loop
    /// `e_{k+1} = (1 - dt K) e_k` (ideal motors) is stable for `dt K < 2`; with the motor lag in
    /// the loop the RK4-discretized linearization (`e' = a, a' = (-K e_k - a) / k_mot`) stays
    /// stable up to 0.074 s for the defaults (K = 41 1/s, k_mot = 0.033 s), above both bounds.
    /// `d_lin` are the residual's linear drag coefficients (`fx[1]`, `fy[1]`, `fz[2]`, N s/m).
    /// Defaults: `1/2 min(0.0919, 0.0488, 5.35) = 0.0244` s. Beyond the bound the state grows
    /// without limit (measured: `quadsim-replay --dt 0.1` on a hover command gave z = 31.8 m
    /// after 2 s instead of 1.90 m), so [`crate::EnvConfig::validate`] and
    /// [`crate::replay::replay`] refuse a larger step.
    pub fn max_stable_dt(&self) -> f64 {
        let k_max = self.rate_gains.iter().copied().fold(0.0, f64::max);
        let r = &self.residual;
        let d_lin = [r.fx[1], r.fy[1], r.fz[2]]
            .iter()
            .fold(0.0f64, |m, d| m.max(d.abs()));
        let mut dt = RK4_REAL_STABILITY * self.motor_time_constant;
        if k_max > 0.0 {
            dt = dt.min(2.0 / k_max);
        }
        if d_lin > 0.0 {
            dt = dt.min(RK4_REAL_STABILITY * self.mass / d_lin);
        }
        0.5 * dt
    }

    /// Errors unless `dt` (s, named `field` in the error) is in
    /// `[MIN_PHYSICS_DT, max_stable_dt()]` (see [`Self::max_stable_dt`]).
    pub fn check_dt(&self, field: &str, dt: f64) -> Result<()> {
        check_positive(field, dt)?;
        let max = self.max_stable_dt();
        if dt < MIN_PHYSICS_DT {
            return Err(invalid(
                field,
                format!("{dt} s is below the smallest physics step {MIN_PHYSICS_DT} s"),
            ));
        }
        if dt > max {
            return Err(invalid(
                field,
                format!(
                    "{dt} s is too large for RK4 with these parameters: at most {max:.3e} s \
                     (half the stability bound of the fastest mode: motor time constant {} s, \
                     max rate gain {} 1/s)",
                    self.motor_time_constant,
                    self.rate_gains.iter().copied().fold(0.0, f64::max)
                ),
            ));
        }
        Ok(())
    }

    /// Rejects non-physical values with an error naming the field.
    ///
    /// Beyond finiteness and sign, each quantity must lie in a range where a quadrotor model
    /// means something (a 1e-300 kg mass or a 1e-6 s motor gives NaN or 1e15 m states):
    /// mass `[1e-3, 1e3]` kg, inertia `[1e-9, 1e3]` kg m^2, gravity `[0, 100]` m/s^2, rotor
    /// positions within 10 m, motor time constant `[1e-4, 10]` s, motor speeds up to 1e5 rad/s,
    /// rate gains up to 1e4 1/s, body-rate limits up to 100 rad/s.
    pub fn validate(&self) -> Result<()> {
        check_range("mass", self.mass, 1e-3, 1e3)?;
        for (i, j) in self.inertia.iter().enumerate() {
            check_range(&format!("inertia[{i}]"), *j, 1e-9, 1e3)?;
        }
        check_range("gravity", self.gravity, 0.0, 100.0)?;
        for (i, r) in self.rotor_positions.iter().enumerate() {
            check_finite_slice(&format!("rotor_positions[{i}]"), r)?;
            for (k, x) in r.iter().enumerate() {
                check_range(&format!("rotor_positions[{i}][{k}]"), *x, -10.0, 10.0)?;
            }
        }
        for (i, s) in self.rotor_yaw_signs.iter().enumerate() {
            if *s != 1.0 && *s != -1.0 {
                return Err(invalid(
                    format!("rotor_yaw_signs[{i}]"),
                    format!("must be +1 or -1, got {s}"),
                ));
            }
        }
        check_positive("thrust_coeff", self.thrust_coeff)?;
        check_finite("kappa", self.kappa)?;
        check_positive("motor_time_constant", self.motor_time_constant)?;
        check_range("motor_time_constant", self.motor_time_constant, 1e-4, 10.0)?;
        check_non_negative("motor_omega_min", self.motor_omega_min)?;
        check_positive("motor_omega_max", self.motor_omega_max)?;
        check_range("motor_omega_max", self.motor_omega_max, 0.0, 1e5)?;
        if self.motor_omega_min > self.motor_omega_max {
            return Err(invalid(
                "motor_omega_min",
                format!(
                    "must be <= motor_omega_max ({}), got {}",
                    self.motor_omega_max, self.motor_omega_min
                ),
            ));
        }
        check_positive("motor_thrust_max", self.motor_thrust_max)?;
        for (i, w) in self.body_rate_max.iter().enumerate() {
            check_positive(&format!("body_rate_max[{i}]"), *w)?;
            check_range(&format!("body_rate_max[{i}]"), *w, 0.0, 100.0)?;
        }
        for (i, k) in self.rate_gains.iter().enumerate() {
            check_positive(&format!("rate_gains[{i}]"), *k)?;
            check_range(&format!("rate_gains[{i}]"), *k, 0.0, 1e4)?;
        }
        if self.max_total_thrust() <= self.mass * self.gravity {
            return Err(invalid(
                "motor_thrust_max",
                format!(
                    "maximum total thrust {:.3} N cannot lift the weight {:.3} N",
                    self.max_total_thrust(),
                    self.mass * self.gravity
                ),
            ));
        }
        // allocation must be invertible: checked by building it
        allocation_matrix(self).try_inverse().ok_or_else(|| {
            invalid(
                "rotor_positions",
                "rotor layout gives a singular allocation matrix",
            )
        })?;
        self.residual.validate()?;
        Ok(())
    }
}

/// Allocation matrix `A` (4x4) mapping per-motor thrusts `f` (N) to
/// `[collective thrust (N), tau_x, tau_y, tau_z (N m)]`:
/// rows `1`, `y_i`, `-x_i`, `kappa s_i` (rotor-arm torque `r_i x (0, 0, f_i)` plus yaw
/// reaction torque).
pub fn allocation_matrix(p: &QuadParams) -> Matrix4<f64> {
    let mut a = Matrix4::zeros();
    for i in 0..4 {
        let r = p.rotor_positions[i];
        a[(0, i)] = 1.0;
        a[(1, i)] = r[1];
        a[(2, i)] = -r[0];
        a[(3, i)] = p.kappa * p.rotor_yaw_signs[i];
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn defaults_match_paper_table_1() {
        let p = QuadParams::default();
        p.validate().unwrap();
        assert_relative_eq!(p.max_total_thrust(), 36.0, epsilon = 0.01);
        assert_relative_eq!(p.c_max(), 44.6, epsilon = 0.05);
        assert_relative_eq!(p.max_twr(), 4.55, epsilon = 0.01);
        // hover: 4 c_l W^2 = m g
        let w = p.hover_motor_speed();
        assert_relative_eq!(4.0 * p.thrust_coeff * w * w, 0.807 * 9.81, epsilon = 1e-9);
    }

    #[test]
    fn bad_values_are_rejected_with_field_name() {
        let cases = [
            ("mass = -1.0", "mass"),
            ("inertia = [0.0, 1e-3, 1e-3]", "inertia[0]"),
            ("motor_omega_min = 3000.0", "motor_omega_min"),
            ("thrust_coeff = nan", "thrust_coeff"),
            ("motor_time_constant = 0.0", "motor_time_constant"),
            (
                "rotor_yaw_signs = [1.0, 1.0, 1.0, 0.5]",
                "rotor_yaw_signs[3]",
            ),
            ("motor_thrust_max = 1.0", "motor_thrust_max"),
        ];
        for (src, field) in cases {
            let e = QuadParams::from_toml_str(src).unwrap_err();
            assert!(e.to_string().contains(field), "{src}: {e}");
        }
        let e = QuadParams::from_toml_str("masss = 1.0").unwrap_err();
        assert!(e.to_string().contains("masss"), "{e}");
    }

    /// The replay tool's `[initial]` table moved to `quadsim::replay`; parameter files that
    /// still carry it load (the table is ignored), other unknown fields are still refused.
    #[test]
    fn legacy_initial_table_is_ignored() {
        let p = QuadParams::from_toml_str("mass = 1.0\n[initial]\nvelocity = [1.0, 0.0, 0.0]\n")
            .unwrap();
        assert_eq!(p.mass, 1.0);
        assert!(!toml::to_string(&p).unwrap().contains("initial"));
        let e = QuadParams::from_toml_str("masss = 1.0\n[initial]\nvelocity = [1.0, 0.0, 0.0]\n")
            .unwrap_err();
        assert!(e.to_string().contains("masss"), "{e}");
    }

    #[test]
    fn toml_round_trip() {
        let p = QuadParams::default();
        let s = toml::to_string(&p).unwrap();
        assert_eq!(QuadParams::from_toml_str(&s).unwrap(), p);
    }
}
