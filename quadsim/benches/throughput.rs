//! Throughput benchmark (a bench binary that prints figures; no assertions).
//!
//! `cargo bench -p quadsim --bench throughput` prints:
//! 1. physics steps per second on one core: RK4 (1 ms) with the body-rate controller and the
//!    default residual in the loop (`Quadrotor::step_ctbr`);
//! 2. the same through a single `RaceEnv` (50 Hz policy, 20 physics steps per env step,
//!    gate and box checks, reward, observation);
//! 3. `RaceVecEnv` with 100 envs (default config: Split-S, 50 Hz, 1 ms physics, residual and
//!    controller on) on 1 and 2 rayon threads: env steps/s and physics steps/s.

use nalgebra::Vector3;
use quadsim::{EnvConfig, QuadParams, QuadState, Quadrotor, RaceEnv, RaceVecEnv};
use std::hint::black_box;
use std::time::Instant;

fn physics_one_core() {
    let q = Quadrotor::new(QuadParams::default()).unwrap();
    let p = q.params().clone();
    let mut s = QuadState::at_rest(Vector3::new(0.0, 0.0, 2.0), p.hover_motor_speed());
    let n = 20_000_000u64;
    let t = Instant::now();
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
    let dt = t.elapsed().as_secs_f64();
    black_box(&s);
    println!(
        "physics (step_ctbr, RK4 1 ms, controller + residual), 1 core: {:.2} M physics steps/s ({:.1} ns/step, {n} steps)",
        n as f64 / dt / 1e6,
        dt / n as f64 * 1e9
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
    let t = Instant::now();
    for k in 0..steps {
        let a = &acts[k % 64];
        let r = env.step(&[a[0], a[1], a[2], a[3]]);
        if r.terminated || r.truncated {
            env.reset_episode();
        }
        env.write_observation(&mut obs);
    }
    let dt = t.elapsed().as_secs_f64();
    black_box(&obs);
    let sub = env.config().substeps() as f64;
    println!(
        "single RaceEnv, 1 core: {:.0} env steps/s = {:.2} M physics steps/s",
        steps as f64 / dt,
        steps as f64 * sub / dt / 1e6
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
            v.step(&acts[k % 64]);
        }
        let steps = 4000;
        let t = Instant::now();
        let mut episodes = 0;
        for k in 0..steps {
            v.step(&acts[k % 64]);
            episodes += v.episode_infos().len();
        }
        let dt = t.elapsed().as_secs_f64();
        let env_steps = (steps * n) as f64;
        println!(
            "RaceVecEnv 100 envs, {threads} thread(s): {:.0} env steps/s = {:.2} M physics steps/s ({episodes} episodes ended)",
            env_steps / dt,
            env_steps * 20.0 / dt / 1e6
        );
    });
}

fn main() {
    // `cargo bench` passes --bench; ignore arguments.
    physics_one_core();
    single_env();
    vec_env(1);
    vec_env(2);
}
