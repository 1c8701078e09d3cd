//! The shipped default policy (`examples/assets/default`, the recipe's seed 3: RESULTS.md exp34)
//! reproduces its RESULTS.md rows:
//! flying laps from the standing start at the grid's TWR values (eval protocol: 3 laps).

use examples::eval::{eval_point, FlightSettings};
use examples::run::LoadedPolicy;

fn default_policy() -> LoadedPolicy {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/assets/default");
    LoadedPolicy::load(&dir).expect("the shipped default loads")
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
    // (max TWR, mean lap time in RESULTS.md exp34, seed 3, s)
    for (twr, lap) in [(4.5f32, 5.307), (1.6, 9.010)] {
        let s = eval_point(&lp.env, &[twr], &mut lp.actor(), &settings).unwrap();
        assert!(!s.crashed, "TWR {twr}: crashed ({:?})", s.crash);
        assert_eq!(s.lap_times.len(), 3, "TWR {twr}");
        assert!(
            (s.mean_lap_time - lap).abs() < 0.01,
            "TWR {twr}: mean lap {} s, RESULTS.md says {lap} s",
            s.mean_lap_time
        );
    }
}
