//! The PCA projection's two hot loops (`crate::scene::pca`): per-pixel projection onto three
//! components and the blocked Gram matrix, vectorised by hand.
//!
//! LLVM scalarises multi-accumulator reductions written with `[f32; N]` lane arrays and then
//! re-packs them with shuffles (measured: 4-8x slower than the intrinsics below), so on x86_64
//! these use SSE2 intrinsics, which every x86_64 CPU has (no runtime detection, and identical
//! rounding on every host: no FMA). Other targets get the portable lane-array version.

/// Samples per Gram block (see `crate::scene::pca`): products are summed in `f32` over one
/// block and the block sums are accumulated in `f64` by the caller.
pub const GRAM_BLOCK: usize = 64;

/// `[w0 . d, w1 . d, w2 . d, d . d]` with `d = x - m`, summed in 4 lanes then pairwise;
/// also adds `d` to `dsum` (channel sums for the total variance).
#[cfg(target_arch = "x86_64")]
pub fn pixel(x: &[f32], m: &[f32], w: [&[f32]; 3], dsum: &mut [f32]) -> [f32; 4] {
    use std::arch::x86_64::*;
    let c = x.len();
    assert!(m.len() == c && dsum.len() == c && w.iter().all(|v| v.len() == c));
    let n = c / 4 * 4;
    // SAFETY: every load / store touches 4 floats at offset i with i + 4 <= n <= c, and all
    // six slices have length c (asserted above). SSE2 is part of the x86_64 baseline.
    let (mut out, h) = unsafe {
        let mut s0 = _mm_setzero_ps();
        let mut s1 = _mm_setzero_ps();
        let mut s2 = _mm_setzero_ps();
        let mut sq = _mm_setzero_ps();
        let mut i = 0;
        while i < n {
            let d = _mm_sub_ps(
                _mm_loadu_ps(x.as_ptr().add(i)),
                _mm_loadu_ps(m.as_ptr().add(i)),
            );
            s0 = _mm_add_ps(s0, _mm_mul_ps(d, _mm_loadu_ps(w[0].as_ptr().add(i))));
            s1 = _mm_add_ps(s1, _mm_mul_ps(d, _mm_loadu_ps(w[1].as_ptr().add(i))));
            s2 = _mm_add_ps(s2, _mm_mul_ps(d, _mm_loadu_ps(w[2].as_ptr().add(i))));
            sq = _mm_add_ps(sq, _mm_mul_ps(d, d));
            let ds = dsum.as_mut_ptr().add(i);
            _mm_storeu_ps(ds, _mm_add_ps(_mm_loadu_ps(ds), d));
            i += 4;
        }
        let mut lanes = [[0f32; 4]; 4];
        for (l, v) in lanes.iter_mut().zip([s0, s1, s2, sq]) {
            _mm_storeu_ps(l.as_mut_ptr(), v);
        }
        (lanes.map(hsum), n)
    };
    for j in h..c {
        let d = x[j] - m[j];
        out[0] += d * w[0][j];
        out[1] += d * w[1][j];
        out[2] += d * w[2][j];
        out[3] += d * d;
        dsum[j] += d;
    }
    out
}

#[cfg(not(target_arch = "x86_64"))]
pub fn pixel(x: &[f32], m: &[f32], w: [&[f32]; 3], dsum: &mut [f32]) -> [f32; 4] {
    let mut acc = [[0f32; 4]; 4];
    let n = x.len() / 4 * 4;
    for i in (0..n).step_by(4) {
        for l in 0..4 {
            let d = x[i + l] - m[i + l];
            acc[0][l] += d * w[0][i + l];
            acc[1][l] += d * w[1][i + l];
            acc[2][l] += d * w[2][i + l];
            acc[3][l] += d * d;
            dsum[i + l] += d;
        }
    }
    let mut out = acc.map(hsum);
    for j in n..x.len() {
        let d = x[j] - m[j];
        out[0] += d * w[0][j];
        out[1] += d * w[1][j];
        out[2] += d * w[2][j];
        out[3] += d * d;
        dsum[j] += d;
    }
    out
}

fn hsum(a: [f32; 4]) -> f32 {
    (a[0] + a[1]) + (a[2] + a[3])
}

/// Dot products of rows `a0` and `a1` with four columns `b` over one Gram block:
/// `[[a0 . b[k]], [a1 . b[k]]]`. Eight accumulators share each load.
#[cfg(target_arch = "x86_64")]
pub fn dot2x4(
    a0: &[f32; GRAM_BLOCK],
    a1: &[f32; GRAM_BLOCK],
    b: [&[f32; GRAM_BLOCK]; 4],
) -> [[f32; 4]; 2] {
    use std::arch::x86_64::*;
    // SAFETY: all arrays hold GRAM_BLOCK floats (a multiple of 4); each load reads 4 floats
    // at offset i with i + 4 <= GRAM_BLOCK.
    unsafe {
        let mut s0 = [_mm_setzero_ps(); 4];
        let mut s1 = [_mm_setzero_ps(); 4];
        let mut i = 0;
        while i < GRAM_BLOCK {
            let x0 = _mm_loadu_ps(a0.as_ptr().add(i));
            let x1 = _mm_loadu_ps(a1.as_ptr().add(i));
            for k in 0..4 {
                let y = _mm_loadu_ps(b[k].as_ptr().add(i));
                s0[k] = _mm_add_ps(s0[k], _mm_mul_ps(x0, y));
                s1[k] = _mm_add_ps(s1[k], _mm_mul_ps(x1, y));
            }
            i += 4;
        }
        let mut lanes = [[[0f32; 4]; 4]; 2];
        for (l, s) in lanes.iter_mut().zip([s0, s1]) {
            for (lk, v) in l.iter_mut().zip(s) {
                _mm_storeu_ps(lk.as_mut_ptr(), v);
            }
        }
        lanes.map(|l| l.map(hsum))
    }
}

#[cfg(not(target_arch = "x86_64"))]
pub fn dot2x4(
    a0: &[f32; GRAM_BLOCK],
    a1: &[f32; GRAM_BLOCK],
    b: [&[f32; GRAM_BLOCK]; 4],
) -> [[f32; 4]; 2] {
    let mut acc = [[[0f32; 4]; 4]; 2];
    for i in (0..GRAM_BLOCK).step_by(4) {
        for (k, bk) in b.iter().enumerate() {
            for l in 0..4 {
                acc[0][k][l] += a0[i + l] * bk[i + l];
                acc[1][k][l] += a1[i + l] * bk[i + l];
            }
        }
    }
    acc.map(|r| r.map(hsum))
}

/// Accumulator lanes of [`project_pixels`]: lane `j` of each accumulator sums the channels
/// `j, j + 16, j + 32, ...`, and the 16 lanes are reduced by a fixed tree
/// (`(a[j] + a[j + 8])`, then `+ 4`, `+ 2`, `+ 1`). Every implementation (AVX-512, SSE2,
/// portable) follows exactly this order with separate multiplies and adds (no FMA), so the
/// result is bit-identical on every host.
pub const LANES: usize = 16;

/// Pixel values as they are stored: decoded `f32`, or the request's little-endian bytes.
/// Holds whole pixels (`channels` values each), HWC.
#[derive(Debug, Clone, Copy)]
pub enum Src<'a> {
    F32(&'a [f32]),
    LeF32(&'a [u8]),
    LeF16(&'a [u8]),
    LeBf16(&'a [u8]),
}

impl Src<'_> {
    /// Number of values.
    pub fn len(&self) -> usize {
        match self {
            Src::F32(v) => v.len(),
            Src::LeF32(b) => b.len() / 4,
            Src::LeF16(b) | Src::LeBf16(b) => b.len() / 2,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Values `start..start + dst.len()` as `f32` (exact for every element type).
    fn convert(&self, start: usize, dst: &mut [f32]) {
        let n = dst.len();
        match *self {
            Src::F32(v) => dst.copy_from_slice(&v[start..start + n]),
            Src::LeF32(b) => {
                for (o, b) in dst
                    .iter_mut()
                    .zip(b[start * 4..(start + n) * 4].chunks_exact(4))
                {
                    *o = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                }
            }
            Src::LeF16(b) => {
                for (o, b) in dst
                    .iter_mut()
                    .zip(b[start * 2..(start + n) * 2].chunks_exact(2))
                {
                    *o = half::f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32();
                }
            }
            Src::LeBf16(b) => {
                for (o, b) in dst
                    .iter_mut()
                    .zip(b[start * 2..(start + n) * 2].chunks_exact(2))
                {
                    *o = f32::from_bits((u16::from_le_bytes([b[0], b[1]]) as u32) << 16);
                }
            }
        }
    }
}

/// Calls vector module `$k`'s `project_f32` / `project_f16` / `project_bf16` for `src`'s type
/// (unsafe: the module's CPU features and the lengths [`project_pixels`] asserts).
#[cfg(target_arch = "x86_64")]
macro_rules! by_source {
    ($k:ident, $src:expr, $m:expr, $w:expr, $out:expr, $dsum:expr) => {
        match $src {
            Src::F32(v) => $k::project_f32(v.as_ptr() as *const u8, $m, $w, $out, $dsum),
            Src::LeF32(b) => $k::project_f32(b.as_ptr(), $m, $w, $out, $dsum),
            Src::LeF16(b) => $k::project_f16(b.as_ptr(), $m, $w, $out, $dsum),
            Src::LeBf16(b) => $k::project_bf16(b.as_ptr(), $m, $w, $out, $dsum),
        }
    };
}

/// Projects consecutive pixels of `c = m.len()` channels: for pixel `i`,
/// `out[i] = [w0 . d, w1 . d, w2 . d, d . d]` with `d = x_i - m`, and `d` is added to `dsum`
/// (per-channel sums for the total variance). `src` holds exactly `out.len()` pixels.
///
/// A non-finite input value makes that pixel's `d . d` non-finite (the mean is finite and
/// `d . d` sums non-negative terms), which is how callers detect them without a separate scan.
/// Uses AVX-512, else AVX2 + F16C, where the CPU has them (reading `f16` / `bf16` / `f32`
/// bytes directly), else SSE2 (x86_64) or portable code on a converted copy of each pixel; all
/// give the same bits (see [`LANES`]).
pub fn project_pixels(
    src: Src<'_>,
    m: &[f32],
    w: [&[f32]; 3],
    out: &mut [[f32; 4]],
    dsum: &mut [f32],
) {
    let c = m.len();
    assert!(c > 0 && dsum.len() == c && w.iter().all(|v| v.len() == c));
    assert_eq!(src.len(), out.len() * c);
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F is present (checked above); the lengths are asserted above and
            // the kernel only touches values inside them.
            unsafe { by_source!(avx512, src, m, w, out, dsum) };
            return;
        }
        if avx2::available() {
            // SAFETY: as above, for AVX2 + F16C.
            unsafe { by_source!(avx2, src, m, w, out, dsum) };
            return;
        }
    }
    project_pixels_fallback(src, m, w, out, dsum);
}

/// [`project_pixels`] without AVX-512 or AVX2: each pixel converted to `f32`, then SSE2
/// (x86_64) or portable code in the same order. Public to the crate so tests can compare it
/// with the vector kernels on machines that have them.
pub(crate) fn project_pixels_fallback(
    src: Src<'_>,
    m: &[f32],
    w: [&[f32]; 3],
    out: &mut [[f32; 4]],
    dsum: &mut [f32],
) {
    let c = m.len();
    let mut x = vec![0f32; c];
    for (i, o) in out.iter_mut().enumerate() {
        src.convert(i * c, &mut x);
        *o = pixel16(&x, m, w, dsum);
    }
}

/// Fixed reduction tree of 16 lanes (see [`LANES`]).
fn tree16(a: &[f32; 16]) -> f32 {
    let mut r8 = [0f32; 8];
    for j in 0..8 {
        r8[j] = a[j] + a[j + 8];
    }
    let r4: [f32; 4] = std::array::from_fn(|j| r8[j] + r8[j + 4]);
    let r2 = [r4[0] + r4[2], r4[1] + r4[3]];
    r2[0] + r2[1]
}

/// One pixel in the 16-lane order, SSE2 (four 4-lane vectors per accumulator).
#[cfg(target_arch = "x86_64")]
#[allow(clippy::needless_range_loop)] // `q` indexes lanes of several arrays at once
fn pixel16(x: &[f32], m: &[f32], w: [&[f32]; 3], dsum: &mut [f32]) -> [f32; 4] {
    use std::arch::x86_64::*;
    let c = x.len();
    let full = c / LANES * LANES;
    let mut lanes = [[0f32; 16]; 4];
    // SAFETY: every load / store touches 4 floats at offset t + 4q < full <= c of slices of
    // length c (asserted by the caller). SSE2 is part of the x86_64 baseline.
    unsafe {
        let mut acc = [[_mm_setzero_ps(); 4]; 4];
        let mut t = 0;
        while t < full {
            for q in 0..4 {
                let i = t + 4 * q;
                let d = _mm_sub_ps(
                    _mm_loadu_ps(x.as_ptr().add(i)),
                    _mm_loadu_ps(m.as_ptr().add(i)),
                );
                for k in 0..3 {
                    let p = _mm_mul_ps(d, _mm_loadu_ps(w[k].as_ptr().add(i)));
                    acc[k][q] = _mm_add_ps(acc[k][q], p);
                }
                acc[3][q] = _mm_add_ps(acc[3][q], _mm_mul_ps(d, d));
                let ds = dsum.as_mut_ptr().add(i);
                _mm_storeu_ps(ds, _mm_add_ps(_mm_loadu_ps(ds), d));
            }
            t += LANES;
        }
        for (l, a) in lanes.iter_mut().zip(acc) {
            for (q, v) in a.into_iter().enumerate() {
                _mm_storeu_ps(l.as_mut_ptr().add(4 * q), v);
            }
        }
    }
    tail16(x, m, w, dsum, full, &mut lanes);
    lanes.map(|l| tree16(&l))
}

/// One pixel in the 16-lane order, portable.
#[cfg(not(target_arch = "x86_64"))]
fn pixel16(x: &[f32], m: &[f32], w: [&[f32]; 3], dsum: &mut [f32]) -> [f32; 4] {
    let c = x.len();
    let full = c / LANES * LANES;
    let mut lanes = [[0f32; 16]; 4];
    for t in (0..full).step_by(LANES) {
        for j in 0..LANES {
            let i = t + j;
            let d = x[i] - m[i];
            for k in 0..3 {
                lanes[k][j] += d * w[k][i];
            }
            lanes[3][j] += d * d;
            dsum[i] += d;
        }
    }
    tail16(x, m, w, dsum, full, &mut lanes);
    lanes.map(|l| tree16(&l))
}

/// The last `c - full` channels (fewer than 16) into lanes `0..c - full`; the other lanes add
/// nothing, as the zero-filled lanes of the AVX-512 kernel's masked loads do.
fn tail16(
    x: &[f32],
    m: &[f32],
    w: [&[f32]; 3],
    dsum: &mut [f32],
    full: usize,
    lanes: &mut [[f32; 16]; 4],
) {
    for i in full..x.len() {
        let j = i - full;
        let d = x[i] - m[i];
        for k in 0..3 {
            lanes[k][j] += d * w[k][i];
        }
        lanes[3][j] += d * d;
        dsum[i] += d;
    }
}

/// One value at `p` (an element pointer of the source type) as `f32`, unaligned: the vector
/// kernels' tails.
#[cfg(target_arch = "x86_64")]
macro_rules! read_one {
    (f32, $p:expr) => {
        f32::from_le_bytes(std::ptr::read_unaligned($p as *const [u8; 4]))
    };
    (f16, $p:expr) => {
        half::f16::from_bits(u16::from_le_bytes(std::ptr::read_unaligned(
            $p as *const [u8; 2],
        )))
        .to_f32()
    };
    (bf16, $p:expr) => {
        f32::from_bits(
            (u16::from_le_bytes(std::ptr::read_unaligned($p as *const [u8; 2])) as u32) << 16,
        )
    };
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::LANES;
    use std::arch::x86_64::*;

    /// [`super::tree16`] on a register.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn tree(v: __m512) -> f32 {
        let lo = _mm512_castps512_ps256(v);
        let hi = _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(v)));
        super::avx2::tree(lo, hi)
    }

    /// 16 values at `p` (an element pointer of the source type) as `f32`.
    macro_rules! load16 {
        (f32, $p:expr) => {
            _mm512_loadu_ps($p as *const f32)
        };
        (f16, $p:expr) => {
            _mm512_cvtph_ps(_mm256_loadu_si256($p as *const __m256i))
        };
        (bf16, $p:expr) => {
            _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(
                _mm256_loadu_si256($p as *const __m256i),
            )))
        };
    }

    macro_rules! kernel {
        ($name:ident, $ty:tt, $size:expr) => {
            /// # Safety
            /// AVX-512F must be available; `base` must point to `out.len() * m.len()` values
            /// of the source type; `w[k]` and `dsum` hold `m.len()` values.
            #[target_feature(enable = "avx512f")]
            pub(super) unsafe fn $name(
                base: *const u8,
                m: &[f32],
                w: [&[f32]; 3],
                out: &mut [[f32; 4]],
                dsum: &mut [f32],
            ) {
                let c = m.len();
                let full = c / LANES * LANES;
                let rest = c - full;
                let mask: __mmask16 = ((1u32 << rest) - 1) as __mmask16;
                let (mp, dp) = (m.as_ptr(), dsum.as_mut_ptr());
                let wp = [w[0].as_ptr(), w[1].as_ptr(), w[2].as_ptr()];
                let mut tail = [0f32; LANES];
                for (i, o) in out.iter_mut().enumerate() {
                    // SAFETY (whole block): offsets stay below c for the m / w / dsum slices
                    // and below (i + 1) * c values from `base` (the caller's contract); the
                    // tail is read through a zero-padded copy.
                    unsafe {
                        let xp = base.add(i * c * $size);
                        let mut a0 = _mm512_setzero_ps();
                        let mut a1 = _mm512_setzero_ps();
                        let mut a2 = _mm512_setzero_ps();
                        let mut aq = _mm512_setzero_ps();
                        let mut t = 0;
                        while t < full {
                            // The hardware prefetcher stops at every 4 KiB page; a software
                            // prefetch a little ahead keeps the stream going across them
                            // (prefetches never fault, even past the end of the tensor).
                            _mm_prefetch::<_MM_HINT_T0>(
                                xp.wrapping_add(t * $size + PREFETCH_BYTES) as *const i8,
                            );
                            let x = load16!($ty, xp.add(t * $size));
                            let d = _mm512_sub_ps(x, _mm512_loadu_ps(mp.add(t)));
                            a0 = _mm512_add_ps(a0, _mm512_mul_ps(d, _mm512_loadu_ps(wp[0].add(t))));
                            a1 = _mm512_add_ps(a1, _mm512_mul_ps(d, _mm512_loadu_ps(wp[1].add(t))));
                            a2 = _mm512_add_ps(a2, _mm512_mul_ps(d, _mm512_loadu_ps(wp[2].add(t))));
                            aq = _mm512_add_ps(aq, _mm512_mul_ps(d, d));
                            let ds = dp.add(t);
                            _mm512_storeu_ps(ds, _mm512_add_ps(_mm512_loadu_ps(ds), d));
                            t += LANES;
                        }
                        if rest > 0 {
                            for (j, v) in tail.iter_mut().enumerate().take(rest) {
                                *v = read_one!($ty, xp.add((full + j) * $size));
                            }
                            let x = _mm512_loadu_ps(tail.as_ptr());
                            let d = _mm512_sub_ps(x, _mm512_maskz_loadu_ps(mask, mp.add(full)));
                            let wv = |k: usize| _mm512_maskz_loadu_ps(mask, wp[k].add(full));
                            a0 = _mm512_add_ps(a0, _mm512_mul_ps(d, wv(0)));
                            a1 = _mm512_add_ps(a1, _mm512_mul_ps(d, wv(1)));
                            a2 = _mm512_add_ps(a2, _mm512_mul_ps(d, wv(2)));
                            aq = _mm512_add_ps(aq, _mm512_mul_ps(d, d));
                            let ds = dp.add(full);
                            let sum = _mm512_add_ps(_mm512_maskz_loadu_ps(mask, ds), d);
                            _mm512_mask_storeu_ps(ds, mask, sum);
                        }
                        *o = [tree(a0), tree(a1), tree(a2), tree(aq)];
                    }
                }
            }
        };
    }

    /// How far ahead of the current load [`project_pixels`] prefetches the source bytes.
    const PREFETCH_BYTES: usize = 2048;

    kernel!(project_f32, f32, 4);
    kernel!(project_f16, f16, 2);
    kernel!(project_bf16, bf16, 2);
}

/// [`project_pixels`] in AVX2 (8 lanes, two registers per 16-lane accumulator: lanes `j` and
/// `j + 8`), separate multiplies and adds as everywhere, so the same bits as the AVX-512 and
/// SSE2 kernels. F16C converts `f16` exactly. About twice the SSE2 fallback's arithmetic per
/// instruction, and no per-pixel conversion copy: the request path's projection (issue 16)
/// on CPUs without AVX-512.
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2 {
    use super::LANES;
    use std::arch::x86_64::*;

    /// Whether this CPU runs [`project`].
    pub(crate) fn available() -> bool {
        is_x86_feature_detected!("avx2") && is_x86_feature_detected!("f16c")
    }

    /// [`super::tree16`] on the two halves (lanes 0-7 in `lo`, 8-15 in `hi`).
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(super) fn tree(lo: __m256, hi: __m256) -> f32 {
        let r8 = _mm256_add_ps(lo, hi);
        let r4 = _mm_add_ps(_mm256_castps256_ps128(r8), _mm256_extractf128_ps::<1>(r8));
        let r2 = _mm_add_ps(r4, _mm_movehl_ps(r4, r4));
        _mm_cvtss_f32(_mm_add_ss(r2, _mm_shuffle_ps::<1>(r2, r2)))
    }

    /// 8 values at `p` (an element pointer of the source type) as `f32`.
    macro_rules! load8 {
        (f32, $p:expr) => {
            _mm256_loadu_ps($p as *const f32)
        };
        (f16, $p:expr) => {
            _mm256_cvtph_ps(_mm_loadu_si128($p as *const __m128i))
        };
        (bf16, $p:expr) => {
            _mm256_castsi256_ps(_mm256_slli_epi32::<16>(_mm256_cvtepu16_epi32(
                _mm_loadu_si128($p as *const __m128i),
            )))
        };
    }

    /// How far ahead of the current load the source bytes are prefetched (as the AVX-512
    /// kernel: the hardware prefetcher stops at page boundaries).
    const PREFETCH_BYTES: usize = 2048;

    macro_rules! kernel {
        ($name:ident, $ty:tt, $size:expr) => {
            /// # Safety
            /// AVX2 and F16C must be available; `base` must point to `out.len() * m.len()`
            /// values of the source type; `w[k]` and `dsum` hold `m.len()` values.
            #[target_feature(enable = "avx2,f16c")]
            pub(super) unsafe fn $name(
                base: *const u8,
                m: &[f32],
                w: [&[f32]; 3],
                out: &mut [[f32; 4]],
                dsum: &mut [f32],
            ) {
                let c = m.len();
                let full = c / LANES * LANES;
                let rest = c - full;
                // The last `rest` channels, zero-padded to 16 lanes (as the AVX-512 kernel's
                // masked loads: padded lanes add 0 * 0).
                let pad = |v: &[f32]| {
                    let mut t = [0f32; LANES];
                    t[..rest].copy_from_slice(&v[full..]);
                    t
                };
                let (mt, wt) = (pad(m), [pad(w[0]), pad(w[1]), pad(w[2])]);
                let (mp, dp) = (m.as_ptr(), dsum.as_mut_ptr());
                let wp = [w[0].as_ptr(), w[1].as_ptr(), w[2].as_ptr()];
                let mut xt = [0f32; LANES];
                for (i, o) in out.iter_mut().enumerate() {
                    // SAFETY (whole block): offsets stay below c for the m / w / dsum slices
                    // and below (i + 1) * c values from `base` (the caller's contract); the
                    // tail goes through the zero-padded copies.
                    unsafe {
                        let xp = base.add(i * c * $size);
                        let z = _mm256_setzero_ps();
                        let (mut a0, mut a1, mut a2, mut aq) = ([z; 2], [z; 2], [z; 2], [z; 2]);
                        let mut t = 0;
                        while t < full {
                            _mm_prefetch::<_MM_HINT_T0>(
                                xp.wrapping_add(t * $size + PREFETCH_BYTES) as *const i8,
                            );
                            for h in 0..2 {
                                let j = t + 8 * h;
                                let x = load8!($ty, xp.add(j * $size));
                                let d = _mm256_sub_ps(x, _mm256_loadu_ps(mp.add(j)));
                                let wv = |k: usize| _mm256_loadu_ps(wp[k].add(j));
                                a0[h] = _mm256_add_ps(a0[h], _mm256_mul_ps(d, wv(0)));
                                a1[h] = _mm256_add_ps(a1[h], _mm256_mul_ps(d, wv(1)));
                                a2[h] = _mm256_add_ps(a2[h], _mm256_mul_ps(d, wv(2)));
                                aq[h] = _mm256_add_ps(aq[h], _mm256_mul_ps(d, d));
                                let ds = dp.add(j);
                                _mm256_storeu_ps(ds, _mm256_add_ps(_mm256_loadu_ps(ds), d));
                            }
                            t += LANES;
                        }
                        if rest > 0 {
                            for (j, v) in xt.iter_mut().enumerate().take(rest) {
                                *v = read_one!($ty, xp.add((full + j) * $size));
                            }
                            let mut dt = [0f32; LANES];
                            dt[..rest].copy_from_slice(&dsum[full..]);
                            for h in 0..2 {
                                let j = 8 * h;
                                let x = _mm256_loadu_ps(xt.as_ptr().add(j));
                                let d = _mm256_sub_ps(x, _mm256_loadu_ps(mt.as_ptr().add(j)));
                                let wv = |k: usize| _mm256_loadu_ps(wt[k].as_ptr().add(j));
                                a0[h] = _mm256_add_ps(a0[h], _mm256_mul_ps(d, wv(0)));
                                a1[h] = _mm256_add_ps(a1[h], _mm256_mul_ps(d, wv(1)));
                                a2[h] = _mm256_add_ps(a2[h], _mm256_mul_ps(d, wv(2)));
                                aq[h] = _mm256_add_ps(aq[h], _mm256_mul_ps(d, d));
                                let ds = dt.as_mut_ptr().add(j);
                                _mm256_storeu_ps(ds, _mm256_add_ps(_mm256_loadu_ps(ds), d));
                            }
                            dsum[full..].copy_from_slice(&dt[..rest]);
                        }
                        *o = [
                            tree(a0[0], a0[1]),
                            tree(a1[0], a1[1]),
                            tree(a2[0], a2[1]),
                            tree(aq[0], aq[1]),
                        ];
                    }
                }
            }
        };
    }

    kernel!(project_f32, f32, 4);
    kernel!(project_f16, f16, 2);
    kernel!(project_bf16, bf16, 2);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn vals(rng: &mut SplitMix64, n: usize, scale: f64) -> Vec<f32> {
        (0..n).map(|_| (rng.next_signed() * scale) as f32).collect()
    }

    /// The AVX-512 kernel (where the CPU has it), the SSE2 / portable fallback and every source
    /// type give the same bits; against the old 4-lane kernel ([`pixel`]) the projections agree
    /// to float rounding: within 1e-5 of `|w| |x - m|` (measured ~1e-7).
    #[test]
    fn project_pixels_is_the_same_everywhere_and_matches_the_4_lane_kernel() {
        let mut rng = SplitMix64::new(5);
        for c in [1usize, 3, 15, 16, 17, 64, 70, 256, 259] {
            let px = 9;
            // Values exactly representable in bf16 and in f16, so every source holds the same
            // numbers.
            let x: Vec<f32> = vals(&mut rng, px * c, 8.0)
                .into_iter()
                .map(|v| {
                    let b = half::bf16::from_f32(v).to_f32();
                    if half::f16::from_f32(b).to_f32() == b {
                        b
                    } else {
                        0.0
                    }
                })
                .collect();
            let m = vals(&mut rng, c, 2.0);
            let w: Vec<Vec<f32>> = (0..3).map(|_| vals(&mut rng, c, 1.0)).collect();
            let w = [&w[0][..], &w[1][..], &w[2][..]];
            let le32: Vec<u8> = x.iter().flat_map(|v| v.to_le_bytes()).collect();
            let le16: Vec<u8> = x
                .iter()
                .flat_map(|&v| half::f16::from_f32(v).to_bits().to_le_bytes())
                .collect();
            let lebf: Vec<u8> = x
                .iter()
                .flat_map(|&v| half::bf16::from_f32(v).to_bits().to_le_bytes())
                .collect();
            // 0: dispatched (AVX-512 or AVX2 where present), 1: fallback, 2: AVX2 itself.
            let run = |src: Src, kernel: u8| {
                let mut out = vec![[0f32; 4]; px];
                let mut ds = vec![0f32; c];
                match kernel {
                    0 => project_pixels(src, &m, w, &mut out, &mut ds),
                    1 => project_pixels_fallback(src, &m, w, &mut out, &mut ds),
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: only when available; lengths as project_pixels asserts.
                    _ => unsafe { by_source!(avx2, src, &m, w, &mut out, &mut ds) },
                    #[cfg(not(target_arch = "x86_64"))]
                    _ => unreachable!(),
                }
                (out, ds)
            };
            #[cfg(target_arch = "x86_64")]
            let kernels: &[u8] = if avx2::available() {
                &[0, 1, 2]
            } else {
                &[0, 1]
            };
            #[cfg(not(target_arch = "x86_64"))]
            let kernels: &[u8] = &[0, 1];
            let want = run(Src::F32(&x), 1);
            for src in [
                Src::F32(&x),
                Src::LeF32(&le32),
                Src::LeF16(&le16),
                Src::LeBf16(&lebf),
            ] {
                for &kernel in kernels {
                    let got = run(src, kernel);
                    let bits = |v: &(Vec<[f32; 4]>, Vec<f32>)| -> Vec<u32> {
                        v.0.iter()
                            .flatten()
                            .chain(&v.1)
                            .map(|f| f.to_bits())
                            .collect()
                    };
                    assert_eq!(bits(&got), bits(&want), "C = {c}, {src:?}, kernel {kernel}");
                }
            }
            let norm = |v: &[f32]| v.iter().map(|a| (*a as f64).powi(2)).sum::<f64>().sqrt();
            let mut ds = vec![0f32; c];
            for (i, got) in want.0.iter().enumerate() {
                let xi = &x[i * c..(i + 1) * c];
                let old = pixel(xi, &m, w, &mut ds);
                let d: Vec<f32> = xi.iter().zip(&m).map(|(a, b)| a - b).collect();
                for k in 0..4 {
                    let scale = if k < 3 {
                        norm(w[k]) * norm(&d)
                    } else {
                        norm(&d).powi(2)
                    };
                    let err = (got[k] as f64 - old[k] as f64).abs();
                    assert!(
                        err <= 1e-5 * scale.max(1e-30),
                        "C = {c} px {i} k {k}: {err} vs {scale}"
                    );
                }
            }
        }
    }
}
