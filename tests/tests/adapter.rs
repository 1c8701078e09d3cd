//! No adapter between the simulator and the learner any more: `quadsim::RaceVecEnv`
//! implements the one vector-environment contract (`ucnc-vecenv`), which `rl` re-exports as
//! `rl::VecEnv`. Pinned here: the learner's view of the racing env reports the simulator's
//! own rows (episode records from its final returns and lengths), hides the conditioning for
//! `fixed` policies, and returns errors where the simulator used to panic.

use quadsim::{EnvConfig, RaceVecEnv};
use rl::VecEnv;

/// The learner's generic code takes the simulator's batch as it is.
fn learner_view<E: rl::VecEnv + ?Sized>(env: &mut E) -> rl::EnvSpec {
    env.reset(3);
    env.spec()
}

#[test]
fn the_racing_env_is_an_rl_vec_env_with_its_own_episode_records() {
    let mut env = RaceVecEnv::new(EnvConfig::default(), 6).unwrap();
    let spec = learner_view(&mut env);
    assert_eq!(spec.num_envs, 6);
    assert_eq!(spec.obs_dim, env.observation_layout().dim());
    assert_eq!(spec.cond_dim, 1);
    // the same trait under its three names
    let as_vecenv: &mut dyn vecenv::VecEnv = &mut env;
    let _: &mut dyn rl::env::VecEnv = as_vecenv;
    let mut ended = 0;
    for k in 0..200 {
        let actions: Vec<f32> = (0..6 * 4)
            .map(|i| (((i + k) % 7) as f32 / 3.0) - 1.0)
            .collect();
        env.step(&actions).unwrap();
        let ended_now: Vec<usize> = (0..6)
            .filter(|&e| env.terminated()[e] || env.truncated()[e])
            .collect();
        assert_eq!(ended_now.len(), env.episode_infos().len());
        for (&e, a) in ended_now.iter().zip(env.episode_infos()) {
            assert_eq!(
                (e, env.final_lengths()[e], env.terminated()[e]),
                (a.env, a.length, a.terminated)
            );
            assert_eq!(env.final_returns()[e], a.episode_return);
        }
        ended += env.episode_infos().len();
    }
    assert!(
        ended > 0,
        "some episodes should end under these actions in 4 s"
    );
}

#[test]
fn hidden_conditioning_has_zero_width() {
    let mut env = RaceVecEnv::new(EnvConfig::default(), 3)
        .unwrap()
        .without_conditioning();
    env.reset(0);
    assert_eq!(env.spec().cond_dim, 0);
    assert!(env.conditioning().is_empty());
    env.step(&[0.0; 12]).unwrap();
    assert!(env.final_conditioning().is_empty());
    assert_eq!(env.observations().len(), 3 * env.spec().obs_dim);
}

/// What broke once: `RaceVecEnv::step` panicked on a wrong action length, and
/// `rl::VecEnv::step` could not report it. Now it returns the contract's error and steps
/// nothing.
#[test]
fn wrong_action_length_is_an_error_not_a_panic() {
    let mut env = RaceVecEnv::new(EnvConfig::default(), 3).unwrap();
    env.reset(1);
    let before = env.observations().to_vec();
    let err = env.step(&[0.0; 13]).unwrap_err();
    assert_eq!(
        err,
        rl::EnvError::Shape {
            what: "actions",
            expected: 12,
            got: 13
        }
    );
    assert!(
        err.to_string().contains("expected length 12, got 13"),
        "{err}"
    );
    assert_eq!(env.observations(), before.as_slice());
}
