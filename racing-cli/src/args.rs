//! Command-line arguments several binaries take, shared through clap's `#[command(flatten)]`
//! so that each flag is spelled, documented and checked once.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use racing::eval::FlightSettings;
use racing::run::LoadedPolicy;

/// `--policy` (repeatable) and `--label`: the policies a binary flies.
#[derive(Args, Debug, Clone)]
pub struct PolicyArgs {
    /// A run folder (policy.safetensors + env.toml) or a policy file; repeat for several.
    #[arg(long, required = true)]
    pub policy: Vec<PathBuf>,
    /// Labels for the policies, in order (default: folder or file names).
    #[arg(long)]
    pub label: Vec<String>,
    /// Fly every policy on this airframe (a TOML file of `quadsim::QuadParams` fields, e.g.
    /// `racing/airframes/agilicious.toml`) instead of the one in its `env.toml`; what the
    /// policy learned (its action's thrust scale, the thrust adaptation's reference drag)
    /// stays its own (`racing::airframe`).
    #[arg(long)]
    pub airframe: Option<PathBuf>,
}

impl PolicyArgs {
    /// Loads every `--policy`, labelled by `--label` where given.
    pub fn load(&self) -> Result<Vec<LoadedPolicy>> {
        self.policy
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let mut lp =
                    LoadedPolicy::load(p).with_context(|| format!("loading {}", p.display()))?;
                if let Some(l) = self.label.get(i) {
                    lp.label = l.clone();
                }
                if let Some(f) = &self.airframe {
                    lp.describe_airframe_file(f)?;
                }
                Ok(lp)
            })
            .collect()
    }
}

/// `--twr-points` and `--view-points`: the evaluation grid over the trained ranges.
#[derive(Args, Debug, Clone, Copy)]
pub struct GridArgs {
    /// Number of TWR grid points over the training range.
    #[arg(long, default_value_t = 14)]
    pub twr_points: usize,
    /// Number of viewing-offset grid points over the training range.
    #[arg(long, default_value_t = 7)]
    pub view_points: usize,
}

impl GridArgs {
    /// Errors unless both counts are in `[1, 1000]`.
    pub fn validate(&self) -> Result<()> {
        if !(1..=1000).contains(&self.twr_points) || !(1..=1000).contains(&self.view_points) {
            bail!("--twr-points and --view-points must be in [1, 1000]");
        }
        Ok(())
    }
}

/// `--laps` and `--max-time`: how long an evaluation flight lasts.
#[derive(Args, Debug, Clone, Copy)]
pub struct FlightArgs {
    /// Laps per evaluation flight.
    #[arg(long, default_value_t = 3)]
    pub laps: usize,
    /// Maximum evaluation flight time (s).
    #[arg(long, default_value_t = 40.0)]
    pub max_time: f64,
}

impl FlightArgs {
    /// The flight settings, checked ([`FlightSettings::validate`]).
    pub fn settings(&self) -> Result<FlightSettings> {
        let s = FlightSettings {
            laps: self.laps,
            max_time_s: self.max_time,
        };
        s.validate()
            .context("--laps must be >= 1 and --max-time in (0, 3600] s")?;
        Ok(s)
    }
}

/// The policies, the grid and the flights of an evaluation (`eval`, `robustness`).
#[derive(Args, Debug, Clone)]
pub struct EvaluationArgs {
    #[command(flatten)]
    #[allow(missing_docs)]
    pub policies: PolicyArgs,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub grid: GridArgs,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub flight: FlightArgs,
}
