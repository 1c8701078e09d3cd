//! The plain-Rust deployment path equals the candle forward within 1e-5, for every
//! architecture, over random weights, normalizers, inputs and conditioning, the TWR knob on a
//! linear or a log scale (proptest).

mod common;

use candle_core::{Device, Tensor};
use common::small_cfg;
use proptest::prelude::*;
use ucnc_policies::{Architecture, ConditionedPolicy, DeployPolicy, Kernel, Policy, Warp};

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn deploy_matches_candle(
        (mut cfg, seed) in common::cfg_strategy(&[5, 16, 37, 128]),
        log_twr in any::<bool>(),
        obs in prop::collection::vec(-5.0f32..5.0, 20),
        twr in 1.0f32..5.5,
        yaw in -70.0f32..70.0,
    ) {
        let (arch, obs_dim) = (cfg.architecture, cfg.obs_dim);
        if log_twr {
            // TWR read as ln(TWR - 1); the drawn TWR reaches down to 1.0, below the warp's shift
            cfg.conditioning.ranges[0].warp = Warp::Log { shift: 1.0 };
        }
        let fail = |e: String| TestCaseError::fail(e);
        let p = common::random_policy(&cfg, seed)?;
        let o = &obs[..obs_dim];
        let z = [twr, yaw];
        let ot = Tensor::from_slice(o, (1, obs_dim), &Device::Cpu).map_err(|e| fail(e.to_string()))?;
        let zt = Tensor::from_slice(&z, (1, 2), &Device::Cpu).map_err(|e| fail(e.to_string()))?;
        let want = p.mean(&ot, &zt).and_then(|m| m.flatten_all()?.to_vec1::<f32>()).map_err(|e| fail(e.to_string()))?;
        let mut d = DeployPolicy::from_policy(&p).map_err(|e| fail(e.to_string()))?;
        for kernel in [Kernel::Avx512, Kernel::Avx2, Kernel::Portable] {
            if d.set_kernel(kernel).is_err() {
                continue;
            }
            let mut got = [0f32; 3];
            d.act(o, &z, &mut got).map_err(|e| fail(e.to_string()))?;
            let scale = want.iter().fold(1.0f32, |m, x| m.max(x.abs()));
            for (g, w) in got.iter().zip(&want) {
                prop_assert!((g - w).abs() <= 1e-5 * scale, "{arch} {kernel:?}: {got:?} vs {want:?}");
            }
        }
    }
}

#[test]
fn deploy_rejects_bad_lengths() -> candle_core::Result<()> {
    let p = Policy::new(&small_cfg(Architecture::FilmStarC, 8), 0)?;
    let mut d = DeployPolicy::from_policy(&p)?;
    let mut a = [0f32; 3];
    assert!(d.act(&[0.0; 6], &[3.0, 0.0], &mut a).is_err());
    assert!(d.act(&[0.0; 7], &[3.0], &mut a).is_err());
    assert!(d.act(&[0.0; 7], &[3.0, 0.0], &mut [0f32; 2]).is_err());
    assert!(d.act(&[0.0; 7], &[3.0, 0.0], &mut a).is_ok());
    Ok(())
}

#[test]
fn deploy_load_from_file() -> candle_core::Result<()> {
    let dir = tempfile::tempdir()?;
    let p = Policy::new(&small_cfg(Architecture::MultiheadD, 8), 0)?;
    let path = dir.path().join("p.safetensors");
    p.save(&path)?;
    let mut a = DeployPolicy::load(&path)?;
    let mut b = DeployPolicy::from_policy(&p)?;
    let (mut ya, mut yb) = ([0f32; 3], [0f32; 3]);
    a.act(&[0.5; 7], &[2.0, 10.0], &mut ya)?;
    b.act(&[0.5; 7], &[2.0, 10.0], &mut yb)?;
    assert_eq!(ya, yb);
    Ok(())
}
