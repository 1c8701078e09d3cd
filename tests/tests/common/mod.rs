//! Helpers the integration tests share.
#![allow(dead_code)] // each test file uses some of them

use policies::{ConditionedPolicy, Policy};
use racing::eval::FlightSummary;
use racing::run::LoadedPolicy;

/// The shipped policy `name` (`default`, `robust`, `view`, `twr-view`, `exp3`), as the
/// binaries load it: from the bytes embedded in the library.
pub fn shipped(name: &str) -> LoadedPolicy {
    let s = racing::shipped::find(name).unwrap_or_else(|| panic!("no shipped policy {name}"));
    LoadedPolicy::shipped(s).unwrap_or_else(|e| panic!("shipped policy {name} loads: {e}"))
}

/// Asserts that flight `s` (named `what` in messages) raced its 3 laps without a crash, at a
/// mean lap time within 0.01 s of `lap` (the figure RESULTS.md gives).
pub fn assert_lap(what: &str, s: &FlightSummary, lap: f64) {
    assert!(!s.crashed, "{what}: crashed ({:?})", s.crash);
    assert_eq!(s.lap_times.len(), 3, "{what}");
    assert!(
        (s.mean_lap_time - lap).abs() < 0.01,
        "{what}: mean lap {} s, RESULTS.md says {lap} s",
        s.mean_lap_time
    );
}

/// Every weight of `p` by name, sorted by name, as plain numbers.
pub fn weights(p: &Policy) -> Vec<(String, Vec<f32>)> {
    let mut w: Vec<(String, Vec<f32>)> = p
        .named_vars()
        .into_iter()
        .map(|(n, v)| (n, v.as_tensor().flatten_all().unwrap().to_vec1().unwrap()))
        .collect();
    w.sort_by(|a, b| a.0.cmp(&b.0));
    w
}
