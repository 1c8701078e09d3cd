//! The reward of a policy step, paper eq. (3) ([`crate::RewardConfig`], docs/DESIGN.md
//! section 5 "Reward"): `r = r_prog + r_perc(zeta) - r_twr(zeta) - r_body_rate - r_crash`.
//!
//! * `r_prog = lambda1 (d_prev - d_now)`, distances to the next gate's center; the progress
//!   up to a gate's crossing point is paid when it is passed ([`RaceEnv::cross_gates`]), the
//!   rest at the end of the step.
//! * `r_perc = lambda2 exp(lambda3 delta_cam^4)`, `delta_cam` the angle between the camera
//!   axis and the direction to the next gate rotated by the user's viewing offset.
//! * `r_twr = max(lambda4 exp(lambda5 (c_req - c_twr) / c_max) - 1, 0)` when the thrust-limit
//!   mode penalizes.
//! * `r_crash` on termination; a non-finite reward is replaced by `-r_crash`.

use super::RaceEnv;
use crate::math::{quat_from_yaw, rotate};

impl RaceEnv {
    /// Adds the end-of-step terms to `reward` (the progress paid at gate passes so far) and
    /// returns the step's reward; updates the progress reference distance and `delta_cam`.
    pub(super) fn finish_reward(
        &mut self,
        mut reward: f64,
        c_req: f64,
        c_twr: f64,
        terminated: bool,
    ) -> f64 {
        let sh = self.sh.clone();
        let cfg = &sh.cfg;
        let rw = &cfg.reward;
        let d_now = (sh.gates[self.next_gate].center - self.state.pos_world).norm();
        if d_now.is_finite() {
            reward += rw.progress * (self.d_prev - d_now);
        }
        self.d_prev = d_now;
        self.heading_error = self.compute_heading_error();
        reward += rw.perception * (rw.perception_exponent * self.heading_error.powi(4)).exp();
        if cfg.thrust_limit.penalizes() {
            reward -= (rw.twr_scale * (rw.twr_exponent * (c_req - c_twr) / sh.c_max).exp() - 1.0)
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
        reward
    }

    /// The angle `delta_cam` (rad) between the camera axis and the direction to the next
    /// gate rotated by the user's viewing offset (0 at the gate center).
    pub(super) fn compute_heading_error(&self) -> f64 {
        let s = &self.state;
        let to_gate = self.sh.gates[self.next_gate].center - s.pos_world;
        let n = to_gate.norm();
        if n.is_nan() || n <= 1e-9 {
            return 0.0;
        }
        let want = rotate(
            &quat_from_yaw(self.cond.view_offset_deg.to_radians()),
            &(to_gate / n),
        );
        let cam = rotate(&s.q_world_body, &self.sh.camera_axis_body);
        cam.dot(&want).clamp(-1.0, 1.0).acos()
    }
}
