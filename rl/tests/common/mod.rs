//! Shared helpers of the integration tests: the tiny deterministic point-mass env (batched,
//! [`PointEnv`], and one at a time, [`PointOne`]), small networks and configs, and readers of
//! what a run leaves behind.
#![allow(dead_code)]

pub mod batch;

use policies::mlp::{MlpPolicy, MlpValue};
use policies::Activation;
use policies::{ConditionedPolicy, ValueFunction};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use ucnc_rl::{
    EnvError, EnvSpec, PpoConfig, Step, TrainOptions, TrainSummary, Trainer, UpdateMetrics, VecEnv,
    CHECKPOINT_FILE,
};

use batch::{Batch, Buffers, Dynamics};

/// The point task's first state from `rng`: `(x, target)`.
fn point_start(rng: &mut ChaCha8Rng) -> (f32, f32) {
    let x = rng.gen_range(-1.0..1.0);
    let target = rng.gen_range(-0.5..0.5);
    (x, target)
}

/// One step of the point task with action `a` from `x` at step `t` (both advanced): `x`
/// moves by `0.2 clip(a)`, reward `-(x - target)^2`, terminated when `|x| > 2`, truncated after
/// 20 steps.
fn point_step(x: &mut f32, t: &mut u32, target: f32, a: f32) -> Step {
    *x += 0.2 * a.clamp(-1.0, 1.0);
    *t += 1;
    let d = *x - target;
    let terminated = x.abs() > 2.0;
    Step {
        reward: -d * d,
        terminated,
        truncated: !terminated && *t >= 20,
    }
}

/// `n` 1-D point masses on one random stream: obs `(x, t / 20)`, cond `(target)`, the steps
/// of [`point_step`], same-step autoreset.
#[derive(Serialize, Deserialize)]
pub struct Point {
    n: usize,
    rng: ChaCha8Rng,
    x: Vec<f32>,
    t: Vec<u32>,
    target: Vec<f32>,
}

/// [`Point`] as a [`ucnc_rl::VecEnv`] (its state saves and loads).
pub type PointEnv = Batch<Point>;

impl PointEnv {
    /// `n` point masses, reset with seed 0.
    pub fn new(n: usize) -> Self {
        let mut e = Batch::around(Point {
            n,
            rng: ChaCha8Rng::seed_from_u64(0),
            x: vec![0.0; n],
            t: vec![0; n],
            target: vec![0.0; n],
        });
        e.reset(0);
        e
    }
}

impl Point {
    fn reset_one(&mut self, i: usize) {
        (self.x[i], self.target[i]) = point_start(&mut self.rng);
        self.t[i] = 0;
    }
    fn write_obs(&self, i: usize, out: &mut Buffers) {
        out.obs[2 * i] = self.x[i];
        out.obs[2 * i + 1] = self.t[i] as f32 / 20.0;
        out.cond[i] = self.target[i];
    }
}

impl Dynamics for Point {
    fn spec(&self) -> EnvSpec {
        EnvSpec {
            num_envs: self.n,
            obs_dim: 2,
            action_dim: 1,
            cond_dim: 1,
        }
    }
    fn reset(&mut self, seed: u64, out: &mut Buffers) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        for i in 0..self.n {
            self.reset_one(i);
            self.write_obs(i, out);
        }
    }
    fn step(&mut self, actions: &[f32], out: &mut Buffers) -> Result<(), EnvError> {
        EnvError::check_len("actions", self.n, actions.len())?;
        for (i, &a) in actions.iter().enumerate() {
            let s = point_step(&mut self.x[i], &mut self.t[i], self.target[i], a);
            out.rew[i] = s.reward;
            out.term[i] = s.terminated;
            out.trunc[i] = s.truncated;
            if s.terminated || s.truncated {
                self.write_obs(i, out);
                out.fobs[2 * i..2 * i + 2].copy_from_slice(&out.obs[2 * i..2 * i + 2]);
                out.fcond[i] = out.cond[i];
                self.reset_one(i);
            }
            self.write_obs(i, out);
        }
        Ok(())
    }
}

/// The values of named variables (`named_vars()` of a policy or value network), one flat
/// vector per tensor, in the given order.
pub fn var_values(vars: Vec<(String, candle_core::Var)>) -> Vec<Vec<f32>> {
    vars.into_iter()
        .map(|(_, v)| {
            v.as_tensor()
                .flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .expect("an f32 variable")
        })
        .collect()
}

/// Every weight of a policy and a value network, one flat vector per tensor (policy first).
pub fn weights<P: ConditionedPolicy, V: ValueFunction>(p: &P, v: &V) -> Vec<Vec<f32>> {
    let mut vars = p.named_vars();
    vars.extend(v.named_vars());
    var_values(vars)
}

/// A tanh MLP policy and value network for [`PointEnv`] with one hidden layer of `hidden`,
/// seeded `seed` and `seed + 1`.
pub fn mlp_nets(hidden: usize, seed: u64) -> (MlpPolicy, MlpValue) {
    (
        MlpPolicy::new(2, 1, 1, &[hidden], Activation::Tanh, 0.0, seed).expect("policy"),
        MlpValue::new(2, 1, &[hidden], Activation::Tanh, seed + 1).expect("value"),
    )
}

/// PPO with short rollouts (16 steps, 2 epochs of 4 minibatches) and a fast rate.
pub fn short_ppo() -> PpoConfig {
    PpoConfig {
        n_steps: 16,
        n_epochs: 2,
        num_minibatches: 4,
        learning_rate: 3e-3,
        ..Default::default()
    }
}

/// The lines of a metrics file ([`ucnc_rl::TrainOptions::metrics_path`]).
pub fn read_metrics(path: &std::path::Path) -> Vec<UpdateMetrics> {
    std::fs::read_to_string(path)
        .expect("the metrics file")
        .lines()
        .map(|l| serde_json::from_str(l).expect("a metrics line"))
        .collect()
}

/// Options writing the checkpoint into `dir` every `every` updates (0: only at the end of
/// the call), and stopping after `max_updates` updates of the call where given.
pub fn checkpoints(dir: &std::path::Path, every: u64, max_updates: Option<u64>) -> TrainOptions {
    TrainOptions {
        checkpoint_dir: Some(dir.to_path_buf()),
        checkpoint_every: every,
        max_updates,
        ..Default::default()
    }
}

/// Trains `t` on `env` to `total` steps with a metrics file, and returns its lines.
pub fn train_logged<P: ConditionedPolicy, V: ValueFunction, E: VecEnv>(
    t: &mut Trainer<P, V>,
    env: &mut E,
    total: u64,
) -> Vec<UpdateMetrics> {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("metrics.jsonl");
    let opts = TrainOptions {
        metrics_path: Some(log.clone()),
        ..Default::default()
    };
    t.train(env, total, &opts).unwrap();
    read_metrics(&log)
}

/// A run of [`resume_equals_uninterrupted`]: trained to `total` steps on 4 [`PointEnv`]s
/// from networks seeded `net_seeds.0`, stopped after `stop` updates and resumed into networks
/// seeded `net_seeds.1`.
pub struct ResumeCase<'a> {
    pub net_seeds: (u64, u64),
    pub trainer_seed: u64,
    pub total: u64,
    pub stop: u64,
    /// The resumed run writes a checkpoint every this many updates into the folder it was
    /// resumed from; `None`: it writes none.
    pub checkpoint_every: Option<u64>,
    /// Names the case in the assertions' messages.
    pub label: &'a str,
}

/// Trains `case` uninterrupted and again stopped after `case.stop` updates (the checkpoint
/// written at the end of that call), then resumed in a fresh env object into differently
/// seeded networks and trained on, and checks that the two runs end equal: update and step
/// counts, every weight, the observation statistics and the envs. Returns the uninterrupted
/// trainer, its summary and the resumed trainer.
pub fn resume_equals_uninterrupted<P: ConditionedPolicy, V: ValueFunction>(
    cfg: &PpoConfig,
    nets: impl Fn(u64) -> (P, V),
    case: ResumeCase<'_>,
) -> (Trainer<P, V>, TrainSummary, Trainer<P, V>) {
    let label = case.label;
    let (mut env, mut env2, mut env3) = (PointEnv::new(4), PointEnv::new(4), PointEnv::new(4));
    let (p, v) = nets(case.net_seeds.0);
    let mut full = Trainer::new(cfg.clone(), p, v, env.spec(), case.trainer_seed).unwrap();
    let summary = full
        .train(&mut env, case.total, &TrainOptions::default())
        .unwrap();

    let dir = tempfile::tempdir().unwrap();
    let (p, v) = nets(case.net_seeds.0);
    let mut first = Trainer::new(cfg.clone(), p, v, env2.spec(), case.trainer_seed).unwrap();
    let opts = checkpoints(dir.path(), 0, Some(case.stop));
    first.train(&mut env2, case.total, &opts).unwrap();
    assert_eq!(first.updates(), case.stop, "{label}");
    drop(first);

    let (p, v) = nets(case.net_seeds.1);
    let path = dir.path().join(CHECKPOINT_FILE);
    let mut resumed = Trainer::resume(&path, p, v, env3.spec()).unwrap();
    assert_eq!(resumed.updates(), case.stop, "{label}");
    let opts = match case.checkpoint_every {
        Some(every) => checkpoints(dir.path(), every, None),
        None => TrainOptions::default(),
    };
    resumed.train(&mut env3, case.total, &opts).unwrap();
    assert_eq!(resumed.updates(), full.updates(), "{label}");
    assert_eq!(resumed.global_step(), full.global_step(), "{label}");
    assert_eq!(
        weights(resumed.policy(), resumed.value()),
        weights(full.policy(), full.value()),
        "{label}"
    );
    assert_eq!(resumed.obs_normalizer(), full.obs_normalizer(), "{label}");
    assert_eq!(env3.observations(), env.observations(), "{label}");
    (full, summary, resumed)
}

/// The point task as a single [`ucnc_rl::Env`] that owns its random stream, so that a
/// [`ucnc_rl::VecEnvAdapter`] of them can be split into parts (`VecEnv::split_mut`).
pub struct PointOne {
    rng: ChaCha8Rng,
    x: f32,
    t: u32,
    target: f32,
}

impl PointOne {
    pub fn new() -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(0),
            x: 0.0,
            t: 0,
            target: 0.0,
        }
    }

    /// `n` of them batched.
    pub fn batch(n: usize) -> ucnc_rl::VecEnvAdapter<PointOne> {
        ucnc_rl::VecEnvAdapter::new((0..n).map(|_| PointOne::new()).collect()).unwrap()
    }
}

impl ucnc_rl::Env for PointOne {
    fn obs_dim(&self) -> usize {
        2
    }
    fn action_dim(&self) -> usize {
        1
    }
    fn cond_dim(&self) -> usize {
        1
    }
    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        (self.x, self.target) = point_start(&mut self.rng);
        self.t = 0;
        obs.copy_from_slice(&[self.x, 0.0]);
    }
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        let step = point_step(&mut self.x, &mut self.t, self.target, action[0]);
        obs.copy_from_slice(&[self.x, self.t as f32 / 20.0]);
        Ok(step)
    }
    fn write_conditioning(&self, cond: &mut [f32]) {
        cond[0] = self.target;
    }
}

/// `f` run on a rayon pool of `threads` threads (for the thread-count determinism tests).
pub fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("a thread pool")
        .install(f)
}
