//! `quadsim-replay --params P.toml --input cmds.csv --output states.csv [--mode ctbr] [--dt 0.001]`
//!
//! Replays recorded commands open loop through the quadrotor model and writes the state at
//! every input time. Formats: see `quadsim::replay`. The command line lives here, in
//! `racing-cli`, so the simulator library needs neither `clap` nor `anyhow`.

use anyhow::Context;
use clap::{Parser, ValueEnum};
use quadsim::replay::{parse_commands, replay, write_states, ReplayMode, ReplaySetup};
use quadsim::Quadrotor;
use std::path::{Path, PathBuf};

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
    /// Quadrotor parameters (TOML, `quadsim::QuadParams`); defaults to the paper's platform.
    /// Its `[initial]` table (`quadsim::replay::InitialState`) sets the initial state
    /// (default: at rest at the origin, hover motor speed).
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

/// Whether `a` and `b` name the same file (also through links or `./` spellings). A file that
/// does not exist yet cannot be the input.
fn same_file(a: &Path, b: &Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    if same_file(&args.input, &args.output) {
        anyhow::bail!(
            "--output {} is the input file; choose another output path",
            args.output.display()
        );
    }
    let setup = match &args.params {
        Some(p) => ReplaySetup::from_toml_file(p)?,
        None => ReplaySetup::default(),
    };
    let init = setup.initial_state();
    let quad = Quadrotor::new(setup.params)?;
    let mode = match args.mode {
        Mode::Motors => ReplayMode::Motors,
        Mode::Ctbr => ReplayMode::Ctbr,
    };
    let input = std::fs::File::open(&args.input)
        .with_context(|| format!("opening {}", args.input.display()))?;
    let rows = parse_commands(std::io::BufReader::new(input), mode)
        .with_context(|| format!("reading {}", args.input.display()))?;
    let states = replay(&quad, init, &rows, mode, args.dt)
        .with_context(|| format!("replaying {}", args.input.display()))?;
    let mut csv = Vec::new();
    write_states(&mut csv, &states)
        .with_context(|| format!("writing {}", args.output.display()))?;
    // a failed run never leaves a half-written file
    policies::write_atomic(&args.output, &csv)?;
    eprintln!("wrote {} states to {}", states.len(), args.output.display());
    Ok(())
}
