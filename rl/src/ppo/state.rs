//! The trainer's state ([`Trainer`]) and what every rollout step does to it
//! ([`Trainer::account_step`]): the observation normalizer, the episode trackers and the
//! reward scaler, whichever way the step was collected.

use std::collections::VecDeque;
use std::path::PathBuf;

use policies::{ConditionedPolicy, ValueFunction};
use rand_chacha::ChaCha8Rng;

use super::buffer::Rollout;
use crate::config::PpoConfig;
use crate::env::EnvSpec;
use crate::flat::FlatBuffers;
use crate::kickstart::Kickstart;
use crate::normalize::{RewardScaler, RunningMeanStd};
use crate::optim::AdamW;

/// How many finished episodes the running return / length means cover.
pub const EPISODE_WINDOW: usize = 100;

/// PPO over a [`ConditionedPolicy`] and a [`ValueFunction`], one AdamW over both.
///
/// State that makes a run reproducible and resumable (all of it is in the checkpoint):
/// network weights, AdamW moments and step, observation / reward normalizers, the ChaCha8 RNG
/// (action noise and minibatch shuffles), per-env episode trackers, counters, and the env's own
/// state when it supports [`VecEnv::save_state`](crate::VecEnv::save_state).
pub struct Trainer<P: ConditionedPolicy, V: ValueFunction> {
    pub(crate) cfg: PpoConfig,
    pub(crate) policy: P,
    pub(crate) value: V,
    pub(crate) spec: EnvSpec,
    pub(crate) seed: u64,
    pub(crate) rng: ChaCha8Rng,
    pub(crate) opt: AdamW,
    /// Names of the optimizer's variables: `policy.<name>` then `value.<name>`.
    pub(crate) var_names: Vec<String>,
    pub(crate) n_policy_vars: usize,
    pub(crate) obs_rms: RunningMeanStd,
    pub(crate) reward_scaler: Option<RewardScaler>,
    pub(crate) global_step: u64,
    pub(crate) updates: u64,
    pub(crate) ep_return: Vec<f64>,
    pub(crate) ep_length: Vec<u32>,
    pub(crate) recent: VecDeque<(f64, u32)>,
    /// Whether the env has been reset (or restored) for this trainer.
    pub(crate) env_ready: bool,
    /// Env state waiting to be restored into the env at the next `train` call.
    pub(crate) pending_env_state: Option<Vec<u8>>,
    pub(crate) resumed_from: Option<PathBuf>,
    /// The current rate of [`crate::LrSchedule::AdaptiveKl`] (unused by other schedules).
    pub(crate) adaptive_lr: f64,
    /// The caller's description of the run, stored verbatim in the checkpoint.
    pub(crate) run_config: Option<String>,
    pub(super) buf: Rollout,
    pub(super) flat: FlatBuffers,
    /// Teachers of an imitation term ([`Trainer::set_kickstart`]); not in the checkpoint.
    pub(super) kickstart: Option<Kickstart>,
}

impl<P: ConditionedPolicy, V: ValueFunction> Trainer<P, V> {
    /// The bookkeeping of one rollout step, in step order whichever way the step was
    /// collected: the observation normalizer (on the step's rows of `buf.obs`), episode
    /// returns and lengths, the step's rewards (scaled where configured) and flags into
    /// `buf`. Returns the number of episodes that ended.
    pub(super) fn account_step(
        &mut self,
        rewards: &[f32],
        term: &[bool],
        trunc: &[bool],
        scaled: &mut [f32],
        buf: &mut Rollout,
    ) -> u64 {
        let EnvSpec {
            num_envs: n,
            obs_dim,
            ..
        } = self.spec;
        if self.cfg.normalize_obs {
            let t = buf.rewards.len() / n;
            self.obs_rms
                .update(&buf.obs[t * n * obs_dim..(t + 1) * n * obs_dim]);
        }
        let done: Vec<bool> = term.iter().zip(trunc).map(|(a, b)| *a || *b).collect();
        let mut episodes = 0;
        for i in 0..n {
            self.ep_return[i] += rewards[i] as f64;
            self.ep_length[i] += 1;
            if done[i] {
                episodes += 1;
                if self.recent.len() == EPISODE_WINDOW {
                    self.recent.pop_front();
                }
                self.recent
                    .push_back((self.ep_return[i], self.ep_length[i]));
                self.ep_return[i] = 0.0;
                self.ep_length[i] = 0;
            }
        }
        match self.reward_scaler.as_mut() {
            Some(s) => {
                s.scale(rewards, &done, scaled);
                buf.rewards.extend_from_slice(scaled);
            }
            None => buf.rewards.extend_from_slice(rewards),
        }
        buf.terminated.extend_from_slice(term);
        buf.truncated.extend_from_slice(trunc);
        episodes
    }
}
