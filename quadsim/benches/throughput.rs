//! Throughput benchmark (a bench binary that prints figures; no assertions).
//!
//! `cargo bench -p ucnc-quadsim --bench throughput` prints:
//! 1. physics steps per second on one core: RK4 (1 ms) with the body-rate controller and the
//!    default residual in the loop (`Quadrotor::step_ctbr`);
//! 2. the same through a single `RaceEnv` (50 Hz policy, 20 physics steps per env step,
//!    gate and box checks, reward, observation);
//! 3. `RaceVecEnv` with 100 envs (default config: Split-S, 50 Hz, 1 ms physics, residual and
//!    controller on) on 1 and 2 rayon threads: env steps/s and physics steps/s.

use nalgebra::Vector3;
use std::hint::black_box;
use std::time::Instant;
use ucnc_quadsim::{EnvConfig, QuadParams, QuadState, Quadrotor, RaceEnv, RaceVecEnv, VecEnv};

/// CPU time (user + system, s) of this process from `/proc/self/stat` (Linux, 100 ticks/s);
/// `None` elsewhere. On a shared, overloaded machine wall-clock rates understate the
/// simulator's speed, so every figure is also given per CPU-second.
fn cpu_seconds() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/stat").ok()?;
    // fields after the parenthesized command name; utime and stime are fields 14 and 15
    let rest = &s[s.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ut: f64 = f.get(11)?.parse().ok()?;
    let st: f64 = f.get(12)?.parse().ok()?;
    Some((ut + st) / 100.0)
}

/// Wall and CPU seconds of `f`.
fn timed(f: impl FnOnce()) -> (f64, f64) {
    let c0 = cpu_seconds();
    let t = Instant::now();
    f();
    let wall = t.elapsed().as_secs_f64();
    let cpu = match (c0, cpu_seconds()) {
        (Some(a), Some(b)) if b > a => b - a,
        _ => f64::NAN,
    };
    (wall, cpu)
}

fn physics_one_core() {
    let q = Quadrotor::new(QuadParams::default()).unwrap();
    let p = q.params().clone();
    let mut s = QuadState::at_rest(Vector3::new(0.0, 0.0, 2.0), p.hover_motor_speed());
    let n = 20_000_000u64;
    let (dt, cpu) = timed(|| {
        for k in 0..n {
            // slowly varying set-points so nothing is constant-folded
            let u = (k % 1000) as f64 * 1e-3;
            q.step_ctbr(
                &mut s,
                black_box(9.81 + u),
                &Vector3::new(u, -u, 0.5 * u),
                1e-3,
            );
            if k % 1000 == 999 {
                s = QuadState::at_rest(Vector3::new(0.0, 0.0, 2.0), p.hover_motor_speed());
            }
        }
    });
    black_box(&s);
    println!(
        "physics (step_ctbr, RK4 1 ms, controller + residual), 1 thread: {:.2} M physics steps/s wall ({:.1} ns/step), {:.2} M per CPU-second ({n} steps)",
        n as f64 / dt / 1e6,
        dt / n as f64 * 1e9,
        n as f64 / cpu / 1e6
    );
}

fn actions(k: usize, n: usize) -> Vec<f32> {
    (0..n * 4)
        .map(|i| {
            let x = (((i * 7919 + k * 104_729) % 1000) as f32 / 1000.0 - 0.5) * 0.2;
            if i % 4 == 0 {
                -0.5 + x
            } else {
                x
            }
        })
        .collect()
}

fn single_env() {
    let mut env = RaceEnv::new(EnvConfig::default()).unwrap();
    env.reset(0);
    let steps = 200_000;
    let acts: Vec<Vec<f32>> = (0..64).map(|k| actions(k, 1)).collect();
    let mut obs = vec![0.0f32; env.obs_dim()];
    let (dt, cpu) = timed(|| {
        for k in 0..steps {
            let a = &acts[k % 64];
            let r = env.step(&[a[0], a[1], a[2], a[3]]);
            if r.terminated || r.truncated {
                env.reset_episode();
            }
            env.write_observation(&mut obs);
        }
    });
    black_box(&obs);
    let sub = env.config().substeps() as f64;
    println!(
        "single RaceEnv, 1 thread: {:.0} env steps/s = {:.2} M physics steps/s wall; {:.0} env steps per CPU-second",
        steps as f64 / dt,
        steps as f64 * sub / dt / 1e6,
        steps as f64 / cpu
    );
}

fn vec_env(threads: usize) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let n = 100;
        let mut v = RaceVecEnv::new(EnvConfig::default(), n).unwrap();
        v.reset(0);
        let acts: Vec<Vec<f32>> = (0..64).map(|k| actions(k, n)).collect();
        for k in 0..200 {
            v.step(&acts[k % 64]).expect("100 actions");
        }
        let steps = 4000;
        let mut episodes = 0;
        let (dt, cpu) = timed(|| {
            for k in 0..steps {
                v.step(&acts[k % 64]).expect("100 actions");
                episodes += v.terminated().iter().zip(v.truncated()).filter(|(a, b)| **a || **b).count();
            }
        });
        let env_steps = (steps * n) as f64;
        println!(
            "RaceVecEnv 100 envs, {threads} thread(s): {:.0} env steps/s = {:.2} M physics steps/s wall; {:.0} env steps = {:.2} M physics steps per CPU-second ({episodes} episodes ended)",
            env_steps / dt,
            env_steps * 20.0 / dt / 1e6,
            env_steps / cpu,
            env_steps * 20.0 / cpu / 1e6
        );
    });
}

fn main() {
    // `cargo bench` passes --bench; ignore arguments.
    println!(
        "load average before the run: {}",
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );
    physics_one_core();
    single_env();
    vec_env(1);
    vec_env(2);
}
