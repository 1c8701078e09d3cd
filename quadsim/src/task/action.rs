//! From the policy's action to the controller's command (docs/DESIGN.md section 5 "Action"):
//! the affine map of `a` in `[-1, 1]^4` to thrust and body rates, the user's thrust clamp
//! ([`crate::ThrustLimitMode`]), and the command latency pipeline ([`crate::perturb`]).

use super::state::Command;
use super::RaceEnv;
use nalgebra::Vector3;

/// One action mapped to physical units.
#[derive(Clone, Copy, Debug)]
pub(super) struct MappedAction {
    /// The action, clipped to `[-1, 1]`, NaN read as 0.
    pub(super) a: [f32; 4],
    /// Requested thrust `c_req = (a0 + 1) / 2 c_act` (m/s^2; `(a0 + 1) / 2 c_twr` when the
    /// limit mode scales). `c_act` is [`crate::EnvConfig::thrust_action_scale`], the
    /// airframe's `c_max` unless the policy's config records another.
    pub(super) c_req: f64,
    /// The user's thrust limit `c_twr = min(twr g, c_max)` (m/s^2).
    pub(super) c_twr: f64,
    /// Applied thrust: `min(c_req, c_twr)` with a clamping limit mode, else `c_req` (m/s^2).
    pub(super) c_app: f64,
    /// Body-rate set-point `(a1, a2, a3) * body_rate_max` (rad/s).
    pub(super) w_ref: Vector3<f64>,
}

impl RaceEnv {
    /// Maps `action` to thrust and body rates under the conditioning in effect.
    pub(super) fn map_action(&self, action: &[f32; 4]) -> MappedAction {
        let sh = &self.sh;
        let cfg = &sh.cfg;
        let a = action.map(|x| if x.is_nan() { 0.0 } else { x.clamp(-1.0, 1.0) });
        let c_twr = (self.cond.twr * cfg.params.gravity).min(self.c_ceiling);
        let c_top = if cfg.thrust_limit.scales() {
            c_twr
        } else {
            sh.c_act
        };
        let c_req = (a[0] as f64 + 1.0) * 0.5 * c_top;
        let rate_max = self.quad.controller().rate_max();
        let w_ref = Vector3::new(
            a[1] as f64 * rate_max.x,
            a[2] as f64 * rate_max.y,
            a[3] as f64 * rate_max.z,
        );
        let c_app = if cfg.thrust_limit.clamps() {
            c_req.min(c_twr)
        } else {
            c_req
        };
        MappedAction {
            a,
            c_req,
            c_twr,
            c_app,
            w_ref,
        }
    }

    /// Commands kept for the latency pipeline: the oldest one still needed is
    /// `ceil(latency / substeps)` policy steps old.
    pub(super) fn command_capacity(&self) -> usize {
        self.latency / self.sh.substeps + 2
    }

    /// Queues this policy step's command when there is a latency (no-op without).
    pub(super) fn queue_command(&mut self, m: &MappedAction) {
        if self.latency > 0 {
            self.commands.push_back(Command {
                c: m.c_app,
                omega_ref: m.w_ref,
            });
            // the queue holds `command_capacity` commands from the episode's start on
            // (`begin_episode`; `restore` checks it), so one in means one out
            self.commands.pop_front();
        }
    }

    /// Integrates physics tick `j` of this policy step with the command due then: this
    /// step's command without latency, otherwise the one issued `age` policy steps ago.
    pub(super) fn integrate_tick(&mut self, j: usize, m: &MappedAction) {
        let sh = &self.sh;
        // thrust adaptation: the controller gets c / k_hat (k_hat = 1 when off)
        let k = self.thrust_scale;
        if self.latency == 0 {
            self.quad
                .step_ctbr(&mut self.state, m.c_app / k, &m.w_ref, sh.dt);
        } else {
            // the command issued `age` policy steps ago is the one due at tick j
            let age = if j >= self.latency {
                0
            } else {
                (self.latency - j).div_ceil(sh.substeps)
            };
            let cmd = self.commands[self.commands.len() - 1 - age];
            self.quad
                .step_ctbr(&mut self.state, cmd.c / k, &cmd.omega_ref, sh.dt);
        }
    }

    /// The model's thrust acceleration `R z_b c_l sum(Omega_i^2) / m` and its other
    /// accelerations (gravity and residual) at the current state, world frame (m/s^2): what
    /// the thrust adaptation predicts ([`crate::adaptation`]).
    pub(super) fn model_accelerations(&self) -> (Vector3<f64>, Vector3<f64>) {
        let model = &self.sh.model;
        let s = &self.state;
        let d = model.derivative(s, &s.motor_speeds);
        let t = crate::math::rotate(
            &s.q_world_body,
            &Vector3::new(0.0, 0.0, model.thrust(s) / model.params().mass),
        );
        (t, d.vel_world - t)
    }
}
