//! Issue 15: training that diverges stops with an error and keeps its last good checkpoint; a
//! checkpoint with a NaN weight is refused; temporaries of an interrupted write are removed;
//! arbitrary or corrupted checkpoint bytes give an error, never a panic.

mod common;

use std::collections::HashMap;

use common::PointEnv;
use policies::mlp::{MlpPolicy, MlpValue};
use policies::Activation;
use proptest::prelude::*;
use ucnc_rl::CHECKPOINT_FILE;
use ucnc_rl::{EnvError, EnvSpec, PpoConfig, RlError, TrainOptions, Trainer, VecEnv};

fn nets(seed: u64) -> (MlpPolicy, MlpValue) {
    (
        MlpPolicy::new(2, 1, 1, &[8], Activation::Tanh, 0.0, seed).expect("policy"),
        MlpValue::new(2, 1, &[8], Activation::Tanh, seed + 1).expect("value"),
    )
}

fn cfg() -> PpoConfig {
    PpoConfig {
        n_steps: 16,
        n_epochs: 2,
        num_minibatches: 4,
        learning_rate: 3e-3,
        ..Default::default()
    }
}

/// [`PointEnv`] whose rewards turn NaN after `good_steps` steps (a diverging simulator or
/// reward): the update that sees them must not be kept.
struct PoisonedEnv {
    inner: PointEnv,
    steps: u64,
    good_steps: u64,
    rew: Vec<f32>,
}

impl VecEnv for PoisonedEnv {
    fn spec(&self) -> EnvSpec {
        self.inner.spec()
    }
    fn reset(&mut self, seed: u64) {
        self.inner.reset(seed)
    }
    fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        self.inner.step(actions)?;
        self.steps += 1;
        self.rew = self.inner.rewards().to_vec();
        if self.steps > self.good_steps {
            self.rew.iter_mut().for_each(|r| *r = f32::NAN);
        }
        Ok(())
    }
    fn observations(&self) -> &[f32] {
        self.inner.observations()
    }
    fn conditioning(&self) -> &[f32] {
        self.inner.conditioning()
    }
    fn rewards(&self) -> &[f32] {
        &self.rew
    }
    fn terminated(&self) -> &[bool] {
        self.inner.terminated()
    }
    fn truncated(&self) -> &[bool] {
        self.inner.truncated()
    }
    fn final_observations(&self) -> &[f32] {
        self.inner.final_observations()
    }
    fn final_conditioning(&self) -> &[f32] {
        self.inner.final_conditioning()
    }
    fn save_state(&self) -> Option<Vec<u8>> {
        self.inner.save_state()
    }
    fn load_state(&mut self, state: &[u8]) -> Result<(), EnvError> {
        self.inner.load_state(state)
    }
}

/// Training that diverged (NaN losses, logged as `null`) ran to the end and exited 0 with
/// "policy written". Now the first non-finite update is an [`RlError::Diverged`], and the
/// checkpoint on disk is the one of the last good update, which still resumes.
#[test]
fn diverging_training_stops_and_keeps_the_last_good_checkpoint() {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut env = PoisonedEnv {
        inner: PointEnv::new(4),
        steps: 0,
        good_steps: 2 * 16,
        rew: vec![0.0; 4],
    };
    let (p, v) = nets(3);
    let mut t = Trainer::new(cfg(), p, v, env.spec(), 11).expect("trainer");
    let metrics = dir.path().join("metrics.jsonl");
    let opts = TrainOptions {
        checkpoint_dir: Some(dir.path().to_path_buf()),
        checkpoint_every: 1,
        metrics_path: Some(metrics.clone()),
        ..Default::default()
    };
    match t.train(&mut env, 10 * 16 * 4, &opts) {
        Err(RlError::Diverged { update, what }) => {
            assert_eq!(update, 3, "{what}");
        }
        other => panic!("expected Diverged, got {other:?}"),
    }
    let (p, v) = nets(5);
    let resumed = Trainer::resume(&dir.path().join(CHECKPOINT_FILE), p, v, env.spec())
        .expect("the last good checkpoint resumes");
    assert_eq!(resumed.updates(), 2);
    let lines = std::fs::read_to_string(&metrics).expect("metrics");
    assert_eq!(lines.lines().count(), 3, "the diverged update is logged");
}

fn good_checkpoint(dir: &std::path::Path) -> std::path::PathBuf {
    let mut env = PointEnv::new(4);
    let (p, v) = nets(3);
    let mut t = Trainer::new(cfg(), p, v, env.spec(), 11).expect("trainer");
    let opts = TrainOptions {
        checkpoint_dir: Some(dir.to_path_buf()),
        ..Default::default()
    };
    t.train(&mut env, 16 * 4, &opts).expect("train");
    dir.join(CHECKPOINT_FILE)
}

/// A checkpoint with a NaN weight was accepted, and the resumed run computed NaN from its first
/// step. It is refused, naming the tensor.
#[test]
fn checkpoint_with_a_nan_weight_is_refused_naming_the_tensor() {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = good_checkpoint(dir.path());
    let mut tensors: HashMap<String, candle_core::Tensor> =
        candle_core::safetensors::load(&path, &candle_core::Device::Cpu).expect("load");
    let name = tensors
        .keys()
        .find(|k| k.starts_with("policy."))
        .expect("a policy tensor")
        .clone();
    let t = &tensors[&name];
    let mut v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    v[0] = f32::NAN;
    let bad = candle_core::Tensor::from_vec(v, t.shape(), &candle_core::Device::Cpu).unwrap();
    tensors.insert(name.clone(), bad);
    candle_core::safetensors::save(&tensors, &path).expect("save");
    let (p, v) = nets(1);
    let e = Trainer::resume(&path, p, v, PointEnv::new(4).spec())
        .err()
        .expect("a NaN checkpoint must be refused");
    let msg = e.to_string();
    assert!(msg.contains(&name) && msg.contains("non-finite"), "{msg}");
}

/// A kill during a checkpoint write left a 13 MB temporary file that nothing removed. The
/// atomic write's temporaries carry the writer's pid; those of dead processes are removed,
/// the live writer's are kept.
#[test]
fn temporaries_of_a_killed_writer_are_removed() {
    let dir = tempfile::tempdir().expect("temp dir");
    // pid 4194304 is above Linux's PID_MAX_LIMIT, so no process has it.
    let dead = dir.path().join(".checkpoint.safetensors.tmp.4194304");
    let live = policies::temp_path_for(&dir.path().join(CHECKPOINT_FILE));
    let other = dir.path().join("notes.tmp.1");
    for p in [&dead, &live, &other] {
        std::fs::write(p, b"partial").expect("write");
    }
    let removed = policies::remove_stale_temporaries(dir.path()).expect("cleanup");
    assert_eq!(removed, vec![dead.clone()]);
    assert!(!dead.exists() && live.exists() && other.exists());
    // And a completed write leaves no temporary behind.
    std::fs::remove_file(&live).expect("remove");
    good_checkpoint(dir.path());
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .expect("list")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        !names
            .iter()
            .any(|n| n.contains(".tmp.") && n != "notes.tmp.1"),
        "{names:?}"
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, failure_persistence: None, ..ProptestConfig::default() })]

    /// Arbitrary bytes as a checkpoint: an error, never a panic.
    #[test]
    fn arbitrary_bytes_are_not_a_checkpoint(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join(CHECKPOINT_FILE);
        std::fs::write(&path, &bytes).expect("write");
        let (p, v) = nets(1);
        prop_assert!(Trainer::resume(&path, p, v, PointEnv::new(4).spec()).is_err());
    }

    /// A real checkpoint with a few bytes overwritten or cut short (valid-looking but wrong):
    /// either it still loads (a flipped mantissa bit) or it is an error; never a panic.
    #[test]
    fn corrupted_checkpoints_error_or_load(
        flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..6),
        cut in proptest::option::of(any::<prop::sample::Index>()),
    ) {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = good_checkpoint(dir.path());
        let mut bytes = std::fs::read(&path).expect("read");
        for (i, b) in &flips {
            let k = i.index(bytes.len());
            bytes[k] = *b;
        }
        if let Some(c) = cut {
            bytes.truncate(c.index(bytes.len()));
        }
        std::fs::write(&path, &bytes).expect("write");
        let (p, v) = nets(1);
        let _ = Trainer::resume(&path, p, v, PointEnv::new(4).spec());
    }
}
