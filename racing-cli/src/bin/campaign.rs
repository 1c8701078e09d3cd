//! Run a training campaign from a manifest (`racing_cli::campaign`): list what is done, train
//! and evaluate what is missing, rebuild the report from the committed results alone.
//!
//! ```sh
//! # where every run stands
//! cargo run --release -p ucnc-racing-cli --bin campaign -- status --manifest racing/campaigns/paper.toml
//! # train what is missing (resuming what is half done), evaluate each into results/<study>/<run>/
//! cargo run --release -p ucnc-racing-cli --bin campaign -- run --manifest racing/campaigns/paper.toml
//! # rebuild the tables and plots from results/ (no training), into results/REPORT.md and RESULTS.md
//! cargo run --release -p ucnc-racing-cli --bin campaign -- report --manifest racing/campaigns/paper.toml --splice RESULTS.md
//! ```
//!
//! A run whose folder another trainer holds (a second `campaign run` on the same manifest) is
//! skipped, so several workers can share one machine's manifest. On several machines: give each a shard (`run --shard 2/8`, e.g. from a SLURM array's
//! `$SLURM_ARRAY_TASK_ID`), or one run each (`status --pending` prints the ids, one per line,
//! for `parallel -j1 campaign run --manifest M --only {}`); copy the `results/<study>/<run>/`
//! folders back (they are disjoint) and run `report`.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use mimalloc::MiMalloc;
use racing::eval::FlightSettings;
use racing::train::RunOptions;
use racing::RacingError;
use racing_cli::campaign::{
    report, splice_report, train_and_finalize, Manifest, RunStatus, StaleRun,
};

#[global_allocator]
static GLOBAL: MiMalloc = MiMalloc;

#[derive(Parser, Debug)]
#[command(about = "Train, evaluate and report a campaign of runs from a manifest", long_about = None)]
struct Args {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Where every run of the manifest stands (done, trained, partial, missing).
    Status {
        /// The manifest (TOML).
        #[arg(long)]
        manifest: PathBuf,
        /// Print only the ids (`study/name`) of runs that are not done, one per line.
        #[arg(long)]
        pending: bool,
    },
    /// Train what is missing (resume what is partial) and evaluate it into the results folder.
    Run {
        /// The manifest (TOML).
        #[arg(long)]
        manifest: PathBuf,
        /// Only these runs (`study/name`) or studies; repeat or separate by commas.
        #[arg(long, value_delimiter = ',')]
        only: Vec<String>,
        /// Every N-th selected run starting at the I-th, written `I/N` (1-based).
        #[arg(long)]
        shard: Option<String>,
        /// Stop after finishing this many runs.
        #[arg(long)]
        max_runs: Option<usize>,
        /// Stop each training call after this many updates (the run stays partial).
        #[arg(long)]
        max_updates: Option<u64>,
        /// Show a progress bar while training.
        #[arg(long)]
        progress: bool,
    },
    /// Rebuild the tables and plots from the results folders alone.
    Report {
        /// The manifest (TOML).
        #[arg(long)]
        manifest: PathBuf,
        /// Also replace the text between the campaign-report markers of this file.
        #[arg(long)]
        splice: Option<PathBuf>,
    },
}

/// Whether `e` is a run folder held by another trainer.
fn is_locked(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        matches!(
            c.downcast_ref::<RacingError>(),
            Some(RacingError::Locked { .. })
        )
    })
}

fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let (i, n) = s
        .split_once('/')
        .with_context(|| format!("--shard `{s}`: write I/N, e.g. 2/8"))?;
    let (i, n): (usize, usize) = (
        i.trim()
            .parse()
            .with_context(|| format!("--shard `{s}`: I"))?,
        n.trim()
            .parse()
            .with_context(|| format!("--shard `{s}`: N"))?,
    );
    if n == 0 || i == 0 || i > n {
        bail!("--shard `{s}`: need 1 <= I <= N");
    }
    Ok((i, n))
}

fn main() -> Result<()> {
    racing_cli::default_threads_to_all_cores();
    let a = Args::parse();
    match a.cmd {
        Cmd::Status { manifest, pending } => {
            let m = Manifest::from_file(&manifest)?;
            let mut counts = std::collections::BTreeMap::new();
            // a closed pipe (`| head`) ends the listing quietly
            let mut out = std::io::stdout().lock();
            for r in &m.runs {
                let s = m.status(r);
                *counts.entry(s.to_string()).or_insert(0) += 1;
                let line = if pending {
                    if s == RunStatus::Done {
                        continue;
                    }
                    r.id()
                } else {
                    format!(
                        "{:<8} {:<40} {:>10} steps  {}",
                        s.to_string(),
                        r.id(),
                        r.config.total_steps,
                        r.config.architecture
                    )
                };
                if writeln!(out, "{line}").is_err() {
                    return Ok(());
                }
                if s == RunStatus::Stale && !pending {
                    let why = m.drift(r).unwrap_or_default();
                    if writeln!(out, "         {why}").is_err() {
                        return Ok(());
                    }
                }
            }
            if !pending {
                let _ = writeln!(out, "{} runs: {counts:?}", m.runs.len());
            }
        }
        Cmd::Run {
            manifest,
            only,
            shard,
            max_runs,
            max_updates,
            progress,
        } => {
            let m = Manifest::from_file(&manifest)?;
            let shard = shard.as_deref().map(parse_shard).transpose()?;
            let selected = m.select(&only, shard)?;
            let command: String = std::env::args().collect::<Vec<_>>().join(" ");
            let settings = FlightSettings::default();
            let opts = RunOptions {
                progress_bar: progress,
                max_updates,
                ..RunOptions::default()
            };
            let mut finished = 0;
            let mut stale = 0;
            for r in selected {
                if max_runs.is_some_and(|k| finished >= k) {
                    break;
                }
                let before = m.status(r);
                if before == RunStatus::Done {
                    continue;
                }
                eprintln!("{} ({before}) ...", r.id());
                let t0 = std::time::Instant::now();
                let outcome = match train_and_finalize(&m, r, &settings, &opts, &command) {
                    Err(e) if is_locked(&e) => {
                        // another worker has it (two `campaign run` on one manifest)
                        eprintln!("  skipped: {}", e.root_cause());
                        continue;
                    }
                    Err(e) if e.downcast_ref::<StaleRun>().is_some() => {
                        // the others go on; the call fails at the end
                        eprintln!("  skipped: {e}");
                        stale += 1;
                        continue;
                    }
                    other => other?,
                };
                if outcome {
                    finished += 1;
                    eprintln!(
                        "  done in {:.0} s -> {}",
                        t0.elapsed().as_secs_f64(),
                        m.result_dir(r).display()
                    );
                } else {
                    eprintln!(
                        "  paused (partial) after {:.0} s",
                        t0.elapsed().as_secs_f64()
                    );
                }
            }
            eprintln!("{finished} runs finished by this call");
            if stale > 0 {
                bail!("{stale} selected runs are stale (see above)");
            }
        }
        Cmd::Report { manifest, splice } => {
            let m = Manifest::from_file(&manifest)?;
            let md = report(&m)?;
            std::fs::create_dir_all(&m.results_dir)?;
            let out = m.results_dir.join("REPORT.md");
            let doc = format!(
                "# Campaign report\n\nBuilt by `campaign report --manifest {}` from the results \
                 folders alone.\n\n{md}",
                manifest.display()
            );
            policies::write_atomic(&out, doc.as_bytes())?;
            println!("{md}");
            println!("wrote {}", out.display());
            if let Some(p) = splice {
                let text = std::fs::read_to_string(&p)
                    .with_context(|| format!("reading {}", p.display()))?;
                let new = splice_report(&text, &md).with_context(|| p.display().to_string())?;
                policies::write_atomic(&p, new.as_bytes())?;
                println!("updated {}", p.display());
            }
        }
    }
    Ok(())
}
