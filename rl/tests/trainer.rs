//! Trainer behaviour on the tiny point env: KL early stop, evaluation, learning signal.

mod common;

use common::PointEnv;
use policies::mlp::{MlpPolicy, MlpValue};
use ucnc_rl::{evaluate, PpoConfig, TrainOptions, Trainer, VecEnv};

fn nets() -> (MlpPolicy, MlpValue) {
    common::mlp_nets(16, 1)
}

#[test]
fn kl_early_stop_cuts_epochs() {
    let cfg = PpoConfig {
        n_steps: 32,
        n_epochs: 20,
        num_minibatches: 2,
        learning_rate: 3e-2,
        target_kl: Some(1e-4),
        ..Default::default()
    };
    let mut env = PointEnv::new(4);
    let (p, v) = nets();
    let mut t = Trainer::new(cfg.clone(), p, v, env.spec(), 0).unwrap();
    let s = t
        .train(&mut env, 3 * 128, &TrainOptions::default())
        .unwrap();
    let m = s.last.unwrap();
    assert!(m.epochs < 20, "epochs {}", m.epochs);
    // a target far above any KL reached: every epoch runs
    let cfg = PpoConfig {
        target_kl: Some(10.0),
        ..cfg
    };
    let (p, v) = nets();
    let mut t = Trainer::new(cfg, p, v, env.spec(), 0).unwrap();
    let m = t
        .train(&mut env, 3 * 128, &TrainOptions::default())
        .unwrap()
        .last
        .unwrap();
    assert_eq!(m.epochs, 20);
}

#[test]
fn evaluation_is_reproducible_and_counts_episodes() {
    let (p, _) = nets();
    let mut env = PointEnv::new(3);
    let a = evaluate(&p, &mut env, 7, true, 42).unwrap();
    let b = evaluate(&p, &mut env, 7, true, 42).unwrap();
    assert_eq!(a, b);
    assert_eq!(a.returns.len(), 7);
    let c = evaluate(&p, &mut env, 7, false, 42).unwrap();
    assert_ne!(a.returns, c.returns);
}

/// PPO improves the point-mass return (reward `-(x - target)^2`, target given as conditioning).
#[test]
fn learns_point_mass() {
    let cfg = PpoConfig {
        n_steps: 64,
        n_epochs: 8,
        num_minibatches: 4,
        learning_rate: 3e-3,
        gamma: 0.9,
        ..Default::default()
    };
    let mut env = PointEnv::new(8);
    let (p, v) = nets();
    let mut eval_env = PointEnv::new(8);
    let before = evaluate(&p, &mut eval_env, 16, true, 9)
        .unwrap()
        .mean_return;
    let mut t = Trainer::new(cfg, p, v, env.spec(), 3).unwrap();
    t.train(&mut env, 30 * 512, &TrainOptions::default())
        .unwrap();
    let after = evaluate(t.policy(), &mut eval_env, 16, true, 9)
        .unwrap()
        .mean_return;
    assert!(
        after > before + 0.5 * before.abs().min(1.0),
        "before {before}, after {after}"
    );
}
