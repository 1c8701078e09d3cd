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

use crate::eval::{flight_env, fly, Actor, FlightSettings};
use crate::schedule::{Schedule, SlewLimiter};
use crate::RacingError;
use quadsim::{ConditioningKind, EnvConfig};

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
    let mut samples: Vec<(f64, f64, usize)> = Vec::new();
    let mut slew = SlewLimiter::from_rates(walk.slew_up, walk.slew_down)?;
    let f = fly(
        &mut env,
        actor,
        &settings,
        &mut |t, _| SlewLimiter::flown(slew.as_mut(), t, schedule.value_at(t)),
        &mut |s| samples.push((s.t, s.speed, s.next_gate)),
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
    let (speed_at_last_step, next_gate_at_last_step) = samples
        .iter()
        .rev()
        .find(|s| s.0 <= at + 1e-9)
        .map_or((0.0, 0), |s| (s.1, s.2));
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
