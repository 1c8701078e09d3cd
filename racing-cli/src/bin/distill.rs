//! Distil trained policies, each the teacher of its own part of the knob's range, into one
//! conditioned student by DAgger (`rl::distill`).
//!
//! ```sh
//! # the slow end from a policy trained there alone, the rest from the shipped default
//! # (RESULTS.md exp27: about 7 minutes on one thread)
//! cargo run --release -p ucnc-racing-cli --bin distill -- --student racing/assets/exp3 \
//!     --teacher results/distill/teacher-slow-exp26-s1@1.6,1.72 \
//!     --teacher racing/assets/exp3@1.72,4.5 \
//!     --edge-probability 0.6 --edge-width 0.05 --out runs/distilled
//! cargo run --release -p ucnc-racing-cli --bin eval -- --policy runs/distilled
//! ```
//! The defaults (20 iterations of 100 envs x 500 steps, 8 epochs at lr 1e-3, at most 600k
//! samples) are the settings of that run; 10 iterations of 4 epochs at 3e-4 crashed at TWR
//! 1.6.
//! The student starts from `--student`'s weights and observation normalizer and flies in its
//! `env.toml` (training randomization off unless `--randomization-from` names the env.toml whose
//! randomization to fly under), with the knob drawn per episode as that file says unless
//! `--edge-probability` / `--twr-sample-range` say otherwise. After each iteration
//! `policy.safetensors` is written (atomically) to `--out`, beside a copy of the student's
//! `env.toml`, `distill.toml` (the settings and teachers) and `metrics.jsonl` (one line per
//! iteration).

use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Parser;
use mimalloc::MiMalloc;
use quadsim::RaceVecEnv;
use racing::distill::{load_teachers, TeacherSpec};
use racing::parse::parse_range;
use racing::run::LoadedPolicy;
use rl::{distill, DistillConfig, DistillIteration};
use serde::Serialize;

#[global_allocator]
static GLOBAL: MiMalloc = MiMalloc;

#[derive(Parser, Debug)]
#[command(about = "Distil teacher policies, one per part of the knob's range, into one conditioned policy (DAgger)", long_about = None)]
struct Args {
    /// The run folder (or policy file) the student starts from; its architecture, normalizer
    /// and env.toml are kept.
    #[arg(long)]
    student: PathBuf,
    /// A teacher and the interval of the first knob component (TWR) it answers:
    /// `PATH@LO,HI`. Repeat; the intervals must tile the range the episodes draw from.
    #[arg(long, required = true)]
    teacher: Vec<TeacherSpec>,
    /// Output folder (refused if it holds a policy.safetensors already, unless --overwrite).
    #[arg(long)]
    out: PathBuf,
    /// Replace the policy in --out.
    #[arg(long)]
    overwrite: bool,
    /// DAgger iterations.
    #[arg(long, default_value_t = 20)]
    iterations: usize,
    /// Vector-env steps per iteration.
    #[arg(long, default_value_t = 500)]
    steps: usize,
    /// Parallel envs.
    #[arg(long, default_value_t = 100)]
    envs: usize,
    /// Passes over the aggregated data per iteration.
    #[arg(long, default_value_t = 8)]
    epochs: usize,
    /// Rows per AdamW step.
    #[arg(long, default_value_t = 5000)]
    minibatch: usize,
    /// AdamW learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Probability that the teacher acts in iteration 0, multiplied by --teacher-decay each
    /// iteration after.
    #[arg(long, default_value_t = 1.0)]
    teacher_probability: f64,
    /// Factor on that probability per iteration.
    #[arg(long, default_value_t = 0.5)]
    teacher_decay: f64,
    /// Standard deviation of the noise added to the acting action (action units).
    #[arg(long, default_value_t = 0.0)]
    exploration_std: f32,
    /// Most samples kept over iterations.
    #[arg(long, default_value_t = 600_000)]
    max_samples: usize,
    /// Share of episodes whose knob comes from the two ends of the range (conditioning
    /// `edge_probability`; default: the student's env.toml).
    #[arg(long)]
    edge_probability: Option<f64>,
    /// Width of each end band as a fraction of the range (`edge_width`).
    #[arg(long)]
    edge_width: Option<f64>,
    /// Draw the episodes' TWR from `lo,hi` only (`twr_sample_range`).
    #[arg(long)]
    twr_sample_range: Option<String>,
    /// Fly the episodes under the domain randomization (plant parameters, latency,
    /// observation noise) of this env.toml or run folder, instead of none: pass the student's
    /// own folder to keep what it was trained under. The teachers label the states of the
    /// randomized plants, so the student learns their answers where the model is wrong.
    #[arg(long)]
    randomization_from: Option<PathBuf>,
    /// Seed of the env, the teacher draws, the noise and the shuffles.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Ramp the handover between neighbouring teachers over this width of TWR around each
    /// boundary (`rl::KnobSwitch::with_blend`): the labels there blend both teachers' actions
    /// linearly, so they are continuous in the knob. Default 0: a step at each boundary.
    #[arg(long, default_value_t = 0.0)]
    blend_width: f32,
    /// Fly the teachers, joined as the student would be taught, as one policy at these TWR
    /// values (comma-separated) from the standing start, print lap time and crash per value,
    /// and exit without distilling: a check that the labels fly before a student learns them.
    #[arg(long)]
    probe: Option<String>,
}

/// What `distill.toml` records.
#[derive(Serialize)]
struct Record<'a> {
    student: String,
    teachers: Vec<String>,
    envs: usize,
    randomization_from: Option<String>,
    command: String,
    distill: &'a DistillConfig,
}

fn main() -> Result<()> {
    racing_cli::default_threads_to_all_cores();
    let a = Args::parse();
    if a.envs == 0 || a.envs > 100_000 {
        bail!("--envs must be in [1, 100000]");
    }
    let policy_path = a.out.join("policy.safetensors");
    if policy_path.exists() && !a.overwrite {
        bail!(
            "{} exists; choose another --out or pass --overwrite",
            policy_path.display()
        );
    }
    let mut student = LoadedPolicy::load(&a.student)
        .with_context(|| format!("loading the student {}", a.student.display()))?;
    let student_dir = if a.student.is_dir() {
        a.student.clone()
    } else {
        a.student.parent().map(PathBuf::from).unwrap_or_default()
    };
    let mut env_cfg = student.env.clone();
    if let Some(p) = a.edge_probability {
        env_cfg.conditioning.edge_probability = p;
    }
    if let Some(w) = a.edge_width {
        env_cfg.conditioning.edge_width = w;
    }
    if let Some(r) = &a.twr_sample_range {
        env_cfg.conditioning.twr_sample_range = Some(parse_range(r).map_err(anyhow::Error::msg)?);
    }
    if let Some(p) = &a.randomization_from {
        let file = if p.is_dir() {
            p.join("env.toml")
        } else {
            p.clone()
        };
        let source = quadsim::EnvConfig::from_toml_file(&file).with_context(|| {
            format!(
                "--randomization-from: reading the randomization of {}",
                file.display()
            )
        })?;
        if !source.randomization.is_active() {
            bail!(
                "--randomization-from: {} randomizes nothing (its [randomization] table is empty or \
                 its probability is 0)",
                file.display()
            );
        }
        env_cfg.randomization = source.randomization;
    }
    env_cfg
        .validate()
        .context("the student's env with the sampling and randomization flags")?;
    let cfg = DistillConfig {
        iterations: a.iterations,
        steps_per_iteration: a.steps,
        epochs: a.epochs,
        minibatch_size: a.minibatch,
        learning_rate: a.lr,
        teacher_probability: a.teacher_probability,
        teacher_decay: a.teacher_decay,
        exploration_std: a.exploration_std,
        max_samples: a.max_samples,
        action_bounds: Some([-1.0, 1.0]),
        seed: a.seed,
        ..Default::default()
    };
    cfg.validate()?;
    use policies::ConditionedPolicy;
    let (obs_dim, action_dim) = (student.policy.obs_dim(), student.policy.action_dim());
    let teacher = load_teachers(
        &a.teacher,
        &env_cfg,
        env_cfg.conditioning.twr_draw_range(),
        obs_dim,
        action_dim,
    )?;
    let mut teacher = teacher.with_blend(a.blend_width)?;
    if !student.sees_conditioning() {
        bail!("the student is a fixed policy: it reads no knob, so there is nothing to switch");
    }
    if let Some(values) = &a.probe {
        let values = racing::parse::parse_list(values).map_err(anyhow::Error::msg)?;
        return probe(&mut teacher, &student.env, &values);
    }
    let draw = env_cfg.conditioning.twr_draw_range();
    let mut env = RaceVecEnv::new(env_cfg, a.envs)?;

    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let (env_src, env_dst) = (student_dir.join("env.toml"), a.out.join("env.toml"));
    // Distilling into the student's own folder (with --overwrite) keeps its env.toml: a copy
    // onto itself would truncate it.
    let same = matches!(
        (env_src.canonicalize(), env_dst.canonicalize()),
        (Ok(x), Ok(y)) if x == y
    );
    if !same {
        std::fs::copy(&env_src, &env_dst)
            .with_context(|| format!("copying {}", env_src.display()))?;
    }
    let record = Record {
        student: a.student.display().to_string(),
        teachers: a
            .teacher
            .iter()
            .map(|t| format!("{}@{},{}", t.path.display(), t.lo, t.hi))
            .collect(),
        envs: a.envs,
        randomization_from: a
            .randomization_from
            .as_ref()
            .map(|p| p.display().to_string()),
        command: std::env::args().collect::<Vec<_>>().join(" "),
        distill: &cfg,
    };
    policies::io::write_atomic(
        a.out.join("distill.toml"),
        toml::to_string(&record)?.as_bytes(),
    )?;
    let metrics_path = a.out.join("metrics.jsonl");
    let mut metrics = std::fs::File::create(&metrics_path)
        .with_context(|| format!("creating {}", metrics_path.display()))?;
    println!(
        "distilling {} teachers into {} (TWR drawn from [{}, {}], {} envs x {} steps per iteration, {} iterations) -> {}",
        a.teacher.len(),
        a.student.display(),
        draw[0],
        draw[1],
        a.envs,
        a.steps,
        a.iterations,
        a.out.display()
    );
    println!("iter   beta  samples  loss on new   train loss  episodes  crashed  mean return");
    let started = std::time::Instant::now();
    distill(
        &mut env,
        &mut student.policy,
        &mut teacher,
        &cfg,
        |r: &DistillIteration, p| {
            p.save(&policy_path)?;
            let line = serde_json::to_string(r)?;
            writeln!(metrics, "{line}").map_err(|e| rl::RlError::Io {
                path: metrics_path.clone(),
                source: e,
            })?;
            println!(
                "{:>4} {:>6.3} {:>8} {:>12.3e} {:>12.3e} {:>9} {:>7.1}% {:>12.2}   ({:.0} s)",
                r.iteration + 1,
                r.beta,
                r.samples,
                r.loss_on_new,
                r.train_loss,
                r.episodes,
                100.0 * r.terminated_share,
                r.mean_episode_return,
                started.elapsed().as_secs_f64()
            );
            Ok(())
        },
    )?;
    println!(
        "done in {:.0} s: {} (evaluate with `eval --policy {}`)",
        started.elapsed().as_secs_f64(),
        policy_path.display(),
        a.out.display()
    );
    Ok(())
}

/// Flies the joined teachers as one deterministic policy (actions clipped to `[-1, 1]`, as the
/// env clips them) at each TWR of `values` and prints what each flight did.
fn probe(teacher: &mut dyn rl::Teacher, env: &quadsim::EnvConfig, values: &[f64]) -> Result<()> {
    use racing::eval::{eval_point, FlightSettings};
    let settings = FlightSettings::default();
    println!("     twr    laps   lap [s]  crash");
    let mut failed = 0;
    for &v in values {
        let mut actor = |o: &[f32], c: &[f32], out: &mut [f32]| {
            if teacher.act_batch(o, c, out).is_err() {
                out.fill(f32::NAN);
            }
            for x in out.iter_mut() {
                *x = x.clamp(-1.0, 1.0);
            }
        };
        let f = eval_point(env, &[v as f32], &mut actor, &settings)?;
        failed += (f.crashed || f.timed_out) as usize;
        println!(
            "{:>8.3} {:>7} {:>9.3}  {}",
            v,
            f.lap_times.len(),
            f.mean_lap_time,
            f.crash
                .as_deref()
                .unwrap_or(if f.timed_out { "timeout" } else { "-" })
        );
    }
    println!("{failed} of {} values failed", values.len());
    Ok(())
}
