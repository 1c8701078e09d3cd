//! Rigid-body quadrotor dynamics (paper eq. 1) and the RK4 integrator.
//!
//! State (17): world position `p` (m), unit quaternion `q_world_body`, world velocity `v`
//! (m/s), body rates `omega` (rad/s), motor speeds `Omega` (rad/s). Dynamics:
//!
//! ```text
//! p_dot     = v
//! q_dot     = 1/2 q ⊗ (0, omega)
//! v_dot     = 1/m q ⊙ (f_prop + f_res) + g,              g = (0, 0, -9.81) m/s^2
//! omega_dot = J^-1 (tau_prop + tau_res - omega x J omega)
//! Omega_dot = (Omega_cmd - Omega) / k_mot
//! f_prop    = (0, 0, sum_i c_l Omega_i^2)                      (body frame, N)
//! tau_prop  = sum_i r_i x (0, 0, c_l Omega_i^2) + (0, 0, s_i kappa c_l Omega_i^2)
//! ```
//!
//! `f_res`, `tau_res` are the gray-box residual ([`crate::residual`]) evaluated at the body
//! velocity `q* ⊙ v` and `mean(Omega_i^2)`. Integration: classic RK4 with `Omega_cmd` held
//! over the step, then the quaternion is renormalized and motor speeds clamped to
//! `[omega_min, omega_max]`.

use crate::control::RateController;
use crate::error::Result;
use crate::math::{normalize, quat_derivative, rotate, rotate_inv};
use crate::params::QuadParams;
use crate::residual::{ResidualCoeffs, ResidualTerms};
use nalgebra::{Matrix3x4, Quaternion, Vector3, Vector4};

/// The 17-dimensional quadrotor state (also used for its time derivative).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct QuadState {
    /// World position `p` (m).
    pub pos_world: Vector3<f64>,
    /// World-from-body quaternion `q` (unit after every step).
    pub q_world_body: Quaternion<f64>,
    /// World velocity `v` (m/s).
    pub vel_world: Vector3<f64>,
    /// Body rates `omega` (rad/s).
    pub omega_body: Vector3<f64>,
    /// Motor speeds `Omega` (rad/s), rotor order of [`crate::params`].
    pub motor_speeds: Vector4<f64>,
}

impl QuadState {
    /// At rest at `pos_world` with identity attitude and motors at `motor_speed`.
    pub fn at_rest(pos_world: Vector3<f64>, motor_speed: f64) -> Self {
        Self {
            pos_world,
            q_world_body: Quaternion::new(1.0, 0.0, 0.0, 0.0),
            vel_world: Vector3::zeros(),
            omega_body: Vector3::zeros(),
            motor_speeds: Vector4::repeat(motor_speed),
        }
    }

    /// Body-frame velocity `q* ⊙ v` (m/s).
    pub fn vel_body(&self) -> Vector3<f64> {
        rotate_inv(&self.q_world_body, &self.vel_world)
    }

    /// Whether every component is finite.
    pub fn is_finite(&self) -> bool {
        self.pos_world.iter().all(|x| x.is_finite())
            && self.q_world_body.coords.iter().all(|x| x.is_finite())
            && self.vel_world.iter().all(|x| x.is_finite())
            && self.omega_body.iter().all(|x| x.is_finite())
            && self.motor_speeds.iter().all(|x| x.is_finite())
    }

    #[inline(always)]
    fn accumulate(&mut self, d: &QuadState, w: f64) {
        self.pos_world += d.pos_world * w;
        self.q_world_body += d.q_world_body * w;
        self.vel_world += d.vel_world * w;
        self.omega_body += d.omega_body * w;
        self.motor_speeds += d.motor_speeds * w;
    }

    #[inline(always)]
    fn add_scaled(&self, d: &QuadState, h: f64) -> QuadState {
        QuadState {
            pos_world: self.pos_world + d.pos_world * h,
            q_world_body: self.q_world_body + d.q_world_body * h,
            vel_world: self.vel_world + d.vel_world * h,
            omega_body: self.omega_body + d.omega_body * h,
            motor_speeds: self.motor_speeds + d.motor_speeds * h,
        }
    }
}

/// The quadrotor model: parameters with derived constants, ready to integrate.
#[derive(Clone, Debug)]
pub struct Quadrotor {
    params: QuadParams,
    mass_inv: f64,
    inertia: Vector3<f64>,
    inertia_inv: Vector3<f64>,
    gravity: Vector3<f64>,
    thrust_coeff: f64,
    /// torque_prop = torque_map * f (per-motor thrusts)
    torque_map: Matrix3x4<f64>,
    k_mot_inv: f64,
    omega_min: f64,
    omega_max: f64,
    residual: ResidualCoeffs,
    residual_terms: ResidualTerms,
    controller: RateController,
}

impl Quadrotor {
    /// Validates `params` and precomputes the model.
    pub fn new(params: QuadParams) -> Result<Self> {
        params.validate()?;
        let controller = RateController::new(&params);
        Ok(Self::build(params, controller))
    }

    /// A plant whose rate controller was built for other parameters: the rigid body,
    /// motors and residual follow `plant`, the controller (gains, inertia, mass, allocation)
    /// follows `controller_model`. This is a robot whose model is wrong
    /// ([`crate::perturb`]). Both are validated.
    pub fn with_controller_model(plant: QuadParams, controller_model: &QuadParams) -> Result<Self> {
        plant.validate()?;
        controller_model.validate()?;
        Ok(Self::build(plant, RateController::new(controller_model)))
    }

    /// Builds without validating (the caller has validated `params`, or a range containing it).
    pub(crate) fn build(params: QuadParams, controller: RateController) -> Self {
        let j = Vector3::from(params.inertia);
        let mut torque_map = Matrix3x4::zeros();
        for i in 0..4 {
            let r = params.rotor_positions[i];
            torque_map[(0, i)] = r[1];
            torque_map[(1, i)] = -r[0];
            torque_map[(2, i)] = params.kappa * params.rotor_yaw_signs[i];
        }
        Self {
            mass_inv: 1.0 / params.mass,
            inertia: j,
            inertia_inv: j.map(|x| 1.0 / x),
            gravity: Vector3::new(0.0, 0.0, -params.gravity),
            thrust_coeff: params.thrust_coeff,
            torque_map,
            k_mot_inv: 1.0 / params.motor_time_constant,
            omega_min: params.motor_omega_min,
            omega_max: params.motor_omega_max,
            residual_terms: params.residual.active_terms(),
            residual: params.residual,
            controller,
            params,
        }
    }

    /// The parameters this model was built from.
    pub fn params(&self) -> &QuadParams {
        &self.params
    }

    /// The low-level body-rate controller of this quadrotor.
    pub fn controller(&self) -> &RateController {
        &self.controller
    }

    /// Time derivative `x_dot = f(x, Omega_cmd)` of paper eq. (1); see the module docs.
    #[inline(always)]
    pub fn derivative(&self, s: &QuadState, omega_cmd: &Vector4<f64>) -> QuadState {
        let w2 = s.motor_speeds.component_mul(&s.motor_speeds);
        let f = w2 * self.thrust_coeff;
        let mut force_body = Vector3::new(0.0, 0.0, f.sum());
        let mut torque = self.torque_map * f;
        if self.residual_terms.any {
            let vel_body = rotate_inv(&s.q_world_body, &s.vel_world);
            let (fr, tr) =
                self.residual
                    .evaluate_terms(&self.residual_terms, &vel_body, 0.25 * w2.sum());
            force_body += fr;
            torque += tr;
        }
        let jw = self.inertia.component_mul(&s.omega_body);
        let omega_dot = (torque - s.omega_body.cross(&jw)).component_mul(&self.inertia_inv);
        QuadState {
            pos_world: s.vel_world,
            q_world_body: quat_derivative(&s.q_world_body, &s.omega_body),
            vel_world: rotate(&s.q_world_body, &force_body) * self.mass_inv + self.gravity,
            omega_body: omega_dot,
            motor_speeds: (omega_cmd - s.motor_speeds) * self.k_mot_inv,
        }
    }

    /// One RK4 step of length `dt` (s) with motor commands `omega_cmd` (rad/s, clamped to
    /// the motor range) held constant; renormalizes the quaternion afterwards.
    #[inline]
    pub fn step(&self, s: &mut QuadState, omega_cmd: &Vector4<f64>, dt: f64) {
        let cmd = omega_cmd.map(|w| w.clamp(self.omega_min, self.omega_max));
        // accumulate the RK4 weights stage by stage: fewer live temporaries (register spills)
        let k = self.derivative(s, &cmd);
        let mut acc = k;
        let k = self.derivative(&s.add_scaled(&k, 0.5 * dt), &cmd);
        acc.accumulate(&k, 2.0);
        let k = self.derivative(&s.add_scaled(&k, 0.5 * dt), &cmd);
        acc.accumulate(&k, 2.0);
        let k = self.derivative(&s.add_scaled(&k, dt), &cmd);
        acc.accumulate(&k, 1.0);
        *s = s.add_scaled(&acc, dt / 6.0);
        normalize(&mut s.q_world_body);
        s.motor_speeds = s
            .motor_speeds
            .map(|w| w.clamp(self.omega_min, self.omega_max));
    }

    /// One physics step with the low-level controller in the loop: motor commands from
    /// thrust `c` (m/s^2) and `omega_ref` (rad/s) at the current rates, then [`Self::step`].
    /// Returns the motor commands used.
    #[inline]
    pub fn step_ctbr(
        &self,
        s: &mut QuadState,
        c: f64,
        omega_ref: &Vector3<f64>,
        dt: f64,
    ) -> Vector4<f64> {
        let cmd = self.controller.motor_commands(c, omega_ref, &s.omega_body);
        self.step(s, &cmd, dt);
        cmd
    }

    /// Collective propeller thrust (N) at the current motor speeds.
    pub fn thrust(&self, s: &QuadState) -> f64 {
        self.thrust_coeff * s.motor_speeds.dot(&s.motor_speeds)
    }
}
