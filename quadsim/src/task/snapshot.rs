//! Exact resume of a [`RaceEnv`]: everything that changes while it runs, serde-serializable
//! ([`RaceEnvSnapshot`]).

use super::state::RaceEnvSnapshot;
use super::RaceEnv;
use crate::conditioning::Conditioning;
use crate::error::{invalid, Result};

impl RaceEnv {
    /// Everything that changes while the env runs (vehicle state, episode bookkeeping, both
    /// random streams, reset buffers, this episode's plant, latency pipeline and noise
    /// draw), for an exact resume: [`Self::restore`] on an env built from the same config
    /// continues bit for bit.
    pub fn snapshot(&self) -> RaceEnvSnapshot {
        RaceEnvSnapshot {
            state: self.state,
            time: self.time,
            steps: self.steps,
            next_gate: self.next_gate,
            d_prev: self.d_prev,
            prev_action: self.prev_action,
            history: self.history.clone(),
            c_applied: self.c_applied,
            c_requested: self.c_requested,
            thrust_scale: self.thrust_scale,
            heading_error: self.heading_error,
            twr: self.cond.twr,
            view_offset_deg: self.cond.view_offset_deg,
            sampling: self.sampling,
            rng: self.rng.clone(),
            aux_rng: self.aux_rng.clone(),
            buffers: self.buffers.clone(),
            lap_times: self.lap_times.clone(),
            last_gate0_time: self.last_gate0_time,
            gates_passed: self.gates_passed,
            episode_return: self.episode_return,
            done: self.done,
            plant: self.plant.clone(),
            latency: self.latency,
            commands: self.commands.iter().copied().collect(),
            noise: self.noise,
            knob_target: self.knob_target.map(|c| (c.twr, c.view_offset_deg)),
        }
    }

    /// Restores a [`Self::snapshot`]; errors (and leaves `self` unchanged) if it does not
    /// fit this env's config (gate count, buffer capacity, latency pipeline).
    pub fn restore(&mut self, snap: &RaceEnvSnapshot) -> Result<()> {
        let bad = |why: String| invalid("env state", why);
        let gates = self.sh.gates.len();
        if snap.buffers.len() != gates || snap.next_gate >= gates {
            return Err(bad(format!(
                "saved for a track with {} gates (next gate {}), this track has {gates}",
                snap.buffers.len(),
                snap.next_gate
            )));
        }
        let cap = self.sh.cfg.reset.buffer_size;
        if let Some(b) = snap
            .buffers
            .iter()
            .find(|b| b.cap != cap || b.items.is_empty() || b.items.len() > cap || b.next >= cap)
        {
            return Err(bad(format!(
                "a reset buffer of capacity {} with {} states, this config's capacity is {cap}",
                b.cap,
                b.items.len()
            )));
        }
        let want = if snap.latency > 0 {
            snap.latency / self.sh.substeps + 2
        } else {
            0
        };
        if snap.commands.len() != want {
            return Err(bad(format!(
                "{} queued commands for a latency of {} steps (expected {want})",
                snap.commands.len(),
                snap.latency
            )));
        }
        let want_history = crate::observation::HISTORY_ENTRY * self.sh.cfg.observation.history;
        if snap.history.len() != want_history {
            return Err(bad(format!(
                "{} history floats, this config's observation has {want_history}",
                snap.history.len()
            )));
        }
        let old_plant = std::mem::replace(&mut self.plant, snap.plant.clone());
        if self.plant != old_plant {
            if let Err(e) = self.check_vehicle(&self.plant) {
                self.plant = old_plant;
                return Err(bad(format!("its plant is not valid: {e}")));
            }
            self.rebuild_quad();
        }
        self.state = snap.state;
        self.time = snap.time;
        self.steps = snap.steps;
        self.next_gate = snap.next_gate;
        self.d_prev = snap.d_prev;
        self.prev_action = snap.prev_action;
        self.history = snap.history.clone();
        self.c_applied = snap.c_applied;
        self.c_requested = snap.c_requested;
        self.thrust_scale = snap.thrust_scale;
        self.heading_error = snap.heading_error;
        self.cond = Conditioning {
            twr: snap.twr,
            view_offset_deg: snap.view_offset_deg,
        };
        self.sampling = snap.sampling;
        self.rng = snap.rng.clone();
        self.aux_rng = snap.aux_rng.clone();
        self.buffers = snap.buffers.clone();
        self.lap_times = snap.lap_times.clone();
        self.last_gate0_time = snap.last_gate0_time;
        self.gates_passed = snap.gates_passed;
        self.episode_return = snap.episode_return;
        self.done = snap.done;
        self.latency = snap.latency;
        self.commands = snap.commands.iter().copied().collect();
        self.noise = snap.noise;
        self.knob_target = snap.knob_target.map(|(twr, view_offset_deg)| Conditioning {
            twr,
            view_offset_deg,
        });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use crate::{EnvConfig, RaceEnv};

    /// A snapshot whose gate index or buffer count does not fit the track is refused, each on
    /// its own, and the env is left as it was.
    #[test]
    fn restore_refuses_a_next_gate_or_a_buffer_count_off_the_track() {
        let mut env = RaceEnv::new(EnvConfig::default()).unwrap();
        env.reset(1);
        let good = env.snapshot();
        let gates = env.track().gates.len();
        let mut far_gate = good.clone();
        far_gate.next_gate = gates;
        let mut short = good.clone();
        short.buffers.pop();
        for bad in [far_gate, short] {
            let e = env.restore(&bad).unwrap_err().to_string();
            assert!(e.contains("gates"), "{e}");
        }
        assert_eq!(env.snapshot(), good);
        env.restore(&good).unwrap();
    }

    /// Read with a self-describing format, a snapshot written before the observation
    /// history and the thrust adaptation existed gets their defaults: no history, scale 1.
    #[test]
    fn a_snapshot_without_the_later_fields_reads_their_defaults() {
        let mut env = RaceEnv::new(EnvConfig::default()).unwrap();
        env.reset(1);
        let snap = env.snapshot();
        assert_eq!((snap.thrust_scale, snap.history.len()), (1.0, 0));
        let mut v = serde_json::to_value(&snap).unwrap();
        let o = v.as_object_mut().unwrap();
        o.remove("thrust_scale").unwrap();
        o.remove("history").unwrap();
        let back: super::RaceEnvSnapshot = serde_json::from_value(v).unwrap();
        assert_eq!(back, snap);
    }

    /// Each reset buffer must have this config's capacity, at least one state, at most
    /// `capacity` states and its write position inside it; a full buffer is fine.
    #[test]
    fn restore_checks_every_reset_buffer() {
        let mut env = RaceEnv::new(EnvConfig::default()).unwrap();
        env.reset(1);
        let good = env.snapshot();
        let cap = env.config().reset.buffer_size;
        let s0 = good.buffers[2].items[0];
        let edit = |f: &dyn Fn(&mut crate::task::state::StateRing)| {
            let mut s = good.clone();
            f(&mut s.buffers[2]);
            s
        };
        let refused = [
            edit(&|b| b.cap = cap + 1),
            edit(&|b| b.items.clear()),
            edit(&|b| b.items = vec![s0; cap + 1]),
            edit(&|b| b.next = cap),
        ];
        for bad in &refused {
            let e = env.restore(bad).unwrap_err().to_string();
            assert!(e.contains("reset buffer"), "{e}");
        }
        assert_eq!(env.snapshot(), good);
        let full = edit(&|b| {
            b.items = vec![s0; cap];
            b.next = cap - 1;
        });
        env.restore(&full).unwrap();
        assert_eq!(env.snapshot(), full);
    }
}
