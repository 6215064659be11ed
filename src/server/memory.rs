//! Keeping resident memory flat under a steady stream of large requests (glibc malloc).
//!
//! Every Plan request carries megabytes (the BEV tensor, its f32 copy, the PCA image). glibc
//! serves allocations above `M_MMAP_THRESHOLD` with `mmap` and gives them back to the OS on
//! free, but that threshold is dynamic by default: the first free of a large mapped block
//! raises it to the block's size (up to 32 MiB), after which each request's buffers come from
//! the per-thread heap arenas, which fragment and keep their pages. Resident memory then
//! creeps up for thousands of requests. Pinning the threshold (which turns the dynamic
//! adjustment off) and bounding the number of arenas keep it flat; the cost is a few hundred
//! page faults per request, well under a millisecond.

/// Large-allocation threshold: below a 64-channel 100 x 100 f16 grid, above everyday buffers.
pub const MMAP_THRESHOLD: usize = 256 * 1024;
/// Heap arenas (glibc's default is 8 per core).
pub const ARENA_MAX: usize = 2;

/// Set to `off` to keep glibc's defaults (e.g. to compare: `cargo bench --bench soak`).
pub const TUNE_ENV: &str = "BEVVLM_MALLOC_TUNE";

/// Applies [`MMAP_THRESHOLD`] and [`ARENA_MAX`] unless the operator set glibc's own
/// `MALLOC_MMAP_THRESHOLD_` / `MALLOC_ARENA_MAX`, which then win, or [`TUNE_ENV`]`=off`. Call
/// once, early, before the runtime starts its threads. A no-op where the allocator is not
/// glibc's.
pub fn tune_allocator() {
    if std::env::var(TUNE_ENV).is_ok_and(|v| v == "off" || v == "0") {
        return;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let set = |env: &str, param: libc::c_int, value: usize| {
            if std::env::var_os(env).is_none() {
                // SAFETY: mallopt only changes allocator parameters; called before other threads
                // allocate heavily, and glibc serialises it internally.
                let ok = unsafe { libc::mallopt(param, value as libc::c_int) };
                if ok != 1 {
                    tracing::warn!(env, value, "mallopt failed");
                }
            }
        };
        set(
            "MALLOC_MMAP_THRESHOLD_",
            libc::M_MMAP_THRESHOLD,
            MMAP_THRESHOLD,
        );
        set("MALLOC_ARENA_MAX", libc::M_ARENA_MAX, ARENA_MAX);
    }
}
