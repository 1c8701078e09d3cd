//! The racing task on one vehicle ([`RaceEnv`]): observation, action mapping, reward,
//! resets, lap timing and conditioning (paper Sec. III-B, docs/DESIGN.md section 5).
//!
//! **Action** `a` in `[-1, 1]^4` (clipped; NaN read as 0): collective mass-normalized thrust
//! `c_req = (a0 + 1) / 2 * c_act` (m/s^2; `c_act` is the policy's
//! [`EnvConfig::thrust_action_max`], by default the airframe's `c_max`, 44.6) and body-rate
//! set-point `omega_ref = (a1, a2, a3) * body_rate_max` (rad/s). With a clamping
//! [`ThrustLimitMode`], the applied thrust is `min(c_req, c_twr)`, `c_twr = min(twr g, c_max)`;
//! with [`ThrustLimitMode::Scale`], `c_req = (a0 + 1) / 2 * c_twr` instead.
//! The low-level controller runs at every physics step.
//!
//! **Step**: `substeps` physics steps (RK4, default 20 x 1 ms), each followed by gate
//! crossing tests on the segment between the two positions and the world box / floor test.
//! Reward as in [`crate::RewardConfig`]. A crash (floor, box, gate frame, backwards through a gate,
//! past the next gate beside its frame within `miss_radius`, non-finite state) sets `terminated`; reaching the time limit sets `truncated`.
//!
//! **Laps**: a lap is the time between two consecutive passes of gate 1 (index 0), pass
//! times interpolated inside the physics step (flying laps).
//!
//! **Files** (one concern each, all `impl RaceEnv` blocks on the same type): `action.rs`
//! (action to command, thrust clamp, latency pipeline), `gates.rs` (gate crossing, laps,
//! world box), `reward.rs` (paper eq. 3), `observation.rs` (observation and its noise),
//! `reset.rs` (reset buffers, episode starts, randomized plant), `snapshot.rs` (exact resume),
//! `state.rs` (the state's own types and the snapshot formats: plain data that the other
//! files use and that uses none of them); this file holds the env's types, the step that
//! joins them and the accessors.

mod action;
mod gates;
mod observation;
mod reset;
mod reward;
mod snapshot;
mod state;

pub use state::{RaceEnvSnapshot, RaceEnvSnapshotV1, RaceEnvSnapshotV2};

use crate::conditioning::{
    Conditioning, ConditioningConfig, ConditioningKind, ConditioningSampling,
};
use crate::config::{EnvConfig, ThrustLimitMode};
use crate::dynamics::{QuadState, Quadrotor};
use crate::error::{QuadsimError, Result};
use crate::figures::{airframe_figures, AIRFRAME_FIGURES};
use crate::observation::ObservationLayout;
use crate::params::QuadParams;
use crate::perturb::{ObservationNoise, PlantFactors};
use crate::track::{GateGeom, Track};
use nalgebra::{Vector3, Vector4};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use state::{Command, NoiseDraw, StateRing};
use std::collections::VecDeque;
use std::sync::Arc;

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

/// Immutable data of an environment, the same for all environments of a batch (each holds its
/// own copy, [`crate::RaceVecEnv::new`]).
#[derive(Clone, Debug)]
pub struct EnvShared {
    cfg: EnvConfig,
    /// The plant with the fixed model error and the model's controller: every episode's
    /// vehicle when randomization is off.
    quad: Quadrotor,
    /// The model itself (no model error, the reference drag where recorded): the thrust
    /// adaptation's prediction.
    model: Quadrotor,
    plant0: PlantFactors,
    randomize: bool,
    /// Whether the randomized airframe is described ([`crate::Randomization::described`]).
    described: bool,
    /// The airframe figures of `cfg.params` ([`crate::figures`]).
    figures: [f32; AIRFRAME_FIGURES],
    /// Observation noise in effect (the env's and, when randomizing, the randomization's).
    noise_sd: ObservationNoise,
    noisy: bool,
    track: Track,
    gates: Vec<GateGeom>,
    substeps: usize,
    dt: f64,
    /// The airframe's `c_max` (m/s^2): the thrust clamp's ceiling.
    c_max: f64,
    /// `c_act` (m/s^2): what a thrust action of +1 asks for ([`EnvConfig::thrust_action_max`]).
    c_act: f64,
    max_twr: f64,
    camera_axis_body: Vector3<f64>,
    /// Where the observation's blocks sit (from `cfg.observation`).
    layout: ObservationLayout,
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
        // the adaptation's prediction: the airframe, with the policy's reference drag where
        // its config records one (`ThrustAdaptation::reference_residual`)
        let mut model_params = cfg.params.clone();
        if let Some(r) = cfg.thrust_adaptation.reference_residual {
            model_params.residual = r;
        }
        let model = Quadrotor::new(model_params)?;
        if let Some(g) = track
            .gates
            .iter()
            .find(|g| cfg.body_radius >= 0.5 * g.opening)
        {
            return Err(crate::error::invalid(
                "body_radius",
                format!(
                    "must be below half of every gate's opening ({} m), got {} m",
                    0.5 * g.opening,
                    cfg.body_radius
                ),
            ));
        }
        let gates = track
            .gates
            .iter()
            .map(|g| GateGeom::for_body(g, cfg.body_radius))
            .collect();
        let axis = Vector3::from(cfg.camera_axis_body).normalize();
        let layout = cfg.observation.layout();
        Ok(Self {
            substeps: cfg.substeps(),
            dt: cfg.physics_dt,
            c_max: cfg.params.c_max(),
            c_act: cfg.thrust_action_scale(),
            max_twr: cfg.params.max_twr(),
            camera_axis_body: axis,
            obs_dim: layout.dim(),
            layout,
            cond_dim: cfg.conditioning.kind.dim(),
            a_max: (2.0 * (cfg.params.c_max() + cfg.params.gravity)).max(500.0),
            randomize: cfg.randomization.is_active(),
            described: cfg.randomization.described,
            figures: airframe_figures(&cfg.params).map(|x| x as f32),
            noise_sd,
            noisy: noise_sd.is_active(),
            plant0,
            quad,
            model,
            track,
            gates,
            cfg,
        })
    }
}

impl EnvShared {
    /// The drawn factors of an episode that draws nothing: the model error's, or with
    /// described airframes none (the described airframe is `params`).
    fn base_factors(&self) -> PlantFactors {
        if self.described {
            PlantFactors::default()
        } else {
            self.plant0.clone()
        }
    }

    /// The episode vehicle that drawn factors `f` make: `(plant, controller model, described
    /// airframe)`. Unmodelled, the plant is `params` times `f` and the flight stack knows
    /// `params`; described, the airframe `D` is `params` times `f` (its rate gains scaled
    /// too), the flight stack knows `D`, and the plant is `D` times the model error.
    fn vehicle(&self, f: &PlantFactors) -> (QuadParams, QuadParams, QuadParams) {
        let params = &self.cfg.params;
        if !self.described {
            let (plant, ctrl) = f.apply(params);
            return (plant, ctrl, params.clone());
        }
        let (body, ctrl) = f.apply(params);
        let airframe = QuadParams {
            rate_gains: ctrl.rate_gains,
            ..body
        };
        let (plant, ctrl) = self.plant0.apply(&airframe);
        (plant, ctrl, airframe)
    }
}

/// What the physics ticks of one policy step add up to, before the end-of-step reward.
#[derive(Clone, Copy, Debug, Default)]
struct StepTally {
    /// Progress paid at gate passes (the end-of-step terms come later).
    reward: f64,
    /// Metres flown toward the next gate at gate passes (to the crossing point each time).
    progress_m: f64,
    /// Cause of termination, if any.
    crash: Option<CrashKind>,
    /// Gates passed.
    passed: u32,
    /// Lap completed, if any (s).
    lap: Option<f64>,
}

/// One racing environment. See the module docs.
#[derive(Clone, Debug)]
pub struct RaceEnv {
    sh: Arc<EnvShared>,
    /// This episode's vehicle (the shared one unless randomized).
    quad: Quadrotor,
    /// This episode's drawn factors: the plant's ([`PlantFactors`], model error included),
    /// or with described airframes the described airframe's (the model error acts on top).
    plant: PlantFactors,
    /// This episode's airframe figures (the described airframe's; `cfg.params`' otherwise).
    figures: [f32; AIRFRAME_FIGURES],
    /// This episode's thrust ceiling `c_max` (m/s^2): the described airframe's.
    c_ceiling: f64,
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
    /// Observation history (`observation.history` entries of
    /// [`crate::observation::HISTORY_ENTRY`] floats, newest first; empty without).
    history: Vec<f32>,
    c_applied: f64,
    c_requested: f64,
    /// The thrust adaptation's estimate `k_hat` (1 when off; [`crate::adaptation`]).
    thrust_scale: f64,
    heading_error: f64,
    cond: Conditioning,
    /// Where a ramped knob change ([`crate::KnobChanges::ramp_per_s`]) is heading, while it
    /// runs.
    knob_target: Option<Conditioning>,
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
            plant: sh.base_factors(),
            figures: sh.figures,
            c_ceiling: sh.c_max,
            latency: sh.cfg.action_latency_steps,
            commands: VecDeque::new(),
            noise: NoiseDraw::default(),
            // both random streams are seeded by `reset_with_stream` below
            aux_rng: ChaCha8Rng::seed_from_u64(0),
            state: QuadState::at_rest(Vector3::zeros(), hover),
            time: 0.0,
            steps: 0,
            next_gate: 0,
            d_prev: 0.0,
            prev_action: [0.0; 4],
            history: Vec::new(),
            c_applied: sh.cfg.params.gravity,
            c_requested: sh.cfg.params.gravity,
            thrust_scale: 1.0,
            heading_error: 0.0,
            cond: Conditioning {
                twr: sh.max_twr,
                view_offset_deg: 0.0,
            },
            knob_target: None,
            sampling: sh.cfg.conditioning.sampling,
            rng: ChaCha8Rng::seed_from_u64(0),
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

    /// Applies one action (policy step). See the module docs. After an episode ended the
    /// caller must reset; stepping a finished env continues the dynamics regardless.
    ///
    /// # Shapes
    /// `action`: 4, `[thrust, roll rate, pitch rate, yaw rate]`, each nominally in `[-1, 1]`.
    pub fn step(&mut self, action: &[f32; 4]) -> StepResult {
        let sh = self.sh.clone();
        let cfg = &sh.cfg;
        let m = self.map_action(action);
        self.push_history(&m.a);
        let mut tally = StepTally::default();
        let mask = self.reachable_gates();
        self.queue_command(&m);
        let adapt = cfg.thrust_adaptation.enabled;
        let v0 = self.state.vel_world;
        let (mut t_sum, mut o_sum, mut ticks) = (Vector3::zeros(), Vector3::zeros(), 0usize);
        for j in 0..sh.substeps {
            let p0 = self.state.pos_world;
            self.integrate_tick(j, &m);
            if adapt {
                let (t, o) = self.model_accelerations();
                t_sum += t;
                o_sum += o;
                ticks += 1;
            }
            let t0 = self.time;
            self.time += sh.dt;
            let p1 = self.state.pos_world;
            self.cross_gates(&sh, &p0, &p1, t0, mask, &mut tally);
            if tally.crash.is_some() {
                break;
            }
            tally.crash = self.bounds_crash(&p1);
            if tally.crash.is_some() {
                break;
            }
        }
        if tally.crash.is_none() && !self.state.is_finite() {
            tally.crash = Some(CrashKind::NonFinite);
        }
        // `ticks` counts the ticks integrated, at least one (`substeps >= 1`) when `adapt`
        if adapt {
            let span = ticks as f64 * sh.dt;
            let n = ticks as f64;
            self.thrust_scale = cfg.thrust_adaptation.update(
                self.thrust_scale,
                span,
                &((self.state.vel_world - v0) / span),
                &(t_sum / n),
                &(o_sum / n),
            );
        }
        let terminated = tally.crash.is_some();
        let reward = self.finish_reward(&sh, &tally, m.c_req, m.c_twr, terminated);
        self.steps += 1;
        let truncated = !terminated && self.time >= cfg.episode_time_limit - 0.5 * sh.dt;
        if !(terminated || truncated) {
            self.maybe_change_knob(&sh);
        }
        self.prev_action = m.a;
        self.c_applied = m.c_app;
        self.c_requested = m.c_req;
        self.episode_return += reward;
        self.done = terminated || truncated;
        self.draw_noise();
        StepResult {
            reward: reward as f32,
            terminated,
            truncated,
            gates_passed: tally.passed,
            lap_completed: tally.lap,
            crash: tally.crash,
        }
    }

    /// A knob change of [`crate::conditioning::KnobChanges`] when one is due after this
    /// step: `Uniform` sampling only (training), from this env's random stream. With
    /// `ramp_per_s` a change sets the target of a ramp, which moves the knob one step each
    /// policy step.
    fn maybe_change_knob(&mut self, sh: &EnvShared) {
        let cfg = &sh.cfg.conditioning;
        let (Some(ch), ConditioningSampling::Uniform) = (&cfg.changes, self.sampling) else {
            return;
        };
        if let (Some(target), Some(rate)) = (self.knob_target, ch.ramp_per_s) {
            let dt = 1.0 / sh.cfg.policy_rate_hz;
            (self.cond, self.knob_target) = self.cond.ramp_toward(target, cfg, rate, dt);
        }
        if self.steps % ch.period_steps(sh.cfg.policy_rate_hz) != 0 {
            return;
        }
        if self.rng.gen::<f64>() < ch.probability {
            let from = self.knob_target.unwrap_or(self.cond);
            let next = from.changed(cfg, ch, sh.max_twr, &mut self.rng);
            match ch.ramp_per_s {
                Some(_) => self.knob_target = (next != self.cond).then_some(next),
                None => self.cond = next,
            }
        }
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
        self.knob_target = None;
        self.heading_error = self.compute_heading_error();
        Ok(())
    }

    /// Sets the conditioning from physical values.
    pub fn set_conditioning_values(&mut self, cond: Conditioning) {
        self.cond = cond;
        self.knob_target = None;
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
    /// The thrust adaptation's current estimate `k_hat` of plant over model thrust
    /// acceleration (1 when adaptation is off; [`crate::adaptation`]).
    pub fn thrust_scale(&self) -> f64 {
        self.thrust_scale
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
    /// Maximum mass-normalized thrust `c_max` (m/s^2) of the airframe described for this
    /// episode: the thrust clamp's ceiling.
    pub fn c_max(&self) -> f64 {
        self.c_ceiling
    }
    /// This episode's airframe figures ([`crate::figures`]): those of the airframe the
    /// flight stack knows (the episode's described airframe with
    /// [`crate::Randomization::described`], `params` otherwise), as the observation's
    /// `airframe` block shows them.
    pub fn airframe_figures(&self) -> [f32; AIRFRAME_FIGURES] {
        self.figures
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
    /// This episode's drawn factors ([`crate::perturb`]): the plant's relative to `params`
    /// (model error included), or, with described airframes
    /// ([`crate::Randomization::described`]), the described airframe's relative to `params`
    /// (the model error acts on top of it).
    pub fn plant_factors(&self) -> &PlantFactors {
        &self.plant
    }
    /// This episode's command latency (physics steps).
    pub fn action_latency_steps(&self) -> usize {
        self.latency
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
