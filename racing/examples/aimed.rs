//! Fly a TWR-only racing policy with its camera aimed along the viewing direction
//! (`racing::aim`: the body turned about its thrust axis) on a TWR x viewing-offset grid,
//! and print lap time and heading errors per point as CSV.
//!
//! ```sh
//! # the aim (RESULTS.md section 6.2: it does not keep the flight)
//! cargo run --release -p ucnc-racing-cli --example aimed -- --policy racing/assets/exp3 \
//!     --env racing/assets/twr-view --twr-points 4 --view-points 5 --gain 3 --yaw-accel-max 30
//! # the invariance check: a constant added yaw rate instead of the aim
//! cargo run --release -p ucnc-racing-cli --example aimed -- --policy racing/assets/exp3 \
//!     --env racing/assets/twr-view --twr-points 4 --view-points 1 --spin 2
//! ```

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Parser;
use racing::aim::{AimSettings, Aimed};
use racing::distill::DeployTeacher;
use racing::eval::{default_grid, eval_point, FlightSettings};
use racing::run::LoadedPolicy;

#[derive(Parser, Debug)]
#[command(about = "Fly a TWR-only policy with its camera aimed on the TWR x offset grid")]
struct Args {
    /// The racing policy (run folder or policy file; conditioned on TWR or fixed).
    #[arg(long)]
    policy: PathBuf,
    /// A run folder or env.toml conditioned on `twr_view`: the env flown.
    #[arg(long)]
    env: PathBuf,
    /// TWR grid points.
    #[arg(long, default_value_t = 4)]
    twr_points: usize,
    /// Viewing-offset grid points.
    #[arg(long, default_value_t = 5)]
    view_points: usize,
    /// Yaw gain of the aim (1/s).
    #[arg(long, default_value_t = 3.0)]
    gain: f64,
    /// Largest change of the added yaw rate (rad/s^2); none if left out.
    #[arg(long)]
    yaw_accel_max: Option<f64>,
    /// Add this constant yaw rate (rad/s) instead of aiming (the invariance check).
    #[arg(long, allow_hyphen_values = true)]
    spin: Option<f64>,
}

fn main() -> Result<()> {
    let a = Args::parse();
    let racer =
        LoadedPolicy::load(&a.policy).with_context(|| format!("loading {}", a.policy.display()))?;
    let file = if a.env.is_dir() {
        a.env.join("env.toml")
    } else {
        a.env.clone()
    };
    let env = quadsim::EnvConfig::from_toml_file(&file)
        .with_context(|| format!("reading {}", file.display()))?;
    let settings = FlightSettings::default();
    println!("twr,offset_deg,mean_lap_s,crashed,crash,head_deg,yaw_deg,floor_deg");
    for cond in default_grid(&env, a.twr_points, a.view_points) {
        let inner = DeployTeacher::new(&racer.policy, env.conditioning.kind.dim())?;
        let aim = AimSettings {
            gain: a.gain,
            yaw_accel_max: a.yaw_accel_max.unwrap_or(f64::INFINITY),
            spin: a.spin,
        };
        let mut actor = Aimed::new(inner, &env, &racer.env, aim).map_err(anyhow::Error::msg)?;
        let s = eval_point(&env, &cond, &mut actor, &settings)?;
        println!(
            "{},{},{:.3},{},{},{:.1},{:.1},{:.1}",
            cond[0],
            cond[1],
            s.mean_lap_time,
            s.crashed,
            s.crash.unwrap_or_default(),
            s.mean_heading_error_deg,
            s.mean_yaw_error_deg,
            s.mean_heading_floor_deg
        );
    }
    Ok(())
}
