//! Evaluate one or more trained policies over a grid of conditioning values.
//!
//! ```sh
//! cargo run --release -p ucnc-examples --bin eval -- --policy runs/filmstar --policy runs/naive \
//!     --out runs/eval
//! ```
//! For each grid point: mean lap time, laps flown, crash / timeout, max speed, max
//! acceleration, mean heading error; a table on stdout, `eval.csv`, and PNG plots (lap time vs
//! TWR like paper Fig. 4, heading error vs viewing offset like paper Fig. 7).

use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Parser;
use examples::cli::{parse_list, parse_track};
use examples::eval::{
    csv_row, default_grid, eval_point, FlightSettings, FlightSummary, CSV_HEADER,
};
use examples::plot::{line_chart, Series};
use examples::run::LoadedPolicy;
use mimalloc::MiMalloc;
use quadsim::ConditioningKind;
use rayon::prelude::*;

#[global_allocator]
static GLOBAL: MiMalloc = MiMalloc;

#[derive(Parser, Debug)]
#[command(about = "Evaluate trained policies over a grid of conditioning values", long_about = None)]
struct Args {
    /// A run folder (policy.safetensors + env.toml) or a policy file; repeat for several.
    #[arg(long, required = true)]
    policy: Vec<PathBuf>,
    /// Labels for the policies, in order (default: folder or file names).
    #[arg(long)]
    label: Vec<String>,
    /// Fly on this track instead of the training track (split-s, square, figure-8 or a file).
    #[arg(long)]
    track: Option<String>,
    /// Explicit values of the first conditioning component (e.g. `1.8,2.7,3.6,4.5`).
    #[arg(long)]
    values: Option<String>,
    /// Number of TWR grid points over the training range.
    #[arg(long, default_value_t = 14)]
    twr_points: usize,
    /// Number of viewing-offset grid points over the training range.
    #[arg(long, default_value_t = 7)]
    view_points: usize,
    /// Laps per flight.
    #[arg(long, default_value_t = 3)]
    laps: usize,
    /// Maximum flight time (s).
    #[arg(long, default_value_t = 40.0)]
    max_time: f64,
    /// Output folder for eval.csv and the plots.
    #[arg(long, default_value = "runs/eval")]
    out: PathBuf,
}

fn main() -> Result<()> {
    examples::cli::default_threads_to_all_cores();
    let a = Args::parse();
    let settings = FlightSettings {
        laps: a.laps,
        max_time_s: a.max_time,
    };
    settings
        .validate()
        .context("--laps must be >= 1 and --max-time in (0, 3600] s")?;
    if a.twr_points == 0 || a.twr_points > 1000 || a.view_points == 0 || a.view_points > 1000 {
        bail!("--twr-points and --view-points must be in [1, 1000]");
    }
    let mut loaded = Vec::new();
    for (i, p) in a.policy.iter().enumerate() {
        let mut lp = LoadedPolicy::load(p).with_context(|| format!("loading {}", p.display()))?;
        if let Some(l) = a.label.get(i) {
            lp.label = l.clone();
        }
        if let Some(t) = &a.track {
            lp.env.track = parse_track(t);
        }
        lp.env
            .validate()
            .with_context(|| format!("environment of {}", lp.label))?;
        loaded.push(lp);
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let csv_path = a.out.join("eval.csv");
    let mut csv = std::fs::File::create(&csv_path)
        .with_context(|| format!("creating {}", csv_path.display()))?;
    writeln!(csv, "{CSV_HEADER}")?;
    println!(
        "{:<24} {:>12} {:>5} {:>9} {:>7} {:>7} {:>9} {:>10} {:>9}",
        "policy",
        "cond",
        "laps",
        "lap [s]",
        "crash",
        "timeout",
        "vmax m/s",
        "amax m/s2",
        "head deg"
    );
    let mut all: Vec<(String, ConditioningKind, Vec<FlightSummary>)> = Vec::new();
    for lp in &loaded {
        let grid: Vec<Vec<f32>> = match &a.values {
            Some(v) => {
                let vals = parse_list(v).map_err(anyhow::Error::msg)?;
                let base = default_grid(&lp.env, 1, 1)
                    .into_iter()
                    .next()
                    .unwrap_or_default();
                vals.iter()
                    .map(|&x| {
                        let mut c = base.clone();
                        if let Some(c0) = c.first_mut() {
                            *c0 = x as f32;
                        }
                        c
                    })
                    .collect()
            }
            None => default_grid(&lp.env, a.twr_points, a.view_points),
        };
        for c in &grid {
            if let Some(w) = lp
                .check_conditioning(c)
                .with_context(|| format!("--values for {}", lp.label))?
            {
                eprintln!("warning: {}: {w}", lp.label);
            }
        }
        let results: Vec<Result<FlightSummary, _>> = grid
            .par_iter()
            .map(|c| eval_point(&lp.env, c, &mut lp.actor(), &settings))
            .collect();
        let mut rows = Vec::new();
        for r in results {
            let s = r.with_context(|| format!("flying {}", lp.label))?;
            let cond: Vec<String> = s.cond.iter().map(|x| format!("{x:.3}")).collect();
            println!(
                "{:<24} {:>12} {:>5} {:>9.3} {:>7} {:>7} {:>9.2} {:>10.2} {:>9.2}",
                lp.label,
                cond.join("/"),
                s.lap_times.len(),
                s.mean_lap_time,
                s.crashed,
                s.timed_out,
                s.max_speed,
                s.max_accel,
                s.mean_heading_error_deg
            );
            writeln!(csv, "{}", csv_row(&lp.label, &s))?;
            rows.push(s);
        }
        let n = rows.len() as f64;
        let crash_rate = rows.iter().filter(|s| s.crashed).count() as f64 / n;
        let timeout_rate = rows.iter().filter(|s| s.timed_out).count() as f64 / n;
        println!(
            "{:<24} crash rate {:.0}%, timeout rate {:.0}% over {} points",
            lp.label,
            100.0 * crash_rate,
            100.0 * timeout_rate,
            rows.len()
        );
        all.push((lp.label.clone(), lp.env.conditioning.kind, rows));
    }
    // Plots: lap time over the first conditioning component; heading error over the view offset.
    let lap_series: Vec<Series> = all
        .iter()
        .map(|(label, _, rows)| Series {
            name: label.clone(),
            points: rows
                .iter()
                .filter(|s| s.cond.get(1).is_none_or(|v| *v == 0.0))
                .map(|s| {
                    (
                        s.cond.first().copied().unwrap_or(0.0) as f64,
                        s.mean_lap_time,
                    )
                })
                .collect(),
        })
        .collect();
    let twr_kinds = all
        .iter()
        .any(|(_, k, _)| matches!(k, ConditioningKind::Twr | ConditioningKind::TwrView));
    if twr_kinds {
        let p = a.out.join("laptime_vs_twr.png");
        line_chart(
            &p,
            "Lap time vs max thrust-to-weight ratio",
            "max TWR [-]",
            "lap time [s]",
            &lap_series,
        )?;
        println!("wrote {}", p.display());
    }
    let view_series: Vec<Series> = all
        .iter()
        .filter(|(_, k, _)| matches!(k, ConditioningKind::View | ConditioningKind::TwrView))
        .map(|(label, k, rows)| Series {
            name: label.clone(),
            points: rows
                .iter()
                .filter_map(|s| {
                    let v = match k {
                        ConditioningKind::View => s.cond.first(),
                        _ => s.cond.get(1),
                    }?;
                    Some((*v as f64, s.mean_heading_error_deg))
                })
                .collect(),
        })
        .collect();
    if !view_series.is_empty() {
        let p = a.out.join("heading_error_vs_offset.png");
        line_chart(
            &p,
            "Heading error vs desired viewing offset",
            "viewing offset [deg]",
            "mean heading error [deg]",
            &view_series,
        )?;
        println!("wrote {}", p.display());
    }
    println!("wrote {}", csv_path.display());
    Ok(())
}
