//! The observation of a [`RaceEnv`] (layout in [`crate::ObservationConfig`], docs/DESIGN.md
//! section 5 "Observation") and its noise ([`crate::perturb`]): the true state with one
//! Gaussian draw per policy step on position, body velocity, attitude and body rates.

use super::RaceEnv;
use crate::config::{GateEncoding, ObsFrame, Toggle};
use crate::dynamics::QuadState;
use crate::math::{quat_from_axis_angle, rotate_inv, rotation_matrix};
use nalgebra::Vector3;
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// One draw of the observation noise ([`crate::perturb`]): position (m), body velocity
/// (m/s), attitude axis-angle (rad), body rates (rad/s).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub(super) struct NoiseDraw {
    position: Vector3<f64>,
    velocity: Vector3<f64>,
    attitude: Vector3<f64>,
    body_rates: Vector3<f64>,
}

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

    /// Writes the observation (layout in [`crate::ObservationConfig`]) into `out`.
    ///
    /// # Shapes
    /// `out`: `obs_dim`.
    pub fn write_observation(&self, out: &mut [f32]) {
        let o = &self.sh.cfg.observation;
        let s = &self.observed_state();
        let q = &s.q_world_body;
        let mut k = 0;
        let mut put = |out: &mut [f32], v: f64| {
            out[k] = v as f32;
            k += 1;
        };
        for i in 0..3 {
            put(out, s.pos_world[i]);
        }
        let vb = rotate_inv(q, &s.vel_world) + self.noise.velocity;
        for i in 0..3 {
            put(out, vb[i]);
        }
        let r = rotation_matrix(q);
        for i in 0..3 {
            for j in 0..3 {
                put(out, r[(i, j)]);
            }
        }
        if o.body_rates == Toggle::On {
            for i in 0..3 {
                put(out, s.omega_body[i]);
            }
        }
        let fr = |v: Vector3<f64>| match o.frame {
            ObsFrame::World => v,
            ObsFrame::Body => rotate_inv(q, &v),
        };
        let n = self.sh.gates.len();
        let g = &self.sh.gates[self.next_gate];
        let g2 = &self.sh.gates[(self.next_gate + 1) % n];
        match o.gate {
            GateEncoding::Center => {
                let v = fr(g.center - s.pos_world);
                for i in 0..3 {
                    put(out, v[i]);
                }
                if o.next_next == Toggle::On {
                    let v = fr(g2.center - g.center);
                    for i in 0..3 {
                        put(out, v[i]);
                    }
                }
            }
            GateEncoding::Corners => {
                for c in &g.corners {
                    let v = fr(c - s.pos_world);
                    for i in 0..3 {
                        put(out, v[i]);
                    }
                }
                if o.next_next == Toggle::On {
                    for (c2, c) in g2.corners.iter().zip(&g.corners) {
                        let v = fr(c2 - c);
                        for i in 0..3 {
                            put(out, v[i]);
                        }
                    }
                }
            }
        }
        if o.previous_action == Toggle::On {
            for a in self.prev_action {
                put(out, a as f64);
            }
        }
        debug_assert_eq!(k, self.sh.obs_dim);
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

    /// The observation as a new vector (convenience; [`Self::write_observation`] does not allocate).
    pub fn observation(&self) -> Vec<f32> {
        let mut v = vec![0.0; self.sh.obs_dim];
        self.write_observation(&mut v);
        v
    }
}
