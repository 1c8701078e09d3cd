//! The `rl::VecEnv` adapter forwards the simulator's buffers unchanged (and hides the
//! conditioning for `fixed` policies).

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
        direct.step(&actions);
        adapted.step(&actions);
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
        assert_eq!(direct.episode_infos().len(), adapted.episode_infos().len());
        for (d, a) in direct.episode_infos().iter().zip(adapted.episode_infos()) {
            assert_eq!(
                (d.env, d.length, d.terminated),
                (a.env, a.length, a.terminated)
            );
            assert_eq!(d.episode_return, a.episode_return);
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
    env.step(&[0.0; 12]);
    assert!(env.final_conditioning().is_empty());
    assert_eq!(env.observations().len(), 3 * env.spec().obs_dim);
}
