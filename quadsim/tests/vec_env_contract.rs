//! `RaceVecEnv` as the workspace's vector-environment contract (`vecenv::VecEnv`): episode
//! records from the final returns and lengths, hidden conditioning, the contract's errors,
//! state save and restore, and splitting through the trait.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ucnc_quadsim::*;

mod common;
use common::{assert_same_buffers, hover_biased_actions, reset_vec_env, time_limited};

/// Episodes of at most 0.6 s.
fn short_cfg() -> EnvConfig {
    time_limited(0.6)
}

/// Random hover-biased actions for `n` envs.
fn actions(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    hover_biased_actions(rng, n * 4, [0.4, 0.6])
}

#[test]
fn episode_infos_are_the_ended_rows_of_the_final_returns_and_lengths() {
    let mut env = reset_vec_env(&short_cfg(), 6, 3);
    let spec = env.spec();
    assert_eq!(
        spec,
        EnvSpec {
            num_envs: 6,
            obs_dim: 46,
            action_dim: 4,
            cond_dim: 1
        }
    );
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut ended = 0;
    for _ in 0..120 {
        env.step(&actions(&mut rng, 6)).unwrap();
        let rows: Vec<usize> = (0..6)
            .filter(|&e| env.terminated()[e] || env.truncated()[e])
            .collect();
        let infos = env.episode_infos();
        assert_eq!(infos.len(), rows.len());
        for (&e, info) in rows.iter().zip(infos) {
            assert_eq!(
                *info,
                EpisodeInfo {
                    env: e,
                    episode_return: env.final_returns()[e],
                    length: env.final_lengths()[e],
                    terminated: env.terminated()[e],
                }
            );
        }
        ended += infos.len();
    }
    assert!(ended > 6, "episodes of 0.6 s end within 2.4 s: {ended}");
    env.reset(3);
    assert!(env.episode_infos().is_empty(), "reset clears the records");
}

#[test]
fn hidden_conditioning_has_zero_width_and_changes_nothing_else() {
    let mut seen = RaceVecEnv::new(short_cfg(), 3).unwrap();
    let mut hidden = RaceVecEnv::new(short_cfg(), 3)
        .unwrap()
        .without_conditioning();
    assert!(hidden.hides_conditioning() && !seen.hides_conditioning());
    seen.reset(2);
    hidden.reset(2);
    assert_eq!(hidden.spec().cond_dim, 0);
    assert_eq!(hidden.spec().obs_dim, seen.spec().obs_dim);
    assert!(hidden.conditioning().is_empty());
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for _ in 0..60 {
        let a = actions(&mut rng, 3);
        seen.step(&a).unwrap();
        hidden.step(&a).unwrap();
        assert!(hidden.final_conditioning().is_empty());
        // the simulator still applies the conditioning: the flights are the same
        assert_eq!(hidden.observations(), seen.observations());
        assert_eq!(hidden.rewards(), seen.rewards());
        assert_eq!(hidden.episode_infos(), seen.episode_infos());
    }
    // still settable, at the simulator's width
    hidden.set_conditioning(0, &[2.0]).unwrap();
    assert_eq!(hidden.env(0).conditioning().twr, 2.0);
    let mut parts = hidden.split_mut(&[1, 2]).unwrap();
    for p in &mut parts {
        assert!(p.conditioning().is_empty());
        assert!(p.final_conditioning().is_empty());
    }
}

#[test]
fn wrong_lengths_are_contract_errors_and_step_nothing() {
    let mut env = reset_vec_env(&EnvConfig::default(), 3, 1);
    let before = env.observations().to_vec();
    let err = env.step(&[0.0; 11]).unwrap_err();
    assert_eq!(
        err,
        EnvError::Shape {
            what: "actions",
            expected: 12,
            got: 11
        }
    );
    assert_eq!(env.observations(), before.as_slice());
    let mut parts = env.split_mut(&[2, 1]).unwrap();
    let err = parts[0].step(&[0.0; 4]).unwrap_err();
    assert_eq!(
        err,
        EnvError::Shape {
            what: "actions",
            expected: 8,
            got: 4
        }
    );
    drop(parts);
    assert!(
        env.split_mut(&[2, 2]).is_none(),
        "sizes must add up to num_envs"
    );
    let e: EnvError = QuadsimError::Write {
        message: "disk full".into(),
    }
    .into();
    assert!(matches!(e, EnvError::Invalid(m) if m.contains("disk full")));
}

#[test]
fn a_saved_state_resumes_bit_for_bit_and_a_foreign_one_is_refused() {
    let cfg = short_cfg();
    let mut a = reset_vec_env(&cfg, 4, 9);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for _ in 0..37 {
        a.step(&actions(&mut rng, 4)).unwrap();
    }
    let state = a.save_state().expect("the racing env saves its state");
    let mut b = RaceVecEnv::new(cfg.clone(), 4).unwrap();
    b.load_state(&state).unwrap();
    assert_eq!(b.observations(), a.observations());
    assert_eq!(b.conditioning(), a.conditioning());
    assert!(b.episode_infos().is_empty());
    for _ in 0..50 {
        let act = actions(&mut rng, 4);
        a.step(&act).unwrap();
        b.step(&act).unwrap();
        assert_eq!(b.observations(), a.observations());
        assert_eq!(b.rewards(), a.rewards());
        assert_eq!(b.episode_infos(), a.episode_infos());
    }
    assert_eq!(b.save_state(), a.save_state());
    // the state is the snapshot in fixed-width bincode
    let snap: RaceVecEnvSnapshot = bincode::deserialize(&a.save_state().unwrap()).unwrap();
    assert_eq!(snap, a.snapshot());
    for (bad, why) in [
        (state[..state.len() / 2].to_vec(), "unreadable"),
        (vec![0xff; 3], "unreadable"),
    ] {
        match b.load_state(&bad) {
            Err(EnvError::State(m)) => assert!(m.contains(why), "{m}"),
            other => panic!("accepted a bad state: {other:?}"),
        }
    }
    let mut other = RaceVecEnv::new(EnvConfig::default(), 4).unwrap();
    match other.load_state(&state) {
        Err(EnvError::State(m)) => assert!(m.contains("config"), "{m}"),
        r => panic!("a state of another config: {r:?}"),
    }
    let mut fewer = RaceVecEnv::new(cfg, 3).unwrap();
    assert!(matches!(fewer.load_state(&state), Err(EnvError::State(_))));
}

#[test]
fn parts_through_the_trait_step_as_the_whole() {
    let cfg = short_cfg();
    let mut whole = RaceVecEnv::new(cfg.clone(), 5).unwrap();
    let mut split = RaceVecEnv::new(cfg, 5).unwrap();
    whole.reset(4);
    split.reset(4);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for _ in 0..60 {
        let a = actions(&mut rng, 5);
        whole.step(&a).unwrap();
        let env: &mut dyn VecEnv = &mut split;
        let mut parts = env.split_mut(&[2, 3]).unwrap();
        parts[0].step(&a[..8]).unwrap();
        parts[1].step(&a[8..]).unwrap();
        assert_eq!(parts[1].observations(), &whole.observations()[2 * 46..]);
        drop(parts);
        assert_same_buffers(&split, &whole);
        // records of steps through the parts are not kept
        assert!(split.episode_infos().is_empty());
    }
}
