//! Reproduce the paper's architecture ablation (Sec. IV-B, Fig. 4 table) on one track: train
//! (or load) each conditioned architecture and a fixed-TWR reference per evaluation point, fly
//! each architecture at every reference's TWR, and print average and maximum lap time relative
//! to the fixed-TWR reference, and the TWR points each architecture failed to complete.
//!
//! ```sh
//! # evaluate runs that already exist in runs/ablation (train them with `train` or --train)
//! cargo run --release -p ucnc-racing-cli --bin ablation -- --dir runs/ablation
//! # train whatever is missing first (long: one full training per architecture and reference)
//! cargo run --release -p ucnc-racing-cli --bin ablation -- --dir runs/ablation --train --steps 10000000
//! ```
//! Run folders: `<dir>/<arch>` (e.g. `film-star-c`) and `<dir>/fixed-twr-<x>`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Parser;
use mimalloc::MiMalloc;
use policies::Architecture;
use racing::eval::{eval_point, FlightSummary};
use racing::parse::{parse_list, parse_track};
use racing::run::LoadedPolicy;
use racing::train::{run_training, RunOptions, TrainConfig};
use racing_cli::args::FlightArgs;
use racing_cli::plot::{line_chart, Series};
use rayon::prelude::*;
use rl::CHECKPOINT_FILE;

#[global_allocator]
static GLOBAL: MiMalloc = MiMalloc;

#[derive(Parser, Debug)]
#[command(about = "Reproduce the paper's conditioning-architecture ablation", long_about = None)]
struct Args {
    #[command(flatten)]
    flight: FlightArgs,
    /// Folder holding (or receiving) one run per architecture and reference.
    #[arg(long, default_value = "runs/ablation")]
    dir: PathBuf,
    /// Conditioned architectures to compare.
    #[arg(
        long,
        default_value = "naive-c,naive-d,multihead-d,film-c,film*-c,film*-d"
    )]
    archs: String,
    /// TWR points of the fixed-TWR references (the evaluation points).
    #[arg(long, default_value = "1.8,2.7,3.6,4.5")]
    fixed_twr: String,
    /// Train runs that are missing (or resume unfinished ones) before evaluating.
    #[arg(long)]
    train: bool,
    /// Base training config (TOML `TrainConfig`) for runs trained here.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Track for runs trained here (default: the config's, Split-S).
    #[arg(long)]
    track: Option<String>,
    /// Environment steps per run trained here.
    #[arg(long)]
    steps: Option<u64>,
    /// Seed for runs trained here.
    #[arg(long)]
    seed: Option<u64>,
}

/// Folder name of an architecture's run (`film*-c` -> `film-star-c`).
fn arch_dir(a: Architecture) -> String {
    a.to_string().replace('*', "-star")
}

/// Loads (training first if asked) the run in `dir` for the slot of `cfg.architecture`, and
/// refuses a policy file of another architecture placed in that slot (a film*-c file in the
/// `naive-c` folder was reported as naive-c).
fn ensure_run(dir: &Path, cfg: &TrainConfig, train: bool) -> Result<LoadedPolicy> {
    if !dir.join("policy.safetensors").exists() {
        if !train {
            bail!(
                "{} has no trained policy; train it (or pass --train)",
                dir.display()
            );
        }
        let resume = dir.join(CHECKPOINT_FILE).exists();
        eprintln!(
            "training {} ({})",
            dir.display(),
            if resume { "resuming" } else { "fresh" }
        );
        let opts = RunOptions {
            resume,
            progress_bar: true,
            ..RunOptions::default()
        };
        let r = run_training(cfg, dir, &opts)?;
        eprintln!("  {} steps in {:.0} s", r.global_step, r.summary.wall_s);
    }
    let lp = LoadedPolicy::load(dir).with_context(|| format!("loading {}", dir.display()))?;
    lp.expect_architecture(cfg.architecture).with_context(|| {
        format!(
            "{} is the {} slot of the ablation; move the file to the slot of its architecture \
             or retrain this one",
            dir.display(),
            cfg.architecture
        )
    })?;
    Ok(lp)
}

fn main() -> Result<()> {
    racing_cli::default_threads_to_all_cores();
    let a = Args::parse();
    let mut base = match &a.config {
        Some(p) => TrainConfig::from_toml_file(p)?,
        None => TrainConfig::default(),
    };
    if let Some(t) = &a.track {
        base.env.track = parse_track(t);
    }
    if let Some(s) = a.steps {
        base.total_steps = s;
    }
    if let Some(s) = a.seed {
        base.seed = s;
    }
    let archs: Vec<Architecture> = a
        .archs
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| s.trim().parse().map_err(anyhow::Error::msg))
        .collect::<Result<_>>()?;
    let points = parse_list(&a.fixed_twr).map_err(anyhow::Error::msg)?;
    if points.is_empty() || archs.is_empty() {
        bail!("need at least one architecture and one fixed-TWR point");
    }
    let settings = a.flight.settings()?;

    // References: each flown at its own TWR.
    let mut reference: Vec<(f64, FlightSummary)> = Vec::new();
    for &twr in &points {
        let dir = a.dir.join(format!("fixed-twr-{twr}"));
        let lp = ensure_run(&dir, &base.fixed_twr_reference(twr), a.train)?;
        let s = eval_point(&lp.env, &[twr as f32], &mut lp.actor(), &settings)?;
        reference.push((twr, s));
    }
    println!("fixed-TWR references ({} laps each):", a.flight.laps);
    for (twr, s) in &reference {
        println!(
            "  TWR {twr:.2}: lap {:.3} s{}",
            s.mean_lap_time,
            if s.lap_times.is_empty() {
                " (no lap: reference failed)"
            } else {
                ""
            }
        );
    }

    println!();
    println!(
        "{:<13} {:>20} {:>20}  failed TWR points",
        "architecture", "avg rel. lap [%]", "max rel. lap [%]"
    );
    let mut series = vec![Series {
        name: "fixed TWR".into(),
        points: reference
            .iter()
            .map(|(t, s)| (*t, s.mean_lap_time))
            .collect(),
    }];
    for &arch in &archs {
        let cfg = base.clone().with_architecture(arch);
        let dir = a.dir.join(arch_dir(arch));
        let lp = ensure_run(&dir, &cfg, a.train)?;
        let flights: Vec<FlightSummary> = points
            .par_iter()
            .map(|&twr| eval_point(&lp.env, &[twr as f32], &mut lp.actor(), &settings))
            .collect::<Result<_, _>>()?;
        let mut rel = Vec::new();
        let mut failed = Vec::new();
        for ((twr, r), f) in reference.iter().zip(&flights) {
            if f.lap_times.len() < settings.laps {
                failed.push(format!("{twr}"));
            } else if !r.mean_lap_time.is_nan() {
                rel.push(100.0 * (f.mean_lap_time - r.mean_lap_time) / r.mean_lap_time);
            }
        }
        series.push(Series {
            name: arch.to_string(),
            points: points
                .iter()
                .zip(&flights)
                .map(|(t, f)| (*t, f.mean_lap_time))
                .collect(),
        });
        let avg = racing::eval::mean(&rel);
        let max = rel.iter().copied().fold(f64::NAN, f64::max);
        println!(
            "{:<13} {:>20.2} {:>20.2}  {}",
            arch.to_string(),
            avg,
            max,
            if failed.is_empty() {
                "-".to_string()
            } else {
                failed.join(", ")
            }
        );
    }
    let png = a.dir.join("ablation_laptime.png");
    line_chart(
        &png,
        "Lap time vs max TWR: architectures and fixed-TWR references",
        "max TWR [-]",
        "lap time [s]",
        &series,
    )?;
    println!("wrote {}", png.display());
    Ok(())
}
