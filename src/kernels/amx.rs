//! The bf16 matmul of the many-row linears (vision tower, prefill): Intel AMX tiles, or
//! AVX512-BF16 dot products where the CPU has those but no AMX; opt-in.
//!
//! On CPU the vision tower and the prefill are compute-bound f32 gemms (~100 GFLOP/s on two
//! cores), and they cost the same per image whatever the batch size, so they bound what
//! batching can win. Sapphire Rapids and later Xeons have AMX: `tdpbf16ps` multiplies a
//! 16 x 32 bf16 tile by a 32 x 16 one into 16 x 16 f32 accumulators, ~16x the f32 FMA rate.
//! AMD Zen 4 / Zen 5 (and Cooper Lake) have AVX512-BF16 instead: `vdpbf16ps` does 32
//! bf16 multiply-adds per instruction, 2x an f32 FMA ([`super::dpbf16`]). With the path
//! enabled (`set_enabled`: the server's default `--cpu-matmul auto` where the CPU has either,
//! or `bf16`), a linear with more than [`super::cpu::MAX_CHUNKED_ROWS`] rows rounds its input
//! and weight to bf16 (what a bf16 checkpoint holds anyway) and accumulates in f32; decode
//! steps keep the f32 mat-vec. Off in the library unless switched on: the parity tests
//! compare f32 against `transformers` at 1e-4.
//!
//! The weight is packed once, on first use, into the tile layout `tdpbf16ps` reads (pairs of
//! consecutive `k` interleaved per output column, one 1 KiB tile per 16 columns x 32 `k`),
//! which is also the layout `vdpbf16ps` wants (one 64-byte row = 16 columns' pairs).

use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};

use rayon::prelude::*;

use super::SendPtr;

static ENABLED: AtomicBool = AtomicBool::new(false);

/// The instructions a bf16 many-row matmul runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// AMX tiles (`tdpbf16ps`).
    Amx,
    /// AVX-512 BF16 dot products (`vdpbf16ps`).
    Avx512Bf16,
}

impl Backend {
    /// The name logged and printed by the benches.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Amx => "amx-bf16",
            Backend::Avx512Bf16 => "avx512-bf16",
        }
    }

    /// Whether this CPU (and kernel) can run it.
    pub fn available(self) -> bool {
        match self {
            Backend::Amx => amx_available(),
            Backend::Avx512Bf16 => super::dpbf16::available(),
        }
    }
}

/// The best backend this CPU has: AMX, else AVX512-BF16, else none.
pub fn backend() -> Option<Backend> {
    [Backend::Amx, Backend::Avx512Bf16]
        .into_iter()
        .find(|b| b.available())
}

/// Whether this CPU can run the bf16 path at all ([`backend`] is some).
pub fn available() -> bool {
    backend().is_some()
}

/// Whether this CPU and kernel let the process use AMX bf16 (asked once; the first call
/// requests the tile-data permission from Linux).
fn amx_available() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(detect)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> bool {
    // CPUID.(EAX=7,ECX=0):EDX bit 22 = AMX-BF16, bit 24 = AMX-TILE.
    let edx = std::arch::x86_64::__cpuid_count(7, 0).edx;
    if edx & (1 << 22) == 0 || edx & (1 << 24) == 0 {
        return false;
    }
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: a plain syscall with integer arguments.
    let r = unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_REQ_XCOMP_PERM,
            XFEATURE_XTILEDATA,
        )
    };
    r == 0
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> bool {
    false
}

/// Turns the AMX path on or off for the whole process; `Err` when asked on a CPU without it.
pub fn set_enabled(on: bool) -> Result<(), String> {
    if on && !available() {
        return Err("this CPU (or kernel) has neither AMX nor AVX512-BF16".into());
    }
    ENABLED.store(on, Ordering::Relaxed);
    Ok(())
}

/// Sets the path as `--cpu-matmul` asks: `None` (auto) turns it on where this CPU has a
/// backend, `Some(on)` forces it (`Err` for `Some(true)` on a CPU with none). Returns the
/// backend the many-row linears now use (`None`: f32).
pub fn configure(want: Option<bool>) -> Result<Option<Backend>, String> {
    let on = want.unwrap_or_else(available);
    set_enabled(on)?;
    Ok(backend().filter(|_| on))
}

/// Whether many-row linears use the bf16 path now.
pub fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// f32 -> bf16, round to nearest even (inputs here are finite).
#[inline]
fn bf16(v: f32) -> u16 {
    let b = v.to_bits();
    ((b + 0x7FFF + ((b >> 16) & 1)) >> 16) as u16
}

/// [`bf16`] over a row, vectorized (the same bits on every path).
fn bf16_row(src: &[f32], dst: &mut [u16]) {
    #[inline(always)]
    fn body(src: &[f32], dst: &mut [u16]) {
        for (d, &v) in dst.iter_mut().zip(src) {
            *d = bf16(v);
        }
    }
    multiversion!(body(src: &[f32], dst: &mut [u16]) -> ())
}

/// A `[n, k]` weight in `tdpbf16ps` B-tile layout, zero-padded to whole tiles
/// (`n` to 32 columns, `k` to 32).
#[derive(Debug)]
pub struct PackedBf16 {
    n: usize,
    k: usize,
    /// Tile `(nb, kc)` (16 columns, 32 `k`) at `(nb * kp / 32 + kc) * 512`: row `p` holds,
    /// per column `c`, `w[16 nb + c][32 kc + 2 p]` and `w[..][32 kc + 2 p + 1]`.
    data: Vec<u16>,
}

impl PackedBf16 {
    pub fn pack(w: &[f32], n: usize, k: usize) -> Self {
        let np = n.div_ceil(32) * 32;
        let kp = k.div_ceil(32) * 32;
        let kcs = kp / 32;
        let mut data = vec![0u16; np * kp];
        data.par_chunks_mut(kcs * 512)
            .enumerate()
            .for_each(|(nb, tiles)| {
                for c in 0..16 {
                    let col = nb * 16 + c;
                    if col >= n {
                        break;
                    }
                    let wr = &w[col * k..(col + 1) * k];
                    for (kk, &v) in wr.iter().enumerate() {
                        let (kc, r) = (kk / 32, kk % 32);
                        tiles[kc * 512 + (r / 2) * 32 + c * 2 + (r % 2)] = bf16(v);
                    }
                }
            });
        PackedBf16 { n, k, data }
    }

    pub fn dims(&self) -> (usize, usize) {
        (self.n, self.k)
    }
}

/// The tile configuration: palette 1, tiles 0-7 all 16 rows x 64 bytes.
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

const CONFIG: TileConfig = TileConfig {
    palette: 1,
    start_row: 0,
    reserved: [0; 14],
    colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
    rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
};

/// One 32 x 32 output block: `c[0..32][0..32] = a[0..32][0..kp] . b-tiles`, tiles 0-3 as
/// accumulators, 4-5 for the two A row-tiles, 6-7 for the two B column-tiles.
///
/// # Safety
/// AMX is available and permitted (`available()`), the tile config is loaded on this thread;
/// `a` points at 32 rows of `a_stride` bytes with `kp` bf16 each, `b0` / `b1` at `kp / 32`
/// consecutive 1 KiB tiles, `c` at 32 rows of `c_stride` bytes with 32 f32 each. All 32 rows
/// are computed (`_rows`, the rows the caller keeps, is for the AVX512-BF16 block).
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
unsafe fn block32(
    a: *const u16,
    a_stride: usize,
    b0: *const u16,
    b1: *const u16,
    kp: usize,
    c: *mut f32,
    c_stride: usize,
    _rows: usize,
) {
    use std::arch::asm;
    let a1 = a.wrapping_byte_add(16 * a_stride);
    // SAFETY: by the contract above; the tile registers are not touched by compiled code.
    unsafe {
        asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            options(nostack)
        );
        for kc in 0..kp / 32 {
            asm!(
                "tileloadd tmm4, [{a0} + {sa}*1]",
                "tileloadd tmm5, [{a1} + {sa}*1]",
                "tileloadd tmm6, [{b0} + {sb}*1]",
                "tileloadd tmm7, [{b1} + {sb}*1]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                a0 = in(reg) a.add(kc * 32),
                a1 = in(reg) a1.add(kc * 32),
                b0 = in(reg) b0.add(kc * 512),
                b1 = in(reg) b1.add(kc * 512),
                sa = in(reg) a_stride,
                sb = in(reg) 64usize,
                options(nostack, readonly),
            );
        }
        let c1 = c.byte_add(16 * c_stride);
        asm!(
            "tilestored [{c0} + {sc}*1], tmm0",
            "tilestored [{c0b} + {sc}*1], tmm1",
            "tilestored [{c1} + {sc}*1], tmm2",
            "tilestored [{c1b} + {sc}*1], tmm3",
            c0 = in(reg) c,
            c0b = in(reg) c.add(16),
            c1 = in(reg) c1,
            c1b = in(reg) c1.add(16),
            sc = in(reg) c_stride,
            options(nostack),
        );
    }
}

thread_local! {
    /// The bf16 copy of the activations, reused across calls on this thread.
    static A_SCRATCH: std::cell::RefCell<Vec<u16>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `x [m, k] @ w^T (+ bias)` -> `[m, n]` on the best [`backend`]; `None` when there is none.
pub fn matmul(x: &[f32], m: usize, w: &PackedBf16, bias: Option<&[f32]>) -> Option<Vec<f32>> {
    matmul_on(backend()?, x, m, w, bias)
}

/// [`matmul`] on a given backend; `None` when this CPU cannot run it.
pub fn matmul_on(
    be: Backend,
    x: &[f32],
    m: usize,
    w: &PackedBf16,
    bias: Option<&[f32]>,
) -> Option<Vec<f32>> {
    run(be, x, m, Weights::Packed(w), bias)
}

/// `x [m, k] @ w^T (+ bias)` for an `[n, k]` weight held in another format that writes its
/// rows as f32 (`rows_f32(j0, out)`: rows `j0..j0 + out.len() / k`, as
/// [`super::q8::HostMatrix::dequantize_rows`]: `--weights int8` / `int4`), on the best
/// [`backend`], with no packed copy of the weight kept: each task writes the 32 rows of the
/// strip it computes, packs them rounded to bf16 (so the weights meet bf16 rounding on top of
/// their own) and multiplies all its rows with them. `None` when there is no backend.
///
/// `pack(c0, kp, strip)`, where given, writes the strip of rows `c0..c0 + 32` itself (zeros
/// past `n` and `k` included) with the same bits as writing, rounding and packing the f32
/// rows, and says whether it did (e.g. int8 with AVX-512: dequantized and rounded 16 values at
/// a time); otherwise the f32 rows are used.
pub fn matmul_rows_f32(
    x: &[f32],
    m: usize,
    (n, k): (usize, usize),
    rows_f32: &(dyn Fn(usize, &mut [f32]) + Sync),
    pack: Option<&StripPacker<'_>>,
    bias: Option<&[f32]>,
) -> Option<Vec<f32>> {
    run(
        backend()?,
        x,
        m,
        Weights::Rows {
            n,
            k,
            rows_f32,
            pack,
        },
        bias,
    )
}

/// Writes a bf16 strip straight from a weight's own format: `(c0, kp, strip) -> done`
/// ([`matmul_rows_f32`]).
pub type StripPacker<'a> = dyn Fn(usize, usize, &mut [u16]) -> bool + Sync + 'a;

/// `x [m, k] @ w^T (+ bias)` for a row-major bf16 `w [n, k]` as stored (a bf16 checkpoint's
/// matrix, memory-mapped: `--weights bf16`) on `be`, with no packed copy of the weight kept:
/// as [`matmul_rows_f32`], but its strips are packed from the stored bits themselves. `None`
/// when this CPU cannot run `be`.
pub fn matmul_rows_on(
    be: Backend,
    x: &[f32],
    m: usize,
    w: &[half::bf16],
    n: usize,
    k: usize,
    bias: Option<&[f32]>,
) -> Option<Vec<f32>> {
    assert_eq!(w.len(), n * k, "weight of {n} x {k}");
    // SAFETY: `bf16` is a transparent `u16`: same size and alignment, every bit pattern valid.
    let bits = unsafe { std::slice::from_raw_parts(w.as_ptr().cast::<u16>(), w.len()) };
    run(be, x, m, Weights::Bits { bits, n, k }, bias)
}

/// Where a matmul's weight comes from.
#[derive(Clone, Copy)]
enum Weights<'a> {
    /// Packed once ([`PackedBf16`]).
    Packed(&'a PackedBf16),
    /// Row-major `[n, k]` bf16 bits, packed per 32-column strip as it is used.
    Bits { bits: &'a [u16], n: usize, k: usize },
    /// `[n, k]` rows written as f32 on demand, rounded to bf16 and packed per 32-column strip
    /// as it is used.
    Rows {
        n: usize,
        k: usize,
        rows_f32: &'a (dyn Fn(usize, &mut [f32]) + Sync),
        pack: Option<&'a StripPacker<'a>>,
    },
}

impl Weights<'_> {
    fn dims(&self) -> (usize, usize) {
        match *self {
            Weights::Packed(p) => (p.n, p.k),
            Weights::Bits { n, k, .. } | Weights::Rows { n, k, .. } => (n, k),
        }
    }
}

/// Packs rows `c0..c0 + 32` of a [`Weights::Bits`] / [`Weights::Rows`] weight into `strip`
/// (two 16-column panels of `kp / 2` rows of 32 values: [`PackedBf16`]'s layout), zeros past
/// `n` and `k`; `wf` (32 x `k` f32) holds the rows of a `Rows` weight on the way.
fn pack_strip(w: Weights<'_>, kp: usize, c0: usize, wf: &mut [f32], strip: &mut [u16]) {
    if let Weights::Rows { pack: Some(p), .. } = w
        && p(c0, kp, strip)
    {
        return;
    }
    let (n, k) = w.dims();
    let cv = 32.min(n.saturating_sub(c0));
    if let Weights::Bits { bits, .. } = w
        && pack_bits_avx512(&bits[c0 * k..(c0 + cv) * k], k, kp, strip)
    {
        return;
    }
    strip.fill(0);
    if let Weights::Rows { rows_f32, .. } = w {
        rows_f32(c0, &mut wf[..cv * k]);
    }
    // Pair `q` of a row: `k` values 2q, 2q + 1 (a lone last one with a zero).
    let pair = |c: usize, q: usize| -> [u16; 2] {
        let get = |i: usize| match w {
            Weights::Bits { bits, .. } => bits[(c0 + c) * k + i],
            Weights::Rows { .. } => bf16(wf[c * k + i]),
            Weights::Packed(_) => unreachable!("a packed weight has no strips to pack"),
        };
        [get(2 * q), if 2 * q + 1 < k { get(2 * q + 1) } else { 0 }]
    };
    // Pair by pair, each panel row (16 columns, 64 bytes) written in one go: written column
    // by column, every 4-byte store touched another cache line.
    for (p, panel) in strip.chunks_exact_mut(kp * 16).enumerate() {
        let cols = cv.saturating_sub(p * 16).min(16);
        if cols == 0 {
            break;
        }
        for (q, prow) in panel.chunks_exact_mut(32).take(k.div_ceil(2)).enumerate() {
            for (c, dst) in prow.chunks_exact_mut(2).take(cols).enumerate() {
                dst.copy_from_slice(&pair(p * 16 + c, q));
            }
        }
    }
}

/// [`pack_strip`] of `rows` (row-major bf16 bits, `k` each, at most 32 rows) with AVX-512:
/// a row's pairs are already adjacent (one u32 each), so 16 of them are loaded at once and
/// scattered to their panel rows. `false` without AVX-512 F.
fn pack_bits_avx512(rows: &[u16], k: usize, kp: usize, strip: &mut [u16]) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        if !std::is_x86_feature_detected!("avx512f") {
            return false;
        }
        let cv = rows.len() / k.max(1);
        assert!(cv <= 32 && rows.len() == cv * k && strip.len() == 32 * kp && kp >= k);
        if cv < 32 || !k.is_multiple_of(32) {
            strip.fill(0);
        }
        for (p, panel) in strip.chunks_exact_mut(kp * 16).enumerate() {
            let panel_rows = &rows[(16 * p).min(cv) * k..(16 * p + 16).min(cv) * k];
            if panel_rows.len() == 16 * k {
                // SAFETY: AVX-512 F detected; 16 rows of `k`, and `panel` holds `kp / 2 >=
                // k.div_ceil(2)` rows of 16 u32.
                unsafe { bits_panel16_avx512(panel_rows, k, panel) };
                continue;
            }
            for (c, row) in panel_rows.chunks_exact(k).enumerate() {
                // SAFETY: AVX-512 F detected; reads stay in `row` (16 whole pairs per step,
                // the rest scalar) and every pair index written is below `k / 2 + 1 <= kp /
                // 2`, in `panel` (`kp / 2` rows of 16 u32).
                unsafe { bits_row_avx512(row, c, panel) };
            }
        }
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (rows, k, kp, strip);
        false
    }
}

/// A whole panel of [`pack_bits_avx512`]: 16 rows (its columns) of `k` at once. Sixteen
/// pairs of each row are loaded and the 16 x 16 block of u32 pairs is transposed in registers,
/// so every store writes a whole 64-byte panel row (a scatter per row, as in
/// [`bits_row_avx512`], took about 8 % of a 3B bf16 prefill on Zen 4).
///
/// # Safety
/// AVX-512 F; `rows` holds 16 rows of `k`, `panel` at least `k.div_ceil(2)` rows of 16 u32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn bits_panel16_avx512(rows: &[u16], k: usize, panel: &mut [u16]) {
    use std::arch::x86_64::*;
    debug_assert!(rows.len() == 16 * k && panel.len() >= k.div_ceil(2) * 32);
    let pairs = k / 2;
    let base = panel.as_mut_ptr().cast::<i32>();
    let mut q = 0;
    // SAFETY (whole function): see the contract; `q + 16 <= pairs` for every vector load, so
    // row `r`'s load covers values `2q .. 2q + 32 <= k` of it, and the 16 panel rows stored
    // are `q .. q + 16 <= k / 2`.
    unsafe {
        while q + 16 <= pairs {
            let v: [__m512i; 16] = std::array::from_fn(|r| {
                _mm512_loadu_si512(rows.as_ptr().add(r * k + 2 * q).cast())
            });
            let out = transpose16_epi32(v);
            for (i, o) in out.into_iter().enumerate() {
                _mm512_storeu_si512(base.add((q + i) * 16).cast(), o);
            }
            q += 16;
        }
        for r in 0..16 {
            let row = &rows[r * k..(r + 1) * k];
            for qq in q..k.div_ceil(2) {
                let lo = row[2 * qq] as u32;
                let hi = row.get(2 * qq + 1).map_or(0, |&h| h as u32);
                *base.add(qq * 16 + r) = (lo | (hi << 16)) as i32;
            }
        }
    }
}

/// A 16 x 16 transpose of 32-bit elements in registers: lane `r` of output `i` is lane `i` of
/// input `r` (the bf16 strips' pairs here, the int8 panels' groups of four in [`super::q8mm`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(super) fn transpose16_epi32(
    v: [std::arch::x86_64::__m512i; 16],
) -> [std::arch::x86_64::__m512i; 16] {
    use std::arch::x86_64::*;
    // Within 128-bit lanes: pairs of rows interleaved, then quads.
    let t: [__m512i; 16] = std::array::from_fn(|i| {
        let (a, b) = (v[i & !1], v[i | 1]);
        if i % 2 == 0 {
            _mm512_unpacklo_epi32(a, b)
        } else {
            _mm512_unpackhi_epi32(a, b)
        }
    });
    // u[4 g + m], lane L: element 4 L + m of rows 4 g .. 4 g + 4.
    let u: [__m512i; 16] = std::array::from_fn(|i| {
        let (g, m) = (i / 4, i % 4);
        let (a, b) = (t[4 * g + (m / 2)], t[4 * g + 2 + (m / 2)]);
        if m % 2 == 0 {
            _mm512_unpacklo_epi64(a, b)
        } else {
            _mm512_unpackhi_epi64(a, b)
        }
    });
    // Across lanes: output 4 L + m gathers lane L of u[m], u[4 + m], u[8 + m], u[12 + m].
    let mut out = [_mm512_setzero_si512(); 16];
    for m in 0..4 {
        let x0 = _mm512_shuffle_i32x4::<0x44>(u[m], u[4 + m]);
        let x1 = _mm512_shuffle_i32x4::<0xEE>(u[m], u[4 + m]);
        let y0 = _mm512_shuffle_i32x4::<0x44>(u[8 + m], u[12 + m]);
        let y1 = _mm512_shuffle_i32x4::<0xEE>(u[8 + m], u[12 + m]);
        out[m] = _mm512_shuffle_i32x4::<0x88>(x0, y0);
        out[4 + m] = _mm512_shuffle_i32x4::<0xDD>(x0, y0);
        out[8 + m] = _mm512_shuffle_i32x4::<0x88>(x1, y1);
        out[12 + m] = _mm512_shuffle_i32x4::<0xDD>(x1, y1);
    }
    out
}

/// One row of [`pack_bits_avx512`] into column `col` of `panel`.
///
/// # Safety
/// AVX-512 F; `panel` holds at least `(row.len() + 1) / 2` rows of 16 u32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn bits_row_avx512(row: &[u16], col: usize, panel: &mut [u16]) {
    use std::arch::x86_64::*;
    let k = row.len();
    let pairs = k / 2;
    let base = panel.as_mut_ptr().cast::<i32>();
    // SAFETY (whole function): see the caller; `q + 16 <= pairs` for every vector load.
    unsafe {
        let step = _mm512_setr_epi32(
            0, 16, 32, 48, 64, 80, 96, 112, 128, 144, 160, 176, 192, 208, 224, 240,
        );
        let mut q = 0;
        while q + 16 <= pairs {
            let v = _mm512_loadu_si512(row.as_ptr().add(2 * q).cast());
            let idx = _mm512_add_epi32(step, _mm512_set1_epi32((q * 16 + col) as i32));
            _mm512_i32scatter_epi32::<4>(base, idx, v);
            q += 16;
        }
        while q < k.div_ceil(2) {
            let lo = row[2 * q] as u32;
            let hi = row.get(2 * q + 1).map_or(0, |&h| h as u32);
            *base.add(q * 16 + col) = (lo | (hi << 16)) as i32;
            q += 1;
        }
    }
}

/// Prefetches `data` into L2, one request per 64-byte line.
#[inline]
fn prefetch_l2(data: Option<&[u16]>) {
    #[cfg(target_arch = "x86_64")]
    if let Some(d) = data {
        for line in d.chunks(32) {
            // SAFETY: a prefetch is a hint; the address lies inside `d`.
            unsafe {
                std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T1 }>(
                    line.as_ptr().cast(),
                )
            };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = data;
}

/// The shared driver: activations to bf16 (rows padded to 32, `k` to 32), then tasks of
/// rows x columns computed as 32 x 32 blocks on `be`.
fn run(be: Backend, x: &[f32], m: usize, w: Weights<'_>, bias: Option<&[f32]>) -> Option<Vec<f32>> {
    #[cfg(target_arch = "x86_64")]
    {
        if !be.available() {
            return None;
        }
        #[allow(clippy::type_complexity)]
        let block: unsafe fn(
            *const u16,
            usize,
            *const u16,
            *const u16,
            usize,
            *mut f32,
            usize,
            usize,
        ) = match be {
            Backend::Amx => block32,
            Backend::Avx512Bf16 => super::dpbf16::block32,
        };
        let (n, k) = w.dims();
        let (np, kp) = (n.div_ceil(32) * 32, k.div_ceil(32) * 32);
        assert_eq!(x.len(), m * k);
        let mp = m.div_ceil(32) * 32;
        let kcs = kp / 32;
        let mut out = vec![0f32; m * n];
        let mut run = |a: &mut Vec<u16>| {
            // Activations in bf16, rows padded to 32 and `k` to `kp` with zeros; the buffer is
            // kept per thread so its pages are not faulted in again for every call.
            // Every element is written below (values or padding zeros), so no zero-fill first.
            a.resize(mp * kp, 0);
            a.par_chunks_mut(kp).enumerate().for_each(|(r, row)| {
                if r < m {
                    bf16_row(&x[r * k..(r + 1) * k], &mut row[..k]);
                    row[k..].fill(0);
                } else {
                    row.fill(0);
                }
            });
            // Tasks of up to 256 rows x 256 columns, so a task's A rows and B columns stay in
            // L2 while its 32 x 32 blocks are computed.
            // A weight in strips is packed per task, so its tasks take every row (one packing
            // per strip) and fewer columns (enough tasks for the threads).
            let (mc, nc_cols) = match w {
                Weights::Packed(_) => (256, 256),
                Weights::Bits { .. } | Weights::Rows { .. } => (mp, 128),
            };
            let (mgs, ncs) = (mp.div_ceil(mc), np.div_ceil(nc_cols));
            let optr = SendPtr(out.as_mut_ptr());
            let a = &*a;
            // A strip's buffers (32 x kp bf16, 32 x k f32) are made once per rayon job, not
            // per task.
            let buffers = || match w {
                Weights::Packed(_) => (Vec::new(), Vec::new()),
                Weights::Bits { .. } => (vec![0u16; 32 * kp], Vec::new()),
                Weights::Rows { .. } => (vec![0u16; 32 * kp], vec![0f32; 32 * k]),
            };
            (0..mgs * ncs).into_par_iter().for_each_init(buffers, |(strip, wf), t| {
                let (mg, nc) = (t / ncs, t % ncs);
                let op = &optr;
                let mut scratch = [0f32; 32 * 32];
                // SAFETY: the backend is available (checked above); for AMX the config is
                // loaded on this thread before any tile instruction. `a` has `mp` rows of
                // `kp`, the packed weight `np / 16` column tiles of `kcs` tiles each (a strip
                // two of them); a whole 32 x 32 block is stored straight into `out` (`m` rows
                // of `n`) only when it lies inside it, otherwise into `scratch` and copied.
                // Tasks write disjoint blocks.
                unsafe {
                    if be == Backend::Amx {
                        std::arch::asm!("ldtilecfg [{}]", in(reg) &CONFIG, options(nostack, readonly));
                    }
                    for nb2 in (nc * nc_cols / 32)..((nc + 1) * nc_cols / 32).min(np / 32) {
                        let (c0, cv) = (nb2 * 32, 32.min(n.saturating_sub(nb2 * 32)));
                        let (b0, b1) = match w {
                            Weights::Packed(p) => (
                                p.data.as_ptr().add((2 * nb2) * kcs * 512),
                                p.data.as_ptr().add((2 * nb2 + 1) * kcs * 512),
                            ),
                            Weights::Bits { .. } | Weights::Rows { .. } => {
                                pack_strip(w, kp, c0, wf, strip);
                                (strip.as_ptr(), strip.as_ptr().add(kcs * 512))
                            }
                        };
                        // The next strip's stored rows (contiguous) are prefetched into L2
                        // a slice per row block while this one computes: packed from a
                        // memory-mapped checkpoint, its rows (one 4 KB page each at k = 2048)
                        // otherwise come from DRAM as 16 page-sized streams at once, which the
                        // hardware prefetchers do not cover.
                        let mbs = (mg * mc / 32)..((mg + 1) * mc / 32).min(mp / 32);
                        let next: &[u16] = match w {
                            Weights::Bits { bits, .. }
                                if nb2 + 1 < ((nc + 1) * nc_cols / 32).min(np / 32) =>
                            {
                                let c1 = c0 + 32;
                                &bits[c1 * k..(c1 + 32).min(n) * k]
                            }
                            _ => &[],
                        };
                        let per_block = next.len().div_ceil(mbs.len().max(1) * 32) * 32;
                        for mb in mbs.clone() {
                            prefetch_l2(next.chunks(per_block.max(32)).nth(mb - mbs.start));
                            let arow = a.as_ptr().add(mb * 32 * kp);
                            let (r0, rv) = (mb * 32, 32.min(m - mb * 32));
                            if rv == 32 && cv == 32 {
                                let dst = op.0.add(r0 * n + c0);
                                block(arow, kp * 2, b0, b1, kp, dst, n * 4, 32);
                                if let Some(b) = bias {
                                    for r in 0..32 {
                                        let row =
                                            std::slice::from_raw_parts_mut(dst.add(r * n), 32);
                                        for (v, &bb) in row.iter_mut().zip(&b[c0..c0 + 32]) {
                                            *v += bb;
                                        }
                                    }
                                }
                            } else {
                                block(arow, kp * 2, b0, b1, kp, scratch.as_mut_ptr(), 128, rv);
                                for r in 0..rv {
                                    let row = std::slice::from_raw_parts_mut(
                                        op.0.add((r0 + r) * n + c0),
                                        cv,
                                    );
                                    for (j, v) in row.iter_mut().enumerate() {
                                        *v = scratch[r * 32 + j] + bias.map_or(0.0, |b| b[c0 + j]);
                                    }
                                }
                            }
                        }
                    }
                    if be == Backend::Amx {
                        std::arch::asm!("tilerelease", options(nostack));
                    }
                }
            });
        };
        // A rayon worker waiting inside `run` may pick up another matmul on the same thread;
        // that one gets a fresh buffer instead of the (borrowed) per-thread one.
        A_SCRATCH.with(|cell| match cell.try_borrow_mut() {
            Ok(mut a) => run(&mut a),
            Err(_) => run(&mut Vec::new()),
        });
        Some(out)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (be, x, m, w, bias);
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reference with the same bf16 rounding of both operands, f64 accumulation.
    fn reference(x: &[f32], w: &[f32], m: usize, n: usize, k: usize) -> Vec<f32> {
        let r = |v: f32| f32::from_bits((bf16(v) as u32) << 16);
        let mut out = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut s = 0f64;
                for t in 0..k {
                    s += r(x[i * k + t]) as f64 * r(w[j * k + t]) as f64;
                }
                out[i * n + j] = s as f32;
            }
        }
        out
    }

    #[test]
    fn every_backend_matches_a_bf16_reference() {
        for be in [Backend::Amx, Backend::Avx512Bf16] {
            if be.available() {
                matches_a_bf16_reference(be);
            } else {
                eprintln!("no {} on this machine: skipped", be.name());
            }
        }
    }

    fn matches_a_bf16_reference(be: Backend) {
        let mut seed = 1u32;
        let mut rnd = || {
            seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
            (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        for (m, n, k) in [
            (1, 1, 1),
            (33, 17, 40),
            (64, 64, 64),
            (150, 1536, 1024),
            (9, 70, 531),
            (40, 64, 100),
            (20, 80, 33),
        ] {
            let x: Vec<f32> = (0..m * k).map(|_| rnd()).collect();
            let w: Vec<f32> = (0..n * k).map(|_| rnd()).collect();
            let b: Vec<f32> = (0..n).map(|_| rnd()).collect();
            let p = PackedBf16::pack(&w, n, k);
            let got = matmul_on(be, &x, m, &p, Some(&b)).unwrap();
            // The same weight row-major in bf16, packed per strip as it is used.
            let wb: Vec<half::bf16> = w.iter().map(|&v| half::bf16::from_f32(v)).collect();
            let rows = matmul_rows_on(be, &x, m, &wb, n, k, Some(&b)).unwrap();
            assert_eq!(got, rows, "{}: {m}x{n}x{k}: packed vs row-major", be.name());
            // An int8 weight: the same as packing its dequantized values.
            let q = crate::kernels::q8::Q8Matrix::quantize(&w, n, k);
            let mut deq = vec![0f32; n * k];
            q.dequantize_rows(0, &mut deq);
            let want_q = matmul_on(be, &x, m, &PackedBf16::pack(&deq, n, k), Some(&b)).unwrap();
            let rows_f32 = |j: usize, o: &mut [f32]| q.dequantize_rows(j, o);
            for packer in [false, true] {
                let pack =
                    |c0: usize, kp: usize, strip: &mut [u16]| q.pack_bf16_strip(c0, kp, strip);
                let got_q = run(
                    be,
                    &x,
                    m,
                    Weights::Rows {
                        n,
                        k,
                        rows_f32: &rows_f32,
                        pack: packer.then_some(&pack as &StripPacker<'_>),
                    },
                    Some(&b),
                )
                .unwrap();
                assert_eq!(
                    got_q,
                    want_q,
                    "{}: {m}x{n}x{k}: int8 strips ({packer})",
                    be.name()
                );
            }
            let want = reference(&x, &w, m, n, k);
            let max = got
                .iter()
                .zip(&want)
                .enumerate()
                .map(|(i, (g, w))| (g - w - b[i % n]).abs())
                .fold(0f32, f32::max);
            // f32 accumulation of exact bf16 products: only summation-order rounding.
            assert!(
                max < 1e-4 * (k as f32).sqrt().max(1.0),
                "{}: {m}x{n}x{k}: {max}",
                be.name()
            );
        }
    }

    #[test]
    fn a_nested_call_on_the_same_thread_uses_its_own_buffer() {
        if !available() {
            eprintln!("no bf16 matmul on this machine: skipped");
            return;
        }
        let (m, n, k) = (40, 48, 64);
        let x: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
        let w: Vec<f32> = (0..n * k).map(|i| (i % 5) as f32 * 0.1).collect();
        let p = PackedBf16::pack(&w, n, k);
        let alone = matmul(&x, m, &p, None).unwrap();
        // As when a rayon worker waiting inside one matmul runs another: the per-thread
        // buffer is borrowed, so the inner call must not panic and must give the same result.
        let nested = A_SCRATCH.with_borrow_mut(|_| matmul(&x, m, &p, None).unwrap());
        assert_eq!(alone, nested);
    }
}
