//! The `distill` binary end to end on tiny runs: it writes a policy `eval` can load, its
//! records, and refuses (writing nothing) an output that holds a policy or teachers that leave
//! part of the range to no one.

mod common;

use std::path::Path;
use std::process::{Command, Output};

use common::tiny_run;

const DISTILL: &str = env!("CARGO_BIN_EXE_distill");

fn distill(student: &Path, teachers: &[String], out: &Path, extra: &[&str]) -> Output {
    let mut c = Command::new(DISTILL);
    c.arg("--student").arg(student).arg("--out").arg(out);
    for t in teachers {
        c.arg("--teacher").arg(t);
    }
    c.args([
        "--envs",
        "4",
        "--steps",
        "16",
        "--iterations",
        "2",
        "--epochs",
        "1",
        "--minibatch",
        "32",
    ])
    .args(extra)
    .env("RAYON_NUM_THREADS", "1")
    .output()
    .expect("run distill")
}

#[test]
fn distill_writes_a_loadable_policy_and_refuses_what_would_lose_work() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    tiny_run(dir.path(), &a, &["--seed", "1"]);
    tiny_run(dir.path(), &b, &["--seed", "2"]);
    let teachers = [
        format!("{}@1.6,2.5", a.display()),
        format!("{}@2.5,4.5", b.display()),
    ];
    let out = dir.path().join("d");
    let o = distill(&a, &teachers, &out, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let policy = out.join("policy.safetensors");
    let loaded = racing::run::LoadedPolicy::load(&out).expect("eval can load the student");
    assert_eq!(
        loaded.policy.architecture(),
        policies::Architecture::FilmStarC
    );
    let metrics = std::fs::read_to_string(out.join("metrics.jsonl")).expect("metrics");
    assert_eq!(metrics.lines().count(), 2, "one line per iteration");
    let record = std::fs::read_to_string(out.join("distill.toml")).expect("record");
    assert!(
        record.contains("@2.5,4.5") && record.contains("iterations = 2"),
        "{record}"
    );

    // A second run into the same folder keeps the first one's policy.
    let before = std::fs::read(&policy).expect("policy");
    let o = distill(&a, &teachers, &out, &[]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--overwrite"));
    assert_eq!(std::fs::read(&policy).expect("policy"), before);

    // Teachers with a gap between them: refused before anything is written.
    let gap = [
        format!("{}@1.6,2.4", a.display()),
        format!("{}@2.5,4.5", b.display()),
    ];
    let out2 = dir.path().join("gap");
    let o = distill(&a, &gap, &out2, &[]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("a gap between 2.4 and 2.5"), "{err}");
    assert!(!out2.exists());

    // Into the student's own folder (with --overwrite): its env.toml survives.
    let env_before = std::fs::read(b.join("env.toml")).expect("env.toml");
    let o = distill(&b, &teachers, &b, &["--overwrite"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        std::fs::read(b.join("env.toml")).expect("env.toml"),
        env_before
    );
    racing::run::LoadedPolicy::load(&b).expect("still loadable");

    // The range the episodes draw from decides what must be covered.
    let low_only = [format!("{}@1.6,2.0", a.display())];
    let o = distill(&a, &low_only, &out2, &["--twr-sample-range", "1.6,2.0"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // --randomization-from: a file that randomizes nothing is refused before anything is
    // written; one that does is flown under (other states, so other losses than the nominal
    // run with the same seed) and recorded.
    let out3 = dir.path().join("rand");
    let o = distill(
        &a,
        &teachers,
        &out3,
        &["--randomization-from", a.to_str().unwrap()],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("randomizes nothing"), "{err}");
    assert!(!out3.exists());
    let mut env = quadsim::EnvConfig::from_toml_file(a.join("env.toml")).expect("env.toml");
    env.randomization.mass = [0.5, 0.6];
    let rand_env = dir.path().join("rand-env.toml");
    std::fs::write(&rand_env, toml::to_string(&env).expect("toml")).expect("write");
    let o = distill(
        &a,
        &teachers,
        &out3,
        &["--randomization-from", rand_env.to_str().unwrap()],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let first_loss = |dir: &Path| -> f64 {
        let m = std::fs::read_to_string(dir.join("metrics.jsonl")).expect("metrics");
        let v: serde_json::Value = serde_json::from_str(m.lines().next().unwrap()).unwrap();
        v["loss_on_new"].as_f64().expect("loss_on_new")
    };
    assert_ne!(
        first_loss(&out3),
        first_loss(&out),
        "the plant was not randomized"
    );
    let record = std::fs::read_to_string(out3.join("distill.toml")).expect("record");
    assert!(record.contains("randomization_from"), "{record}");
}
