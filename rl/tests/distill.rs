//! DAgger distillation (`ucnc_rl::distill`) on the 1-D point env: a student learns two teachers
//! that split the knob's range between them, and equal seeds give equal students.

mod common;

use common::{var_values, PointEnv};
use policies::mlp::MlpPolicy;
use policies::{Activation, ConditionedPolicy};
use ucnc_rl::{distill, DistillConfig, KnobSwitch, RlError, Teacher};

/// `a = clip(gain (target - x), -1, 1)`: a proportional controller toward the knob.
struct Proportional(f32);

impl Teacher for Proportional {
    fn act_batch(&mut self, obs: &[f32], cond: &[f32], actions: &mut [f32]) -> Result<(), RlError> {
        for (r, a) in actions.iter_mut().enumerate() {
            *a = (self.0 * (cond[r] - obs[2 * r])).clamp(-1.0, 1.0);
        }
        Ok(())
    }
}

/// A stiff controller for targets below 0, a soft one above: the student must switch along the knob.
fn switch() -> KnobSwitch<Proportional> {
    KnobSwitch::new(
        0,
        1,
        2,
        1,
        vec![
            (-0.5, 0.0, Proportional(4.0)),
            (0.0, 0.5, Proportional(1.0)),
        ],
    )
    .unwrap()
}

fn cfg(seed: u64) -> DistillConfig {
    DistillConfig {
        iterations: 6,
        steps_per_iteration: 60,
        epochs: 30,
        minibatch_size: 128,
        learning_rate: 3e-3,
        exploration_std: 0.1,
        action_bounds: Some([-1.0, 1.0]),
        seed,
        ..Default::default()
    }
}

fn student(seed: u64) -> MlpPolicy {
    MlpPolicy::new(2, 1, 1, &[32, 32], Activation::Tanh, 0.0, seed).unwrap()
}

#[test]
fn the_student_learns_both_teachers_on_its_own_states() {
    let mut env = PointEnv::new(16);
    let mut s = student(0);
    let mut seen = Vec::new();
    let records = distill(&mut env, &mut s, &mut switch(), &cfg(3), |r, _| {
        seen.push(r.iteration);
        Ok(())
    })
    .unwrap();
    assert_eq!(
        seen,
        [0, 1, 2, 3, 4, 5],
        "the callback sees every iteration in order"
    );
    assert_eq!(records[0].beta, 1.0);
    assert_eq!(records[5].beta, 1.0 / 32.0);
    assert_eq!(records[0].new_samples, 16 * 60);
    assert_eq!(records[5].samples, 6 * 16 * 60);
    let first = records[0].loss_on_new;
    let last = records[5].loss_on_new;
    assert!(
        last < 0.05 * first && last < 5e-3,
        "on-policy disagreement {first} -> {last}"
    );

    // Checked independently of the data set: the student's mean against both teachers on a
    // grid of states and knobs, both sides of the switch.
    let (mut worst, mut sum, mut count, mut teacher) = (0.0f32, 0.0f32, 0usize, switch());
    for i in 0..21 {
        for j in 0..21 {
            let x = -1.0 + 0.1 * i as f32;
            let target = -0.45 + 0.045 * j as f32;
            let obs = candle_core::Tensor::from_slice(&[x, 0.5], (1, 2), &candle_core::Device::Cpu)
                .unwrap();
            let cond =
                candle_core::Tensor::from_slice(&[target], (1, 1), &candle_core::Device::Cpu)
                    .unwrap();
            let m = s
                .mean(&obs, &cond)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()[0]
                .clamp(-1.0, 1.0);
            let mut want = [0.0f32];
            teacher.act_batch(&[x, 0.5], &[target], &mut want).unwrap();
            // Away from the switch itself (where the teachers disagree by a jump).
            if target.abs() > 0.05 {
                worst = worst.max((m - want[0]).abs());
                sum += (m - want[0]).abs();
                count += 1;
            }
        }
    }
    // A student blind to the knob can do no better than the two teachers' midpoint, whose gap
    // on this grid averages 0.171 (largest 0.375); this one measured 0.048 (largest 0.263).
    let mean = sum / count as f32;
    assert!(
        mean < 0.08 && worst < 0.35,
        "gap to the teachers on the grid: mean {mean}, largest {worst}"
    );
}

/// Passes everything to a [`KnobSwitch`] and counts the episode ends it is told of.
struct Counting {
    inner: KnobSwitch<Proportional>,
    steps: usize,
    ended: usize,
}

impl Teacher for Counting {
    fn act_batch(&mut self, obs: &[f32], cond: &[f32], actions: &mut [f32]) -> Result<(), RlError> {
        self.inner.act_batch(obs, cond, actions)
    }
    fn episodes_ended(&mut self, ended: &[bool]) {
        assert_eq!(ended.len(), 8, "one flag per env");
        self.steps += 1;
        self.ended += ended.iter().filter(|&&e| e).count();
        self.inner.episodes_ended(ended);
    }
}

#[test]
fn the_teacher_is_told_of_every_episode_end() {
    let mut env = PointEnv::new(8);
    let mut s = student(0);
    let mut t = Counting {
        inner: switch(),
        steps: 0,
        ended: 0,
    };
    // The teacher always acts, without noise: from |x| < 1 toward |target| < 0.5 it never
    // leaves |x| < 2, so every episode runs its 20 steps and the 8 envs, started together,
    // end together every 20th step.
    let c = DistillConfig {
        iterations: 2,
        epochs: 1,
        teacher_probability: 1.0,
        teacher_decay: 1.0,
        exploration_std: 0.0,
        ..cfg(1)
    };
    distill(&mut env, &mut s, &mut t, &c, |_, _| Ok(())).unwrap();
    assert_eq!(t.steps, 2 * 60, "once per env step");
    assert_eq!(t.ended, 8 * 120 / 20, "every ended episode, and only those");
}

#[test]
fn equal_seeds_give_equal_students_and_the_log_std_stays() {
    let run = |seed| {
        let mut env = PointEnv::new(8);
        let mut s = MlpPolicy::new(2, 1, 1, &[32, 32], Activation::Tanh, -0.5, 1).unwrap();
        let c = DistillConfig {
            iterations: 2,
            epochs: 3,
            // Weight decay must not reach the log-std either (it has no gradient).
            adam: ucnc_rl::AdamWConfig {
                weight_decay: 0.1,
                ..Default::default()
            },
            ..cfg(seed)
        };
        distill(&mut env, &mut s, &mut switch(), &c, |_, _| Ok(())).unwrap();
        s
    };
    let (a, b, other) = (run(5), run(5), run(6));
    // The students start at log-std -0.5 and must still be there.
    assert_eq!(var_values(a.named_vars()), var_values(b.named_vars()));
    assert_ne!(var_values(a.named_vars()), var_values(other.named_vars()));
    assert_eq!(a.log_std().to_vec1::<f32>().unwrap(), [-0.5], "not trained");
}

#[test]
fn a_callback_error_stops_and_bad_sizes_are_refused() {
    let mut env = PointEnv::new(4);
    let mut s = student(0);
    let mut calls = 0;
    let err = distill(&mut env, &mut s, &mut switch(), &cfg(0), |_, _| {
        calls += 1;
        Err(RlError::ShapeMismatch("stop here".into()))
    })
    .unwrap_err();
    assert_eq!(calls, 1);
    assert!(err.to_string().contains("stop here"));

    let mut wide = MlpPolicy::new(3, 1, 1, &[4], Activation::Tanh, 0.0, 0).unwrap();
    let err = distill(&mut env, &mut wide, &mut switch(), &cfg(0), |_, _| Ok(())).unwrap_err();
    assert!(
        err.to_string().contains("student takes 3 observations"),
        "{err}"
    );

    let bad = DistillConfig {
        epochs: 0,
        ..cfg(0)
    };
    let err = distill(&mut env, &mut s, &mut switch(), &bad, |_, _| Ok(())).unwrap_err();
    assert!(err.to_string().contains("distill.epochs"), "{err}");
}
