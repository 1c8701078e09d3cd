//! Host time per `act` call of the deployment forward on a policy file (a plain timed loop).
//!
//! `cargo run --release -p ucnc-policies --example deploy_timing -- [policy.safetensors]`
//! (default: the shipped `racing/assets/default/policy.safetensors`). Times
//! `DeployPolicy::act` (the raw mean, as training and distillation use it) and, on the same
//! file read with `ucnc_deploy::Policy::from_bytes`, the deploy crate's checked
//! `Policy::act` and raw `Policy::mean`, for every kernel the CPU has, over 64 prepared rows
//! (knobs across the trained range), 7 repetitions of 200 000 calls each; prints the median
//! and the fastest repetition in ns per call. `BENCHMARKS.md` ("no_std deployment crate")
//! compares it with the `DeployPolicy` that predates the deploy crate.

use std::path::PathBuf;
use std::time::Instant;

use ucnc_policies::{DeployPolicy, Kernel, Policy};

/// Median and minimum of 7 repetitions of `calls` calls of `f`, in ns per call.
fn time(calls: usize, mut f: impl FnMut(usize)) -> (f64, f64) {
    for i in 0..calls / 10 {
        f(i);
    }
    let mut reps: Vec<f64> = (0..7)
        .map(|_| {
            let t = Instant::now();
            for i in 0..calls {
                f(i);
            }
            t.elapsed().as_secs_f64() * 1e9 / calls as f64
        })
        .collect();
    reps.sort_by(f64::total_cmp);
    (reps[3], reps[0])
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = std::env::args()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("../racing/assets/default/policy.safetensors")
        });
    let p = Policy::load(&path)?;
    let cfg = p.config();
    let (n, d, a) = (cfg.obs_dim, cfg.cond_dim(), cfg.action_dim);
    let norm = p.core().normalizer();
    let rows = 64;
    let mut obs = Vec::with_capacity(rows * n);
    let mut cond = Vec::with_capacity(rows * d);
    for r in 0..rows {
        for i in 0..n {
            obs.push(norm.mean()[i] + norm.std()[i] * ((r * n + i) as f32 * 0.37).sin());
        }
        for range in &cfg.conditioning.ranges {
            cond.push(range.lo + (range.hi - range.lo) * (r as f32 / (rows - 1) as f32));
        }
    }
    let mut out = vec![0f32; a];
    let calls = 200_000;
    println!("{}: {} obs, {d} knobs, {a} actions", path.display(), n);
    let mut dp = DeployPolicy::from_policy(&p)?;
    for kernel in [Kernel::Avx512, Kernel::Avx2, Kernel::Portable] {
        if dp.set_kernel(kernel).is_err() {
            println!("{kernel:?}: not supported by this CPU");
            continue;
        }
        let (med, min) = time(calls, |i| {
            let r = i % rows;
            dp.act(
                &obs[r * n..(r + 1) * n],
                &cond[r * d..(r + 1) * d],
                &mut out,
            )
            .expect("act");
            std::hint::black_box(&out);
        });
        println!("DeployPolicy::act {kernel:?}: median {med:.1} ns, min {min:.1} ns per call");
    }
    let mut crate_policy = ::deploy::Policy::from_bytes(&std::fs::read(&path)?)?;
    for kernel in [Kernel::Avx512, Kernel::Avx2, Kernel::Portable] {
        if crate_policy.set_kernel(kernel).is_err() {
            continue;
        }
        for checked in [true, false] {
            let (med, min) = time(calls, |i| {
                let r = i % rows;
                let (o, z) = (&obs[r * n..(r + 1) * n], &cond[r * d..(r + 1) * d]);
                if checked {
                    crate_policy.act(o, z, &mut out).expect("act");
                } else {
                    crate_policy.mean(o, z, &mut out).expect("mean");
                }
                std::hint::black_box(&out);
            });
            let what = if checked { "act " } else { "mean" };
            println!(
                "ucnc_deploy::Policy::{what} {kernel:?}: median {med:.1} ns, min {min:.1} ns per call"
            );
        }
    }
    Ok(())
}
