//! The racing task on one vehicle ([`RaceEnv`]): observation, action mapping, reward,
//! resets, lap timing and conditioning (paper Sec. III-B, DESIGN.md section 5).
//!
//! **Action** `a` in `[-1, 1]^4` (clipped; NaN read as 0): collective mass-normalized thrust
//! `c_req = (a0 + 1) / 2 * c_max` (m/s^2, `c_max` = 44.6 for the defaults) and body-rate
//! set-point `omega_ref = (a1, a2, a3) * body_rate_max` (rad/s). With a clamping
//! [`ThrustLimitMode`], the applied thrust is `min(c_req, c_twr)`, `c_twr = min(twr g, c_max)`.
//! The low-level controller runs at every physics step.
//!
//! **Step**: `substeps` physics steps (RK4, default 20 x 1 ms), each followed by gate
//! crossing tests on the segment between the two positions and the world box / floor test.
//! Reward as in [`RewardConfig`]. A crash (floor, box, gate frame, backwards through a gate,
//! past the next gate beside its frame within `miss_radius`, non-finite state) sets `terminated`; reaching the time limit sets `truncated`.
//!
//! **Laps**: a lap is the time between two consecutive passes of gate 1 (index 0), pass
//! times interpolated inside the physics step (flying laps).

use crate::conditioning::{
    uniform, Conditioning, ConditioningConfig, ConditioningKind, ConditioningSampling,
};
use crate::config::{
    EnvConfig, GateEncoding, ObsFrame, PerceptionAngle, RewardConfig, ThrustLimitMode, Toggle,
};
use crate::control::RateController;
use crate::dynamics::{QuadState, Quadrotor};
use crate::error::{invalid, QuadsimError, Result};
use crate::math::{quat_from_axis_angle, quat_from_yaw, rotate, rotate_inv, rotation_matrix};
use crate::perturb::{ObservationNoise, PlantFactors};
use crate::track::{Crossing, GateGeom, Track};
use nalgebra::{Vector3, Vector4};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::sync::Arc;

/// Salt of the seed of each env's second random stream (observation noise and domain
/// randomization), so that switching those on leaves the other random draws as they were.
const AUX_SEED_SALT: u64 = 0x6E6F_6973_655F_646F;

/// Why an episode terminated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CrashKind {
    /// Below the world box floor.
    Floor,
    /// Outside the world box.
    OutOfBounds,
    /// Hit the frame of gate `gate` (index), or crossed it backwards.
    Gate {
        /// Gate index (0-based).
        gate: usize,
    },
    /// The state became non-finite.
    NonFinite,
    /// Crossed the plane of the next gate `gate` (index) beside its frame, within
    /// `EnvConfig::miss_radius`.
    MissedGate {
        /// Gate index (0-based).
        gate: usize,
    },
}

/// Result of one [`RaceEnv::step`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepResult {
    /// Reward of this step.
    pub reward: f32,
    /// The episode ended by a crash (no bootstrap).
    pub terminated: bool,
    /// The episode hit the time limit (bootstrap).
    pub truncated: bool,
    /// Gates passed during this step.
    pub gates_passed: u32,
    /// Lap time (s) completed during this step, if any.
    pub lap_completed: Option<f64>,
    /// Cause of termination.
    pub crash: Option<CrashKind>,
}

/// Immutable data shared by all environments of a batch.
#[derive(Debug)]
pub struct EnvShared {
    cfg: EnvConfig,
    /// The plant with the fixed model error and the model's controller: every episode's
    /// vehicle when randomization is off.
    quad: Quadrotor,
    plant0: PlantFactors,
    randomize: bool,
    /// Observation noise in effect (the env's and, when randomizing, the randomization's).
    noise_sd: ObservationNoise,
    noisy: bool,
    track: Track,
    gates: Vec<GateGeom>,
    substeps: usize,
    dt: f64,
    c_max: f64,
    max_twr: f64,
    camera_axis_body: Vector3<f64>,
    obs_dim: usize,
    cond_dim: usize,
    a_max: f64,
}

impl EnvShared {
    /// Validates `cfg`, loads the track and builds the model.
    pub fn new(cfg: EnvConfig) -> Result<Self> {
        cfg.validate()?;
        let track = cfg.track.load()?;
        let plant0 = PlantFactors::from_model_error(&cfg.model_error);
        let noise_sd = cfg
            .observation_noise
            .combined(&cfg.randomization.observation_noise);
        let (plant, ctrl) = plant0.apply(&cfg.params);
        let quad = Quadrotor::with_controller_model(plant, &ctrl)?;
        let gates = track.gates.iter().map(GateGeom::new).collect();
        let axis = Vector3::from(cfg.camera_axis_body).normalize();
        Ok(Self {
            substeps: cfg.substeps(),
            dt: cfg.physics_dt,
            c_max: cfg.params.c_max(),
            max_twr: cfg.params.max_twr(),
            camera_axis_body: axis,
            obs_dim: cfg.observation.dim(),
            cond_dim: cfg.conditioning.kind.dim(),
            a_max: (2.0 * (cfg.params.c_max() + cfg.params.gravity)).max(500.0),
            randomize: cfg.randomization.is_active(),
            noise_sd,
            noisy: noise_sd.is_active(),
            plant0,
            quad,
            track,
            gates,
            cfg,
        })
    }
}

/// A fixed-capacity ring buffer of states.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct StateRing {
    items: Vec<QuadState>,
    next: usize,
    cap: usize,
}

impl StateRing {
    fn push(&mut self, s: QuadState) {
        if self.items.len() < self.cap {
            self.items.push(s);
        } else {
            self.items[self.next] = s;
        }
        self.next = (self.next + 1) % self.cap;
    }
}

/// A body-rate command as the controller receives it: mass-normalized thrust (m/s^2) and
/// rate set-point (rad/s).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
struct Command {
    c: f64,
    omega_ref: Vector3<f64>,
}

/// One draw of the observation noise ([`crate::perturb`]): position (m), body velocity
/// (m/s), attitude axis-angle (rad), body rates (rad/s).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
struct NoiseDraw {
    position: Vector3<f64>,
    velocity: Vector3<f64>,
    attitude: Vector3<f64>,
    body_rates: Vector3<f64>,
}

/// One racing environment. See the module docs.
#[derive(Clone, Debug)]
pub struct RaceEnv {
    sh: Arc<EnvShared>,
    /// This episode's vehicle (the shared one unless randomized).
    quad: Quadrotor,
    plant: PlantFactors,
    latency: usize,
    /// Commands of the last policy steps, newest last (only with latency).
    commands: VecDeque<Command>,
    noise: NoiseDraw,
    aux_rng: ChaCha8Rng,
    state: QuadState,
    time: f64,
    steps: u32,
    next_gate: usize,
    d_prev: f64,
    prev_action: [f32; 4],
    c_applied: f64,
    c_requested: f64,
    heading_error: f64,
    cond: Conditioning,
    sampling: ConditioningSampling,
    rng: ChaCha8Rng,
    buffers: Vec<StateRing>,
    lap_times: Vec<f64>,
    last_gate0_time: Option<f64>,
    gates_passed: u32,
    episode_return: f64,
    done: bool,
}

impl RaceEnv {
    /// Builds an environment (validating `cfg`) and resets it with seed 0.
    pub fn new(cfg: EnvConfig) -> Result<Self> {
        Ok(Self::from_shared(Arc::new(EnvShared::new(cfg)?), 0, 0))
    }

    /// Builds an environment on shared data and resets it with `(seed, stream)`.
    pub fn from_shared(sh: Arc<EnvShared>, seed: u64, stream: u64) -> Self {
        let hover = sh.cfg.params.hover_motor_speed();
        let mut env = Self {
            quad: sh.quad.clone(),
            plant: sh.plant0.clone(),
            latency: sh.cfg.action_latency_steps,
            commands: VecDeque::new(),
            noise: NoiseDraw::default(),
            aux_rng: ChaCha8Rng::seed_from_u64(seed ^ AUX_SEED_SALT),
            state: QuadState::at_rest(Vector3::zeros(), hover),
            time: 0.0,
            steps: 0,
            next_gate: 0,
            d_prev: 0.0,
            prev_action: [0.0; 4],
            c_applied: sh.cfg.params.gravity,
            c_requested: sh.cfg.params.gravity,
            heading_error: 0.0,
            cond: Conditioning {
                twr: sh.max_twr,
                view_offset_deg: 0.0,
            },
            sampling: sh.cfg.conditioning.sampling,
            rng: ChaCha8Rng::seed_from_u64(seed),
            buffers: Vec::new(),
            lap_times: Vec::new(),
            last_gate0_time: None,
            gates_passed: 0,
            episode_return: 0.0,
            done: false,
            sh,
        };
        env.reset_with_stream(seed, stream);
        env
    }

    /// Reseeds (`ChaCha8Rng::seed_from_u64(seed)`, stream 0), refills the reset buffers and
    /// starts a new episode. Equal seeds give equal episodes.
    pub fn reset(&mut self, seed: u64) {
        self.reset_with_stream(seed, 0);
    }

    /// Like [`Self::reset`] on random stream `stream`; env `i` of a [`crate::RaceVecEnv`]
    /// uses `(seed, i)`.
    pub fn reset_with_stream(&mut self, seed: u64, stream: u64) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        self.rng = rng;
        let mut aux = ChaCha8Rng::seed_from_u64(seed ^ AUX_SEED_SALT);
        aux.set_stream(stream);
        self.aux_rng = aux;
        self.seed_buffers();
        self.reset_episode();
    }

    fn seed_buffers(&mut self) {
        let sh = self.sh.clone();
        let hover = sh.cfg.params.hover_motor_speed();
        let cap = sh.cfg.reset.buffer_size;
        self.buffers = sh
            .track
            .gates
            .iter()
            .map(|g| {
                let n = g.normal();
                let p = clamp_into_box(&sh.track, g.center_vec() - n * sh.cfg.reset.seed_distance);
                let mut s = QuadState::at_rest(p, hover);
                s.q_world_body = quat_from_yaw(g.heading_deg.to_radians());
                let mut r = StateRing {
                    items: Vec::with_capacity(cap),
                    next: 0,
                    cap,
                };
                r.push(s);
                r
            })
            .collect();
    }

    /// Starts a new episode with this env's own random stream: conditioning drawn (unless
    /// fixed), then the track start pose with probability `start_probability`, otherwise a
    /// uniformly chosen gate and a uniformly chosen state from its buffer; then the bounded
    /// perturbation of [`crate::ResetConfig`].
    pub fn reset_episode(&mut self) {
        let sh = self.sh.clone();
        let cfg = &sh.cfg;
        self.cond =
            Conditioning::sample(&cfg.conditioning, self.sampling, sh.max_twr, &mut self.rng);
        let from_start = self.rng.gen::<f64>() < cfg.reset.start_probability;
        let (mut s, gate) = if from_start {
            (self.start_state(), 0)
        } else {
            let g = self.rng.gen_range(0..sh.gates.len());
            let buf = &self.buffers[g];
            let k = self.rng.gen_range(0..buf.items.len());
            (buf.items[k], g)
        };
        let r = &cfg.reset;
        let mut noise = |b: f64| {
            Vector3::new(
                uniform(&mut self.rng, [-b, b]),
                uniform(&mut self.rng, [-b, b]),
                uniform(&mut self.rng, [-b, b]),
            )
        };
        let dp = noise(r.position_noise);
        let dv = noise(r.velocity_noise);
        let da = noise(r.attitude_noise);
        let dw = noise(r.rate_noise);
        s.pos_world = clamp_into_box(&sh.track, s.pos_world + dp);
        if !from_start {
            s.vel_world += dv;
            s.omega_body += dw;
        }
        s.q_world_body = quat_from_axis_angle(&da) * s.q_world_body;
        crate::math::normalize(&mut s.q_world_body);
        self.begin_episode(s, gate);
    }

    /// Starts an evaluation episode at the track's start pose (at rest, hover motor speed,
    /// next gate 0), without perturbation and without drawing a new conditioning.
    pub fn reset_at_start(&mut self) {
        let s = self.start_state();
        self.begin_episode(s, 0);
    }

    /// Starts an episode from an arbitrary state with `next_gate` as the target; the
    /// conditioning is kept.
    pub fn reset_to_state(&mut self, state: QuadState, next_gate: usize) {
        let g = next_gate % self.sh.gates.len();
        self.begin_episode(state, g);
    }

    /// Overwrites the vehicle state mid-episode (time, gate progress and laps are kept);
    /// the progress reference distance is reset to the new position. For tests and tools.
    pub fn set_state(&mut self, state: QuadState) {
        self.state = state;
        self.d_prev = (self.sh.gates[self.next_gate].center - state.pos_world).norm();
        self.heading_error = self.compute_heading_error();
    }

    fn start_state(&self) -> QuadState {
        let st = &self.sh.track.start;
        let mut s = QuadState::at_rest(
            Vector3::from(st.position),
            self.sh.cfg.params.hover_motor_speed(),
        );
        s.q_world_body = quat_from_yaw(st.yaw_deg.to_radians());
        s
    }

    fn begin_episode(&mut self, s: QuadState, gate: usize) {
        if self.sh.randomize {
            self.draw_plant();
        }
        // (cleared also when this episode has no latency: a snapshot holds exactly the
        // pipeline its latency needs)
        self.commands.clear();
        if self.latency > 0 {
            let hover = Command {
                c: self.sh.cfg.params.gravity,
                omega_ref: Vector3::zeros(),
            };
            self.commands
                .extend(std::iter::repeat_n(hover, self.command_capacity()));
        }
        self.state = s;
        self.time = 0.0;
        self.steps = 0;
        self.next_gate = gate;
        self.d_prev = (self.sh.gates[gate].center - s.pos_world).norm();
        self.prev_action = [0.0; 4];
        self.c_applied = self.sh.cfg.params.gravity;
        self.c_requested = self.c_applied;
        self.lap_times.clear();
        self.last_gate0_time = None;
        self.gates_passed = 0;
        self.episode_return = 0.0;
        self.done = false;
        self.heading_error = self.compute_heading_error();
        self.draw_noise();
    }

    /// Draws this episode's plant and latency from the randomization ranges.
    fn draw_plant(&mut self) {
        let cfg = &self.sh.cfg;
        let r = &cfg.randomization;
        if r.probability < 1.0 && self.aux_rng.gen::<f64>() >= r.probability {
            self.plant = self.sh.plant0.clone();
            self.latency = cfg.action_latency_steps;
            self.quad = self.sh.quad.clone();
            return;
        }
        self.plant = PlantFactors::sample(&cfg.model_error, r, &mut self.aux_rng);
        let [lo, hi] = r.action_latency_steps;
        let extra = if lo == hi {
            lo
        } else {
            self.aux_rng.gen_range(lo..=hi)
        };
        self.latency = cfg.action_latency_steps + extra;
        self.rebuild_quad();
    }

    fn rebuild_quad(&mut self) {
        let (plant, ctrl) = self.plant.apply(&self.sh.cfg.params);
        // validated for every factor in the ranges by EnvConfig::validate
        self.quad = Quadrotor::build(plant, RateController::new(&ctrl));
    }

    /// Commands kept for the latency pipeline: the oldest one still needed is
    /// `ceil(latency / substeps)` policy steps old.
    fn command_capacity(&self) -> usize {
        self.latency / self.sh.substeps + 2
    }

    fn draw_noise(&mut self) {
        if !self.sh.noisy {
            return;
        }
        let n = self.sh.noise_sd;
        let rng = &mut self.aux_rng;
        let mut v = |sd: f64| {
            if sd == 0.0 {
                return Vector3::zeros();
            }
            Vector3::from_fn(|_, _| sd * rng.sample::<f64, _>(StandardNormal))
        };
        self.noise = NoiseDraw {
            position: v(n.position),
            velocity: v(n.velocity),
            attitude: v(n.attitude),
            body_rates: v(n.body_rates),
        };
    }

    /// Applies one action (policy step). See the module docs. After an episode ended the
    /// caller must reset; stepping a finished env continues the dynamics regardless.
    ///
    /// # Shapes
    /// `action`: 4, `[thrust, roll rate, pitch rate, yaw rate]`, each nominally in `[-1, 1]`.
    pub fn step(&mut self, action: &[f32; 4]) -> StepResult {
        let sh = self.sh.clone();
        let cfg = &sh.cfg;
        let a = action.map(|x| if x.is_nan() { 0.0 } else { x.clamp(-1.0, 1.0) });
        let c_req = (a[0] as f64 + 1.0) * 0.5 * sh.c_max;
        let rate_max = self.quad.controller().rate_max();
        let w_ref = Vector3::new(
            a[1] as f64 * rate_max.x,
            a[2] as f64 * rate_max.y,
            a[3] as f64 * rate_max.z,
        );
        let c_twr = (self.cond.twr * cfg.params.gravity).min(sh.c_max);
        let c_app = if cfg.thrust_limit.clamps() {
            c_req.min(c_twr)
        } else {
            c_req
        };
        let rw: &RewardConfig = &cfg.reward;

        let mut reward = 0.0;
        // metres flown toward the next gate this step (across a gate pass: to it, then to the next)
        let mut progress_m = 0.0;
        let mut crash = None;
        let mut passed = 0;
        let mut lap = None;
        let wbox = &sh.track.world_box;
        // Gates that cannot be reached within this policy step are skipped: the displacement
        // over T = substeps * dt is at most |v| T + a_max T^2 / 2 with
        // a_max = max(500, 2 (c_max + g)) m/s^2 (far above thrust + gravity + drag at racing
        // speeds; a residual model with forces beyond that would break the bound), plus 0.1 m.
        // NaN distances keep the gate active. Tracks with more than 64 gates check all gates.
        let horizon = sh.substeps as f64 * sh.dt;
        let reach =
            self.state.vel_world.norm() * horizon + 0.5 * sh.a_max * horizon * horizon + 0.1;
        let cull = sh.gates.len() <= 64;
        let mut active: u64 = 0;
        if cull {
            for (i, g) in sh.gates.iter().enumerate() {
                let d = (g.center - self.state.pos_world).norm();
                if d.is_nan() || d <= reach + g.half_outer * std::f64::consts::SQRT_2 {
                    active |= 1 << i;
                }
            }
        }
        if self.latency > 0 {
            self.commands.push_back(Command {
                c: c_app,
                omega_ref: w_ref,
            });
            if self.commands.len() > self.command_capacity() {
                self.commands.pop_front();
            }
        }
        for j in 0..sh.substeps {
            let p0 = self.state.pos_world;
            if self.latency == 0 {
                self.quad.step_ctbr(&mut self.state, c_app, &w_ref, sh.dt);
            } else {
                // the command issued `age` policy steps ago is the one due at tick j
                let age = if j >= self.latency {
                    0
                } else {
                    (self.latency - j).div_ceil(sh.substeps)
                };
                let cmd = self.commands[self.commands.len() - 1 - age];
                self.quad
                    .step_ctbr(&mut self.state, cmd.c, &cmd.omega_ref, sh.dt);
            }
            let t0 = self.time;
            self.time += sh.dt;
            let p1 = self.state.pos_world;
            for i in 0..sh.gates.len() {
                if cull && active & (1u64 << i) == 0 {
                    continue;
                }
                let g = &sh.gates[i];
                match g.crossing(&p0, &p1) {
                    Crossing::None => {}
                    Crossing::Forward { t } => {
                        if i == self.next_gate {
                            let pp = p0 + (p1 - p0) * t;
                            let d_pass = (g.center - pp).norm();
                            reward += rw.progress * (self.d_prev - d_pass);
                            progress_m += self.d_prev - d_pass;
                            let tp = t0 + t * sh.dt;
                            if i == 0 {
                                if let Some(t_last) = self.last_gate0_time {
                                    self.lap_times.push(tp - t_last);
                                    lap = Some(tp - t_last);
                                }
                                self.last_gate0_time = Some(tp);
                            }
                            passed += 1;
                            self.gates_passed += 1;
                            self.next_gate = (i + 1) % sh.gates.len();
                            self.d_prev = (sh.gates[self.next_gate].center - pp).norm();
                            let n = sh.gates.len();
                            self.buffers[self.next_gate % n].push(self.state);
                        }
                    }
                    Crossing::Collision { .. } => {
                        crash = Some(CrashKind::Gate { gate: i });
                        break;
                    }
                }
            }
            if crash.is_none() && cfg.miss_radius > 0.0 {
                let g = &sh.gates[self.next_gate];
                if g.missed(&p0, &p1, cfg.miss_radius) {
                    crash = Some(CrashKind::MissedGate {
                        gate: self.next_gate,
                    });
                }
            }
            if crash.is_some() {
                break;
            }
            // a non-finite state reaches the position within a step and fails the box
            // test below (NaN compares false); the full check runs once per policy step
            if p1.z < wbox.min[2] {
                crash = Some(CrashKind::Floor);
                break;
            }
            if !wbox.contains(&p1) {
                crash = Some(if self.state.is_finite() {
                    CrashKind::OutOfBounds
                } else {
                    CrashKind::NonFinite
                });
                break;
            }
        }
        if crash.is_none() && !self.state.is_finite() {
            crash = Some(CrashKind::NonFinite);
        }
        let d_now = (sh.gates[self.next_gate].center - self.state.pos_world).norm();
        if d_now.is_finite() {
            reward += rw.progress * (self.d_prev - d_now);
            progress_m += self.d_prev - d_now;
        }
        self.d_prev = d_now;
        self.heading_error = self.compute_heading_error();
        let delta = match rw.perception_angle {
            PerceptionAngle::Camera => self.heading_error,
            PerceptionAngle::Yaw => self.yaw_error(),
        };
        let aim = (rw.perception_exponent * delta.powi(4)).exp();
        reward += rw.perception * aim;
        if rw.perception_progress != 0.0 && progress_m.is_finite() {
            reward += rw.perception_progress * aim * progress_m.max(0.0);
        }
        if cfg.thrust_limit.penalizes() {
            reward -= (rw.twr_scale * (rw.twr_exponent * (c_req - c_twr) / sh.c_max).exp() - 1.0)
                .max(0.0);
        }
        if rw.body_rate != 0.0 {
            reward -= rw.body_rate * self.state.omega_body.norm_squared();
        }
        let terminated = crash.is_some();
        if terminated {
            reward -= rw.crash;
        }
        if !reward.is_finite() {
            reward = -rw.crash;
        }
        self.steps += 1;
        let truncated = !terminated && self.time >= cfg.episode_time_limit - 0.5 * sh.dt;
        self.prev_action = a;
        self.c_applied = c_app;
        self.c_requested = c_req;
        self.episode_return += reward;
        self.done = terminated || truncated;
        self.draw_noise();
        StepResult {
            reward: reward as f32,
            terminated,
            truncated,
            gates_passed: passed,
            lap_completed: lap,
            crash,
        }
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

    fn compute_heading_error(&self) -> f64 {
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

    /// Writes the observation (layout in [`crate::ObservationConfig`]) into `out`.
    ///
    /// # Shapes
    /// `out`: `obs_dim`.
    pub fn write_observation(&self, out: &mut [f32]) {
        let o = &self.sh.cfg.observation;
        let s = &self.observed_state();
        let q = &s.q_world_body;
        let mut k = 0;
        let mut put = |out: &mut [f32], v: f64| {
            out[k] = v as f32;
            k += 1;
        };
        for i in 0..3 {
            put(out, s.pos_world[i]);
        }
        let vb = rotate_inv(q, &s.vel_world) + self.noise.velocity;
        for i in 0..3 {
            put(out, vb[i]);
        }
        let r = rotation_matrix(q);
        for i in 0..3 {
            for j in 0..3 {
                put(out, r[(i, j)]);
            }
        }
        if o.body_rates == Toggle::On {
            for i in 0..3 {
                put(out, s.omega_body[i]);
            }
        }
        let fr = |v: Vector3<f64>| match o.frame {
            ObsFrame::World => v,
            ObsFrame::Body => rotate_inv(q, &v),
        };
        let n = self.sh.gates.len();
        let g = &self.sh.gates[self.next_gate];
        let g2 = &self.sh.gates[(self.next_gate + 1) % n];
        match o.gate {
            GateEncoding::Center => {
                let v = fr(g.center - s.pos_world);
                for i in 0..3 {
                    put(out, v[i]);
                }
                if o.next_next == Toggle::On {
                    let v = fr(g2.center - g.center);
                    for i in 0..3 {
                        put(out, v[i]);
                    }
                }
            }
            GateEncoding::Corners => {
                for c in &g.corners {
                    let v = fr(c - s.pos_world);
                    for i in 0..3 {
                        put(out, v[i]);
                    }
                }
                if o.next_next == Toggle::On {
                    for (c2, c) in g2.corners.iter().zip(&g.corners) {
                        let v = fr(c2 - c);
                        for i in 0..3 {
                            put(out, v[i]);
                        }
                    }
                }
            }
        }
        if o.previous_action == Toggle::On {
            for a in self.prev_action {
                put(out, a as f64);
            }
        }
        debug_assert_eq!(k, self.sh.obs_dim);
    }

    /// The state estimate the observation is computed from: the true state with this step's
    /// observation noise on position, attitude and body rates (the body-velocity noise is
    /// added in the body frame by [`Self::write_observation`]).
    fn observed_state(&self) -> QuadState {
        let mut s = self.state;
        if self.sh.noisy {
            let n = &self.noise;
            s.pos_world += n.position;
            s.q_world_body *= quat_from_axis_angle(&n.attitude);
            crate::math::normalize(&mut s.q_world_body);
            s.omega_body += n.body_rates;
        }
        s
    }

    /// The observation as a new vector (convenience; [`Self::write_observation`] does not allocate).
    pub fn observation(&self) -> Vec<f32> {
        let mut v = vec![0.0; self.sh.obs_dim];
        self.write_observation(&mut v);
        v
    }

    /// Writes the conditioning vector (layout in [`crate::conditioning`]) into `out`.
    ///
    /// # Shapes
    /// `out`: `cond_dim`.
    pub fn write_conditioning(&self, out: &mut [f32]) {
        self.cond.write(self.sh.cfg.conditioning.kind, out);
    }

    /// Sets the conditioning now (the user turns the knob mid-flight); it holds until the
    /// next [`Self::reset_episode`], which draws a new one unless sampling is fixed.
    ///
    /// # Shapes
    /// `cond`: `cond_dim`.
    pub fn set_conditioning(&mut self, cond: &[f32]) -> Result<()> {
        self.cond = Conditioning::read(self.sh.cfg.conditioning.kind, cond, self.cond)?;
        self.heading_error = self.compute_heading_error();
        Ok(())
    }

    /// Sets the conditioning from physical values.
    pub fn set_conditioning_values(&mut self, cond: Conditioning) {
        self.cond = cond;
        self.heading_error = self.compute_heading_error();
    }

    /// Chooses how later episodes draw their conditioning (e.g. `Fixed` for evaluation).
    pub fn set_sampling(&mut self, sampling: ConditioningSampling) {
        self.sampling = sampling;
    }

    /// Length of the observation.
    pub fn obs_dim(&self) -> usize {
        self.sh.obs_dim
    }
    /// Length of the conditioning vector.
    pub fn cond_dim(&self) -> usize {
        self.sh.cond_dim
    }
    /// Action length (4).
    pub fn action_dim(&self) -> usize {
        4
    }
    /// The full vehicle state.
    pub fn state(&self) -> &QuadState {
        &self.state
    }
    /// Episode time (s).
    pub fn time(&self) -> f64 {
        self.time
    }
    /// Policy steps in this episode.
    pub fn episode_length(&self) -> u32 {
        self.steps
    }
    /// Undiscounted return so far.
    pub fn episode_return(&self) -> f64 {
        self.episode_return
    }
    /// Index (0-based) of the gate to pass next.
    pub fn next_gate(&self) -> usize {
        self.next_gate
    }
    /// Gates passed in this episode.
    pub fn gates_passed(&self) -> u32 {
        self.gates_passed
    }
    /// Lap times (s) completed in this episode.
    pub fn lap_times(&self) -> &[f64] {
        &self.lap_times
    }
    /// Thrust applied in the last step, after the clamp (m/s^2).
    pub fn last_thrust_cmd(&self) -> f64 {
        self.c_applied
    }
    /// Thrust requested by the last action, before the clamp (m/s^2).
    pub fn last_thrust_requested(&self) -> f64 {
        self.c_requested
    }
    /// Last action, clipped.
    pub fn last_action(&self) -> [f32; 4] {
        self.prev_action
    }
    /// Angle `delta_cam` (rad) between the camera axis and the desired viewing direction, as
    /// used by `r_perc`.
    pub fn heading_error(&self) -> f64 {
        self.heading_error
    }
    /// The conditioning in effect.
    pub fn conditioning(&self) -> Conditioning {
        self.cond
    }
    /// Whether the last step ended the episode.
    pub fn is_done(&self) -> bool {
        self.done
    }
    /// The track.
    pub fn track(&self) -> &Track {
        &self.sh.track
    }
    /// The configuration.
    pub fn config(&self) -> &EnvConfig {
        &self.sh.cfg
    }
    /// The vehicle flown in this episode: the plant (the model times this episode's
    /// [`PlantFactors`]) with its rate controller. The plain model when no model error or
    /// randomization is configured.
    pub fn quadrotor(&self) -> &Quadrotor {
        &self.quad
    }
    /// Maximum mass-normalized thrust `c_max` (m/s^2).
    pub fn c_max(&self) -> f64 {
        self.sh.c_max
    }
    /// The conditioning configuration.
    pub fn conditioning_config(&self) -> &ConditioningConfig {
        &self.sh.cfg.conditioning
    }
    /// The conditioning kind.
    pub fn conditioning_kind(&self) -> ConditioningKind {
        self.sh.cfg.conditioning.kind
    }
    /// The thrust-limit mode.
    pub fn thrust_limit(&self) -> ThrustLimitMode {
        self.sh.cfg.thrust_limit
    }
    /// Motor speeds (rad/s).
    pub fn motor_speeds(&self) -> Vector4<f64> {
        self.state.motor_speeds
    }
    /// This episode's plant factors ([`crate::perturb`]).
    pub fn plant_factors(&self) -> &PlantFactors {
        &self.plant
    }
    /// This episode's command latency (physics steps).
    pub fn action_latency_steps(&self) -> usize {
        self.latency
    }

    /// Everything that changes while the env runs (vehicle state, episode bookkeeping, both
    /// random streams, reset buffers, this episode's plant, latency pipeline and noise
    /// draw), for an exact resume: [`Self::restore`] on an env built from the same config
    /// continues bit for bit.
    pub fn snapshot(&self) -> RaceEnvSnapshot {
        RaceEnvSnapshot {
            state: self.state,
            time: self.time,
            steps: self.steps,
            next_gate: self.next_gate,
            d_prev: self.d_prev,
            prev_action: self.prev_action,
            c_applied: self.c_applied,
            c_requested: self.c_requested,
            heading_error: self.heading_error,
            twr: self.cond.twr,
            view_offset_deg: self.cond.view_offset_deg,
            sampling: self.sampling,
            rng: self.rng.clone(),
            aux_rng: self.aux_rng.clone(),
            buffers: self.buffers.clone(),
            lap_times: self.lap_times.clone(),
            last_gate0_time: self.last_gate0_time,
            gates_passed: self.gates_passed,
            episode_return: self.episode_return,
            done: self.done,
            plant: self.plant.clone(),
            latency: self.latency,
            commands: self.commands.iter().copied().collect(),
            noise: self.noise,
        }
    }

    /// Restores a [`Self::snapshot`]; errors (and leaves `self` unchanged) if it does not
    /// fit this env's config (gate count, buffer capacity, latency pipeline).
    pub fn restore(&mut self, snap: &RaceEnvSnapshot) -> Result<()> {
        let bad = |why: String| invalid("env state", why);
        let gates = self.sh.gates.len();
        if snap.buffers.len() != gates || snap.next_gate >= gates {
            return Err(bad(format!(
                "saved for a track with {} gates (next gate {}), this track has {gates}",
                snap.buffers.len(),
                snap.next_gate
            )));
        }
        let cap = self.sh.cfg.reset.buffer_size;
        if let Some(b) = snap
            .buffers
            .iter()
            .find(|b| b.cap != cap || b.items.is_empty() || b.items.len() > cap || b.next >= cap)
        {
            return Err(bad(format!(
                "a reset buffer of capacity {} with {} states, this config's capacity is {cap}",
                b.cap,
                b.items.len()
            )));
        }
        let want = if snap.latency > 0 {
            snap.latency / self.sh.substeps + 2
        } else {
            0
        };
        if snap.commands.len() != want {
            return Err(bad(format!(
                "{} queued commands for a latency of {} steps (expected {want})",
                snap.commands.len(),
                snap.latency
            )));
        }
        let old_plant = std::mem::replace(&mut self.plant, snap.plant.clone());
        if self.plant != old_plant {
            let (plant, ctrl) = self.plant.apply(&self.sh.cfg.params);
            if let Err(e) = plant.validate().and_then(|_| ctrl.validate()) {
                self.plant = old_plant;
                return Err(bad(format!("its plant is not valid: {e}")));
            }
            self.rebuild_quad();
        }
        self.state = snap.state;
        self.time = snap.time;
        self.steps = snap.steps;
        self.next_gate = snap.next_gate;
        self.d_prev = snap.d_prev;
        self.prev_action = snap.prev_action;
        self.c_applied = snap.c_applied;
        self.c_requested = snap.c_requested;
        self.heading_error = snap.heading_error;
        self.cond = Conditioning {
            twr: snap.twr,
            view_offset_deg: snap.view_offset_deg,
        };
        self.sampling = snap.sampling;
        self.rng = snap.rng.clone();
        self.aux_rng = snap.aux_rng.clone();
        self.buffers = snap.buffers.clone();
        self.lap_times = snap.lap_times.clone();
        self.last_gate0_time = snap.last_gate0_time;
        self.gates_passed = snap.gates_passed;
        self.episode_return = snap.episode_return;
        self.done = snap.done;
        self.latency = snap.latency;
        self.commands = snap.commands.iter().copied().collect();
        self.noise = snap.noise;
        Ok(())
    }

    /// Steps with an action slice, checking its length.
    pub fn try_step(&mut self, action: &[f32]) -> Result<StepResult> {
        let a: [f32; 4] = action.try_into().map_err(|_| QuadsimError::Shape {
            what: "action",
            expected: 4,
            got: action.len(),
        })?;
        Ok(self.step(&a))
    }
}

/// The mutable state of a [`RaceEnv`] ([`RaceEnv::snapshot`]); serde-serializable, fields
/// private.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RaceEnvSnapshot {
    state: QuadState,
    time: f64,
    steps: u32,
    next_gate: usize,
    d_prev: f64,
    prev_action: [f32; 4],
    c_applied: f64,
    c_requested: f64,
    heading_error: f64,
    twr: f64,
    view_offset_deg: f64,
    sampling: ConditioningSampling,
    rng: ChaCha8Rng,
    aux_rng: ChaCha8Rng,
    buffers: Vec<StateRing>,
    lap_times: Vec<f64>,
    last_gate0_time: Option<f64>,
    gates_passed: u32,
    episode_return: f64,
    done: bool,
    plant: PlantFactors,
    latency: usize,
    commands: Vec<Command>,
    noise: NoiseDraw,
}

fn clamp_into_box(track: &Track, p: Vector3<f64>) -> Vector3<f64> {
    let b = &track.world_box;
    let m = 0.1;
    // max/min instead of clamp: a box thinner than 2 m must not panic
    Vector3::new(
        p.x.min(b.max[0] - m).max(b.min[0] + m),
        p.y.min(b.max[1] - m).max(b.min[1] + m),
        p.z.min(b.max[2] - m).max(b.min[2] + m),
    )
}
