//! Conditioning schedules: the knob a user turns during a flight.
//!
//! A schedule is a list of `(time_s, value)` breakpoints written `t0:v0,t1:v1,...`
//! (e.g. `0:4.5,6:1.8,12:3.0`). The value is held from each breakpoint until the next one
//! (a step function, like a person turning a dial). For vector conditioning
//! (TWR and viewing offset together) a value is `v1/v2`, e.g. `0:3.0/0,5:3.0/30`.

use crate::RacingError;
use std::fmt;
use std::str::FromStr;

/// A piecewise-constant conditioning schedule over flight time.
#[derive(Clone, Debug, PartialEq)]
pub struct Schedule {
    /// Breakpoints sorted by strictly increasing time; the first is at `t = 0`.
    points: Vec<(f64, Vec<f32>)>,
}

/// Why a schedule string was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScheduleError {
    /// The string held no breakpoint.
    #[error("empty schedule: expected `t:value[,t:value...]`, e.g. `0:4.5,6:1.8`")]
    Empty,
    /// One breakpoint is not `time:value`.
    #[error("breakpoint {index} (`{text}`): {reason}")]
    Bad {
        /// 0-based position in the list.
        index: usize,
        /// The breakpoint as written.
        text: String,
        /// What is wrong with it.
        reason: String,
    },
}

impl Schedule {
    /// A schedule holding one value for the whole flight.
    pub fn constant(value: Vec<f32>) -> Self {
        Self {
            points: vec![(0.0, value)],
        }
    }

    /// The breakpoints `(time_s, value)`.
    pub fn points(&self) -> &[(f64, Vec<f32>)] {
        &self.points
    }

    /// Length of every value vector.
    pub fn dim(&self) -> usize {
        self.points[0].1.len()
    }

    /// The value in force at time `t` (seconds); times before 0 give the first value.
    pub fn value_at(&self, t: f64) -> &[f32] {
        let idx = self.points.partition_point(|(tp, _)| *tp <= t);
        &self.points[idx.saturating_sub(1)].1
    }

    /// Index of the breakpoint in force at time `t`.
    pub fn segment_at(&self, t: f64) -> usize {
        self.points
            .partition_point(|(tp, _)| *tp <= t)
            .saturating_sub(1)
    }
}

/// A slew-rate limit on the knob's first component (TWR) between the person and the flight
/// stack: the value flown moves toward the value asked for by at most `up` per second when it
/// rises and `down` per second when it falls, so a step of the knob reaches the policy and the
/// thrust clamp as a ramp. An infinite rate passes that direction's steps at once (a limit on
/// rises alone: more thrust allowed arrives over a ramp, less at once). Other components pass
/// through unchanged.
#[derive(Clone, Debug, PartialEq)]
pub struct SlewLimiter {
    limit: deploy::SlewLimit,
}

impl SlewLimiter {
    /// A limiter of `rate` units of the first component per second, up and down alike (finite,
    /// > 0).
    pub fn new(rate: f64) -> Result<Self, RacingError> {
        let limit = deploy::SlewLimit::symmetric(rate)
            .map_err(|e| RacingError::Input(format!("{e}, got {rate}")))?;
        Ok(Self { limit })
    }

    /// A limiter of `up` units per second on rises and `down` on falls; each > 0, and
    /// `f64::INFINITY` for no limit in that direction.
    pub fn asymmetric(up: f64, down: f64) -> Result<Self, RacingError> {
        let limit = deploy::SlewLimit::new(up, down)
            .map_err(|e| RacingError::Input(format!("{e}, got rise {up}, fall {down}")))?;
        Ok(Self { limit })
    }

    /// A limiter of the given rates (each `None` for no limit that way), or `None` when both
    /// are `None`.
    pub fn from_rates(up: Option<f64>, down: Option<f64>) -> Result<Option<Self>, RacingError> {
        match (up, down) {
            (None, None) => Ok(None),
            (up, down) => {
                Self::asymmetric(up.unwrap_or(f64::INFINITY), down.unwrap_or(f64::INFINITY))
                    .map(Some)
            }
        }
    }

    /// The rise and fall rates (per second; infinite for none).
    pub fn rates(&self) -> (f64, f64) {
        (self.limit.up(), self.limit.down())
    }

    /// A fresh copy with the same rates and no value flown yet (a new flight).
    pub fn restarted(&self) -> Self {
        let mut limit = self.limit;
        limit.reset();
        Self { limit }
    }

    /// [`Self::apply`] through `limiter` where there is one, `asked` itself where there is none.
    pub fn flown(limiter: Option<&mut Self>, t: f64, asked: &[f32]) -> Vec<f32> {
        match limiter {
            Some(l) => l.apply(t, asked),
            None => asked.to_vec(),
        }
    }

    /// The value flown at time `t` (s, non-decreasing over calls) when `asked` is asked for;
    /// the first call passes `asked` through. The first component goes through
    /// [`deploy::SlewLimit`] (the limit a flight controller runs), the others pass.
    pub fn apply(&mut self, t: f64, asked: &[f32]) -> Vec<f32> {
        let mut out = asked.to_vec();
        if let Some(first) = out.first_mut() {
            *first = self.limit.apply(t, *first);
        }
        out
    }
}

impl FromStr for Schedule {
    type Err = ScheduleError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let mut points: Vec<(f64, Vec<f32>)> = Vec::new();
        for (index, part) in s.split(',').map(str::trim).enumerate() {
            if part.is_empty() {
                continue;
            }
            let bad = |reason: String| ScheduleError::Bad {
                index,
                text: part.to_string(),
                reason,
            };
            let (t, v) = part
                .split_once(':')
                .ok_or_else(|| bad("expected `time:value`".into()))?;
            let t: f64 = t
                .trim()
                .parse()
                .map_err(|_| bad(format!("time `{t}` is not a number")))?;
            if !t.is_finite() || t < 0.0 {
                return Err(bad("time must be finite and >= 0".into()));
            }
            let value = v
                .split('/')
                .map(|x| {
                    x.trim()
                        .parse::<f32>()
                        .ok()
                        .filter(|x| x.is_finite())
                        .ok_or_else(|| bad(format!("value `{x}` is not a finite number")))
                })
                .collect::<Result<Vec<f32>, _>>()?;
            if let Some((tp, vp)) = points.last() {
                if t <= *tp {
                    return Err(bad(format!("times must increase (previous {tp})")));
                }
                if vp.len() != value.len() {
                    return Err(bad(format!(
                        "value has {} components, previous ones {}",
                        value.len(),
                        vp.len()
                    )));
                }
            } else if t != 0.0 {
                return Err(bad("the first breakpoint must be at time 0".into()));
            }
            points.push((t, value));
        }
        if points.is_empty() {
            return Err(ScheduleError::Empty);
        }
        Ok(Self { points })
    }
}

impl fmt::Display for Schedule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, (t, v)) in self.points.iter().enumerate() {
            if i > 0 {
                write!(f, ",")?;
            }
            write!(f, "{t}:")?;
            for (j, x) in v.iter().enumerate() {
                if j > 0 {
                    write!(f, "/")?;
                }
                write!(f, "{x}")?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_holds_values_between_breakpoints() {
        let s: Schedule = "0:4.5,6:1.8,12:3.0".parse().unwrap();
        assert_eq!(s.value_at(0.0), &[4.5]);
        assert_eq!(s.value_at(5.999), &[4.5]);
        assert_eq!(s.value_at(6.0), &[1.8]);
        assert_eq!(s.value_at(100.0), &[3.0]);
        assert_eq!(s.segment_at(7.0), 1);
        assert_eq!(s.to_string(), "0:4.5,6:1.8,12:3");
    }

    #[test]
    fn vector_values() {
        let s: Schedule = "0:3/0, 5:3/30".parse().unwrap();
        assert_eq!(s.dim(), 2);
        assert_eq!(s.value_at(6.0), &[3.0, 30.0]);
    }

    #[test]
    fn rejects_bad_input_with_position() {
        for bad in [
            "",
            "1:4.5",
            "0:4.5,0:2",
            "0:4.5,x:2",
            "0:abc",
            "0:1/2,3:1",
            "0-4",
            "0:nan",
        ] {
            let e = bad.parse::<Schedule>();
            assert!(e.is_err(), "{bad:?} should fail");
        }
        let e = "0:4.5,3:zz".parse::<Schedule>().unwrap_err();
        assert!(e.to_string().contains("breakpoint 1"), "{e}");
    }

    #[test]
    fn a_slew_limiter_ramps_steps_at_its_rate_both_ways() {
        let mut l = SlewLimiter::new(2.0).unwrap();
        assert_eq!(l.apply(0.0, &[3.0, 10.0]), vec![3.0, 10.0]);
        // asked 4.5 at once: 2 per second, 0.02 s steps -> 0.04 per step
        let v = l.apply(0.02, &[4.5, -5.0]);
        assert!((v[0] - 3.04).abs() < 1e-5 && v[1] == -5.0, "{v:?}");
        let mut t = 0.02;
        let mut last = v[0];
        while t < 1.0 {
            t += 0.02;
            last = l.apply(t, &[4.5, 0.0])[0];
        }
        assert!((last - 4.5).abs() < 1e-5, "reached after 0.75 s: {last}");
        // and down again
        let d = l.apply(t + 0.5, &[1.6])[0];
        assert!((d - 3.5).abs() < 1e-4, "{d}");
        assert!(SlewLimiter::new(0.0).is_err());
        assert!(SlewLimiter::new(f64::NAN).is_err());
        assert!(SlewLimiter::new(f64::INFINITY).is_err());
    }

    #[test]
    fn a_rise_only_limiter_ramps_rises_and_passes_falls_at_once() {
        let mut l = SlewLimiter::asymmetric(1.0, f64::INFINITY).unwrap();
        assert_eq!(l.apply(0.0, &[2.0]), vec![2.0]);
        // asked 4.0: 1 per second -> 2.5 after 0.5 s
        assert!((l.apply(0.5, &[4.0])[0] - 2.5).abs() < 1e-6);
        // asked 1.6 at once: passes at once
        assert_eq!(l.apply(0.52, &[1.6]), vec![1.6]);
        // and up again from there at 1 per second
        assert!((l.apply(1.52, &[4.5])[0] - 2.6).abs() < 1e-5);
        let mut f = SlewLimiter::asymmetric(f64::INFINITY, 0.5).unwrap();
        f.apply(0.0, &[3.0]);
        assert_eq!(f.apply(0.1, &[4.5]), vec![4.5]);
        assert!((f.apply(1.1, &[1.6])[0] - 4.0).abs() < 1e-6);
        assert!(SlewLimiter::asymmetric(0.0, 1.0).is_err());
        assert!(SlewLimiter::asymmetric(1.0, f64::NAN).is_err());
        assert!(SlewLimiter::asymmetric(1.0, -1.0).is_err());
    }
}
