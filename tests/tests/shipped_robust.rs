//! The shipped robust TWR policy (`racing/assets/robust`) keeps what RESULTS.md section 5
//! says of it: its nominal lap times, within 2 % of the TWR default of sessions 1-22 (exp3) at every point of the
//! 14-point grid, and every point raced under each case of issue 14's list (drag x0.5 and x2
//! per body axis, the residual off, mass and thrust coefficient +-10 %, inertia +-20 %, motor
//! time constant x0.5 and x1.5, 20 ms of command latency), flown from
//! `racing/configs/perturbations.toml` as the `robustness` binary flies them.

use racing::eval::{default_grid, eval_point, FlightSettings};
use racing::robustness::{fly_cases, summarize, CaseTarget, PerturbationSet};
use racing::run::LoadedPolicy;

mod common;

fn asset(name: &str) -> LoadedPolicy {
    common::shipped(name)
}

/// Issue 14's must-show cases, by their names in the shipped perturbation set.
const MUST_RACE: [&str; 16] = [
    "drag-x x0.5",
    "drag-x x2",
    "drag-y x0.5",
    "drag-y x2",
    "drag-z x0.5",
    "drag-z x2",
    "residual off",
    "mass -10%",
    "mass +10%",
    "inertia -20%",
    "inertia +20%",
    "motor tau x0.5",
    "motor tau x1.5",
    "thrust coeff -10%",
    "thrust coeff +10%",
    "latency 20 ms",
];

#[test]
fn shipped_robust_policy_is_a_film_star_c_twr_policy_with_the_thrust_adaptation() {
    let lp = asset("robust");
    assert_eq!(lp.policy.architecture().to_string(), "film*-c");
    assert_eq!(lp.policy.config().conditioning.ranges.len(), 1);
    assert!(lp.env.thrust_adaptation.enabled);
}

#[test]
fn shipped_robust_policy_reproduces_its_lap_times_within_2_percent_of_the_default() {
    // the default it was distilled from and measured against: sessions 1-22's (exp3)
    let (robust, default) = (asset("robust"), asset("exp3"));
    let settings = FlightSettings::default();
    let grid = default_grid(&robust.env, 14, 0);
    assert_eq!(grid, default_grid(&default.env, 14, 0), "the same grid");
    // (max TWR, mean lap time in RESULTS.md section 5, s)
    let pinned = [(1.6f32, 9.621), (4.5, 5.155)];
    for cond in &grid {
        let r = eval_point(&robust.env, cond, &mut robust.actor(), &settings).unwrap();
        let d = eval_point(&default.env, cond, &mut default.actor(), &settings).unwrap();
        assert!(
            !r.crashed && r.lap_times.len() == 3,
            "{cond:?}: {:?}",
            r.crash
        );
        assert!(
            r.mean_lap_time <= 1.02 * d.mean_lap_time,
            "{cond:?}: {} s against the default's {} s",
            r.mean_lap_time,
            d.mean_lap_time
        );
        for (twr, lap) in pinned {
            if (cond[0] - twr).abs() < 1e-4 {
                common::assert_lap(&format!("TWR {twr}"), &r, lap);
            }
        }
    }
}

#[test]
fn shipped_robust_policy_races_every_point_under_each_must_show_case() {
    let lp = asset("robust");
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../racing/configs/perturbations.toml");
    let set = PerturbationSet::from_toml_file(&path, &lp.env).expect("the shipped set");
    let grid = default_grid(&lp.env, 14, 0);
    let flown = fly_cases(
        &lp.env,
        &set,
        &[CaseTarget::Plant],
        &grid,
        &FlightSettings::default(),
        &|| lp.actor(),
    )
    .expect("flights");
    let summaries = summarize(&flown);
    for name in MUST_RACE {
        let s = summaries
            .iter()
            .find(|s| s.name == name)
            .unwrap_or_else(|| panic!("{name} is in the shipped set"));
        assert!(
            s.all_raced(),
            "{name}: {} of 14 points crashed, {} timed out",
            s.crashed,
            s.timed_out
        );
    }
}
