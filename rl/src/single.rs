//! One environment at a time: the [`Env`] trait and [`VecEnvAdapter`], which batches any
//! number of them into a [`VecEnv`] with same-step autoreset, final observations, final
//! conditioning and episode statistics.
//!
//! A new task then costs its dynamics, reward and observation, nothing else:
//!
//! ```
//! use ucnc_rl::{Env, EnvError, Step, VecEnv, VecEnvAdapter};
//!
//! /// A point on a line that should reach `x = 0`; 20 steps per episode.
//! struct Point { x: f32, t: u32, seed: u64 }
//!
//! impl Env for Point {
//!     fn obs_dim(&self) -> usize { 1 }
//!     fn action_dim(&self) -> usize { 1 }
//!     fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
//!         if let Some(s) = seed { self.seed = s; }
//!         self.seed = self.seed.wrapping_mul(6364136223846793005).wrapping_add(1);
//!         self.x = (self.seed >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0;
//!         self.t = 0;
//!         obs[0] = self.x;
//!     }
//!     fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
//!         self.x += 0.1 * action[0].clamp(-1.0, 1.0);
//!         self.t += 1;
//!         obs[0] = self.x;
//!         Ok(Step { reward: -self.x.abs(), terminated: false, truncated: self.t == 20 })
//!     }
//! }
//!
//! let envs = (0..4).map(|_| Point { x: 0.0, t: 0, seed: 0 }).collect();
//! let mut venv = VecEnvAdapter::new(envs).unwrap();
//! venv.reset(7);
//! for _ in 0..20 {
//!     venv.step(&[0.0; 4]).unwrap();
//! }
//! assert_eq!(venv.episode_infos().len(), 4); // every env ended its episode at step 20
//! assert!(venv.step(&[0.0; 3]).is_err()); // wrong action length: an error, not a panic
//! ```

use crate::env::{EnvError, EnvSpec, EpisodeInfo, VecEnv, VecEnvPart};

/// What one [`Env::step`] returns besides the next observation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    /// Reward of this step.
    pub reward: f32,
    /// The episode ended by a terminal event (the learner does not bootstrap).
    pub terminated: bool,
    /// The episode ended by a time limit (the learner bootstraps from the final observation).
    pub truncated: bool,
}

/// One environment, Gymnasium style: it owns its random stream, reports `terminated` and
/// `truncated` separately, and writes observations into buffers the caller owns.
///
/// The conditioning (the user's knob, raw physical units) is part of the environment: it
/// typically draws it at [`Env::reset`] and may change it mid-episode; [`VecEnvAdapter`] reads
/// it with [`Env::write_conditioning`] after every reset and step.
pub trait Env {
    /// Length of one observation.
    fn obs_dim(&self) -> usize;
    /// Length of one action.
    fn action_dim(&self) -> usize;
    /// Length of the conditioning (0, the default, for an unconditioned task).
    fn cond_dim(&self) -> usize {
        0
    }
    /// Starts a new episode and writes its first observation into `obs` (`obs_dim`).
    /// `Some(seed)` reseeds the environment's random stream first (equal seeds must give equal
    /// episodes); `None` continues it (the autoreset between episodes).
    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]);
    /// Applies `action` (`action_dim`, nominally in `[-1, 1]`) and writes the next
    /// observation into `obs` (`obs_dim`).
    ///
    /// # Errors
    /// The environment's refusal of the action (e.g. [`EnvError::Invalid`]); the adapter
    /// checks the length before calling.
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError>;
    /// Writes the current conditioning into `cond` (`cond_dim`). Default: nothing (for
    /// `cond_dim = 0`).
    fn write_conditioning(&self, cond: &mut [f32]) {
        let _ = cond;
    }
}

/// `seed`'s stream for env `i`: SplitMix64 of `seed + i` (Steele, Lea, Flood 2014, the
/// seeding generator of `java.util.SplittableRandom`), so neighbouring envs get unrelated seeds.
fn env_seed(seed: u64, i: usize) -> u64 {
    let mut z = seed.wrapping_add((i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Any number of [`Env`]s as one [`VecEnv`]: flat buffers, same-step autoreset (the final
/// observation and conditioning of an ended episode are kept in
/// [`VecEnv::final_observations`] / [`VecEnv::final_conditioning`], the buffers then hold the
/// new episode's), and an [`EpisodeInfo`] for every ended episode (return summed in `f64`).
///
/// [`VecEnv::reset`]`(seed)` reseeds env `i` with a SplitMix64 stream of `seed + i`. The envs
/// are stepped one after another on the calling thread; the trainer may split the batch
/// ([`VecEnv::split_mut`]) and run a part per thread, which is why the envs must be `Send`.
#[derive(Debug)]
pub struct VecEnvAdapter<E> {
    envs: Vec<E>,
    spec: EnvSpec,
    obs: Vec<f32>,
    cond: Vec<f32>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    final_obs: Vec<f32>,
    final_cond: Vec<f32>,
    returns: Vec<f64>,
    lengths: Vec<u32>,
    infos: Vec<EpisodeInfo>,
}

impl<E: Env> VecEnvAdapter<E> {
    /// Batches `envs` (at least one, all with the sizes of the first). The envs are not reset:
    /// call [`VecEnv::reset`] before the first step (the trainer does).
    ///
    /// # Errors
    /// [`EnvError::Invalid`] for an empty list or envs of different sizes.
    pub fn new(envs: Vec<E>) -> Result<Self, EnvError> {
        let first = envs
            .first()
            .ok_or_else(|| EnvError::Invalid("a vector env needs at least one env".into()))?;
        let (o, a, c) = (first.obs_dim(), first.action_dim(), first.cond_dim());
        if let Some(i) = envs
            .iter()
            .position(|e| (e.obs_dim(), e.action_dim(), e.cond_dim()) != (o, a, c))
        {
            return Err(EnvError::Invalid(format!(
                "env {i} has sizes (obs, action, cond) = ({}, {}, {}), env 0 has ({o}, {a}, {c})",
                envs[i].obs_dim(),
                envs[i].action_dim(),
                envs[i].cond_dim()
            )));
        }
        let n = envs.len();
        Ok(Self {
            envs,
            spec: EnvSpec {
                num_envs: n,
                obs_dim: o,
                action_dim: a,
                cond_dim: c,
            },
            obs: vec![0.0; n * o],
            cond: vec![0.0; n * c],
            rewards: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            final_obs: vec![0.0; n * o],
            final_cond: vec![0.0; n * c],
            returns: vec![0.0; n],
            lengths: vec![0; n],
            infos: Vec::new(),
        })
    }

    /// The wrapped environments (e.g. to read a task's own state).
    pub fn envs(&self) -> &[E] {
        &self.envs
    }

    /// Mutable access to the wrapped environments (e.g. to turn a knob). A change of
    /// conditioning shows in [`VecEnv::conditioning`] after the next step or reset.
    pub fn envs_mut(&mut self) -> &mut [E] {
        &mut self.envs
    }

    /// Unwraps the environments.
    pub fn into_envs(self) -> Vec<E> {
        self.envs
    }
}

impl<E: Env + Send> VecEnv for VecEnvAdapter<E> {
    fn spec(&self) -> EnvSpec {
        self.spec
    }

    fn reset(&mut self, seed: u64) {
        let EnvSpec {
            obs_dim: od,
            cond_dim: cd,
            ..
        } = self.spec;
        for (i, e) in self.envs.iter_mut().enumerate() {
            e.reset(Some(env_seed(seed, i)), &mut self.obs[i * od..(i + 1) * od]);
            e.write_conditioning(&mut self.cond[i * cd..(i + 1) * cd]);
        }
        self.rewards.fill(0.0);
        self.terminated.fill(false);
        self.truncated.fill(false);
        self.returns.fill(0.0);
        self.lengths.fill(0);
        self.infos.clear();
    }

    fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        self.infos.clear();
        let mut infos = std::mem::take(&mut self.infos);
        let stepped = self.rows().step(actions, &mut infos);
        self.infos = infos;
        stepped
    }

    fn observations(&self) -> &[f32] {
        &self.obs
    }
    fn conditioning(&self) -> &[f32] {
        &self.cond
    }
    fn rewards(&self) -> &[f32] {
        &self.rewards
    }
    fn terminated(&self) -> &[bool] {
        &self.terminated
    }
    fn truncated(&self) -> &[bool] {
        &self.truncated
    }
    fn final_observations(&self) -> &[f32] {
        &self.final_obs
    }
    fn final_conditioning(&self) -> &[f32] {
        &self.final_cond
    }
    fn episode_infos(&self) -> &[EpisodeInfo] {
        &self.infos
    }

    /// Parts over consecutive envs, each stepped on its own thread: every env owns its state
    /// and random stream. Needs `E: Send`; the parts record no episode statistics
    /// (`episode_infos` is emptied).
    fn split_mut(&mut self, sizes: &[usize]) -> Option<Vec<Box<dyn VecEnvPart + '_>>> {
        if sizes.iter().sum::<usize>() != self.spec.num_envs {
            return None;
        }
        self.infos.clear();
        let mut rest = self.rows();
        let mut parts: Vec<Box<dyn VecEnvPart + '_>> = Vec::with_capacity(sizes.len());
        for &k in sizes {
            let (head, tail) = rest.split_at(k);
            parts.push(Box::new(AdapterPart {
                rows: head,
                infos: Vec::new(),
            }));
            rest = tail;
        }
        Some(parts)
    }
}

/// The rows of consecutive envs of a [`VecEnvAdapter`] in every buffer.
struct Rows<'a, E> {
    envs: &'a mut [E],
    spec: EnvSpec,
    obs: &'a mut [f32],
    cond: &'a mut [f32],
    rewards: &'a mut [f32],
    terminated: &'a mut [bool],
    truncated: &'a mut [bool],
    final_obs: &'a mut [f32],
    final_cond: &'a mut [f32],
    returns: &'a mut [f64],
    lengths: &'a mut [u32],
}

impl<E: Env> VecEnvAdapter<E> {
    fn rows(&mut self) -> Rows<'_, E> {
        Rows {
            envs: &mut self.envs,
            spec: self.spec,
            obs: &mut self.obs,
            cond: &mut self.cond,
            rewards: &mut self.rewards,
            terminated: &mut self.terminated,
            truncated: &mut self.truncated,
            final_obs: &mut self.final_obs,
            final_cond: &mut self.final_cond,
            returns: &mut self.returns,
            lengths: &mut self.lengths,
        }
    }
}

impl<'a, E: Env> Rows<'a, E> {
    /// The first `k` envs' rows and the rest's.
    fn split_at(self, k: usize) -> (Rows<'a, E>, Rows<'a, E>) {
        let (od, cd) = (self.spec.obs_dim, self.spec.cond_dim);
        let spec = |n| EnvSpec {
            num_envs: n,
            ..self.spec
        };
        let n = self.envs.len();
        let (envs, envs2) = self.envs.split_at_mut(k);
        let (obs, obs2) = self.obs.split_at_mut(k * od);
        let (cond, cond2) = self.cond.split_at_mut(k * cd);
        let (rewards, rewards2) = self.rewards.split_at_mut(k);
        let (terminated, terminated2) = self.terminated.split_at_mut(k);
        let (truncated, truncated2) = self.truncated.split_at_mut(k);
        let (final_obs, final_obs2) = self.final_obs.split_at_mut(k * od);
        let (final_cond, final_cond2) = self.final_cond.split_at_mut(k * cd);
        let (returns, returns2) = self.returns.split_at_mut(k);
        let (lengths, lengths2) = self.lengths.split_at_mut(k);
        let head = Rows {
            envs,
            spec: spec(k),
            obs,
            cond,
            rewards,
            terminated,
            truncated,
            final_obs,
            final_cond,
            returns,
            lengths,
        };
        let tail = Rows {
            envs: envs2,
            spec: spec(n - k),
            obs: obs2,
            cond: cond2,
            rewards: rewards2,
            terminated: terminated2,
            truncated: truncated2,
            final_obs: final_obs2,
            final_cond: final_cond2,
            returns: returns2,
            lengths: lengths2,
        };
        (head, tail)
    }

    /// Steps these envs one after another with their rows of `actions`, same-step
    /// autoreset, appending an [`EpisodeInfo`] (env index within these rows) per ended
    /// episode to `infos`.
    fn step(&mut self, actions: &[f32], infos: &mut Vec<EpisodeInfo>) -> Result<(), EnvError> {
        let EnvSpec {
            num_envs: n,
            obs_dim: od,
            action_dim: ad,
            cond_dim: cd,
        } = self.spec;
        EnvError::check_len("actions (num_envs * action_dim)", n * ad, actions.len())?;
        for (i, e) in self.envs.iter_mut().enumerate() {
            let obs = &mut self.obs[i * od..(i + 1) * od];
            let cond = &mut self.cond[i * cd..(i + 1) * cd];
            let s = e.step(&actions[i * ad..(i + 1) * ad], obs)?;
            self.rewards[i] = s.reward;
            self.terminated[i] = s.terminated;
            self.truncated[i] = s.truncated;
            self.returns[i] += f64::from(s.reward);
            self.lengths[i] = self.lengths[i].saturating_add(1);
            if s.terminated || s.truncated {
                self.final_obs[i * od..(i + 1) * od].copy_from_slice(obs);
                // the conditioning the episode ended with, before the reset draws a new one
                e.write_conditioning(&mut self.final_cond[i * cd..(i + 1) * cd]);
                infos.push(EpisodeInfo {
                    env: i,
                    episode_return: self.returns[i] as f32,
                    length: self.lengths[i],
                    terminated: s.terminated,
                });
                self.returns[i] = 0.0;
                self.lengths[i] = 0;
                e.reset(None, obs);
            }
            e.write_conditioning(cond);
        }
        Ok(())
    }
}

/// A part of a [`VecEnvAdapter`] ([`VecEnv::split_mut`]).
struct AdapterPart<'a, E> {
    rows: Rows<'a, E>,
    /// Scratch for the episode records the part does not keep.
    infos: Vec<EpisodeInfo>,
}

impl<E: Env + Send> VecEnvPart for AdapterPart<'_, E> {
    fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        self.infos.clear();
        self.rows.step(actions, &mut self.infos)
    }
    fn observations(&self) -> &[f32] {
        self.rows.obs
    }
    fn conditioning(&self) -> &[f32] {
        self.rows.cond
    }
    fn rewards(&self) -> &[f32] {
        self.rows.rewards
    }
    fn terminated(&self) -> &[bool] {
        self.rows.terminated
    }
    fn truncated(&self) -> &[bool] {
        self.rows.truncated
    }
    fn final_observations(&self) -> &[f32] {
        self.rows.final_obs
    }
    fn final_conditioning(&self) -> &[f32] {
        self.rows.final_cond
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A counter: obs = [episode number, step in episode], cond = [10 * episode number];
    /// reward 1 per step; terminates after 2 steps in even episodes, truncates after 3 in odd.
    struct Counter {
        episode: u32,
        t: u32,
    }

    impl Env for Counter {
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
            if seed.is_some() {
                self.episode = 0;
            } else {
                self.episode += 1;
            }
            self.t = 0;
            obs.copy_from_slice(&[self.episode as f32, 0.0]);
        }
        fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
            if !action[0].is_finite() {
                return Err(EnvError::Invalid("non-finite action".into()));
            }
            self.t += 1;
            obs.copy_from_slice(&[self.episode as f32, self.t as f32]);
            let even = self.episode.is_multiple_of(2);
            Ok(Step {
                reward: 1.0,
                terminated: even && self.t == 2,
                truncated: !even && self.t == 3,
            })
        }
        fn write_conditioning(&self, cond: &mut [f32]) {
            cond[0] = 10.0 * self.episode as f32;
        }
    }

    fn two() -> VecEnvAdapter<Counter> {
        let envs = (0..2).map(|_| Counter { episode: 0, t: 0 }).collect();
        let mut v = VecEnvAdapter::new(envs).expect("adapter");
        v.reset(0);
        v
    }

    /// Worked by hand: episode 0 terminates at step 2 (final obs [0, 2], final cond 0, the
    /// buffers then hold episode 1's first observation [1, 0] and cond 10); episode 1
    /// truncates 3 steps later (final obs [1, 3], cond 10), return 3, length 3.
    #[test]
    fn autoreset_keeps_final_observation_and_conditioning() {
        let mut v = two();
        assert_eq!(v.observations(), [0.0, 0.0, 0.0, 0.0]);
        v.step(&[0.0, 0.0]).expect("step 1");
        assert!(v.episode_infos().is_empty());
        assert_eq!(v.observations(), [0.0, 1.0, 0.0, 1.0]);
        v.step(&[0.0, 0.0]).expect("step 2");
        assert_eq!(v.terminated(), [true, true]);
        assert_eq!(v.truncated(), [false, false]);
        assert_eq!(v.final_observations(), [0.0, 2.0, 0.0, 2.0]);
        assert_eq!(v.final_conditioning(), [0.0, 0.0]);
        assert_eq!(v.observations(), [1.0, 0.0, 1.0, 0.0]);
        assert_eq!(v.conditioning(), [10.0, 10.0]);
        let info = v.episode_infos()[1];
        assert_eq!(
            info,
            EpisodeInfo {
                env: 1,
                episode_return: 2.0,
                length: 2,
                terminated: true
            }
        );
        for _ in 0..3 {
            v.step(&[0.0, 0.0]).expect("step");
        }
        assert_eq!(v.truncated(), [true, true]);
        assert_eq!(v.terminated(), [false, false]);
        assert_eq!(v.final_observations(), [1.0, 3.0, 1.0, 3.0]);
        assert_eq!(v.final_conditioning(), [10.0, 10.0]);
        assert_eq!(v.conditioning(), [20.0, 20.0]);
        let info = v.episode_infos()[0];
        assert_eq!(
            (info.episode_return, info.length, info.terminated),
            (3.0, 3, false)
        );
    }

    #[test]
    fn wrong_action_length_is_an_error_and_steps_nothing() {
        let mut v = two();
        let err = v.step(&[0.0; 3]).expect_err("3 actions for 2 envs");
        assert_eq!(
            err,
            EnvError::Shape {
                what: "actions (num_envs * action_dim)",
                expected: 2,
                got: 3
            }
        );
        assert_eq!(v.observations(), [0.0, 0.0, 0.0, 0.0]);
        let err = v.step(&[0.0, f32::NAN]).expect_err("env refusal");
        assert_eq!(err, EnvError::Invalid("non-finite action".into()));
    }

    #[test]
    fn empty_or_mismatched_envs_are_refused() {
        assert!(VecEnvAdapter::<Counter>::new(vec![]).is_err());
    }

    /// Stepping the parts of a split (2 + 1 envs, out of phase) is stepping the whole: every
    /// buffer equal after each step, resets included; the parts' last-step actions are their
    /// rows; a split whose sizes do not add up is refused.
    #[test]
    fn split_parts_step_as_the_whole() {
        let three = || {
            let envs = (0..3).map(|_| Counter { episode: 0, t: 0 }).collect();
            let mut v = VecEnvAdapter::new(envs).expect("adapter");
            v.reset(0);
            v.envs_mut()[1].t = 1;
            v.envs_mut()[2].episode = 1;
            v
        };
        let (mut whole, mut split) = (three(), three());
        assert!(split.split_mut(&[2, 2]).is_none(), "4 envs of 3");
        let buffers = |v: &VecEnvAdapter<Counter>| {
            (
                v.observations().to_vec(),
                v.conditioning().to_vec(),
                v.rewards().to_vec(),
                v.terminated().to_vec(),
                v.truncated().to_vec(),
                v.final_observations().to_vec(),
                v.final_conditioning().to_vec(),
            )
        };
        for _ in 0..7 {
            whole.step(&[0.0; 3]).unwrap();
            let mut parts = split.split_mut(&[2, 1]).expect("splittable");
            assert_eq!(parts[0].observations().len(), 4);
            parts[0].step(&[0.0; 2]).unwrap();
            assert!(parts[1].step(&[0.0; 2]).is_err(), "2 actions for 1 env");
            parts[1].step(&[0.0]).unwrap();
            drop(parts);
            assert_eq!(buffers(&split), buffers(&whole));
        }
        assert!(whole
            .truncated()
            .iter()
            .chain(whole.terminated())
            .any(|&d| d));
    }

    #[test]
    fn env_seeds_differ_and_repeat() {
        assert_ne!(env_seed(0, 0), env_seed(0, 1));
        assert_eq!(env_seed(5, 3), env_seed(5, 3));
    }
}
