#![doc = include_str!("../README.md")]
//!
//! The items: [`VecEnv`] (the batch), [`VecEnvPart`] (part of a split batch,
//! [`VecEnv::split_mut`]), [`EnvSpec`] (its sizes), [`EpisodeInfo`] (one finished episode,
//! built by [`collect_episode_infos`]) and [`EnvError`] (what an environment refuses, with
//! [`EnvError::check_len`] for the length check at the top of a `step`).

#![warn(missing_docs)]

/// Sizes of a batched environment.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EnvSpec {
    /// Number of parallel environments.
    pub num_envs: usize,
    /// Length of one observation row.
    pub obs_dim: usize,
    /// Length of one action row. Actions are nominally in `[-1, 1]`; the env clips.
    pub action_dim: usize,
    /// Length of one conditioning row (0 for an unconditioned task).
    pub cond_dim: usize,
}

/// Statistics of one finished episode, reported by the step that ended it.
///
/// The one episode record of the workspace: a simulator keeps the return and length of each
/// episode that ended in the last step and turns them into these with
/// [`collect_episode_infos`] (`ucnc-rl`'s `VecEnvAdapter` does it for any single `Env`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeInfo {
    /// Index of the env whose episode ended.
    pub env: usize,
    /// Undiscounted sum of rewards of the episode.
    pub episode_return: f32,
    /// Number of steps in the episode.
    pub length: u32,
    /// Whether it ended by termination (true) or truncation (false).
    pub terminated: bool,
}

/// Appends an [`EpisodeInfo`] to `out` for every env whose episode ended in the last step
/// (`terminated[i] || truncated[i]`), with its return and length taken from `returns[i]` and
/// `lengths[i]` (rows of other envs are not read).
///
/// # Shapes
/// all four slices `num_envs`; a shorter one limits the envs looked at.
pub fn collect_episode_infos(
    terminated: &[bool],
    truncated: &[bool],
    returns: &[f32],
    lengths: &[u32],
    out: &mut Vec<EpisodeInfo>,
) {
    let rows = terminated.iter().zip(truncated).zip(returns).zip(lengths);
    for (env, (((&te, &tr), &episode_return), &length)) in rows.enumerate() {
        if te || tr {
            out.push(EpisodeInfo {
                env,
                episode_return,
                length,
                terminated: te,
            });
        }
    }
}

/// What a [`VecEnv`] (or `ucnc-rl`'s single `Env`) refuses: wrong buffer sizes, input it cannot act on, a state
/// it cannot restore. Bad input is reported here, never by a panic.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum EnvError {
    /// A buffer has the wrong length (e.g. `actions` is not `num_envs * action_dim`).
    #[error("{what}: expected length {expected}, got {got}")]
    Shape {
        /// Which buffer.
        what: &'static str,
        /// The length it must have.
        expected: usize,
        /// The length it has.
        got: usize,
    },
    /// The environment refuses the input for another reason (its own message).
    #[error("{0}")]
    Invalid(String),
    /// The environment cannot save or restore its state.
    #[error("environment state: {0}")]
    State(String),
}

impl EnvError {
    /// `Ok` if `got == expected`, else [`EnvError::Shape`] naming `what`: the length check at
    /// the top of a [`VecEnv::step`].
    pub fn check_len(what: &'static str, expected: usize, got: usize) -> Result<(), EnvError> {
        if got == expected {
            Ok(())
        } else {
            Err(EnvError::Shape {
                what,
                expected,
                got,
            })
        }
    }
}

/// A batch of environments stepped together. See the crate docs for the buffer layout, the
/// units and the autoreset semantics.
///
/// For a simulator of one environment implement `ucnc-rl`'s `Env` instead and wrap it in its
/// `VecEnvAdapter`, which does the batching, autoreset, final observations and episode
/// statistics.
pub trait VecEnv {
    /// Sizes of this batch.
    fn spec(&self) -> EnvSpec;
    /// Reseed and reset every env. Equal seeds must give equal episodes.
    fn reset(&mut self, seed: u64);
    /// Step every env with `actions` (`num_envs * action_dim`), with same-step autoreset.
    ///
    /// # Errors
    /// [`EnvError::Shape`] when `actions` has the wrong length (nothing is stepped), or the
    /// environment's own refusal.
    fn step(&mut self, actions: &[f32]) -> Result<(), EnvError>;
    /// Current observations, `num_envs * obs_dim`.
    fn observations(&self) -> &[f32];
    /// Current conditioning, `num_envs * cond_dim`.
    fn conditioning(&self) -> &[f32];
    /// Rewards of the last step, `num_envs`.
    fn rewards(&self) -> &[f32];
    /// Termination flags of the last step, `num_envs`.
    fn terminated(&self) -> &[bool];
    /// Truncation flags of the last step, `num_envs`.
    fn truncated(&self) -> &[bool];
    /// Final observations of episodes that ended in the last step, `num_envs * obs_dim`.
    fn final_observations(&self) -> &[f32];
    /// Conditioning of episodes that ended in the last step, `num_envs * cond_dim`.
    fn final_conditioning(&self) -> &[f32];
    /// Episodes that ended in the last step (empty if none). Default: none reported.
    fn episode_infos(&self) -> &[EpisodeInfo] {
        &[]
    }
    /// The complete state of every env (RNG, physics, episode counters, current observations),
    /// serialized, for exact checkpoint / resume. Default: `None` (unsupported; a resumed run
    /// then restarts the envs with a fresh reset and is no longer bit-identical to an
    /// uninterrupted one).
    fn save_state(&self) -> Option<Vec<u8>> {
        None
    }
    /// Restore a state produced by [`VecEnv::save_state`]. Default: unsupported
    /// ([`EnvError::State`]).
    fn load_state(&mut self, state: &[u8]) -> Result<(), EnvError> {
        let _ = state;
        Err(EnvError::State(
            "this environment does not support state restore".into(),
        ))
    }
    /// Splits the batch into parts of `sizes` consecutive envs (adding up to `num_envs`) that
    /// can be stepped at the same time, each on its own thread, with no synchronization
    /// between their steps. Stepping every part once with its rows of the actions must be one
    /// [`VecEnv::step`] of the whole, bit for bit, and leave the whole's buffers as that step
    /// would (so every env must own its state and random stream). A learner can then run a
    /// whole rollout per part and thread (`ucnc-rl`'s `Trainer` does). Default: `None`, not
    /// splittable (the learner steps the whole batch, which may parallelize inside `step`).
    fn split_mut(&mut self, sizes: &[usize]) -> Option<Vec<Box<dyn VecEnvPart + '_>>> {
        let _ = sizes;
        None
    }
}

/// Consecutive envs of a [`VecEnv`] stepped on their own ([`VecEnv::split_mut`]). Buffers
/// as the whole's (crate docs), over these envs only: row `i` is env `first + i` of the
/// whole.
pub trait VecEnvPart: Send {
    /// Step these envs with `actions` (`num_envs * action_dim` of this part), with
    /// same-step autoreset.
    ///
    /// # Errors
    /// As [`VecEnv::step`].
    fn step(&mut self, actions: &[f32]) -> Result<(), EnvError>;
    /// Current observations of these envs.
    fn observations(&self) -> &[f32];
    /// Current conditioning of these envs.
    fn conditioning(&self) -> &[f32];
    /// Rewards of the last step.
    fn rewards(&self) -> &[f32];
    /// Termination flags of the last step.
    fn terminated(&self) -> &[bool];
    /// Truncation flags of the last step.
    fn truncated(&self) -> &[bool];
    /// Final observations of episodes that ended in the last step.
    fn final_observations(&self) -> &[f32];
    /// Conditioning of episodes that ended in the last step.
    fn final_conditioning(&self) -> &[f32];
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_infos_are_collected_for_ended_rows_only() {
        let terminated = [false, true, false, false];
        let truncated = [false, false, true, false];
        // rows of envs whose episode did not end hold garbage: never read
        let returns = [f32::NAN, 2.5, -1.0, 7.0];
        let lengths = [99, 10, 500, 3];
        let mut out = vec![EpisodeInfo {
            env: 9,
            episode_return: 0.0,
            length: 0,
            terminated: false,
        }];
        collect_episode_infos(&terminated, &truncated, &returns, &lengths, &mut out);
        // appended, not replaced
        assert_eq!(out.len(), 3);
        assert_eq!(
            out[1..],
            [
                EpisodeInfo {
                    env: 1,
                    episode_return: 2.5,
                    length: 10,
                    terminated: true,
                },
                EpisodeInfo {
                    env: 2,
                    episode_return: -1.0,
                    length: 500,
                    terminated: false,
                },
            ]
        );
    }

    #[test]
    fn a_shorter_slice_limits_the_envs_looked_at() {
        let mut out = Vec::new();
        collect_episode_infos(
            &[true, true, true],
            &[false; 3],
            &[1.0, 2.0],
            &[1, 2, 3],
            &mut out,
        );
        assert_eq!(out.iter().map(|i| i.env).collect::<Vec<_>>(), [0, 1]);
    }

    #[test]
    fn check_len_names_the_buffer() {
        assert_eq!(EnvError::check_len("actions", 8, 8), Ok(()));
        let e = EnvError::check_len("actions", 8, 7).unwrap_err();
        assert_eq!(
            e,
            EnvError::Shape {
                what: "actions",
                expected: 8,
                got: 7
            }
        );
        assert_eq!(e.to_string(), "actions: expected length 8, got 7");
        assert_eq!(
            EnvError::State("truncated file".into()).to_string(),
            "environment state: truncated file"
        );
        assert_eq!(EnvError::Invalid("no".into()).to_string(), "no");
    }

    /// One env whose observation is the sum of its actions; implements only the required
    /// methods, so the defaults are the trait's.
    struct Sum {
        obs: [f32; 1],
        zero: [f32; 1],
        flags: [bool; 1],
    }

    impl VecEnv for Sum {
        fn spec(&self) -> EnvSpec {
            EnvSpec {
                num_envs: 1,
                obs_dim: 1,
                action_dim: 1,
                cond_dim: 0,
            }
        }
        fn reset(&mut self, _: u64) {
            self.obs = [0.0];
        }
        fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
            EnvError::check_len("actions", 1, actions.len())?;
            self.obs[0] += actions[0];
            Ok(())
        }
        fn observations(&self) -> &[f32] {
            &self.obs
        }
        fn conditioning(&self) -> &[f32] {
            &[]
        }
        fn rewards(&self) -> &[f32] {
            &self.zero
        }
        fn terminated(&self) -> &[bool] {
            &self.flags
        }
        fn truncated(&self) -> &[bool] {
            &self.flags
        }
        fn final_observations(&self) -> &[f32] {
            &self.zero
        }
        fn final_conditioning(&self) -> &[f32] {
            &[]
        }
    }

    #[test]
    fn the_defaults_report_nothing_and_refuse_state_and_splits() {
        let mut env = Sum {
            obs: [0.0],
            zero: [0.0],
            flags: [false],
        };
        env.reset(0);
        env.step(&[0.5]).unwrap();
        assert!(env.step(&[0.5, 0.5]).is_err());
        assert_eq!(env.observations(), [0.5]);
        assert!(env.episode_infos().is_empty());
        assert_eq!(env.save_state(), None);
        assert!(matches!(
            env.load_state(&[1, 2, 3]),
            Err(EnvError::State(_))
        ));
        assert!(env.split_mut(&[1]).is_none());
        // usable as a trait object
        let dynamic: &mut dyn VecEnv = &mut env;
        assert_eq!(dynamic.spec().num_envs, 1);
    }
}
