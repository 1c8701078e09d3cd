//! Training campaigns that outlive a working stretch: a manifest of runs, a command that trains
//! what is missing (resuming what is half done), evaluates each finished run into a small
//! committed folder, and a report that rebuilds every table and plot from those folders alone.
//!
//! # The manifest (TOML)
//!
//! A manifest at the repository's root (paths in it are relative to its folder):
//!
//! ```toml
//! runs_dir = "runs/campaign"            # where runs train (not committed)
//! results_dir = "results"               # where finished runs are kept (committed)
//! eval_points = 14                      # conditioned runs: this many TWR points over the range
//!
//! [[group]]
//! study = "splits-twr"                  # results/<study>/<name>/
//! name = "{arch}-s{seed}"               # {arch} ({arch} film*-c is written film-star-c), {seed}, {hidden}, {twr}
//! config = "racing/configs/splits-filmstar-twr.toml"   # the base TrainConfig
//! arch = ["film-c", "film*-c"]          # each list expands: the group is their product
//! seed = [1, 2, 3]
//! # hidden = [64, 128]  value_factor = 4  steps = 20000000  track = "square"
//!
//! [[group]]
//! study = "splits-twr"
//! name = "fixed-{twr}-s{seed}"
//! config = "racing/configs/splits-filmstar-twr.toml"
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

mod finalize;
mod manifest;
mod report;
mod status;

pub use finalize::{finalize, train_and_finalize};
pub use manifest::{arch_slug, steps_slug, Manifest, PlannedRun};
pub use report::{report, splice_report};
pub use status::{machine_line, Role, RunStatus, RunSummary, StaleRun, SUMMARY_FILE};
