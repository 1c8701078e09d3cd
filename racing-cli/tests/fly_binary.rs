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
