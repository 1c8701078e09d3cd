//! Train a user-conditioned drone-racing policy with PPO.
//!
//! ```sh
//! cargo run --release -p ucnc-racing-cli --bin train -- --arch film*-c --track split-s \
//!     --cond twr --twr-range 1.6,4.5 --steps 10000000 --seed 0 --out runs/filmstar-splits
//! ```
//! Every flag can also come from a TOML file (`--config run.toml`, a `TrainConfig`); flags
//! given on the command line override the file. Interrupted runs continue with `--resume`.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Parser;
use mimalloc::MiMalloc;
use policies::ForwardBackend;
use quadsim::ConditioningSampling;
use racing::parse::{parse_cond_kind, parse_range, parse_track};
use racing::train::{config_diff, run_training, RunOptions, TrainConfig, RESUMABLE_FIELDS};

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
    /// Train for this airframe (a TOML file of `quadsim::QuadParams` fields, e.g.
    /// `racing/airframes/agilicious.toml`): it replaces `[env.params]` of the config.
    #[arg(long)]
    airframe: Option<PathBuf>,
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
    /// Continue the run in `--out` from its checkpoint. `--steps` may extend (or shorten) it;
    /// any other flag must agree with the run's `train.toml` or the resume is refused.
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
    /// run's env.toml beside `--out`, the file can be given to `eval` / `fly`). Must be a
    /// `*.safetensors` path that is not the checkpoint and holds no other kind of file.
    #[arg(long)]
    export_policy: Option<PathBuf>,
}

fn build_config(a: &Args) -> Result<TrainConfig> {
    let c = match &a.config {
        Some(p) => TrainConfig::from_toml_file(p)?,
        None => TrainConfig::default(),
    };
    let c = apply_flags(c, a)?;
    c.validate()?;
    Ok(c)
}

/// `c` with the flags given on the command line applied.
fn apply_flags(mut c: TrainConfig, a: &Args) -> Result<TrainConfig> {
    if let Some(s) = &a.arch {
        c = c.with_architecture(s.parse().map_err(anyhow::Error::msg)?);
    }
    if let Some(s) = &a.track {
        c.env.track = parse_track(s);
    }
    if let Some(f) = &a.airframe {
        c.env.params = racing::airframe::read_airframe(f)?;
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
    Ok(c.with_absolute_paths()?)
}

/// The config of a resumed run: the run's `train.toml` with the flags (or `--config` file)
/// given applied. Only `RESUMABLE_FIELDS` (e.g. `--steps`) may change; a flag that would change
/// anything else (`--envs`, `--seed`, `--arch`, ...) is refused, naming the field, instead of
/// being silently ignored.
fn resume_config(a: &Args) -> Result<TrainConfig> {
    let path = a.out.join("train.toml");
    let stored = TrainConfig::from_toml_file(&path)
        .with_context(|| format!("--resume: reading the run config in {}", a.out.display()))?;
    let asked = match &a.config {
        Some(_) => build_config(a)?,
        None => apply_flags(stored.clone(), a)?,
    };
    let diff = config_diff(&stored, &asked, &RESUMABLE_FIELDS);
    if !diff.is_empty() {
        bail!(
            "--resume: the flags or --config would change {} of the run in {} (see {}); a \
             resumed run keeps its settings and may change only {}. Start a new run (another \
             --out, or --overwrite) to change them",
            diff.join(", "),
            a.out.display(),
            path.display(),
            RESUMABLE_FIELDS.join(", ")
        );
    }
    if asked.total_steps != stored.total_steps {
        eprintln!(
            "--resume: total steps {} -> {} (applied)",
            stored.total_steps, asked.total_steps
        );
    }
    asked.validate()?;
    Ok(asked)
}

fn main() -> Result<()> {
    racing_cli::default_threads_to_all_cores();
    let args = Args::parse();
    if let Some(file) = &args.export_policy {
        let steps = racing::train::export_checkpoint_policy(&args.out, file)?;
        println!("exported the policy at step {steps} to {}", file.display());
        return Ok(());
    }
    let cfg = if args.resume {
        resume_config(&args)?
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
    if let Some(s) = r.eval_wall_s {
        eprintln!("of which evaluation during training: {s:.1} s");
    }
    if let Some(b) = &r.best {
        eprintln!(
            "best evaluation so far: update {} ({} steps), {} of {} points failed{}, geometric-mean lap {}",
            b.update,
            b.global_step,
            b.failed,
            b.points,
            if b.walks > 0 {
                format!(", {} of {} knob walks crashed", b.walks_crashed, b.walks)
            } else {
                String::new()
            },
            b.geo_mean_lap_s
                .map_or("-".to_string(), |t| format!("{t:.3} s"))
        );
    }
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
