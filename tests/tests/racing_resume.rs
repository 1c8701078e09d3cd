//! A racing run stopped after k updates and resumed, on another thread count, equals the
//! uninterrupted run in every logged learning figure: the vector environment's state (every
//! env's vehicle, episode, reset buffers, random streams, plant draw, latency pipeline and
//! noise) travels in the checkpoint.

use policies::Policy;
use quadsim::{ObservationNoise, Randomization};
mod common;

use racing::train::{run_training, RunOptions, TrainConfig};
use std::path::Path;

fn tiny_racing_config() -> TrainConfig {
    let mut c = TrainConfig::tiny(6, 5);
    c.env.episode_time_limit = 0.5; // several episodes per rollout: resets matter
    c.env.action_latency_steps = 5;
    c.env.observation_noise = ObservationNoise {
        position: 0.02,
        velocity: 0.05,
        attitude: 0.01,
        body_rates: 0.05,
    };
    c.env.randomization = Randomization {
        mass: [0.9, 1.1],
        residual: [0.0, 2.0],
        action_latency_steps: [0, 25],
        ..Randomization::default()
    };
    c
}

/// The metrics log without its timing fields (which differ from run to run).
fn learning_figures(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            let m = v.as_object_mut().unwrap();
            for k in [
                "env_steps_per_s",
                "learner_samples_per_s",
                "rollout_s",
                "update_s",
            ] {
                m.remove(k);
            }
            v
        })
        .collect()
}

fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

#[test]
fn stopped_and_resumed_racing_run_equals_the_uninterrupted_one() {
    let cfg = tiny_racing_config();
    let whole = tempfile::tempdir().unwrap();
    in_pool(1, || {
        run_training(&cfg, whole.path(), &RunOptions::default())
    })
    .unwrap();

    let parts = tempfile::tempdir().unwrap();
    let stop_after_2 = RunOptions {
        max_updates: Some(2),
        ..RunOptions::default()
    };
    in_pool(2, || run_training(&cfg, parts.path(), &stop_after_2)).unwrap();
    let resume = RunOptions {
        resume: true,
        ..RunOptions::default()
    };
    in_pool(3, || run_training(&cfg, parts.path(), &resume)).unwrap();

    let (a, b) = (
        learning_figures(whole.path()),
        learning_figures(parts.path()),
    );
    assert_eq!(a.len(), 5);
    assert_eq!(a, b);
    // the same final network: every weight and the normalizer, bit for bit
    let policy = |d: &Path| {
        let p = Policy::load(d.join("policy.safetensors")).unwrap();
        let w = common::weights(&p);
        let n = p.core().normalizer();
        (w, n.mean().to_vec(), n.std().to_vec())
    };
    assert_eq!(policy(whole.path()), policy(parts.path()));
}
