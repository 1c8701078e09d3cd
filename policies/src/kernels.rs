//! Dense matrix-vector kernels for the deployment path (plain Rust, no allocation).
//!
//! Weights are stored row-major with each row padded to a multiple of 8 floats (zeros), and
//! input buffers are padded the same way (zeros), so the SIMD loop has no tail. On x86-64 with
//! AVX2 and FMA (checked once at construction) an explicit-intrinsics kernel runs eight rows
//! at a time; elsewhere a portable loop with eight partial sums is used.

/// Rounds `n` up to a multiple of 8.
pub(crate) fn pad8(n: usize) -> usize {
    n.div_ceil(8) * 8
}

/// `y = W x + b` with `W (out, in)` stored padded.
#[derive(Debug, Clone)]
pub(crate) struct DenseF32 {
    w: Vec<f32>,
    b: Vec<f32>,
    stride: usize,
    n_out: usize,
}

impl DenseF32 {
    /// From a row-major `(out, in)` weight and an `out` bias.
    pub(crate) fn new(w: &[f32], b: &[f32], n_out: usize, n_in: usize) -> Self {
        let stride = pad8(n_in);
        let mut wp = vec![0f32; n_out * stride];
        for r in 0..n_out {
            wp[r * stride..r * stride + n_in].copy_from_slice(&w[r * n_in..(r + 1) * n_in]);
        }
        Self {
            w: wp,
            b: b.to_vec(),
            stride,
            n_out,
        }
    }

    pub(crate) fn stride(&self) -> usize {
        self.stride
    }

    pub(crate) fn n_out(&self) -> usize {
        self.n_out
    }

    /// `y[..] = W[rows] x + b[rows]` for the row range `rows.start .. rows.start + y.len()`.
    ///
    /// `x` must hold at least `stride` floats with zeros (or finite values) past `n_in`.
    #[inline]
    pub(crate) fn forward_rows(&self, x: &[f32], y: &mut [f32], row0: usize, simd: bool) {
        let n = y.len();
        assert!(x.len() >= self.stride && row0 + n <= self.n_out);
        let w = &self.w[row0 * self.stride..(row0 + n) * self.stride];
        let b = &self.b[row0..row0 + n];
        #[cfg(target_arch = "x86_64")]
        {
            if simd {
                // SAFETY: `simd` is only true when AVX2 and FMA were detected at run time
                // (`simd_available`); slice bounds are checked above and inside.
                unsafe { avx2::matvec(w, b, &x[..self.stride], y, self.stride) };
                return;
            }
        }
        let _ = simd;
        portable_matvec(w, b, &x[..self.stride], y, self.stride);
    }

    /// `y = W x + b` (all rows).
    #[inline]
    pub(crate) fn forward(&self, x: &[f32], y: &mut [f32], simd: bool) {
        let n = self.n_out;
        self.forward_rows(x, &mut y[..n], 0, simd);
    }
}

/// Whether the SIMD kernel can run on this CPU.
pub(crate) fn simd_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

fn portable_matvec(w: &[f32], b: &[f32], x: &[f32], y: &mut [f32], stride: usize) {
    for (r, yr) in y.iter_mut().enumerate() {
        let row = &w[r * stride..(r + 1) * stride];
        let mut acc = [0f32; 8];
        for (wc, xc) in row.chunks_exact(8).zip(x.chunks_exact(8)) {
            for l in 0..8 {
                acc[l] += wc[l] * xc[l];
            }
        }
        *yr = b[r] + acc.iter().sum::<f32>();
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn hsum(v: __m256) -> f32 {
        let lo = _mm256_castps256_ps128(v);
        let hi = _mm256_extractf128_ps(v, 1);
        let s = _mm_add_ps(lo, hi);
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
        _mm_cvtss_f32(s)
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn rows<const R: usize>(w: *const f32, x: *const f32, stride: usize, out: &mut [f32; R]) {
        let mut acc = [_mm256_setzero_ps(); R];
        let mut i = 0;
        while i < stride {
            let xv = _mm256_loadu_ps(x.add(i));
            for (r, a) in acc.iter_mut().enumerate() {
                *a = _mm256_fmadd_ps(_mm256_loadu_ps(w.add(r * stride + i)), xv, *a);
            }
            i += 8;
        }
        for r in 0..R {
            out[r] = hsum(acc[r]);
        }
    }

    /// # Safety
    /// Requires AVX2 and FMA. `w` holds `y.len() * stride` floats, `x` at least `stride`,
    /// `b` at least `y.len()`, and `stride % 8 == 0`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn matvec(w: &[f32], b: &[f32], x: &[f32], y: &mut [f32], stride: usize) {
        let n = y.len();
        assert!(stride % 8 == 0 && w.len() >= n * stride && x.len() >= stride && b.len() >= n);
        let (wp, xp) = (w.as_ptr(), x.as_ptr());
        let mut r = 0;
        while r + 8 <= n {
            let mut o = [0f32; 8];
            rows::<8>(wp.add(r * stride), xp, stride, &mut o);
            for k in 0..8 {
                y[r + k] = b[r + k] + o[k];
            }
            r += 8;
        }
        while r + 4 <= n {
            let mut o = [0f32; 4];
            rows::<4>(wp.add(r * stride), xp, stride, &mut o);
            for k in 0..4 {
                y[r + k] = b[r + k] + o[k];
            }
            r += 4;
        }
        while r < n {
            let mut o = [0f32; 1];
            rows::<1>(wp.add(r * stride), xp, stride, &mut o);
            y[r] = b[r] + o[0];
            r += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// W = [[1, 2, 3], [4, 5, 6]], b = [0.5, -1], x = [1, 1, 2] -> y = [9.5, 20].
    #[test]
    fn hand_checked_both_kernels() {
        let d = DenseF32::new(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &[0.5, -1.0], 2, 3);
        let mut x = vec![0f32; d.stride()];
        x[..3].copy_from_slice(&[1.0, 1.0, 2.0]);
        for simd in [false, simd_available()] {
            let mut y = [0f32; 2];
            d.forward(&x, &mut y, simd);
            assert_eq!(y, [9.5, 20.0]);
        }
    }

    #[test]
    fn simd_matches_portable_on_odd_sizes() {
        for (n_out, n_in) in [(1, 1), (13, 31), (128, 128), (4, 130)] {
            let w: Vec<f32> = (0..n_out * n_in).map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0).collect();
            let b: Vec<f32> = (0..n_out).map(|i| i as f32 * 0.1).collect();
            let d = DenseF32::new(&w, &b, n_out, n_in);
            let mut x = vec![0f32; d.stride()];
            for (i, xi) in x.iter_mut().take(n_in).enumerate() {
                *xi = ((i * 13 % 17) as f32 - 8.0) / 8.0;
            }
            let (mut y1, mut y2) = (vec![0f32; n_out], vec![0f32; n_out]);
            d.forward(&x, &mut y1, false);
            d.forward(&x, &mut y2, simd_available());
            for (a, b) in y1.iter().zip(&y2) {
                assert!((a - b).abs() <= 1e-4 * (1.0 + a.abs()), "{a} vs {b}");
            }
        }
    }
}
