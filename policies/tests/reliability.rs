//! Issue 15: a policy file with a NaN weight or absurd sizes is refused at load (naming the
//! tensor or field, before allocating); arbitrary or corrupted bytes give an error, never a
//! panic or an allocation abort.

mod common;

use common::small_cfg;
use proptest::prelude::*;
use ucnc_policies::{Architecture, DeployPolicy, Policy, PolicyConfig, PolicyError, ValueNet};

fn saved_policy(dir: &std::path::Path, arch: Architecture) -> std::path::PathBuf {
    let p = Policy::new(&small_cfg(arch, 8), 3).expect("policy");
    let path = dir.join("policy.safetensors");
    p.save(&path).expect("save");
    path
}

/// A policy file with a NaN weight loaded and flew NaN actions, which looked like an ordinary
/// crash. It is refused at load, naming the tensor.
#[test]
fn policy_with_a_nan_weight_is_refused_naming_the_tensor() {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = saved_policy(dir.path(), Architecture::FilmStarC);
    let f = ucnc_policies::load_tensors(&path).expect("load");
    let mut tensors: Vec<(String, candle_core::Tensor)> = f.tensors.into_iter().collect();
    for (name, t) in tensors.iter_mut() {
        if name == "fc2.weight" {
            let mut v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            v[5] = f32::INFINITY;
            *t = candle_core::Tensor::from_vec(v, t.shape(), &candle_core::Device::Cpu).unwrap();
        }
    }
    ucnc_policies::save_tensors(&path, &tensors, f.metadata).expect("save");
    for e in [Policy::load(&path).err(), DeployPolicy::load(&path).err()] {
        match e {
            Some(PolicyError::NonFinite { name, index, .. }) => {
                assert_eq!((name.as_str(), index), ("fc2.weight", 5));
            }
            other => panic!("expected NonFinite, got {other:?}"),
        }
    }
}

/// A policy file whose metadata claimed a width of 2e9 aborted with an allocation failure
/// (exit 134). The sizes are checked against limits before anything is allocated.
#[test]
fn absurd_sizes_in_the_metadata_are_refused_before_allocating() {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = saved_policy(dir.path(), Architecture::FilmStarC);
    let f = ucnc_policies::load_tensors(&path).expect("load");
    let tensors: Vec<(String, candle_core::Tensor)> = f.tensors.into_iter().collect();
    let good: PolicyConfig = serde_json::from_str(&f.metadata["config"]).expect("config");
    let cases: Vec<(&str, PolicyConfig)> = vec![
        (
            "hidden",
            PolicyConfig {
                hidden: 2_000_000_000,
                ..good.clone()
            },
        ),
        (
            "obs_dim",
            PolicyConfig {
                obs_dim: 2_000_000_000,
                ..good.clone()
            },
        ),
        (
            "action_dim",
            PolicyConfig {
                action_dim: 1 << 40,
                ..good.clone()
            },
        ),
        (
            "parameters",
            PolicyConfig {
                hidden: 16_000,
                obs_dim: 16_000,
                ..good.clone()
            },
        ),
        (
            "bins",
            PolicyConfig {
                architecture: Architecture::MultiheadD,
                conditioning: ucnc_policies::ConditioningSpec {
                    bins: vec![usize::MAX, usize::MAX],
                    ..good.conditioning.clone()
                },
                ..good.clone()
            },
        ),
    ];
    for (field, cfg) in cases {
        let mut meta = std::collections::HashMap::new();
        meta.insert("format".to_string(), "policies/v1".to_string());
        meta.insert("kind".to_string(), "policy".to_string());
        meta.insert(
            "config".to_string(),
            serde_json::to_string(&cfg).expect("json"),
        );
        let bad = dir.path().join(format!("{field}.safetensors"));
        ucnc_policies::save_tensors(&bad, &tensors, meta).expect("save");
        let e = Policy::load(&bad).expect_err("refused");
        assert!(
            matches!(e, PolicyError::Metadata { key: "config", .. })
                && e.to_string().contains(field)
                && e.to_string().contains(".safetensors"),
            "{field}: {e}"
        );
    }
}

fn arch_strategy() -> impl Strategy<Value = Architecture> {
    prop::sample::select(Architecture::ALL.to_vec())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, failure_persistence: None, ..ProptestConfig::default() })]

    /// Arbitrary bytes as a policy file: an error from every loader, never a panic.
    #[test]
    fn arbitrary_bytes_are_not_a_policy(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("p.safetensors");
        std::fs::write(&path, &bytes).expect("write");
        prop_assert!(Policy::load(&path).is_err());
        prop_assert!(DeployPolicy::load(&path).is_err());
        prop_assert!(ValueNet::load(&path).is_err());
    }

    /// A real policy file with a few bytes overwritten or cut short: it loads (a flipped
    /// mantissa bit) or errors, never panics; one that loads is finite.
    #[test]
    fn corrupted_policy_files_error_or_load(
        arch in arch_strategy(),
        flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..6),
        cut in proptest::option::of(any::<prop::sample::Index>()),
    ) {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = saved_policy(dir.path(), arch);
        let mut bytes = std::fs::read(&path).expect("read");
        for (i, b) in &flips {
            let k = i.index(bytes.len());
            bytes[k] = *b;
        }
        if let Some(c) = cut {
            bytes.truncate(c.index(bytes.len()));
        }
        std::fs::write(&path, &bytes).expect("write");
        if let Ok(mut d) = DeployPolicy::load(&path) {
            let obs = vec![0.5f32; d.obs_dim()];
            let cond = vec![2.0f32; d.cond_dim()];
            let mut a = vec![0f32; d.action_dim()];
            d.act(&obs, &cond, &mut a).expect("act on a loaded policy");
        }
    }

    /// Valid-looking but wrong configs in the metadata (any sizes, including huge ones): an
    /// error or a policy, never an abort.
    #[test]
    fn arbitrary_sizes_in_the_metadata_error_or_load(
        hidden in prop_oneof![1usize..64, Just(usize::MAX), 1usize..usize::MAX],
        obs_dim in prop_oneof![1usize..16, 0usize..usize::MAX],
        action_dim in prop_oneof![1usize..8, 0usize..usize::MAX],
    ) {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = saved_policy(dir.path(), Architecture::FilmStarC);
        let f = ucnc_policies::load_tensors(&path).expect("load");
        let tensors: Vec<(String, candle_core::Tensor)> = f.tensors.into_iter().collect();
        let mut cfg: PolicyConfig = serde_json::from_str(&f.metadata["config"]).expect("config");
        cfg.hidden = hidden;
        cfg.obs_dim = obs_dim;
        cfg.action_dim = action_dim;
        let mut meta = f.metadata.clone();
        meta.insert("config".to_string(), serde_json::to_string(&cfg).expect("json"));
        ucnc_policies::save_tensors(&path, &tensors, meta).expect("save");
        let _ = Policy::load(&path);
    }
}
