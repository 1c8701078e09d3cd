//! The `fly` binary's default knob: a policy trained over a range flies the demo schedule
//! (TWR 4.5 first), and one trained at a fixed TWR (a fixed-TWR reference) flies its own TWR,
//! since flying it at values it never saw would only show it crash.

mod common;

use std::path::Path;
use std::process::Command;

use common::tiny_run;

const FLY: &str = env!("CARGO_BIN_EXE_fly");

/// The `cond0` column of the trajectory `fly` writes for `policy` with no knob flags.
fn flown_knob(policy: &Path, out: &Path) -> Vec<f64> {
    flown_knob_with(policy, out, &["--max-time", "0.5"])
}

/// The same with `args` for the knob and the flight time.
fn flown_knob_with(policy: &Path, out: &Path, args: &[&str]) -> Vec<f64> {
    let o = Command::new(FLY)
        .arg("--policy")
        .arg(policy)
        .args(args)
        .arg("--out")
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

/// `--knob-slew R` ramps a step of a `--schedule` at R TWR per second; `--knob-slew-up` limits
/// rises alone, so a fall arrives at once; and a slew with the lap-switched `--values` is
/// refused rather than ignored.
#[test]
fn a_knob_slew_ramps_the_schedule_steps() {
    let dir = tempfile::tempdir().expect("temp dir");
    let p = Path::new("shipped:default");
    let sched = ["--schedule", "0:4.5,0.2:2.5,0.8:4.5", "--max-time", "1.2"];
    let ramp = flown_knob_with(
        p,
        &dir.path().join("a"),
        &[&sched[..], &["--knob-slew", "2"]].concat(),
    );
    // 50 Hz: sample k is flown at t = k / 50; from 0.2 s the knob falls 2 TWR/s from 4.5
    let at = |k: &[f64], t: f64| k[(t * 50.0).round() as usize];
    assert!((at(&ramp, 0.1) - 4.5).abs() < 1e-6, "{ramp:?}");
    assert!(
        (at(&ramp, 0.5) - (4.5 - 2.0 * 0.3)).abs() < 0.05,
        "{ramp:?}"
    );
    // it never reached 2.5 by 0.8 s (1.2 s at 2/s needed) and climbs back from where it was
    assert!(ramp.iter().all(|&v| v > 3.2), "{ramp:?}");
    let up = flown_knob_with(
        p,
        &dir.path().join("b"),
        &[&sched[..], &["--knob-slew-up", "2"]].concat(),
    );
    assert!(
        (at(&up, 0.5) - 2.5).abs() < 1e-6,
        "the fall arrives at once: {up:?}"
    );
    assert!(
        (at(&up, 1.0) - (2.5 + 2.0 * 0.2)).abs() < 0.05,
        "the rise ramps: {up:?}"
    );
    let o = Command::new(FLY)
        .args([
            "--values",
            "3.0",
            "--knob-slew",
            "1",
            "--max-time",
            "0.2",
            "--out",
        ])
        .arg(dir.path().join("c"))
        .output()
        .expect("run fly");
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--knob-slew applies to --schedule"));
}

/// The shipped policies travel inside the binary: run from an empty folder, `fly` flies the
/// default (and `--policy shipped:NAME` another) without reading a policy file, and an unknown
/// name is refused with the list of shipped ones.
#[test]
fn the_shipped_policies_fly_from_an_empty_folder() {
    let empty = tempfile::tempdir().expect("temp dir");
    let fly = |args: &[&str]| {
        Command::new(FLY)
            .args(args)
            .args(["--max-time", "0.5", "--out", "out"])
            .current_dir(empty.path())
            .env("RAYON_NUM_THREADS", "1")
            .output()
            .expect("run fly")
    };
    let o = fly(&[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("policy default (film*-c)"), "{text}");
    let o = fly(&["--policy", "shipped:view", "--values=0"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("policy view (film*-c)"));
    let o = fly(&["--policy", "shipped:nope"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("no shipped policy `nope`") && err.contains("twr-view"),
        "{err}"
    );
}
