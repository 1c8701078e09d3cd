//! Train a user-conditioned drone-racing policy with PPO.
//!
//! ```sh
//! cargo run --release -p examples --bin train -- --arch film*-c --track split-s \
//!     --cond twr --twr-range 1.6,4.5 --steps 10000000 --seed 0 --out runs/filmstar-splits
//! ```
//! Every flag can also come from a TOML file (`--config run.toml`, a `TrainConfig`); flags
//! given on the command line override the file. Interrupted runs continue with `--resume`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Parser;
use examples::cli::{parse_cond_kind, parse_range, parse_track};
use examples::train::{run_training, RunOptions, TrainConfig};
use mimalloc::MiMalloc;
use policies::ForwardBackend;
use quadsim::ConditioningSampling;

#[global_allocator]
static GLOBAL: MiMalloc = MiMalloc;

#[derive(Parser, Debug)]
#[command(about = "Train a user-conditioned drone-racing policy with PPO", long_about = None)]
struct Args {
    /// TOML file with a full `TrainConfig` (flags below override it).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Architecture: fixed, naive-c, naive-d, multihead-d, film-c, film*-c, film*-d.
    #[arg(long)]
    arch: Option<String>,
    /// Track: split-s, square, figure-8, or a track TOML file.
    #[arg(long)]
    track: Option<String>,
    /// Conditioning: twr, view, twr-view.
    #[arg(long)]
    cond: Option<String>,
    /// TWR training range `lo,hi`.
    #[arg(long)]
    twr_range: Option<String>,
    /// Viewing-offset training range `lo,hi` in degrees.
    #[arg(long)]
    view_range: Option<String>,
    /// Train at one fixed TWR (a fixed-TWR reference; use with `--arch fixed`).
    #[arg(long)]
    fixed_twr: Option<f64>,
    /// Environment steps to train for.
    #[arg(long)]
    steps: Option<u64>,
    /// Seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Parallel environments.
    #[arg(long)]
    envs: Option<usize>,
    /// Policy hidden width.
    #[arg(long)]
    hidden: Option<usize>,
    /// Value hidden width.
    #[arg(long)]
    value_hidden: Option<usize>,
    /// Output folder for the run.
    #[arg(long, default_value = "runs/train")]
    out: PathBuf,
    /// Continue the run in `--out` from its checkpoint.
    #[arg(long)]
    resume: bool,
    /// Replace an existing run in `--out`.
    #[arg(long)]
    overwrite: bool,
    /// Stop after this many PPO updates in this call (checkpointed; continue with --resume).
    #[arg(long)]
    max_updates: Option<u64>,
    /// Hide the progress bar.
    #[arg(long)]
    no_progress: bool,
    /// Do not train: write the policy of the checkpoint in `--out` to this file (with the
    /// run's env.toml beside `--out`, the file can be given to `eval` / `fly`).
    #[arg(long)]
    export_policy: Option<PathBuf>,
}

fn build_config(a: &Args) -> Result<TrainConfig> {
    let mut c = match &a.config {
        Some(p) => TrainConfig::from_toml_file(p)?,
        None => TrainConfig::default(),
    };
    if let Some(s) = &a.arch {
        c.architecture = s.parse().map_err(anyhow::Error::msg)?;
    }
    if let Some(s) = &a.track {
        c.env.track = parse_track(s);
    }
    if let Some(s) = &a.cond {
        c.env.conditioning.kind = parse_cond_kind(s).map_err(anyhow::Error::msg)?;
    }
    if let Some(s) = &a.twr_range {
        c.env.conditioning.twr_range = parse_range(s).map_err(anyhow::Error::msg)?;
    }
    if let Some(s) = &a.view_range {
        c.env.conditioning.view_range_deg = parse_range(s).map_err(anyhow::Error::msg)?;
    }
    if let Some(t) = a.fixed_twr {
        c.env.conditioning.sampling = ConditioningSampling::Fixed {
            twr: t,
            view_offset_deg: 0.0,
        };
    }
    if let Some(v) = a.steps {
        c.total_steps = v;
    }
    if let Some(v) = a.seed {
        c.seed = v;
    }
    if let Some(v) = a.envs {
        c.num_envs = v;
    }
    if let Some(v) = a.hidden {
        c.hidden = v;
    }
    if let Some(v) = a.value_hidden {
        c.value_hidden = v;
    }
    c.validate()?;
    Ok(c)
}

fn main() -> Result<()> {
    examples::cli::default_threads_to_all_cores();
    let args = Args::parse();
    if let Some(file) = &args.export_policy {
        let steps = examples::train::export_checkpoint_policy(&args.out, file)?;
        println!("exported the policy at step {steps} to {}", file.display());
        return Ok(());
    }
    let cfg = if args.resume && args.config.is_none() && args.arch.is_none() {
        TrainConfig::from_toml_file(&args.out.join("train.toml")).with_context(|| {
            format!("--resume: reading the run config in {}", args.out.display())
        })?
    } else {
        build_config(&args)?
    };
    // With both networks on the fused kernels candle runs only small elementwise ops, and its
    // worker pool spins on the core the kernels want: one candle thread gave 10-15 % more
    // learner throughput in four paired runs (rl/BENCHMARKS.md). Set before candle's first op.
    if cfg.policy_backend == ForwardBackend::Fused
        && cfg.value_backend == ForwardBackend::Fused
        && std::env::var_os("CANDLE_NUM_THREADS").is_none()
    {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    eprintln!(
        "training {} on {:?}, conditioning {:?}, {} steps, seed {}, into {}",
        cfg.architecture,
        cfg.env.track,
        cfg.env.conditioning.kind,
        cfg.total_steps,
        cfg.seed,
        args.out.display()
    );
    let opts = RunOptions {
        resume: args.resume,
        progress_bar: !args.no_progress,
        max_updates: args.max_updates,
        overwrite: args.overwrite,
    };
    let r = run_training(&cfg, &args.out, &opts)?;
    if let Some(m) = &r.summary.last {
        eprintln!(
            "update {}: step {}, mean return {:?}, mean episode length {:?}",
            m.update, m.global_step, m.ep_return_mean, m.ep_length_mean
        );
    }
    eprintln!("wall-clock of this call: {:.1} s", r.summary.wall_s);
    match r.policy_path {
        Some(p) => println!("policy written to {}", p.display()),
        None => println!(
            "paused at {} of {} steps; checkpoint in {} (continue with --resume)",
            r.global_step,
            cfg.total_steps,
            args.out.display()
        ),
    }
    Ok(())
}
