//! `quadsim-replay --params P.toml --input cmds.csv --output states.csv [--mode ctbr] [--dt 0.001]`
//!
//! Replays recorded commands open loop through the quadrotor model and writes the state at
//! every input time. Formats: see `ucnc_quadsim::replay`.

use anyhow::Context;
use clap::{Parser, ValueEnum};
use std::path::{Path, PathBuf};
use ucnc_quadsim::replay::{parse_commands, replay, write_states, ReplayMode};
use ucnc_quadsim::{QuadParams, QuadState, Quadrotor};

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
    let states = replay(&quad, init, &rows, mode, args.dt)
        .with_context(|| format!("replaying {}", args.input.display()))?;
    // Write next to the output and rename: a failed run never leaves a half-written file.
    let tmp = args.output.with_file_name(format!(
        ".{}.tmp.{}",
        args.output
            .file_name()
            .map(|f| f.to_string_lossy().into_owned())
            .unwrap_or_default(),
        std::process::id()
    ));
    let written = std::fs::File::create(&tmp)
        .with_context(|| format!("creating {}", tmp.display()))
        .and_then(|out| {
            write_states(std::io::BufWriter::new(out), &states)
                .with_context(|| format!("writing {}", args.output.display()))
        })
        .and_then(|()| {
            std::fs::rename(&tmp, &args.output)
                .with_context(|| format!("renaming into {}", args.output.display()))
        });
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written?;
    eprintln!("wrote {} states to {}", states.len(), args.output.display());
    Ok(())
}
