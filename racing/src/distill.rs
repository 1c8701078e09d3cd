//! The glue of the `distill` binary: trained run folders as [`rl::Teacher`]s, each answering
//! its own interval of the knob, checked against the student before anything runs.

use std::path::{Path, PathBuf};

use policies::{ConditionedPolicy, DeployPolicy};
use quadsim::EnvConfig;
use rl::{KnobSwitch, RlError, Teacher};

use crate::run::LoadedPolicy;
use crate::RacingError;

/// A teacher given on the command line: `PATH@LO,HI` (a run folder or policy file, and the
/// interval `[LO, HI)` of the first conditioning component it answers).
#[derive(Clone, Debug, PartialEq)]
pub struct TeacherSpec {
    /// The run folder or policy file.
    pub path: PathBuf,
    /// Lower end of its interval (inclusive).
    pub lo: f64,
    /// Upper end (exclusive, except for the interval that ends the range).
    pub hi: f64,
}

impl std::str::FromStr for TeacherSpec {
    type Err = RacingError;

    fn from_str(s: &str) -> Result<Self, RacingError> {
        let (path, range) = s.rsplit_once('@').ok_or_else(|| {
            RacingError::Input(format!(
                "teacher `{s}`: expected PATH@LO,HI (e.g. runs/slow@1.6,1.72)"
            ))
        })?;
        let [lo, hi] = crate::parse::parse_range(range)
            .map_err(|e| RacingError::Input(format!("teacher `{s}`: {e}")))?;
        if path.is_empty() {
            return Err(RacingError::Input(format!(
                "teacher `{s}`: the path is empty"
            )));
        }
        Ok(Self {
            path: PathBuf::from(path),
            lo,
            hi,
        })
    }
}

/// Errors unless the intervals, sorted, cover `[lo, hi]` without gaps or overlaps, and each
/// of them meets `[lo, hi]` (a teacher no episode can reach is a mistake: most often a
/// student whose `env.toml` draws the knob from a narrower `twr_sample_range` than the
/// teachers were given for).
pub fn check_coverage(specs: &[TeacherSpec], range: [f64; 2]) -> Result<(), RacingError> {
    let mut parts: Vec<(f64, f64)> = specs.iter().map(|s| (s.lo, s.hi)).collect();
    parts.sort_by(|a, b| a.0.total_cmp(&b.0));
    let Some(first) = parts.first() else {
        return Err(RacingError::Mismatch("give one --teacher at least".into()));
    };
    let tol = 1e-9 * (range[1] - range[0]).abs().max(1.0);
    if let Some(out) = parts
        .iter()
        .find(|p| p.1 <= range[0] + tol || p.0 > range[1] - tol)
    {
        return Err(RacingError::Mismatch(format!(
            "the teacher of [{}, {}) is never asked: the episodes draw the knob from [{}, {}] \
             (the student's env.toml `conditioning.twr_sample_range`, or --twr-sample-range)",
            out.0, out.1, range[0], range[1]
        )));
    }
    if first.0 > range[0] + tol {
        return Err(RacingError::Mismatch(format!(
            "no teacher covers [{}, {}) of the range [{}, {}]",
            range[0], first.0, range[0], range[1]
        )));
    }
    for w in parts.windows(2) {
        if (w[1].0 - w[0].1).abs() > tol {
            let what = if w[1].0 > w[0].1 {
                "a gap"
            } else {
                "an overlap"
            };
            return Err(RacingError::Mismatch(format!(
                "the teachers' intervals leave {what} between {} and {}",
                w[0].1, w[1].0
            )));
        }
    }
    let last = parts[parts.len() - 1];
    if last.1 < range[1] - tol {
        return Err(RacingError::Mismatch(format!(
            "no teacher covers ({}, {}] of the range [{}, {}]",
            last.1, range[1], range[0], range[1]
        )));
    }
    Ok(())
}

/// Errors unless a teacher trained in `teacher` reads the observations and means the actions
/// the student's env `student` gives and takes: the same observation layout, thrust mode,
/// thrust adaptation and policy rate.
pub fn check_compatible(
    student: &EnvConfig,
    teacher: &EnvConfig,
    path: &Path,
) -> Result<(), RacingError> {
    if student.observation != teacher.observation {
        return Err(RacingError::Mismatch(format!(
            "teacher {}: its observation layout differs from the student's ({:?} against {:?})",
            path.display(),
            teacher.observation,
            student.observation
        )));
    }
    if student.thrust_limit != teacher.thrust_limit {
        return Err(RacingError::Mismatch(format!(
            "teacher {}: its thrust action means something else (thrust_limit {:?} against the \
             student's {:?})",
            path.display(),
            teacher.thrust_limit,
            student.thrust_limit
        )));
    }
    // compared as the run folders record them: a config that leaves the action's thrust scale
    // or the adaptation's reference drag to the airframe means what a recorded one says
    let (s, t) = (student.recorded_for_policy(), teacher.recorded_for_policy());
    if s.thrust_action_max != t.thrust_action_max {
        return Err(RacingError::Mismatch(format!(
            "teacher {}: a thrust action of +1 asks it for {:?} m/s^2, the student {:?} \
             (thrust_action_max), so its actions meant something else",
            path.display(),
            t.thrust_action_max,
            s.thrust_action_max
        )));
    }
    if s.thrust_adaptation != t.thrust_adaptation {
        return Err(RacingError::Mismatch(format!(
            "teacher {}: it flew with another thrust adaptation in the flight stack ({:?} \
             against the student's {:?}), so its actions meant something else",
            path.display(),
            t.thrust_adaptation,
            s.thrust_adaptation
        )));
    }
    // a teacher teaches the line of the track it learned: on another track its actions lead
    // into frames (a recipe config with a Split-S teacher flown with `--track square` would
    // otherwise train toward Split-S's line without a word)
    let (s_track, t_track) = (student.track.load()?, teacher.track.load()?);
    if s_track.gates != t_track.gates || s_track.start != t_track.start {
        return Err(RacingError::Mismatch(format!(
            "teacher {}: it was trained on track `{}`, the student flies `{}`; give a teacher \
             trained on the student's track",
            path.display(),
            t_track.name,
            s_track.name
        )));
    }
    if student.policy_rate_hz != teacher.policy_rate_hz {
        return Err(RacingError::Mismatch(format!(
            "teacher {}: it acts at {} Hz, the student at {} Hz",
            path.display(),
            teacher.policy_rate_hz,
            student.policy_rate_hz
        )));
    }
    Ok(())
}

/// A trained policy on the dependency-free inference path as a teacher (its mean action).
pub struct DeployTeacher {
    policy: DeployPolicy,
    /// Conditioning components the policy reads (0 for `fixed`).
    cond_dim: usize,
    /// Conditioning components of the env's rows.
    env_cond_dim: usize,
    cond_row: Vec<f32>,
}

impl DeployTeacher {
    /// The teacher for `policy` in an env whose conditioning rows are `env_cond_dim` long.
    pub fn new(policy: &policies::Policy, env_cond_dim: usize) -> Result<Self, RacingError> {
        let cond_dim = policy.cond_dim();
        if cond_dim > env_cond_dim {
            return Err(RacingError::Mismatch(format!(
                "a teacher reads {cond_dim} conditioning values, the env gives {env_cond_dim}"
            )));
        }
        Ok(Self {
            policy: DeployPolicy::from_policy(policy)?,
            cond_dim,
            env_cond_dim,
            cond_row: vec![0.0; cond_dim],
        })
    }
}

impl Teacher for DeployTeacher {
    fn act_batch(&mut self, obs: &[f32], cond: &[f32], actions: &mut [f32]) -> Result<(), RlError> {
        let (o, a) = (self.policy.obs_dim(), self.policy.action_dim());
        let rows = actions.len() / a.max(1);
        if obs.len() != rows * o || cond.len() != rows * self.env_cond_dim {
            return Err(RlError::ShapeMismatch(format!(
                "teacher: {} observations and {} conditioning values for {rows} rows",
                obs.len(),
                cond.len()
            )));
        }
        for r in 0..rows {
            let c = &cond[r * self.env_cond_dim..(r + 1) * self.env_cond_dim];
            self.cond_row.copy_from_slice(&c[..self.cond_dim]);
            self.policy.act(
                &obs[r * o..(r + 1) * o],
                &self.cond_row,
                &mut actions[r * a..(r + 1) * a],
            )?;
        }
        Ok(())
    }
}

/// Loads the teachers, checks them against the student's env and the knob range the env
/// draws from, and joins them into one [`KnobSwitch`] on the first conditioning component.
pub fn load_teachers(
    specs: &[TeacherSpec],
    student_env: &EnvConfig,
    draw_range: [f64; 2],
    obs_dim: usize,
    action_dim: usize,
) -> Result<KnobSwitch<DeployTeacher>, RacingError> {
    check_coverage(specs, draw_range)?;
    let env_cond_dim = student_env.conditioning.kind.dim();
    let mut parts = Vec::with_capacity(specs.len());
    for s in specs {
        let t = LoadedPolicy::load(&s.path)?;
        check_compatible(student_env, &t.env, &s.path)?;
        if t.policy.obs_dim() != obs_dim || t.policy.action_dim() != action_dim {
            return Err(RacingError::Mismatch(format!(
                "teacher {}: {} observations and {} actions, the student {obs_dim} and {action_dim}",
                s.path.display(),
                t.policy.obs_dim(),
                t.policy.action_dim()
            )));
        }
        parts.push((
            s.lo as f32,
            s.hi as f32,
            DeployTeacher::new(&t.policy, env_cond_dim)?,
        ));
    }
    Ok(KnobSwitch::new(
        0,
        env_cond_dim,
        obs_dim,
        action_dim,
        parts,
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(lo: f64, hi: f64) -> TeacherSpec {
        TeacherSpec {
            path: "t".into(),
            lo,
            hi,
        }
    }

    #[test]
    fn teacher_specs_parse_and_bad_ones_say_why() {
        let t: TeacherSpec = "runs/a@b/x@1.6,1.72".parse().unwrap();
        assert_eq!(t.path, PathBuf::from("runs/a@b/x"));
        assert_eq!((t.lo, t.hi), (1.6, 1.72));
        assert!("runs/x"
            .parse::<TeacherSpec>()
            .unwrap_err()
            .to_string()
            .contains("PATH@LO,HI"));
        assert!("@1,2"
            .parse::<TeacherSpec>()
            .unwrap_err()
            .to_string()
            .contains("empty"));
        assert!("runs/x@2,1".parse::<TeacherSpec>().is_err());
    }

    #[test]
    fn coverage_finds_gaps_overlaps_and_open_ends() {
        let r = [1.6, 4.5];
        check_coverage(&[spec(1.72, 4.5), spec(1.6, 1.72)], r).unwrap();
        assert!(check_coverage(&[spec(1.6, 1.7), spec(1.72, 4.5)], r)
            .unwrap_err()
            .to_string()
            .contains("a gap"));
        assert!(check_coverage(&[spec(1.6, 1.8), spec(1.72, 4.5)], r)
            .unwrap_err()
            .to_string()
            .contains("an overlap"));
        assert!(check_coverage(&[spec(1.7, 4.5)], r)
            .unwrap_err()
            .to_string()
            .contains("[1.6, 1.7)"));
        assert!(check_coverage(&[spec(1.6, 4.0)], r)
            .unwrap_err()
            .to_string()
            .contains("(4, 4.5]"));
        assert!(check_coverage(&[], r).is_err());
        check_coverage(&[spec(1.0, 5.0)], r).unwrap();
        // A teacher beyond the range the episodes draw from would never be asked.
        let e = check_coverage(
            &[spec(1.6, 1.9), spec(1.9, 3.0), spec(3.0, 4.5)],
            [1.6, 2.0],
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("[3, 4.5) is never asked") && e.contains("[1.6, 2]"),
            "{e}"
        );
        assert!(check_coverage(&[spec(1.0, 1.6), spec(1.6, 4.5)], r)
            .unwrap_err()
            .to_string()
            .contains("[1, 1.6) is never asked"));
    }

    #[test]
    fn an_observation_layout_that_differs_is_refused() {
        let a = EnvConfig::default();
        let mut b = a.clone();
        check_compatible(&a, &b, Path::new("t")).unwrap();
        b.observation.history = a.observation.history + 1;
        assert!(check_compatible(&a, &b, Path::new("t"))
            .unwrap_err()
            .to_string()
            .contains("observation layout"));
        let mut c = a.clone();
        c.policy_rate_hz *= 2.0;
        assert!(check_compatible(&a, &c, Path::new("t"))
            .unwrap_err()
            .to_string()
            .contains("Hz"));
        let mut d = a.clone();
        d.thrust_adaptation.enabled = !a.thrust_adaptation.enabled;
        assert!(check_compatible(&a, &d, Path::new("t"))
            .unwrap_err()
            .to_string()
            .contains("thrust adaptation"));
        let mut e = a.clone();
        e.track = quadsim::config::TrackSource::Builtin(quadsim::BuiltinTrack::Square);
        let err = check_compatible(&a, &e, Path::new("t"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("track `square`"), "{err}");
        // the same gates given inline are the same track
        let mut f = a.clone();
        f.track = quadsim::config::TrackSource::Inline(a.track.load().unwrap());
        check_compatible(&a, &f, Path::new("t")).unwrap();
    }

    /// A teacher's run folder records its action scale and reference drag
    /// (`EnvConfig::recorded_for_policy`); a student config that leaves them to the same
    /// airframe means the same, and is not refused for it (a kickstart with the thrust
    /// adaptation on was, session 25). Another recorded scale or drag is refused.
    #[test]
    fn recorded_and_unrecorded_figures_of_the_same_airframe_are_compatible() {
        let mut student = EnvConfig::default();
        student.thrust_adaptation.enabled = true;
        let teacher = student.recorded_for_policy();
        assert_ne!(teacher, student);
        check_compatible(&student, &teacher, Path::new("t")).unwrap();
        check_compatible(&teacher, &student, Path::new("t")).unwrap();
        let mut other_scale = teacher.clone();
        other_scale.thrust_action_max = Some(40.0);
        assert!(check_compatible(&student, &other_scale, Path::new("t"))
            .unwrap_err()
            .to_string()
            .contains("thrust_action_max"));
        let mut other_drag = teacher.clone();
        other_drag.thrust_adaptation.reference_residual = Some(quadsim::ResidualCoeffs::zero());
        assert!(check_compatible(&student, &other_drag, Path::new("t"))
            .unwrap_err()
            .to_string()
            .contains("thrust adaptation"));
    }
}
