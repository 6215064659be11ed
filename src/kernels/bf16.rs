//! bf16 weights computed in f32 (`--weights bf16`): the checkpoint's bf16 values held once,
//! as they are on disk, with f32 activations and f32 accumulation.
//!
//! Hugging Face ships Qwen2.5-VL in bf16. Held as f32 the weights take twice the memory and a
//! decode step (bound by the bytes it reads) twice the time; candle's own bf16 CPU ops are
//! 5-15x slower than its f32 ones (issue 16's measurements). Here a bf16 value widens to f32
//! exactly (its 16 bits become the high half of the f32), so:
//!
//! - few-row products ([`Bf16Matrix::forward`] up to [`super::cpu::MAX_CHUNKED_ROWS`] rows,
//!   decode steps) read each weight once for all rows, widen 8 values per AVX2 instruction pair
//!   and accumulate with FMA (a portable loop elsewhere); every row is computed in the same
//!   order whatever the batch, so a sequence's logits do not depend on its neighbours;
//! - many-row products (prefill, the vision tower) widen a band of weight rows into one reused
//!   ~4 MiB f32 buffer and multiply it with `gemm`: exactly the f32 gemm of the bf16-rounded
//!   weights, with the full f32 weight never resident; or, with the bf16 many-row path on
//!   ([`super::amx::enabled`], AMX or AVX512-BF16), bf16 products of the stored values, 32
//!   columns packed at a time, the activations rounded to bf16 ([`super::amx::matmul_rows_on`]).
//!
//! A bf16 checkpoint's matrices need not be copied at all: [`Bf16Matrix::mapped`] computes
//! from the memory-mapped safetensors bytes themselves (row-major `[out, in]` bf16 is exactly
//! this layout), so loading is a header parse and the weights are the page cache's pages.

use std::sync::Arc;

use half::bf16;
use rayon::prelude::*;

use super::SharedBytes;
use super::cpu::MAX_ROWS;
use super::q8::{HostMatrix, add_bias, untranspose};

/// A row-major `[n, k]` weight in bf16.
pub struct Bf16Matrix {
    n: usize,
    k: usize,
    store: Store,
}

/// Where the values live.
enum Store {
    Owned(Vec<bf16>),
    /// `n * k` little-endian bf16 values at byte `start` of `bytes` (2-byte aligned; checked
    /// at construction).
    Mapped {
        bytes: SharedBytes,
        start: usize,
    },
}

impl std::fmt::Debug for Bf16Matrix {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Bf16Matrix({} x {})", self.n, self.k)
    }
}

/// bf16 -> f32, exact.
#[inline]
fn widen(b: bf16) -> f32 {
    f32::from_bits((b.to_bits() as u32) << 16)
}

impl Bf16Matrix {
    /// Takes row-major bf16 values as they are (no rounding).
    pub fn from_bf16(data: Vec<bf16>, n: usize, k: usize) -> Self {
        assert_eq!(data.len(), n * k, "weight of {n} x {k}");
        Bf16Matrix {
            n,
            k,
            store: Store::Owned(data),
        }
    }

    /// The `n * k` bf16 values at byte `start` of `bytes`, used in place (no copy). `None`
    /// where they cannot be read as `bf16` there: out of range, an odd address (safetensors
    /// does not promise alignment), or a big-endian host.
    pub fn mapped(bytes: SharedBytes, start: usize, n: usize, k: usize) -> Option<Self> {
        super::shared_slice::<bf16>(&bytes, start, n.checked_mul(k)?, 2)?;
        Some(Bf16Matrix {
            n,
            k,
            store: Store::Mapped { bytes, start },
        })
    }

    /// Whether the values are read in place from shared bytes (a mapped checkpoint).
    pub fn is_mapped(&self) -> bool {
        matches!(self.store, Store::Mapped { .. })
    }

    /// The row-major values.
    fn data(&self) -> &[bf16] {
        match &self.store {
            Store::Owned(v) => v,
            Store::Mapped { bytes, start } => {
                super::shared_slice(bytes, *start, self.n * self.k, 2).expect("checked by mapped")
            }
        }
    }

    /// A copy of row-major bf16 values (in parallel).
    pub fn copy_of(src: &[bf16], n: usize, k: usize) -> Self {
        assert_eq!(src.len(), n * k, "weight of {n} x {k}");
        let data = super::par_filled(n * k, |start, out| {
            for (o, &v) in out.iter_mut().zip(&src[start..]) {
                o.write(v);
            }
        });
        Self::from_bf16(data, n, k)
    }

    /// The rows of `parts` (all `k` wide) stacked in order, as one matrix. Mapped parts that
    /// lie back to back in the same bytes stay in place (e.g. `gate_proj` then `up_proj`,
    /// which safetensors' sorted names put side by side); otherwise the rows are copied.
    pub fn concat(parts: Vec<Bf16Matrix>) -> Self {
        let k = parts.first().map_or(0, |p| p.k);
        assert!(parts.iter().all(|p| p.k == k), "parts of different widths");
        let n = parts.iter().map(|p| p.n).sum();
        if let Some(m) = Self::adjacent(&parts, n, k) {
            return m;
        }
        let mut data = Vec::with_capacity(n * k);
        for p in &parts {
            data.extend_from_slice(p.data());
        }
        Self::from_bf16(data, n, k)
    }

    /// `parts` as one mapped matrix, if each starts where the previous one ends in the same
    /// bytes.
    fn adjacent(parts: &[Bf16Matrix], n: usize, k: usize) -> Option<Self> {
        let Some(Store::Mapped { bytes, start }) = parts.first().map(|p| &p.store) else {
            return None;
        };
        let mut end = *start;
        for p in parts {
            match &p.store {
                Store::Mapped { bytes: b, start: s } if Arc::ptr_eq(b, bytes) && *s == end => {
                    end += 2 * p.n * p.k;
                }
                _ => return None,
            }
        }
        Self::mapped(bytes.clone(), *start, n, k)
    }

    /// Rounds a row-major f32 matrix to bf16 (round to nearest even).
    pub fn from_f32(w: &[f32], n: usize, k: usize) -> Self {
        assert_eq!(w.len(), n * k, "weight of {n} x {k}");
        let data = super::par_filled(n * k, |start, out| {
            for (o, &v) in out.iter_mut().zip(&w[start..]) {
                o.write(bf16::from_f32(v));
            }
        });
        Self::from_bf16(data, n, k)
    }

    /// `(n, k)`.
    pub fn dims(&self) -> (usize, usize) {
        (self.n, self.k)
    }

    /// Bytes held (and read once per decode step).
    pub fn bytes(&self) -> usize {
        2 * self.n * self.k
    }

    /// Writes rows `j0..j0 + out.len() / k` widened to f32 into `out` (row-major).
    pub fn dequantize_rows(&self, j0: usize, out: &mut [f32]) {
        let src = &self.data()[j0 * self.k..j0 * self.k + out.len()];
        for (o, &b) in out.iter_mut().zip(src) {
            *o = widen(b);
        }
    }

    /// `x [rows, k] W^T (+ bias)` -> `[rows, n]` ([`HostMatrix::forward`]): the mat-vec
    /// kernel for few rows, widened bands and gemm above.
    pub fn forward(&self, x: &[f32], rows: usize, bias: Option<&[f32]>) -> Vec<f32> {
        HostMatrix::forward(self, x, rows, bias)
    }

    /// The few-row product on the best kernel this CPU has.
    pub fn matvec(&self, x: &[f32], rows: usize, bias: Option<&[f32]>) -> Vec<f32> {
        self.matvec_with(x, rows, bias, true)
    }

    /// [`Self::matvec`] with the AVX2 kernel allowed or not (tests compare both).
    pub fn matvec_with(
        &self,
        x: &[f32],
        rows: usize,
        bias: Option<&[f32]>,
        simd: bool,
    ) -> Vec<f32> {
        let (n, k) = (self.n, self.k);
        assert_eq!(x.len(), rows * k, "activations of {rows} x {k}");
        assert!((1..=MAX_ROWS).contains(&rows), "{rows} rows");
        let mut out_t = vec![0f32; n * rows]; // [n, rows]
        // ~128 KiB of weights per task, in groups of 4 rows.
        let chunk = (65536 / k.max(1)).clamp(4, 4096) / 4 * 4;
        let simd = simd && avx2_available();
        let data = self.data();
        out_t
            .par_chunks_mut(chunk * rows)
            .enumerate()
            .for_each(|(ci, o)| {
                let j0 = ci * chunk;
                let m = o.len() / rows;
                let w = &data[j0 * k..(j0 + m) * k];
                if simd {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: AVX2 and FMA were detected at run time; `w` holds `m` rows of
                    // `k`, `x` `rows` rows of `k`, `o` `m * rows` outputs (checked above).
                    unsafe {
                        avx2::band(w, k, x, rows, o)
                    };
                } else {
                    scalar_band(w, k, x, rows, o);
                }
                if let Some(b) = bias {
                    add_bias(o, rows, j0, b);
                }
            });
        untranspose(out_t, rows, n)
    }
}

impl HostMatrix for Bf16Matrix {
    fn dims(&self) -> (usize, usize) {
        Bf16Matrix::dims(self)
    }
    fn bytes(&self) -> usize {
        Bf16Matrix::bytes(self)
    }
    fn dequantize_rows(&self, j0: usize, out: &mut [f32]) {
        Bf16Matrix::dequantize_rows(self, j0, out)
    }
    fn few_rows(&self, x: &[f32], rows: usize, bias: Option<&[f32]>) -> Vec<f32> {
        self.matvec(x, rows, bias)
    }
    /// With the bf16 many-row path on, its strips are packed from the stored (mapped) bits
    /// (no widening and rounding back, which the trait's default would do); otherwise the
    /// default (widened bands and f32 gemm).
    fn many_rows(&self, x: &[f32], rows: usize, bias: Option<&[f32]>) -> Vec<f32> {
        let on = super::amx::backend().filter(|_| super::amx::enabled());
        if let Some(y) = on.and_then(|be| {
            super::amx::matmul_rows_on(be, x, rows, self.data(), self.n, self.k, bias)
        }) {
            return y;
        }
        super::q8::banded_matmul(self.dims(), x, rows, bias, |j, out| {
            self.dequantize_rows(j, out)
        })
    }
}

/// Whether the AVX2 + FMA kernel runs on this CPU.
pub fn avx2_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `o[j * rows + r] = w[j] . x[r]` for the `o.len() / rows` weight rows of `w`: the portable
/// kernel (one sequential f32 sum per output).
fn scalar_band(w: &[bf16], k: usize, x: &[f32], rows: usize, o: &mut [f32]) {
    for (wr, oj) in w.chunks_exact(k).zip(o.chunks_exact_mut(rows)) {
        for (xr, ov) in x.chunks_exact(k).zip(oj.iter_mut()) {
            *ov = wr.iter().zip(xr).map(|(&a, &b)| widen(a) * b).sum();
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use half::bf16;
    use std::arch::x86_64::*;

    /// Eight bf16 at `p` widened to f32.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn load8(p: *const bf16) -> __m256 {
        // SAFETY (caller): 16 readable bytes at `p`; bf16 is a transparent u16.
        unsafe {
            let h = _mm_loadu_si128(p as *const __m128i);
            _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_cvtepu16_epi32(h), 16))
        }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn hsum(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
        _mm_cvtss_f32(s)
    }

    /// `J` weight rows at `w` (stride `k`) against `R` activation rows at `x` (stride `k`):
    /// `o[j * R + r]`. Each output is the same sum whatever `J` and `R`: 8 lanes over
    /// `k / 8 * 8` values in order, the lanes summed, then the tail.
    // Index loops over the const-sized accumulator grid: unrolled into registers.
    #[allow(clippy::needless_range_loop)]
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn block<const J: usize, const R: usize>(
        w: *const bf16,
        k: usize,
        x: *const f32,
        o: *mut f32,
    ) {
        // SAFETY (caller): `J` rows of `k` bf16 at `w`, `R` rows of `k` f32 at `x`, `J * R`
        // writable f32 at `o`.
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); R]; J];
            let k8 = k / 8 * 8;
            let mut kk = 0;
            while kk < k8 {
                let mut wv = [_mm256_setzero_ps(); J];
                for (j, v) in wv.iter_mut().enumerate() {
                    *v = load8(w.add(j * k + kk));
                }
                for r in 0..R {
                    let xv = _mm256_loadu_ps(x.add(r * k + kk));
                    for j in 0..J {
                        acc[j][r] = _mm256_fmadd_ps(wv[j], xv, acc[j][r]);
                    }
                }
                kk += 8;
            }
            for j in 0..J {
                for r in 0..R {
                    let mut s = hsum(acc[j][r]);
                    for t in k8..k {
                        s += super::widen(*w.add(j * k + t)) * *x.add(r * k + t);
                    }
                    *o.add(j * R + r) = s;
                }
            }
        }
    }

    /// All `o.len() / rows` weight rows of `w` in blocks of `J` (then single rows).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn rows_of<const J: usize, const R: usize>(
        w: &[bf16],
        k: usize,
        x: &[f32],
        o: &mut [f32],
    ) {
        let m = o.len() / R;
        let mut j = 0;
        // SAFETY: `w` holds `m` rows of `k`, `x` `R` rows of `k`, `o` `m * R` values (the
        // caller's asserts), and every block stays inside them.
        unsafe {
            while j + J <= m {
                block::<J, R>(
                    w.as_ptr().add(j * k),
                    k,
                    x.as_ptr(),
                    o.as_mut_ptr().add(j * R),
                );
                j += J;
            }
            while j < m {
                block::<1, R>(
                    w.as_ptr().add(j * k),
                    k,
                    x.as_ptr(),
                    o.as_mut_ptr().add(j * R),
                );
                j += 1;
            }
        }
    }

    /// `o[j * rows + r] = w[j] . x[r]`, at most 8 accumulators live per block.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn band(w: &[bf16], k: usize, x: &[f32], rows: usize, o: &mut [f32]) {
        assert!(w.len() * rows == o.len() * k && x.len() == rows * k);
        // SAFETY: sizes checked above; AVX2 + FMA by the caller.
        unsafe {
            match rows {
                1 => rows_of::<4, 1>(w, k, x, o),
                2 => rows_of::<4, 2>(w, k, x, o),
                3 => rows_of::<2, 3>(w, k, x, o),
                4 => rows_of::<2, 4>(w, k, x, o),
                5 => rows_of::<1, 5>(w, k, x, o),
                6 => rows_of::<1, 6>(w, k, x, o),
                7 => rows_of::<1, 7>(w, k, x, o),
                8 => rows_of::<1, 8>(w, k, x, o),
                _ => unreachable!("{rows} rows"),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(len: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s as f32 / u32::MAX as f32) * 2.0 - 1.0
            })
            .collect()
    }

    fn reference(w: &Bf16Matrix, x: &[f32], rows: usize, bias: Option<&[f32]>) -> Vec<f64> {
        let (n, k) = w.dims();
        let mut out = vec![0f64; rows * n];
        for r in 0..rows {
            for j in 0..n {
                let mut s = bias.map_or(0.0, |b| b[j] as f64);
                for t in 0..k {
                    s += widen(w.data()[j * k + t]) as f64 * x[r * k + t] as f64;
                }
                out[r * n + j] = s;
            }
        }
        out
    }

    fn max_rel(got: &[f32], want: &[f64]) -> f64 {
        let scale = want.iter().fold(1e-6f64, |a, &b| a.max(b.abs()));
        got.iter()
            .zip(want)
            .map(|(&g, &w)| (g as f64 - w).abs() / scale)
            .fold(0.0, f64::max)
    }

    #[test]
    fn rounding_is_to_nearest_and_widening_exact() {
        let w = Bf16Matrix::from_f32(&[1.0, -2.5, 1.0 + 1.0 / 256.0, 3.0e-3], 2, 2);
        let mut out = [0f32; 4];
        w.dequantize_rows(0, &mut out);
        assert_eq!(out[..2], [1.0, -2.5]);
        // 1 + 2^-8 is halfway between two bf16 values: ties to even (1.0).
        assert_eq!(out[2], 1.0);
        assert!((out[3] - 3.0e-3).abs() < 3.0e-3 / 128.0);
        assert_eq!(w.bytes(), 8);
    }

    #[test]
    fn every_path_matches_the_f64_product() {
        // k with a tail (not a multiple of 8), n with a remainder of the 4-row blocks.
        for &(n, k) in &[(37usize, 203usize), (64, 256), (5, 7)] {
            let w = Bf16Matrix::from_f32(&data(n * k, 1), n, k);
            let bias = data(n, 2);
            for rows in [1usize, 2, 3, 4, 5, 8, 9, 31, 33, 70] {
                let x = data(rows * k, 3 + rows as u32);
                let want = reference(&w, &x, rows, Some(&bias));
                let got = w.forward(&x, rows, Some(&bias));
                let e = max_rel(&got, &want);
                assert!(e < 1e-5, "{n}x{k}, {rows} rows: {e}");
                if rows <= MAX_ROWS {
                    let e = max_rel(&w.matvec_with(&x, rows, Some(&bias), false), &want);
                    assert!(e < 1e-5, "scalar {n}x{k}, {rows} rows: {e}");
                }
            }
        }
    }

    #[test]
    fn concat_stacks_rows() {
        let (a, b) = (data(3 * 10, 1), data(2 * 10, 2));
        let c = Bf16Matrix::concat(vec![
            Bf16Matrix::from_f32(&a, 3, 10),
            Bf16Matrix::from_f32(&b, 2, 10),
        ]);
        let whole = Bf16Matrix::from_f32(&[a, b].concat(), 5, 10);
        assert_eq!(c.dims(), (5, 10));
        assert_eq!(c.data(), whole.data());
    }

    /// `values` as little-endian bytes behind `pad` leading bytes.
    fn shared(values: &[bf16], pad: usize) -> SharedBytes {
        let mut b = vec![0u8; pad];
        for v in values {
            b.extend_from_slice(&v.to_le_bytes());
        }
        Arc::new(b)
    }

    #[test]
    fn a_mapped_matrix_computes_what_an_owned_one_does() {
        let (n, k) = (37, 203);
        let owned = Bf16Matrix::from_f32(&data(n * k, 11), n, k);
        let bytes = shared(owned.data(), 6);
        let m = Bf16Matrix::mapped(bytes.clone(), 6, n, k).expect("aligned");
        assert!(m.is_mapped() && !owned.is_mapped());
        assert_eq!(m.data(), owned.data());
        assert_eq!(m.bytes(), owned.bytes());
        for rows in [1usize, 3, 8, 40] {
            let x = data(rows * k, rows as u32);
            assert_eq!(m.forward(&x, rows, None), owned.forward(&x, rows, None));
        }
        // Out of range, or an odd byte offset (a Vec<u8>'s buffer is at least 2-aligned).
        assert!(Bf16Matrix::mapped(bytes.clone(), 8, n, k).is_none());
        assert!(Bf16Matrix::mapped(bytes, 5, n, k - 1).is_none());
    }

    #[test]
    fn adjacent_mapped_parts_stay_in_place_others_are_copied() {
        let (a, b) = (data(3 * 10, 1), data(2 * 10, 2));
        let whole = Bf16Matrix::from_f32(&[a.clone(), b.clone()].concat(), 5, 10);
        let bytes = shared(whole.data(), 0);
        let part = |start, n| Bf16Matrix::mapped(bytes.clone(), start, n, 10).unwrap();
        let c = Bf16Matrix::concat(vec![part(0, 3), part(60, 2)]);
        assert!(c.is_mapped());
        assert_eq!(c.data(), whole.data());
        // Out of order: copied, in the order asked for.
        let c = Bf16Matrix::concat(vec![part(60, 2), part(0, 3)]);
        assert!(!c.is_mapped());
        let swapped = Bf16Matrix::from_f32(&[b, a].concat(), 5, 10);
        assert_eq!(c.data(), swapped.data());
    }

    #[test]
    fn rows_do_not_depend_on_the_batch() {
        let (n, k) = (45, 300);
        let w = Bf16Matrix::from_f32(&data(n * k, 7), n, k);
        let x = data(8 * k, 8);
        let all = w.forward(&x, 8, None);
        for rows in 1..=8 {
            let part = w.forward(&x[..rows * k], rows, None);
            assert_eq!(part[..], all[..rows * n], "{rows} rows");
        }
    }
}
