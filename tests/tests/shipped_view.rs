//! The shipped viewing-knob policies reproduce their RESULTS.md section 6 rows: flying laps
//! from the standing start (eval protocol: 3 laps), lap time and the mean yaw error at
//! a few grid points, as `shipped_default.rs` does for the TWR policy.
//!
//! - `racing/assets/view`: film*-c on Split-S conditioned on the viewing offset in
//!   [-45, 45] deg (cond `[offset_deg]`);
//! - `racing/assets/twr-view`: film*-c conditioned on both knobs (cond `[twr, offset_deg]`).

use racing::eval::{eval_point, FlightSettings};
use racing::run::LoadedPolicy;

mod common;

fn load(asset: &str) -> LoadedPolicy {
    common::shipped(asset)
}

/// Flies `cond` and checks the lap time (s, within 0.01 s) and the mean yaw error (deg, within
/// 0.05 deg) against the figures RESULTS.md gives.
fn check(lp: &LoadedPolicy, cond: &[f32], lap: f64, yaw_deg: f64) {
    let s = eval_point(&lp.env, cond, &mut lp.actor(), &FlightSettings::default()).unwrap();
    common::assert_lap(&format!("{cond:?}"), &s, lap);
    assert!(
        (s.mean_yaw_error_deg - yaw_deg).abs() < 0.05,
        "{cond:?}: mean yaw error {} deg, RESULTS.md says {yaw_deg} deg",
        s.mean_yaw_error_deg
    );
}

#[test]
fn shipped_view_policies_are_film_star_c_with_their_knobs() {
    use quadsim::conditioning::ConditioningKind::{TwrView, View};
    for (name, knobs, kind) in [("view", 1, View), ("twr-view", 2, TwrView)] {
        let lp = load(name);
        assert_eq!(lp.policy.architecture().to_string(), "film*-c", "{name}");
        assert_eq!(
            lp.policy.config().conditioning.ranges.len(),
            knobs,
            "{name}"
        );
        assert_eq!(lp.env.conditioning.kind, kind, "{name}");
    }
}

#[test]
fn shipped_view_policy_reproduces_its_rows() {
    let lp = load("view");
    // (offset deg, mean lap time s, mean yaw error deg): RESULTS.md section 6
    for (offset, lap, yaw) in VIEW_ROWS {
        check(&lp, &[offset], lap, yaw);
    }
}

/// `racing/assets/view` (run m20s3): offset (deg), mean lap time (s), mean yaw error (deg),
/// from `eval --policy racing/assets/view --values=-44.69,-18.91,0,18.91,44.69`.
const VIEW_ROWS: [(f32, f64, f64); 3] = [
    (-44.69, 5.515, 18.652),
    (0.0, 5.485, 13.953),
    (44.69, 5.637, 19.286),
];

#[test]
fn shipped_twr_view_policy_reproduces_its_rows() {
    let lp = load("twr-view");
    for (twr, offset, lap, yaw) in TWR_VIEW_ROWS {
        check(&lp, &[twr, offset], lap, yaw);
    }
}

/// Every point of a 9 x 9 grid over both ranges (the corners included, where the two-knob
/// policy shipped until session 29, run twrview2, crashed at (1.6, +45) and (4.5, +45)) races,
/// with a mean yaw error of at most 25 deg: issue 34's bar, RESULTS.md exp47 (`eval --policy
/// racing/assets/twr-view --twr-points 9 --view-points 9`).
#[test]
fn shipped_twr_view_policy_races_a_9_by_9_grid_with_the_camera_on_the_gate() {
    let lp = load("twr-view");
    let mut flown = 0;
    for i in 0..9 {
        let twr = 1.6 + (4.5 - 1.6) * i as f32 / 8.0;
        for j in 0..9 {
            let offset = -45.0 + 90.0 * j as f32 / 8.0;
            let cond = [twr, offset];
            let s =
                eval_point(&lp.env, &cond, &mut lp.actor(), &FlightSettings::default()).unwrap();
            assert!(!s.crashed && !s.timed_out, "{cond:?}: did not race");
            assert!(
                s.mean_yaw_error_deg <= 25.0,
                "{cond:?}: mean yaw error {} deg, over 25",
                s.mean_yaw_error_deg
            );
            flown += 1;
        }
    }
    assert_eq!(flown, 81);
}

/// `racing/assets/twr-view` (run exp47b-s1): TWR, offset (deg), mean lap time (s), mean yaw
/// error (deg), from `eval --policy racing/assets/twr-view --twr-points 4 --view-points 5`.
const TWR_VIEW_ROWS: [(f32, f32, f64, f64); 3] = [
    (1.6, -45.0, 9.773, 15.904),
    (4.5, 0.0, 5.584, 15.088),
    (4.5, 45.0, 5.688, 22.902),
];
