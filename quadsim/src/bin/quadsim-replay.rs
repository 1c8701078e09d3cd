//! `quadsim-replay --params P.toml --input cmds.csv --output states.csv [--mode ctbr] [--dt 0.001]`
//!
//! Replays recorded commands open loop through the quadrotor model and writes the state at
//! every input time. Formats: see `quadsim::replay`.

use anyhow::Context;
use clap::{Parser, ValueEnum};
use quadsim::replay::{parse_commands, replay, write_states, ReplayMode};
use quadsim::{QuadParams, QuadState, Quadrotor};
use std::path::PathBuf;

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Mode {
    /// `t,omega1,omega2,omega3,omega4` commanded motor speeds (rad/s)
    Motors,
    /// `t,thrust,wx,wy,wz` mass-normalized thrust (m/s^2) and body rates (rad/s)
    Ctbr,
}

/// Replay commands through the quadsim dynamics.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Quadrotor parameters (TOML); defaults to the paper's platform. Its `[initial]`
    /// table sets the initial state (default: at rest at the origin, hover motor speed).
    #[arg(long)]
    params: Option<PathBuf>,
    /// Command CSV.
    #[arg(long)]
    input: PathBuf,
    /// Output state CSV.
    #[arg(long)]
    output: PathBuf,
    /// Meaning of the command columns.
    #[arg(long, value_enum, default_value_t = Mode::Motors)]
    mode: Mode,
    /// Largest physics step (s).
    #[arg(long, default_value_t = 0.001)]
    dt: f64,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let params = match &args.params {
        Some(p) => QuadParams::from_toml_file(p)?,
        None => QuadParams::default(),
    };
    let init = QuadState::from_initial(&params);
    let quad = Quadrotor::new(params)?;
    let mode = match args.mode {
        Mode::Motors => ReplayMode::Motors,
        Mode::Ctbr => ReplayMode::Ctbr,
    };
    let input = std::fs::File::open(&args.input)
        .with_context(|| format!("opening {}", args.input.display()))?;
    let rows = parse_commands(std::io::BufReader::new(input), mode)
        .with_context(|| format!("reading {}", args.input.display()))?;
    let states = replay(&quad, init, &rows, mode, args.dt)?;
    let out = std::fs::File::create(&args.output)
        .with_context(|| format!("creating {}", args.output.display()))?;
    write_states(std::io::BufWriter::new(out), &states)
        .with_context(|| format!("writing {}", args.output.display()))?;
    eprintln!("wrote {} states to {}", states.len(), args.output.display());
    Ok(())
}
