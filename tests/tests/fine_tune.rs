//! Fine-tuning (`TrainConfig::init_policy`): the run starts from the given policy's weights
//! and normalizer, `ppo.policy_warmup_updates` keeps the policy frozen while the fresh value
//! network learns, and a policy of another shape is refused; `TrainConfig::init_value` starts
//! the value network from an earlier run's checkpoint.

use policies::Policy;
use racing::train::{run_training, RunOptions, TrainConfig};
use std::path::Path;

fn tiny() -> TrainConfig {
    TrainConfig::tiny(6, 2)
}

mod common;
use common::weights;

fn trained(dir: &Path) -> Policy {
    Policy::load(dir.join("policy.safetensors")).unwrap()
}

#[test]
fn fine_tuning_starts_from_the_policy_and_warmup_freezes_it() {
    let base = tempfile::tempdir().unwrap();
    run_training(&tiny(), base.path(), &RunOptions::default()).unwrap();
    let start = trained(base.path());

    // one update with the policy frozen: same weights, normalizer kept close
    let frozen = tempfile::tempdir().unwrap();
    let mut cfg = tiny();
    cfg.init_policy = Some(base.path().to_path_buf());
    cfg.total_steps = 6 * 32;
    cfg.ppo.policy_warmup_updates = 1;
    cfg.seed = 7;
    run_training(&cfg, frozen.path(), &RunOptions::default()).unwrap();
    let after = trained(frozen.path());
    assert_eq!(weights(&after), weights(&start));
    let (n0, n1) = (start.core().normalizer(), after.core().normalizer());
    for (a, b) in n0.mean().iter().zip(n1.mean()) {
        assert!((a - b).abs() <= 1e-3 * (1.0 + a.abs()), "{a} vs {b}");
    }

    // without warm-up the same update moves the policy
    let moved = tempfile::tempdir().unwrap();
    cfg.ppo.policy_warmup_updates = 0;
    run_training(&cfg, moved.path(), &RunOptions::default()).unwrap();
    assert_ne!(weights(&trained(moved.path())), weights(&start));
}

#[test]
fn a_policy_of_another_shape_is_refused() {
    let base = tempfile::tempdir().unwrap();
    run_training(&tiny(), base.path(), &RunOptions::default()).unwrap();
    let mut cfg = tiny();
    cfg.hidden = 32;
    cfg.init_policy = Some(base.path().join("policy.safetensors"));
    let out = tempfile::tempdir().unwrap();
    let e = run_training(&cfg, out.path(), &RunOptions::default()).unwrap_err();
    assert!(e.to_string().contains("init_policy"), "{e}");
}

/// The `value.*` tensors of a run folder's checkpoint, by name.
fn checkpoint_values(dir: &Path) -> Vec<(String, Vec<f32>)> {
    let t =
        candle_core::safetensors::load(dir.join(rl::CHECKPOINT_FILE), &candle_core::Device::Cpu)
            .unwrap();
    let mut w: Vec<(String, Vec<f32>)> = t
        .into_iter()
        .filter(|(n, _)| n.starts_with("value."))
        .map(|(n, v)| (n, v.flatten_all().unwrap().to_vec1().unwrap()))
        .collect();
    w.sort_by(|a, b| a.0.cmp(&b.0));
    w
}

fn max_diff(a: &[(String, Vec<f32>)], b: &[(String, Vec<f32>)]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .flat_map(|((na, va), (nb, vb))| {
            assert_eq!(na, nb);
            va.iter().zip(vb).map(|(x, y)| (x - y).abs())
        })
        .fold(0.0, f32::max)
}

#[test]
fn init_value_starts_from_the_earlier_runs_value_network() {
    let base = tempfile::tempdir().unwrap();
    run_training(&tiny(), base.path(), &RunOptions::default()).unwrap();
    let trained_value = checkpoint_values(base.path());

    // one update at a negligible rate: the value network is the base run's
    let mut cfg = tiny();
    cfg.init_policy = Some(base.path().to_path_buf());
    cfg.init_value = Some(base.path().to_path_buf());
    cfg.total_steps = 6 * 32;
    cfg.ppo.learning_rate = 1e-12;
    cfg.seed = 7;
    let warm = tempfile::tempdir().unwrap();
    run_training(&cfg, warm.path(), &RunOptions::default()).unwrap();
    assert!(max_diff(&checkpoint_values(warm.path()), &trained_value) < 1e-6);

    // without it the value network is a fresh one
    cfg.init_value = None;
    let fresh = tempfile::tempdir().unwrap();
    run_training(&cfg, fresh.path(), &RunOptions::default()).unwrap();
    assert!(max_diff(&checkpoint_values(fresh.path()), &trained_value) > 1e-3);

    // a value network without the policy whose normalizer it was trained with: refused
    let mut alone = tiny();
    alone.init_value = Some(base.path().to_path_buf());
    let out = tempfile::tempdir().unwrap();
    let e = run_training(&alone, out.path(), &RunOptions::default()).unwrap_err();
    assert!(
        e.to_string().contains("init_value needs init_policy"),
        "{e}"
    );

    // a value network of another width is refused, naming the key
    cfg.init_value = Some(base.path().to_path_buf());
    cfg.value_hidden = 64;
    let out = tempfile::tempdir().unwrap();
    let e = run_training(&cfg, out.path(), &RunOptions::default()).unwrap_err();
    assert!(e.to_string().contains("init_value"), "{e}");
}
