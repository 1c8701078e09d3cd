//! The shipped default policy (`racing/assets/default`, the recipe's seed 3: RESULTS.md exp48)
//! reproduces its RESULTS.md rows:
//! flying laps from the standing start at the grid's TWR values (eval protocol: 3 laps).

use racing::eval::{eval_point, FlightSettings};
use racing::run::LoadedPolicy;

mod common;

fn default_policy() -> LoadedPolicy {
    common::shipped("default")
}

#[test]
fn shipped_default_is_a_film_star_c_twr_policy() {
    let lp = default_policy();
    assert_eq!(lp.policy.architecture().to_string(), "film*-c");
    assert_eq!(lp.policy.config().conditioning.ranges.len(), 1);
    assert!(lp.sees_conditioning());
}

#[test]
fn shipped_default_reproduces_its_lap_times() {
    let lp = default_policy();
    let settings = FlightSettings::default();
    // (max TWR, mean lap time in RESULTS.md exp48, seed 3, s)
    for (twr, lap) in [(4.5f32, 5.1943), (1.6, 9.1284)] {
        let s = eval_point(&lp.env, &[twr], &mut lp.actor(), &settings).unwrap();
        common::assert_lap(&format!("TWR {twr}"), &s, lap);
    }
}
