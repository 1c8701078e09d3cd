//! Benchmark of the 128-wide film*-c policy (issue 3 "Must show"): batch-1 latency of the
//! deployment path and of the candle path, batch-100 candle forward, and one training step
//! (policy + value forward, backward and AdamW) at batch 4096. Prints figures; asserts nothing.
//!
//! Run: `cargo bench -p ucnc-policies --bench policy_bench` (env `RAYON_NUM_THREADS`, default: every core,
//! is set before the first candle matmul, docs/DESIGN.md section 7).

use std::alloc::{GlobalAlloc, Layout};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use ucnc_policies::{
    Architecture, ConditionedPolicy, DeployPolicy, Kernel, Policy, PolicyConfig, ValueConfig,
    ValueFunction, ValueNet,
};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);
static MI: mimalloc::MiMalloc = mimalloc::MiMalloc;

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        MI.alloc(l)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        MI.dealloc(p, l)
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        MI.alloc_zeroed(l)
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        MI.realloc(p, l, n)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// On-CPU time of this thread in ns (Linux `/proc/thread-self/schedstat`), if readable.
fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

/// Per-call times in seconds over `reps` repetitions of `iters` calls:
/// (median wall, min wall, median on-CPU time of this thread).
struct Timing {
    wall_median: f64,
    wall_min: f64,
    cpu_median: Option<f64>,
}

impl std::fmt::Display for Timing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (unit, k) = if self.wall_median < 1e-3 {
            ("us", 1e6)
        } else {
            ("ms", 1e3)
        };
        write!(
            f,
            "median {:.3} {unit}, min {:.3} {unit}",
            self.wall_median * k,
            self.wall_min * k
        )?;
        if let Some(c) = self.cpu_median {
            write!(f, ", on-CPU median {:.3} {unit}", c * k)?;
        }
        Ok(())
    }
}

fn time<F: FnMut()>(reps: usize, iters: usize, mut f: F) -> Timing {
    for _ in 0..iters.min(1000) {
        f();
    }
    let mut wall = Vec::new();
    let mut cpu = Vec::new();
    for _ in 0..reps {
        let c0 = thread_cpu_ns();
        let t = Instant::now();
        for _ in 0..iters {
            f();
        }
        wall.push(t.elapsed().as_secs_f64() / iters as f64);
        if let (Some(a), Some(b)) = (c0, thread_cpu_ns()) {
            cpu.push((b - a) as f64 * 1e-9 / iters as f64);
        }
    }
    wall.sort_by(|a, b| a.total_cmp(b));
    cpu.sort_by(|a, b| a.total_cmp(b));
    Timing {
        wall_median: wall[wall.len() / 2],
        wall_min: wall[0],
        cpu_median: (cpu.len() == reps).then(|| cpu[cpu.len() / 2]),
    }
}

fn rows(b: usize, n: usize, lo: f32, hi: f32, seed: u32) -> candle_core::Result<Tensor> {
    let v: Vec<f32> = (0..b * n)
        .map(|i| {
            let h = (i as u32 ^ seed).wrapping_mul(2654435761);
            lo + (hi - lo) * (h >> 8) as f32 / (1u32 << 24) as f32
        })
        .collect();
    Tensor::from_vec(v, (b, n), &Device::Cpu)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    if std::env::var("RAYON_NUM_THREADS").is_err() {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        std::env::set_var("RAYON_NUM_THREADS", cores.to_string());
    }
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_default();
    // BENCH_ONLY=train skips the batch-1/100 part; BENCH_ONLY=policy_bwd runs only the
    // policy forward+backward (profiling aids).
    let obs_dim: usize = std::env::var("BENCH_OBS_DIM")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(18);
    let cfg = PolicyConfig::new(
        Architecture::FilmStarC,
        obs_dim,
        4,
        ucnc_policies::ConditioningSpec::continuous(vec![ucnc_policies::CondRange::new(1.6, 4.5)]),
    );
    let policy = Policy::new(&cfg, 0)?;
    let value = ValueNet::new(&ValueConfig::for_policy(&cfg), 1)?;
    println!(
        "film*-c policy: obs {obs_dim}, cond 1 (TWR), hidden {}, actions {}; value hidden {}; RAYON_NUM_THREADS={threads}",
        cfg.hidden,
        cfg.action_dim,
        4 * cfg.hidden
    );

    let only = std::env::var("BENCH_ONLY").unwrap_or_default();
    let only_train = only == "train";
    if only == "policy_bwd" {
        // Profiling aid: only the policy forward+backward at batch 4096.
        let o = rows(4096, obs_dim, -1.0, 1.0, 5)?;
        let z = rows(4096, 1, 1.6, 4.5, 6)?;
        let acts = rows(4096, 4, -1.0, 1.0, 7)?;
        let t = time(20, 3, || {
            let _ = policy
                .distribution(&o, &z)
                .and_then(|d| d.log_prob(&acts)?.mean_all()?.backward());
        });
        println!("policy forward+backward, batch 4096: {t}");
        return Ok(());
    }
    if !only_train {
        batch_one_and_hundred(&policy, obs_dim)?;
    }
    train_step(&policy, &value, obs_dim)
}

fn batch_one_and_hundred(
    policy: &Policy,
    obs_dim: usize,
) -> Result<(), Box<dyn std::error::Error>> {
    // 1. deployment path, batch 1
    let mut d = DeployPolicy::from_policy(policy)?;
    let obs: Vec<f32> = (0..obs_dim).map(|i| (i as f32 * 0.37).sin()).collect();
    let mut action = [0f32; 4];
    let mut k = 0u32;
    for kernel in [Kernel::Avx512, Kernel::Avx2, Kernel::Portable] {
        if d.set_kernel(kernel).is_err() {
            println!("deploy act: {kernel:?} kernel not supported on this CPU");
            continue;
        }
        let before = ALLOCS.load(Ordering::SeqCst);
        let calls = 2_000_000;
        for _ in 0..calls {
            k = k.wrapping_add(1);
            d.act(&obs, &[1.6 + (k % 290) as f32 * 0.01], &mut action)?;
        }
        let allocs = ALLOCS.load(Ordering::SeqCst) - before;
        let t = time(7, 200_000, || {
            k = k.wrapping_add(1);
            let _ = d.act(&obs, &[1.6 + (k % 290) as f32 * 0.01], &mut action);
        });
        println!(
            "deploy act, batch 1 ({kernel:?} kernel): {t} per action; heap allocations in {calls} calls: {allocs}"
        );
    }
    std::hint::black_box(action);

    // 2. candle path, batch 1 and batch 100
    for b in [1usize, 100] {
        let o = rows(b, obs_dim, -1.0, 1.0, 3)?;
        let z = rows(b, 1, 1.6, 4.5, 4)?;
        let iters = if b == 1 { 20_000 } else { 2_000 };
        let t = time(5, iters, || {
            let _ = std::hint::black_box(policy.mean(&o, &z));
        });
        println!("candle mean, batch {b}: {t} per forward");
    }

    Ok(())
}

fn train_step(
    policy: &Policy,
    value: &ValueNet,
    obs_dim: usize,
) -> Result<(), Box<dyn std::error::Error>> {
    // 3. one training step at batch 4096
    let b = 4096;
    let o = rows(b, obs_dim, -1.0, 1.0, 5)?;
    let z = rows(b, 1, 1.6, 4.5, 6)?;
    let acts = rows(b, 4, -1.0, 1.0, 7)?;
    let adv = rows(b, 1, -1.0, 1.0, 8)?.squeeze(1)?;
    let ret = rows(b, 1, -1.0, 1.0, 9)?.squeeze(1)?;
    let mut vars: Vec<candle_core::Var> = policy.named_vars().into_iter().map(|(_, v)| v).collect();
    vars.extend(value.named_vars().into_iter().map(|(_, v)| v));
    let mut opt = AdamW::new(
        vars,
        ParamsAdamW {
            lr: 3e-4,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let mut step = || -> candle_core::Result<()> {
        let dist = policy.distribution(&o, &z)?;
        let pg = (dist.log_prob(&acts)? * &adv)?.mean_all()?.neg()?;
        let v = value.value(&o, &z)?;
        let vl = (v - &ret)?.sqr()?.mean_all()?;
        let loss = ((pg + (vl * 0.5)?)? - (dist.entropy()? * 0.0)?)?;
        opt.backward_step(&loss)
    };
    step()?;
    let t = time(5, 3, || {
        let _ = step();
    });
    println!("training step (policy+value fwd, bwd, AdamW), batch {b}: {t} (on-CPU counts the main thread only)");
    // Breakdown.
    let t = time(5, 3, || {
        let _ = policy.mean(&o, &z);
    });
    println!("  policy forward, batch {b}: {t}");
    let t = time(5, 3, || {
        let _ = value.value(&o, &z);
    });
    println!("  value forward, batch {b}: {t}");
    let t = time(5, 3, || {
        let _ = policy
            .distribution(&o, &z)
            .and_then(|d| d.log_prob(&acts)?.mean_all()?.backward());
    });
    println!("  policy forward+backward, batch {b}: {t}");
    let t = time(5, 3, || {
        let _ = value
            .value(&o, &z)
            .and_then(|v| (v - &ret)?.sqr()?.mean_all()?.backward());
    });
    println!("  value forward+backward, batch {b}: {t}");
    Ok(())
}
