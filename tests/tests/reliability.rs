//! Issue 15, cross-crate: bad policies and bad evaluation inputs give errors (never a zero
//! action, a NaN table or a wrong label); training configs are bounded; arbitrary or
//! valid-looking-but-wrong train configs give an error, never a panic.

use policies::{Architecture, Policy};
use proptest::prelude::*;
use racing::eval::{eval_point, Actor, FlightSettings};
use racing::run::LoadedPolicy;
use racing::train::{TrainConfig, MAX_NUM_ENVS};

/// A run folder holding an untrained film*-c policy (TWR in [1.6, 4.5]) and its `env.toml`.
fn policy_folder(dir: &std::path::Path) -> TrainConfig {
    let cfg = TrainConfig {
        hidden: 8,
        ..TrainConfig::default()
    };
    let obs = cfg.env.observation.dim();
    let p = Policy::new(&cfg.policy_config(obs).expect("config"), 1).expect("policy");
    p.save(dir.join("policy.safetensors")).expect("save");
    std::fs::write(
        dir.join("env.toml"),
        toml::to_string(&cfg.env).expect("toml"),
    )
    .expect("env");
    cfg
}

/// An `env.toml` whose conditioning size did not match the policy flew with a sliced or
/// failing conditioning and reported a "crash" row with exit 0. It is refused at load.
#[test]
fn env_toml_with_another_conditioning_size_is_refused() {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut cfg = policy_folder(dir.path());
    LoadedPolicy::load(dir.path()).expect("matching folder loads");
    cfg.env.conditioning.kind = quadsim::ConditioningKind::TwrView;
    std::fs::write(
        dir.path().join("env.toml"),
        toml::to_string(&cfg.env).expect("toml"),
    )
    .expect("env");
    let e = LoadedPolicy::load(dir.path())
        .err()
        .expect("refused")
        .to_string();
    assert!(
        e.contains("conditioning") && e.contains("does not belong"),
        "{e}"
    );
}

/// An inference error was turned into a zero action (half thrust, 22.3 m/s^2 = 2.3 g, and zero
/// body rates: a climb, not a hover) and the flight went on as if the policy had flown it. It is the flight's error now.
#[test]
fn inference_error_is_an_error_not_a_zero_action() {
    let dir = tempfile::tempdir().expect("temp dir");
    policy_folder(dir.path());
    let lp = LoadedPolicy::load(dir.path()).expect("load");
    let obs = vec![0.0f32; lp.policy.config().obs_dim];
    let mut action = [7.0f32; 4];
    let mut actor = lp.actor();
    // no conditioning value for a conditioned policy: candle's shape error
    let e = actor.act(&obs, &[], &mut action).expect_err("must fail");
    assert!(e.to_string().contains("inference failed"), "{e}");
    actor
        .act(&obs, &[3.0], &mut action)
        .expect("a proper call works");
    assert!(action.iter().all(|a| a.abs() <= 1.0));
    // an actor producing NaN ends the flight with an error
    let mut nan_actor = |_: &[f32], _: &[f32], a: &mut [f32]| a.fill(f32::NAN);
    let settings = FlightSettings {
        laps: 1,
        max_time_s: 1.0,
    };
    let e = eval_point(&lp.env, &[3.0], &mut nan_actor, &settings).expect_err("NaN action");
    assert!(e.to_string().contains("not finite"), "{e}");
}

/// Conditioning far outside the trained range (1e30) was flown without a word. It is refused;
/// slightly outside gives a warning; inside nothing.
#[test]
fn conditioning_far_outside_the_trained_range_is_refused() {
    let dir = tempfile::tempdir().expect("temp dir");
    policy_folder(dir.path());
    let lp = LoadedPolicy::load(dir.path()).expect("load");
    assert_eq!(lp.check_conditioning(&[3.0]).expect("inside"), None);
    let w = lp.check_conditioning(&[4.8]).expect("slightly outside");
    assert!(w.expect("a warning").contains("outside the trained range"));
    for bad in [1e30f32, -5.0, f32::NAN, 6.0] {
        let e = lp
            .check_conditioning(&[bad])
            .expect_err("refused")
            .to_string();
        assert!(e.contains("far outside") || e.contains("NaN"), "{bad}: {e}");
    }
    assert!(lp.check_conditioning(&[3.0, 0.0]).is_err(), "wrong length");
}

/// `fly --max-time nan` printed NaN tables and `--max-time 1e9` grew memory without end.
#[test]
fn flight_settings_are_bounded() {
    for (laps, t) in [
        (1, f64::NAN),
        (1, 1e9),
        (1, 0.0),
        (1, -1.0),
        (0, 10.0),
        (1, f64::INFINITY),
    ] {
        let s = FlightSettings {
            laps,
            max_time_s: t,
        };
        assert!(s.validate().is_err(), "{laps} {t}");
    }
    FlightSettings::default().validate().expect("defaults");
    let dir = tempfile::tempdir().expect("temp dir");
    policy_folder(dir.path());
    let lp = LoadedPolicy::load(dir.path()).expect("load");
    let settings = FlightSettings {
        laps: 1,
        max_time_s: f64::NAN,
    };
    assert!(eval_point(&lp.env, &[3.0], &mut lp.actor(), &settings).is_err());
}

/// `eval --body-radius` (or an `env.toml`) with a body as wide as a gate's opening, or
/// negative, is an error naming the field before anything is flown; a body that fits flies.
#[test]
fn a_body_radius_that_cannot_pass_a_gate_is_refused() {
    let dir = tempfile::tempdir().expect("temp dir");
    policy_folder(dir.path());
    let mut lp = LoadedPolicy::load(dir.path()).expect("load");
    let settings = FlightSettings {
        laps: 1,
        max_time_s: 0.5,
    };
    for bad in [0.75, 3.0, -0.01, f64::NAN] {
        lp.env.body_radius = bad;
        let e = eval_point(&lp.env, &[3.0], &mut lp.actor(), &settings)
            .expect_err("refused")
            .to_string();
        assert!(e.contains("body_radius"), "{bad}: {e}");
    }
    lp.env.body_radius = 0.19;
    eval_point(&lp.env, &[3.0], &mut lp.actor(), &settings).expect("a body that fits flies");
}

/// A film*-c file placed in another architecture's slot of `ablation` was reported as that
/// architecture. The architecture stored in the file is checked against the slot.
#[test]
fn policy_in_another_architectures_slot_is_refused() {
    let dir = tempfile::tempdir().expect("temp dir");
    policy_folder(dir.path());
    let lp = LoadedPolicy::load(dir.path()).expect("load");
    lp.expect_architecture(Architecture::FilmStarC)
        .expect("its own slot");
    let e = lp
        .expect_architecture(Architecture::NaiveC)
        .expect_err("refused");
    assert!(
        e.to_string()
            .contains("holds a film*-c policy, expected naive-c"),
        "{e}"
    );
}

/// `--envs 1000000` ran out of memory. The count is bounded, and the memory estimate of a run
/// grows with it.
#[test]
fn env_count_is_bounded_with_a_memory_estimate() {
    let mut c = TrainConfig {
        num_envs: 1_000_000,
        ..TrainConfig::default()
    };
    c.ppo.num_minibatches = 1;
    let e = c.validate().expect_err("too many envs").to_string();
    assert!(
        e.contains("num_envs") && e.contains(&MAX_NUM_ENVS.to_string()),
        "{e}"
    );
    let base = TrainConfig::default();
    // 250 steps x 100 envs x 4 (3 (46 + 1) + 10) bytes + 100 x 8 KiB = 15.1 MB, by hand
    assert_eq!(
        base.memory_estimate_bytes(46),
        250 * 100 * 4 * (3 * 47 + 10) + 100 * 8192
    );
    assert!(
        c.memory_estimate_bytes(46) > 1u128 << 34,
        "1e6 envs need > 16 GiB"
    );
}

/// A relative track file in a train config means the file next to the config, and is stored
/// absolute (so the run reads the same file from any folder).
#[test]
fn train_config_track_path_is_relative_to_the_config_file() {
    let dir = tempfile::tempdir().expect("temp dir");
    let track = quadsim::Track::builtin(quadsim::BuiltinTrack::Square);
    std::fs::write(
        dir.path().join("t.toml"),
        toml::to_string(&track).expect("toml"),
    )
    .expect("w");
    std::fs::write(
        dir.path().join("c.toml"),
        "[env]\ntrack = { file = \"t.toml\" }\n",
    )
    .expect("w");
    let c = TrainConfig::from_toml_file(&dir.path().join("c.toml")).expect("config");
    match &c.env.track {
        quadsim::TrackSource::File(p) => {
            assert!(p.is_absolute() && p.ends_with("t.toml"), "{}", p.display())
        }
        other => panic!("{other:?}"),
    }
}

/// The default train config as TOML with one number replaced by an arbitrary float.
fn corrupt_one_number(text: &str, idx: usize, x: f64) -> (String, usize) {
    let mut k = 0;
    let mut out = String::new();
    for line in text.lines() {
        if let Some((key, value)) = line.split_once(" = ") {
            if value.trim().parse::<f64>().is_ok() {
                if k == idx {
                    let lit = if x.is_nan() {
                        "nan".to_string()
                    } else if x.is_infinite() {
                        if x > 0.0 {
                            "inf".into()
                        } else {
                            "-inf".into()
                        }
                    } else {
                        format!("{x:?}")
                    };
                    out.push_str(&format!("{key} = {lit}\n"));
                    k += 1;
                    continue;
                }
                k += 1;
            }
        }
        out.push_str(line);
        out.push('\n');
    }
    (out, k)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, failure_persistence: None, ..ProptestConfig::default() })]

    /// Arbitrary text as a train config: an error, never a panic.
    #[test]
    fn arbitrary_text_is_not_a_train_config(s in "\\PC{0,300}") {
        let dir = tempfile::tempdir().expect("temp dir");
        let f = dir.path().join("c.toml");
        std::fs::write(&f, &s).expect("write");
        let _ = TrainConfig::from_toml_file(&f);
    }

    /// Valid-looking but wrong train configs (one number of the full default config replaced
    /// by any float, including NaN, infinities, 1e300 and negatives): a config that validates
    /// or an error naming the file; never a panic.
    #[test]
    fn wrong_numbers_in_a_train_config_error_or_validate(
        idx in 0usize..400,
        x in prop_oneof![prop::num::f64::ANY, Just(1e300), Just(-1.0), Just(0.0), Just(2e9)],
    ) {
        let text = TrainConfig::default().to_toml().expect("toml");
        let (bad, n) = corrupt_one_number(&text, idx % 97, x);
        prop_assume!(n > 0);
        let dir = tempfile::tempdir().expect("temp dir");
        let f = dir.path().join("c.toml");
        std::fs::write(&f, &bad).expect("write");
        if let Ok(c) = TrainConfig::from_toml_file(&f) {
            prop_assert!(c.validate().is_ok());
        }
    }
}
