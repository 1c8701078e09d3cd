//! The parts of a [`RaceEnv`](super::RaceEnv)'s running state that are types of their own
//! (the latency pipeline's [`Command`], the observation noise draw, the per-gate reset rings)
//! and its serializable snapshots. Plain data: this file uses nothing of the rest of `task`,
//! whose files all use it.

use crate::conditioning::ConditioningSampling;
use crate::dynamics::QuadState;
use crate::perturb::PlantFactors;
use nalgebra::Vector3;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// A body-rate command as the controller receives it: mass-normalized thrust (m/s^2) and
/// rate set-point (rad/s).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct Command {
    /// Mass-normalized collective thrust (m/s^2).
    pub(super) c: f64,
    /// Body-rate set-point (rad/s).
    pub(super) omega_ref: Vector3<f64>,
}

/// One draw of the observation noise ([`crate::perturb`]): position (m), body velocity
/// (m/s), attitude axis-angle (rad), body rates (rad/s).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub(super) struct NoiseDraw {
    pub(super) position: Vector3<f64>,
    pub(super) velocity: Vector3<f64>,
    pub(super) attitude: Vector3<f64>,
    pub(super) body_rates: Vector3<f64>,
}

/// A fixed-capacity ring buffer of states.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct StateRing {
    pub(super) items: Vec<QuadState>,
    pub(super) next: usize,
    pub(super) cap: usize,
}

impl StateRing {
    /// Appends `s`, overwriting the oldest state once full.
    pub(super) fn push(&mut self, s: QuadState) {
        if self.items.len() < self.cap {
            self.items.push(s);
        } else {
            self.items[self.next] = s;
        }
        self.next = (self.next + 1) % self.cap;
    }
}

/// Defines [`RaceEnvSnapshot`] (format version 3), [`RaceEnvSnapshotV2`] and
/// [`RaceEnvSnapshotV1`] from one list of their fields (all `pub(super)`), in serialization
/// order, and the older versions' conversions: version 2 is version 1 with `history` after
/// `prev_action` and `thrust_scale` after `c_requested`, both absent in snapshots of earlier
/// builds; version 3 is version 2 with `knob_target` at the end.
macro_rules! snapshots {
    (
        $(#[$v2:meta])* v3;
        $(#[$v2old:meta])* v2;
        $(#[$v1:meta])* v1;
        { $($a:ident: $at:ty,)* }
        { $($b:ident: $bt:ty,)* }
        { $($c:ident: $ct:ty,)* }
    ) => {
        $(#[$v2])*
        #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
        pub struct RaceEnvSnapshot {
            $(pub(super) $a: $at,)*
            /// Absent in snapshots written before the observation history existed: none.
            #[serde(default)]
            pub(super) history: Vec<f32>,
            $(pub(super) $b: $bt,)*
            /// Absent in snapshots written before the thrust adaptation existed: 1.
            #[serde(default = "one")]
            pub(super) thrust_scale: f64,
            $(pub(super) $c: $ct,)*
            /// The target `(twr, view_offset_deg)` of a ramped knob change while one runs
            /// (format version 3).
            pub(super) knob_target: Option<(f64, f64)>,
        }

        $(#[$v2old])*
        #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
        pub struct RaceEnvSnapshotV2 {
            $(pub(super) $a: $at,)*
            #[serde(default)]
            pub(super) history: Vec<f32>,
            $(pub(super) $b: $bt,)*
            #[serde(default = "one")]
            pub(super) thrust_scale: f64,
            $(pub(super) $c: $ct,)*
        }

        #[cfg(test)]
        impl From<RaceEnvSnapshot> for RaceEnvSnapshotV2 {
            /// What a version-2 build wrote for the same state (tests of the upgrade).
            fn from(v: RaceEnvSnapshot) -> Self {
                Self {
                    $($a: v.$a,)*
                    history: v.history,
                    $($b: v.$b,)*
                    thrust_scale: v.thrust_scale,
                    $($c: v.$c,)*
                }
            }
        }

        impl From<RaceEnvSnapshotV2> for RaceEnvSnapshot {
            /// Version 2 had no ramped knob changes.
            fn from(v: RaceEnvSnapshotV2) -> Self {
                Self {
                    $($a: v.$a,)*
                    history: v.history,
                    $($b: v.$b,)*
                    thrust_scale: v.thrust_scale,
                    $($c: v.$c,)*
                    knob_target: None,
                }
            }
        }

        $(#[$v1])*
        #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
        pub struct RaceEnvSnapshotV1 {
            $(pub(super) $a: $at,)*
            $(pub(super) $b: $bt,)*
            $(pub(super) $c: $ct,)*
        }

        impl From<RaceEnvSnapshotV1> for RaceEnvSnapshot {
            /// Version 1 had no thrust adaptation (estimate 1) and no observation history.
            fn from(v: RaceEnvSnapshotV1) -> Self {
                Self {
                    $($a: v.$a,)*
                    history: Vec::new(),
                    $($b: v.$b,)*
                    thrust_scale: 1.0,
                    $($c: v.$c,)*
                    knob_target: None,
                }
            }
        }
    };
}

snapshots! {
    /// The mutable state of a [`RaceEnv`](super::RaceEnv)
    /// ([`RaceEnv::snapshot`](super::RaceEnv::snapshot)); serde-serializable, fields private.
    v3;
    /// [`RaceEnvSnapshot`] as format version 2 wrote it (before ramped knob changes): read by
    /// [`crate::RaceVecEnvSnapshot::from_v2`]. Fields private.
    v2;
    /// [`RaceEnvSnapshot`] as format version 1 wrote it (before the thrust adaptation and the
    /// observation history): read by [`crate::RaceVecEnvSnapshot::from_v1`] so that runs
    /// checkpointed by earlier builds still resume. Fields private.
    v1;
    // the flight and the episode's progress
    {
        state: QuadState, time: f64, steps: u32,
        next_gate: usize, d_prev: f64, prev_action: [f32; 4],
    }
    // the thrust command: applied (after the TWR clamp) and requested
    { c_applied: f64, c_requested: f64, }
    // the camera angle, the knob, the random streams, the reset rings, laps and the episode's
    // end, this episode's plant and latency pipeline, the noise draw
    {
        heading_error: f64,
        twr: f64, view_offset_deg: f64, sampling: ConditioningSampling,
        rng: ChaCha8Rng, aux_rng: ChaCha8Rng,
        buffers: Vec<StateRing>,
        lap_times: Vec<f64>, last_gate0_time: Option<f64>, gates_passed: u32,
        episode_return: f64, done: bool,
        plant: PlantFactors, latency: usize, commands: Vec<Command>, noise: NoiseDraw,
    }
}

fn one() -> f64 {
    1.0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(i: usize) -> QuadState {
        QuadState::at_rest(Vector3::new(i as f64, 0.0, 0.0), 0.0)
    }

    fn xs(r: &StateRing) -> Vec<f64> {
        r.items.iter().map(|s| s.pos_world.x).collect()
    }

    #[test]
    fn state_ring_fills_then_overwrites_its_oldest_entry() {
        let mut r = StateRing {
            items: Vec::new(),
            next: 0,
            cap: 3,
        };
        for i in 0..3 {
            r.push(state(i));
        }
        assert_eq!(xs(&r), [0.0, 1.0, 2.0]);
        assert_eq!(r.next, 0);
        // full: each push replaces the oldest, in order, and the length stays at `cap`
        r.push(state(3));
        assert_eq!(xs(&r), [3.0, 1.0, 2.0]);
        r.push(state(4));
        r.push(state(5));
        r.push(state(6));
        assert_eq!(xs(&r), [6.0, 4.0, 5.0]);
        assert_eq!(r.next, 1);
    }
}
