//! `DeployPolicy::act_batch` equals one `act` call per row, bit for bit, for every
//! architecture, and refuses wrong batch shapes before computing anything.

mod common;

use common::{cond_rows, pseudo, randomize, small_cfg};
use ucnc_policies::{Architecture, DeployPolicy, Policy, PolicyError};

#[test]
fn act_batch_equals_per_row_act_for_every_architecture() {
    let rows = 37;
    for (k, arch) in Architecture::ALL.into_iter().enumerate() {
        let cfg = small_cfg(arch, 16);
        let mut p = Policy::new(&cfg, k as u64).expect("policy");
        randomize(&mut p, 100 + k as u64, cfg.obs_dim).expect("randomize");
        let mut d = DeployPolicy::from_policy(&p).expect("deploy");
        let obs: Vec<f32> = pseudo(rows, 7, -2.0, 2.0, k as u64)
            .flatten_all()
            .and_then(|t| t.to_vec1())
            .expect("obs");
        let cond: Vec<f32> = cond_rows(rows, 9 + k as u64)
            .flatten_all()
            .and_then(|t| t.to_vec1())
            .expect("cond");
        let mut batch = vec![0f32; rows * 3];
        d.act_batch(&obs, &cond, &mut batch).expect("act_batch");
        for r in 0..rows {
            let mut one = [0f32; 3];
            d.act(
                &obs[r * 7..(r + 1) * 7],
                &cond[r * 2..(r + 1) * 2],
                &mut one,
            )
            .expect("act");
            let got: Vec<u32> = batch[r * 3..(r + 1) * 3]
                .iter()
                .map(|x| x.to_bits())
                .collect();
            let want: Vec<u32> = one.iter().map(|x| x.to_bits()).collect();
            assert_eq!(got, want, "{arch} row {r}");
        }
        // an empty batch is fine
        d.act_batch(&[], &[], &mut []).expect("empty batch");
    }
}

#[test]
fn act_batch_refuses_wrong_shapes() {
    let cfg = small_cfg(Architecture::FilmStarC, 8);
    let mut d = DeployPolicy::from_policy(&Policy::new(&cfg, 0).expect("policy")).expect("deploy");
    let obs = vec![0.1f32; 2 * 7];
    let cond = vec![2.0f32; 2 * 2];
    let mut out = vec![0f32; 2 * 3];
    let shape = |r: Result<(), PolicyError>| matches!(r, Err(PolicyError::Shape { .. }));
    assert!(shape(d.act_batch(&obs[..13], &cond, &mut out)));
    assert!(shape(d.act_batch(&obs, &cond[..3], &mut out)));
    assert!(shape(d.act_batch(&obs, &cond, &mut out[..5])));
    assert!(
        out.iter().all(|&x| x == 0.0),
        "nothing computed on a refused batch"
    );
}
