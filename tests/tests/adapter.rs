//! The `rl::VecEnv` adapter forwards the simulator's buffers unchanged (and hides the
//! conditioning for `fixed` policies), reports episodes as `rl::EpisodeInfo`, and returns
//! errors where the simulator used to panic.

use examples::RlRaceEnv;
use quadsim::{EnvConfig, RaceVecEnv};
use rl::VecEnv;

#[test]
fn adapter_buffers_equal_the_simulators() {
    let cfg = EnvConfig::default();
    let mut direct = RaceVecEnv::new(cfg.clone(), 6).unwrap();
    let mut adapted = RlRaceEnv::new(RaceVecEnv::new(cfg, 6).unwrap());
    direct.reset(3);
    adapted.reset(3);
    let spec = adapted.spec();
    assert_eq!(spec.num_envs, 6);
    assert_eq!(spec.obs_dim, direct.obs_dim());
    assert_eq!(spec.cond_dim, 1);
    let mut ended = 0;
    for k in 0..200 {
        let actions: Vec<f32> = (0..6 * 4)
            .map(|i| (((i + k) % 7) as f32 / 3.0) - 1.0)
            .collect();
        direct.step(&actions).unwrap();
        adapted.step(&actions).unwrap();
        assert_eq!(direct.observations(), adapted.observations());
        assert_eq!(direct.conditioning(), adapted.conditioning());
        assert_eq!(direct.rewards(), adapted.rewards());
        assert_eq!(direct.terminated(), adapted.terminated());
        assert_eq!(direct.truncated(), adapted.truncated());
        for e in 0..6 {
            if direct.terminated()[e] || direct.truncated()[e] {
                let n = spec.obs_dim;
                assert_eq!(
                    direct.final_observations()[e * n..(e + 1) * n],
                    adapted.final_observations()[e * n..(e + 1) * n]
                );
            }
        }
        let ended_now: Vec<usize> = (0..6)
            .filter(|&e| direct.terminated()[e] || direct.truncated()[e])
            .collect();
        assert_eq!(ended_now.len(), adapted.episode_infos().len());
        for (&e, a) in ended_now.iter().zip(adapted.episode_infos()) {
            assert_eq!(
                (e, direct.final_lengths()[e], direct.terminated()[e]),
                (a.env, a.length, a.terminated)
            );
            assert_eq!(direct.final_returns()[e], a.episode_return);
        }
        ended += adapted.episode_infos().len();
    }
    assert!(
        ended > 0,
        "some episodes should end under these actions in 4 s"
    );
}

#[test]
fn hidden_conditioning_has_zero_width() {
    let mut env =
        RlRaceEnv::without_conditioning(RaceVecEnv::new(EnvConfig::default(), 3).unwrap());
    env.reset(0);
    assert_eq!(env.spec().cond_dim, 0);
    assert!(env.conditioning().is_empty());
    env.step(&[0.0; 12]).unwrap();
    assert!(env.final_conditioning().is_empty());
    assert_eq!(env.observations().len(), 3 * env.spec().obs_dim);
}

/// What broke: `RaceVecEnv::step` panicked on a wrong action length, and `rl::VecEnv::step`
/// could not report it. Now both return an error and step nothing.
#[test]
fn wrong_action_length_is_an_error_not_a_panic() {
    let mut direct = RaceVecEnv::new(EnvConfig::default(), 3).unwrap();
    direct.reset(1);
    let before = direct.observations().to_vec();
    let err = direct.step(&[0.0; 11]).unwrap_err();
    assert!(err.to_string().contains("expected 12, got 11"), "{err}");
    assert_eq!(direct.observations(), before.as_slice());
    let mut adapted = RlRaceEnv::new(RaceVecEnv::new(EnvConfig::default(), 3).unwrap());
    adapted.reset(1);
    let err = adapted.step(&[0.0; 13]).unwrap_err();
    assert_eq!(
        err,
        rl::EnvError::Shape {
            what: "actions",
            expected: 12,
            got: 13
        }
    );
}
