//! End-to-end smoke test of the drone-racing pipeline on a tiny case: a few PPO updates on the
//! Square track with a tiny network give finite losses, a saved policy that loads, and an
//! evaluation table row (issue 5). No full training here.

use racing::eval::{csv_row, eval_point, FlightSettings};
use racing::run::LoadedPolicy;
use racing::train::{run_training, RunOptions, TrainConfig};

fn tiny_config() -> TrainConfig {
    TrainConfig::tiny(8, 3)
}

#[test]
fn tiny_training_run_saves_a_policy_that_loads_and_flies() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config();
    let r = run_training(&cfg, dir.path(), &RunOptions::default()).unwrap();
    let m = r.summary.last.expect("updates ran");
    assert_eq!(m.update, 3);
    for (name, x) in [
        ("policy_loss", m.policy_loss),
        ("value_loss", m.value_loss),
        ("entropy", m.entropy),
        ("approx_kl", m.approx_kl),
    ] {
        assert!(x.is_finite(), "{name} = {x}");
    }
    let path = r.policy_path.expect("run finished");
    let lp = LoadedPolicy::load(dir.path()).unwrap();
    assert_eq!(lp.path, path);
    assert_eq!(lp.policy.architecture().to_string(), "film*-c");
    let settings = FlightSettings {
        laps: 1,
        max_time_s: 2.0,
    };
    let s = eval_point(&lp.env, &[3.0], &mut lp.actor(), &settings).unwrap();
    assert!(s.flight_time > 0.0 && s.flight_time <= 2.0 + 1e-9);
    assert!(s.crashed || s.timed_out || !s.lap_times.is_empty());
    assert!(s.max_speed.is_finite());
    let row = csv_row(&lp.label, &s);
    assert_eq!(
        row.split(',').count(),
        racing::eval::CSV_HEADER.split(',').count()
    );
}

#[test]
fn an_existing_run_is_not_overwritten_and_resume_checks_the_config() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = tiny_config();
    cfg.total_steps = 2 * 8 * 32;
    let opts = RunOptions {
        max_updates: Some(1),
        ..RunOptions::default()
    };
    let r = run_training(&cfg, dir.path(), &opts).unwrap();
    assert!(r.policy_path.is_none(), "paused after one update");
    // A fresh run into the same folder refuses.
    let e = run_training(&cfg, dir.path(), &RunOptions::default()).unwrap_err();
    assert!(e.to_string().contains("--resume"), "{e}");
    // Resuming with another config refuses.
    let mut other = cfg.clone();
    other.seed = 99;
    let resume = RunOptions {
        resume: true,
        ..RunOptions::default()
    };
    assert!(run_training(&other, dir.path(), &resume).is_err());
    // Resuming with the same config finishes the run.
    let r = run_training(&cfg, dir.path(), &resume).unwrap();
    assert_eq!(r.global_step, cfg.total_steps);
    assert!(r.policy_path.is_some());
}

#[test]
fn fixed_reference_policies_do_not_see_the_conditioning() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = tiny_config().fixed_twr_reference(2.7);
    cfg.total_steps = 8 * 32;
    // Also covers the candle value network (the other tests use the fused default).
    cfg.value_backend = policies::ForwardBackend::Candle;
    run_training(&cfg, dir.path(), &RunOptions::default()).unwrap();
    let lp = LoadedPolicy::load(dir.path()).unwrap();
    assert!(!lp.sees_conditioning());
    let s = eval_point(
        &lp.env,
        &[2.7],
        &mut lp.actor(),
        &FlightSettings {
            laps: 1,
            max_time_s: 1.0,
        },
    )
    .unwrap();
    assert!(s.flight_time > 0.0);
}

#[test]
fn shipped_training_configs_parse_and_validate() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../racing/configs");
    let mut files = vec![
        root.join("splits-filmstar-twr.toml"),
        root.join("square-filmstar-twr.toml"),
        root.join("figure8-filmstar-twr.toml"),
        root.join("filmstar-twr-own-robot.toml"),
        root.join("fast-recipe-ppo.toml"),
    ];
    for e in std::fs::read_dir(root.join("experiments")).unwrap() {
        files.push(e.unwrap().path());
    }
    assert!(files.len() >= 3);
    for f in files {
        let c = TrainConfig::from_toml_file(&f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        // Every shipped recipe is film*-c but the viewing knob's "single" baselines, fixed
        // (unconditioned) policies trained at offset 0 (RESULTS.md section 6).
        let name = f.file_name().and_then(|n| n.to_str()).unwrap_or("");
        let expected = if name.starts_with("view-single") {
            "fixed"
        } else {
            "film*-c"
        };
        assert_eq!(c.architecture.to_string(), expected, "{}", f.display());
    }
}

/// The recipe's top-of-range teachers are committed files (paths relative to the repository
/// root, where `train` runs): each exists, loads, and fits its config's run (the same track,
/// observations and actions: `racing::distill::check_compatible`, which `train` applies too).
/// The config for your own robot names no such file, so it trains on any airframe or track.
#[test]
fn the_recipes_committed_teachers_exist_and_fit_their_runs() {
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let configs = repo.join("racing/configs");
    for (file, track) in [
        ("splits-filmstar-twr.toml", "split_s"),
        ("square-filmstar-twr.toml", "square"),
        ("figure8-filmstar-twr.toml", "figure8"),
    ] {
        let text = std::fs::read_to_string(configs.join(file)).unwrap();
        let cfg = TrainConfig::parse_toml(&text).unwrap();
        let teachers = &cfg
            .kickstart
            .as_ref()
            .expect("the recipe kickstarts")
            .teacher;
        let paths: Vec<_> = teachers.iter().filter_map(|t| t.path.clone()).collect();
        assert_eq!(paths.len(), 1, "{file}: one committed teacher");
        for p in paths {
            assert!(p.is_relative(), "{file}: {}", p.display());
            let lp = LoadedPolicy::load(&repo.join(&p))
                .unwrap_or_else(|e| panic!("{file}: teacher {}: {e}", p.display()));
            racing::distill::check_compatible(&cfg.env, &lp.env, &p)
                .unwrap_or_else(|e| panic!("{file}: {e}"));
            assert_eq!(lp.env.track.load().unwrap().name, track, "{file}");
        }
    }
    let text = std::fs::read_to_string(configs.join("filmstar-twr-own-robot.toml")).unwrap();
    let own = TrainConfig::parse_toml(&text).unwrap();
    let k = own.kickstart.expect("the own-robot recipe kickstarts");
    assert!(
        k.teacher
            .iter()
            .all(|t| t.path.is_none() && t.train.is_some()),
        "the own-robot recipe trains its teachers"
    );
}

#[test]
fn unknown_fields_in_a_training_config_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.toml");
    std::fs::write(&p, "architecture = \"film*-c\"\nhiden = 64\n").unwrap();
    let e = TrainConfig::from_toml_file(&p).unwrap_err().to_string();
    assert!(e.contains("hiden"), "{e}");
    std::fs::write(&p, "architecture = \"film**-c\"\n").unwrap();
    assert!(TrainConfig::from_toml_file(&p).is_err());
}

/// `policy_backend = "fused"` (the default) trains the same function as `"candle"`: one PPO
/// update from the same seed leaves every policy weight equal within float-rounding noise,
/// while the two runs are not bit-identical (so the fused path did run).
#[test]
fn fused_and_candle_policy_backends_train_alike() {
    use policies::ConditionedPolicy;
    let mut cfg = tiny_config();
    cfg.total_steps = 8 * 32; // one update
    let train = |backend: policies::ForwardBackend| {
        let dir = tempfile::tempdir().unwrap();
        let mut c = cfg.clone();
        c.policy_backend = backend;
        run_training(&c, dir.path(), &RunOptions::default()).unwrap();
        let lp = LoadedPolicy::load(dir.path()).unwrap();
        lp.policy
            .named_vars()
            .into_iter()
            .map(|(n, v)| {
                (
                    n,
                    v.as_tensor()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap(),
                )
            })
            .collect::<Vec<_>>()
    };
    let candle = train(policies::ForwardBackend::Candle);
    let fused = train(policies::ForwardBackend::Fused);
    assert_eq!(
        cfg.policy_backend,
        policies::ForwardBackend::Fused,
        "default"
    );
    let mut max_diff = 0.0f32;
    for ((n, a), (m, b)) in candle.iter().zip(&fused) {
        assert_eq!(n, m);
        for (x, y) in a.iter().zip(b) {
            max_diff = max_diff.max((x - y).abs());
        }
    }
    assert!(max_diff < 1e-4, "weights differ by {max_diff}");
    assert!(max_diff > 0.0, "bit-identical: the fused path did not run");
    // `policy_backend` is a named config choice.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("c.toml");
    std::fs::write(&p, "policy_backend = \"candle\"\n").unwrap();
    let c = TrainConfig::from_toml_file(&p).unwrap();
    assert_eq!(c.policy_backend, policies::ForwardBackend::Candle);
    std::fs::write(&p, "policy_backend = \"fast\"\n").unwrap();
    assert!(TrainConfig::from_toml_file(&p).is_err());
}

/// Regression: `--overwrite` appended the new run's metrics to the old run's `metrics.jsonl`,
/// and a resumed run logged again the updates after its last checkpoint. Now a fresh run
/// starts a fresh log and a resume drops the lines after the checkpoint (and a torn line).
#[test]
fn metrics_log_has_each_update_once_after_resume_and_overwrite() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(); // 3 updates, a checkpoint after each
    let log = dir.path().join("metrics.jsonl");
    let updates = |p: &std::path::Path| -> Vec<u64> {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .map(|l| {
                serde_json::from_str::<serde_json::Value>(l).unwrap()["update"]
                    .as_u64()
                    .unwrap()
            })
            .collect()
    };
    let stop_after_2 = RunOptions {
        max_updates: Some(2),
        ..RunOptions::default()
    };
    run_training(&cfg, dir.path(), &stop_after_2).unwrap();
    assert_eq!(updates(&log), [1, 2]);
    // As if the process had logged update 3 and died mid-line before checkpointing it.
    let mut text = std::fs::read_to_string(&log).unwrap();
    text.push_str("{\"update\":3,\"global_step\":768}\n{\"upda");
    std::fs::write(&log, text).unwrap();
    let resume = RunOptions {
        resume: true,
        ..RunOptions::default()
    };
    run_training(&cfg, dir.path(), &resume).unwrap();
    assert_eq!(updates(&log), [1, 2, 3]);
    let overwrite = RunOptions {
        overwrite: true,
        ..RunOptions::default()
    };
    run_training(&cfg, dir.path(), &overwrite).unwrap();
    assert_eq!(updates(&log), [1, 2, 3]);
}
