//! The campaign's Markdown report and its plots, rebuilt from the results folders alone.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};

use super::manifest::Manifest;
use super::status::{Role, RunStatus, RunSummary, SUMMARY_FILE};
use crate::plot::{line_chart, Series};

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
        mean_pct: racing::eval::mean(&rel),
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

/// One finished fixed-TWR reference run.
struct ReferenceRun {
    name: String,
    twr: f64,
    /// `None`: crashed or timed out.
    lap: Option<f64>,
}

/// The finished conditioned runs of one architecture and width ("film*-c 128/256").
struct Variant {
    key: String,
    runs: Vec<Finished>,
}

/// A study's finished runs, sorted by role, and the names of those that are not counted.
#[derive(Default)]
struct StudyRuns {
    /// References by TWR (key: the TWR to 6 decimals), in manifest order within a TWR.
    references: BTreeMap<String, Vec<ReferenceRun>>,
    variants: Vec<Variant>,
    missing: Vec<String>,
    stale: Vec<String>,
}

fn study_runs(m: &Manifest, study: &str) -> Result<StudyRuns> {
    let mut out = StudyRuns::default();
    for r in m.runs.iter().filter(|r| r.study == study) {
        match m.status(r) {
            RunStatus::Done => {}
            RunStatus::Stale => {
                out.stale.push(r.name.clone());
                continue;
            }
            _ => {
                out.missing.push(r.name.clone());
                continue;
            }
        }
        let f = load_finished(&m.result_dir(r))?;
        match f.summary.role {
            Role::Reference { twr } => {
                let lap = f.points.first().and_then(|p| p.lap);
                out.references
                    .entry(format!("{twr:.6}"))
                    .or_default()
                    .push(ReferenceRun {
                        name: r.name.clone(),
                        twr,
                        lap,
                    });
            }
            Role::Conditioned => {
                let key = format!(
                    "{} {}/{}",
                    f.summary.architecture, f.summary.hidden, f.summary.value_hidden
                );
                match out.variants.iter_mut().find(|v| v.key == key) {
                    Some(v) => v.runs.push(f),
                    None => out.variants.push(Variant { key, runs: vec![f] }),
                }
            }
        }
    }
    Ok(out)
}

/// The references' table (every seed per TWR; the fastest completed one is the reference),
/// and the `(twr, best lap)` list it gives.
fn reference_table(references: &BTreeMap<String, Vec<ReferenceRun>>) -> (String, Vec<(f64, f64)>) {
    let mut md = String::new();
    let mut refs = Vec::new();
    if references.is_empty() {
        return (md, refs);
    }
    md.push_str("Fixed-TWR references (lap time [s] per seed; the best is the reference):\n\n");
    md.push_str("| TWR | best [s] | runs |\n|---|---|---|\n");
    let mut rows: Vec<&Vec<ReferenceRun>> = references.values().collect();
    rows.sort_by(|a, b| a[0].twr.total_cmp(&b[0].twr));
    for runs in rows {
        let twr = runs[0].twr;
        let best = runs.iter().filter_map(|r| r.lap).fold(f64::NAN, f64::min);
        if best.is_finite() {
            refs.push((twr, best));
        }
        let each: Vec<String> = runs
            .iter()
            .map(|r| match r.lap {
                Some(l) => format!("`{}` {l:.3}", r.name),
                None => format!("`{}` crash", r.name),
            })
            .collect();
        let best_cell = if best.is_finite() {
            format!("{best:.3}")
        } else {
            "none".into()
        };
        md.push_str(&format!(
            "| {twr:.2} | {best_cell} | {} |\n",
            each.join(", ")
        ));
    }
    md.push('\n');
    (md, refs)
}

/// One row of the conditioned runs' table, and the index of the variant's best run (fewest
/// failed points, then the lowest mean).
fn variant_row(m: &Manifest, study: &str, v: &Variant, refs: &[(f64, f64)]) -> (String, usize) {
    let scores: Vec<Score> = v.runs.iter().map(|f| score(f, refs)).collect();
    let best = (0..v.runs.len())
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
    let mu = racing::eval::mean(&means);
    let sd = if means.len() > 1 {
        (means.iter().map(|x| (x - mu).powi(2)).sum::<f64>() / (means.len() - 1) as f64).sqrt()
    } else {
        f64::NAN
    };
    let max_all = scores.iter().map(|s| s.max_pct).fold(f64::NAN, f64::max);
    let failed_all: Vec<String> = v
        .runs
        .iter()
        .zip(&scores)
        .filter(|(_, s)| !s.failed.is_empty())
        .map(|(f, s)| format!("s{}: {}", f.summary.seed, twr_list(&s.failed)))
        .collect();
    let b = &scores[best];
    let sd_cell = if sd.is_finite() {
        format!("{sd:.2}")
    } else {
        "-".into()
    };
    let failed_cell = if failed_all.is_empty() {
        "none".into()
    } else {
        failed_all.join("; ")
    };
    let results = m
        .results_dir
        .file_name()
        .map_or("results".into(), |s| s.to_string_lossy().to_string());
    let row = format!(
        "| {} | {} | {} | {} | {} | {} ({sd_cell}) | {} | {} of {} | {failed_cell} | `{results}/{study}/{}` |\n",
        v.key,
        v.runs.len(),
        pct(b.mean_pct),
        pct(b.max_pct),
        twr_list(&b.failed),
        pct(mu),
        pct(max_all),
        failed_all.len(),
        v.runs.len(),
        v.runs[best].summary.name
    );
    (row, best)
}

/// Builds the report (markdown) from the results folders alone, and writes one lap-time plot
/// per study into `<results_dir>/<study>/laptime_vs_twr.png`. Runs of the manifest that are
/// not done are listed as missing; results folders the manifest does not name are ignored.
pub fn report(m: &Manifest) -> Result<String> {
    let mut md = String::new();
    for study in &m.studies {
        let runs = study_runs(m, study)?;
        md.push_str(&format!("### Study `{study}`\n\n"));
        let (table, mut refs) = reference_table(&runs.references);
        md.push_str(&table);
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
        if !runs.variants.is_empty() {
            if refs.is_empty() {
                md.push_str(
                    "No finished reference: conditioned runs are listed without scores.\n\n",
                );
            }
            md.push_str(
                "Conditioned runs against the references (lap time relative to the best \
                 reference at each point; failed = crashed or timed out):\n\n\
                 | architecture (policy/value width) | seeds | best: mean | best: max | best: failed at TWR | mean over seeds (sd) | max over seeds | seeds failing a point | failed, all seeds | best run |\n\
                 |---|---|---|---|---|---|---|---|---|---|\n",
            );
            for v in &runs.variants {
                let (row, best) = variant_row(m, study, v, &refs);
                md.push_str(&row);
                series.push(Series {
                    name: format!("{} (best seed)", v.key),
                    points: v.runs[best]
                        .points
                        .iter()
                        .map(|p| (p.twr, p.lap.unwrap_or(f64::NAN)))
                        .collect(),
                });
            }
            md.push('\n');
        }
        if !runs.missing.is_empty() {
            md.push_str(&format!(
                "Not finished yet: {} of the manifest's {} runs of this study{}.\n\n",
                runs.missing.len(),
                m.runs.iter().filter(|r| &r.study == study).count(),
                name_list(&runs.missing)
            ));
        }
        if !runs.stale.is_empty() {
            md.push_str(&format!(
                "Stale, not counted (trained with a config that is no longer the manifest's; \
                 `campaign run` says how it differs): {}{}.\n\n",
                runs.stale.len(),
                name_list(&runs.stale)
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
