//! Training a conditioned racing policy: one TOML-serializable [`TrainConfig`] joining the
//! simulator's [`EnvConfig`](quadsim::EnvConfig), the learner's [`PpoConfig`](rl::PpoConfig) and the network's architecture, and
//! [`run_training`], which trains (or resumes) into a run folder:
//!
//! | file | what |
//! |---|---|
//! | `train.toml` | the full config of the run (written first, checked on resume) |
//! | `env.toml` | the environment config, read by `eval` / `fly` to rebuild the observation |
//! | `metrics.jsonl` | one line of `rl::UpdateMetrics` per PPO update |
//! | `checkpoint.safetensors` | full learner state, written atomically every `checkpoint_every` updates |
//! | `policy.safetensors` | the trained policy (weights, normalizer, config), written at the end: the last update's, or with `[eval]` the best one evaluated ([`select`]) |
//! | `policy-last.safetensors`, `policy-best.safetensors`, `evals.jsonl` | with `[eval]` only: see [`select`] |
//! | `.lock` | the pid of the trainer working in the folder; held locked while it runs ([`crate::lock`]) |
//!
//! Every file is written atomically ([`policies::write_atomic`]); the temporaries a killed
//! trainer leaves are removed when the next one takes the folder's lock. A relative track file is
//! stored as an absolute path, so `eval` and `--resume` work from any folder. On resume only
//! [`RESUMABLE_FIELDS`] may change; any other difference between the run's config (as recorded
//! in its checkpoint) and the one given is refused, naming the fields.
//!
//! One job per file: `config.rs` (the config, its TOML and validation), `run_folder.rs` (what a
//! run folder may hold, its files beside the checkpoint, resume checks), `run.rs` (the training
//! call), `select.rs` (evaluation during training), `export.rs` (a policy out of a checkpoint); this file joins them.

mod config;
mod export;
pub mod kickstart;
mod run;
mod run_folder;
mod sections;
pub mod select;

pub use config::{
    config_diff, default_training_env, TrainConfig, INIT_POLICY_OBS_COUNT, MAX_NUM_ENVS,
    RESUMABLE_FIELDS,
};
pub use export::export_checkpoint_policy;
pub use run::{make_env, run_training, RunResult};
pub use run_folder::{trim_metrics, RunOptions};
