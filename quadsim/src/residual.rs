//! Gray-box polynomial residual aerodynamics (DESIGN.md section 3).
//!
//! The residual force and torque act in the body frame and are polynomials in the body
//! velocity `v_B = (vx, vy, vz)` (m/s), `vhor = sqrt(vx^2 + vy^2)` and
//! `m_mean = mean_i(Omega_i^2)` ((rad/s)^2), following the UZH-RPG "rotor simple
//! augmentation" (agilicious; Sun et al. 2019; NeuroBEM):
//!
//! | output | regressors (coefficient order) |
//! |---|---|
//! | `fx` (N) | `1, vx, vx abs(vx), vx m_mean, vx^3` |
//! | `fy` (N) | `1, vy, vy abs(vy), vy m_mean, vy^3` |
//! | `fz` (N) | `1, vhor, vz, m_mean, vhor vz, vhor m_mean, vz m_mean, vhor^2, vhor vz m_mean, vz^3` |
//! | `tx` (N m) | `1, vy, vy m_mean` |
//! | `ty` (N m) | `1, vx, vx m_mean` |
//! | `tz` (N m) | `1, vx, vy` |
//!
//! All zero = no residual. The defaults are linear drag `-(0.26 vx, 0.28 vy, 0.42 vz)` N
//! and induced lift `+0.01 vhor^2` N on body z; zero torque. No published coefficients exist
//! for this 0.8 kg platform (DESIGN.md s3).

use crate::error::{check_finite_slice, Result};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Coefficients of the residual polynomial, regressor order as in the module docs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ResidualCoeffs {
    /// `fx` coefficients for `1, vx, vx|vx|, vx m_mean, vx^3`. Default `(0, -0.26, 0, 0, 0)`.
    pub fx: [f64; 5],
    /// `fy` coefficients for `1, vy, vy|vy|, vy m_mean, vy^3`. Default `(0, -0.28, 0, 0, 0)`.
    pub fy: [f64; 5],
    /// `fz` coefficients, 10 regressors. Default `vz: -0.42`, `vhor^2: +0.01`, rest 0.
    pub fz: [f64; 10],
    /// `tx` coefficients for `1, vy, vy m_mean`. Default 0.
    pub tx: [f64; 3],
    /// `ty` coefficients for `1, vx, vx m_mean`. Default 0.
    pub ty: [f64; 3],
    /// `tz` coefficients for `1, vx, vy`. Default 0.
    pub tz: [f64; 3],
}

impl Default for ResidualCoeffs {
    fn default() -> Self {
        let mut fz = [0.0; 10];
        fz[2] = -0.42;
        fz[7] = 0.01;
        Self {
            fx: [0.0, -0.26, 0.0, 0.0, 0.0],
            fy: [0.0, -0.28, 0.0, 0.0, 0.0],
            fz,
            tx: [0.0; 3],
            ty: [0.0; 3],
            tz: [0.0; 3],
        }
    }
}

impl ResidualCoeffs {
    /// All-zero coefficients (no residual).
    pub fn zero() -> Self {
        Self {
            fx: [0.0; 5],
            fy: [0.0; 5],
            fz: [0.0; 10],
            tx: [0.0; 3],
            ty: [0.0; 3],
            tz: [0.0; 3],
        }
    }

    /// Rejects NaN / infinite coefficients.
    pub fn validate(&self) -> Result<()> {
        check_finite_slice("residual.fx", &self.fx)?;
        check_finite_slice("residual.fy", &self.fy)?;
        check_finite_slice("residual.fz", &self.fz)?;
        check_finite_slice("residual.tx", &self.tx)?;
        check_finite_slice("residual.ty", &self.ty)?;
        check_finite_slice("residual.tz", &self.tz)?;
        Ok(())
    }

    /// Residual force (N) and torque (N m) in the body frame for body velocity `vel_body`
    /// (m/s) and mean squared motor speed `m_mean` ((rad/s)^2).
    #[inline(always)]
    pub fn evaluate(&self, vel_body: &Vector3<f64>, m_mean: f64) -> (Vector3<f64>, Vector3<f64>) {
        let (vx, vy, vz) = (vel_body.x, vel_body.y, vel_body.z);
        let vhor2 = vx * vx + vy * vy;
        let c = &self.fz;
        // the square root is only needed by the odd vhor regressors; skip it when unused
        let vhor = if c[1] != 0.0 || c[4] != 0.0 || c[5] != 0.0 || c[8] != 0.0 {
            vhor2.sqrt()
        } else {
            0.0
        };
        let c = &self.fx;
        let fx = c[0] + vx * (c[1] + c[2] * vx.abs() + c[3] * m_mean + c[4] * vx * vx);
        let c = &self.fy;
        let fy = c[0] + vy * (c[1] + c[2] * vy.abs() + c[3] * m_mean + c[4] * vy * vy);
        let c = &self.fz;
        let fz = c[0]
            + c[1] * vhor
            + c[2] * vz
            + c[3] * m_mean
            + c[4] * vhor * vz
            + c[5] * vhor * m_mean
            + c[6] * vz * m_mean
            + c[7] * vhor2
            + c[8] * vhor * vz * m_mean
            + c[9] * vz * vz * vz;
        let tx = self.tx[0] + vy * (self.tx[1] + self.tx[2] * m_mean);
        let ty = self.ty[0] + vx * (self.ty[1] + self.ty[2] * m_mean);
        let tz = self.tz[0] + self.tz[1] * vx + self.tz[2] * vy;
        (Vector3::new(fx, fy, fz), Vector3::new(tx, ty, tz))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn default_is_drag_plus_induced_lift() {
        let r = ResidualCoeffs::default();
        let (f, t) = r.evaluate(&Vector3::new(1.0, 2.0, 3.0), 1e6);
        // fx = -0.26, fy = -0.56, fz = -1.26 + 0.01 * 5
        assert_relative_eq!(f, Vector3::new(-0.26, -0.56, -1.26 + 0.05), epsilon = 1e-12);
        assert_eq!(t, Vector3::zeros());
    }

    #[test]
    fn each_regressor_in_place() {
        let mut r = ResidualCoeffs::zero();
        r.fz = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0];
        r.tz = [1.0, 2.0, 3.0];
        // vx=3, vy=4 -> vhor=5; vz=2; m=0.5
        let (f, t) = r.evaluate(&Vector3::new(3.0, 4.0, 2.0), 0.5);
        let expect = 1.0
            + 2.0 * 5.0
            + 3.0 * 2.0
            + 4.0 * 0.5
            + 5.0 * 10.0
            + 6.0 * 2.5
            + 7.0 * 1.0
            + 8.0 * 25.0
            + 9.0 * 5.0
            + 10.0 * 8.0;
        assert_relative_eq!(f.z, expect, epsilon = 1e-12);
        assert_relative_eq!(t.z, 1.0 + 6.0 + 12.0, epsilon = 1e-12);
        r.fx = [1.0, 1.0, 1.0, 1.0, 1.0];
        let (f, _) = r.evaluate(&Vector3::new(-2.0, 0.0, 0.0), 3.0);
        // 1 - 2 - 4 - 6 - 8
        assert_relative_eq!(f.x, -19.0, epsilon = 1e-12);
    }
}
