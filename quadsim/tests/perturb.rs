//! Model error, command latency, observation noise, domain randomization and the env
//! snapshot, each checked against an independent computation.

use approx::assert_relative_eq;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ucnc_quadsim::math::rotation_matrix;
use ucnc_quadsim::*;

mod common;
use common::{hover_biased_actions, reset_vec_env, time_limited};

/// A model without residual aerodynamics (so constant-thrust motion is a parabola).
fn no_residual() -> QuadParams {
    QuadParams {
        residual: ResidualCoeffs::zero(),
        ..QuadParams::default()
    }
}

fn cfg_with(f: impl FnOnce(&mut EnvConfig)) -> EnvConfig {
    let mut c = EnvConfig {
        params: no_residual(),
        episode_time_limit: 2.0,
        ..EnvConfig::default()
    };
    c.conditioning.sampling = ConditioningSampling::Fixed {
        twr: 4.5,
        view_offset_deg: 0.0,
    };
    f(&mut c);
    c
}

/// An env at rest in open air above the Split-S start, motors at the model's hover speed.
fn env_in_open_air(cfg: EnvConfig) -> RaceEnv {
    let mut env = RaceEnv::new(cfg).unwrap();
    let hover = env.config().params.hover_motor_speed();
    env.reset_to_state(QuadState::at_rest(Vector3::new(0.0, 0.0, 5.0), hover), 0);
    env
}

/// Vertical acceleration (m/s^2) of a plant under a constant collective command `c`, no
/// drag: `s_cl m_model c / (s_m m_model) - g`.
fn run_vertical(model_error: ModelError, steps: usize) -> (f64, f64, f64) {
    let mut env = env_in_open_air(cfg_with(|c| c.model_error = model_error));
    let c_max = env.c_max();
    let g = env.config().params.gravity;
    let a0 = (2.0 * g / c_max - 1.0) as f32;
    let c = (a0 as f64 + 1.0) * 0.5 * c_max;
    for _ in 0..steps {
        let r = env.step(&[a0, 0.0, 0.0, 0.0]);
        assert!(!r.terminated);
    }
    (env.state().vel_world.z, env.state().pos_world.z, c)
}

#[test]
fn heavier_or_weaker_plant_sinks_at_the_analytic_rate() {
    let g = 9.81;
    let t = 0.5;
    for (err, s_cl, s_m) in [
        (ModelError::default(), 1.0, 1.0),
        (
            ModelError {
                mass: 1.1,
                ..ModelError::default()
            },
            1.0,
            1.1,
        ),
        (
            ModelError {
                thrust_coeff: 0.9,
                ..ModelError::default()
            },
            0.9,
            1.0,
        ),
    ] {
        let (vz, z, c) = run_vertical(err, 25);
        let a = s_cl * c / s_m - g;
        // (1e-7: the start motor speed is the hover speed, the command c differs from g by
        // the f32 rounding of the action, a motor transient of order 1e-8 m/s)
        assert_relative_eq!(vz, a * t, epsilon = 1e-7);
        assert_relative_eq!(z, 5.0 + 0.5 * a * t * t, epsilon = 1e-7);
    }
    // the heavier plant does sink, by g (1/1.1 - 1) t^2 / 2 = 0.111 m in 0.5 s
    let (_, z, _) = run_vertical(
        ModelError {
            mass: 1.1,
            ..ModelError::default()
        },
        25,
    );
    assert!(z < 4.9, "{z}");
}

#[test]
fn model_error_changes_the_plant_not_the_controller_or_action_map() {
    let cfg = cfg_with(|c| {
        c.params = QuadParams::default();
        c.model_error.mass = 1.1;
        c.model_error.residual.fx = 0.0;
        c.model_error.rate_gains = [2.0, 1.0, 1.0];
    });
    let model = cfg.params.clone();
    let env = RaceEnv::new(cfg).unwrap();
    let q = env.quadrotor();
    assert_eq!(q.params().mass, model.mass * 1.1);
    assert_eq!(q.params().residual.fx, [0.0; 5]);
    assert_eq!(q.params().residual.fy, model.residual.fy);
    // action mapping and controller saturation keep the model's c_max
    assert_eq!(env.c_max(), model.c_max());
    assert_eq!(q.controller().c_max(), model.c_max());
}

/// The env's trajectory with latency `l` equals ticks of `Quadrotor::step_ctbr` where the
/// command of policy step `k` is active from tick `k S + l` on, and the hover command before.
#[test]
fn latency_delays_each_command_by_exactly_l_physics_steps() {
    for l in [1usize, 7, 20, 45] {
        let cfg = cfg_with(|c| {
            c.params = QuadParams::default();
            c.action_latency_steps = l;
        });
        let mut env = env_in_open_air(cfg.clone());
        assert_eq!(env.action_latency_steps(), l);
        let quad = Quadrotor::new(cfg.params.clone()).unwrap();
        let s_per = cfg.substeps();
        let dt = cfg.physics_dt;
        let rate_max = quad.controller().rate_max();
        let mut rng = ChaCha8Rng::seed_from_u64(l as u64);
        let mut cmds: Vec<(f64, Vector3<f64>)> = Vec::new();
        let mut manual = *env.state();
        for k in 0..12 {
            let a = [
                -0.45 + 0.2 * (rng.gen::<f32>() - 0.5),
                0.4 * (rng.gen::<f32>() - 0.5),
                0.4 * (rng.gen::<f32>() - 0.5),
                0.4 * (rng.gen::<f32>() - 0.5),
            ];
            cmds.push((
                (a[0] as f64 + 1.0) * 0.5 * env.c_max(),
                Vector3::new(
                    a[1] as f64 * rate_max.x,
                    a[2] as f64 * rate_max.y,
                    a[3] as f64 * rate_max.z,
                ),
            ));
            let r = env.step(&a);
            assert!(!r.terminated);
            for j in 0..s_per {
                let t = k * s_per + j;
                let (c, w) = if t >= l {
                    cmds[(t - l) / s_per]
                } else {
                    (cfg.params.gravity, Vector3::zeros())
                };
                quad.step_ctbr(&mut manual, c, &w, dt);
            }
            assert_eq!(*env.state(), manual, "latency {l}, step {k}");
        }
    }
}

/// The spread of one kind of observation noise.
type NoiseField = fn(&mut ObservationNoise) -> &mut f64;

#[test]
fn observation_noise_has_the_configured_spread_and_leaves_the_flight_alone() {
    let sd = 0.05;
    let run = |noise: ObservationNoise| {
        let mut env = env_in_open_air(cfg_with(|c| {
            c.params = QuadParams::default();
            c.observation_noise = noise;
            c.episode_time_limit = 100.0;
        }));
        env.reset_with_stream(9, 0);
        let hover = env.config().params.hover_motor_speed();
        env.reset_to_state(QuadState::at_rest(Vector3::new(0.0, 0.0, 5.0), hover), 0);
        let mut rows = Vec::new();
        for k in 0..600 {
            // gentle oscillating commands, no crash
            let a = [-0.56, 0.05 * ((k as f32) * 0.1).sin(), 0.0, 0.0];
            let r = env.step(&a);
            rows.push((env.observation(), *env.state(), r.reward));
        }
        rows
    };
    let clean = run(ObservationNoise::default());
    // each spread on its own: the noise's field
    let fields: [(&str, NoiseField); 4] = [
        ("position", |n| &mut n.position),
        ("velocity", |n| &mut n.velocity),
        ("body_rates", |n| &mut n.body_rates),
        ("attitude", |n| &mut n.attitude),
    ];
    for (which, field) in fields {
        let mut noise = ObservationNoise::default();
        *field(&mut noise) = sd;
        let noisy = run(noise);
        let mut diffs = Vec::new();
        for ((o0, s0, r0), (o1, s1, r1)) in clean.iter().zip(&noisy) {
            // the true flight and its reward do not see the noise
            assert_eq!(s0, s1, "{which}");
            assert_eq!(r0, r1, "{which}");
            match which {
                "position" => diffs.extend((0..3).map(|i| (o1[i] - o0[i]) as f64)),
                "velocity" => diffs.extend((3..6).map(|i| (o1[i] - o0[i]) as f64)),
                "body_rates" => diffs.extend((15..18).map(|i| (o1[i] - o0[i]) as f64)),
                _ => {
                    // angle between the observed and the true attitude: E[angle^2] = 3 sd^2
                    let r_obs = nalgebra::Matrix3::from_row_slice(
                        &o1[6..15].iter().map(|x| *x as f64).collect::<Vec<_>>(),
                    );
                    let r_true = rotation_matrix(&s1.q_world_body);
                    let c = (((r_true.transpose() * r_obs).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
                    diffs.push(c.acos() / 3f64.sqrt());
                }
            }
        }
        let n = diffs.len() as f64;
        let rms = (diffs.iter().map(|d| d * d).sum::<f64>() / n).sqrt();
        assert!((rms / sd - 1.0).abs() < 0.1, "{which}: rms {rms} vs {sd}");
        if which != "attitude" {
            let mean = diffs.iter().sum::<f64>() / n;
            assert!(mean.abs() < 4.0 * sd / n.sqrt(), "{which}: mean {mean}");
        }
    }
}

#[test]
fn randomization_draws_a_plant_per_episode_without_touching_other_draws() {
    let base = time_limited(1.0);
    let rnd = EnvConfig {
        randomization: Randomization {
            mass: [0.9, 1.1],
            residual: [0.0, 2.0],
            action_latency_steps: [0, 30],
            ..Randomization::default()
        },
        ..base.clone()
    };
    let mut a = RaceEnv::new(base).unwrap();
    let mut b = RaceEnv::new(rnd).unwrap();
    a.reset_with_stream(5, 3);
    b.reset_with_stream(5, 3);
    let model_mass = a.config().params.mass;
    let mut masses = Vec::new();
    let mut latencies = Vec::new();
    for _ in 0..40 {
        // the conditioning and the reset state come from the main stream, unchanged
        assert_eq!(a.conditioning(), b.conditioning());
        assert_eq!(a.state(), b.state());
        assert_eq!(a.quadrotor().params().mass, model_mass);
        let m = b.quadrotor().params().mass;
        assert!((0.9 * model_mass..=1.1 * model_mass).contains(&m));
        assert_relative_eq!(b.plant_factors().mass, m / model_mass, epsilon = 1e-15);
        masses.push(m);
        latencies.push(b.action_latency_steps());
        a.reset_episode();
        b.reset_episode();
    }
    masses.dedup();
    assert!(masses.len() > 30, "a new plant every episode");
    // residual_all scales every coefficient of an episode by one common factor
    let mut c = RaceEnv::new(EnvConfig {
        randomization: Randomization {
            residual_all: [0.0, 2.0],
            ..Randomization::default()
        },
        ..EnvConfig::default()
    })
    .unwrap();
    let model = c.config().params.residual;
    for _ in 0..20 {
        c.reset_episode();
        let r = &c.quadrotor().params().residual;
        let s = r.fx[1] / model.fx[1];
        assert!((0.0..=2.0).contains(&s));
        assert_relative_eq!(r.fy[1], model.fy[1] * s, epsilon = 1e-12);
        assert_relative_eq!(r.fz[2], model.fz[2] * s, epsilon = 1e-12);
    }
    assert!(latencies.iter().all(|l| *l <= 30));
    assert!(latencies.iter().any(|l| *l != latencies[0]));
}

#[test]
fn randomization_probability_leaves_that_share_of_episodes_nominal() {
    let cfg = EnvConfig {
        episode_time_limit: 1.0,
        randomization: Randomization {
            probability: 0.25,
            mass: [0.9, 1.1],
            ..Randomization::default()
        },
        ..EnvConfig::default()
    };
    let mut env = RaceEnv::new(cfg).unwrap();
    let n = 2000;
    let mut nominal = 0;
    for _ in 0..n {
        env.reset_episode();
        if env.plant_factors().mass == 1.0 {
            nominal += 1;
            assert_eq!(env.quadrotor().params().mass, env.config().params.mass);
        }
    }
    // binomial(2000, 0.75): mean 1500, sd 19
    assert!((1420..=1580).contains(&nominal), "{nominal}");
    let never = Randomization {
        probability: 0.0,
        mass: [0.9, 1.1],
        ..Randomization::default()
    };
    assert!(!never.is_active());
}

#[test]
fn eval_config_drops_randomization_but_keeps_model_error() {
    let cfg = EnvConfig {
        model_error: ModelError {
            mass: 1.05,
            ..ModelError::default()
        },
        action_latency_steps: 3,
        thrust_adaptation: ThrustAdaptation {
            enabled: true,
            ..Default::default()
        },
        randomization: Randomization {
            mass: [0.9, 1.1],
            ..Randomization::default()
        },
        ..EnvConfig::default()
    };
    let e = cfg.without_randomization();
    assert!(!e.randomization.is_active());
    assert_eq!(e.model_error, cfg.model_error);
    assert_eq!(e.action_latency_steps, 3);
}

fn everything_on() -> EnvConfig {
    EnvConfig {
        episode_time_limit: 1.0,
        observation_noise: ObservationNoise {
            position: 0.02,
            velocity: 0.05,
            attitude: 0.01,
            body_rates: 0.05,
        },
        action_latency_steps: 3,
        randomization: Randomization {
            mass: [0.9, 1.1],
            inertia: [0.8, 1.2],
            motor_time_constant: [0.5, 1.5],
            residual: [0.0, 2.0],
            action_latency_steps: [0, 30],
            ..Randomization::default()
        },
        ..EnvConfig::default()
    }
}

fn record(env: &mut RaceVecEnv, rng: &mut ChaCha8Rng, steps: usize) -> Vec<(Vec<f32>, Vec<f32>)> {
    (0..steps)
        .map(|_| {
            let a = hover_biased_actions(rng, env.spec().num_envs * 4, [0.3, 0.3]);
            env.step(&a).unwrap();
            let mut flags: Vec<f32> = env.rewards().to_vec();
            flags.extend(env.terminated().iter().map(|t| *t as u8 as f32));
            flags.extend(env.truncated().iter().map(|t| *t as u8 as f32));
            // final observations are defined only where an episode ended
            let od = env.spec().obs_dim;
            for i in 0..env.spec().num_envs {
                if env.terminated()[i] || env.truncated()[i] {
                    flags.extend_from_slice(&env.final_observations()[i * od..(i + 1) * od]);
                }
            }
            (env.observations().to_vec(), flags)
        })
        .collect()
}

#[test]
fn snapshot_restore_continues_bit_for_bit_with_everything_on() {
    let cfg = everything_on();
    let mut env = reset_vec_env(&cfg, 6, 11);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    record(&mut env, &mut rng, 70);
    let snap = env.snapshot();
    let bytes = bincode::serialize(&snap).unwrap();
    let mut rng_after = rng.clone();
    let want = record(&mut env, &mut rng, 120);

    let mut fresh = reset_vec_env(&cfg, 6, 999);
    let back: RaceVecEnvSnapshot = bincode::deserialize(&bytes).unwrap();
    assert_eq!(back, snap);
    fresh.restore(&back).unwrap();
    let got = record(&mut fresh, &mut rng_after, 120);
    assert_eq!(got, want);
}

/// Regression: an env whose randomized latency went from > 0 to 0 kept its old command
/// pipeline, and its snapshot was then refused on restore.
#[test]
fn snapshot_restores_after_the_latency_drops_to_zero() {
    let cfg = EnvConfig {
        episode_time_limit: 1.0,
        randomization: Randomization {
            action_latency_steps: [0, 2],
            ..Randomization::default()
        },
        ..EnvConfig::default()
    };
    let mut env = RaceEnv::new(cfg.clone()).unwrap();
    let mut seen = (false, false);
    for _ in 0..200 {
        let before = env.action_latency_steps();
        env.reset_episode();
        if before > 0 && env.action_latency_steps() == 0 {
            seen.0 = true;
            let snap = env.snapshot();
            let mut other = RaceEnv::new(cfg.clone()).unwrap();
            other.restore(&snap).unwrap();
            assert_eq!(other.snapshot(), snap);
            seen.1 = true;
        }
    }
    assert!(seen.0 && seen.1, "a latency drop to 0 was drawn");
}

#[test]
fn snapshot_refuses_another_config_or_size_and_changes_nothing() {
    let cfg = everything_on();
    let env = RaceVecEnv::new(cfg.clone(), 3).unwrap();
    let snap = env.snapshot();
    let mut other = RaceVecEnv::new(
        EnvConfig {
            action_latency_steps: 4,
            ..cfg.clone()
        },
        3,
    )
    .unwrap();
    let before = other.observations().to_vec();
    let e = other.restore(&snap).unwrap_err().to_string();
    assert!(e.contains("different env config"), "{e}");
    assert_eq!(other.observations(), &before[..]);
    let mut bigger = RaceVecEnv::new(cfg, 4).unwrap();
    let e = bigger.restore(&snap).unwrap_err().to_string();
    assert!(e.contains("3 envs"), "{e}");
}

#[test]
fn snapshot_of_corrupted_bytes_is_an_error_not_a_panic() {
    let env = RaceVecEnv::new(everything_on(), 2).unwrap();
    let bytes = bincode::serialize(&env.snapshot()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for _ in 0..200 {
        let mut b = bytes.clone();
        let cut = rng.gen_range(0..b.len());
        if rng.gen::<bool>() {
            b.truncate(cut);
        } else {
            b[cut] ^= 1 << rng.gen_range(0..8);
        }
        // bincode's size limit stops absurd lengths before they allocate
        let opts = bincode::DefaultOptions::new()
            .with_fixint_encoding()
            .allow_trailing_bytes()
            .with_limit(bytes.len() as u64 * 2);
        use bincode::Options;
        if let Ok(snap) = opts.deserialize::<RaceVecEnvSnapshot>(&b) {
            let mut e = RaceVecEnv::new(everything_on(), 2).unwrap();
            if e.restore(&snap).is_ok() {
                // whatever was restored can be stepped
                for _ in 0..60 {
                    e.step(&[-0.5, 0.0, 0.0, 0.0].repeat(2)).unwrap();
                }
            }
        }
    }
}

/// Hovers `steps` policy steps at the command `c = g` on a plant with `model_error`; returns
/// the env (its state and estimate).
fn hover_with_adaptation(model_error: ModelError, adapt: bool, steps: usize) -> RaceEnv {
    hover_with_adaptation_and_latency(model_error, adapt, steps, 0)
}

/// [`hover_with_adaptation`] with the command delayed by `latency` physics steps.
fn hover_with_adaptation_and_latency(
    model_error: ModelError,
    adapt: bool,
    steps: usize,
    latency: usize,
) -> RaceEnv {
    let mut env = env_in_open_air(cfg_with(|c| {
        c.params = QuadParams::default();
        c.model_error = model_error;
        c.thrust_adaptation.enabled = adapt;
        c.action_latency_steps = latency;
        c.episode_time_limit = 10.0;
    }));
    let a0 = (2.0 * env.config().params.gravity / env.c_max() - 1.0) as f32;
    for _ in 0..steps {
        let r = env.step(&[a0, 0.0, 0.0, 0.0]);
        assert!(!r.terminated, "{:?}", r.crash);
    }
    env
}

/// A plant 10 % heavier and 10 % weaker than the model: thrust scale `k = 0.9 / 1.1`.
fn heavier_and_weaker() -> ModelError {
    ModelError {
        mass: 1.1,
        thrust_coeff: 0.9,
        ..ModelError::default()
    }
}

#[test]
fn thrust_adaptation_learns_the_plants_thrust_scale_and_stops_the_sink() {
    let err = heavier_and_weaker();
    let k = 0.9 / 1.1;
    let off = hover_with_adaptation(err.clone(), false, 100);
    assert_eq!(off.thrust_scale(), 1.0);
    // without it the plant falls at g (1 - k) = 1.78 m/s^2 less the residual's vertical drag:
    // over 2 m in 2 s
    assert!(
        off.state().pos_world.z < 5.0 - 2.0,
        "{}",
        off.state().pos_world.z
    );
    let mut on = hover_with_adaptation(err.clone(), true, 100);
    assert_relative_eq!(on.thrust_scale(), k, max_relative = 1e-3);
    // it sinks only while the estimate converges (tau = 0.1 s, about 0.2 m/s lost, which
    // the vertical drag then takes away): under 0.5 m, and no longer sinking at the end
    let z = on.state().pos_world.z;
    assert!(z > 4.5 && z < 5.0, "{z}");
    // the vertical acceleration over 0.2 s more: only the vertical drag slowing the
    // remaining sink (0.42 N s/m * 0.1 m/s / 0.89 kg = 0.05 m/s^2 upward), against the
    // unadapted -1.78 m/s^2
    let vz = on.state().vel_world.z;
    let a0 = (2.0 * on.config().params.gravity / on.c_max() - 1.0) as f32;
    for _ in 0..10 {
        on.step(&[a0, 0.0, 0.0, 0.0]);
    }
    let accel = (on.state().vel_world.z - vz) / 0.2;
    assert!((0.0..0.1).contains(&accel), "{accel}");
}

#[test]
fn thrust_adaptation_compensates_the_delayed_command_too() {
    let err = heavier_and_weaker();
    for latency in [7, 30] {
        let on = hover_with_adaptation_and_latency(err.clone(), true, 100, latency);
        assert_relative_eq!(on.thrust_scale(), 0.9 / 1.1, max_relative = 1e-3);
        // the delayed command reaches the controller divided by k_hat as the undelayed one
        // does: the same sink of under 0.5 m (test above), against over 2 m without it
        let z = on.state().pos_world.z;
        assert!(z > 4.5 && z < 5.0, "latency {latency}: z = {z}");
    }
}

#[test]
fn thrust_adaptation_stays_at_one_on_the_nominal_plant_in_a_manoeuvre() {
    let mut env = env_in_open_air(cfg_with(|c| {
        c.params = QuadParams::default();
        c.thrust_adaptation.enabled = true;
        c.episode_time_limit = 10.0;
    }));
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut worst = 0.0f64;
    let climb = (2.0 * 1.3 * env.config().params.gravity / env.c_max() - 1.0) as f32;
    for i in 0..40 {
        // a climb at 1.3 g with random rate commands, residual aerodynamics on
        let a: [f32; 4] = [
            climb,
            rng.gen_range(-0.1..0.1),
            rng.gen_range(-0.1..0.1),
            rng.gen_range(-0.2..0.2),
        ];
        let r = env.step(&a);
        assert!(!r.terminated, "step {i}: {:?}", r.crash);
        worst = worst.max((env.thrust_scale() - 1.0).abs());
    }
    // only the tick-sampled (rectangle-rule) prediction against the exact velocity change
    // differs: O(dt) of the motor and attitude transients
    assert!(worst < 0.01, "{worst}");
}

#[test]
fn thrust_adaptation_off_leaves_every_flight_bit_for_bit() {
    let err = ModelError {
        mass: 1.1,
        ..ModelError::default()
    };
    let a = hover_with_adaptation(err.clone(), false, 30);
    let mut cfg_b = a.config().clone();
    cfg_b.thrust_adaptation = ThrustAdaptation {
        time_constant: 0.5,
        ..Default::default()
    };
    let mut b = env_in_open_air(cfg_b);
    let a0 = (2.0 * b.config().params.gravity / b.c_max() - 1.0) as f32;
    for _ in 0..30 {
        b.step(&[a0, 0.0, 0.0, 0.0]);
    }
    assert_eq!(a.state(), b.state());
}

#[test]
fn observation_history_holds_the_last_steps_observed_motion_and_actions_newest_first() {
    let k = 3;
    let mut cfg = cfg_with(|c| {
        c.params = QuadParams::default();
        c.observation.history = k;
        c.episode_time_limit = 10.0;
        c.observation_noise = ObservationNoise {
            velocity: 0.05,
            body_rates: 0.05,
            ..ObservationNoise::default()
        };
    });
    let base = cfg.observation.dim() - 10 * k;
    assert_eq!(cfg.observation.dim(), 46 + 30);
    let mut env = env_in_open_air(cfg.clone());
    // at the start every entry is the first observation's motion with a zero action
    let o0 = env.observation();
    let motion0: Vec<f32> = [&o0[3..6], &o0[15..18]].concat();
    for j in 0..k {
        let e = &o0[base + 10 * j..base + 10 * (j + 1)];
        assert_eq!(&e[..6], &motion0[..]);
        assert_eq!(&e[6..], &[0.0; 4]);
    }
    let mut seen = vec![motion0];
    let mut acts = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for _ in 0..5 {
        let a: [f32; 4] = [
            rng.gen_range(-0.6..-0.4),
            rng.gen_range(-0.1..0.1),
            rng.gen_range(-0.1..0.1),
            rng.gen_range(-0.1..0.1),
        ];
        env.step(&a);
        acts.push(a);
        let o = env.observation();
        // entry j: the observation j + 1 steps ago (velocity and rates as observed, noise
        // included) and the action chosen on it
        for j in 0..k.min(acts.len()) {
            let e = &o[base + 10 * j..base + 10 * (j + 1)];
            assert_eq!(&e[..6], &seen[seen.len() - 1 - j][..], "entry {j}");
            assert_eq!(&e[6..], &acts[acts.len() - 1 - j][..], "entry {j}");
        }
        seen.push([&o[3..6], &o[15..18]].concat());
    }
    // the snapshot carries it; another history length refuses it
    let snap = env.snapshot();
    let mut other = env_in_open_air(cfg.clone());
    other.restore(&snap).unwrap();
    assert_eq!(other.observation(), env.observation());
    cfg.observation.history = 2;
    let mut shorter = env_in_open_air(cfg.clone());
    let e = shorter.restore(&snap).unwrap_err().to_string();
    assert!(e.contains("history"), "{e}");
    cfg.observation.history = 51;
    let e = cfg.validate().unwrap_err().to_string();
    assert!(e.contains("observation.history"), "{e}");
}

/// A drag change described in `params` flies bit for bit as the same change left unmodelled
/// once the thrust adaptation keeps the policy's reference drag
/// (`ThrustAdaptation::reference_residual`, which `EnvConfig::recorded_for_policy` writes):
/// the plant is the same and the estimator pulls it back to the same reference. Without the
/// reference the described change moves the estimator's prediction instead, and the flights
/// differ (the cause of the "correct description flies worse" crashes, RESULTS.md "Your own
/// airframe").
#[test]
fn a_described_drag_change_flies_as_the_unmodelled_one_with_the_reference_recorded() {
    let scale = ResidualScale {
        fx: 0.0,
        fz: 2.0,
        ..ResidualScale::default()
    };
    let trained = cfg_with(|c| {
        c.params = QuadParams::default();
        c.thrust_adaptation.enabled = true;
        c.conditioning.sampling = ConditioningSampling::Fixed {
            twr: 2.5,
            view_offset_deg: 0.0,
        };
    })
    .recorded_for_policy();
    assert_eq!(
        trained.thrust_adaptation.reference_residual,
        Some(QuadParams::default().residual)
    );
    let unmodelled = EnvConfig {
        model_error: ModelError {
            residual: scale,
            ..ModelError::default()
        },
        ..trained.clone()
    };
    let described = |c: &EnvConfig| {
        let mut c = c.clone();
        c.params.residual = c.params.residual.scaled_by(&scale.coeffs());
        c
    };
    let fly = |cfg: EnvConfig| {
        let mut env = RaceEnv::new(cfg).unwrap();
        env.reset_at_start();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut out = Vec::new();
        for _ in 0..60 {
            let a: [f32; 4] = [
                rng.gen_range(0.0..0.6),
                rng.gen_range(-0.2..0.2),
                rng.gen_range(-0.2..0.2),
                0.0,
            ];
            env.step(&a);
            out.push((env.observation(), env.thrust_scale()));
        }
        out
    };
    let reference = fly(unmodelled);
    assert!(reference.iter().any(|(_, k)| (k - 1.0).abs() > 1e-3));
    assert_eq!(fly(described(&trained)), reference);
    let mut unrecorded = described(&trained);
    unrecorded.thrust_adaptation.reference_residual = None;
    assert_ne!(fly(unrecorded), reference);
}

/// Described airframes over every factor the randomization draws, a model error on top and
/// the airframe figures in the observation.
fn described_everywhere() -> EnvConfig {
    EnvConfig {
        episode_time_limit: 1.0,
        thrust_action_max: Some(QuadParams::default().c_max()),
        observation: ObservationConfig {
            airframe: Toggle::On,
            latency: Toggle::On,
            ..ObservationConfig::default()
        },
        action_latency_steps: 4,
        model_error: ModelError {
            mass: 1.05,
            residual: ResidualScale {
                fx: 1.5,
                ..ResidualScale::default()
            },
            ..ModelError::default()
        },
        conditioning: ConditioningConfig {
            sampling: ConditioningSampling::Fixed {
                twr: 3.0,
                view_offset_deg: 0.0,
            },
            ..ConditioningConfig::default()
        },
        randomization: Randomization {
            described: true,
            mass: [0.85, 1.15],
            inertia: [0.7, 1.3],
            thrust_coeff: [0.85, 1.15],
            torque_coeff: [0.8, 1.2],
            motor_time_constant: [0.5, 1.6],
            rate_gains: [0.8, 1.2],
            residual: [0.5, 1.5],
            residual_all: [0.0, 2.0],
            action_latency_steps: [0, 25],
            ..Randomization::default()
        },
        ..EnvConfig::default()
    }
}

/// Observations, rewards and thrust ceilings of `env` flown from `start` by seeded actions.
fn flown_from(env: &mut RaceEnv, start: QuadState) -> Vec<(Vec<f32>, f32, f64)> {
    env.reset_to_state(start, 0);
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let mut out = vec![(env.observation(), 0.0, env.c_max())];
    for _ in 0..50 {
        let a: [f32; 4] = [
            rng.gen_range(-0.2..0.9),
            rng.gen_range(-0.3..0.3),
            rng.gen_range(-0.3..0.3),
            rng.gen_range(-0.2..0.2),
        ];
        let r = env.step(&a);
        out.push((env.observation(), r.reward, env.c_max()));
    }
    out
}

/// The described airframe an episode's drawn factors make: `params` times them, rate gains
/// included (what `robustness --apply-to airframe` writes into `[params]`).
fn described_airframe(cfg: &EnvConfig, f: &PlantFactors) -> QuadParams {
    let (body, ctrl) = f.apply(&cfg.params);
    QuadParams {
        rate_gains: ctrl.rate_gains,
        ..body
    }
}

#[test]
fn a_described_draw_flies_as_that_airframe_written_into_params() {
    let cfg = described_everywhere();
    let mut drawn = RaceEnv::new(cfg.clone()).unwrap();
    let start = *drawn.state();
    for seed in 0..4 {
        drawn.reset(seed);
        let want = flown_from(&mut drawn, start);
        let f = drawn.plant_factors().clone();
        assert!(f.mass != 1.0 && f.inertia[2] != 1.0, "a draw: {f:?}");
        let airframe = described_airframe(&cfg, &f);
        assert_eq!(
            drawn.airframe_figures(),
            airframe_figures(&airframe).map(|x| x as f32)
        );
        // the drawn latency is known too: the configured 4 steps plus the draw
        let latency = drawn.action_latency_steps();
        assert!(latency >= 4);
        let r = drawn.observation_layout().range(ObsBlock::LATENCY).unwrap();
        assert_eq!(want[0].0[r], [(latency as f64 * 0.001) as f32]);
        let written = EnvConfig {
            params: airframe.clone(),
            randomization: Randomization::default(),
            action_latency_steps: latency,
            ..cfg.clone()
        };
        let mut env = RaceEnv::new(written).unwrap();
        let got = flown_from(&mut env, start);
        assert_eq!(got, want, "seed {seed}");
        // the model error still acts on top: the same airframe without it flies otherwise
        let exact = EnvConfig {
            params: airframe,
            randomization: Randomization::default(),
            action_latency_steps: latency,
            model_error: ModelError::default(),
            ..cfg.clone()
        };
        assert_ne!(flown_from(&mut RaceEnv::new(exact).unwrap(), start), want);
    }
}

#[test]
fn unmodelled_draws_keep_the_models_controller_figures_and_ceiling() {
    let mut cfg = described_everywhere();
    cfg.randomization.described = false;
    let mut env = RaceEnv::new(cfg.clone()).unwrap();
    let base = airframe_figures(&cfg.params).map(|x| x as f32);
    let mut extra = 0;
    for seed in 0..3 {
        env.reset(seed);
        assert!(env.plant_factors().mass != 1.05);
        assert_eq!(env.airframe_figures(), base);
        assert_eq!(env.c_max(), cfg.params.c_max());
        let obs = env.observation();
        let r = env.observation_layout().range(ObsBlock::AIRFRAME).unwrap();
        assert_eq!(&obs[r], &base[..]);
        // an unmodelled latency draw is not told: the block shows the configured 4 ms
        extra += env.action_latency_steps() - 4;
        let r = env.observation_layout().range(ObsBlock::LATENCY).unwrap();
        assert_eq!(obs[r], [0.004f32]);
    }
    assert!(extra > 0);
}

#[test]
fn described_draws_snapshot_and_restore_bit_for_bit() {
    let cfg = described_everywhere();
    let mut env = reset_vec_env(&cfg, 5, 3);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    record(&mut env, &mut rng, 60);
    let snap = env.snapshot();
    let mut rng_after = rng.clone();
    let want = record(&mut env, &mut rng, 90);
    let mut fresh = reset_vec_env(&cfg, 5, 77);
    fresh.restore(&snap).unwrap();
    assert_eq!(record(&mut fresh, &mut rng_after, 90), want);
}

#[test]
fn described_draws_with_the_thrust_adaptation_are_refused_by_name() {
    let mut cfg = described_everywhere();
    cfg.thrust_adaptation.enabled = true;
    let e = RaceEnv::new(cfg).unwrap_err().to_string();
    assert!(e.contains("randomization.described"), "{e}");
}
