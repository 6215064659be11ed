//! Fused attention and gated activations for the many-row passes (vision tower, prefill), in
//! f32, on the host.
//!
//! Candle computed the vision tower's attention as separate ops: permute the fused qkv rows,
//! rotary on q and k, `q k^T`, scale, softmax, `p v`, transpose back; each a full pass over
//! tensors of up to `heads x len x len` f32 (32 MB for one 1024-patch frame of the medium
//! model), each a fresh allocation. That was 150-190 ms of the medium model's 440 ms vision
//! tower on 2 Zen 4 cores, against about 35 ms of arithmetic. Here one task per (segment, head)
//! gathers its q (rotated, pre-scaled), k (rotated) and v rows from the linear's output, and
//! runs blocks of query rows ([`block_rows`]: 64 at 1024 keys) through `gemm` (single-threaded
//! inside the task), the softmax and `p v`, so the scores never leave a block's buffer. The
//! prefill's attention over the KV cache ([`attend_rows`]) works the same way. Same arithmetic
//! as before up to summation order and the exponential ([`exp`]: within 3e-7 of libm's over
//! the softmax's range).
//!
//! [`silu_mul`] is the MLP's `silu(gate) * up` over the fused gate/up output in one pass (it was
//! a strided unary op, a binary op and two allocations: 45-57 ms of the same tower).

use rayon::prelude::*;

use super::SendPtr;

/// `e^x` for f32, branch-free so that loops over it vectorize: `2^n p(r)` with `n` the nearest
/// integer to `x log2 e`, `r = x - n ln 2` (two-part ln 2) and `p` the degree-6 Taylor
/// polynomial (truncation below 1.3e-7 relative on |r| <= ln 2 / 2). 0 below -87 (where libm's
/// result is subnormal or 0: a masked score, `-inf`, gets weight 0); `x` above 88 is taken as
/// 88 (callers subtract the row max, so never).
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // 1.5 * 2^23: adding it rounds to the nearest integer (ties to even), found in the low
    // mantissa bits.
    const SHIFTER: f32 = 12_582_912.0;
    let under = x < -87.0;
    let x = x.clamp(-87.0, 88.0);
    let t = x * LOG2E + SHIFTER;
    let n = t - SHIFTER;
    let i = t.to_bits().wrapping_sub(SHIFTER.to_bits()) as i32;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let e = p * f32::from_bits(((i + 127) as u32) << 23);
    if under { 0.0 } else { e }
}

/// Replaces every `v` of `row` by `e^(v - max)`, `max` the row's largest value, and returns
/// their sum (16 partial sums, added in a fixed order, so every ISA gives the same bits).
fn softmax_terms(row: &mut [f32]) -> f32 {
    #[inline(always)]
    fn body(row: &mut [f32]) -> f32 {
        // 16 running maxima (vectorizes; `f32::max` ignores a NaN as the fold did).
        let mut mx = [f32::NEG_INFINITY; 16];
        let mut chunks = row.chunks_exact(16);
        for c in &mut chunks {
            for (m, &v) in mx.iter_mut().zip(c) {
                *m = m.max(v);
            }
        }
        for (m, &v) in mx.iter_mut().zip(chunks.remainder()) {
            *m = m.max(v);
        }
        let max = mx.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut acc = [0f32; 16];
        let mut chunks = row.chunks_exact_mut(16);
        for c in &mut chunks {
            for (v, a) in c.iter_mut().zip(acc.iter_mut()) {
                *v = exp(*v - max);
                *a += *v;
            }
        }
        for (v, a) in chunks.into_remainder().iter_mut().zip(acc.iter_mut()) {
            *v = exp(*v - max);
            *a += *v;
        }
        acc.iter().sum()
    }
    multiversion!(body(row: &mut [f32]) -> f32)
}

/// `silu(g) * u` for `rows` rows of `gu` = `[gate (i values) | up (i values)]`, the fused
/// gate/up linear's output; returns `[rows, i]`.
pub fn silu_mul(gu: &[f32], rows: usize, i: usize) -> Vec<f32> {
    assert_eq!(gu.len(), rows * 2 * i);
    /// Whole rows: `src` `[r, 2 i]`, `dst` `[r, i]`.
    #[inline(always)]
    fn body(src: &[f32], dst: &mut [f32], i: usize) {
        for (d, s) in dst.chunks_mut(i).zip(src.chunks(2 * i)) {
            let (g, u) = s.split_at(i);
            for ((d, &g), &u) in d.iter_mut().zip(g).zip(u) {
                *d = g / (1.0 + exp(-g)) * u;
            }
        }
    }
    let mut out = vec![0f32; rows * i];
    // Rows in groups of at least 16 KiB of output, so small tensors do not pay for threads.
    let per = (4096 / i.max(1)).max(1);
    out.par_chunks_mut(per * i)
        .zip(gu.par_chunks(per * 2 * i))
        .for_each(|(dst, src)| multiversion!(body(src: &[f32], dst: &mut [f32], i: usize) -> ()));
    out
}

/// Query rows per block against `t` keys: a block's scores (`rows x t` f32, 256 KiB) stay in
/// the core's L2, and short key ranges get taller blocks, so that gemm's fixed costs (packing
/// the keys) are spread over more rows: 64 rows for 1024 keys, 212 for a 308-token prompt.
fn block_rows(t: usize) -> usize {
    (65536 / t.max(1)).clamp(64, MAX_BLOCK_ROWS) / 4 * 4
}

/// The tallest query block ([`block_rows`]).
const MAX_BLOCK_ROWS: usize = 512;

/// `c = beta * a b` for `a` `m x k`, `b` `k x n`, `c` `m x n` row-major with row stride
/// `c_rs`, in f32 on this thread (`gemm`, no parallelism: the callers are the parallel tasks).
/// `a` and `b` are given as (pointer, row stride, column stride) in elements.
///
/// # Safety
/// Every element addressed lies in a live buffer; `c` aliases neither input.
unsafe fn product(
    (m, n, k): (usize, usize, usize),
    (c, c_rs): (*mut f32, isize),
    (a, a_rs, a_cs): (*const f32, isize, isize),
    (b, b_rs, b_cs): (*const f32, isize, isize),
    beta: f32,
) {
    // SAFETY: by the contract above.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c,
            1,
            c_rs,
            false,
            a,
            a_cs,
            a_rs,
            b,
            b_cs,
            b_rs,
            0.0,
            beta,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// One block of `qb` query rows: `softmax(beta q k^T + mask) v` written to `o` (`qb` rows of
/// `d`, row stride `o_rs`), the scores formed in `s` (`qb x t`). `q` is `qb x d` contiguous;
/// key / value row `j` starts at `k + j k_rs` / `v + j v_rs` (unit stride along `d`); `mask`
/// is `qb x t` or none. The rows are normalised in place after `p v` (one multiply each).
///
/// # Safety
/// Every element addressed lies in a live buffer; `o` aliases none of the inputs.
#[allow(clippy::too_many_arguments)]
unsafe fn attend_block(
    (qb, t, d): (usize, usize, usize),
    q: *const f32,
    (k, k_rs): (*const f32, usize),
    (v, v_rs): (*const f32, usize),
    beta: f32,
    mask: Option<&[f32]>,
    s: &mut [f32],
    (o, o_rs): (*mut f32, usize),
) {
    // SAFETY (whole function): by the contract above.
    unsafe {
        product(
            (qb, t, d),
            (s.as_mut_ptr(), t as isize),
            (q, d as isize, 1),
            (k, 1, k_rs as isize),
            beta,
        );
        debug_assert!(qb <= MAX_BLOCK_ROWS && s.len() == qb * t);
        let mut inv = [0f32; MAX_BLOCK_ROWS];
        for (i, row) in s.chunks_mut(t).enumerate() {
            if let Some(m) = mask {
                for (x, &y) in row.iter_mut().zip(&m[i * t..(i + 1) * t]) {
                    *x += y;
                }
            }
            inv[i] = 1.0 / softmax_terms(row);
        }
        product(
            (qb, d, t),
            (o, o_rs as isize),
            (s.as_ptr(), t as isize, 1),
            (v, v_rs as isize, 1),
            1.0,
        );
        for (i, &f) in inv[..qb].iter().enumerate() {
            for x in std::slice::from_raw_parts_mut(o.add(i * o_rs), d) {
                *x *= f;
            }
        }
    }
}

/// Bidirectional attention within segments, straight from the fused qkv linear's output.
///
/// `qkv`: `[n, 3 * heads * d]` row-major (q, then k, then v, each `heads` blocks of `d`);
/// `cos` / `sin`: `[n, d / 2]`, the rotate-half rotary tables applied to q and k; `cu`:
/// segment boundaries (`0 = cu[0] <= ... <= cu[last] = n`; each segment attends only within
/// itself). Returns `softmax(q k^T * scale) v` as `[n, heads * d]` (heads side by side), the
/// layout the output projection reads.
#[allow(clippy::too_many_arguments)]
pub fn segment_attention(
    qkv: &[f32],
    n: usize,
    heads: usize,
    d: usize,
    cos: &[f32],
    sin: &[f32],
    cu: &[usize],
    scale: f32,
) -> Vec<f32> {
    let hd = heads * d;
    assert_eq!(qkv.len(), n * 3 * hd);
    assert!(d.is_multiple_of(2));
    assert_eq!(cos.len(), n * d / 2);
    assert_eq!(sin.len(), n * d / 2);
    assert_eq!(cu.first().copied(), Some(0));
    assert_eq!(cu.last().copied(), Some(n));
    let segs: Vec<(usize, usize)> = cu
        .windows(2)
        .filter(|w| w[1] > w[0])
        .map(|w| (w[0], w[1] - w[0]))
        .collect();
    let mut out = vec![0f32; n * hd];
    let optr = SendPtr(out.as_mut_ptr());
    let half = d / 2;
    // Longest segments first, so a frame's full-attention heads do not end up last on one
    // thread behind many small windows.
    let mut tasks: Vec<(usize, usize)> = (0..segs.len())
        .flat_map(|s| (0..heads).map(move |h| (s, h)))
        .collect();
    tasks.sort_by_key(|&(s, _)| std::cmp::Reverse(segs[s].1));
    tasks.into_par_iter().for_each_init(
        || (Vec::new(), Vec::new(), Vec::new(), Vec::new()),
        |(q, k, v, s), (si, h)| {
            let op = &optr;
            let (start, len) = segs[si];
            q.resize(len * d, 0.0);
            k.resize(len * d, 0.0);
            v.resize(len * d, 0.0);
            let qbm = block_rows(len);
            s.resize(qbm.min(len) * len, 0.0);
            for t in 0..len {
                let row = &qkv[(start + t) * 3 * hd..(start + t + 1) * 3 * hd];
                let (c, sn) = (
                    &cos[(start + t) * half..(start + t + 1) * half],
                    &sin[(start + t) * half..(start + t + 1) * half],
                );
                let rot = |src: &[f32], dst: &mut [f32], mul: f32| {
                    let (x1, x2) = src.split_at(half);
                    let (d1, d2) = dst.split_at_mut(half);
                    for j in 0..half {
                        d1[j] = (x1[j] * c[j] - x2[j] * sn[j]) * mul;
                        d2[j] = (x2[j] * c[j] + x1[j] * sn[j]) * mul;
                    }
                };
                rot(&row[h * d..(h + 1) * d], &mut q[t * d..(t + 1) * d], scale);
                rot(
                    &row[hd + h * d..hd + (h + 1) * d],
                    &mut k[t * d..(t + 1) * d],
                    1.0,
                );
                v[t * d..(t + 1) * d].copy_from_slice(&row[2 * hd + h * d..2 * hd + (h + 1) * d]);
            }
            for q0 in (0..len).step_by(qbm) {
                let qb = qbm.min(len - q0);
                // SAFETY: `q`, `k`, `v` hold `len x d` and `s` `qb x len` f32; the output
                // block is rows `start + q0 ..` of `out`, the columns of head `h`: written by
                // this task only (tasks are distinct (segment, head) pairs).
                unsafe {
                    attend_block(
                        (qb, len, d),
                        q.as_ptr().add(q0 * d),
                        (k.as_ptr(), d),
                        (v.as_ptr(), d),
                        1.0,
                        None,
                        &mut s[..qb * len],
                        (op.0.add((start + q0) * hd + h * d), hd),
                    );
                }
            }
        },
    );
    out
}

/// Rows of keys or values inside a larger buffer (a KV cache): `[b, heads, len, d]` with
/// unit stride along `d`; element `(bi, hi, j, c)` is `data[off + bi * sb + hi * sh + j * sr + c]`.
#[derive(Clone, Copy)]
pub struct Rows<'a> {
    pub data: &'a [f32],
    pub off: usize,
    pub sb: usize,
    pub sh: usize,
    pub sr: usize,
}

/// `softmax(q k^T * scale + mask) v` for many query rows (prefill): `q` `[b, heads, r, d]`
/// contiguous, `k` / `v` `t` rows each per (batch, head), `mask` additive `[b, 1, r, t]` or
/// none. Returns `[b, heads, r, d]`. One task per (batch, head, block of 64 query rows), the
/// scores of a block never leaving its buffer; `-inf` scores get weight 0.
#[allow(clippy::too_many_arguments)]
pub fn attend_rows(
    q: &[f32],
    (b, heads, r, d): (usize, usize, usize, usize),
    k: Rows<'_>,
    v: Rows<'_>,
    t: usize,
    mask: Option<&[f32]>,
    scale: f32,
) -> Vec<f32> {
    assert_eq!(q.len(), b * heads * r * d);
    if let Some(m) = mask {
        assert_eq!(m.len(), b * r * t);
    }
    let last = |x: Rows<'_>| x.off + (b - 1) * x.sb + (heads - 1) * x.sh + (t - 1) * x.sr + d;
    if b * heads * r * t == 0 {
        return vec![0f32; b * heads * r * d];
    }
    assert!(last(k) <= k.data.len() && last(v) <= v.data.len());
    let mut out = vec![0f32; b * heads * r * d];
    let optr = SendPtr(out.as_mut_ptr());
    let qbm = block_rows(t);
    let blocks = r.div_ceil(qbm);
    (0..b * heads * blocks).into_par_iter().for_each_init(
        || vec![0f32; qbm.min(r) * t],
        |s, task| {
            let op = &optr;
            let (bh, q0) = (task / blocks, (task % blocks) * qbm);
            let (bi, hi) = (bh / heads, bh % heads);
            let qb = qbm.min(r - q0);
            let kb = k.off + bi * k.sb + hi * k.sh;
            let vb = v.off + bi * v.sb + hi * v.sh;
            let m = mask.map(|m| &m[(bi * r + q0) * t..(bi * r + q0 + qb) * t]);
            // SAFETY: `q` holds this block's `qb x d`, `s` `qb x t`; keys `kb + j * sr + c` and
            // values likewise lie in their buffers for j < t, c < d (checked above); the
            // output rows of this (batch, head, block) are written by this task only.
            unsafe {
                attend_block(
                    (qb, t, d),
                    q.as_ptr().add((bh * r + q0) * d),
                    (k.data.as_ptr().add(kb), k.sr),
                    (v.data.as_ptr().add(vb), v.sr),
                    scale,
                    m,
                    &mut s[..qb * t],
                    (op.0.add((bh * r + q0) * d), d),
                );
            }
        },
    );
    out
}

/// Causal attention of `n` new query rows over a cache that already holds `past` rows
/// before them, on this thread (the callers are parallel tasks): `q` `[n, d]` contiguous
/// (rotated, not scaled); key / value row `j` at `k[j * d..]` / `v[j * d..]` for `j < past +
/// n`; new row `i` sees keys `0..=past + i`. Writes `softmax(q k^T * scale) v` row `i` to
/// `out[i * o_rs..][..d]`. Each block of query rows stops at the keys its last row sees.
/// For chunked prefill, where the scalar per-row loop of the decode kernel would be
/// quadratic in dot calls.
#[allow(clippy::too_many_arguments)]
pub fn causal_rows(
    q: &[f32],
    (n, d): (usize, usize),
    k: &[f32],
    v: &[f32],
    past: usize,
    scale: f32,
    out: &mut [f32],
    o_rs: usize,
) {
    if n == 0 {
        return;
    }
    let total = past + n;
    assert!(q.len() >= n * d && k.len() >= total * d && v.len() >= total * d);
    assert!(o_rs >= d && out.len() >= (n - 1) * o_rs + d);
    let qbm = block_rows(total);
    let mut s = vec![0f32; qbm.min(n) * total];
    let mut mask = vec![0f32; qbm.min(n) * total];
    let mut q0 = 0;
    while q0 < n {
        let qb = qbm.min(n - q0);
        // Keys the block's last row sees; earlier rows mask the tail of that range.
        let t = past + q0 + qb;
        for i in 0..qb {
            let row = &mut mask[i * t..(i + 1) * t];
            let seen = past + q0 + i + 1;
            row[..seen].fill(0.0);
            row[seen..].fill(f32::NEG_INFINITY);
        }
        // SAFETY: `q` holds rows `q0..q0 + qb` of `d`; keys and values rows `< t <= total`;
        // `s` and `mask` hold `qb x t`; output rows `q0..q0 + qb` lie in `out` (asserted).
        unsafe {
            attend_block(
                (qb, t, d),
                q.as_ptr().add(q0 * d),
                (k.as_ptr(), d),
                (v.as_ptr(), d),
                scale,
                Some(&mask[..qb * t]),
                &mut s[..qb * t],
                (out.as_mut_ptr().add(q0 * o_rs), o_rs),
            );
        }
        q0 += qb;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn causal_rows_match_a_reference_with_a_cached_past() {
        let d = 8;
        for (past, n) in [(0, 1), (0, 17), (5, 70), (300, 230)] {
            let total = past + n;
            let val = |i: usize| (((i * 7919) % 1013) as f32 / 1013.0 - 0.5) * 2.0;
            let q: Vec<f32> = (0..n * d).map(|i| val(i + 3)).collect();
            let k: Vec<f32> = (0..total * d).map(|i| val(i * 3 + 1)).collect();
            let v: Vec<f32> = (0..total * d).map(|i| val(i * 5 + 2)).collect();
            let o_rs = 3 * d;
            let mut out = vec![7f32; n * o_rs];
            causal_rows(&q, (n, d), &k, &v, past, 0.35, &mut out, o_rs);
            for i in 0..n {
                let seen = past + i + 1;
                let sc: Vec<f64> = (0..seen)
                    .map(|j| {
                        (0..d)
                            .map(|c| q[i * d + c] as f64 * k[j * d + c] as f64)
                            .sum::<f64>()
                            * 0.35
                    })
                    .collect();
                let m = sc.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = sc.iter().map(|x| (x - m).exp()).collect();
                let z: f64 = e.iter().sum();
                for c in 0..d {
                    let want: f64 = (0..seen).map(|j| e[j] * v[j * d + c] as f64).sum::<f64>() / z;
                    let got = out[i * o_rs + c] as f64;
                    assert!(
                        (got - want).abs() < 1e-5,
                        "past {past} n {n} row {i}: {got} vs {want}"
                    );
                }
                // Only the row's own d values are written.
                assert!(out[i * o_rs + d..(i + 1) * o_rs].iter().all(|&x| x == 7.0));
            }
        }
    }

    #[test]
    fn exp_is_within_a_few_ulp_of_libm() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let (a, b) = (exp(x) as f64, (x as f64).exp());
            worst = worst.max(((a - b) / b).abs());
            x += 0.001_3;
        }
        assert!(worst < 3.0e-7, "worst relative error {worst}");
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(-100.0), 0.0);
        assert!(exp(1000.0).is_finite());
    }

    #[test]
    fn softmax_terms_match_scalar_in_every_length() {
        for len in [1usize, 15, 16, 17, 64, 100] {
            let row: Vec<f32> = (0..len)
                .map(|i| ((i * 37) % 11) as f32 * 0.7 - 3.0)
                .collect();
            let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut got = row.clone();
            let sum = softmax_terms(&mut got);
            let want: Vec<f64> = row.iter().map(|&v| ((v - max) as f64).exp()).collect();
            for (g, w) in got.iter().zip(&want) {
                assert!((*g as f64 - w).abs() <= 3e-7 * w, "{g} vs {w}");
            }
            let ws: f64 = want.iter().sum();
            assert!((sum as f64 - ws).abs() <= 1e-6 * ws);
        }
    }

    #[test]
    fn silu_mul_matches_the_definition() {
        let (rows, i) = (5, 37);
        let gu: Vec<f32> = (0..rows * 2 * i)
            .map(|j| ((j * 13) % 29) as f32 * 0.5 - 7.0)
            .collect();
        let got = silu_mul(&gu, rows, i);
        for r in 0..rows {
            for j in 0..i {
                let (g, u) = (gu[r * 2 * i + j] as f64, gu[r * 2 * i + i + j] as f64);
                let want = g / (1.0 + (-g).exp()) * u;
                let d = (got[r * i + j] as f64 - want).abs();
                assert!(
                    d <= 1e-6 * (1.0 + want.abs()),
                    "({r}, {j}): {} vs {want}",
                    got[r * i + j]
                );
            }
        }
    }

    /// Straightforward f64 attention of [`segment_attention`]'s inputs `(qkv, heads, d, cos,
    /// sin, cu, scale)`.
    fn reference(
        (qkv, heads, d): (&[f32], usize, usize),
        (cos, sin): (&[f32], &[f32]),
        cu: &[usize],
        scale: f32,
    ) -> Vec<f64> {
        let n = *cu.last().unwrap();
        let (hd, half) = (heads * d, d / 2);
        let rot = |t: usize, x: &[f32]| -> Vec<f64> {
            let mut o = vec![0f64; d];
            for j in 0..half {
                let (c, s) = (cos[t * half + j] as f64, sin[t * half + j] as f64);
                o[j] = x[j] as f64 * c - x[j + half] as f64 * s;
                o[j + half] = x[j + half] as f64 * c + x[j] as f64 * s;
            }
            o
        };
        let mut out = vec![0f64; n * hd];
        for w in cu.windows(2) {
            for h in 0..heads {
                for i in w[0]..w[1] {
                    let qi = rot(i, &qkv[i * 3 * hd + h * d..][..d]);
                    let sc: Vec<f64> = (w[0]..w[1])
                        .map(|j| {
                            let kj = rot(j, &qkv[j * 3 * hd + hd + h * d..][..d]);
                            qi.iter().zip(&kj).map(|(a, b)| a * b).sum::<f64>() * scale as f64
                        })
                        .collect();
                    let m = sc.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = sc.iter().map(|s| (s - m).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for (jj, j) in (w[0]..w[1]).enumerate() {
                        for c in 0..d {
                            out[i * hd + h * d + c] +=
                                e[jj] / z * qkv[j * 3 * hd + 2 * hd + h * d + c] as f64;
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn segment_attention_matches_an_f64_reference() {
        // Segments of unequal length (one of several 64-row query blocks: 1100 keys), an
        // empty one, 3 heads.
        let (heads, d) = (3usize, 8usize);
        let cu = [0usize, 5, 5, 75, 90, 1190];
        let n = 1190;
        let qkv: Vec<f32> = (0..n * 3 * heads * d)
            .map(|i| (((i * 7919) % 1000) as f32 / 500.0 - 1.0) * 1.5)
            .collect();
        let ang: Vec<f32> = (0..n * d / 2).map(|i| (i % 17) as f32 * 0.37).collect();
        let cos: Vec<f32> = ang.iter().map(|a| a.cos()).collect();
        let sin: Vec<f32> = ang.iter().map(|a| a.sin()).collect();
        let scale = 1.0 / (d as f32).sqrt();
        let got = segment_attention(&qkv, n, heads, d, &cos, &sin, &cu, scale);
        let want = reference((&qkv, heads, d), (&cos, &sin), &cu, scale);
        let worst = got
            .iter()
            .zip(&want)
            .map(|(g, w)| (*g as f64 - w).abs())
            .fold(0f64, f64::max);
        assert!(worst < 2e-6, "max abs diff {worst}");
    }

    #[test]
    fn attend_rows_matches_an_f64_reference_with_a_causal_mask() {
        // Keys / values inside a cache (rows 0..t used), 2 batches, 2 heads, 70 query rows,
        // causal over t keys (t - 70 cached first): one query block for 75 keys, two (64 rows
        // each) for 1030.
        attend_rows_case(75, 90);
        attend_rows_case(1030, 1040);
    }

    fn attend_rows_case(t: usize, cap: usize) {
        let (b, heads, r, d) = (2usize, 2usize, 70usize, 8usize);
        let past = t - r;
        let val = |i: usize| (((i * 7919) % 1000) as f32 / 500.0 - 1.0) * 1.5;
        let q: Vec<f32> = (0..b * heads * r * d).map(val).collect();
        let kc: Vec<f32> = (0..b * heads * cap * d).map(|i| val(i + 17)).collect();
        let vc: Vec<f32> = (0..b * heads * cap * d).map(|i| val(i + 91)).collect();
        let mask: Vec<f32> = (0..b * r * t)
            .map(|i| {
                let (row, j) = ((i / t) % r, i % t);
                if j <= row + past {
                    0.0
                } else {
                    f32::NEG_INFINITY
                }
            })
            .collect();
        let rows = |data: &'static [f32]| Rows {
            data,
            off: 0,
            sb: heads * cap * d,
            sh: cap * d,
            sr: d,
        };
        let (kc, vc): (&'static [f32], &'static [f32]) = (kc.leak(), vc.leak());
        let scale = 0.35;
        let got = attend_rows(
            &q,
            (b, heads, r, d),
            rows(kc),
            rows(vc),
            t,
            Some(&mask),
            scale,
        );
        let mut worst = 0f64;
        for bh in 0..b * heads {
            let bi = bh / heads;
            for i in 0..r {
                let qi = &q[(bh * r + i) * d..][..d];
                let sc: Vec<f64> = (0..t)
                    .map(|j| {
                        let kj = &kc[bh * cap * d + j * d..][..d];
                        let dot: f64 = qi.iter().zip(kj).map(|(a, b)| *a as f64 * *b as f64).sum();
                        dot * scale as f64 + mask[(bi * r + i) * t + j] as f64
                    })
                    .collect();
                let m = sc.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = sc.iter().map(|s| (s - m).exp()).collect();
                let z: f64 = e.iter().sum();
                for c in 0..d {
                    let want: f64 = (0..t)
                        .map(|j| e[j] / z * vc[bh * cap * d + j * d + c] as f64)
                        .sum();
                    worst = worst.max((got[(bh * r + i) * d + c] as f64 - want).abs());
                }
            }
        }
        assert!(worst < 2e-6, "max abs diff {worst}");
    }
}
