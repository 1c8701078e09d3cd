//! A log-std that depends on the conditioning (`LogStdMode::Conditioned`): a fresh one is the
//! shared one, it is affine in the encoded knob, the raw-buffer view computes the same rows
//! and the same gradient as candle, and it is saved and loaded with the policy.

mod common;

use candle_core::{Device, Result, Tensor, Var};
use common::{cond_rows, randomize, small_cfg};
use ucnc_policies::{Architecture, ConditionedPolicy, LogStdMode, Policy, LOG_STD_COND};

/// The architectures that see the conditioning and have a raw-buffer view.
const FLAT_CONDITIONED: [Architecture; 5] = [
    Architecture::NaiveC,
    Architecture::NaiveD,
    Architecture::FilmC,
    Architecture::FilmStarC,
    Architecture::FilmStarD,
];

fn conditioned(arch: Architecture) -> ucnc_policies::PolicyConfig {
    small_cfg(arch, 16).with_log_std(LogStdMode::Conditioned)
}

#[test]
fn a_fresh_conditioned_log_std_is_the_shared_one() -> Result<()> {
    for arch in FLAT_CONDITIONED
        .into_iter()
        .chain([Architecture::MultiheadD])
    {
        let p = Policy::new(&conditioned(arch), 3)?;
        let rows = p
            .conditioned_log_std(&cond_rows(9, 4))?
            .expect("a conditioned log-std gives rows")
            .to_vec2::<f32>()?;
        let shared = p.log_std().to_vec1::<f32>()?;
        assert_eq!(rows.len(), 9);
        for r in rows {
            assert_eq!(r, shared, "{arch}");
        }
        // the shared parameterization gives no rows, and its config is written as before
        let q = Policy::new(&small_cfg(arch, 16), 3)?;
        assert!(q.conditioned_log_std(&cond_rows(2, 1))?.is_none());
        let json = serde_json::to_string(q.config()).unwrap();
        assert!(!json.contains("\"log_std\""), "{json}");
        let json = serde_json::to_string(p.config()).unwrap();
        assert!(json.contains("\"log_std\":\"conditioned\""), "{json}");
    }
    let fixed = conditioned(Architecture::Fixed);
    let err = Policy::new(&fixed, 0).unwrap_err().to_string();
    assert!(err.contains("conditioned"), "{err}");
    Ok(())
}

/// With continuous encoding (linear in each knob inside its range) the log-std of the
/// midpoint of two knob settings is the mean of theirs; one-hot rows are `s + S_bin`.
#[test]
fn the_log_std_is_affine_in_the_encoded_knob() -> Result<()> {
    let dev = Device::Cpu;
    let mut p = Policy::new(&conditioned(Architecture::FilmStarC), 1)?;
    randomize(&mut p, 5, 7)?;
    let c = Tensor::new(&[[1.9f32, -30.0], [4.1, 40.0], [3.0, 5.0]], &dev)?;
    let ls = p.conditioned_log_std(&c)?.unwrap().to_vec2::<f32>()?;
    for ((mid, lo), hi) in ls[2].iter().zip(&ls[0]).zip(&ls[1]) {
        approx::assert_abs_diff_eq!(*mid, 0.5 * (lo + hi), epsilon = 1e-5);
    }
    assert!(
        (ls[0][0] - ls[1][0]).abs() > 1e-3,
        "the knob changes the log-std"
    );
    // naive-d: 5 x 3 bins; TWR 1.6 is bin 0 of the first knob, -45 deg bin 0 of the second
    let mut d = Policy::new(&conditioned(Architecture::NaiveD), 1)?;
    randomize(&mut d, 6, 7)?;
    let s = d.log_std().to_vec1::<f32>()?;
    let big_s = d.tensor(LOG_STD_COND).unwrap().to_vec2::<f32>()?;
    assert_eq!(big_s.len(), 3);
    assert_eq!(big_s[0].len(), 8);
    let row = d
        .conditioned_log_std(&Tensor::new(&[[1.6f32, -45.0]], &dev)?)?
        .unwrap()
        .to_vec2::<f32>()?;
    for j in 0..3 {
        approx::assert_abs_diff_eq!(row[0][j], s[j] + big_s[j][0] + big_s[j][5], epsilon = 1e-6);
    }
    Ok(())
}

/// `FlatNet::log_std_rows` equals the candle rows, and `FlatNet::log_std_backward` equals
/// candle's autograd of `sum(G * ln sigma(c))` for a random `G`.
#[test]
fn the_flat_view_computes_the_candle_rows_and_gradient() -> Result<()> {
    for arch in FLAT_CONDITIONED {
        let mut p = Policy::new(&conditioned(arch), 2)?;
        p.set_forward_backend(ucnc_policies::ForwardBackend::Fused);
        randomize(&mut p, 9, 7)?;
        let rows = 13;
        let cond = cond_rows(rows, 3);
        let flat = p.flat_net()?.expect("a flat view");
        let cond_v = cond.flatten_all()?.to_vec1::<f32>()?;
        let mut ls = Vec::new();
        flat.log_std_rows(&cond_v, rows, &mut ls);
        let want = p.conditioned_log_std(&cond)?.unwrap();
        let want_v = want.flatten_all()?.to_vec1::<f32>()?;
        for (a, b) in ls.iter().zip(&want_v) {
            approx::assert_abs_diff_eq!(a, b, epsilon = 1e-5);
        }
        let g = common::pseudo(rows, 3, -1.0, 1.0, 17);
        let loss = (want * &g)?.sum_all()?;
        let grads = loss.backward()?;
        let mut packed = vec![f32::NAN; flat.params().len()];
        flat.log_std_backward(
            &cond_v,
            &g.flatten_all()?.to_vec1::<f32>()?,
            rows,
            &mut packed,
        );
        let vars: Vec<(String, Var)> = p.named_vars();
        let mut checked = 0;
        for seg in flat.segments() {
            let Some((_, var)) = vars.iter().find(|(n, _)| *n == seg.name) else {
                continue;
            };
            if seg.name != "log_std" && seg.name != LOG_STD_COND {
                continue;
            }
            let want = grads.get(var.as_tensor()).unwrap().flatten_all()?;
            let want = want.to_vec1::<f32>()?;
            for (a, b) in packed[seg.range()].iter().zip(&want) {
                approx::assert_abs_diff_eq!(a, b, epsilon = 1e-4);
            }
            checked += 1;
        }
        assert_eq!(checked, 2, "{arch}: both log-std tensors compared");
        assert!(
            packed.iter().filter(|x| x.is_nan()).count() == packed.len() - 3 - 3 * flat_enc(arch),
            "{arch}: only the log-std ranges written"
        );
    }
    Ok(())
}

/// Encoded width of `small_cfg`'s two knobs: 2 continuous, 5 + 3 one-hot bins.
fn flat_enc(arch: Architecture) -> usize {
    if arch.is_discrete() {
        8
    } else {
        2
    }
}

#[test]
fn a_conditioned_log_std_is_saved_and_loaded() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let mut p = Policy::new(&conditioned(Architecture::FilmStarD), 4)?;
    randomize(&mut p, 2, 7)?;
    let path = dir.path().join("p.safetensors");
    p.save(&path)?;
    let q = Policy::load(&path)?;
    assert_eq!(q.config(), p.config());
    let c = cond_rows(6, 8);
    assert_eq!(
        p.conditioned_log_std(&c)?.unwrap().to_vec2::<f32>()?,
        q.conditioned_log_std(&c)?.unwrap().to_vec2::<f32>()?
    );
    // the same weights under a shared config are refused (an extra tensor), not misread
    let shared = Policy::new(&small_cfg(Architecture::FilmStarD, 16), 4)?;
    let err = Policy::load_expecting(&path, shared.config())
        .unwrap_err()
        .to_string();
    assert!(err.contains("config") || err.contains("log_std"), "{err}");
    Ok(())
}
