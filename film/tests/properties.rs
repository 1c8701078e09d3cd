//! Property tests of the encoders and layers.

use candle_core::{DType, Device, Tensor};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use ucnc_film::{
    film, multihead, CondRange, ConditionedModule, ContinuousEncoder, FilmConfig, MultiHeadConfig,
    OneHotEncoder, SeededVarMap,
};

/// Seeded uniform `(rows, cols)` tensor in `[-scale, scale)` (candle's RNG cannot be seeded).
fn seeded(seed: u64, rows: usize, cols: usize, scale: f32) -> candle_core::Result<Tensor> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<f32> = (0..rows * cols)
        .map(|_| rng.gen_range(-scale..scale))
        .collect();
    Tensor::from_vec(v, (rows, cols), &Device::Cpu)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// Slice and tensor paths agree; one-hot rows have exactly one 1 per dimension; the joint
    /// bin is in range; the continuous encoding inverts to the input.
    #[test]
    fn encoders_agree_and_are_well_formed(
        lo in -10.0f32..10.0, span in 0.1f32..20.0, k in 1usize..20,
        xs in prop::collection::vec(-30.0f32..30.0, 1..16),
    ) {
        let r = [CondRange::new(lo, lo + span), CondRange::new(-1.0, 1.0)];
        let cont = ContinuousEncoder::new(&r).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let hot = OneHotEncoder::new(&r, &[k, 3]).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let b = xs.len();
        let rows: Vec<f32> = xs.iter().flat_map(|&x| [x, x / 30.0]).collect();
        let t = Tensor::from_slice(&rows, (b, 2), &Device::Cpu).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let ct = cont.encode(&t).and_then(|t| t.to_vec2::<f32>()).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let ht = hot.encode(&t).and_then(|t| t.to_vec2::<f32>()).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let jt = hot.joint_bins(&t).and_then(|t| t.to_vec1::<u32>()).map_err(|e| TestCaseError::fail(e.to_string()))?;
        for i in 0..b {
            let row = &rows[2 * i..2 * i + 2];
            let mut c = [0f32; 2];
            cont.encode_row(row, &mut c);
            prop_assert_eq!(&c[..], &ct[i][..]);
            let back = (c[0] + 1.0) / 2.0 * span + lo;
            prop_assert!((back - row[0]).abs() <= 1e-4 * (1.0 + row[0].abs()));
            let mut h = vec![0f32; k + 3];
            hot.encode_row(row, &mut h);
            prop_assert_eq!(&h, &ht[i]);
            prop_assert_eq!(h[..k].iter().sum::<f32>(), 1.0);
            prop_assert_eq!(h[k..].iter().sum::<f32>(), 1.0);
            prop_assert!((jt[i] as usize) < 3 * k);
            prop_assert_eq!(jt[i] as usize, hot.joint_bin(row));
        }
    }

    /// A fresh FiLM layer is the identity for any input and conditioning.
    #[test]
    fn fresh_film_identity(seed in any::<u64>(), w in 1usize..40, c in 1usize..5, b in 1usize..10) {
        let m = SeededVarMap::new(seed);
        let f = film(FilmConfig::new(w, c), m.var_builder(DType::F32, &Device::Cpu)).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let h = seeded(seed, b, w, 3.0).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let z = seeded(seed ^ 1, b, c, 3.0).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let y = f.forward_cond(&h, &z).and_then(|y| y.to_vec2::<f32>()).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(y, h.to_vec2::<f32>().map_err(|e| TestCaseError::fail(e.to_string()))?);
    }

    /// Routing a batch equals routing each row alone (rows select different heads).
    #[test]
    fn multihead_batch_equals_rows(seed in any::<u64>(), heads in prop::collection::vec(0u32..6, 1..12)) {
        let m = SeededVarMap::new(seed);
        let mh = multihead(MultiHeadConfig::new(5, 3, 6), m.var_builder(DType::F32, &Device::Cpu)).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let b = heads.len();
        let x = seeded(seed, b, 5, 1.0).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let all = mh.forward_select(&x, &heads).and_then(|t| t.to_vec2::<f32>()).map_err(|e| TestCaseError::fail(e.to_string()))?;
        for (r, &k) in heads.iter().enumerate() {
            let one = x.narrow(0, r, 1).and_then(|xr| mh.forward_select(&xr, &[k])).and_then(|t| t.to_vec2::<f32>()).map_err(|e| TestCaseError::fail(e.to_string()))?;
            for (a, e) in all[r].iter().zip(&one[0]) {
                prop_assert!((a - e).abs() <= 1e-5);
            }
        }
    }
}
