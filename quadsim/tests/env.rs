//! Racing task and vector environment: determinism, VecEnv = N singles, terminal flags,
//! gate events, lap timing, conditioning.

use approx::assert_relative_eq;
use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::{FRAC_PI_2, PI};
use ucnc_quadsim::math::quat_from_yaw;
use ucnc_quadsim::*;

mod common;
use common::{assert_same_buffers, hover_biased_actions, time_limited};

/// `n` hover-biased random actions (rows of 4), so that episodes last a while.
fn actions(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    hover_biased_actions(rng, n, [0.3, 0.3])
}

/// Episodes of at most 1 s.
fn short_cfg() -> EnvConfig {
    time_limited(1.0)
}

/// One step of a single env: (observation after autoreset, reward, terminated, truncated, final observation).
type Row = (Vec<f32>, f32, bool, bool, Vec<f32>);

/// Runs one single env with autoreset; returns (observations, rewards, flags) per step.
fn run_single(cfg: &EnvConfig, seed: u64, stream: u64, acts: &[Vec<f32>]) -> Vec<Row> {
    let mut env = RaceEnv::new(cfg.clone()).unwrap();
    env.reset_with_stream(seed, stream);
    let mut out = Vec::new();
    for a in acts {
        let r = env.step(&[a[0], a[1], a[2], a[3]]);
        let fin = env.observation();
        if r.terminated || r.truncated {
            env.reset_episode();
        }
        out.push((env.observation(), r.reward, r.terminated, r.truncated, fin));
    }
    out
}

#[test]
fn equal_seeds_give_equal_episodes() {
    let cfg = short_cfg();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let acts: Vec<Vec<f32>> = (0..150).map(|_| actions(&mut rng, 4)).collect();
    let a = run_single(&cfg, 42, 0, &acts);
    let b = run_single(&cfg, 42, 0, &acts);
    assert_eq!(a, b);
    let c = run_single(&cfg, 43, 0, &acts);
    assert_ne!(a[0].0, c[0].0, "different seeds should start differently");
    // the episode really ended and restarted at least once (time limit 1 s = 50 steps)
    assert!(a.iter().any(|x| x.2 || x.3));
}

#[test]
fn vec_env_equals_n_single_envs() {
    let cfg = short_cfg();
    let n = 5;
    let steps = 120;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let acts: Vec<Vec<f32>> = (0..steps).map(|_| actions(&mut rng, 4 * n)).collect();
    let mut v = RaceVecEnv::new(cfg.clone(), n).unwrap();
    v.reset(11);
    let od = v.spec().obs_dim;
    let mut rows = Vec::new();
    for a in &acts {
        v.step(a).unwrap();
        rows.push((
            v.observations().to_vec(),
            v.rewards().to_vec(),
            v.terminated().to_vec(),
            v.truncated().to_vec(),
            v.final_observations().to_vec(),
        ));
    }
    let mut any_done = false;
    for i in 0..n {
        let per: Vec<Vec<f32>> = acts.iter().map(|a| a[4 * i..4 * i + 4].to_vec()).collect();
        let single = run_single(&cfg, 11, i as u64, &per);
        for (t, s) in single.iter().enumerate() {
            let r = &rows[t];
            assert_eq!(&r.0[i * od..(i + 1) * od], &s.0[..], "obs env {i} step {t}");
            assert_eq!(r.1[i], s.1, "reward env {i} step {t}");
            assert_eq!(r.2[i], s.2);
            assert_eq!(r.3[i], s.3);
            if s.2 || s.3 {
                any_done = true;
                assert_eq!(
                    &r.4[i * od..(i + 1) * od],
                    &s.4[..],
                    "final obs env {i} step {t}"
                );
            }
        }
    }
    assert!(any_done);
}

#[test]
fn vec_env_is_independent_of_thread_count() {
    let cfg = short_cfg();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut v = RaceVecEnv::new(cfg.clone(), 16).unwrap();
            v.reset(5);
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            let mut acc = Vec::new();
            for _ in 0..80 {
                v.step(&actions(&mut rng, 64)).unwrap();
                acc.extend_from_slice(v.observations());
                acc.extend_from_slice(v.rewards());
                acc.extend_from_slice(v.final_returns());
            }
            acc
        })
    };
    assert_eq!(run(1), run(2));
    assert_eq!(run(1), run(3));
}

/// Steps two equal vector envs `steps` times with the same random actions, one whole and one
/// through the parts of `split(sizes)`, and asserts every buffer bit-identical after each
/// step and the envs' states (snapshots) at the end. Returns the number of episodes ended.
fn split_steps_as_whole(cfg: EnvConfig, sizes: &[usize], seed: u64, steps: usize) -> usize {
    let n: usize = sizes.iter().sum();
    let mut whole = RaceVecEnv::new(cfg.clone(), n).unwrap();
    let mut split = RaceVecEnv::new(cfg, n).unwrap();
    whole.reset(seed);
    split.reset(seed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 2);
    let mut ended = 0;
    for _ in 0..steps {
        let a = actions(&mut rng, n * 4);
        whole.step(&a).unwrap();
        let mut parts = split.split(sizes).unwrap();
        let mut first = 0;
        for p in &mut parts {
            let k = p.num_envs();
            assert!(
                p.step(&vec![0.0; (k + 1) * 4]).is_err(),
                "actions for k + 1 envs"
            );
            p.step(&a[first * 4..(first + k) * 4]).unwrap();
            assert_eq!(p.rewards(), &whole.rewards()[first..first + k]);
            first += k;
        }
        drop(parts);
        assert_same_buffers(&split, &whole);
        for (i, (t, u)) in whole.terminated().iter().zip(whole.truncated()).enumerate() {
            if *t || *u {
                ended += 1;
                let (od, cd) = (whole.spec().obs_dim, whole.spec().cond_dim);
                let row = |v: &[f32], w: usize| v[i * w..(i + 1) * w].to_vec();
                assert_eq!(
                    row(split.final_observations(), od),
                    row(whole.final_observations(), od)
                );
                assert_eq!(
                    row(split.final_conditioning(), cd),
                    row(whole.final_conditioning(), cd)
                );
            }
        }
    }
    assert_eq!(
        serde_json::to_string(&split.snapshot()).unwrap(),
        serde_json::to_string(&whole.snapshot()).unwrap()
    );
    ended
}

/// Stepping the parts of a split (`RaceVecEnv::split`, unequal parts) once each is one step of
/// the whole, over 80 steps with resets; sizes that do not add up are refused.
#[test]
fn split_parts_step_as_the_whole() {
    let mut v = RaceVecEnv::new(short_cfg(), 7).unwrap();
    assert!(v.split(&[3, 3]).is_err(), "6 envs of 7");
    assert!(
        split_steps_as_whole(short_cfg(), &[3, 1, 3], 9, 80) > 0,
        "episodes ended"
    );
}

#[test]
fn final_returns_and_lengths_report_ended_episodes() {
    let cfg = EnvConfig {
        episode_time_limit: 0.2,
        ..EnvConfig::default()
    };
    let mut v = RaceVecEnv::new(cfg, 3).unwrap();
    v.reset(0);
    let hover = [-0.56f32, 0.0, 0.0, 0.0];
    let acts: Vec<f32> = hover.iter().cycle().take(12).copied().collect();
    let mut sums = [0.0f32; 3];
    for k in 0..10 {
        v.step(&acts).unwrap();
        for (s, r) in sums.iter_mut().zip(v.rewards()) {
            *s += r;
        }
        if k < 9 {
            assert!(v.truncated().iter().all(|&t| !t));
        }
    }
    // 0.2 s = 10 steps: every env that did not crash is truncated now
    assert!(v.truncated().iter().any(|&t| t));
    for env in (0..3).filter(|&i| v.truncated()[i]) {
        assert!(!v.terminated()[env]);
        assert_eq!(v.final_lengths()[env], 10);
        assert_relative_eq!(v.final_returns()[env], sums[env], epsilon = 1e-4);
    }
}

#[test]
fn crash_into_floor_terminates_time_limit_truncates() {
    let mut env = RaceEnv::new(EnvConfig {
        episode_time_limit: 0.5,
        ..EnvConfig::default()
    })
    .unwrap();
    env.reset_at_start();
    // hover: c = g -> truncated after 25 steps, never terminated
    let a0 = (2.0 * 9.81 / env.c_max() - 1.0) as f32;
    let mut last = None;
    for _ in 0..25 {
        assert!(!env.is_done());
        last = Some(env.step(&[a0, 0.0, 0.0, 0.0]));
        assert!(!last.unwrap().terminated);
    }
    assert!(last.unwrap().truncated);
    assert!(env.is_done(), "a truncated episode is done");
    // zero thrust from the start pose (z = 0.61 m): hits the floor
    env.reset_at_start();
    let mut r = env.step(&[-1.0, 0.0, 0.0, 0.0]);
    let mut k = 0;
    while !r.terminated && k < 100 {
        r = env.step(&[-1.0, 0.0, 0.0, 0.0]);
        k += 1;
    }
    assert!(r.terminated && !r.truncated);
    assert!(env.is_done(), "a terminated episode is done");
    env.reset_at_start();
    assert!(!env.is_done());
    assert_eq!(r.crash, Some(CrashKind::Floor));
    assert!(r.reward < -4.0);
}

/// A track `name` of `gates` with the start at `start` facing world +x (yaw 0) and the world
/// box `[min, max]`.
fn track_of(name: &str, gates: Vec<Gate>, start: [f64; 3], [min, max]: [[f64; 3]; 2]) -> Track {
    Track {
        name: name.into(),
        gates,
        start: StartPose {
            position: start,
            yaw_deg: 0.0,
        },
        world_box: WorldBox { min, max },
    }
}

fn line_track() -> Track {
    // gate 0 at z 2 facing +x, gate 1 stacked above facing -x (a split-S pair)
    let gates = vec![
        Gate::new([0.0, 0.0, 2.0], 0.0),
        Gate::new([0.0, 0.0, 4.5], 180.0),
    ];
    let world = [[-20.0, -20.0, 0.05], [20.0, 20.0, 8.0]];
    track_of("pair", gates, [-3.0, 0.0, 0.5], world)
}

/// The default config (residual aerodynamics included) on [`line_track`], after `f` edits it.
fn on_line_track(f: impl FnOnce(&mut EnvConfig)) -> EnvConfig {
    let mut cfg = EnvConfig {
        track: TrackSource::Inline(line_track()),
        ..EnvConfig::default()
    };
    f(&mut cfg);
    cfg
}

/// The default env on [`line_track`] without residual aerodynamics (the hover command flies a
/// straight line).
fn line_config() -> EnvConfig {
    on_line_track(|c| c.params.residual = ResidualCoeffs::zero())
}

/// An env on `cfg` with its hover motor speed and the hover action (thrust `g`, no rates).
fn hover_env(cfg: EnvConfig) -> (RaceEnv, f64, [f32; 4]) {
    let env = RaceEnv::new(cfg).unwrap();
    let w = env.config().params.hover_motor_speed();
    let a0 = (2.0 * 9.81 / env.c_max() - 1.0) as f32;
    (env, w, [a0, 0.0, 0.0, 0.0])
}

/// An env on [`line_track`] without residual aerodynamics (the hover command flies a straight
/// line), after `f` edits its config; with its hover motor speed and the hover action.
fn line_env(f: impl FnOnce(&mut EnvConfig)) -> (RaceEnv, f64, [f32; 4]) {
    let mut cfg = line_config();
    f(&mut cfg);
    hover_env(cfg)
}

/// One step of the hover command of `env` from a level flight at `pos` with speed `vx` (m/s)
/// along world x, motors at the hover speed, toward gate 0.
fn hover_step_from(env: &mut RaceEnv, pos: [f64; 3], vx: f64) -> StepResult {
    let w = env.config().params.hover_motor_speed();
    let a0 = (2.0 * 9.81 / env.c_max() - 1.0) as f32;
    env.reset_to_state(flying(pos, [vx, 0.0, 0.0], 0.0, w), 0);
    env.step(&[a0, 0.0, 0.0, 0.0])
}

fn flying(pos: [f64; 3], vel: [f64; 3], yaw: f64, motor: f64) -> QuadState {
    let mut s = QuadState::at_rest(Vector3::from(pos), motor);
    s.vel_world = Vector3::from(vel);
    s.q_world_body = quat_from_yaw(yaw);
    s
}

#[test]
fn gate_passes_and_flying_lap_time() {
    let (mut env, hover_w, hover) = line_env(|_| {});
    // 20 m/s, 0.2 m before gate 0: the crossing happens between two physics steps, 10 ms in
    env.reset_to_state(flying([-0.2, 0.0, 2.0], [20.0, 0.0, 0.0], 0.0, hover_w), 0);
    let r = env.step(&hover);
    assert_eq!(r.gates_passed, 1);
    assert_eq!(env.next_gate(), 1);
    assert!(r.lap_completed.is_none());
    // gate 1 (stacked, facing -x)
    env.set_state(flying([0.2, 0.0, 4.5], [-20.0, 0.0, 0.0], PI, hover_w));
    let r = env.step(&hover);
    assert_eq!(r.gates_passed, 1);
    assert_eq!(env.next_gate(), 0);
    // back through gate 0: lap = 2 policy steps = 0.04 s (same 10 ms offset both times)
    env.set_state(flying([-0.2, 0.0, 2.0], [20.0, 0.0, 0.0], 0.0, hover_w));
    let r = env.step(&hover);
    assert_eq!(r.gates_passed, 1);
    let lap = r.lap_completed.expect("a lap");
    assert_relative_eq!(lap, 0.04, epsilon = 1e-4);
    assert_eq!(env.lap_times(), &[lap]);
    assert_eq!(env.gates_passed(), 3);
}

#[test]
fn gate_frame_and_backward_crossings_crash() {
    let mut env = RaceEnv::new(on_line_track(|_| {})).unwrap();
    // (position, speed along x) -> the step's crash
    for (pos, vx, crash) in [
        // into the rim (y = 0.85)
        ([-0.2, 0.85, 2.0], 20.0, Some(CrashKind::Gate { gate: 0 })),
        // backwards through gate 0's opening
        ([0.2, 0.0, 2.0], -20.0, Some(CrashKind::Gate { gate: 0 })),
        // beside the next gate, within the miss radius (default 5 m): a missed gate
        (
            [-0.2, 3.0, 2.0],
            20.0,
            Some(CrashKind::MissedGate { gate: 0 }),
        ),
        // beside the gate beyond the miss radius: nothing
        ([-0.2, 6.0, 2.0], 20.0, None),
    ] {
        let r = hover_step_from(&mut env, pos, vx);
        assert_eq!(r.crash, crash, "{pos:?}");
        assert_eq!(r.terminated, crash.is_some(), "{pos:?}");
        assert_eq!(r.gates_passed, 0, "{pos:?}");
    }
}

#[test]
fn missed_gate_rule_can_be_disabled() {
    let mut env = RaceEnv::new(on_line_track(|c| c.miss_radius = 0.0)).unwrap();
    let r = hover_step_from(&mut env, [-0.2, 3.0, 2.0], 20.0);
    assert!(!r.terminated && r.gates_passed == 0);
}

/// The thrust a policy's action asks for is a property of the policy: describing a heavier
/// airframe in `params` must not change it once the run recorded its scale
/// (`EnvConfig::thrust_action_max`, which `train` writes). Without the record it moves with the
/// airframe's `c_max`, which made a correctly described heavier robot fly worse than the same
/// robot left unmodelled (RESULTS.md "Your own airframe").
#[test]
fn a_described_airframe_keeps_the_recorded_action_scale() {
    let requested = |cfg: &EnvConfig| {
        let mut env = RaceEnv::new(cfg.clone()).unwrap();
        env.reset_at_start();
        env.set_conditioning(&[4.0]).unwrap();
        env.step(&[0.5, 0.0, 0.0, 0.0]);
        env.last_thrust_requested()
    };
    let heavier = |c: &EnvConfig| {
        let mut c = c.clone();
        c.params.mass *= 1.1;
        c
    };
    let nominal = EnvConfig::default();
    let recorded = nominal.recorded_for_policy();
    assert_eq!(recorded.thrust_action_max, Some(36.0 / 0.807));
    let base = requested(&nominal);
    // (0.5 + 1) / 2 of c_max = 36 N / 0.807 kg
    assert_relative_eq!(base, 0.75 * 36.0 / 0.807, epsilon = 1e-9);
    assert_eq!(requested(&recorded), base);
    assert_eq!(requested(&heavier(&recorded)), base);
    // unrecorded, the action's meaning follows the airframe: 1 / 1.1 of it
    assert_relative_eq!(requested(&heavier(&nominal)), base / 1.1, epsilon = 1e-9);
    // and a recorded scale must be a positive number
    let bad = EnvConfig {
        thrust_action_max: Some(0.0),
        ..EnvConfig::default()
    };
    assert!(bad
        .validate()
        .unwrap_err()
        .to_string()
        .contains("thrust_action_max"));
}

#[test]
fn thrust_clamp_and_penalty_follow_the_conditioning() {
    let mut cfg = EnvConfig {
        thrust_limit: ThrustLimitMode::Clamp,
        ..EnvConfig::default()
    };
    let mut env = RaceEnv::new(cfg.clone()).unwrap();
    env.reset_at_start();
    env.set_conditioning(&[1.5]).unwrap();
    env.step(&[1.0, 0.0, 0.0, 0.0]);
    assert_relative_eq!(env.last_thrust_cmd(), 1.5 * 9.81, epsilon = 1e-9);
    assert_relative_eq!(env.last_thrust_requested(), env.c_max(), epsilon = 1e-9);
    // knob turned mid-flight
    env.set_conditioning(&[3.0]).unwrap();
    env.step(&[1.0, 0.0, 0.0, 0.0]);
    assert_relative_eq!(env.last_thrust_cmd(), 3.0 * 9.81, epsilon = 1e-9);
    assert!(env.set_conditioning(&[1.0, 2.0]).is_err());
    assert!(env.set_conditioning(&[f32::NAN]).is_err());
    // the same knob from physical values
    env.set_conditioning_values(Conditioning {
        twr: 2.0,
        view_offset_deg: 0.0,
    });
    let mut c = [0.0f32];
    env.write_conditioning(&mut c);
    assert_eq!(c, [2.0]);
    env.step(&[1.0, 0.0, 0.0, 0.0]);
    assert_relative_eq!(env.last_thrust_cmd(), 2.0 * 9.81, epsilon = 1e-9);

    // penalty only, steep exponent: r_twr = exp(10 (c_max - 2 g) / c_max) - 1 = exp(5.6) - 1 ~ 270
    cfg.thrust_limit = ThrustLimitMode::Penalty;
    cfg.reward.twr_exponent = 10.0;
    let mut env = RaceEnv::new(cfg).unwrap();
    env.reset_at_start();
    env.set_conditioning(&[2.0]).unwrap();
    let r = env.step(&[1.0, 0.0, 0.0, 0.0]);
    let c_max = env.c_max();
    let pen = (10.0 * (c_max - 2.0 * 9.81) / c_max).exp() - 1.0;
    assert!(pen > 250.0);
    assert!(
        (r.reward as f64) < -pen + 1.0 && (r.reward as f64) > -pen - 1.0,
        "{}",
        r.reward
    );
    assert_relative_eq!(env.last_thrust_cmd(), c_max, epsilon = 1e-9);
}

/// `thrust_limit = "scale"`: the thrust action spans `[0, twr g]` at every knob setting
/// (full throttle is the knob's thrust, hover needs `a0 = 2 / twr - 1`), with no penalty.
#[test]
fn a_scaled_thrust_action_spans_the_knobs_limit() {
    let cfg = EnvConfig {
        thrust_limit: ThrustLimitMode::Scale,
        ..EnvConfig::default()
    };
    let mut env = RaceEnv::new(cfg).unwrap();
    env.reset_at_start();
    for twr in [1.6f64, 3.0, 4.5] {
        env.set_conditioning(&[twr as f32]).unwrap();
        // (the knob travels as f32)
        let limit = (twr as f32 as f64 * 9.81).min(env.c_max());
        for (a0, want) in [(1.0f32, limit), (-1.0, 0.0), (0.0, 0.5 * limit)] {
            let r = env.step(&[a0, 0.0, 0.0, 0.0]);
            assert_relative_eq!(env.last_thrust_cmd(), want, epsilon = 1e-9);
            assert_relative_eq!(env.last_thrust_requested(), want, epsilon = 1e-9);
            assert!(r.reward.is_finite());
        }
        let hover = (2.0 * 9.81 / limit - 1.0) as f32;
        env.step(&[hover, 0.0, 0.0, 0.0]);
        assert_relative_eq!(env.last_thrust_cmd(), 9.81, epsilon = 1e-5);
    }
    // TWR 4.6 asks for more than the platform's c_max (44.6 m/s^2): full throttle is c_max
    env.set_conditioning(&[4.6]).unwrap();
    env.step(&[1.0, 0.0, 0.0, 0.0]);
    assert_relative_eq!(env.last_thrust_cmd(), env.c_max(), epsilon = 1e-9);
}

#[test]
fn conditioning_sampling_ranges_and_fixed_mode() {
    let cfg = EnvConfig {
        conditioning: ConditioningConfig {
            kind: ConditioningKind::TwrView,
            ..ConditioningConfig::default()
        },
        ..EnvConfig::default()
    };
    let mut v = RaceVecEnv::new(cfg, 64).unwrap();
    v.reset(9);
    assert_eq!(v.spec().cond_dim, 2);
    for c in v.conditioning().chunks(2) {
        assert!((1.6..=4.5).contains(&c[0]));
        assert!((-45.0..=45.0).contains(&c[1]));
    }
    v.set_conditioning(3, &[2.5, -10.0]).unwrap();
    assert_eq!(&v.conditioning()[6..8], &[2.5, -10.0]);
    assert!(v.set_conditioning(64, &[2.5, 0.0]).is_err());
    v.set_sampling(ConditioningSampling::Fixed {
        twr: 3.3,
        view_offset_deg: 5.0,
    });
    v.reset(1);
    for c in v.conditioning().chunks(2) {
        assert_eq!(c, &[3.3, 5.0]);
    }
}

#[test]
fn observation_layouts_have_documented_sizes_and_values() {
    let track = line_track();
    let mk = |obs: ObservationConfig| {
        let mut e = RaceEnv::new(EnvConfig {
            track: TrackSource::Inline(track.clone()),
            observation: obs,
            ..EnvConfig::default()
        })
        .unwrap();
        e.reset_to_state(flying([-3.0, 1.0, 2.0], [0.0, 0.0, 0.0], 0.0, 1500.0), 0);
        e
    };
    let e = mk(ObservationConfig::paper());
    let o = e.observation();
    assert_eq!(o.len(), 18);
    assert_eq!(&o[0..3], &[-3.0, 1.0, 2.0]);
    assert_eq!(&o[6..15], &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    assert_eq!(&o[15..18], &[3.0, -1.0, 0.0]);
    let e = mk(ObservationConfig::default());
    let o = e.observation();
    assert_eq!(o.len(), 46);
    // first corner (+y, +z) of gate 0 = (0, 0.75, 2.75) minus p
    assert_eq!(&o[18..21], &[3.0, -0.25, 0.75]);
    // next-next: gate 1 is gate 0 rotated by 180 deg and 2.5 m higher: corner 0 of gate 1 is
    // (0, -0.75, 5.25), minus corner 0 of gate 0 (0, 0.75, 2.75)
    let nn = &o[30..33];
    assert_relative_eq!(nn[0], 0.0, epsilon = 1e-6);
    assert_relative_eq!(nn[1], -1.5, epsilon = 1e-6);
    assert_relative_eq!(nn[2], 2.5, epsilon = 1e-6);
    // body frame: drone yawed +90 deg, the gate ahead in world +x is on the body's right (-y)
    let mut e = mk(ObservationConfig {
        frame: ObsFrame::Body,
        ..ObservationConfig::paper()
    });
    e.set_state(flying([-3.0, 0.0, 2.0], [0.0, 0.0, 0.0], FRAC_PI_2, 1500.0));
    let o = e.observation();
    assert_relative_eq!(o[15], 0.0, epsilon = 1e-6);
    assert_relative_eq!(o[16], -3.0, epsilon = 1e-6);
    // heading error: camera (body x = world y) vs gate direction (world x): 90 deg
    assert_relative_eq!(e.heading_error(), FRAC_PI_2, epsilon = 1e-9);
}

#[test]
fn resets_start_near_gates_or_start_and_inside_the_box() {
    let mut env = RaceEnv::new(EnvConfig::default()).unwrap();
    env.reset(3);
    let track = env.track().clone();
    for _ in 0..200 {
        env.reset_episode();
        let p = env.state().pos_world;
        assert!(track.world_box.contains(&p));
        let g = &track.gates[env.next_gate()];
        let d = (g.center_vec() - p).norm();
        let ds = (Vector3::from(track.start.position) - p).norm();
        assert!(
            d < 2.5 || ds < 1.0,
            "reset {p:?} far from gate {} ({d} m)",
            env.next_gate()
        );
    }
}

/// Gate culling (gates out of reach within a policy step are skipped) must not miss a fast
/// crossing: at 40 m/s a drone 0.7 m before the gate passes it 17.5 ms into a 20 ms step,
/// moving 4 cm per physics step.
#[test]
fn fast_pass_at_40_mps_is_detected() {
    let mut env = RaceEnv::new(on_line_track(|_| {})).unwrap();
    let r = hover_step_from(&mut env, [-0.7, 0.3, 2.3], 40.0);
    assert_eq!(r.gates_passed, 1);
    assert!(!r.terminated);
    // and a fast frame hit from the same distance
    let r = hover_step_from(&mut env, [-0.7, 0.9, 2.0], 40.0);
    assert_eq!(r.crash, Some(CrashKind::Gate { gate: 0 }));
}

mod prop {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(8))]

        /// Any split of a vector env into parts, for any seed and conditioning kind, steps as
        /// the whole does (`split_steps_as_whole`).
        #[test]
        fn any_split_steps_as_the_whole(seed in any::<u64>(), kind in 0usize..4, sizes in proptest::collection::vec(1usize..4, 1..5)) {
            let kind = [ConditioningKind::None, ConditioningKind::Twr, ConditioningKind::View, ConditioningKind::TwrView][kind];
            let cfg = EnvConfig {
                episode_time_limit: 0.3,
                conditioning: ConditioningConfig { kind, ..ConditioningConfig::default() },
                ..EnvConfig::default()
            };
            split_steps_as_whole(cfg, &sizes, seed, 30);
        }

        /// For random seeds, conditioning kinds and observation options, env `i` of a vector
        /// env follows exactly the single env seeded with `(seed, i)`.
        #[test]
        fn vec_env_matches_singles_for_any_seed(seed in any::<u64>(), kind in 0usize..4, obs in 0usize..3) {
            let kind = [ConditioningKind::None, ConditioningKind::Twr, ConditioningKind::View, ConditioningKind::TwrView][kind];
            let observation = [ObservationConfig::default(), ObservationConfig::paper(), ObservationConfig { frame: ObsFrame::Body, gate: GateEncoding::Center, ..ObservationConfig::default() }][obs].clone();
            let cfg = EnvConfig {
                episode_time_limit: 0.3,
                conditioning: ConditioningConfig { kind, ..ConditioningConfig::default() },
                observation,
                ..EnvConfig::default()
            };
            let n = 3;
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 1);
            let acts: Vec<Vec<f32>> = (0..40).map(|_| actions(&mut rng, 4 * n)).collect();
            let mut v = RaceVecEnv::new(cfg.clone(), n).unwrap();
            v.reset(seed);
            let od = v.spec().obs_dim;
            let cd = v.spec().cond_dim;
            prop_assert_eq!(cd, kind.dim());
            let mut singles: Vec<RaceEnv> = (0..n).map(|i| {
                let mut e = RaceEnv::new(cfg.clone()).unwrap();
                e.reset_with_stream(seed, i as u64);
                e
            }).collect();
            let mut c = vec![0.0f32; cd];
            for a in &acts {
                v.step(a).unwrap();
                for (i, e) in singles.iter_mut().enumerate() {
                    let r = e.step(&[a[4 * i], a[4 * i + 1], a[4 * i + 2], a[4 * i + 3]]);
                    prop_assert_eq!(v.rewards()[i], r.reward);
                    if r.terminated || r.truncated {
                        prop_assert_eq!(&v.final_observations()[i * od..(i + 1) * od], &e.observation()[..]);
                        e.reset_episode();
                    }
                    prop_assert_eq!(&v.observations()[i * od..(i + 1) * od], &e.observation()[..]);
                    e.write_conditioning(&mut c);
                    prop_assert_eq!(&v.conditioning()[i * cd..(i + 1) * cd], &c[..]);
                }
            }
        }
    }
}

/// A fresh env on `cfg` after one step of `action` (the hover command where `None`) from a
/// flight at `pos` with velocity `vel` and yaw `yaw` (rad), motors at the hover speed,
/// toward gate 0, with the TWR knob at `twr`.
fn knob_step(
    cfg: &EnvConfig,
    pos: [f64; 3],
    vel: [f64; 3],
    yaw: f64,
    twr: f32,
    action: Option<[f32; 4]>,
) -> (RaceEnv, StepResult) {
    let (mut env, w, hover) = hover_env(cfg.clone());
    env.reset_to_state(flying(pos, vel, yaw, w), 0);
    env.set_conditioning(&[twr]).unwrap();
    let r = env.step(&action.unwrap_or(hover));
    (env, r)
}

/// The perception terms are what `RewardConfig` documents: `lambda2 exp(lambda3 delta^4)` per
/// step, and `perception_progress exp(lambda3 delta^4) max(0, progress)` paid only while the
/// drone closes on the next gate (flying away or hovering earns no perception-progress reward).
#[test]
fn perception_rewards_follow_their_equations() {
    let base = EnvConfig {
        reward: ucnc_quadsim::RewardConfig {
            perception: 0.0,
            ..Default::default()
        },
        ..line_config()
    };
    let reward_of = |cfg: &EnvConfig, vel: [f64; 3], yaw: f64| {
        let (env, r) = knob_step(cfg, [-5.0, 0.0, 2.0], vel, yaw, 4.5, None);
        assert!(!r.terminated);
        (r.reward as f64, env.heading_error())
    };
    let aim = |delta: f64| (-10.0 * delta.powi(4)).exp();
    // progress only: the reward is the metres closed on gate 0 (10 m/s for 20 ms, about 0.2 m)
    let (progress, delta) = reward_of(&base, [10.0, 0.0, 0.0], 0.0);
    assert!((progress - 0.2).abs() < 0.01, "{progress}");
    assert!(delta < 0.05, "{delta}");
    // the paper's term adds lambda2 * aim
    let mut paper = base.clone();
    paper.reward.perception = 0.025;
    let (r, d) = reward_of(&paper, [10.0, 0.0, 0.0], 0.0);
    assert_relative_eq!(r, progress + 0.025 * aim(d), epsilon = 1e-6);
    // the progress-scaled term pays 0.5 * aim per metre closed
    let mut scaled = base.clone();
    scaled.reward.perception_progress = 0.5;
    let (r, d) = reward_of(&scaled, [10.0, 0.0, 0.0], 0.0);
    assert_relative_eq!(r, progress * (1.0 + 0.5 * aim(d)), epsilon = 1e-6);
    // camera turned away (yaw 90 deg): aim = exp(-10 (pi/2)^4) ~ 0, nothing extra
    let (r0, _) = reward_of(&base, [10.0, 0.0, 0.0], FRAC_PI_2);
    let (r, d) = reward_of(&scaled, [10.0, 0.0, 0.0], FRAC_PI_2);
    assert!(d > 1.5);
    assert_relative_eq!(r, r0, epsilon = 1e-6);
    // flying away from the gate while looking at it: negative progress, no perception reward
    let (r0, _) = reward_of(&base, [-10.0, 0.0, 0.0], 0.0);
    let (r, _) = reward_of(&scaled, [-10.0, 0.0, 0.0], 0.0);
    assert!(r0 < -0.15);
    assert_relative_eq!(r, r0, epsilon = 1e-6);
}

/// `reward.twr_normalization = alpha` multiplies the whole step reward by
/// `(twr_mid / twr)^alpha`, `twr_mid` = 3.05 for the default range [1.6, 4.5]: the same
/// flight step at TWR 1.6 pays `sqrt(3.05 / 1.6) = 1.38067` times as much with alpha = 0.5,
/// at 3.05 the same, at 4.5 `0.8233` times; a crash's penalty is scaled too.
#[test]
fn twr_normalization_scales_the_whole_reward() {
    let base = line_config();
    let mut norm = base.clone();
    norm.reward.twr_normalization = 0.5;
    let step = |cfg: &EnvConfig, twr: f32| {
        let (_, r) = knob_step(cfg, [-5.0, 0.0, 2.0], [10.0, 0.0, 0.0], 0.0, twr, None);
        r.reward as f64
    };
    for (twr, k) in [(1.6f32, 1.380_670), (3.05, 1.0), (4.5, 0.823_273)] {
        let (r0, r) = (step(&base, twr), step(&norm, twr));
        assert!(r0 > 0.1, "progress at 10 m/s: {r0}");
        assert_relative_eq!(r, k * r0, max_relative = 1e-5);
    }
    // a crash: 1 cm above the floor, 2 m/s down, no thrust
    let floor = line_track().world_box.min[2];
    let crash = |cfg: &EnvConfig| {
        let (pos, vel, cut) = (
            [-5.0, 0.0, floor + 0.01],
            [0.0, 0.0, -2.0],
            [-1.0, 0.0, 0.0, 0.0],
        );
        let (_, r) = knob_step(cfg, pos, vel, 0.0, 1.6, Some(cut));
        assert_eq!(r.crash, Some(CrashKind::Floor));
        r.reward as f64
    };
    let (r0, r) = (crash(&base), crash(&norm));
    assert!(r0 < -4.5, "{r0}");
    assert_relative_eq!(r, 1.380_670 * r0, max_relative = 1e-5);
}

/// The viewing angles by hand: a drone 5 m before gate 0 of the pair track (gate straight ahead
/// along +x), yawed, pitched and given offsets, against `heading_error` (the full camera angle),
/// `view_yaw` (signed horizontal camera yaw from the gate direction) and `yaw_error` (its
/// distance to the commanded offset, wrapped to [0, pi]).
#[test]
fn view_yaw_and_yaw_error_by_hand() {
    let cfg = on_line_track(|c| c.conditioning.kind = ConditioningKind::View);
    let mut env = RaceEnv::new(cfg).unwrap();
    let deg = f64::to_radians;
    // (yaw of the drone, nose-down pitch, commanded offset)
    //   -> (view_yaw, yaw_error, heading error, heading-error floor), deg
    let cases = [
        ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0)),
        ((30.0, 0.0, 0.0), (30.0, 30.0, 30.0, 0.0)),
        ((30.0, 0.0, 30.0), (30.0, 0.0, 0.0, 0.0)),
        ((-20.0, 0.0, 25.0), (-20.0, 45.0, 45.0, 0.0)),
        ((0.0, 40.0, 0.0), (0.0, 0.0, 40.0, 40.0)),
        // yawed 90 and pitched 40: the thrust axis tilts sideways to the gate direction, so any
        // yaw about it could still look straight at the gate (floor 0)
        ((90.0, 40.0, 0.0), (90.0, 90.0, 90.0, 0.0)),
        ((170.0, 0.0, -170.0), (170.0, 20.0, 20.0, 0.0)),
    ];
    for ((yaw, pitch, offset), (want_yaw, want_err, want_head, want_floor)) in cases {
        let q_yaw = nalgebra::UnitQuaternion::from_quaternion(quat_from_yaw(deg(yaw)));
        let body_y = q_yaw * Vector3::y_axis();
        let q = nalgebra::UnitQuaternion::from_axis_angle(&body_y, deg(pitch)) * q_yaw;
        let mut s = QuadState::at_rest(Vector3::new(-5.0, 0.0, 2.0), 0.0);
        s.q_world_body = q.into_inner();
        env.reset_to_state(s, 0);
        env.set_conditioning(&[offset as f32]).unwrap();
        let case = format!("yaw {yaw}, pitch {pitch}, offset {offset}");
        assert_relative_eq!(env.view_yaw().to_degrees(), want_yaw, epsilon = 1e-9);
        assert!(
            (env.yaw_error().to_degrees() - want_err).abs() < 1e-9,
            "{case}: yaw error {}",
            env.yaw_error().to_degrees()
        );
        assert!(
            (env.heading_error().to_degrees() - want_head).abs() < 1e-9,
            "{case}: heading error {}",
            env.heading_error().to_degrees()
        );
        assert!(
            (env.heading_error_floor().to_degrees() - want_floor).abs() < 1e-9,
            "{case}: floor {}",
            env.heading_error_floor().to_degrees()
        );
        assert!(
            env.heading_error_floor() <= env.heading_error() + 1e-12,
            "{case}"
        );
    }
    // straight above the gate center: no horizontal direction, no yaw to follow
    let mut s = QuadState::at_rest(Vector3::new(0.0, 0.0, 2.0 + 1.0), 0.0);
    s.q_world_body = quat_from_yaw(0.3);
    env.reset_to_state(s, 0);
    assert!(env.view_yaw().is_nan());
    assert_eq!(env.yaw_error(), 0.0);
}

/// `perception_angle = yaw` scores the yaw error: a drone pitched 40 deg nose-down but facing
/// the gate earns the full `lambda2`, where the camera angle (40 deg) earns `exp(-10 (0.70)^4)`.
#[test]
fn perception_angle_yaw_ignores_the_tilt() {
    let run = |angle: PerceptionAngle| {
        let (mut env, _, _) = line_env(|cfg| {
            cfg.reward = RewardConfig {
                progress: 0.0,
                perception: 1.0,
                perception_angle: angle,
                ..RewardConfig::default()
            };
        });
        let q_yaw = nalgebra::UnitQuaternion::identity();
        let q = nalgebra::UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 40f64.to_radians())
            * q_yaw;
        let mut s = QuadState::at_rest(
            Vector3::new(-5.0, 0.0, 2.0),
            env.config().params.hover_motor_speed(),
        );
        s.q_world_body = q.into_inner();
        env.reset_to_state(s, 0);
        env.set_conditioning(&[4.5]).unwrap();
        let r = env.step(&[-0.5, 0.0, 0.0, 0.0]);
        (r.reward as f64, env.heading_error(), env.yaw_error())
    };
    let (r_yaw, _, yaw_err) = run(PerceptionAngle::Yaw);
    assert!(yaw_err < 1e-6);
    assert_relative_eq!(r_yaw, 1.0, epsilon = 1e-6);
    let (r_cam, head, _) = run(PerceptionAngle::Camera);
    assert!((head - 40f64.to_radians()).abs() < 0.02, "{head}");
    assert_relative_eq!(r_cam, (-10.0 * head.powi(4)).exp(), epsilon = 1e-6);
    assert!(r_cam < 0.2);
}

#[test]
fn tracks_of_more_than_64_gates_test_every_gate() {
    // gate culling keeps a 64-bit mask; a longer track must check all gates (gate 64 and up
    // would otherwise alias gates 0 and up)
    let gates: Vec<Gate> = (0..70)
        .map(|i| Gate::new([4.0 * i as f64, 0.0, 2.0], 0.0))
        .collect();
    let world = [[-10.0, -20.0, 0.05], [300.0, 20.0, 8.0]];
    let track = track_of("long line", gates, [-3.0, 0.0, 2.0], world);
    let (mut env, w, hover) = hover_env(EnvConfig {
        track: TrackSource::Inline(track),
        ..EnvConfig::default()
    });
    // 1 m before gate 63 at 20 m/s: gates 63, 64 and 65 within 0.5 s
    env.reset_to_state(
        flying([4.0 * 63.0 - 1.0, 0.0, 2.0], [20.0, 0.0, 0.0], 0.0, w),
        63,
    );
    for _ in 0..25 {
        let r = env.step(&hover);
        assert!(!r.terminated, "{:?}", r.crash);
    }
    assert_eq!(env.gates_passed(), 3);
    assert_eq!(env.next_gate(), 66);
}

#[test]
fn a_gate_pass_pays_the_progress_to_the_crossing_point_and_from_it_to_the_next_gate() {
    // the perception term reduced to `perception_progress * progress_m` (score
    // exp(0 * delta^4) = 1) and progress weight 1, so the reward is twice the metres of
    // progress
    let (mut env, w, hover) = line_env(|cfg| {
        cfg.thrust_limit = ThrustLimitMode::Clamp;
        cfg.reward.progress = 1.0;
        cfg.reward.perception = 0.0;
        cfg.reward.perception_exponent = 0.0;
        cfg.reward.perception_progress = 1.0;
        cfg.reward.body_rate = 0.0;
    });
    // (the plane is crossed a quarter into a 1 ms physics tick, not at a tick's end)
    // Through gate 0's centre (y = 0) and 0.3 m beside it (y = 0.3, inside the opening).
    for y in [0.0f64, 0.3] {
        env.reset_to_state(flying([-0.205, y, 2.0], [20.0, 0.0, 0.0], 0.0, w), 0);
        let r = env.step(&hover);
        assert_eq!((r.gates_passed, env.next_gate()), (1, 1));
        // from (-0.205, y, 2) to the crossing point (0, y, 2), |y| m from gate 0's centre;
        // then toward gate 1 at (0, 0, 4.5): sqrt(y^2 + 2.5^2) m away at the pass,
        // sqrt(0.195^2 + y^2 + 2.5^2) m at the step's end (0.195, y, 2)
        let to_gate0 = (0.205f64 * 0.205 + y * y).sqrt() - y.abs();
        let to_gate1 = (y * y + 2.5 * 2.5).sqrt() - (0.195f64 * 0.195 + y * y + 2.5 * 2.5).sqrt();
        let progress = to_gate0 + to_gate1;
        assert!(
            (r.reward as f64 - 2.0 * progress).abs() < 1e-5,
            "y {y}: reward {} against {}",
            r.reward,
            2.0 * progress
        );
    }
}

#[test]
fn lap_times_interpolate_the_crossing_inside_a_physics_tick() {
    let (mut env, w, hover) = line_env(|_| {});
    // gate 0 crossed 10 ms into the first step (at a tick's end) ...
    env.reset_to_state(flying([-0.2, 0.0, 2.0], [20.0, 0.0, 0.0], 0.0, w), 0);
    env.step(&hover);
    env.set_state(flying([0.2, 0.0, 4.5], [-20.0, 0.0, 0.0], PI, w));
    env.step(&hover);
    // ... and again 10.375 ms into the third step (three eighths into a 1 ms tick)
    env.set_state(flying([-0.2075, 0.0, 2.0], [20.0, 0.0, 0.0], 0.0, w));
    let lap = env.step(&hover).lap_completed.expect("a lap");
    assert_relative_eq!(lap, 0.040375, epsilon = 1e-6);
}

#[test]
fn a_gate_pass_records_its_state_in_the_next_gates_reset_buffer() {
    let (mut env, w, hover) = line_env(|cfg| {
        cfg.reset = ResetConfig {
            buffer_size: 2,
            start_probability: 0.0,
            position_noise: 0.0,
            velocity_noise: 0.0,
            attitude_noise: 0.0,
            rate_noise: 0.0,
            ..ResetConfig::default()
        };
    });
    env.reset_to_state(flying([-0.205, 0.0, 2.0], [20.0, 0.0, 0.0], 0.0, w), 0);
    assert_eq!(env.step(&hover).gates_passed, 1);
    // resets draw a gate, then a state of its buffer (seeded with hover states): the pass
    // at 20 m/s must come back as a start toward gate 1, never toward gate 0
    let (mut fast_to_1, mut fast_to_0) = (0, 0);
    for _ in 0..200 {
        env.reset_episode();
        if env.state().vel_world.norm() > 19.0 {
            match env.next_gate() {
                1 => fast_to_1 += 1,
                _ => fast_to_0 += 1,
            }
        }
    }
    assert!(fast_to_1 > 20, "{fast_to_1}");
    assert_eq!(fast_to_0, 0);
}

#[test]
fn accessors_report_the_episode_as_it_is_flown() {
    let (mut env, _, hover) = line_env(|_| {});
    env.reset_at_start();
    assert_eq!(env.action_dim(), 4);
    assert_eq!((env.time(), env.episode_length()), (0.0, 0));
    let mut ret = 0.0;
    for k in 1..=3u32 {
        // out of range and NaN components are clipped and read as 0
        let r = env.step(&[hover[0], -3.0, f32::NAN, 2.0]);
        ret += r.reward as f64;
        assert_eq!(env.last_action(), [hover[0], -1.0, 0.0, 1.0]);
        assert_relative_eq!(env.time(), k as f64 * 0.02, epsilon = 1e-12);
        assert_eq!(env.episode_length(), k);
        assert_relative_eq!(env.episode_return(), ret, epsilon = 1e-4);
        assert_eq!(env.motor_speeds(), env.state().motor_speeds);
    }
    let r = env.step(&[0.25, 0.0, 0.0, 0.0]);
    assert!(!r.terminated);
    assert_eq!(env.last_action(), [0.25, 0.0, 0.0, 0.0]);
}

#[test]
fn configuration_accessors_return_the_envs_own_settings() {
    let (env, _, _) = line_env(|c| {
        c.thrust_limit = ThrustLimitMode::Clamp;
        c.conditioning.kind = ConditioningKind::TwrView;
        c.conditioning.twr_range = [2.0, 3.0];
    });
    assert_eq!(env.thrust_limit(), ThrustLimitMode::Clamp);
    assert_eq!(env.conditioning_kind(), ConditioningKind::TwrView);
    assert_eq!(env.conditioning_config().twr_range, [2.0, 3.0]);
    assert_eq!(env.conditioning_config(), &env.config().conditioning);
    assert_eq!(env.cond_dim(), 2);
}

#[test]
fn the_gate_after_next_is_the_next_gates_successor_in_both_encodings() {
    // Split-S (7 gates), flying towards gate 2: the gate after next is gate 3 (not gate 1)
    let mk = |obs: ObservationConfig| {
        let mut e = RaceEnv::new(EnvConfig {
            observation: obs,
            ..EnvConfig::default()
        })
        .unwrap();
        e.reset_to_state(flying([0.0, 0.0, 2.0], [0.0, 0.0, 0.0], 0.0, 1500.0), 2);
        e
    };
    let e = mk(ObservationConfig::default());
    let gates = &e.track().gates;
    let (c2, c3) = (gates[2].corners(), gates[3].corners());
    let o = e.observation();
    for k in 0..4 {
        let want = c3[k] - c2[k];
        for i in 0..3 {
            assert_relative_eq!(o[30 + 3 * k + i], want[i] as f32, epsilon = 1e-5);
        }
    }
    let e = mk(ObservationConfig {
        next_next: Toggle::On,
        ..ObservationConfig::paper()
    });
    let o = e.observation();
    assert_eq!(o.len(), 21);
    let want = gates[3].center_vec() - gates[2].center_vec();
    for i in 0..3 {
        assert_relative_eq!(o[18 + i], want[i] as f32, epsilon = 1e-5);
    }
}

/// The default config with the reset perturbations off and `start_probability = p`.
fn quiet_resets(p: f64) -> EnvConfig {
    let mut c = EnvConfig::default();
    c.reset.start_probability = p;
    c.reset.position_noise = 0.0;
    c.reset.velocity_noise = 0.0;
    c.reset.attitude_noise = 0.0;
    c.reset.rate_noise = 0.0;
    c
}

#[test]
fn unperturbed_resets_are_the_seed_state_before_a_gate_or_the_start_pose() {
    let mut env = RaceEnv::new(quiet_resets(0.0)).unwrap();
    let d = env.config().reset.seed_distance;
    let mut gates_seen = std::collections::BTreeSet::new();
    for seed in 0..40 {
        // fresh buffers: each holds only its seed state, at rest `d` before the gate
        env.reset(seed);
        let track = env.track().clone();
        let g = &track.gates[env.next_gate()];
        let want = g.center_vec() - g.normal() * d;
        let b = &track.world_box;
        if (0..3).all(|i| want[i] > b.min[i] + 0.1 && want[i] < b.max[i] - 0.1) {
            assert_relative_eq!(env.state().pos_world, want, epsilon = 1e-9);
        }
        assert_eq!(env.state().vel_world, Vector3::zeros());
        gates_seen.insert(env.next_gate());
    }
    assert!(gates_seen.len() > 3, "{gates_seen:?}");
    let mut env = RaceEnv::new(quiet_resets(1.0)).unwrap();
    for seed in 0..10 {
        env.reset(seed);
        assert_eq!(env.next_gate(), 0);
        let start = Vector3::from(env.track().start.position);
        assert_relative_eq!(env.state().pos_world, start, epsilon = 1e-9);
    }
}

#[test]
fn reset_reseeds_as_stream_zero_and_seeds_differ() {
    let mut a = RaceEnv::new(EnvConfig::default()).unwrap();
    let mut b = RaceEnv::new(EnvConfig::default()).unwrap();
    for _ in 0..5 {
        a.step(&[0.0, 0.3, 0.0, 0.0]);
    }
    a.reset(5);
    b.reset_with_stream(5, 0);
    let first = a.observation();
    assert_eq!(first, b.observation());
    assert_eq!(a.conditioning(), b.conditioning());
    a.reset(6);
    assert_ne!(a.observation(), first);
    a.reset(5);
    assert_eq!(a.observation(), first);
}

/// Each env has a second random stream (domain randomization, observation noise) seeded from
/// the same `(seed, stream)`; it must not repeat the first stream's draws for any seed, 0
/// included. With randomization at probability 1/2, whether an episode's plant is randomized
/// (the second stream's first draw) and whether its TWR is in the lower half of the range
/// (the first stream's first draw) agree about half the time for independent streams and
/// always for equal ones.
#[test]
fn the_second_random_stream_is_independent_of_the_first() {
    let cfg = EnvConfig {
        randomization: Randomization {
            probability: 0.5,
            mass: [0.9, 1.1],
            ..Randomization::default()
        },
        ..EnvConfig::default()
    };
    let mid = 0.5 * (cfg.conditioning.twr_range[0] + cfg.conditioning.twr_range[1]);
    let mut env = RaceEnv::new(cfg).unwrap();
    for seed in [0u64, 1, 0xFFFF_FFFF_FFFF_FFFF] {
        let mut agree = 0;
        let mut randomized = 0;
        for stream in 0..400 {
            env.reset_with_stream(seed, stream);
            let r = env.plant_factors().mass != 1.0;
            randomized += r as usize;
            agree += (r == (env.conditioning().twr < mid)) as usize;
        }
        assert!(
            (140..260).contains(&randomized),
            "seed {seed}: {randomized}"
        );
        assert!((140..260).contains(&agree), "seed {seed}: {agree} of 400");
    }
}

#[test]
fn reset_perturbations_are_bounded_take_both_signs_and_spare_the_start_velocity() {
    // gate starts: the seed state (at rest) plus velocity and rate noise in [-b, b] per axis
    let mut cfg = quiet_resets(0.0);
    cfg.reset.velocity_noise = 0.5;
    cfg.reset.rate_noise = 0.2;
    cfg.reset.position_noise = 0.3;
    let mut env = RaceEnv::new(cfg.clone()).unwrap();
    env.reset(1);
    let (mut neg, mut pos) = ([0; 3], [0; 3]);
    for _ in 0..200 {
        env.reset_episode();
        let (v, w) = (env.state().vel_world, env.state().omega_body);
        for i in 0..3 {
            assert!(v[i].abs() <= 0.5 && w[i].abs() <= 0.2, "{v:?} {w:?}");
            neg[i] += (v[i] < -0.1) as usize;
            pos[i] += (v[i] > 0.1) as usize;
        }
    }
    for i in 0..3 {
        assert!(
            neg[i] > 40 && pos[i] > 40,
            "axis {i}: {} below, {} above",
            neg[i],
            pos[i]
        );
    }
    // start-pose starts are at rest: only position and attitude are perturbed
    cfg.reset.start_probability = 1.0;
    let mut env = RaceEnv::new(cfg).unwrap();
    let start = Vector3::from(env.track().start.position);
    for seed in 0..20 {
        env.reset(seed);
        assert_eq!(env.state().vel_world, Vector3::zeros());
        assert_eq!(env.state().omega_body, Vector3::zeros());
        let dp = env.state().pos_world - start;
        assert!(dp.amax() <= 0.3 + 1e-12 && dp.norm() > 0.0, "{dp:?}");
    }
}

#[test]
fn reset_attitude_noise_turns_the_seed_attitude_by_at_most_the_bound() {
    let mut cfg = quiet_resets(0.0);
    cfg.reset.attitude_noise = 0.1;
    let mut env = RaceEnv::new(cfg).unwrap();
    env.reset(2);
    let bound = 0.1 * 3f64.sqrt() + 1e-9;
    let mut turned = 0.0f64;
    for _ in 0..100 {
        env.reset_episode();
        // the seed state faces its gate: yaw = the gate's heading, level
        let g = &env.track().gates[env.next_gate()];
        let seed_q = quat_from_yaw(g.heading_deg.to_radians());
        let q = env.state().q_world_body;
        let angle = 2.0 * (q.coords.dot(&seed_q.coords)).abs().min(1.0).acos();
        assert!(angle <= bound, "gate {}: {angle} rad", env.next_gate());
        turned = turned.max(angle);
    }
    assert!(turned > 0.05, "{turned}");
}

#[test]
fn reset_at_start_returns_to_the_start_pose_at_rest() {
    let mut env = RaceEnv::new(EnvConfig::default()).unwrap();
    env.reset(4);
    for _ in 0..10 {
        env.step(&[0.2, 0.1, -0.1, 0.3]);
    }
    env.reset_at_start();
    let start = env.track().start.clone();
    assert_eq!(env.state().pos_world, Vector3::from(start.position));
    assert_eq!(env.state().vel_world, Vector3::zeros());
    assert_eq!(
        env.state().q_world_body,
        quat_from_yaw(start.yaw_deg.to_radians())
    );
    assert_eq!(
        (env.time(), env.next_gate(), env.episode_length()),
        (0.0, 0, 0)
    );
}

/// `set_state` mid-episode measures the next step's progress from the new position, as a
/// reset to that state does.
#[test]
fn set_state_restarts_the_progress_reference_at_the_new_position() {
    let (mut a, w, hover) = line_env(|_| {});
    let (mut b, _, _) = line_env(|_| {});
    let s = flying([-3.0, 0.2, 2.0], [2.0, 0.0, 0.0], 0.0, w);
    a.reset_to_state(s, 0);
    b.reset_to_state(flying([-6.0, 1.0, 3.0], [0.0, 0.0, 0.0], 0.0, w), 0);
    b.set_state(s);
    let (ra, rb) = (a.step(&hover), b.step(&hover));
    assert_eq!(ra.reward, rb.reward);
    assert_eq!(a.state(), b.state());
}

/// `perception_angle = "both"` scores the mean of the camera-angle and yaw-angle scores: by
/// hand with the gate 1.5 m above a level drone yawed 0.3 rad, where the full camera angle
/// is larger than its horizontal part.
#[test]
fn perception_angle_both_pays_the_mean_of_the_two_scores() {
    let cfg = |angle: PerceptionAngle, perception: f64| EnvConfig {
        reward: ucnc_quadsim::RewardConfig {
            perception,
            perception_angle: angle,
            ..Default::default()
        },
        ..line_config()
    };
    let reward_of = |c: EnvConfig| {
        let (env, r) = knob_step(&c, [-5.0, 0.0, 0.5], [10.0, 0.0, 0.0], 0.3, 4.5, None);
        assert!(!r.terminated);
        (r.reward as f64, env.heading_error(), env.yaw_error())
    };
    let score = |delta: f64| (-10.0 * delta.powi(4)).exp();
    let (r0, _, _) = reward_of(cfg(PerceptionAngle::Both, 0.0));
    let (r, head, yaw) = reward_of(cfg(PerceptionAngle::Both, 1.0));
    assert!(head > yaw + 0.1 && yaw > 0.2, "{head} {yaw}");
    assert_relative_eq!(r - r0, 0.5 * (score(head) + score(yaw)), epsilon = 1e-5);
    let (r, _, _) = reward_of(cfg(PerceptionAngle::Yaw, 1.0));
    assert_relative_eq!(r - r0, score(yaw), epsilon = 1e-5);
    let (r, _, _) = reward_of(cfg(PerceptionAngle::Camera, 1.0));
    assert_relative_eq!(r - r0, score(head), epsilon = 1e-5);
}

#[test]
fn body_rate_penalty_and_a_non_finite_reward_by_hand() {
    let base = line_config();
    let step = |cfg: EnvConfig, action: [f32; 4]| {
        let (env, r) = knob_step(&cfg, [-5.0, 0.0, 2.0], [0.0; 3], 0.0, 4.5, Some(action));
        (r, env.state().omega_body)
    };
    // r_rate = body_rate |omega|^2 with omega at the end of the step
    let roll = [0.0, 0.5, 0.0, 0.0];
    let (r0, w0) = step(base.clone(), roll);
    let mut rated = base.clone();
    rated.reward.body_rate = 0.1;
    let (r, w) = step(rated, roll);
    assert_eq!(w, w0);
    assert!(w.norm() > 0.3, "{w:?}");
    assert_relative_eq!(
        r.reward as f64,
        r0.reward as f64 - 0.1 * w.norm_squared(),
        epsilon = 1e-4
    );
    // a penalty that overflows: the reward is not infinite but the crash penalty's negative
    let mut steep = base;
    steep.thrust_limit = ThrustLimitMode::Penalty;
    steep.reward.twr_exponent = 1e6;
    steep.reward.crash = 7.0;
    let (r, _) = step(steep, [1.0, 0.0, 0.0, 0.0]);
    assert!(!r.terminated);
    assert_eq!(r.reward, -7.0);
}

#[test]
fn viewing_angles_at_the_gate_center_and_with_the_camera_vertical() {
    let (mut env, w, _) = line_env(|_| {});
    let center = env.track().gates[0].center;
    env.reset_to_state(flying(center, [0.0, 0.0, 0.0], 0.3, w), 0);
    assert_eq!(env.heading_error(), 0.0);
    assert_eq!(env.heading_error_floor(), 0.0);
    // pitched up 90 deg: the camera (body +x) points to world +z, no yaw to follow
    let mut s = flying([-5.0, 0.0, 2.0], [0.0, 0.0, 0.0], 0.0, w);
    s.q_world_body = ucnc_quadsim::math::quat_from_axis_angle(&Vector3::new(0.0, -FRAC_PI_2, 0.0));
    env.reset_to_state(s, 0);
    assert!(env.view_yaw().is_nan(), "{}", env.view_yaw());
    assert_eq!(env.yaw_error(), 0.0);
    assert_relative_eq!(env.heading_error(), FRAC_PI_2, epsilon = 1e-9);
}

/// `view_yaw` with the gate off every axis: the drone 3 m before and 3 m beside gate 0 (the
/// gate 45 deg to the left of world +x), its camera yawed 45 + 10 deg: 10 deg left of the gate.
#[test]
fn view_yaw_is_measured_from_an_oblique_gate_direction() {
    let (mut env, w, _) = line_env(|_| {});
    let c = env.track().gates[0].center;
    for (yaw_deg, want_deg) in [(55.0f64, 10.0f64), (20.0, -25.0), (-120.0, -165.0)] {
        let s = flying(
            [c[0] - 3.0, c[1] - 3.0, c[2]],
            [0.0; 3],
            yaw_deg.to_radians(),
            w,
        );
        env.reset_to_state(s, 0);
        assert_relative_eq!(env.view_yaw(), want_deg.to_radians(), epsilon = 1e-9);
    }
}

mod body_radius_props {
    use nalgebra::Vector3;
    use proptest::prelude::*;
    use ucnc_quadsim::track::{Crossing, Gate, GateGeom};

    proptest! {
        /// A body is never luckier than a point: for any gate, radius in [0, opening / 2) and
        /// straight crossing, a body's pass is a point's pass, a point's collision is a body's
        /// collision, and a body's miss is a point's miss. The radius 0 geometry is the point's.
        #[test]
        fn a_body_is_never_luckier_than_a_point(
            heading in -180.0f64..180.0,
            opening in 0.5f64..3.0,
            frac in 0.0f64..1.0,
            y in -3.0f64..3.0,
            z in -3.0f64..3.0,
            back in any::<bool>(),
        ) {
            let mut gate = Gate::new([1.0, -2.0, 3.0], heading);
            gate.opening = opening;
            let r = frac * 0.5 * opening * 0.999;
            let (point, body) = (GateGeom::new(&gate), GateGeom::for_body(&gate, r));
            prop_assert_eq!(GateGeom::for_body(&gate, 0.0), point);
            let (n, l, c) = (gate.normal(), gate.lateral(), gate.center_vec());
            let at = |a: f64| c + n * a + l * y + Vector3::new(0.0, 0.0, z);
            let (p0, p1) = if back { (at(0.3), at(-0.2)) } else { (at(-0.2), at(0.3)) };
            let (cp, cb) = (point.crossing(&p0, &p1), body.crossing(&p0, &p1));
            if matches!(cb, Crossing::Forward { .. }) {
                prop_assert!(matches!(cp, Crossing::Forward { .. }), "{:?} {:?}", cp, cb);
            }
            if matches!(cp, Crossing::Collision { .. }) {
                prop_assert!(matches!(cb, Crossing::Collision { .. }), "{:?} {:?}", cp, cb);
            }
            if body.missed(&p0, &p1, 5.0) {
                prop_assert!(point.missed(&p0, &p1, 5.0));
            }
        }
    }
}

#[test]
fn the_knob_changes_inside_training_episodes_only_when_asked() {
    let hover = |env: &RaceEnv| {
        let _ = env;
        [-0.3f32, 0.0, 0.0, 0.0]
    };
    let cfg = |changes: Option<KnobChanges>, sampling: ConditioningSampling| EnvConfig {
        episode_time_limit: 20.0,
        conditioning: ConditioningConfig {
            changes,
            sampling,
            ..ConditioningConfig::default()
        },
        ..EnvConfig::default()
    };
    let every = KnobChanges {
        every_s: 0.5,
        probability: 1.0,
        max_step: 0.5,
        redraw: false,
        focus: None,
        ramp_per_s: None,
    };
    // 0.5 s at 50 Hz: a change after steps 25, 50, ... and at no other step
    let mut env = RaceEnv::new(cfg(Some(every), ConditioningSampling::Uniform)).unwrap();
    env.reset_at_start();
    let mut knob = env.conditioning().twr;
    let mut changes = 0;
    for k in 1..=60u32 {
        let a = hover(&env);
        let r = env.step(&a);
        assert!(!r.terminated, "hovering crashed at step {k}");
        let now = env.conditioning().twr;
        if k % 25 == 0 {
            assert_ne!(now, knob, "no change at step {k}");
            assert!((now - knob).abs() <= 0.5 * 2.9 + 1e-12);
            assert!((1.6..=4.5).contains(&now));
            changes += 1;
        } else {
            assert_eq!(now, knob, "a change at step {k}");
        }
        knob = now;
    }
    assert_eq!(changes, 2);
    // a fixed knob (references, evaluation) and no `changes` (the default) never move
    for c in [
        cfg(
            Some(every),
            ConditioningSampling::Fixed {
                twr: 3.0,
                view_offset_deg: 0.0,
            },
        ),
        cfg(None, ConditioningSampling::Uniform),
    ] {
        let mut env = RaceEnv::new(c).unwrap();
        env.reset_at_start();
        let knob = env.conditioning().twr;
        for _ in 0..60 {
            let a = hover(&env);
            env.step(&a);
            assert_eq!(env.conditioning().twr, knob);
        }
    }
}

/// With `ramp_per_s` a change reaches the knob as a ramp of at most that share of the range per
/// second (1 TWR/s here: 0.02 per 50 Hz step), and a snapshot taken mid-ramp resumes it.
#[test]
fn a_ramped_knob_change_moves_at_its_rate_and_resumes_from_a_snapshot() {
    let cfg = EnvConfig {
        episode_time_limit: 20.0,
        conditioning: ConditioningConfig {
            changes: Some(KnobChanges {
                every_s: 0.5,
                probability: 1.0,
                max_step: 0.5,
                ramp_per_s: Some(1.0 / 2.9),
                ..KnobChanges::default()
            }),
            ..ConditioningConfig::default()
        },
        ..EnvConfig::default()
    };
    let hover = [-0.3f32, 0.0, 0.0, 0.0];
    let mut env = RaceEnv::new(cfg.clone()).unwrap();
    env.reset_at_start();
    let mut knob = env.conditioning().twr;
    let (mut moving, mut largest) = (0, 0.0f64);
    let mut snap = None;
    let mut after_snap = Vec::new();
    for k in 1..=70u32 {
        assert!(!env.step(&hover).terminated, "hovering crashed at step {k}");
        let now = env.conditioning().twr;
        largest = largest.max((now - knob).abs());
        moving += (now != knob) as usize;
        assert!((1.6..=4.5).contains(&now));
        knob = now;
        if k == 30 {
            snap = Some(env.snapshot());
        } else if k > 30 {
            after_snap.push(now);
        }
    }
    assert!(largest <= 0.02 + 1e-9, "a step of {largest}");
    // the first change is due after step 25; the ramp moves it over many steps, not one
    assert!(moving > 10, "the knob moved at {moving} steps");
    let mut resumed = RaceEnv::new(cfg).unwrap();
    resumed.restore(&snap.expect("taken")).unwrap();
    for (k, want) in after_snap.iter().enumerate() {
        resumed.step(&hover);
        assert_eq!(resumed.conditioning().twr, *want, "step {}", k + 31);
    }
}

#[test]
fn knob_changes_reach_the_vector_envs_conditioning_buffer() {
    let cfg = EnvConfig {
        conditioning: ConditioningConfig {
            changes: Some(KnobChanges {
                every_s: 0.02,
                probability: 1.0,
                max_step: 1.0,
                redraw: true,
                focus: None,
                ramp_per_s: None,
            }),
            ..ConditioningConfig::default()
        },
        ..EnvConfig::default()
    };
    let mut v = RaceVecEnv::new(cfg, 8).unwrap();
    v.reset(4);
    let before = v.conditioning().to_vec();
    v.step(&[-0.3, 0.0, 0.0, 0.0].repeat(8)).unwrap();
    let after = v.conditioning().to_vec();
    // every env re-draws after every step (or starts a new episode): all eight differ
    assert!(
        before.iter().zip(&after).all(|(a, b)| a != b),
        "{before:?} {after:?}"
    );
    for c in &after {
        assert!((1.6..=4.5).contains(c));
    }
}
