//! Runtime dispatch of the fused kernels' row-block passes to the CPU's widest vectors.
//!
//! The crate is compiled for its build target's baseline (on x86-64: SSE2, 4 lanes of `f32`),
//! so the kernels' own elementwise passes between the matrix products (bias and activation,
//! FiLM modulation, activation gradients, column sums, partial-gradient sums) run 4 lanes
//! wide even where the CPU has AVX-512 (`gemm`'s products already pick their kernel at run
//! time). Those passes are defined with `wide_fn!`, which compiles each one for the baseline,
//! AVX2 + FMA (x86-64-v3) and AVX-512 (x86-64-v4) and runs the widest the CPU has (or the one
//! [`set_level`] chose), so that their loops vectorize 4, 8 or 16 lanes wide.
//!
//! The results are bit-identical to the baseline build's: Rust never contracts `a * b + c`
//! into a fused multiply-add, and every reduction in these passes spells out its summation
//! order (elementwise, or explicit partial sums), which the compiler may not reassociate; only
//! the number of lanes changes. `tests::wide_passes_change_no_bit` in `fused.rs` checks it.

use std::sync::atomic::{AtomicU8, Ordering};

/// The instruction sets the kernels' passes are compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VectorLevel {
    /// The build target's baseline (on x86-64, SSE2).
    Baseline,
    /// x86-64-v3: AVX2, FMA (the instruction; results are not contracted), BMI.
    Avx2,
    /// x86-64-v4: AVX-512 F/BW/DQ/VL on top of v3.
    Avx512,
}

const UNSET: u8 = 0;
static LEVEL: AtomicU8 = AtomicU8::new(UNSET);

fn encode(l: VectorLevel) -> u8 {
    match l {
        VectorLevel::Baseline => 1,
        VectorLevel::Avx2 => 2,
        VectorLevel::Avx512 => 3,
    }
}

/// The widest level this CPU supports.
pub fn detect() -> VectorLevel {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        let v3 = has!("avx2") && has!("fma") && has!("bmi1") && has!("bmi2") && has!("lzcnt");
        if v3 && has!("avx512f") && has!("avx512bw") && has!("avx512dq") && has!("avx512vl") {
            return VectorLevel::Avx512;
        }
        if v3 {
            return VectorLevel::Avx2;
        }
    }
    VectorLevel::Baseline
}

/// The level the passes use now: [`detect`]'s unless [`set_level`] chose another.
pub fn level() -> VectorLevel {
    match LEVEL.load(Ordering::Relaxed) {
        1 => VectorLevel::Baseline,
        2 => VectorLevel::Avx2,
        3 => VectorLevel::Avx512,
        _ => {
            let l = detect();
            LEVEL.store(encode(l), Ordering::Relaxed);
            l
        }
    }
}

/// Use `l` from now on, process-wide (for A/B benchmarks and tests); a level the CPU lacks
/// falls back to the widest it has. Returns the level in effect.
pub fn set_level(l: VectorLevel) -> VectorLevel {
    let best = detect();
    let l = match (l, best) {
        (VectorLevel::Avx512, b) => b,
        (VectorLevel::Avx2, VectorLevel::Baseline) => VectorLevel::Baseline,
        (l, _) => l,
    };
    LEVEL.store(encode(l), Ordering::Relaxed);
    l
}

/// Define a function whose body is compiled three times, for the baseline, AVX2 and AVX-512,
/// and dispatched on [`level`] at each call (one relaxed atomic load). Helpers the body calls
/// are widened only where they are inlined into it, so they are `#[inline(always)]`. Meant for
/// loops over whole row blocks, not for per-element calls.
macro_rules! wide_fn {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,avx,fma,bmi1,bmi2,lzcnt")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn v4($($arg: $ty),*) {
                body($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,avx,fma,bmi1,bmi2,lzcnt")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn v3($($arg: $ty),*) {
                body($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            match $crate::kernels::simd::level() {
                // SAFETY: `level` reports a level only where `detect` found its features on
                // this CPU (`set_level` caps it the same way).
                $crate::kernels::simd::VectorLevel::Avx512 => return unsafe { v4($($arg),*) },
                $crate::kernels::simd::VectorLevel::Avx2 => return unsafe { v3($($arg),*) },
                $crate::kernels::simd::VectorLevel::Baseline => {}
            }
            body($($arg),*)
        }
    };
}
pub(crate) use wide_fn;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_level_never_exceeds_the_cpu() {
        let best = detect();
        assert_eq!(set_level(VectorLevel::Avx512), best);
        assert_eq!(set_level(VectorLevel::Baseline), VectorLevel::Baseline);
        assert_eq!(level(), VectorLevel::Baseline);
        set_level(best);
    }
}
