//! The threads the planner computes on.
//!
//! Model compute saturates every core it is given. If it ran at the same OS priority as the
//! tokio workers, a request arriving during a batch would wait for a time slice before it
//! could even be refused, and RESOURCE_EXHAUSTED / UNAVAILABLE would come back in tens of
//! milliseconds under exactly the load where they matter. So batches run inside a dedicated
//! rayon pool whose threads have a higher `nice` value: the network path preempts compute
//! when it has work (a few microseconds per call) and compute gets everything else. Candle's
//! CPU kernels and our mat-vec kernels use the current rayon pool, so they stay inside it.

use crate::error::{Error, Result};

/// A rayon pool at a lowered OS scheduling priority (see the module docs).
pub struct ComputePool {
    pool: rayon::ThreadPool,
    nice: i32,
}

impl ComputePool {
    /// `threads` = 0 means one per available core; `nice` = 0 keeps the default priority.
    /// Raising the nice value needs no privilege; where the OS has no per-thread nice
    /// (non-Linux) it is ignored.
    pub fn new(threads: usize, nice: i32) -> Result<Self> {
        Self::named("compute", threads, nice)
    }

    /// As [`new`](Self::new), with the threads named `bevvlm-<name>-<i>`.
    pub fn named(name: &'static str, threads: usize, nice: i32) -> Result<Self> {
        let nice = nice.clamp(0, 19);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(move |i| format!("bevvlm-{name}-{i}"))
            .start_handler(move |_| lower_priority(nice))
            .build()
            .map_err(|e| Error::Internal(format!("compute pool: {e}")))?;
        Ok(ComputePool { pool, nice })
    }

    /// Runs `f` on the pool: the calling thread blocks, `f` and every rayon job it spawns run
    /// on the pool's threads.
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.pool.install(f)
    }

    /// Queues `f` on the pool (first in, first out) without waiting for it.
    pub fn spawn(&self, f: impl FnOnce() + Send + 'static) {
        self.pool.spawn_fifo(f)
    }

    pub fn threads(&self) -> usize {
        self.pool.current_num_threads()
    }

    pub fn nice(&self) -> i32 {
        self.nice
    }
}

#[cfg(target_os = "linux")]
fn lower_priority(nice: i32) {
    // SAFETY: plain syscalls on the calling thread's own id; no memory is shared.
    let tid = unsafe { libc::gettid() } as libc::id_t;
    let current = unsafe { libc::getpriority(libc::PRIO_PROCESS, tid) };
    if nice <= current {
        return; // already at least this low (never raise: that needs privilege)
    }
    let rc = unsafe { libc::setpriority(libc::PRIO_PROCESS, tid, nice) };
    if rc != 0 {
        tracing::warn!(nice, "could not lower the compute thread's priority");
    }
}

#[cfg(not(target_os = "linux"))]
fn lower_priority(_nice: i32) {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_on_the_pool_at_the_lowered_priority() {
        let pool = ComputePool::new(2, 7).unwrap();
        assert_eq!(pool.threads(), 2);
        let (name, sum) = pool.install(|| {
            use rayon::prelude::*;
            let name = std::thread::current().name().map(str::to_owned);
            (name, (0..1000u64).into_par_iter().sum::<u64>())
        });
        assert_eq!(sum, 499_500);
        assert!(name.unwrap().starts_with("bevvlm-compute-"));
        #[cfg(target_os = "linux")]
        {
            // Where a sandbox forbids setpriority (seccomp), the pool still works, unlowered.
            let allowed = std::thread::spawn(|| unsafe {
                let tid = libc::gettid() as libc::id_t;
                let now = libc::getpriority(libc::PRIO_PROCESS, tid);
                libc::setpriority(libc::PRIO_PROCESS, tid, now.max(0) + 1) == 0
            })
            .join()
            .unwrap();
            if !allowed {
                return;
            }
            let prio = pool.install(|| unsafe {
                libc::getpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t)
            });
            assert!(prio >= 7, "compute thread nice {prio}");
        }
    }
}
