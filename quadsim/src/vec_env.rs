//! A batch of racing environments stepped in parallel ([`RaceVecEnv`]), implementing the
//! workspace's vector-environment contract, [`vecenv::VecEnv`] (whose crate docs give the
//! buffer table and the autoreset semantics), so that a learner trains on it directly.
//!
//! | buffer | length |
//! |---|---|
//! | `observations` | `num_envs * obs_dim` (blocks: [`RaceVecEnv::observation_layout`]) |
//! | `conditioning` | `num_envs * cond_dim`, raw units (`[twr]`, `[view_offset_deg]` or both, [`crate::conditioning`]) |
//! | `rewards`, `terminated` (crash), `truncated` (time limit) | `num_envs` |
//! | `final_observations` | `num_envs * obs_dim`, rows valid where the episode ended |
//! | `final_conditioning` | `num_envs * cond_dim`, same validity |
//! | [`RaceVecEnv::final_returns`], [`RaceVecEnv::final_lengths`] | `num_envs`, same validity (also reported as `episode_infos`) |
//!
//! Autoreset is Gymnasium's same-step mode: an env whose episode ends in `step` is reset in
//! that call with its own random stream; `observations()` holds the new episode's first
//! observation, `final_observations()` the old one's last. Env `i` is seeded with
//! `(seed, stream i)` ([`RaceEnv::reset_with_stream`]) and owns its RNG and reset buffers,
//! so results do not depend on the number of rayon threads. [`RaceVecEnv::split`] (and
//! `VecEnv::split_mut`) hands out consecutive envs as [`RaceVecEnvPart`]s, each stepped on
//! its own thread with no synchronization between steps (a learner's rollout per thread).
//! `VecEnv::save_state` / `load_state` are the [`RaceVecEnv::snapshot`] in bincode
//! (fixed-width integers, `f64` bit-exact), reading format versions 1 and 2.
//!
//! A policy trained at one conditioning value (`fixed`) must not see it:
//! [`RaceVecEnv::without_conditioning`] presents `cond_dim = 0` and empty conditioning
//! buffers while the simulator still applies the conditioning (reward, thrust clamp).

use crate::conditioning::ConditioningSampling;
use crate::config::EnvConfig;
use crate::error::{invalid, QuadsimError, Result};
use crate::observation::ObservationLayout;
use crate::task::{EnvShared, RaceEnv, RaceEnvSnapshot, StepResult};
use bincode::Options;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use vecenv::{collect_episode_infos, EnvError, EnvSpec, EpisodeInfo, VecEnv, VecEnvPart};

/// The buffer accessors that [`VecEnv`] and [`VecEnvPart`] share, for the whole
/// (`buffer_accessors!()`, its own buffers) and for a part (`buffer_accessors!(rows)`, its
/// rows of the whole's): the conditioning ones are empty where it is hidden
/// ([`RaceVecEnv::without_conditioning`]).
macro_rules! buffer_accessors {
    ($($at:ident)?) => {
        fn observations(&self) -> &[f32] {
            &self.$($at.)?obs
        }
        fn conditioning(&self) -> &[f32] {
            shown(self.hide_conditioning, &self.$($at.)?cond)
        }
        fn rewards(&self) -> &[f32] {
            &self.$($at.)?rewards
        }
        fn terminated(&self) -> &[bool] {
            &self.$($at.)?terminated
        }
        fn truncated(&self) -> &[bool] {
            &self.$($at.)?truncated
        }
        fn final_observations(&self) -> &[f32] {
            &self.$($at.)?final_obs
        }
        fn final_conditioning(&self) -> &[f32] {
            shown(self.hide_conditioning, &self.$($at.)?final_cond)
        }
    };
}

/// `cond`, or nothing where the conditioning is hidden (`hide`).
fn shown(hide: bool, cond: &[f32]) -> &[f32] {
    if hide {
        &[]
    } else {
        cond
    }
}

/// `num_envs` [`RaceEnv`]s with flat output buffers, a [`VecEnv`]. See the module docs.
#[derive(Debug)]
pub struct RaceVecEnv {
    envs: Vec<RaceEnv>,
    /// Episodes that ended in the last step (from `final_returns` and `final_lengths`).
    infos: Vec<EpisodeInfo>,
    /// Present the conditioning as empty ([`RaceVecEnv::without_conditioning`]).
    hide_conditioning: bool,
    results: Vec<Slot>,
    obs: Vec<f32>,
    final_obs: Vec<f32>,
    cond: Vec<f32>,
    final_cond: Vec<f32>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    final_returns: Vec<f32>,
    final_lengths: Vec<u32>,
    obs_dim: usize,
    cond_dim: usize,
    min_chunk: usize,
}

impl RaceVecEnv {
    /// Builds `num_envs` environments on one validated config and resets them with seed 0.
    pub fn new(cfg: EnvConfig, num_envs: usize) -> Result<Self> {
        if num_envs == 0 {
            return Err(crate::error::invalid("num_envs", "must be >= 1"));
        }
        let sh = EnvShared::new(cfg)?;
        // Every env gets its own copy of the shared data (a few kB): one `Arc` for all would
        // put its reference count, touched at every step, on one cache line that the threads
        // stepping different envs pull back and forth.
        let envs: Vec<RaceEnv> = (0..num_envs)
            .map(|i| RaceEnv::from_shared(Arc::new(sh.clone()), 0, i as u64))
            .collect();
        let obs_dim = envs[0].obs_dim();
        let cond_dim = envs[0].cond_dim();
        let blank = StepResult {
            reward: 0.0,
            terminated: false,
            truncated: false,
            gates_passed: 0,
            lap_completed: None,
            crash: None,
        };
        let mut v = Self {
            results: vec![
                Slot {
                    result: blank,
                    episode_return: 0.0,
                    length: 0
                };
                num_envs
            ],
            obs: vec![0.0; num_envs * obs_dim],
            final_obs: vec![0.0; num_envs * obs_dim],
            cond: vec![0.0; num_envs * cond_dim],
            final_cond: vec![0.0; num_envs * cond_dim],
            rewards: vec![0.0; num_envs],
            terminated: vec![false; num_envs],
            truncated: vec![false; num_envs],
            final_returns: vec![0.0; num_envs],
            final_lengths: vec![0; num_envs],
            obs_dim,
            cond_dim,
            min_chunk: (num_envs / 16).max(1),
            envs,
            infos: Vec::new(),
            hide_conditioning: false,
        };
        v.reset_envs(0);
        Ok(v)
    }

    /// This vector env with its conditioning hidden from the policy: `spec().cond_dim` is 0
    /// and the conditioning buffers are empty, for `fixed` policies trained at one value. The
    /// simulator still applies the conditioning (reward, thrust clamp) and
    /// [`Self::set_conditioning`] still sets it.
    pub fn without_conditioning(mut self) -> Self {
        self.hide_conditioning = true;
        self
    }

    /// Whether the conditioning is hidden ([`Self::without_conditioning`]).
    pub fn hides_conditioning(&self) -> bool {
        self.hide_conditioning
    }

    /// Where each block of an observation row sits.
    pub fn observation_layout(&self) -> &ObservationLayout {
        self.envs[0].observation_layout()
    }

    /// Reseeds env `i` with `(seed, i)` and resets all; clears rewards, flags and episode
    /// records.
    fn reset_envs(&mut self, seed: u64) {
        let od = self.obs_dim;
        self.envs
            .par_iter_mut()
            .zip(self.obs.par_chunks_mut(od))
            .enumerate()
            .with_min_len(self.min_chunk)
            .for_each(|(i, (e, o))| {
                e.reset_with_stream(seed, i as u64);
                e.write_observation(o);
            });
        self.write_all_conditioning();
        self.rewards.fill(0.0);
        self.terminated.fill(false);
        self.truncated.fill(false);
        self.infos.clear();
    }

    fn write_all_conditioning(&mut self) {
        let cd = self.cond_dim;
        if cd == 0 {
            return;
        }
        for (e, c) in self.envs.iter().zip(self.cond.chunks_mut(cd)) {
            e.write_conditioning(c);
        }
    }

    /// Every env's rows of the buffers.
    fn rows(&mut self) -> Rows<'_> {
        Rows {
            envs: &mut self.envs,
            results: &mut self.results,
            obs: &mut self.obs,
            final_obs: &mut self.final_obs,
            cond: &mut self.cond,
            final_cond: &mut self.final_cond,
            rewards: &mut self.rewards,
            terminated: &mut self.terminated,
            truncated: &mut self.truncated,
            final_returns: &mut self.final_returns,
            final_lengths: &mut self.final_lengths,
            obs_dim: self.obs_dim,
            cond_dim: self.cond_dim,
        }
    }

    /// Splits the envs into consecutive parts of `sizes` envs each (they must add up to
    /// `num_envs`) that can be stepped at the same time, one per thread: each
    /// [`RaceVecEnvPart`] steps its envs on the calling thread and writes their rows of this
    /// vector env's buffers. Stepping every part once with its rows of the actions is one
    /// `step` of the whole, bit for bit (every env owns its state and random stream). The
    /// episode records of steps taken through the parts are not kept (`episode_infos` is
    /// emptied); the parts' [`RaceVecEnvPart::final_returns`] and
    /// [`RaceVecEnvPart::final_lengths`] have them.
    ///
    /// # Errors
    /// [`QuadsimError::Shape`] if `sizes` does not add up to the number of envs.
    pub fn split(&mut self, sizes: &[usize]) -> Result<Vec<RaceVecEnvPart<'_>>> {
        let n = self.envs.len();
        let total: usize = sizes.iter().sum();
        if total != n {
            return Err(QuadsimError::Shape {
                what: "part sizes (their sum must be num_envs)",
                expected: n,
                got: total,
            });
        }
        self.infos.clear();
        let hide_conditioning = self.hide_conditioning;
        let mut rest = self.rows();
        let mut parts = Vec::with_capacity(sizes.len());
        for &k in sizes {
            let (head, tail) = rest.split_at(k);
            parts.push(RaceVecEnvPart {
                rows: head,
                hide_conditioning,
            });
            rest = tail;
        }
        Ok(parts)
    }

    /// Undiscounted returns of the episodes that ended in the last step, `num_envs`; rows
    /// valid where `terminated || truncated` (0 elsewhere).
    pub fn final_returns(&self) -> &[f32] {
        &self.final_returns
    }
    /// Lengths (policy steps) of the episodes that ended in the last step, `num_envs`; same
    /// validity.
    pub fn final_lengths(&self) -> &[u32] {
        &self.final_lengths
    }
    /// Per-env step results of the last step (gate passes, laps, crash causes).
    pub fn step_results(&self) -> impl ExactSizeIterator<Item = &StepResult> {
        self.results.iter().map(|s| &s.result)
    }

    /// Sets env `env`'s conditioning now (mid-episode knob); it holds until that env's next
    /// episode, which draws a new one unless sampling is fixed ([`Self::set_sampling`]).
    ///
    /// # Shapes
    /// `cond`: the simulator's conditioning length ([`RaceEnv::cond_dim`]), also when the
    /// conditioning is hidden.
    pub fn set_conditioning(&mut self, env: usize, cond: &[f32]) -> Result<()> {
        let n = self.envs.len();
        let e = self.envs.get_mut(env).ok_or(QuadsimError::Shape {
            what: "env index (expected < num_envs)",
            expected: n,
            got: env,
        })?;
        e.set_conditioning(cond)?;
        let cd = self.cond_dim;
        e.write_conditioning(&mut self.cond[env * cd..(env + 1) * cd]);
        Ok(())
    }

    /// Sets how every env draws the conditioning of later episodes (`Fixed` disables
    /// per-episode sampling, for evaluation).
    pub fn set_sampling(&mut self, sampling: ConditioningSampling) {
        for e in &mut self.envs {
            e.set_sampling(sampling);
        }
    }

    /// All envs, in index order.
    pub fn envs(&self) -> &[RaceEnv] {
        &self.envs
    }

    /// Env `i`.
    ///
    /// # Panics
    /// If `i >= num_envs` (like slice indexing).
    pub fn env(&self, i: usize) -> &RaceEnv {
        &self.envs[i]
    }

    /// Env `i`, mutable. After changing its state, call [`Self::refresh`] to update the buffers.
    ///
    /// # Panics
    /// If `i >= num_envs` (like slice indexing).
    pub fn env_mut(&mut self, i: usize) -> &mut RaceEnv {
        &mut self.envs[i]
    }

    /// Rewrites the observation and conditioning buffers from the envs.
    pub fn refresh(&mut self) {
        let od = self.obs_dim;
        for (e, o) in self.envs.iter().zip(self.obs.chunks_mut(od)) {
            e.write_observation(o);
        }
        self.write_all_conditioning();
    }

    /// The state of every env ([`RaceEnv::snapshot`]) and the config they run, for an
    /// exact resume with [`Self::restore`].
    pub fn snapshot(&self) -> RaceVecEnvSnapshot {
        RaceVecEnvSnapshot {
            version: SNAPSHOT_VERSION,
            config_toml: config_fingerprint(self.envs[0].config()),
            envs: self.envs.iter().map(RaceEnv::snapshot).collect(),
        }
    }

    /// Restores a [`Self::snapshot`] taken from a vector env with the same config and
    /// number of envs; all or nothing. The observation and conditioning buffers are
    /// rewritten; the last step's rewards, flags and episode records are cleared.
    pub fn restore(&mut self, snap: &RaceVecEnvSnapshot) -> Result<()> {
        if snap.version != SNAPSHOT_VERSION {
            return Err(invalid(
                "env state",
                format!(
                    "snapshot version {} (this build reads {SNAPSHOT_VERSION})",
                    snap.version
                ),
            ));
        }
        if snap.envs.len() != self.envs.len() {
            return Err(invalid(
                "env state",
                format!(
                    "saved with {} envs, this vector env has {}",
                    snap.envs.len(),
                    self.envs.len()
                ),
            ));
        }
        // compared as configs, not as text: a snapshot written before a config field existed
        // records the config without it, which parses to the field's default
        let saved: Option<EnvConfig> = toml::from_str(&snap.config_toml).ok();
        if saved.as_ref() != Some(self.envs[0].config()) {
            return Err(invalid(
                "env state",
                "saved with a different env config (was env.toml edited?)",
            ));
        }
        let mut envs = self.envs.clone();
        for (i, (e, st)) in envs.iter_mut().zip(&snap.envs).enumerate() {
            e.restore(st)
                .map_err(|err| invalid("env state", format!("env {i}: {err}")))?;
        }
        self.envs = envs;
        self.refresh();
        self.rewards.fill(0.0);
        self.terminated.fill(false);
        self.truncated.fill(false);
        self.infos.clear();
        Ok(())
    }
}

/// Format version of [`RaceVecEnvSnapshot`]: 3 since ramped knob changes (version 2, since the
/// thrust adaptation and the observation history, is read through
/// [`RaceVecEnvSnapshot::from_v2`], version 1 through [`RaceVecEnvSnapshot::from_v1`]).
pub const SNAPSHOT_VERSION: u32 = 3;

fn config_fingerprint(cfg: &EnvConfig) -> String {
    toml::to_string(cfg).unwrap_or_else(|e| format!("unserializable config: {e}"))
}

/// The state of a [`RaceVecEnv`] ([`RaceVecEnv::snapshot`]): serde-serializable (use a
/// binary format that keeps `f64` exact, such as bincode).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RaceVecEnvSnapshot {
    version: u32,
    config_toml: String,
    envs: Vec<RaceEnvSnapshot>,
}

/// A [`RaceVecEnvSnapshot`] of format version 1 (the first field of both is the version, so a
/// reader can decode it first and choose). Fields private.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RaceVecEnvSnapshotV1 {
    version: u32,
    config_toml: String,
    envs: Vec<crate::task::RaceEnvSnapshotV1>,
}

/// A [`RaceVecEnvSnapshot`] of format version 2. Fields private.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RaceVecEnvSnapshotV2 {
    version: u32,
    config_toml: String,
    envs: Vec<crate::task::RaceEnvSnapshotV2>,
}

impl RaceVecEnvSnapshot {
    /// Upgrades a version-2 snapshot (errors if its version field is not 2).
    pub fn from_v2(v: RaceVecEnvSnapshotV2) -> Result<Self> {
        Self::upgraded(2, v.version, v.config_toml, v.envs)
    }

    /// Upgrades a version-1 snapshot (errors if its version field is not 1).
    pub fn from_v1(v: RaceVecEnvSnapshotV1) -> Result<Self> {
        Self::upgraded(1, v.version, v.config_toml, v.envs)
    }

    /// The current format of an older snapshot whose layout is that of `expected`.
    fn upgraded<E: Into<RaceEnvSnapshot>>(
        expected: u32,
        version: u32,
        config_toml: String,
        envs: Vec<E>,
    ) -> Result<Self> {
        if version != expected {
            return Err(invalid(
                "env state",
                format!("expected a version {expected} snapshot, got version {version}"),
            ));
        }
        Ok(Self {
            version: SNAPSHOT_VERSION,
            config_toml,
            envs: envs.into_iter().map(Into::into).collect(),
        })
    }

    /// The format version this snapshot was written with.
    pub fn version(&self) -> u32 {
        self.version
    }
}

#[derive(Clone, Copy, Debug)]
struct Slot {
    result: StepResult,
    episode_return: f32,
    length: u32,
}

/// The rows of consecutive envs in every buffer of a [`RaceVecEnv`].
#[derive(Debug)]
struct Rows<'a> {
    envs: &'a mut [RaceEnv],
    results: &'a mut [Slot],
    obs: &'a mut [f32],
    final_obs: &'a mut [f32],
    cond: &'a mut [f32],
    final_cond: &'a mut [f32],
    rewards: &'a mut [f32],
    terminated: &'a mut [bool],
    truncated: &'a mut [bool],
    final_returns: &'a mut [f32],
    final_lengths: &'a mut [u32],
    obs_dim: usize,
    cond_dim: usize,
}

impl<'a> Rows<'a> {
    /// The first `k` envs' rows and the rest's.
    fn split_at(self, k: usize) -> (Rows<'a>, Rows<'a>) {
        let (od, cd) = (self.obs_dim, self.cond_dim);
        let (envs, envs2) = self.envs.split_at_mut(k);
        let (results, results2) = self.results.split_at_mut(k);
        let (obs, obs2) = self.obs.split_at_mut(k * od);
        let (final_obs, final_obs2) = self.final_obs.split_at_mut(k * od);
        let (cond, cond2) = self.cond.split_at_mut(k * cd);
        let (final_cond, final_cond2) = self.final_cond.split_at_mut(k * cd);
        let (rewards, rewards2) = self.rewards.split_at_mut(k);
        let (terminated, terminated2) = self.terminated.split_at_mut(k);
        let (truncated, truncated2) = self.truncated.split_at_mut(k);
        let (final_returns, final_returns2) = self.final_returns.split_at_mut(k);
        let (final_lengths, final_lengths2) = self.final_lengths.split_at_mut(k);
        let head = Rows {
            envs,
            results,
            obs,
            final_obs,
            cond,
            final_cond,
            rewards,
            terminated,
            truncated,
            final_returns,
            final_lengths,
            obs_dim: od,
            cond_dim: cd,
        };
        let tail = Rows {
            envs: envs2,
            results: results2,
            obs: obs2,
            final_obs: final_obs2,
            cond: cond2,
            final_cond: final_cond2,
            rewards: rewards2,
            terminated: terminated2,
            truncated: truncated2,
            final_returns: final_returns2,
            final_lengths: final_lengths2,
            obs_dim: od,
            cond_dim: cd,
        };
        (head, tail)
    }

    /// Steps these envs with their rows of `actions` (same-step autoreset): on rayon's pool
    /// in chunks of at least `min_chunk` envs, or on the calling thread for `None`.
    fn step(&mut self, actions: &[f32], min_chunk: Option<usize>) -> Result<()> {
        let n = self.envs.len();
        if actions.len() != n * 4 {
            return Err(QuadsimError::Shape {
                what: "actions",
                expected: n * 4,
                got: actions.len(),
            });
        }
        let od = self.obs_dim;
        let cd = self.cond_dim;
        // final conditioning must be captured before the reset draws a new one
        if cd > 0 {
            self.final_cond.copy_from_slice(self.cond);
        }
        match min_chunk {
            Some(min_chunk) => self
                .envs
                .par_iter_mut()
                .zip(actions.par_chunks(4))
                .zip(self.obs.par_chunks_mut(od))
                .zip(self.final_obs.par_chunks_mut(od))
                .zip(self.results.par_iter_mut())
                .with_min_len(min_chunk)
                .for_each(|((((e, a), o), fo), r)| step_one(e, a, o, fo, r)),
            None => {
                let envs = self.envs.iter_mut().zip(actions.chunks(4));
                let rows = self.obs.chunks_mut(od).zip(self.final_obs.chunks_mut(od));
                for (((e, a), (o, fo)), r) in envs.zip(rows).zip(self.results.iter_mut()) {
                    step_one(e, a, o, fo, r);
                }
            }
        }
        for (i, s) in self.results.iter().enumerate() {
            let r = &s.result;
            self.rewards[i] = r.reward;
            self.terminated[i] = r.terminated;
            self.truncated[i] = r.truncated;
            self.final_returns[i] = s.episode_return;
            self.final_lengths[i] = s.length;
        }
        if cd > 0 {
            for (e, c) in self.envs.iter().zip(self.cond.chunks_mut(cd)) {
                e.write_conditioning(c);
            }
        }
        Ok(())
    }
}

/// One env's step with same-step autoreset: its action row `a` (4), its observation row `o`,
/// its final-observation row `fo` (written where the episode ended) and its result slot.
fn step_one(e: &mut RaceEnv, a: &[f32], o: &mut [f32], fo: &mut [f32], r: &mut Slot) {
    // invariant: chunks(4) of a slice of length n * 4 yields length-4 chunks
    let res = e.step(&[a[0], a[1], a[2], a[3]]);
    let mut slot = Slot {
        result: res,
        episode_return: 0.0,
        length: 0,
    };
    if res.terminated || res.truncated {
        e.write_observation(fo);
        slot.episode_return = e.episode_return() as f32;
        slot.length = e.episode_length();
        e.reset_episode();
    }
    e.write_observation(o);
    *r = slot;
}

/// Consecutive envs of a [`RaceVecEnv`], stepped on the calling thread
/// ([`RaceVecEnv::split`]), a [`VecEnvPart`]. Its buffers are those envs' rows of the
/// whole's, with the same layout (row `i` here is env `first + i` there).
#[derive(Debug)]
pub struct RaceVecEnvPart<'a> {
    rows: Rows<'a>,
    hide_conditioning: bool,
}

impl RaceVecEnvPart<'_> {
    /// Number of envs in this part.
    pub fn num_envs(&self) -> usize {
        self.rows.envs.len()
    }
    /// These envs' final returns (rows valid where the episode ended).
    pub fn final_returns(&self) -> &[f32] {
        self.rows.final_returns
    }
    /// These envs' final lengths (same validity).
    pub fn final_lengths(&self) -> &[u32] {
        self.rows.final_lengths
    }
}

impl VecEnvPart for RaceVecEnvPart<'_> {
    /// Steps these envs with their rows of `actions` (`num_envs * 4`) as the whole's `step`
    /// does, on the calling thread; a wrong length is [`EnvError::Shape`] and steps nothing.
    fn step(&mut self, actions: &[f32]) -> std::result::Result<(), EnvError> {
        Ok(self.rows.step(actions, None)?)
    }
    buffer_accessors!(rows);
}

/// The simulator's refusal as the contract's error: [`QuadsimError::Shape`] as
/// [`EnvError::Shape`], anything else as [`EnvError::Invalid`] with its message.
impl From<QuadsimError> for EnvError {
    fn from(e: QuadsimError) -> Self {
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
}

/// Largest env state accepted by `load_state` (bytes): far above what any sensible vector env
/// saves (about 50 kB per env at the default 32 states per reset buffer on a 10-gate track),
/// and a bound on what a corrupted length field can make bincode allocate.
const MAX_ENV_STATE_BYTES: u64 = 1 << 30;

/// The binary format of `save_state` / `load_state`: bincode with fixed-width integers
/// (`f64` bit-exact), the format training checkpoints have always stored.
fn state_codec() -> impl Options {
    bincode::DefaultOptions::new()
        .with_fixint_encoding()
        .with_limit(MAX_ENV_STATE_BYTES)
}

impl VecEnv for RaceVecEnv {
    fn spec(&self) -> EnvSpec {
        EnvSpec {
            num_envs: self.envs.len(),
            obs_dim: self.obs_dim,
            action_dim: 4,
            cond_dim: if self.hide_conditioning {
                0
            } else {
                self.cond_dim
            },
        }
    }
    /// Reseeds env `i` with `(seed, i)` and resets all; clears rewards, flags and episode
    /// records.
    fn reset(&mut self, seed: u64) {
        self.reset_envs(seed);
    }
    /// Steps every env with its row of `actions` (`num_envs * 4`), same-step autoreset; a
    /// wrong length is [`EnvError::Shape`] and steps nothing.
    fn step(&mut self, actions: &[f32]) -> std::result::Result<(), EnvError> {
        let min_chunk = self.min_chunk;
        self.rows().step(actions, Some(min_chunk))?;
        self.infos.clear();
        collect_episode_infos(
            &self.terminated,
            &self.truncated,
            &self.final_returns,
            &self.final_lengths,
            &mut self.infos,
        );
        Ok(())
    }
    buffer_accessors!();
    fn episode_infos(&self) -> &[EpisodeInfo] {
        &self.infos
    }
    /// [`RaceVecEnv::split`]: every env owns its state and random stream. The episode records
    /// of steps taken through the parts are not kept (`episode_infos` is emptied).
    fn split_mut(&mut self, sizes: &[usize]) -> Option<Vec<Box<dyn VecEnvPart + '_>>> {
        let parts = self.split(sizes).ok()?;
        Some(
            parts
                .into_iter()
                .map(|p| Box::new(p) as Box<dyn VecEnvPart + '_>)
                .collect(),
        )
    }
    /// [`RaceVecEnv::snapshot`] (every env's state and random streams) in bincode, so a
    /// resumed training run continues exactly.
    fn save_state(&self) -> Option<Vec<u8>> {
        state_codec().serialize(&self.snapshot()).ok()
    }
    /// Restores a `save_state` of this or an earlier build (format versions 1 to 3) with
    /// [`RaceVecEnv::restore`]: the same config and number of envs, all or nothing.
    fn load_state(&mut self, state: &[u8]) -> std::result::Result<(), EnvError> {
        let bad = |e: bincode::Error| EnvError::State(format!("unreadable racing env state: {e}"));
        // the version is the first field of every format: read it, then the whole
        let version: u32 = state_codec()
            .allow_trailing_bytes()
            .deserialize(state)
            .map_err(bad)?;
        let upgrade = |e: crate::QuadsimError| EnvError::State(e.to_string());
        let snap: RaceVecEnvSnapshot = match version {
            1 => RaceVecEnvSnapshot::from_v1(state_codec().deserialize(state).map_err(bad)?)
                .map_err(upgrade)?,
            2 => RaceVecEnvSnapshot::from_v2(state_codec().deserialize(state).map_err(bad)?)
                .map_err(upgrade)?,
            _ => state_codec().deserialize(state).map_err(bad)?,
        };
        self.restore(&snap)
            .map_err(|e| EnvError::State(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ConditioningConfig, KnobChanges};

    /// A checkpoint of a version-2 build (no ramped knob changes) still loads: the state comes
    /// back whole, with no ramp running.
    #[test]
    fn a_version_2_env_state_loads() {
        let cfg = EnvConfig {
            conditioning: ConditioningConfig {
                changes: Some(KnobChanges::default()),
                ..ConditioningConfig::default()
            },
            ..EnvConfig::default()
        };
        let mut env = RaceVecEnv::new(cfg.clone(), 3).unwrap();
        env.reset(7);
        env.step(&[-0.3, 0.0, 0.0, 0.0].repeat(3)).unwrap();
        let snap = env.snapshot();
        let v2 = RaceVecEnvSnapshotV2 {
            version: 2,
            config_toml: snap.config_toml.clone(),
            envs: snap.envs.iter().cloned().map(Into::into).collect(),
        };
        let bytes = state_codec().serialize(&v2).unwrap();
        let mut other = RaceVecEnv::new(cfg, 3).unwrap();
        other.load_state(&bytes).expect("a version 2 state loads");
        assert_eq!(other.snapshot(), snap);
        // a version field that does not match its layout is refused, not misread
        let mut wrong = v2;
        wrong.version = 1;
        assert!(RaceVecEnvSnapshot::from_v2(wrong).is_err());
    }
}
