//! The `Trainer`'s accessors and its observation-statistics seeding, checked by hand.

mod common;

use candle_core::{Device, Tensor};
use common::batch::{Batch, Buffers, Dynamics};
use common::PointEnv;
use policies::mlp::{MlpPolicy, MlpValue};
use policies::{Activation, ConditionedPolicy};
use serde::{Deserialize, Serialize};
use ucnc_rl::{PpoConfig, RunningMeanStd, TrainOptions, Trainer, VecEnv};

fn nets() -> (MlpPolicy, MlpValue) {
    common::mlp_nets(16, 1)
}

fn cfg() -> PpoConfig {
    PpoConfig {
        n_steps: 8,
        n_epochs: 1,
        num_minibatches: 2,
        ..Default::default()
    }
}

fn mean_action(p: &MlpPolicy, obs: [f32; 2]) -> Vec<f32> {
    let o = Tensor::from_slice(&obs, (1, 2), &Device::Cpu).unwrap();
    let c = Tensor::from_slice(&[0.3f32], (1, 1), &Device::Cpu).unwrap();
    p.mean(&o, &c)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

#[test]
fn accessors_report_the_configuration_seed_and_progress() {
    let cfg = PpoConfig {
        learning_rate: 1.234e-3,
        ..cfg()
    };
    let mut env = PointEnv::new(3);
    let (p, v) = nets();
    let mut t = Trainer::new(cfg.clone(), p, v, env.spec(), 17).unwrap();
    assert_eq!(t.config(), &cfg);
    assert_eq!(t.seed(), 17);
    assert_eq!((t.global_step(), t.updates()), (0, 0));
    t.train(&mut env, 2 * 3 * 8, &TrainOptions::default())
        .unwrap();
    // two updates of 3 envs x 8 steps
    assert_eq!((t.global_step(), t.updates()), (48, 2));
    assert_eq!(t.env_spec(), env.spec());
}

#[test]
fn seeded_statistics_are_checked_and_pushed_into_the_policy() {
    let env = PointEnv::new(2);
    let (p, v) = nets();
    let untouched = mean_action(&p, [1.0, 0.5]);
    let mut t = Trainer::new(cfg(), p, v, env.spec(), 0).unwrap();
    let bad: [(&[f64], &[f64], f64); 7] = [
        (&[0.0], &[1.0, 1.0], 10.0),
        (&[0.0, 0.0], &[1.0], 10.0),
        (&[f64::NAN, 0.0], &[1.0, 1.0], 10.0),
        (&[0.0, 0.0], &[1.0, -1.0], 10.0),
        (&[0.0, 0.0], &[1.0, f64::INFINITY], 10.0),
        (&[0.0, 0.0], &[1.0, 1.0], 0.0),
        (&[0.0, 0.0], &[1.0, 1.0], f64::NAN),
    ];
    for (m, var, n) in bad {
        assert!(
            t.seed_obs_statistics(m, var, n).is_err(),
            "{m:?} {var:?} {n}"
        );
    }
    // nothing was taken from the refused calls
    assert_eq!(t.obs_normalizer().count, RunningMeanStd::EPSILON_COUNT);
    assert_eq!(t.obs_normalizer().mean, vec![0.0, 0.0]);
    t.seed_obs_statistics(&[2.0, -1.0], &[4.0, 0.25], 50.0)
        .unwrap();
    assert_eq!(t.obs_normalizer().mean, vec![2.0, -1.0]);
    assert_eq!(t.obs_normalizer().var, vec![4.0, 0.25]);
    assert_eq!(t.obs_normalizer().count, 50.0);
    // not yet in the policy; pushed, it sees (obs - mean) / sqrt(var + eps)
    assert_eq!(mean_action(t.policy(), [1.0, 0.5]), untouched);
    t.push_normalizer().unwrap();
    let (mut by_hand, _) = nets();
    let eps = PpoConfig::default().obs_norm_eps;
    let std = [(4.0 + eps).sqrt() as f32, (0.25 + eps).sqrt() as f32];
    by_hand.set_obs_normalizer(&[2.0, -1.0], &std).unwrap();
    let pushed = mean_action(t.policy(), [1.0, 0.5]);
    assert_ne!(pushed, untouched);
    assert_eq!(pushed, mean_action(&by_hand, [1.0, 0.5]));
}

#[test]
fn statistics_cannot_be_seeded_after_training_began() {
    let mut env = PointEnv::new(2);
    let (p, v) = nets();
    let mut t = Trainer::new(cfg(), p, v, env.spec(), 0).unwrap();
    t.train(&mut env, 16, &TrainOptions::default()).unwrap();
    assert!(t
        .seed_obs_statistics(&[0.0, 0.0], &[1.0, 1.0], 10.0)
        .is_err());
}

#[test]
fn push_normalizer_is_a_no_op_without_observation_normalization() {
    let env = PointEnv::new(2);
    let (p, v) = nets();
    let untouched = mean_action(&p, [1.0, 0.5]);
    let cfg = PpoConfig {
        normalize_obs: false,
        ..cfg()
    };
    let mut t = Trainer::new(cfg, p, v, env.spec(), 0).unwrap();
    t.seed_obs_statistics(&[2.0, -1.0], &[4.0, 0.25], 50.0)
        .unwrap();
    t.push_normalizer().unwrap();
    assert_eq!(mean_action(t.policy(), [1.0, 0.5]), untouched);
}

/// Checkpoints are written every `checkpoint_every` updates and once at the end; with 0 only
/// at the end.
#[test]
fn checkpoints_are_written_every_k_updates_and_at_the_end() {
    for (every, want) in [(3u64, 3usize), (1, 8), (0, 1)] {
        let dir = tempfile::tempdir().unwrap();
        // its `saves` count how often its state is saved: once per checkpoint written
        let mut env = PointEnv::new(2);
        let (p, v) = nets();
        let mut t = Trainer::new(cfg(), p, v, env.spec(), 0).unwrap();
        let opts = common::checkpoints(dir.path(), every, None);
        // 7 updates of 2 envs x 8 steps
        t.train(&mut env, 7 * 16, &opts).unwrap();
        assert_eq!(t.updates(), 7);
        assert_eq!(env.saves.get(), want, "checkpoint_every = {every}");
    }
}

/// The logged figures of each update against their definitions: counters, the learning rate of
/// the schedule, the epochs run and the two throughputs (samples over the seconds logged).
#[test]
fn update_metrics_follow_their_definitions() {
    let cfg = PpoConfig {
        n_epochs: 3,
        ..cfg()
    };
    let mut env = PointEnv::new(2);
    let (p, v) = nets();
    let mut t = Trainer::new(cfg.clone(), p, v, env.spec(), 0).unwrap();
    let total = 5 * 16;
    let rows = common::train_logged(&mut t, &mut env, total);
    assert_eq!(rows.len(), 5);
    let mut episodes = 0;
    for (k, m) in rows.iter().enumerate() {
        assert_eq!(m.update, k as u64 + 1);
        assert_eq!(m.global_step, 16 * (k as u64 + 1));
        assert_eq!(m.epochs, 3);
        // the per-minibatch sums averaged: losses and norms of a learning update are not 0,
        // the k3 KL estimate is not negative, the clip fraction a fraction
        assert!(m.value_loss > 0.0 && m.grad_norm > 0.0, "{m:?}");
        assert!(m.policy_loss != 0.0 && m.policy_loss.is_finite(), "{m:?}");
        assert!(
            m.approx_kl >= 0.0 && (0.0..=1.0).contains(&m.clip_fraction),
            "{m:?}"
        );
        let ev = m.explained_variance.expect("returns vary on PointEnv");
        assert!(ev <= 1.0 && ev.is_finite(), "{ev}");
        let lr = cfg.lr_at(16 * k as u64, total);
        assert!(
            (m.learning_rate / lr - 1.0).abs() < 1e-12,
            "{} {lr}",
            m.learning_rate
        );
        let batch = 16.0;
        assert!((m.env_steps_per_s * m.rollout_s / batch - 1.0).abs() < 1e-9);
        assert!((m.learner_samples_per_s * m.update_s / (3.0 * batch) - 1.0).abs() < 1e-9);
        episodes += m.episodes;
        // PointEnv episodes last at most 20 steps
        if let Some(len) = m.ep_length_mean {
            assert!((1.0..=20.0).contains(&len), "{len}");
        }
    }
    // 40 steps per env: at least the 2 x 2 episodes truncated at 20 steps ended
    assert!(episodes >= 4, "{episodes}");
    assert!(rows[4].ep_return_mean.is_some());
}

/// Every step pays 1 and every episode is truncated after `len` steps, whatever the actions.
#[derive(Serialize, Deserialize)]
struct Const {
    n: usize,
    len: u32,
    cond_dim: usize,
    action_dim: usize,
    /// Every action stepped with, in order.
    seen: Vec<f32>,
    /// Steps after which every step pays 2 instead of 1 (`u32::MAX`: never).
    switch_after: u32,
    /// Episodes end by termination rather than truncation.
    terminate: bool,
    /// Added to the observation reported as an ended episode's final one.
    final_shift: f32,
    steps: u32,
    t: Vec<u32>,
}

/// [`Const`] as a [`VecEnv`]: a different observation per env, conditioning 0.1.
type ConstEnv = Batch<Const>;

impl ConstEnv {
    fn new(n: usize, len: u32) -> Self {
        Self::with_dims(n, len, 1, 1)
    }

    fn with_dims(n: usize, len: u32, cond_dim: usize, action_dim: usize) -> Self {
        let mut e = Batch::around(Const {
            n,
            len,
            cond_dim,
            action_dim,
            seen: Vec::new(),
            switch_after: u32::MAX,
            terminate: false,
            final_shift: 0.0,
            steps: 0,
            t: vec![0; n],
        });
        // a different observation per env
        e.out.obs = (0..2 * n).map(|k| 0.7 * k as f32 - 1.0).collect();
        e.out.cond = vec![0.1; n * cond_dim];
        e.out.fcond = e.out.cond.clone();
        e.out.rew = vec![1.0; n];
        e
    }
}

impl Dynamics for Const {
    fn spec(&self) -> ucnc_rl::EnvSpec {
        ucnc_rl::EnvSpec {
            num_envs: self.n,
            obs_dim: 2,
            action_dim: self.action_dim,
            cond_dim: self.cond_dim,
        }
    }
    fn reset(&mut self, _seed: u64, _out: &mut Buffers) {
        self.t.iter_mut().for_each(|t| *t = 0);
    }
    fn step(&mut self, actions: &[f32], out: &mut Buffers) -> Result<(), ucnc_rl::EnvError> {
        ucnc_rl::EnvError::check_len("actions", self.n * self.action_dim, actions.len())?;
        self.seen.extend_from_slice(actions);
        self.steps += 1;
        let r = if self.steps > self.switch_after {
            2.0
        } else {
            1.0
        };
        out.rew.iter_mut().for_each(|x| *x = r);
        for i in 0..self.n {
            self.t[i] += 1;
            let ended = self.t[i] == self.len;
            out.trunc[i] = ended && !self.terminate;
            out.term[i] = ended && self.terminate;
            if ended {
                self.t[i] = 0;
            }
        }
        out.fobs = out.obs.iter().map(|o| o + self.final_shift).collect();
        Ok(())
    }
}

/// The episode figures of each update: the count of episodes ended in its rollout and the
/// mean return and length over the recent episodes, by hand on [`ConstEnv`].
#[test]
fn episode_figures_by_hand() {
    let mut env = ConstEnv::new(3, 5);
    let (p, v) = nets();
    let mut t = Trainer::new(cfg(), p, v, env.spec(), 0).unwrap();
    // 8 steps per env per update: episodes end at steps 5, 10, 15, ...
    let rows = common::train_logged(&mut t, &mut env, 2 * 24);
    assert_eq!(rows.len(), 2);
    // update 1 (steps 1-8): one episode per env; update 2 (steps 9-16): two per env
    assert_eq!((rows[0].episodes, rows[1].episodes), (3, 6));
    for m in &rows {
        assert_eq!(m.ep_return_mean, Some(5.0));
        assert_eq!(m.ep_length_mean, Some(5.0));
    }
}

/// Trains two updates on `env` (on the flat path or not, as `flat` says) and checks that the
/// logged action std is the mean of the policy's two standard deviations.
fn train_and_check_action_std<P: ConditionedPolicy, V: policies::ValueFunction>(
    env: &mut ConstEnv,
    p: P,
    v: V,
    flat: bool,
) {
    let mut t = Trainer::new(cfg(), p, v, env.spec(), 0).unwrap();
    assert_eq!(t.uses_flat_path().unwrap(), flat);
    let m = t
        .train(env, 2 * 24, &TrainOptions::default())
        .unwrap()
        .last
        .unwrap();
    let ls = t.policy().log_std().to_vec1::<f32>().unwrap();
    let want = ls.iter().map(|l| l.exp() as f64).sum::<f64>() / 2.0;
    assert!(
        (m.action_std / want - 1.0).abs() < 1e-6,
        "flat {flat}: {} {want}",
        m.action_std
    );
}

/// Conditioning and actions of two dimensions each, on both learner paths: the rollout's
/// length checks use the products `envs x dims`, and the logged action std is the mean of
/// the policy's standard deviations.
#[test]
fn two_dimensional_conditioning_and_actions_train_on_both_paths() {
    use policies::{
        Architecture, CondRange, ConditioningSpec, ForwardBackend, Policy, PolicyConfig,
        ValueConfig, ValueNet,
    };
    let ranges = vec![CondRange::new(0.0, 1.0), CondRange::new(0.0, 1.0)];
    let mut env = ConstEnv::with_dims(3, 5, 2, 2);
    // the candle path (plain MLPs)
    let p = MlpPolicy::new(2, 2, 2, &[8], Activation::Tanh, 0.3, 1).unwrap();
    let v = MlpValue::new(2, 2, &[8], Activation::Tanh, 2).unwrap();
    train_and_check_action_std(&mut env, p, v, false);
    // the raw-buffer path (film*-c and the value network)
    let cond = ConditioningSpec::continuous(ranges.clone());
    let mut p = Policy::new(
        &PolicyConfig::new(Architecture::FilmStarC, 2, 2, cond).with_hidden(8),
        1,
    )
    .unwrap();
    p.set_forward_backend(ForwardBackend::Fused);
    let mut v = ValueNet::new(&ValueConfig::new(2, ranges).with_hidden(8), 2).unwrap();
    v.set_forward_backend(ForwardBackend::Fused);
    train_and_check_action_std(&mut env, p, v, true);
}

/// The rollout samples `mean + std z`: with a near-zero initial mean (output gain 0.01) and
/// `log_std = 0`, the actions of the first rollout have mean about 0 and standard deviation
/// about 1 in every component (256 samples each: within 0.2 of each), for 1 and 2 action
/// dimensions.
#[test]
fn rollout_actions_are_the_mean_plus_std_times_a_standard_normal() {
    for ad in [1, 2] {
        let mut env = ConstEnv::with_dims(4, 5, 1, ad);
        let p = MlpPolicy::new(2, 1, ad, &[16], Activation::Tanh, 0.0, 1).unwrap();
        let v = MlpValue::new(2, 1, &[16], Activation::Tanh, 2).unwrap();
        let cfg = PpoConfig {
            n_steps: 64,
            ..cfg()
        };
        let mut t = Trainer::new(cfg, p, v, env.spec(), 0).unwrap();
        t.train(&mut env, 256, &TrainOptions::default()).unwrap();
        assert_eq!(env.sim.seen.len(), 256 * ad);
        for j in 0..ad {
            let a: Vec<f64> = env
                .sim
                .seen
                .iter()
                .skip(j)
                .step_by(ad)
                .map(|&x| x as f64)
                .collect();
            let mean = a.iter().sum::<f64>() / 256.0;
            let sd = (a.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 255.0).sqrt();
            assert!(
                mean.abs() < 0.2 && (sd - 1.0).abs() < 0.2,
                "dims {ad}, component {j}: mean {mean}, sd {sd}"
            );
        }
    }
}

/// Each env's action comes from its own observation: with `log_std = -10` the first step's
/// actions are the initial policy's means at each env's observation (to 2e-4), and those
/// differ between the envs.
#[test]
fn each_env_acts_on_its_own_observation() {
    for ad in [1, 2] {
        let mut env = ConstEnv::with_dims(4, 5, 1, ad);
        let mk = || MlpPolicy::new(2, 1, ad, &[16], Activation::Tanh, -10.0, 1).unwrap();
        let v = MlpValue::new(2, 1, &[16], Activation::Tanh, 2).unwrap();
        let mut t = Trainer::new(cfg(), mk(), v, env.spec(), 0).unwrap();
        let start = env.out.obs.clone();
        // the update after this first rollout diverges (a std of 5e-5 overflows the ratios)
        // and `train` refuses it; the rollout's actions are what is checked
        assert!(t.train(&mut env, 32, &TrainOptions::default()).is_err());
        let p0 = mk();
        // the initial policy's means at each env's observation (conditioning 0.1), env-major
        let want: Vec<f32> = (0..4)
            .flat_map(|i| {
                let o = Tensor::from_slice(&start[2 * i..2 * i + 2], (1, 2), &Device::Cpu).unwrap();
                let c = Tensor::from_slice(&[0.1f32], (1, 1), &Device::Cpu).unwrap();
                p0.mean(&o, &c)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            })
            .collect();
        assert_eq!(want.len(), 4 * ad);
        for (k, (a, w)) in env.sim.seen.iter().zip(&want).enumerate() {
            assert!((a - w).abs() < 2e-4, "dims {ad}, entry {k}: {a} vs {w}");
        }
        let spread = want.iter().cloned().fold(f32::MIN, f32::max)
            - want.iter().cloned().fold(f32::MAX, f32::min);
        assert!(spread > 2e-3, "{want:?}");
    }
}

/// The logged mean return is over the recent episodes, not the last one: with the reward
/// switched from 1 to 2 per step after 8 steps, the episodes of 5 steps that end by step 16
/// return 5, 7 (3 x 1 + 2 x 2) and 10, three envs each: mean 22/3.
#[test]
fn the_mean_return_is_over_the_recent_episodes() {
    let mut env = ConstEnv::new(3, 5);
    env.sim.switch_after = 8;
    let (p, v) = nets();
    let mut t = Trainer::new(cfg(), p, v, env.spec(), 0).unwrap();
    let s = t.train(&mut env, 2 * 24, &TrainOptions::default()).unwrap();
    let m = s.last.unwrap();
    assert!(
        (m.ep_return_mean.unwrap() - 22.0 / 3.0).abs() < 1e-9,
        "{:?}",
        m.ep_return_mean
    );
}

/// Every parameter of `vars`, flattened in order.
fn flat_weights(vars: Vec<(String, candle_core::Var)>) -> Vec<f32> {
    common::var_values(vars).concat()
}

fn policy_weights<P: ConditionedPolicy>(p: &P) -> Vec<f32> {
    flat_weights(p.named_vars())
}

/// `policy_warmup_updates = 2`: the first two updates train the value network only; the third
/// moves the policy. On both learner paths.
#[test]
fn policy_warmup_freezes_the_policy_for_its_updates_only() {
    use policies::ValueFunction;
    let cfg = PpoConfig {
        policy_warmup_updates: 2,
        ..cfg()
    };
    fn check<P: ConditionedPolicy, V: ValueFunction>(cfg: &PpoConfig, p: P, v: V, flat: bool) {
        let mut env = PointEnv::new(2);
        let mut t = Trainer::new(cfg.clone(), p, v, env.spec(), 0).unwrap();
        assert_eq!(t.uses_flat_path().unwrap(), flat);
        let w0 = policy_weights(t.policy());
        let per_tensor = |v: &V| {
            v.named_vars()
                .into_iter()
                .map(|(name, var)| (name.clone(), flat_weights(vec![(name, var)])))
                .collect::<Vec<_>>()
        };
        let v0 = per_tensor(t.value());
        t.train(&mut env, 2 * 16, &TrainOptions::default()).unwrap();
        assert_eq!(
            policy_weights(t.policy()),
            w0,
            "flat {flat}: frozen for 2 updates"
        );
        // every tensor of the value network trains meanwhile (the first one too: the
        // optimizer's split between the policy's and the value's parameters is exact)
        for ((name, a), (_, b)) in per_tensor(t.value()).iter().zip(&v0) {
            assert_ne!(a, b, "flat {flat}: value tensor {name} trains meanwhile");
        }
        t.train(&mut env, 3 * 16, &TrainOptions::default()).unwrap();
        assert_ne!(
            policy_weights(t.policy()),
            w0,
            "flat {flat}: the third update moves it"
        );
    }
    let (p, v) = nets();
    check(&cfg, p, v, false);
    let (p, v) = fused_nets();
    check(&cfg, p, v, true);
}

/// A film*-c policy and a value network on the fused kernels (the raw-buffer learner path),
/// for [`ConstEnv`] and [`PointEnv`]'s sizes.
fn fused_nets() -> (policies::Policy, policies::ValueNet) {
    use policies::{
        Architecture, CondRange, ConditioningSpec, ForwardBackend, Policy, PolicyConfig,
        ValueConfig, ValueNet,
    };
    let ranges = vec![CondRange::new(0.0, 1.0)];
    let mut p = Policy::new(
        &PolicyConfig::new(
            Architecture::FilmStarC,
            2,
            1,
            ConditioningSpec::continuous(ranges.clone()),
        )
        .with_hidden(8),
        1,
    )
    .unwrap();
    p.set_forward_backend(ForwardBackend::Fused);
    let mut v = ValueNet::new(&ValueConfig::new(2, ranges).with_hidden(8), 2).unwrap();
    v.set_forward_backend(ForwardBackend::Fused);
    (p, v)
}

/// A truncated episode's return is bootstrapped from the value of its final observation; a
/// terminated one's is not. Envs that differ only in the final observation they report train
/// the value network differently if and only if their episodes are truncated. Both paths.
#[test]
fn only_truncated_episodes_bootstrap_from_their_final_observation() {
    fn value_after_one_update<P: ConditionedPolicy, V: policies::ValueFunction>(
        (p, v): (P, V),
        terminate: bool,
        final_shift: f32,
    ) -> Vec<f32> {
        let mut env = ConstEnv::new(2, 3);
        env.sim.terminate = terminate;
        env.sim.final_shift = final_shift;
        let mut t = Trainer::new(cfg(), p, v, env.spec(), 0).unwrap();
        t.train(&mut env, 16, &TrainOptions::default()).unwrap();
        flat_weights(t.value().named_vars())
    }
    for flat in [false, true] {
        let run = |terminate, shift| {
            if flat {
                value_after_one_update(fused_nets(), terminate, shift)
            } else {
                value_after_one_update(nets(), terminate, shift)
            }
        };
        assert_ne!(
            run(false, 0.0),
            run(false, 5.0),
            "flat {flat}: a truncated episode's final observation is valued"
        );
        assert_eq!(
            run(true, 0.0),
            run(true, 5.0),
            "flat {flat}: a terminated episode's final observation is ignored"
        );
    }
}

/// The run description set before training comes back after a resume, and the trainer
/// knows the checkpoint it wrote and the one it was resumed from.
#[test]
fn run_config_and_checkpoint_path_survive_a_resume() {
    let dir = tempfile::tempdir().unwrap();
    let mut env = PointEnv::new(2);
    let (p, v) = nets();
    let mut t = Trainer::new(cfg(), p, v, env.spec(), 0).unwrap();
    assert_eq!(t.checkpoint_path(), None);
    t.set_run_config("lr = 3\n");
    t.train(&mut env, 16, &common::checkpoints(dir.path(), 0, None))
        .unwrap();
    let ckpt = dir.path().join(ucnc_rl::CHECKPOINT_FILE);
    assert_eq!(t.checkpoint_path(), Some(ckpt.as_path()));
    let (p, v) = nets();
    let r = Trainer::resume(&ckpt, p, v, env.spec()).unwrap();
    assert_eq!(r.resumed_run_config(), Some("lr = 3\n"));
    assert_eq!(r.checkpoint_path(), Some(ckpt.as_path()));
}

/// A non-finite parameter is reported by `check_finite_state`, naming the parameter.
#[test]
fn check_finite_state_names_a_non_finite_parameter() {
    let env = PointEnv::new(2);
    let (p, v) = nets();
    let t = Trainer::new(cfg(), p, v, env.spec(), 0).unwrap();
    t.check_finite_state().unwrap();
    let (p, v) = nets();
    p.log_std
        .set(&Tensor::from_slice(&[f32::NAN], 1, &Device::Cpu).unwrap())
        .unwrap();
    match Trainer::new(cfg(), p, v, env.spec(), 0) {
        Ok(t) => {
            let e = t.check_finite_state().unwrap_err().to_string();
            assert!(e.contains("NaN"), "{e}");
        }
        Err(e) => assert!(e.to_string().contains("NaN"), "{e}"),
    }
}

/// The logged value loss is the mean over minibatches and epochs: with a learning rate of
/// 1e-12 the networks do not move, so every minibatch of equal size scores the same
/// function, and the mean over 4 minibatches x 3 epochs equals the one-minibatch,
/// one-epoch figure (the full batch's loss); the KL and the clip fraction are 0.
#[test]
fn logged_losses_are_means_over_minibatches_and_epochs() {
    let run = |num_minibatches: usize, n_epochs: usize| {
        let cfg = PpoConfig {
            n_steps: 16,
            num_minibatches,
            n_epochs,
            learning_rate: 1e-12,
            ..cfg()
        };
        let mut env = PointEnv::new(2);
        let (p, v) = nets();
        let mut t = Trainer::new(cfg, p, v, env.spec(), 0).unwrap();
        t.train(&mut env, 32, &TrainOptions::default())
            .unwrap()
            .last
            .unwrap()
    };
    let (one, many) = (run(1, 1), run(4, 3));
    assert_eq!((one.epochs, many.epochs), (1, 3));
    assert!(one.value_loss > 0.0);
    assert!(
        (many.value_loss / one.value_loss - 1.0).abs() < 1e-5,
        "{} vs {}",
        many.value_loss,
        one.value_loss
    );
    for m in [&one, &many] {
        assert!(m.approx_kl.abs() < 1e-9 && m.clip_fraction == 0.0, "{m:?}");
        assert!(m.policy_loss.abs() < 1e-5, "{m:?}");
    }
}

/// An env whose observation buffer has the wrong length is refused with a shape error
/// rather than read out of bounds or silently.
#[test]
fn an_env_returning_the_wrong_number_of_observations_is_refused() {
    let mut env = ConstEnv::new(2, 5);
    env.out.obs.pop();
    let (p, v) = nets();
    let mut t = Trainer::new(cfg(), p, v, env.spec(), 0).unwrap();
    let e = t
        .train(&mut env, 16, &TrainOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("observations"), "{e}");
}
