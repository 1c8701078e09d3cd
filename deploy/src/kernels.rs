//! Dense layer kernels (plain Rust, no allocation per call).
//!
//! A layer `y = W x + b` with `W (out, in)` is stored **transposed** (`in` rows of `out_pad`
//! floats, `out_pad = out` rounded up to 16, padding zero), so the kernel is a sequence of
//! `y += x_i * W^T[i, :]` updates vectorized along the outputs, with the outputs held in
//! registers and no horizontal sums. Output buffers hold `out_pad` floats; the padded outputs
//! are exactly 0. Three kernels: AVX-512F, AVX2+FMA (explicit intrinsics, x86-64 only) and a
//! portable loop. The portable loop adds the products in input order, starting from the bias,
//! one rounding per multiply and per add (Rust never fuses them), so every target computes the
//! same bits with it; the AVX kernels use fused multiply-adds and split sums (other bits).
//!
//! Which kernels a CPU has: with the `std` feature by run-time detection; without it only
//! those the build enables at compile time (`-C target-feature`), so a no_std build never
//! runs an instruction its target may lack.

use alloc::vec;
use alloc::vec::Vec;

/// Rounds `n` up to a multiple of 16.
pub(crate) fn pad16(n: usize) -> usize {
    n.div_ceil(16) * 16
}

/// Which kernel to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// AVX-512F, 16 lanes.
    Avx512,
    /// AVX2 + FMA, 8 lanes.
    Avx2,
    /// Portable Rust (auto-vectorized by the compiler for the build target); the same bits on
    /// every target.
    Portable,
}

impl Kernel {
    /// Every kernel, fastest first (for tests and timing: filter with [`Kernel::is_supported`]).
    pub const ALL: [Kernel; 3] = [Kernel::Avx512, Kernel::Avx2, Kernel::Portable];

    /// The fastest kernel this CPU supports (see [`Kernel::is_supported`]).
    pub fn detect() -> Self {
        if Kernel::Avx512.is_supported() {
            Kernel::Avx512
        } else if Kernel::Avx2.is_supported() {
            Kernel::Avx2
        } else {
            Kernel::Portable
        }
    }

    /// Whether this CPU can run `self`: run-time detection with the `std` feature, the
    /// build's target features without it. [`Kernel::Portable`] always.
    pub fn is_supported(&self) -> bool {
        match self {
            Kernel::Portable => true,
            Kernel::Avx512 => has_avx512(),
            Kernel::Avx2 => has_avx2_fma(),
        }
    }
}

#[cfg(all(target_arch = "x86_64", feature = "std"))]
fn has_avx512() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
}

#[cfg(all(target_arch = "x86_64", feature = "std"))]
fn has_avx2_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

#[cfg(all(target_arch = "x86_64", not(feature = "std")))]
fn has_avx512() -> bool {
    cfg!(target_feature = "avx512f")
}

#[cfg(all(target_arch = "x86_64", not(feature = "std")))]
fn has_avx2_fma() -> bool {
    cfg!(all(target_feature = "avx2", target_feature = "fma"))
}

#[cfg(not(target_arch = "x86_64"))]
fn has_avx512() -> bool {
    false
}

#[cfg(not(target_arch = "x86_64"))]
fn has_avx2_fma() -> bool {
    false
}

/// `y = W x + b`, stored transposed and padded.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct DenseF32 {
    wt: Vec<f32>,
    b: Vec<f32>,
    n_in: usize,
    n_out: usize,
    out_pad: usize,
}

impl DenseF32 {
    /// From a row-major `(out, in)` weight and an `out` bias.
    #[cfg(test)]
    pub(crate) fn new(w: &[f32], b: &[f32], n_out: usize, n_in: usize) -> Self {
        Self::from_fn(|k| w[k], |r| b[r], n_out, n_in)
    }

    /// From the entries of a row-major `(out, in)` weight, `w(r * in + i)`, and of an `out`
    /// bias, `b(r)`.
    pub(crate) fn from_fn(
        w: impl Fn(usize) -> f32,
        b: impl Fn(usize) -> f32,
        n_out: usize,
        n_in: usize,
    ) -> Self {
        let out_pad = pad16(n_out);
        let mut wt = vec![0f32; n_in * out_pad];
        for r in 0..n_out {
            for i in 0..n_in {
                wt[i * out_pad + r] = w(r * n_in + i);
            }
        }
        let mut bp = vec![0f32; out_pad];
        for (r, v) in bp.iter_mut().enumerate().take(n_out) {
            *v = b(r);
        }
        Self {
            wt,
            b: bp,
            n_in,
            n_out,
            out_pad,
        }
    }

    pub(crate) fn n_out(&self) -> usize {
        self.n_out
    }

    /// Length an output buffer must have.
    pub(crate) fn out_pad(&self) -> usize {
        self.out_pad
    }

    /// `y[..out_pad] = W x[..in] + b` (padded outputs are 0).
    ///
    /// # Panics
    /// If `x.len() < in` or `y.len() < out_pad` (buffer sizes are fixed at construction).
    #[inline]
    pub(crate) fn forward(&self, x: &[f32], y: &mut [f32], kernel: Kernel) {
        let (x, y) = (&x[..self.n_in], &mut y[..self.out_pad]);
        match kernel {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Kernel::Avx512` is only selected where `Kernel::is_supported` found
            // AVX-512F (`Policy::set_kernel` checks it); slice lengths were fixed just above.
            Kernel::Avx512 => unsafe { x86::avx512(&self.wt, &self.b, x, y) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above, for AVX2 + FMA.
            Kernel::Avx2 => unsafe { x86::avx2(&self.wt, &self.b, x, y) },
            _ => portable(&self.wt, &self.b, x, y),
        }
    }
}

fn portable(wt: &[f32], b: &[f32], x: &[f32], y: &mut [f32]) {
    let n = y.len();
    y.copy_from_slice(b);
    for (i, &xi) in x.iter().enumerate() {
        let row = &wt[i * n..(i + 1) * n];
        for (yj, wj) in y.iter_mut().zip(row) {
            *yj += xi * wj;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use core::arch::x86_64::*;

    /// One kernel `y = b + x W` over `L`-lane vectors (`wt (x.len(), y.len())` row-major),
    /// written once for both instruction sets: blocks of 8 output vectors with the bias as the
    /// initial sum and the inputs added in order, then single output vectors whose input sum
    /// is split over 4 chains `(c0 + c1) + (c2 + c3)` to hide the FMA latency.
    macro_rules! dense_kernel {
        ($(#[$doc:meta])* $name:ident, $feature:literal, $lanes:literal, $zero:ident, $load:ident,
         $set1:ident, $fmadd:ident, $add:ident, $store:ident) => {
            $(#[$doc])*
            #[target_feature(enable = $feature)]
            pub(super) unsafe fn $name(wt: &[f32], b: &[f32], x: &[f32], y: &mut [f32]) {
                const L: usize = $lanes;
                let n = y.len();
                assert!(n.is_multiple_of(L) && b.len() == n && wt.len() == x.len() * n);
                let (wp, bp, yp) = (wt.as_ptr(), b.as_ptr(), y.as_mut_ptr());
                let mut o = 0;
                while o + 8 * L <= n {
                    let mut acc = [$zero(); 8];
                    for (v, a) in acc.iter_mut().enumerate() {
                        *a = $load(bp.add(o + L * v));
                    }
                    for (i, &xi) in x.iter().enumerate() {
                        let xv = $set1(xi);
                        let r = wp.add(i * n + o);
                        for (v, a) in acc.iter_mut().enumerate() {
                            *a = $fmadd($load(r.add(L * v)), xv, *a);
                        }
                    }
                    for (v, a) in acc.iter().enumerate() {
                        $store(yp.add(o + L * v), *a);
                    }
                    o += 8 * L;
                }
                while o < n {
                    let mut acc = [$zero(); 4];
                    let mut i = 0;
                    while i + 4 <= x.len() {
                        for (k, a) in acc.iter_mut().enumerate() {
                            let xv = $set1(x[i + k]);
                            *a = $fmadd($load(wp.add((i + k) * n + o)), xv, *a);
                        }
                        i += 4;
                    }
                    while i < x.len() {
                        let xv = $set1(x[i]);
                        acc[0] = $fmadd($load(wp.add(i * n + o)), xv, acc[0]);
                        i += 1;
                    }
                    let s = $add($add(acc[0], acc[1]), $add(acc[2], acc[3]));
                    $store(yp.add(o), $add($load(bp.add(o)), s));
                    o += L;
                }
            }
        };
    }

    dense_kernel!(
        /// # Safety
        /// Requires AVX-512F; `y.len() % 16 == 0`, `b.len() == y.len()`, `wt.len() == x.len() * y.len()`.
        avx512, "avx512f", 16, _mm512_setzero_ps, _mm512_loadu_ps, _mm512_set1_ps,
        _mm512_fmadd_ps, _mm512_add_ps, _mm512_storeu_ps
    );

    dense_kernel!(
        /// # Safety
        /// Requires AVX2 and FMA; `y.len() % 8 == 0`, `b.len() == y.len()`, `wt.len() == x.len() * y.len()`.
        avx2, "avx2,fma", 8, _mm256_setzero_ps, _mm256_loadu_ps, _mm256_set1_ps,
        _mm256_fmadd_ps, _mm256_add_ps, _mm256_storeu_ps
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    const KERNELS: [Kernel; 3] = Kernel::ALL;

    /// W = [[1, 2, 3], [4, 5, 6]], b = [0.5, -1], x = [1, 1, 2] -> y = [9.5, 20].
    #[test]
    fn hand_checked_all_kernels() {
        let d = DenseF32::new(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &[0.5, -1.0], 2, 3);
        for k in KERNELS.into_iter().filter(Kernel::is_supported) {
            let mut y = vec![7f32; d.out_pad()];
            d.forward(&[1.0, 1.0, 2.0], &mut y, k);
            assert_eq!(&y[..2], &[9.5, 20.0]);
            assert!(y[2..].iter().all(|&v| v == 0.0), "{k:?}: padding not zero");
        }
    }

    #[test]
    fn kernels_agree_on_odd_sizes() {
        for (n_out, n_in) in [(1, 1), (13, 31), (128, 128), (4, 130), (256, 1), (300, 7)] {
            let w: Vec<f32> = (0..n_out * n_in)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0)
                .collect();
            let b: Vec<f32> = (0..n_out).map(|i| i as f32 * 0.1).collect();
            let d = DenseF32::new(&w, &b, n_out, n_in);
            let x: Vec<f32> = (0..n_in)
                .map(|i| ((i * 13 % 17) as f32 - 8.0) / 8.0)
                .collect();
            let mut reference = vec![0f32; n_out];
            for r in 0..n_out {
                reference[r] = b[r] + (0..n_in).map(|i| w[r * n_in + i] * x[i]).sum::<f32>();
            }
            for k in KERNELS.into_iter().filter(Kernel::is_supported) {
                let mut y = vec![0f32; d.out_pad()];
                d.forward(&x, &mut y, k);
                for (a, e) in y.iter().zip(&reference) {
                    assert!(
                        (a - e).abs() <= 1e-4 * (1.0 + e.abs()),
                        "{k:?} {n_out}x{n_in}: {a} vs {e}"
                    );
                }
            }
        }
    }
}
