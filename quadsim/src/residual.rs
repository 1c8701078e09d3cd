//! Gray-box polynomial residual aerodynamics (docs/DESIGN.md section 3).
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
//! for this 0.8 kg platform (docs/DESIGN.md section 3).

use crate::error::{check_finite_slice, Result};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Coefficients of the residual polynomial, regressor order as in the module docs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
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

    /// Every coefficient equal to `x` (e.g. a set of factors for [`Self::scaled_by`]).
    pub fn filled(x: f64) -> Self {
        Self {
            fx: [x; 5],
            fy: [x; 5],
            fz: [x; 10],
            tx: [x; 3],
            ty: [x; 3],
            tz: [x; 3],
        }
    }

    /// Calls `f` on every coefficient, rows in the order `fx, fy, fz, tx, ty, tz`.
    pub fn for_each_mut(&mut self, mut f: impl FnMut(&mut f64)) {
        for row in [
            &mut self.fx[..],
            &mut self.fy[..],
            &mut self.fz[..],
            &mut self.tx[..],
            &mut self.ty[..],
            &mut self.tz[..],
        ] {
            row.iter_mut().for_each(&mut f);
        }
    }

    /// The coefficients multiplied elementwise by `factors`.
    pub fn scaled_by(&self, factors: &Self) -> Self {
        let mul = |a: &[f64], b: &[f64], out: &mut [f64]| {
            for ((o, x), s) in out.iter_mut().zip(a).zip(b) {
                *o = x * s;
            }
        };
        let mut r = *self;
        mul(&self.fx, &factors.fx, &mut r.fx);
        mul(&self.fy, &factors.fy, &mut r.fy);
        mul(&self.fz, &factors.fz, &mut r.fz);
        mul(&self.tx, &factors.tx, &mut r.tx);
        mul(&self.ty, &factors.ty, &mut r.ty);
        mul(&self.tz, &factors.tz, &mut r.tz);
        r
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

    /// Which regressor groups have a non-zero coefficient (precomputed once by
    /// [`crate::Quadrotor::new`] so that unused terms cost nothing).
    pub fn active_terms(&self) -> ResidualTerms {
        let nz = |c: &[f64]| c.iter().any(|x| *x != 0.0);
        let fz = &self.fz;
        ResidualTerms {
            any: *self != Self::zero(),
            fxy_nonlinear: nz(&self.fx[2..]) || nz(&self.fy[2..]),
            fz_vhor: fz[1] != 0.0 || fz[4] != 0.0 || fz[5] != 0.0 || fz[8] != 0.0,
            fz_other: fz[3] != 0.0 || fz[6] != 0.0 || fz[9] != 0.0,
            torque: nz(&self.tx) || nz(&self.ty) || nz(&self.tz),
        }
    }

    /// Residual force (N) and torque (N m) in the body frame for body velocity `vel_body`
    /// (m/s) and mean squared motor speed `m_mean` ((rad/s)^2).
    #[inline(always)]
    pub fn evaluate(&self, vel_body: &Vector3<f64>, m_mean: f64) -> (Vector3<f64>, Vector3<f64>) {
        self.evaluate_terms(&self.active_terms(), vel_body, m_mean)
    }

    /// [`Self::evaluate`] with precomputed [`ResidualTerms`]; skipped groups are exactly zero.
    #[inline(always)]
    pub fn evaluate_terms(
        &self,
        terms: &ResidualTerms,
        vel_body: &Vector3<f64>,
        m_mean: f64,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let (vx, vy, vz) = (vel_body.x, vel_body.y, vel_body.z);
        let vhor2 = vx * vx + vy * vy;
        let (cx, cy, c) = (&self.fx, &self.fy, &self.fz);
        // always-on part: constants, linear terms, vhor^2
        let mut fx = cx[0] + cx[1] * vx;
        let mut fy = cy[0] + cy[1] * vy;
        let mut fz = c[0] + c[2] * vz + c[7] * vhor2;
        if terms.fxy_nonlinear {
            fx += vx * (cx[2] * vx.abs() + cx[3] * m_mean + cx[4] * vx * vx);
            fy += vy * (cy[2] * vy.abs() + cy[3] * m_mean + cy[4] * vy * vy);
        }
        if terms.fz_vhor {
            let vhor = vhor2.sqrt();
            fz += c[1] * vhor + c[4] * vhor * vz + c[5] * vhor * m_mean + c[8] * vhor * vz * m_mean;
        }
        if terms.fz_other {
            fz += c[3] * m_mean + c[6] * vz * m_mean + c[9] * vz * vz * vz;
        }
        let torque = if terms.torque {
            Vector3::new(
                self.tx[0] + vy * (self.tx[1] + self.tx[2] * m_mean),
                self.ty[0] + vx * (self.ty[1] + self.ty[2] * m_mean),
                self.tz[0] + self.tz[1] * vx + self.tz[2] * vy,
            )
        } else {
            Vector3::zeros()
        };
        (Vector3::new(fx, fy, fz), torque)
    }
}

/// Flags of the non-zero regressor groups of a [`ResidualCoeffs`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ResidualTerms {
    /// Any coefficient non-zero.
    pub any: bool,
    /// `vx|vx|, vx m_mean, vx^3` (and the `vy` ones).
    pub fxy_nonlinear: bool,
    /// The `fz` terms with `vhor` (needs a square root).
    pub fz_vhor: bool,
    /// `m_mean, vz m_mean, vz^3` in `fz`.
    pub fz_other: bool,
    /// Any torque coefficient.
    pub torque: bool,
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
    fn term_skipping_matches_the_full_polynomial() {
        // all groups on: compare with the formula written out
        let mut r = ResidualCoeffs::zero();
        r.fx = [0.1, 0.2, 0.3, 0.4, 0.5];
        r.fy = [0.5, 0.4, 0.3, 0.2, 0.1];
        r.fz = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0];
        r.tx = [0.1, 0.2, 0.3];
        r.ty = [0.3, 0.2, 0.1];
        r.tz = [0.2, 0.1, 0.3];
        let (vx, vy, vz, m) = (1.5f64, -0.5f64, 2.0f64, 0.25f64);
        let vh = (vx * vx + vy * vy).sqrt();
        let (f, t) = r.evaluate(&Vector3::new(vx, vy, vz), m);
        let fx = 0.1 + 0.2 * vx + 0.3 * vx * vx.abs() + 0.4 * vx * m + 0.5 * vx.powi(3);
        let fy = 0.5 + 0.4 * vy + 0.3 * vy * vy.abs() + 0.2 * vy * m + 0.1 * vy.powi(3);
        let fz = 0.1
            + 0.2 * vh
            + 0.3 * vz
            + 0.4 * m
            + 0.5 * vh * vz
            + 0.6 * vh * m
            + 0.7 * vz * m
            + 0.8 * vh * vh
            + 0.9 * vh * vz * m
            + 1.0 * vz.powi(3);
        assert_relative_eq!(f, Vector3::new(fx, fy, fz), epsilon = 1e-12);
        let tq = Vector3::new(
            0.1 + 0.2 * vy + 0.3 * vy * m,
            0.3 + 0.2 * vx + 0.1 * vx * m,
            0.2 + 0.1 * vx + 0.3 * vy,
        );
        assert_relative_eq!(t, tq, epsilon = 1e-12);
        let d = ResidualCoeffs::default().active_terms();
        assert!(d.any && !d.fxy_nonlinear && !d.fz_vhor && !d.fz_other && !d.torque);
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
