//! Export a trained policy as an ONNX model for Python and C++ robot stacks.
//!
//! ```sh
//! cargo run --release -p ucnc-racing-cli --bin export -- --policy racing/assets/default \
//!     --onnx runs/policy.onnx
//! ```
//! The graph (`racing::onnx`) takes `obs` float32 `[N, obs_dim]` (raw observations) and
//! `cond` float32 `[N, cond_dim]` (raw knob values) and gives `action` float32
//! `[N, action_dim]`: the normalizer, the conditioning encoding (knobs clamped into their
//! trained ranges) and the network inside, the mean action clamped to `[-1, 1]`, as
//! `ucnc_deploy`'s checked `act` computes it.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Parser;
use mimalloc::MiMalloc;

#[global_allocator]
static GLOBAL: MiMalloc = MiMalloc;

#[derive(Parser, Debug)]
#[command(about = "Export a trained policy as an ONNX model", long_about = None)]
struct Args {
    /// A run folder (holding policy.safetensors) or a policy file.
    #[arg(long)]
    policy: PathBuf,
    /// The ONNX file to write (atomically; an existing file is replaced).
    #[arg(long)]
    onnx: PathBuf,
}

fn main() -> Result<()> {
    let a = Args::parse();
    let file = if a.policy.is_dir() {
        a.policy.join("policy.safetensors")
    } else {
        a.policy.clone()
    };
    if !file.is_file() {
        bail!(
            "{}: no policy file (expected a run folder holding policy.safetensors, or a policy file)",
            file.display()
        );
    }
    if a.onnx.is_dir() {
        bail!("--onnx {} is a folder; give a file name", a.onnx.display());
    }
    if let Some(dir) = a.onnx.parent().filter(|d| !d.as_os_str().is_empty()) {
        if !dir.is_dir() {
            bail!(
                "--onnx {}: the folder {} does not exist",
                a.onnx.display(),
                dir.display()
            );
        }
    }
    let summary = racing::onnx::export_to_file(&file, &a.onnx)
        .with_context(|| format!("exporting {}", file.display()))?;
    println!(
        "wrote {} ({} bytes): {} policy, inputs obs [N, {}] and cond [N, {}], output action [N, {}], opset {}",
        a.onnx.display(),
        summary.bytes,
        summary.architecture,
        summary.obs_dim,
        summary.cond_dim,
        summary.action_dim,
        racing::onnx::OPSET
    );
    Ok(())
}
