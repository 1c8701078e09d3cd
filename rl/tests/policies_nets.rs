//! The trainer against the real `policies` networks (film*-c policy, value net): learning runs,
//! checkpoints resume exactly, and the frozen normalizer is pushed into both networks.

mod common;

use common::{weights, PointEnv};
use policies::{
    Activation, Architecture, CondRange, ConditionedPolicy, ConditioningSpec, ForwardBackend,
    GeneratorConfig, LogStdMode, Policy, PolicyConfig, ValueConfig, ValueFunction, ValueNet,
};
use ucnc_rl::{PpoConfig, TrainOptions, Trainer, VecEnv};

fn nets(seed: u64) -> (Policy, ValueNet) {
    let cond = ConditioningSpec::discrete(vec![CondRange::new(-0.5, 0.5)], vec![4]);
    let pcfg = PolicyConfig::new(Architecture::FilmStarC, 2, 1, cond).with_hidden(8);
    let vcfg = ValueConfig::new(2, vec![CondRange::new(-0.5, 0.5)]).with_hidden(16);
    (
        Policy::new(&pcfg, seed).unwrap(),
        ValueNet::new(&vcfg, seed + 1).unwrap(),
    )
}

fn cfg() -> PpoConfig {
    PpoConfig {
        n_steps: 16,
        n_epochs: 2,
        num_minibatches: 2,
        learning_rate: 1e-3,
        ..Default::default()
    }
}

#[test]
fn film_star_c_resume_equals_uninterrupted() {
    let case = common::ResumeCase {
        net_seeds: (1, 50),
        trainer_seed: 7,
        total: 5 * 64,
        stop: 3,
        checkpoint_every: None,
        label: "film*-c",
    };
    let (full, _, b) = common::resume_equals_uninterrupted(&cfg(), nets, case);
    assert_eq!(b.updates(), 5);

    // The latest statistics are frozen into the policy after training: the same raw
    // observation gives the same mean (and value) in both.
    let obs = candle_core::Tensor::new(&[[0.3f32, 0.5]], &candle_core::Device::Cpu).unwrap();
    let cond = candle_core::Tensor::new(&[[0.1f32]], &candle_core::Device::Cpu).unwrap();
    let outputs = |t: &Trainer<Policy, ValueNet>| {
        let mean = t.policy().mean(&obs, &cond).unwrap();
        let value = t.value().value(&obs, &cond).unwrap();
        (
            mean.to_vec2::<f32>().unwrap(),
            value.to_vec1::<f32>().unwrap(),
        )
    };
    assert_eq!(outputs(&b), outputs(&full));
}

/// Policy and value of `arch` on `backend` (the flat path runs when both are `Fused`).
fn arch_nets(arch: Architecture, backend: ForwardBackend, seed: u64) -> (Policy, ValueNet) {
    arch_nets_std(arch, backend, seed, LogStdMode::Shared)
}

/// [`arch_nets`] with the policy's log-std parameterized as `log_std`.
fn arch_nets_std(
    arch: Architecture,
    backend: ForwardBackend,
    seed: u64,
    log_std: LogStdMode,
) -> (Policy, ValueNet) {
    arch_nets_gen(arch, backend, seed, log_std, GeneratorConfig::Linear)
}

/// [`arch_nets_std`] with the FiLM generator `generator` (FiLM architectures).
fn arch_nets_gen(
    arch: Architecture,
    backend: ForwardBackend,
    seed: u64,
    log_std: LogStdMode,
    generator: GeneratorConfig,
) -> (Policy, ValueNet) {
    // `fixed` ignores the conditioning it is declared with.
    let cond = ConditioningSpec::discrete(vec![CondRange::new(-0.5, 0.5)], vec![4]);
    let mut pcfg = PolicyConfig::new(arch, 2, 1, cond)
        .with_hidden(8)
        .with_log_std(log_std);
    pcfg.film_generator = generator;
    let vcfg = ValueConfig::new(2, vec![CondRange::new(-0.5, 0.5)]).with_hidden(16);
    let mut p = Policy::new(&pcfg, seed).unwrap();
    p.set_forward_backend(backend);
    let mut v = ValueNet::new(&vcfg, seed + 1).unwrap();
    v.set_forward_backend(backend);
    (p, v)
}

/// Trains `t` for 128 steps of `env`: every weight of both networks after, the last update's
/// metrics, and the policy.
fn train_128(
    mut t: Trainer<Policy, ValueNet>,
    env: &mut PointEnv,
) -> (Vec<Vec<f32>>, ucnc_rl::UpdateMetrics, Policy) {
    let m = t
        .train(env, 128, &TrainOptions::default())
        .unwrap()
        .last
        .unwrap();
    let (p, v) = t.into_parts();
    (weights(&p, &v), m, p)
}

/// The architectures the flat path covers (every one but multihead-d), in the paper's order.
fn flat_archs() -> impl Iterator<Item = Architecture> {
    Architecture::ALL
        .into_iter()
        .filter(|&a| a != Architecture::MultiheadD)
}

/// The raw-buffer update trains the same function as candle's autograd: two updates (8
/// minibatch steps; the second rollout passes the 20-step truncation of every env, so the
/// batched bootstrap of truncated episodes is compared with candle's per-step one) from the
/// same seed leave every weight of both networks equal within float-rounding noise, for
/// every architecture the flat path covers, with a shared log-std and (every architecture
/// that sees the conditioning) with one that depends on it.
#[test]
fn flat_path_matches_candle_autograd_for_every_architecture() {
    let sees_the_conditioning = |a: &Architecture| *a != Architecture::Fixed;
    let cases = flat_archs().map(|a| (a, LogStdMode::Shared)).chain(
        flat_archs()
            .filter(sees_the_conditioning)
            .map(|a| (a, LogStdMode::Conditioned)),
    );
    for (arch, mode) in cases {
        flat_matches_candle(arch, mode, GeneratorConfig::Linear, 0.01);
    }
}

/// The same with MLP FiLM generators (one tanh layer, two ReLU layers) on film-c, film*-c and
/// film*-d: the generator's hidden layers train the same on both paths.
#[test]
fn flat_path_matches_candle_autograd_with_an_mlp_generator() {
    let generators = [
        GeneratorConfig::Mlp {
            hidden: 6,
            hidden_layers: 1,
            activation: Activation::Tanh,
        },
        GeneratorConfig::Mlp {
            hidden: 5,
            hidden_layers: 2,
            activation: Activation::Relu,
        },
    ];
    for arch in [
        Architecture::FilmC,
        Architecture::FilmStarC,
        Architecture::FilmStarD,
    ] {
        for generator in generators {
            flat_matches_candle(arch, LogStdMode::Shared, generator, 0.002);
        }
    }
}

/// One case of the two tests above, at PPO clip range `clip` (narrow enough that some
/// ratios leave it).
fn flat_matches_candle(
    arch: Architecture,
    mode: LogStdMode,
    generator: GeneratorConfig,
    clip: f32,
) {
    let run = |backend| {
        let (p, v) = arch_nets_gen(arch, backend, 3, mode, generator);
        let mut env = PointEnv::new(4);
        // with an entropy bonus, so that its gradient is compared too, and a clip range
        // narrow enough that some ratios leave it
        let c = PpoConfig {
            ent_coef: 0.01,
            clip_range: clip,
            ..cfg()
        };
        let t = Trainer::new(c, p, v, env.spec(), 5).unwrap();
        assert_eq!(
            t.uses_flat_path().unwrap(),
            backend == ForwardBackend::Fused,
            "{arch}"
        );
        train_128(t, &mut env)
    };
    let ((flat, mf, mf_policy), (candle, mc, _)) =
        (run(ForwardBackend::Fused), run(ForwardBackend::Candle));
    // the logged figures of the last update agree too
    let figures = |m: &ucnc_rl::UpdateMetrics| {
        [
            m.policy_loss,
            m.value_loss,
            m.entropy,
            m.approx_kl,
            m.clip_fraction,
            m.grad_norm,
            m.action_std,
            m.explained_variance.unwrap(),
        ]
    };
    for (k, (a, b)) in figures(&mf).iter().zip(figures(&mc)).enumerate() {
        assert!(
            (a - b).abs() <= 1e-3 * (1e-3 + b.abs()),
            "{arch} {mode:?}: figure {k}: flat {a} vs candle {b}"
        );
    }
    assert!(
        mc.clip_fraction > 0.0 && mc.clip_fraction < 1.0 && mc.approx_kl > 0.0,
        "{arch}: clip fraction {} and KL {} are compared where they are not 0",
        mc.clip_fraction,
        mc.approx_kl
    );
    assert_eq!(mf.epochs, mc.epochs);
    assert_eq!(mf.learning_rate, mc.learning_rate);
    assert!(mf.learning_rate > 0.0);
    let (p0, v0) = arch_nets_gen(arch, ForwardBackend::Candle, 3, mode, generator);
    let init = weights(&p0, &v0);
    if mode == LogStdMode::Conditioned {
        let s = |p: &Policy| p.tensor("log_std_cond").unwrap().flatten_all().unwrap();
        let (s0, s1) = (s(&p0), s(&mf_policy));
        assert_ne!(
            s0.to_vec1::<f32>().unwrap(),
            s1.to_vec1::<f32>().unwrap(),
            "{arch}: the conditioned log-std learned"
        );
    }
    let mut moved = 0;
    for ((f, c), i) in flat.iter().zip(&candle).zip(&init) {
        for ((a, b), z) in f.iter().zip(c).zip(i) {
            assert!(
                (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                "{arch} {mode:?}: flat {a} vs candle {b}"
            );
            moved += usize::from(a != z);
        }
    }
    assert!(moved > 0, "{arch}: the update changed the weights");
}

/// On the flat path a resumed run equals the uninterrupted one (weights, moments and the
/// optimizer's step go through the same checkpoint as on the candle path), with the linear
/// and with the KL-adaptive learning rate (whose current rate is in the checkpoint).
#[test]
fn flat_path_resume_equals_uninterrupted() {
    for schedule in [
        ucnc_rl::LrSchedule::Linear,
        ucnc_rl::LrSchedule::AdaptiveKl { target_kl: 0.002 },
    ] {
        let c = PpoConfig {
            lr_schedule: schedule,
            ..cfg()
        };
        let case = common::ResumeCase {
            net_seeds: (1, 40),
            trainer_seed: 7,
            total: 5 * 64,
            stop: 2,
            checkpoint_every: None,
            label: &format!("{schedule:?}"),
        };
        let film_star_c = |seed| arch_nets(Architecture::FilmStarC, ForwardBackend::Fused, seed);
        let (_, s, b) = common::resume_equals_uninterrupted(&c, film_star_c, case);
        assert!(b.uses_flat_path().unwrap());
        if schedule != ucnc_rl::LrSchedule::Linear {
            let lr = s.last.unwrap().learning_rate;
            assert_ne!(lr, c.learning_rate, "the adaptive rate moved");
        }
    }
}

/// Equal seeds give bit-identical flat-path runs for any thread count (minibatches of 1024
/// rows span two row blocks of the kernels).
#[test]
fn flat_path_is_bit_identical_for_any_thread_count() {
    let run = |threads: usize| {
        common::in_pool(threads, || {
            let (p, v) = arch_nets(Architecture::FilmStarC, ForwardBackend::Fused, 2);
            let mut env = PointEnv::new(8);
            let c = PpoConfig {
                n_steps: 256,
                n_epochs: 2,
                num_minibatches: 2,
                ..cfg()
            };
            let mut t = Trainer::new(c, p, v, env.spec(), 11).unwrap();
            t.train(&mut env, 2 * 2048, &TrainOptions::default())
                .unwrap();
            weights(t.policy(), t.value())
        })
    };
    let one = run(1);
    assert_eq!(one, run(2));
    assert_eq!(one, run(3));
}

/// On more than one thread the flat path splits a splittable env (`VecEnv::split_mut`: here a
/// `VecEnvAdapter` of envs with their own streams) into one part per thread, each running its
/// whole rollout alone; the run is the whole-batch loop's (one thread) bit for bit, with 2
/// and 3 parts of 7 envs (unequal parts), episodes ending by termination and truncation,
/// with a shared log-std and with one that depends on the conditioning.
#[test]
fn split_rollouts_equal_the_whole_batch_loop() {
    for mode in [LogStdMode::Shared, LogStdMode::Conditioned] {
        split_rollouts_equal_whole(mode);
    }
}

fn split_rollouts_equal_whole(mode: LogStdMode) {
    let run = |threads: usize| {
        common::in_pool(threads, || {
            let (p, v) = arch_nets_std(Architecture::FilmStarC, ForwardBackend::Fused, 4, mode);
            let mut env = common::PointOne::batch(7);
            let c = PpoConfig {
                n_steps: 64,
                n_epochs: 2,
                num_minibatches: 2,
                normalize_obs: true,
                ..cfg()
            };
            let mut t = Trainer::new(c, p, v, env.spec(), 12).unwrap();
            let s = t
                .train(&mut env, 3 * 7 * 64, &TrainOptions::default())
                .unwrap();
            let m = s.last.expect("three updates ran");
            assert!(m.episodes > 0, "episodes ended in the last rollout");
            (weights(t.policy(), t.value()), m.ep_return_mean)
        })
    };
    let one = run(1);
    assert_eq!(one, run(2), "two parts, {mode:?}");
    assert_eq!(one, run(3), "three parts, {mode:?}");
}

/// `PpoConfig::matmul = Bf16` runs the flat path's products on AMX tiles: one update from the
/// same seed moves every weight by nearly the same step as the `f32` update (the difference,
/// relative to the step, within the bf16 rounding's effect: below 10 %), for every
/// architecture the flat path covers. Where the CPU has no AMX-BF16 the config is refused.
#[test]
fn bf16_products_take_nearly_the_f32_step() {
    let bf16 = PpoConfig {
        matmul: policies::fused::Matmul::Bf16,
        ..cfg()
    };
    if !policies::amx::available() {
        let (p, v) = arch_nets(Architecture::FilmStarC, ForwardBackend::Fused, 3);
        let env = PointEnv::new(4);
        let e = Trainer::new(bf16, p, v, env.spec(), 5)
            .err()
            .expect("refused");
        assert!(e.to_string().contains("AMX"), "{e}");
        return;
    }
    for arch in flat_archs() {
        let run = |cfg: PpoConfig| {
            let (p, v) = arch_nets(arch, ForwardBackend::Fused, 3);
            let mut env = PointEnv::new(4);
            let mut t = Trainer::new(cfg, p, v, env.spec(), 5).unwrap();
            t.train(&mut env, 64, &TrainOptions::default()).unwrap();
            let (p, v) = t.into_parts();
            weights(&p, &v)
        };
        let (w32, w16) = (run(cfg()), run(bf16.clone()));
        let (p0, v0) = arch_nets(arch, ForwardBackend::Fused, 3);
        let init = weights(&p0, &v0);
        let (mut step, mut diff) = (0.0f64, 0.0f64);
        for ((a, b), z) in w32
            .iter()
            .flatten()
            .zip(w16.iter().flatten())
            .zip(init.iter().flatten())
        {
            step += ((a - z) as f64).powi(2);
            diff += ((a - b) as f64).powi(2);
        }
        let rel = (diff / step).sqrt();
        assert!(step > 0.0, "{arch}: the update changed nothing");
        assert!(w32 != w16, "{arch}: the bf16 products did not run");
        assert!(
            rel < 0.1,
            "{arch}: bf16 step differs from the f32 step by {rel}"
        );
    }
}

/// `PpoConfig::value_matmul` sets the value network's arithmetic apart from the policy's.
/// With clipping off (the global gradient norm couples the networks), one update's value
/// weights depend on the policy's arithmetic only through float rounding, since the value
/// loss sees the rollout, whose inference is `f32` either way (measured: 0.4 % of the
/// f32-to-bf16 difference beside an `f32` value network, 4 % beside a bf16 one, where an
/// ulp can flip a bf16 rounding). The policy sees the value estimates through the
/// advantages, so each policy is only checked to lie nearer the run of its own arithmetic.
#[test]
fn value_matmul_sets_the_value_networks_arithmetic_alone() {
    if !policies::amx::available() {
        return; // bf16_products_take_nearly_the_f32_step checks the refusal
    }
    use policies::fused::Matmul::{Bf16, F32};
    let run = |policy: policies::fused::Matmul, value: Option<policies::fused::Matmul>| {
        let c = PpoConfig {
            matmul: policy,
            value_matmul: value,
            max_grad_norm: 1e9,
            ..cfg()
        };
        let (p, v) = arch_nets(Architecture::FilmStarC, ForwardBackend::Fused, 3);
        let mut env = PointEnv::new(4);
        let mut t = Trainer::new(c, p, v, env.spec(), 5).unwrap();
        t.train(&mut env, 64, &TrainOptions::default()).unwrap();
        let (p, v) = t.into_parts();
        (
            common::var_values(p.named_vars()).concat(),
            common::var_values(v.named_vars()).concat(),
        )
    };
    let dist = |a: &[f32], b: &[f32]| -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| ((x - y) as f64).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let (p32, v32) = run(F32, None);
    let (p16, v16) = run(Bf16, None);
    let dv = dist(&v32, &v16);
    assert!(dv > 0.0 && p32 != p16, "the bf16 products did not run");
    // each network on the other arithmetic than its neighbour's: the value network lies near
    // the run of its own arithmetic, the policy nearer its own arithmetic's run than the other
    let mixed = [
        (
            (Bf16, F32),
            &v32,
            (&p16, &p32),
            [
                "an f32 value network beside a bf16 policy",
                "the policy's products are bf16",
            ],
        ),
        (
            (F32, Bf16),
            &v16,
            (&p32, &p16),
            [
                "a bf16 value network beside an f32 policy",
                "the policy's products are f32",
            ],
        ),
    ];
    for ((policy, value), v_own, (p_own, p_other), [value_says, policy_says]) in mixed {
        let (p, v) = run(policy, Some(value));
        assert!(dist(&v, v_own) < 0.1 * dv, "{value_says}");
        assert!(dist(&p, p_own) < dist(&p, p_other), "{policy_says}");
    }
    assert_eq!(run(F32, Some(F32)), (p32, v32), "Some(matmul) is matmul");
}

/// On the raw-buffer path: every epoch is counted, and the KL early stop cuts the epochs once
/// the approximate KL passes 1.5 times the target.
#[test]
fn flat_path_counts_epochs_and_stops_early_on_kl() {
    for (target_kl, lr, stops) in [
        (None, 1e-3, false),
        (Some(10.0), 1e-3, false),
        (Some(1e-6), 5e-2, true),
    ] {
        let cfg = PpoConfig {
            n_epochs: 6,
            learning_rate: lr,
            target_kl,
            ..cfg()
        };
        let mut env = PointEnv::new(4);
        let (p, v) = arch_nets(Architecture::FilmStarC, ForwardBackend::Fused, 3);
        let mut t = Trainer::new(cfg, p, v, env.spec(), 0).unwrap();
        assert!(t.uses_flat_path().unwrap());
        let s = t.train(&mut env, 2 * 64, &TrainOptions::default()).unwrap();
        let m = s.last.unwrap();
        if stops {
            assert!(m.epochs < 6, "epochs {}", m.epochs);
            assert!(m.approx_kl > 0.0);
        } else {
            assert_eq!(m.epochs, 6);
        }
    }
}

/// Answers every row with `0.9 - x` (toward a point the task does not reward).
struct PullTeacher;
impl ucnc_rl::Teacher for PullTeacher {
    fn act_batch(
        &mut self,
        obs: &[f32],
        _cond: &[f32],
        actions: &mut [f32],
    ) -> Result<(), ucnc_rl::RlError> {
        for (a, o) in actions.iter_mut().zip(obs.chunks(2)) {
            *a = 0.9 - o[0];
        }
        Ok(())
    }
}

/// Kickstarting trains the same function on both update paths: two kickstarted updates of
/// film*-c on the fused kernels and through candle's autograd (a tanh trunk, say, has only the
/// latter) leave every weight equal within rounding and log the same imitation loss;
/// and the term is felt: the weights differ from a run without it.
#[test]
fn kickstart_trains_the_same_on_both_update_paths() {
    let run = |backend, kick: bool| {
        let (p, v) = arch_nets(Architecture::FilmStarC, backend, 3);
        let mut env = PointEnv::new(4);
        let mut t = Trainer::new(cfg(), p, v, env.spec(), 5).unwrap();
        if kick {
            // the rows whose target is below 0.1, half-weighted above -0.1
            let weight = |c: &[f32]| {
                if c[0] < -0.1 {
                    1.0
                } else if c[0] < 0.1 {
                    0.5
                } else {
                    0.0
                }
            };
            let k = ucnc_rl::Kickstart::new(
                Box::new(PullTeacher),
                Box::new(weight),
                5.0,
                Some([-1.0, 1.0]),
            )
            .unwrap();
            t.set_kickstart(Some(k));
        }
        let (w, m, _) = train_128(t, &mut env);
        (w, m)
    };
    let (flat, mf) = run(ForwardBackend::Fused, true);
    let (candle, mc) = run(ForwardBackend::Candle, true);
    let (plain, mp) = run(ForwardBackend::Candle, false);
    let (lf, lc) = (mf.kickstart_loss.unwrap(), mc.kickstart_loss.unwrap());
    assert!(
        lc > 0.0 && (lf - lc).abs() <= 1e-3 * lc,
        "imitation loss: flat {lf} vs candle {lc}"
    );
    assert!(mp.kickstart_loss.is_none());
    assert_eq!(mf.kickstart_rows, mc.kickstart_rows);
    let mut differs = 0;
    for ((f, c), p) in flat.iter().zip(&candle).zip(&plain) {
        for ((a, b), z) in f.iter().zip(c).zip(p) {
            assert!(
                (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                "flat {a} vs candle {b}"
            );
            differs += usize::from((b - z).abs() > 1e-5);
        }
    }
    assert!(differs > 0, "the imitation term changed the weights");
}
