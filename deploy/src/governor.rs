//! A slew-rate limit between the person's knob and the policy: the knob value flown follows
//! the value asked for at a bounded rate, so a step of the knob reaches the policy (and
//! whatever else reads the knob, such as a thrust clamp) as a ramp.
//!
//! With `v` the value flown at the last call (time `t0`) and `a` the value asked at time `t`,
//! the value flown at `t` is
//!
//! `v' = v + clamp(a - v, -down (t - t0), up (t - t0))`
//!
//! (`up`, `down` in knob units per second, each `> 0`; `f64::INFINITY` passes that direction
//! at once). The first call passes `a` through. A
//! flight controller calls [`SlewLimit::apply`] once per control step with its clock and feeds
//! the result to [`crate::Policy::act`].
//!
//! Why a policy needs it: a conditioned policy flies the line of the knob value it reads, and
//! the line of a less capable knob value cannot always be joined at once from a state of a
//! more capable one (the racing application's measurements: RESULTS.md exp42 and exp48).

use crate::error::{Error, Result};

/// A slew-rate limit on one knob value (see the module docs for the equation).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SlewLimit {
    up: f64,
    down: f64,
    last: Option<(f64, f32)>,
}

impl SlewLimit {
    /// A limit of `up` units per second on rises and `down` on falls; each must be `> 0`, and
    /// `f64::INFINITY` passes that direction at once.
    pub fn new(up: f64, down: f64) -> Result<Self> {
        if up.is_nan() || up <= 0.0 || down.is_nan() || down <= 0.0 {
            return Err(Error::InvalidSetting(
                "a knob slew rate must be > 0 (infinite for no limit that way)",
            ));
        }
        Ok(Self {
            up,
            down,
            last: None,
        })
    }

    /// The same limit both ways (finite, `> 0`).
    pub fn symmetric(rate: f64) -> Result<Self> {
        if !rate.is_finite() {
            return Err(Error::InvalidSetting(
                "a symmetric knob slew rate must be finite and > 0",
            ));
        }
        Self::new(rate, rate)
    }

    /// The rise rate (units per second).
    pub fn up(&self) -> f64 {
        self.up
    }

    /// The fall rate (units per second).
    pub fn down(&self) -> f64 {
        self.down
    }

    /// The value flown at the last call, if any.
    pub fn last(&self) -> Option<f32> {
        self.last.map(|(_, v)| v)
    }

    /// Forgets the value flown (a new flight: the next call passes its value through).
    pub fn reset(&mut self) {
        self.last = None;
    }

    /// The value flown at time `t` (s; a time before the last call's counts as no time passed)
    /// when `asked` is asked for. A non-finite `asked` passes through unchanged and is not
    /// remembered, so the caller's own input check ([`crate::Policy::act`]) sees it.
    pub fn apply(&mut self, t: f64, asked: f32) -> f32 {
        if !asked.is_finite() {
            return asked;
        }
        let flown = match self.last {
            None => asked,
            Some((t0, v0)) => {
                let dt = (t - t0).max(0.0);
                let step = asked - v0;
                let max = if step >= 0.0 { self.up } else { self.down } * dt;
                if f64::from(step.abs()) > max {
                    v0 + step.signum() * max as f32
                } else {
                    asked
                }
            }
        };
        let t_kept = self.last.map_or(t, |(t0, _)| t0.max(t));
        self.last = Some((t_kept, flown));
        flown
    }
}

#[cfg(test)]
mod tests {
    use super::SlewLimit;

    #[test]
    fn a_step_arrives_as_a_ramp_at_the_rate_each_way() {
        let mut l = SlewLimit::symmetric(1.0).unwrap();
        assert_eq!(l.apply(0.0, 4.5), 4.5, "the first call passes through");
        // asked 1.6 at t = 0.02: 1 per second -> 0.02 lower
        assert!((l.apply(0.02, 1.6) - 4.48).abs() < 1e-6);
        // 2.9 below takes 2.9 s; at t = 1.02 s it is 1.02 below the start
        assert!((l.apply(1.02, 1.6) - 3.48).abs() < 1e-5);
        assert!((l.apply(10.0, 1.6) - 1.6).abs() < 1e-6, "reached and held");
        // up again, faster limit up than down
        let mut a = SlewLimit::new(2.0, 0.5).unwrap();
        a.apply(0.0, 2.0);
        assert!((a.apply(0.5, 4.0) - 3.0).abs() < 1e-6);
        assert!((a.apply(1.5, 1.0) - 2.5).abs() < 1e-6);
    }

    #[test]
    fn an_infinite_rate_passes_that_way_at_once() {
        let mut l = SlewLimit::new(1.0, f64::INFINITY).unwrap();
        l.apply(0.0, 2.0);
        assert_eq!(l.apply(0.02, 1.6), 1.6);
        assert!((l.apply(0.52, 4.5) - 2.1).abs() < 1e-6);
    }

    #[test]
    fn time_going_back_and_bad_inputs_move_nothing() {
        let mut l = SlewLimit::symmetric(1.0).unwrap();
        l.apply(5.0, 3.0);
        assert_eq!(
            l.apply(4.0, 1.6),
            3.0,
            "a clock going back is no time passed"
        );
        // and the clock it keeps is the later one: 0.5 s after t = 5, not after t = 4
        assert!((l.apply(5.5, 1.6) - 2.5).abs() < 1e-6);
        assert!(l.apply(6.0, f32::NAN).is_nan());
        assert!(
            (l.last().unwrap() - 2.5).abs() < 1e-6,
            "NaN is not remembered"
        );
        l.reset();
        assert_eq!(l.apply(7.0, 1.6), 1.6);
        for (up, down) in [(0.0, 1.0), (1.0, -1.0), (f64::NAN, 1.0)] {
            assert!(SlewLimit::new(up, down).is_err());
        }
        assert!(SlewLimit::symmetric(f64::INFINITY).is_err());
    }
}
