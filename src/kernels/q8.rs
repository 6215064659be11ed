//! Weight-only int8 quantization (the layout of GGUF's Q8_0) for the text decoder's linears and
//! LM head, and the few-row mat-vec that reads it (`--weights int8`).
//!
//! A weight `[n, k]` becomes, per output row, blocks of [`QK`] = 32 input values that share one
//! f16 scale `d = max |w| / 127`, each value `round(w / d)` in `-127..=127`: 34 bytes per 32
//! values (1.0625 bytes per weight instead of 4). Decode steps read every weight once per token,
//! so they run at about a quarter of the f32 bytes.
//!
//! Few-row products ([`Q8Matrix::matvec`], up to [`super::cpu::MAX_ROWS`] rows) quantize the
//! activations the same way (per row, per 32 values, f32 scale, as llama.cpp's Q8_0 x Q8_0 dot)
//! and take exact int8 x int8 -> int32 block dots: on AVX-512 VNNI `vpdpbusd` (64 products per
//! instruction; the weight is offset to unsigned by `+128` and the offset's contribution,
//! `128 * sum(x_q)`, is folded into the accumulator's initial value); on AVX2 (e.g. AMD Zen
//! 2/3, no AVX-512) `vpmaddubsw` + `vpmaddwd` on `|w|` and `x` carrying the sign of `w` (as
//! llama.cpp's AVX2 Q8_0 dot: products of magnitudes <= 127, so the 16-bit pair sums cannot
//! saturate); elsewhere a portable scalar loop over the same integers. Each block dot is scaled
//! by `d_w * d_x` in f32. Many-row products (prefill, [`HostMatrix::many_rows`]) take the same
//! int8 x int8 block dots on AVX-512 VNNI ([`super::q8mm`], [`Int8Prefill::Int8`], [`many_rows_on`]); otherwise
//! (or with [`Int8Prefill::Dequant`]) they dequantize the weight a strip at a time into the bf16
//! path, or a band at a time into an f32 buffer for `gemm`; no full copy of the weight in
//! another format is ever resident.
//!
//! Inside every 64-value chunk (two blocks) values are stored in the order the VNNI kernel
//! wants: its 32-bit lane `L` (four consecutive bytes) holds values `4 (L / 2) .. + 4` of block
//! `L % 2`, so even lanes sum block 0, odd lanes block 1, and the two scales of a chunk
//! broadcast as one 32-bit pair. Activations are packed in the same order; dequantization
//! undoes it.

use std::sync::atomic::{AtomicBool, Ordering};

use half::f16;
use rayon::prelude::*;

/// Values per scale.
pub const QK: usize = 32;
/// Values per kernel step: two blocks, one 512-bit register of int8.
pub(super) const CHUNK: usize = 64;

/// Position in the original row of the value stored at `p` of a 64-value chunk.
#[inline]
pub(super) const fn orig(p: usize) -> usize {
    let lane = p / 4;
    (lane % 2) * QK + (lane / 2) * 4 + p % 4
}

/// Block (0 or 1) of the value stored at `p` of a chunk.
#[inline]
pub(super) const fn block_of(p: usize) -> usize {
    (p / 4) % 2
}

/// Quantizes one block: returns the f16 scale and writes `round(v / d)` (halves away from
/// zero, as `f32::round`). Written so the compiler vectorizes it (a fixed 32-value block,
/// eight running maxima, rounding by truncation and a compare instead of a `roundf` call per
/// value): it is most of an int8 load's time. Same bits as the plain form (tested).
#[inline]
fn quantize_block(v: &[f32], q: &mut [i8; QK]) -> f16 {
    let mut x = [0f32; QK];
    x[..v.len()].copy_from_slice(v);
    let mut m = [0f32; 8];
    for c in x.chunks_exact(8) {
        for (mi, &xi) in m.iter_mut().zip(c) {
            let a = xi.abs();
            // NaN compares false and is skipped, as `f32::max` skips it.
            *mi = if a > *mi { a } else { *mi };
        }
    }
    let amax = m.iter().fold(0f32, |a, &b| if b > a { b } else { a });
    let d = f16::from_f32(amax / 127.0);
    let df = d.to_f32();
    let id = if df > 0.0 { 1.0 / df } else { 0.0 };
    for (qv, &xv) in q.iter_mut().zip(&x) {
        // Clamped first (NaN stays NaN and becomes 0 below), so the integer part fits.
        let y = (xv * id).clamp(-127.0, 127.0);
        let t = y as i32;
        let f = y - t as f32; // exact: |y| < 2^23
        *qv = (t + (f >= 0.5) as i32 - (f <= -0.5) as i32) as i8;
    }
    d
}

/// A `[n, k]` weight in Q8 blocks (see the module docs), `k` zero-padded to 64.
pub struct Q8Matrix {
    n: usize,
    k: usize,
    /// `k` rounded up to [`CHUNK`].
    kp: usize,
    /// `[n][kp / 64]` chunks of int8 (cache-line aligned), in the chunk order of the module
    /// docs, and `[n][kp / 32]` scales (bits of f16).
    store: super::BlockStore<Q64>,
}

impl std::fmt::Debug for Q8Matrix {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Q8Matrix({} x {}, {} bytes)",
            self.n,
            self.k,
            self.bytes()
        )
    }
}

impl Q8Matrix {
    /// Quantizes a row-major `[n, k]` f32 matrix.
    pub fn quantize(w: &[f32], n: usize, k: usize) -> Self {
        assert_eq!(w.len(), n * k, "weight of {n} x {k}");
        Self::quantize_rows(n, k, |j, row| row.copy_from_slice(&w[j * k..(j + 1) * k]))
    }

    /// Quantizes an `[n, k]` matrix whose row `j` `row(j, out)` writes as f32 (e.g. widened
    /// from bf16), rows in parallel.
    pub fn quantize_rows(n: usize, k: usize, row: impl Fn(usize, &mut [f32]) + Sync) -> Self {
        let kp = k.div_ceil(CHUNK) * CHUNK;
        let nb = kp / QK;
        let mut qs = vec![Q64([0; CHUNK]); n * kp / CHUNK];
        let mut scales = vec![0u16; n * nb];
        qs.par_chunks_mut(kp / CHUNK)
            .zip(scales.par_chunks_mut(nb))
            .enumerate()
            .for_each_init(
                || vec![0f32; k],
                |buf, (j, (qrow, srow))| {
                    row(j, buf);
                    let row = &buf[..];
                    let mut q = [0i8; QK];
                    for (c, qc) in qrow.iter_mut().enumerate() {
                        let mut blocks = [[0i8; QK]; 2];
                        for (h, blk) in blocks.iter_mut().enumerate() {
                            let b0 = (c * CHUNK + h * QK).min(k);
                            let b1 = (b0 + QK).min(k);
                            srow[c * 2 + h] = quantize_block(&row[b0..b1], &mut q).to_bits();
                            *blk = q;
                        }
                        for (p, v) in qc.0.iter_mut().enumerate() {
                            let o = orig(p);
                            *v = blocks[o / QK][o % QK];
                        }
                    }
                },
            );
        Self::owned(n, k, qs, scales)
    }

    fn owned(n: usize, k: usize, qs: Vec<Q64>, scales: Vec<u16>) -> Self {
        let kp = k.div_ceil(CHUNK) * CHUNK;
        assert_eq!((qs.len(), scales.len()), (n * kp / CHUNK, n * kp / QK));
        Q8Matrix {
            n,
            k,
            kp,
            store: super::BlockStore::Owned { qs, scales },
        }
    }

    /// A `[n, k]` matrix whose blocks ([`Self::raw_parts`]' layout) are at byte offsets `qs`
    /// and `scales` of `bytes`, used in place. `None` if they do not fit or are not aligned
    /// (64 bytes for the int8 chunks, 2 for the scales).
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
        Some(Q8Matrix { n, k, kp, store })
    }

    /// Whether the blocks are read in place from shared bytes (a mapped int8 file).
    pub fn is_mapped(&self) -> bool {
        self.store.is_mapped()
    }

    /// The int8 chunks (`[n][kp / 64]`, the module docs' order).
    fn chunks(&self) -> &[Q64] {
        self.store.chunks(self.n * self.kp / CHUNK)
    }

    /// The scales (`[n][kp / 32]`, bits of f16).
    fn scales(&self) -> &[u16] {
        self.store.scales(self.n * self.kp / QK)
    }

    /// The blocks as they are held (and saved): the int8 values `[n][kp]` (`kp` = `k`
    /// rounded up to 64, in the module docs' chunk order) and the f16 scale bits
    /// `[n][kp / 32]`.
    pub fn raw_parts(&self) -> (&[i8], &[u16]) {
        (self.int8(), self.scales())
    }

    /// The rows of `parts` (all `k` wide) stacked in order, as one matrix: the same blocks as
    /// quantizing the stacked f32 rows (each row is quantized on its own).
    pub fn concat(parts: Vec<Q8Matrix>) -> Self {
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

    /// The int8 values, `[n][kp]`.
    fn int8(&self) -> &[i8] {
        // SAFETY: `Q64` is `repr(C)` over `[i8; 64]` (size 64, no padding), so its slice is
        // `64 len` initialised `i8`s at the same address, borrowed for the same lifetime.
        let qs = self.chunks();
        unsafe { std::slice::from_raw_parts(qs.as_ptr() as *const i8, qs.len() * CHUNK) }
    }

    /// `(n, k)`.
    pub fn dims(&self) -> (usize, usize) {
        (self.n, self.k)
    }

    /// `k` rounded up to 64: the width of a stored row ([`Self::raw_parts`]).
    pub fn padded_k(&self) -> usize {
        self.kp
    }

    /// Bytes held (and read once per decode step): int8 values and f16 scales.
    pub fn bytes(&self) -> usize {
        self.n * self.kp + 2 * (self.n * self.kp / QK)
    }

    /// Writes rows `j0..j0 + out.len() / k` dequantized into `out` (row-major, `k` wide).
    pub fn dequantize_rows(&self, j0: usize, out: &mut [f32]) {
        let (k, kp, nb) = (self.k, self.kp, self.kp / QK);
        for (jj, orow) in out.chunks_exact_mut(k).enumerate() {
            let j = j0 + jj;
            let qrow = &self.int8()[j * kp..(j + 1) * kp];
            let srow = &self.scales()[j * nb..(j + 1) * nb];
            for (c, qc) in qrow.chunks_exact(CHUNK).enumerate() {
                let d = [
                    f16::from_bits(srow[2 * c]).to_f32(),
                    f16::from_bits(srow[2 * c + 1]).to_f32(),
                ];
                if (c + 1) * CHUNK <= k {
                    // A whole chunk: lane `l` (4 values) goes to block `l % 2`.
                    // Fixed trip counts, no index arithmetic left for run time.
                    let dst = &mut orow[c * CHUNK..(c + 1) * CHUNK];
                    for (h, half) in dst.chunks_exact_mut(QK).enumerate() {
                        for (g, o4) in half.chunks_exact_mut(4).enumerate() {
                            let q4 = &qc[(2 * g + h) * 4..(2 * g + h) * 4 + 4];
                            for (o, &q) in o4.iter_mut().zip(q4) {
                                *o = q as f32 * d[h];
                            }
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

    /// [`HostMatrix::pack_bf16_strip`] with AVX-512 (F + BW): per weight row, each 64-value
    /// chunk widened, scaled and rounded 16 values at a time (RNE on the bits, as
    /// [`super::amx`]'s scalar `bf16`: the same bits) and its 32 pairs scattered to their
    /// panel rows. `false` without AVX-512.
    pub fn pack_bf16_strip(&self, c0: usize, kp: usize, strip: &mut [u16]) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            if !(is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bw")) {
                return false;
            }
            let cv = 32.min(self.n.saturating_sub(c0));
            assert!(kp.is_multiple_of(32) && kp >= self.k && kp <= self.kp);
            assert_eq!(strip.len(), 32 * kp);
            if cv < 32 {
                strip.fill(0);
            }
            let nb = self.kp / QK;
            for c in 0..cv {
                let j = c0 + c;
                let q = &self.int8()[j * self.kp..(j + 1) * self.kp];
                let d = &self.scales()[j * nb..(j + 1) * nb];
                // Panel `c / 16`: `kp / 2` pair rows of 16 columns (u32 each).
                let panel = &mut strip[(c / 16) * kp * 16..(c / 16 + 1) * kp * 16];
                // SAFETY: AVX-512 F / BW detected above; `q` holds `self.kp / 64` whole
                // chunks (64-byte aligned), `d` two scales per chunk, and every scattered pair
                // index is below `kp / 2 * 16` (masked), inside `panel`.
                unsafe { avx512_pack::row(q, d, kp, c % 16, panel) };
            }
            true
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (c0, kp, strip);
            false
        }
    }

    /// Row `j` dequantized (e.g. a token embedding).
    pub fn row(&self, j: usize) -> Vec<f32> {
        let mut v = vec![0f32; self.k];
        self.dequantize_rows(j, &mut v);
        v
    }

    /// `x [rows, k] W^T (+ bias)` -> `[rows, n]` ([`HostMatrix::forward`]): the
    /// quantized-activation kernel for few rows, dequantized bands and gemm above.
    pub fn forward(&self, x: &[f32], rows: usize, bias: Option<&[f32]>) -> Vec<f32> {
        HostMatrix::forward(self, x, rows, bias)
    }

    /// The few-row product on the best kernel this CPU has.
    pub fn matvec(&self, x: &[f32], rows: usize, bias: Option<&[f32]>) -> Vec<f32> {
        self.matvec_with(x, rows, bias, true)
    }

    /// [`Self::matvec`] with the SIMD kernels (AVX-512 VNNI, else AVX2) allowed or not
    /// (tests compare both).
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
        let (n, kp, nb, nc) = (self.n, self.kp, self.kp / QK, self.kp / CHUNK);
        let mut out_t = vec![0f32; n * rows]; // [n, rows]
        // ~128 KiB of weights per task, in whole kernel groups.
        let g = vnni_group(rows);
        let chunk = (131072 / kp.max(1)).clamp(g, 4096) / g * g;
        out_t
            .par_chunks_mut(chunk * rows)
            .enumerate()
            .for_each(|(ci, o)| {
                let j0 = ci * chunk;
                let m = o.len() / rows;
                let w = &self.int8()[j0 * kp..(j0 + m) * kp];
                let s = &self.scales()[j0 * nb..(j0 + m) * nb];
                let band = Band {
                    xb: &xb,
                    nc,
                    rows,
                    w,
                    s,
                    kp,
                };
                if !(simd && (vnni_rows(&band, o) || avx2_rows(&band, o))) {
                    scalar_rows(&band, o);
                }
                if let Some(b) = bias {
                    add_bias(o, rows, j0, b);
                }
            });
        untranspose(out_t, rows, n)
    }
}

impl HostMatrix for Q8Matrix {
    fn dims(&self) -> (usize, usize) {
        Q8Matrix::dims(self)
    }
    fn bytes(&self) -> usize {
        Q8Matrix::bytes(self)
    }
    fn dequantize_rows(&self, j0: usize, out: &mut [f32]) {
        Q8Matrix::dequantize_rows(self, j0, out)
    }
    fn pack_bf16_strip(&self, c0: usize, kp: usize, strip: &mut [u16]) -> bool {
        Q8Matrix::pack_bf16_strip(self, c0, kp, strip)
    }
    fn few_rows(&self, x: &[f32], rows: usize, bias: Option<&[f32]>) -> Vec<f32> {
        self.matvec(x, rows, bias)
    }
    fn int_blocks(&self) -> Option<&dyn super::q8mm::IntBlocks> {
        Some(self)
    }
}

/// How `--weights int8`'s and `int4`'s many-row products (prefill) run (`serve
/// --int8-prefill`; kernel: `super::q8mm`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Int8Prefill {
    /// int8 x int8 on AVX-512 VNNI (the activations quantized per 32 values as in decode, no
    /// copy of the weights in another format) where the CPU has it; elsewhere as dequant.
    #[default]
    Int8,
    /// The weights dequantized for the --cpu-matmul path (bf16 strips on AMX / AVX512-BF16,
    /// else f32 bands and gemm), f32 activations.
    Dequant,
}

static DEQUANT_PREFILL: AtomicBool = AtomicBool::new(false);

/// Sets the process-wide [`Int8Prefill`] (before the model serves).
pub fn set_int8_prefill(mode: Int8Prefill) {
    DEQUANT_PREFILL.store(mode == Int8Prefill::Dequant, Ordering::Relaxed);
}

/// The process-wide [`Int8Prefill`].
pub fn int8_prefill() -> Int8Prefill {
    if DEQUANT_PREFILL.load(Ordering::Relaxed) {
        Int8Prefill::Dequant
    } else {
        Int8Prefill::Int8
    }
}

/// [`HostMatrix::many_rows`] on a given path (tests and benchmarks compare them): integer
/// blocks ([`HostMatrix::int_blocks`]) with [`Int8Prefill::Int8`] on a CPU with AVX-512 VNNI
/// take [`super::q8mm`]; otherwise, with the bf16 path on (`--cpu-matmul auto` / `bf16` where
/// the CPU has AMX or AVX512-BF16), 32-row strips written as f32, rounded to bf16 and multiplied
/// there ([`super::amx::matmul_rows_f32`]), else bands of weight rows written as f32 and
/// multiplied with gemm ([`banded_matmul`]). No full copy of the weight in another format is
/// ever resident.
pub fn many_rows_on<M: HostMatrix + ?Sized>(
    w: &M,
    x: &[f32],
    rows: usize,
    bias: Option<&[f32]>,
    mode: Int8Prefill,
) -> Vec<f32> {
    if mode == Int8Prefill::Int8
        && let Some(b) = w.int_blocks()
        && let Some(y) = super::q8mm::matmul(b, x, rows, bias)
    {
        return y;
    }
    let rows_f32 = |j: usize, out: &mut [f32]| w.dequantize_rows(j, out);
    let pack = |c0: usize, kp: usize, strip: &mut [u16]| w.pack_bf16_strip(c0, kp, strip);
    if super::amx::enabled()
        && let Some(y) =
            super::amx::matmul_rows_f32(x, rows, w.dims(), &rows_f32, Some(&pack), bias)
    {
        return y;
    }
    banded_matmul(w.dims(), x, rows, bias, rows_f32)
}

/// A weight matrix held in a host format (int8, bf16) with a few-row kernel and a many-row
/// one: `forward` picks between them as the f32 mat-vec does.
pub trait HostMatrix: Sync {
    /// `(n, k)`: output rows, input width.
    fn dims(&self) -> (usize, usize);
    /// Bytes held (and read once per decode step).
    fn bytes(&self) -> usize;
    /// Writes rows `j0..j0 + out.len() / k` as f32 into `out` (row-major).
    fn dequantize_rows(&self, j0: usize, out: &mut [f32]);
    /// Writes rows `c0..c0 + 32` into a bf16 strip of [`super::amx`]'s packed layout (`kp`:
    /// `k` padded to 32; zeros past `n` and `k`), the same bits as [`Self::dequantize_rows`]
    /// rounded to bf16; `false` when this format or CPU has no such routine (then the f32
    /// rows are written and packed).
    fn pack_bf16_strip(&self, _c0: usize, _kp: usize, _strip: &mut [u16]) -> bool {
        false
    }
    /// At most [`super::cpu::MAX_ROWS`] rows.
    fn few_rows(&self, x: &[f32], rows: usize, bias: Option<&[f32]>) -> Vec<f32>;
    /// The weight as integer blocks the int8 x int8 prefill kernel reads ([`super::q8mm`]):
    /// int8 and int4; `None` for other formats.
    fn int_blocks(&self) -> Option<&dyn super::q8mm::IntBlocks> {
        None
    }
    /// Any number of rows (prefill): [`many_rows_on`] the process-wide [`Int8Prefill`].
    fn many_rows(&self, x: &[f32], rows: usize, bias: Option<&[f32]>) -> Vec<f32> {
        many_rows_on(self, x, rows, bias, int8_prefill())
    }

    /// `x [rows, k] W^T (+ bias)` -> `[rows, n]`: the few-row kernel for up to
    /// [`super::cpu::MAX_CHUNKED_ROWS`] rows (in passes of at most [`super::cpu::MAX_ROWS`]:
    /// each row's result is the same whatever the pass), the many-row one above.
    fn forward(&self, x: &[f32], rows: usize, bias: Option<&[f32]>) -> Vec<f32> {
        if rows > super::cpu::MAX_CHUNKED_ROWS {
            return self.many_rows(x, rows, bias);
        }
        super::cpu::in_row_passes(x, rows, self.dims().1, |xs, rr| self.few_rows(xs, rr, bias))
    }
}

/// `x [rows, k] W^T (+ bias)` for an `(n, k)` weight held in another format: bands of weight
/// rows written as f32 by `rows_f32(j0, out)` (in parallel, 16 rows per task) into one reused
/// buffer of ~4 MiB, each band multiplied by `gemm` (multi-threaded) into its columns of the
/// output.
pub(super) fn banded_matmul(
    (n, k): (usize, usize),
    x: &[f32],
    rows: usize,
    bias: Option<&[f32]>,
    rows_f32: impl Fn(usize, &mut [f32]) + Sync,
) -> Vec<f32> {
    assert_eq!(x.len(), rows * k, "activations of {rows} x {k}");
    let band = ((1usize << 20) / k.max(1))
        .clamp(16, n.max(16))
        .div_ceil(16)
        * 16;
    let mut out = vec![0f32; rows * n];
    let mut wf = vec![0f32; band.min(n) * k];
    let threads = rayon::current_num_threads();
    let mut j0 = 0;
    while j0 < n {
        let m = band.min(n - j0);
        let buf = &mut wf[..m * k];
        buf.par_chunks_mut(k * 16)
            .enumerate()
            .for_each(|(i, c)| rows_f32(j0 + i * 16, c));
        gemm_xwt(x, rows, k, buf, m, &mut out[j0..], n, threads);
        j0 += m;
    }
    if let Some(b) = bias {
        for row in out.chunks_exact_mut(n) {
            for (v, bb) in row.iter_mut().zip(b) {
                *v += bb;
            }
        }
    }
    out
}

/// `out[r][j] = x[r] . w[j]` for `x [rows, k]`, `w [m, k]` (row-major), `out` a `[rows, m]`
/// block of a row-major matrix with row stride `ld`.
#[allow(clippy::too_many_arguments)]
pub(super) fn gemm_xwt(
    x: &[f32],
    rows: usize,
    k: usize,
    w: &[f32],
    m: usize,
    out: &mut [f32],
    ld: usize,
    threads: usize,
) {
    assert!(w.len() >= m * k && x.len() >= rows * k && m <= ld);
    assert!(rows > 0 && out.len() >= (rows - 1) * ld + m);
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: `gemm` reads `rows x k` of `x` (row stride k), `k x m` of `w^T` (element
    // (kk, j) at `j k + kk`) and writes `rows x m` of `out` at row stride `ld`, all in bounds
    // by the asserts; `out` is a unique borrow, so it overlaps neither input.
    unsafe {
        gemm::gemm(
            rows,
            m,
            k,
            out.as_mut_ptr(),
            1,
            ld as isize,
            false,
            x.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            k as isize,
            1,
            0.0f32,
            1.0f32,
            false,
            false,
            false,
            par,
        );
    }
}

/// Adds `bias[j0 + j]` to the `rows` outputs of weight row `j` of a `[m, rows]` block (the
/// few-row kernels' output layout).
pub(super) fn add_bias(o: &mut [f32], rows: usize, j0: usize, bias: &[f32]) {
    for (jj, oo) in o.chunks_mut(rows).enumerate() {
        for v in oo.iter_mut() {
            *v += bias[j0 + jj];
        }
    }
}

/// `[n, rows]` -> `[rows, n]`.
pub(super) fn untranspose(out_t: Vec<f32>, rows: usize, n: usize) -> Vec<f32> {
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

/// One activation row's 64-value chunk of int8 values (chunk order), cache-line aligned.
#[repr(C, align(64))]
#[derive(Clone, Copy)]
pub(crate) struct Q64(pub(super) [i8; CHUNK]);

/// The two block scales of a [`Q64`] and the VNNI offset correction `-16 sum(q)` of each
/// block (a block spans 8 of the 16 lanes: `-128 sum(q)` in all). Broadcast as 64-bit pairs
/// they alternate over the lanes like the blocks do.
#[repr(C, align(16))]
#[derive(Clone, Copy)]
pub(super) struct XMeta {
    pub(super) s: [f32; 2],
    c: [i32; 2],
}

/// Activations quantized per 32 values, laid out `[kp / 64][rows]`.
pub(super) struct XAct {
    pub(super) q: Vec<Q64>,
    pub(super) m: Vec<XMeta>,
}

/// Quantizes one block of activations (up to [`QK`] values, zeros past them) into `q`:
/// returns the scale `max |x| / 127` and the sum of the values (`round` halves away from zero).
/// The decode kernels and [`super::q8mm`]'s prefill share it, so both round alike.
pub(super) fn quantize_activation_block(v: &[f32], q: &mut [i8]) -> (f32, i32) {
    let amax = v.iter().fold(0f32, |a, &x| a.max(x.abs()));
    let id = if amax > 0.0 { 127.0 / amax } else { 0.0 };
    let mut sum = 0i32;
    for (i, qi) in q.iter_mut().enumerate() {
        let xv = v.get(i).copied().unwrap_or(0.0);
        *qi = (xv * id).round().clamp(-127.0, 127.0) as i8;
        sum += *qi as i32;
    }
    (amax / 127.0, sum)
}

/// Quantizes activations `[rows, k]` (see [`XAct`]).
pub(super) fn quantize_activations(x: &[f32], rows: usize, k: usize, kp: usize) -> XAct {
    let nc = kp / CHUNK;
    let mut out = XAct {
        q: vec![Q64([0; CHUNK]); nc * rows],
        m: vec![
            XMeta {
                s: [0.0; 2],
                c: [0; 2]
            };
            nc * rows
        ],
    };
    for r in 0..rows {
        let row = &x[r * k..(r + 1) * k];
        for c in 0..nc {
            let mut blocks = [[0i8; QK]; 2];
            let meta = &mut out.m[c * rows + r];
            for (h, blk) in blocks.iter_mut().enumerate() {
                let b0 = (c * CHUNK + h * QK).min(k);
                let b1 = (b0 + QK).min(k);
                let (scale, sum) = quantize_activation_block(&row[b0..b1], blk);
                meta.s[h] = scale;
                meta.c[h] = -16 * sum;
            }
            for (p, q) in out.q[c * rows + r].0.iter_mut().enumerate() {
                let o = orig(p);
                *q = blocks[o / QK][o % QK];
            }
        }
    }
    out
}

/// What a kernel call multiplies: quantized activations `xb` (`nc` 64-value chunks of `rows`
/// rows) and a band of weight rows `w` (`kp` int8 values each) with their scales `s`.
#[derive(Clone, Copy)]
struct Band<'a> {
    xb: &'a XAct,
    nc: usize,
    rows: usize,
    w: &'a [i8],
    s: &'a [u16],
    kp: usize,
}

impl<'a> Band<'a> {
    /// Its fields, in declaration order.
    #[allow(clippy::type_complexity)]
    fn parts(&self) -> (&'a XAct, usize, usize, &'a [i8], &'a [u16], usize) {
        (self.xb, self.nc, self.rows, self.w, self.s, self.kp)
    }

    /// Checks what the SIMD kernels read unchecked, for `m` weight rows; returns `m` and the
    /// scales per weight row.
    fn checked(&self, m: usize) -> (usize, usize) {
        let nb = self.kp / QK;
        assert!(self.xb.q.len() >= self.nc * self.rows && self.xb.m.len() >= self.nc * self.rows);
        assert!(self.w.len() >= m * self.kp && self.s.len() >= m * nb);
        (m, nb)
    }
}

/// Portable kernel: `o[j * rows + r] = sum_blocks d_w d_x (w_q . x_q)` for every weight row
/// `j` of `w` (`kp` values each, scales `s`), exact integer block dots.
fn scalar_rows(band: &Band<'_>, o: &mut [f32]) {
    let (xb, nc, rows, w, s, kp) = band.parts();
    let nb = kp / QK;
    for (j, oj) in o.chunks_mut(rows).enumerate() {
        let wr = &w[j * kp..(j + 1) * kp];
        let sr = &s[j * nb..(j + 1) * nb];
        for (r, out) in oj.iter_mut().enumerate() {
            let mut acc = 0f32;
            for c in 0..nc {
                let (xq, xm) = (&xb.q[c * rows + r].0, &xb.m[c * rows + r]);
                let wc = &wr[c * CHUNK..(c + 1) * CHUNK];
                let mut isum = [0i32; 2];
                for p in 0..CHUNK {
                    isum[block_of(p)] += wc[p] as i32 * xq[p] as i32;
                }
                for (h, &is) in isum.iter().enumerate() {
                    let dw = f16::from_bits(sr[2 * c + h]).to_f32();
                    acc += dw * xm.s[h] * is as f32;
                }
            }
            *out = acc;
        }
    }
}

/// Whether the AVX-512 VNNI kernel can run here (std caches the probe).
pub fn vnni_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx512bw")
            && is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Weight rows per VNNI kernel call for `rows` activation rows: as many as the 32 vector
/// registers hold accumulators for (the activations are re-read once per group).
const fn vnni_group(rows: usize) -> usize {
    match rows {
        1..=4 => 4,
        5..=6 => 3,
        _ => 2,
    }
}

/// [`scalar_rows`] on the VNNI kernels; `false` when they do not apply.
fn vnni_rows(band: &Band<'_>, o: &mut [f32]) -> bool {
    #[cfg(target_arch = "x86_64")]
    if vnni_available() && (1..=8).contains(&band.rows) {
        let (xb, nc, rows, w, s, kp) = band.parts();
        let (m, nb) = band.checked(o.len() / rows);
        let g = vnni_group(rows);
        let (xq, xm) = (xb.q.as_ptr(), xb.m.as_ptr());
        let mut j = 0;
        while j < m {
            let gg = if m - j >= g { g } else { 1 };
            let mut sums = [0f32; 32];
            macro_rules! go {
                ($f1:ident, $fg:ident) => {{
                    // SAFETY: the features are present; the asserts above bound every read:
                    // `nc` chunks of `rows` activation blocks, `kp` bytes and `nb` scales per
                    // weight row, rows `j .. j + gg` of `m`.
                    if gg == 1 {
                        let a = unsafe {
                            vnni::$f1(xq, xm, nc, [w[j * kp..].as_ptr()], [s[j * nb..].as_ptr()])
                        };
                        for (d, v) in sums.iter_mut().zip(a.iter().flatten()) {
                            *d = *v;
                        }
                    } else {
                        let pw = std::array::from_fn(|i| w[(j + i) * kp..].as_ptr());
                        let ps = std::array::from_fn(|i| s[(j + i) * nb..].as_ptr());
                        let a = unsafe { vnni::$fg(xq, xm, nc, pw, ps) };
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
                5 => go!(k5x1, k5x3),
                6 => go!(k6x1, k6x3),
                7 => go!(k7x1, k7x2),
                _ => go!(k8x1, k8x2),
            }
            o[j * rows..(j + gg) * rows].copy_from_slice(&sums[..gg * rows]);
            j += gg;
        }
        return true;
    }
    let _ = (band, o);
    false
}

/// Whether the AVX2 kernel can run here (std caches the probe).
pub fn avx2_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        is_x86_feature_detected!("avx2")
            && is_x86_feature_detected!("fma")
            && is_x86_feature_detected!("f16c")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// [`scalar_rows`] on the AVX2 kernel; `false` when it does not apply.
fn avx2_rows(band: &Band<'_>, o: &mut [f32]) -> bool {
    #[cfg(target_arch = "x86_64")]
    if avx2_available() && (1..=8).contains(&band.rows) {
        let (xb, nc, rows, w, s, kp) = band.parts();
        let (m, nb) = band.checked(o.len() / rows);
        let (xq, xm) = (xb.q.as_ptr(), xb.m.as_ptr());
        for j in 0..m {
            let (pw, ps) = (w[j * kp..].as_ptr(), s[j * nb..].as_ptr());
            let oj = &mut o[j * rows..(j + 1) * rows];
            macro_rules! go {
                ($r:literal) => {{
                    // SAFETY: the features are present; the asserts above bound every read:
                    // `nc` chunks of `rows` activation blocks, `kp` bytes and `nb` scales of
                    // weight row `j < m`.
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
    let _ = (band, o);
    false
}

/// The AVX2 kernel: one weight row against `R` activation rows.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Q64, XMeta};
    use std::arch::x86_64::*;

    /// Block-scaled int8 dots of one weight row with `R` activation rows over `nc` chunks.
    ///
    /// # Safety
    /// AVX2, FMA and F16C; `xq` and `xm` have `nc * R` blocks, `pw` `64 nc` bytes (64-byte
    /// aligned) and `ps` `2 nc` scales.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn rows<const R: usize>(
        xq: *const Q64,
        xm: *const XMeta,
        nc: usize,
        pw: *const i8,
        ps: *const u16,
    ) -> [f32; R] {
        let mut acc = [_mm256_setzero_ps(); R];
        let ones = _mm256_set1_epi16(1);
        // SAFETY: chunk `c` reads bytes `64 c .. 64 c + 64` of the weight row, scales `2 c`,
        // `2 c + 1` and blocks `c R ..` of `xq` / `xm`, all in bounds by the contract.
        unsafe {
            for c in 0..nc {
                let w0 = _mm256_load_si256(pw.add(c * 64) as *const __m256i);
                let w1 = _mm256_load_si256(pw.add(c * 64 + 32) as *const __m256i);
                let a0 = _mm256_sign_epi8(w0, w0);
                let a1 = _mm256_sign_epi8(w1, w1);
                // The chunk's two f16 scales, alternating over the 8 lanes like the blocks.
                let sw = _mm256_cvtph_ps(_mm_set1_epi32(
                    (ps.add(2 * c) as *const i32).read_unaligned(),
                ));
                let (q0, m0) = (xq.add(c * R), xm.add(c * R));
                for (r, a) in acc.iter_mut().enumerate() {
                    let xp = (*q0.add(r)).0.as_ptr();
                    let x0 = _mm256_load_si256(xp as *const __m256i);
                    let x1 = _mm256_load_si256(xp.add(32) as *const __m256i);
                    // |w| * (x with w's sign): the products of w and x, in 16-bit pair sums.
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

/// The int8 -> bf16 strip packer of [`Q8Matrix::pack_bf16_strip`].
#[cfg(target_arch = "x86_64")]
mod avx512_pack {
    use super::{CHUNK, QK};
    use std::arch::x86_64::*;

    /// Pair `j` of a chunk (its values `2 j`, `2 j + 1`, consecutive in the original row:
    /// [`super::orig`]) is pair `Q_LOCAL[j]` of the chunk's 32 in the original order.
    const Q_LOCAL: [i32; 32] = {
        let mut t = [0i32; 32];
        let mut j = 0;
        while j < 32 {
            let lane = j / 2;
            t[j] = ((lane % 2) * (QK / 2) + (lane / 2) * 2 + j % 2) as i32;
            j += 1;
        }
        t
    };

    /// One weight row's chunks into its column `col` of `panel` (`kp / 2` rows of 16 u32).
    ///
    /// # Safety
    /// AVX-512 F and BW; `q.len()` a multiple of 64 with 64-byte alignment, `d` two scales
    /// (f16 bits) per chunk, `panel` `kp * 16` u16, `kp <= q.len()`.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub(super) unsafe fn row(q: &[i8], d: &[u16], kp: usize, col: usize, panel: &mut [u16]) {
        debug_assert!(q.len().is_multiple_of(CHUNK) && d.len() * QK >= q.len());
        debug_assert!(panel.len() == kp * 16 && kp <= q.len());
        let pairs = (kp / 2) as i32;
        let base = panel.as_mut_ptr().cast::<i32>();
        let rnd = _mm512_set1_epi32(0x7FFF);
        let one = _mm512_set1_epi32(1);
        // SAFETY (whole loop): the reads are the chunk `ch` of `q` and scales `2 ch`,
        // `2 ch + 1` of `d`; the masked scatter writes only pairs below `kp / 2` of `panel`.
        unsafe {
            let pat = [
                _mm512_loadu_si512(Q_LOCAL.as_ptr().cast()),
                _mm512_loadu_si512(Q_LOCAL.as_ptr().add(16).cast()),
            ];
            for ch in 0..q.len() / CHUNK {
                let q0 = (ch * QK) as i32; // first pair of the chunk in the row
                if q0 >= pairs {
                    break;
                }
                let v = _mm512_load_si512(q.as_ptr().add(ch * CHUNK).cast());
                // Lanes of 4 values alternate between the chunk's two blocks.
                let (d0, d1) = (
                    half::f16::from_bits(d[2 * ch]).to_f32(),
                    half::f16::from_bits(d[2 * ch + 1]).to_f32(),
                );
                let sv = _mm512_setr_ps(
                    d0, d0, d0, d0, d1, d1, d1, d1, d0, d0, d0, d0, d1, d1, d1, d1,
                );
                let round = |x: __m128i| {
                    let f = _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(x)), sv);
                    let b = _mm512_castps_si512(f);
                    let lsb = _mm512_and_si512(_mm512_srli_epi32::<16>(b), one);
                    let r =
                        _mm512_srli_epi32::<16>(_mm512_add_epi32(_mm512_add_epi32(b, rnd), lsb));
                    _mm512_cvtepi32_epi16(r)
                };
                for (part, pat) in pat.iter().enumerate() {
                    let (lo, hi) = if part == 0 {
                        (
                            round(_mm512_extracti32x4_epi32::<0>(v)),
                            round(_mm512_extracti32x4_epi32::<1>(v)),
                        )
                    } else {
                        (
                            round(_mm512_extracti32x4_epi32::<2>(v)),
                            round(_mm512_extracti32x4_epi32::<3>(v)),
                        )
                    };
                    let p = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(lo), hi);
                    let qv = _mm512_add_epi32(_mm512_set1_epi32(q0), *pat);
                    let keep = _mm512_cmplt_epi32_mask(qv, _mm512_set1_epi32(pairs));
                    let idx =
                        _mm512_add_epi32(_mm512_slli_epi32::<4>(qv), _mm512_set1_epi32(col as i32));
                    _mm512_mask_i32scatter_epi32::<4>(base, keep, idx, p);
                }
            }
        }
    }
}

/// The AVX-512 VNNI kernels, written out per `(R, W)` by a macro so that every accumulator
/// index is a literal (all `W x R` accumulators stay in registers).
#[cfg(target_arch = "x86_64")]
mod vnni {
    use super::{Q64, XMeta};
    use std::arch::x86_64::*;

    /// Software prefetch distance along each weight row, in 64-byte chunks.
    const PF: usize = 8;

    macro_rules! dot_w {
        ($acc:ident, $wv:ident, $sv:ident, $xq:ident, $ci:ident, $sx:ident, $r:literal, [$($j:literal)+]) => {
            $(
                let d = _mm512_dpbusd_epi32($ci, $wv[$j], $xq);
                $acc[$j][$r] = _mm512_fmadd_ps(
                    _mm512_cvtepi32_ps(d),
                    _mm512_mul_ps($sv[$j], $sx),
                    $acc[$j][$r],
                );
            )+
        };
    }

    macro_rules! reduce_w {
        ($out:ident, $acc:ident, $r:literal, [$($j:literal)+]) => {
            $( $out[$j][$r] = _mm512_reduce_add_ps($acc[$j][$r]); )+
        };
    }

    macro_rules! kernel {
        ($name:ident, $R:literal, [$($r:literal)+], $W:literal, $ws:tt, [$($j:literal)+]) => {
            /// `W x R` block-scaled int8 dots over `nc` 64-value chunks.
            ///
            /// # Safety
            /// AVX-512F/BW/VNNI; `xq` and `xm` have `nc * R` blocks, every `pw[j]` `64 nc`
            /// bytes (64-byte aligned) and every `ps[j]` `2 nc` scales.
            #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
            pub unsafe fn $name(
                xq: *const Q64,
                xm: *const XMeta,
                nc: usize,
                pw: [*const i8; $W],
                ps: [*const u16; $W],
            ) -> [[f32; $R]; $W] {
                let mut acc = [[_mm512_setzero_ps(); $R]; $W];
                let flip = _mm512_set1_epi8(-128);
                // SAFETY: chunk `c` reads bytes `64 c ..` of each weight row, scales `2 c`,
                // `2 c + 1` and blocks `c R ..` of `xq` / `xm`, all in bounds by the contract.
                unsafe {
                    for c in 0..nc {
                        // What this call reads PF chunks on, or, near the end of the rows,
                        // what the next group of W rows (right after them in memory) reads first.
                        let ahead = c + PF;
                        let skip = if ahead >= nc { ($W - 1) * nc * 64 } else { 0 };
                        $( _mm_prefetch::<_MM_HINT_T0>(pw[$j].wrapping_add(ahead * 64 + skip)); )+
                        // w + 128 as unsigned bytes (vpdpbusd's first operand).
                        let wv = [$( _mm512_xor_si512(
                            _mm512_load_si512(pw[$j].add(c * 64) as *const _), flip) ),+];
                        // The chunk's two f16 scales, alternating over the 16 lanes.
                        let sv = [$( _mm512_cvtph_ps(_mm256_set1_epi32(
                            (ps[$j].add(2 * c) as *const i32).read_unaligned())) ),+];
                        let (q0, m0) = (xq.add(c * $R), xm.add(c * $R));
                        $(
                            let xv = _mm512_load_si512((*q0.add($r)).0.as_ptr() as *const _);
                            let mr = m0.add($r);
                            // (s0, s1) and (c0, c1) broadcast as pairs: even lanes block 0.
                            let sx = _mm512_castpd_ps(_mm512_set1_pd(
                                ((*mr).s.as_ptr() as *const f64).read()));
                            let ci = _mm512_set1_epi64(((*mr).c.as_ptr() as *const i64).read());
                            dot_w!(acc, wv, sv, xv, ci, sx, $r, $ws);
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
    kernel!(k5x3, 5, [0 1 2 3 4], 3, [0 1 2], [0 1 2]);
    kernel!(k6x1, 6, [0 1 2 3 4 5], 1, [0], [0]);
    kernel!(k6x3, 6, [0 1 2 3 4 5], 3, [0 1 2], [0 1 2]);
    kernel!(k7x1, 7, [0 1 2 3 4 5 6], 1, [0], [0]);
    kernel!(k7x2, 7, [0 1 2 3 4 5 6], 2, [0 1], [0 1]);
    kernel!(k8x1, 8, [0 1 2 3 4 5 6 7], 1, [0], [0]);
    kernel!(k8x2, 8, [0 1 2 3 4 5 6 7], 2, [0 1], [0 1]);
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// The form `quantize_block` replaced: `f32::round` per value.
    fn quantize_block_plain(v: &[f32], q: &mut [i8; QK]) -> f16 {
        let amax = v.iter().fold(0f32, |a, &x| a.max(x.abs()));
        let d = f16::from_f32(amax / 127.0);
        let df = d.to_f32();
        let id = if df > 0.0 { 1.0 / df } else { 0.0 };
        for (i, qv) in q.iter_mut().enumerate() {
            let x = v.get(i).copied().unwrap_or(0.0);
            *qv = (x * id).round().clamp(-127.0, 127.0) as i8;
        }
        d
    }

    #[test]
    fn quantize_block_gives_the_plain_forms_bits() {
        let mut s = 7u32;
        let mut rnd = move || {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            s as f32 / u32::MAX as f32 * 2.0 - 1.0
        };
        let mut blocks: Vec<Vec<f32>> = Vec::new();
        for len in [32usize, 31, 7, 1, 0] {
            for scale in [1.0f32, 1e-3, 3e4, 1e-9, 1e-30] {
                blocks.push((0..len).map(|_| rnd() * scale).collect());
            }
        }
        // Exact halves after scaling: amax 127 gives d = 1, so 0.5, 2.5, -3.5 are ties.
        let mut ties = vec![127.0f32, 0.5, -0.5, 2.5, -3.5, 126.5, -126.5, 0.49999997];
        ties.resize(32, 1.5);
        blocks.push(ties);
        blocks.push(vec![f32::NAN, 1.0, -2.0, 0.0]);
        blocks.push(vec![f32::INFINITY, 1.0, -2.0]);
        blocks.push(vec![-0.0; 32]);
        for b in &blocks {
            let (mut got, mut want) = ([0i8; QK], [0i8; QK]);
            let (dg, dw) = (
                quantize_block(b, &mut got),
                quantize_block_plain(b, &mut want),
            );
            assert_eq!(dg.to_bits(), dw.to_bits(), "{b:?}");
            assert_eq!(got, want, "{b:?}");
        }
    }

    pub(in crate::kernels) fn rand_vec(n: usize, seed: u64, scale: f32) -> Vec<f32> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
            })
            .collect()
    }

    pub(in crate::kernels) fn f32_ref(
        x: &[f32],
        w: &[f32],
        bias: Option<&[f32]>,
        rows: usize,
        k: usize,
        n: usize,
    ) -> Vec<f32> {
        let mut out = vec![0f32; rows * n];
        for r in 0..rows {
            for j in 0..n {
                let mut s = 0f64;
                for i in 0..k {
                    s += x[r * k + i] as f64 * w[j * k + i] as f64;
                }
                out[r * n + j] = s as f32 + bias.map_or(0.0, |b| b[j]);
            }
        }
        out
    }

    #[test]
    fn concat_is_quantizing_the_stacked_rows() {
        let k = 100;
        let (a, b) = (rand_vec(3 * k, 1, 1.0), rand_vec(2 * k, 2, 1.0));
        let c = Q8Matrix::concat(vec![
            Q8Matrix::quantize(&a, 3, k),
            Q8Matrix::quantize(&b, 2, k),
        ]);
        let whole = Q8Matrix::quantize(&[a, b].concat(), 5, k);
        assert_eq!(c.dims(), whole.dims());
        assert_eq!(c.scales(), whole.scales());
        assert_eq!(c.int8(), whole.int8());
    }

    #[test]
    fn dequantize_round_trips_within_half_a_step() {
        let (n, k) = (5, 100); // k not a multiple of 32 or 64: padded blocks
        let w = rand_vec(n * k, 1, 0.1);
        let q = Q8Matrix::quantize(&w, n, k);
        assert_eq!(q.dims(), (n, k));
        assert_eq!(q.bytes(), n * 128 + n * 4 * 2);
        let mut d = vec![0f32; n * k];
        q.dequantize_rows(0, &mut d);
        for j in 0..n {
            for b in 0..k.div_ceil(QK) {
                let blk = &w[j * k + b * QK..j * k + (b * QK + QK).min(k)];
                let amax = blk.iter().fold(0f32, |a, &x| a.max(x.abs()));
                for (i, &v) in blk.iter().enumerate() {
                    let got = d[j * k + b * QK + i];
                    // half a step of amax / 127, plus the f16 rounding of the scale
                    assert!(
                        (got - v).abs() <= amax / 254.0 * 1.01 + 1e-7,
                        "{got} vs {v}"
                    );
                }
            }
        }
        assert_eq!(q.row(3), d[3 * k..4 * k].to_vec());
    }

    #[test]
    fn simd_kernels_match_the_scalar_kernel() {
        if !vnni_available() && !avx2_available() {
            eprintln!("no AVX-512 VNNI or AVX2 here: only the scalar kernel runs");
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
            let q = Q8Matrix::quantize(&w, n, k);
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

    /// Each row is quantized and summed the same way whatever the other rows: a sequence's
    /// decode logits do not depend on its batch (as with the f32 mat-vec).
    #[test]
    fn rows_do_not_depend_on_the_batch() {
        let (n, k) = (37, 576);
        let q = Q8Matrix::quantize(&rand_vec(n * k, 21, 0.05), n, k);
        let x = rand_vec(8 * k, 22, 1.0);
        for vnni in [false, true] {
            let all = q.matvec_with(&x, 8, None, vnni);
            for rows in 1..=8 {
                let some = q.matvec_with(&x[..rows * k], rows, None, vnni);
                assert_eq!(some, all[..rows * n].to_vec(), "{rows} rows, vnni {vnni}");
            }
        }
        // Up to 32 rows go in passes of at most 8: row r is still the same.
        let x = rand_vec(32 * k, 23, 1.0);
        let all = q.forward(&x, 32, None);
        for (r, want) in all.chunks(n).enumerate() {
            assert_eq!(
                q.forward(&x[r * k..(r + 1) * k], 1, None),
                want.to_vec(),
                "row {r}"
            );
        }
    }

    #[test]
    fn quantized_products_match_f32_within_the_quantization_error() {
        for (rows, k, n) in [
            (1, 1024, 64),
            (4, 300, 50),
            (8, 2048, 16),
            (40, 256, 70),
            (9, 96, 300),
        ] {
            let w = rand_vec(n * k, 5, 0.05);
            let x = rand_vec(rows * k, 9, 1.0);
            let b = rand_vec(n, 4, 1.0);
            let want = f32_ref(&x, &w, Some(&b), rows, k, n);
            let q = Q8Matrix::quantize(&w, n, k);
            let got = if rows > super::super::cpu::MAX_CHUNKED_ROWS {
                // Both many-row paths: int8 activations (as the few-row kernels) and
                // dequantized weights with f32 activations (checked against it below).
                let int8 = many_rows_on(&q, &x, rows, Some(&b), Int8Prefill::Int8);
                let e = want
                    .iter()
                    .zip(&int8)
                    .fold(0f32, |a, (p, q)| a.max((p - q).abs()));
                assert!(
                    e <= 0.02 * (k as f32).sqrt() * 0.05 / 3.0,
                    "int8 prefill: {e}"
                );
                many_rows_on(&q, &x, rows, Some(&b), Int8Prefill::Dequant)
            } else {
                q.forward(&x, rows, Some(&b))
            };
            // Relative to the typical |x . w| = sqrt(k) * |x| |w| / 3: the int8 rounding of
            // both sides adds ~0.4 % each of that (random signs); allow 2 %.
            let scale = (k as f32).sqrt() * 1.0 * 0.05 / 3.0;
            let err = want
                .iter()
                .zip(&got)
                .fold(0f32, |a, (p, q)| a.max((p - q).abs()));
            assert!(err <= 0.02 * scale, "{rows}x{k}x{n}: {err} (scale {scale})");
            if rows > super::super::cpu::MAX_CHUNKED_ROWS {
                // The dequantize + gemm path uses f32 activations: about half the error.
                let deq = {
                    let mut d = vec![0f32; n * k];
                    q.dequantize_rows(0, &mut d);
                    f32_ref(&x, &d, Some(&b), rows, k, n)
                };
                let e2 = deq
                    .iter()
                    .zip(&got)
                    .fold(0f32, |a, (p, q)| a.max((p - q).abs()));
                assert!(
                    e2 <= 1e-4 * (1.0 + scale),
                    "gemm vs dequantized reference {e2}"
                );
            }
        }
    }
}
