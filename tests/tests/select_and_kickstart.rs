//! Evaluation during training (`[eval]`: the run writes its best evaluated policy and keeps
//! the last beside it) and kickstarting (`[kickstart]`: an imitation term toward teachers,
//! trained first as a stage of the same run), on tiny runs.

use racing::eval::{eval_point, FlightSettings};
use racing::run::LoadedPolicy;
use racing::train::kickstart::{KickstartConfig, KickstartTeacher, TeacherTraining};
use racing::train::select::{read_records, EvalDuringTraining, EVALS_FILE, LAST_POLICY_FILE};
use racing::train::{run_training, RunOptions, TrainConfig};

/// Whether two safetensors files hold the same tensors, value for value (the bytes of two
/// saves of one policy may differ in the order of the header's entries).
fn same_tensors(a: &std::path::Path, b: &std::path::Path) -> bool {
    let dev = candle_core::Device::Cpu;
    let (x, y) = (
        candle_core::safetensors::load(a, &dev).unwrap(),
        candle_core::safetensors::load(b, &dev).unwrap(),
    );
    let flat = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    x.len() == y.len()
        && x.iter()
            .all(|(k, t)| y.get(k).is_some_and(|u| flat(t) == flat(u)))
}

fn tiny_config() -> TrainConfig {
    TrainConfig {
        checkpoint_every: 2,
        seed: 5,
        eval: Some(EvalDuringTraining {
            every: 1,
            start_fraction: 0.0,
            twr_points: 3,
            laps: 1,
            max_time_s: 3.0,
            ..Default::default()
        }),
        ..TrainConfig::tiny(8, 6)
    }
}

#[test]
fn the_run_writes_its_best_evaluated_policy_and_keeps_the_last() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config();
    let r = run_training(&cfg, dir.path(), &RunOptions::default()).unwrap();
    let recs = read_records(&dir.path().join(EVALS_FILE)).unwrap();
    assert_eq!(
        recs.iter().map(|r| r.update).collect::<Vec<_>>(),
        (1..=6).collect::<Vec<_>>(),
        "one evaluation after every update"
    );
    assert!(recs
        .iter()
        .all(|r| r.points == 3 && r.lap_times_s.len() == 3));
    // the chosen record beats every record before it and no record after it beats it
    let best = recs.iter().rfind(|r| r.best).unwrap().clone();
    for r in &recs {
        assert!(
            !r.beats(&best),
            "update {} beats the chosen {}",
            r.update,
            best.update
        );
    }
    assert_eq!(r.best.as_ref().map(|b| b.update), Some(best.update));
    // policy.safetensors is that policy: flown again it gives the record's figures exactly
    let lp = LoadedPolicy::load(dir.path()).unwrap();
    let settings = FlightSettings {
        laps: 1,
        max_time_s: 3.0,
    };
    for (i, t) in [1.6f32, 3.05, 4.5].iter().enumerate() {
        let f = eval_point(&lp.env, &[*t], &mut lp.actor(), &settings).unwrap();
        let raced = !f.crashed && !f.timed_out;
        assert_eq!(
            raced.then_some(f.mean_lap_time),
            best.lap_times_s[i],
            "TWR {t}"
        );
    }
    // and the last update's policy is kept beside it
    let last = dir.path().join(LAST_POLICY_FILE);
    assert!(last.is_file());
    assert_eq!(
        same_tensors(&last, &dir.path().join("policy.safetensors")),
        best.update == 6
    );
}

#[test]
fn a_resumed_run_makes_the_choice_an_uninterrupted_one_makes() {
    let cfg = tiny_config();
    let whole = tempfile::tempdir().unwrap();
    run_training(&cfg, whole.path(), &RunOptions::default()).unwrap();
    let parts = tempfile::tempdir().unwrap();
    let first = RunOptions {
        max_updates: Some(3),
        ..RunOptions::default()
    };
    run_training(&cfg, parts.path(), &first).unwrap();
    // update 3 was evaluated, but the checkpoint is at update 2: the resume runs 3 again
    let resume = RunOptions {
        resume: true,
        ..RunOptions::default()
    };
    run_training(&cfg, parts.path(), &resume).unwrap();
    let a = read_records(&whole.path().join(EVALS_FILE)).unwrap();
    let b = read_records(&parts.path().join(EVALS_FILE)).unwrap();
    let key = |v: &[racing::train::select::EvalRecord]| {
        v.iter()
            .map(|r| (r.update, r.failed, r.lap_times_s.clone(), r.best))
            .collect::<Vec<_>>()
    };
    assert_eq!(key(&a), key(&b));
    assert!(
        same_tensors(
            &whole.path().join("policy.safetensors"),
            &parts.path().join("policy.safetensors")
        ),
        "the chosen policies differ"
    );
}

/// With `knob_walks` set, every evaluation flies those walks too, records their crashes, and
/// a crashed walk weighs as a failed grid point in the choice; the chosen policy flown again on
/// the same walk seeds crashes in exactly the recorded ones.
#[test]
fn knob_walks_in_the_evaluation_count_as_failures() {
    let mut cfg = tiny_config();
    {
        let e = cfg.eval.as_mut().unwrap();
        e.knob_walks = 3;
        e.walk_step = 1.5;
    }
    let dir = tempfile::tempdir().unwrap();
    let r = run_training(&cfg, dir.path(), &RunOptions::default()).unwrap();
    let recs = read_records(&dir.path().join(EVALS_FILE)).unwrap();
    assert_eq!(recs.len(), 6);
    assert!(recs.iter().all(|r| r.walks == 3 && r.walks_crashed <= 3));
    let best = r.best.unwrap();
    let lp = LoadedPolicy::load(dir.path()).unwrap();
    let walk = racing::knob_walk::KnobWalk {
        max_step: 1.5,
        ..Default::default()
    };
    let crashed = (1_000_000..1_000_003)
        .filter(|&s| {
            racing::knob_walk::fly_walk(&lp.env, &mut lp.actor(), s, &walk)
                .unwrap()
                .crashed
        })
        .count();
    assert_eq!(crashed, best.walks_crashed);

    // the order, by hand: a crashed walk weighs as a failed point, then the lap time decides
    let rec = |failed, walks_crashed, geo| racing::train::select::EvalRecord {
        update: 1,
        global_step: 1,
        points: 3,
        failed,
        walks: 2,
        walks_crashed,
        geo_mean_lap_s: Some(geo),
        lap_times_s: vec![],
        best: false,
        wall_s: 0.0,
    };
    assert!(rec(1, 0, 9.0).beats(&rec(0, 2, 6.0)));
    assert!(rec(0, 1, 6.0).beats(&rec(1, 0, 6.5)));
    assert!(!rec(0, 1, 6.5).beats(&rec(1, 0, 6.0)));
    // records written before the walks existed still read, as no walks flown
    let old = r#"{"update":3,"global_step":9,"points":3,"failed":1,"geo_mean_lap_s":6.5,"lap_times_s":[6.5,null,6.5],"best":true,"wall_s":0.1}"#;
    let o: racing::train::select::EvalRecord = serde_json::from_str(old).unwrap();
    assert_eq!((o.walks, o.walks_crashed, o.failures()), (0, 0, 1));
}

#[test]
fn a_bad_eval_table_is_refused_with_its_field() {
    let mut cfg = tiny_config();
    cfg.eval.as_mut().unwrap().every = 0;
    let e = cfg.validate().unwrap_err().to_string();
    assert!(e.contains("eval.every"), "{e}");
    cfg.eval.as_mut().unwrap().every = 5;
    cfg.eval.as_mut().unwrap().walk_step = f64::NAN;
    let e = cfg.validate().unwrap_err().to_string();
    assert!(e.contains("eval.knob_walks"), "{e}");
    let text = "[eval]\nevery = 5\nbogus = 1\n";
    assert!(TrainConfig::parse_toml(text).is_err());
}

#[test]
fn a_kickstarted_run_trains_its_teacher_first_and_imitates_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = tiny_config();
    cfg.eval = None;
    cfg.total_steps = 8 * 8 * 32;
    cfg.kickstart = Some(KickstartConfig {
        coef: 1000.0,
        fade: 0.0,
        teacher: vec![KickstartTeacher {
            path: None,
            train: Some(TeacherTraining {
                twr: [4.5, 4.5],
                candidates: 2,
                total_steps: Some(2 * 8 * 32),
                nominal: false,
            }),
            // the whole range: every row is labelled
            twr: [1.6, 4.5],
        }],
    });
    let r = run_training(&cfg, dir.path(), &RunOptions::default()).unwrap();
    assert!(r.policy_path.is_some());
    for c in 0..2 {
        let t = dir.path().join(format!("teachers/teacher-0-c{c}"));
        let lp = LoadedPolicy::load(&t).unwrap();
        assert_eq!(lp.env.conditioning.twr_sample_range, Some([4.5, 4.5]));
        let tc = TrainConfig::from_toml_file(&t.join("train.toml")).unwrap();
        assert_eq!(tc.seed, 5 + 1000 * (c as u64 + 1));
        assert!(tc.kickstart.is_none());
    }
    let text = std::fs::read_to_string(dir.path().join("metrics.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 8);
    let rows: Vec<u64> = lines
        .iter()
        .map(|l| l["kickstart_rows"].as_u64().unwrap())
        .collect();
    assert!(
        rows.iter().all(|&n| n == 8 * 32),
        "every row labelled: {rows:?}"
    );
    let loss: Vec<f64> = lines
        .iter()
        .map(|l| l["kickstart_loss"].as_f64().unwrap())
        .collect();
    assert!(
        loss[7] < 0.5 * loss[0],
        "a strong imitation term pulls the policy to its teacher: {loss:?}"
    );
    // resuming the finished run finds the teachers finished and changes nothing
    let before = dir.path().join("before.safetensors");
    std::fs::copy(dir.path().join("policy.safetensors"), &before).unwrap();
    let resume = RunOptions {
        resume: true,
        ..RunOptions::default()
    };
    run_training(&cfg, dir.path(), &resume).unwrap();
    assert!(
        same_tensors(&before, &dir.path().join("policy.safetensors")),
        "resuming a finished run changed its policy"
    );
}

#[test]
fn a_kickstart_teacher_needs_exactly_one_source() {
    let mut cfg = tiny_config();
    cfg.kickstart = Some(KickstartConfig {
        coef: 1.0,
        fade: 0.0,
        teacher: vec![KickstartTeacher {
            path: None,
            train: None,
            twr: [1.6, 1.7],
        }],
    });
    let e = cfg.validate().unwrap_err().to_string();
    assert!(e.contains("exactly one of `path`"), "{e}");
}

/// A committed teacher that cannot teach the run (here: trained on Square, as tiny runs fly,
/// the run flies Split-S) is refused before the run's other teachers train, with the track
/// named: the recipe config flown with `--track square` would otherwise spend minutes on its
/// slow-end teacher first, or, before the track was compared, teach Split-S's line on Square.
#[test]
fn a_teacher_from_another_track_is_refused_before_anything_trains() {
    let square = tempfile::tempdir().unwrap();
    let mut teacher_cfg = tiny_config();
    teacher_cfg.eval = None;
    teacher_cfg.total_steps = 2 * 8 * 32;
    run_training(&teacher_cfg, square.path(), &RunOptions::default()).unwrap();

    let dir = tempfile::tempdir().unwrap();
    let mut cfg = tiny_config();
    cfg.env.track = quadsim::config::TrackSource::Builtin(quadsim::BuiltinTrack::SplitS);
    cfg.kickstart = Some(KickstartConfig {
        coef: 1.0,
        fade: 0.0,
        teacher: vec![
            KickstartTeacher {
                path: None,
                train: Some(TeacherTraining {
                    twr: [1.6, 1.6],
                    candidates: 1,
                    total_steps: Some(2 * 8 * 32),
                    nominal: false,
                }),
                twr: [1.6, 1.7],
            },
            KickstartTeacher {
                path: Some(square.path().to_path_buf()),
                train: None,
                twr: [4.4, 4.5],
            },
        ],
    });
    let e = run_training(&cfg, dir.path(), &RunOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("trained on track `square`"), "{e}");
    assert!(
        !dir.path().join("teachers").exists(),
        "a teacher trained before the refusal"
    );
    // on its own track the same teacher teaches
    cfg.env.track = teacher_cfg.env.track.clone();
    run_training(&cfg, dir.path(), &RunOptions::default()).unwrap();
}
