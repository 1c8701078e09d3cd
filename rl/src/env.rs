//! The batched, tensor-free vector-environment interface that PPO consumes.
//!
//! `rl` owns this trait (the consumer side) so that any simulator can plug in by
//! implementing it in an adapter, without depending on candle. All buffers are flat,
//! row-major `f32` / `bool` slices:
//!
//! | buffer | length | meaning |
//! |---|---|---|
//! | `observations()` | `num_envs * obs_dim` | current observation of each env (raw, un-normalized) |
//! | `conditioning()` | `num_envs * cond_dim` | current user conditioning of each env, raw physical units |
//! | `rewards()` | `num_envs` | reward of the last `step` |
//! | `terminated()` | `num_envs` | the last `step` ended the episode by a terminal event (no bootstrap) |
//! | `truncated()` | `num_envs` | the last `step` ended the episode by a time limit (bootstrap from the final observation) |
//! | `final_observations()` | `num_envs * obs_dim` | last observation of the episode that just ended; rows valid only where `terminated || truncated` |
//! | `final_conditioning()` | `num_envs * cond_dim` | conditioning of the episode that just ended; same validity |
//!
//! Autoreset (Gymnasium "same-step" mode): an env whose episode ends in `step` is reset inside
//! that same call; `observations()` then holds the first observation of the new episode and
//! `final_observations()` the last observation of the old one.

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
/// The one episode record of the workspace: simulators report their buffers (`rewards`,
/// `terminated`, `truncated`, and where they keep them the return and length of each ended
/// episode) and an adapter turns them into these ([`collect_episode_infos`];
/// [`VecEnvAdapter`] does it for any [`Env`]).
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

/// What a [`VecEnv`] or [`Env`] refuses: wrong buffer sizes, input it cannot act on, a state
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

/// A batch of environments stepped together. See the module docs for the buffer layout.
///
/// For a simulator of one environment implement [`Env`] instead and wrap it in a
/// [`VecEnvAdapter`], which does the batching, autoreset, final observations and episode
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
    /// would (so every env must own its state and random stream). The trainer then runs a
    /// whole rollout per part and thread ([`crate::Trainer`]). Default: `None`, not
    /// splittable (the trainer steps the whole batch, which may parallelize inside `step`).
    fn split_mut(&mut self, sizes: &[usize]) -> Option<Vec<Box<dyn VecEnvPart + '_>>> {
        let _ = sizes;
        None
    }
}

/// Consecutive envs of a [`VecEnv`] stepped on their own ([`VecEnv::split_mut`]). Buffers
/// as the whole's (module docs), over these envs only: row `i` is env `first + i` of the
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
