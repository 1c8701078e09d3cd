//! `bf16` matrix products on Intel AMX tiles with `f32` accumulation, for the fused kernels'
//! [`crate::kernels::fused::Matmul::Bf16`].
//!
//! `C (m, n) [+]= A (m, k) B (k, n)`: both operands are rounded to `bf16` (round to nearest
//! even, 8 significant bits: a relative error of at most `2^-8` per element), multiplied on the
//! tiles with exact products and summed in `f32` (`TDPBF16PS`), so for a dot product of length
//! `k` the error against the exact product is at most about `2^-7 sum |a_i b_i|`, whatever `k`
//! (plus the `f32` summation's own).
//!
//! How: `A` is copied into a zero-padded row-major `bf16` buffer (`m` and `k` rounded up to 32),
//! `B` into the pair-interleaved ("VNNI") layout the tile product reads (row `r` holds
//! `B[2r, j], B[2r + 1, j]` for every column `j`), and each 32 x 32 block of `C` is held in four
//! accumulator tiles while the `k` dimension is swept in steps of 32. The buffers are per
//! thread and reused, so nothing is allocated once a thread has seen its largest product.
//!
//! Availability: x86-64 with AMX-TILE and AMX-BF16 (Intel Xeon 4th generation, Sapphire
//! Rapids, and later) on Linux, which must grant the process the tile state
//! (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`, asked once). [`available`] says
//! whether this process may use it; elsewhere the callers keep `f32`.

/// Whether the AMX `bf16` kernel can run in this process (checked once).
pub fn available() -> bool {
    imp::available()
}

/// A right-hand operand `B (k, n)` converted to `bf16` in the pair-interleaved layout the tile
/// product reads, for use by many [`matmul_packed`] calls (on any thread).
#[derive(Clone, Debug, Default)]
pub struct PackedRhs {
    k: usize,
    n: usize,
    /// Columns rounded up to 32.
    np: usize,
    /// `k` rounded up to 32.
    kp: usize,
    /// `(kp / 2, np)`: `data[r * np + j]` holds `B[2r, j]` (low half) and `B[2r + 1, j]`.
    data: Vec<u32>,
}

impl PackedRhs {
    /// Packs `B[p, j] = rhs[p * rs + j * cs]` (reusing this value's buffer).
    ///
    /// # Panics
    /// If `rhs` is too small for the shape and strides.
    pub fn pack(&mut self, k: usize, n: usize, rhs: &[f32], rs: usize, cs: usize) {
        assert!(
            k == 0 || n == 0 || rhs.len() > (k - 1) * rs + (n - 1) * cs,
            "PackedRhs: rhs too small"
        );
        let (np, kp) = (n.div_ceil(32) * 32, k.div_ceil(32) * 32);
        self.data.clear();
        self.data.resize(kp / 2 * np, 0);
        let at = |p: usize, j: usize| if p < k { rhs[p * rs + j * cs] } else { 0.0 };
        for r in 0..k.div_ceil(2) {
            let row = &mut self.data[r * np..r * np + n];
            let (p0, p1) = (2 * r, 2 * r + 1);
            if cs == 1 && p1 < k {
                let lo = &rhs[p0 * rs..p0 * rs + n];
                let hi = &rhs[p1 * rs..p1 * rs + n];
                for ((d, &x), &y) in row.iter_mut().zip(lo).zip(hi) {
                    *d = pair(x, y);
                }
            } else {
                for (j, d) in row.iter_mut().enumerate() {
                    *d = pair(at(p0, j), at(p1, j));
                }
            }
        }
        (self.k, self.n, self.np, self.kp) = (k, n, np, kp);
    }

    /// `(k, n)`.
    pub fn shape(&self) -> (usize, usize) {
        (self.k, self.n)
    }
}

/// Two `bf16` in one `u32`: `lo` in the low half (the even `k`), `hi` in the high half.
#[inline(always)]
fn pair(lo: f32, hi: f32) -> u32 {
    (bf16_bits(lo) as u32) | ((bf16_bits(hi) as u32) << 16)
}

/// `dst (m, n) = [dst +] lhs (m, k) @ B` with `lhs[i * lhs_rs + p * lhs_cs]`, `B` packed by
/// [`PackedRhs::pack`] and `dst` row-major, in `bf16` with `f32` accumulation.
///
/// # Panics
/// If [`available`] is false, or `lhs` / `dst` are too small.
pub fn matmul_packed(
    m: usize,
    dst: &mut [f32],
    accumulate: bool,
    lhs: &[f32],
    lhs_rs: usize,
    lhs_cs: usize,
    b: &PackedRhs,
) {
    assert!(available(), "matmul_bf16: AMX-BF16 is not available");
    let (k, n) = (b.k, b.n);
    if begin_product(
        "matmul_bf16",
        (m, n, k),
        dst,
        accumulate,
        lhs,
        (lhs_rs, lhs_cs),
    ) {
        imp::matmul(m, dst, accumulate, lhs, lhs_rs, lhs_cs, b);
    }
}

/// The checks and empty cases every `dst (m, n) [+]= lhs (m, k) @ rhs` of the fused kernels
/// shares: panics (naming `who`) unless `dst` holds `m * n` and `lhs` its shape at its strides;
/// an empty product is done here (`k = 0` clears `dst` unless accumulating). Returns whether
/// there is anything left to multiply.
pub(crate) fn begin_product(
    who: &str,
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    accumulate: bool,
    lhs: &[f32],
    (lhs_rs, lhs_cs): (usize, usize),
) -> bool {
    assert!(dst.len() >= m * n, "{who}: dst too small");
    if m == 0 || n == 0 {
        return false;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].iter_mut().for_each(|v| *v = 0.0);
        }
        return false;
    }
    assert!(
        lhs.len() > (m - 1) * lhs_rs + (k - 1) * lhs_cs,
        "{who}: lhs too small"
    );
    true
}

/// `dst (m, n) = [dst +] lhs (m, k) @ rhs (k, n)` with `lhs[i * lhs_rs + p * lhs_cs]`,
/// `rhs[p * rhs_rs + j * rhs_cs]` and `dst` row-major, in `bf16` with `f32` accumulation
/// ([`PackedRhs::pack`] into a per-thread buffer, then [`matmul_packed`]).
///
/// # Panics
/// If [`available`] is false, or an operand is too small for its shape and strides.
#[allow(clippy::too_many_arguments)]
pub fn matmul_bf16(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    lhs: &[f32],
    lhs_rs: usize,
    lhs_cs: usize,
    rhs: &[f32],
    rhs_rs: usize,
    rhs_cs: usize,
) {
    thread_local! {
        static RHS: std::cell::RefCell<PackedRhs> = std::cell::RefCell::new(PackedRhs::default());
    }
    RHS.with(|b| {
        let b = &mut *b.borrow_mut();
        b.pack(k, n, rhs, rhs_rs, rhs_cs);
        matmul_packed(m, dst, accumulate, lhs, lhs_rs, lhs_cs, b);
    });
}

/// `x` rounded to the nearest `bf16` (ties to even), as its bit pattern; NaN stays NaN.
#[inline(always)]
pub fn bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    let rounded = (b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16) as u16;
    if x.is_nan() {
        0x7fc0
    } else {
        rounded
    }
}

/// The `f32` value of a `bf16` bit pattern.
#[inline(always)]
pub fn bf16_to_f32(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
mod imp {
    use std::arch::asm;
    use std::cell::RefCell;
    use std::sync::OnceLock;

    use super::{bf16_bits, PackedRhs};

    /// Rows of `C` (and of `A`) and columns of `C` per block of four accumulator tiles.
    const BLOCK: usize = 32;
    /// `k` per tile product (32 `bf16` = 64 bytes per tile row).
    const KSTEP: usize = 32;

    pub fn available() -> bool {
        static OK: OnceLock<bool> = OnceLock::new();
        *OK.get_or_init(|| cpu_has_amx_bf16() && request_tile_permission())
    }

    fn cpu_has_amx_bf16() -> bool {
        // CPUID leaf 7, subleaf 0: EDX bit 22 AMX-BF16, bit 24 AMX-TILE.
        // leaf 7 is read only where the CPU has it
        let max = std::arch::x86_64::__cpuid(0).eax;
        if max < 7 {
            return false;
        }
        let edx = std::arch::x86_64::__cpuid_count(7, 0).edx;
        // the operand conversions use AVX512-BF16 (every AMX CPU has it; a VM could hide it)
        edx & (1 << 22) != 0
            && edx & (1 << 24) != 0
            && std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bf16")
    }

    /// `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`: Linux 5.16+ hands the tile state
    /// to a process only on request (for every thread of it). False where refused.
    fn request_tile_permission() -> bool {
        const SYS_ARCH_PRCTL: i64 = 158;
        const ARCH_REQ_XCOMP_PERM: u64 = 0x1023;
        const XFEATURE_XTILEDATA: u64 = 18;
        let ret: i64;
        // SAFETY: a plain system call with integer arguments; it clobbers rcx and r11.
        unsafe {
            asm!(
                "syscall",
                inlateout("rax") SYS_ARCH_PRCTL => ret,
                in("rdi") ARCH_REQ_XCOMP_PERM,
                in("rsi") XFEATURE_XTILEDATA,
                lateout("rcx") _,
                lateout("r11") _,
                options(nostack)
            );
        }
        ret == 0
    }

    /// The 64-byte tile configuration of `LDTILECFG` (palette 1).
    #[repr(C, align(64))]
    struct TileConfig {
        palette: u8,
        start_row: u8,
        reserved: [u8; 14],
        colsb: [u16; 16],
        rows: [u8; 16],
    }

    /// Eight tiles of 16 rows x 64 bytes: C in 0-3, A in 4-5, B in 6-7.
    static CONFIG: TileConfig = {
        let mut c = TileConfig {
            palette: 1,
            start_row: 0,
            reserved: [0; 14],
            colsb: [0; 16],
            rows: [0; 16],
        };
        let mut t = 0;
        while t < 8 {
            c.colsb[t] = 64;
            c.rows[t] = 16;
            t += 1;
        }
        c
    };

    thread_local! {
        /// The `bf16` copy of the left operand, `(mp, kp)`.
        static LHS: RefCell<Vec<u16>> = const { RefCell::new(Vec::new()) };
    }

    fn round_up(x: usize, to: usize) -> usize {
        x.div_ceil(to) * to
    }

    /// `row[..]` = `src[..]` rounded to `bf16`, zero beyond `src.len()` (`row.len()` a
    /// multiple of 16).
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn convert_row(src: &[f32], row: &mut [u16]) {
        use std::arch::x86_64::*;
        for (c, out) in row.chunks_exact_mut(16).enumerate() {
            let start = c * 16;
            let valid = src.len().saturating_sub(start).min(16);
            let mask: __mmask16 = if valid == 16 {
                0xffff
            } else {
                (1u16 << valid) - 1
            };
            let v = if valid == 0 {
                _mm512_setzero_ps()
            } else {
                _mm512_maskz_loadu_ps(mask, src.as_ptr().add(start))
            };
            let h: __m256bh = _mm512_cvtneps_pbh(v);
            _mm256_storeu_si256(
                out.as_mut_ptr() as *mut __m256i,
                std::mem::transmute::<__m256bh, __m256i>(h),
            );
        }
    }

    pub fn matmul(
        m: usize,
        dst: &mut [f32],
        accumulate: bool,
        lhs: &[f32],
        lhs_rs: usize,
        lhs_cs: usize,
        b: &PackedRhs,
    ) {
        let (k, n, np, kp) = (b.k, b.n, b.np, b.kp);
        let mp = round_up(m, BLOCK);
        LHS.with(|a| {
            let a = &mut *a.borrow_mut();
            if a.len() < mp * kp {
                a.resize(mp * kp, 0);
            }
            for i in 0..m {
                let row = &mut a[i * kp..(i + 1) * kp];
                if lhs_cs == 1 {
                    // SAFETY: `available()` (checked by the caller) includes AVX-512F and
                    // AVX512-BF16.
                    unsafe { convert_row(&lhs[i * lhs_rs..i * lhs_rs + k], row) };
                } else {
                    for (p, d) in row.iter_mut().enumerate() {
                        *d = if p < k {
                            bf16_bits(lhs[i * lhs_rs + p * lhs_cs])
                        } else {
                            0
                        };
                    }
                }
            }
            a[m * kp..mp * kp].iter_mut().for_each(|v| *v = 0);
            // SAFETY: `a` holds (mp, kp) and `b.data` (kp / 2, np) elements; every tile read
            // lies inside them, every tile written lies inside `dst` (full blocks) or the local
            // edge buffer; the tiles are configured here and released before returning.
            unsafe { tile_products(&a[..mp * kp], &b.data, dst, m, n, mp, np, kp, accumulate) };
        });
    }

    /// `dst (m, n) [+]= a (mp, kp) b` on the tiles, `b` in pairs `(kp / 2, np)`: each 32 x 32
    /// block of `dst` in four accumulator tiles, loaded from `dst` when accumulating; blocks
    /// over the edge of `dst` go through a local 32 x 32 buffer.
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile_products(
        a: &[u16],
        b: &[u32],
        dst: &mut [f32],
        m: usize,
        n: usize,
        mp: usize,
        np: usize,
        kp: usize,
        accumulate: bool,
    ) {
        let a_stride = kp * 2; // bytes per row of a
        let b_stride = np * 4; // bytes per pair row of b
        let mut edge = [0f32; BLOCK * BLOCK];
        asm!("ldtilecfg [{}]", in(reg) &CONFIG as *const TileConfig, options(nostack, readonly));
        // Column panels of b of at most about 512 KiB, so that the panel stays in L2 while
        // every row block of a passes over it.
        let panel = ((512 * 1024 / (kp * 2)) / BLOCK * BLOCK).clamp(BLOCK, np);
        for jc in (0..np).step_by(panel) {
            for i0 in (0..mp).step_by(BLOCK) {
                for j0 in (jc..np.min(jc + panel)).step_by(BLOCK) {
                    let full = i0 + BLOCK <= m && j0 + BLOCK <= n;
                    // where this block's C lives: dst itself, or the edge buffer
                    let (c, c_ld) = if full {
                        (dst.as_mut_ptr().add(i0 * n + j0), n)
                    } else {
                        edge.iter_mut().for_each(|v| *v = 0.0);
                        if accumulate {
                            for i in i0..m.min(i0 + BLOCK) {
                                for j in j0..n.min(j0 + BLOCK) {
                                    edge[(i - i0) * BLOCK + (j - j0)] = dst[i * n + j];
                                }
                            }
                        }
                        (edge.as_mut_ptr(), BLOCK)
                    };
                    let sc = c_ld * 4;
                    let (c00, c01) = (c, c.add(16));
                    let (c10, c11) = (c.add(16 * c_ld), c.add(16 * c_ld + 16));
                    if accumulate || !full {
                        asm!(
                            "tileloadd tmm0, [{c00} + {sc}*1]",
                            "tileloadd tmm1, [{c01} + {sc}*1]",
                            "tileloadd tmm2, [{c10} + {sc}*1]",
                            "tileloadd tmm3, [{c11} + {sc}*1]",
                            c00 = in(reg) c00, c01 = in(reg) c01, c10 = in(reg) c10, c11 = in(reg) c11,
                            sc = in(reg) sc,
                            options(nostack, readonly)
                        );
                    } else {
                        asm!(
                            "tilezero tmm0",
                            "tilezero tmm1",
                            "tilezero tmm2",
                            "tilezero tmm3",
                            options(nostack, nomem)
                        );
                    }
                    for p0 in (0..kp).step_by(KSTEP) {
                        let a0 = a.as_ptr().add(i0 * kp + p0);
                        let a1 = a.as_ptr().add((i0 + 16) * kp + p0);
                        let b0 = b.as_ptr().add((p0 / 2) * np + j0);
                        let b1 = b.as_ptr().add((p0 / 2) * np + j0 + 16);
                        asm!(
                            "tileloadd tmm4, [{a0} + {sa}*1]",
                            "tileloadd tmm5, [{a1} + {sa}*1]",
                            "tileloadd tmm6, [{b0} + {sb}*1]",
                            "tileloadd tmm7, [{b1} + {sb}*1]",
                            "tdpbf16ps tmm0, tmm4, tmm6",
                            "tdpbf16ps tmm1, tmm4, tmm7",
                            "tdpbf16ps tmm2, tmm5, tmm6",
                            "tdpbf16ps tmm3, tmm5, tmm7",
                            a0 = in(reg) a0,
                            a1 = in(reg) a1,
                            b0 = in(reg) b0,
                            b1 = in(reg) b1,
                            sa = in(reg) a_stride,
                            sb = in(reg) b_stride,
                            options(nostack, readonly)
                        );
                    }
                    asm!(
                        "tilestored [{c00} + {sc}*1], tmm0",
                        "tilestored [{c01} + {sc}*1], tmm1",
                        "tilestored [{c10} + {sc}*1], tmm2",
                        "tilestored [{c11} + {sc}*1], tmm3",
                        c00 = in(reg) c00, c01 = in(reg) c01, c10 = in(reg) c10, c11 = in(reg) c11,
                        sc = in(reg) sc,
                        options(nostack)
                    );
                    if !full {
                        for i in i0..m.min(i0 + BLOCK) {
                            for j in j0..n.min(j0 + BLOCK) {
                                dst[i * n + j] = edge[(i - i0) * BLOCK + (j - j0)];
                            }
                        }
                    }
                }
            }
        }
        asm!("tilerelease", options(nostack, nomem));
    }
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
mod imp {
    pub fn available() -> bool {
        false
    }

    pub fn matmul(
        _m: usize,
        _dst: &mut [f32],
        _accumulate: bool,
        _lhs: &[f32],
        _lhs_rs: usize,
        _lhs_cs: usize,
        _b: &super::PackedRhs,
    ) {
        unreachable!("matmul_bf16 checks availability first")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bf16_rounding_by_hand() {
        assert_eq!(bf16_bits(1.0), 0x3f80);
        assert_eq!(bf16_bits(-2.0), 0xc000);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to even (1.0)
        assert_eq!(bf16_bits(1.0 + 2f32.powi(-8)), 0x3f80);
        // 1 + 3 * 2^-8 is halfway between 1 + 2^-7 and 1 + 2^-6: ties to even (1 + 2^-6)
        assert_eq!(bf16_bits(1.0 + 3.0 * 2f32.powi(-8)), 0x3f82);
        // just above halfway rounds up
        assert_eq!(bf16_bits(1.0 + 2f32.powi(-8) + 2f32.powi(-20)), 0x3f81);
        assert!(bf16_to_f32(bf16_bits(f32::NAN)).is_nan());
        assert_eq!(bf16_to_f32(bf16_bits(f32::INFINITY)), f32::INFINITY);
        assert_eq!(bf16_to_f32(bf16_bits(0.15625)), 0.15625);
        for x in [3.3f32, -1e-3, 12345.6, 7e-30, 1.0e38] {
            let r = bf16_to_f32(bf16_bits(x));
            assert!(((r - x) / x).abs() <= 2f32.powi(-8), "{x} -> {r}");
        }
    }

    /// `sum_p lhs[i, p] rhs[p, j]` in f64 and `sum_p |lhs[i, p] rhs[p, j]|`.
    fn reference(
        (m, n, k): (usize, usize, usize),
        lhs: &[f32],
        (lrs, lcs): (usize, usize),
        rhs: &[f32],
        (rrs, rcs): (usize, usize),
    ) -> (Vec<f64>, Vec<f64>) {
        let mut c = vec![0.0; m * n];
        let mut abs = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                for p in 0..k {
                    let v = lhs[i * lrs + p * lcs] as f64 * rhs[p * rrs + j * rcs] as f64;
                    c[i * n + j] += v;
                    abs[i * n + j] += v.abs();
                }
            }
        }
        (c, abs)
    }

    #[test]
    fn matmul_bf16_matches_f64_within_the_bf16_bound_for_every_layout() {
        if !available() {
            eprintln!("AMX-BF16 not available here: matmul_bf16 not tested");
            return;
        }
        let mut seed = 12345u64;
        let mut next = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        // edges of every block size, the fused kernels' shapes, and k = 1
        for &(m, n, k) in &[
            (1, 1, 1),
            (3, 5, 7),
            (16, 16, 32),
            (33, 31, 65),
            (512, 128, 46),
            (128, 46, 512),
            (64, 256, 128),
            (17, 40, 1),
        ] {
            let lhs: Vec<f32> = (0..m * k).map(|_| next()).collect();
            let rhs: Vec<f32> = (0..k * n).map(|_| next() * 3.0).collect();
            // row-major and transposed views of each operand
            for &(lt, rt) in &[(false, false), (true, false), (false, true), (true, true)] {
                let ls = if lt { (1, m) } else { (k, 1) };
                let rs = if rt { (1, k) } else { (n, 1) };
                let (want, abs) = reference((m, n, k), &lhs, ls, &rhs, rs);
                for accumulate in [false, true] {
                    let mut dst: Vec<f32> = (0..m * n).map(|i| i as f32 * 0.5).collect();
                    let before = dst.clone();
                    matmul_bf16(
                        m, n, k, &mut dst, accumulate, &lhs, ls.0, ls.1, &rhs, rs.0, rs.1,
                    );
                    for idx in 0..m * n {
                        let base = if accumulate { before[idx] as f64 } else { 0.0 };
                        let err = (dst[idx] as f64 - base - want[idx]).abs();
                        // both roundings (2^-8 each) plus f32 accumulation
                        let bound = abs[idx] * (2f64.powi(-7) + 2f64.powi(-15))
                            + 1e-5 * (abs[idx] + base.abs());
                        assert!(
                            err <= bound,
                            "({m},{n},{k}) lt {lt} rt {rt} acc {accumulate} at {idx}: err {err} > {bound}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn matmul_bf16_is_exact_on_bf16_numbers() {
        if !available() {
            return;
        }
        // small integers are bf16-exact and their sums are f32-exact: the result is exact
        let (m, n, k) = (40, 24, 70);
        let lhs: Vec<f32> = (0..m * k).map(|i| ((i * 7) % 13) as f32 - 6.0).collect();
        let rhs: Vec<f32> = (0..k * n).map(|i| ((i * 5) % 11) as f32 - 5.0).collect();
        let mut dst = vec![0.0; m * n];
        matmul_bf16(m, n, k, &mut dst, false, &lhs, k, 1, &rhs, n, 1);
        let (want, _) = reference((m, n, k), &lhs, (k, 1), &rhs, (n, 1));
        for (d, w) in dst.iter().zip(&want) {
            assert_eq!(*d as f64, *w);
        }
    }
}
