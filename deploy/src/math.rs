//! The two transcendental functions the forward needs.
//!
//! [`tanh`] is a rational function of `f32` additions, multiplications and one division, so it
//! gives the same bits on every target (a host, a microcontroller) and vectorizes; the
//! training view of `policies` (`policies::flat`) uses the same function, so a policy with an
//! MLP FiLM generator or tanh layers trains and flies the same `tanh`.
//!
//! `ln` (the log-warped knob) is std's `f32::ln` with the `std` feature and the `libm` crate's
//! `logf` without it: both are accurate to about 1 ulp but are not guaranteed to round alike,
//! so a policy with a log-warped knob may differ in the last bits between a std and a no_std
//! build.

#[inline]
pub(crate) fn ln(x: f32) -> f32 {
    #[cfg(feature = "std")]
    {
        x.ln()
    }
    #[cfg(not(feature = "std"))]
    {
        libm::logf(x)
    }
}

/// `tanh x` without a libm call: Eigen's rational approximation `x P(x^2) / Q(x^2)` (degrees
/// 13 and 6) on `x` clamped to `+-7.9053`, where it reaches 1 in `f32`; within `4.1e-7` of
/// `tanh` on `[-10, 10]` (the test below), odd, `NaN` for `NaN`. Rust never contracts `a * b +
/// c` into a fused multiply-add, so every target computes the same bits.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    const A: [f32; 7] = [
        4.893_524_6e-3,
        6.372_619_3e-4,
        1.485_722_4e-5,
        5.122_297e-8,
        -8.604_672e-11,
        2.000_188e-13,
        -2.760_768_5e-16,
    ];
    const B: [f32; 4] = [4.893_525e-3, 2.268_434_6e-3, 1.185_347_1e-4, 1.198_258_4e-6];
    let x = x.clamp(-7.905_311, 7.905_311);
    let x2 = x * x;
    let mut p = A[6];
    let mut i = 6;
    while i > 0 {
        i -= 1;
        p = p * x2 + A[i];
    }
    let mut q = B[3];
    let mut j = 3;
    while j > 0 {
        j -= 1;
        q = q * x2 + B[j];
    }
    x * p / q
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tanh_is_tanh() {
        let mut worst = 0.0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 5e-5; // [-10, 10]
            let err = (tanh(x) as f64 - (x as f64).tanh()).abs();
            worst = worst.max(err);
            assert_eq!(tanh(-x), -tanh(x), "odd at {x}");
        }
        assert!(worst < 5e-7, "max error {worst}");
        assert_eq!(tanh(0.0), 0.0);
        assert!((tanh(1e-6) - 1e-6).abs() < 1e-12);
        assert!((tanh(50.0) - 1.0).abs() < 5e-7);
        assert!(tanh(f32::NAN).is_nan());
    }
}
