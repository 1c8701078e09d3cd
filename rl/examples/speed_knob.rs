//! PPO on a small non-drone task whose knob is a target speed: a 1-D cart.
//!
//! The cart (point mass with linear drag) moves along a line:
//! `v' = v + dt (2 a - 0.5 v)`, `a` in `[-1, 1]` (so at most 2 m/s^2), `dt = 0.05` s.
//! The knob is the target speed `s` in `[0.5, 2.0]` m/s, drawn per episode (uniform); the
//! reward is `-(v' - s)^2 - 0.01 a^2`; an episode is 100 steps (5 s, then truncated) from a
//! random speed in `[-0.5, 0.5]` m/s. The observation is the speed alone, so the policy can
//! only hold the right speed by reading the knob: it is a `film*-c` policy of `ucnc-policies`
//! conditioned on the raw target speed.
//!
//! The task is written as one [`Env`]; [`VecEnvAdapter`] batches 16 of them (autoreset,
//! final observations, episode statistics). After training, the deployed policy
//! ([`policies::DeployPolicy::act_batch`]) drives three carts with the knob at 0.5, 1.25 and
//! 2.0 m/s; the last line prints the mean speed each achieves over its last 2.5 s.
//!
//! `cargo run --release -p ucnc-rl --example speed_knob`

use policies::{
    Architecture, CondRange, ConditioningSpec, DeployPolicy, ForwardBackend, Policy, PolicyConfig,
    ValueConfig, ValueNet,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ucnc_rl::{Env, EnvError, PpoConfig, Step, TrainOptions, Trainer, VecEnvAdapter};

/// Control period (s).
const DT: f32 = 0.05;
/// Steps per episode (5 s).
const EPISODE_STEPS: u32 = 100;
/// The knob's range: target speed (m/s).
const TARGET: CondRange = CondRange::new(0.5, 2.0);

/// `v' = v + dt (2 a - 0.5 v)` (m/s).
fn cart_speed(v: f32, a: f32) -> f32 {
    v + DT * (2.0 * a.clamp(-1.0, 1.0) - 0.5 * v)
}

/// One cart; its target speed is the conditioning.
struct Cart {
    rng: ChaCha8Rng,
    v: f32,
    t: u32,
    target: f32,
}

impl Cart {
    fn new() -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(0),
            v: 0.0,
            t: 0,
            target: TARGET.lo,
        }
    }
}

impl Env for Cart {
    fn obs_dim(&self) -> usize {
        1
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
        self.v = self.rng.gen_range(-0.5..0.5);
        self.target = self.rng.gen_range(TARGET.lo..TARGET.hi);
        self.t = 0;
        obs[0] = self.v;
    }
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        let a = if action[0].is_nan() { 0.0 } else { action[0] };
        self.v = cart_speed(self.v, a);
        self.t += 1;
        obs[0] = self.v;
        let err = self.v - self.target;
        Ok(Step {
            reward: -err * err - 0.01 * a.clamp(-1.0, 1.0).powi(2),
            terminated: false,
            truncated: self.t >= EPISODE_STEPS,
        })
    }
    fn write_conditioning(&self, cond: &mut [f32]) {
        cond[0] = self.target;
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let t0 = std::time::Instant::now();
    let mut env = VecEnvAdapter::new((0..16).map(|_| Cart::new()).collect())?;
    let knob = ConditioningSpec::continuous(vec![TARGET]);
    let pcfg = PolicyConfig::new(Architecture::FilmStarC, 1, 1, knob).with_hidden(32);
    let vcfg = ValueConfig::for_policy(&pcfg).with_hidden(64);
    let mut policy = Policy::new(&pcfg, 1)?;
    let mut value = ValueNet::new(&vcfg, 2)?;
    policy.set_forward_backend(ForwardBackend::Fused);
    value.set_forward_backend(ForwardBackend::Fused);
    // PpoConfig::default() (the common CleanRL / SB3 defaults) with a rollout sized for 16
    // envs and a faster rate for this small task.
    let ppo = PpoConfig {
        n_steps: 128,
        num_minibatches: 8,
        learning_rate: 1e-3,
        ..PpoConfig::default()
    };
    let spec = ucnc_rl::VecEnv::spec(&env);
    let mut trainer = Trainer::new(ppo, policy, value, spec, 0)?;
    let summary = trainer.train(&mut env, 300_000, &TrainOptions::default())?;
    if let Some(m) = &summary.last {
        println!(
            "trained {} updates ({} steps) in {:.1} s",
            summary.updates, m.global_step, summary.wall_s
        );
    }

    // Deploy and turn the knob: three carts from rest, knob at the low, middle, high target.
    let mut deploy = DeployPolicy::from_policy(trainer.policy())?;
    let knobs = [TARGET.lo, 0.5 * (TARGET.lo + TARGET.hi), TARGET.hi];
    let mut v = [0f32; 3];
    let mut sum = [0f32; 3];
    let mut a = [0f32; 3];
    for t in 0..EPISODE_STEPS {
        deploy.act_batch(&v, &knobs, &mut a)?;
        for i in 0..3 {
            v[i] = cart_speed(v[i], a[i]);
            if t >= EPISODE_STEPS / 2 {
                sum[i] += v[i];
            }
        }
    }
    let mean = sum.map(|s| s / (EPISODE_STEPS / 2) as f32);
    println!("total {:.1} s", t0.elapsed().as_secs_f64());
    println!(
        "knob effect: target speed {:.2} / {:.2} / {:.2} m/s -> achieved mean speed {:.2} / {:.2} / {:.2} m/s",
        knobs[0], knobs[1], knobs[2], mean[0], mean[1], mean[2]
    );
    Ok(())
}
