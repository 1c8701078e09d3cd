//! Physics checks of the dynamics, integrator and low-level controller (issue 2, "Must show").

use approx::assert_relative_eq;
use nalgebra::{Quaternion, Vector3, Vector4};
use proptest::prelude::*;
use ucnc_quadsim::math::{normalize, rotation_matrix};
use ucnc_quadsim::{QuadParams, QuadState, Quadrotor, ResidualCoeffs};

fn quad() -> Quadrotor {
    Quadrotor::new(QuadParams::default()).unwrap()
}

/// Hover equilibrium: at rest, motors at hover speed, thrust command g, zero rates: after
/// 10 s (10,000 RK4 steps with the controller in the loop) the vehicle has not moved.
#[test]
fn hover_equilibrium_holds_for_10_s() {
    let q = quad();
    let p = q.params().clone();
    let mut s = QuadState::at_rest(Vector3::new(1.0, 2.0, 3.0), p.hover_motor_speed());
    for _ in 0..10_000 {
        q.step_ctbr(&mut s, p.gravity, &Vector3::zeros(), 1e-3);
    }
    assert_relative_eq!(s.pos_world, Vector3::new(1.0, 2.0, 3.0), epsilon = 1e-9);
    assert_relative_eq!(s.vel_world, Vector3::zeros(), epsilon = 1e-9);
    assert_relative_eq!(s.omega_body, Vector3::zeros(), epsilon = 1e-12);
}

/// Free fall with rotors stopped (omega_min = 0) and no residual: z(t) = z0 - g t^2 / 2.
/// RK4 is exact for this quadratic, so the tolerance is round-off.
#[test]
fn free_fall_matches_g_t2_over_2() {
    let p = QuadParams {
        motor_omega_min: 0.0,
        residual: ResidualCoeffs::zero(),
        ..QuadParams::default()
    };
    let q = Quadrotor::new(p).unwrap();
    let mut s = QuadState::at_rest(Vector3::new(0.0, 0.0, 100.0), 0.0);
    for _ in 0..2000 {
        q.step(&mut s, &Vector4::zeros(), 1e-3);
    }
    // t = 2 s: 100 - 9.81 * 4 / 2 = 80.38
    assert_relative_eq!(s.pos_world.z, 80.38, epsilon = 1e-9);
    assert_relative_eq!(s.vel_world.z, -19.62, epsilon = 1e-9);
}

/// Torque-free rigid body: equal motor speeds give zero propeller torque, the default residual
/// torque is zero; angular momentum in the world frame `R J omega` and the rotational energy
/// `omega^T J omega / 2` are conserved (RK4 at 1 ms over 2 s: relative drift < 1e-9).
#[test]
fn torque_free_spin_conserves_momentum_and_energy() {
    let q = quad();
    let p = q.params().clone();
    let j = Vector3::from(p.inertia);
    let mut s = QuadState::at_rest(Vector3::zeros(), p.hover_motor_speed());
    s.omega_body = Vector3::new(3.0, 1.0, -2.0);
    let l0 = rotation_matrix(&s.q_world_body) * j.component_mul(&s.omega_body);
    let e0 = 0.5 * s.omega_body.dot(&j.component_mul(&s.omega_body));
    let cmd = Vector4::repeat(p.hover_motor_speed());
    for _ in 0..2000 {
        q.step(&mut s, &cmd, 1e-3);
    }
    let l1 = rotation_matrix(&s.q_world_body) * j.component_mul(&s.omega_body);
    let e1 = 0.5 * s.omega_body.dot(&j.component_mul(&s.omega_body));
    assert!(
        (l1 - l0).norm() / l0.norm() < 1e-9,
        "L drift {}",
        (l1 - l0).norm() / l0.norm()
    );
    assert!(
        (e1 - e0).abs() / e0 < 1e-9,
        "E drift {}",
        (e1 - e0).abs() / e0
    );
    // and it really rotated
    assert!((s.q_world_body.w - 1.0).abs() > 0.1);
}

fn rk4_run(dt: f64, t_end: f64) -> QuadState {
    let q = quad();
    let mut s = QuadState::at_rest(Vector3::zeros(), 1000.0);
    s.omega_body = Vector3::new(1.0, -2.0, 0.5);
    s.vel_world = Vector3::new(3.0, 1.0, 0.0);
    let cmd = Vector4::new(1200.0, 1500.0, 900.0, 1800.0);
    let n = (t_end / dt).round() as usize;
    for _ in 0..n {
        q.step(&mut s, &cmd, dt);
    }
    s
}

fn state_err(a: &QuadState, b: &QuadState) -> f64 {
    (a.pos_world - b.pos_world).norm()
        + (a.q_world_body.coords - b.q_world_body.coords).norm()
        + (a.vel_world - b.vel_world).norm()
        + (a.omega_body - b.omega_body).norm()
        + (a.motor_speeds - b.motor_speeds).norm() * 1e-3
}

/// RK4 is fourth order: halving the step divides the global error by about 16
/// (measured ratio is asserted to lie in [12, 20]).
#[test]
fn rk4_error_falls_16x_when_step_halves() {
    let t = 0.4;
    let reference = rk4_run(t / 6400.0, t);
    let e1 = state_err(&rk4_run(0.008, t), &reference);
    let e2 = state_err(&rk4_run(0.004, t), &reference);
    let ratio = e1 / e2;
    eprintln!("RK4 error at 8 ms {e1:e}, at 4 ms {e2:e}, ratio {ratio:.2}");
    assert!(
        (12.0..20.0).contains(&ratio),
        "ratio {ratio} (e1 {e1:e}, e2 {e2:e})"
    );
}

/// The 5 % settling time (s) of a body-rate set-point step `0 -> target` from hover: the
/// last time in 1 s of 1 ms steps at which the rates are more than 5 % of `|target|` off.
fn settling_time(target: Vector3<f64>) -> f64 {
    let q = quad();
    let p = q.params().clone();
    let mut s = QuadState::at_rest(Vector3::new(0.0, 0.0, 50.0), p.hover_motor_speed());
    let mut last_outside = 0.0;
    for k in 1..=1000 {
        q.step_ctbr(&mut s, p.gravity, &target, 1e-3);
        if (s.omega_body - target).norm() > 0.05 * target.norm() {
            last_outside = k as f64 * 1e-3;
        }
    }
    eprintln!("rate step 0 -> {target:?} rad/s: 5 % settling time {last_outside:.3} s");
    last_outside
}

/// Body-rate step response: from hover, a roll-rate set-point step of 0 -> 5 rad/s settles
/// within 5 % in under 0.25 s (motor lag 33 ms, gain 20 /s) and stays there.
#[test]
fn rate_controller_settles_a_step() {
    let last_outside = settling_time(Vector3::new(5.0, 0.0, 0.0));
    assert!(last_outside < 0.25, "settling time {last_outside} s");
    assert!(
        last_outside > 0.02,
        "implausibly fast settling {last_outside} s"
    );
}

/// Yaw step 0 -> 2 rad/s settles within 5 % in under 0.3 s.
#[test]
fn rate_controller_settles_a_yaw_step() {
    let last_outside = settling_time(Vector3::new(0.0, 0.0, 2.0));
    assert!(last_outside < 0.3, "settling time {last_outside} s");
}

fn arb_quat() -> impl Strategy<Value = Quaternion<f64>> {
    (-1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64)
        .prop_filter("non-zero", |(a, b, c, d)| {
            a * a + b * b + c * c + d * d > 1e-3
        })
        .prop_map(|(a, b, c, d)| {
            let mut q = Quaternion::new(a, b, c, d);
            normalize(&mut q);
            q
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// The quaternion stays unit under arbitrary motor commands.
    #[test]
    fn quaternion_stays_unit(q0 in arb_quat(),
                             cmds in prop::collection::vec(prop::array::uniform4(150.0..2800.0f64), 20),
                             w in prop::array::uniform3(-20.0..20.0f64)) {
        let quad = quad();
        let mut s = QuadState::at_rest(Vector3::zeros(), 1500.0);
        s.q_world_body = q0;
        s.omega_body = Vector3::from(w);
        for c in &cmds {
            for _ in 0..10 {
                quad.step(&mut s, &Vector4::from(*c), 1e-3);
            }
            prop_assert!((s.q_world_body.norm() - 1.0).abs() < 1e-12);
        }
    }

    /// Equal motor speeds (any speed, attitude and velocity) produce no rotation.
    #[test]
    fn symmetric_motor_speeds_give_no_rotation(q0 in arb_quat(), speed in 150.0..2800.0f64,
                                               v in prop::array::uniform3(-10.0..10.0f64)) {
        let quad = quad();
        let mut s = QuadState::at_rest(Vector3::zeros(), speed);
        s.q_world_body = q0;
        s.vel_world = Vector3::from(v);
        for _ in 0..200 {
            quad.step(&mut s, &Vector4::repeat(speed), 1e-3);
        }
        prop_assert!(s.omega_body.norm() < 1e-12);
        prop_assert!((s.q_world_body.coords - q0.coords).norm() < 1e-12);
    }
}

/// Mutation testing (issue 15) found that deleting the `-` of the pitch row of the allocation
/// matrix (`control.rs:27`) survived every test: the round trip `A^-1 A = I` holds for either
/// sign. Pinned by hand values: motors 1 and 4 (front, x = +0.0775 m) at 2 N, the rear ones at
/// 1 N give `tau_y = -sum x_i f_i = -0.155` N m (nose down is negative pitch torque).
#[test]
fn allocation_pitch_row_has_the_sign_of_r_cross_f() {
    let p = QuadParams::default();
    let a = ucnc_quadsim::control::allocation_matrix(&p);
    let w = a * Vector4::new(2.0, 1.0, 1.0, 2.0);
    assert_relative_eq!(w[0], 6.0, epsilon = 1e-12);
    assert_relative_eq!(w[1], 0.0, epsilon = 1e-12);
    assert_relative_eq!(w[2], -0.155, epsilon = 1e-12);
    // yaw: motors 1, 2 (s = +1) at 2 N, 3, 4 (s = -1) at 1 N: kappa * (2 + 2 - 1 - 1)
    let w = a * Vector4::new(2.0, 2.0, 1.0, 1.0);
    assert_relative_eq!(w[3], 0.022 * 2.0, epsilon = 1e-12);
}

/// The closed loop tracks a pitch-rate and a yaw-rate set-point (the roll axis is checked by
/// the replay test): a wrong sign in the controller's pitch or yaw allocation drives the rate
/// the other way. 0.3 s of 2 rad/s from rest ends above 1.5 rad/s on the commanded axis only.
#[test]
fn rate_controller_tracks_pitch_and_yaw_set_points() {
    let q = quad();
    let p = q.params().clone();
    for axis in [1usize, 2] {
        let mut s = QuadState::at_rest(Vector3::zeros(), p.hover_motor_speed());
        let mut w_ref = Vector3::zeros();
        w_ref[axis] = 2.0;
        for _ in 0..300 {
            q.step_ctbr(&mut s, p.gravity, &w_ref, 1e-3);
        }
        assert!(s.omega_body[axis] > 1.5, "axis {axis}: {:?}", s.omega_body);
        for other in (0..3).filter(|&k| k != axis) {
            assert!(
                s.omega_body[other].abs() < 0.05,
                "axis {axis}: {:?}",
                s.omega_body
            );
        }
    }
}

/// Mutation testing found that flipping the sign of the gyroscopic term of the rate controller
/// (`control.rs:92`) survived: at zero rates it vanishes. With `omega_ref = omega` the
/// proportional term is zero and the commanded torque must be exactly `omega x J omega`:
/// for `omega = (1, 2, 0.5)` rad/s and `J = diag(2.5, 2.1, 4.3) g m^2` that is
/// `(2.2, -0.9, -0.8) 1e-3` N m, worked by hand.
#[test]
fn rate_controller_feeds_forward_the_gyroscopic_torque() {
    let p = QuadParams::default();
    let c = ucnc_quadsim::control::RateController::new(&p);
    let omega = Vector3::new(1.0, 2.0, 0.5);
    let cmd = c.motor_commands(p.gravity, &omega, &omega);
    let f = cmd.map(|w| p.thrust_coeff * w * w);
    let w = ucnc_quadsim::control::allocation_matrix(&p) * f;
    assert_relative_eq!(w[0], p.mass * p.gravity, epsilon = 1e-9);
    assert_relative_eq!(w[1], 2.2e-3, epsilon = 1e-9);
    assert_relative_eq!(w[2], -0.9e-3, epsilon = 1e-9);
    assert_relative_eq!(w[3], -0.8e-3, epsilon = 1e-9);
}

/// Mutation testing found `RateController::c_max` could return 0 or 1 unnoticed. It is the
/// platform's `4 motor_thrust_max / m` = 36 / 0.807 = 44.61 m/s^2, and thrust above it is
/// saturated to it.
#[test]
fn rate_controller_c_max_is_the_platforms() {
    let p = QuadParams::default();
    let c = ucnc_quadsim::control::RateController::new(&p);
    assert_relative_eq!(c.c_max(), 36.0 / 0.807, epsilon = 1e-9);
    assert_relative_eq!(c.c_max(), p.c_max(), epsilon = 1e-12);
    assert_relative_eq!(c.rate_max(), Vector3::new(10.0, 10.0, 4.0));
}

/// Mutation testing found `QuadState::is_finite` with `&&` turned into `||` survived: one
/// non-finite component anywhere must make the state non-finite.
#[test]
fn quad_state_is_finite_checks_every_component() {
    let good = QuadState::at_rest(Vector3::new(1.0, 2.0, 3.0), 1000.0);
    assert!(good.is_finite());
    for bad in [f64::NAN, f64::INFINITY] {
        let mut cases = Vec::new();
        for k in 0..3 {
            let mut s = good;
            s.pos_world[k] = bad;
            cases.push(s);
            let mut s = good;
            s.vel_world[k] = bad;
            cases.push(s);
            let mut s = good;
            s.omega_body[k] = bad;
            cases.push(s);
        }
        for k in 0..4 {
            let mut s = good;
            s.motor_speeds[k] = bad;
            cases.push(s);
            let mut s = good;
            s.q_world_body.coords[k] = bad;
            cases.push(s);
        }
        for (i, s) in cases.iter().enumerate() {
            assert!(!s.is_finite(), "case {i} with {bad}");
        }
    }
}

/// Mutation testing found `Quadrotor::params` returning the default parameters survived (every
/// test used the defaults). The model keeps the parameters it was built from.
#[test]
fn quadrotor_keeps_its_own_parameters() {
    let p = QuadParams {
        mass: 1.1,
        ..QuadParams::default()
    };
    let q = Quadrotor::new(p.clone()).unwrap();
    assert_eq!(q.params(), &p);
}

/// Mutation testing found that the residual's inputs and signs were unchecked at rest: the
/// default residual vanishes at zero velocity and has no `m_mean` or torque terms. By hand,
/// identity attitude, hover motors `w`:
/// - moving at `v = (1, 0, 0)` m/s the linear drag gives `v_dot.x = -0.26 / 0.807` m/s^2;
/// - `fz[3] = 1e-7` N/(rad/s)^2 adds `1e-7 * mean(Omega^2) = 1e-7 w^2` N of lift;
/// - `tx[0] = 1e-3` N m gives `omega_dot.x = 1e-3 / 2.5e-3 = 0.4` rad/s^2.
#[test]
fn residual_force_and_torque_enter_the_derivative_with_their_signs() {
    let p = QuadParams::default();
    let w = p.hover_motor_speed();
    let cmd = Vector4::repeat(w);
    let q = Quadrotor::new(p.clone()).unwrap();
    let mut s = QuadState::at_rest(Vector3::zeros(), w);
    s.vel_world = Vector3::new(1.0, 0.0, 0.0);
    let d = q.derivative(&s, &cmd);
    assert_relative_eq!(d.vel_world.x, -0.26 / 0.807, epsilon = 1e-12);

    let mut r = ResidualCoeffs::zero();
    r.fz[3] = 1e-7;
    r.tx[0] = 1e-3;
    let q = Quadrotor::new(QuadParams {
        residual: r,
        ..p.clone()
    })
    .unwrap();
    let s = QuadState::at_rest(Vector3::zeros(), w);
    let d = q.derivative(&s, &cmd);
    assert_relative_eq!(d.vel_world.z, 1e-7 * w * w / 0.807, epsilon = 1e-9);
    assert_relative_eq!(d.omega_body.x, 0.4, epsilon = 1e-9);
}

/// Mutation testing found `Quadrotor::thrust` unchecked (0, 1, -1 or `c_l + Omega^2` all
/// survived). At hover speed the four rotors carry the weight: `4 c_l w^2 = m g`; at twice
/// the speed, four times that.
#[test]
fn quadrotor_thrust_is_c_l_times_the_sum_of_squared_speeds() {
    let q = quad();
    let p = q.params().clone();
    let w = p.hover_motor_speed();
    let s = QuadState::at_rest(Vector3::zeros(), w);
    assert_relative_eq!(q.thrust(&s), p.mass * p.gravity, epsilon = 1e-9);
    let s = QuadState::at_rest(Vector3::zeros(), 2.0 * w);
    assert_relative_eq!(q.thrust(&s), 4.0 * p.mass * p.gravity, epsilon = 1e-9);
}
