//! Weight-only 4-bit quantization (`--weights int4`, blocks like GGUF's Q4_0) for the text
//! decoder's linears and LM head: half the bytes of int8 per decode step.
//!
//! A weight `[n, k]` becomes, per output row, blocks of [`QK`] = 32 input values that share one
//! f16 scale `d = m / -8`, `m` the block's value of largest magnitude (its sign kept, as Q4_0:
//! that value maps to exactly -8, so the 16 levels `-8..=7` are all used), each value
//! `clamp(round(w / d), -8, 7)`: 18 bytes per 32 values (0.5625 bytes per weight). The
//! rounding error is up to `d / 2` = `|m| / 16` per value (int8's is `|m| / 254`), so this
//! is a speed / memory option, not a parity one: the tests bound it, and `bevvlm eval` measures
//! what it costs a plan.
//!
//! Values sit in the chunk order of [`super::q8`] (64 values, two blocks, VNNI lane order), two
//! per byte: byte `i` of a chunk's 32 holds position `i` in its low nibble and position `32 + i`
//! in its high nibble, each `q + 8`. The few-row kernel quantizes the activations exactly as
//! int8 does ([`super::q8`]: int8 per 32 values) and unpacks a chunk into the two int8
//! registers the int8 AVX2 kernel reads (`and`, `shift`, `subtract 8`), then multiplies the
//! same way (`vpmaddubsw` on `|w|` and `x` with the sign of `w`: products <= 8 * 127, no
//! saturation). There is no AVX-512 variant: AVX-512 CPUs run the AVX2 kernel; elsewhere a
//! portable scalar loop over the same integers. Many-row products (prefill) run as int8's: int8
//! x int8 on AVX-512 VNNI ([`super::q8mm`], the values widened to int8 as the strips are
//! packed), else dequantized into the bf16 path or bands for `gemm`.

use half::f16;
use rayon::prelude::*;

use super::q8::{
    CHUNK, HostMatrix, QK, XAct, add_bias, block_of, orig, quantize_activations, untranspose,
};

/// Bytes per 64-value chunk.
const CHUNK_BYTES: usize = CHUNK / 2;

/// One 64-value chunk of a weight row, two values per byte (see the module docs), aligned for
/// one 256-bit load.
#[repr(C, align(32))]
#[derive(Clone, Copy)]
pub(crate) struct Q4Chunk([u8; CHUNK_BYTES]);

/// Quantizes one block (see the module docs): returns the f16 scale and writes the values in
/// `-8..=7`. NaN is skipped by the maximum and becomes 0.
fn quantize_block(v: &[f32], q: &mut [i8; QK]) -> f16 {
    let (mut amax, mut m) = (0f32, 0f32);
    for &x in v {
        if x.abs() > amax {
            amax = x.abs();
            m = x;
        }
    }
    let d = f16::from_f32(m / -8.0);
    let df = d.to_f32();
    let id = if df != 0.0 { 1.0 / df } else { 0.0 };
    for (i, qv) in q.iter_mut().enumerate() {
        let x = v.get(i).copied().unwrap_or(0.0);
        // `as` maps NaN to 0; the clamp keeps the one level past +7 in range.
        *qv = (x * id).round().clamp(-8.0, 7.0) as i8;
    }
    d
}

/// A `[n, k]` weight in 4-bit blocks (see the module docs), `k` zero-padded to 64.
pub struct Q4Matrix {
    n: usize,
    k: usize,
    /// `k` rounded up to [`CHUNK`].
    kp: usize,
    /// `[n][kp / 64]` packed chunks (32-byte aligned) and `[n][kp / 32]` scales (bits of f16).
    store: super::BlockStore<Q4Chunk>,
}

impl std::fmt::Debug for Q4Matrix {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Q4Matrix({} x {}, {} bytes)",
            self.n,
            self.k,
            self.bytes()
        )
    }
}

impl Q4Matrix {
    /// Quantizes a row-major `[n, k]` f32 matrix.
    pub fn quantize(w: &[f32], n: usize, k: usize) -> Self {
        assert_eq!(w.len(), n * k, "weight of {n} x {k}");
        Self::quantize_rows(n, k, |j, row| row.copy_from_slice(&w[j * k..(j + 1) * k]))
    }

    /// Quantizes an `[n, k]` matrix whose row `j` `row(j, out)` writes as f32 (e.g. widened
    /// from bf16), rows in parallel.
    pub fn quantize_rows(n: usize, k: usize, row: impl Fn(usize, &mut [f32]) + Sync) -> Self {
        let kp = k.div_ceil(CHUNK) * CHUNK;
        let (nc, nb) = (kp / CHUNK, kp / QK);
        let mut qs = vec![Q4Chunk([0; CHUNK_BYTES]); n * nc];
        let mut scales = vec![0u16; n * nb];
        qs.par_chunks_mut(nc)
            .zip(scales.par_chunks_mut(nb))
            .enumerate()
            .for_each_init(
                || vec![0f32; k],
                |buf, (j, (qrow, srow))| {
                    row(j, buf);
                    for (c, qc) in qrow.iter_mut().enumerate() {
                        let mut blocks = [[0i8; QK]; 2];
                        for (h, blk) in blocks.iter_mut().enumerate() {
                            let b0 = (c * CHUNK + h * QK).min(k);
                            let b1 = (b0 + QK).min(k);
                            srow[c * 2 + h] = quantize_block(&buf[b0..b1], blk).to_bits();
                        }
                        let at = |p: usize| {
                            let o = orig(p);
                            (blocks[o / QK][o % QK] + 8) as u8
                        };
                        for (i, b) in qc.0.iter_mut().enumerate() {
                            *b = at(i) | (at(i + CHUNK_BYTES) << 4);
                        }
                    }
                },
            );
        Self::owned(n, k, qs, scales)
    }

    fn owned(n: usize, k: usize, qs: Vec<Q4Chunk>, scales: Vec<u16>) -> Self {
        let kp = k.div_ceil(CHUNK) * CHUNK;
        assert_eq!((qs.len(), scales.len()), (n * kp / CHUNK, n * kp / QK));
        Q4Matrix {
            n,
            k,
            kp,
            store: super::BlockStore::Owned { qs, scales },
        }
    }

    /// A `[n, k]` matrix whose blocks ([`Self::raw_parts`]' layout) are at byte offsets `qs`
    /// and `scales` of `bytes`, used in place. `None` if they do not fit or are not aligned
    /// (32 bytes for the packed chunks, 2 for the scales).
    pub fn mapped(
        bytes: super::SharedBytes,
        qs: usize,
        scales: usize,
        n: usize,
        k: usize,
    ) -> Option<Self> {
        let kp = k.div_ceil(CHUNK) * CHUNK;
        let store =
            super::BlockStore::mapped(bytes, qs, scales, n.checked_mul(kp)? / CHUNK, n * kp / QK)?;
        Some(Q4Matrix { n, k, kp, store })
    }

    /// Whether the blocks are read in place from shared bytes (a mapped int4 file).
    pub fn is_mapped(&self) -> bool {
        self.store.is_mapped()
    }

    /// The packed chunks (`[n][kp / 64]`).
    fn chunks(&self) -> &[Q4Chunk] {
        self.store.chunks(self.n * self.kp / CHUNK)
    }

    /// The scales (`[n][kp / 32]`, bits of f16).
    fn scales(&self) -> &[u16] {
        self.store.scales(self.n * self.kp / QK)
    }

    /// The blocks as they are held (and saved): the packed values `[n][kp / 2]` (two per
    /// byte, the module docs' chunk order) and the f16 scale bits `[n][kp / 32]`.
    pub fn raw_parts(&self) -> (&[u8], &[u16]) {
        let qs = self.chunks();
        // SAFETY: `Q4Chunk` is `repr(C)` over `[u8; 32]` (size 32, no padding), so its slice
        // is `32 len` initialised bytes at the same address, borrowed for the same lifetime.
        let b =
            unsafe { std::slice::from_raw_parts(qs.as_ptr() as *const u8, qs.len() * CHUNK_BYTES) };
        (b, self.scales())
    }

    /// The rows of `parts` (all `k` wide) stacked in order, as one matrix: the same blocks as
    /// quantizing the stacked f32 rows (each row is quantized on its own).
    pub fn concat(parts: Vec<Q4Matrix>) -> Self {
        let (k, kp) = parts.first().map_or((0, 0), |p| (p.k, p.kp));
        assert!(parts.iter().all(|p| p.k == k), "parts of different widths");
        let n = parts.iter().map(|p| p.n).sum();
        let mut qs = Vec::with_capacity(n * kp / CHUNK);
        let mut scales = Vec::with_capacity(n * kp / QK);
        for p in &parts {
            qs.extend_from_slice(p.chunks());
            scales.extend_from_slice(p.scales());
        }
        Self::owned(n, k, qs, scales)
    }

    /// `(n, k)`.
    pub fn dims(&self) -> (usize, usize) {
        (self.n, self.k)
    }

    /// Bytes held (and read once per decode step): packed values and f16 scales.
    pub fn bytes(&self) -> usize {
        self.n * self.kp / 2 + 2 * (self.n * self.kp / QK)
    }

    /// A chunk unpacked to int8 values in chunk order.
    #[inline]
    fn unpack(chunk: &Q4Chunk) -> [i8; CHUNK] {
        let b = &chunk.0;
        let mut q = [0i8; CHUNK];
        for i in 0..CHUNK_BYTES {
            q[i] = (b[i] & 0x0f) as i8 - 8;
            q[i + CHUNK_BYTES] = (b[i] >> 4) as i8 - 8;
        }
        q
    }

    /// Writes rows `j0..j0 + out.len() / k` dequantized into `out` (row-major, `k` wide).
    pub fn dequantize_rows(&self, j0: usize, out: &mut [f32]) {
        let (k, nb, nc) = (self.k, self.kp / QK, self.kp / CHUNK);
        let (chunks, scales) = (self.chunks(), self.scales());
        for (jj, orow) in out.chunks_exact_mut(k).enumerate() {
            let j = j0 + jj;
            let srow = &scales[j * nb..(j + 1) * nb];
            for c in 0..nc {
                let qc = Self::unpack(&chunks[j * nc + c]);
                let d = [
                    f16::from_bits(srow[2 * c]).to_f32(),
                    f16::from_bits(srow[2 * c + 1]).to_f32(),
                ];
                if (c + 1) * CHUNK <= k {
                    // A whole chunk: lane `l` (4 values) goes to block `l % 2`.
                    let dst = &mut orow[c * CHUNK..(c + 1) * CHUNK];
                    for (l, q4) in qc.chunks_exact(4).enumerate() {
                        let (h, at) = (l % 2, (l % 2) * QK + (l / 2) * 4);
                        for (o, &q) in dst[at..at + 4].iter_mut().zip(q4) {
                            *o = q as f32 * d[h];
                        }
                    }
                    continue;
                }
                for (p, &q) in qc.iter().enumerate() {
                    let o = c * CHUNK + orig(p);
                    if o < k {
                        orow[o] = q as f32 * d[block_of(p)];
                    }
                }
            }
        }
    }

    /// Row `j` dequantized (e.g. a token embedding).
    pub fn row(&self, j: usize) -> Vec<f32> {
        let mut v = vec![0f32; self.k];
        self.dequantize_rows(j, &mut v);
        v
    }

    /// `x [rows, k] W^T (+ bias)` -> `[rows, n]` ([`HostMatrix::forward`]).
    pub fn forward(&self, x: &[f32], rows: usize, bias: Option<&[f32]>) -> Vec<f32> {
        HostMatrix::forward(self, x, rows, bias)
    }

    /// The few-row product (up to [`super::cpu::MAX_ROWS`] rows) on the AVX2 kernel where the
    /// CPU has it (`simd`), else the scalar one (tests compare both).
    pub fn matvec_with(
        &self,
        x: &[f32],
        rows: usize,
        bias: Option<&[f32]>,
        simd: bool,
    ) -> Vec<f32> {
        assert_eq!(x.len(), rows * self.k, "activations of {rows} x {}", self.k);
        assert!((1..=super::cpu::MAX_ROWS).contains(&rows), "{rows} rows");
        let xb = quantize_activations(x, rows, self.k, self.kp);
        let (n, nc, nb) = (self.n, self.kp / CHUNK, self.kp / QK);
        let (chunks, scales) = (self.chunks(), self.scales());
        let mut out_t = vec![0f32; n * rows]; // [n, rows]
        // ~64 KiB of weights per task.
        let chunk = (65536 / (self.kp / 2).max(1)).clamp(4, 4096);
        out_t
            .par_chunks_mut(chunk * rows)
            .enumerate()
            .for_each(|(ci, o)| {
                let j0 = ci * chunk;
                let m = o.len() / rows;
                let w = &chunks[j0 * nc..(j0 + m) * nc];
                let s = &scales[j0 * nb..(j0 + m) * nb];
                if !(simd && avx2_rows(&xb, nc, rows, w, s, o)) {
                    scalar_rows(&xb, nc, rows, w, s, o);
                }
                if let Some(b) = bias {
                    add_bias(o, rows, j0, b);
                }
            });
        untranspose(out_t, rows, n)
    }
}

impl HostMatrix for Q4Matrix {
    fn dims(&self) -> (usize, usize) {
        Q4Matrix::dims(self)
    }
    fn bytes(&self) -> usize {
        Q4Matrix::bytes(self)
    }
    fn dequantize_rows(&self, j0: usize, out: &mut [f32]) {
        Q4Matrix::dequantize_rows(self, j0, out)
    }
    fn few_rows(&self, x: &[f32], rows: usize, bias: Option<&[f32]>) -> Vec<f32> {
        self.matvec_with(x, rows, bias, true)
    }
    fn int_blocks(&self) -> Option<&dyn super::q8mm::IntBlocks> {
        Some(self)
    }
}

impl super::q8mm::IntBlocks for Q4Matrix {
    fn dims(&self) -> (usize, usize) {
        Q4Matrix::dims(self)
    }
    fn padded_k(&self) -> usize {
        self.kp
    }
    fn scale_bits(&self) -> &[u16] {
        self.scales()
    }
    fn chunk_i8(&self, j: usize, ch: usize, out: &mut [i8; 64]) {
        *out = Self::unpack(&self.chunks()[j * (self.kp / CHUNK) + ch]);
    }
}

/// Portable kernel: `o[j * rows + r] = sum_blocks d_w d_x (w_q . x_q)` for every weight row
/// `j` of `w` (`nc` chunks each, scales `s`), exact integer block dots.
fn scalar_rows(xb: &XAct, nc: usize, rows: usize, w: &[Q4Chunk], s: &[u16], o: &mut [f32]) {
    for (j, oj) in o.chunks_mut(rows).enumerate() {
        for (r, out) in oj.iter_mut().enumerate() {
            let mut acc = 0f32;
            for c in 0..nc {
                let (xq, xm) = (&xb.q[c * rows + r].0, &xb.m[c * rows + r]);
                let b = &w[j * nc + c].0;
                let mut isum = [0i32; 2];
                for p in 0..CHUNK {
                    let q = if p < CHUNK_BYTES {
                        (b[p] & 0x0f) as i32 - 8
                    } else {
                        (b[p - CHUNK_BYTES] >> 4) as i32 - 8
                    };
                    isum[block_of(p)] += q * xq[p] as i32;
                }
                for (h, &is) in isum.iter().enumerate() {
                    let dw = f16::from_bits(s[j * 2 * nc + 2 * c + h]).to_f32();
                    acc += dw * xm.s[h] * is as f32;
                }
            }
            *out = acc;
        }
    }
}

/// [`scalar_rows`] on the AVX2 kernel; `false` when it does not apply.
fn avx2_rows(xb: &XAct, nc: usize, rows: usize, w: &[Q4Chunk], s: &[u16], o: &mut [f32]) -> bool {
    #[cfg(target_arch = "x86_64")]
    if super::q8::avx2_available() && (1..=8).contains(&rows) {
        let m = o.len() / rows;
        assert!(xb.q.len() >= nc * rows && xb.m.len() >= nc * rows);
        assert!(w.len() >= m * nc && s.len() >= m * 2 * nc);
        let (xq, xm) = (xb.q.as_ptr(), xb.m.as_ptr());
        for j in 0..m {
            let (pw, ps) = (w[j * nc..].as_ptr() as *const u8, s[j * 2 * nc..].as_ptr());
            let oj = &mut o[j * rows..(j + 1) * rows];
            macro_rules! go {
                ($r:literal) => {{
                    // SAFETY: the features are present; the asserts above bound every read:
                    // `nc` chunks of `rows` activation blocks, `nc` 32-byte aligned chunks and
                    // `2 nc` scales of weight row `j < m`.
                    let a = unsafe { avx2::rows::<$r>(xq, xm, nc, pw, ps) };
                    oj.copy_from_slice(&a);
                }};
            }
            match rows {
                1 => go!(1),
                2 => go!(2),
                3 => go!(3),
                4 => go!(4),
                5 => go!(5),
                6 => go!(6),
                7 => go!(7),
                _ => go!(8),
            }
        }
        return true;
    }
    let _ = (xb, nc, rows, w, s, o);
    false
}

/// The AVX2 kernel: one weight row against `R` activation rows.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::super::q8::{Q64, XMeta};
    use std::arch::x86_64::*;

    /// Block-scaled dots of one 4-bit weight row with `R` int8 activation rows over `nc`
    /// chunks.
    ///
    /// # Safety
    /// AVX2, FMA and F16C; `xq` and `xm` have `nc * R` blocks, `pw` `32 nc` bytes (32-byte
    /// aligned) and `ps` `2 nc` scales.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn rows<const R: usize>(
        xq: *const Q64,
        xm: *const XMeta,
        nc: usize,
        pw: *const u8,
        ps: *const u16,
    ) -> [f32; R] {
        let mut acc = [_mm256_setzero_ps(); R];
        let ones = _mm256_set1_epi16(1);
        let low = _mm256_set1_epi8(0x0f);
        let eight = _mm256_set1_epi8(8);
        // SAFETY: chunk `c` reads bytes `32 c .. 32 c + 32` of the weight row, scales `2 c`,
        // `2 c + 1` and blocks `c R ..` of `xq` / `xm`, all in bounds by the contract.
        unsafe {
            for c in 0..nc {
                let b = _mm256_load_si256(pw.add(c * 32) as *const __m256i);
                // Positions 0..32 (low nibbles) and 32..64 (high nibbles), as int8.
                let w0 = _mm256_sub_epi8(_mm256_and_si256(b, low), eight);
                let w1 = _mm256_sub_epi8(_mm256_and_si256(_mm256_srli_epi16::<4>(b), low), eight);
                let a0 = _mm256_sign_epi8(w0, w0);
                let a1 = _mm256_sign_epi8(w1, w1);
                let sw = _mm256_cvtph_ps(_mm_set1_epi32(
                    (ps.add(2 * c) as *const i32).read_unaligned(),
                ));
                let (q0, m0) = (xq.add(c * R), xm.add(c * R));
                for (r, a) in acc.iter_mut().enumerate() {
                    let xp = (*q0.add(r)).0.as_ptr();
                    let x0 = _mm256_load_si256(xp as *const __m256i);
                    let x1 = _mm256_load_si256(xp.add(32) as *const __m256i);
                    let p0 = _mm256_maddubs_epi16(a0, _mm256_sign_epi8(x0, w0));
                    let p1 = _mm256_maddubs_epi16(a1, _mm256_sign_epi8(x1, w1));
                    let d =
                        _mm256_add_epi32(_mm256_madd_epi16(p0, ones), _mm256_madd_epi16(p1, ones));
                    let sx = _mm256_castpd_ps(_mm256_set1_pd(
                        ((*m0.add(r)).s.as_ptr() as *const f64).read(),
                    ));
                    *a = _mm256_fmadd_ps(_mm256_cvtepi32_ps(d), _mm256_mul_ps(sw, sx), *a);
                }
            }
            let mut out = [0f32; R];
            for (o, a) in out.iter_mut().zip(acc) {
                let h = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps::<1>(a));
                let h = _mm_add_ps(h, _mm_movehl_ps(h, h));
                let h = _mm_add_ss(h, _mm_shuffle_ps::<1>(h, h));
                *o = _mm_cvtss_f32(h);
            }
            out
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use super::super::q8::tests::{f32_ref, rand_vec};

    #[test]
    fn dequantize_is_within_half_a_step_and_the_extreme_is_exact() {
        for k in [32, 64, 100, 576] {
            let n = 5;
            let w = rand_vec(n * k, k as u64, 0.3);
            let q = Q4Matrix::quantize(&w, n, k);
            let mut d = vec![0f32; n * k];
            q.dequantize_rows(0, &mut d);
            assert_eq!(q.row(2), d[2 * k..3 * k].to_vec());
            for j in 0..n {
                for b0 in (0..k).step_by(QK) {
                    let blk = &w[j * k + b0..j * k + (b0 + QK).min(k)];
                    let amax = blk.iter().fold(0f32, |a, v| a.max(v.abs()));
                    let step = amax / 8.0;
                    let m = blk
                        .iter()
                        .copied()
                        .fold(0f32, |a, v| if v.abs() > a.abs() { v } else { a });
                    for (i, &v) in blk.iter().enumerate() {
                        let got = d[j * k + b0 + i];
                        // Half a step, a whole one where a value past +7.5 steps was clamped
                        // to +7; the f16 scale is within 2^-11 of the step.
                        let df = f16::from_f32(m / -8.0).to_f32();
                        let steps = if df != 0.0 { v / df } else { 0.0 };
                        let tol =
                            if steps > 7.49 { 1.0 } else { 0.5 } * step * (1.0 + 1.0 / 1024.0);
                        assert!(
                            (got - v).abs() <= tol + 1e-7,
                            "{k}: {v} -> {got} (step {step})"
                        );
                    }
                    // The largest magnitude maps to exactly -8 steps of the f16 scale.
                    let at = blk.iter().position(|&v| v == m).unwrap();
                    let dq = f16::from_f32(m / -8.0).to_f32();
                    assert_eq!(d[j * k + b0 + at], -8.0 * dq);
                }
            }
        }
        // NaN and zero blocks quantize to zeros, not NaN.
        let mut w = vec![0f32; 64];
        w[3] = f32::NAN;
        let q = Q4Matrix::quantize(&w, 1, 64);
        assert!(q.row(0).iter().all(|v| *v == 0.0));
    }

    #[test]
    fn simd_kernel_matches_the_scalar_kernel() {
        if !super::super::q8::avx2_available() {
            eprintln!("no AVX2 here: only the scalar kernel runs");
        }
        for (rows, k, n) in [
            (1, 64, 3),
            (1, 1024, 77),
            (3, 96, 9),
            (8, 520, 33),
            (5, 2816, 20),
        ]
        .into_iter()
        .chain((1..=8).map(|r| (r, 320, 7)))
        {
            let w = rand_vec(n * k, 7 + rows as u64, 0.05);
            let x = rand_vec(rows * k, 11 + k as u64, 2.0);
            let b = rand_vec(n, 3, 1.0);
            let q = Q4Matrix::quantize(&w, n, k);
            let fast = q.matvec_with(&x, rows, Some(&b), true);
            let slow = q.matvec_with(&x, rows, Some(&b), false);
            for (a, s) in fast.iter().zip(&slow) {
                // Same integers, same scales; only the f32 summation order differs.
                assert!(
                    (a - s).abs() <= 1e-5 * (1.0 + s.abs()),
                    "{rows}x{k}x{n}: {a} vs {s}"
                );
            }
        }
    }

    /// A sequence's decode logits do not depend on its batch.
    #[test]
    fn rows_do_not_depend_on_the_batch() {
        let (n, k) = (37, 576);
        let q = Q4Matrix::quantize(&rand_vec(n * k, 21, 0.05), n, k);
        let x = rand_vec(8 * k, 22, 1.0);
        for simd in [false, true] {
            let all = q.matvec_with(&x, 8, None, simd);
            for rows in 1..=8 {
                let some = q.matvec_with(&x[..rows * k], rows, None, simd);
                assert_eq!(some, all[..rows * n].to_vec(), "{rows} rows, simd {simd}");
            }
        }
    }

    #[test]
    fn products_match_f32_within_the_quantization_error() {
        for (rows, k, n) in [(1, 1024, 64), (4, 300, 50), (8, 2048, 16), (40, 256, 70)] {
            let w = rand_vec(n * k, 5, 0.05);
            let x = rand_vec(rows * k, 9, 1.0);
            let want = f32_ref(&x, &w, None, rows, k, n);
            let q = Q4Matrix::quantize(&w, n, k);
            let got = q.forward(&x, rows, None);
            // Typical |x . w| = sqrt(k) |x|rms |w|rms ~ sqrt(k) * 0.05 / 3 for these uniform
            // values. A 4-bit value's rounding error is uniform within half a step (amax / 16):
            // rms amax / 27.7 against the values' rms amax / 1.73, so the product's error has
            // an rms of ~6 % of that size (random signs); the maximum over up to 560 outputs
            // is ~3.3 sigma: allow 30 %.
            let scale = (k as f32).sqrt() * 0.05 / 3.0;
            let err = want
                .iter()
                .zip(&got)
                .fold(0f32, |a, (p, q)| a.max((p - q).abs()));
            assert!(err <= 0.3 * scale, "{rows}x{k}x{n}: {err} (scale {scale})");
            // And it is a real 4-bit error: several times int8's.
            let q8 = super::super::q8::Q8Matrix::quantize(&w, n, k).forward(&x, rows, None);
            let e8 = want
                .iter()
                .zip(&q8)
                .fold(0f32, |a, (p, q)| a.max((p - q).abs()));
            assert!(err > 2.0 * e8, "{rows}x{k}x{n}: int4 {err} vs int8 {e8}");
        }
    }

    #[test]
    fn concat_is_quantizing_the_stacked_rows() {
        let k = 200;
        let (a, b) = (rand_vec(3 * k, 1, 0.1), rand_vec(5 * k, 2, 0.1));
        let joined = Q4Matrix::concat(vec![
            Q4Matrix::quantize(&a, 3, k),
            Q4Matrix::quantize(&b, 5, k),
        ]);
        let whole = Q4Matrix::quantize(&[a, b].concat(), 8, k);
        assert_eq!(joined.dims(), (8, k));
        for j in 0..8 {
            assert_eq!(joined.row(j), whole.row(j));
        }
        assert_eq!(joined.bytes(), 8 * 256 / 2 + 2 * 8 * 256 / 32);
    }
}
