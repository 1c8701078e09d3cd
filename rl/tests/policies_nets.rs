//! The trainer against the real `policies` networks (film*-c policy, value net): learning runs,
//! checkpoints resume exactly, and the frozen normalizer is pushed into both networks.

mod common;

use common::PointEnv;
use policies::{
    Architecture, CondRange, ConditionedPolicy, ConditioningSpec, Policy, PolicyConfig,
    ValueConfig, ValueFunction, ValueNet,
};
use rl::{PpoConfig, TrainOptions, Trainer, VecEnv, CHECKPOINT_FILE};

fn nets(seed: u64) -> (Policy, ValueNet) {
    let pcfg = PolicyConfig {
        architecture: Architecture::FilmStarC,
        obs_dim: 2,
        action_dim: 1,
        conditioning: ConditioningSpec::scalar(-0.5, 0.5, 4),
        hidden: 8,
        ..Default::default()
    };
    let vcfg = ValueConfig {
        obs_dim: 2,
        cond_ranges: vec![CondRange::new(-0.5, 0.5)],
        hidden: 16,
        ..Default::default()
    };
    (
        Policy::new(&pcfg, seed).unwrap(),
        ValueNet::new(&vcfg, seed + 1).unwrap(),
    )
}

fn cfg() -> PpoConfig {
    PpoConfig {
        n_steps: 16,
        n_epochs: 2,
        num_minibatches: 2,
        learning_rate: 1e-3,
        ..Default::default()
    }
}

fn weights(p: &Policy, v: &ValueNet) -> Vec<Vec<f32>> {
    p.named_vars()
        .into_iter()
        .chain(v.named_vars())
        .map(|(_, x)| {
            x.as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        })
        .collect()
}

#[test]
fn film_star_c_resume_equals_uninterrupted() {
    let total = 5 * 64;
    let mut env = PointEnv::new(4);
    let (p, v) = nets(1);
    let mut full = Trainer::new(cfg(), p, v, env.spec(), 7).unwrap();
    full.train(&mut env, total, &TrainOptions::default())
        .unwrap();

    let dir = tempfile::tempdir().unwrap();
    let mut env2 = PointEnv::new(4);
    let (p, v) = nets(1);
    let mut a = Trainer::new(cfg(), p, v, env2.spec(), 7).unwrap();
    let opts = TrainOptions {
        checkpoint_dir: Some(dir.path().into()),
        max_updates: Some(3),
        ..Default::default()
    };
    a.train(&mut env2, total, &opts).unwrap();
    let mut env3 = PointEnv::new(4);
    let (p, v) = nets(50);
    let mut b = Trainer::resume(&dir.path().join(CHECKPOINT_FILE), p, v, env3.spec()).unwrap();
    b.train(&mut env3, total, &TrainOptions::default()).unwrap();
    assert_eq!(b.updates(), 5);
    assert_eq!(
        weights(b.policy(), b.value()),
        weights(full.policy(), full.value())
    );

    // The latest statistics are frozen into the policy after training: the same raw
    // observation gives the same mean in both.
    let obs = candle_core::Tensor::new(&[[0.3f32, 0.5]], &candle_core::Device::Cpu).unwrap();
    let cond = candle_core::Tensor::new(&[[0.1f32]], &candle_core::Device::Cpu).unwrap();
    let m1 = full
        .policy()
        .mean(&obs, &cond)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    let m2 = b
        .policy()
        .mean(&obs, &cond)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    assert_eq!(m1, m2);
    let v1 = full
        .value()
        .value(&obs, &cond)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let v2 = b
        .value()
        .value(&obs, &cond)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(v1, v2);
}

#[test]
fn fused_value_net_resume_equals_uninterrupted() {
    let fused = || rl::fused::FusedValueNet::new(2, &[(-0.5, 0.5)], 16, 0.2, 4).unwrap();
    let total = 4 * 64;
    let mut env = PointEnv::new(4);
    let mut full = Trainer::new(cfg(), nets(1).0, fused(), env.spec(), 9).unwrap();
    full.train(&mut env, total, &TrainOptions::default())
        .unwrap();

    let dir = tempfile::tempdir().unwrap();
    let mut env2 = PointEnv::new(4);
    let mut a = Trainer::new(cfg(), nets(1).0, fused(), env2.spec(), 9).unwrap();
    let opts = TrainOptions {
        checkpoint_dir: Some(dir.path().into()),
        max_updates: Some(2),
        ..Default::default()
    };
    a.train(&mut env2, total, &opts).unwrap();
    let mut env3 = PointEnv::new(4);
    let path = dir.path().join(CHECKPOINT_FILE);
    let mut b = Trainer::resume(&path, nets(1).0, fused(), env3.spec()).unwrap();
    b.train(&mut env3, total, &TrainOptions::default()).unwrap();
    let w = |t: &Trainer<Policy, rl::fused::FusedValueNet>| {
        t.value().named_vars()[0]
            .1
            .as_tensor()
            .to_vec1::<f32>()
            .unwrap()
    };
    assert_eq!(w(&b), w(&full));
    assert_ne!(
        w(&b),
        fused().named_vars()[0]
            .1
            .as_tensor()
            .to_vec1::<f32>()
            .unwrap()
    );
}
