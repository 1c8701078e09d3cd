//! Physics checks of the dynamics, integrator and low-level controller (issue 2, "Must show").

use approx::assert_relative_eq;
use nalgebra::{Quaternion, Vector3, Vector4};
use proptest::prelude::*;
use quadsim::math::{normalize, rotation_matrix};
use quadsim::{QuadParams, QuadState, Quadrotor, ResidualCoeffs};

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

/// Body-rate step response: from hover, a roll-rate set-point step of 0 -> 5 rad/s settles
/// within 5 % in under 0.25 s (motor lag 33 ms, gain 20 /s) and stays there.
#[test]
fn rate_controller_settles_a_step() {
    let q = quad();
    let p = q.params().clone();
    let mut s = QuadState::at_rest(Vector3::new(0.0, 0.0, 50.0), p.hover_motor_speed());
    let target = Vector3::new(5.0, 0.0, 0.0);
    let mut last_outside = 0.0;
    for k in 1..=1000 {
        q.step_ctbr(&mut s, p.gravity, &target, 1e-3);
        if (s.omega_body - target).norm() > 0.05 * 5.0 {
            last_outside = k as f64 * 1e-3;
        }
    }
    eprintln!("roll-rate step 0 -> 5 rad/s: 5 % settling time {last_outside:.3} s");
    assert!(last_outside < 0.25, "settling time {last_outside} s");
    assert!(
        last_outside > 0.02,
        "implausibly fast settling {last_outside} s"
    );
}

/// Yaw step 0 -> 2 rad/s settles within 5 % in under 0.3 s.
#[test]
fn rate_controller_settles_a_yaw_step() {
    let q = quad();
    let p = q.params().clone();
    let mut s = QuadState::at_rest(Vector3::new(0.0, 0.0, 50.0), p.hover_motor_speed());
    let target = Vector3::new(0.0, 0.0, 2.0);
    let mut last_outside = 0.0;
    for k in 1..=1000 {
        q.step_ctbr(&mut s, p.gravity, &target, 1e-3);
        if (s.omega_body - target).norm() > 0.05 * 2.0 {
            last_outside = k as f64 * 1e-3;
        }
    }
    eprintln!("yaw-rate step 0 -> 2 rad/s: 5 % settling time {last_outside:.3} s");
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
