//! The sections of a training config that their own stages read: `[eval]` (evaluation during
//! training, [`super::select`]) and `[kickstart]` (the imitation term and its teachers,
//! [`super::kickstart`]). Their types and checks live here, apart from the stages, so that the
//! config and the stages each depend on this file only.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::eval::FlightSettings;
use crate::RacingError;

/// `[kickstart]`: the imitation term's teachers and weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KickstartConfig {
    /// Coefficient `c` of the imitation term (`rl::kickstart`), >= 0.
    pub coef: f64,
    /// TWR over which a teacher's weight falls from 1 to 0 beyond its interval. Default 0.05.
    #[serde(default = "default_fade")]
    pub fade: f64,
    /// The teachers, each with its interval.
    pub teacher: Vec<KickstartTeacher>,
}

fn default_fade() -> f64 {
    0.05
}

/// One teacher of [`KickstartConfig`]: a trained policy (`path`) or specialists this run
/// trains first (`train`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KickstartTeacher {
    /// A run folder (its `policy.safetensors` and `env.toml`) or a policy file with `env.toml`
    /// beside it. A relative path is relative to the working directory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub path: Option<PathBuf>,
    /// Train the teacher first, as a stage of this run ([`TeacherTraining`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train: Option<TeacherTraining>,
    /// The TWR interval `[lo, hi]` it teaches.
    pub twr: [f64; 2],
}

/// A teacher trained as the first stage of a kickstarted run: the run's own config (network,
/// PPO, env, evaluation) with the episodes' TWR drawn from `twr` only
/// (`conditioning.twr_sample_range`, the knob's encoding still on the whole range: `[1.6, 1.6]`
/// is a specialist at 1.6, the whole range a plain PPO run), no knob changes, no edge bands
/// and no kickstart. `candidates` of them train, candidate `k` with seed `run seed + 1000 (k +
/// 1)`, into `<run>/teachers/teacher-<i>-c<k>/`; the one whose evaluation during training
/// ([`super::select`]) is best on `twr` teaches. Every candidate of every teacher trains at
/// once, each on an equal share of the threads.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TeacherTraining {
    /// The TWR range `[lo, hi]` the teacher's episodes draw from.
    pub twr: [f64; 2],
    /// Specialists trained, the best kept. Default 1.
    #[serde(default = "one")]
    pub candidates: usize,
    /// Environment steps of each. Default: the run's `total_steps`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub total_steps: Option<u64>,
    /// Train the teacher on the nominal model: without the run's domain randomization,
    /// command latency, observation noise and model error, with its flight stack (the thrust
    /// adaptation) kept, so its actions mean what the student's do. Default false (the run's
    /// env as it is). A teacher trained under randomization learns a slower line: RESULTS.md
    /// exp35 measured 9.665 s at TWR 1.6 against 8.92-9.06 s on the nominal model.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub nominal: bool,
}

fn one() -> usize {
    1
}

impl KickstartConfig {
    /// Errors unless the coefficient and fade are finite and at least 0, and the intervals,
    /// widened by the fade, are ordered and do not overlap.
    pub fn validate(&self) -> Result<(), RacingError> {
        let bad = |m: String| Err(RacingError::Config(format!("kickstart.{m}")));
        if !(self.coef.is_finite() && self.coef >= 0.0) {
            return bad(format!("coef must be finite and >= 0, got {}", self.coef));
        }
        if !(self.fade.is_finite() && self.fade >= 0.0) {
            return bad(format!("fade must be finite and >= 0, got {}", self.fade));
        }
        if self.teacher.is_empty() {
            return bad("teacher: give one [[kickstart.teacher]] at least".into());
        }
        for t in &self.teacher {
            match (&t.path, &t.train) {
                (Some(_), None) => {}
                (None, Some(tr)) => {
                    let [lo, hi] = tr.twr;
                    let ordered = lo.is_finite() && hi.is_finite() && lo <= hi;
                    if !ordered || !(1..=16).contains(&tr.candidates) {
                        return bad(format!(
                            "teacher.train: `twr` must be finite with lo <= hi and `candidates` \
                             in [1, 16], got {:?} and {}",
                            tr.twr, tr.candidates
                        ));
                    }
                    if tr.total_steps == Some(0) {
                        return bad("teacher.train.total_steps must be >= 1".into());
                    }
                }
                _ => {
                    return bad(format!(
                        "teacher for TWR {:?}: give exactly one of `path` (a trained policy) and \
                         `train` (train it first)",
                        t.twr
                    ))
                }
            }
        }
        let mut iv: Vec<[f64; 2]> = self.teacher.iter().map(|t| t.twr).collect();
        for [lo, hi] in &iv {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return bad(format!(
                    "teacher.twr must be finite with lo <= hi, got [{lo}, {hi}]"
                ));
            }
        }
        iv.sort_by(|a, b| a[0].total_cmp(&b[0]));
        for w in iv.windows(2) {
            if w[0][1] + self.fade >= w[1][0] - self.fade {
                return bad(format!(
                    "teacher: the intervals [{}, {}] and [{}, {}] overlap once widened by the fade {}",
                    w[0][0], w[0][1], w[1][0], w[1][1], self.fade
                ));
            }
        }
        Ok(())
    }

    /// The imitation weight of a TWR value (see the module docs).
    pub fn weight(&self, twr: f64) -> f64 {
        self.teacher
            .iter()
            .map(|t| {
                let d = (t.twr[0] - twr).max(twr - t.twr[1]).max(0.0);
                if d == 0.0 {
                    1.0
                } else if self.fade > 0.0 {
                    (1.0 - d / self.fade).max(0.0)
                } else {
                    0.0
                }
            })
            .fold(0.0, f64::max)
    }
}

/// Settings of evaluation during training (`[eval]` in a train config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalDuringTraining {
    /// Updates between evaluations. Default 20.
    pub every: u64,
    /// Evaluate from this fraction of `total_steps` on, in `[0, 1]` (the policy of the last
    /// update is always evaluated). Default 0.5.
    pub start_fraction: f64,
    /// TWR points of the grid, evenly spaced over the TWR range with both ends (kinds with
    /// TWR). Default 14, the paper's grid.
    pub twr_points: usize,
    /// Viewing-offset points of the grid over the offset range, ends included (kinds with a
    /// view). Default 5.
    pub view_points: usize,
    /// Flying laps per point. Default 3, as `eval`.
    pub laps: usize,
    /// Flight time limit per point, s. Default 40, as `eval`.
    pub max_time_s: f64,
    /// Seeded knob walks flown beside the grid ([`crate::knob_walk`]: 40 s flights from the
    /// standing start whose TWR steps every 2 s by up to [`Self::walk_step`] inside the trained
    /// range), kinds with TWR over a TWR range only. A crashed walk counts as a failed point.
    /// Default 0 (none).
    pub knob_walks: u64,
    /// Largest TWR step of those walks. Default 0.6.
    pub walk_step: f64,
    /// Seed of the first walk; the walks are `walk_seed, walk_seed + 1, ...`. Default
    /// 1 000 000, apart from the seeds `eval --knob-walks` flies (0, 1, ...), so that a policy
    /// chosen on its walks is judged on others.
    pub walk_seed: u64,
}

impl Default for EvalDuringTraining {
    fn default() -> Self {
        Self {
            every: 20,
            start_fraction: 0.5,
            twr_points: 14,
            view_points: 5,
            laps: 3,
            max_time_s: 40.0,
            knob_walks: 0,
            walk_step: 0.6,
            walk_seed: 1_000_000,
        }
    }
}

impl EvalDuringTraining {
    /// Errors unless every setting can run.
    pub fn validate(&self) -> Result<(), RacingError> {
        let bad = |m: String| Err(RacingError::Config(format!("eval.{m}")));
        if self.every == 0 {
            return bad("every must be >= 1 (updates between evaluations)".into());
        }
        if !(0.0..=1.0).contains(&self.start_fraction) {
            return bad(format!(
                "start_fraction must be in [0, 1], got {}",
                self.start_fraction
            ));
        }
        if !(1..=1000).contains(&self.twr_points) || !(1..=1000).contains(&self.view_points) {
            return bad(format!(
                "twr_points and view_points must be in [1, 1000], got {} and {}",
                self.twr_points, self.view_points
            ));
        }
        if self.knob_walks > 1000 || !(self.walk_step.is_finite() && self.walk_step >= 0.0) {
            return bad(format!(
                "knob_walks must be in [0, 1000] and walk_step finite and >= 0, got {} and {}",
                self.knob_walks, self.walk_step
            ));
        }
        let settings = self.flight_settings();
        settings
            .validate()
            .map_err(|e| RacingError::Config(format!("eval: {e}")))
    }

    /// How each grid point is flown.
    pub fn flight_settings(&self) -> FlightSettings {
        FlightSettings {
            laps: self.laps,
            max_time_s: self.max_time_s,
        }
    }

    /// Whether the policy after update `update` (at `global_step` of `total_steps`) is
    /// evaluated; `last` marks the run's final update.
    pub fn due(&self, update: u64, global_step: u64, total_steps: u64, last: bool) -> bool {
        last || (update.is_multiple_of(self.every)
            && global_step as f64 >= self.start_fraction * total_steps as f64)
    }
}
