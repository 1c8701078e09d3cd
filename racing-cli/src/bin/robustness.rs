//! Robustness evaluation: fly policies on their conditioning grid under each case of a
//! perturbation set (model error, latency, observation noise) and compare with the nominal
//! model.
//!
//! ```sh
//! cargo run --release -p ucnc-racing-cli --bin robustness -- --policy racing/assets/default \
//!     --perturbations racing/configs/perturbations.toml --out runs/robustness
//! ```
//! `--apply-to airframe` writes each case into the described airframe (`[params]`) instead,
//! so that every component knows the robot (`racing::robustness::CaseTarget`); `--apply-to
//! both` flies each case both ways and lists the points a correct description loses.
//!
//! Prints a table per policy and a side-by-side markdown table; writes `robustness.csv`
//! (every flight), `robustness.md`, `crashes.png` and `laptime_change.png` to `--out`.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Parser;
use mimalloc::MiMalloc;
use racing::eval::{csv_row, default_grid, CSV_HEADER};
use racing::robustness::{
    described_worse, fly_cases, markdown_table, summarize, CaseTarget, PerturbationSet,
};
use racing_cli::args::EvaluationArgs;
use racing_cli::plot::bar_chart;

#[global_allocator]
static GLOBAL: MiMalloc = MiMalloc;

#[derive(Parser, Debug)]
#[command(
    about = "Fly policies under a set of model errors, latencies and sensor noise",
    long_about = None
)]
struct Args {
    #[command(flatten)]
    eval: EvaluationArgs,
    /// The low-level thrust adaptation (`quadsim::adaptation`) per policy, in order: `on` or
    /// `off`; policies without an entry fly as their env.toml says (as trained).
    #[arg(long, value_parser = ["on", "off"])]
    thrust_adaptation: Vec<String>,
    /// The perturbation set (TOML `[[case]]` tables).
    #[arg(long, default_value = "racing/configs/perturbations.toml")]
    perturbations: PathBuf,
    /// Where each case's model error goes: `plant` (the robot differs from the model the
    /// flight stack knows), `airframe` (the airframe is described as that robot, so the rate
    /// controller, the thrust adaptation and the action mapping know it), or `both` (each
    /// case twice, the described one named "NAME (described)", and the points where the
    /// description does worse listed).
    #[arg(long, default_value = "plant", value_parser = ["plant", "airframe", "both"])]
    apply_to: String,
    /// Output folder.
    #[arg(long, default_value = "runs/robustness")]
    out: PathBuf,
}

fn main() -> Result<()> {
    racing_cli::default_threads_to_all_cores();
    let a = Args::parse();
    let settings = a.eval.flight.settings()?;
    a.eval.grid.validate()?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let csv_path = a.out.join("robustness.csv");
    let mut csv = std::fs::File::create(&csv_path)
        .with_context(|| format!("creating {}", csv_path.display()))?;
    writeln!(csv, "case,{CSV_HEADER}")?;
    let targets: &[CaseTarget] = match a.apply_to.as_str() {
        "plant" => &[CaseTarget::Plant],
        "airframe" => &[CaseTarget::Airframe],
        _ => &[CaseTarget::Plant, CaseTarget::Airframe],
    };
    let mut tables = Vec::new();
    let mut case_names = Vec::new();
    for (i, mut lp) in a.eval.policies.load()?.into_iter().enumerate() {
        if let Some(t) = a.thrust_adaptation.get(i) {
            lp.env.thrust_adaptation.enabled = t == "on";
        }
        let set = PerturbationSet::from_toml_file(&a.perturbations, &lp.env)
            .map_err(anyhow::Error::msg)?;
        let grid = default_grid(&lp.env, a.eval.grid.twr_points, a.eval.grid.view_points);
        let t0 = std::time::Instant::now();
        let flown = fly_cases(&lp.env, &set, targets, &grid, &settings, &|| lp.actor())
            .with_context(|| format!("flying {}", lp.label))?;
        for cf in &flown {
            for f in &cf.flights {
                writeln!(csv, "{},{}", cf.case.name, csv_row(&lp.label, f))?;
            }
        }
        let sums = summarize(&flown);
        println!(
            "\n{} ({} cases x {} points, {:.1} s)",
            lp.label,
            flown.len(),
            grid.len(),
            t0.elapsed().as_secs_f64()
        );
        println!(
            "{:<22} {:>8} {:>8} {:>12} {:>12}",
            "case", "crashed", "timeout", "mean dt [%]", "max dt [%]"
        );
        for s in &sums {
            println!(
                "{:<22} {:>8} {:>8} {:>12.2} {:>12.2}",
                s.name, s.crashed, s.timed_out, s.mean_change_pct, s.max_change_pct
            );
        }
        let failing: Vec<&str> = sums
            .iter()
            .filter(|s| !s.all_raced())
            .map(|s| s.name.as_str())
            .collect();
        println!(
            "{}: {} of {} cases raced at every point{}",
            lp.label,
            sums.len() - failing.len(),
            sums.len(),
            if failing.is_empty() {
                String::new()
            } else {
                format!("; failing: {}", failing.join(", "))
            }
        );
        if targets.len() == 2 {
            let worse = described_worse(&flown);
            if worse.is_empty() {
                println!(
                    "{}: no point crashes described that races unmodelled",
                    lp.label
                );
            }
            for w in &worse {
                let pts: Vec<String> = w.points.iter().map(|c| format!("{c:?}")).collect();
                println!(
                    "{}: `{}` described loses {} point(s) that race unmodelled: {}",
                    lp.label,
                    w.name,
                    pts.len(),
                    pts.join(" ")
                );
            }
        }
        if case_names.is_empty() {
            case_names = sums.iter().map(|s| s.name.clone()).collect();
        } else if case_names != sums.iter().map(|s| s.name.clone()).collect::<Vec<_>>() {
            bail!("the policies were flown on different case lists");
        }
        tables.push((lp.label.clone(), sums));
    }
    let md = markdown_table(&tables);
    println!("\n{md}");
    let md_path = a.out.join("robustness.md");
    std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
    let names: Vec<String> = tables.iter().map(|(l, _)| l.clone()).collect();
    let crash_pct: Vec<Vec<f64>> = tables
        .iter()
        .map(|(_, s)| {
            s.iter()
                .map(|c| 100.0 * (c.crashed + c.timed_out) as f64 / c.points.max(1) as f64)
                .collect()
        })
        .collect();
    let change: Vec<Vec<f64>> = tables
        .iter()
        .map(|(_, s)| s.iter().map(|c| c.mean_change_pct).collect())
        .collect();
    let p1 = a.out.join("crashes.png");
    bar_chart(
        &p1,
        "Grid points not raced (crash or timeout) per perturbation",
        "points not raced [%]",
        &case_names,
        &names,
        &crash_pct,
    )?;
    let p2 = a.out.join("laptime_change.png");
    bar_chart(
        &p2,
        "Mean lap-time change vs the nominal model (raced points)",
        "lap-time change [%]",
        &case_names,
        &names,
        &change,
    )?;
    println!(
        "wrote {}, {}, {}, {}",
        csv_path.display(),
        md_path.display(),
        p1.display(),
        p2.display()
    );
    Ok(())
}
