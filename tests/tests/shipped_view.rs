//! The shipped viewing-knob policies reproduce their RESULTS.md section 6 rows: flying laps
//! from the standing start (eval protocol: 3 laps), lap time and the mean yaw error at
//! a few grid points, as `shipped_default.rs` does for the TWR policy.
//!
//! - `examples/assets/view`: film*-c on Split-S conditioned on the viewing offset in
//!   [-45, 45] deg (cond `[offset_deg]`);
//! - `examples/assets/twr-view`: film*-c conditioned on both knobs (cond `[twr, offset_deg]`).

use examples::eval::{eval_point, FlightSettings};
use examples::run::LoadedPolicy;

fn load(asset: &str) -> LoadedPolicy {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../examples/assets")
        .join(asset);
    LoadedPolicy::load(&dir).unwrap_or_else(|e| panic!("examples/assets/{asset} loads: {e}"))
}

/// Flies `cond` and checks the lap time (s, within 0.01 s) and the mean yaw error (deg, within
/// 0.05 deg) against the figures RESULTS.md gives.
fn check(lp: &LoadedPolicy, cond: &[f32], lap: f64, yaw_deg: f64) {
    let s = eval_point(&lp.env, cond, &mut lp.actor(), &FlightSettings::default()).unwrap();
    assert!(!s.crashed, "{cond:?}: crashed ({:?})", s.crash);
    assert_eq!(s.lap_times.len(), 3, "{cond:?}");
    assert!(
        (s.mean_lap_time - lap).abs() < 0.01,
        "{cond:?}: mean lap {} s, RESULTS.md says {lap} s",
        s.mean_lap_time
    );
    assert!(
        (s.mean_yaw_error_deg - yaw_deg).abs() < 0.05,
        "{cond:?}: mean yaw error {} deg, RESULTS.md says {yaw_deg} deg",
        s.mean_yaw_error_deg
    );
}

#[test]
fn shipped_view_policy_is_a_film_star_c_view_policy() {
    let lp = load("view");
    assert_eq!(lp.policy.architecture().to_string(), "film*-c");
    assert_eq!(lp.policy.config().conditioning.ranges.len(), 1);
    assert_eq!(
        lp.env.conditioning.kind,
        quadsim::conditioning::ConditioningKind::View
    );
}

#[test]
fn shipped_view_policy_reproduces_its_rows() {
    let lp = load("view");
    // (offset deg, mean lap time s, mean yaw error deg): RESULTS.md section 6
    for (offset, lap, yaw) in VIEW_ROWS {
        check(&lp, &[offset], lap, yaw);
    }
}

/// `examples/assets/view` (run m20s3): offset (deg), mean lap time (s), mean yaw error (deg),
/// from `eval --policy examples/assets/view --values=-44.69,-18.91,0,18.91,44.69`.
const VIEW_ROWS: [(f32, f64, f64); 3] = [
    (-44.69, 5.515, 18.652),
    (0.0, 5.485, 13.953),
    (44.69, 5.637, 19.286),
];

#[test]
fn shipped_twr_view_policy_is_a_two_knob_film_star_c_policy() {
    let lp = load("twr-view");
    assert_eq!(lp.policy.architecture().to_string(), "film*-c");
    assert_eq!(lp.policy.config().conditioning.ranges.len(), 2);
    assert_eq!(
        lp.env.conditioning.kind,
        quadsim::conditioning::ConditioningKind::TwrView
    );
}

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

/// `examples/assets/twr-view` (run twrview2): TWR, offset (deg), mean lap time (s), mean yaw
/// error (deg), from `eval --policy examples/assets/twr-view --twr-points 4 --view-points 5`.
const TWR_VIEW_ROWS: [(f32, f32, f64, f64); 3] = [
    (1.6, -45.0, 10.384, 10.534),
    (4.5, 0.0, 5.596, 15.545),
    (4.5, -45.0, 5.664, 24.343),
];
