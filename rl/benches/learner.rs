//! Learner throughput: sample-epochs per second of PPO's optimization phase (forward of policy
//! and value, backward, gradient clipping, AdamW) for a 2x128 policy and a 2x512 value network at
//! minibatch 4096, next to the raw f32 matmul GFLOP/s measured in the same process.
//!
//! `cargo bench -p rl --bench learner -- [threads] [activation relu|tanh]`
//! (`RAYON_NUM_THREADS` is set from `threads`, default 2, before the first matmul.)

use std::time::Instant;

use candle_core::{Device, Tensor};
use policies::{ConditionedPolicy, ValueFunction};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rl::fused::{ppo_output_grads, FusedMlp, MlpGrads, Workspace};
use rl::loss::{clipped_surrogate, gaussian_entropy, gaussian_log_prob, value_loss};
use rl::mlp::{Activation, MlpPolicy, MlpValue};
use rl::optim::{adamw_update, clip_grad_norm, AdamW, AdamWConfig};
use rl::{EnvSpec, PpoConfig, TrainOptions, Trainer, VecEnv};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const OBS: usize = 32;
const COND: usize = 1;
const ACT: usize = 4;
const MB: usize = 4096;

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
    fn step(&mut self, actions: &[f32]) {
        for x in self.obs.iter_mut() {
            *x = self.rng.gen_range(-1.0..1.0);
        }
        for (i, r) in self.rew.iter_mut().enumerate() {
            *r = -actions[i * ACT].abs();
        }
        self.t += 1;
        let end = self.t.is_multiple_of(250);
        self.trunc.iter_mut().for_each(|x| *x = end);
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
    let threads = args.get(1).cloned().unwrap_or_else(|| "2".into());
    let act = match args.get(2).map(String::as_str) {
        Some("tanh") => Activation::Tanh,
        _ => Activation::Relu,
    };
    std::env::set_var("RAYON_NUM_THREADS", &threads);
    println!(
        "threads {threads}, activation {act:?}, obs {OBS}, cond {COND}, act {ACT}, minibatch {MB}"
    );

    // Raw matmul.
    let g_sq = matmul_gflops(4096, 512, 512, 20)?;
    let g_in = matmul_gflops(4096, 33, 512, 20)?;
    let g_pol = matmul_gflops(4096, 128, 128, 50)?;
    println!("matmul f32 GFLOP/s: 4096x512x512 {g_sq:.1}, 4096x33x512 {g_in:.1}, 4096x128x128 {g_pol:.1}");

    // Per-sample arithmetic: forward MACs; backward ~ 2x forward (weights and activations).
    let pol_macs = (OBS + COND) * 128 + 128 * 128 + 128 * ACT;
    let val_macs = (OBS + COND) * 512 + 512 * 512 + 512;
    let flop_per_sample = 2.0 * 3.0 * (pol_macs + val_macs) as f64;
    println!(
        "arithmetic per sample-epoch ~{:.2} MFLOP (fwd+bwd); at {g_sq:.0} GFLOP/s the limit is {:.0} sample-epochs/s",
        flop_per_sample / 1e6,
        g_sq * 1e9 / flop_per_sample
    );

    // Phase breakdown on one minibatch.
    let policy = MlpPolicy::new(OBS, COND, ACT, &[128, 128], act, -0.5, 1)?;
    let value = MlpValue::new(OBS, COND, &[512, 512], act, 2)?;
    let vars: Vec<_> = policy
        .named_vars()
        .into_iter()
        .chain(value.named_vars())
        .map(|(_, v)| v)
        .collect();
    let mut opt = AdamW::new(vars.clone(), AdamWConfig::default())?;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut rand = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.gen_range(-1.0f32..1.0)).collect() };
    let dev = Device::Cpu;
    let obs = Tensor::from_vec(rand(MB * OBS), (MB, OBS), &dev)?;
    let cond = Tensor::from_vec(rand(MB * COND), (MB, COND), &dev)?;
    let acts = Tensor::from_vec(rand(MB * ACT), (MB, ACT), &dev)?;
    let old_lp = Tensor::from_vec(rand(MB), MB, &dev)?;
    let adv = Tensor::from_vec(rand(MB), MB, &dev)?;
    let ret = Tensor::from_vec(rand(MB), MB, &dev)?;
    let (mut tf, mut tb, mut tg, mut ta) = (vec![], vec![], vec![], vec![]);
    for _ in 0..12 {
        let t = Instant::now();
        let mean = policy.mean(&obs, &cond)?;
        let ls = policy.log_std();
        let lp = gaussian_log_prob(&acts, &mean, &ls)?;
        let (pg, _) = clipped_surrogate(&lp, &old_lp, &adv, 0.2)?;
        let v = value.value(&obs, &cond)?;
        let vl = value_loss(&v, &ret, &ret, None)?;
        let loss = ((pg + (vl * 0.5)?)? - (gaussian_entropy(&ls)? * 0.0)?)?;
        let t1 = Instant::now();
        let grads = loss.backward()?;
        let t2 = Instant::now();
        let mut flat = Vec::new();
        for var in &vars {
            flat.push(match grads.get(var.as_tensor()) {
                Some(g) => g.flatten_all()?.to_vec1::<f32>()?,
                None => vec![0.0; var.elem_count()],
            });
        }
        clip_grad_norm(&mut flat, 0.5);
        let t3 = Instant::now();
        opt.step(&flat, 1e-4)?;
        let t4 = Instant::now();
        tf.push((t1 - t).as_secs_f64());
        tb.push((t2 - t1).as_secs_f64());
        tg.push((t3 - t2).as_secs_f64());
        ta.push((t4 - t3).as_secs_f64());
    }
    let (f, b, g, a) = (median(tf), median(tb), median(tg), median(ta));
    let total = f + b + g + a;
    println!(
        "one minibatch of {MB}: forward+loss {:.2} ms, backward {:.2} ms, grads to host + clip {:.2} ms, AdamW {:.2} ms, total {:.2} ms -> {:.0} sample-epochs/s ({:.1} GFLOP/s effective)",
        f * 1e3, b * 1e3, g * 1e3, a * 1e3, total * 1e3, MB as f64 / total, flop_per_sample * MB as f64 / total / 1e9
    );

    // Fused path: the same minibatch step on raw buffers (rl::fused), leaky-ReLU(0.2) nets.
    let fused_rate = fused_step_rate(
        &obs.flatten_all()?.to_vec1::<f32>()?,
        &cond.flatten_all()?.to_vec1::<f32>()?,
    )?;
    println!(
        "fused minibatch step (forward, closed-form loss grads, backward, clip, AdamW): {:.0} sample-epochs/s ({:.1} GFLOP/s effective)",
        fused_rate,
        fused_rate * flop_per_sample / 1e9
    );

    // End-to-end through the Trainer (includes minibatch gathering and metrics): batch 16384
    // = 16 envs x 1024 steps, 4 minibatches of 4096, 4 epochs.
    let (r, e) = trainer_rates(policy, value)?;
    println!("Trainer update, rl::mlp {act:?} nets: {r:.0} sample-epochs/s (median of {UPDATES} updates); rollout incl. inference {e:.0} env-steps/s");

    // The same through the `policies` networks: film*-c 2x128 policy, 2x512 value, LeakyReLU(0.2),
    // then with the value on the fused kernels (rl::fused::FusedValueNet), then with the policy's
    // mean on the fused trunk too (policies::ForwardBackend::Fused).
    let pcfg = policies::PolicyConfig {
        architecture: policies::Architecture::FilmStarC,
        obs_dim: OBS,
        action_dim: ACT,
        conditioning: policies::ConditioningSpec::scalar(1.6, 4.5, 8),
        hidden: 128,
        ..Default::default()
    };
    let vcfg = policies::ValueConfig::for_policy(&pcfg);
    let fused_value = || rl::fused::FusedValueNet::new(OBS, &[(1.6, 4.5)], 512, 0.2, 2);
    let policy = |backend| -> anyhow::Result<policies::Policy> {
        let mut p = policies::Policy::new(&pcfg, 1)?;
        p.set_forward_backend(backend);
        Ok(p)
    };
    use policies::ForwardBackend::{Candle, Fused};
    let runs = [
        (
            "candle policy + candle ValueNet",
            trainer_rates(policy(Candle)?, policies::ValueNet::new(&vcfg, 2)?)?,
        ),
        (
            "candle policy + FusedValueNet",
            trainer_rates(policy(Candle)?, fused_value()?)?,
        ),
        (
            "fused policy + FusedValueNet",
            trainer_rates(policy(Fused)?, fused_value()?)?,
        ),
    ];
    for (what, (r, e)) in runs {
        println!("Trainer update, policies film*-c 128, value 512, {what}: {r:.0} sample-epochs/s (median of {UPDATES} updates); rollout incl. inference {e:.0} env-steps/s");
    }
    Ok(())
}

/// Updates timed per `Trainer` configuration (the median is reported).
const UPDATES: u64 = 5;

/// Median learner sample-epochs/s and env steps/s over [`UPDATES`] trainer updates on the
/// noise env (16 envs x 1024 steps, 4 epochs of 4 minibatches of 4096).
fn trainer_rates<P, V>(policy: P, value: V) -> anyhow::Result<(f64, f64)>
where
    P: ConditionedPolicy,
    V: ValueFunction,
{
    let cfg = PpoConfig {
        n_steps: 1024,
        n_epochs: 4,
        num_minibatches: 4,
        ..Default::default()
    };
    let mut env = NoiseEnv::new(16);
    let mut trainer = Trainer::new(cfg, policy, value, env.spec(), 0)?;
    let (mut rates, mut env_rates) = (Vec::new(), Vec::new());
    for k in 1..=UPDATES {
        let s = trainer.train(&mut env, k * 16384, &TrainOptions::default())?;
        let m = s.last.expect("one update ran");
        rates.push(m.learner_samples_per_s);
        env_rates.push(m.env_steps_per_s);
    }
    Ok((median(rates), median(env_rates)))
}

fn mlp(sizes: [usize; 4], seed: u64) -> FusedMlp {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    FusedMlp {
        sizes,
        w: std::array::from_fn(|k| {
            let bound = (1.0 / sizes[k] as f32).sqrt();
            (0..sizes[k] * sizes[k + 1])
                .map(|_| rng.gen_range(-bound..bound))
                .collect()
        }),
        b: std::array::from_fn(|k| vec![0.0; sizes[k + 1]]),
        slope: 0.2,
    }
}

/// Median sample-epochs/s of the fused minibatch step (12 repetitions after a warm-up).
fn fused_step_rate(obs: &[f32], cond: &[f32]) -> anyhow::Result<f64> {
    let inp = OBS + COND;
    let mut x = vec![0.0f32; MB * inp];
    for i in 0..MB {
        x[i * inp..i * inp + OBS].copy_from_slice(&obs[i * OBS..(i + 1) * OBS]);
        x[i * inp + OBS..(i + 1) * inp].copy_from_slice(&cond[i * COND..(i + 1) * COND]);
    }
    let mut pol = mlp([inp, 128, 128, ACT], 1);
    let mut val = mlp([inp, 512, 512, 1], 2);
    let mut log_std = vec![-0.5f32; ACT];
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let acts: Vec<f32> = (0..MB * ACT).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let old_lp: Vec<f32> = (0..MB).map(|_| rng.gen_range(-4.0..-2.0)).collect();
    let adv: Vec<f32> = (0..MB).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let ret: Vec<f32> = (0..MB).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let (mut wp, mut wv) = (Workspace::default(), Workspace::default());
    let (mut gp, mut gv) = (MlpGrads::default(), MlpGrads::default());
    let (mut dm, mut dls, mut dv) = (vec![0.0; MB * ACT], vec![0.0; ACT], vec![0.0; MB]);
    let cfg = AdamWConfig::default();
    // moments: 6 buffers per net + log_std
    let sizes: Vec<usize> = pol
        .w
        .iter()
        .chain(&pol.b)
        .chain(&val.w)
        .chain(&val.b)
        .map(|v| v.len())
        .chain([ACT])
        .collect();
    let mut m: Vec<Vec<f32>> = sizes.iter().map(|&n| vec![0.0; n]).collect();
    let mut v2: Vec<Vec<f32>> = m.clone();
    let mut times = Vec::new();
    let (mut t_fwd, mut t_bwd, mut t_opt) = (Vec::new(), Vec::new(), Vec::new());
    for rep in 0..13u64 {
        let t = Instant::now();
        pol.forward(&x, MB, &mut wp);
        val.forward(&x, MB, &mut wv);
        let t1 = Instant::now();
        ppo_output_grads(
            &wp.y, &log_std, &acts, &old_lp, &adv, &wv.y, &ret, 0.2, 0.5, 0.0, &mut dm, &mut dls,
            &mut dv,
        );
        pol.backward(&x, MB, &dm, &mut wp, &mut gp);
        val.backward(&x, MB, &dv, &mut wv, &mut gv);
        let t2 = Instant::now();
        let mut grads: Vec<Vec<f32>> = Vec::with_capacity(13);
        grads.extend(gp.w.iter().cloned());
        grads.extend(gp.b.iter().cloned());
        grads.extend(gv.w.iter().cloned());
        grads.extend(gv.b.iter().cloned());
        grads.push(dls.clone());
        clip_grad_norm(&mut grads, 0.5);
        let mut params: Vec<&mut Vec<f32>> = Vec::new();
        let (pw, pb) = (&mut pol.w, &mut pol.b);
        let (vw, vb) = (&mut val.w, &mut val.b);
        params.extend(pw.iter_mut());
        params.extend(pb.iter_mut());
        params.extend(vw.iter_mut());
        params.extend(vb.iter_mut());
        params.push(&mut log_std);
        for (k, p) in params.into_iter().enumerate() {
            adamw_update(p, &grads[k], &mut m[k], &mut v2[k], rep + 1, 1e-4, &cfg);
        }
        if rep > 0 {
            let t3 = Instant::now();
            times.push((t3 - t).as_secs_f64());
            t_fwd.push((t1 - t).as_secs_f64() * 1e3);
            t_bwd.push((t2 - t1).as_secs_f64() * 1e3);
            t_opt.push((t3 - t2).as_secs_f64() * 1e3);
        }
    }
    println!(
        "fused minibatch step phases: forward {:.2} ms, loss grads + backward {:.2} ms, clip + AdamW {:.2} ms",
        median(t_fwd),
        median(t_bwd),
        median(t_opt)
    );
    Ok(MB as f64 / median(times))
}
