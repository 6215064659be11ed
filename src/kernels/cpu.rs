//! CPU fast paths that candle lacks: a multi-threaded, SIMD f32 matrix-vector product for
//! the decode steps (a handful of rows times a `[out, in]` weight). candle's matmul with one row
//! runs at a few GB/s; decoding is bound by reading the weights, so this matters for every
//! generated token (above all the LM head: vocab x hidden).

#[cfg(test)]
use candle_core::Device;
use candle_core::{DType, DeviceLocation, Result, Storage, Tensor};
use rayon::prelude::*;

/// Largest number of activation rows the small-batch kernel takes in one pass.
pub const MAX_ROWS: usize = 8;

/// Largest number of rows [`small_matmul_t`] takes, in passes of at most [`MAX_ROWS`] (a
/// ragged decode step of 8 sequences with jump-forward runs 8-24 rows; gemm's small-m path
/// is several times slower there, and each row comes out as it would alone).
pub const MAX_CHUNKED_ROWS: usize = 32;

#[inline]
fn dot_scalar(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = a.len() / 8;
    for c in 0..chunks {
        for l in 0..8 {
            acc[l] += a[c * 8 + l] * b[c * 8 + l];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for i in chunks * 8..a.len() {
        s += a[i] * b[i];
    }
    s
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let n = a.len();
    let (pa, pb) = (a.as_ptr(), b.as_ptr());
    let mut acc0 = _mm256_setzero_ps();
    let mut acc1 = _mm256_setzero_ps();
    let mut acc2 = _mm256_setzero_ps();
    let mut acc3 = _mm256_setzero_ps();
    let mut i = 0;
    // SAFETY: all loads are within `n` elements of both slices.
    unsafe {
        while i + 32 <= n {
            acc0 = _mm256_fmadd_ps(_mm256_loadu_ps(pa.add(i)), _mm256_loadu_ps(pb.add(i)), acc0);
            acc1 = _mm256_fmadd_ps(
                _mm256_loadu_ps(pa.add(i + 8)),
                _mm256_loadu_ps(pb.add(i + 8)),
                acc1,
            );
            acc2 = _mm256_fmadd_ps(
                _mm256_loadu_ps(pa.add(i + 16)),
                _mm256_loadu_ps(pb.add(i + 16)),
                acc2,
            );
            acc3 = _mm256_fmadd_ps(
                _mm256_loadu_ps(pa.add(i + 24)),
                _mm256_loadu_ps(pb.add(i + 24)),
                acc3,
            );
            i += 32;
        }
        while i + 8 <= n {
            acc0 = _mm256_fmadd_ps(_mm256_loadu_ps(pa.add(i)), _mm256_loadu_ps(pb.add(i)), acc0);
            i += 8;
        }
        let acc = _mm256_add_ps(_mm256_add_ps(acc0, acc1), _mm256_add_ps(acc2, acc3));
        let mut s = hsum256(acc);
        while i < n {
            s += *pa.add(i) * *pb.add(i);
            i += 1;
        }
        s
    }
}

/// Sum of the eight lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn hsum256(v: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    let s4 = _mm_add_ps(_mm256_extractf128_ps(v, 1), _mm256_castps256_ps128(v));
    let s2 = _mm_add_ps(s4, _mm_movehl_ps(s4, s4));
    _mm_cvtss_f32(_mm_add_ss(s2, _mm_shuffle_ps(s2, s2, 1)))
}

/// (std caches the CPU feature probe.)
fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

fn dot(a: &[f32], b: &[f32], avx2: bool) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: the CPU supports AVX2 and FMA (checked by `has_avx2`).
        return unsafe { dot_avx2(a, b) };
    }
    let _ = avx2;
    dot_scalar(a, b)
}

/// `out[j] = x[j] . w` for `R` activation rows against one weight row: each 8-float chunk of
/// `w` is loaded once and multiplied into all `R` rows (`R` accumulators in registers), so a
/// batch of decode steps reads the weights once instead of `R` times from cache.
///
/// # Safety
/// The CPU must support AVX2 and FMA; `x` holds `R` rows of `w.len()` floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dots_rows_avx2<const R: usize>(x: &[f32], w: &[f32], out: &mut [f32]) {
    use std::arch::x86_64::*;
    let k = w.len();
    let (px, pw) = (x.as_ptr(), w.as_ptr());
    let mut acc = [_mm256_setzero_ps(); R];
    let mut i = 0;
    // SAFETY: every load is within `k` floats of `w` and of each of the `R` rows of `x`.
    unsafe {
        while i + 8 <= k {
            let wv = _mm256_loadu_ps(pw.add(i));
            for (r, a) in acc.iter_mut().enumerate() {
                *a = _mm256_fmadd_ps(_mm256_loadu_ps(px.add(r * k + i)), wv, *a);
            }
            i += 8;
        }
        for (r, a) in acc.iter().enumerate() {
            let mut v = hsum256(*a);
            for j in i..k {
                v += *px.add(r * k + j) * *pw.add(j);
            }
            out[r] = v;
        }
    }
}

/// AVX-512 form of [`dots_rows_avx2`] for two weight rows at once (`2 R` accumulators in the
/// 32 vector registers): per 16 floats, two weight loads and `R` activation loads feed `2 R`
/// FMAs. `out0` / `out1` get the dots with `w0` / `w1`.
///
/// # Safety
/// The CPU must support AVX-512F; `x` holds `R` rows of `w0.len() == w1.len()` floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn dots_rows2_avx512<const R: usize>(
    x: &[f32],
    w0: &[f32],
    w1: &[f32],
    out0: &mut [f32],
    out1: &mut [f32],
) {
    use std::arch::x86_64::*;
    let k = w0.len();
    let (px, p0, p1) = (x.as_ptr(), w0.as_ptr(), w1.as_ptr());
    let mut a0 = [_mm512_setzero_ps(); R];
    let mut a1 = [_mm512_setzero_ps(); R];
    let mut i = 0;
    // SAFETY: every load is within `k` floats of `w0`, `w1` and each of the `R` rows of `x`.
    unsafe {
        while i + 16 <= k {
            let v0 = _mm512_loadu_ps(p0.add(i));
            let v1 = _mm512_loadu_ps(p1.add(i));
            for r in 0..R {
                let xv = _mm512_loadu_ps(px.add(r * k + i));
                a0[r] = _mm512_fmadd_ps(xv, v0, a0[r]);
                a1[r] = _mm512_fmadd_ps(xv, v1, a1[r]);
            }
            i += 16;
        }
        for r in 0..R {
            let (mut s0, mut s1) = (_mm512_reduce_add_ps(a0[r]), _mm512_reduce_add_ps(a1[r]));
            for j in i..k {
                let xv = *px.add(r * k + j);
                s0 += xv * *p0.add(j);
                s1 += xv * *p1.add(j);
            }
            out0[r] = s0;
            out1[r] = s1;
        }
    }
}

/// `x` re-laid as `[k / 16][rows][16]` (whole 16-float blocks only): the `rows` activation
/// chunks that meet one weight chunk then sit in consecutive cache lines, so the kernel
/// addresses them from one pointer with constant offsets (no per-row pointers to spill).
fn pack_rows16(x: &[f32], rows: usize, k: usize) -> Vec<f32> {
    let kb = k / 16;
    let mut p = vec![0f32; kb * rows * 16];
    for r in 0..rows {
        for b in 0..kb {
            let dst = (b * rows + r) * 16;
            p[dst..dst + 16].copy_from_slice(&x[r * k + b * 16..r * k + b * 16 + 16]);
        }
    }
    p
}

/// The `x86_64` AVX-512 kernels behind [`dots_packed`], written out per `(R, W)` by a macro
/// so that every accumulator index is a literal: the compiler then keeps all `W x R`
/// accumulators in registers (loops over const generics were left partly rolled, spilling).
#[cfg(target_arch = "x86_64")]
mod packed {
    use std::arch::x86_64::*;

    macro_rules! fma_w {
        ($acc:ident, $wv:ident, $xv:ident, $r:literal, [$($j:literal)+]) => {
            $( $acc[$j][$r] = _mm512_fmadd_ps($xv, $wv[$j], $acc[$j][$r]); )+
        };
    }

    /// Software prefetch distance in floats along each weight row.
    const PF: usize = 128;

    macro_rules! reduce_w {
        ($out:ident, $acc:ident, $r:literal, [$($j:literal)+]) => {
            $( $out[$j][$r] = _mm512_reduce_add_ps($acc[$j][$r]); )+
        };
    }

    macro_rules! kernel {
        ($name:ident, $R:literal, [$($r:literal)+], $W:literal, $ws:tt, [$($j:literal)+]) => {
            /// `W x R` dot-product accumulators over `kb` packed 16-float blocks.
            ///
            /// # Safety
            /// AVX-512F; `xp` has `kb * R * 16` floats and every `pw[j]` `kb * 16`.
            #[target_feature(enable = "avx512f,avx512vl")]
            pub unsafe fn $name(
                xp: *const f32,
                kb: usize,
                pw: [*const f32; $W],
            ) -> [[f32; $R]; $W] {
                let mut acc = [[_mm512_setzero_ps(); $R]; $W];
                // SAFETY: block `b` reads `16 b .. 16 b + 16` of each weight row and
                // `(b R + r) 16 ..` of `xp`, all in bounds by the contract.
                unsafe {
                    for b in 0..kb {
                        $( _mm_prefetch::<_MM_HINT_T0>(pw[$j].wrapping_add(b * 16 + PF) as *const i8); )+
                        let wv = [$( _mm512_loadu_ps(pw[$j].add(b * 16)) ),+];
                        let xb = xp.add(b * $R * 16);
                        $(
                            let xv = _mm512_loadu_ps(xb.add($r * 16));
                            fma_w!(acc, wv, xv, $r, $ws);
                        )+
                    }
                }
                let mut out = [[0f32; $R]; $W];
                $( reduce_w!(out, acc, $r, $ws); )+
                out
            }
        };
    }

    kernel!(k1x1, 1, [0], 1, [0], [0]);
    kernel!(k1x4, 1, [0], 4, [0 1 2 3], [0 1 2 3]);
    kernel!(k2x1, 2, [0 1], 1, [0], [0]);
    kernel!(k2x4, 2, [0 1], 4, [0 1 2 3], [0 1 2 3]);
    kernel!(k3x1, 3, [0 1 2], 1, [0], [0]);
    kernel!(k3x4, 3, [0 1 2], 4, [0 1 2 3], [0 1 2 3]);
    kernel!(k4x1, 4, [0 1 2 3], 1, [0], [0]);
    kernel!(k4x4, 4, [0 1 2 3], 4, [0 1 2 3], [0 1 2 3]);
    kernel!(k5x1, 5, [0 1 2 3 4], 1, [0], [0]);
    kernel!(k5x4, 5, [0 1 2 3 4], 4, [0 1 2 3], [0 1 2 3]);
    kernel!(k6x1, 6, [0 1 2 3 4 5], 1, [0], [0]);
    kernel!(k6x4, 6, [0 1 2 3 4 5], 4, [0 1 2 3], [0 1 2 3]);
    kernel!(k7x1, 7, [0 1 2 3 4 5 6], 1, [0], [0]);
    kernel!(k7x3, 7, [0 1 2 3 4 5 6], 3, [0 1 2], [0 1 2]);
    kernel!(k8x1, 8, [0 1 2 3 4 5 6 7], 1, [0], [0]);
    kernel!(k8x3, 8, [0 1 2 3 4 5 6 7], 3, [0 1 2], [0 1 2]);
}

/// Weight rows per [`dots_packed_avx512`] call for `rows` activation rows: enough FMA chains
/// to cover the FMA latency, few enough accumulators to stay in the 32 vector registers.
const fn packed_group(rows: usize) -> usize {
    match rows {
        1..=6 => 4,
        _ => 3,
    }
}

/// `out[j * rows + r] = x[r] . w[j]` for the first `g` (1 or [`packed_group`]) rows of `w`
/// (`g * k` floats), `xp` being `x` packed by [`pack_rows16`]; `false` when no AVX-512
/// kernel applies.
#[inline]
fn dots_packed(
    xp: &[f32],
    x: &[f32],
    w: &[f32],
    k: usize,
    rows: usize,
    g: usize,
    out: &mut [f32],
) -> bool {
    #[cfg(target_arch = "x86_64")]
    if has_avx512() && (1..=MAX_ROWS).contains(&rows) && (g == 1 || g == packed_group(rows)) {
        let kb = k / 16;
        assert!(xp.len() >= kb * rows * 16 && x.len() >= rows * k && w.len() >= g * k);
        assert!(out.len() >= g * rows);
        // The kernels' `[[f32; R]; W]` sums, flattened (W x R <= 24), without a heap buffer.
        let mut sums = [0f32; 32];
        macro_rules! go {
            ($f1:ident, $fg:ident) => {{
                // SAFETY: AVX-512F is present; the asserts above bound every read.
                if g == 1 {
                    let a = unsafe { packed::$f1(xp.as_ptr(), kb, [w.as_ptr()]) };
                    for (d, v) in sums.iter_mut().zip(a.iter().flatten()) {
                        *d = *v;
                    }
                } else {
                    let pw = std::array::from_fn(|j| w[j * k..].as_ptr());
                    let a = unsafe { packed::$fg(xp.as_ptr(), kb, pw) };
                    for (d, v) in sums.iter_mut().zip(a.iter().flatten()) {
                        *d = *v;
                    }
                }
            }};
        }
        match rows {
            1 => go!(k1x1, k1x4),
            2 => go!(k2x1, k2x4),
            3 => go!(k3x1, k3x4),
            4 => go!(k4x1, k4x4),
            5 => go!(k5x1, k5x4),
            6 => go!(k6x1, k6x4),
            7 => go!(k7x1, k7x3),
            _ => go!(k8x1, k8x3),
        }
        for j in 0..g {
            for r in 0..rows {
                let mut s = sums[j * rows + r];
                for i in kb * 16..k {
                    s += x[r * k + i] * w[j * k + i];
                }
                out[j * rows + r] = s;
            }
        }
        return true;
    }
    let _ = (xp, x, w, k, rows, g, out);
    false
}

fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Two weight rows against all `rows` activation rows; `false` when no AVX-512 kernel applies
/// (the caller then goes row by row).
#[inline]
fn dots_rows2(
    x: &[f32],
    w0: &[f32],
    w1: &[f32],
    rows: usize,
    out0: &mut [f32],
    out1: &mut [f32],
) -> bool {
    #[cfg(target_arch = "x86_64")]
    if has_avx512() {
        // SAFETY: AVX-512F is present; `x` has `rows` rows of `w0.len()` floats.
        unsafe {
            match rows {
                1 => dots_rows2_avx512::<1>(x, w0, w1, out0, out1),
                2 => dots_rows2_avx512::<2>(x, w0, w1, out0, out1),
                3 => dots_rows2_avx512::<3>(x, w0, w1, out0, out1),
                4 => dots_rows2_avx512::<4>(x, w0, w1, out0, out1),
                5 => dots_rows2_avx512::<5>(x, w0, w1, out0, out1),
                6 => dots_rows2_avx512::<6>(x, w0, w1, out0, out1),
                7 => dots_rows2_avx512::<7>(x, w0, w1, out0, out1),
                8 => dots_rows2_avx512::<8>(x, w0, w1, out0, out1),
                _ => return false,
            }
        }
        return true;
    }
    let _ = (x, w0, w1, rows, out0, out1);
    false
}

/// `out[j] = x[j] . w` for every row `j` of `x` (`rows` rows of `w.len()` floats).
#[inline]
fn dots_rows(x: &[f32], w: &[f32], rows: usize, out: &mut [f32], avx2: bool) {
    #[cfg(target_arch = "x86_64")]
    if avx2 && rows >= 2 {
        // SAFETY: AVX2 and FMA are present (`has_avx2`); `x` has `rows` rows of `w.len()`.
        unsafe {
            match rows {
                2 => return dots_rows_avx2::<2>(x, w, out),
                3 => return dots_rows_avx2::<3>(x, w, out),
                4 => return dots_rows_avx2::<4>(x, w, out),
                5 => return dots_rows_avx2::<5>(x, w, out),
                6 => return dots_rows_avx2::<6>(x, w, out),
                7 => return dots_rows_avx2::<7>(x, w, out),
                8 => return dots_rows_avx2::<8>(x, w, out),
                _ => {}
            }
        }
    }
    let k = w.len();
    for (r, o) in out.iter_mut().enumerate().take(rows) {
        *o = dot(&x[r * k..(r + 1) * k], w, avx2);
    }
}

/// `out[r][i] = x[r] . w[i] (+ bias[i])` for `x: [rows, k]`, `w: [n, k]`, row-major.
pub fn matvec_rows(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    rows: usize,
    k: usize,
    n: usize,
) -> Vec<f32> {
    if has_avx512() && (2..=MAX_ROWS).contains(&rows) {
        return matvec_packed(x, w, bias, rows, k, n);
    }
    let avx2 = has_avx2();
    let mut out_t = vec![0f32; n * rows]; // [n, rows], transposed back below
    // ~64 KiB of weights per task.
    let chunk = (16384 / k.max(1)).clamp(1, 256);
    out_t
        .par_chunks_mut(chunk * rows)
        .enumerate()
        .for_each(|(ci, o)| {
            let i0 = ci * chunk;
            let mut j = 0;
            let m = o.len() / rows;
            while j < m {
                let i = i0 + j;
                let done2 = j + 1 < m && {
                    let (a, b) = o[j * rows..(j + 2) * rows].split_at_mut(rows);
                    dots_rows2(
                        x,
                        &w[i * k..(i + 1) * k],
                        &w[(i + 1) * k..(i + 2) * k],
                        rows,
                        a,
                        b,
                    )
                };
                let step = if done2 {
                    2
                } else {
                    dots_rows(
                        x,
                        &w[i * k..(i + 1) * k],
                        rows,
                        &mut o[j * rows..(j + 1) * rows],
                        avx2,
                    );
                    1
                };
                add_bias(&mut o[j * rows..(j + step) * rows], rows, bias, i);
                j += step;
            }
        });
    untranspose(out_t, rows, n)
}

/// The AVX-512 packed kernels behind [`matvec_rows`] (2..=[`MAX_ROWS`] rows) and
/// [`small_matmul_t`] (up to [`MAX_CHUNKED_ROWS`]): the rows go in passes of at most
/// [`MAX_ROWS`] (split as [`in_row_passes`] splits them, the same kernel per pass, so the
/// same bits as separate calls), and every pass runs over one task's band of weight rows while
/// it is in the core's cache: the weights are read from memory once per call, not once per
/// pass (a decode step of 8 sequences with jump-forward feeds 8-24 rows, and on a model whose
/// weights do not fit the cache the passes were each a full read).
fn matvec_packed(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    rows: usize,
    k: usize,
    n: usize,
) -> Vec<f32> {
    let spans: Vec<(usize, usize, Vec<f32>)> = row_passes(rows)
        .into_iter()
        .map(|(r0, rr)| (r0, rr, pack_rows16(&x[r0 * k..(r0 + rr) * k], rr, k)))
        .collect();
    let mut out_t = vec![0f32; n * rows]; // [n, rows]
    // ~64 KiB of weights per task, a multiple of every pass's group.
    let chunk = (16384 / k.max(1)).clamp(1, 256).div_ceil(12) * 12;
    out_t
        .par_chunks_mut(chunk * rows)
        .enumerate()
        .for_each(|(ci, o)| {
            let i0 = ci * chunk;
            let m = o.len() / rows;
            let mut sums = [0f32; 32];
            for (r0, rr, xp) in &spans {
                let (r0, rr) = (*r0, *rr);
                let xs = &x[r0 * k..(r0 + rr) * k];
                let g = packed_group(rr);
                let mut j = 0;
                while j < m {
                    let gg = if m - j >= g { g } else { 1 };
                    let i = i0 + j;
                    let done = dots_packed(xp, xs, &w[i * k..(i + gg) * k], k, rr, gg, &mut sums);
                    assert!(done, "packed kernel for {rr} rows x {gg}");
                    for jj in 0..gg {
                        let dst = &mut o[(j + jj) * rows + r0..(j + jj) * rows + r0 + rr];
                        dst.copy_from_slice(&sums[jj * rr..(jj + 1) * rr]);
                    }
                    j += gg;
                }
            }
            add_bias(o, rows, bias, i0);
        });
    untranspose(out_t, rows, n)
}

/// Adds `bias[i0 + j]` to every entry of row `j` of `o` (`[.., rows]`, transposed outputs).
fn add_bias(o: &mut [f32], rows: usize, bias: Option<&[f32]>, i0: usize) {
    if let Some(b) = bias {
        for (oo, &bj) in o.chunks_mut(rows).zip(&b[i0..]) {
            oo.iter_mut().for_each(|v| *v += bj);
        }
    }
}

/// `[n, rows]` -> `[rows, n]`.
fn untranspose(out_t: Vec<f32>, rows: usize, n: usize) -> Vec<f32> {
    if rows == 1 {
        return out_t;
    }
    let mut out = vec![0f32; rows * n];
    for i in 0..n {
        for r in 0..rows {
            out[r * n + i] = out_t[i * rows + r];
        }
    }
    out
}

/// Whether the hand-written CPU kernels (the mat-vec, the decode attention, AMX) may take
/// tensors on `loc` in `dtype`: only f32 data in host memory. Everything else (CUDA; bf16 or
/// f16) goes to candle's own ops, which on CUDA are cuBLAS and candle's native bf16 kernels.
pub fn cpu_kernels_apply(loc: DeviceLocation, dtype: DType) -> bool {
    matches!(loc, DeviceLocation::Cpu) && dtype == DType::F32
}

/// [`cpu_kernels_apply`] for all of `ts`.
fn all_cpu_f32(ts: &[&Tensor]) -> bool {
    ts.iter()
        .all(|t| cpu_kernels_apply(t.device().location(), t.dtype()))
}

/// The data of a contiguous CPU tensor of element type `T` (`None`: another dtype, device or
/// layout), borrowed: no copy.
pub(crate) fn cpu_slice<T: candle_core::WithDType, R>(
    t: &Tensor,
    f: impl FnOnce(&[T]) -> R,
) -> Option<R> {
    if !t.is_contiguous() || t.dtype() != T::DTYPE {
        return None;
    }
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        return None;
    };
    let data = cpu.as_slice::<T>().ok()?;
    let start = layout.start_offset();
    Some(f(data.get(start..start + t.elem_count())?))
}

/// The f32 data of a contiguous CPU tensor.
pub(crate) fn cpu_f32_slice<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Option<R> {
    if !t.is_contiguous() {
        return None;
    }
    let n = t.elem_count();
    with_strided_f32(t, |data, start, _| f(&data[start..start + n]))
}

/// `f` over the rows of `x [rows, k]` in passes of at most [`MAX_ROWS`], as even as possible
/// (11 rows: 6 + 5), the results concatenated (none for no rows): what every few-row kernel
/// does above 8 rows.
pub(crate) fn in_row_passes(
    x: &[f32],
    rows: usize,
    k: usize,
    f: impl Fn(&[f32], usize) -> Vec<f32>,
) -> Vec<f32> {
    if rows == 0 {
        return Vec::new();
    }
    if rows <= MAX_ROWS {
        return f(x, rows);
    }
    let mut out = Vec::new();
    for (r0, rr) in row_passes(rows) {
        out.extend(f(&x[r0 * k..(r0 + rr) * k], rr));
    }
    out
}

/// The passes of [`in_row_passes`]: `(first row, rows)` each, at most [`MAX_ROWS`] rows, as
/// even as possible.
fn row_passes(rows: usize) -> Vec<(usize, usize)> {
    let passes = rows.div_ceil(MAX_ROWS);
    let mut out = Vec::with_capacity(passes);
    let mut r0 = 0;
    for p in 0..passes {
        let rr = (rows - r0).div_ceil(passes - p);
        out.push((r0, rr));
        r0 += rr;
    }
    out
}

/// `x [rows, k] @ w[n, k]^T + bias` with the fast kernel when it applies (CPU, f32,
/// contiguous, at most [`MAX_CHUNKED_ROWS`] rows); `None` otherwise.
pub fn small_matmul_t(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Option<Tensor>> {
    let (rows, k) = x.dims2()?;
    if rows > MAX_CHUNKED_ROWS || !all_cpu_f32(&[x, w]) || bias.is_some_and(|b| !all_cpu_f32(&[b]))
    {
        return Ok(None);
    }
    let (n, k2) = w.dims2()?;
    if k != k2 {
        return Ok(None);
    }
    let run = |xs: &[f32], ws: &[f32], bs: Option<&[f32]>| {
        if rows > MAX_ROWS && has_avx512() {
            return matvec_packed(xs, ws, bs, rows, k, n);
        }
        in_row_passes(xs, rows, k, |part, r| matvec_rows(part, ws, bs, r, k, n))
    };
    let out = cpu_f32_slice(x, |xs| {
        cpu_f32_slice(w, |ws| match bias {
            None => Some(run(xs, ws, None)),
            Some(b) => cpu_f32_slice(b, |bs| run(xs, ws, Some(bs))),
        })
        .flatten()
    })
    .flatten();
    match out {
        Some(v) => Ok(Some(Tensor::from_vec(v, (rows, n), x.device())?)),
        None => Ok(None),
    }
}

/// Largest number of query rows per (sequence, kv head) the decode attention kernel takes.
pub const MAX_QUERY_ROWS: usize = 16;

/// A strided f32 view of a CPU tensor: its storage slice, start offset and strides.
fn with_strided_f32<R>(t: &Tensor, f: impl FnOnce(&[f32], usize, &[usize]) -> R) -> Option<R> {
    if t.dtype() != DType::F32 {
        return None;
    }
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        return None;
    };
    let data = cpu.as_slice::<f32>().ok()?;
    Some(f(data, layout.start_offset(), layout.stride()))
}

/// `(b, kvh, r, d, t)` when an attention call fits the host kernels ([`attend_host`]): host
/// f32 tensors, `q` `[b, kvh, r, d]` contiguous, `kt` `[b, kvh, d, t]`,
/// `v` `[b, kvh, t, d]`, `mask` `[b, 1, r, t]` contiguous f32 or none (strides are checked
/// where the data is read).
fn host_attention_dims(
    q: &Tensor,
    kt: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
) -> Option<(usize, usize, usize, usize, usize)> {
    if !all_cpu_f32(&[q, kt, v]) || !q.is_contiguous() {
        return None;
    }
    let ((b, kvh, r, d), (b2, kvh2, d2, t)) = (q.dims4().ok()?, kt.dims4().ok()?);
    if (b2, kvh2, d2) != (b, kvh, d) || v.dims4().ok() != Some((b, kvh, t, d)) {
        return None;
    }
    if let Some(m) = mask
        && (m.dims4().ok() != Some((b, 1, r, t)) || !m.is_contiguous() || m.dtype() != DType::F32)
    {
        return None;
    }
    Some((b, kvh, r, d, t))
}

/// `softmax(q k^T * scale + mask) v` on the host: `q` `[b, kvh, r, d]` contiguous, `kt` =
/// `k^T` `[b, kvh, d, t]` and `v` `[b, kvh, t, d]` as strided views (the KV cache, unit stride
/// along `d`), `mask` additive `[b, 1, r, t]` (contiguous) or none. Returns `[b, kvh, r, d]`,
/// or `None` when the layout does not fit (then candle's ops run). Up to [`MAX_QUERY_ROWS`]
/// query rows (decode steps) without gemm: a handful of rows against a few hundred keys is far
/// too small for it, its per-call overhead dominated batched decoding, and every row is
/// computed the same way whatever the batch. More rows (prefill) go through
/// [`super::attn::attend_rows`] (blocks of rows through gemm, no score tensors).
pub fn attend_host(
    q: &Tensor,
    kt: &Tensor,
    v: &Tensor,
    scale: f32,
    mask: Option<&Tensor>,
) -> Result<Option<Tensor>> {
    let Some(dims) = host_attention_dims(q, kt, v, mask) else {
        return Ok(None);
    };
    if dims.2 <= MAX_QUERY_ROWS {
        attend_few(q, kt, v, scale, mask, dims)
    } else {
        attend_many(q, kt, v, scale, mask, dims)
    }
}

/// [`attend_host`] for at most [`MAX_QUERY_ROWS`] rows.
fn attend_few(
    q: &Tensor,
    kt: &Tensor,
    v: &Tensor,
    scale: f32,
    mask: Option<&Tensor>,
    (b, kvh, r, d, t): (usize, usize, usize, usize, usize),
) -> Result<Option<Tensor>> {
    let avx2 = has_avx2();
    let out = cpu_f32_slice(q, |qs| {
        with_strided_f32(kt, |ks, k0, kst| {
            with_strided_f32(v, |vs, v0, vst| {
                // kt strides: [b, h, d, t]; the d stride must be 1 (keys contiguous).
                if kst[2] != 1 || vst[3] != 1 {
                    return None;
                }
                let mask_data = match mask {
                    Some(m) => Some(cpu_f32_slice(m, |ms| ms.to_vec())?),
                    None => None,
                };
                let mut out = vec![0f32; b * kvh * r * d];
                out.par_chunks_mut(r * d).enumerate().for_each(|(bh, o)| {
                    let (bi, hi) = (bh / kvh, bh % kvh);
                    let kb = k0 + bi * kst[0] + hi * kst[1];
                    let vb = v0 + bi * vst[0] + hi * vst[1];
                    let mut scores = vec![0f32; t];
                    for row in 0..r {
                        let qr = &qs[(bh * r + row) * d..(bh * r + row + 1) * d];
                        for (j, sc) in scores.iter_mut().enumerate() {
                            let kj = &ks[kb + j * kst[3]..kb + j * kst[3] + d];
                            *sc = dot(qr, kj, avx2) * scale;
                        }
                        if let Some(md) = &mask_data {
                            let mr = &md[(bi * r + row) * t..(bi * r + row + 1) * t];
                            for (sc, m) in scores.iter_mut().zip(mr) {
                                *sc += m;
                            }
                        }
                        let max = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                        let mut sum = 0f32;
                        for sc in scores.iter_mut() {
                            *sc = (*sc - max).exp();
                            sum += *sc;
                        }
                        let or = &mut o[row * d..(row + 1) * d];
                        or.fill(0.0);
                        for (j, &p) in scores.iter().enumerate() {
                            let vj = &vs[vb + j * vst[2]..vb + j * vst[2] + d];
                            for (acc, &x) in or.iter_mut().zip(vj) {
                                *acc += p * x;
                            }
                        }
                        let inv = 1.0 / sum;
                        for acc in or.iter_mut() {
                            *acc *= inv;
                        }
                    }
                });
                Some(out)
            })
            .flatten()
        })
        .flatten()
    })
    .flatten();
    match out {
        Some(o) => Ok(Some(Tensor::from_vec(o, (b, kvh, r, d), q.device())?)),
        None => Ok(None),
    }
}

/// [`attend_host`] for any number of rows (prefill).
fn attend_many(
    q: &Tensor,
    kt: &Tensor,
    v: &Tensor,
    scale: f32,
    mask: Option<&Tensor>,
    (b, kvh, r, d, t): (usize, usize, usize, usize, usize),
) -> Result<Option<Tensor>> {
    if t == 0 {
        return Ok(None);
    }
    let out = cpu_f32_slice(q, |qs| {
        with_strided_f32(kt, |ks, k0, kst| {
            with_strided_f32(v, |vs, v0, vst| {
                if kst[2] != 1 || vst[3] != 1 {
                    return None;
                }
                let k = super::attn::Rows {
                    data: ks,
                    off: k0,
                    sb: kst[0],
                    sh: kst[1],
                    sr: kst[3],
                };
                let v = super::attn::Rows {
                    data: vs,
                    off: v0,
                    sb: vst[0],
                    sh: vst[1],
                    sr: vst[2],
                };
                let run = |m: Option<&[f32]>| {
                    super::attn::attend_rows(qs, (b, kvh, r, d), k, v, t, m, scale)
                };
                match mask {
                    Some(m) => cpu_f32_slice(m, |ms| run(Some(ms))),
                    None => Some(run(None)),
                }
            })
            .flatten()
        })
        .flatten()
    })
    .flatten();
    match out {
        Some(o) => Ok(Some(Tensor::from_vec(o, (b, kvh, r, d), q.device())?)),
        None => Ok(None),
    }
}

/// Largest absolute element difference of two same-shape tensors (tests of the kernels).
#[cfg(test)]
pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The CPU kernels take f32 host tensors only; CUDA (and bf16 / f16 anywhere) go to candle.
    #[test]
    fn kernels_dispatch_on_device_and_dtype() {
        let cuda = DeviceLocation::Cuda { gpu_id: 0 };
        assert!(cpu_kernels_apply(DeviceLocation::Cpu, DType::F32));
        assert!(!cpu_kernels_apply(DeviceLocation::Cpu, DType::BF16));
        assert!(!cpu_kernels_apply(DeviceLocation::Cpu, DType::F16));
        for dt in [DType::F32, DType::BF16, DType::F16] {
            assert!(!cpu_kernels_apply(cuda, dt));
        }
        // bf16 CPU tensors fall back to candle (no error, no kernel).
        let x = Tensor::ones((2, 8), DType::BF16, &Device::Cpu).unwrap();
        let w = Tensor::ones((3, 8), DType::BF16, &Device::Cpu).unwrap();
        assert!(small_matmul_t(&x, &w, None).unwrap().is_none());
    }

    #[test]
    fn matches_candle_matmul() {
        let dev = Device::Cpu;
        // Every row count, weight-row counts that leave a tail after the kernels' groups of
        // 3 / 4, and `k` with and without a tail after whole 16-float blocks.
        let shapes = [
            (1, 64, 37),
            (3, 1000, 129),
            (8, 33, 5),
            (2, 256, 64),
            (5, 1031, 17),
        ]
        .into_iter()
        .chain((1..=MAX_ROWS).flat_map(|r| [(r, 1031, 11), (r, 48, 7), (r, 520, 301)]))
        // Several passes of at most MAX_ROWS rows.
        .chain([
            (9, 64, 37),
            (11, 520, 31),
            (17, 48, 7),
            (MAX_CHUNKED_ROWS, 256, 64),
            // Several tasks of weight rows, with tails, for every pass.
            (13, 64, 1000),
            (24, 40, 777),
        ]);
        for (rows, k, n) in shapes {
            let x = Tensor::randn(0f32, 1.0, (rows, k), &dev).unwrap();
            let w = Tensor::randn(0f32, 1.0, (n, k), &dev).unwrap();
            let b = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
            let want = x
                .matmul(&w.t().unwrap())
                .unwrap()
                .broadcast_add(&b)
                .unwrap();
            let got = small_matmul_t(&x, &w, Some(&b)).unwrap().unwrap();
            let d = max_abs_diff(&want, &got);
            assert!(d < 1e-3, "{rows}x{k}x{n}: {d}");
        }
    }

    /// The one-read multi-pass path gives the bits of one full pass per group of rows.
    #[test]
    fn row_passes_over_one_read_match_separate_passes() {
        if !has_avx512() {
            return;
        }
        let mut rng = crate::rng::SplitMix64::new(11);
        for (rows, k, n) in [(9, 64, 37), (13, 520, 1000), (24, 40, 777), (32, 264, 300)] {
            let x: Vec<f32> = (0..rows * k).map(|_| rng.next_f64() as f32 - 0.5).collect();
            let w: Vec<f32> = (0..n * k).map(|_| rng.next_f64() as f32 - 0.5).collect();
            let b: Vec<f32> = (0..n).map(|_| rng.next_f64() as f32).collect();
            let want = in_row_passes(&x, rows, k, |p, r| matvec_rows(p, &w, Some(&b), r, k, n));
            let got = matvec_packed(&x, &w, Some(&b), rows, k, n);
            assert!(want == got, "{rows}x{k}x{n}");
        }
    }

    /// A row's result hardly depends on the rows computed with it (a sequence's logits do not
    /// depend on its batch beyond rounding): alone and in 2..=32-row calls it agrees to f32
    /// rounding of a 264-term dot product (the one-row and the packed kernels sum in
    /// different orders).
    #[test]
    fn each_row_comes_out_as_it_would_alone() {
        let dev = Device::Cpu;
        let (k, n) = (264, 77);
        let w = Tensor::randn(0f32, 1.0, (n, k), &dev).unwrap();
        let x = Tensor::randn(0f32, 1.0, (MAX_CHUNKED_ROWS, k), &dev).unwrap();
        let alone: Vec<Vec<f32>> = (0..MAX_CHUNKED_ROWS)
            .map(|r| {
                let xr = x.narrow(0, r, 1).unwrap();
                small_matmul_t(&xr, &w, None)
                    .unwrap()
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap()
            })
            .collect();
        for rows in [2, 5, 8, 9, 13, 24, MAX_CHUNKED_ROWS] {
            let got: Vec<Vec<f32>> = small_matmul_t(&x.narrow(0, 0, rows).unwrap(), &w, None)
                .unwrap()
                .unwrap()
                .to_vec2()
                .unwrap();
            for (r, g) in got.iter().enumerate() {
                for (a, b) in g.iter().zip(&alone[r]) {
                    assert!(
                        (a - b).abs() <= 2e-5 * (1.0 + a.abs()),
                        "row {r} of {rows}: {a} vs {b}"
                    );
                }
            }
        }
    }

    #[test]
    fn decode_attention_matches_candle() {
        let dev = Device::Cpu;
        let (b, kvh, r, d, cap, t) = (3, 2, 2, 16, 40, 29);
        let q = Tensor::randn(0f32, 1.0, (b, kvh, r, d), &dev).unwrap();
        // A cache-like view: allocated for `cap` positions, `t` used.
        let kc = Tensor::randn(0f32, 1.0, (b, kvh, cap, d), &dev).unwrap();
        let vc = Tensor::randn(0f32, 1.0, (b, kvh, cap, d), &dev).unwrap();
        let k = kc.narrow(2, 0, t).unwrap();
        let v = vc.narrow(2, 0, t).unwrap();
        let mut m = vec![0f32; b * r * t];
        m[..5].fill(f32::NEG_INFINITY); // padding of the first sequence
        let mask = Tensor::from_vec(m, (b, 1, r, t), &dev).unwrap();
        let kt = k.transpose(2, 3).unwrap();
        let scale = 0.25f32;
        let candle = |q: &Tensor, mask: Option<&Tensor>| {
            let mut s = (q.matmul(&kt).unwrap() * scale as f64).unwrap();
            if let Some(m) = mask {
                s = s.broadcast_add(m).unwrap();
            }
            let p = candle_nn::ops::softmax_last_dim(&s).unwrap();
            p.matmul(&v.contiguous().unwrap()).unwrap()
        };
        let got = attend_host(&q, &kt, &v, scale, Some(&mask))
            .unwrap()
            .expect("layout fits");
        let diff = max_abs_diff(&candle(&q, Some(&mask)), &got);
        assert!(diff < 1e-5, "{diff}");
        // More query rows than the decode kernel takes: the prefill kernel.
        let q2 = Tensor::randn(0f32, 1.0, (b, kvh, MAX_QUERY_ROWS + 1, d), &dev).unwrap();
        let got = attend_host(&q2, &kt, &v, scale, None)
            .unwrap()
            .expect("layout fits");
        let diff = max_abs_diff(&candle(&q2, None), &got);
        assert!(diff < 1e-5, "{diff}");
    }
}
