//! PPO on Pendulum: the learner's reference task.
//!
//! A faithful re-implementation of Gymnasium's `Pendulum-v1` (gymnasium/envs/classic_control/
//! pendulum.py, v1.0) as a [`VecEnv`]:
//! - state `(theta, theta_dot)`, `theta = 0` upright; observation `(cos theta, sin theta, theta_dot)`;
//! - torque `u = 2 clip(a, -1, 1)` N m (the policy acts in `[-1, 1]`; Gymnasium's action space is
//!   `[-2, 2]`), `g = 10`, `m = 1`, `l = 1`, `dt = 0.05` s, `max_speed = 8` rad/s;
//! - dynamics (semi-implicit Euler): `theta_dot' = clip(theta_dot + (3 g / (2 l) sin theta +
//!   3 / (m l^2) u) dt, -8, 8)`, `theta' = theta + theta_dot' dt`;
//! - reward `-(normalize(theta)^2 + 0.1 theta_dot^2 + 0.001 u^2)` with `normalize` into `[-pi, pi)`,
//!   computed on the state before the step;
//! - never terminates; 200-step time limit = truncation (`TimeLimit` wrapper);
//! - reset: `theta ~ U(-pi, pi)`, `theta_dot ~ U(-1, 1)`.
//!
//! Usage: `cargo run --release -p ucnc-rl --example pendulum -- --steps 200000 --seed 0`.
//! The last line printed is the mean deterministic evaluation return over 10 episodes.

use std::f64::consts::PI;
use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use policies::mlp::{MlpPolicy, MlpValue};
use policies::Activation;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use ucnc_rl::{evaluate, EnvError, EnvSpec, LrSchedule, PpoConfig, TrainOptions, Trainer, VecEnv};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Gymnasium Pendulum-v1 constants.
const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f64 = 2.0;
const DT: f64 = 0.05;
const G: f64 = 10.0;
const M: f64 = 1.0;
const L: f64 = 1.0;
const TIME_LIMIT: u32 = 200;

/// A batch of Pendulum-v1 environments with same-step autoreset.
#[derive(Clone, Serialize, Deserialize)]
pub struct PendulumVec {
    n: usize,
    rng: ChaCha8Rng,
    theta: Vec<f64>,
    theta_dot: Vec<f64>,
    t: Vec<u32>,
    obs: Vec<f32>,
    rew: Vec<f32>,
    term: Vec<bool>,
    trunc: Vec<bool>,
    fobs: Vec<f32>,
    #[serde(skip)]
    empty: Vec<f32>,
}

fn angle_normalize(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

impl PendulumVec {
    /// `n` pendulums, reset with seed 0.
    pub fn new(n: usize) -> Self {
        let mut e = Self {
            n,
            rng: ChaCha8Rng::seed_from_u64(0),
            theta: vec![0.0; n],
            theta_dot: vec![0.0; n],
            t: vec![0; n],
            obs: vec![0.0; 3 * n],
            rew: vec![0.0; n],
            term: vec![false; n],
            trunc: vec![false; n],
            fobs: vec![0.0; 3 * n],
            empty: Vec::new(),
        };
        e.reset(0);
        e
    }

    fn reset_one(&mut self, i: usize) {
        self.theta[i] = self.rng.gen_range(-PI..PI);
        self.theta_dot[i] = self.rng.gen_range(-1.0..1.0);
        self.t[i] = 0;
    }

    fn write_obs(&mut self, i: usize, out_final: bool) {
        let o = [
            self.theta[i].cos() as f32,
            self.theta[i].sin() as f32,
            self.theta_dot[i] as f32,
        ];
        let dst = if out_final {
            &mut self.fobs
        } else {
            &mut self.obs
        };
        dst[3 * i..3 * i + 3].copy_from_slice(&o);
    }
}

impl VecEnv for PendulumVec {
    fn spec(&self) -> EnvSpec {
        EnvSpec {
            num_envs: self.n,
            obs_dim: 3,
            action_dim: 1,
            cond_dim: 0,
        }
    }
    fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        for i in 0..self.n {
            self.reset_one(i);
            self.write_obs(i, false);
        }
    }
    #[allow(clippy::needless_range_loop)]
    fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        EnvError::check_len("actions", self.n, actions.len())?;
        for i in 0..self.n {
            let u = (actions[i] as f64).clamp(-1.0, 1.0) * MAX_TORQUE;
            let (th, thdot) = (self.theta[i], self.theta_dot[i]);
            let cost = angle_normalize(th).powi(2) + 0.1 * thdot * thdot + 0.001 * u * u;
            let new_thdot = (thdot + (3.0 * G / (2.0 * L) * th.sin() + 3.0 / (M * L * L) * u) * DT)
                .clamp(-MAX_SPEED, MAX_SPEED);
            self.theta[i] = th + new_thdot * DT;
            self.theta_dot[i] = new_thdot;
            self.t[i] += 1;
            self.rew[i] = -cost as f32;
            self.term[i] = false;
            self.trunc[i] = self.t[i] >= TIME_LIMIT;
            if self.trunc[i] {
                self.write_obs(i, true);
                self.reset_one(i);
            }
            self.write_obs(i, false);
        }
        Ok(())
    }
    fn observations(&self) -> &[f32] {
        &self.obs
    }
    fn conditioning(&self) -> &[f32] {
        &self.empty
    }
    fn rewards(&self) -> &[f32] {
        &self.rew
    }
    fn terminated(&self) -> &[bool] {
        &self.term
    }
    fn truncated(&self) -> &[bool] {
        &self.trunc
    }
    fn final_observations(&self) -> &[f32] {
        &self.fobs
    }
    fn final_conditioning(&self) -> &[f32] {
        &self.empty
    }
    fn save_state(&self) -> Option<Vec<u8>> {
        serde_json::to_vec(self).ok()
    }
    fn load_state(&mut self, state: &[u8]) -> Result<(), EnvError> {
        *self = serde_json::from_slice(state).map_err(|e| EnvError::State(e.to_string()))?;
        Ok(())
    }
}

/// PPO on Gymnasium Pendulum-v1 (re-implemented).
#[derive(Parser, Debug)]
struct Args {
    /// Total environment steps.
    #[arg(long, default_value_t = 200_000)]
    steps: u64,
    /// Seed of the run (network init, env resets, action noise, shuffles).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Parallel envs.
    #[arg(long, default_value_t = 4)]
    envs: usize,
    /// Optional JSON file with a PpoConfig replacing the built-in Pendulum settings.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Metrics JSONL output.
    #[arg(long)]
    metrics: Option<PathBuf>,
    /// Checkpoint folder.
    #[arg(long)]
    checkpoint_dir: Option<PathBuf>,
    /// Checkpoint every N updates.
    #[arg(long, default_value_t = 10)]
    checkpoint_every: u64,
    /// Resume from the checkpoint in --checkpoint-dir.
    #[arg(long)]
    resume: bool,
    /// Hidden width of policy and value (two layers).
    #[arg(long, default_value_t = 64)]
    width: usize,
    /// Initial log std of the policy.
    #[arg(long, default_value_t = 0.0)]
    log_std_init: f32,
    /// Show the progress bar.
    #[arg(long)]
    progress: bool,
    /// Network implementation: `flat` (policies::Policy `fixed` + policies::ValueNet,
    /// LeakyReLU(0.2), both on the fused backend: the learner's raw-buffer path), `policies`
    /// (the same networks with tanh, through candle's autograd) or `mlp` (`policies::mlp`, tanh).
    #[arg(long, default_value = "flat")]
    net: String,
}

/// Pendulum settings close to rl-baselines3-zoo's `Pendulum-v1` PPO (n_envs 4, n_steps 1024,
/// gamma 0.9, GAE 0.95, 10 epochs, lr 1e-3, clip 0.2, ent 0, normalized obs and rewards), but
/// without gSDE and with 16 minibatches of 256 instead of 64 of 64.
fn pendulum_config(envs: usize) -> PpoConfig {
    PpoConfig {
        n_steps: 4096 / envs,
        n_epochs: 10,
        num_minibatches: 16,
        gamma: 0.9,
        gae_lambda: 0.95,
        clip_range: 0.2,
        learning_rate: 1e-3,
        lr_schedule: LrSchedule::Constant,
        ent_coef: 0.0,
        max_grad_norm: 0.5,
        normalize_obs: true,
        scale_rewards: true,
        ..Default::default()
    }
}

fn main() -> anyhow::Result<()> {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let args = Args::parse();
    let cfg = match &args.config {
        Some(p) => serde_json::from_str(&std::fs::read_to_string(p)?)
            .with_context(|| format!("reading {}", p.display()))?,
        None => pendulum_config(args.envs),
    };
    let env = PendulumVec::new(args.envs);
    match args.net.as_str() {
        "mlp" => {
            let w = [args.width, args.width];
            let p_seed = args.seed.wrapping_mul(2).wrapping_add(1);
            let policy = MlpPolicy::new(3, 0, 1, &w, Activation::Tanh, args.log_std_init, p_seed)?;
            let value = MlpValue::new(3, 0, &w, Activation::Tanh, p_seed.wrapping_add(1))?;
            run(&args, cfg, env, policy, value)
        }
        "policies" | "flat" => {
            let flat = args.net == "flat";
            let activation = if flat {
                policies::Activation::LeakyRelu {
                    negative_slope: 0.2,
                }
            } else {
                policies::Activation::Tanh
            };
            let none = policies::ConditioningSpec::none();
            let pcfg = policies::PolicyConfig::new(policies::Architecture::Fixed, 3, 1, none)
                .with_hidden(args.width)
                .with_activation(activation)
                .with_log_std_init(args.log_std_init);
            let vcfg = policies::ValueConfig::new(3, vec![])
                .with_hidden(args.width)
                .with_activation(activation);
            let p_seed = args.seed.wrapping_mul(2).wrapping_add(1);
            let mut policy = policies::Policy::new(&pcfg, p_seed)?;
            let mut value = policies::ValueNet::new(&vcfg, p_seed.wrapping_add(1))?;
            // `--net flat` runs the fused backend (the default), `--net policies` the candle one
            let backend = if flat {
                policies::ForwardBackend::Fused
            } else {
                policies::ForwardBackend::Candle
            };
            policy.set_forward_backend(backend);
            value.set_forward_backend(backend);
            run(&args, cfg, env, policy, value)
        }
        other => anyhow::bail!("--net must be flat, policies or mlp, got {other}"),
    }
}

fn run<P: policies::ConditionedPolicy, V: policies::ValueFunction>(
    args: &Args,
    cfg: PpoConfig,
    mut env: PendulumVec,
    policy: P,
    value: V,
) -> anyhow::Result<()> {
    let spec = env.spec();
    let mut trainer = if args.resume {
        let dir = args
            .checkpoint_dir
            .as_ref()
            .context("--resume needs --checkpoint-dir")?;
        Trainer::resume(&dir.join(ucnc_rl::CHECKPOINT_FILE), policy, value, spec)?
    } else {
        Trainer::new(cfg, policy, value, spec, args.seed)?
    };
    let opts = TrainOptions {
        checkpoint_dir: args.checkpoint_dir.clone(),
        checkpoint_every: args.checkpoint_every,
        metrics_path: args.metrics.clone(),
        progress_bar: args.progress,
        ..Default::default()
    };
    let t0 = std::time::Instant::now();
    let summary = trainer.train(&mut env, args.steps, &opts)?;
    let wall = t0.elapsed().as_secs_f64();
    if let Some(m) = &summary.last {
        println!(
            "steps {} updates {} train return (last 100 ep) {:.1} wall {:.1} s",
            m.global_step,
            m.update,
            m.ep_return_mean.unwrap_or(f64::NAN),
            wall
        );
    }
    let mut eval_env = PendulumVec::new(10);
    let stats = evaluate(
        trainer.policy(),
        &mut eval_env,
        10,
        true,
        1_000_000 + args.seed,
    )?;
    println!(
        "eval returns {:?}",
        stats.returns.iter().map(|r| r.round()).collect::<Vec<_>>()
    );
    println!("{:.2}", stats.mean_return);
    Ok(())
}
