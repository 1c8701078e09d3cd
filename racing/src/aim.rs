//! A policy that ignores the camera, made to aim it: yaw about the thrust axis, given back.
//!
//! A quadrotor's translation depends on its attitude only through the thrust axis `z_b`
//! (the drag of this model is nearly the same along body x and y): turning the body about
//! `z_b` by an angle `phi` leaves the flight as it was and turns a body-fixed camera. So a
//! racing policy trained without any camera term might be flown with its camera aimed:
//!
//! 1. Keep per flight an angle `phi` (rad), 0 at the episode's start: the real body is a
//!    *virtual* body, the one the racing policy flies, turned by `phi` about its own `z` axis,
//!    `R = R_v R_z(phi)`.
//! 2. Show the racing policy the virtual body's observation: the same position, gates and
//!    thrust axis, with `R_v = R R_z(phi)^T`, body velocity `v_v = R_z(phi) v_b`, body rates
//!    `w_v = R_z(phi) (w - r e_z)` and the previous command turned back the way it was sent.
//!    Here `r` is the part of the added yaw rate `u` the body has taken up, by a linear model
//!    of the yaw rate loop (`tau r'' + r' = K_z (u - r)`, `tau` the motor time constant,
//!    `K_z` the yaw rate gain, integrated at the physics step); `phi` grows at `r`.
//! 3. Turn its body-rate command back, `w_cmd = R_z(phi_m)^T w'_v + u e_z` (thrust unchanged),
//!    with `phi_m` the turn at the middle of the coming policy step and
//!    `w'_v = w_v,cmd - (r / K_xy) e_z x w_v` for roll and pitch: a body turning at `r` sees
//!    the virtual command turn the other way, which its rate loop (gain `K_xy`) would lag by
//!    that much. The added yaw rate is `u = k d`, limited in its change per step
//!    ([`AimSettings::yaw_accel_max`]) and so that the command's yaw rate stays within
//!    `body_rate_max[2]`. `d` (rad) is the turn about body `z` that brings the camera's
//!    heading (the horizontal direction of its axis) onto that of the commanded viewing
//!    direction `R_z(psi) g` (`quadsim::conditioning`: `g` the direction to the next gate's
//!    center, `psi` the user's offset), by one Gauss-Newton step on the heading error `e`:
//!    `d = e s / (s^2 + 0.25^2)`, `s` the heading's slope against the turn (1 level, near 0
//!    with the thrust axis near horizontal, negative inverted), faded out where the gate is
//!    nearly straight above or below.
//!
//! Steps 2-3 are checked by the tests below (the virtual observation is the turned body's; a
//! constant spin leaves the flight as it was: `racing/examples/aimed.rs --spin`). What the
//! composition does not give is a cheaper aim (RESULTS.md section 6.2): the yaw torque comes
//! from the rotors' drag, so a changing yaw rate takes thrust differences the roll and pitch
//! need (every aimed point at TWR 4.5, where the thrust is at the platform's limit, crashes),
//! and where the racing lines tilt the thrust axis far from vertical, no turn about it moves
//! the camera's heading much. It is kept as a tested tool, a [`rl::Teacher`] that resets a row
//! when its episode ends and an [`Actor`] for `eval`-style flights, and for the record of
//! that experiment.

use nalgebra::{Matrix3, Vector3};
use quadsim::observation::{BlockFrame, ObsBlock, ObsFrame, ObservationConfig};
use quadsim::{ConditioningKind, EnvConfig};
use rl::{RlError, Teacher};

use crate::eval::Actor;
use crate::RacingError;

/// Where the blocks the aim reads and rewrites sit in one observation, taken from the
/// simulator's [`quadsim::ObservationLayout`] (the one description of the observation).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Layout {
    /// Frame of the gate vectors.
    frame: ObsFrame,
    position: usize,
    velocity: usize,
    /// First float of `R_world_body`, row-major.
    attitude: usize,
    body_rates: usize,
    /// First float of the next gate's vectors.
    gates: usize,
    /// Vectors relative to the drone (4 corners or 1 center).
    gate_vectors: usize,
    /// First float of the gate after next's vectors (meaningless when `next_vectors` is 0).
    next_gates: usize,
    /// Vectors of the gate after next relative to the next (0 when off).
    next_vectors: usize,
    /// First float of the previous action.
    previous_action: usize,
    dim: usize,
}

impl Layout {
    fn of(o: &ObservationConfig) -> Result<Self, RacingError> {
        Self::read(o).map_err(RacingError::Config)
    }

    fn read(o: &ObservationConfig) -> Result<Self, String> {
        let layout = o.layout();
        let (Some(rates), Some(prev), None, None) = (
            layout.block(ObsBlock::BODY_RATES),
            layout.block(ObsBlock::PREVIOUS_ACTION),
            layout.block(ObsBlock::HISTORY),
            layout.block(ObsBlock::AIRFRAME),
        ) else {
            return Err(
                "an aimed policy needs observations with the body rates and the previous action \
                 and without history or airframe figures (observation.body_rates = \"on\", \
                 previous_action = \"on\", history = 0, airframe = \"off\")"
                    .into(),
            );
        };
        let required = |name: &str| {
            layout
                .block(name)
                .ok_or_else(|| format!("the observation has no `{name}` block:\n{layout}"))
        };
        let gate = required(ObsBlock::NEXT_GATE)?;
        let frame = match gate.frame {
            BlockFrame::World => ObsFrame::World,
            BlockFrame::Body => ObsFrame::Body,
            other => return Err(format!("gate vectors in the {other:?} frame")),
        };
        let next = layout.block(ObsBlock::NEXT_NEXT_GATE);
        Ok(Self {
            frame,
            position: required(ObsBlock::POSITION)?.offset,
            velocity: required(ObsBlock::VELOCITY)?.offset,
            attitude: required(ObsBlock::ATTITUDE)?.offset,
            body_rates: rates.offset,
            gates: gate.offset,
            gate_vectors: gate.size / 3,
            next_gates: next.map_or(0, |b| b.offset),
            next_vectors: next.map_or(0, |b| b.size / 3),
            previous_action: prev.offset,
            dim: layout.dim(),
        })
    }
}

/// Below this slope of the camera's heading against the turn about body `z` (rad/rad) the
/// aim's turn is damped (`turn = e s / (s^2 + floor^2)`): a nearly horizontal thrust axis,
/// where turning about it barely moves the heading.
const SLOPE_FLOOR: f64 = 0.25;

/// Share of the direction to the gate that must be horizontal for the full aim; below it the
/// aim fades in proportion (the gate nearly straight above or below: its heading is noise).
const HORIZONTAL_FULL: f64 = 0.2;

/// Rotation by `a` (rad) about `z`.
fn rot_z(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

fn read3(x: &[f32], at: usize) -> Vector3<f64> {
    Vector3::new(x[at] as f64, x[at + 1] as f64, x[at + 2] as f64)
}

fn write3(x: &mut [f32], at: usize, v: &Vector3<f64>) {
    for i in 0..3 {
        x[at + i] = v[i] as f32;
    }
}

/// Wraps `a` (rad) to `(-pi, pi]`.
fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let w = a.rem_euclid(t);
    if w > std::f64::consts::PI {
        w - t
    } else {
        w
    }
}

/// How [`Aimed`] turns the body.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AimSettings {
    /// `k` (1/s): the added yaw rate is `k` times the turn that would aim the camera.
    pub gain: f64,
    /// Largest change of the added yaw rate per second (rad/s^2); infinite for none. Yaw
    /// torque comes from the rotors' drag (`kappa`), so a fast change of the yaw rate takes
    /// most of the thrust differences the roll and pitch need.
    pub yaw_accel_max: f64,
    /// Add this constant yaw rate (rad/s) instead of aiming: the check that the
    /// composition leaves the flight as it was while the body turns.
    pub spin: Option<f64>,
}

impl AimSettings {
    /// Errors unless the gain is positive, the acceleration limit positive (or infinite) and
    /// the spin finite.
    pub fn validate(&self) -> Result<(), RacingError> {
        if !(self.gain.is_finite() && self.gain > 0.0) {
            return Err(RacingError::Input(format!(
                "the aim's gain must be positive, not {}",
                self.gain
            )));
        }
        if self.yaw_accel_max.is_nan() || self.yaw_accel_max <= 0.0 {
            return Err(RacingError::Input(format!(
                "the aim's yaw acceleration limit must be positive, not {}",
                self.yaw_accel_max
            )));
        }
        if self.spin.is_some_and(|x| !x.is_finite()) {
            return Err(RacingError::Input("the spin rate must be finite".into()));
        }
        Ok(())
    }
}

/// Per-flight state of the composition.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct RowState {
    /// Turn of the real body about its `z` axis from the virtual one (rad).
    phi: f64,
    /// The turn the last command was turned back with (rad): `phi` at the last step.
    phi_cmd: f64,
    /// Yaw rate added to the last command (rad/s).
    u: f64,
    /// The part of the added yaw rate the body has taken up (rad/s), by the model of the yaw
    /// loop (module docs); `phi` grows at this rate.
    rate: f64,
    /// Its derivative (rad/s^2).
    accel: f64,
}

/// The body-rate controller's yaw loop as a linear model: `J r'' = lag(J K (u - r))`, the
/// torque delayed by the motors' first-order lag `tau`, so `tau r'' + r' = K (u - r)`
/// (`quadsim::control`; saturation and the gyroscopic term left out). Integrated at the
/// physics step, it says how much of the added yaw rate `u` the body has taken up.
#[derive(Clone, Copy, Debug, PartialEq)]
struct YawLoop {
    /// Rate gain `K` (1/s).
    gain: f64,
    /// Motor time constant `tau` (s).
    tau: f64,
    /// Physics step (s) and steps per policy step.
    h: f64,
    substeps: usize,
}

impl YawLoop {
    /// Advances `s` by one policy step under the added rate `s.u`.
    fn advance(&self, s: &mut RowState) {
        for _ in 0..self.substeps {
            s.accel += self.h * (self.gain * (s.u - s.rate) - s.accel) / self.tau;
            s.rate += self.h * s.accel;
            s.phi += self.h * s.rate;
        }
        s.phi = wrap(s.phi);
    }
}

/// A racing policy (`inner`, reading `[twr]` or nothing) flown with its camera aimed along the
/// viewing direction (module docs). Rows are flights; the viewing offset is read from the
/// conditioning rows of a `twr_view` env (component 1), and `inner` gets those rows unchanged
/// (it reads the first components it needs: the TWR).
pub struct Aimed<T> {
    inner: T,
    outer: Layout,
    virt: Layout,
    /// Conditioning component of the viewing offset (deg).
    view_component: usize,
    cond_dim: usize,
    rate_max: Vector3<f64>,
    camera: Vector3<f64>,
    settings: AimSettings,
    /// Policy period (s).
    dt: f64,
    /// Roll and pitch gains of the rate loop (1/s), for the feed-forward.
    rate_gain_xy: nalgebra::Vector2<f64>,
    yaw_loop: YawLoop,
    rows: Vec<RowState>,
    virtual_obs: Vec<f32>,
    virtual_actions: Vec<f32>,
}

impl<T: Teacher> Aimed<T> {
    /// `inner` trained in `inner_env`, flown in `env` (whose conditioning holds a viewing
    /// offset) under `settings`. The two observation layouts must be equal but for the frame
    /// of the gate vectors, and the two envs must fly the same platform rates, thrust action
    /// and policy rate.
    pub fn new(
        inner: T,
        env: &EnvConfig,
        inner_env: &EnvConfig,
        settings: AimSettings,
    ) -> Result<Self, RacingError> {
        if env.conditioning.kind != ConditioningKind::TwrView {
            return Err(RacingError::Input(format!(
                "an aimed policy flies an env conditioned on `[twr, view_offset_deg]` (kind \
                 \"twr_view\"), not {:?}",
                env.conditioning.kind
            )));
        }
        let view_component = 1;
        let outer = Layout::of(&env.observation)?;
        let virt = Layout::of(&inner_env.observation)?;
        if (outer.gate_vectors, outer.next_vectors) != (virt.gate_vectors, virt.next_vectors) {
            return Err(RacingError::Input(format!(
                "the racing policy's observation holds other gate vectors ({:?} against the env's \
                 {:?}); only the frame may differ",
                inner_env.observation, env.observation
            )));
        }
        if env.params.body_rate_max != inner_env.params.body_rate_max
            || env.thrust_limit != inner_env.thrust_limit
            || env.policy_rate_hz != inner_env.policy_rate_hz
            || env.recorded_for_policy().thrust_adaptation
                != inner_env.recorded_for_policy().thrust_adaptation
            || env.thrust_action_scale() != inner_env.thrust_action_scale()
        {
            return Err(RacingError::Input(
                "the racing policy was trained with other body-rate limits, thrust action, \
                 thrust adaptation or policy rate than this env flies"
                    .into(),
            ));
        }
        settings.validate()?;
        let camera = Vector3::from(env.camera_axis_body);
        if camera.x.hypot(camera.y) < 1e-6 {
            return Err(RacingError::Input(
                "the camera axis lies along body z: no yaw turns it".into(),
            ));
        }
        Ok(Self {
            inner,
            outer,
            virt,
            view_component,
            cond_dim: env.conditioning.kind.dim(),
            rate_max: Vector3::from(env.params.body_rate_max),
            camera,
            settings,
            dt: 1.0 / env.policy_rate_hz,
            rate_gain_xy: nalgebra::Vector2::new(
                env.params.rate_gains[0],
                env.params.rate_gains[1],
            ),
            yaw_loop: YawLoop {
                gain: env.params.rate_gains[2],
                tau: env.params.motor_time_constant,
                h: env.physics_dt,
                substeps: ((1.0 / env.policy_rate_hz) / env.physics_dt)
                    .round()
                    .max(1.0) as usize,
            },
            rows: Vec::new(),
            virtual_obs: Vec::new(),
            virtual_actions: Vec::new(),
        })
    }

    /// Starts every flight afresh (`phi = 0`).
    pub fn reset(&mut self) {
        self.rows.iter_mut().for_each(|r| *r = RowState::default());
    }

    /// The turn `phi` (rad) of row `r`'s body from the racing policy's (0 before its first step).
    pub fn phi(&self, r: usize) -> f64 {
        self.rows.get(r).map_or(0.0, |s| s.phi)
    }

    /// Writes the virtual observation of one row and returns the real rotation `R` and the
    /// world-frame direction to the next gate's center (not normalized).
    fn to_virtual(
        &self,
        obs: &[f32],
        s: RowState,
        out: &mut [f32],
    ) -> (Matrix3<f64>, Vector3<f64>) {
        let (o, v) = (&self.outer, &self.virt);
        let r = Matrix3::from_fn(|i, j| obs[o.attitude + 3 * i + j] as f64);
        let rz = rot_z(s.phi);
        let rv = r * rz.transpose();
        out[v.position..v.position + 3].copy_from_slice(&obs[o.position..o.position + 3]);
        write3(out, v.velocity, &(rz * read3(obs, o.velocity)));
        for i in 0..3 {
            for j in 0..3 {
                out[v.attitude + 3 * i + j] = rv[(i, j)] as f32;
            }
        }
        let w = read3(obs, o.body_rates) - Vector3::z() * s.rate;
        write3(out, v.body_rates, &(rz * w));
        let mut to_gate = Vector3::zeros();
        let gate_blocks = [
            (o.gates, v.gates, o.gate_vectors, true),
            (o.next_gates, v.next_gates, o.next_vectors, false),
        ];
        for (from, to, vectors, next_gate) in gate_blocks {
            for k in 0..vectors {
                let raw = read3(obs, from + 3 * k);
                let world = match o.frame {
                    ObsFrame::World => raw,
                    ObsFrame::Body => r * raw,
                };
                if next_gate {
                    to_gate += world / o.gate_vectors as f64;
                }
                let shown = match v.frame {
                    ObsFrame::World => world,
                    ObsFrame::Body => rv.transpose() * world,
                };
                write3(out, to + 3 * k, &shown);
            }
        }
        // The previous command, turned back with phi_cmd, seen from the virtual body.
        let pa = o.previous_action;
        let prev = Vector3::new(
            obs[pa + 1] as f64 * self.rate_max.x,
            obs[pa + 2] as f64 * self.rate_max.y,
            obs[pa + 3] as f64 * self.rate_max.z,
        );
        let pv = rot_z(s.phi_cmd) * (prev - Vector3::z() * s.u);
        let va = v.previous_action;
        out[va] = obs[pa];
        for i in 0..3 {
            out[va + 1 + i] = (pv[i] / self.rate_max[i]).clamp(-1.0, 1.0) as f32;
        }
        (r, to_gate)
    }

    /// The turn about body `z` (rad) that brings the camera's heading onto the viewing
    /// direction's, for a body at `r` whose next gate lies along `to_gate` (world) under
    /// offset `offset_deg` (module docs, step 3).
    fn aim_turn(&self, r: &Matrix3<f64>, to_gate: &Vector3<f64>, offset_deg: f64) -> f64 {
        let n = to_gate.norm();
        let gh = to_gate.xy().norm();
        let cam = r * self.camera;
        let ch = cam.xy();
        if !(n > 1e-9 && gh > 1e-9 && ch.norm() > 1e-6) {
            return 0.0;
        }
        // d(camera heading)/d(turn about body z): the horizontal part of R (e_z x c_b).
        let dc = (r * Vector3::z().cross(&self.camera)).xy();
        let slope = (ch.x * dc.y - ch.y * dc.x) / ch.norm_squared();
        let e = wrap(to_gate.y.atan2(to_gate.x) + offset_deg.to_radians() - ch.y.atan2(ch.x));
        let turn = e * slope / (slope * slope + SLOPE_FLOOR * SLOPE_FLOOR);
        turn * (gh / n / HORIZONTAL_FULL).min(1.0)
    }

    fn check_rows(&self, obs: &[f32], cond: &[f32], actions: &[f32]) -> Result<usize, RlError> {
        let rows = actions.len() / 4;
        if actions.len() != rows * 4
            || obs.len() != rows * self.outer.dim
            || cond.len() != rows * self.cond_dim
        {
            return Err(RlError::ShapeMismatch(format!(
                "aimed policy: {} observations, {} conditioning values and {} actions are not \
                 rows of {}, {} and 4",
                obs.len(),
                cond.len(),
                actions.len(),
                self.outer.dim,
                self.cond_dim
            )));
        }
        Ok(rows)
    }
}

impl<T: Teacher> Teacher for Aimed<T> {
    fn act_batch(&mut self, obs: &[f32], cond: &[f32], actions: &mut [f32]) -> Result<(), RlError> {
        let rows = self.check_rows(obs, cond, actions)?;
        if self.rows.len() != rows {
            self.rows = vec![RowState::default(); rows];
        }
        let (od, vd) = (self.outer.dim, self.virt.dim);
        let mut vobs = std::mem::take(&mut self.virtual_obs);
        vobs.resize(rows * vd, 0.0);
        let mut frames = Vec::with_capacity(rows);
        for r in 0..rows {
            let f = self.to_virtual(
                &obs[r * od..(r + 1) * od],
                self.rows[r],
                &mut vobs[r * vd..(r + 1) * vd],
            );
            frames.push(f);
        }
        let mut va = std::mem::take(&mut self.virtual_actions);
        va.resize(rows * 4, 0.0);
        let done = self.inner.act_batch(&vobs, cond, &mut va);
        if let Err(e) = done {
            self.virtual_obs = vobs;
            self.virtual_actions = va;
            return Err(e);
        }
        for (r, (rot, to_gate)) in frames.iter().enumerate() {
            let a = &va[r * 4..(r + 1) * 4];
            let wv = Vector3::new(
                a[1].clamp(-1.0, 1.0) as f64 * self.rate_max.x,
                a[2].clamp(-1.0, 1.0) as f64 * self.rate_max.y,
                a[3].clamp(-1.0, 1.0) as f64 * self.rate_max.z,
            );
            let s = self.rows[r];
            let offset = f64::from(cond[r * self.cond_dim + self.view_component]);
            let asked = match self.settings.spin {
                Some(rate) => rate,
                None => self.settings.gain * self.aim_turn(rot, to_gate, offset),
            };
            let (step, lim) = (self.settings.yaw_accel_max * self.dt, self.rate_max.z);
            let u = asked
                .clamp(s.u - step, s.u + step)
                .clamp(-lim - wv.z, lim - wv.z);
            // Turning at `rate`, the body sees the virtual command turn the other way: the rate
            // loop then lags it by (rate / K) e_z x w_v; fed forward (module docs, step 3).
            let wm = read3(&vobs[r * vd..(r + 1) * vd], self.virt.body_rates);
            let k = self.rate_gain_xy;
            let wv = Vector3::new(wv.x + s.rate / k.x * wm.y, wv.y - s.rate / k.y * wm.x, wv.z);
            // Turned back with the turn at the middle of the coming step (the command is held
            // through it while the body turns).
            let mut next = RowState {
                phi_cmd: s.phi,
                u,
                ..s
            };
            self.yaw_loop.advance(&mut next);
            let mid = s.phi + 0.5 * wrap(next.phi - s.phi);
            next.phi_cmd = mid;
            let w = rot_z(mid).transpose() * wv + Vector3::z() * u;
            let out = &mut actions[r * 4..(r + 1) * 4];
            out[0] = a[0];
            for i in 0..3 {
                out[1 + i] = (w[i] / self.rate_max[i]).clamp(-1.0, 1.0) as f32;
            }
            self.rows[r] = next;
        }
        self.virtual_obs = vobs;
        self.virtual_actions = va;
        Ok(())
    }

    fn episodes_ended(&mut self, ended: &[bool]) {
        for (s, &e) in self.rows.iter_mut().zip(ended) {
            if e {
                *s = RowState::default();
            }
        }
        self.inner.episodes_ended(ended);
    }
}

impl<T: Teacher> Actor for Aimed<T> {
    fn act(&mut self, obs: &[f32], cond: &[f32], action: &mut [f32]) -> Result<(), RacingError> {
        self.act_batch(obs, cond, action)
            .map_err(|e| RacingError::Inference {
                t: f64::NAN,
                message: e.to_string(),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_abs_diff_eq;
    use nalgebra::Rotation3;
    use proptest::prelude::*;

    /// Answers a fixed action and keeps the last observations it was shown.
    struct Fixed {
        action: [f32; 4],
        seen: Vec<f32>,
        ended: usize,
    }

    impl Teacher for Fixed {
        fn act_batch(
            &mut self,
            obs: &[f32],
            _: &[f32],
            actions: &mut [f32],
        ) -> Result<(), RlError> {
            self.seen = obs.to_vec();
            for a in actions.chunks_mut(4) {
                a.copy_from_slice(&self.action);
            }
            Ok(())
        }
        fn episodes_ended(&mut self, _: &[bool]) {
            self.ended += 1;
        }
    }

    fn envs() -> (EnvConfig, EnvConfig) {
        let mut outer = EnvConfig::default();
        outer.conditioning.kind = ConditioningKind::TwrView;
        outer.observation.frame = ObsFrame::Body;
        let mut inner = EnvConfig::default();
        inner.observation.frame = ObsFrame::World;
        (outer, inner)
    }

    fn settings(gain: f64) -> AimSettings {
        AimSettings {
            gain,
            yaw_accel_max: f64::INFINITY,
            spin: None,
        }
    }

    fn aimed(action: [f32; 4], gain: f64) -> Aimed<Fixed> {
        let (outer, inner) = envs();
        let fixed = Fixed {
            action,
            seen: Vec::new(),
            ended: 0,
        };
        Aimed::new(fixed, &outer, &inner, settings(gain)).unwrap()
    }

    /// The observation (body-frame gates) of a body at `r` with world velocity `v`, body
    /// rates `w`, corners `corners` relative to the drone (world), the gate after next
    /// `next` relative to the next's corners (world), and previous action `prev`.
    fn observation(
        frame: ObsFrame,
        r: &Matrix3<f64>,
        v: Vector3<f64>,
        w: Vector3<f64>,
        corners: &[Vector3<f64>; 4],
        next: &[Vector3<f64>; 4],
        prev: [f32; 4],
    ) -> Vec<f32> {
        // the default observation (the frame aside: the offsets do not depend on it)
        let layout = ObservationConfig::default().layout();
        let at = |name: &str| layout.block(name).unwrap().offset;
        let mut o = vec![0.0f32; layout.dim()];
        write3(
            &mut o,
            at(ObsBlock::POSITION),
            &Vector3::new(1.0, -2.0, 3.0),
        );
        write3(&mut o, at(ObsBlock::VELOCITY), &(r.transpose() * v));
        for i in 0..3 {
            for j in 0..3 {
                o[at(ObsBlock::ATTITUDE) + 3 * i + j] = r[(i, j)] as f32;
            }
        }
        write3(&mut o, at(ObsBlock::BODY_RATES), &w);
        let shown = |x: &Vector3<f64>| match frame {
            ObsFrame::World => *x,
            ObsFrame::Body => r.transpose() * x,
        };
        for (k, c) in corners.iter().enumerate() {
            write3(&mut o, at(ObsBlock::NEXT_GATE) + 3 * k, &shown(c));
        }
        for (k, c) in next.iter().enumerate() {
            write3(&mut o, at(ObsBlock::NEXT_NEXT_GATE) + 3 * k, &shown(c));
        }
        let pa = at(ObsBlock::PREVIOUS_ACTION);
        o[pa..pa + 4].copy_from_slice(&prev);
        o
    }

    /// A gate 4 m ahead along world `dir`, 1.5 m square, the next one 6 m further on.
    fn gate_along(dir: Vector3<f64>) -> ([Vector3<f64>; 4], [Vector3<f64>; 4]) {
        let side = Vector3::z().cross(&dir).normalize() * 0.75;
        let up = Vector3::z() * 0.75;
        let c = dir * 4.0;
        let corners = [c + side + up, c - side + up, c - side - up, c + side - up];
        (corners, [dir * 6.0; 4])
    }

    #[test]
    fn observations_the_aim_cannot_rewrite_are_refused_by_name() {
        use quadsim::Toggle;
        let history = ObservationConfig {
            history: 1,
            ..ObservationConfig::default()
        };
        let airframe = ObservationConfig {
            airframe: Toggle::On,
            ..ObservationConfig::default()
        };
        assert!(Layout::read(&ObservationConfig::default()).is_ok());
        for o in [history, airframe] {
            let e = Layout::read(&o).err().unwrap();
            assert!(e.contains("history = 0, airframe = \"off\""), "{e}");
        }
    }

    #[test]
    fn an_aimed_camera_at_phi_zero_leaves_the_policy_as_it_was() {
        let mut a = aimed([0.1, 0.2, -0.3, 0.25], 10.0);
        let r = Matrix3::identity();
        let (corners, next) = gate_along(Vector3::x());
        let obs = observation(
            ObsFrame::Body,
            &r,
            Vector3::new(3.0, 0.5, -0.2),
            Vector3::new(0.3, -0.1, 0.2),
            &corners,
            &next,
            [0.0, 0.1, 0.1, -0.2],
        );
        let mut act = [0.0f32; 4];
        a.act_batch(&obs, &[2.5, 0.0], &mut act).unwrap();
        // R = I: the body and world frames agree, so the policy saw the observation itself.
        for (x, y) in a.inner.seen.iter().zip(&obs) {
            assert_abs_diff_eq!(*x, *y, epsilon = 1e-6);
        }
        for (x, y) in act.iter().zip(&[0.1f32, 0.2, -0.3, 0.25]) {
            assert_abs_diff_eq!(*x, *y, epsilon = 1e-6);
        }
        assert_eq!(a.phi(0), 0.0);
    }

    #[test]
    fn the_aim_turns_toward_the_offset_and_stays_within_the_yaw_limit() {
        // The gate straight ahead, offset +30 deg: the camera must turn left (positive yaw).
        let mut a = aimed([0.0, 0.0, 0.0, 0.5], 10.0);
        let (corners, next) = gate_along(Vector3::x());
        let obs = observation(
            ObsFrame::Body,
            &Matrix3::identity(),
            Vector3::zeros(),
            Vector3::zeros(),
            &corners,
            &next,
            [0.0; 4],
        );
        let mut act = [0.0f32; 4];
        a.act_batch(&obs, &[2.5, 30.0], &mut act).unwrap();
        // u = 10 * 30 deg = 5.2 rad/s asked; 2 rad/s of the 4 are the policy's own.
        assert_abs_diff_eq!(act[3], 1.0, epsilon = 1e-6);
        assert_abs_diff_eq!(a.rows[0].u, 2.0, epsilon = 1e-9);
        assert!(a.phi(0) > 0.0 && a.phi(0) < 2.0 / 50.0, "the yaw loop lags");
        // A small error is not clamped: u = gain * turn.
        let mut b = aimed([0.0, 0.0, 0.0, 0.0], 1.0);
        b.act_batch(&obs, &[2.5, -10.0], &mut act).unwrap();
        // Level, the heading turns one for one with the body (slope 1), damped by the floor.
        let u = -10f64.to_radians() / (1.0 + SLOPE_FLOOR * SLOPE_FLOOR);
        assert_abs_diff_eq!(f64::from(act[3]), u / 4.0, epsilon = 1e-6);
        assert_abs_diff_eq!(b.rows[0].u, u, epsilon = 1e-9);
    }

    #[test]
    fn the_command_is_turned_back_into_the_real_body() {
        // Camera on the gate (no aim), the real body turned by phi = 0.5 from the virtual:
        // the virtual command (4, 2, 1) rad/s comes out as Rz(-0.5) (4, 2) and 1.
        let mut a = aimed([0.2, 0.4, 0.2, 0.25], 10.0);
        a.rows = vec![RowState {
            phi: 0.5,
            ..Default::default()
        }];
        let (corners, next) = gate_along(Vector3::x());
        let obs = observation(
            ObsFrame::Body,
            &Matrix3::identity(),
            Vector3::zeros(),
            Vector3::zeros(),
            &corners,
            &next,
            [0.0; 4],
        );
        let mut act = [0.0f32; 4];
        a.act_batch(&obs, &[2.5, 0.0], &mut act).unwrap();
        let (s, c) = 0.5f64.sin_cos();
        assert_abs_diff_eq!(act[0], 0.2, epsilon = 1e-7);
        assert_abs_diff_eq!(
            f64::from(act[1]),
            (c * 4.0 + s * 2.0) / 10.0,
            epsilon = 1e-6
        );
        assert_abs_diff_eq!(
            f64::from(act[2]),
            (-s * 4.0 + c * 2.0) / 10.0,
            epsilon = 1e-6
        );
        assert_abs_diff_eq!(act[3], 0.25, epsilon = 1e-6);
        assert_abs_diff_eq!(a.phi(0), 0.5, epsilon = 1e-12);
    }

    #[test]
    fn the_yaw_loop_lags_a_step_by_one_over_its_gain() {
        // K / (tau s^2 + s + K) has unit gain and, for a step, a lag of -G'(0) = 1/K: after
        // the transient the turn is u (t - 1/K).
        let (outer, _) = envs();
        let a = aimed([0.0; 4], 1.0);
        let mut s = RowState {
            u: 2.0,
            ..Default::default()
        };
        let mut phi = 0.0;
        for _ in 0..50 {
            a.yaw_loop.advance(&mut s);
            phi += wrap(s.phi - phi);
        }
        let k = outer.params.rate_gains[2];
        assert_abs_diff_eq!(s.rate, 2.0, epsilon = 1e-6);
        // Against no lag at all (2.0): 0.049 rad apart; the semi-implicit integrator's own
        // bias is about h u = 0.002 rad.
        assert_abs_diff_eq!(phi, wrap(2.0 * (1.0 - 1.0 / k)), epsilon = 3e-3);
    }

    #[test]
    fn ended_episodes_start_again_from_phi_zero() {
        let mut a = aimed([0.0; 4], 5.0);
        let (corners, next) = gate_along(Vector3::x());
        let row = observation(
            ObsFrame::Body,
            &Matrix3::identity(),
            Vector3::zeros(),
            Vector3::zeros(),
            &corners,
            &next,
            [0.0; 4],
        );
        let obs = [row.clone(), row].concat();
        let mut act = [0.0f32; 8];
        a.act_batch(&obs, &[2.0, 20.0, 2.0, 20.0], &mut act)
            .unwrap();
        assert!(a.phi(0) > 0.0 && a.phi(1) > 0.0);
        a.episodes_ended(&[true, false]);
        assert_eq!(a.phi(0), 0.0);
        assert!(a.phi(1) > 0.0);
        assert_eq!(a.inner.ended, 1, "the call reaches the inner policy");
    }

    #[test]
    fn other_envs_and_gains_are_refused() {
        let (outer, inner) = envs();
        let f = || Fixed {
            action: [0.0; 4],
            seen: Vec::new(),
            ended: 0,
        };
        let err = |env: &EnvConfig, inner: &EnvConfig, gain: f64| match Aimed::new(
            f(),
            env,
            inner,
            settings(gain),
        ) {
            Ok(_) => panic!("accepted"),
            Err(e) => e.to_string(),
        };
        assert!(err(&inner, &inner, 1.0).contains("twr_view"));
        assert!(err(&outer, &inner, 0.0).contains("gain"));
        let slow = AimSettings {
            yaw_accel_max: 0.0,
            ..settings(1.0)
        };
        assert!(Aimed::new(f(), &outer, &inner, slow)
            .err()
            .unwrap()
            .to_string()
            .contains("acceleration"));
        let mut hist = inner.clone();
        hist.observation.history = 2;
        assert!(err(&outer, &hist, 1.0).contains("history"));
        let mut fast = inner.clone();
        fast.policy_rate_hz = 100.0;
        assert!(err(&outer, &fast, 1.0).contains("policy rate"));
    }

    proptest! {
        /// The virtual observation is the one a body turned by `-phi` about its z axis would
        /// get: built from the virtual body directly (world-frame gates), it matches.
        #[test]
        fn the_virtual_observation_is_the_turned_bodys(
            roll in -1.0f64..1.0, pitch in -1.0f64..1.0, yaw in -3.0f64..3.0,
            phi in -3.0f64..3.0, dphi in -0.1f64..0.1, u in -2.0f64..2.0, rate in -2.0f64..2.0,
            v in proptest::array::uniform3(-10.0f64..10.0),
            wv in proptest::array::uniform3(-5.0f64..5.0),
            dir in proptest::array::uniform3(-1.0f64..1.0),
            prev_v in proptest::array::uniform3(-0.5f64..0.5),
        ) {
            let dir = Vector3::from(dir);
            prop_assume!(dir.xy().norm() > 0.1);
            let a = aimed([0.0; 4], 1.0);
            let rv = Rotation3::from_euler_angles(roll, pitch, yaw).into_inner();
            let r = rv * rot_z(phi);
            let limits = Vector3::new(10.0, 10.0, 4.0);
            let (v, wv) = (Vector3::from(v), Vector3::from(wv));
            // The real body turns at w = Rz(phi)^T w_v + r e_z, r the added rate taken up.
            let w = rot_z(phi).transpose() * wv + Vector3::z() * rate;
            // The virtual command of the last step, turned back as it was flown then.
            let pv = Vector3::from(prev_v).component_mul(&limits);
            let flown = rot_z(phi - dphi).transpose() * pv + Vector3::z() * u;
            let scaled = |x: Vector3<f64>| [0.3f32, (x.x / 10.0) as f32, (x.y / 10.0) as f32, (x.z / 4.0) as f32];
            let (corners, next) = gate_along(dir.normalize());
            let real = observation(ObsFrame::Body, &r, v, w, &corners, &next, scaled(flown));
            let want = observation(ObsFrame::World, &rv, v, wv, &corners, &next, scaled(pv));
            let mut got = vec![0.0f32; real.len()];
            let state = RowState { phi, phi_cmd: phi - dphi, u, rate, accel: 0.0 };
            let _ = a.to_virtual(&real, state, &mut got);
            for (i, (x, y)) in got.iter().zip(&want).enumerate() {
                prop_assert!((x - y).abs() < 2e-4 * (1.0 + y.abs()), "float {i}: {x} against {y}");
            }
        }
    }
}
