//! Hand-written CPU kernels: every `unsafe` SIMD / AMX block of the crate, behind safe functions
//! that detect the CPU's features at run time (or need none: SSE2 is the x86_64 baseline) and
//! fall back to portable code.
//!
//! - [`attn`]: the vision tower's fused segment attention and the MLPs' `silu(gate) * up`
//!   (host f32, many rows);
//! - [`bf16`]: the bf16 weights of `--weights bf16` (f32 arithmetic) and their AVX2 mat-vec;
//! - [`cpu`]: the multi-threaded AVX2 / AVX-512 f32 mat-vec of the decode steps and the decode
//!   attention (candle tensors in, `None` when a layout does not fit);
//! - [`amx`]: the bf16 matmul of the many-row linears, on Intel AMX tiles or (Zen 4 / 5)
//!   [`dpbf16`]'s AVX512-BF16 blocks (the server turns it on where the CPU has either);
//! - [`pca`]: the PCA projection's per-pixel and Gram-block loops (SSE2);
//! - [`q4`]: the 4-bit (Q4_0-like) weights of `--weights int4` and their AVX2 mat-vec;
//! - [`q8`]: the int8 (Q8_0-like) weights of `--weights int8` and their AVX-512 VNNI mat-vec;
//! - [`q8mm`]: their many-row (prefill) product as int8 x int8 on AVX-512 VNNI;
//! - [`ragged`]: the decode attention of a running batch whose sequences keep their own
//!   caches (continuous batching).
//!
//! Callers outside this module contain no `unsafe` for these kernels.

/// `$body(args)`, an `#[inline(always)]` fn of plain loops, compiled for AVX-512 (F + BW) or
/// AVX2 + FMA where the CPU has them (detected at run time), else for the baseline, so that
/// the compiler vectorizes it as wide as the CPU allows. The result is the same on every path:
/// Rust contracts no multiply-add into an FMA on its own.
macro_rules! multiversion {
    ($body:ident($($a:ident: $t:ty),* $(,)?) -> $r:ty) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f,avx512bw")]
            fn v4($($a: $t),*) -> $r {
                $body($($a),*)
            }
            #[target_feature(enable = "avx2,fma")]
            fn v3($($a: $t),*) -> $r {
                $body($($a),*)
            }
            if std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512bw")
            {
                // SAFETY: the features were just detected.
                unsafe { v4($($a),*) }
            } else if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
            {
                // SAFETY: as above.
                unsafe { v3($($a),*) }
            } else {
                $body($($a),*)
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $body($($a),*)
        }
    }};
}
/// Also for plain loops outside the kernels (e.g. the map strokes of `scene::stroke`).
pub(crate) use multiversion;

pub mod amx;
pub mod attn;
pub mod bf16;
pub mod cpu;
pub mod dpbf16;
pub mod pca;
pub mod q4;
pub mod q8;
pub mod q8mm;
pub mod ragged;

/// An output buffer shared by the tasks of a parallel kernel, each writing a disjoint part of
/// it (the buffer outlives the tasks: they are joined before it is read).
#[derive(Clone, Copy)]
pub(crate) struct SendPtr(pub(crate) *mut f32);
// SAFETY: only used for writes to disjoint regions, joined before the buffer is read.
unsafe impl Sync for SendPtr {}
unsafe impl Send for SendPtr {}

/// Bytes that stay put while shared (a read-only map of a checkpoint file), which weight
/// matrices can compute from in place; `Send + Sync` for the kernels' threads.
pub type SharedBytes = std::sync::Arc<dyn AsRef<[u8]> + Send + Sync>;

/// Types whose every bit pattern is a value and that have no padding, so that file bytes
/// can be read as them.
///
/// # Safety
/// Implement only for such types.
pub(crate) unsafe trait Plain: Copy {}
// SAFETY: integers, bf16 (a transparent u16), `Q64` (repr(C) [i8; 64]) and `Q4Chunk`
// (repr(C) [u8; 32]).
unsafe impl Plain for u16 {}
unsafe impl Plain for half::bf16 {}
unsafe impl Plain for q8::Q64 {}
unsafe impl Plain for q4::Q4Chunk {}

/// `len` values of `T` at byte `start` of `bytes`, if they fit there and the address is
/// aligned to `align` (at least `T`'s). Little-endian files, so big-endian hosts get `None`.
pub(crate) fn shared_slice<T: Plain>(
    bytes: &SharedBytes,
    start: usize,
    len: usize,
    align: usize,
) -> Option<&[T]> {
    let b: &[u8] = (**bytes).as_ref();
    let end = start.checked_add(len.checked_mul(std::mem::size_of::<T>())?)?;
    let ptr = b.as_ptr() as usize + start;
    let align = align.max(std::mem::align_of::<T>());
    if end > b.len() || !ptr.is_multiple_of(align) || cfg!(target_endian = "big") {
        return None;
    }
    // SAFETY: in range and aligned (checked above), `T: Plain` (any bits are a value), and
    // the bytes are not written while `bytes` lives (a read-only file map).
    Some(unsafe { std::slice::from_raw_parts(ptr as *const T, len) })
}

/// Where a quantized matrix's blocks live: owned, or in place at byte offsets of shared bytes
/// (a saved blocks file, mapped). `C` is one chunk of values (int8 or packed int4), `u16` the
/// f16 scale bits; the matrix knows the lengths.
pub(crate) enum BlockStore<C: Plain> {
    Owned {
        qs: Vec<C>,
        scales: Vec<u16>,
    },
    Mapped {
        bytes: SharedBytes,
        qs: usize,
        scales: usize,
    },
}

impl<C: Plain> BlockStore<C> {
    /// `n_chunks` chunks at `qs` and `n_scales` scales at `scales` of `bytes`, if they fit and
    /// are aligned (`C`'s own alignment for the chunks, 2 for the scales).
    pub(crate) fn mapped(
        bytes: SharedBytes,
        qs: usize,
        scales: usize,
        n_chunks: usize,
        n_scales: usize,
    ) -> Option<Self> {
        let align = std::mem::align_of::<C>();
        shared_slice::<C>(&bytes, qs, n_chunks, align)?;
        shared_slice::<u16>(&bytes, scales, n_scales, 2)?;
        Some(BlockStore::Mapped { bytes, qs, scales })
    }

    pub(crate) fn is_mapped(&self) -> bool {
        matches!(self, BlockStore::Mapped { .. })
    }

    /// The `n_chunks` chunks (the length the store was made with).
    pub(crate) fn chunks(&self, n_chunks: usize) -> &[C] {
        match self {
            BlockStore::Owned { qs, .. } => qs,
            BlockStore::Mapped { bytes, qs, .. } => {
                shared_slice(bytes, *qs, n_chunks, std::mem::align_of::<C>())
                    .expect("checked by mapped")
            }
        }
    }

    /// The `n_scales` scales (bits of f16).
    pub(crate) fn scales(&self, n_scales: usize) -> &[u16] {
        match self {
            BlockStore::Owned { scales, .. } => scales,
            BlockStore::Mapped { bytes, scales, .. } => {
                shared_slice(bytes, *scales, n_scales, 2).expect("checked by mapped")
            }
        }
    }
}

/// A `Vec` of `n` values written in parallel by `fill(start, chunk)` (each chunk of up to
/// 64 Ki values once, `start` its first index), without zeroing it first; a large one is
/// asked for transparent huge pages. Loading a multi-GB checkpoint spent ~15 % of its time
/// zeroing buffers it then overwrote, and as much again in 4 KiB page faults.
pub(crate) fn par_filled<T: Send + Copy>(
    n: usize,
    fill: impl Fn(usize, &mut [std::mem::MaybeUninit<T>]) + Sync,
) -> Vec<T> {
    use rayon::prelude::*;
    const CHUNK: usize = 1 << 16;
    let mut v: Vec<T> = Vec::with_capacity(n);
    let bytes = n * std::mem::size_of::<T>();
    #[cfg(target_os = "linux")]
    if bytes >= 4 << 20 {
        // SAFETY: advice on memory this Vec owns (its whole capacity); MADV_HUGEPAGE changes
        // no contents, and failure (e.g. THP off) is harmless.
        unsafe {
            let p = v.as_mut_ptr() as usize;
            let start = p.div_ceil(4096) * 4096;
            let end = (p + bytes) / 4096 * 4096;
            if end > start {
                libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
            }
        }
    }
    v.spare_capacity_mut()[..n]
        .par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(i, c)| fill(i * CHUNK, c));
    // SAFETY: the loop above wrote every one of the first `n` values (`fill` must initialise
    // its whole chunk; callers below write each element exactly once).
    unsafe { v.set_len(n) };
    v
}
