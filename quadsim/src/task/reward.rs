//! The reward of a policy step, paper eq. (3) ([`crate::RewardConfig`], docs/DESIGN.md
//! section 5 "Reward"): `r = r_prog + r_perc(zeta) - r_twr(zeta) - r_body_rate - r_crash`.
//!
//! * `r_prog = lambda1 (d_prev - d_now)`, distances to the next gate's center; the progress
//!   up to a gate's crossing point is paid when it is passed ([`RaceEnv::cross_gates`]), the
//!   rest at the end of the step.
//! * `r_perc = lambda2 exp(lambda3 delta^4) + perception_progress exp(lambda3 delta^4)
//!   max(0, progress_m)`, `delta` the heading error `delta_cam` (the angle between the camera
//!   axis and the direction to the next gate rotated by the user's viewing offset, defined in
//!   [`crate::conditioning`]) or its yaw part ([`RaceEnv::yaw_error`]) (or the mean of the two
//!   scores) as
//!   [`crate::RewardConfig::perception_angle`] says, `progress_m` the metres flown toward the
//!   next gate this step.
//! * `r_twr = max(lambda4 exp(lambda5 (c_req - c_twr) / c_act) - 1, 0)` when the thrust-limit
//!   mode penalizes.
//! * `r_crash` on termination; a non-finite reward is replaced by `-r_crash`.
//! * the sum times `(twr_mid / twr)^alpha` when
//!   [`crate::RewardConfig::twr_normalization`] `= alpha` is not 0.

use super::{EnvShared, RaceEnv, StepTally};
use crate::config::PerceptionAngle;
use crate::math::{quat_from_yaw, rotate};
use nalgebra::Vector3;

impl RaceEnv {
    /// Adds the end-of-step terms to the progress paid at gate passes so far (`tally`) and
    /// returns the step's reward; updates the progress reference distance and `delta_cam`.
    pub(super) fn finish_reward(
        &mut self,
        sh: &EnvShared,
        tally: &StepTally,
        c_req: f64,
        c_twr: f64,
        terminated: bool,
    ) -> f64 {
        let cfg = &sh.cfg;
        let rw = &cfg.reward;
        let mut reward = tally.reward;
        let mut progress_m = tally.progress_m;
        let d_now = (sh.gates[self.next_gate].center - self.state.pos_world).norm();
        if d_now.is_finite() {
            reward += rw.progress * (self.d_prev - d_now);
            progress_m += self.d_prev - d_now;
        }
        self.d_prev = d_now;
        self.heading_error = self.compute_heading_error();
        let score = |delta: f64| (rw.perception_exponent * delta.powi(4)).exp();
        let aim = match rw.perception_angle {
            PerceptionAngle::Camera => score(self.heading_error),
            PerceptionAngle::Yaw => score(self.yaw_error()),
            PerceptionAngle::Both => 0.5 * (score(self.heading_error) + score(self.yaw_error())),
        };
        reward += rw.perception * aim;
        if rw.perception_progress != 0.0 && progress_m.is_finite() {
            reward += rw.perception_progress * aim * progress_m.max(0.0);
        }
        if cfg.thrust_limit.penalizes() {
            reward -= (rw.twr_scale * (rw.twr_exponent * (c_req - c_twr) / sh.c_act).exp() - 1.0)
                .max(0.0);
        }
        if rw.body_rate != 0.0 {
            reward -= rw.body_rate * self.state.omega_body.norm_squared();
        }
        if terminated {
            reward -= rw.crash;
        }
        if !reward.is_finite() {
            reward = -rw.crash;
        }
        if rw.twr_normalization != 0.0 {
            let r = cfg.conditioning.twr_range;
            reward *= (0.5 * (r[0] + r[1]) / self.cond.twr).powf(rw.twr_normalization);
        }
        reward
    }

    /// The commanded viewing direction `w` (unit, world), or `None` at the gate center.
    fn viewing_direction(&self) -> Option<Vector3<f64>> {
        let to_gate = self.sh.gates[self.next_gate].center - self.state.pos_world;
        let n = to_gate.norm();
        if n.is_nan() || n <= 1e-9 {
            return None;
        }
        Some(rotate(
            &quat_from_yaw(self.cond.view_offset_deg.to_radians()),
            &(to_gate / n),
        ))
    }

    /// The angle `delta_cam` (rad) between the camera axis and the direction to the next
    /// gate rotated by the user's viewing offset (0 at the gate center).
    pub(super) fn compute_heading_error(&self) -> f64 {
        let Some(want) = self.viewing_direction() else {
            return 0.0;
        };
        let cam = rotate(&self.state.q_world_body, &self.sh.camera_axis_body);
        // atan2 keeps full precision near 0 and pi, where acos of the dot product does not
        cam.cross(&want).norm().atan2(cam.dot(&want))
    }

    /// The smallest heading error (rad) any yaw about the current thrust axis gives: with
    /// `z` the body `+z` axis (world frame), `|angle(a, z) - angle(w, z)|` for camera axis `a`
    /// and viewing direction `w` (for the default camera, perpendicular to `z`, it is
    /// `asin(|w . z|)`). The rest of [`Self::heading_error`] is the policy's choice of yaw;
    /// this part is the price of the thrust direction the flight needs. 0 at the gate center.
    pub fn heading_error_floor(&self) -> f64 {
        let Some(want) = self.viewing_direction() else {
            return 0.0;
        };
        let z = rotate(&self.state.q_world_body, &Vector3::z());
        let cam = rotate(&self.state.q_world_body, &self.sh.camera_axis_body);
        let angle = |u: &Vector3<f64>| u.cross(&z).norm().atan2(u.dot(&z));
        (angle(&cam) - angle(&want)).abs()
    }

    /// The viewing yaw the drone flies (rad, in `(-pi, pi]`): the angle about world `+z`
    /// (positive left) from the horizontal direction to the next gate's center to the
    /// horizontal projection of the camera axis. NaN when either is vertical (within 1e-9).
    /// A drone following the knob flies `view_yaw` close to the commanded offset.
    pub fn view_yaw(&self) -> f64 {
        let s = &self.state;
        let g = self.sh.gates[self.next_gate].center - s.pos_world;
        let c = rotate(&s.q_world_body, &self.sh.camera_axis_body);
        if g.x.hypot(g.y) < 1e-9 || c.x.hypot(c.y) < 1e-9 {
            return f64::NAN;
        }
        (g.x * c.y - g.y * c.x).atan2(g.x * c.x + g.y * c.y)
    }

    /// The horizontal part of the heading error (rad, in `[0, pi]`): `|view_yaw - psi|`
    /// wrapped to `[0, pi]`, `psi` the commanded offset; 0 where [`Self::view_yaw`] is NaN (the
    /// gate straight above or below, or the camera vertical: no yaw to follow).
    pub fn yaw_error(&self) -> f64 {
        let y = self.view_yaw();
        if y.is_nan() {
            return 0.0;
        }
        let e = (y - self.cond.view_offset_deg.to_radians()).rem_euclid(std::f64::consts::TAU);
        e.min(std::f64::consts::TAU - e)
    }
}
