//! The knob turned in flight (issue 34): the shipped TWR policy flies seeded random knob walks,
//! the TWR stepping every 2 s by up to 0.6 and by up to 1.5 inside its trained range over
//! 40 s flights from the standing start (`racing::knob_walk`, `eval --knob-walks`).
//! RESULTS.md exp34, exp42, exp45 and exp48 have the same walks over 100 and 500 seeds and
//! what the crashes are.

use racing::knob_walk::{fly_walk, KnobWalk};
use racing::run::LoadedPolicy;
use rayon::prelude::*;

fn crashes(dir: &str, max_step: f64, walks: u64) -> Vec<u64> {
    crashes_through(dir, max_step, walks, None)
}

/// The walks of `crashes`, the TWR flown through a slew-rate limit of `slew` TWR/s both ways.
fn crashes_through(dir: &str, max_step: f64, walks: u64, slew: Option<f64>) -> Vec<u64> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(dir);
    let lp = LoadedPolicy::load(&dir).expect("the shipped policy loads");
    let walk = KnobWalk {
        max_step,
        slew_up: slew,
        slew_down: slew,
        ..KnobWalk::default()
    };
    (0..walks)
        .into_par_iter()
        .filter_map(|s| {
            let o = fly_walk(&lp.env, &mut lp.actor(), s, &walk).expect("the walk flies");
            assert!(o.flight_time_s > 0.0);
            o.crashed.then_some(s)
        })
        .collect()
}

/// Issue 34's bar for steps of up to 0.6: no crash. The shipped default (the recipe's seed 3,
/// RESULTS.md exp48) meets it here; over walks 0..100 two crash at once (4 of 500), both into
/// gate 1: walk 26 0.66 s after a fall from TWR 2.34 to 1.81 at 12.2 m/s, walk 66 0.88 s after a
/// rise from 1.6 to 2.13. Through the slew limit below none of 500 crashes.
#[test]
fn the_shipped_default_keeps_racing_through_small_turns_of_the_knob() {
    let c = crashes("../racing/assets/default", 0.6, 20);
    assert!(c.is_empty(), "walks that crashed: {c:?}");
}

/// Issue 34's bar for steps of up to 1.5 is at most 1 in 10; with the steps reaching the
/// policy at once the shipped default does not meet it (25 of walks 0..100, RESULTS.md exp48),
/// so this pins what it does: walks 0, 3, 8, 9, 10, 11, 14, 17 and 19 of seeds 0..20 crash.
/// The flights run the deployment forward on its portable kernel (`LoadedPolicy::actor`),
/// whose bits do not depend on the CPU, so the list is exact.
#[test]
fn the_shipped_default_through_large_turns_of_the_knob() {
    let c = crashes("../racing/assets/default", 1.5, 20);
    assert_eq!(
        c,
        vec![0, 3, 8, 9, 10, 11, 14, 17, 19],
        "walks that crashed"
    );
    // the PPO default of sessions 1-22 crashes in more of the same walks
    let old = crashes("../racing/assets/exp3", 1.5, 20);
    assert!(old.len() > c.len(), "exp3 crashed in {old:?}");
}

/// Through a slew-rate limit of 1 TWR/s (`eval --walk-slew 1`; `fly --serve` flies a TWR slider
/// through it by default, `ucnc_deploy::SlewLimit`: a step of the knob reaches the policy as a
/// ramp), the default meets the bar for steps of up to 1.5 over
/// walks 0..100 with room to spare: walk 37 alone crashes (a rise from TWR 1.6 to 2.61 toward
/// gate 6; 25 without the limit, 4 of 500 with it), and none of the small walks (none of 500;
/// RESULTS.md exp48).
#[test]
fn a_slew_limit_on_the_knob_cuts_the_large_walks_crashes_to_one_in_a_hundred() {
    let dir = "../racing/assets/default";
    let c = crashes_through(dir, 1.5, 100, Some(1.0));
    assert_eq!(c, vec![37], "walks that crashed");
    let raw = crashes(dir, 1.5, 100);
    assert_eq!(raw.len(), 25, "without the limit: {raw:?}");
    assert!(crashes_through(dir, 0.6, 100, Some(1.0)).is_empty());
}

/// Which of the default's large-walk crashes could a policy have flown? Flown on from the
/// state in which the knob took its last step, with the knob then held (`eval --knob-walks N
/// --walk-step 1.5 --walk-rescuer DIR...`, `racing::knob_walk::rescue_from`), the committed
/// fixed-TWR references trained at the highest grid TWR not above the new value (three seeds)
/// race 5 s on without a crash from walks 0, 10, 14 and 17 of walks 0..20: those crashes were
/// not forced by physics (17 is a fall, from 3.10 to 2.01, rescued by fixed-1.82-s1). From the
/// others every reference crashes too, after rises as well as falls, so that says how far off
/// their own lines the references can fly, not that the falls are impossible. The walked
/// policy itself, flown on the same way, replays each crash.
#[test]
fn some_of_the_large_walks_crashes_are_flown_on_by_a_specialist() {
    use racing::knob_walk::rescue_from;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let lp = LoadedPolicy::load(&root.join("racing/assets/default")).unwrap();
    let grid = [
        1.60, 1.82, 2.05, 2.27, 2.49, 2.72, 2.94, 3.16, 3.38, 3.61, 3.83, 4.05, 4.28, 4.50,
    ];
    let walk = KnobWalk {
        max_step: 1.5,
        ..KnobWalk::default()
    };
    let rescued: Vec<u64> = (0..20u64)
        .into_par_iter()
        .filter_map(|s| {
            let o = fly_walk(&lp.env, &mut lp.actor(), s, &walk).unwrap();
            let state = o.state_at_last_step.as_ref().filter(|_| o.crashed)?;
            let twr = grid
                .iter()
                .copied()
                .filter(|t| *t <= o.twr_at_end + 1e-6)
                .fold(f64::NAN, f64::max);
            let fly_on = |p: &LoadedPolicy| {
                rescue_from(&lp.env, &p.env, &mut p.actor(), state, &o.knob_at_end, 5.0).unwrap()
            };
            assert!(
                fly_on(&lp).crashed,
                "walk {s}: the walked policy replays its crash"
            );
            let any = (1..=3).any(|seed| {
                let dir = root.join(format!("results/splits-twr/fixed-{twr:.2}-s{seed}"));
                !fly_on(&LoadedPolicy::load(&dir).unwrap()).crashed
            });
            any.then_some(s)
        })
        .collect();
    assert_eq!(
        rescued,
        vec![0, 10, 14, 17],
        "walks a reference flew on from"
    );
}
