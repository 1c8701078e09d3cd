//! Resets of a [`RaceEnv`] (paper Sec. III-B.4, docs/DESIGN.md section 5 "Resets"): per-gate
//! ring buffers of recorded passing states, seeded with states at rest just before each gate
//! facing it; an episode starts at the track's start pose or at a random gate's recorded state
//! with a bounded perturbation ([`crate::ResetConfig`]); this episode's plant and latency are
//! drawn when randomization is on ([`crate::perturb`]).

use super::state::{Command, StateRing};
use super::RaceEnv;
use crate::conditioning::{uniform, Conditioning};
use crate::control::RateController;
use crate::dynamics::{QuadState, Quadrotor};
use crate::error::Result;
use crate::figures::airframe_figures;
use crate::math::{quat_from_axis_angle, quat_from_yaw};
use crate::perturb::{ModelError, PlantFactors};
use crate::track::Track;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Salt of the seed of each env's second random stream (observation noise and domain
/// randomization), so that switching those on leaves the other random draws as they were.
const AUX_SEED_SALT: u64 = 0x6E6F_6973_655F_646F;

impl RaceEnv {
    /// Reseeds (`ChaCha8Rng::seed_from_u64(seed)`, stream 0), refills the reset buffers and
    /// starts a new episode. Equal seeds give equal episodes.
    pub fn reset(&mut self, seed: u64) {
        self.reset_with_stream(seed, 0);
    }

    /// Like [`Self::reset`] on random stream `stream`; env `i` of a [`crate::RaceVecEnv`]
    /// uses `(seed, i)`.
    pub fn reset_with_stream(&mut self, seed: u64, stream: u64) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        self.rng = rng;
        let mut aux = ChaCha8Rng::seed_from_u64(seed ^ AUX_SEED_SALT);
        aux.set_stream(stream);
        self.aux_rng = aux;
        self.seed_buffers();
        self.reset_episode();
    }

    /// Refills every gate's reset buffer with its single seed state.
    fn seed_buffers(&mut self) {
        let sh = self.sh.clone();
        let hover = sh.cfg.params.hover_motor_speed();
        let cap = sh.cfg.reset.buffer_size;
        self.buffers = sh
            .track
            .gates
            .iter()
            .map(|g| {
                let n = g.normal();
                let p = clamp_into_box(&sh.track, g.center_vec() - n * sh.cfg.reset.seed_distance);
                let mut s = QuadState::at_rest(p, hover);
                s.q_world_body = quat_from_yaw(g.heading_deg.to_radians());
                let mut r = StateRing {
                    items: Vec::with_capacity(cap),
                    next: 0,
                    cap,
                };
                r.push(s);
                r
            })
            .collect();
    }

    /// Starts a new episode with this env's own random stream: conditioning drawn (unless
    /// fixed), then the track start pose with probability `start_probability`, otherwise a
    /// uniformly chosen gate and a uniformly chosen state from its buffer; then the bounded
    /// perturbation of [`crate::ResetConfig`].
    pub fn reset_episode(&mut self) {
        let sh = self.sh.clone();
        let cfg = &sh.cfg;
        self.cond =
            Conditioning::sample(&cfg.conditioning, self.sampling, sh.max_twr, &mut self.rng);
        self.knob_target = None;
        let from_start = self.rng.gen::<f64>() < cfg.reset.start_probability;
        let (mut s, gate) = if from_start {
            (self.start_state(), 0)
        } else {
            let g = self.rng.gen_range(0..sh.gates.len());
            let buf = &self.buffers[g];
            let k = self.rng.gen_range(0..buf.items.len());
            (buf.items[k], g)
        };
        let r = &cfg.reset;
        let mut noise = |b: f64| {
            Vector3::new(
                uniform(&mut self.rng, [-b, b]),
                uniform(&mut self.rng, [-b, b]),
                uniform(&mut self.rng, [-b, b]),
            )
        };
        let dp = noise(r.position_noise);
        let dv = noise(r.velocity_noise);
        let da = noise(r.attitude_noise);
        let dw = noise(r.rate_noise);
        s.pos_world = clamp_into_box(&sh.track, s.pos_world + dp);
        if !from_start {
            s.vel_world += dv;
            s.omega_body += dw;
        }
        s.q_world_body = quat_from_axis_angle(&da) * s.q_world_body;
        crate::math::normalize(&mut s.q_world_body);
        self.begin_episode(s, gate);
    }

    /// Starts an evaluation episode at the track's start pose (at rest, hover motor speed,
    /// next gate 0), without perturbation and without drawing a new conditioning.
    pub fn reset_at_start(&mut self) {
        let s = self.start_state();
        self.begin_episode(s, 0);
    }

    /// Starts an episode from an arbitrary state with `next_gate` as the target; the
    /// conditioning is kept.
    pub fn reset_to_state(&mut self, state: QuadState, next_gate: usize) {
        let g = next_gate % self.sh.gates.len();
        self.begin_episode(state, g);
    }

    /// Overwrites the vehicle state mid-episode (time, gate progress and laps are kept);
    /// the progress reference distance is reset to the new position. For tests and tools.
    pub fn set_state(&mut self, state: QuadState) {
        self.state = state;
        self.d_prev = (self.sh.gates[self.next_gate].center - state.pos_world).norm();
        self.heading_error = self.compute_heading_error();
    }

    /// The track's start pose, at rest at hover motor speed.
    fn start_state(&self) -> QuadState {
        let st = &self.sh.track.start;
        let mut s = QuadState::at_rest(
            Vector3::from(st.position),
            self.sh.cfg.params.hover_motor_speed(),
        );
        s.q_world_body = quat_from_yaw(st.yaw_deg.to_radians());
        s
    }

    /// Clears the episode bookkeeping and starts flying from `s` towards gate `gate`.
    fn begin_episode(&mut self, s: QuadState, gate: usize) {
        if self.sh.randomize {
            self.draw_plant();
        }
        // (cleared also when this episode has no latency: a snapshot holds exactly the
        // pipeline its latency needs)
        self.commands.clear();
        if self.latency > 0 {
            let hover = Command {
                c: self.sh.cfg.params.gravity,
                omega_ref: Vector3::zeros(),
            };
            self.commands
                .extend(std::iter::repeat_n(hover, self.command_capacity()));
        }
        self.state = s;
        self.time = 0.0;
        self.steps = 0;
        self.next_gate = gate;
        self.d_prev = (self.sh.gates[gate].center - s.pos_world).norm();
        self.prev_action = [0.0; 4];
        self.c_applied = self.sh.cfg.params.gravity;
        self.c_requested = self.c_applied;
        self.thrust_scale = 1.0;
        self.lap_times.clear();
        self.last_gate0_time = None;
        self.gates_passed = 0;
        self.episode_return = 0.0;
        self.done = false;
        self.heading_error = self.compute_heading_error();
        self.draw_noise();
        self.fill_history();
    }

    /// Draws this episode's plant and latency from the randomization ranges.
    fn draw_plant(&mut self) {
        let cfg = &self.sh.cfg;
        let r = &cfg.randomization;
        if r.probability < 1.0 && self.aux_rng.gen::<f64>() >= r.probability {
            self.plant = self.sh.base_factors();
            self.latency = cfg.action_latency_steps;
            self.quad = self.sh.quad.clone();
            self.figures = self.sh.figures;
            self.c_ceiling = self.sh.c_max;
            return;
        }
        // described: the draw is the airframe's, and the model error acts on top of it
        // (`EnvShared::vehicle`); the same random numbers are drawn either way
        let error = if r.described {
            ModelError::default()
        } else {
            cfg.model_error.clone()
        };
        self.plant = PlantFactors::sample(&error, r, &mut self.aux_rng);
        let [lo, hi] = r.action_latency_steps;
        let extra = if lo == hi {
            lo
        } else {
            self.aux_rng.gen_range(lo..=hi)
        };
        self.latency = cfg.action_latency_steps + extra;
        self.rebuild_quad();
    }

    /// Rebuilds this episode's vehicle (and, with described airframes, its figures and thrust
    /// ceiling) from its drawn factors.
    pub(super) fn rebuild_quad(&mut self) {
        let (plant, ctrl, airframe) = self.sh.vehicle(&self.plant);
        // validated for every factor in the ranges by EnvConfig::validate
        self.quad = Quadrotor::build(plant, RateController::new(&ctrl));
        if self.sh.described {
            self.figures = airframe_figures(&airframe).map(|x| x as f32);
            self.c_ceiling = airframe.c_max();
        }
    }

    /// Whether drawn factors `f` make a valid vehicle (plant and controller model).
    pub(super) fn check_vehicle(&self, f: &PlantFactors) -> Result<()> {
        let (plant, ctrl, _) = self.sh.vehicle(f);
        plant.validate().and_then(|_| ctrl.validate())
    }
}

/// `p` moved inside the track's world box with a 0.1 m margin.
fn clamp_into_box(track: &Track, p: Vector3<f64>) -> Vector3<f64> {
    let b = &track.world_box;
    let m = 0.1;
    // max/min instead of clamp: a box thinner than 2 m must not panic
    Vector3::new(
        p.x.min(b.max[0] - m).max(b.min[0] + m),
        p.y.min(b.max[1] - m).max(b.min[1] + m),
        p.z.min(b.max[2] - m).max(b.min[2] + m),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clamp_into_box_keeps_a_tenth_of_a_metre_inside_each_face() {
        let track = Track::builtin(crate::BuiltinTrack::SplitS);
        let b = track.world_box.clone();
        let lo = Vector3::new(b.min[0] - 5.0, b.min[1] - 5.0, b.min[2] - 5.0);
        let hi = Vector3::new(b.max[0] + 5.0, b.max[1] + 5.0, b.max[2] + 5.0);
        let inside = Vector3::new(
            0.5 * (b.min[0] + b.max[0]),
            0.5 * (b.min[1] + b.max[1]),
            0.5 * (b.min[2] + b.max[2]),
        );
        let c = clamp_into_box(&track, lo);
        let d = clamp_into_box(&track, hi);
        for i in 0..3 {
            assert!((c[i] - (b.min[i] + 0.1)).abs() < 1e-12);
            assert!((d[i] - (b.max[i] - 0.1)).abs() < 1e-12);
        }
        assert_eq!(clamp_into_box(&track, inside), inside);
    }
}
