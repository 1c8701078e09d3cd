//! Gates, laps and the world box during a step (docs/DESIGN.md section 4): each physics
//! tick's segment `p0 -> p1` is tested against every gate that can be reached within the
//! policy step; a forward pass of the next gate advances it, pays the progress up to the
//! crossing point, records the state in the next gate's reset buffer and times flying laps
//! at gate 1 (index 0); a frame hit or a backwards crossing, a miss beside the next gate
//! within `EnvConfig::miss_radius`, the floor and the world box end the episode.

use super::{CrashKind, EnvShared, RaceEnv, StepTally};
use crate::track::Crossing;
use nalgebra::Vector3;

/// Which gates a policy step can reach ([`RaceEnv::reachable_gates`]).
#[derive(Clone, Copy, Debug)]
pub(super) struct GateMask {
    /// Whether culling is on (tracks of at most 64 gates).
    cull: bool,
    /// Bit `i` set: gate `i` is tested.
    active: u64,
}

impl RaceEnv {
    /// Gates that cannot be reached within this policy step are skipped: the displacement
    /// over T = substeps * dt is at most |v| T + a_max T^2 / 2 with
    /// a_max = max(500, 2 (c_max + g)) m/s^2 (far above thrust + gravity + drag at racing
    /// speeds; a residual model with forces beyond that would break the bound), plus 0.1 m.
    /// NaN distances keep the gate active. Tracks with more than 64 gates check all gates.
    pub(super) fn reachable_gates(&self) -> GateMask {
        let sh = &self.sh;
        let horizon = sh.substeps as f64 * sh.dt;
        let reach =
            self.state.vel_world.norm() * horizon + 0.5 * sh.a_max * horizon * horizon + 0.1;
        let cull = sh.gates.len() <= 64;
        let mut active: u64 = 0;
        if cull {
            for (i, g) in sh.gates.iter().enumerate() {
                let d = (g.center - self.state.pos_world).norm();
                if d.is_nan() || d <= reach + g.hit_half * std::f64::consts::SQRT_2 {
                    active |= 1 << i;
                }
            }
        }
        GateMask { cull, active }
    }

    /// Tests the tick's segment `p0 -> p1` (tick start time `t0`) against the reachable
    /// gates and the miss rule, adding passes, laps, progress and a crash to `tally`.
    /// `sh` is this env's own [`EnvShared`], handed down by the caller: cloning the `Arc`
    /// here, once per physics tick, cost an atomic increment and decrement each time.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn cross_gates(
        &mut self,
        sh: &EnvShared,
        p0: &Vector3<f64>,
        p1: &Vector3<f64>,
        t0: f64,
        mask: GateMask,
        tally: &mut StepTally,
    ) {
        let rw = &sh.cfg.reward;
        for i in 0..sh.gates.len() {
            if mask.cull && mask.active & (1u64 << i) == 0 {
                continue;
            }
            let g = &sh.gates[i];
            match g.crossing(p0, p1) {
                Crossing::None => {}
                Crossing::Forward { t } => {
                    if i == self.next_gate {
                        let pp = p0 + (p1 - p0) * t;
                        let d_pass = (g.center - pp).norm();
                        tally.reward += rw.progress * (self.d_prev - d_pass);
                        tally.progress_m += self.d_prev - d_pass;
                        let tp = t0 + t * sh.dt;
                        if i == 0 {
                            if let Some(t_last) = self.last_gate0_time {
                                self.lap_times.push(tp - t_last);
                                tally.lap = Some(tp - t_last);
                            }
                            self.last_gate0_time = Some(tp);
                        }
                        tally.passed += 1;
                        self.gates_passed += 1;
                        self.next_gate = (i + 1) % sh.gates.len();
                        self.d_prev = (sh.gates[self.next_gate].center - pp).norm();
                        let n = sh.gates.len();
                        self.buffers[self.next_gate % n].push(self.state);
                    }
                }
                Crossing::Collision { .. } => {
                    tally.crash = Some(CrashKind::Gate { gate: i });
                    break;
                }
            }
        }
        if tally.crash.is_none() && sh.cfg.miss_radius > 0.0 {
            let g = &sh.gates[self.next_gate];
            if g.missed(p0, p1, sh.cfg.miss_radius) {
                tally.crash = Some(CrashKind::MissedGate {
                    gate: self.next_gate,
                });
            }
        }
    }

    /// The floor and world-box test of the tick's end position `p1`: the floor is hit when the
    /// centre is less than `EnvConfig::body_radius` above it.
    ///
    /// A non-finite state reaches the position within a step and fails the box test (NaN
    /// compares false); the full check runs once per policy step.
    pub(super) fn bounds_crash(&self, p1: &Vector3<f64>) -> Option<CrashKind> {
        let wbox = &self.sh.track.world_box;
        if p1.z < wbox.min[2] + self.sh.cfg.body_radius {
            return Some(CrashKind::Floor);
        }
        if !wbox.contains(p1) {
            return Some(if self.state.is_finite() {
                CrashKind::OutOfBounds
            } else {
                CrashKind::NonFinite
            });
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::{GateMask, StepTally};
    use crate::{EnvConfig, RaceEnv};
    use nalgebra::Vector3;

    /// The culling bound by hand (default step: 20 ticks of 1 ms): gate 0 is tested iff its
    /// centre lies within `|v| T + a_max T^2 / 2 + 0.1 + hit_half sqrt 2` of the drone.
    #[test]
    fn a_gate_is_tested_iff_it_lies_within_the_documented_bound() {
        let mut env = RaceEnv::new(EnvConfig::default()).unwrap();
        env.reset_at_start();
        let (t, a_max) = (0.02, env.sh.a_max);
        assert_eq!(env.sh.substeps as f64 * env.sh.dt, t);
        let g = env.sh.gates[0];
        let bound = 30.0 * t + 0.5 * a_max * t * t + 0.1 + g.hit_half * 2f64.sqrt();
        let dir = Vector3::new(0.6, -0.8, 0.0);
        for (offset, tested) in [(-1e-6, true), (1e-6, false)] {
            let mut s = *env.state();
            s.pos_world = g.center + dir * (bound + offset);
            s.vel_world = Vector3::new(0.0, 30.0, 0.0);
            env.set_state(s);
            let mask = env.reachable_gates();
            assert!(mask.cull, "a short track is culled");
            assert_eq!(
                mask.active & 1 == 1,
                tested,
                "offset {offset}, bound {bound}"
            );
        }
    }

    /// The floor is hit when the centre is less than `body_radius` above it: at 0.1 m
    /// (floor at 0) a point drone flies on, a 0.15 m body is down; at 0.16 m neither is.
    #[test]
    fn the_floor_is_hit_by_the_body_not_the_centre() {
        let mut cfg = EnvConfig::default();
        let point = RaceEnv::new(cfg.clone()).unwrap();
        cfg.body_radius = 0.15;
        let body = RaceEnv::new(cfg).unwrap();
        let floor = point.sh.track.world_box.min[2];
        let at = |h: f64| Vector3::new(0.0, 0.0, floor + h);
        assert_eq!(point.bounds_crash(&at(0.1)), None);
        assert_eq!(body.bounds_crash(&at(0.1)), Some(crate::CrashKind::Floor));
        assert_eq!(body.bounds_crash(&at(0.16)), None);
        assert_eq!(
            point.bounds_crash(&at(-0.01)),
            Some(crate::CrashKind::Floor)
        );
    }

    /// A body at least half a gate's opening wide cannot pass any gate: refused by name.
    #[test]
    fn a_body_as_wide_as_the_opening_is_refused() {
        for r in [0.75, 2.0, -0.1, f64::NAN] {
            let cfg = EnvConfig {
                body_radius: r,
                ..EnvConfig::default()
            };
            let err = RaceEnv::new(cfg).expect_err("refused").to_string();
            assert!(err.contains("body_radius"), "{r}: {err}");
        }
        let cfg = EnvConfig {
            body_radius: 0.74,
            ..EnvConfig::default()
        };
        assert!(RaceEnv::new(cfg).is_ok());
    }

    /// A gate outside the mask is not tested: a segment through gate 0's centre passes it
    /// only when its bit is set.
    #[test]
    fn a_gate_outside_the_mask_is_skipped() {
        let mut env = RaceEnv::new(EnvConfig::default()).unwrap();
        env.reset_at_start();
        assert_eq!(env.next_gate, 0);
        let g = env.sh.gates[0];
        let (p0, p1) = (g.center - g.normal * 0.05, g.center + g.normal * 0.05);
        for (active, passes) in [(1u64, 1), (!1u64, 0)] {
            let mut e = env.clone();
            let mut tally = StepTally::default();
            let mask = GateMask { cull: true, active };
            let sh = e.sh.clone();
            e.cross_gates(&sh, &p0, &p1, 0.0, mask, &mut tally);
            assert_eq!(tally.passed, passes, "mask {active:#x}");
        }
    }
}
