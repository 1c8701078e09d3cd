//! Every document the code and docs cite exists in the repository (issue 12: the sources cited
//! a design document 36 times that was not in the repository, and the Python reference loader
//! of `policies` by a wrong path).
//!
//! The test reads every `.rs`, `.md` and `.toml` file of the workspace (not `target/`, `.git/`,
//! the run data under `results/` or the untracked `runs/`) and picks out each cited path: a word ending in `.md` or
//! `.py` (`docs/DESIGN.md`, `RESULTS.md`, `policies/tools/reference_forward.py`) whose file
//! stem has at least three characters (so `s.py`, a field, is not one), and a path ending in
//! `.rs` or `.toml` whose first folder is one of the repository's (`quadsim/tests/env.rs`,
//! `racing/configs/splits-filmstar-twr.toml`; not `runs/a/train.toml`, a run's output). A
//! citation resolves when the file exists relative to the workspace root, to the citing file's
//! folder or to the citing file's crate. Files of other projects (named beside their URL or listed in [`EXTERNAL`]) and
//! files our binaries write into their output folders ([`WRITTEN`]) are not checked.

use std::path::{Path, PathBuf};

/// Files of other repositories that our docs name as sources.
const EXTERNAL: [&str; 2] = [
    // DLR-RM/rl-baselines3-zoo's results table (docs/DESIGN.md section 6)
    "benchmark.md",
    // Gymnasium's Pendulum-v1, which rl/examples/pendulum.rs reimplements
    "pendulum.py",
];

/// Files the binaries write into their `--out` folder (not documents of the repository).
const WRITTEN: [&str; 2] = [
    // racing-cli/src/bin/robustness.rs
    "robustness.md",
    // racing-cli/src/bin/campaign.rs (into the campaign's results folder)
    "REPORT.md",
];

/// Folders that hold build output or run data, not documents (`runs/` is where the README's
/// commands write and is not tracked).
const NOT_DOCUMENTS: [&str; 4] = ["target", "results", "runs", "node_modules"];

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("read dir") {
        let path = entry.expect("dir entry").path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if path.is_dir() {
            if !NOT_DOCUMENTS.contains(&name) && !name.starts_with('.') {
                sources(&path, out);
            }
        } else if matches!(
            path.extension().and_then(|e| e.to_str()),
            Some("rs" | "md" | "toml")
        ) {
            out.push(path);
        }
    }
}

/// The cited paths in `text`: maximal runs of path characters ending in `.md` or `.py`.
fn citations(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.contains("://") {
            continue; // a URL and the files named beside it belong to another project
        }
        let is_path = |c: char| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.' | '/');
        let mut word = String::new();
        for c in line.chars().chain(std::iter::once(' ')) {
            if is_path(c) {
                word.push(c);
                continue;
            }
            let w = word.trim_end_matches('.');
            let file = w.rsplit('/').next().unwrap_or(w);
            let stem_ok = file.len() >= 6 && !file.starts_with('.');
            let known = EXTERNAL.contains(&file) || WRITTEN.contains(&file);
            let doc = w.ends_with(".md") || w.ends_with(".py");
            let source = w.contains('/') && (w.ends_with(".rs") || w.ends_with(".toml"));
            if stem_ok && (doc || source) && !known {
                out.push((i + 1, w.to_string()));
            }
            word.clear();
        }
    }
    out
}

#[test]
fn every_cited_document_exists_in_the_repository() {
    let root = root();
    let mut files = Vec::new();
    sources(&root, &mut files);
    assert!(files.len() > 50, "found only {} source files", files.len());
    let mut checked = 0;
    let mut missing = Vec::new();
    for file in &files {
        let text = std::fs::read_to_string(file).expect("read source");
        let rel = file.strip_prefix(&root).expect("inside the root");
        let crate_dir = rel
            .components()
            .next()
            .map(|c| root.join(c.as_os_str()))
            .unwrap_or_else(|| root.clone());
        let here = file.parent().expect("parent").to_path_buf();
        let bases = [&root, &here, &crate_dir];
        for (line, cited) in citations(&text) {
            if !(cited.ends_with(".md") || cited.ends_with(".py")) {
                // a source path counts when its first folder is one of the repository's
                let first = cited.split('/').next().unwrap_or("");
                if first.is_empty()
                    || NOT_DOCUMENTS.contains(&first)
                    || !bases.iter().any(|b| b.join(first).is_dir())
                {
                    continue;
                }
            }
            checked += 1;
            let found = bases.iter().any(|base| base.join(&cited).is_file());
            if !found {
                missing.push(format!("{}:{line}: {cited}", rel.display()));
            }
        }
    }
    assert!(checked > 30, "found only {checked} citations");
    assert!(
        missing.is_empty(),
        "cited documents that are not in the repository:\n{}",
        missing.join("\n")
    );
}

/// The scanner itself, on hand-written lines.
#[test]
fn citations_are_picked_out_of_prose() {
    let text = "see docs/DESIGN.md section 3 and `RESULTS.md`.\n\
                python3 policies/tools/reference_forward.py /tmp/x\n\
                https://github.com/a/b benchmark.md\n\
                a file.rs, .md, s.py and benchmark.md\n\
                quadsim/tests/env.rs and runs/a/train.toml";
    let got: Vec<String> = citations(text).into_iter().map(|(_, c)| c).collect();
    assert_eq!(
        got,
        [
            "docs/DESIGN.md",
            "RESULTS.md",
            "policies/tools/reference_forward.py",
            "quadsim/tests/env.rs",
            "runs/a/train.toml"
        ]
    );
}
