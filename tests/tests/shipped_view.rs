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

/// A known failure, pinned so that a re-shipped policy that fixes it updates RESULTS.md: the
/// two-knob policy crashes at the corner TWR 4.5, offset +45 deg (RESULTS.md section 6.2).
#[test]
fn shipped_twr_view_policy_still_crashes_where_results_md_says() {
    let lp = load("twr-view");
    let s = eval_point(
        &lp.env,
        &[4.5, 45.0],
        &mut lp.actor(),
        &FlightSettings::default(),
    )
    .unwrap();
    assert!(
        s.crashed,
        "TWR 4.5 / +45 deg no longer crashes: update RESULTS.md section 6.2"
    );
}

/// `racing/assets/twr-view` (run twrview2): TWR, offset (deg), mean lap time (s), mean yaw
/// error (deg), from `eval --policy racing/assets/twr-view --twr-points 4 --view-points 5`.
const TWR_VIEW_ROWS: [(f32, f32, f64, f64); 3] = [
    (1.6, -45.0, 10.384, 10.534),
    (4.5, 0.0, 5.596, 15.545),
    (4.5, -45.0, 5.664, 24.343),
];
