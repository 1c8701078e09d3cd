//! The knob turned in flight (issue 34): the shipped TWR policy flies seeded random knob walks,
//! the TWR stepping every 2 s by up to 0.6 and by up to 1.5 inside its trained range over
//! 40 s flights from the standing start (`racing::knob_walk`, `eval --knob-walks`).
//! RESULTS.md exp34, exp42 and exp45 have the same walks over 100 and 500 seeds and what the
//! crashes are.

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

/// Issue 34's bar for steps of up to 0.6: no crash. The shipped default (the recipe's seed 2,
/// RESULTS.md exp45) meets it here and over walks 0..100 (5 of 500 crash).
#[test]
fn the_shipped_default_keeps_racing_through_small_turns_of_the_knob() {
    let c = crashes("../racing/assets/default", 0.6, 20);
    assert!(c.is_empty(), "walks that crashed: {c:?}");
}

/// Issue 34's bar for steps of up to 1.5 is at most 1 in 10; with the steps reaching the
/// policy at once the shipped default does not meet it (25 of walks 0..100, RESULTS.md exp45),
/// so this pins what it does: walks 3, 6, 8, 9, 11, 12, 13, 14, 15 and 19 of seeds 0..20
/// crash. The flights run the deployment forward on its portable kernel
/// (`LoadedPolicy::actor`), whose bits do not depend on the CPU, so the list is exact.
#[test]
fn the_shipped_default_through_large_turns_of_the_knob() {
    let c = crashes("../racing/assets/default", 1.5, 20);
    assert_eq!(
        c,
        vec![3, 6, 8, 9, 11, 12, 13, 14, 15, 19],
        "walks that crashed"
    );
    // the PPO default of sessions 1-22 crashes in more of the same walks
    let old = crashes("../racing/assets/exp3", 1.5, 20);
    assert!(old.len() > c.len(), "exp3 crashed in {old:?}");
}

/// Through a slew-rate limit of 1 TWR/s (`eval --walk-slew 1`, `fly --knob-slew 1`: a step of
/// the knob reaches the policy as a ramp), the default meets the bar for steps of up to 1.5 over
/// walks 0..100: 8 crash (25 without the limit; 34 of 500), and every one is a rise of the knob
/// from TWR 1.6-1.82, seven of them into gate 1 (RESULTS.md exp45). The small walks stay clean.
#[test]
fn a_slew_limit_on_the_knob_cuts_the_large_walks_crashes_threefold() {
    let dir = "../racing/assets/default";
    let c = crashes_through(dir, 1.5, 100, Some(1.0));
    assert_eq!(c, vec![1, 6, 8, 12, 15, 36, 76, 94], "walks that crashed");
    let raw = crashes(dir, 1.5, 100);
    assert_eq!(raw.len(), 25, "without the limit: {raw:?}");
    assert!(crashes_through(dir, 0.6, 100, Some(1.0)).is_empty());
}
