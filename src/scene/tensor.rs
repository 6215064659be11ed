//! Raw tensor bytes -> validated `f32` grid, and back.
//!
//! The BEV tensor arrives as untrusted little-endian bytes with a shape, an element type and a
//! layout. [`decode`] checks every size with checked arithmetic *before* allocating, so a hostile
//! shape can neither panic nor make the service allocate more than [`TensorLimits`] allows, and
//! rejects non-finite values (one NaN would poison the PCA of the whole frame). The result is
//! always HWC (channels contiguous): PCA projection is a dot product per pixel, and contiguous
//! channels make that loop vectorise.
//!
//! Errors name the proto field (`bev.shape[2]`, `bev.data`, ...) so a client can tell what to fix.

use half::slice::{HalfBitsSliceExt, HalfFloatSliceExt};
use half::{bf16, f16};

use super::{BevGrid, DType, Extent, GridFrame, Layout};
use crate::error::{Error, Result};

/// Bounds on an untrusted tensor. They keep the decoded `f32` grid (and everything derived from
/// it) to a known memory ceiling.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TensorLimits {
    /// Largest number of rows or columns.
    pub max_dim: usize,
    /// Largest number of channels.
    pub max_channels: usize,
    /// Largest `rows * cols * channels`.
    pub max_values: usize,
}

impl Default for TensorLimits {
    /// Up to 1024 rows / columns / channels and 200 x 200 x 1024 values (164 MB as `f32`): room for
    /// BEVFusion's 200 x 200 x 512 segmentation features with a factor of two to spare.
    fn default() -> Self {
        TensorLimits {
            max_dim: 1024,
            max_channels: 1024,
            max_values: 200 * 200 * 1024,
        }
    }
}

/// An undecoded tensor as it comes off the wire; `frame` has already been read from the request.
#[derive(Debug, Clone, Copy)]
pub struct RawTensor<'a> {
    /// Little-endian values, `shape` order, no padding.
    pub data: &'a [u8],
    pub shape: &'a [u32],
    pub dtype: DType,
    pub layout: Layout,
    pub frame: GridFrame,
}

fn dtype_name(d: DType) -> &'static str {
    match d {
        DType::F32 => "f32",
        DType::F16 => "f16",
        DType::BF16 => "bf16",
    }
}

/// Which element of `shape` holds rows, columns and channels.
fn dim_order(layout: Layout) -> (usize, usize, usize) {
    match layout {
        Layout::Hwc => (0, 1, 2),
        Layout::Chw => (1, 2, 0),
    }
}

/// Validates the extent and the axis directions of a grid frame.
pub fn validate_frame(frame: &GridFrame) -> Result<()> {
    validate_extent(&frame.extent, "bev.extent")?;
    if frame.row_dir.is_x() == frame.col_dir.is_x() {
        let axis = if frame.row_dir.is_x() { "x" } else { "y" };
        return Err(Error::invalid(
            "bev.col_direction",
            format!(
                "must be perpendicular to bev.row_direction (row {:?}, column {:?}: both along EGO \
                 {axis})",
                frame.row_dir, frame.col_dir
            ),
        ));
    }
    Ok(())
}

/// An extent must be finite with `min < max` on both axes; `field` names it in the error.
pub fn validate_extent(e: &Extent, field: &str) -> Result<()> {
    let vals = [e.x_min, e.x_max, e.y_min, e.y_max];
    if vals.iter().any(|v| !v.is_finite()) {
        return Err(Error::invalid(
            field,
            format!(
                "must be finite (x {}..{}, y {}..{})",
                e.x_min, e.x_max, e.y_min, e.y_max
            ),
        ));
    }
    if e.x_min >= e.x_max || e.y_min >= e.y_max {
        return Err(Error::invalid(
            field,
            format!(
                "needs min < max on both axes (x {}..{}, y {}..{})",
                e.x_min, e.x_max, e.y_min, e.y_max
            ),
        ));
    }
    Ok(())
}

/// Validates `raw` and converts it into an HWC `f32` grid in the grid's own orientation
/// (`raw.frame` is copied, not applied: resampling into the ego frame happens at render time).
///
/// Checks, in order (cheap ones first, the value scan last):
/// - `bev.shape`: exactly three dimensions; `bev.shape[i]`: non-zero and within
///   [`TensorLimits::max_dim`] (rows, columns) or [`TensorLimits::max_channels`];
///   `bev.shape`: the value count within [`TensorLimits::max_values`].
/// - `bev.extent`, `bev.row_direction` / `bev.col_direction`: see [`validate_frame`].
/// - `bev.data`: byte length equal to the value count times the element size; every value finite.
pub fn decode(raw: &RawTensor, limits: &TensorLimits) -> Result<BevGrid> {
    decode_checked(&check(raw, limits)?)
}

/// A tensor whose shape, frame and byte length [`check`] has validated; its values have not been
/// read yet (a non-finite one is found by whoever reads them: [`decode_checked`], or the fused
/// projection of [`crate::scene::pca::project_raw`]).
#[derive(Debug, Clone, Copy)]
pub struct Checked<'a> {
    pub raw: RawTensor<'a>,
    pub rows: usize,
    pub cols: usize,
    pub channels: usize,
}

impl Checked<'_> {
    /// Pixels (`rows * cols`).
    pub fn pixels(&self) -> usize {
        self.rows * self.cols
    }
}

/// Every check of [`decode`] except the value scan, in the same order and with the same
/// errors; allocates nothing.
pub fn check<'a>(raw: &RawTensor<'a>, limits: &TensorLimits) -> Result<Checked<'a>> {
    if raw.shape.len() != 3 {
        return Err(Error::invalid(
            "bev.shape",
            format!(
                "must have 3 dimensions ({}), got {} ({:?})",
                match raw.layout {
                    Layout::Hwc => "rows, cols, channels for HWC",
                    Layout::Chw => "channels, rows, cols for CHW",
                },
                raw.shape.len(),
                raw.shape
            ),
        ));
    }
    let (ri, ci, chi) = dim_order(raw.layout);
    for (i, &d) in raw.shape.iter().enumerate() {
        let (what, limit_name, limit) = if i == chi {
            ("channels", "max_channels", limits.max_channels)
        } else if i == ri {
            ("rows", "max_dim", limits.max_dim)
        } else {
            ("cols", "max_dim", limits.max_dim)
        };
        let field = format!("bev.shape[{i}]");
        if d == 0 {
            return Err(Error::invalid(field, format!("{what} must be > 0")));
        }
        if d as usize > limit {
            return Err(Error::invalid(
                field,
                format!("{what} = {d} exceeds the {limit_name} limit of {limit}"),
            ));
        }
    }
    let rows = raw.shape[ri] as usize;
    let cols = raw.shape[ci] as usize;
    let channels = raw.shape[chi] as usize;
    let n = rows
        .checked_mul(cols)
        .and_then(|p| p.checked_mul(channels))
        .filter(|&n| n <= limits.max_values)
        .ok_or_else(|| {
            Error::invalid(
                "bev.shape",
                format!(
                    "{rows} x {cols} x {channels} values exceed the max_values limit of {}",
                    limits.max_values
                ),
            )
        })?;
    validate_frame(&raw.frame)?;
    let size = raw.dtype.size();
    // n <= max_values, but max_values itself is caller-chosen: stay checked.
    let expected = n.checked_mul(size).ok_or_else(|| {
        Error::invalid("bev.shape", format!("{n} values overflow the byte count"))
    })?;
    if raw.data.len() != expected {
        return Err(Error::invalid(
            "bev.data",
            format!(
                "expected {expected} bytes ({rows} x {cols} x {channels} {} values of {size} \
                 bytes), got {}",
                dtype_name(raw.dtype),
                raw.data.len()
            ),
        ));
    }
    Ok(Checked {
        raw: *raw,
        rows,
        cols,
        channels,
    })
}

/// Converts a [`check`]ed tensor into an HWC `f32` grid; `bev.data` error on a non-finite value.
pub fn decode_checked(t: &Checked) -> Result<BevGrid> {
    let (grid, finite) = convert_checked(t);
    if !finite {
        return Err(non_finite_error(t));
    }
    Ok(grid)
}

/// The conversion of [`decode_checked`] and whether every value is finite.
fn convert_checked(t: &Checked) -> (BevGrid, bool) {
    let raw = &t.raw;
    let mut data = vec![0f32; t.rows * t.cols * t.channels];
    let finite = match raw.layout {
        Layout::Hwc => convert_contiguous(raw.dtype, raw.data, &mut data),
        Layout::Chw => transpose_chw(raw.dtype, raw.data, &mut data, t.channels),
    };
    let grid = BevGrid {
        rows: t.rows,
        cols: t.cols,
        channels: t.channels,
        data,
        frame: raw.frame,
    };
    (grid, finite)
}

/// Pixels `p0..p0 + pn` (storage order, `row * cols + col`) of a CHW tensor as HWC `f32` in
/// `dst` (`pn * channels` values): the tiled transpose of [`decode`], one pixel block at a time,
/// so a CHW tensor can be projected without materialising the whole HWC grid. Values are
/// moved, not checked: the projection finds non-finite ones (see `pca::project_raw`). Every
/// element type moves through AVX2 8 x 8 register transposes where the CPU has AVX2 (and F16C,
/// which `f16` is widened with; `bf16` and `f16` widen exactly, so the values are the tile
/// path's).
pub fn chw_block_to_hwc(t: &Checked, p0: usize, pn: usize, dst: &mut [f32]) {
    assert!(t.raw.layout == Layout::Chw && p0 + pn <= t.pixels() && dst.len() == pn * t.channels);
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("f16c") {
        // SAFETY: AVX2 and F16C are present; the bounds are asserted above (`check` made the
        // data exactly `channels * pixels` values of `dtype`).
        unsafe {
            match t.raw.dtype {
                DType::F32 => transpose_avx2::<0>(t, p0, pn, dst),
                DType::F16 => transpose_avx2::<1>(t, p0, pn, dst),
                DType::BF16 => transpose_avx2::<2>(t, p0, pn, dst),
            }
        };
        return;
    }
    chw_tiles_to_hwc(t, p0, pn, dst);
}

/// [`chw_block_to_hwc`] through a `TILE x TILE` tile of converted values (every element type).
fn chw_tiles_to_hwc(t: &Checked, p0: usize, pn: usize, dst: &mut [f32]) {
    let (dtype, src, channels) = (t.raw.dtype, t.raw.data, t.channels);
    let size = dtype.size();
    let pixels = t.pixels();
    let mut tile = [0f32; TILE * TILE];
    for q0 in (0..pn).step_by(TILE) {
        let qn = TILE.min(pn - q0);
        for c0 in (0..channels).step_by(TILE) {
            let cn = TILE.min(channels - c0);
            for dc in 0..cn {
                let start = ((c0 + dc) * pixels + p0 + q0) * size;
                convert_into(
                    dtype,
                    &src[start..start + qn * size],
                    &mut tile[dc * TILE..dc * TILE + qn],
                );
            }
            for dq in 0..qn {
                let base = (q0 + dq) * channels + c0;
                for (dc, o) in dst[base..base + cn].iter_mut().enumerate() {
                    *o = tile[dc * TILE + dq];
                }
            }
        }
    }
}

/// [`chw_block_to_hwc`] on AVX2: 8 pixels x 8 channels per register transpose (each run of 8
/// values widened to `f32` as it is loaded), 8 pixels at a time over every channel (the 8-wide
/// runs of all channel planes stay in L1 between neighbouring pixel groups); the ragged edges
/// through the tile path's conversion.
///
/// # Safety
/// AVX2 and F16C must be available; `t` holds `channels * pixels` little-endian values of its
/// element type (as [`check`] ensures), `p0 + pn <= pixels` and `dst.len() == pn * channels`;
/// `D` is that type (0 `f32`, 1 `f16`, 2 `bf16`: a constant, so each load is one instruction
/// sequence).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,f16c")]
unsafe fn transpose_avx2<const D: u8>(t: &Checked, p0: usize, pn: usize, dst: &mut [f32]) {
    use std::arch::x86_64::*;
    let (channels, pixels, dtype) = (t.channels, t.pixels(), t.raw.dtype);
    let size = dtype.size();
    let base = t.raw.data.as_ptr();
    let (full_q, full_c) = (pn / 8 * 8, channels / 8 * 8);
    let value = |c: usize, q: usize| {
        let mut v = [0f32];
        convert_into(
            dtype,
            &t.raw.data[(c * pixels + p0 + q) * size..][..size],
            &mut v,
        );
        v[0]
    };
    debug_assert_eq!(
        D,
        [DType::F32, DType::F16, DType::BF16]
            .iter()
            .position(|&d| d == dtype)
            .unwrap() as u8
    );
    // 8 values from element `$i` on, widened to f32 (callers pass `$i + 8 <= channels * pixels`).
    macro_rules! load8 {
        ($i:expr) => {{
            let p = base.add($i * size);
            match D {
                0 => _mm256_loadu_ps(p as *const f32),
                1 => _mm256_cvtph_ps(_mm_loadu_si128(p as *const __m128i)),
                _ => _mm256_castsi256_ps(_mm256_slli_epi32::<16>(_mm256_cvtepu16_epi32(
                    _mm_loadu_si128(p as *const __m128i),
                ))),
            }
        }};
    }
    for q in (0..full_q).step_by(8) {
        for c in (0..full_c).step_by(8) {
            // SAFETY: rows c..c + 8 < channels, pixels p0 + q..p0 + q + 8 <= pixels: inside the
            // data; stores go to pixels q..q + 8 < pn, channels c..c + 8 <= channels of `dst`.
            unsafe {
                let r: [__m256; 8] = std::array::from_fn(|i| load8!((c + i) * pixels + p0 + q));
                let t0 = _mm256_unpacklo_ps(r[0], r[1]);
                let t1 = _mm256_unpackhi_ps(r[0], r[1]);
                let t2 = _mm256_unpacklo_ps(r[2], r[3]);
                let t3 = _mm256_unpackhi_ps(r[2], r[3]);
                let t4 = _mm256_unpacklo_ps(r[4], r[5]);
                let t5 = _mm256_unpackhi_ps(r[4], r[5]);
                let t6 = _mm256_unpacklo_ps(r[6], r[7]);
                let t7 = _mm256_unpackhi_ps(r[6], r[7]);
                let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
                let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
                let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
                let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
                let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
                let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
                let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
                let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
                let cols = [
                    _mm256_permute2f128_ps::<0x20>(u0, u4),
                    _mm256_permute2f128_ps::<0x20>(u1, u5),
                    _mm256_permute2f128_ps::<0x20>(u2, u6),
                    _mm256_permute2f128_ps::<0x20>(u3, u7),
                    _mm256_permute2f128_ps::<0x31>(u0, u4),
                    _mm256_permute2f128_ps::<0x31>(u1, u5),
                    _mm256_permute2f128_ps::<0x31>(u2, u6),
                    _mm256_permute2f128_ps::<0x31>(u3, u7),
                ];
                for (j, v) in cols.into_iter().enumerate() {
                    _mm256_storeu_ps(dst.as_mut_ptr().add((q + j) * channels + c), v);
                }
            }
        }
        for c in full_c..channels {
            for j in 0..8 {
                dst[(q + j) * channels + c] = value(c, q + j);
            }
        }
    }
    for q in full_q..pn {
        for c in 0..channels {
            dst[q * channels + c] = value(c, q);
        }
    }
}

/// A request's BEV tensor kept as its bytes (a reference-counted slice of the request, no
/// copy): shape, frame and length validated by [`check`] and every value read once and found
/// finite. It is what a scene holds when its image was projected straight from the bytes
/// ([`crate::scene::pca::project_raw`]); [`RawBev::decode`] gives the `f32` grid when some
/// later step needs one.
#[derive(Debug, Clone, PartialEq)]
pub struct RawBev {
    data: bytes::Bytes,
    shape: [u32; 3],
    dtype: DType,
    layout: Layout,
    frame: GridFrame,
    rows: usize,
    cols: usize,
    channels: usize,
}

impl RawBev {
    /// Keeps `data` (the bytes `t` was checked on) after its values were all found finite.
    pub(crate) fn verified(data: bytes::Bytes, t: &Checked) -> Self {
        debug_assert_eq!(&data[..], t.raw.data);
        RawBev {
            data,
            shape: [t.raw.shape[0], t.raw.shape[1], t.raw.shape[2]],
            dtype: t.raw.dtype,
            layout: t.raw.layout,
            frame: t.raw.frame,
            rows: t.rows,
            cols: t.cols,
            channels: t.channels,
        }
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn cols(&self) -> usize {
        self.cols
    }

    pub fn channels(&self) -> usize {
        self.channels
    }

    pub fn frame(&self) -> GridFrame {
        self.frame
    }

    /// The checked view of the bytes.
    pub fn view(&self) -> Checked<'_> {
        Checked {
            raw: RawTensor {
                data: &self.data,
                shape: &self.shape,
                dtype: self.dtype,
                layout: self.layout,
                frame: self.frame,
            },
            rows: self.rows,
            cols: self.cols,
            channels: self.channels,
        }
    }

    /// The HWC `f32` grid (infallible: the values were verified when this was made).
    pub fn decode(&self) -> BevGrid {
        convert_checked(&self.view()).0
    }
}

#[inline(always)]
fn f32_le(b: &[u8]) -> f32 {
    f32::from_le_bytes([b[0], b[1], b[2], b[3]])
}

#[inline(always)]
fn f16_le(b: &[u8]) -> f32 {
    f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32()
}

#[inline(always)]
fn bf16_le(b: &[u8]) -> f32 {
    // bf16 is the top half of an f32: widening is a shift, exact, and vectorises.
    f32::from_bits((u16::from_le_bytes([b[0], b[1]]) as u32) << 16)
}

/// Converts one contiguous run of `dst.len()` values (`src` holds exactly their bytes) and
/// returns whether all are finite. The check is a branch-free fold over the freshly written,
/// L1-hot run so it vectorises; there is no early exit on the (rare) error path.
fn convert_run(dtype: DType, src: &[u8], dst: &mut [f32]) -> bool {
    convert_into(dtype, src, dst);
    dst.iter().fold(true, |a, v| a & v.is_finite())
}

/// [`convert_run`] without the finiteness check (for callers that leave it to a later pass).
fn convert_into(dtype: DType, src: &[u8], dst: &mut [f32]) {
    match dtype {
        DType::F32 => {
            for (o, b) in dst.iter_mut().zip(src.chunks_exact(4)) {
                *o = f32_le(b);
            }
        }
        DType::BF16 => {
            for (o, b) in dst.iter_mut().zip(src.chunks_exact(2)) {
                *o = bf16_le(b);
            }
        }
        DType::F16 => {
            // `half`'s slice conversion uses F16C when the CPU has it (checked once per call,
            // not per value); the bytes may be unaligned, so go through an aligned `u16` buffer.
            let mut bits = [0u16; 256];
            for (d, s) in dst.chunks_mut(256).zip(src.chunks(512)) {
                let bits = &mut bits[..d.len()];
                for (o, b) in bits.iter_mut().zip(s.chunks_exact(2)) {
                    *o = u16::from_le_bytes([b[0], b[1]]);
                }
                let halves: &[f16] = bits.reinterpret_cast();
                halves.convert_to_f32_slice(d);
            }
        }
    }
}

/// Values converted per run in the HWC path: small enough that the finiteness check reads the
/// run back from L1.
const BLOCK: usize = 4096;

/// Element-wise conversion in source order; returns whether every value is finite.
fn convert_contiguous(dtype: DType, src: &[u8], dst: &mut [f32]) -> bool {
    let size = dtype.size();
    let mut finite = true;
    for (d, s) in dst.chunks_mut(BLOCK).zip(src.chunks(BLOCK * size)) {
        finite &= convert_run(dtype, s, d);
    }
    finite
}

/// Side of the square tiles of the CHW -> HWC transpose: a 64 x 64 `f32` tile is 16 KiB, so it
/// and the cache lines of its destination stay in L1 while the strided writes land.
const TILE: usize = 64;

/// CHW bytes -> HWC `f32`, tile by tile. The problem is a transpose of a `channels x pixels`
/// matrix; a naive loop writes with a stride of `channels` floats and misses cache on every
/// store for large grids. Each tile is converted with contiguous reads (one run per channel),
/// then scattered with contiguous writes (one run per pixel). Returns whether every value is
/// finite.
fn transpose_chw(dtype: DType, src: &[u8], dst: &mut [f32], channels: usize) -> bool {
    let size = dtype.size();
    let pixels = dst.len() / channels;
    let mut finite = true;
    let mut tile = vec![0f32; TILE * TILE];
    for p0 in (0..pixels).step_by(TILE) {
        let pn = TILE.min(pixels - p0);
        for c0 in (0..channels).step_by(TILE) {
            let cn = TILE.min(channels - c0);
            for dc in 0..cn {
                let start = ((c0 + dc) * pixels + p0) * size;
                finite &= convert_run(
                    dtype,
                    &src[start..start + pn * size],
                    &mut tile[dc * TILE..dc * TILE + pn],
                );
            }
            for dp in 0..pn {
                let base = (p0 + dp) * channels + c0;
                for (dc, o) in dst[base..base + cn].iter_mut().enumerate() {
                    *o = tile[dc * TILE + dp];
                }
            }
        }
    }
    finite
}

/// Builds the `bev.data` error for the first non-finite value in source order (only reached on
/// the error path, so a plain scan is fine). A tensor without one gets a generic message.
fn non_finite_error(t: &Checked) -> Error {
    find_non_finite(t).unwrap_or_else(|| Error::invalid("bev.data", "contains a non-finite value"))
}

/// The `bev.data` error of [`decode`] for the first non-finite value of `t`, if it has one.
pub fn find_non_finite(t: &Checked) -> Option<Error> {
    let (raw, rows, cols, channels) = (&t.raw, t.rows, t.cols, t.channels);
    let size = raw.dtype.size();
    let value = |i: usize| -> f32 {
        let b = &raw.data[i * size..(i + 1) * size];
        match raw.dtype {
            DType::F32 => f32_le(b),
            DType::F16 => f16_le(b),
            DType::BF16 => bf16_le(b),
        }
    };
    let n = raw.data.len() / size;
    let i = (0..n).find(|&i| !value(i).is_finite())?;
    let (r, c, ch) = match raw.layout {
        Layout::Hwc => (i / (cols * channels), (i / channels) % cols, i % channels),
        Layout::Chw => (i % (rows * cols) / cols, i % cols, i / (rows * cols)),
    };
    Some(Error::invalid(
        "bev.data",
        format!(
            "value {} at index {i} (row {r}, col {c}, channel {ch}) is not finite",
            value(i)
        ),
    ))
}

/// The inverse of [`decode`]: `grid` as little-endian bytes of `dtype` in `layout`, and the shape
/// to send with them. f16 / bf16 round to nearest even (out-of-range values become +-inf, which
/// [`decode`] then rejects). The frame is not encoded: it travels in the request's own fields.
pub fn encode(grid: &BevGrid, dtype: DType, layout: Layout) -> (Vec<u8>, [u32; 3]) {
    let (r, c, ch) = (grid.rows, grid.cols, grid.channels);
    let shape = match layout {
        Layout::Hwc => [r as u32, c as u32, ch as u32],
        Layout::Chw => [ch as u32, r as u32, c as u32],
    };
    let mut out = Vec::with_capacity(grid.data.len() * dtype.size());
    let mut push = |v: f32| match dtype {
        DType::F32 => out.extend_from_slice(&v.to_le_bytes()),
        DType::F16 => out.extend_from_slice(&f16::from_f32(v).to_bits().to_le_bytes()),
        DType::BF16 => out.extend_from_slice(&bf16::from_f32(v).to_bits().to_le_bytes()),
    };
    match layout {
        Layout::Hwc => grid.data.iter().for_each(|&v| push(v)),
        Layout::Chw => {
            for k in 0..ch {
                for p in 0..r * c {
                    push(grid.data[p * ch + k]);
                }
            }
        }
    }
    (out, shape)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::AxisDir;

    fn frame() -> GridFrame {
        GridFrame::forward_up(Extent::default())
    }

    /// The AVX2 transpose moves exactly the tile path's values (bits, NaN payloads included),
    /// for every element type, for blocks with ragged pixel and channel edges.
    #[test]
    fn the_avx2_chw_transpose_moves_what_the_tiles_move() {
        let mut rng = crate::rng::SplitMix64::new(11);
        for (rows, cols, channels) in [
            (3usize, 7usize, 5usize),
            (4, 9, 17),
            (2, 16, 64),
            (5, 13, 259),
        ] {
            for dtype in [DType::F32, DType::F16, DType::BF16] {
                let pixels = rows * cols;
                let data: Vec<u8> = (0..pixels * channels)
                    .flat_map(|_| (rng.next_u64() as u32).to_le_bytes()[..dtype.size()].to_vec())
                    .collect();
                let shape = [channels as u32, rows as u32, cols as u32];
                let raw = RawTensor {
                    data: &data,
                    shape: &shape,
                    dtype,
                    layout: Layout::Chw,
                    frame: frame(),
                };
                let t = Checked {
                    raw,
                    rows,
                    cols,
                    channels,
                };
                for (p0, pn) in [
                    (0, pixels),
                    (1, pixels - 1),
                    (cols, pixels - cols),
                    (2, 9.min(pixels - 2)),
                ] {
                    let mut want = vec![0f32; pn * channels];
                    chw_tiles_to_hwc(&t, p0, pn, &mut want);
                    let mut got = vec![0f32; pn * channels];
                    chw_block_to_hwc(&t, p0, pn, &mut got);
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(
                        bits(&got),
                        bits(&want),
                        "{dtype:?} {rows}x{cols}x{channels} {p0}+{pn}"
                    );
                    // And the tile path is the transpose itself.
                    let q = pn - 1;
                    let c = channels - 1;
                    let mut v = [0f32];
                    let n = dtype.size();
                    convert_into(dtype, &data[(c * pixels + p0 + q) * n..][..n], &mut v);
                    assert_eq!(want[q * channels + c].to_bits(), v[0].to_bits());
                }
            }
        }
    }

    fn grid(rows: usize, cols: usize, channels: usize) -> BevGrid {
        let data = (0..rows * cols * channels)
            .map(|i| ((i * 7919) % 1000) as f32 / 100.0 - 5.0)
            .collect();
        BevGrid {
            rows,
            cols,
            channels,
            data,
            frame: frame(),
        }
    }

    fn raw<'a>(data: &'a [u8], shape: &'a [u32], dtype: DType, layout: Layout) -> RawTensor<'a> {
        RawTensor {
            data,
            shape,
            dtype,
            layout,
            frame: frame(),
        }
    }

    /// The field and reason of an `InvalidArgument`, panicking on anything else.
    fn invalid(r: Result<BevGrid>) -> (String, String) {
        match r {
            Err(Error::InvalidArgument { field, reason }) => (field, reason),
            other => panic!("expected InvalidArgument, got {other:?}"),
        }
    }

    #[test]
    fn rejects_wrong_rank() {
        let d = [0u8; 16];
        let (f, r) = invalid(decode(
            &raw(&d, &[2, 2], DType::F32, Layout::Hwc),
            &TensorLimits::default(),
        ));
        assert_eq!(f, "bev.shape");
        assert!(r.contains("3 dimensions"), "{r}");
    }

    #[test]
    fn rejects_zero_dimension() {
        let (f, r) = invalid(decode(
            &raw(&[], &[2, 0, 3], DType::F32, Layout::Hwc),
            &TensorLimits::default(),
        ));
        assert_eq!(f, "bev.shape[1]");
        assert!(r.contains("> 0"), "{r}");
    }

    #[test]
    fn rejects_dimensions_over_their_limits() {
        let lim = TensorLimits {
            max_dim: 8,
            max_channels: 4,
            max_values: 1000,
        };
        let (f, r) = invalid(decode(&raw(&[], &[9, 2, 2], DType::F32, Layout::Hwc), &lim));
        assert_eq!(f, "bev.shape[0]");
        assert!(r.contains("max_dim") && r.contains('8'), "{r}");
        // CHW: channels come first.
        let (f, r) = invalid(decode(&raw(&[], &[5, 2, 2], DType::F32, Layout::Chw), &lim));
        assert_eq!(f, "bev.shape[0]");
        assert!(r.contains("max_channels"), "{r}");
        let (f, r) = invalid(decode(
            &raw(&[], &[8, 8, 4], DType::F32, Layout::Hwc),
            &TensorLimits {
                max_values: 100,
                ..lim
            },
        ));
        assert_eq!(f, "bev.shape");
        assert!(r.contains("max_values"), "{r}");
    }

    #[test]
    fn hostile_shapes_error_without_overflow_or_allocation() {
        let unlimited = TensorLimits {
            max_dim: usize::MAX,
            max_channels: usize::MAX,
            max_values: usize::MAX,
        };
        let m = u32::MAX;
        // On 64-bit the value count fits but the byte count does not match (or overflows).
        let e = decode(
            &raw(&[0; 8], &[m, m, m], DType::F32, Layout::Hwc),
            &unlimited,
        );
        assert!(matches!(e, Err(Error::InvalidArgument { .. })), "{e:?}");
        let e = decode(
            &raw(&[0; 8], &[m, m, 2], DType::F16, Layout::Chw),
            &unlimited,
        );
        assert!(matches!(e, Err(Error::InvalidArgument { .. })), "{e:?}");
    }

    #[test]
    fn rejects_byte_length_mismatch_with_expected_and_got() {
        let d = [0u8; 47];
        let (f, r) = invalid(decode(
            &raw(&d, &[2, 2, 3], DType::F32, Layout::Hwc),
            &TensorLimits::default(),
        ));
        assert_eq!(f, "bev.data");
        assert!(
            r.contains("expected 48 bytes") && r.contains("got 47"),
            "{r}"
        );
        let (_, r) = invalid(decode(
            &raw(&d, &[2, 2, 3], DType::BF16, Layout::Hwc),
            &TensorLimits::default(),
        ));
        assert!(r.contains("expected 24 bytes"), "{r}");
    }

    #[test]
    fn rejects_non_finite_values_with_their_position() {
        let mut g = grid(3, 4, 5);
        // HWC index of (row 2, col 1, channel 3).
        g.data[(2 * 4 + 1) * 5 + 3] = f32::NAN;
        for layout in [Layout::Hwc, Layout::Chw] {
            for dtype in [DType::F32, DType::F16, DType::BF16] {
                let (bytes, shape) = encode(&g, dtype, layout);
                let (f, r) = invalid(decode(
                    &raw(&bytes, &shape, dtype, layout),
                    &TensorLimits::default(),
                ));
                assert_eq!(f, "bev.data");
                assert!(
                    r.contains("row 2, col 1, channel 3") && r.contains("not finite"),
                    "{layout:?} {dtype:?}: {r}"
                );
            }
        }
        // f16 overflow becomes inf: also rejected.
        let mut g = grid(2, 2, 2);
        g.data[0] = 1e6;
        let (bytes, shape) = encode(&g, DType::F16, Layout::Hwc);
        let (f, r) = invalid(decode(
            &raw(&bytes, &shape, DType::F16, Layout::Hwc),
            &TensorLimits::default(),
        ));
        assert_eq!(f, "bev.data");
        assert!(r.contains("index 0"), "{r}");
    }

    #[test]
    fn rejects_parallel_axes() {
        let g = grid(2, 2, 1);
        let (bytes, shape) = encode(&g, DType::F32, Layout::Hwc);
        let mut t = raw(&bytes, &shape, DType::F32, Layout::Hwc);
        t.frame.row_dir = AxisDir::Left;
        t.frame.col_dir = AxisDir::Right;
        let (f, r) = invalid(decode(&t, &TensorLimits::default()));
        assert_eq!(f, "bev.col_direction");
        assert!(
            r.contains("perpendicular") && r.contains("row_direction"),
            "{r}"
        );
    }

    #[test]
    fn rejects_bad_extents() {
        let g = grid(2, 2, 1);
        let (bytes, shape) = encode(&g, DType::F32, Layout::Hwc);
        for ext in [
            Extent {
                x_min: f64::NAN,
                ..Extent::default()
            },
            Extent {
                y_max: f64::INFINITY,
                ..Extent::default()
            },
            Extent {
                x_min: 5.0,
                x_max: 5.0,
                ..Extent::default()
            },
            Extent {
                y_min: 1.0,
                y_max: -1.0,
                ..Extent::default()
            },
        ] {
            let mut t = raw(&bytes, &shape, DType::F32, Layout::Hwc);
            t.frame.extent = ext;
            let (f, _) = invalid(decode(&t, &TensorLimits::default()));
            assert_eq!(f, "bev.extent", "{ext:?}");
        }
    }

    #[test]
    fn round_trips_every_dtype_and_layout() {
        // Sizes that are not multiples of the transpose tile.
        let g = grid(37, 53, 70);
        for layout in [Layout::Hwc, Layout::Chw] {
            for (dtype, tol) in [(DType::F32, 0.0), (DType::F16, 5e-3), (DType::BF16, 4e-2)] {
                let (bytes, shape) = encode(&g, dtype, layout);
                assert_eq!(bytes.len(), g.data.len() * dtype.size());
                let d = decode(
                    &raw(&bytes, &shape, dtype, layout),
                    &TensorLimits::default(),
                )
                .unwrap();
                assert_eq!((d.rows, d.cols, d.channels), (37, 53, 70));
                assert_eq!(d.frame, g.frame);
                let err = d
                    .data
                    .iter()
                    .zip(&g.data)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                assert!(err <= tol, "{layout:?} {dtype:?}: max error {err}");
            }
        }
    }

    #[test]
    fn chw_decode_matches_a_naive_transpose() {
        let (ch, r, c) = (67usize, 9usize, 70usize);
        let vals: Vec<f32> = (0..ch * r * c).map(|i| i as f32).collect();
        let bytes: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
        let shape = [ch as u32, r as u32, c as u32];
        let d = decode(
            &raw(&bytes, &shape, DType::F32, Layout::Chw),
            &TensorLimits::default(),
        )
        .unwrap();
        for k in 0..ch {
            for p in 0..r * c {
                assert_eq!(d.data[p * ch + k], vals[k * r * c + p]);
            }
        }
    }
}
