//! Seeded random knob walks: the knob turned in flight as a person turns it, to measure
//! whether a policy keeps racing through turns it was not asked to plan for.
//!
//! A walk starts from a TWR drawn uniformly in the range and, every [`KnobWalk::every_s`]
//! seconds, steps by `u * max_step` with `u` uniform in `[-1, 1]`, clamped into the range
//! (the viewing offset of a two-knob policy stays at [`KnobWalk::view_deg`]). The flight starts
//! at rest at the track's start pose and lasts [`KnobWalk::duration_s`] seconds, laps
//! unlimited; a walk fails when the flight crashes. `eval --knob-walks N` flies walks
//! `0..N` of a seed and prints each crash with the knob's last change before it.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::eval::{flight_env, fly_until, Actor, FlightSettings, TrajectorySample};
use crate::schedule::{Schedule, SlewLimiter};
use crate::RacingError;
use nalgebra::Vector3;
use quadsim::{ConditioningKind, EnvConfig, Gate, RaceEnvSnapshot};
use std::ops::ControlFlow;

/// How a walk turns the knob.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KnobWalk {
    /// Seconds between steps.
    pub every_s: f64,
    /// Largest TWR step.
    pub max_step: f64,
    /// Flight time, s.
    pub duration_s: f64,
    /// The viewing offset (deg) a two-knob policy holds.
    pub view_deg: f64,
    /// A slew-rate limit on the TWR flown when it rises (TWR per second, [`SlewLimiter`]), or
    /// none: each rise reaches the policy and the thrust clamp at once.
    pub slew_up: Option<f64>,
    /// The same for falls.
    pub slew_down: Option<f64>,
}

impl Default for KnobWalk {
    fn default() -> Self {
        Self {
            every_s: 2.0,
            max_step: 0.6,
            duration_s: 40.0,
            view_deg: 0.0,
            slew_up: None,
            slew_down: None,
        }
    }
}

/// What one walk's flight did.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct WalkOutcome {
    /// The walk's seed.
    pub seed: u64,
    /// The flight crashed.
    pub crashed: bool,
    /// Crash cause, if any.
    pub crash: Option<String>,
    /// Flight time at the end, s.
    pub flight_time_s: f64,
    /// Laps completed.
    pub laps: usize,
    /// The knob in force at the end (TWR).
    pub twr_at_end: f64,
    /// The knob before its last step before the end (TWR; equal to `twr_at_end` without one).
    pub twr_before_last_step: f64,
    /// Seconds from that last step to the end.
    pub since_last_step_s: f64,
    /// Speed at that last step, m/s.
    pub speed_at_last_step: f64,
    /// The gate the drone was flying to at that last step (0-based).
    pub next_gate_at_last_step: usize,
    /// The least thrust acceleration (m/s^2) with which a point mass at the drone's position
    /// and velocity at that last step reaches that gate's opening within
    /// [`REACH_HORIZON_S`] ([`least_accel_to_opening`]; no drag or lift).
    pub least_accel_to_gate: f64,
    /// The thrust acceleration the knob allows after that last step: `twr_at_end * g` (m/s^2).
    pub accel_allowed: f64,
    /// The whole flight's state where that last step reached the policy (after the last
    /// policy step before it; the start when there was none), for [`rescue_from`]: restored
    /// into the walk's flight environment it continues the flight bit for bit.
    #[serde(skip)]
    pub state_at_last_step: Option<RaceEnvSnapshot>,
    /// The knob after that last step, as the policy was given it (TWR, and the viewing offset
    /// of a two-knob policy).
    #[serde(skip)]
    pub knob_at_end: Vec<f32>,
}

/// How another policy flew on from a walk's state at its knob's last step
/// ([`rescue_from`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Rescue {
    /// It crashed within the flight.
    pub crashed: bool,
    /// Gates it passed.
    pub gates_passed: u32,
    /// Seconds it flew.
    pub flown_s: f64,
}

/// Whether a policy trained in `rescuer_env` can fly on from the states of a walk flown in
/// `base` ([`rescue_from`]): the same observation layout, and thrust actions that mean the same
/// thrust. Callers check every rescuer before flying anything.
pub fn check_rescuer(base: &EnvConfig, rescuer_env: &EnvConfig) -> Result<(), RacingError> {
    if let Some(d) = rescuer_env
        .observation
        .layout()
        .difference(&base.observation.layout())
    {
        return Err(RacingError::Settings(format!(
            "the rescuer reads another observation than the walked policy: {d}"
        )));
    }
    let (a, b) = (
        rescuer_env.thrust_action_scale(),
        base.thrust_action_scale(),
    );
    if a != b || rescuer_env.thrust_limit.scales() != base.thrust_limit.scales() {
        return Err(RacingError::Settings(format!(
            "the rescuer's thrust action means {a} m/s^2 at full ({:?}), the walked policy's \
             {b} m/s^2 ({:?})",
            rescuer_env.thrust_limit, base.thrust_limit
        )));
    }
    Ok(())
}

/// Flies `rescuer` on from `state` (a [`WalkOutcome::state_at_last_step`] of a walk flown in
/// `base`), with the knob held at `knob`, for `max_s` seconds or until it crashes. The
/// question it answers: from the state in which the knob changed, can a policy
/// that flies this knob value well (a fixed-TWR specialist trained at or below it, say) race
/// on? If one can, the walked policy's crash was not forced by physics.
///
/// The rescuer must read the same observation and mean the same thrust by its actions as
/// the walked policy: `rescuer_env` is its own environment, checked against `base`.
pub fn rescue_from(
    base: &EnvConfig,
    rescuer_env: &EnvConfig,
    rescuer: &mut dyn Actor,
    state: &RaceEnvSnapshot,
    knob: &[f32],
    max_s: f64,
) -> Result<Rescue, RacingError> {
    check_rescuer(base, rescuer_env)?;
    if !(max_s.is_finite() && max_s > 0.0) {
        return Err(RacingError::Input(format!(
            "a rescue needs max_s > 0, got {max_s}"
        )));
    }
    let settings = FlightSettings {
        laps: usize::MAX,
        // the episode's time limit must outlast the walk's time plus the rescue
        max_time_s: 1e6,
    };
    let mut env = flight_env(base, &settings)?;
    env.restore(state)?;
    env.set_conditioning(knob)?;
    let start = env.time();
    if env.is_done() {
        // the knob's step reached the policy in the step that crashed: nothing to fly
        return Ok(Rescue {
            crashed: true,
            gates_passed: 0,
            flown_s: 0.0,
        });
    }
    let mut obs = vec![0f32; env.obs_dim()];
    let mut cond = vec![0f32; env.cond_dim()];
    let mut action = [0f32; 4];
    let mut passed = 0;
    loop {
        env.write_observation(&mut obs);
        env.write_conditioning(&mut cond);
        rescuer.act(&obs, &cond, &mut action)?;
        let r = env.step(&action);
        passed += r.gates_passed;
        let flown_s = env.time() - start;
        if r.terminated || flown_s >= max_s - 1e-9 {
            return Ok(Rescue {
                crashed: r.terminated,
                gates_passed: passed,
                flown_s,
            });
        }
    }
}

/// How far ahead (s) [`least_accel_to_opening`] looks when a walk's crash is explained.
pub const REACH_HORIZON_S: f64 = 3.0;

/// The least thrust acceleration (m/s^2) a point mass needs to reach the opening of `gate`
/// (shrunk by `body_radius` on each side) within `horizon_s` seconds from position `pos` (m)
/// and velocity `vel` (m/s), under gravity `g` (m/s^2, along world -z), with the thrust's
/// direction free at every instant; and the time (s) at which that least one arrives.
///
/// With `p'' = u - g e_z` and `|u| <= a`, the positions reachable at time `t` are exactly the
/// ball of radius `a t^2 / 2` around the drift point `c(t) = pos + vel t - g t^2 / 2 e_z` (a
/// constant `u` reaches its surface, and `|int int u| <= a t^2 / 2`). So the opening is reached
/// at time `t` iff `a >= 2 dist(c(t), opening) / t^2`, and the least `a` is that minimised over
/// `t` (here on a 1 ms grid). A drone has less freedom than this point mass: its thrust
/// turns with its attitude, through the motors' lag, and it must not cross the gate's plane
/// outside the opening first. So when the knob allows less than this, no policy can pass that
/// gate from that state. Drag and lift are left out; they act as a force of at most the
/// residual's size at the speeds flown (for the default airframe about `(0.42 v + 0.01 v^2) /
/// 0.807` m/s^2, 9.7 at 14 m/s) and could lower the figure by up to that much.
pub fn least_accel_to_opening(
    pos: &Vector3<f64>,
    vel: &Vector3<f64>,
    gate: &Gate,
    body_radius: f64,
    g: f64,
    horizon_s: f64,
) -> (f64, f64) {
    let (center, normal, lateral) = (gate.center_vec(), gate.normal(), gate.lateral());
    let half = (0.5 * gate.opening - body_radius).max(0.0);
    let dt = 1e-3;
    let steps = (horizon_s / dt).ceil().max(1.0) as usize;
    let mut best = (f64::INFINITY, f64::NAN);
    for k in 1..=steps {
        let t = k as f64 * dt;
        let mut c = pos + vel * t;
        c.z -= 0.5 * g * t * t;
        let d = c - center;
        let x = d.dot(&normal);
        let y = (d.dot(&lateral).abs() - half).max(0.0);
        let z = (d.z.abs() - half).max(0.0);
        let a = 2.0 * (x * x + y * y + z * z).sqrt() / (t * t);
        if a < best.0 {
            best = (a, t);
        }
    }
    best
}

/// The schedule of walk `seed` over TWR range `range`: breakpoints every `every_s` seconds.
/// Errors unless the walk's settings are finite and positive (`max_step` may be 0) and the
/// range ordered.
pub fn walk_schedule(
    seed: u64,
    range: [f64; 2],
    walk: &KnobWalk,
    kind: ConditioningKind,
) -> Result<Schedule, RacingError> {
    let [lo, hi] = range;
    if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
        return Err(RacingError::Input(format!(
            "the TWR range [{lo}, {hi}] is not ordered"
        )));
    }
    let positive = |x: f64| x.is_finite() && x > 0.0;
    let valid = positive(walk.every_s)
        && positive(walk.duration_s)
        && walk.max_step.is_finite()
        && walk.max_step >= 0.0
        && walk.view_deg.is_finite();
    if !valid {
        return Err(RacingError::Input(format!(
            "a walk needs every_s > 0, duration_s > 0 and max_step >= 0, all finite, got {walk:?}"
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut twr: f64 = rng.gen_range(lo..=hi);
    let value = |t: f64| -> Vec<f32> {
        match kind {
            ConditioningKind::TwrView => vec![t as f32, walk.view_deg as f32],
            _ => vec![t as f32],
        }
    };
    let mut text = format!("0:{}", fmt_value(&value(twr)));
    let mut t = walk.every_s;
    while t < walk.duration_s {
        let u: f64 = rng.gen_range(-1.0..=1.0);
        twr = (twr + u * walk.max_step).clamp(lo, hi);
        text.push_str(&format!(",{t}:{}", fmt_value(&value(twr))));
        t += walk.every_s;
    }
    text.parse::<Schedule>()
        .map_err(|e| RacingError::Input(e.to_string()))
}

fn fmt_value(v: &[f32]) -> String {
    v.iter()
        .map(|x| format!("{x}"))
        .collect::<Vec<_>>()
        .join("/")
}

/// Flies walk `seed` with `actor` in `base` (the policy's env, TWR or TWR-and-view knob).
pub fn fly_walk(
    base: &EnvConfig,
    actor: &mut dyn Actor,
    seed: u64,
    walk: &KnobWalk,
) -> Result<WalkOutcome, RacingError> {
    let kind = base.conditioning.kind;
    if !matches!(kind, ConditioningKind::Twr | ConditioningKind::TwrView) {
        return Err(RacingError::Settings(format!(
            "a knob walk turns the TWR, and this policy's knob is {kind:?}"
        )));
    }
    let schedule = walk_schedule(seed, base.conditioning.twr_range, walk, kind)?;
    let settings = FlightSettings {
        laps: usize::MAX,
        max_time_s: walk.duration_s,
    };
    let mut env = flight_env(base, &settings)?;
    let mut samples: Vec<TrajectorySample> = Vec::new();
    let mut slew = SlewLimiter::from_rates(walk.slew_up, walk.slew_down)?;
    // the state where each step reaches the policy: after the policy step whose end time the
    // schedule already puts in the step's segment (the next policy step reads the new knob,
    // as `fly_until` reads it); the last one is kept
    let segments = schedule.points().len();
    let mut next_step = 1;
    let mut state_at_last_step = None;
    let f = fly_until(
        &mut env,
        actor,
        &settings,
        &mut |t, _| SlewLimiter::flown(slew.as_mut(), t, schedule.value_at(t)),
        &mut |s, e| {
            samples.push(s.clone());
            let segment = schedule.segment_at(e.time());
            if next_step < segments && segment >= next_step {
                state_at_last_step = Some(e.snapshot());
                next_step = segment + 1;
            }
            ControlFlow::Continue(())
        },
    )?;
    let end = f.flight_time;
    let k = schedule.segment_at(end);
    let pts = schedule.points();
    let twr_at_end = pts[k].1[0] as f64;
    let (twr_before_last_step, since) = if k > 0 {
        (pts[k - 1].1[0] as f64, end - pts[k].0)
    } else {
        (twr_at_end, end)
    };
    // the last sample at or before that step (the start when there was none)
    let at = end - since;
    let last = samples.iter().rev().find(|s| s.t <= at + 1e-9);
    let (speed_at_last_step, next_gate_at_last_step) =
        last.map_or((0.0, 0), |s| (s.speed, s.next_gate));
    let g = env.config().params.gravity;
    let least_accel_to_gate = match last {
        Some(s) => {
            let pos = Vector3::new(s.px, s.py, s.pz);
            let vel = Vector3::new(s.vx, s.vy, s.vz);
            let gate = &env.track().gates[s.next_gate];
            let body = env.config().body_radius;
            least_accel_to_opening(&pos, &vel, gate, body, g, REACH_HORIZON_S).0
        }
        None => f64::NAN,
    };
    // a walk that crashed before its first step: its state at the start
    if k == 0 {
        state_at_last_step = None;
    }
    let knob_at_end = pts[k].1.clone();
    Ok(WalkOutcome {
        seed,
        crashed: f.crashed,
        crash: f.crash,
        flight_time_s: end,
        laps: f.lap_times.len(),
        twr_at_end,
        twr_before_last_step,
        since_last_step_s: since,
        speed_at_last_step,
        next_gate_at_last_step,
        least_accel_to_gate,
        accel_allowed: twr_at_end * g,
        state_at_last_step,
        knob_at_end,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_walk_steps_every_interval_by_at_most_max_step_inside_the_range() {
        let w = KnobWalk {
            max_step: 1.5,
            ..Default::default()
        };
        for seed in 0..50 {
            let s = walk_schedule(seed, [1.6, 4.5], &w, ConditioningKind::Twr).unwrap();
            let p = s.points();
            assert_eq!(p.len(), 20, "40 s in steps of 2 s");
            for (k, pair) in p.windows(2).enumerate() {
                assert!((pair[1].0 - 2.0 * (k + 1) as f64).abs() < 1e-9);
                let (a, b) = (pair[0].1[0] as f64, pair[1].1[0] as f64);
                assert!((1.6..=4.5).contains(&b));
                assert!((b - a).abs() <= 1.5 + 1e-5, "{a} -> {b}");
            }
        }
        // seeded: the same seed, the same walk; another seed, another
        let a = walk_schedule(3, [1.6, 4.5], &w, ConditioningKind::Twr).unwrap();
        let b = walk_schedule(3, [1.6, 4.5], &w, ConditioningKind::Twr).unwrap();
        let c = walk_schedule(4, [1.6, 4.5], &w, ConditioningKind::Twr).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        // a two-knob policy holds its offset
        let v = walk_schedule(
            3,
            [1.6, 4.5],
            &KnobWalk {
                view_deg: 20.0,
                ..w
            },
            ConditioningKind::TwrView,
        )
        .unwrap();
        assert!(v.points().iter().all(|p| p.1.len() == 2 && p.1[1] == 20.0));
    }

    /// Hand-checkable cases of the point-mass bound, gate 1.5 m square at (10, 0, 2) facing +x.
    #[test]
    fn the_least_acceleration_to_an_opening_by_hand() {
        let gate = Gate::new([10.0, 0.0, 2.0], 0.0);
        let at = |x: f64, y: f64, z: f64| Vector3::new(x, y, z);
        // without gravity, at rest 10 m in front of it: the distance stays 10 m, so the least
        // acceleration is 2 * 10 / T^2 at the horizon T
        let (a, t) =
            least_accel_to_opening(&at(0.0, 0.0, 2.0), &at(0.0, 0.0, 0.0), &gate, 0.0, 0.0, 2.0);
        assert!(
            (a - 5.0).abs() < 1e-9 && (t - 2.0).abs() < 1e-9,
            "{a} at {t}"
        );
        // flying straight through its centre without gravity: nothing needed, on arrival at
        // the plane at 1 s (the opening has no depth)
        let (a, t) = least_accel_to_opening(
            &at(0.0, 0.0, 2.0),
            &at(10.0, 0.0, 0.0),
            &gate,
            0.0,
            0.0,
            3.0,
        );
        assert!(a < 1e-9 && (t - 1.0).abs() < 1e-9, "{a} at {t}");
        // with gravity the same line needs thrust: at 1 s the drift point is 4.905 m low, 4.155
        // m below the opening's lower edge, so at most 2 * 4.155 = 8.31 m/s^2
        let (a, _) = least_accel_to_opening(
            &at(0.0, 0.0, 2.0),
            &at(10.0, 0.0, 0.0),
            &gate,
            0.0,
            9.81,
            3.0,
        );
        assert!(a > 0.0 && a <= 8.31 + 1e-9, "{a}");
        // falling onto its centre: 4.905 m above, 10 m/s toward it, 1 s of free fall
        let (a, t) = least_accel_to_opening(
            &at(0.0, 0.0, 6.905),
            &at(10.0, 0.0, 0.0),
            &gate,
            0.0,
            9.81,
            3.0,
        );
        assert!(a < 1e-9 && (t - 1.0).abs() < 1e-9, "{a} at {t}");
        // 3 m to the side, flying parallel at 10 m/s, no gravity: at 1 s the drift point is
        // 3 - 0.75 = 2.25 m from the opening's edge, 2 * 2.25 / 1 = 4.5 m/s^2; arriving later
        // costs less (the along-track miss grows slower than t^2), so the least is below that
        let (a, t) = least_accel_to_opening(
            &at(0.0, 3.0, 2.0),
            &at(10.0, 0.0, 0.0),
            &gate,
            0.0,
            0.0,
            3.0,
        );
        assert!(a < 4.5 && a > 2.0 * 2.25 / 9.0, "{a} at {t}");
        assert!(t > 1.0, "{t}");
        // a body radius shrinks the opening: 0.25 m more to cover
        let (b, _) = least_accel_to_opening(
            &at(0.0, 3.0, 2.0),
            &at(10.0, 0.0, 0.0),
            &gate,
            0.25,
            0.0,
            3.0,
        );
        assert!(b > a, "{b} vs {a}");
    }

    /// The walked policy itself, flown on from the state at its crashed walk's last step,
    /// crashes again at the same moment: the state is the flight's, whole.
    #[test]
    fn a_rescue_by_the_walked_policy_itself_replays_its_crash() {
        let lp = crate::run::LoadedPolicy::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/assets/default"
        )))
        .unwrap();
        let walk = KnobWalk {
            max_step: 1.5,
            ..Default::default()
        };
        let mut checked = 0;
        for seed in 0..12 {
            let o = fly_walk(&lp.env, &mut lp.actor(), seed, &walk).unwrap();
            let Some(state) = o.state_at_last_step.as_ref().filter(|_| o.crashed) else {
                continue;
            };
            let r = rescue_from(
                &lp.env,
                &lp.env,
                &mut lp.actor(),
                state,
                &o.knob_at_end,
                30.0,
            )
            .unwrap();
            assert!(r.crashed, "walk {seed}: {r:?} after {o:?}");
            assert!(
                (r.flown_s - o.since_last_step_s).abs() < 0.021,
                "walk {seed}: {r:?} against {} s",
                o.since_last_step_s
            );
            checked += 1;
        }
        assert!(checked >= 2, "{checked}");
    }

    #[test]
    fn a_rescuer_that_reads_or_acts_otherwise_is_refused_by_what_differs() {
        use quadsim::{ObsFrame, ThrustLimitMode};
        let base = EnvConfig::default();
        assert!(check_rescuer(&base, &base).is_ok());
        let mut body = base.clone();
        body.observation.frame = ObsFrame::Body;
        let e = check_rescuer(&base, &body).unwrap_err().to_string();
        assert!(e.contains("next_gate") && e.contains("body frame"), "{e}");
        let mut scaled = base.clone();
        scaled.thrust_limit = ThrustLimitMode::Scale;
        let e = check_rescuer(&base, &scaled).unwrap_err().to_string();
        assert!(e.contains("thrust action"), "{e}");
        let mut other_scale = base.clone();
        other_scale.thrust_action_max = Some(30.0);
        assert!(check_rescuer(&base, &other_scale).is_err());
    }

    #[test]
    fn bad_walks_are_refused() {
        let k = ConditioningKind::Twr;
        for w in [
            KnobWalk {
                every_s: 0.0,
                ..Default::default()
            },
            KnobWalk {
                duration_s: f64::NAN,
                ..Default::default()
            },
            KnobWalk {
                max_step: -1.0,
                ..Default::default()
            },
        ] {
            assert!(walk_schedule(0, [1.6, 4.5], &w, k).is_err());
        }
        assert!(walk_schedule(0, [4.5, 1.6], &KnobWalk::default(), k).is_err());
    }
}
