//! What the campaign records of a run: its status, the machines that trained it, its
//! wall-clock, and the `summary.json` of a finished run.

use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

/// What a run is for.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Conditioned on TWR, evaluated on the grid.
    Conditioned,
    /// A fixed-TWR reference, evaluated at its own TWR.
    Reference {
        /// Its TWR.
        twr: f64,
    },
}

/// Name of a finished run's summary.
pub const SUMMARY_FILE: &str = "summary.json";
/// Wall-clock seconds of the training calls so far, kept in the run folder.
pub(super) const WALL_FILE: &str = "campaign_wall_s.txt";
/// The machines that trained the run ([`machine_line`]), one per line, each once, kept in the
/// run folder.
pub(super) const MACHINES_FILE: &str = "campaign_machines.txt";

/// This machine in one line, for telling apart wall-clocks (and `gemm`'s cache-dependent
/// blocking) of runs trained on different hardware: the CPU model (`/proc/cpuinfo` on Linux,
/// else "unknown CPU"), the widest vector level the kernels use ([`policies::simd::detect`]),
/// whether AMX-BF16 is there, and the threads a training call gets.
pub fn machine_line() -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.split_whitespace().collect::<Vec<_>>().join(" "))
        })
        .filter(|m| !m.is_empty())
        .unwrap_or_else(|| "unknown CPU".into());
    format!(
        "{model}; vectors {:?}; amx-bf16 {}; {} threads",
        policies::simd::detect(),
        if policies::amx::available() {
            "yes"
        } else {
            "no"
        },
        rayon::current_num_threads()
    )
}

/// Adds [`machine_line`] to `dir`'s machines file unless it is there already.
pub(super) fn record_machine(dir: &Path) -> Result<()> {
    let mut known = read_machines(dir);
    let me = machine_line();
    if !known.contains(&me) {
        known.push(me);
        policies::write_atomic(
            dir.join(MACHINES_FILE),
            (known.join("\n") + "\n").as_bytes(),
        )?;
    }
    Ok(())
}

pub(super) fn read_machines(dir: &Path) -> Vec<String> {
    std::fs::read_to_string(dir.join(MACHINES_FILE))
        .map(|t| {
            t.lines()
                .map(str::trim)
                .filter(|l| !l.is_empty())
                .map(String::from)
                .collect()
        })
        .unwrap_or_default()
}

/// Where a run stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RunStatus {
    /// Results folder complete.
    Done,
    /// Trained to the end, not yet evaluated.
    Trained,
    /// A checkpoint: training resumes.
    Partial,
    /// Nothing yet.
    Missing,
    /// Trained or finished with a config that is no longer the manifest's (an edited
    /// manifest or recipe): neither finalized nor reported until its folder is removed.
    Stale,
}

impl std::fmt::Display for RunStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Done => "done",
            Self::Trained => "trained",
            Self::Partial => "partial",
            Self::Missing => "missing",
            Self::Stale => "stale",
        })
    }
}

/// A finished run's `summary.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    /// Study.
    pub study: String,
    /// Run name.
    pub name: String,
    /// Architecture.
    pub architecture: String,
    /// Policy width.
    pub hidden: usize,
    /// Value width.
    pub value_hidden: usize,
    /// Seed.
    pub seed: u64,
    /// Conditioned or reference.
    pub role: Role,
    /// Environment steps trained.
    pub steps: u64,
    /// Wall-clock seconds of the training calls that finished, a kickstarted run's teacher
    /// stage included (a call killed part-way is not counted; see `train_time_s`). Before
    /// session 28 a kickstarted run counted its PPO stage only; its three film*-c runs of
    /// `splits-twr-recipe` were corrected by hand from the campaign's log.
    pub wall_s: f64,
    /// Rollout plus learning seconds of every update (`rollout_s + update_s` summed over
    /// `metrics.jsonl`, which holds each update once however often the run was resumed).
    #[serde(default)]
    pub train_time_s: f64,
    /// `git rev-parse HEAD` of the tree that finalized it ("unknown" outside git).
    pub commit: String,
    /// The command that finalized it.
    pub command: String,
    /// The machines its training calls ran on ([`machine_line`], each once, in order of first
    /// use). Empty for runs finalized before this was recorded, and it misses any call made by
    /// a build that did not record it.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub machines: Vec<String>,
}

pub(super) fn git_commit() -> String {
    std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|| "unknown".into())
}

/// Sum of `rollout_s + update_s` over the run's `metrics.jsonl`.
pub(super) fn train_time(dir: &Path) -> Result<f64> {
    let p = dir.join("metrics.jsonl");
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    let mut t = 0.0;
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("{} line {}", p.display(), i + 1))?;
        for k in ["rollout_s", "update_s"] {
            t += v.get(k).and_then(|x| x.as_f64()).unwrap_or(0.0);
        }
    }
    Ok(t)
}

pub(super) fn read_wall(dir: &Path) -> f64 {
    std::fs::read_to_string(dir.join(WALL_FILE))
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(0.0)
}

/// The error of [`train_and_finalize`](super::train_and_finalize) for a [`RunStatus::Stale`] run.
#[derive(Debug)]
pub struct StaleRun {
    /// `study/name`.
    pub id: String,
    /// [`Manifest::drift`](super::Manifest::drift).
    pub why: String,
}

impl std::fmt::Display for StaleRun {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} is stale: {}; remove that folder to train it again with the manifest's config",
            self.id, self.why
        )
    }
}

impl std::error::Error for StaleRun {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn machines_are_recorded_once_each_in_order() {
        let d = tempfile::tempdir().unwrap();
        assert!(read_machines(d.path()).is_empty());
        std::fs::write(d.path().join(MACHINES_FILE), "other box; 8 threads\n\n").unwrap();
        record_machine(d.path()).unwrap();
        record_machine(d.path()).unwrap();
        let me = machine_line();
        assert!(!me.contains('\n') && me.contains("threads"), "{me}");
        assert_eq!(
            read_machines(d.path()),
            ["other box; 8 threads".to_string(), me]
        );
    }
}
