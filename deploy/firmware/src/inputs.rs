// The firmware's fixed inputs, shared with the host test that checks its output
// (`deploy/tests/qemu.rs` `include!`s this file): plain `f32` arithmetic that rounds the same
// on every IEEE-754 target.

/// Rows the firmware runs.
pub const ROWS: usize = 16;

/// The knob (TWR of the shipped default, trained range [1.6, 4.5]) of each row: the ends,
/// values inside, and values outside (below, above, the next `f32` above `hi`, far out).
pub const KNOBS: [f32; ROWS] = [
    // inside: the ends, then between them
    1.6,
    4.5,
    3.05,
    2.0,
    2.5,
    3.0,
    3.5,
    4.0,
    4.25,
    1.75,
    // outside: below, above, zero, far above, negative, the next f32 above 4.5
    1.0,
    5.0,
    0.0,
    100.0,
    -2.0,
    4.500_000_5,
];

/// Observation `i` of row `r`: `mean[i] + std[i] * u` with `u` in `[-3, 3)` from a 64-bit LCG
/// (its high 24 bits, so `u`'s arithmetic is exact up to the last two roundings).
pub fn observation(r: usize, i: usize, mean: f32, std: f32) -> f32 {
    let mut s: u64 = 0x9e37_79b9_7f4a_7c15 ^ ((r as u64) << 32 | i as u64);
    for _ in 0..3 {
        s = s
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
    }
    let u = (s >> 40) as f32 / (1u32 << 24) as f32 * 6.0 - 3.0;
    mean + std * u
}

/// The knob a person asks for at each of 16 control steps [`SLEW_DT_S`] apart (a jump from 4.5
/// to 1.6, back up to 4.5, then down to 2.0), flown through a [`SLEW_RATE`] per second
/// `SlewLimit` on both machines (the limit's `f64` clock is software arithmetic on the MCU).
pub const SLEW_ASKED: [f32; 16] = [
    4.5, 1.6, 1.6, 1.6, 1.6, 1.6, 4.5, 4.5, 4.5, 4.5, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0,
];

/// Seconds between the steps of [`SLEW_ASKED`].
pub const SLEW_DT_S: f64 = 0.02;

/// The limit's rate both ways, units per second.
pub const SLEW_RATE: f64 = 1.0;
