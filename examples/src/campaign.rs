//! Training campaigns that outlive a working stretch: a manifest of runs, a command that trains
//! what is missing (resuming what is half done), evaluates each finished run into a small
//! committed folder, and a report that rebuilds every table and plot from those folders alone.
//!
//! # The manifest (TOML)
//!
//! ```toml
//! runs_dir = "../../runs/campaign"      # where runs train (not committed); relative to this file
//! results_dir = "../../results"         # where finished runs are kept (committed)
//! eval_points = 14                      # conditioned runs: this many TWR points over the range
//!
//! [[group]]
//! study = "splits-twr"                  # results/<study>/<name>/
//! name = "{arch}-s{seed}"               # {arch} ({arch} film*-c is written film-star-c), {seed}, {hidden}, {twr}
//! config = "../configs/splits-filmstar-twr.toml"   # the base TrainConfig
//! arch = ["film-c", "film*-c"]          # each list expands: the group is their product
//! seed = [1, 2, 3]
//! # hidden = [64, 128]  value_factor = 4  steps = 20000000  track = "square"
//!
//! [[group]]
//! study = "splits-twr"
//! name = "fixed-{twr}-s{seed}"
//! config = "../configs/splits-filmstar-twr.toml"
//! fixed_twr_points = 14                 # fixed-TWR references (architecture `fixed`) at 14 points
//! seed = [1]                            # or fixed_twr = [1.6, 2.7]
//! ```
//!
//! A group without `fixed_twr` / `fixed_twr_points` trains conditioned runs, evaluated on
//! `eval_points` TWR points evenly spaced over the config's `conditioning.twr_range`; a
//! reference run is evaluated at its own TWR.
//!
//! # Where things are
//!
//! | path | what |
//! |---|---|
//! | `<runs_dir>/<study>/<name>/` | the run folder as `train` writes it (checkpoint, metrics, lock) |
//! | `<results_dir>/<study>/<name>/` | `policy.safetensors`, `env.toml`, `train.toml`, `eval.csv` (the `eval` binary's columns), `summary.json` (steps, wall-clock, commit, command) |
//! | `<results_dir>/REPORT.md`, `<results_dir>/<study>/laptime_vs_twr.png` | the report |
//!
//! A run is *done* when its results folder holds `summary.json`; the folder is written under a
//! temporary name and renamed, so a kill leaves either no folder or a whole one. A kill during
//! training loses at most the updates since the last checkpoint (`checkpoint_every`).
//!
//! A run is *stale* when the `train.toml` of its results folder (or of its trained run folder)
//! is not the config the manifest now gives it, outside `checkpoint_every` and the kernel
//! backends: the manifest or its base config was edited after the run trained. A stale run is
//! neither evaluated nor scored; `campaign status` shows the differing fields, `campaign run`
//! skips it and fails at the end, and `campaign report` lists it apart. Removing its folder
//! trains it again with the manifest's config.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use policies::Architecture;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::cli::parse_track;
use crate::eval::{csv_row, eval_point, linspace, FlightSettings, CSV_HEADER};
use crate::plot::{line_chart, Series};
use crate::run::LoadedPolicy;
use crate::train::{config_diff, run_training, RunOptions, TrainConfig};

/// A value or a list of them in the manifest (`seed = 1` or `seed = [1, 2]`).
#[derive(Clone, Debug, Deserialize)]
#[serde(untagged)]
enum OneOrMany<T> {
    One(T),
    Many(Vec<T>),
}

impl<T: Clone> OneOrMany<T> {
    fn to_vec(&self) -> Vec<T> {
        match self {
            Self::One(x) => vec![x.clone()],
            Self::Many(v) => v.clone(),
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ManifestFile {
    runs_dir: Option<PathBuf>,
    results_dir: Option<PathBuf>,
    eval_points: Option<usize>,
    #[serde(default)]
    reference_of: BTreeMap<String, String>,
    #[serde(default)]
    group: Vec<GroupFile>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct GroupFile {
    study: String,
    name: String,
    config: PathBuf,
    arch: Option<OneOrMany<String>>,
    seed: Option<OneOrMany<u64>>,
    hidden: Option<OneOrMany<usize>>,
    value_factor: Option<usize>,
    fixed_twr: Option<OneOrMany<f64>>,
    fixed_twr_points: Option<usize>,
    steps: Option<OneOrMany<u64>>,
    track: Option<String>,
}

/// What a run is for.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Conditioned on TWR, evaluated on the grid.
    Conditioned,
    /// A fixed-TWR reference, evaluated at its own TWR.
    Reference {
        /// Its TWR.
        twr: f64,
    },
}

/// One run of the manifest.
#[derive(Clone, Debug)]
pub struct PlannedRun {
    /// Study (results subfolder).
    pub study: String,
    /// Run name (folder).
    pub name: String,
    /// Its full training config.
    pub config: TrainConfig,
    /// Conditioned or reference.
    pub role: Role,
}

impl PlannedRun {
    /// `study/name`, the run's id on the command line.
    pub fn id(&self) -> String {
        format!("{}/{}", self.study, self.name)
    }
}

/// A parsed, expanded manifest.
#[derive(Clone, Debug)]
pub struct Manifest {
    /// Where runs train.
    pub runs_dir: PathBuf,
    /// Where finished runs are kept.
    pub results_dir: PathBuf,
    /// Grid size of conditioned evaluations.
    pub eval_points: usize,
    /// Every run, in manifest order (groups, then the product arch x hidden x twr x seed).
    pub runs: Vec<PlannedRun>,
    /// Studies in manifest order.
    pub studies: Vec<String>,
    /// Studies whose conditioned runs are scored against another study's references
    /// (`[reference_of] splits-twr-size = "splits-twr"`).
    pub reference_of: BTreeMap<String, String>,
}

/// `base/p` with `x/..` pairs removed lexically (`examples/campaigns` + `../../runs` ->
/// `runs`), so messages show short paths; symbolic links are not resolved.
fn lexical_join(base: &Path, p: &Path) -> PathBuf {
    use std::path::Component;
    let joined = base.join(p);
    let mut out: Vec<Component> = Vec::new();
    for c in joined.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir if matches!(out.last(), Some(Component::Normal(_))) => {
                out.pop();
            }
            c => out.push(c),
        }
    }
    if out.is_empty() {
        PathBuf::from(".")
    } else {
        out.iter().collect()
    }
}

/// Steps as a name part: `20000000` -> `20m`, `2500000` -> `2.5m`, `256` -> `256`.
pub fn steps_slug(steps: u64) -> String {
    if steps >= 1_000_000 && steps.is_multiple_of(100_000) {
        format!("{}m", steps as f64 / 1e6)
    } else {
        steps.to_string()
    }
}

/// Folder-safe architecture name (`film*-c` -> `film-star-c`).
pub fn arch_slug(a: Architecture) -> String {
    a.to_string().replace('*', "-star")
}

fn fill(template: &str, vars: &[(&str, String)]) -> Result<String> {
    let mut out = template.to_string();
    for (k, v) in vars {
        out = out.replace(&format!("{{{k}}}"), v);
    }
    if let Some(i) = out.find('{') {
        bail!(
            "name template `{template}`: unknown or unusable placeholder at `{}` (use {{arch}}, \
             {{seed}}, {{hidden}}, {{steps}}, {{twr}}; {{twr}} only in reference groups)",
            &out[i..]
        );
    }
    if out.is_empty()
        || out.starts_with('.')
        || !out
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
    {
        bail!("run name `{out}` (from `{template}`): use letters, digits, `-`, `_`, `.`");
    }
    Ok(out)
}

impl Manifest {
    /// Reads and expands a manifest; paths in it are relative to its folder.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading manifest {}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::parse(&text, base).with_context(|| format!("manifest {}", path.display()))
    }

    /// Parses manifest text whose relative paths are relative to `base`.
    pub fn parse(text: &str, base: &Path) -> Result<Self> {
        let f: ManifestFile = toml::from_str(text).map_err(|e| anyhow::anyhow!("{e}"))?;
        let rel = |p: &Path| {
            if p.is_absolute() {
                p.to_path_buf()
            } else {
                lexical_join(base, p)
            }
        };
        let eval_points = f.eval_points.unwrap_or(14);
        if !(1..=1000).contains(&eval_points) {
            bail!("eval_points must be in [1, 1000], got {eval_points}");
        }
        let mut runs = Vec::new();
        let mut studies: Vec<String> = Vec::new();
        for (gi, g) in f.group.iter().enumerate() {
            let ctx = || format!("group {} (study {})", gi + 1, g.study);
            fill(&g.study, &[]).with_context(ctx)?;
            let base_cfg = TrainConfig::from_toml_file(&rel(&g.config))
                .with_context(|| format!("{}: config {}", ctx(), g.config.display()))?;
            let archs: Vec<Architecture> = match &g.arch {
                None => vec![base_cfg.architecture],
                Some(a) => a
                    .to_vec()
                    .iter()
                    .map(|s| s.parse().map_err(anyhow::Error::msg))
                    .collect::<Result<_>>()
                    .with_context(ctx)?,
            };
            let seeds = g.seed.as_ref().map_or(vec![base_cfg.seed], |s| s.to_vec());
            let hiddens = g
                .hidden
                .as_ref()
                .map_or(vec![base_cfg.hidden], |h| h.to_vec());
            let step_list = g
                .steps
                .as_ref()
                .map_or(vec![base_cfg.total_steps], |s| s.to_vec());
            let twrs: Option<Vec<f64>> = match (&g.fixed_twr, g.fixed_twr_points) {
                (Some(_), Some(_)) => {
                    bail!("{}: give fixed_twr or fixed_twr_points, not both", ctx())
                }
                (Some(t), None) => Some(t.to_vec()),
                (None, Some(n)) => {
                    let [lo, hi] = base_cfg.env.conditioning.twr_range;
                    Some(linspace(lo, hi, n))
                }
                (None, None) => None,
            };
            if archs.is_empty() || seeds.is_empty() || hiddens.is_empty() || step_list.is_empty() {
                bail!("{}: an empty arch, seed, hidden or steps list", ctx());
            }
            let twr_list: Vec<Option<f64>> = match &twrs {
                Some(t) if t.is_empty() => bail!("{}: an empty fixed_twr list", ctx()),
                Some(t) => t.iter().map(|&x| Some(x)).collect(),
                None => vec![None],
            };
            let mut combos = Vec::new();
            for &arch in &archs {
                for &hidden in &hiddens {
                    for &steps in &step_list {
                        for &twr in &twr_list {
                            for &seed in &seeds {
                                combos.push((arch, hidden, steps, twr, seed));
                            }
                        }
                    }
                }
            }
            for (arch, hidden, steps, twr, seed) in combos {
                let mut c = base_cfg.clone();
                c.architecture = arch;
                c.hidden = hidden;
                if let Some(k) = g.value_factor {
                    c.value_hidden = k * hidden;
                }
                c.seed = seed;
                c.total_steps = steps;
                if let Some(t) = &g.track {
                    c.env.track = parse_track(t);
                }
                let mut vars = vec![
                    ("arch", arch_slug(arch)),
                    ("seed", seed.to_string()),
                    ("hidden", hidden.to_string()),
                    ("steps", steps_slug(steps)),
                ];
                let role = match twr {
                    Some(t) => {
                        c = c.fixed_twr_reference(t);
                        vars.push(("twr", format!("{t:.2}")));
                        Role::Reference { twr: t }
                    }
                    None => Role::Conditioned,
                };
                c.validate().with_context(ctx)?;
                let name = fill(&g.name, &vars).with_context(ctx)?;
                runs.push(PlannedRun {
                    study: g.study.clone(),
                    name,
                    config: c,
                    role,
                });
            }
            if !studies.contains(&g.study) {
                studies.push(g.study.clone());
            }
        }
        let mut seen = std::collections::BTreeSet::new();
        for r in &runs {
            if !seen.insert(r.id()) {
                bail!(
                    "two runs are named {} (make the name template tell them apart, e.g. with \
                     {{seed}} or {{twr}})",
                    r.id()
                );
            }
        }
        for (a, b) in &f.reference_of {
            for s in [a, b] {
                if !studies.contains(s) {
                    bail!("reference_of names study `{s}`, which no group has");
                }
            }
        }
        Ok(Self {
            reference_of: f.reference_of,
            runs_dir: rel(&f.runs_dir.unwrap_or_else(|| PathBuf::from("runs/campaign"))),
            results_dir: rel(&f.results_dir.unwrap_or_else(|| PathBuf::from("results"))),
            eval_points,
            runs,
            studies,
        })
    }

    /// The training folder of `r`.
    pub fn run_dir(&self, r: &PlannedRun) -> PathBuf {
        self.runs_dir.join(&r.study).join(&r.name)
    }

    /// The results folder of `r`.
    pub fn result_dir(&self, r: &PlannedRun) -> PathBuf {
        self.results_dir.join(&r.study).join(&r.name)
    }

    /// Where `r` stands. A results folder or a trained run folder whose `train.toml` is not
    /// the manifest's config for `r` is [`RunStatus::Stale`] ([`Manifest::drift`] says how).
    pub fn status(&self, r: &PlannedRun) -> RunStatus {
        if self.result_dir(r).join(SUMMARY_FILE).exists() {
            return if drift_in(r, &self.result_dir(r)).is_none() {
                RunStatus::Done
            } else {
                RunStatus::Stale
            };
        }
        let d = self.run_dir(r);
        if d.join("policy.safetensors").exists() {
            if drift_in(r, &d).is_none() {
                RunStatus::Trained
            } else {
                RunStatus::Stale
            }
        } else if d.join(rl::CHECKPOINT_FILE).exists() {
            RunStatus::Partial
        } else {
            RunStatus::Missing
        }
    }

    /// Why `r` is [`RunStatus::Stale`]: which folder's `train.toml` differs from the
    /// manifest's config for `r`, and in which fields. `None` when it is not stale.
    pub fn drift(&self, r: &PlannedRun) -> Option<String> {
        let results = self.result_dir(r);
        let dir = if results.join(SUMMARY_FILE).exists() {
            results
        } else if self.run_dir(r).join("policy.safetensors").exists() {
            self.run_dir(r)
        } else {
            return None;
        };
        drift_in(r, &dir).map(|why| format!("{}: {why}", dir.join("train.toml").display()))
    }

    /// The runs selected by `ids` (`study/name`, or a `study` for all of its runs; empty = all)
    /// and shard `(i, n)` (1-based: every n-th run starting at the i-th).
    pub fn select(
        &self,
        ids: &[String],
        shard: Option<(usize, usize)>,
    ) -> Result<Vec<&PlannedRun>> {
        for id in ids {
            if !self.runs.iter().any(|r| &r.id() == id || &r.study == id) {
                bail!("no run or study `{id}` in the manifest (see `campaign status`)");
            }
        }
        Ok(self
            .runs
            .iter()
            .filter(|r| ids.is_empty() || ids.iter().any(|id| &r.id() == id || &r.study == id))
            .enumerate()
            .filter(|(k, _)| shard.is_none_or(|(i, n)| k % n == i - 1))
            .map(|(_, r)| r)
            .collect())
    }
}

/// Fields a finished run may differ in from its manifest entry: how often it checkpointed and
/// which kernels computed it change nothing it learned.
const DRIFT_IGNORED: [&str; 3] = ["checkpoint_every", "policy_backend", "value_backend"];

/// How the `train.toml` in `dir` differs from `r`'s config, or `None` when it matches (outside
/// [`DRIFT_IGNORED`]; paths compared as absolute).
fn drift_in(r: &PlannedRun, dir: &Path) -> Option<String> {
    let p = dir.join("train.toml");
    let stored = match TrainConfig::from_toml_file(&p) {
        Ok(c) => c,
        Err(e) => return Some(format!("unreadable ({e})")),
    };
    let want = match r.config.clone().with_absolute_paths() {
        Ok(c) => c,
        Err(e) => return Some(format!("the manifest's config: {e}")),
    };
    let diff = config_diff(&stored, &want, &DRIFT_IGNORED);
    (!diff.is_empty()).then(|| format!("differs from the manifest in {}", diff.join(", ")))
}

/// Name of a finished run's summary.
pub const SUMMARY_FILE: &str = "summary.json";
/// Wall-clock seconds of the training calls so far, kept in the run folder.
const WALL_FILE: &str = "campaign_wall_s.txt";
/// The machines that trained the run ([`machine_line`]), one per line, each once, kept in the
/// run folder.
const MACHINES_FILE: &str = "campaign_machines.txt";

/// This machine in one line, for telling apart wall-clocks (and `gemm`'s cache-dependent
/// blocking) of runs trained on different hardware: the CPU model (`/proc/cpuinfo` on Linux,
/// else "unknown CPU"), the widest vector level the kernels use ([`policies::simd::detect`]),
/// whether AMX-BF16 is there, and the threads a training call gets.
pub fn machine_line() -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.split_whitespace().collect::<Vec<_>>().join(" "))
        })
        .filter(|m| !m.is_empty())
        .unwrap_or_else(|| "unknown CPU".into());
    format!(
        "{model}; vectors {:?}; amx-bf16 {}; {} threads",
        policies::simd::detect(),
        if policies::amx::available() {
            "yes"
        } else {
            "no"
        },
        rayon::current_num_threads()
    )
}

/// Adds [`machine_line`] to `dir`'s machines file unless it is there already.
fn record_machine(dir: &Path) -> Result<()> {
    let mut known = read_machines(dir);
    let me = machine_line();
    if !known.contains(&me) {
        known.push(me);
        policies::write_atomic(
            dir.join(MACHINES_FILE),
            (known.join("\n") + "\n").as_bytes(),
        )?;
    }
    Ok(())
}

fn read_machines(dir: &Path) -> Vec<String> {
    std::fs::read_to_string(dir.join(MACHINES_FILE))
        .map(|t| {
            t.lines()
                .map(str::trim)
                .filter(|l| !l.is_empty())
                .map(String::from)
                .collect()
        })
        .unwrap_or_default()
}

/// Where a run stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RunStatus {
    /// Results folder complete.
    Done,
    /// Trained to the end, not yet evaluated.
    Trained,
    /// A checkpoint: training resumes.
    Partial,
    /// Nothing yet.
    Missing,
    /// Trained or finished with a config that is no longer the manifest's (an edited
    /// manifest or recipe): neither finalized nor reported until its folder is removed.
    Stale,
}

impl std::fmt::Display for RunStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Done => "done",
            Self::Trained => "trained",
            Self::Partial => "partial",
            Self::Missing => "missing",
            Self::Stale => "stale",
        })
    }
}

/// A finished run's `summary.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    /// Study.
    pub study: String,
    /// Run name.
    pub name: String,
    /// Architecture.
    pub architecture: String,
    /// Policy width.
    pub hidden: usize,
    /// Value width.
    pub value_hidden: usize,
    /// Seed.
    pub seed: u64,
    /// Conditioned or reference.
    pub role: Role,
    /// Environment steps trained.
    pub steps: u64,
    /// Wall-clock seconds of the training calls that finished (a call killed part-way is not
    /// counted; see `train_time_s`).
    pub wall_s: f64,
    /// Rollout plus learning seconds of every update (`rollout_s + update_s` summed over
    /// `metrics.jsonl`, which holds each update once however often the run was resumed).
    #[serde(default)]
    pub train_time_s: f64,
    /// `git rev-parse HEAD` of the tree that finalized it ("unknown" outside git).
    pub commit: String,
    /// The command that finalized it.
    pub command: String,
    /// The machines its training calls ran on ([`machine_line`], each once, in order of first
    /// use). Empty for runs finalized before this was recorded, and it misses any call made by
    /// a build that did not record it.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub machines: Vec<String>,
}

fn git_commit() -> String {
    std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|| "unknown".into())
}

/// Sum of `rollout_s + update_s` over the run's `metrics.jsonl`.
fn train_time(dir: &Path) -> Result<f64> {
    let p = dir.join("metrics.jsonl");
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    let mut t = 0.0;
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("{} line {}", p.display(), i + 1))?;
        for k in ["rollout_s", "update_s"] {
            t += v.get(k).and_then(|x| x.as_f64()).unwrap_or(0.0);
        }
    }
    Ok(t)
}

fn read_wall(dir: &Path) -> f64 {
    std::fs::read_to_string(dir.join(WALL_FILE))
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(0.0)
}

/// The error of [`train_and_finalize`] for a [`RunStatus::Stale`] run.
#[derive(Debug)]
pub struct StaleRun {
    /// `study/name`.
    pub id: String,
    /// [`Manifest::drift`].
    pub why: String,
}

impl std::fmt::Display for StaleRun {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} is stale: {}; remove that folder to train it again with the manifest's config",
            self.id, self.why
        )
    }
}

impl std::error::Error for StaleRun {}

/// Trains `r` (resuming a checkpoint) if it is not trained yet, then evaluates it into its
/// results folder. `command` is recorded in `summary.json`. Returns false when training
/// stopped early (`max_updates`) and the run is not finished.
pub fn train_and_finalize(
    m: &Manifest,
    r: &PlannedRun,
    settings: &FlightSettings,
    opts: &RunOptions,
    command: &str,
) -> Result<bool> {
    let dir = m.run_dir(r);
    match m.status(r) {
        RunStatus::Done => return Ok(true),
        RunStatus::Stale => bail!(StaleRun {
            id: r.id(),
            why: m.drift(r).unwrap_or_default(),
        }),
        RunStatus::Missing | RunStatus::Partial => {
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            record_machine(&dir)?;
            let o = RunOptions {
                resume: dir.join(rl::CHECKPOINT_FILE).exists(),
                ..opts.clone()
            };
            let res = run_training(&r.config, &dir, &o)
                .with_context(|| format!("training {}", r.id()))?;
            let wall = read_wall(&dir) + res.summary.wall_s;
            policies::write_atomic(dir.join(WALL_FILE), format!("{wall:.4}\n").as_bytes())?;
            if res.policy_path.is_none() {
                return Ok(false);
            }
        }
        RunStatus::Trained => {}
    }
    finalize(m, r, settings, command)?;
    Ok(true)
}

/// Evaluates a trained run and writes its results folder (under a temporary name, renamed at
/// the end).
pub fn finalize(
    m: &Manifest,
    r: &PlannedRun,
    settings: &FlightSettings,
    command: &str,
) -> Result<()> {
    let dir = m.run_dir(r);
    if let Some(why) = drift_in(r, &dir) {
        bail!(StaleRun {
            id: r.id(),
            why: format!("{}: {why}", dir.join("train.toml").display()),
        });
    }
    let lp = LoadedPolicy::load(&dir).with_context(|| format!("loading {}", dir.display()))?;
    lp.expect_architecture(r.config.architecture)?;
    let points: Vec<f64> = match r.role {
        Role::Conditioned => {
            let [lo, hi] = lp.env.conditioning.twr_range;
            linspace(lo, hi, m.eval_points)
        }
        Role::Reference { twr } => vec![twr],
    };
    let flights = points
        .par_iter()
        .map(|&t| eval_point(&lp.env, &[t as f32], &mut lp.actor(), settings))
        .collect::<Result<Vec<_>, _>>()?;
    let mut csv = format!("{CSV_HEADER}\n");
    for f in &flights {
        csv.push_str(&csv_row(&r.name, f));
        csv.push('\n');
    }
    let c = &r.config;
    let summary = RunSummary {
        study: r.study.clone(),
        name: r.name.clone(),
        architecture: c.architecture.to_string(),
        hidden: c.hidden,
        value_hidden: c.value_hidden,
        seed: c.seed,
        role: r.role,
        steps: c.total_steps,
        wall_s: read_wall(&dir),
        train_time_s: train_time(&dir)?,
        commit: git_commit(),
        command: command.to_string(),
        machines: read_machines(&dir),
    };
    let out = m.result_dir(r);
    let parent = out.parent().expect("results folder has a parent");
    std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    let tmp = parent.join(format!(".{}.tmp.{}", r.name, std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    std::fs::create_dir_all(&tmp)?;
    for f in ["policy.safetensors", "env.toml", "train.toml"] {
        std::fs::copy(dir.join(f), tmp.join(f))
            .with_context(|| format!("copying {} of {}", f, dir.display()))?;
    }
    std::fs::write(tmp.join("eval.csv"), csv)?;
    std::fs::write(
        tmp.join(SUMMARY_FILE),
        serde_json::to_string_pretty(&summary)? + "\n",
    )?;
    if out.exists() {
        // a results folder without summary.json is a leftover; replace it
        std::fs::remove_dir_all(&out)?;
    }
    std::fs::rename(&tmp, &out)
        .with_context(|| format!("moving {} to {}", tmp.display(), out.display()))?;
    Ok(())
}

/// One evaluated point of a finished run.
#[derive(Clone, Debug)]
struct Point {
    twr: f64,
    lap: Option<f64>,
}

struct Finished {
    summary: RunSummary,
    points: Vec<Point>,
}

fn load_finished(dir: &Path) -> Result<Finished> {
    let sp = dir.join(SUMMARY_FILE);
    let summary: RunSummary = serde_json::from_str(
        &std::fs::read_to_string(&sp).with_context(|| format!("reading {}", sp.display()))?,
    )
    .with_context(|| format!("parsing {}", sp.display()))?;
    let ep = dir.join("eval.csv");
    let mut rdr =
        csv::Reader::from_path(&ep).with_context(|| format!("reading {}", ep.display()))?;
    let h = rdr.headers()?.clone();
    let col = |n: &str| {
        h.iter()
            .position(|x| x == n)
            .with_context(|| format!("{}: no column {n}", ep.display()))
    };
    let (c_twr, c_lap, c_crash, c_timeout) = (
        col("cond0")?,
        col("mean_lap_time_s")?,
        col("crashed")?,
        col("timed_out")?,
    );
    let mut points = Vec::new();
    for (i, rec) in rdr.records().enumerate() {
        let rec = rec.with_context(|| format!("{} row {}", ep.display(), i + 2))?;
        let twr: f64 = rec[c_twr]
            .parse()
            .with_context(|| format!("{} row {}: cond0", ep.display(), i + 2))?;
        let ok = &rec[c_crash] == "false" && &rec[c_timeout] == "false";
        let lap: f64 = rec[c_lap].parse().unwrap_or(f64::NAN);
        points.push(Point {
            twr,
            lap: (ok && lap.is_finite()).then_some(lap),
        });
    }
    Ok(Finished { summary, points })
}

/// Relative lap times of one conditioned run against the references (at the points that have
/// one) and the points it failed (crashed or timed out; all of its points).
struct Score {
    mean_pct: f64,
    max_pct: f64,
    failed: Vec<f64>,
}

fn score(run: &Finished, refs: &[(f64, f64)]) -> Score {
    let mut rel = Vec::new();
    let mut failed = Vec::new();
    for p in &run.points {
        match p.lap {
            None => failed.push(p.twr),
            Some(l) => {
                if let Some(&(_, r)) = refs.iter().find(|(t, _)| (t - p.twr).abs() < 1e-3) {
                    rel.push(100.0 * (l / r - 1.0));
                }
            }
        }
    }
    Score {
        mean_pct: crate::eval::mean(&rel),
        max_pct: rel.iter().copied().fold(f64::NAN, f64::max),
        failed,
    }
}

fn pct(x: f64) -> String {
    if x.is_finite() {
        format!("{x:+.2} %")
    } else {
        "-".into()
    }
}

fn twr_list(xs: &[f64]) -> String {
    if xs.is_empty() {
        "none".into()
    } else {
        xs.iter()
            .map(|t| format!("{t:.2}"))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// `: `a`, `b`, ...` for up to 8 run names, the first 8 and a count beyond that.
fn name_list(names: &[String]) -> String {
    const SHOWN: usize = 8;
    let shown: Vec<String> = names.iter().take(SHOWN).map(|n| format!("`{n}`")).collect();
    if names.len() > SHOWN {
        format!(
            ": {} and {} more (`campaign status --pending` lists them)",
            shown.join(", "),
            names.len() - SHOWN
        )
    } else {
        format!(": {}", shown.join(", "))
    }
}

/// The best (fastest completed) finished reference lap per TWR of `study`, ordered by TWR.
fn reference_laps(m: &Manifest, study: &str) -> Result<Vec<(f64, f64)>> {
    let mut best: BTreeMap<String, (f64, f64)> = BTreeMap::new();
    for r in m.runs.iter().filter(|r| r.study == study) {
        if m.status(r) != RunStatus::Done {
            continue;
        }
        if let Role::Reference { twr } = r.role {
            let f = load_finished(&m.result_dir(r))?;
            if let Some(lap) = f.points.first().and_then(|p| p.lap) {
                let e = best.entry(format!("{twr:.6}")).or_insert((twr, lap));
                e.1 = e.1.min(lap);
            }
        }
    }
    let mut v: Vec<(f64, f64)> = best.into_values().collect();
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(v)
}

/// Builds the report (markdown) from the results folders alone, and writes one lap-time plot
/// per study into `<results_dir>/<study>/laptime_vs_twr.png`. Runs of the manifest that are
/// not done are listed as missing; results folders the manifest does not name are ignored.
pub fn report(m: &Manifest) -> Result<String> {
    let mut md = String::new();
    for study in &m.studies {
        let mut refs_by_twr: BTreeMap<String, Vec<(String, f64, Option<f64>)>> = BTreeMap::new();
        let mut variants: Vec<(String, Vec<Finished>)> = Vec::new();
        let mut missing = Vec::new();
        let mut stale = Vec::new();
        for r in m.runs.iter().filter(|r| &r.study == study) {
            match m.status(r) {
                RunStatus::Done => {}
                RunStatus::Stale => {
                    stale.push(r.name.clone());
                    continue;
                }
                _ => {
                    missing.push(r.name.clone());
                    continue;
                }
            }
            let f = load_finished(&m.result_dir(r))?;
            match f.summary.role {
                Role::Reference { twr } => {
                    let lap = f.points.first().and_then(|p| p.lap);
                    refs_by_twr.entry(format!("{twr:.6}")).or_default().push((
                        r.name.clone(),
                        twr,
                        lap,
                    ));
                }
                Role::Conditioned => {
                    let key = format!(
                        "{} {}/{}",
                        f.summary.architecture, f.summary.hidden, f.summary.value_hidden
                    );
                    match variants.iter_mut().find(|(k, _)| k == &key) {
                        Some((_, v)) => v.push(f),
                        None => variants.push((key, vec![f])),
                    }
                }
            }
        }
        md.push_str(&format!("### Study `{study}`\n\n"));
        // references: best (fastest completed) seed per point
        let mut refs: Vec<(f64, f64)> = Vec::new();
        if !refs_by_twr.is_empty() {
            md.push_str(
                "Fixed-TWR references (lap time [s] per seed; the best is the reference):\n\n",
            );
            md.push_str("| TWR | best [s] | runs |\n|---|---|---|\n");
            let mut rows: Vec<_> = refs_by_twr.values().collect();
            rows.sort_by(|a, b| a[0].1.total_cmp(&b[0].1));
            for runs in rows {
                let twr = runs[0].1;
                let best = runs.iter().filter_map(|r| r.2).fold(f64::NAN, f64::min);
                if best.is_finite() {
                    refs.push((twr, best));
                }
                let each: Vec<String> = runs
                    .iter()
                    .map(|(n, _, l)| match l {
                        Some(l) => format!("`{n}` {l:.3}"),
                        None => format!("`{n}` crash"),
                    })
                    .collect();
                md.push_str(&format!(
                    "| {twr:.2} | {} | {} |\n",
                    if best.is_finite() {
                        format!("{best:.3}")
                    } else {
                        "none".into()
                    },
                    each.join(", ")
                ));
            }
            md.push('\n');
        }
        if let Some(src) = m.reference_of.get(study) {
            refs = reference_laps(m, src)?;
            md.push_str(&format!(
                "Scored against the references of study `{src}` ({} points).\n\n",
                refs.len()
            ));
        }
        let mut series = vec![Series {
            name: "fixed TWR (best seed)".into(),
            points: refs.clone(),
        }];
        if !variants.is_empty() {
            if refs.is_empty() {
                md.push_str(
                    "No finished reference: conditioned runs are listed without scores.\n\n",
                );
            }
            md.push_str(
                "Conditioned runs against the references (lap time relative to the best \
                 reference at each point; failed = crashed or timed out):\n\n\
                 | architecture (policy/value width) | seeds | best: mean | best: max | best: failed at TWR | mean over seeds (sd) | max over seeds | failed, all seeds | best run |\n\
                 |---|---|---|---|---|---|---|---|---|\n",
            );
            for (key, runs) in &variants {
                let scores: Vec<Score> = runs.iter().map(|f| score(f, &refs)).collect();
                let best = (0..runs.len())
                    .min_by(|&a, &b| {
                        let (x, y) = (&scores[a], &scores[b]);
                        x.failed
                            .len()
                            .cmp(&y.failed.len())
                            .then(x.mean_pct.total_cmp(&y.mean_pct))
                    })
                    .expect("a variant has a run");
                let means: Vec<f64> = scores
                    .iter()
                    .map(|s| s.mean_pct)
                    .filter(|x| x.is_finite())
                    .collect();
                let mu = crate::eval::mean(&means);
                let sd = if means.len() > 1 {
                    (means.iter().map(|x| (x - mu).powi(2)).sum::<f64>() / (means.len() - 1) as f64)
                        .sqrt()
                } else {
                    f64::NAN
                };
                let maxall = scores.iter().map(|s| s.max_pct).fold(f64::NAN, f64::max);
                let mut failed_all: Vec<String> = Vec::new();
                for (f, s) in runs.iter().zip(&scores) {
                    if !s.failed.is_empty() {
                        failed_all.push(format!("s{}: {}", f.summary.seed, twr_list(&s.failed)));
                    }
                }
                let b = &scores[best];
                md.push_str(&format!(
                    "| {key} | {} | {} | {} | {} | {} ({}) | {} | {} | `{}/{}/{}` |\n",
                    runs.len(),
                    pct(b.mean_pct),
                    pct(b.max_pct),
                    twr_list(&b.failed),
                    pct(mu),
                    if sd.is_finite() {
                        format!("{sd:.2}")
                    } else {
                        "-".into()
                    },
                    pct(maxall),
                    if failed_all.is_empty() {
                        "none".into()
                    } else {
                        failed_all.join("; ")
                    },
                    m.results_dir
                        .file_name()
                        .map_or("results".into(), |s| s.to_string_lossy().to_string()),
                    study,
                    runs[best].summary.name
                ));
                series.push(Series {
                    name: format!("{key} (best seed)"),
                    points: runs[best]
                        .points
                        .iter()
                        .map(|p| (p.twr, p.lap.unwrap_or(f64::NAN)))
                        .collect(),
                });
            }
            md.push('\n');
        }
        if !missing.is_empty() {
            md.push_str(&format!(
                "Not finished yet: {} of the manifest's {} runs of this study{}.\n\n",
                missing.len(),
                m.runs.iter().filter(|r| &r.study == study).count(),
                name_list(&missing)
            ));
        }
        if !stale.is_empty() {
            md.push_str(&format!(
                "Stale, not counted (trained with a config that is no longer the manifest's; \
                 `campaign run` says how it differs): {}{}.\n\n",
                stale.len(),
                name_list(&stale)
            ));
        }
        if series.iter().any(|s| !s.points.is_empty()) {
            let dir = m.results_dir.join(study);
            std::fs::create_dir_all(&dir)?;
            let png = dir.join("laptime_vs_twr.png");
            line_chart(
                &png,
                &format!("{study}: lap time vs max TWR"),
                "max TWR [-]",
                "lap time [s]",
                &series,
            )?;
            md.push_str(&format!("Plot: `{study}/laptime_vs_twr.png`.\n\n"));
        }
    }
    Ok(md)
}

/// Replaces the text between `<!-- campaign-report:begin -->` and `<!-- campaign-report:end -->`
/// in `doc` by `body`; errors when the markers are missing or out of order.
pub fn splice_report(doc: &str, body: &str) -> Result<String> {
    const B: &str = "<!-- campaign-report:begin -->";
    const E: &str = "<!-- campaign-report:end -->";
    let (Some(b), Some(e)) = (doc.find(B), doc.find(E)) else {
        bail!("the document has no `{B}` ... `{E}` markers");
    };
    if e < b {
        bail!("`{E}` comes before `{B}`");
    }
    Ok(format!("{}{B}\n{body}{}", &doc[..b], &doc[e..]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn machines_are_recorded_once_each_in_order() {
        let d = tempfile::tempdir().unwrap();
        assert!(read_machines(d.path()).is_empty());
        std::fs::write(d.path().join(MACHINES_FILE), "other box; 8 threads\n\n").unwrap();
        record_machine(d.path()).unwrap();
        record_machine(d.path()).unwrap();
        let me = machine_line();
        assert!(!me.contains('\n') && me.contains("threads"), "{me}");
        assert_eq!(
            read_machines(d.path()),
            ["other box; 8 threads".to_string(), me]
        );
    }

    #[test]
    fn lexical_join_drops_parent_pairs_only_after_a_name() {
        let j = |a: &str, b: &str| lexical_join(Path::new(a), Path::new(b));
        assert_eq!(j("examples/campaigns", "../../runs"), PathBuf::from("runs"));
        assert_eq!(
            j("examples/campaigns", "./x.txt"),
            PathBuf::from("examples/campaigns/x.txt")
        );
        assert_eq!(j("a", "../.."), PathBuf::from(".."));
        assert_eq!(j("/r/a", "../b"), PathBuf::from("/r/b"));
        assert_eq!(j("a", ".."), PathBuf::from("."));
        assert_eq!(j("", "x"), PathBuf::from("x"));
    }

    #[test]
    fn steps_slug_writes_millions_when_round() {
        assert_eq!(steps_slug(20_000_000), "20m");
        assert_eq!(steps_slug(2_500_000), "2.5m");
        assert_eq!(steps_slug(1_234_567), "1234567");
        assert_eq!(steps_slug(256), "256");
    }

    #[test]
    fn name_list_shows_eight_names_then_a_count() {
        let names = |n: usize| (1..=n).map(|i| format!("r{i}")).collect::<Vec<_>>();
        assert_eq!(name_list(&names(2)), ": `r1`, `r2`");
        assert_eq!(name_list(&names(8)).matches('`').count(), 16);
        let long = name_list(&names(11));
        assert!(long.starts_with(": `r1`, "), "{long}");
        assert!(long.contains("`r8` and 3 more"), "{long}");
        assert!(!long.contains("`r9`"), "{long}");
    }
}
