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
