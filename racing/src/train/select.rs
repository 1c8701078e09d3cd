//! Evaluation during training, and the choice of the policy a run writes.
//!
//! PPO's last update is not its best policy: on the racing task a standing start at the top of
//! the TWR range comes and goes between checkpoints half a million steps apart (RESULTS.md
//! exp7, exp20). With [`TrainConfig::eval`] set, the run flies its deterministic policy every
//! [`EvalDuringTraining::every`] updates over the conditioning grid (both ends of every range
//! the episodes draw from included), from [`EvalDuringTraining::start_fraction`] of the run on and after its last
//! update, exactly as `eval` flies a finished policy ([`crate::eval::eval_point`]), and keeps
//! the best policy by
//!
//! 1. the number of grid points that did not race (crash or timeout), plus the knob walks
//!    that crashed where [`EvalDuringTraining::knob_walks`] are flown too, fewer first, then
//! 2. the geometric mean of the mean lap times over the grid, `exp(mean_i ln T_i)`, smaller
//!    first: every point weighs by its relative lap time, as the tables against the references
//!    do, so the slow end does not outweigh the fast one.
//!
//! Ties keep the earlier policy. The files in the run folder:
//!
//! | file | what |
//! |---|---|
//! | `evals.jsonl` | one [`EvalRecord`] per evaluation (trimmed with `metrics.jsonl` on resume) |
//! | `policy-best.safetensors` | the best policy so far, while the run trains |
//! | `policy.safetensors` | at the end: the best policy (the one `eval`, `fly` and `campaign` read) |
//! | `policy-last.safetensors` | at the end: the policy of the last update |
//!
//! Like the checkpoints, the choice survives a resume: the records up to the checkpoint's update
//! are read back and the updates after it are evaluated again (a resumed run repeats them bit
//! for bit, so it makes the same choice as an uninterrupted one).

use crate::RacingError;
use std::path::{Path, PathBuf};
use std::time::Instant;

use policies::{write_atomic, Policy};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::config::TrainConfig;
use super::run_folder::trim_metrics;
pub use super::sections::EvalDuringTraining;

use crate::eval::{eval_point, grid_from, linspace, FlightSummary};
use crate::knob_walk::{fly_walk, KnobWalk};
use crate::run::LoadedPolicy;

/// File of the evaluation records inside a run folder.
pub const EVALS_FILE: &str = "evals.jsonl";
/// The best policy so far while a run with evaluation trains.
pub const BEST_POLICY_FILE: &str = "policy-best.safetensors";
/// The policy of a run's last update, kept beside the chosen one.
pub const LAST_POLICY_FILE: &str = "policy-last.safetensors";
/// Where the policy under evaluation is written (and read back, as `eval` reads a policy).
const CANDIDATE_FILE: &str = "policy-candidate.safetensors";

/// One evaluation during training (a line of `evals.jsonl`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalRecord {
    /// The update after which the policy was flown.
    pub update: u64,
    /// Environment steps by then.
    pub global_step: u64,
    /// Grid points flown.
    pub points: usize,
    /// Points that crashed or timed out.
    pub failed: usize,
    /// Knob walks flown (0 when none are configured).
    #[serde(default)]
    pub walks: usize,
    /// Knob walks that crashed.
    #[serde(default)]
    pub walks_crashed: usize,
    /// Geometric mean of the mean lap times over the points that raced, s (`None` if none did).
    pub geo_mean_lap_s: Option<f64>,
    /// Mean lap time per point, s, grid order (`None` where it failed).
    pub lap_times_s: Vec<Option<f64>>,
    /// Whether this policy became the best so far.
    pub best: bool,
    /// Wall-clock of this evaluation, s.
    pub wall_s: f64,
}

impl EvalRecord {
    /// Builds the record of one evaluation from its flights.
    pub fn from_flights(update: u64, global_step: u64, flights: &[FlightSummary]) -> Self {
        let lap_times_s: Vec<Option<f64>> = flights
            .iter()
            .map(|f| {
                let raced = !f.crashed && !f.timed_out && f.mean_lap_time.is_finite();
                raced.then_some(f.mean_lap_time)
            })
            .collect();
        let raced: Vec<f64> = lap_times_s.iter().flatten().copied().collect();
        let geo_mean_lap_s = (!raced.is_empty())
            .then(|| (raced.iter().map(|t| t.ln()).sum::<f64>() / raced.len() as f64).exp());
        Self {
            update,
            global_step,
            points: flights.len(),
            failed: lap_times_s.iter().filter(|t| t.is_none()).count(),
            walks: 0,
            walks_crashed: 0,
            geo_mean_lap_s,
            lap_times_s,
            best: false,
            wall_s: 0.0,
        }
    }

    /// Failed grid points plus crashed knob walks.
    pub fn failures(&self) -> usize {
        self.failed + self.walks_crashed
    }

    /// Whether this evaluation beats `other`: fewer failures ([`Self::failures`]), then a
    /// smaller geometric mean lap time. Equal records do not beat each other.
    pub fn beats(&self, other: &EvalRecord) -> bool {
        if self.failures() != other.failures() {
            return self.failures() < other.failures();
        }
        match (self.geo_mean_lap_s, other.geo_mean_lap_s) {
            (Some(a), Some(b)) => a < b,
            (Some(_), None) => true,
            _ => false,
        }
    }
}

/// Evaluation during a run: the settings, the grid, the best record so far, and the folder.
pub struct Selector {
    cfg: EvalDuringTraining,
    grid: Vec<Vec<f32>>,
    /// The seeds of the knob walks flown beside the grid (none where the knob is not TWR or
    /// the episodes draw one TWR only).
    walk_seeds: Vec<u64>,
    dir: PathBuf,
    best: Option<EvalRecord>,
    total_steps: u64,
    /// Seconds spent evaluating in this call.
    pub wall_s: f64,
}

impl Selector {
    /// The selector of run `train` in folder `dir`. On resume (`resume_update = Some(u)`) the
    /// records of `evals.jsonl` after update `u` are dropped and the best of the rest is the
    /// best so far; a fresh run starts a fresh log and forgets an old best policy.
    pub fn new(
        train: &TrainConfig,
        cfg: &EvalDuringTraining,
        dir: &Path,
        resume_update: Option<u64>,
    ) -> Result<Self, RacingError> {
        cfg.validate()?;
        let c = &train.env.conditioning;
        let [tl, th] = c.twr_draw_range();
        let walks_fly = matches!(
            c.kind,
            quadsim::ConditioningKind::Twr | quadsim::ConditioningKind::TwrView
        ) && tl < th
            && train.policy_sees_conditioning();
        let walk_seeds: Vec<u64> = if walks_fly {
            (0..cfg.knob_walks).map(|k| cfg.walk_seed + k).collect()
        } else {
            Vec::new()
        };
        let grid = match train.env.conditioning.sampling {
            // a fixed-TWR reference is flown at its own point only
            quadsim::ConditioningSampling::Fixed { twr, .. }
                if !train.policy_sees_conditioning() =>
            {
                vec![vec![twr as f32]]
            }
            _ => {
                // over the range the episodes draw from (a stage trained on part of the range
                // is judged there), ends included
                let [vl, vh] = c.view_draw_range_deg();
                let twr = if tl == th {
                    vec![tl]
                } else {
                    linspace(tl, th, cfg.twr_points)
                };
                let view = if vl == vh {
                    vec![vl]
                } else {
                    linspace(vl, vh, cfg.view_points)
                };
                grid_from(&train.env, &twr, &view)
            }
        };
        let path = dir.join(EVALS_FILE);
        let mut best: Option<EvalRecord> = None;
        match resume_update {
            Some(u) => {
                trim_metrics(&path, u)?;
                for r in read_records(&path)? {
                    if best.as_ref().is_none_or(|b| r.beats(b)) {
                        best = Some(r);
                    }
                }
            }
            None => {
                for name in [EVALS_FILE, BEST_POLICY_FILE, CANDIDATE_FILE] {
                    let p = dir.join(name);
                    if p.is_file() {
                        std::fs::remove_file(&p).map_err(|e| RacingError::io(&p, e))?;
                    }
                }
            }
        }
        Ok(Self {
            cfg: cfg.clone(),
            grid,
            walk_seeds,
            dir: dir.to_path_buf(),
            best,
            total_steps: train.total_steps,
            wall_s: 0.0,
        })
    }

    /// The grid of raw conditioning vectors the policy is flown on.
    pub fn grid(&self) -> &[Vec<f32>] {
        &self.grid
    }

    /// The best record so far.
    pub fn best(&self) -> Option<&EvalRecord> {
        self.best.as_ref()
    }

    /// Evaluates `policy` (after update `update`, at `global_step`) if it is due, appends the
    /// record and keeps the policy as `policy-best.safetensors` if it is the best so far.
    /// Returns the record when an evaluation ran.
    pub fn after_update(
        &mut self,
        policy: &Policy,
        update: u64,
        global_step: u64,
    ) -> Result<Option<EvalRecord>, RacingError> {
        let last = global_step >= self.total_steps;
        if !self.cfg.due(update, global_step, self.total_steps, last) {
            return Ok(None);
        }
        let t0 = Instant::now();
        let candidate = self.dir.join(CANDIDATE_FILE);
        policy.save(&candidate)?;
        // read back as `eval` reads a policy: the file and the env.toml beside it
        let lp = LoadedPolicy::load(&candidate)?;
        let settings = self.cfg.flight_settings();
        let flights = self
            .grid
            .par_iter()
            .map(|c| eval_point(&lp.env, c, &mut lp.actor(), &settings))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| RacingError::Config(format!("evaluation after update {update}: {e}")))?;
        let mut rec = EvalRecord::from_flights(update, global_step, &flights);
        if !self.walk_seeds.is_empty() {
            let walk = KnobWalk {
                max_step: self.cfg.walk_step,
                ..KnobWalk::default()
            };
            let crashed = self
                .walk_seeds
                .par_iter()
                .map(|&s| fly_walk(&lp.env, &mut lp.actor(), s, &walk).map(|o| o.crashed))
                .collect::<Result<Vec<_>, _>>()?;
            rec.walks = crashed.len();
            rec.walks_crashed = crashed.iter().filter(|c| **c).count();
        }
        rec.best = self.best.as_ref().is_none_or(|b| rec.beats(b));
        if rec.best {
            let best = self.dir.join(BEST_POLICY_FILE);
            std::fs::rename(&candidate, &best).map_err(|e| RacingError::io(&best, e))?;
            self.best = Some(rec.clone());
        } else {
            std::fs::remove_file(&candidate).map_err(|e| RacingError::io(&candidate, e))?;
        }
        rec.wall_s = t0.elapsed().as_secs_f64();
        append_record(&self.dir.join(EVALS_FILE), &rec)?;
        self.wall_s += rec.wall_s;
        Ok(Some(rec))
    }

    /// At the end of the run: the last policy goes to `policy-last.safetensors` and the best to
    /// `policy.safetensors`. Returns the path of the chosen policy.
    pub fn finish(&self, last: &Policy) -> Result<PathBuf, RacingError> {
        last.save(self.dir.join(LAST_POLICY_FILE))?;
        let best = self.dir.join(BEST_POLICY_FILE);
        let chosen = self.dir.join("policy.safetensors");
        if best.is_file() {
            let bytes = std::fs::read(&best).map_err(|e| RacingError::io(&best, e))?;
            write_atomic(&chosen, &bytes)?;
        } else {
            last.save(&chosen)?;
        }
        Ok(chosen)
    }
}

/// The records of an `evals.jsonl` (none if there is no file; a torn last line is skipped).
pub fn read_records(path: &Path) -> Result<Vec<EvalRecord>, RacingError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(RacingError::io(path, e)),
    };
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str::<EvalRecord>(l).ok())
        .collect())
}

fn append_record(path: &Path, rec: &EvalRecord) -> Result<(), RacingError> {
    use std::io::Write;
    let line = serde_json::to_string(rec).map_err(|e| RacingError::Config(e.to_string()))?;
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| RacingError::io(path, e))?;
    writeln!(f, "{line}").map_err(|e| RacingError::io(path, e))
}
