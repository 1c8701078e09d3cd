//! [`RlRaceEnv`]: the simulator's [`RaceVecEnv`] seen through the learner's [`rl::VecEnv`] trait.
//!
//! `quadsim` cannot depend on `rl` (the simulator carries no ML dependency) and `rl` knows no
//! quadrotor, so the join lives here. The two crates use the same flat-buffer layout and
//! same-step autoreset semantics; this adapter only forwards, builds `rl`'s episode records
//! from the simulator's final returns and lengths, and turns the simulator's errors into
//! [`EnvError`]s.

use bincode::Options;
use quadsim::{QuadsimError, RaceVecEnv, RaceVecEnvPart, RaceVecEnvSnapshot, RaceVecEnvSnapshotV1};
use rl::{EnvError, EnvSpec, EpisodeInfo, VecEnv, VecEnvPart};

/// The simulator's refusal as the learner's error.
fn env_error(e: QuadsimError) -> EnvError {
    match e {
        QuadsimError::Shape {
            what,
            expected,
            got,
        } => EnvError::Shape {
            what,
            expected,
            got,
        },
        other => EnvError::Invalid(other.to_string()),
    }
}

/// Largest env state accepted by [`RlRaceEnv::load_state`] (bytes): far above what any
/// sensible vector env saves (about 50 kB per env at the default 32 states per reset buffer
/// on a 10-gate track), and a bound on what a corrupted length field can make bincode
/// allocate.
const MAX_ENV_STATE_BYTES: u64 = 1 << 30;

/// The binary format of the env state: bincode (fixed-width integers, `f64` bit-exact).
fn state_codec() -> impl Options {
    bincode::DefaultOptions::new()
        .with_fixint_encoding()
        .with_limit(MAX_ENV_STATE_BYTES)
}

/// A [`RaceVecEnv`] implementing [`rl::VecEnv`].
#[derive(Debug)]
pub struct RlRaceEnv {
    inner: RaceVecEnv,
    infos: Vec<EpisodeInfo>,
    /// Present the conditioning as empty (`cond_dim = 0`), for `fixed` reference policies
    /// trained at one value; the simulator still applies it (reward, thrust clamp).
    hide_conditioning: bool,
}

impl RlRaceEnv {
    /// Wraps a vector environment.
    pub fn new(inner: RaceVecEnv) -> Self {
        Self {
            inner,
            infos: Vec::new(),
            hide_conditioning: false,
        }
    }

    /// Wraps a vector environment whose conditioning the policy must not see (`cond_dim = 0`).
    pub fn without_conditioning(inner: RaceVecEnv) -> Self {
        Self {
            hide_conditioning: true,
            ..Self::new(inner)
        }
    }

    /// The wrapped simulator environment (e.g. to turn the knob with `set_conditioning`).
    pub fn inner(&self) -> &RaceVecEnv {
        &self.inner
    }

    /// Mutable access to the wrapped simulator environment.
    pub fn inner_mut(&mut self) -> &mut RaceVecEnv {
        &mut self.inner
    }

    fn copy_infos(&mut self) {
        self.infos.clear();
        rl::collect_episode_infos(
            self.inner.terminated(),
            self.inner.truncated(),
            self.inner.final_returns(),
            self.inner.final_lengths(),
            &mut self.infos,
        );
    }
}

impl VecEnv for RlRaceEnv {
    fn spec(&self) -> EnvSpec {
        EnvSpec {
            num_envs: self.inner.num_envs(),
            obs_dim: self.inner.obs_dim(),
            action_dim: self.inner.action_dim(),
            cond_dim: if self.hide_conditioning {
                0
            } else {
                self.inner.cond_dim()
            },
        }
    }
    fn reset(&mut self, seed: u64) {
        self.inner.reset(seed);
        self.infos.clear();
    }
    fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        self.inner.step(actions).map_err(env_error)?;
        self.copy_infos();
        Ok(())
    }
    fn observations(&self) -> &[f32] {
        self.inner.observations()
    }
    fn conditioning(&self) -> &[f32] {
        if self.hide_conditioning {
            &[]
        } else {
            self.inner.conditioning()
        }
    }
    fn rewards(&self) -> &[f32] {
        self.inner.rewards()
    }
    fn terminated(&self) -> &[bool] {
        self.inner.terminated()
    }
    fn truncated(&self) -> &[bool] {
        self.inner.truncated()
    }
    fn final_observations(&self) -> &[f32] {
        self.inner.final_observations()
    }
    fn final_conditioning(&self) -> &[f32] {
        if self.hide_conditioning {
            &[]
        } else {
            self.inner.final_conditioning()
        }
    }
    fn episode_infos(&self) -> &[EpisodeInfo] {
        &self.infos
    }
    /// [`RaceVecEnv::split`]: every env owns its state and random stream. The episode records
    /// of steps taken through the parts are not kept (`episode_infos` is emptied).
    fn split_mut(&mut self, sizes: &[usize]) -> Option<Vec<Box<dyn VecEnvPart + '_>>> {
        self.infos.clear();
        let hide_conditioning = self.hide_conditioning;
        let parts = self.inner.split(sizes).ok()?;
        Some(
            parts
                .into_iter()
                .map(|inner| {
                    Box::new(RlRacePart {
                        inner,
                        hide_conditioning,
                    }) as Box<dyn VecEnvPart + '_>
                })
                .collect(),
        )
    }
    /// The simulator's [`RaceVecEnv::snapshot`] (every env's state and random streams), so a
    /// resumed training run continues exactly.
    fn save_state(&self) -> Option<Vec<u8>> {
        state_codec().serialize(&self.inner.snapshot()).ok()
    }
    fn load_state(&mut self, state: &[u8]) -> Result<(), EnvError> {
        let bad = |e: bincode::Error| EnvError::State(format!("unreadable racing env state: {e}"));
        // the version is the first field of every format: read it, then the whole
        let version: u32 = state_codec()
            .allow_trailing_bytes()
            .deserialize(state)
            .map_err(bad)?;
        let snap: RaceVecEnvSnapshot = if version == 1 {
            let v1: RaceVecEnvSnapshotV1 = state_codec().deserialize(state).map_err(bad)?;
            RaceVecEnvSnapshot::from_v1(v1).map_err(|e| EnvError::State(e.to_string()))?
        } else {
            state_codec().deserialize(state).map_err(bad)?
        };
        self.inner
            .restore(&snap)
            .map_err(|e| EnvError::State(e.to_string()))?;
        self.infos.clear();
        Ok(())
    }
}

/// A part of an [`RlRaceEnv`] ([`VecEnv::split_mut`]).
struct RlRacePart<'a> {
    inner: RaceVecEnvPart<'a>,
    hide_conditioning: bool,
}

impl VecEnvPart for RlRacePart<'_> {
    fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        self.inner.step(actions).map_err(env_error)
    }
    fn observations(&self) -> &[f32] {
        self.inner.observations()
    }
    fn conditioning(&self) -> &[f32] {
        if self.hide_conditioning {
            &[]
        } else {
            self.inner.conditioning()
        }
    }
    fn rewards(&self) -> &[f32] {
        self.inner.rewards()
    }
    fn terminated(&self) -> &[bool] {
        self.inner.terminated()
    }
    fn truncated(&self) -> &[bool] {
        self.inner.truncated()
    }
    fn final_observations(&self) -> &[f32] {
        self.inner.final_observations()
    }
    fn final_conditioning(&self) -> &[f32] {
        if self.hide_conditioning {
            &[]
        } else {
            self.inner.final_conditioning()
        }
    }
}
