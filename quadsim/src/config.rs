//! Configuration of the racing task ([`EnvConfig`]), TOML-loadable.
//!
//! Example (every field optional; unknown fields rejected):
//!
//! ```toml
//! track = { builtin = "split_s" }     # or { file = "my_track.toml" } or [track.inline] ...
//! policy_rate_hz = 50.0
//! physics_dt = 0.001
//! episode_time_limit = 20.0
//! thrust_limit = "penalty_and_clamp"
//! action_latency_steps = 0             # command delay, physics steps (crate::perturb)
//! [conditioning]
//! kind = "twr"
//! twr_range = [1.6, 4.5]
//! sampling = "uniform"                 # or { fixed = { twr = 3.0, view_offset_deg = 0.0 } }
//! twr_sample_range = [1.6, 2.0]        # draw from part of twr_range (encoding unchanged)
//! [reward]
//! perception = 0.025
//! [observation]
//! gate = "corners"
//! [params]
//! mass = 0.807
//! # the simulator wrong on purpose (crate::perturb); all off by default
//! [observation_noise]                   # standard deviations
//! position = 0.0
//! [model_error]                         # plant = model x factors
//! mass = 1.0
//! [randomization]                       # per-episode factor ranges (training)
//! mass = [1.0, 1.0]
//! ```

use crate::conditioning::ConditioningConfig;
use crate::error::{
    check_finite, check_finite_slice, check_non_negative, check_positive, check_probability,
    from_toml, invalid, prefix, read_toml, validated, Result,
};
use crate::params::QuadParams;
use crate::perturb::{ModelError, ObservationNoise, Randomization};
use crate::track::{BuiltinTrack, Track};
// the observation options live with their layout (`crate::observation`); kept here too, where
// they were first defined, so `quadsim::config::ObservationConfig` and the others still resolve
pub use crate::observation::{
    GateEncoding, ObsFrame, ObservationConfig, Toggle, HISTORY_ENTRY, MAX_HISTORY,
};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Largest total command latency accepted (physics steps).
pub const MAX_LATENCY_STEPS: usize = 100_000;

/// Where the track comes from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum TrackSource {
    /// One of the built-in tracks.
    Builtin(BuiltinTrack),
    /// A track TOML file (see [`crate::track`]).
    File(PathBuf),
    /// A track given inline.
    Inline(Track),
}

impl Default for TrackSource {
    fn default() -> Self {
        Self::Builtin(BuiltinTrack::SplitS)
    }
}

impl TrackSource {
    /// Loads and validates the track.
    pub fn load(&self) -> Result<Track> {
        match self {
            Self::Builtin(b) => Ok(Track::builtin(*b)),
            Self::File(p) => Track::from_toml_file(p),
            Self::Inline(t) => {
                t.validate()?;
                Ok(t.clone())
            }
        }
    }
}

/// Reward weights of paper eq. (3) plus an optional body-rate penalty.
///
/// `r = r_prog + r_perc - r_twr - r_crash - r_rate` per policy step with
/// * `r_prog = progress * (d_prev - d_now)`, `d` the distance (m) to the next gate center;
/// * `r_perc = perception * exp(perception_exponent * delta_cam^4)
///   + perception_progress * exp(perception_exponent * delta_cam^4) * max(0, d_prev - d_now)`,
///   `delta_cam` (rad, defined in [`crate::conditioning`]);
/// * `r_twr = max(twr_scale * exp(twr_exponent * (c_cmd - c_twr) / c_max) - 1, 0)`;
/// * `r_crash = crash` on a crash (which terminates);
/// * `r_rate = body_rate * |omega|^2` (omega in rad/s at the end of the step).
///
/// Why `twr_scale = 1`, `twr_exponent = 1`: with `lambda4 = 1` the penalty is exactly zero
/// for any `c_cmd <= c_twr` (no cost for staying within the limit) and grows like
/// `lambda5 * excess / c_max` just above it; since training also clamps the applied thrust
/// (`PenaltyAndClamp`), thrust above the limit never buys speed, so any positive slope teaches
/// the policy to command within the limit. A steep exponent is harmful: an untrained policy
/// commands `c_max / 2` on average, which at TWR 1.6 exceeds the limit by 15 % of `c_max`, and
/// with `lambda5 = 10` its noisy tails cost up to `e^6.5 ~ 650` per step, so the cheapest
/// behaviour found first is to crash at once (measured even with `lambda5 = 2`: the mean
/// episode length of a Split-S film*-c run fell from 70 to 37 steps over its first 500k steps).
/// With `lambda5 = 1` exceeding by 10 % of `c_max` costs 0.105 per step (a quarter of the
/// progress reward of a 20 m/s flight, 0.4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// `lambda1`, per metre of progress. Default 1.0.
    pub progress: f64,
    /// `lambda2`, perception reward scale. Default 0.025 (docs/DESIGN.md section 5: 0.02-0.05).
    pub perception: f64,
    /// `lambda3` (1/rad^4). Default -10.
    pub perception_exponent: f64,
    /// Perception reward per metre of progress (1/m), not in the paper: the progress made
    /// this step, when positive, is paid again scaled by `exp(lambda3 delta_cam^4)`, so aiming
    /// the camera pays only while racing. Default 0 (off).
    ///
    /// Why: the paper's term pays `lambda2` per step wherever the drone is, so a strong
    /// one pays for hovering with the camera on the gate. Measured (Split-S, film*-c on the
    /// viewing offset, the fast recipe, 20M steps): `perception = 0.1` and `0.25` learned to
    /// creep at 4-8 m/s with 4-12 deg heading error and never completed three laps in 40 s.
    pub perception_progress: f64,
    /// Which angle `delta` the perception terms score. Default `Camera` (the paper's
    /// `delta_cam`).
    pub perception_angle: PerceptionAngle,
    /// `lambda4`. Default 1.0 (see the type docs).
    pub twr_scale: f64,
    /// `lambda5`. Default 1.0 (see the type docs).
    pub twr_exponent: f64,
    /// Crash penalty. Default 5.0 (paper eq. 3).
    pub crash: f64,
    /// Body-rate penalty per (rad/s)^2 per step. Default 0 (not in paper eq. 3; UZH code uses
    /// around 2e-4).
    pub body_rate: f64,
    /// Exponent `alpha` of a per-TWR reward scale, not in the paper: the whole step reward
    /// (every term above, the crash included) is multiplied by `(twr_mid / twr)^alpha`, with
    /// `twr` the episode's conditioned TWR and `twr_mid` the midpoint of
    /// `conditioning.twr_range`. Default 0 (off).
    ///
    /// Why: each TWR is its own task, and multiplying one task's reward by a positive
    /// constant leaves its optimal policy unchanged, so this changes no optimum. It changes
    /// how much of each PPO batch's gradient a TWR gets: the progress reward per step grows
    /// with speed, lap speeds on Split-S grow about like `sqrt(twr)` (9.46 s at TWR 1.6
    /// against 5.29 s at 4.5), and one advantage normalization over the batch then weights the
    /// slow end of the range least. `alpha = 0.5` evens that out.
    pub twr_normalization: f64,
}

/// The angle the perception reward scores ([`RewardConfig::perception_angle`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PerceptionAngle {
    /// `delta_cam`, the full angle between the camera axis and the viewing direction
    /// ([`crate::conditioning`]), paper eq. (3).
    #[default]
    Camera,
    /// Its horizontal part, the yaw error ([`crate::task::RaceEnv::yaw_error`]): the heading
    /// the drone can hold at no cost in thrust. Not in the paper.
    ///
    /// Why: a body-fixed camera tilts with the thrust axis, and on Split-S at racing speed the
    /// tilt alone keeps `delta_cam` above about 26-32 deg on average whatever the yaw
    /// (RESULTS.md section 6), where `exp(lambda3 delta^4)` is small and the yaw earns little.
    Yaw,
    /// Both: the score is the mean of `exp(lambda3 delta^4)` over the two angles, so the yaw
    /// pays where the tilt makes the camera angle hopeless and the camera angle keeps the
    /// camera from pointing at the floor. Not in the paper.
    Both,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            progress: 1.0,
            perception: 0.025,
            perception_exponent: -10.0,
            perception_progress: 0.0,
            perception_angle: PerceptionAngle::Camera,
            twr_scale: 1.0,
            twr_exponent: 1.0,
            crash: 5.0,
            body_rate: 0.0,
            twr_normalization: 0.0,
        }
    }
}

/// How the user's TWR limit acts on the commanded thrust (paper III-B.3, docs/DESIGN.md section 5).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ThrustLimitMode {
    /// Only the `r_twr` penalty (paper training).
    Penalty,
    /// Only clamping `c` to `c_twr = twr * g` (evaluation).
    Clamp,
    /// Both: penalized on the requested thrust, and clamped.
    #[default]
    PenaltyAndClamp,
    /// The thrust action spans the user's limit: `c = (a0 + 1) / 2 * c_twr`, so full
    /// throttle means the knob's thrust at every knob setting (not in the paper). The limit
    /// holds by construction: nothing to clamp or penalize.
    Scale,
}

impl ThrustLimitMode {
    /// Whether the penalty is active.
    pub fn penalizes(self) -> bool {
        matches!(self, Self::Penalty | Self::PenaltyAndClamp)
    }
    /// Whether the clamp is active.
    pub fn clamps(self) -> bool {
        matches!(self, Self::Clamp | Self::PenaltyAndClamp)
    }
    /// Whether the thrust action is scaled to the user's limit.
    pub fn scales(self) -> bool {
        self == Self::Scale
    }
}

/// Episode resets (paper III-B.4): a random gate, a state from that gate's buffer of
/// recorded passing states, bounded uniform perturbation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ResetConfig {
    /// Capacity of each per-gate ring buffer of states, in `[1, 100000]`. Default 32.
    pub buffer_size: usize,
    /// Probability of starting from the track's start pose (at rest, perturbed) instead of a
    /// gate buffer. Default 0.1.
    pub start_probability: f64,
    /// Seeded buffer states hover this far (m) before each gate, facing it. Default 1.5.
    pub seed_distance: f64,
    /// Position perturbation bound, per axis (m). Default 0.3.
    pub position_noise: f64,
    /// Velocity perturbation bound, per axis (m/s). Default 0.5.
    pub velocity_noise: f64,
    /// Attitude perturbation bound, per axis of an axis-angle vector (rad). Default 0.15.
    pub attitude_noise: f64,
    /// Body-rate perturbation bound, per axis (rad/s). Default 0.5.
    pub rate_noise: f64,
}

impl Default for ResetConfig {
    fn default() -> Self {
        Self {
            buffer_size: 32,
            start_probability: 0.1,
            seed_distance: 1.5,
            position_noise: 0.3,
            velocity_noise: 0.5,
            attitude_noise: 0.15,
            rate_noise: 0.5,
        }
    }
}

/// Everything that defines the racing task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    /// The track. Default built-in Split-S.
    pub track: TrackSource,
    /// The quadrotor. Default the paper's platform.
    pub params: QuadParams,
    /// Conditioning. Default TWR in [1.6, 4.5], sampled per episode.
    pub conditioning: ConditioningConfig,
    /// Reward weights.
    pub reward: RewardConfig,
    /// Observation options.
    pub observation: ObservationConfig,
    /// Thrust-limit mode. Default `PenaltyAndClamp`.
    pub thrust_limit: ThrustLimitMode,
    /// The mass-normalized thrust a thrust action of +1 asks for, `c_act` (m/s^2): the
    /// action maps to `c_req = (a0 + 1) / 2 c_act` (limit modes that do not scale). Default
    /// (absent): the airframe's `c_max` ([`QuadParams::c_max`], 44.6 for the defaults).
    ///
    /// It belongs to the policy, not to the airframe: a policy learns what its thrust action
    /// means in m/s^2, so a robot described differently in `params` must not change it. `train`
    /// writes the value it trained with into the run's `env.toml`. Measured without it
    /// (RESULTS.md "Your own airframe"): `racing/assets/default` with its mass described 10 %
    /// higher asked 9 % less thrust for every action and crashed at TWR 4.28, where the same
    /// robot left unmodelled raced. Commands above the airframe's own `c_max` saturate in the
    /// rate controller, as every command does.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub thrust_action_max: Option<f64>,
    /// Policy (action) rate (Hz). Default 50.
    pub policy_rate_hz: f64,
    /// Physics step (s). Default 0.001. `1 / (policy_rate_hz * physics_dt)` must be an integer.
    pub physics_dt: f64,
    /// Episode time limit (s), then `truncated`. Default 20 (more than two Split-S laps).
    pub episode_time_limit: f64,
    /// Missed-gate radius (m): crossing the *next* gate's plane in its pass direction outside
    /// its frame but within this in-plane l_inf distance of its center ends the episode as a
    /// crash ([`crate::CrashKind::MissedGate`]). 0 disables the rule. Default 5.
    ///
    /// Why: the progress reward is a potential (distance to the next gate), so a policy that
    /// flies past a gate outside its frame can sit just behind the gate, as close to its
    /// center as it can get without crossing it backwards (a crash). Measured: a Split-S
    /// film*-c run without this rule plateaued at 7.5M steps hovering 0.56 m behind gate 4.
    /// Every path from a gate's approach side to its exit side crosses its plane, so with the
    /// rule the exit side can only be reached through the opening (or beyond the radius).
    pub miss_radius: f64,
    /// The drone's body radius (m): the distance from its centre of mass that must clear the
    /// gate frames and the floor ([`crate::track::GateGeom::for_body`]). A gate pass then
    /// needs the centre's in-plane l_inf distance to the gate's centre below
    /// `opening / 2 - body_radius`, and the floor is hit when the centre is lower than
    /// `body_radius` above it. Default 0 (a point drone, as the paper's simulation). The
    /// paper's platform reaches about 0.19 m (0.127 m arms plus 0.064 m props); training with
    /// a margin teaches lines that keep clear of the frame. Must be below half of every
    /// gate's opening.
    pub body_radius: f64,
    /// Camera optical axis in the body frame (normalized on use). Default `(1, 0, 0)`.
    pub camera_axis_body: [f64; 3],
    /// Resets.
    pub reset: ResetConfig,
    /// Command latency (physics steps, so 20 = 20 ms at the default `physics_dt`): the
    /// policy's command reaches the rate controller this much later ([`crate::perturb`]).
    /// Default 0. At most 100000.
    pub action_latency_steps: usize,
    /// Observation noise ([`crate::perturb`]). Default off.
    pub observation_noise: ObservationNoise,
    /// Fixed difference between the simulated plant and `params`, the model the controller
    /// and the action mapping use ([`crate::perturb`]). Default none.
    pub model_error: ModelError,
    /// Per-episode domain randomization of the plant and the latency ([`crate::perturb`]).
    /// Default off.
    pub randomization: Randomization,
    /// Online thrust-scale adaptation in the low-level controller
    /// ([`crate::adaptation`]). Default off.
    pub thrust_adaptation: crate::adaptation::ThrustAdaptation,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            track: TrackSource::default(),
            params: QuadParams::default(),
            conditioning: ConditioningConfig::default(),
            reward: RewardConfig::default(),
            observation: ObservationConfig::default(),
            thrust_limit: ThrustLimitMode::default(),
            thrust_action_max: None,
            policy_rate_hz: 50.0,
            physics_dt: 0.001,
            episode_time_limit: 20.0,
            miss_radius: 5.0,
            body_radius: 0.0,
            camera_axis_body: [1.0, 0.0, 0.0],
            reset: ResetConfig::default(),
            action_latency_steps: 0,
            observation_noise: ObservationNoise::default(),
            model_error: ModelError::default(),
            randomization: Randomization::default(),
            thrust_adaptation: Default::default(),
        }
    }
}

impl EnvConfig {
    /// Parses TOML and validates (including loading the track).
    pub fn from_toml_str(s: &str) -> Result<Self> {
        validated(from_toml(s, None)?, Self::validate)
    }

    /// Reads a TOML file and validates. A relative `track = { file = ... }` path is taken
    /// relative to the folder of this file.
    pub fn from_toml_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let mut c: Self = read_toml(path)?;
        // a relative track path is relative to the config file's folder
        if let TrackSource::File(t) = &c.track {
            if t.is_relative() {
                if let Some(dir) = path.parent() {
                    c.track = TrackSource::File(dir.join(t));
                }
            }
        }
        validated(c, Self::validate)
    }

    /// The configuration without training-only randomization (the per-episode plant and
    /// latency draws); model error, fixed latency and observation noise are kept. What an
    /// evaluation of a policy trained with randomization should fly.
    pub fn without_randomization(&self) -> Self {
        Self {
            randomization: Randomization::default(),
            ..self.clone()
        }
    }

    /// `c_act` (m/s^2): [`Self::thrust_action_max`], or the airframe's `c_max` where absent.
    pub fn thrust_action_scale(&self) -> f64 {
        self.thrust_action_max
            .unwrap_or_else(|| self.params.c_max())
    }

    /// The configuration as a policy's run folder records it: what belongs to the policy
    /// rather than to the airframe written out, so that describing another airframe in
    /// `params` beside the policy later keeps what the policy learned. That is
    /// [`Self::thrust_action_max`] (the airframe's `c_max` where absent) and, with the thrust
    /// adaptation on, its reference drag
    /// ([`crate::adaptation::ThrustAdaptation::reference_residual`], the airframe's residual
    /// where absent). The environment it describes flies exactly as `self` does.
    pub fn recorded_for_policy(&self) -> Self {
        let mut c = self.clone();
        c.thrust_action_max = Some(self.thrust_action_scale());
        if c.thrust_adaptation.enabled && c.thrust_adaptation.reference_residual.is_none() {
            c.thrust_adaptation.reference_residual = Some(self.params.residual);
        }
        c
    }

    /// Number of physics steps per policy step, `round(1 / (policy_rate_hz * physics_dt))`.
    pub fn substeps(&self) -> usize {
        (1.0 / (self.policy_rate_hz * self.physics_dt)).round() as usize
    }

    /// Checks every field; loads the track to check it too.
    pub fn validate(&self) -> Result<()> {
        self.params.validate().map_err(|e| prefix(e, "params."))?;
        self.track.load().map_err(|e| prefix(e, "track."))?;
        self.conditioning.validate()?;
        let r = &self.reward;
        for (n, v) in [
            ("reward.progress", r.progress),
            ("reward.perception", r.perception),
            ("reward.perception_exponent", r.perception_exponent),
            ("reward.perception_progress", r.perception_progress),
            ("reward.twr_scale", r.twr_scale),
            ("reward.twr_exponent", r.twr_exponent),
            ("reward.crash", r.crash),
            ("reward.body_rate", r.body_rate),
            ("reward.twr_normalization", r.twr_normalization),
        ] {
            check_finite(n, v)?;
        }
        if let Some(c) = self.thrust_action_max {
            check_positive("thrust_action_max", c)?;
        }
        check_positive("policy_rate_hz", self.policy_rate_hz)?;
        check_positive("physics_dt", self.physics_dt)?;
        // RK4 stability and a bounded step count (QuadParams::max_stable_dt, MIN_PHYSICS_DT).
        self.params.check_dt("physics_dt", self.physics_dt)?;
        let ratio = 1.0 / (self.policy_rate_hz * self.physics_dt);
        if ratio < 0.999 || (ratio - ratio.round()).abs() > 1e-6 * ratio {
            return Err(invalid(
                "physics_dt",
                format!(
                    "1 / (policy_rate_hz * physics_dt) must be a positive integer, got {ratio}"
                ),
            ));
        }
        if ratio > 100_000.0 {
            return Err(invalid(
                "physics_dt",
                format!("{ratio:.0} physics steps per policy step; at most 100000"),
            ));
        }
        check_positive("episode_time_limit", self.episode_time_limit)?;
        if self.randomization.described && self.thrust_adaptation.enabled {
            return Err(invalid(
                "randomization.described",
                "described airframes with the thrust adaptation on: the adaptation predicts \
                 with the fixed model, not with each episode's airframe; switch one off"
                    .to_string(),
            ));
        }
        if self.observation.history > MAX_HISTORY {
            return Err(invalid(
                "observation.history",
                format!(
                    "must be at most {MAX_HISTORY} steps, got {}",
                    self.observation.history
                ),
            ));
        }
        check_non_negative("miss_radius", self.miss_radius)?;
        check_non_negative("body_radius", self.body_radius)?;
        check_finite_slice("camera_axis_body", &self.camera_axis_body)?;
        if self.camera_axis_body.iter().map(|x| x * x).sum::<f64>() < 1e-12 {
            return Err(invalid("camera_axis_body", "must not be zero"));
        }
        let s = &self.reset;
        if s.buffer_size == 0 || s.buffer_size > 100_000 {
            return Err(invalid(
                "reset.buffer_size",
                format!("must be in [1, 100000], got {}", s.buffer_size),
            ));
        }
        check_probability("reset.start_probability", s.start_probability)?;
        check_non_negative("reset.seed_distance", s.seed_distance)?;
        check_non_negative("reset.position_noise", s.position_noise)?;
        check_non_negative("reset.velocity_noise", s.velocity_noise)?;
        check_non_negative("reset.attitude_noise", s.attitude_noise)?;
        check_non_negative("reset.rate_noise", s.rate_noise)?;
        let max_latency = self.action_latency_steps + self.randomization.action_latency_steps[1];
        if max_latency > MAX_LATENCY_STEPS {
            return Err(invalid(
                "action_latency_steps",
                format!(
                    "total latency (fixed + randomized maximum) must be at most \
                     {MAX_LATENCY_STEPS} physics steps, got {max_latency}"
                ),
            ));
        }
        self.observation_noise
            .validate()
            .map_err(|e| prefix(e, "observation_noise."))?;
        crate::perturb::validate_plants(&self.params, &self.model_error, &self.randomization)?;
        self.thrust_adaptation.validate()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_validates_and_dims() {
        EnvConfig::default().validate().unwrap();
        assert_eq!(EnvConfig::default().substeps(), 20);
        assert_eq!(ObservationConfig::default().dim(), 46);
        assert_eq!(ObservationConfig::paper().dim(), 18);
        // the other two sizes the docs give (they once said 25 for `Center` with all on)
        let center = ObservationConfig {
            gate: GateEncoding::Center,
            ..ObservationConfig::default()
        };
        assert_eq!(center.dim(), 28);
        let corners_all_off = ObservationConfig {
            next_next: Toggle::Off,
            body_rates: Toggle::Off,
            previous_action: Toggle::Off,
            ..ObservationConfig::default()
        };
        assert_eq!(corners_all_off.dim(), 27);
    }

    #[test]
    fn toml_example_parses() {
        let s = r#"
track = { builtin = "square" }
thrust_limit = "clamp"
[conditioning]
kind = "twr_view"
sampling = { fixed = { twr = 3.0, view_offset_deg = 10.0 } }
[observation]
gate = "center"
frame = "body"
previous_action = "off"
[params]
mass = 0.9
"#;
        let c = EnvConfig::from_toml_str(s).unwrap();
        assert_eq!(c.params.mass, 0.9);
        assert_eq!(c.thrust_limit, ThrustLimitMode::Clamp);
        assert_eq!(c.observation.dim(), 3 + 3 + 9 + 3 + 3 + 3);
        let back = toml::to_string(&c).unwrap();
        assert_eq!(EnvConfig::from_toml_str(&back).unwrap(), c);
    }

    #[test]
    fn perturbation_sections_parse_roundtrip_and_validate() {
        let s = r#"
action_latency_steps = 20
[observation_noise]
position = 0.05
[model_error]
mass = 1.1
residual = { fx = 2.0 }
[randomization]
inertia = [0.8, 1.2]
action_latency_steps = [0, 10]
"#;
        let c = EnvConfig::from_toml_str(s).unwrap();
        assert_eq!(c.action_latency_steps, 20);
        assert_eq!(c.observation_noise.position, 0.05);
        assert_eq!(c.model_error.mass, 1.1);
        assert_eq!(c.model_error.residual.fx, 2.0);
        assert_eq!(c.model_error.residual.fy, 1.0);
        assert_eq!(c.randomization.inertia, [0.8, 1.2]);
        let back = toml::to_string(&c).unwrap();
        assert_eq!(EnvConfig::from_toml_str(&back).unwrap(), c);
        for (bad, field) in [
            ("action_latency_steps = 200000", "action_latency_steps"),
            (
                "[observation_noise]\nvelocity = -1.0",
                "observation_noise.velocity",
            ),
            (
                "[model_error]\nthrust_coeff = 0.0",
                "model_error.thrust_coeff",
            ),
            ("[randomization]\nmass = [1.1, 0.9]", "randomization.mass"),
        ] {
            let e = EnvConfig::from_toml_str(bad).unwrap_err().to_string();
            assert!(e.contains(field), "{bad}: {e}");
        }
    }

    #[test]
    fn bad_configs_name_the_field() {
        for (s, f) in [
            ("physics_dt = 0.003", "physics_dt"),
            ("policy_rate_hz = -1.0", "policy_rate_hz"),
            ("[params]\nmass = 0.0", "params.mass"),
            (
                "[conditioning]\ntwr_range = [3.0, 2.0]",
                "conditioning.twr_range",
            ),
            ("[reward]\ncrash = nan", "reward.crash"),
            (
                "[reset]\nstart_probability = 2.0",
                "reset.start_probability",
            ),
            ("[reward]\nprogres = 1.0", "progres"),
            ("[reset]\nbuffer_size = 1000000000000", "reset.buffer_size"),
            (
                "track = { file = \"/nonexistent/track.toml\" }",
                "/nonexistent/track.toml",
            ),
        ] {
            let e = EnvConfig::from_toml_str(s).unwrap_err().to_string();
            assert!(e.contains(f), "{s}: {e}");
        }
    }
}
