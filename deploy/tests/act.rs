//! The safe-input and safe-output contract of `Policy::act` (non-finite inputs, lengths,
//! action bounds, out-of-range knobs, overflow) and the loading checks of `from_bytes` /
//! `from_tensors`, on the shipped default policy (embedded with `include_bytes!`) and on tiny
//! hand-made policies whose outputs are known.

use safetensors::tensor::TensorView;
use ucnc_deploy::{
    Architecture, Error, Kernel, OutOfRange, Policy, PolicyConfig, TensorData, TensorRef,
    DEFAULT_ACTION_BOUNDS,
};

/// The shipped policy (film*-c, 46 observations, TWR in [1.6, 4.5], 4 actions).
static DEFAULT: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../racing/assets/default/policy.safetensors"
));

/// A `fixed` policy `3 -> 2 -> 2 -> 2` with identity activation and a `[0, 10]` knob it
/// ignores: `m = out(fc2(fc1((o - 1) / 2)))`, every layer the identity plus a bias; `fc1`
/// (2 x 3) keeps the first two inputs.
fn tiny_fixed(out_bias: [f32; 2]) -> Policy {
    let cfg = PolicyConfig::from_json(
        r#"{"architecture":"fixed","obs_dim":3,"action_dim":2,"hidden":2,
            "activation":{"kind":"identity"},"conditioning":{"ranges":[[0,10]]}}"#,
    )
    .expect("config");
    let fc1 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    let eye = [1.0, 0.0, 0.0, 1.0];
    let zero = [0.0, 0.0];
    let t = |name: &'static str, shape: &'static [usize], data: &'static [f32]| TensorRef {
        name,
        shape,
        data: TensorData::F32(data),
    };
    let out_bias: &'static [f32] = Box::leak(Box::new(out_bias));
    let tensors = [
        t("fc1.weight", &[2, 3], Box::leak(Box::new(fc1))),
        t("fc1.bias", &[2], Box::leak(Box::new(zero))),
        t("fc2.weight", &[2, 2], Box::leak(Box::new(eye))),
        t("fc2.bias", &[2], Box::leak(Box::new(zero))),
        t("out.weight", &[2, 2], Box::leak(Box::new(eye))),
        t("out.bias", &[2], out_bias),
        t("obs_norm.mean", &[3], &[1.0, 1.0, 1.0]),
        t("obs_norm.std", &[3], &[2.0, 2.0, 2.0]),
        t("log_std", &[2], &[-0.5, -0.5]),
    ];
    Policy::from_tensors(cfg, &tensors).expect("tiny policy")
}

/// A `naive-c` policy `1 obs + 1 knob -> 1 -> 1 -> 1`, identity activation, all weights 1:
/// `m = o + c(z)` with `c` mapping the knob range `[2, 4]` onto `[-1, 1]`, so `m = o + z - 3`.
fn tiny_naive_c() -> Policy {
    let cfg = PolicyConfig::from_json(
        r#"{"architecture":"naive-c","obs_dim":1,"action_dim":1,"hidden":1,
            "activation":{"kind":"identity"},"conditioning":{"ranges":[{"lo":2,"hi":4}]}}"#,
    )
    .expect("config");
    let t = |name: &'static str, shape: &'static [usize], data: &'static [f32]| TensorRef {
        name,
        shape,
        data: TensorData::F32(data),
    };
    let tensors = [
        t("fc1.weight", &[1, 2], &[1.0, 1.0]),
        t("fc1.bias", &[1], &[0.0]),
        t("fc2.weight", &[1, 1], &[1.0]),
        t("fc2.bias", &[1], &[0.0]),
        t("out.weight", &[1, 1], &[1.0]),
        t("out.bias", &[1], &[0.0]),
        t("obs_norm.mean", &[1], &[0.0]),
        t("obs_norm.std", &[1], &[1.0]),
    ];
    Policy::from_tensors(cfg, &tensors).expect("tiny policy")
}

fn default_policy() -> Policy {
    Policy::from_bytes(DEFAULT).expect("the shipped policy loads from embedded bytes")
}

#[test]
fn loads_the_shipped_policy_from_embedded_bytes() {
    let p = default_policy();
    assert_eq!(p.architecture(), Architecture::FilmStarC);
    assert_eq!((p.obs_dim(), p.cond_dim(), p.action_dim()), (46, 1, 4));
    assert_eq!((p.knob_ranges()[0].lo, p.knob_ranges()[0].hi), (1.6, 4.5));
    assert_eq!(p.action_bounds(), DEFAULT_ACTION_BOUNDS);
    assert_eq!(p.out_of_range(), OutOfRange::Clamp);
    assert_eq!(p.kernel(), Kernel::detect());
}

#[test]
fn hand_checked_forward() {
    // (o - 1) / 2 for o = [3, -1, 100] is [1, -1, 49.5]; fc1 keeps [1, -1]; + bias [0.25, 0]
    let mut p = tiny_fixed([0.25, 0.0]);
    let mut a = [9.0f32; 2];
    p.mean(&[3.0, -1.0, 100.0], &[5.0], &mut a).expect("mean");
    assert_eq!(a, [1.25, -1.0]);
    // the checked call clamps 1.25 to the default bound 1
    let mut b = [9.0f32; 2];
    p.act(&[3.0, -1.0, 100.0], &[5.0], &mut b).expect("act");
    assert_eq!(b, [1.0, -1.0]);
    // naive-c: m = o + z - 3
    let mut q = tiny_naive_c();
    let mut m = [0f32];
    q.mean(&[0.5], &[3.5], &mut m).expect("mean");
    assert_eq!(m, [1.0]);
}

#[test]
fn act_equals_mean_bit_for_bit_inside_the_bounds() {
    let mut p = default_policy();
    // the shipped policy's raw outputs exceed [-1, 1]; with wide bounds nothing is clamped
    p.set_action_bounds(-1e30, 1e30).expect("bounds");
    let mut rows = 0;
    for k in Kernel::ALL {
        if p.set_kernel(k).is_err() {
            continue;
        }
        for r in 0..200 {
            let obs: Vec<f32> = (0..46)
                .map(|i| ((r * 46 + i) as f32 * 0.37).sin())
                .collect();
            let z = [1.6 + 2.9 * r as f32 / 199.0];
            let (mut a, mut m) = ([0f32; 4], [0f32; 4]);
            p.act(&obs, &z, &mut a).expect("act");
            p.mean(&obs, &z, &mut m).expect("mean");
            assert_eq!(a.map(f32::to_bits), m.map(f32::to_bits), "{k:?} row {r}");
            rows += 1;
        }
    }
    assert!(rows >= 200);
}

#[test]
fn non_finite_observation_or_knob_is_an_error_and_writes_nothing() {
    let mut p = default_policy();
    let obs = [0.1f32; 46];
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut o = obs;
        o[17] = bad;
        let mut a = [7.0f32; 4];
        match p.act(&o, &[3.0], &mut a) {
            Err(Error::NonFiniteInput { what, index, .. }) => {
                assert_eq!((what, index), ("observation", 17))
            }
            other => panic!("{bad}: {other:?}"),
        }
        assert_eq!(a, [7.0; 4], "action_out untouched on error");
        match p.act(&obs, &[bad], &mut a) {
            Err(Error::NonFiniteInput { what, index, .. }) => {
                assert_eq!((what, index), ("conditioning", 0))
            }
            other => panic!("{bad}: {other:?}"),
        }
        assert_eq!(a, [7.0; 4]);
    }
    // under every out-of-range mode
    for mode in [
        OutOfRange::Clamp,
        OutOfRange::Extrapolate,
        OutOfRange::Error,
    ] {
        p.set_out_of_range(mode);
        assert!(
            p.act(&obs, &[f32::NAN], &mut [0f32; 4]).is_err(),
            "{mode:?}"
        );
    }
    // a fixed policy checks its (ignored) knob too
    let mut f = tiny_fixed([0.0, 0.0]);
    assert!(matches!(
        f.act(&[0.0; 3], &[f32::NAN], &mut [0f32; 2]),
        Err(Error::NonFiniteInput { .. })
    ));
}

#[test]
fn wrong_lengths_are_errors() {
    let mut p = default_policy();
    let mut a = [0f32; 4];
    let len = |r: Result<(), Error>| match r {
        Err(Error::Length {
            what,
            expected,
            got,
        }) => (what, expected, got),
        other => panic!("{other:?}"),
    };
    assert_eq!(
        len(p.act(&[0.0; 45], &[3.0], &mut a)),
        ("observation", 46, 45)
    );
    assert_eq!(
        len(p.act(&[0.0; 47], &[3.0], &mut a)),
        ("observation", 46, 47)
    );
    assert_eq!(len(p.act(&[0.0; 46], &[], &mut a)), ("conditioning", 1, 0));
    assert_eq!(
        len(p.act(&[0.0; 46], &[3.0, 1.0], &mut a)),
        ("conditioning", 1, 2)
    );
    assert_eq!(
        len(p.act(&[0.0; 46], &[3.0], &mut [0f32; 3])),
        ("action", 4, 3)
    );
    assert_eq!(
        len(p.mean(&[0.0; 46], &[3.0], &mut [0f32; 5])),
        ("action", 4, 5)
    );
    assert_eq!(len(p.mean(&[0.0; 46], &[], &mut a)), ("conditioning", 1, 0));
    assert!(p.act(&[0.0; 46], &[3.0], &mut a).is_ok());
    // `fixed`: `act` wants its declared knob count, `mean` ignores the conditioning
    let mut f = tiny_fixed([0.0, 0.0]);
    assert!(f.act(&[0.0; 3], &[], &mut [0f32; 2]).is_err());
    assert!(f.mean(&[0.0; 3], &[], &mut [0f32; 2]).is_ok());
}

#[test]
fn actions_are_clamped_to_the_bounds() {
    // raw outputs 5 and -3 (bias), for observation (1, 1, 1) -> normalized 0
    let mut p = tiny_fixed([5.0, -3.0]);
    let (mut a, mut m) = ([0f32; 2], [0f32; 2]);
    p.mean(&[1.0; 3], &[0.0], &mut m).expect("mean");
    assert_eq!(m, [5.0, -3.0], "mean is unclamped");
    p.act(&[1.0; 3], &[0.0], &mut a).expect("act");
    assert_eq!(a, [1.0, -1.0], "default bounds [-1, 1]");
    p.set_action_bounds(-2.0, 4.0).expect("bounds");
    p.act(&[1.0; 3], &[0.0], &mut a).expect("act");
    assert_eq!(a, [4.0, -2.0]);
    for (lo, hi) in [(1.0, -1.0), (f32::NAN, 1.0), (-1.0, f32::INFINITY)] {
        assert!(matches!(
            p.set_action_bounds(lo, hi),
            Err(Error::InvalidSetting(_))
        ));
    }
    assert_eq!(
        p.action_bounds(),
        (-2.0, 4.0),
        "a refused setting changes nothing"
    );
    // the shipped policy: every action in [-1, 1] even for far-out observations
    let mut d = default_policy();
    for r in 0..100 {
        let obs: Vec<f32> = (0..46)
            .map(|i| 50.0 * ((r * 46 + i) as f32).sin())
            .collect();
        let mut a = [0f32; 4];
        d.act(&obs, &[4.5], &mut a).expect("act");
        assert!(a.iter().all(|x| (-1.0..=1.0).contains(x)), "{a:?}");
    }
}

#[test]
fn out_of_range_knobs_clamp_extrapolate_or_error() {
    // m = o + z - 3 on the knob range [2, 4]
    let mut p = tiny_naive_c();
    p.set_action_bounds(-100.0, 100.0).expect("bounds");
    let act = |p: &mut Policy, z: f32| {
        let mut a = [0f32];
        p.act(&[0.0], &[z], &mut a).map(|_| a[0])
    };
    assert_eq!(p.out_of_range(), OutOfRange::Clamp);
    assert_eq!(act(&mut p, 7.0), Ok(1.0), "clamped to hi = 4");
    assert_eq!(act(&mut p, -5.0), Ok(-1.0), "clamped to lo = 2");
    assert_eq!(act(&mut p, 3.0), Ok(0.0), "inside: as is");
    p.set_out_of_range(OutOfRange::Extrapolate);
    assert_eq!(act(&mut p, 7.0), Ok(4.0));
    assert_eq!(act(&mut p, -5.0), Ok(-8.0));
    p.set_out_of_range(OutOfRange::Error);
    assert_eq!(
        act(&mut p, 4.5),
        Err(Error::KnobOutOfRange {
            index: 0,
            value: 4.5,
            lo: 2.0,
            hi: 4.0
        })
    );
    assert_eq!(act(&mut p, 4.0), Ok(1.0), "the ends are inside");
    assert_eq!(act(&mut p, 2.0), Ok(-1.0));
    // the raw mean always extrapolates
    let mut m = [0f32];
    p.mean(&[0.0], &[7.0], &mut m).expect("mean");
    assert_eq!(m, [4.0]);

    // the shipped policy: a knob above the range acts as the range's end under Clamp
    let mut d = default_policy();
    let obs: Vec<f32> = (0..46).map(|i| (i as f32 * 0.3).cos()).collect();
    let (mut hi, mut above) = ([0f32; 4], [0f32; 4]);
    d.act(&obs, &[4.5], &mut hi).expect("act");
    d.act(&obs, &[9.0], &mut above).expect("act");
    assert_eq!(hi, above);
    d.set_out_of_range(OutOfRange::Error);
    assert!(matches!(
        d.act(&obs, &[1.5], &mut above),
        Err(Error::KnobOutOfRange { .. })
    ));
}

#[test]
fn overflow_is_an_error_not_a_nan_action() {
    // out.bias = f32::MAX; the first input normalizes to (f32::MAX - 1) / 2, passes fc1, fc2
    // and out unchanged, and the bias takes it past f32::MAX: +inf from finite inputs.
    let mut p = tiny_fixed([f32::MAX, 0.0]);
    let mut a = [7.0f32; 2];
    match p.act(&[f32::MAX, 1.0, 1.0], &[0.0], &mut a) {
        Err(Error::NonFiniteAction { index }) => assert_eq!(index, 0),
        other => panic!("{other:?}"),
    }
    assert_eq!(a, [7.0; 2]);
    // the shipped policy on huge finite observations: a finite action or an error, never NaN
    let mut d = default_policy();
    for scale in [1e10f32, 1e30, f32::MAX] {
        let obs: Vec<f32> = (0..46)
            .map(|i| scale * (i as f32 - 20.0).signum())
            .collect();
        let mut a = [0f32; 4];
        match d.act(&obs, &[3.0], &mut a) {
            Ok(()) => assert!(a.iter().all(|x| x.is_finite())),
            Err(e) => assert!(matches!(e, Error::NonFiniteAction { .. }), "{e}"),
        }
    }
}

/// Writes a policy file of `tensors` and `metadata` (the safetensors crate's serializer).
fn file(tensors: &[(&str, Vec<usize>, Vec<f32>)], metadata: &[(&str, &str)]) -> Vec<u8> {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let views: Vec<(&str, TensorView<'_>)> = tensors
        .iter()
        .zip(&bytes)
        .map(|((n, s, _), b)| {
            (
                *n,
                TensorView::new(safetensors::Dtype::F32, s.clone(), b).expect("view"),
            )
        })
        .collect();
    // (collected into whichever map the serializer takes: std's or hashbrown's, depending
    // on whether another crate in the build enabled safetensors' `std` feature)
    let meta = metadata
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    safetensors::serialize(views, Some(meta)).expect("serialize")
}

fn tiny_file_tensors() -> Vec<(&'static str, Vec<usize>, Vec<f32>)> {
    vec![
        ("fc1.weight", vec![1, 2], vec![1.0, 1.0]),
        ("fc1.bias", vec![1], vec![0.0]),
        ("fc2.weight", vec![1, 1], vec![1.0]),
        ("fc2.bias", vec![1], vec![0.0]),
        ("out.weight", vec![1, 1], vec![1.0]),
        ("out.bias", vec![1], vec![0.0]),
        ("log_std", vec![1], vec![-0.5]),
        ("obs_norm.mean", vec![1], vec![0.0]),
        ("obs_norm.std", vec![1], vec![1.0]),
    ]
}

const TINY_CFG: &str = r#"{"architecture":"naive-c","obs_dim":1,"action_dim":1,"hidden":1,"activation":{"kind":"identity"},"conditioning":{"ranges":[{"lo":2,"hi":4}]}}"#;

#[test]
fn from_bytes_reads_a_written_file_and_refuses_broken_ones() {
    let meta = [
        ("format", "policies/v1"),
        ("kind", "policy"),
        ("config", TINY_CFG),
    ];
    let good = file(&tiny_file_tensors(), &meta);
    let mut p = Policy::from_bytes(&good).expect("tiny file");
    let mut m = [0f32];
    p.mean(&[0.5], &[3.5], &mut m).expect("mean");
    assert_eq!(m, [1.0]);

    // truncated, empty, garbage
    for cut in [0, 7, 8, 20, good.len() / 2, good.len() - 1] {
        assert!(
            matches!(Policy::from_bytes(&good[..cut]), Err(Error::Format(_))),
            "cut at {cut}"
        );
    }
    // metadata
    for (k, v) in [
        ("format", "policies/v0"),
        ("kind", "value"),
        ("config", "{"),
    ] {
        let bad: Vec<(&str, &str)> = meta
            .iter()
            .map(|&(a, b)| if a == k { (a, v) } else { (a, b) })
            .collect();
        assert!(
            matches!(
                Policy::from_bytes(&file(&tiny_file_tensors(), &bad)),
                Err(Error::Metadata { .. })
            ),
            "{k} = {v}"
        );
    }
    assert!(matches!(
        Policy::from_bytes(&file(&tiny_file_tensors(), &meta[..2])),
        Err(Error::Metadata { key: "config", .. })
    ));
    // tensors: missing, misshapen, extra, non-finite, another dtype
    let mut t = tiny_file_tensors();
    t.retain(|(n, _, _)| *n != "fc2.bias");
    assert_eq!(
        Policy::from_bytes(&file(&t, &meta)).err(),
        Some(Error::MissingTensor("fc2.bias".into()))
    );
    let mut t = tiny_file_tensors();
    t[0] = ("fc1.weight", vec![2, 1], vec![1.0, 1.0]);
    assert!(matches!(
        Policy::from_bytes(&file(&t, &meta)),
        Err(Error::TensorShape { .. })
    ));
    let mut t = tiny_file_tensors();
    t.push(("heads.weight", vec![1], vec![0.0]));
    assert_eq!(
        Policy::from_bytes(&file(&t, &meta)).err(),
        Some(Error::UnexpectedTensor("heads.weight".into()))
    );
    let mut t = tiny_file_tensors();
    t[2].2[0] = f32::NAN;
    assert!(matches!(
        Policy::from_bytes(&file(&t, &meta)),
        Err(Error::NonFiniteWeight { index: 0, .. })
    ));
    let mut t = tiny_file_tensors();
    t[8].2[0] = 0.0;
    assert!(matches!(
        Policy::from_bytes(&file(&t, &meta)),
        Err(Error::InvalidConfig(_))
    ));
    let f64_bytes: Vec<u8> = [1.0f64].iter().flat_map(|x| x.to_le_bytes()).collect();
    let views = vec![(
        "fc1.bias",
        TensorView::new(safetensors::Dtype::F64, vec![1], &f64_bytes).expect("view"),
    )];
    let meta_map = meta
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    let bytes = safetensors::serialize(views, Some(meta_map)).expect("serialize");
    assert!(matches!(
        Policy::from_bytes(&bytes),
        Err(Error::TensorDtype { .. })
    ));
    // flipped bytes anywhere: an error or a policy, never a panic
    for i in (0..good.len()).step_by(3) {
        let mut b = good.clone();
        b[i] ^= 0x5a;
        if let Ok(mut p) = Policy::from_bytes(&b) {
            let _ = p.act(&[0.5], &[3.0], &mut [0f32]);
        }
    }
}

#[test]
fn from_tensors_checks_data_lengths() {
    let cfg = PolicyConfig::from_json(TINY_CFG).expect("config");
    let t = |name: &'static str, shape: &'static [usize], data: &'static [f32]| TensorRef {
        name,
        shape,
        data: TensorData::F32(data),
    };
    let tensors = [
        t("fc1.weight", &[1, 2], &[1.0]), // one value short
        t("fc1.bias", &[1], &[0.0]),
    ];
    assert!(matches!(
        Policy::from_tensors(cfg, &tensors),
        Err(Error::TensorShape { .. })
    ));
}

#[test]
fn error_messages_name_the_input() {
    // The per-call errors carry only numbers and static names.
    let e = Error::NonFiniteInput {
        what: "observation",
        index: 3,
        value: f32::NAN,
    };
    assert_eq!(e.to_string(), "observation[3] = NaN is not finite");
}

#[test]
fn the_recorded_observation_layout_is_checked_block_by_block() {
    let p = default_policy();
    let recorded = p
        .observation_layout()
        .expect("the shipped default records its observation layout")
        .to_string();
    assert!(recorded.contains("\"next_gate\""), "{recorded}");
    p.check_observation_layout(&recorded).unwrap();
    // the gate corners in the body frame: same length, another meaning
    let body = recorded.replace(
        r#"{"name":"next_gate","offset":18,"size":12,"frame":"world"}"#,
        r#"{"name":"next_gate","offset":18,"size":12,"frame":"body"}"#,
    );
    assert_ne!(body, recorded);
    let e = p.check_observation_layout(&body).unwrap_err();
    assert!(matches!(e, Error::ObservationLayout(_)), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("block 4") && msg.contains("world") && msg.contains("body"),
        "{msg}"
    );
    // a block missing, and text that is not a layout
    let fewer = recorded.replace(
        r#",{"name":"previous_action","offset":42,"size":4,"frame":"none"}"#,
        "",
    );
    assert_ne!(fewer, recorded);
    assert!(p
        .check_observation_layout(&fewer)
        .unwrap_err()
        .to_string()
        .contains("nothing"));
    assert!(p.check_observation_layout("not json").is_err());
    assert!(p.check_observation_layout("{}").is_err());
    // a file without a recorded layout passes any
    let tiny = tiny_fixed([0.0, 0.0]);
    assert_eq!(tiny.observation_layout(), None);
    tiny.check_observation_layout("{}").unwrap();
}
