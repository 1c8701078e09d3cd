//! Kickstarting in a training run (`[kickstart]` in a train config): trained policies as the
//! teachers of an imitation term on parts of the TWR range, added to PPO's loss
//! ([`rl::kickstart`]).
//!
//! ```toml
//! [kickstart]
//! coef = 10.0    # c of the imitation term
//! fade = 0.05    # the weight falls linearly from 1 to 0 over this much TWR beyond an interval
//! [[kickstart.teacher]]
//! path = "results/distill/teacher-slow-exp26-s1"   # a run folder or policy file
//! twr = [1.6, 1.7]                                  # the TWR interval it teaches
//! [[kickstart.teacher]]
//! train = { twr = [1.6, 1.6] }   # or: train a specialist first, as a stage of this run
//! twr = [1.6, 1.7]
//! ```
//!
//! A row of the rollout whose TWR lies inside a teacher's interval has weight 1, one within
//! `fade` of an interval's end `1 - d / fade` at distance `d`, and every other row 0: PPO alone
//! there. The teachers are read on the deployment forward ([`crate::distill::DeployTeacher`])
//! and must read the run's observations and mean its actions ([`crate::distill::check_compatible`]).

use crate::RacingError;
use std::path::{Path, PathBuf};

use policies::ConditionedPolicy;

use super::config::TrainConfig;
use super::run_folder::RunOptions;
pub use super::sections::{KickstartConfig, KickstartTeacher, TeacherTraining};
use super::select::{read_records, EvalRecord, EVALS_FILE};
use crate::distill::{check_compatible, DeployTeacher};
use crate::run::LoadedPolicy;

impl KickstartConfig {
    /// Loads the teachers (teacher `i` from `paths[i]`: its `path`, or the chosen trained
    /// specialist) and builds the learner's [`rl::Kickstart`] for a run in `env` (observations
    /// `obs_dim` long, actions `action_dim`).
    pub fn build(
        &self,
        env: &quadsim::EnvConfig,
        obs_dim: usize,
        action_dim: usize,
        paths: &[PathBuf],
    ) -> Result<rl::Kickstart, RacingError> {
        self.validate()?;
        let cond_dim = env.conditioning.kind.dim();
        if cond_dim == 0 {
            return Err(RacingError::Config(
                "kickstart: the run has no knob to give its teachers intervals of".into(),
            ));
        }
        let mut parts = Vec::new();
        if paths.len() != self.teacher.len() {
            return Err(RacingError::Config(format!(
                "kickstart: {} teacher paths for {} teachers",
                paths.len(),
                self.teacher.len()
            )));
        }
        for (t, path) in self.teacher.iter().zip(paths) {
            let lp = load_teacher(env, path)?;
            if lp.policy.obs_dim() != obs_dim || lp.policy.action_dim() != action_dim {
                return Err(RacingError::Mismatch(format!(
                    "kickstart teacher {}: {} observations and {} actions, the run {obs_dim} and \
                     {action_dim}",
                    path.display(),
                    lp.policy.obs_dim(),
                    lp.policy.action_dim()
                )));
            }
            let (lo, hi) = (t.twr[0] - self.fade, t.twr[1] + self.fade);
            // a zero-width interval still holds its point
            let hi = if hi > lo {
                hi
            } else {
                lo + f64::EPSILON.max(lo.abs() * 1e-6)
            };
            parts.push((
                lo as f32,
                hi as f32,
                DeployTeacher::new(&lp.policy, cond_dim)?,
            ));
        }
        parts.sort_by(|a, b| a.0.total_cmp(&b.0));
        let switch = rl::KnobSwitch::new(0, cond_dim, obs_dim, action_dim, parts)?;
        let me = self.clone();
        let weight = move |c: &[f32]| me.weight(c[0] as f64) as f32;
        Ok(rl::Kickstart::new(
            Box::new(switch),
            Box::new(weight),
            self.coef as f32,
            Some([-1.0, 1.0]),
        )?)
    }
}

/// A teacher's policy from `path`, refused unless it can teach a run in `env` (the same track,
/// observations and action meaning: [`check_compatible`]).
fn load_teacher(env: &quadsim::EnvConfig, path: &Path) -> Result<LoadedPolicy, RacingError> {
    let lp = LoadedPolicy::load(path)?;
    check_compatible(env, &lp.env, path)?;
    Ok(lp)
}

/// The config of candidate `k` of a trained teacher of run `main` (see [`TeacherTraining`]).
pub fn teacher_config(main: &TrainConfig, t: &TeacherTraining, k: usize) -> TrainConfig {
    let mut c = main.clone();
    c.kickstart = None;
    c.env.conditioning.twr_sample_range = Some(t.twr);
    c.env.conditioning.changes = None;
    c.env.conditioning.edge_probability = 0.0;
    c.total_steps = t.total_steps.unwrap_or(main.total_steps);
    c.seed = main.seed.wrapping_add(1000 * (k as u64 + 1));
    if t.nominal {
        c.env.randomization = Default::default();
        c.env.action_latency_steps = 0;
        c.env.observation_noise = Default::default();
        c.env.model_error = Default::default();
    }
    match c.eval.as_mut() {
        // a teacher flies one knob value: no knob walks (its config then matches a teacher
        // trained before the walks existed, so a finished one is found finished)
        Some(e) => e.knob_walks = 0,
        None => c.eval = Some(Default::default()),
    }
    c
}

/// The folder of candidate `k` of teacher `i` inside run folder `out`.
pub fn teacher_dir(out: &Path, i: usize, k: usize) -> PathBuf {
    out.join("teachers").join(format!("teacher-{i}-c{k}"))
}

/// The first stage of a kickstarted run: trains (or resumes, or finds finished) the
/// candidates of every `train` teacher of `cfg` in `out/teachers/`, all at once, and returns the
/// path of each teacher (its `path`, or the best candidate's folder). `fresh` restarts the
/// candidates from scratch (a run started anew with `--overwrite`). `train` trains one
/// candidate: `train(config, folder, options)` ([`super::run_training`], passed in so that this
/// stage does not depend on the training call that calls it).
pub fn prepare_teachers(
    cfg: &TrainConfig,
    out: &Path,
    fresh: bool,
    train: &(dyn Fn(&TrainConfig, &Path, &RunOptions) -> Result<(), RacingError> + Sync),
) -> Result<Vec<PathBuf>, RacingError> {
    let Some(k) = &cfg.kickstart else {
        return Ok(Vec::new());
    };
    // a committed teacher that cannot teach this run (another track, airframe or observation)
    // is refused now, not after the other teachers have trained for minutes
    for p in k.teacher.iter().filter_map(|t| t.path.as_ref()) {
        load_teacher(&cfg.env, p)?;
    }
    // (teacher index, candidate config, folder) of every candidate to train
    let mut jobs: Vec<(usize, TrainConfig, PathBuf)> = Vec::new();
    for (i, t) in k.teacher.iter().enumerate() {
        if let Some(tr) = &t.train {
            for c in 0..tr.candidates {
                jobs.push((i, teacher_config(cfg, tr, c), teacher_dir(out, i, c)));
            }
        }
    }
    if !jobs.is_empty() {
        let per = (rayon::current_num_threads() / jobs.len()).max(1);
        let results: Vec<Result<(), RacingError>> = std::thread::scope(|scope| {
            let handles: Vec<_> = jobs
                .iter()
                .map(|(_, tc, dir)| {
                    scope.spawn(move || -> Result<(), RacingError> {
                        let pool = rayon::ThreadPoolBuilder::new()
                            .num_threads(per)
                            .build()
                            .map_err(|e| RacingError::Config(format!("a thread pool: {e}")))?;
                        let resume = !fresh && dir.join(rl::CHECKPOINT_FILE).is_file();
                        let opts = RunOptions {
                            resume,
                            progress_bar: false,
                            max_updates: None,
                            overwrite: !resume,
                        };
                        pool.install(|| train(tc, dir, &opts))
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join().unwrap_or_else(|_| {
                        Err(RacingError::Config(
                            "a teacher's training thread panicked".into(),
                        ))
                    })
                })
                .collect()
        });
        for r in results {
            r?;
        }
    }
    let mut paths = Vec::new();
    for (i, t) in k.teacher.iter().enumerate() {
        match (&t.path, &t.train) {
            (Some(p), None) => paths.push(p.clone()),
            (None, Some(tr)) => {
                let mut best: Option<(EvalRecord, PathBuf)> = None;
                for (_, _, dir) in jobs.iter().filter(|j| j.0 == i) {
                    let recs = read_records(&dir.join(EVALS_FILE))?;
                    let Some(b) = recs.into_iter().rfind(|r| r.best) else {
                        continue;
                    };
                    if best.as_ref().is_none_or(|(x, _)| b.beats(x)) {
                        best = Some((b, dir.clone()));
                    }
                }
                let (rec, dir) = best.ok_or_else(|| {
                    RacingError::Config(format!(
                        "kickstart teacher {i}: no candidate was evaluated"
                    ))
                })?;
                eprintln!(
                    "kickstart teacher {i}: the best of {} trained on TWR {:?} is {} ({} of {} \
                     points failed, geometric-mean lap {})",
                    tr.candidates,
                    tr.twr,
                    dir.display(),
                    rec.failed,
                    rec.points,
                    rec.geo_mean_lap_s
                        .map_or("-".into(), |t| format!("{t:.3} s"))
                );
                paths.push(dir);
            }
            _ => {
                return Err(RacingError::Config(
                    "kickstart teacher: give exactly one of `path` and `train`".into(),
                ))
            }
        }
    }
    Ok(paths)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(fade: f64, iv: &[[f64; 2]]) -> KickstartConfig {
        KickstartConfig {
            coef: 1.0,
            fade,
            teacher: iv
                .iter()
                .map(|&twr| KickstartTeacher {
                    path: Some("t".into()),
                    train: None,
                    twr,
                })
                .collect(),
        }
    }

    #[test]
    fn the_weight_is_one_inside_and_fades_linearly_outside() {
        let c = cfg(0.1, &[[1.6, 1.7], [3.0, 3.0]]);
        c.validate().unwrap();
        for (t, w) in [
            (1.6, 1.0),
            (1.65, 1.0),
            (1.7, 1.0),
            (1.75, 0.5),
            (1.8, 0.0),
            (2.5, 0.0),
            (2.95, 0.5),
            (3.0, 1.0),
            (3.02, 0.8),
            (1.55, 0.5),
        ] {
            approx::assert_abs_diff_eq!(c.weight(t), w, epsilon = 1e-9);
        }
        assert_eq!(cfg(0.0, &[[1.6, 1.7]]).weight(1.7001), 0.0);
    }

    #[test]
    fn a_nominal_teacher_drops_the_model_errors_and_keeps_the_flight_stack() {
        // exp35's randomization, plus a fixed latency, noise and model error
        let text = format!(
            "{}\n[env]\naction_latency_steps = 5\nobservation_noise = {{ position = 0.01 }}\n\
             model_error = {{ mass = 1.1 }}\n",
            include_str!("../../configs/experiments/exp35-robust-recipe.toml")
        );
        let main = crate::train::TrainConfig::parse_toml(&text).unwrap();
        assert!(main.env.randomization != Default::default());
        assert!(main.env.observation_noise != Default::default());
        assert!(!main.env.model_error.is_identity());
        let mut t = TeacherTraining {
            twr: [1.6, 1.6],
            candidates: 2,
            total_steps: None,
            nominal: false,
        };
        let as_is = teacher_config(&main, &t, 1);
        assert_eq!(as_is.env.randomization, main.env.randomization);
        assert_eq!(as_is.env.observation_noise, main.env.observation_noise);
        assert_eq!(as_is.env.action_latency_steps, 5);
        t.nominal = true;
        let nominal = teacher_config(&main, &t, 1);
        assert_eq!(nominal.env.randomization, Default::default());
        assert_eq!(nominal.env.observation_noise, Default::default());
        assert_eq!(nominal.env.model_error, Default::default());
        assert_eq!(nominal.env.action_latency_steps, 0);
        assert!(nominal.env.thrust_adaptation.enabled);
        assert_eq!(nominal.env.thrust_adaptation, main.env.thrust_adaptation);
        assert_eq!(nominal.seed, main.seed + 2000);
        assert_eq!(nominal.env.conditioning.twr_sample_range, Some([1.6, 1.6]));
    }

    #[test]
    fn overlapping_or_bad_intervals_are_refused() {
        assert!(cfg(0.1, &[[1.6, 1.7], [1.85, 2.0]]).validate().is_err());
        cfg(0.05, &[[1.6, 1.7], [1.85, 2.0]]).validate().unwrap();
        assert!(cfg(0.1, &[[1.7, 1.6]]).validate().is_err());
        assert!(cfg(-0.1, &[[1.6, 1.7]]).validate().is_err());
        assert!(cfg(0.1, &[]).validate().is_err());
        let mut c = cfg(0.1, &[[1.6, 1.7]]);
        c.coef = f64::NAN;
        assert!(c.validate().is_err());
    }
}
