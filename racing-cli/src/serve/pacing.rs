//! Pacing a simulation to the wall clock: policy step `k` of a flight is released at
//! `t_k = t_start + k T` (`T` = 1 / `policy_rate_hz`, 20 ms at 50 Hz), so sim time and wall time
//! advance together without drift (each deadline is absolute, not "sleep T after the work").
//!
//! A step that falls more than `max_lag` behind its deadline (the process was suspended, the
//! machine overloaded) does not make the flight race through the backlog to catch up: the
//! schedule restarts from that moment, `t_{k+1} = now + T`, and the slip is counted.

use std::time::{Duration, Instant};

/// Deadlines of a fixed-rate loop, see the module docs.
#[derive(Clone, Debug)]
pub struct Pacer {
    period: Duration,
    max_lag: Duration,
    next: Instant,
    slips: u64,
}

impl Pacer {
    /// A pacer whose first deadline is `start`; `period` is `T` (s), `max_lag` the lateness
    /// (s) above which the schedule restarts.
    pub fn new(period: Duration, max_lag: Duration, start: Instant) -> Self {
        Self {
            period,
            max_lag,
            next: start,
            slips: 0,
        }
    }

    /// The wait from `now` until the current deadline (zero when it has passed), and moves
    /// on to the next deadline.
    pub fn delay(&mut self, now: Instant) -> Duration {
        let due = self.next;
        if now > due + self.max_lag {
            self.slips += 1;
            self.next = now + self.period;
            return Duration::ZERO;
        }
        self.next = due + self.period;
        due.saturating_duration_since(now)
    }

    /// Sleeps until the current deadline and moves on to the next ([`Self::delay`] at the
    /// current time).
    pub fn wait(&mut self) {
        let d = self.delay(Instant::now());
        if !d.is_zero() {
            std::thread::sleep(d);
        }
    }

    /// How often a step was late by more than `max_lag` and the schedule restarted.
    pub fn slips(&self) -> u64 {
        self.slips
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn deadlines_are_absolute_so_work_time_does_not_drift() {
        let t0 = Instant::now();
        let mut p = Pacer::new(20 * MS, 100 * MS, t0);
        // the first step is due at once
        assert_eq!(p.delay(t0), Duration::ZERO);
        // 5 ms of work after step 0: wait 15 ms for step 1 (due at 20 ms)
        assert_eq!(p.delay(t0 + 5 * MS), 15 * MS);
        // step 1 overran to 47 ms: step 2 (due at 40 ms) goes at once, step 3 still at 60 ms
        assert_eq!(p.delay(t0 + 47 * MS), Duration::ZERO);
        assert_eq!(p.delay(t0 + 50 * MS), 10 * MS);
        assert_eq!(p.slips(), 0);
    }

    #[test]
    fn a_long_stall_restarts_the_schedule_instead_of_bursting() {
        let t0 = Instant::now();
        let mut p = Pacer::new(20 * MS, 100 * MS, t0);
        assert_eq!(p.delay(t0), Duration::ZERO);
        // suspended for a second: step 1 (due at 20 ms) is 980 ms late
        assert_eq!(p.delay(t0 + 1000 * MS), Duration::ZERO);
        assert_eq!(p.slips(), 1);
        // the next step is one period after the stall, not 49 steps of backlog
        assert_eq!(p.delay(t0 + 1001 * MS), 19 * MS);
    }
}
