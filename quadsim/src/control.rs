//! Low-level body-rate controller and control allocation (docs/DESIGN.md section 3).
//!
//! Input: mass-normalized collective thrust `c` (m/s^2) and body-rate set-point
//! `omega_ref` (rad/s). Run at the physics rate:
//!
//! 1. saturate: `c` to `[0, c_max]`, `omega_ref` to `+-body_rate_max`;
//! 2. torque `tau = J K (omega_ref - omega) + omega x J omega` (N m), `K = diag(rate_gains)`;
//! 3. allocation: per-motor thrusts `f = A^-1 [m c, tau_x, tau_y, tau_z]` with the
//!    allocation matrix `A` of [`allocation_matrix`], each clamped to `[0, motor_thrust_max]`;
//! 4. motor speed commands `Omega_cmd,i = sqrt(f_i / c_l)` clamped to `[omega_min, omega_max]`.
//!
//! Source: flightmare `lowlevel_controller_simple`, agile_flight.

/// The allocation matrix belongs to the airframe ([`QuadParams`]); re-exported here beside
/// the controller that inverts it.
pub use crate::params::allocation_matrix;
use crate::params::QuadParams;
use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};

/// The body-rate controller with its allocation, precomputed from [`QuadParams`].
#[derive(Clone, Debug)]
pub struct RateController {
    inertia: Vector3<f64>,
    j_k: Vector3<f64>,
    alloc_inv: Matrix4<f64>,
    mass: f64,
    c_max: f64,
    rate_max: Vector3<f64>,
    f_max: f64,
    inv_cl: f64,
    omega_min: f64,
    omega_max: f64,
}

impl RateController {
    /// Builds the controller. `params` must be valid (see [`QuadParams::validate`]); a
    /// singular allocation falls back to the identity (cannot happen after `validate`).
    pub fn new(params: &QuadParams) -> Self {
        let j = Vector3::from(params.inertia);
        let k = Vector3::from(params.rate_gains);
        Self {
            inertia: j,
            j_k: j.component_mul(&k),
            alloc_inv: allocation_matrix(params)
                .try_inverse()
                .unwrap_or_else(Matrix4::identity),
            mass: params.mass,
            c_max: params.c_max(),
            rate_max: Vector3::from(params.body_rate_max),
            f_max: params.motor_thrust_max,
            inv_cl: 1.0 / params.thrust_coeff,
            omega_min: params.motor_omega_min,
            omega_max: params.motor_omega_max,
        }
    }

    /// Maximum mass-normalized thrust `c_max` (m/s^2) this controller accepts.
    pub fn c_max(&self) -> f64 {
        self.c_max
    }

    /// Body-rate limits (rad/s).
    pub fn rate_max(&self) -> Vector3<f64> {
        self.rate_max
    }

    /// Motor speed commands (rad/s) for thrust `c` (m/s^2), set-point `omega_ref` and
    /// measured body rates `omega_body` (rad/s). See the module docs for the law.
    #[inline(always)]
    pub fn motor_commands(
        &self,
        c: f64,
        omega_ref: &Vector3<f64>,
        omega_body: &Vector3<f64>,
    ) -> Vector4<f64> {
        let c = c.clamp(0.0, self.c_max);
        let w_ref = omega_ref.sup(&(-self.rate_max)).inf(&self.rate_max);
        let jw = self.inertia.component_mul(omega_body);
        let tau = self.j_k.component_mul(&(w_ref - omega_body)) + omega_body.cross(&jw);
        let f = self.alloc_inv * Vector4::new(self.mass * c, tau.x, tau.y, tau.z);
        f.map(|fi| {
            (fi.clamp(0.0, self.f_max) * self.inv_cl)
                .sqrt()
                .clamp(self.omega_min, self.omega_max)
        })
    }
}

/// Diagonal inertia as a matrix (kg m^2), helper for tests and docs.
pub fn inertia_matrix(p: &QuadParams) -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::from(p.inertia))
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn hover_command_gives_equal_hover_speeds() {
        let p = QuadParams::default();
        let c = RateController::new(&p);
        let cmd = c.motor_commands(p.gravity, &Vector3::zeros(), &Vector3::zeros());
        for i in 0..4 {
            assert_relative_eq!(cmd[i], p.hover_motor_speed(), epsilon = 1e-9);
        }
    }

    #[test]
    fn allocation_round_trip_and_signs() {
        let p = QuadParams::default();
        let a = allocation_matrix(&p);
        // motors 1 (front right) and 3 (rear right) faster -> roll right = negative tau_x
        let f = Vector4::new(2.0, 1.0, 2.0, 1.0);
        let w = a * f;
        assert_relative_eq!(w[0], 6.0);
        assert_relative_eq!(w[1], -0.2, epsilon = 1e-12); // -0.1*2 + 0.1*1 - 0.1*2 + 0.1*1
        let back = a.try_inverse().unwrap() * w;
        assert_relative_eq!(back, f, epsilon = 1e-9);
    }

    #[test]
    fn saturates_thrust_and_rates() {
        let p = QuadParams::default();
        let c = RateController::new(&p);
        let cmd = c.motor_commands(1e6, &Vector3::zeros(), &Vector3::zeros());
        for i in 0..4 {
            assert!(cmd[i] <= p.motor_omega_max + 1e-9);
        }
        let lo = c.motor_commands(-5.0, &Vector3::zeros(), &Vector3::zeros());
        for i in 0..4 {
            assert_relative_eq!(lo[i], p.motor_omega_min);
        }
        // a huge rate set-point is clamped to the limit: same command as the limit itself
        let a = c.motor_commands(9.81, &Vector3::new(100.0, 0.0, 0.0), &Vector3::zeros());
        let b = c.motor_commands(9.81, &Vector3::new(10.0, 0.0, 0.0), &Vector3::zeros());
        assert_relative_eq!(a, b, epsilon = 1e-12);
    }
}
