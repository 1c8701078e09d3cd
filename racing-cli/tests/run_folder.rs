//! Issue 15: run-folder integrity through the `train` binary. A run killed at random moments
//! and resumed loses nothing; a second trainer on the same folder is refused; `--resume`
//! refuses flags and hand edits it cannot apply; `--export-policy` never overwrites the
//! checkpoint; a relative track path is stored absolute; temporaries of a killed writer go.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const TRAIN: &str = env!("CARGO_BIN_EXE_train");

/// A tiny racing run: 4 envs x 32 steps per update, networks of width 16 / 32.
fn tiny_config(dir: &Path, total_steps: u64) -> PathBuf {
    let p = dir.join("tiny.toml");
    std::fs::write(
        &p,
        format!(
            "hidden = 16\nvalue_hidden = 32\nnum_envs = 4\ntotal_steps = {total_steps}\n\
             checkpoint_every = 1\n[env]\ntrack = {{ builtin = \"square\" }}\n[ppo]\n\
             n_steps = 32\nn_epochs = 2\nnum_minibatches = 2\n"
        ),
    )
    .expect("write config");
    p
}

fn train(args: &[&str]) -> Command {
    let mut c = Command::new(TRAIN);
    c.args(args)
        .arg("--no-progress")
        .env("RAYON_NUM_THREADS", "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    c
}

fn run(args: &[&str]) -> Output {
    train(args).output().expect("run train")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The update indices of `metrics.jsonl`, each line parsed as JSON.
fn metric_updates(run: &Path) -> Vec<u64> {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap_or_default();
    text.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("every line is JSON");
            v["update"].as_u64().expect("update index")
        })
        .collect()
}

/// [`metric_updates`] of the complete lines only (a kill may tear the last one).
fn complete_metric_updates(run: &Path) -> Vec<u64> {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap_or_default();
    let complete = match text.rfind('\n') {
        Some(i) => &text[..=i],
        None => "",
    };
    complete
        .lines()
        .map(|l| {
            let v: serde_json::Value =
                serde_json::from_str(l).expect("every complete line is JSON");
            v["update"].as_u64().expect("update index")
        })
        .collect()
}

fn temporaries(run: &Path) -> Vec<String> {
    std::fs::read_dir(run)
        .expect("list")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp"))
        .collect()
}

/// Kill a tiny run (SIGKILL) at pseudo-random moments, resume it each time, and check that the
/// finished folder is whole: metrics hold every update exactly once and in order, every line
/// is JSON, the checkpoint resumes at the last update, the policy loads, no temporary is left.
///
/// The moments are chosen by progress, not by the clock, so the test interrupts the run however
/// fast the machine is: each attempt is killed 0-3 ms after its metrics log has grown by a
/// pseudo-random 1-40 lines (most often while the checkpoint that follows the log line is
/// being written), or 0-20 ms after the start on every fourth attempt.
#[test]
fn killed_at_random_moments_and_resumed_the_run_loses_nothing() {
    let dir = tempfile::tempdir().expect("temp dir");
    let total_updates = 300u64;
    let cfg = tiny_config(dir.path(), total_updates * 128);
    let out = dir.path().join("run");
    let (cfg_s, out_s) = (cfg.to_str().unwrap(), out.to_str().unwrap());
    // xorshift: reproducible choices
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = |n: u64| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state % n
    };
    let lines = |p: &Path| {
        std::fs::read(p.join("metrics.jsonl"))
            .map(|b| b.iter().filter(|&&c| c == b'\n').count() as u64)
            .unwrap_or(0)
    };
    let mut kills = 0;
    let mut finished = false;
    for attempt in 0..200 {
        let resume = out.join("checkpoint.safetensors").exists();
        let mut args = vec!["--config", cfg_s, "--out", out_s];
        if resume {
            args.push("--resume");
        } else if out.join("train.toml").exists() {
            args.push("--overwrite");
        }
        let want_kill = kills < 8;
        let target = lines(&out) + 1 + next(40);
        let early = attempt % 4 == 3;
        let early_ms = next(20);
        let grace_ms = next(4);
        let t0 = Instant::now();
        let mut child = train(&args).spawn().expect("spawn");
        let mut status = None;
        loop {
            if let Some(s) = child.try_wait().expect("wait") {
                status = Some(s);
                break;
            }
            let due = if early {
                t0.elapsed() >= Duration::from_millis(early_ms)
            } else {
                lines(&out) >= target
            };
            if want_kill && due {
                std::thread::sleep(Duration::from_millis(grace_ms));
                break;
            }
            std::thread::sleep(Duration::from_micros(300));
        }
        match status.or_else(|| child.try_wait().expect("wait")) {
            Some(s) => {
                let o = child.wait_with_output().expect("output");
                assert!(s.success(), "attempt failed: {}", stderr(&o));
                finished = true;
                break;
            }
            None => {
                child.kill().expect("kill");
                child.wait().expect("reap");
                kills += 1;
            }
        }
        // between attempts the metrics are contiguous (lines after the checkpoint, and a line
        // torn by the kill, are dropped by the next resume)
        let ups = complete_metric_updates(&out);
        for (i, u) in ups.iter().enumerate() {
            assert!(*u == i as u64 + 1, "attempt {attempt}: {ups:?}");
        }
    }
    assert!(finished, "the run never finished");
    assert!(
        kills >= 4,
        "only {kills} kills: the test did not interrupt the run"
    );
    let ups = metric_updates(&out);
    assert_eq!(
        ups,
        (1..=total_updates).collect::<Vec<_>>(),
        "after {kills} kills"
    );
    assert!(temporaries(&out).is_empty(), "{:?}", temporaries(&out));
    racing::run::LoadedPolicy::load(&out).expect("the final policy loads");
    // the folder's lock is free again
    racing::lock::RunLock::acquire(&out).expect("lock released");
}

/// Two trainers on one `--out` interleaved their updates in `metrics.jsonl` and overwrote each
/// other's `train.toml`. The second one is refused, naming the holder.
#[test]
fn a_second_trainer_on_the_same_folder_is_refused() {
    let dir = tempfile::tempdir().expect("temp dir");
    let cfg = tiny_config(dir.path(), 100_000_000);
    let out = dir.path().join("run");
    let (cfg_s, out_s) = (cfg.to_str().unwrap(), out.to_str().unwrap());
    let mut first = train(&["--config", cfg_s, "--out", out_s])
        .spawn()
        .expect("spawn");
    let t0 = Instant::now();
    while !out.join("metrics.jsonl").exists() && t0.elapsed() < Duration::from_secs(60) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let second = run(&["--config", cfg_s, "--out", out_s, "--overwrite"]);
    let resumed = run(&["--out", out_s, "--resume"]);
    first.kill().expect("kill");
    first.wait().expect("reap");
    for o in [second, resumed] {
        assert!(!o.status.success());
        let e = stderr(&o);
        assert!(
            e.contains("in use by another trainer") && e.contains("pid"),
            "{e}"
        );
    }
}

/// `--resume` silently ignored `--steps`, `--envs`, `--seed`, and a hand-edited `train.toml`
/// was half applied. Now `--steps` is applied, a flag that changes the run is refused naming
/// the field, and an edit of anything but the resumable fields is refused.
#[test]
fn resume_applies_steps_and_refuses_what_it_cannot_apply() {
    let dir = tempfile::tempdir().expect("temp dir");
    let cfg = tiny_config(dir.path(), 4 * 128);
    let out = dir.path().join("run");
    let (cfg_s, out_s) = (cfg.to_str().unwrap(), out.to_str().unwrap());
    let o = run(&["--config", cfg_s, "--out", out_s]);
    assert!(o.status.success(), "{}", stderr(&o));
    for (flag, value, field) in [
        ("--envs", "8", "num_envs"),
        ("--seed", "3", "seed"),
        ("--arch", "naive-c", "architecture"),
    ] {
        let o = run(&["--out", out_s, "--resume", flag, value]);
        assert!(!o.status.success(), "{flag}");
        assert!(stderr(&o).contains(field), "{flag}: {}", stderr(&o));
    }
    // --steps extends the run
    let o = run(&[
        "--out",
        out_s,
        "--resume",
        "--steps",
        &(6 * 128).to_string(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(metric_updates(&out), (1..=6).collect::<Vec<_>>());
    let toml_path = out.join("train.toml");
    let text = std::fs::read_to_string(&toml_path).expect("train.toml");
    assert!(text.contains("total_steps = 768"), "{text}");
    // a hand edit of the learning rate (only in train.toml, not the checkpoint) is refused
    let edited = text.replacen("learning_rate = ", "learning_rate = 0.5 # was ", 1);
    assert_ne!(edited, text);
    std::fs::write(&toml_path, &edited).expect("edit");
    let o = run(&["--out", out_s, "--resume", "--steps", "1024"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("ppo.learning_rate"), "{}", stderr(&o));
    // and so is an edit of the environment
    let edited = text.replacen(
        "episode_time_limit = ",
        "episode_time_limit = 3.0 # was ",
        1,
    );
    std::fs::write(&toml_path, &edited).expect("edit");
    let o = run(&["--out", out_s, "--resume", "--steps", "1024"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("env.episode_time_limit"),
        "{}",
        stderr(&o)
    );
}

/// `train --export-policy <run>/checkpoint.safetensors` overwrote the checkpoint and the run
/// could not resume. The export refuses the checkpoint and any path that is not a policy file.
#[test]
fn export_policy_never_overwrites_the_checkpoint_or_other_files() {
    let dir = tempfile::tempdir().expect("temp dir");
    let cfg = tiny_config(dir.path(), 2 * 128);
    let out = dir.path().join("run");
    let (cfg_s, out_s) = (cfg.to_str().unwrap(), out.to_str().unwrap());
    let o = run(&["--config", cfg_s, "--out", out_s, "--max-updates", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let ckpt = out.join("checkpoint.safetensors");
    let before = std::fs::read(&ckpt).expect("checkpoint");
    let toml_before = std::fs::read(out.join("train.toml")).expect("train.toml");
    for target in [
        ckpt.clone(),
        out.join(".").join("checkpoint.safetensors"),
        out.join("train.toml"),
        cfg.clone(),
    ] {
        let o = run(&["--out", out_s, "--export-policy", target.to_str().unwrap()]);
        assert!(!o.status.success(), "{}", target.display());
        assert!(stderr(&o).contains("--export-policy"), "{}", stderr(&o));
    }
    assert_eq!(std::fs::read(&ckpt).expect("checkpoint"), before);
    assert_eq!(
        std::fs::read(out.join("train.toml")).expect("train.toml"),
        toml_before
    );
    // a proper target works, twice (the second overwrites a policy file)
    let target = dir.path().join("exported.safetensors");
    for _ in 0..2 {
        let o = run(&["--out", out_s, "--export-policy", target.to_str().unwrap()]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let o = run(&["--out", out_s, "--resume"]);
    assert!(o.status.success(), "the run still resumes: {}", stderr(&o));
}

/// A relative `--track` path stored as given broke `eval` and `--resume` from another folder.
/// It is stored absolute; the run resumes and its policy loads from any working folder.
#[test]
fn relative_track_path_is_stored_absolute() {
    let dir = tempfile::tempdir().expect("temp dir");
    let work = dir.path().join("work");
    std::fs::create_dir_all(&work).expect("mkdir");
    let track = quadsim::Track::builtin(quadsim::BuiltinTrack::Square);
    std::fs::write(
        work.join("my_track.toml"),
        toml::to_string(&track).expect("toml"),
    )
    .expect("write track");
    let cfg = tiny_config(dir.path(), 2 * 128);
    let o = train(&[
        "--config",
        cfg.to_str().unwrap(),
        "--track",
        "my_track.toml",
        "--out",
        "run",
        "--max-updates",
        "1",
    ])
    .current_dir(&work)
    .output()
    .expect("run");
    assert!(o.status.success(), "{}", stderr(&o));
    let run_dir = work.join("run");
    let text = std::fs::read_to_string(run_dir.join("train.toml")).expect("train.toml");
    let abs = std::fs::canonicalize(work.join("my_track.toml")).expect("canonical");
    assert!(text.contains(abs.to_str().unwrap()), "{text}");
    // resume from another working folder (the test's), with stale temporaries in the folder
    std::fs::write(run_dir.join(".checkpoint.safetensors.tmp.4194304"), b"torn").expect("w");
    std::fs::write(run_dir.join("checkpoint.safetensors.tmp"), b"torn").expect("w");
    let o = run(&["--out", run_dir.to_str().unwrap(), "--resume"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        temporaries(&run_dir).is_empty(),
        "{:?}",
        temporaries(&run_dir)
    );
    racing::run::LoadedPolicy::load(&run_dir).expect("loads from another folder");
}

/// The learning figures of a metrics file (every field but the timings), per update.
fn learning_figures(path: &Path) -> Vec<serde_json::Map<String, serde_json::Value>> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Map<String, serde_json::Value> =
                serde_json::from_str(l).unwrap();
            for k in [
                "env_steps_per_s",
                "learner_samples_per_s",
                "rollout_s",
                "update_s",
            ] {
                v.remove(k);
            }
            v
        })
        .collect()
}

#[test]
fn a_run_checkpointed_by_an_earlier_build_resumes_exactly() {
    // env state format version 1 (fixtures/v1-run/README.md)
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/v1-run");
    let d = tempfile::tempdir().unwrap();
    let run_dir = d.path().join("run");
    std::fs::create_dir(&run_dir).unwrap();
    for f in [
        "checkpoint.safetensors",
        "env.toml",
        "train.toml",
        "metrics.jsonl",
    ] {
        std::fs::copy(fixture.join(f), run_dir.join(f)).unwrap();
    }
    let o = run(&["--resume", "--out", run_dir.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let got = learning_figures(&run_dir.join("metrics.jsonl"));
    let want = learning_figures(&fixture.join("expected-metrics.jsonl"));
    assert_eq!(got.len(), 2);
    assert_eq!(got, want);
    assert!(run_dir.join("policy.safetensors").exists());
}
