//! Issue 15: training that diverges stops with an error and keeps its last good checkpoint; a
//! checkpoint with a NaN weight is refused; temporaries of an interrupted write are removed;
//! arbitrary or corrupted checkpoint bytes give an error, never a panic.

mod common;

use std::collections::HashMap;

use common::batch::{Buffers, Dynamics};
use common::{mlp_nets, short_ppo, Point, PointEnv};
use proptest::prelude::*;
use serde::{Deserialize, Serialize};
use ucnc_rl::CHECKPOINT_FILE;
use ucnc_rl::{EnvError, EnvSpec, RlError, TrainOptions, Trainer, VecEnv};

fn nets(seed: u64) -> (policies::mlp::MlpPolicy, policies::mlp::MlpValue) {
    mlp_nets(8, seed)
}

/// [`Point`] whose rewards turn NaN after `good_steps` steps (a diverging simulator or
/// reward): the update that sees them must not be kept.
#[derive(Serialize, Deserialize)]
struct Poisoned {
    inner: Point,
    steps: u64,
    good_steps: u64,
}

impl Dynamics for Poisoned {
    fn spec(&self) -> EnvSpec {
        self.inner.spec()
    }
    fn reset(&mut self, seed: u64, out: &mut Buffers) {
        self.inner.reset(seed, out)
    }
    fn step(&mut self, actions: &[f32], out: &mut Buffers) -> Result<(), EnvError> {
        self.inner.step(actions, out)?;
        self.steps += 1;
        if self.steps > self.good_steps {
            out.rew.iter_mut().for_each(|r| *r = f32::NAN);
        }
        Ok(())
    }
}

/// Training that diverged (NaN losses, logged as `null`) ran to the end and exited 0 with
/// "policy written". Now the first non-finite update is an [`RlError::Diverged`], and the
/// checkpoint on disk is the one of the last good update, which still resumes.
#[test]
fn diverging_training_stops_and_keeps_the_last_good_checkpoint() {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut env = PointEnv::new(4).map(|inner| Poisoned {
        inner,
        steps: 0,
        good_steps: 2 * 16,
    });
    let (p, v) = nets(3);
    let mut t = Trainer::new(short_ppo(), p, v, env.spec(), 11).expect("trainer");
    let metrics = dir.path().join("metrics.jsonl");
    let opts = TrainOptions {
        metrics_path: Some(metrics.clone()),
        ..common::checkpoints(dir.path(), 1, None)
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
    let mut t = Trainer::new(short_ppo(), p, v, env.spec(), 11).expect("trainer");
    t.train(&mut env, 16 * 4, &common::checkpoints(dir, 0, None))
        .expect("train");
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
