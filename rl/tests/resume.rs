//! Checkpoint / resume: a run stopped after k updates and resumed equals the uninterrupted run;
//! bad checkpoints give errors and are never overwritten.

mod common;

use common::PointEnv;
use policies::mlp::{MlpPolicy, MlpValue};
use policies::Activation;
use ucnc_rl::{PpoConfig, RlError, TrainOptions, Trainer, VecEnv, CHECKPOINT_FILE};

fn nets(seed: u64) -> (MlpPolicy, MlpValue) {
    common::mlp_nets(8, seed)
}

fn cfg() -> PpoConfig {
    PpoConfig {
        scale_rewards: true,
        clip_range_vf: Some(0.5),
        ..common::short_ppo()
    }
}

fn weights(t: &Trainer<MlpPolicy, MlpValue>) -> Vec<Vec<f32>> {
    common::weights(t.policy(), t.value())
}

const TOTAL: u64 = 6 * 16 * 4; // 6 updates of 4 envs x 16 steps

/// Stopped after 2 of 6 updates and resumed (fresh env object, differently seeded nets,
/// writing a checkpoint after every update), the run equals the uninterrupted one.
#[test]
fn resumed_run_equals_uninterrupted() {
    let case = common::ResumeCase {
        net_seeds: (3, 99),
        trainer_seed: 11,
        total: TOTAL,
        stop: 2,
        checkpoint_every: Some(1),
        label: "mlp",
    };
    let (full, _, _) = common::resume_equals_uninterrupted(&cfg(), nets, case);
    assert_eq!(full.updates(), 6);
}

#[test]
fn same_seed_same_run_different_seed_differs() {
    let run = |seed| {
        let mut env = PointEnv::new(2);
        let (p, v) = nets(3);
        let mut t = Trainer::new(cfg(), p, v, env.spec(), seed).unwrap();
        t.train(&mut env, 3 * 32, &TrainOptions::default()).unwrap();
        weights(&t)
    };
    assert_eq!(run(5), run(5));
    assert_ne!(run(5), run(6));
}

#[test]
fn bad_checkpoints_give_errors_and_are_not_overwritten() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(CHECKPOINT_FILE);
    let env = PointEnv::new(4);

    // Garbage file.
    std::fs::write(&path, b"definitely not safetensors").unwrap();
    let (p, v) = nets(1);
    match Trainer::resume(&path, p, v, env.spec()) {
        Err(RlError::CorruptCheckpoint { .. }) => {}
        other => panic!("expected CorruptCheckpoint, got {:?}", other.err()),
    }
    // A fresh run refuses to overwrite it.
    let mut env_a = PointEnv::new(4);
    let (p, v) = nets(1);
    let mut t = Trainer::new(cfg(), p, v, env_a.spec(), 0).unwrap();
    let opts = common::checkpoints(dir.path(), 0, Some(1));
    assert!(matches!(
        t.train(&mut env_a, TOTAL, &opts),
        Err(RlError::CheckpointExists(_))
    ));
    assert_eq!(std::fs::read(&path).unwrap(), b"definitely not safetensors");

    // A real checkpoint, then truncated.
    let opts = TrainOptions {
        overwrite_checkpoint: true,
        ..opts
    };
    t.train(&mut env_a, TOTAL, &opts).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let short = dir.path().join("short.safetensors");
    std::fs::write(&short, &bytes[..bytes.len() / 2]).unwrap();
    let (p, v) = nets(1);
    assert!(matches!(
        Trainer::resume(&short, p, v, env.spec()),
        Err(RlError::CorruptCheckpoint { .. })
    ));

    // Mismatched networks (hidden width 16 instead of 8).
    let p = MlpPolicy::new(2, 1, 1, &[16], Activation::Tanh, 0.0, 0).unwrap();
    let v = MlpValue::new(2, 1, &[8], Activation::Tanh, 0).unwrap();
    match Trainer::resume(&path, p, v, env.spec()) {
        Err(RlError::CheckpointMismatch { reason, .. }) => {
            assert!(reason.contains("policy.fc0.weight"), "{reason}")
        }
        other => panic!("expected CheckpointMismatch, got {:?}", other.err()),
    }
    // Mismatched env.
    let (p, v) = nets(1);
    let other = PointEnv::new(3);
    assert!(matches!(
        Trainer::resume(&path, p, v, other.spec()),
        Err(RlError::CheckpointMismatch { .. })
    ));
    // Missing file.
    let (p, v) = nets(1);
    assert!(matches!(
        Trainer::resume(&dir.path().join("nope"), p, v, env.spec()),
        Err(RlError::Io { .. })
    ));
    // The good checkpoint was not touched by the failed loads.
    assert_eq!(std::fs::read(&path).unwrap(), bytes);
}

#[test]
fn metrics_file_has_one_line_per_update() {
    let mut env = PointEnv::new(4);
    let (p, v) = nets(1);
    let mut t = Trainer::new(cfg(), p, v, env.spec(), 0).unwrap();
    let lines = common::train_logged(&mut t, &mut env, 3 * 64);
    assert_eq!(lines.len(), 3);
    assert_eq!(lines[2].update, 3);
    assert_eq!(lines[2].global_step, 192);
    assert!(lines[2].ep_return_mean.is_some());
    assert!(lines[2].learning_rate < lines[0].learning_rate);
    assert_eq!(lines[0].epochs, 2);
}

#[test]
fn mismatched_env_is_rejected() {
    let (p, v) = nets(1);
    let spec = ucnc_rl::EnvSpec {
        num_envs: 4,
        obs_dim: 3,
        action_dim: 1,
        cond_dim: 1,
    };
    assert!(matches!(
        Trainer::new(cfg(), p, v, spec, 0),
        Err(RlError::ShapeMismatch(_))
    ));
    let (p, v) = nets(1);
    let bad = PpoConfig {
        num_minibatches: 7,
        ..cfg()
    };
    assert!(matches!(
        Trainer::new(bad, p, v, PointEnv::new(4).spec(), 0),
        Err(RlError::InvalidConfig {
            field: "num_minibatches",
            ..
        })
    ));
}

#[test]
fn one_networks_weights_load_out_of_a_checkpoint_and_bad_files_change_nothing() {
    use policies::{ConditionedPolicy, ValueFunction};
    use ucnc_rl::checkpoint::{load_network_weights, CheckpointNet};
    let dir = tempfile::tempdir().unwrap();
    let mut env = PointEnv::new(4);
    let (p, v) = nets(3);
    let mut t = Trainer::new(cfg(), p, v, env.spec(), 11).unwrap();
    let opts = common::checkpoints(dir.path(), 0, Some(2));
    t.train(&mut env, TOTAL, &opts).unwrap();
    let path = dir.path().join(CHECKPOINT_FILE);

    // fresh, differently seeded networks take the trained ones' weights, each its own
    let (fresh_p, fresh_v) = nets(99);
    let before_p = common::var_values(fresh_p.named_vars());
    load_network_weights(&path, CheckpointNet::Value, &fresh_v.named_vars()).unwrap();
    assert_eq!(
        common::var_values(fresh_v.named_vars()),
        common::var_values(t.value().named_vars())
    );
    assert_ne!(
        common::var_values(fresh_v.named_vars()),
        common::var_values(nets(99).1.named_vars()),
        "the trained value differs from a fresh one"
    );
    assert_eq!(common::var_values(fresh_p.named_vars()), before_p);
    load_network_weights(&path, CheckpointNet::Policy, &fresh_p.named_vars()).unwrap();
    assert_eq!(
        common::var_values(fresh_p.named_vars()),
        common::var_values(t.policy().named_vars())
    );

    // a wider network: refused, nothing written
    let wide = MlpValue::new(2, 1, &[16], Activation::Tanh, 5).unwrap();
    let wide_before = common::var_values(wide.named_vars());
    let e = load_network_weights(&path, CheckpointNet::Value, &wide.named_vars()).unwrap_err();
    assert!(matches!(e, RlError::CheckpointMismatch { .. }), "{e}");
    assert_eq!(common::var_values(wide.named_vars()), wide_before);

    // not a checkpoint (a file of tensors without `meta`), and not a file at all
    let other = dir.path().join("weights.safetensors");
    let data: std::collections::HashMap<String, candle_core::Tensor> = fresh_v
        .named_vars()
        .into_iter()
        .map(|(n, v)| (format!("value.{n}"), v.as_tensor().clone()))
        .collect();
    candle_core::safetensors::save(&data, &other).unwrap();
    let e = load_network_weights(&other, CheckpointNet::Value, &wide.named_vars()).unwrap_err();
    assert!(e.to_string().contains("not a trainer checkpoint"), "{e}");
    let e = load_network_weights(
        &dir.path().join("none"),
        CheckpointNet::Value,
        &wide.named_vars(),
    )
    .unwrap_err();
    assert!(matches!(e, RlError::Io { .. }), "{e}");
    assert_eq!(common::var_values(wide.named_vars()), wide_before);
}
