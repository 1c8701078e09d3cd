//! The manifest: groups of runs (studies x architectures x widths x steps x TWRs x seeds)
//! expanded from a base `TrainConfig`, their folders, status and drift from the manifest.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use policies::Architecture;
use serde::Deserialize;

use racing::eval::linspace;
use racing::parse::parse_track;
use racing::train::{config_diff, TrainConfig};

use super::status::{Role, RunStatus, SUMMARY_FILE};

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

/// `base/p` with `x/..` pairs removed lexically (`racing/campaigns` + `../../runs` ->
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
                let mut c = base_cfg.clone().with_architecture(arch);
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
pub(super) fn drift_in(r: &PlannedRun, dir: &Path) -> Option<String> {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lexical_join_drops_parent_pairs_only_after_a_name() {
        let j = |a: &str, b: &str| lexical_join(Path::new(a), Path::new(b));
        assert_eq!(j("racing/campaigns", "../../runs"), PathBuf::from("runs"));
        assert_eq!(
            j("racing/campaigns", "./x.txt"),
            PathBuf::from("racing/campaigns/x.txt")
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
}
