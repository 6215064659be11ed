//! Many-row products of int8 weights (`--weights int8`'s prefill) as int8 x int8 on AVX-512
//! VNNI, with no dequantized or bf16 copy of the weight.
//!
//! The activations are quantized as the decode kernels of [`super::q8`] quantize them (per row,
//! per 32 values: scale `max |x| / 127`, values rounded half away from zero), so a prompt's
//! rows meet the same rounding in prefill as a generated token's in decode, and every 32-value
//! block dot is an exact integer. The weight is repacked per 32-column strip as the task that
//! computes it needs it (as [`super::amx`] packs bf16 strips): two 16-column panels whose
//! 64-byte row `g` holds, per column, the four values `4 g .. 4 g + 4` offset to unsigned
//! (`w + 128`), and the columns' block scales widened to f32. `vpdpbusd` then multiplies a
//! panel row by four activation bytes broadcast to all lanes: 64 products per instruction,
//! twice `vdpbf16ps`'s 32, and the offset's contribution `128 sum(x_q)` of a block is the
//! accumulator's initial value. Each block's integer sum is scaled by `d_w d_x` into f32
//! accumulators that stay in registers over the whole `k` (six rows x 32 columns per call).
//!
//! Error: that of the decode path (int8 activations per 32 values on top of the weights' own
//! rounding), about twice the bf16 strips' (`q8::tests` bound it); `--int8-prefill dequant`
//! keeps the dequantizing path.

use rayon::prelude::*;

use super::SendPtr;
use super::q8::{Q8Matrix, QK, quantize_activation_block};

/// Activation rows per kernel call: 12 integer and 12 f32 accumulators of 16 lanes, two
/// panel rows and a broadcast fit the 32 vector registers.
const ROWS: usize = 6;

/// Whether this CPU can run the kernel (AVX-512 F, BW and VNNI).
pub fn available() -> bool {
    super::q8::vnni_available()
}

/// Activations quantized per 32 values: `[m][kp]` int8 in their natural order, and per row and
/// block the f32 scale and the offset correction `-128 sum(q)`.
struct Acts {
    q: Vec<i8>,
    s: Vec<f32>,
    c: Vec<i32>,
}

/// [`quantize_activation_block`] of a whole 32-value block with AVX-512: the same bits (tested).
///
/// # Safety
/// AVX-512 F and BW; `v` holds 32 values, `q` 32 bytes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn quantize_block_avx512(v: &[f32], q: &mut [i8]) -> (f32, i32) {
    use std::arch::x86_64::*;
    debug_assert!(v.len() == QK && q.len() == QK);
    // SAFETY: 32 values read, 32 bytes written (the contract).
    unsafe {
        let x = [
            _mm512_loadu_ps(v.as_ptr()),
            _mm512_loadu_ps(v.as_ptr().add(16)),
        ];
        let a = _mm512_max_ps(_mm512_abs_ps(x[0]), _mm512_abs_ps(x[1]));
        let amax = _mm512_reduce_max_ps(a);
        let id = _mm512_set1_ps(if amax > 0.0 { 127.0 / amax } else { 0.0 });
        let one = _mm512_set1_ps(1.0);
        let mut sum = _mm512_setzero_si512();
        for (h, xh) in x.into_iter().enumerate() {
            let y = _mm512_mul_ps(xh, id);
            // Half away from zero (`f32::round`): truncate, then step by the fraction's sign.
            let t = _mm512_roundscale_ps::<{ _MM_FROUND_TO_ZERO | _MM_FROUND_NO_EXC }>(y);
            let f = _mm512_sub_ps(y, t);
            let up = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(f, _mm512_set1_ps(0.5));
            let down = _mm512_cmp_ps_mask::<_CMP_LE_OQ>(f, _mm512_set1_ps(-0.5));
            let t = _mm512_mask_add_ps(t, up, t, one);
            let t = _mm512_mask_sub_ps(t, down, t, one);
            let t = _mm512_min_ps(
                _mm512_max_ps(t, _mm512_set1_ps(-127.0)),
                _mm512_set1_ps(127.0),
            );
            let qi = _mm512_cvttps_epi32(t);
            sum = _mm512_add_epi32(sum, qi);
            _mm_storeu_si128(q.as_mut_ptr().add(16 * h).cast(), _mm512_cvtepi32_epi8(qi));
        }
        (amax / 127.0, _mm512_reduce_add_epi32(sum))
    }
}

/// Quantizes `x [m, k]` into [`Acts`] (`k` zero-padded to `kp`), rows in parallel.
fn quantize(x: &[f32], m: usize, k: usize, kp: usize, simd: bool) -> Acts {
    let nb = kp / QK;
    let mut a = Acts {
        q: vec![0; m * kp],
        s: vec![0.0; m * nb],
        c: vec![0; m * nb],
    };
    #[cfg(target_arch = "x86_64")]
    let simd = simd && is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bw");
    a.q.par_chunks_mut(kp)
        .zip(a.s.par_chunks_mut(nb))
        .zip(a.c.par_chunks_mut(nb))
        .enumerate()
        .for_each(|(r, ((q, s), c))| {
            let row = &x[r * k..(r + 1) * k];
            for b in 0..nb {
                let v = &row[(b * QK).min(k)..((b + 1) * QK).min(k)];
                let qb = &mut q[b * QK..(b + 1) * QK];
                #[cfg(target_arch = "x86_64")]
                let (sc, sum) = if simd && v.len() == QK {
                    // SAFETY: AVX-512 F / BW detected above; a whole block of 32 each way.
                    unsafe { quantize_block_avx512(v, qb) }
                } else {
                    quantize_activation_block(v, qb)
                };
                #[cfg(not(target_arch = "x86_64"))]
                let (sc, sum) = quantize_activation_block(v, qb);
                s[b] = sc;
                c[b] = -128 * sum;
            }
        });
    let _ = simd;
    a
}

/// `x [m, k] W^T (+ bias)` -> `[m, n]` for an int8 or int4 weight, on AVX-512 VNNI; `None`
/// where the CPU lacks it.
pub fn matmul<W: IntBlocks + ?Sized>(
    w: &W,
    x: &[f32],
    m: usize,
    bias: Option<&[f32]>,
) -> Option<Vec<f32>> {
    #[cfg(target_arch = "x86_64")]
    {
        if !available() {
            return None;
        }
        let (n, k) = w.dims();
        assert_eq!(x.len(), m * k, "activations of {m} x {k}");
        if let Some(b) = bias {
            assert_eq!(b.len(), n, "bias of {n}");
        }
        let mut out = vec![0f32; m * n];
        if m == 0 || n == 0 {
            return Some(out);
        }
        let kp = w.padded_k();
        let nb = kp / QK;
        let acts = quantize(x, m, k, kp, true);
        let strips = n.div_ceil(32);
        // Up to four strips per task (fewer while there would be under four tasks per thread).
        let threads = rayon::current_num_threads().max(1);
        let per = (strips / (4 * threads)).clamp(1, 4);
        let optr = SendPtr(out.as_mut_ptr());
        (0..strips.div_ceil(per)).into_par_iter().for_each_init(
            || (vec![0u8; 32 * kp], vec![0f32; 32 * nb]),
            |(panels, scales), t| {
                let op = &optr;
                for st in t * per..((t + 1) * per).min(strips) {
                    let c0 = st * 32;
                    let cv = 32.min(n - c0);
                    pack_strip(w, c0, panels, scales);
                    let mut tile = [0f32; ROWS * 32];
                    for r0 in (0..m).step_by(ROWS) {
                        let rr = ROWS.min(m - r0);
                        let a = &acts;
                        let args = Kernel {
                            a: a.q[r0 * kp..].as_ptr(),
                            kp,
                            s: a.s[r0 * nb..].as_ptr(),
                            c: a.c[r0 * nb..].as_ptr(),
                            nb,
                            p: panels.as_ptr(),
                            sw: scales.as_ptr(),
                            out: tile.as_mut_ptr(),
                        };
                        // SAFETY: VNNI checked above; rows `r0 .. r0 + rr` of the activations
                        // (kp bytes, nb scales and corrections each) exist, the panels hold
                        // 2 x kp x 16 bytes and 2 x nb x 16 scales, the tile ROWS x 32 f32.
                        unsafe {
                            match rr {
                                1 => rows_vnni::<1>(&args),
                                2 => rows_vnni::<2>(&args),
                                3 => rows_vnni::<3>(&args),
                                4 => rows_vnni::<4>(&args),
                                5 => rows_vnni::<5>(&args),
                                _ => rows_vnni::<ROWS>(&args),
                            }
                        }
                        for r in 0..rr {
                            // SAFETY: row r0 + r < m, columns c0 .. c0 + cv <= n of `out`;
                            // tasks write disjoint column ranges.
                            let dst = unsafe {
                                std::slice::from_raw_parts_mut(op.0.add((r0 + r) * n + c0), cv)
                            };
                            let src = &tile[r * 32..r * 32 + cv];
                            match bias {
                                Some(b) => {
                                    for ((d, &s), &bb) in dst.iter_mut().zip(src).zip(&b[c0..]) {
                                        *d = s + bb;
                                    }
                                }
                                None => dst.copy_from_slice(src),
                            }
                        }
                    }
                }
            },
        );
        Some(out)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (w, x, m, bias);
        None
    }
}

/// A weight of integer blocks that the kernel multiplies: per row, 64-value chunks of int8
/// values in [`super::q8`]'s chunk order and one f16 scale per 32 values. Int8 (Q8_0-like)
/// weights and int4 (Q4_0-like, values `-8..=7`, unpacked to int8) both are.
pub trait IntBlocks: Sync {
    /// `(n, k)`: output rows, input width.
    fn dims(&self) -> (usize, usize);
    /// `k` rounded up to 64.
    fn padded_k(&self) -> usize;
    /// The scales, `[n][padded_k / 32]` bits of f16.
    fn scale_bits(&self) -> &[u16];
    /// Writes row `j`'s chunk `ch` (values `64 ch ..`, chunk order) as int8.
    fn chunk_i8(&self, j: usize, ch: usize, out: &mut [i8; 64]);
}

impl IntBlocks for Q8Matrix {
    fn dims(&self) -> (usize, usize) {
        Q8Matrix::dims(self)
    }
    fn padded_k(&self) -> usize {
        Q8Matrix::padded_k(self)
    }
    fn scale_bits(&self) -> &[u16] {
        self.raw_parts().1
    }
    fn chunk_i8(&self, j: usize, ch: usize, out: &mut [i8; 64]) {
        let kp = self.padded_k();
        out.copy_from_slice(&self.raw_parts().0[j * kp + ch * 64..j * kp + ch * 64 + 64]);
    }
}

/// Writes the strip of weight rows (output columns) `c0 .. c0 + 32` as two panels (see the
/// module docs; `panels`: `2 x kp x 16` bytes, panel 1 after panel 0) and their scales
/// (`[2][nb][16]` f32); columns past `n` get weight 0 (`128` offset) and scale 0.
fn pack_strip<W: IntBlocks + ?Sized>(w: &W, c0: usize, panels: &mut [u8], scales: &mut [f32]) {
    let (n, _) = w.dims();
    let kp = w.padded_k();
    let nb = kp / QK;
    let s = w.scale_bits();
    #[cfg(target_arch = "x86_64")]
    let simd = is_x86_feature_detected!("avx512f");
    let mut rows = [[0i8; 64]; 16];
    for p in 0..2 {
        let j0 = c0 + 16 * p;
        let cols = 16.min(n.saturating_sub(j0));
        let panel = &mut panels[p * kp * 16..(p + 1) * kp * 16];
        let sc = &mut scales[p * nb * 16..(p + 1) * nb * 16];
        for b in 0..nb {
            for r in 0..16 {
                sc[b * 16 + r] = if r < cols {
                    half::f16::from_bits(s[(j0 + r) * nb + b]).to_f32()
                } else {
                    0.0
                };
            }
        }
        for ch in 0..kp / 64 {
            for (r, row) in rows.iter_mut().enumerate() {
                if r < cols {
                    w.chunk_i8(j0 + r, ch, row);
                } else {
                    *row = [0; 64];
                }
            }
            let out = &mut panel[ch * 1024..(ch + 1) * 1024];
            #[cfg(target_arch = "x86_64")]
            if simd {
                // SAFETY: AVX-512 F detected above.
                unsafe { chunk_avx512(&rows, out) };
                continue;
            }
            chunk_plain(&rows, out);
        }
    }
}

/// Group of four (a 32-bit lane) `l` of a stored 64-value chunk is `k` group
/// `(l % 2) * 8 + l / 2` of that chunk (the chunk order of [`super::q8`]).
#[inline]
const fn group_of_lane(l: usize) -> usize {
    (l % 2) * 8 + l / 2
}

/// One chunk of 16 columns into its 16 panel rows (`out`: 1024 bytes), portable: byte
/// `4 c + i` of panel row `g` is value `4 g + i` of column `c`'s chunk plus 128.
fn chunk_plain(rows: &[[i8; 64]; 16], out: &mut [u8]) {
    for (c, chunk) in rows.iter().enumerate() {
        for l in 0..16 {
            let g = group_of_lane(l);
            for i in 0..4 {
                out[g * 64 + 4 * c + i] = (chunk[4 * l + i] as u8) ^ 0x80;
            }
        }
    }
}

/// [`chunk_plain`] with AVX-512: the 16 columns' 64 bytes are transposed as 16 x 16 groups of
/// four in registers and each panel row stored whole.
///
/// # Safety
/// AVX-512 F; `out` holds 1024 bytes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn chunk_avx512(rows: &[[i8; 64]; 16], out: &mut [u8]) {
    use std::arch::x86_64::*;
    debug_assert!(out.len() >= 1024);
    let flip = _mm512_set1_epi32(0x8080_8080u32 as i32);
    // SAFETY: each row is 64 bytes; the 16 panel rows stored are `out`'s 1024 bytes.
    unsafe {
        let v: [__m512i; 16] = std::array::from_fn(|r| _mm512_loadu_si512(rows[r].as_ptr().cast()));
        let t = super::amx::transpose16_epi32(v);
        for (l, o) in t.into_iter().enumerate() {
            _mm512_storeu_si512(
                out.as_mut_ptr().add(group_of_lane(l) * 64).cast(),
                _mm512_xor_si512(o, flip),
            );
        }
    }
}

/// What one kernel call reads and writes (pointers, checked by its caller).
struct Kernel {
    /// First activation row (`kp` int8 each), its scales and corrections (`nb` each).
    a: *const i8,
    kp: usize,
    s: *const f32,
    c: *const i32,
    nb: usize,
    /// The two panels (`kp x 16` bytes each, panel 1 after panel 0) and their scales.
    p: *const u8,
    sw: *const f32,
    /// `R` rows of 32 f32.
    out: *mut f32,
}

/// `R` activation rows x 32 columns: per block, eight `vpdpbusd` per row and panel into an
/// integer accumulator started at the row's offset correction, then scaled into f32.
///
/// # Safety
/// AVX-512 F, BW and VNNI; the pointers of `k` cover `R` rows as documented there.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn rows_vnni<const R: usize>(k: &Kernel) {
    use std::arch::x86_64::*;
    let (kp, nb) = (k.kp, k.nb);
    let p1 = kp * 16;
    let sw1 = nb * 16;
    let mut f0 = [_mm512_setzero_ps(); R];
    let mut f1 = [_mm512_setzero_ps(); R];
    // SAFETY (whole function): block `b < nb` reads panel rows `8 b .. 8 b + 8 < kp / 4` of
    // both panels, bytes `32 b .. 32 b + 32 <= kp` of each row and its scale / correction `b`.
    unsafe {
        for b in 0..nb {
            let mut i0: [__m512i; R] =
                std::array::from_fn(|r| _mm512_set1_epi32(*k.c.add(r * nb + b)));
            let mut i1 = i0;
            for g in 8 * b..8 * b + 8 {
                let w0 = _mm512_loadu_si512(k.p.add(g * 64).cast());
                let w1 = _mm512_loadu_si512(k.p.add(p1 + g * 64).cast());
                for r in 0..R {
                    let x =
                        _mm512_set1_epi32(k.a.add(r * kp + 4 * g).cast::<i32>().read_unaligned());
                    i0[r] = _mm512_dpbusd_epi32(i0[r], w0, x);
                    i1[r] = _mm512_dpbusd_epi32(i1[r], w1, x);
                }
            }
            let d0 = _mm512_loadu_ps(k.sw.add(b * 16));
            let d1 = _mm512_loadu_ps(k.sw.add(sw1 + b * 16));
            for r in 0..R {
                let sx = _mm512_set1_ps(*k.s.add(r * nb + b));
                f0[r] = _mm512_fmadd_ps(_mm512_cvtepi32_ps(i0[r]), _mm512_mul_ps(d0, sx), f0[r]);
                f1[r] = _mm512_fmadd_ps(_mm512_cvtepi32_ps(i1[r]), _mm512_mul_ps(d1, sx), f1[r]);
            }
        }
        for r in 0..R {
            _mm512_storeu_ps(k.out.add(r * 32), f0[r]);
            _mm512_storeu_ps(k.out.add(r * 32 + 16), f1[r]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::q8::tests::rand_vec;

    /// The products the kernel takes, in f64: the quantized activations (portable rule) times
    /// the dequantized weight `wd` (`[n, k]`, padded width `kp`).
    fn reference(
        wd: &[f32],
        (n, k, kp): (usize, usize, usize),
        x: &[f32],
        m: usize,
        bias: Option<&[f32]>,
    ) -> Vec<f64> {
        let a = quantize(x, m, k, kp, false);
        let nb = kp / QK;
        let mut out = vec![0f64; m * n];
        for r in 0..m {
            for j in 0..n {
                let mut acc = 0f64;
                for kk in 0..k {
                    let xs = a.s[r * nb + kk / QK] as f64;
                    acc += a.q[r * kp + kk] as f64 * xs * wd[j * k + kk] as f64;
                }
                out[r * n + j] = acc + bias.map_or(0.0, |b| b[j] as f64);
            }
        }
        out
    }

    /// (largest |want - got|, largest |want|).
    fn max_err(want: &[f64], got: &[f32]) -> (f64, f64) {
        let scale = want.iter().fold(0f64, |a, v| a.max(v.abs()));
        let err = want
            .iter()
            .zip(got)
            .fold(0f64, |a, (p, &q)| a.max((p - q as f64).abs()));
        (err, scale)
    }

    #[test]
    fn simd_quantization_gives_the_plain_bits() {
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bw") {
            let mut v = rand_vec(32 * 40, 3, 2.0);
            // Exact halves after scaling (amax 127 makes id = 1), zeros, a block of zeros.
            for (i, x) in v[..32].iter_mut().enumerate() {
                *x = if i == 0 {
                    127.0
                } else {
                    (i as f32 - 16.0) + 0.5
                };
            }
            v[64..96].fill(0.0);
            for b in 0..40 {
                let blk = &v[b * 32..(b + 1) * 32];
                let (mut qa, mut qb) = ([0i8; 32], [0i8; 32]);
                let ra = quantize_activation_block(blk, &mut qa);
                // SAFETY: features detected; 32 values and bytes.
                let rb = unsafe { quantize_block_avx512(blk, &mut qb) };
                assert_eq!(
                    (ra.0.to_bits(), ra.1, qa),
                    (rb.0.to_bits(), rb.1, qb),
                    "block {b}"
                );
            }
        }
    }

    #[test]
    fn plain_and_simd_panels_agree() {
        for (n, k) in [(16, 128), (7, 200), (16, 64), (40, 64)] {
            let w = Q8Matrix::quantize(&rand_vec(n * k, 8, 0.1), n, k);
            let kp = w.padded_k();
            let nb = kp / QK;
            let mut panels = vec![1u8; 32 * kp];
            let mut scales = vec![1f32; 32 * nb];
            pack_strip(&w, 0, &mut panels, &mut scales);
            // Column c's value kk + 128 is at panel c / 16, row kk / 4, byte 4 (c % 16) + kk % 4;
            // columns past n hold 128 and scale 0.
            let mut d = vec![0f32; n * k];
            w.dequantize_rows(0, &mut d);
            for c in 0..32 {
                let panel = &panels[(c / 16) * kp * 16..];
                for kk in 0..kp {
                    let v = panel[(kk / 4) * 64 + 4 * (c % 16) + kk % 4] as i32 - 128;
                    let sc = scales[(c / 16) * nb * 16 + (kk / QK) * 16 + c % 16];
                    if c >= n || kk >= k {
                        assert!(v == 0 && (c < n || sc == 0.0), "col {c}, k {kk}: padding");
                    } else {
                        assert_eq!(v as f32 * sc, d[c * k + kk], "col {c}, k {kk}");
                    }
                }
            }
            #[cfg(target_arch = "x86_64")]
            if is_x86_feature_detected!("avx512f") {
                let mut rows = [[0i8; 64]; 16];
                for (r, row) in rows.iter_mut().enumerate().take(n.min(16)) {
                    w.chunk_i8(r, 0, row);
                }
                let (mut a, mut b) = (vec![0u8; 1024], vec![1u8; 1024]);
                chunk_plain(&rows, &mut a);
                // SAFETY: AVX-512 F detected; 1024 bytes.
                unsafe { chunk_avx512(&rows, &mut b) };
                assert_eq!(a, b, "{n} x {k}");
            }
        }
    }

    #[test]
    fn products_match_the_quantized_reference() {
        if !available() {
            eprintln!("no AVX-512 VNNI: nothing to test");
            return;
        }
        for (m, k, n) in [
            (1, 64, 32),
            (6, 2048, 64),
            (13, 300, 50),
            (40, 256, 70),
            (100, 1000, 33),
            (7, 96, 300),
        ] {
            let w = Q8Matrix::quantize(&rand_vec(n * k, 5, 0.05), n, k);
            let x = rand_vec(m * k, 9, 1.0);
            let b = rand_vec(n, 4, 1.0);
            let mut wd = vec![0f32; n * k];
            w.dequantize_rows(0, &mut wd);
            let want = reference(&wd, (n, k, w.padded_k()), &x, m, Some(&b));
            let got = matmul(&w, &x, m, Some(&b)).unwrap();
            let (err, scale) = max_err(&want, &got);
            // Integer block dots are exact; what is left is f32 rounding of the scaled sums.
            assert!(err <= 1e-5 * scale, "{m}x{k}x{n}: {err} of {scale}");
            // Each row is the decode kernels' result for that row (same quantization, same
            // exact block dots; only the f32 summation differs).
            let few = w.matvec(&x[..k], 1, Some(&b));
            let e1 = few
                .iter()
                .zip(&got[..n])
                .fold(0f32, |a, (p, q)| a.max((p - q).abs()));
            assert!(e1 as f64 <= 1e-5 * scale, "row 0 vs matvec: {e1}");
        }
    }

    #[test]
    fn int4_products_match_the_quantized_reference() {
        if !available() {
            eprintln!("no AVX-512 VNNI: nothing to test");
            return;
        }
        use crate::kernels::q4::Q4Matrix;
        for (m, k, n) in [(1, 64, 32), (13, 300, 50), (40, 256, 70)] {
            let w = Q4Matrix::quantize(&rand_vec(n * k, 5, 0.05), n, k);
            let x = rand_vec(m * k, 9, 1.0);
            let mut wd = vec![0f32; n * k];
            w.dequantize_rows(0, &mut wd);
            let want = reference(&wd, (n, k, IntBlocks::padded_k(&w)), &x, m, None);
            let got = matmul(&w, &x, m, None).unwrap();
            let (err, scale) = max_err(&want, &got);
            assert!(err <= 1e-5 * scale, "{m}x{k}x{n}: {err} of {scale}");
        }
    }
}
