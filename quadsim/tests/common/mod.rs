//! Helpers shared by the integration tests; each test file uses a part of them.
#![allow(dead_code)]

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use ucnc_quadsim::replay::{parse_commands, replay, ReplayMode};
use ucnc_quadsim::*;

/// `floats` random actions (rows of 4), hover-biased so that episodes last a while: the
/// thrust component `-0.45 + thrust * u`, the rate components `rates * u`, with one draw
/// `u = rng.gen::<f32>() - 0.5` per float, in order.
pub fn hover_biased_actions(
    rng: &mut ChaCha8Rng,
    floats: usize,
    [thrust, rates]: [f32; 2],
) -> Vec<f32> {
    (0..floats)
        .map(|k| {
            let u = rng.gen::<f32>() - 0.5;
            if k % 4 == 0 {
                -0.45 + thrust * u
            } else {
                rates * u
            }
        })
        .collect()
}

/// The default config with episodes of at most `seconds`.
pub fn time_limited(seconds: f64) -> EnvConfig {
    EnvConfig {
        episode_time_limit: seconds,
        ..EnvConfig::default()
    }
}

/// A vector env of `n` envs on `cfg`, reset with `seed`.
pub fn reset_vec_env(cfg: &EnvConfig, n: usize, seed: u64) -> RaceVecEnv {
    let mut env = RaceVecEnv::new(cfg.clone(), n).unwrap();
    env.reset(seed);
    env
}

/// Asserts that two vector envs hold the same buffers after a step: observations,
/// conditioning, rewards, terminated and truncated flags, final returns and lengths.
pub fn assert_same_buffers(a: &RaceVecEnv, b: &RaceVecEnv) {
    assert_eq!(a.observations(), b.observations());
    assert_eq!(a.conditioning(), b.conditioning());
    assert_eq!(a.rewards(), b.rewards());
    assert_eq!(a.terminated(), b.terminated());
    assert_eq!(a.truncated(), b.truncated());
    assert_eq!(a.final_returns(), b.final_returns());
    assert_eq!(a.final_lengths(), b.final_lengths());
}

/// A motor-mode command CSV holding speed `w` (rad/s) on all four motors at each of `times`
/// (s).
pub fn hover_csv(w: f64, times: &[f64]) -> String {
    let mut csv = String::from("t,omega1,omega2,omega3,omega4\n");
    for t in times {
        csv.push_str(&format!("{t},{w},{w},{w},{w}\n"));
    }
    csv
}

/// Parses the command CSV `csv` in `mode` (it must parse) and replays it on `quad` from the
/// default initial state with step `dt`.
pub fn replay_csv(
    quad: &Quadrotor,
    csv: &str,
    mode: ReplayMode,
    dt: f64,
) -> ucnc_quadsim::error::Result<Vec<(f64, QuadState)>> {
    let rows = parse_commands(csv.as_bytes(), mode).expect("csv");
    replay(
        quad,
        InitialState::default().to_state(quad.params()),
        &rows,
        mode,
        dt,
    )
}
