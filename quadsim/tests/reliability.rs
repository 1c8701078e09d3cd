//! Issue 15: unstable or meaningless physics is refused where it enters (parameters, physics
//! step, replay input), never integrated into a plausible-looking wrong result, a NaN row or
//! a hang.

use nalgebra::Vector3;
use proptest::prelude::*;
use ucnc_quadsim::replay::{parse_commands, replay, ReplayMode, MAX_REPLAY_STEPS};
use ucnc_quadsim::*;

mod common;
use common::{hover_csv, replay_csv};

/// The stability bound of `QuadParams::max_stable_dt` for the defaults, worked by hand:
/// `1/2 min(2.785 * 0.033, 2 / 41, 2.785 * 0.807 / 0.42) = 1/2 * 0.04878 = 0.02439` s.
#[test]
fn max_stable_dt_of_the_defaults_is_the_documented_bound() {
    let p = QuadParams::default();
    approx::assert_relative_eq!(p.max_stable_dt(), 0.5 * 2.0 / 41.0, epsilon = 1e-12);
    let mut slow = p.clone();
    slow.rate_gains = [1.0; 3];
    approx::assert_relative_eq!(slow.max_stable_dt(), 0.5 * 2.785 * 0.033, epsilon = 1e-12);
}

/// `quadsim-replay --dt 0.1` on a hover command gave z = 31.8 m after 2 s instead of 1.90 m
/// (the motor mode `-1 / k_mot` times 0.1 s is outside RK4's stability interval). The step is
/// refused with the bound; just below the bound the hover stays put.
#[test]
fn replay_refuses_an_unstable_step_and_is_accurate_below_the_bound() {
    let p = QuadParams::default();
    let quad = Quadrotor::new(p.clone()).expect("model");
    let csv = hover_csv(p.hover_motor_speed(), &[0.0, 2.0]);
    let e = replay_csv(&quad, &csv, ReplayMode::Motors, 0.1)
        .expect_err("dt 0.1 must be refused")
        .to_string();
    assert!(e.contains("dt") && e.contains("too large"), "{e}");
    let ok = replay_csv(&quad, &csv, ReplayMode::Motors, 0.99 * p.max_stable_dt())
        .expect("below the bound");
    assert!(ok[1].1.pos_world.norm() < 1e-6, "{:?}", ok[1].1.pos_world);
}

/// A 1e-6 s motor time constant or a 1e-300 kg mass gave NaN or 1e15 m rows with exit 0.
/// Each is refused naming the field and the valid range.
#[test]
fn absurd_mass_and_time_constants_are_refused() {
    for (src, field) in [
        ("mass = 1e-300", "mass"),
        ("mass = 1e9", "mass"),
        ("motor_time_constant = 1e-6", "motor_time_constant"),
        ("inertia = [1e-300, 2e-3, 4e-3]", "inertia[0]"),
        ("rate_gains = [1e9, 20.0, 40.0]", "rate_gains[0]"),
        ("gravity = 1e10", "gravity"),
        ("rotor_positions = [[1e6, 0.1, 0.0], [-0.1, 0.1, 0.0], [-0.1, -0.1, 0.0], [0.1, 0.1, 0.0]]", "rotor_positions[0][0]"),
    ] {
        let e = QuadParams::from_toml_str(src).expect_err(src).to_string();
        assert!(e.contains(field) && e.contains("must be in"), "{src}: {e}");
    }
}

/// `physics_dt = 1e-8` never finished an update; a step beyond the RK4 bound is unstable. Both
/// are refused by `EnvConfig::validate`, naming `physics_dt`.
#[test]
fn env_physics_dt_is_bounded_on_both_sides() {
    for dt in ["1e-8", "0.04"] {
        let src = format!("policy_rate_hz = 25.0\nphysics_dt = {dt}\n");
        let e = EnvConfig::from_toml_str(&src).expect_err(dt).to_string();
        assert!(e.contains("physics_dt"), "{dt}: {e}");
    }
    // the motor time constant of the params is part of the bound
    let e = EnvConfig::from_toml_str("[params]\nmotor_time_constant = 2e-4\n")
        .expect_err("k_mot 2e-4 with dt 1e-3")
        .to_string();
    assert!(e.contains("physics_dt") && e.contains("too large"), "{e}");
}

/// A time gap of 1e7 s or more hung the replay (1e10 RK4 steps). The step budget is checked
/// before integrating, naming the line of the row.
#[test]
fn replay_time_gap_beyond_the_step_budget_is_refused_naming_the_line() {
    let p = QuadParams::default();
    let quad = Quadrotor::new(p.clone()).expect("model");
    let csv = hover_csv(p.hover_motor_speed(), &[0.0, 0.5, 1e7]);
    let e = replay_csv(&quad, &csv, ReplayMode::Motors, 1e-3)
        .expect_err("1e7 s gap")
        .to_string();
    assert!(
        e.contains("line 4") && e.contains(&MAX_REPLAY_STEPS.to_string()),
        "{e}"
    );
}

/// A state that overflows is an error naming the row, never written out as NaN: an initial
/// velocity of 1e200 m/s overflows the quadratic drag terms.
#[test]
fn non_finite_state_is_an_error_naming_the_row() {
    let setup = ucnc_quadsim::replay::ReplaySetup::from_toml_str(
        "[initial]\nvelocity = [1e200, 1e200, 0.0]\n",
    )
    .expect("setup");
    let p = setup.params.clone();
    let quad = Quadrotor::new(p.clone()).expect("model");
    let rows = parse_commands(
        hover_csv(p.hover_motor_speed(), &[0.0, 0.01]).as_bytes(),
        ReplayMode::Motors,
    )
    .expect("csv");
    let e = replay(
        &quad,
        setup.initial_state(),
        &rows,
        ReplayMode::Motors,
        1e-3,
    )
    .expect_err("overflow")
    .to_string();
    assert!(e.contains("non-finite") && e.contains("line 3"), "{e}");
}

/// Every numeric field of the replay setup (parameters and initial state), one at a time, as
/// an arbitrary float.
fn setup_with(field: usize, x: f64) -> ucnc_quadsim::replay::ReplaySetup {
    let mut s = ucnc_quadsim::replay::ReplaySetup::default();
    let p = &mut s.params;
    match field {
        0 => p.mass = x,
        1 => p.inertia[0] = x,
        2 => p.gravity = x,
        3 => p.rotor_positions[1][0] = x,
        4 => p.thrust_coeff = x,
        5 => p.kappa = x,
        6 => p.motor_time_constant = x,
        7 => p.motor_omega_min = x,
        8 => p.motor_omega_max = x,
        9 => p.motor_thrust_max = x,
        10 => p.body_rate_max[2] = x,
        11 => p.rate_gains[1] = x,
        12 => p.residual.fx[1] = x,
        13 => p.residual.fz[7] = x,
        14 => p.residual.tz[0] = x,
        15 => s.initial.velocity[0] = x,
        _ => s.initial.omega[2] = x,
    }
    s
}

fn any_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        prop::num::f64::ANY,
        -10.0f64..10.0,
        Just(1e-300),
        Just(1e300),
        Just(0.0),
        Just(-1.0),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, failure_persistence: None, ..ProptestConfig::default() })]

    /// Valid-looking but wrong parameters: the model is refused, or a 0.2 s closed-loop replay
    /// at the largest accepted step returns finite states or an error; never a panic, never a
    /// non-finite state.
    #[test]
    fn wrong_params_are_refused_or_integrate_finitely(field in 0usize..17, x in any_f64()) {
        let setup = setup_with(field, x);
        let p = &setup.params;
        let text = format!(
            "{}\n[initial]\n{}",
            toml::to_string(p).expect("toml"),
            toml::to_string(&setup.initial).expect("toml")
        );
        let parsed = ucnc_quadsim::replay::ReplaySetup::from_toml_str(&text);
        prop_assert_eq!(parsed.is_ok(), p.validate().is_ok() && setup.initial.validate(p).is_ok());
        if let (Ok(quad), Ok(_)) = (Quadrotor::new(p.clone()), setup.initial.validate(p)) {
            let rows = parse_commands("t,thrust,wx,wy,wz\n0,9.81,1,0,0\n0.2,9.81,0,0,0\n".as_bytes(), ReplayMode::Ctbr)
                .expect("csv");
            if let Ok(states) = replay(&quad, setup.initial_state(), &rows, ReplayMode::Ctbr, p.max_stable_dt()) {
                prop_assert!(states.iter().all(|(_, s)| s.is_finite()));
            }
        }
    }

    /// Valid-looking but wrong command CSVs (times with tiny, negative, repeated or huge gaps,
    /// arbitrary command values): an error or finite states, fast (no hang).
    #[test]
    fn wrong_command_csvs_error_or_replay_finitely(
        rows in proptest::collection::vec((prop_oneof![0.0f64..0.05, Just(0.0), Just(-1.0), Just(1e7), Just(1e300)], any_f64(), any_f64()), 1..6),
        ctbr in any::<bool>(),
    ) {
        let mode = if ctbr { ReplayMode::Ctbr } else { ReplayMode::Motors };
        let mut src = format!("{}\n", mode.header().join(","));
        let mut t = 0.0;
        for (dt, a, b) in &rows {
            t += dt;
            src.push_str(&format!("{t},{a},{b},{a},{b}\n"));
        }
        let p = QuadParams::default();
        let quad = Quadrotor::new(p.clone()).expect("model");
        if let Ok(cmds) = parse_commands(src.as_bytes(), mode) {
            if let Ok(states) = replay(&quad, InitialState::default().to_state(&p), &cmds, mode, 1e-3) {
                prop_assert!(states.iter().all(|(_, s)| s.is_finite()));
                prop_assert_eq!(states.len(), cmds.len());
            }
        }
    }

    /// Arbitrary bytes (not only valid UTF-8) to the CSV parser: an error or rows, no panic.
    #[test]
    fn arbitrary_bytes_to_the_csv_parser(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
        let _ = parse_commands(bytes.as_slice(), ReplayMode::Motors);
        let mut with_header = b"t,thrust,wx,wy,wz\n".to_vec();
        with_header.extend_from_slice(&bytes);
        let _ = parse_commands(with_header.as_slice(), ReplayMode::Ctbr);
    }

    /// Arbitrary bytes as a track, params or env file on disk: an error, no panic.
    #[test]
    fn arbitrary_bytes_as_files(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
        let dir = tempfile::tempdir().expect("temp dir");
        let f = dir.path().join("x.toml");
        std::fs::write(&f, &bytes).expect("write");
        let _ = Track::from_toml_file(&f);
        let _ = QuadParams::from_toml_file(&f);
        let _ = EnvConfig::from_toml_file(&f);
    }
}

/// The rate controller's hover command reaches the hover in the closed loop at the bound too
/// (the bound is a stability bound for the loop, not only for the motors).
#[test]
fn closed_loop_hover_is_stable_at_the_bound() {
    let p = QuadParams::default();
    let quad = Quadrotor::new(p.clone()).expect("model");
    let mut s = QuadState::at_rest(Vector3::zeros(), p.hover_motor_speed());
    s.omega_body = Vector3::new(1.0, -1.0, 0.5);
    let dt = p.max_stable_dt();
    for _ in 0..(2.0 / dt) as usize {
        quad.step_ctbr(&mut s, p.gravity, &Vector3::zeros(), dt);
    }
    assert!(s.omega_body.norm() < 1e-3, "{:?}", s.omega_body);
}
