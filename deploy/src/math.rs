//! The two transcendental functions the forward needs, from std where it is linked and from
//! `libm` where it is not.
//!
//! With the `std` feature these are std's `f32::ln` and `f32::tanh` (the platform's libm), so
//! a host build computes exactly what the `policies` crate computes; without it they are the
//! `libm` crate's `logf` and `tanhf`. Both are accurate to about 1 ulp but are not guaranteed
//! to round alike, so a policy with a log-warped knob or `tanh` activations may differ in the
//! last bits between a std and a no_std build. Policies with linear knobs and (leaky) ReLU
//! call neither.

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

#[inline]
pub(crate) fn tanh(x: f32) -> f32 {
    #[cfg(feature = "std")]
    {
        x.tanh()
    }
    #[cfg(not(feature = "std"))]
    {
        libm::tanhf(x)
    }
}
