//! The `fly` binary's default knob: a policy trained over a range flies the demo schedule
//! (TWR 4.5 first), and one trained at a fixed TWR (a fixed-TWR reference) flies its own TWR,
//! since flying it at values it never saw would only show it crash.

use std::path::Path;
use std::process::{Command, Stdio};

const TRAIN: &str = env!("CARGO_BIN_EXE_train");
const FLY: &str = env!("CARGO_BIN_EXE_fly");

/// Trains a one-update racing run of width 16 / 32 into `out` with the extra `args`.
fn tiny_run(dir: &Path, out: &Path, args: &[&str]) {
    let cfg = dir.join("tiny.toml");
    std::fs::write(
        &cfg,
        "hidden = 16\nvalue_hidden = 32\nnum_envs = 4\ntotal_steps = 64\n\
         [ppo]\nn_steps = 16\nn_epochs = 1\nnum_minibatches = 1\n",
    )
    .expect("write config");
    let o = Command::new(TRAIN)
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(out)
        .args(args)
        .arg("--no-progress")
        .env("RAYON_NUM_THREADS", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .expect("run train");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The `cond0` column of the trajectory `fly` writes for `policy` with no knob flags.
fn flown_knob(policy: &Path, out: &Path) -> Vec<f64> {
    let o = Command::new(FLY)
        .arg("--policy")
        .arg(policy)
        .args(["--max-time", "0.5", "--out"])
        .arg(out)
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .expect("run fly");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(out.join("trajectory.csv")).expect("trajectory");
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let col = header.iter().position(|h| *h == "cond0").expect("cond0");
    lines
        .map(|l| {
            l.split(',')
                .nth(col)
                .expect("cell")
                .parse()
                .expect("number")
        })
        .collect()
}

#[test]
fn a_fixed_twr_policy_flies_its_own_twr_by_default() {
    let dir = tempfile::tempdir().expect("temp dir");
    let (fixed, ranged) = (dir.path().join("fixed"), dir.path().join("ranged"));
    tiny_run(
        dir.path(),
        &fixed,
        &["--arch", "fixed", "--fixed-twr", "2.2"],
    );
    tiny_run(dir.path(), &ranged, &[]);
    let knob = flown_knob(&fixed, &dir.path().join("fly-fixed"));
    assert!(!knob.is_empty());
    assert!(knob.iter().all(|&t| (t - 2.2).abs() < 1e-6), "{knob:?}");
    let knob = flown_knob(&ranged, &dir.path().join("fly-ranged"));
    assert!(
        (knob[0] - 4.5).abs() < 1e-6,
        "the demo schedule starts at 4.5: {knob:?}"
    );
}
