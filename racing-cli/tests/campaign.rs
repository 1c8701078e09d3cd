//! The campaign manifest and the `campaign` binary on a tiny campaign: expansion, errors,
//! training in pieces (a paused run resumes), evaluation into results folders, the report.

use std::path::{Path, PathBuf};
use std::process::Command;

use policies::Architecture;
use racing_cli::campaign::{splice_report, Manifest, Role, RunStatus, RunSummary};

const CAMPAIGN: &str = env!("CARGO_BIN_EXE_campaign");

/// A tiny racing config: 4 envs x 32 steps per update, 2 updates, widths 16 / 32.
fn tiny_config(dir: &Path) -> PathBuf {
    let p = dir.join("tiny.toml");
    std::fs::write(
        &p,
        "hidden = 16\nvalue_hidden = 32\nnum_envs = 4\ntotal_steps = 256\ncheckpoint_every = 1\n\
         [env]\ntrack = { builtin = \"square\" }\n[ppo]\nn_steps = 32\nn_epochs = 2\n\
         num_minibatches = 2\n",
    )
    .unwrap();
    p
}

fn manifest(dir: &Path, body: &str) -> PathBuf {
    tiny_config(dir);
    let p = dir.join("m.toml");
    std::fs::write(
        &p,
        format!("runs_dir = \"runs\"\nresults_dir = \"results\"\neval_points = 3\n{body}"),
    )
    .unwrap();
    p
}

const TINY: &str = r#"
[[group]]
study = "s"
name = "{arch}-s{seed}"
config = "tiny.toml"
arch = ["film*-c", "naive-c"]
seed = [1, 2]

[[group]]
study = "s"
name = "fixed-{twr}-s{seed}"
config = "tiny.toml"
fixed_twr = [2.0, 3.0]
seed = 1

[[group]]
study = "t"
name = "h{hidden}-{steps}"
config = "tiny.toml"
hidden = [8, 16]
value_factor = 4
steps = [128, 256]

[reference_of]
t = "s"
"#;

#[test]
fn manifest_expands_groups_as_products_and_names_runs() {
    let d = tempfile::tempdir().unwrap();
    let m = Manifest::from_file(&manifest(d.path(), TINY)).unwrap();
    let ids: Vec<String> = m.runs.iter().map(|r| r.id()).collect();
    assert_eq!(
        ids,
        [
            "s/film-star-c-s1",
            "s/film-star-c-s2",
            "s/naive-c-s1",
            "s/naive-c-s2",
            "s/fixed-2.00-s1",
            "s/fixed-3.00-s1",
            "t/h8-128",
            "t/h8-256",
            "t/h16-128",
            "t/h16-256",
        ]
    );
    assert_eq!(m.studies, ["s", "t"]);
    assert_eq!(m.reference_of.get("t").map(String::as_str), Some("s"));
    assert_eq!(m.runs_dir, d.path().join("runs"));
    let r = &m.runs[1];
    assert_eq!(
        (r.config.architecture, r.config.seed, r.role),
        (Architecture::FilmStarC, 2, Role::Conditioned)
    );
    let f = &m.runs[5];
    assert_eq!(f.config.architecture, Architecture::Fixed);
    assert_eq!(f.role, Role::Reference { twr: 3.0 });
    assert_eq!(
        f.config.env.conditioning.sampling,
        quadsim::ConditioningSampling::Fixed {
            twr: 3.0,
            view_offset_deg: 0.0
        }
    );
    let h = &m.runs[8];
    assert_eq!(
        (h.config.hidden, h.config.value_hidden, h.config.total_steps),
        (16, 64, 128)
    );
    // selection and shards
    assert_eq!(m.select(&["t".into()], None).unwrap().len(), 4);
    let shard: Vec<String> = m
        .select(&[], Some((2, 3)))
        .unwrap()
        .iter()
        .map(|r| r.id())
        .collect();
    assert_eq!(shard, ["s/film-star-c-s2", "s/fixed-2.00-s1", "t/h8-256"]);
    assert!(m.select(&["nope".into()], None).is_err());
    assert!(m.runs.iter().all(|r| m.status(r) == RunStatus::Missing));
}

#[test]
fn manifest_errors_name_the_problem() {
    let group = |extra: &str, name: &str| {
        format!("[[group]]\nstudy = \"s\"\nname = \"{name}\"\nconfig = \"tiny.toml\"\n{extra}\n")
    };
    for (body, needle) in [
        (group("seed = [1, 2]", "run"), "two runs are named s/run"),
        (
            group("", "{arch}-{colour}"),
            "unknown or unusable placeholder",
        ),
        (group("", "x-{twr}"), "placeholder"),
        (group("colour = 1", "x"), "unknown field"),
        (group("arch = \"film**\"", "x"), "film**"),
        (
            group("fixed_twr = [2.0]\nfixed_twr_points = 3", "f-{twr}"),
            "not both",
        ),
        (group("", "../escape"), "use letters"),
        (
            format!("{}[reference_of]\ns = \"elsewhere\"\n", group("", "x")),
            "elsewhere",
        ),
        (
            "[[group]]\nstudy = \"s\"\nname = \"x\"\nconfig = \"missing.toml\"\n".into(),
            "missing.toml",
        ),
    ] {
        let d = tempfile::tempdir().unwrap();
        let e = Manifest::from_file(&manifest(d.path(), &body)).unwrap_err();
        let msg = format!("{e:#}");
        assert!(msg.contains(needle), "expected `{needle}` in: {msg}");
    }
}

fn campaign(args: &[&str]) -> std::process::Output {
    let out = Command::new(CAMPAIGN)
        .args(args)
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "campaign {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

#[test]
fn a_tiny_campaign_trains_in_pieces_evaluates_and_reports() {
    let d = tempfile::tempdir().unwrap();
    let body = r#"
[[group]]
study = "s"
name = "{arch}-s{seed}"
config = "tiny.toml"
seed = [1, 2]

[[group]]
study = "s"
name = "fixed-{twr}-s1"
config = "tiny.toml"
fixed_twr = [2.0, 4.0]
"#;
    let mp = manifest(d.path(), body);
    let ms = mp.to_str().unwrap();
    let m = Manifest::from_file(&mp).unwrap();
    // one update per training call: every run is left partial
    campaign(&["run", "--manifest", ms, "--max-updates", "1"]);
    assert!(m.runs.iter().all(|r| m.status(r) == RunStatus::Partial));
    let pending = campaign(&["status", "--manifest", ms, "--pending"]);
    assert_eq!(String::from_utf8_lossy(&pending.stdout).lines().count(), 4);
    // a shard of two finishes its runs only
    campaign(&["run", "--manifest", ms, "--shard", "1/2"]);
    let done: Vec<bool> = m
        .runs
        .iter()
        .map(|r| m.status(r) == RunStatus::Done)
        .collect();
    assert_eq!(done, [true, false, true, false]);
    campaign(&["run", "--manifest", ms]);
    assert!(m.runs.iter().all(|r| m.status(r) == RunStatus::Done));
    let pending = campaign(&["status", "--manifest", ms, "--pending"]);
    assert!(pending.stdout.is_empty());

    for r in &m.runs {
        let dir = m.result_dir(r);
        for f in [
            "policy.safetensors",
            "env.toml",
            "train.toml",
            "eval.csv",
            "summary.json",
        ] {
            assert!(dir.join(f).exists(), "{} lacks {f}", dir.display());
        }
        let s: RunSummary =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap())
                .unwrap();
        assert_eq!((s.study.as_str(), s.name.as_str()), ("s", r.name.as_str()));
        assert_eq!(s.steps, 256);
        assert!(s.wall_s > 0.0, "{}", s.wall_s);
        assert!(s.train_time_s > 0.0 && s.train_time_s <= s.wall_s, "{s:?}");
        assert!(s.command.contains("run --manifest"), "{}", s.command);
        // trained in three calls on one machine, by one-thread workers: that machine, once
        assert_eq!(s.machines.len(), 1, "{:?}", s.machines);
        assert!(s.machines[0].ends_with("; 1 threads"), "{:?}", s.machines);
        let rows = std::fs::read_to_string(dir.join("eval.csv")).unwrap();
        let n = rows.lines().count() - 1;
        assert_eq!(n, if r.role == Role::Conditioned { 3 } else { 1 });
        assert!(rows.starts_with(racing::eval::CSV_HEADER));
        // no temporaries beside the results folders
        for e in std::fs::read_dir(dir.parent().unwrap()).unwrap() {
            let name = e.unwrap().file_name();
            assert!(
                !name.to_string_lossy().starts_with('.'),
                "{name:?} left over"
            );
        }
    }
    // a run folder's training metrics hold every update once: 2 updates for 256 steps
    let metrics = std::fs::read_to_string(m.run_dir(&m.runs[0]).join("metrics.jsonl")).unwrap();
    assert_eq!(metrics.lines().count(), 2);

    // the report from the results alone (the training folders removed)
    std::fs::remove_dir_all(&m.runs_dir).unwrap();
    let doc = d.path().join("doc.txt");
    std::fs::write(
        &doc,
        "intro\n<!-- campaign-report:begin -->\nold\n<!-- campaign-report:end -->\nend\n",
    )
    .unwrap();
    campaign(&[
        "report",
        "--manifest",
        ms,
        "--splice",
        doc.to_str().unwrap(),
    ]);
    let rep = std::fs::read_to_string(m.results_dir.join("REPORT.md")).unwrap();
    assert!(rep.contains("### Study `s`"), "{rep}");
    assert!(
        rep.contains("| 2.00 |") && rep.contains("| 4.00 |"),
        "{rep}"
    );
    assert!(rep.contains("| film*-c 16/32 | 2 |"), "{rep}");
    assert!(m.results_dir.join("s/laptime_vs_twr.png").exists());
    let spliced = std::fs::read_to_string(&doc).unwrap();
    assert!(spliced.starts_with("intro\n<!-- campaign-report:begin -->\n### Study `s`"));
    assert!(spliced.ends_with("<!-- campaign-report:end -->\nend\n"));
    assert!(!spliced.contains("\nold\n"));
}

#[test]
fn splice_needs_both_markers_in_order() {
    assert!(splice_report("no markers", "x").is_err());
    assert!(splice_report(
        "<!-- campaign-report:end --> <!-- campaign-report:begin -->",
        "x"
    )
    .is_err());
    assert_eq!(
        splice_report(
            "a<!-- campaign-report:begin -->b<!-- campaign-report:end -->c",
            "NEW\n"
        )
        .unwrap(),
        "a<!-- campaign-report:begin -->\nNEW\n<!-- campaign-report:end -->c"
    );
}

#[test]
fn a_run_another_worker_holds_is_skipped_and_the_rest_go_on() {
    let d = tempfile::tempdir().unwrap();
    let body =
        "[[group]]\nstudy = \"s\"\nname = \"r{seed}\"\nconfig = \"tiny.toml\"\nseed = [1, 2]\n";
    let mp = manifest(d.path(), body);
    let m = Manifest::from_file(&mp).unwrap();
    let held = m.run_dir(&m.runs[0]);
    std::fs::create_dir_all(&held).unwrap();
    let lock = racing::lock::RunLock::acquire(&held).unwrap();
    let out = campaign(&["run", "--manifest", mp.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("skipped") && err.contains("in use"), "{err}");
    assert_eq!(m.status(&m.runs[0]), RunStatus::Missing);
    assert_eq!(m.status(&m.runs[1]), RunStatus::Done);
    drop(lock);
    campaign(&["run", "--manifest", mp.to_str().unwrap()]);
    assert_eq!(m.status(&m.runs[0]), RunStatus::Done);
}

#[test]
fn a_run_trained_with_another_config_is_stale_not_reported_and_not_retrained() {
    let d = tempfile::tempdir().unwrap();
    let body = "[[group]]\nstudy = \"s\"\nname = \"r{seed}\"\nconfig = \"tiny.toml\"\nseed = 1\n";
    let mp = manifest(d.path(), body);
    let ms = mp.to_str().unwrap();
    campaign(&["run", "--manifest", ms]);
    let m = Manifest::from_file(&mp).unwrap();
    let r = &m.runs[0];
    assert_eq!(m.status(r), RunStatus::Done);
    assert!(m.drift(r).is_none());

    // the recipe is edited after the run finished: its results no longer describe the manifest
    let cfg = d.path().join("tiny.toml");
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&cfg, text.replace("n_epochs = 2", "n_epochs = 3")).unwrap();
    let m = Manifest::from_file(&mp).unwrap();
    let r = &m.runs[0];
    assert_eq!(m.status(r), RunStatus::Stale);
    let why = m.drift(r).unwrap();
    assert!(
        why.contains("ppo.n_epochs") && why.contains("results"),
        "{why}"
    );
    let status = campaign(&["status", "--manifest", ms]);
    let listing = String::from_utf8_lossy(&status.stdout);
    assert!(
        listing.contains("stale") && listing.contains("ppo.n_epochs"),
        "{listing}"
    );
    campaign(&["report", "--manifest", ms]);
    let rep = std::fs::read_to_string(m.results_dir.join("REPORT.md")).unwrap();
    assert!(
        rep.contains("Stale, not counted") && rep.contains("`r1`"),
        "{rep}"
    );
    assert!(
        !rep.contains("film*-c 16/32"),
        "a stale run was scored: {rep}"
    );

    // a trained run folder with the old config is not evaluated under the new name either
    let summary_before = std::fs::read(m.result_dir(r).join("summary.json")).unwrap();
    let run = |args: &[&str]| Command::new(CAMPAIGN).args(args).output().unwrap();
    let out = run(&["run", "--manifest", ms]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("is stale") && err.contains("ppo.n_epochs"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(m.result_dir(r).join("summary.json")).unwrap(),
        summary_before,
        "the stale results were rewritten"
    );
    std::fs::remove_dir_all(m.result_dir(r)).unwrap();
    assert_eq!(m.status(r), RunStatus::Stale);
    assert!(m.drift(r).unwrap().contains("runs"), "{:?}", m.drift(r));
    let out = run(&["run", "--manifest", ms]);
    assert!(!out.status.success());
    assert!(!m.result_dir(r).exists());

    // removing the folder, as the message says, trains it again
    std::fs::remove_dir_all(m.run_dir(r)).unwrap();
    assert_eq!(m.status(r), RunStatus::Missing);
    campaign(&["run", "--manifest", ms]);
    assert_eq!(m.status(r), RunStatus::Done);
}
