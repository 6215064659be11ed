//! AVX512-BF16 (`vdpbf16ps`) blocks for the bf16 many-row matmul of [`super::amx`], on CPUs
//! that have AVX512-BF16 but no AMX (AMD Zen 4 / Zen 5, Intel Cooper Lake).
//!
//! `vdpbf16ps` multiplies 16 pairs of bf16 into 16 f32 lanes (`acc[i] += a[2i] b[2i] +
//! a[2i+1] b[2i+1]`): 32 multiply-adds per instruction where an f32 FMA does 16. It reads the
//! weight in exactly the layout AMX's B tiles use (per output column, pairs of consecutive `k`
//! side by side; 16 columns make one 64-byte row), so both backends share
//! [`super::amx::PackedBf16`] and the bf16 copy of the activations, and differ only in how a
//! 32 x 32 output block is computed.

/// Whether this CPU has AVX512-BF16 (and AVX-512 F, which it implies in practice).
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// One 32 x 32 output block, the same contract as AMX's `block32`: `a` points at 32 rows of
/// `a_stride` bytes with `kp` bf16 each, `b0` / `b1` at the two 16-column panels (`kp / 2`
/// rows of 32 bf16), `c` at 32 rows of `c_stride` bytes with 32 f32 each (overwritten). Only
/// the groups of 8 rows that hold one of the first `rows` are computed (the last row block of
/// a prompt is partly padding: 308 rows are 9 blocks and 20 rows); the rest of `c` is left as
/// it was.
///
/// # Safety
/// [`available`] is true and the pointers cover the regions above.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn block32(
    a: *const u16,
    a_stride: usize,
    b0: *const u16,
    b1: *const u16,
    kp: usize,
    c: *mut f32,
    c_stride: usize,
    rows: usize,
) {
    for g in 0..rows.min(32).div_ceil(8) {
        // SAFETY: by the contract above; rows 8 g .. 8 g + 8 of the block.
        unsafe {
            rows8(
                a.byte_add(8 * g * a_stride),
                a_stride,
                b0,
                b1,
                kp,
                c.byte_add(8 * g * c_stride),
                c_stride,
            )
        };
    }
}

/// Eight rows by 32 columns: 16 accumulators stay in registers over the whole `k`, and each
/// pair of weight rows loaded meets all eight broadcast activation pairs.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn rows8(
    a: *const u16,
    a_stride: usize,
    b0: *const u16,
    b1: *const u16,
    kp: usize,
    c: *mut f32,
    c_stride: usize,
) {
    use std::arch::x86_64::*;
    let mut acc0 = [_mm512_setzero_ps(); 8];
    let mut acc1 = [_mm512_setzero_ps(); 8];
    for q in 0..kp / 2 {
        // SAFETY (whole loop): `q < kp / 2`, so every read lies in the regions the caller
        // vouched for; `__m512bh` is 32 bf16, the same bits as the integer vector.
        unsafe {
            let w0: __m512bh = std::mem::transmute(_mm512_loadu_si512(b0.add(q * 32).cast()));
            let w1: __m512bh = std::mem::transmute(_mm512_loadu_si512(b1.add(q * 32).cast()));
            for r in 0..8 {
                let pair = a
                    .byte_add(r * a_stride)
                    .add(2 * q)
                    .cast::<i32>()
                    .read_unaligned();
                let x: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair));
                acc0[r] = _mm512_dpbf16_ps(acc0[r], x, w0);
                acc1[r] = _mm512_dpbf16_ps(acc1[r], x, w1);
            }
        }
    }
    for r in 0..8 {
        // SAFETY: row `r` of `c` holds 32 f32.
        unsafe {
            let row = c.byte_add(r * c_stride);
            _mm512_storeu_ps(row, acc0[r]);
            _mm512_storeu_ps(row.add(16), acc1[r]);
        }
    }
}
