//! Keeps freed activation memory in the process instead of handing it back to the kernel.
//!
//! Every op of the network allocates its output (candle tensors, the bf16 path's results):
//! on the medium model these are 1-30 MB each. glibc serves allocations above its mmap
//! threshold (128 KB, adapted upwards only after frees) with a fresh `mmap` and unmaps them on
//! free, so the next op's output page-faults again and the kernel zeroes every page: 18 % of
//! the medium model's samples were `clear_page_erms` under `perf` (vision + prefill + decode
//! with `--cpu-matmul bf16`). With the threshold at glibc's maximum (32 MiB) and the heap not
//! trimmed, freed blocks are reused as they are.
//!
//! The cost is resident memory: the heap keeps its high-water mark (the largest set of live
//! activations, which the peak RSS already counted) instead of shrinking between requests.
//! A user who set glibc's own `MALLOC_*_` variables or `GLIBC_TUNABLES` keeps them.

/// Applies the settings once per process; a no-op off glibc.
pub fn keep_freed_memory() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let user_set = std::env::vars_os().any(|(k, _)| {
            let k = k.to_string_lossy();
            k.starts_with("MALLOC_") || k == "GLIBC_TUNABLES"
        });
        if !user_set {
            apply();
        }
    });
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn apply() {
    // glibc's largest allowed mmap threshold on 64-bit (HEAP_MAX_SIZE / 2).
    const MMAP_THRESHOLD: libc::c_int = 32 << 20;
    // Trim the top of the heap only when 1 GiB is free there; extend it 64 MiB at a time.
    const TRIM_THRESHOLD: libc::c_int = 1 << 30;
    const TOP_PAD: libc::c_int = 64 << 20;
    // SAFETY: mallopt only changes allocator parameters; it is called before the model's
    // threads start allocating (and is thread-safe in glibc regardless).
    let ok = unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
            && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
            && libc::mallopt(libc::M_TOP_PAD, TOP_PAD) == 1
    };
    if !ok {
        tracing::debug!("mallopt refused the heap settings; glibc's defaults stay");
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn apply() {}
