//! Learner throughput of the `Trainer` itself: sample-epochs per second of PPO's optimization
//! phase (forward of policy and value, loss, backward, gradient clipping, AdamW, minibatch
//! gathering) for a film*-c policy and a value network at the racing recipe's sizes, on the
//! raw-buffer path and on candle's autograd, next to the f32 matmul GFLOP/s measured in the
//! same process. A sample-epoch is one sample through one epoch.
//!
//! `cargo bench -p ucnc-rl --bench learner -- [threads] [value width]` (no width: 256 on both
//! paths and 512 on the raw-buffer path; the raw-buffer path in `f32` and, where the CPU has
//! AMX-BF16, with `bf16` products: `PpoConfig::matmul`; on the raw-buffer path the kernels'
//! elementwise passes at the CPU's widest vectors and at the baseline width, `policies::simd`,
//! taking turns update by update)
//! (`RAYON_NUM_THREADS` is set from `threads`, default: every core, before the first matmul.)

use std::time::Instant;

use candle_core::{Device, Tensor};
use policies::fused::Matmul;
use policies::simd::VectorLevel;
use policies::{ConditionedPolicy, ForwardBackend, ValueFunction};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ucnc_rl::{EnvSpec, PpoConfig, TrainOptions, Trainer, VecEnv};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// The racing task's observation, conditioning and action widths.
const OBS: usize = 46;
const COND: usize = 1;
const ACT: usize = 4;
/// The racing recipe's rollout: 100 envs x 250 steps, 5 minibatches of 5000.
const ENVS: usize = 100;
const N_STEPS: usize = 250;
const MINIBATCHES: usize = 5;

/// Cheap env producing pseudo-random observations (the bench measures the learner, not an env).
struct NoiseEnv {
    n: usize,
    rng: ChaCha8Rng,
    obs: Vec<f32>,
    cond: Vec<f32>,
    rew: Vec<f32>,
    flags: Vec<bool>,
    trunc: Vec<bool>,
    t: u32,
}

impl NoiseEnv {
    fn new(n: usize) -> Self {
        Self {
            n,
            rng: ChaCha8Rng::seed_from_u64(0),
            obs: vec![0.0; n * OBS],
            cond: vec![2.0; n * COND],
            rew: vec![0.0; n],
            flags: vec![false; n],
            trunc: vec![false; n],
            t: 0,
        }
    }
}

impl VecEnv for NoiseEnv {
    fn spec(&self) -> EnvSpec {
        EnvSpec {
            num_envs: self.n,
            obs_dim: OBS,
            action_dim: ACT,
            cond_dim: COND,
        }
    }
    fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }
    fn step(&mut self, actions: &[f32]) -> Result<(), ucnc_rl::EnvError> {
        for x in self.obs.iter_mut() {
            *x = self.rng.gen_range(-1.0..1.0);
        }
        for (i, r) in self.rew.iter_mut().enumerate() {
            *r = -actions[i * ACT].abs();
        }
        self.t += 1;
        let end = self.t.is_multiple_of(250);
        self.trunc.iter_mut().for_each(|x| *x = end);
        Ok(())
    }
    fn observations(&self) -> &[f32] {
        &self.obs
    }
    fn conditioning(&self) -> &[f32] {
        &self.cond
    }
    fn rewards(&self) -> &[f32] {
        &self.rew
    }
    fn terminated(&self) -> &[bool] {
        &self.flags
    }
    fn truncated(&self) -> &[bool] {
        &self.trunc
    }
    fn final_observations(&self) -> &[f32] {
        &self.obs
    }
    fn final_conditioning(&self) -> &[f32] {
        &self.cond
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn matmul_gflops(m: usize, k: usize, n: usize, reps: usize) -> candle_core::Result<f64> {
    let a = Tensor::randn(0f32, 1.0, (m, k), &Device::Cpu)?;
    let b = Tensor::randn(0f32, 1.0, (k, n), &Device::Cpu)?;
    let _ = a.matmul(&b)?;
    let mut times = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        let c = a.matmul(&b)?;
        std::hint::black_box(&c);
        times.push(t.elapsed().as_secs_f64());
    }
    Ok(2.0 * (m * k * n) as f64 / median(times) / 1e9)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().filter(|a| a != "--bench").collect();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = args.get(1).cloned().unwrap_or_else(|| cores.to_string());
    std::env::set_var("RAYON_NUM_THREADS", &threads);
    std::env::set_var("CANDLE_NUM_THREADS", "1");
    let mb = ENVS * N_STEPS / MINIBATCHES;
    println!("threads {threads}, obs {OBS}, cond {COND}, act {ACT}, rollout {ENVS} x {N_STEPS}, minibatch {mb}");
    let g_sq = matmul_gflops(4096, 512, 512, 20)?;
    let g_pol = matmul_gflops(mb, 128, 128, 50)?;
    println!("f32 matmul GFLOP/s (candle / gemm): 4096x512x512 {g_sq:.1}, {mb}x128x128 {g_pol:.1}");
    // (value width, backends, whether the policy's FiLM generator is an MLP of 32 tanh units)
    let widths: Vec<(usize, &[ForwardBackend], bool)> =
        match args.get(2).map(|w| w.parse::<usize>()) {
            Some(Ok(w)) => vec![(w, &[ForwardBackend::Fused][..], false)],
            Some(Err(e)) => anyhow::bail!("value width: {e}"),
            None => vec![
                (
                    256,
                    &[ForwardBackend::Fused, ForwardBackend::Candle][..],
                    false,
                ),
                (512, &[ForwardBackend::Fused][..], false),
                (
                    256,
                    &[ForwardBackend::Fused, ForwardBackend::Candle][..],
                    true,
                ),
            ],
        };
    let mut arithmetics = vec![Matmul::F32];
    if policies::amx::available() {
        arithmetics.push(Matmul::Bf16);
    }
    for (value_width, backends, mlp_gen) in widths {
        for &backend in backends {
            for &matmul in &arithmetics {
                if backend == ForwardBackend::Candle && matmul == Matmul::Bf16 {
                    continue;
                }
                // The kernels' elementwise passes at the CPU's widest vectors and (A/B) at the
                // build target's baseline width, alternating update by update on one trainer so
                // that both see the same minutes of this shared machine.
                let best = policies::simd::detect();
                let levels = match backend {
                    ForwardBackend::Fused if best != VectorLevel::Baseline => {
                        vec![best, VectorLevel::Baseline]
                    }
                    _ => vec![best],
                };
                let (policy, value) = nets(value_width, backend, mlp_gen)?;
                let generator_macs = if mlp_gen {
                    COND * MLP_GEN + MLP_GEN * 256
                } else {
                    COND * 256
                };
                let macs = (OBS + COND) * 128
                    + 128 * 128
                    + 128 * ACT
                    + generator_macs
                    + (OBS + COND) * value_width
                    + value_width * value_width
                    + value_width;
                // forward 2 FLOP per MAC; backward about twice the forward.
                let flop = 6.0 * macs as f64;
                let rates = trainer_rates(policy, value, matmul, &levels)?;
                for (level, (r, e)) in levels.iter().zip(rates) {
                    println!(
                "Trainer, film*-c 128{} / value {value_width}, {backend:?}, matmul {matmul:?}, passes {level:?}: {r:.0} sample-epochs/s ({:.1} GFLOP/s, {:.0} % of the f32 matmul), rollout incl. inference {e:.0} env-steps/s",
                if mlp_gen { " (MLP generator 32 tanh)" } else { "" },
                r * flop / 1e9,
                100.0 * r * flop / 1e9 / g_sq
            );
                }
                policies::simd::set_level(best);
            }
        }
    }
    Ok(())
}

/// Hidden units of the MLP FiLM generator case (RESULTS.md exp38, exp45).
const MLP_GEN: usize = 32;

/// The recipe's networks: film*-c 2x128 policy and a 2x`value_width` value net, LeakyReLU(0.2);
/// with `mlp_gen`, the policy's FiLM generator has one hidden layer of [`MLP_GEN`] tanh units.
fn nets(
    value_width: usize,
    backend: ForwardBackend,
    mlp_gen: bool,
) -> anyhow::Result<(policies::Policy, policies::ValueNet)> {
    let twr =
        policies::ConditioningSpec::discrete(vec![policies::CondRange::new(1.6, 4.5)], vec![14]);
    let mut pcfg = policies::PolicyConfig::new(policies::Architecture::FilmStarC, OBS, ACT, twr);
    if mlp_gen {
        pcfg.film_generator = policies::GeneratorConfig::Mlp {
            hidden: MLP_GEN,
            hidden_layers: 1,
            activation: policies::Activation::Tanh,
        };
    }
    let mut vcfg = policies::ValueConfig::for_policy(&pcfg);
    vcfg.hidden = value_width;
    let mut p = policies::Policy::new(&pcfg, 1)?;
    p.set_forward_backend(backend);
    let mut v = policies::ValueNet::new(&vcfg, 2)?;
    v.set_forward_backend(backend);
    Ok((p, v))
}

/// Updates timed per `Trainer` configuration and vector level (the median is reported).
const UPDATES: u64 = 7;

/// Median learner sample-epochs/s and env steps/s over [`UPDATES`] trainer updates on the
/// noise env (the recipe's rollout and minibatches, 5 epochs) per entry of `levels`, the
/// levels taking turns update by update after one warm-up update.
fn trainer_rates<P, V>(
    policy: P,
    value: V,
    matmul: Matmul,
    levels: &[VectorLevel],
) -> anyhow::Result<Vec<(f64, f64)>>
where
    P: ConditionedPolicy,
    V: ValueFunction,
{
    let cfg = PpoConfig {
        n_steps: N_STEPS,
        n_epochs: 5,
        num_minibatches: MINIBATCHES,
        matmul,
        ..Default::default()
    };
    let mut env = NoiseEnv::new(ENVS);
    let mut trainer = Trainer::new(cfg, policy, value, env.spec(), 0)?;
    let batch = (ENVS * N_STEPS) as u64;
    let mut rates = vec![(Vec::new(), Vec::new()); levels.len()];
    let turns = 1 + UPDATES * levels.len() as u64;
    for k in 1..=turns {
        let slot = (k as usize) % levels.len();
        policies::simd::set_level(levels[slot]);
        let s = trainer.train(&mut env, k * batch, &TrainOptions::default())?;
        let m = s.last.expect("one update ran");
        if k > 1 {
            rates[slot].0.push(m.learner_samples_per_s);
            rates[slot].1.push(m.env_steps_per_s);
        }
    }
    policies::simd::set_level(policies::simd::detect());
    Ok(rates
        .into_iter()
        .map(|(r, e)| (median(r), median(e)))
        .collect())
}
