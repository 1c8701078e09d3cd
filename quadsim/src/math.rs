//! The one rotation convention of this crate.
//!
//! Quaternions are Hamilton quaternions `q = (w, x, y, z)` (nalgebra's
//! [`Quaternion`] stores them as `(i, j, k, w)` internally; use `q.w`, `q.i`, ...).
//! `q_world_body` rotates body-frame vectors into the world frame:
//! `v_world = q_world_body ⊙ v_body = q (0, v_body) q*`. Frames: world z up (gravity along
//! -z), body x forward, y left, z up (thrust direction).
//!
//! ```
//! use ucnc_quadsim::math::{rotate, rotation_matrix, quat_from_yaw};
//! use nalgebra::Vector3;
//! use approx::assert_relative_eq;
//! // yaw +90 deg turns body x into world y
//! let q = quat_from_yaw(std::f64::consts::FRAC_PI_2);
//! assert_relative_eq!(rotate(&q, &Vector3::x()), Vector3::y(), epsilon = 1e-12);
//! assert_relative_eq!(rotation_matrix(&q) * Vector3::x(), Vector3::y(), epsilon = 1e-12);
//! ```

use nalgebra::{Matrix3, Quaternion, Vector3};

/// Rotates `v` by the (unit) quaternion `q`: `q ⊙ v`.
///
/// Uses `v + 2 w (u x v) + 2 u x (u x v)` with `u = (x, y, z)`; for a non-unit `q` the
/// result is scaled by `|q|^2`.
#[inline(always)]
pub fn rotate(q: &Quaternion<f64>, v: &Vector3<f64>) -> Vector3<f64> {
    let u = Vector3::new(q.i, q.j, q.k);
    let t = 2.0 * u.cross(v);
    v + q.w * t + u.cross(&t)
}

/// Rotates `v` by the inverse of the unit quaternion `q`: `q* ⊙ v` (world to body for
/// `q = q_world_body`).
#[inline(always)]
pub fn rotate_inv(q: &Quaternion<f64>, v: &Vector3<f64>) -> Vector3<f64> {
    let u = Vector3::new(-q.i, -q.j, -q.k);
    let t = 2.0 * u.cross(v);
    v + q.w * t + u.cross(&t)
}

/// Rotation matrix `R` of the unit quaternion `q`, so that `R v = q ⊙ v`.
/// For `q_world_body`, the columns of `R` are the body axes in world coordinates.
#[inline]
pub fn rotation_matrix(q: &Quaternion<f64>) -> Matrix3<f64> {
    let (w, x, y, z) = (q.w, q.i, q.j, q.k);
    Matrix3::new(
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    )
}

/// Time derivative of `q_world_body` for body rates `omega_body` (rad/s):
/// `q_dot = 1/2 q ⊗ (0, omega_body)` (paper eq. 1, second row).
#[inline(always)]
pub fn quat_derivative(q: &Quaternion<f64>, omega_body: &Vector3<f64>) -> Quaternion<f64> {
    let (w, x, y, z) = (q.w, q.i, q.j, q.k);
    let (p, r, s) = (omega_body.x, omega_body.y, omega_body.z);
    Quaternion::new(
        0.5 * (-x * p - y * r - z * s),
        0.5 * (w * p + y * s - z * r),
        0.5 * (w * r - x * s + z * p),
        0.5 * (w * s + x * r - y * p),
    )
}

/// Unit quaternion of a pure yaw (rotation about world z by `yaw` rad).
#[inline]
pub fn quat_from_yaw(yaw: f64) -> Quaternion<f64> {
    let (s, c) = (0.5 * yaw).sin_cos();
    Quaternion::new(c, 0.0, 0.0, s)
}

/// Unit quaternion of a rotation by `|axis_angle|` rad about `axis_angle`'s direction.
#[inline]
pub fn quat_from_axis_angle(axis_angle: &Vector3<f64>) -> Quaternion<f64> {
    let angle = axis_angle.norm();
    if angle < 1e-12 {
        return Quaternion::new(1.0, 0.0, 0.0, 0.0);
    }
    let a = axis_angle / angle;
    let (s, c) = (0.5 * angle).sin_cos();
    Quaternion::new(c, s * a.x, s * a.y, s * a.z)
}

/// Normalizes `q` in place (no-op guard for a zero quaternion: resets to identity).
#[inline(always)]
pub fn normalize(q: &mut Quaternion<f64>) {
    let n = q.norm();
    if n > 0.0 && n.is_finite() {
        *q *= 1.0 / n;
    } else {
        *q = Quaternion::new(1.0, 0.0, 0.0, 0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn rotate_matches_matrix_and_inverse() {
        let mut q = Quaternion::new(0.3, -0.5, 0.7, 0.2);
        normalize(&mut q);
        let v = Vector3::new(1.0, -2.0, 0.5);
        let r = rotation_matrix(&q);
        assert_relative_eq!(rotate(&q, &v), r * v, epsilon = 1e-12);
        assert_relative_eq!(rotate_inv(&q, &rotate(&q, &v)), v, epsilon = 1e-12);
        assert_relative_eq!(r.transpose() * r, Matrix3::identity(), epsilon = 1e-12);
        // agrees with nalgebra's own unit quaternion
        let uq = nalgebra::UnitQuaternion::from_quaternion(q);
        assert_relative_eq!(uq * v, rotate(&q, &v), epsilon = 1e-12);
    }

    #[test]
    fn quat_derivative_is_half_q_times_omega() {
        let q = quat_from_yaw(0.4);
        let w = Vector3::new(0.1, -0.3, 2.0);
        let expect = q * Quaternion::new(0.0, w.x, w.y, w.z) * 0.5;
        assert_relative_eq!(quat_derivative(&q, &w), expect, epsilon = 1e-12);
    }
}
