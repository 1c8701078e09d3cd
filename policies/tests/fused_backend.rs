//! `ForwardBackend::Fused` computes the same mean as `ForwardBackend::Candle`, and the same
//! gradient of a loss w.r.t. every variable, for every architecture (multihead-d and tanh
//! policies fall back to candle), over random weights, normalizers, inputs and conditioning.

mod common;

use candle_core::Tensor;
use common::small_cfg;
use proptest::prelude::*;
use ucnc_policies::{Architecture, ConditionedPolicy, ForwardBackend, Policy};

/// Mean and `d sum(mean * r) / d var` for every variable, in `named_vars` order.
fn mean_and_grads(
    p: &Policy,
    obs: &Tensor,
    cond: &Tensor,
    r: &Tensor,
) -> candle_core::Result<(Vec<f32>, Vec<Vec<f32>>)> {
    let m = p.mean(obs, cond)?;
    let g = (&m * r)?.sum_all()?.backward()?;
    let grads = p
        .named_vars()
        .iter()
        .map(|(_, v)| match g.get(v.as_tensor()) {
            Some(t) => t.flatten_all()?.to_vec1::<f32>(),
            None => Ok(vec![0.0; v.elem_count()]),
        })
        .collect::<candle_core::Result<Vec<_>>>()?;
    Ok((m.flatten_all()?.to_vec1::<f32>()?, grads))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn fused_matches_candle(
        (cfg, seed) in common::cfg_strategy(&[5, 16, 37]),
        batch_i in 0usize..3,
    ) {
        let obs_dim = cfg.obs_dim;
        let batch = [1, 9, 600][batch_i];
        let fail = |e: String| TestCaseError::fail(e);
        let mut p = common::random_policy(&cfg, seed)?;
        let obs = common::pseudo(batch, obs_dim, -3.0, 3.0, seed ^ 3);
        let cond = common::cond_rows(batch, seed ^ 4);
        let r = common::pseudo(batch, cfg.action_dim, -1.0, 1.0, seed ^ 5);
        let (m_ref, g_ref) = mean_and_grads(&p, &obs, &cond, &r).map_err(|e| fail(e.to_string()))?;
        p.set_forward_backend(ForwardBackend::Fused);
        prop_assert_eq!(p.core().forward_backend(), ForwardBackend::Fused);
        let (m, g) = mean_and_grads(&p, &obs, &cond, &r).map_err(|e| fail(e.to_string()))?;
        for (a, b) in m.iter().zip(&m_ref) {
            prop_assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "mean {} vs {}", a, b);
        }
        for ((name, _), (gv, gr)) in p.named_vars().iter().zip(g.iter().zip(&g_ref)) {
            let scale = gr.iter().fold(1.0f32, |s, x| s.max(x.abs()));
            for (a, b) in gv.iter().zip(gr) {
                prop_assert!((a - b).abs() <= 2e-5 * scale, "{}: grad {} vs {}", name, a, b);
            }
        }
    }
}

/// The fused path really runs for the paper's choice (film*-c, leaky ReLU): its result
/// differs from the candle path in the last bits somewhere in a large batch, while a
/// fallback architecture (multihead-d) gives bit-equal output.
#[test]
fn fused_path_is_taken_where_it_applies() {
    let batch = 700;
    let obs = common::pseudo(batch, 7, -3.0, 3.0, 11);
    let cond = common::cond_rows(batch, 12);
    let run = |arch: Architecture, backend: ForwardBackend| {
        let mut p = Policy::new(&small_cfg(arch, 64), 5).unwrap();
        common::randomize(&mut p, 5, 7).unwrap();
        p.set_forward_backend(backend);
        p.mean(&obs, &cond)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    let (c, f) = (
        run(Architecture::FilmStarC, ForwardBackend::Candle),
        run(Architecture::FilmStarC, ForwardBackend::Fused),
    );
    assert!(c
        .iter()
        .zip(&f)
        .all(|(a, b)| (a - b).abs() <= 1e-4 * (1.0 + a.abs())));
    assert_ne!(c, f, "identical to the last bit: was the fused path used?");
    assert_eq!(
        run(Architecture::MultiheadD, ForwardBackend::Candle),
        run(Architecture::MultiheadD, ForwardBackend::Fused)
    );
}

/// New networks start on the fused backend (it falls back to candle where its kernels do not
/// apply, e.g. `multihead-d`, whose mean then equals candle's bit for bit).
#[test]
fn new_networks_default_to_the_fused_backend() {
    let cfg = small_cfg(Architecture::FilmStarC, 8);
    assert_eq!(ForwardBackend::default(), ForwardBackend::Fused);
    assert_eq!(
        Policy::new(&cfg, 0).unwrap().forward_backend(),
        ForwardBackend::Fused
    );
    let v = ucnc_policies::ValueNet::new(&ucnc_policies::ValueConfig::for_policy(&cfg), 0).unwrap();
    assert_eq!(v.forward_backend(), ForwardBackend::Fused);
    let mh = small_cfg(Architecture::MultiheadD, 8);
    let mut p = Policy::new(&mh, 2).unwrap();
    let obs = common::pseudo(4, mh.obs_dim, -1.0, 1.0, 1);
    let cond = common::cond_rows(4, 2);
    let fused = p.mean(&obs, &cond).unwrap().to_vec2::<f32>().unwrap();
    p.set_forward_backend(ForwardBackend::Candle);
    assert_eq!(
        p.mean(&obs, &cond).unwrap().to_vec2::<f32>().unwrap(),
        fused
    );
}
