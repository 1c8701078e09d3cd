//! Fly one trained policy while turning the conditioning knob, and report what it did.
//!
//! ```sh
//! # the shipped default: a film*-c Split-S policy conditioned on max TWR, flown for two laps
//! # at each of TWR 4.5, 3.6, 2.7, 1.8 (the knob is turned as the drone passes gate 1)
//! cargo run --release -p ucnc-racing-cli --bin fly
//! # a time schedule, seconds:value (the knob turned mid-lap)
//! cargo run --release -p ucnc-racing-cli --bin fly -- --schedule 0:4.5,6:1.8,12:3.0
//! ```
//! A policy trained at fixed values (a fixed-TWR reference: `conditioning.sampling.fixed` in its
//! `env.toml`) flies at those values unless `--values` or `--schedule` says otherwise.
//! Writes `trajectory.csv`, `top_view.png` (track, gates and the path coloured by speed) and
//! `speed_vs_progress.png` (speed over lap progress for each knob value, paper Fig. 6) into
//! `--out`, and prints the lap time, mean heading error and mean yaw offset flown at each knob
//! value. Policies with a viewing knob also get `view_vs_time.png`: the commanded offset, the
//! yaw offset flown ([`racing::eval::view_yaw_deg`]) and the heading error over time.
//!
//! ```sh
//! # fly in real time and turn the knob from a web page (racing_cli::serve)
//! cargo run --release -p ucnc-racing-cli --bin fly -- --serve 127.0.0.1:8080
//! ```

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Parser;
use mimalloc::MiMalloc;
use quadsim::ConditioningKind;
use racing::eval::{flight_env, fly, FlightSettings, TrajectorySample};
use racing::parse::{parse_list, parse_track};
use racing::run::LoadedPolicy;
use racing::schedule::{Schedule, SlewLimiter};
use racing_cli::plot::{line_chart, track_top_view, GateGlyph, Series};
use racing_cli::serve::live::LiveSettings;
use racing_cli::serve::{parse_addr, serve, ServeOptions};

#[global_allocator]
static GLOBAL: MiMalloc = MiMalloc;

/// The slew-rate limit (TWR per second) between a person's TWR slider and the flight with
/// `--serve`, unless `--knob-slew*` or `--knob-at-once` says otherwise: a jump over the whole
/// range [1.6, 4.5] arrives over 2.9 s. With it the shipped default crashes in 4 of 500 seeded
/// walks of steps up to 1.5 TWR every 2 s, and in 25 of the first 100 without it (RESULTS.md
/// exp48).
const LIVE_KNOB_SLEW_TWR_PER_S: f64 = 1.0;

#[derive(Parser, Debug)]
#[command(about = "Fly a trained policy with a conditioning schedule", long_about = None)]
struct Args {
    /// A run folder (policy.safetensors + env.toml), a policy file, or `shipped:NAME` (a policy
    /// built into the binary: default, robust, view, twr-view, exp3). Default: the shipped
    /// film*-c Split-S policy, `shipped:default`.
    #[arg(long)]
    policy: Option<PathBuf>,
    /// Fly on this airframe (a TOML file of `quadsim::QuadParams` fields, e.g.
    /// `racing/airframes/agilicious.toml`) instead of the policy's own (`racing::airframe`).
    #[arg(long)]
    airframe: Option<PathBuf>,
    /// Knob values, each flown for `--laps-per-value` laps, switched at the gate-1 pass.
    /// For two-component conditioning write `twr/offset`. Default: 4.5,3.6,2.7,1.8 (TWR) or
    /// -30,0,30 (view offset).
    #[arg(long)]
    values: Option<String>,
    /// Laps flown at each value of `--values`.
    #[arg(long, default_value_t = 2)]
    laps_per_value: usize,
    /// A time schedule `t:value,...` (seconds), instead of `--values`.
    #[arg(long)]
    schedule: Option<Schedule>,
    /// Flight time limit (s). Default 60, or 600 with `--serve` (a new flight then starts).
    #[arg(long)]
    max_time: Option<f64>,
    /// Fly on another track (split-s, square, figure-8 or a file).
    #[arg(long)]
    track: Option<String>,
    /// Output folder.
    #[arg(long, default_value = "runs/fly")]
    out: PathBuf,
    /// Fly in real time and serve a page with one slider per knob at this address
    /// (`host:port`, or a port on 127.0.0.1; port 0 picks a free one).
    #[arg(long, value_parser = parse_addr, conflicts_with_all = ["values", "schedule", "laps_per_value"])]
    serve: Option<std::net::SocketAddr>,
    /// With `--serve`: allow a non-loopback address (anyone who reaches it can turn the knob).
    #[arg(long, requires = "serve")]
    allow_remote: bool,
    /// Pass the TWR knob through a slew-rate limit of this many TWR per second, up and down
    /// alike (`racing::schedule::SlewLimiter`, the `ucnc_deploy::SlewLimit` a flight controller
    /// runs), with `--schedule` and `--serve`: a step of the knob reaches the policy as a ramp.
    /// 1 TWR/s cuts the crashes of large knob steps several fold (RESULTS.md exp42, exp48).
    /// Default: 1 TWR/s with `--serve` for a policy with a TWR knob (the person's slider; see
    /// `--knob-at-once`), every value at once with `--schedule` (a scripted flight flies its
    /// script).
    #[arg(long, conflicts_with = "knob_at_once")]
    knob_slew: Option<f64>,
    /// With `--serve`: fly every slider value at once, without the default 1 TWR/s limit.
    #[arg(long, requires = "serve", conflicts_with_all = ["knob_slew_up", "knob_slew_down"])]
    knob_at_once: bool,
    /// The slew-rate limit on rises alone (overrides `--knob-slew` for rises).
    #[arg(long)]
    knob_slew_up: Option<f64>,
    /// The slew-rate limit on falls alone (overrides `--knob-slew` for falls).
    #[arg(long)]
    knob_slew_down: Option<f64>,
}

/// The conditioning vector of a policy trained at fixed values
/// (`conditioning.sampling.fixed` in its `env.toml`), or `None` for one trained over a range
/// or without conditioning.
fn fixed_values(env: &quadsim::EnvConfig) -> Option<Vec<f32>> {
    let c = &env.conditioning;
    match c.sampling {
        quadsim::conditioning::ConditioningSampling::Fixed {
            twr,
            view_offset_deg,
        } if c.kind != ConditioningKind::None => {
            let mut v = vec![0.0; c.kind.dim()];
            quadsim::conditioning::Conditioning {
                twr,
                view_offset_deg,
            }
            .write(c.kind, &mut v);
            Some(v)
        }
        _ => None,
    }
}

fn parse_values(s: &str, dim: usize) -> Result<Vec<Vec<f32>>> {
    let mut out = Vec::new();
    for part in s.split(',').filter(|p| !p.trim().is_empty()) {
        let v = parse_list(&part.replace('/', ",")).map_err(anyhow::Error::msg)?;
        if v.len() != dim {
            bail!(
                "value `{part}` has {} components; this policy's conditioning has {dim}",
                v.len()
            );
        }
        out.push(v.into_iter().map(|x| x as f32).collect());
    }
    if out.is_empty() {
        bail!("--values is empty");
    }
    Ok(out)
}

fn main() -> Result<()> {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let a = Args::parse();
    let mut lp = LoadedPolicy::load_or_default(a.policy.as_deref()).with_context(|| {
        format!(
            "loading {}",
            a.policy.as_deref().map_or_else(
                || "the shipped default (embedded)".into(),
                |p| p.display().to_string()
            )
        )
    })?;
    if let Some(t) = &a.track {
        lp.env.track = parse_track(t);
    }
    if let Some(f) = &a.airframe {
        lp.describe_airframe_file(f)?;
    }
    if let Some(t) = a.max_time {
        if !(t.is_finite() && t > 0.0) {
            bail!("--max-time must be a positive number of seconds, got {t}");
        }
    }
    let mut slew = SlewLimiter::from_rates(
        a.knob_slew_up.or(a.knob_slew),
        a.knob_slew_down.or(a.knob_slew),
    )?;
    let twr_knob = matches!(
        lp.env.conditioning.kind,
        ConditioningKind::Twr | ConditioningKind::TwrView
    );
    if slew.is_none() && a.serve.is_some() && twr_knob && !a.knob_at_once {
        slew = Some(SlewLimiter::new(LIVE_KNOB_SLEW_TWR_PER_S)?);
    }
    if slew.is_some() && a.schedule.is_none() && a.serve.is_none() {
        bail!("--knob-slew applies to --schedule and --serve (values switch at gate passes)");
    }
    if let Some(addr) = a.serve {
        let opts = ServeOptions {
            addr,
            allow_remote: a.allow_remote,
            live: LiveSettings {
                max_flight_s: a.max_time.unwrap_or(600.0),
                knob_slew: slew,
                ..LiveSettings::default()
            },
        };
        return Ok(serve(lp, &opts)?);
    }
    let kind = lp.env.conditioning.kind;
    let dim = kind.dim();
    if a.laps_per_value == 0 {
        bail!("--laps-per-value must be >= 1");
    }
    // The knob: either values switched at lap boundaries, or a time schedule.
    let values = match (&a.schedule, &a.values) {
        (Some(_), Some(_)) => bail!("give either --schedule or --values, not both"),
        (Some(s), None) => {
            if s.dim() != dim {
                bail!(
                    "the schedule has {} components; this policy's conditioning has {dim}",
                    s.dim()
                );
            }
            None
        }
        (None, Some(v)) => Some(parse_values(v, dim)?),
        // a policy trained at fixed values (a fixed-TWR reference) flies those by default:
        // turning a knob it never saw would only show it crash
        (None, None) => Some(match (fixed_values(&lp.env), kind) {
            (Some(v), _) => vec![v],
            (None, ConditioningKind::Twr) => parse_values("4.5,3.6,2.7,1.8", 1)?,
            (None, ConditioningKind::View) => parse_values("-30,0,30", 1)?,
            (None, ConditioningKind::TwrView) => parse_values("4.5/0,3.0/0,3.0/30", 2)?,
            (None, ConditioningKind::None) => vec![vec![]],
        }),
    };
    let total_laps = values
        .as_ref()
        .map(|v| v.len() * a.laps_per_value)
        .unwrap_or(usize::MAX);
    let settings = FlightSettings {
        laps: total_laps,
        max_time_s: a.max_time.unwrap_or(60.0),
    };
    settings
        .validate()
        .context("--max-time must be in (0, 3600] s")?;
    // Every knob value the flight will use, against the policy's trained range.
    let knob_values: Vec<Vec<f32>> = match (&values, &a.schedule) {
        (Some(v), _) => v.clone(),
        (None, Some(s)) => s.points().iter().map(|(_, v)| v.clone()).collect(),
        (None, None) => vec![],
    };
    for v in &knob_values {
        if let Some(w) = lp.check_conditioning(v).context("the knob values")? {
            eprintln!("warning: {w}");
        }
    }
    let mut env = flight_env(&lp.env, &settings).context("building the environment")?;
    let mut samples: Vec<TrajectorySample> = Vec::new();
    let lpv = a.laps_per_value;
    let mut schedule = |t: f64, laps: usize| -> Vec<f32> {
        match (&values, &a.schedule) {
            (Some(v), _) => v[(laps / lpv).min(v.len() - 1)].clone(),
            (None, Some(s)) => SlewLimiter::flown(slew.as_mut(), t, s.value_at(t)),
            (None, None) => vec![],
        }
    };
    let mut actor = lp.actor();
    let summary = fly(&mut env, &mut actor, &settings, &mut schedule, &mut |s| {
        samples.push(s.clone())
    })?;

    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let csv_path = a.out.join("trajectory.csv");
    let mut w = csv::Writer::from_path(&csv_path)
        .with_context(|| format!("creating {}", csv_path.display()))?;
    for s in &samples {
        w.serialize(s)?;
    }
    w.flush()?;

    // Laps: lap k (0-based) runs between the k-th and (k+1)-th completed gate-1 passes; its
    // knob value is the one in force on its first step after the opening pass.
    println!(
        "policy {} ({}), track {}",
        lp.label,
        lp.policy.architecture(),
        env.track().name
    );
    println!(
        "{:>4} {:>14} {:>10} {:>12} {:>9} {:>9}",
        "lap", "knob", "lap [s]", "max v [m/s]", "head deg", "yaw deg"
    );
    let mut per_lap: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    for (k, lap_t) in summary.lap_times.iter().enumerate() {
        // The first sample with `laps == k` is the step during which gate 1 was passed; its
        // knob was set before the pass, so it belongs to the previous lap.
        let lap_samples: Vec<&TrajectorySample> =
            samples.iter().filter(|s| s.laps == k).skip(1).collect();
        let first = lap_samples.first();
        let knob = first
            .map(|s| {
                if s.cond1.is_nan() {
                    format!("{:.2}", s.cond0)
                } else {
                    format!("{:.2}/{:.0}", s.cond0, s.cond1)
                }
            })
            .unwrap_or_default();
        let changed = lap_samples.windows(2).any(|w| {
            w[0].cond0 != w[1].cond0 || (w[0].cond1 != w[1].cond1 && !w[0].cond1.is_nan())
        });
        let vmax = lap_samples.iter().map(|s| s.speed).fold(0.0, f64::max);
        let n = lap_samples.len().max(1) as f64;
        let head = lap_samples.iter().map(|s| s.heading_error_deg).sum::<f64>() / n;
        let yaw = lap_samples.iter().map(|s| s.view_yaw_deg).sum::<f64>() / n;
        println!(
            "{:>4} {:>14} {:>10.3} {:>12.2} {:>9.2} {:>9.2}{}",
            k + 1,
            knob,
            lap_t,
            vmax,
            head,
            yaw,
            if changed {
                "  (knob turned during this lap)"
            } else {
                ""
            }
        );
        // The first lap of a flight includes only the part after the opening gate-1 pass.
        per_lap.push((
            format!("lap {} @ {knob}", k + 1),
            lap_samples
                .iter()
                .map(|s| (s.lap_progress, s.speed))
                .collect(),
        ));
    }
    if summary.crashed {
        println!(
            "crashed at t = {:.2} s ({})",
            summary.flight_time,
            summary.crash.clone().unwrap_or_default()
        );
    } else if summary.lap_times.len() < total_laps && values.is_some() {
        println!("time limit reached after {} laps", summary.lap_times.len());
    }
    println!(
        "max speed {:.2} m/s, max acceleration {:.2} m/s^2, mean heading error {:.2} deg",
        summary.max_speed, summary.max_accel, summary.mean_heading_error_deg
    );

    let gates: Vec<GateGlyph> = env
        .track()
        .gates
        .iter()
        .map(|g| GateGlyph {
            x: g.center[0],
            y: g.center[1],
            yaw: g.heading_deg.to_radians(),
            width: g.opening,
        })
        .collect();
    let xyv: Vec<(f64, f64, f64)> = samples.iter().map(|s| (s.px, s.py, s.speed)).collect();
    let top = a.out.join("top_view.png");
    track_top_view(
        &top,
        &format!("{} - {}", env.track().name, lp.label),
        &gates,
        &xyv,
    )?;
    // Speed over lap progress: the last lap flown at each knob value (steady state).
    let mut series: Vec<Series> = Vec::new();
    for (name, pts) in per_lap.into_iter().rev() {
        let knob = name.split(" @ ").nth(1).unwrap_or("").to_string();
        if !series.iter().any(|s| s.name == knob) {
            series.push(Series {
                name: knob,
                points: pts,
            });
        }
    }
    series.reverse();
    let sp = a.out.join("speed_vs_progress.png");
    line_chart(
        &sp,
        "Speed over lap progress per knob value",
        "lap progress [-]",
        "speed [m/s]",
        &series,
    )?;
    println!(
        "wrote {}, {}, {}",
        csv_path.display(),
        top.display(),
        sp.display()
    );
    if matches!(kind, ConditioningKind::View | ConditioningKind::TwrView) {
        // The viewing knob over time: commanded offset, the yaw offset flown, the heading error.
        let offset = |s: &TrajectorySample| {
            if kind == ConditioningKind::View {
                s.cond0
            } else {
                s.cond1
            }
        };
        let series = vec![
            Series {
                name: "commanded offset".into(),
                points: samples.iter().map(|s| (s.t, offset(s) as f64)).collect(),
            },
            Series {
                name: "yaw offset flown".into(),
                points: samples.iter().map(|s| (s.t, s.view_yaw_deg)).collect(),
            },
            Series {
                name: "heading error".into(),
                points: samples.iter().map(|s| (s.t, s.heading_error_deg)).collect(),
            },
        ];
        let vp = a.out.join("view_vs_time.png");
        line_chart(
            &vp,
            "Viewing direction over the flight",
            "time [s]",
            "angle [deg]",
            &series,
        )?;
        println!("wrote {}", vp.display());
    }
    Ok(())
}
