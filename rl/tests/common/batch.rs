//! A batched env written as its dynamics alone: [`Batch`] holds the buffers of a step and
//! implements [`VecEnv`] over them once, for the test envs and the learner bench (which
//! includes this file by `#[path]`).
#![allow(dead_code)]

use std::cell::Cell;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use ucnc_rl::{EnvError, EnvSpec, VecEnv};

/// What a step of a batch of `n` envs reports, row-major: observations `(n, obs_dim)`,
/// conditioning `(n, cond_dim)`, rewards and flags `(n,)`, and the final observation and
/// conditioning of the envs whose episode ended at this step (as [`VecEnv`] defines them).
#[derive(Clone, Default, Serialize, Deserialize)]
pub struct Buffers {
    pub obs: Vec<f32>,
    pub cond: Vec<f32>,
    pub rew: Vec<f32>,
    pub term: Vec<bool>,
    pub trunc: Vec<bool>,
    pub fobs: Vec<f32>,
    pub fcond: Vec<f32>,
}

impl Buffers {
    /// Zeros and `false`s of `spec`'s sizes.
    pub fn new(spec: EnvSpec) -> Self {
        let EnvSpec {
            num_envs: n,
            obs_dim,
            cond_dim,
            ..
        } = spec;
        Self {
            obs: vec![0.0; n * obs_dim],
            cond: vec![0.0; n * cond_dim],
            rew: vec![0.0; n],
            term: vec![false; n],
            trunc: vec![false; n],
            fobs: vec![0.0; n * obs_dim],
            fcond: vec![0.0; n * cond_dim],
        }
    }
}

/// The dynamics of a batch of envs: [`VecEnv::spec`], `reset` and `step`, writing into the
/// [`Buffers`] of the [`Batch`] around them.
pub trait Dynamics: Serialize + DeserializeOwned {
    fn spec(&self) -> EnvSpec;
    fn reset(&mut self, seed: u64, out: &mut Buffers);
    fn step(&mut self, actions: &[f32], out: &mut Buffers) -> Result<(), EnvError>;
}

/// [`Dynamics`] and their [`Buffers`] as a [`VecEnv`]; its state (both, as JSON) can be saved
/// and loaded, and `saves` counts the saves.
#[derive(Serialize, Deserialize)]
pub struct Batch<D> {
    pub sim: D,
    pub out: Buffers,
    #[serde(skip)]
    pub saves: Cell<usize>,
}

impl<D: Dynamics> Batch<D> {
    /// `sim` with zeroed buffers of its sizes (not reset).
    pub fn around(sim: D) -> Self {
        let out = Buffers::new(sim.spec());
        Self {
            sim,
            out,
            saves: Cell::new(0),
        }
    }

    /// The same buffers around other dynamics made of these (e.g. a wrapper of them).
    pub fn map<E: Dynamics>(self, f: impl FnOnce(D) -> E) -> Batch<E> {
        Batch {
            sim: f(self.sim),
            out: self.out,
            saves: self.saves,
        }
    }
}

impl<D: Dynamics> VecEnv for Batch<D> {
    fn spec(&self) -> EnvSpec {
        self.sim.spec()
    }
    fn reset(&mut self, seed: u64) {
        self.sim.reset(seed, &mut self.out)
    }
    fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        self.sim.step(actions, &mut self.out)
    }
    fn observations(&self) -> &[f32] {
        &self.out.obs
    }
    fn conditioning(&self) -> &[f32] {
        &self.out.cond
    }
    fn rewards(&self) -> &[f32] {
        &self.out.rew
    }
    fn terminated(&self) -> &[bool] {
        &self.out.term
    }
    fn truncated(&self) -> &[bool] {
        &self.out.trunc
    }
    fn final_observations(&self) -> &[f32] {
        &self.out.fobs
    }
    fn final_conditioning(&self) -> &[f32] {
        &self.out.fcond
    }
    fn save_state(&self) -> Option<Vec<u8>> {
        self.saves.set(self.saves.get() + 1);
        serde_json::to_vec(self).ok()
    }
    fn load_state(&mut self, state: &[u8]) -> Result<(), EnvError> {
        *self = serde_json::from_slice(state).map_err(|e| EnvError::State(e.to_string()))?;
        Ok(())
    }
}
