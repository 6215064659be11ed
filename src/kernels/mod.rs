//! Hand-written CPU kernels: every `unsafe` SIMD / AMX block of the crate, behind safe functions
//! that detect the CPU's features at run time (or need none: SSE2 is the x86_64 baseline) and
//! fall back to portable code.
//!
//! - [`bf16`]: the bf16 weights of `--weights bf16` (f32 arithmetic) and their AVX2 mat-vec;
//! - [`cpu`]: the multi-threaded AVX2 / AVX-512 f32 mat-vec of the decode steps and the decode
//!   attention (candle tensors in, `None` when a layout does not fit);
//! - [`amx`]: the Intel AMX bf16 tile matmul of the many-row linears (the server turns it on
//!   where the CPU has it);
//! - [`pca`]: the PCA projection's per-pixel and Gram-block loops (SSE2);
//! - [`q8`]: the int8 (Q8_0-like) weights of `--weights int8` and their AVX-512 VNNI mat-vec;
//! - [`ragged`]: the decode attention of a running batch whose sequences keep their own
//!   caches (continuous batching).
//!
//! Callers outside this module contain no `unsafe` for these kernels.

pub mod amx;
pub mod bf16;
pub mod cpu;
pub mod pca;
pub mod q8;
pub mod ragged;
