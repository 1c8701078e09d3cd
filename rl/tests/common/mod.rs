//! A tiny deterministic vector env for integration tests.
#![allow(dead_code, clippy::needless_range_loop)]

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use ucnc_rl::{EnvError, EnvSpec, VecEnv};

/// 1-D point mass: obs `(x, t / 20)`, cond `(target)`, action moves `x` by `0.2 clip(a)`,
/// reward `-(x - target)^2`, terminated when `|x| > 2`, truncated after 20 steps.
#[derive(Clone, Serialize, Deserialize)]
pub struct PointEnv {
    pub n: usize,
    rng: ChaCha8Rng,
    x: Vec<f32>,
    t: Vec<u32>,
    target: Vec<f32>,
    obs: Vec<f32>,
    cond: Vec<f32>,
    rew: Vec<f32>,
    term: Vec<bool>,
    trunc: Vec<bool>,
    fobs: Vec<f32>,
    fcond: Vec<f32>,
}

impl PointEnv {
    pub fn new(n: usize) -> Self {
        let mut e = Self {
            n,
            rng: ChaCha8Rng::seed_from_u64(0),
            x: vec![0.0; n],
            t: vec![0; n],
            target: vec![0.0; n],
            obs: vec![0.0; 2 * n],
            cond: vec![0.0; n],
            rew: vec![0.0; n],
            term: vec![false; n],
            trunc: vec![false; n],
            fobs: vec![0.0; 2 * n],
            fcond: vec![0.0; n],
        };
        e.reset(0);
        e
    }
    fn reset_one(&mut self, i: usize) {
        self.x[i] = self.rng.gen_range(-1.0..1.0);
        self.target[i] = self.rng.gen_range(-0.5..0.5);
        self.t[i] = 0;
    }
    fn write_obs(&mut self, i: usize) {
        self.obs[2 * i] = self.x[i];
        self.obs[2 * i + 1] = self.t[i] as f32 / 20.0;
        self.cond[i] = self.target[i];
    }
}

impl VecEnv for PointEnv {
    fn spec(&self) -> EnvSpec {
        EnvSpec {
            num_envs: self.n,
            obs_dim: 2,
            action_dim: 1,
            cond_dim: 1,
        }
    }
    fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        for i in 0..self.n {
            self.reset_one(i);
            self.write_obs(i);
        }
    }
    fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        EnvError::check_len("actions", self.n, actions.len())?;
        for i in 0..self.n {
            self.x[i] += 0.2 * actions[i].clamp(-1.0, 1.0);
            self.t[i] += 1;
            let d = self.x[i] - self.target[i];
            self.rew[i] = -d * d;
            self.term[i] = self.x[i].abs() > 2.0;
            self.trunc[i] = !self.term[i] && self.t[i] >= 20;
            if self.term[i] || self.trunc[i] {
                self.write_obs(i);
                self.fobs[2 * i] = self.obs[2 * i];
                self.fobs[2 * i + 1] = self.obs[2 * i + 1];
                self.fcond[i] = self.cond[i];
                self.reset_one(i);
            }
            self.write_obs(i);
        }
        Ok(())
    }
    fn observations(&self) -> &[f32] {
        &self.obs
    }
    fn conditioning(&self) -> &[f32] {
        &self.cond
    }
    fn rewards(&self) -> &[f32] {
        &self.rew
    }
    fn terminated(&self) -> &[bool] {
        &self.term
    }
    fn truncated(&self) -> &[bool] {
        &self.trunc
    }
    fn final_observations(&self) -> &[f32] {
        &self.fobs
    }
    fn final_conditioning(&self) -> &[f32] {
        &self.fcond
    }
    fn save_state(&self) -> Option<Vec<u8>> {
        serde_json::to_vec(self).ok()
    }
    fn load_state(&mut self, state: &[u8]) -> Result<(), EnvError> {
        *self = serde_json::from_slice(state).map_err(|e| EnvError::State(e.to_string()))?;
        Ok(())
    }
}

/// The values of named variables (`named_vars()` of a policy or value network), one flat
/// vector per tensor, in the given order.
pub fn var_values(vars: Vec<(String, candle_core::Var)>) -> Vec<Vec<f32>> {
    vars.into_iter()
        .map(|(_, v)| {
            v.as_tensor()
                .flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .expect("an f32 variable")
        })
        .collect()
}

/// [`PointEnv`]'s task as a single [`ucnc_rl::Env`] that owns its random stream, so that a
/// [`ucnc_rl::VecEnvAdapter`] of them can be split into parts (`VecEnv::split_mut`).
pub struct PointOne {
    rng: ChaCha8Rng,
    x: f32,
    t: u32,
    target: f32,
}

impl PointOne {
    pub fn new() -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(0),
            x: 0.0,
            t: 0,
            target: 0.0,
        }
    }

    /// `n` of them batched.
    pub fn batch(n: usize) -> ucnc_rl::VecEnvAdapter<PointOne> {
        ucnc_rl::VecEnvAdapter::new((0..n).map(|_| PointOne::new()).collect()).unwrap()
    }
}

impl ucnc_rl::Env for PointOne {
    fn obs_dim(&self) -> usize {
        2
    }
    fn action_dim(&self) -> usize {
        1
    }
    fn cond_dim(&self) -> usize {
        1
    }
    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        self.x = self.rng.gen_range(-1.0..1.0);
        self.target = self.rng.gen_range(-0.5..0.5);
        self.t = 0;
        obs.copy_from_slice(&[self.x, 0.0]);
    }
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<ucnc_rl::Step, EnvError> {
        self.x += 0.2 * action[0].clamp(-1.0, 1.0);
        self.t += 1;
        let d = self.x - self.target;
        let terminated = self.x.abs() > 2.0;
        obs.copy_from_slice(&[self.x, self.t as f32 / 20.0]);
        Ok(ucnc_rl::Step {
            reward: -d * d,
            terminated,
            truncated: !terminated && self.t >= 20,
        })
    }
    fn write_conditioning(&self, cond: &mut [f32]) {
        cond[0] = self.target;
    }
}

/// `f` run on a rayon pool of `threads` threads (for the thread-count determinism tests).
pub fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("a thread pool")
        .install(f)
}
