//! The `Trainer`'s accessors and its observation-statistics seeding, checked by hand.

mod common;

use candle_core::{Device, Tensor};
use common::PointEnv;
use policies::mlp::{MlpPolicy, MlpValue};
use policies::{Activation, ConditionedPolicy};
use ucnc_rl::{PpoConfig, RunningMeanStd, TrainOptions, Trainer, VecEnv};

fn nets() -> (MlpPolicy, MlpValue) {
    (
        MlpPolicy::new(2, 1, 1, &[16], Activation::Tanh, 0.0, 1).unwrap(),
        MlpValue::new(2, 1, &[16], Activation::Tanh, 2).unwrap(),
    )
}

fn cfg() -> PpoConfig {
    PpoConfig {
        n_steps: 8,
        n_epochs: 1,
        num_minibatches: 2,
        ..Default::default()
    }
}

fn mean_action(p: &MlpPolicy, obs: [f32; 2]) -> Vec<f32> {
    let o = Tensor::from_slice(&obs, (1, 2), &Device::Cpu).unwrap();
    let c = Tensor::from_slice(&[0.3f32], (1, 1), &Device::Cpu).unwrap();
    p.mean(&o, &c)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

#[test]
fn accessors_report_the_configuration_seed_and_progress() {
    let cfg = PpoConfig {
        learning_rate: 1.234e-3,
        ..cfg()
    };
    let mut env = PointEnv::new(3);
    let (p, v) = nets();
    let mut t = Trainer::new(cfg.clone(), p, v, env.spec(), 17).unwrap();
    assert_eq!(t.config(), &cfg);
    assert_eq!(t.seed(), 17);
    assert_eq!((t.global_step(), t.updates()), (0, 0));
    t.train(&mut env, 2 * 3 * 8, &TrainOptions::default())
        .unwrap();
    // two updates of 3 envs x 8 steps
    assert_eq!((t.global_step(), t.updates()), (48, 2));
    assert_eq!(t.env_spec(), env.spec());
}

#[test]
fn seeded_statistics_are_checked_and_pushed_into_the_policy() {
    let env = PointEnv::new(2);
    let (p, v) = nets();
    let untouched = mean_action(&p, [1.0, 0.5]);
    let mut t = Trainer::new(cfg(), p, v, env.spec(), 0).unwrap();
    let bad: [(&[f64], &[f64], f64); 7] = [
        (&[0.0], &[1.0, 1.0], 10.0),
        (&[0.0, 0.0], &[1.0], 10.0),
        (&[f64::NAN, 0.0], &[1.0, 1.0], 10.0),
        (&[0.0, 0.0], &[1.0, -1.0], 10.0),
        (&[0.0, 0.0], &[1.0, f64::INFINITY], 10.0),
        (&[0.0, 0.0], &[1.0, 1.0], 0.0),
        (&[0.0, 0.0], &[1.0, 1.0], f64::NAN),
    ];
    for (m, var, n) in bad {
        assert!(
            t.seed_obs_statistics(m, var, n).is_err(),
            "{m:?} {var:?} {n}"
        );
    }
    // nothing was taken from the refused calls
    assert_eq!(t.obs_normalizer().count, RunningMeanStd::EPSILON_COUNT);
    assert_eq!(t.obs_normalizer().mean, vec![0.0, 0.0]);
    t.seed_obs_statistics(&[2.0, -1.0], &[4.0, 0.25], 50.0)
        .unwrap();
    assert_eq!(t.obs_normalizer().mean, vec![2.0, -1.0]);
    assert_eq!(t.obs_normalizer().var, vec![4.0, 0.25]);
    assert_eq!(t.obs_normalizer().count, 50.0);
    // not yet in the policy; pushed, it sees (obs - mean) / sqrt(var + eps)
    assert_eq!(mean_action(t.policy(), [1.0, 0.5]), untouched);
    t.push_normalizer().unwrap();
    let (mut by_hand, _) = nets();
    let eps = PpoConfig::default().obs_norm_eps;
    let std = [(4.0 + eps).sqrt() as f32, (0.25 + eps).sqrt() as f32];
    by_hand.set_obs_normalizer(&[2.0, -1.0], &std).unwrap();
    let pushed = mean_action(t.policy(), [1.0, 0.5]);
    assert_ne!(pushed, untouched);
    assert_eq!(pushed, mean_action(&by_hand, [1.0, 0.5]));
}

#[test]
fn statistics_cannot_be_seeded_after_training_began() {
    let mut env = PointEnv::new(2);
    let (p, v) = nets();
    let mut t = Trainer::new(cfg(), p, v, env.spec(), 0).unwrap();
    t.train(&mut env, 16, &TrainOptions::default()).unwrap();
    assert!(t
        .seed_obs_statistics(&[0.0, 0.0], &[1.0, 1.0], 10.0)
        .is_err());
}

#[test]
fn push_normalizer_is_a_no_op_without_observation_normalization() {
    let env = PointEnv::new(2);
    let (p, v) = nets();
    let untouched = mean_action(&p, [1.0, 0.5]);
    let cfg = PpoConfig {
        normalize_obs: false,
        ..cfg()
    };
    let mut t = Trainer::new(cfg, p, v, env.spec(), 0).unwrap();
    t.seed_obs_statistics(&[2.0, -1.0], &[4.0, 0.25], 50.0)
        .unwrap();
    t.push_normalizer().unwrap();
    assert_eq!(mean_action(t.policy(), [1.0, 0.5]), untouched);
}
