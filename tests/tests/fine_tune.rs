//! Fine-tuning (`TrainConfig::init_policy`): the run starts from the given policy's weights
//! and normalizer, `ppo.policy_warmup_updates` keeps the policy frozen while the fresh value
//! network learns, and a policy of another shape is refused.

use examples::train::{run_training, RunOptions, TrainConfig};
use policies::{ConditionedPolicy, Policy};
use quadsim::{BuiltinTrack, TrackSource};
use std::path::Path;

fn tiny() -> TrainConfig {
    let mut c = TrainConfig {
        hidden: 16,
        value_hidden: 32,
        num_envs: 6,
        total_steps: 2 * 6 * 32,
        checkpoint_every: 1,
        ..TrainConfig::default()
    };
    c.env.track = TrackSource::Builtin(BuiltinTrack::Square);
    c.ppo.n_steps = 32;
    c.ppo.n_epochs = 2;
    c.ppo.num_minibatches = 2;
    c
}

fn weights(p: &Policy) -> Vec<(String, Vec<f32>)> {
    let mut w: Vec<(String, Vec<f32>)> = p
        .named_vars()
        .into_iter()
        .map(|(n, v)| (n, v.as_tensor().flatten_all().unwrap().to_vec1().unwrap()))
        .collect();
    w.sort_by(|a, b| a.0.cmp(&b.0));
    w
}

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
