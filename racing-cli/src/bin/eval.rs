//! Evaluate one or more trained policies over a grid of conditioning values.
//!
//! ```sh
//! cargo run --release -p ucnc-racing-cli --bin eval -- --policy runs/filmstar --policy runs/naive \
//!     --out runs/eval
//! ```
//! For each grid point: mean lap time, laps flown, crash / timeout, max speed, max
//! acceleration, mean heading error; a table on stdout, `eval.csv`, and PNG plots (lap time vs
//! TWR like paper Fig. 4, heading error vs viewing offset like paper Fig. 7).

use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Parser;
use mimalloc::MiMalloc;
use quadsim::ConditioningKind;
use racing::eval::{csv_row, eval_point, grid_from, linspace, FlightSummary, CSV_HEADER};
use racing::parse::{parse_list, parse_track};
use racing::run::LoadedPolicy;
use racing_cli::args::EvaluationArgs;
use racing_cli::plot::{line_chart, Series};
use rayon::prelude::*;

#[global_allocator]
static GLOBAL: MiMalloc = MiMalloc;

#[derive(Parser, Debug)]
#[command(about = "Evaluate trained policies over a grid of conditioning values", long_about = None)]
struct Args {
    #[command(flatten)]
    eval: EvaluationArgs,
    /// Fly on this track instead of the training track (split-s, square, figure-8 or a file).
    #[arg(long)]
    track: Option<String>,
    /// Score with this body radius (m) instead of the policy's `env.toml` value: 0 is the point
    /// drone the paper's simulation (and the fixed-TWR references) use, larger values ask the
    /// whole body to clear the gate frames and the floor (`EnvConfig::body_radius`).
    #[arg(long)]
    body_radius: Option<f64>,
    /// Explicit values of the first conditioning component: TWR for `twr` and `twr-view`
    /// policies (e.g. `1.8,2.7,3.6,4.5`), the viewing offset (deg) for `view` policies.
    #[arg(long)]
    values: Option<String>,
    /// Explicit viewing offsets (deg) for `twr-view` policies (e.g. `-45,0,45`); the grid is then
    /// every TWR at every offset. With `--values` and without `--views` a `twr-view` policy
    /// flies at offset 0.
    #[arg(long)]
    views: Option<String>,
    /// Output folder for eval.csv and the plots.
    #[arg(long, default_value = "runs/eval")]
    out: PathBuf,
    /// Instead of the grid: fly this many seeded random knob walks per policy
    /// (`racing::knob_walk`: from a standing start, the TWR stepping every --walk-every s by
    /// up to --walk-step inside the trained range, for --walk-time s), print each crash and
    /// the count, and write walks.csv.
    #[arg(long)]
    knob_walks: Option<u64>,
    /// Largest TWR step of a knob walk.
    #[arg(long, default_value_t = 0.6)]
    walk_step: f64,
    /// Seconds between a knob walk's steps.
    #[arg(long, default_value_t = 2.0)]
    walk_every: f64,
    /// Flight time of a knob walk, s.
    #[arg(long, default_value_t = 40.0)]
    walk_time: f64,
    /// Seed of the first knob walk (walk k has seed walk_seed + k).
    #[arg(long, default_value_t = 0)]
    walk_seed: u64,
    /// Viewing offset (deg) a two-knob policy holds during a knob walk.
    #[arg(long, default_value_t = 0.0)]
    walk_view: f64,
    /// Fly a knob walk's TWR through a slew-rate limit of this many TWR per second
    /// (`racing::schedule::SlewLimiter`), up and down alike; default: every step at once.
    #[arg(long)]
    walk_slew: Option<f64>,
    /// The slew-rate limit on rises alone (TWR per second; overrides `--walk-slew` for rises).
    #[arg(long)]
    walk_slew_up: Option<f64>,
    /// The slew-rate limit on falls alone (TWR per second; overrides `--walk-slew` for falls).
    #[arg(long)]
    walk_slew_down: Option<f64>,
    /// After each crashed knob walk, fly these policies on from the state in which the knob
    /// took its last step, with the knob held at its new value, for 5 s
    /// (`racing::knob_walk::rescue_from`; raced = no crash in them, longer than any crash of
    /// a walk after its step): can a policy that flies that value race on from there? Of the
    /// fixed-TWR policies given, those trained at the highest TWR not above the new value fly
    /// (none when all are above it); conditioned policies always fly. Repeatable; e.g. every
    /// `results/splits-twr/fixed-*`. walks.csv gets a `rescue` column (`label:raced` or
    /// `label:crashed`, `;`-separated).
    #[arg(long)]
    walk_rescuer: Vec<PathBuf>,
}

/// A rescue's flight (s): it races when it does not crash in them.
const RESCUE_S: f64 = 5.0;

/// The rescuers that fly from a crash whose knob ended at `twr`: the fixed policies trained
/// at the highest TWR not above it, then every conditioned one.
fn rescuers_for(rescuers: &[LoadedPolicy], twr: f64) -> Vec<&LoadedPolicy> {
    let fixed_twr = |lp: &LoadedPolicy| match lp.env.conditioning.sampling {
        quadsim::ConditioningSampling::Fixed { twr, .. }
            if policies::ConditionedPolicy::cond_dim(&lp.policy) == 0 =>
        {
            Some(twr)
        }
        _ => None,
    };
    let below = |lp: &LoadedPolicy| fixed_twr(lp).filter(|t| *t <= twr + 1e-6);
    let best = rescuers.iter().filter_map(below).fold(f64::NAN, f64::max);
    let fixed = rescuers.iter().filter(|lp| below(lp) == Some(best));
    let conditioned = rescuers.iter().filter(|lp| fixed_twr(lp).is_none());
    fixed.chain(conditioned).collect()
}

/// `--knob-walks N`: flies the walks for every policy, prints the crashes and writes walks.csv.
fn knob_walks(a: &Args, loaded: &[LoadedPolicy], n: u64) -> Result<()> {
    use racing::knob_walk::{fly_walk, KnobWalk};
    let walk = KnobWalk {
        every_s: a.walk_every,
        max_step: a.walk_step,
        duration_s: a.walk_time,
        view_deg: a.walk_view,
        slew_up: a.walk_slew_up.or(a.walk_slew),
        slew_down: a.walk_slew_down.or(a.walk_slew),
    };
    let rescuers = a
        .walk_rescuer
        .iter()
        .map(|p| LoadedPolicy::load(p).with_context(|| format!("loading rescuer {}", p.display())))
        .collect::<Result<Vec<_>>>()?;
    for lp in loaded {
        for r in &rescuers {
            racing::knob_walk::check_rescuer(&lp.env, &r.env).with_context(|| {
                format!("{} cannot fly on from the walks of {}", r.label, lp.label)
            })?;
        }
    }
    let path = a.out.join("walks.csv");
    let mut csv =
        std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
    writeln!(
        csv,
        "policy,seed,crashed,crash,flight_time_s,laps,twr_at_end,twr_before_last_step,since_last_step_s,speed_at_last_step_mps,next_gate_at_last_step,least_accel_to_gate_mps2,accel_allowed_mps2{}",
        if rescuers.is_empty() { "" } else { ",rescue" }
    )?;
    for lp in loaded {
        let seeds: Vec<u64> = (0..n).map(|k| a.walk_seed + k).collect();
        let outcomes = seeds
            .par_iter()
            .map(|&s| fly_walk(&lp.env, &mut lp.actor(), s, &walk))
            .collect::<Result<Vec<_>, _>>()
            .with_context(|| format!("flying the knob walks of {}", lp.label))?;
        let mut crashed = 0;
        let mut rescued = 0;
        for o in &outcomes {
            let mut rescue = Vec::new();
            if let (true, Some(state)) = (o.crashed, &o.state_at_last_step) {
                for r in rescuers_for(&rescuers, o.twr_at_end) {
                    let got = racing::knob_walk::rescue_from(
                        &lp.env,
                        &r.env,
                        &mut r.actor(),
                        state,
                        &o.knob_at_end,
                        RESCUE_S,
                    )
                    .with_context(|| format!("rescuing walk {} with {}", o.seed, r.label))?;
                    let what = if got.crashed { "crashed" } else { "raced" };
                    rescue.push(format!("{}:{what}", r.label));
                }
                if rescue.iter().any(|r| r.ends_with(":raced")) {
                    rescued += 1;
                }
            }
            write!(
                csv,
                "{},{},{},{},{:.3},{},{:.4},{:.4},{:.3},{:.2},{},{:.2},{:.2}",
                lp.label,
                o.seed,
                o.crashed,
                o.crash.as_deref().unwrap_or(""),
                o.flight_time_s,
                o.laps,
                o.twr_at_end,
                o.twr_before_last_step,
                o.since_last_step_s,
                o.speed_at_last_step,
                o.next_gate_at_last_step,
                o.least_accel_to_gate,
                o.accel_allowed
            )?;
            if rescuers.is_empty() {
                writeln!(csv)?;
            } else {
                writeln!(csv, ",{}", rescue.join(";"))?;
            }
            if o.crashed {
                crashed += 1;
                println!(
                    "{:<24} walk {:>4}: crashed ({}) at {:.2} s, {:.2} s after TWR {:.3} -> {:.3} \
                     at {:.1} m/s toward gate {} (a point mass needs {:.1} m/s^2 to reach it, \
                     the knob allows {:.1})",
                    lp.label,
                    o.seed,
                    o.crash.as_deref().unwrap_or("?"),
                    o.flight_time_s,
                    o.since_last_step_s,
                    o.twr_before_last_step,
                    o.twr_at_end,
                    o.speed_at_last_step,
                    o.next_gate_at_last_step,
                    o.least_accel_to_gate,
                    o.accel_allowed
                );
                if !rescuers.is_empty() {
                    let r = if rescue.is_empty() {
                        "no rescuer flies this knob value".to_string()
                    } else {
                        rescue.join(", ")
                    };
                    println!("{:<24}   flown on from the knob's step: {r}", "");
                }
            }
        }
        if !rescuers.is_empty() {
            println!(
                "{:<24} {rescued} of its {crashed} crashed walks raced on from the knob's last step \
                 with a rescuer ({RESCUE_S} s without a crash)",
                lp.label
            );
        }
        println!(
            "{:<24} crashed in {crashed} of {n} knob walks (steps up to +-{} every {} s over {} s)",
            lp.label, a.walk_step, a.walk_every, a.walk_time
        );
    }
    println!("wrote {}", path.display());
    Ok(())
}

/// The conditioning grid one policy is flown on, from `--values`, `--views` and the point counts.
fn eval_grid(env: &quadsim::EnvConfig, a: &Args) -> Result<Vec<Vec<f32>>> {
    let list = |s: &Option<String>| -> Result<Option<Vec<f64>>> {
        s.as_deref()
            .map(|v| parse_list(v).map_err(anyhow::Error::msg))
            .transpose()
    };
    let (values, views) = (list(&a.values)?, list(&a.views)?);
    let c = &env.conditioning;
    let twr = match (c.kind, &values) {
        (ConditioningKind::Twr | ConditioningKind::TwrView, Some(v)) => v.clone(),
        _ => linspace(c.twr_range[0], c.twr_range[1], a.eval.grid.twr_points),
    };
    let view = match (c.kind, &values, &views) {
        (ConditioningKind::View, Some(v), _) => v.clone(),
        (_, _, Some(v)) => v.clone(),
        (ConditioningKind::TwrView, Some(_), None) => vec![0.0],
        _ => linspace(
            c.view_range_deg[0],
            c.view_range_deg[1],
            a.eval.grid.view_points,
        ),
    };
    Ok(grid_from(env, &twr, &view))
}

fn main() -> Result<()> {
    racing_cli::default_threads_to_all_cores();
    let a = Args::parse();
    let settings = a.eval.flight.settings()?;
    a.eval.grid.validate()?;
    let mut loaded = Vec::new();
    for mut lp in a.eval.policies.load()? {
        if let Some(t) = &a.track {
            lp.env.track = parse_track(t);
        }
        if let Some(r) = a.body_radius {
            lp.env.body_radius = r;
        }
        lp.env
            .validate()
            .with_context(|| format!("environment of {}", lp.label))?;
        loaded.push(lp);
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    if let Some(n) = a.knob_walks {
        if n == 0 || n > 100_000 {
            bail!("--knob-walks must be in [1, 100000]");
        }
        return knob_walks(&a, &loaded, n);
    }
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
    let mut all: Vec<Evaluated> = Vec::new();
    for lp in &loaded {
        let grid = eval_grid(&lp.env, &a)?;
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
    print_view_summary(&all);
    write_plots(&a.out, &all)?;
    println!("wrote {}", csv_path.display());
    Ok(())
}

/// One evaluated policy: label, conditioning kind, one summary per grid point.
type Evaluated = (String, ConditioningKind, Vec<FlightSummary>);

/// `(twr, view offset)` of a summary's conditioning for a kind (NaN where the kind has none).
fn knobs(kind: ConditioningKind, s: &FlightSummary) -> (f64, f64) {
    let c = |i: usize| s.cond.get(i).map_or(f64::NAN, |&x| x as f64);
    match kind {
        ConditioningKind::Twr => (c(0), f64::NAN),
        ConditioningKind::View => (f64::NAN, c(0)),
        ConditioningKind::TwrView => (c(0), c(1)),
        ConditioningKind::None => (f64::NAN, f64::NAN),
    }
}

/// Groups `rows` into series keyed by one knob (`by`), x and y chosen by the caller; the key
/// is written into each series name as `label name=key` when there is more than one group.
fn grouped_series(label: &str, rows: &[(f64, f64, f64)], key_name: &str) -> Vec<Series> {
    let mut keys: Vec<f64> = Vec::new();
    for &(k, _, _) in rows {
        if !keys.iter().any(|&x| x == k || (x.is_nan() && k.is_nan())) {
            keys.push(k);
        }
    }
    keys.iter()
        .map(|&k| Series {
            name: if keys.len() > 1 {
                format!("{label} {key_name}={k:.3}")
            } else {
                label.to_string()
            },
            points: rows
                .iter()
                .filter(|r| r.0 == k || (k.is_nan() && r.0.is_nan()))
                .map(|r| (r.1, r.2))
                .collect(),
        })
        .collect()
}

/// For policies with a viewing knob: each point's lap time relative to the same policy's at
/// offset 0 and the same TWR (the paper's "no visible difference in lap time"), and its mean
/// heading error.
fn print_view_summary(all: &[Evaluated]) {
    for (label, kind, rows) in all {
        if !matches!(kind, ConditioningKind::View | ConditioningKind::TwrView) {
            continue;
        }
        println!(
            "{label}: lap time against offset 0 at the same TWR; heading error, its yaw part, its floor"
        );
        println!(
            "{:>8} {:>10} {:>9} {:>10} {:>9} {:>9} {:>10}",
            "twr", "offset", "lap [s]", "vs 0 [%]", "head deg", "yaw deg", "floor deg"
        );
        for s in rows {
            let (t, v) = knobs(*kind, s);
            let at_zero = rows.iter().find(|r| {
                let (t0, v0) = knobs(*kind, r);
                v0 == 0.0 && (t0 == t || (t.is_nan() && t0.is_nan()))
            });
            let rel = at_zero
                .filter(|r| !r.crashed && r.mean_lap_time.is_finite())
                .map_or(f64::NAN, |r| {
                    100.0 * (s.mean_lap_time / r.mean_lap_time - 1.0)
                });
            // a view-only policy flies at the platform's own limit: no TWR to show
            let twr = if t.is_nan() {
                "-".to_string()
            } else {
                format!("{t:.3}")
            };
            println!(
                "{twr:>8} {v:>10.2} {:>9.3} {rel:>+10.2} {:>9.2} {:>9.2} {:>10.2}{}",
                s.mean_lap_time,
                s.mean_heading_error_deg,
                s.mean_yaw_error_deg,
                s.mean_heading_floor_deg,
                if s.crashed { "  crash" } else { "" }
            );
        }
    }
}

/// Lap time against TWR (paper Fig. 4; a line per viewing offset for two-knob policies), heading
/// error, its yaw part and lap time against the viewing offset (paper Fig. 7; a line per TWR).
fn write_plots(out: &std::path::Path, all: &[Evaluated]) -> Result<()> {
    let mut lap_vs_twr = Vec::new();
    let mut head_vs_view = Vec::new();
    let mut yaw_vs_view = Vec::new();
    let mut lap_vs_view = Vec::new();
    for (label, kind, rows) in all {
        let k: Vec<(f64, f64)> = rows.iter().map(|s| knobs(*kind, s)).collect();
        if matches!(kind, ConditioningKind::Twr | ConditioningKind::TwrView) {
            let r: Vec<_> = rows
                .iter()
                .zip(&k)
                .map(|(s, &(t, v))| (v, t, s.mean_lap_time))
                .collect();
            lap_vs_twr.extend(grouped_series(label, &r, "view"));
        }
        if matches!(kind, ConditioningKind::View | ConditioningKind::TwrView) {
            // (group: twr, x: offset, y: the metric) for each point
            let by_offset = |metric: fn(&FlightSummary) -> f64| -> Vec<(f64, f64, f64)> {
                rows.iter()
                    .zip(&k)
                    .map(|(s, &(t, v))| (t, v, metric(s)))
                    .collect()
            };
            let head = by_offset(|s| s.mean_heading_error_deg);
            head_vs_view.extend(grouped_series(label, &head, "twr"));
            let yaw = by_offset(|s| s.mean_yaw_error_deg);
            yaw_vs_view.extend(grouped_series(label, &yaw, "twr"));
            let lap = by_offset(|s| s.mean_lap_time);
            lap_vs_view.extend(grouped_series(label, &lap, "twr"));
        }
    }
    let charts = [
        (
            "laptime_vs_twr.png",
            "Lap time vs max thrust-to-weight ratio",
            "max TWR [-]",
            "lap time [s]",
            &lap_vs_twr,
        ),
        (
            "heading_error_vs_offset.png",
            "Heading error vs desired viewing offset",
            "viewing offset [deg]",
            "mean heading error [deg]",
            &head_vs_view,
        ),
        (
            "yaw_error_vs_offset.png",
            "Yaw error (horizontal part of the heading error) vs desired viewing offset",
            "viewing offset [deg]",
            "mean yaw error [deg]",
            &yaw_vs_view,
        ),
        (
            "laptime_vs_offset.png",
            "Lap time vs desired viewing offset",
            "viewing offset [deg]",
            "lap time [s]",
            &lap_vs_view,
        ),
    ];
    for (file, title, x, y, series) in charts {
        if series.is_empty() {
            continue;
        }
        let p = out.join(file);
        line_chart(&p, title, x, y, series)?;
        println!("wrote {}", p.display());
    }
    Ok(())
}
