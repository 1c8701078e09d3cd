//! Training a run of the manifest (resuming its checkpoint) and finalizing it: evaluating it
//! into its committed results folder, written under a temporary name and renamed.

use anyhow::{bail, Context, Result};
use rayon::prelude::*;

use racing::eval::{csv_row, eval_point, linspace, FlightSettings, CSV_HEADER};
use racing::run::LoadedPolicy;
use racing::train::{run_training, RunOptions};

use super::manifest::{drift_in, Manifest, PlannedRun};
use super::status::{
    git_commit, read_machines, read_wall, record_machine, train_time, Role, RunStatus, RunSummary,
    StaleRun, SUMMARY_FILE, WALL_FILE,
};

/// Trains `r` (resuming a checkpoint) if it is not trained yet, then evaluates it into its
/// results folder. `command` is recorded in `summary.json`. Returns false when training
/// stopped early (`max_updates`) and the run is not finished.
pub fn train_and_finalize(
    m: &Manifest,
    r: &PlannedRun,
    settings: &FlightSettings,
    opts: &RunOptions,
    command: &str,
) -> Result<bool> {
    let dir = m.run_dir(r);
    match m.status(r) {
        RunStatus::Done => return Ok(true),
        RunStatus::Stale => bail!(StaleRun {
            id: r.id(),
            why: m.drift(r).unwrap_or_default(),
        }),
        RunStatus::Missing | RunStatus::Partial => {
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            record_machine(&dir)?;
            let o = RunOptions {
                resume: dir.join(rl::CHECKPOINT_FILE).exists(),
                ..opts.clone()
            };
            // the whole call: a kickstarted recipe's teacher stage as well as its PPO stage
            // (`res.summary.wall_s` is the PPO stage's alone)
            let t0 = std::time::Instant::now();
            let res = run_training(&r.config, &dir, &o)
                .with_context(|| format!("training {}", r.id()))?;
            let wall = read_wall(&dir) + t0.elapsed().as_secs_f64();
            policies::write_atomic(dir.join(WALL_FILE), format!("{wall:.4}\n").as_bytes())?;
            if res.policy_path.is_none() {
                return Ok(false);
            }
        }
        RunStatus::Trained => {}
    }
    finalize(m, r, settings, command)?;
    Ok(true)
}

/// Evaluates a trained run and writes its results folder (under a temporary name, renamed at
/// the end).
pub fn finalize(
    m: &Manifest,
    r: &PlannedRun,
    settings: &FlightSettings,
    command: &str,
) -> Result<()> {
    let dir = m.run_dir(r);
    if let Some(why) = drift_in(r, &dir) {
        bail!(StaleRun {
            id: r.id(),
            why: format!("{}: {why}", dir.join("train.toml").display()),
        });
    }
    let lp = LoadedPolicy::load(&dir).with_context(|| format!("loading {}", dir.display()))?;
    lp.expect_architecture(r.config.architecture)?;
    let points: Vec<f64> = match r.role {
        Role::Conditioned => {
            let [lo, hi] = lp.env.conditioning.twr_range;
            linspace(lo, hi, m.eval_points)
        }
        Role::Reference { twr } => vec![twr],
    };
    let flights = points
        .par_iter()
        .map(|&t| eval_point(&lp.env, &[t as f32], &mut lp.actor(), settings))
        .collect::<Result<Vec<_>, _>>()?;
    let mut csv = format!("{CSV_HEADER}\n");
    for f in &flights {
        csv.push_str(&csv_row(&r.name, f));
        csv.push('\n');
    }
    let c = &r.config;
    let summary = RunSummary {
        study: r.study.clone(),
        name: r.name.clone(),
        architecture: c.architecture.to_string(),
        hidden: c.hidden,
        value_hidden: c.value_hidden,
        seed: c.seed,
        role: r.role,
        steps: c.total_steps,
        wall_s: read_wall(&dir),
        train_time_s: train_time(&dir)?,
        commit: git_commit(),
        command: command.to_string(),
        machines: read_machines(&dir),
    };
    let out = m.result_dir(r);
    let parent = out.parent().expect("results folder has a parent");
    std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    let tmp = parent.join(format!(".{}.tmp.{}", r.name, std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    std::fs::create_dir_all(&tmp)?;
    for f in ["policy.safetensors", "env.toml", "train.toml"] {
        std::fs::copy(dir.join(f), tmp.join(f))
            .with_context(|| format!("copying {} of {}", f, dir.display()))?;
    }
    std::fs::write(tmp.join("eval.csv"), csv)?;
    std::fs::write(
        tmp.join(SUMMARY_FILE),
        serde_json::to_string_pretty(&summary)? + "\n",
    )?;
    if out.exists() {
        // a results folder without summary.json is a leftover; replace it
        std::fs::remove_dir_all(&out)?;
    }
    std::fs::rename(&tmp, &out)
        .with_context(|| format!("moving {} to {}", tmp.display(), out.display()))?;
    Ok(())
}
