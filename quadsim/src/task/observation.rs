//! The observation of a [`RaceEnv`] (its blocks where [`crate::ObservationLayout`] puts them,
//! docs/DESIGN.md section 5 "Observation") and its noise ([`crate::perturb`]): the true state with one
//! Gaussian draw per policy step on position, body velocity, attitude and body rates.

use super::state::NoiseDraw;
use super::RaceEnv;
use crate::dynamics::QuadState;
use crate::math::{quat_from_axis_angle, rotate_inv, rotation_matrix};
use crate::observation::{
    GateEncoding, ObsBlock, ObsFrame, ObservationLayout, Toggle, HISTORY_ENTRY,
};
use nalgebra::Vector3;
use rand::Rng;
use rand_distr::StandardNormal;

impl RaceEnv {
    /// Draws this policy step's observation noise (no-op when the noise is off).
    pub(super) fn draw_noise(&mut self) {
        if !self.sh.noisy {
            return;
        }
        let n = self.sh.noise_sd;
        let rng = &mut self.aux_rng;
        let mut v = |sd: f64| {
            if sd == 0.0 {
                return Vector3::zeros();
            }
            Vector3::from_fn(|_, _| sd * rng.sample::<f64, _>(StandardNormal))
        };
        self.noise = NoiseDraw {
            position: v(n.position),
            velocity: v(n.velocity),
            attitude: v(n.attitude),
            body_rates: v(n.body_rates),
        };
    }

    /// Writes the observation into `out`, block by block in the order and at the offsets of
    /// the env's [`crate::ObservationLayout`] ([`Self::observation_layout`]): debug builds
    /// check that each block ends where the layout says, and the tests that the writer fills
    /// exactly the layout's floats for every option combination.
    ///
    /// # Shapes
    /// `out`: `obs_dim`.
    pub fn write_observation(&self, out: &mut [f32]) {
        let o = &self.sh.cfg.observation;
        let s = &self.observed_state();
        let q = &s.q_world_body;
        let mut w = Writer { out, k: 0 };
        w.put3(&s.pos_world);
        self.block_ends(ObsBlock::POSITION, w.k);
        w.put3(&(rotate_inv(q, &s.vel_world) + self.noise.velocity));
        self.block_ends(ObsBlock::VELOCITY, w.k);
        let r = rotation_matrix(q);
        for i in 0..3 {
            for j in 0..3 {
                w.put(r[(i, j)]);
            }
        }
        self.block_ends(ObsBlock::ATTITUDE, w.k);
        if o.body_rates == Toggle::On {
            w.put3(&s.omega_body);
            self.block_ends(ObsBlock::BODY_RATES, w.k);
        }
        let fr = |v: Vector3<f64>| match o.frame {
            ObsFrame::World => v,
            ObsFrame::Body => rotate_inv(q, &v),
        };
        let n = self.sh.gates.len();
        let g = &self.sh.gates[self.next_gate];
        let g2 = &self.sh.gates[(self.next_gate + 1) % n];
        match o.gate {
            GateEncoding::Center => w.put3(&fr(g.center - s.pos_world)),
            GateEncoding::Corners => {
                for c in &g.corners {
                    w.put3(&fr(c - s.pos_world));
                }
            }
        }
        self.block_ends(ObsBlock::NEXT_GATE, w.k);
        if o.next_next == Toggle::On {
            match o.gate {
                GateEncoding::Center => w.put3(&fr(g2.center - g.center)),
                GateEncoding::Corners => {
                    for (c2, c) in g2.corners.iter().zip(&g.corners) {
                        w.put3(&fr(c2 - c));
                    }
                }
            }
            self.block_ends(ObsBlock::NEXT_NEXT_GATE, w.k);
        }
        if o.previous_action == Toggle::On {
            for a in self.prev_action {
                w.put(a as f64);
            }
            self.block_ends(ObsBlock::PREVIOUS_ACTION, w.k);
        }
        if o.airframe == Toggle::On {
            for f in self.figures {
                w.put(f as f64);
            }
            self.block_ends(ObsBlock::AIRFRAME, w.k);
        }
        if o.latency == Toggle::On {
            w.put(self.known_latency_s());
            self.block_ends(ObsBlock::LATENCY, w.k);
        }
        let k = w.k;
        w.out[k..k + self.history.len()].copy_from_slice(&self.history);
        if !self.history.is_empty() {
            self.block_ends(ObsBlock::HISTORY, k + self.history.len());
        }
        debug_assert_eq!(k + self.history.len(), self.sh.layout.dim());
    }

    /// The command latency the flight stack knows (s): this episode's with described
    /// randomization, the configured one otherwise (the observation's `latency` block).
    pub fn known_latency_s(&self) -> f64 {
        let cfg = &self.sh.cfg;
        let steps = if self.sh.described {
            self.latency
        } else {
            cfg.action_latency_steps
        };
        steps as f64 * cfg.physics_dt
    }

    /// Debug builds: the layout's block `name` ends at float `k`, where the writer is.
    fn block_ends(&self, name: &str, k: usize) {
        debug_assert_eq!(
            self.sh.layout.range(name).map(|r| r.end),
            Some(k),
            "observation block `{name}` against {}",
            self.sh.layout
        );
    }

    /// Body velocity (m/s) and body rates (rad/s) as this step's observation shows them
    /// (noise included).
    fn observed_motion(&self) -> [f32; 6] {
        let s = self.observed_state();
        let vb = rotate_inv(&s.q_world_body, &s.vel_world) + self.noise.velocity;
        let w = s.omega_body;
        [vb.x, vb.y, vb.z, w.x, w.y, w.z].map(|x| x as f32)
    }

    /// One history entry: what this step's observation showed and the action chosen on it.
    fn history_entry(&self, action: &[f32; 4]) -> [f32; HISTORY_ENTRY] {
        let m = self.observed_motion();
        let mut e = [0.0; HISTORY_ENTRY];
        e[..6].copy_from_slice(&m);
        e[6..].copy_from_slice(action);
        e
    }

    /// Shifts the history by one entry and writes this step's at the front (no-op without
    /// history). Called before the step's physics, while the state is the one observed.
    pub(super) fn push_history(&mut self, action: &[f32; 4]) {
        if self.history.is_empty() {
            return;
        }
        let e = self.history_entry(action);
        let n = self.history.len();
        self.history
            .copy_within(0..n - HISTORY_ENTRY, HISTORY_ENTRY);
        self.history[..HISTORY_ENTRY].copy_from_slice(&e);
    }

    /// Fills every history entry with this (first) observation and a zero action.
    pub(super) fn fill_history(&mut self) {
        let k = self.sh.cfg.observation.history;
        let e = self.history_entry(&[0.0; 4]);
        self.history.clear();
        for _ in 0..k {
            self.history.extend_from_slice(&e);
        }
    }

    /// The state estimate the observation is computed from: the true state with this step's
    /// observation noise on position, attitude and body rates (the body-velocity noise is
    /// added in the body frame by [`Self::write_observation`]).
    fn observed_state(&self) -> QuadState {
        let mut s = self.state;
        if self.sh.noisy {
            let n = &self.noise;
            s.pos_world += n.position;
            s.q_world_body *= quat_from_axis_angle(&n.attitude);
            crate::math::normalize(&mut s.q_world_body);
            s.omega_body += n.body_rates;
        }
        s
    }

    /// Where each block of the observation sits (from the config's observation options).
    pub fn observation_layout(&self) -> &ObservationLayout {
        &self.sh.layout
    }

    /// The observation as a new vector (convenience; [`Self::write_observation`] does not allocate).
    pub fn observation(&self) -> Vec<f32> {
        let mut v = vec![0.0; self.sh.obs_dim];
        self.write_observation(&mut v);
        v
    }
}

/// The observation buffer and the next float to write.
struct Writer<'a> {
    out: &'a mut [f32],
    k: usize,
}

impl Writer<'_> {
    fn put(&mut self, v: f64) {
        self.out[self.k] = v as f32;
        self.k += 1;
    }
    fn put3(&mut self, v: &Vector3<f64>) {
        for i in 0..3 {
            self.put(v[i]);
        }
    }
}
