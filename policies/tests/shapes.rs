//! Every architecture gives correct shapes for batch sizes 1..64 and random conditioning.

mod common;

use candle_core::{DType, Device, Tensor};
use common::{cond_rows, pseudo, small_cfg};
use proptest::prelude::*;
use ucnc_policies::{
    Architecture, ConditionedPolicy, Policy, ValueConfig, ValueFunction, ValueNet,
};

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn all_architectures_shapes(arch_i in 0usize..7, b in 1usize..=64, seed in any::<u64>()) {
        let arch = Architecture::ALL[arch_i];
        let cfg = small_cfg(arch, 16);
        let p = Policy::new(&cfg, seed).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let obs = pseudo(b, 7, -3.0, 3.0, seed);
        let cond = cond_rows(b, seed);
        let m = p.mean(&obs, &cond).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(m.dims(), &[b, 3]);
        let ls = p.log_std();
        prop_assert_eq!(ls.dims(), &[3]);
        let d = p.distribution(&obs, &cond).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let lp = d.log_prob(&m).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(lp.dims(), &[b]);
        let v = ValueNet::new(&ValueConfig::for_policy(&cfg), seed).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let vv = v.value(&obs, &cond).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(vv.dims(), &[b]);
    }
}

#[test]
fn fixed_accepts_empty_conditioning() -> candle_core::Result<()> {
    let mut cfg = small_cfg(Architecture::Fixed, 8);
    cfg.conditioning = ucnc_policies::ConditioningSpec::none();
    let p = Policy::new(&cfg, 1)?;
    assert_eq!(p.cond_dim(), 0);
    let obs = pseudo(4, 7, -1.0, 1.0, 0);
    let empty = Tensor::zeros((4, 0), DType::F32, &Device::Cpu)?;
    assert_eq!(p.mean(&obs, &empty)?.dims(), &[4, 3]);
    let mut vcfg = ValueConfig::for_policy(&cfg);
    vcfg.hidden = 8;
    let v = ValueNet::new(&vcfg, 1)?;
    assert_eq!(v.value(&obs, &empty)?.dims(), &[4]);
    Ok(())
}

#[test]
fn wrong_shapes_error() -> candle_core::Result<()> {
    let p = Policy::new(&small_cfg(Architecture::FilmStarC, 8), 1)?;
    let obs = pseudo(4, 7, -1.0, 1.0, 0);
    assert!(p
        .mean(&pseudo(4, 6, 0.0, 1.0, 0), &cond_rows(4, 0))
        .is_err());
    assert!(p.mean(&obs, &pseudo(4, 1, 0.0, 1.0, 0)).is_err());
    assert!(p.mean(&obs, &cond_rows(3, 0)).is_err());
    Ok(())
}

#[test]
fn same_seed_same_weights_and_stable_names() -> candle_core::Result<()> {
    for arch in Architecture::ALL {
        let cfg = small_cfg(arch, 8);
        let a = Policy::new(&cfg, 9)?;
        let b = Policy::new(&cfg, 9)?;
        let c = Policy::new(&cfg, 10)?;
        let na: Vec<String> = a.named_vars().into_iter().map(|(n, _)| n).collect();
        let nb: Vec<String> = b.named_vars().into_iter().map(|(n, _)| n).collect();
        assert_eq!(na, nb);
        assert_eq!(na.last().map(String::as_str), Some("log_std"));
        assert_eq!(na.first().map(String::as_str), Some("fc1.weight"));
        let w = |p: &Policy| {
            p.tensor("fc1.weight")
                .and_then(|t| t.flatten_all().ok()?.to_vec1::<f32>().ok())
        };
        assert_eq!(w(&a), w(&b));
        assert_ne!(w(&a), w(&c));
    }
    Ok(())
}

#[test]
fn gradients_reach_every_policy_variable() -> candle_core::Result<()> {
    for arch in Architecture::ALL {
        let cfg = small_cfg(arch, 8);
        let p = Policy::new(&cfg, 3)?;
        // Cover every multihead head: one row per joint bin (TWR bins x yaw bins).
        let mut rows = Vec::new();
        for i in 0..5 {
            for j in 0..3 {
                rows.push(1.6 + 2.9 * (i as f32 + 0.5) / 5.0);
                rows.push(-45.0 + 90.0 * (j as f32 + 0.5) / 3.0);
            }
        }
        let cond = Tensor::from_vec(rows, (15, 2), &Device::Cpu)?;
        let obs = pseudo(15, 7, -1.0, 1.0, 4);
        let d = p.distribution(&obs, &cond)?;
        let actions = pseudo(15, 3, -1.0, 1.0, 5);
        let loss = (d.log_prob(&actions)?.mean_all()? + d.entropy()?)?;
        let g = loss.backward()?;
        for (name, v) in p.named_vars() {
            let gv = g.get(v.as_tensor());
            assert!(gv.is_some(), "{arch}: no gradient for {name}");
        }
    }
    Ok(())
}
