//! Evaluation flights: one policy, one conditioning value, flown from the track's start pose
//! with the thrust limit enforced by the simulator's clamp (docs/DESIGN.md section 5), so no lap
//! time is gained by exceeding the user's limit.
//!
//! Metrics of one flight ([`FlightSummary`]):
//! - lap times: flying laps, gate 1 to gate 1 (the first pass of gate 1 after the standing start
//!   opens the first lap), s;
//! - `max_speed` = max |v_world| over policy steps, m/s;
//! - `max_accel` = max |v(t + dt) - v(t)| / dt over policy steps (world-frame kinematic
//!   acceleration, gravity included in the motion it produces), m/s^2;
//! - `mean_heading_error_deg`: mean over policy steps of the angle between the camera axis and the
//!   user's viewing direction to the next gate (the `delta_cam` of the perception reward), deg;
//! - `mean_yaw_error_deg`: mean over policy steps of its horizontal part, the yaw error
//!   [`RaceEnv::yaw_error`] (what the drone can hold at no cost in thrust), deg;
//! - `mean_heading_floor_deg`: mean over policy steps of [`RaceEnv::heading_error_floor`], the
//!   smallest heading error any yaw would give with the thrust axis flown, deg;
//! - `crashed` (terminated: floor, box, gate frame) and `timed_out` (flight time ran out before
//!   `laps` laps were flown).

use crate::RacingError;
use quadsim::conditioning::ConditioningSampling;
use quadsim::config::{EnvConfig, ThrustLimitMode};
use quadsim::task::RaceEnv;
use serde::Serialize;
use std::ops::ControlFlow;

/// Anything that maps an observation and a raw conditioning vector to an action in `[-1, 1]^4`.
pub trait Actor {
    /// Writes the action for `obs` under conditioning `cond` into `action`. An error (e.g. a
    /// failed inference) ends the flight with that error: it is never flown as a zero action.
    fn act(&mut self, obs: &[f32], cond: &[f32], action: &mut [f32]) -> Result<(), RacingError>;
}

impl<F: FnMut(&[f32], &[f32], &mut [f32])> Actor for F {
    fn act(&mut self, obs: &[f32], cond: &[f32], action: &mut [f32]) -> Result<(), RacingError> {
        self(obs, cond, action);
        Ok(())
    }
}

/// Longest evaluation flight (s) [`FlightSettings::validate`] accepts: an hour, 180,000 policy
/// steps at 50 Hz (a `fly` trajectory of about 20 MB).
pub const MAX_FLIGHT_TIME_S: f64 = 3600.0;

/// How an evaluation flight is flown.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlightSettings {
    /// Stop after this many completed flying laps.
    pub laps: usize,
    /// Stop after this much flight time (s); fewer laps than `laps` is then a timeout.
    pub max_time_s: f64,
}

impl FlightSettings {
    /// Errors unless `laps >= 1` and `max_time_s` is finite, positive and at most
    /// [`MAX_FLIGHT_TIME_S`] (a NaN time printed NaN tables; 1e9 s grew memory without end).
    pub fn validate(&self) -> Result<(), RacingError> {
        if self.laps == 0 {
            return Err(RacingError::Settings("laps must be >= 1".into()));
        }
        if !(self.max_time_s > 0.0 && self.max_time_s <= MAX_FLIGHT_TIME_S) {
            return Err(RacingError::Settings(format!(
                "max time must be in (0, {MAX_FLIGHT_TIME_S}] s, got {}",
                self.max_time_s
            )));
        }
        Ok(())
    }
}

impl Default for FlightSettings {
    fn default() -> Self {
        Self {
            laps: 3,
            max_time_s: 40.0,
        }
    }
}

/// One sample of a flown trajectory, per policy step.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TrajectorySample {
    /// Flight time, s.
    pub t: f64,
    /// Position, world, m.
    pub px: f64,
    /// .
    pub py: f64,
    /// .
    pub pz: f64,
    /// Velocity, world, m/s.
    pub vx: f64,
    /// .
    pub vy: f64,
    /// .
    pub vz: f64,
    /// Speed |v|, m/s.
    pub speed: f64,
    /// Applied mass-normalized thrust, m/s^2.
    pub thrust: f64,
    /// Conditioning in force (first component), e.g. max TWR.
    pub cond0: f32,
    /// Second conditioning component (viewing offset, deg) or NaN.
    pub cond1: f32,
    /// Index of the gate to pass next (0-based).
    pub next_gate: usize,
    /// Laps completed so far.
    pub laps: usize,
    /// Lap progress in [0, 1): (gates passed in this lap + fraction of the way to the next gate) / gates.
    pub lap_progress: f64,
    /// Camera heading error, deg.
    pub heading_error_deg: f64,
    /// Achieved viewing yaw offset, deg: see [`view_yaw_deg`].
    pub view_yaw_deg: f64,
}

/// The outcome of one evaluation flight.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FlightSummary {
    /// Conditioning flown (raw, physical units).
    pub cond: Vec<f32>,
    /// Completed flying lap times, s.
    pub lap_times: Vec<f64>,
    /// Mean lap time, s (NaN without a lap).
    pub mean_lap_time: f64,
    /// The flight ended in a crash.
    pub crashed: bool,
    /// Crash cause, if any.
    pub crash: Option<String>,
    /// Time ran out before the requested laps.
    pub timed_out: bool,
    /// Max speed, m/s.
    pub max_speed: f64,
    /// Max kinematic acceleration, m/s^2.
    pub max_accel: f64,
    /// Mean camera heading error, deg.
    pub mean_heading_error_deg: f64,
    /// Mean yaw error (the heading error's horizontal part), deg.
    pub mean_yaw_error_deg: f64,
    /// Mean of the heading-error floor of the thrust axis flown, deg.
    pub mean_heading_floor_deg: f64,
    /// Flight time, s.
    pub flight_time: f64,
}

/// Mean of a slice, NaN when empty.
pub fn mean(xs: &[f64]) -> f64 {
    if xs.is_empty() {
        f64::NAN
    } else {
        xs.iter().sum::<f64>() / xs.len() as f64
    }
}

/// The environment configuration used for evaluation: thrust clamp on, fixed conditioning
/// sampling, and an episode limit no shorter than the flight.
pub fn eval_env_config(base: &EnvConfig, settings: &FlightSettings) -> EnvConfig {
    let mut cfg = base.clone();
    cfg.thrust_limit = match cfg.thrust_limit {
        ThrustLimitMode::Penalty => ThrustLimitMode::PenaltyAndClamp,
        m => m,
    };
    cfg.episode_time_limit = cfg.episode_time_limit.max(settings.max_time_s + 1.0);
    cfg
}

/// The environment of a flight whose knob the caller turns through [`fly`]'s `schedule`
/// (set before every step): the evaluation config of `base` ([`eval_env_config`]) with
/// `Uniform` sampling, which a flight never draws from (it starts with
/// [`RaceEnv::reset_at_start`], keeping the knob).
pub fn flight_env(
    base: &EnvConfig,
    settings: &FlightSettings,
) -> Result<RaceEnv, quadsim::QuadsimError> {
    let mut cfg = eval_env_config(base, settings);
    cfg.conditioning.sampling = ConditioningSampling::Uniform;
    RaceEnv::new(cfg)
}

/// Fraction of the current lap flown: `(k + f) / n` with `k` the gates passed since gate 1,
/// `f = 1 - d(p, g_next) / d(g_prev, g_next)` clamped to `[0, 1]`.
pub fn lap_progress(env: &RaceEnv) -> f64 {
    let gates = &env.track().gates;
    let n = gates.len();
    let next = env.next_gate();
    let prev = (next + n - 1) % n;
    let c = |i: usize| nalgebra::Vector3::from(gates[i].center);
    let p = env.state().pos_world;
    let seg = (c(next) - c(prev)).norm().max(1e-6);
    let f: f64 = (1.0 - (c(next) - p).norm() / seg).clamp(0.0, 1.0);
    // Gate 1 (index 0) is the lap line: after passing it, next = 1 and k = 0.
    let k = (next + n - 1) % n;
    (k as f64 + f) / n as f64
}

/// Flies one evaluation flight from the start pose. `schedule(t, laps)` gives the conditioning
/// in force at flight time `t` (s) after `laps` completed laps; `on_sample` sees every policy
/// step (for trajectories).
pub fn fly(
    env: &mut RaceEnv,
    actor: &mut dyn Actor,
    settings: &FlightSettings,
    schedule: &mut dyn FnMut(f64, usize) -> Vec<f32>,
    on_sample: &mut dyn FnMut(&TrajectorySample),
) -> Result<FlightSummary, RacingError> {
    fly_until(env, actor, settings, schedule, &mut |s, _| {
        on_sample(s);
        ControlFlow::Continue(())
    })
}

/// [`fly`] for callers that watch the environment and may end the flight early: `on_step` sees
/// every policy step's sample and the environment after it, and stops the flight by returning
/// `ControlFlow::Break` (the summary then covers the steps flown). Real-time flight paces itself
/// here (`fly --serve`).
pub fn fly_until(
    env: &mut RaceEnv,
    actor: &mut dyn Actor,
    settings: &FlightSettings,
    schedule: &mut dyn FnMut(f64, usize) -> Vec<f32>,
    on_step: &mut dyn FnMut(&TrajectorySample, &RaceEnv) -> ControlFlow<()>,
) -> Result<FlightSummary, RacingError> {
    settings.validate()?;
    let first = schedule(0.0, 0);
    env.set_conditioning(&first)?;
    env.reset_at_start();
    let mut obs = vec![0f32; env.obs_dim()];
    let mut cond = vec![0f32; env.cond_dim()];
    let mut action = [0f32; 4];
    let (mut max_speed, mut max_accel, mut heading_sum, mut steps) = (0f64, 0f64, 0f64, 0usize);
    let (mut yaw_sum, mut floor_sum) = (0f64, 0f64);
    let mut crash = None;
    let mut crashed = false;
    let dt = 1.0 / env.config().policy_rate_hz;
    loop {
        let t = env.time();
        let c = schedule(t, env.lap_times().len());
        env.set_conditioning(&c)?;
        env.write_observation(&mut obs);
        env.write_conditioning(&mut cond);
        actor.act(&obs, &cond, &mut action).map_err(|e| match e {
            RacingError::Inference { message, .. } => RacingError::Inference { t, message },
            other => other,
        })?;
        if action.iter().any(|a| !a.is_finite()) {
            return Err(RacingError::NonFiniteAction {
                t,
                action: action.to_vec(),
            });
        }
        let v0 = env.state().vel_world;
        let r = env.step(&action);
        let s = env.state();
        let v = s.vel_world;
        max_speed = max_speed.max(v.norm());
        max_accel = max_accel.max((v - v0).norm() / dt);
        let he = env.heading_error().to_degrees();
        heading_sum += he;
        yaw_sum += env.yaw_error().to_degrees();
        floor_sum += env.heading_error_floor().to_degrees();
        steps += 1;
        let sample = TrajectorySample {
            t: env.time(),
            px: s.pos_world.x,
            py: s.pos_world.y,
            pz: s.pos_world.z,
            vx: v.x,
            vy: v.y,
            vz: v.z,
            speed: v.norm(),
            thrust: env.last_thrust_cmd(),
            cond0: cond.first().copied().unwrap_or(f32::NAN),
            cond1: cond.get(1).copied().unwrap_or(f32::NAN),
            next_gate: env.next_gate(),
            laps: env.lap_times().len(),
            lap_progress: lap_progress(env),
            heading_error_deg: he,
            view_yaw_deg: view_yaw_deg(env),
        };
        let flow = on_step(&sample, env);
        if r.terminated {
            crashed = true;
            crash = r.crash.map(|c| format!("{c:?}"));
            break;
        }
        if env.lap_times().len() >= settings.laps
            || env.time() >= settings.max_time_s
            || r.truncated
            || flow.is_break()
        {
            break;
        }
    }
    let lap_times = env.lap_times().to_vec();
    Ok(FlightSummary {
        cond: first,
        mean_lap_time: mean(&lap_times),
        timed_out: !crashed && lap_times.len() < settings.laps,
        lap_times,
        crashed,
        crash,
        max_speed,
        max_accel,
        mean_heading_error_deg: heading_sum / steps.max(1) as f64,
        mean_yaw_error_deg: yaw_sum / steps.max(1) as f64,
        mean_heading_floor_deg: floor_sum / steps.max(1) as f64,
        flight_time: env.time(),
    })
}

/// The viewing offset the drone actually flies, deg ([`RaceEnv::view_yaw`]): the yaw from the
/// horizontal direction to the next gate to the camera axis' horizontal projection, positive
/// left. It is the horizontal part of the heading error: a policy that follows the knob flies
/// `view_yaw_deg` close to the commanded offset, while the heading error also holds the
/// camera's elevation error (the tilt the drone needs to accelerate). NaN when either direction
/// is vertical.
pub fn view_yaw_deg(env: &RaceEnv) -> f64 {
    env.view_yaw().to_degrees()
}

/// Builds an evaluation env for `base` and flies one flight at a constant conditioning.
pub fn eval_point(
    base: &EnvConfig,
    cond: &[f32],
    actor: &mut dyn Actor,
    settings: &FlightSettings,
) -> Result<FlightSummary, RacingError> {
    let mut cfg = eval_env_config(base, settings);
    cfg.conditioning.sampling = ConditioningSampling::Fixed {
        twr: twr_of(base, cond).unwrap_or(base.conditioning.twr_range[1]),
        view_offset_deg: view_of(base, cond).unwrap_or(0.0),
    };
    let mut env = RaceEnv::new(cfg)?;
    let c = cond.to_vec();
    fly(
        &mut env,
        actor,
        settings,
        &mut |_, _| c.clone(),
        &mut |_| {},
    )
}

/// The TWR component of a raw conditioning vector, if the kind has one.
pub fn twr_of(cfg: &EnvConfig, cond: &[f32]) -> Option<f64> {
    use quadsim::conditioning::ConditioningKind as K;
    match cfg.conditioning.kind {
        K::Twr | K::TwrView => cond.first().map(|&x| x as f64),
        K::View | K::None => None,
    }
}

/// The viewing-offset component (deg) of a raw conditioning vector, if the kind has one.
pub fn view_of(cfg: &EnvConfig, cond: &[f32]) -> Option<f64> {
    use quadsim::conditioning::ConditioningKind as K;
    match cfg.conditioning.kind {
        K::View => cond.first().map(|&x| x as f64),
        K::TwrView => cond.get(1).map(|&x| x as f64),
        K::Twr | K::None => None,
    }
}

/// `n` evenly spaced points in `[lo, hi]` (both included; `n = 1` gives `hi`).
pub fn linspace(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    match n {
        0 => vec![],
        1 => vec![hi],
        _ => (0..n)
            .map(|i| lo + (hi - lo) * i as f64 / (n - 1) as f64)
            .collect(),
    }
}

/// The default evaluation grid for a conditioning kind, as raw conditioning vectors:
/// TWR: `twr_points` evenly spaced points in the TWR range (paper Fig. 4); view: `view_points`
/// points in the view range (paper Fig. 7); both: the product grid, TWR-major (for each TWR
/// every offset, in increasing order).
pub fn default_grid(cfg: &EnvConfig, twr_points: usize, view_points: usize) -> Vec<Vec<f32>> {
    let c = &cfg.conditioning;
    let twr = linspace(c.twr_range[0], c.twr_range[1], twr_points);
    let view = linspace(c.view_range_deg[0], c.view_range_deg[1], view_points);
    grid_from(cfg, &twr, &view)
}

/// The grid of raw conditioning vectors for explicit TWR values and viewing offsets (deg):
/// kinds use the lists they have (`Twr`: `twr`; `View`: `view`; `TwrView`: the product,
/// TWR-major; `None`: one empty vector) and ignore the other.
pub fn grid_from(cfg: &EnvConfig, twr: &[f64], view: &[f64]) -> Vec<Vec<f32>> {
    use quadsim::conditioning::ConditioningKind as K;
    match cfg.conditioning.kind {
        K::None => vec![vec![]],
        K::Twr => twr.iter().map(|&t| vec![t as f32]).collect(),
        K::View => view.iter().map(|&v| vec![v as f32]).collect(),
        K::TwrView => twr
            .iter()
            .flat_map(|&t| view.iter().map(move |&v| vec![t as f32, v as f32]))
            .collect(),
    }
}

/// Header of the evaluation CSV written by [`csv_row`].
pub const CSV_HEADER: &str = "policy,cond0,cond1,laps,mean_lap_time_s,lap_times_s,crashed,crash,timed_out,max_speed_mps,max_accel_mps2,mean_heading_error_deg,flight_time_s,mean_yaw_error_deg,mean_heading_floor_deg";

/// One CSV row of an evaluation flight.
pub fn csv_row(policy: &str, s: &FlightSummary) -> String {
    let laps: Vec<String> = s.lap_times.iter().map(|t| format!("{t:.3}")).collect();
    format!(
        "{policy},{},{},{},{:.4},{},{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3}",
        s.cond.first().map(|x| x.to_string()).unwrap_or_default(),
        s.cond.get(1).map(|x| x.to_string()).unwrap_or_default(),
        s.lap_times.len(),
        s.mean_lap_time,
        laps.join(" "),
        s.crashed,
        s.crash.clone().unwrap_or_default(),
        s.timed_out,
        s.max_speed,
        s.max_accel,
        s.mean_heading_error_deg,
        s.flight_time,
        s.mean_yaw_error_deg,
        s.mean_heading_floor_deg
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linspace_matches_the_papers_grid() {
        let g = linspace(1.6, 4.5, 14);
        assert_eq!(g.len(), 14);
        assert!((g[0] - 1.6).abs() < 1e-12 && (g[13] - 4.5).abs() < 1e-12);
        assert!((g[1] - g[0] - 2.9 / 13.0).abs() < 1e-12);
        assert_eq!(linspace(0.0, 1.0, 1), vec![1.0]);
    }

    #[test]
    fn mean_of_empty_is_nan() {
        assert!(mean(&[]).is_nan());
        assert_eq!(mean(&[1.0, 3.0]), 2.0);
    }

    #[test]
    fn twr_view_grid_is_the_product_twr_major() {
        let mut cfg = EnvConfig::default();
        cfg.conditioning.kind = quadsim::ConditioningKind::TwrView;
        let g = default_grid(&cfg, 2, 3);
        assert_eq!(
            g,
            vec![
                vec![1.6, -45.0],
                vec![1.6, 0.0],
                vec![1.6, 45.0],
                vec![4.5, -45.0],
                vec![4.5, 0.0],
                vec![4.5, 45.0]
            ]
        );
        cfg.conditioning.kind = quadsim::ConditioningKind::View;
        assert_eq!(grid_from(&cfg, &[2.0, 3.0], &[-10.0]), vec![vec![-10.0]]);
        cfg.conditioning.kind = quadsim::ConditioningKind::Twr;
        assert_eq!(
            grid_from(&cfg, &[2.0, 3.0], &[-10.0]),
            vec![vec![2.0], vec![3.0]]
        );
    }

    /// Hand-checkable: the drone 10 m behind a gate on the gate's own line, facing it, flies a
    /// yaw offset of 0; yawed 30 deg left (about +z) it flies +30; pitched 40 deg nose-down it
    /// still flies 0 yaw while its heading error is 40 deg.
    #[test]
    fn view_yaw_is_the_signed_horizontal_camera_offset() {
        use quadsim::math::{quat_from_yaw, rotate};
        let mut env = RaceEnv::new(EnvConfig::default()).expect("env");
        env.reset(0);
        let gate = env.track().gates[env.next_gate()].clone();
        let yaw = gate.heading_deg.to_radians();
        let dir = nalgebra::Vector3::new(yaw.cos(), yaw.sin(), 0.0);
        let mut s = *env.state();
        s.pos_world = nalgebra::Vector3::from(gate.center) - 10.0 * dir;
        s.vel_world = nalgebra::Vector3::zeros();
        for (extra_yaw_deg, pitch_deg, want_yaw, want_err) in [
            (0.0, 0.0, 0.0, 0.0),
            (30.0, 0.0, 30.0, 30.0),
            (-20.0, 0.0, -20.0, 20.0),
            (0.0, 40.0, 0.0, 40.0),
        ] {
            let q_yaw = quat_from_yaw(yaw + f64::to_radians(extra_yaw_deg));
            // nose-down pitch: rotation about the body y axis by +pitch
            let body_y = rotate(&q_yaw, &nalgebra::Vector3::y());
            let q_pitch = nalgebra::UnitQuaternion::from_axis_angle(
                &nalgebra::Unit::new_normalize(body_y),
                f64::to_radians(pitch_deg),
            );
            s.q_world_body =
                (q_pitch * nalgebra::UnitQuaternion::from_quaternion(q_yaw)).into_inner();
            env.set_state(s);
            let got = view_yaw_deg(&env);
            assert!(
                (got - want_yaw).abs() < 1e-9,
                "yaw {extra_yaw_deg}, pitch {pitch_deg}: {got}"
            );
            let err = env.heading_error().to_degrees();
            assert!(
                (err - want_err).abs() < 1e-5,
                "yaw {extra_yaw_deg}, pitch {pitch_deg}: heading error {err}"
            );
        }
    }
}
