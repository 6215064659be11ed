//! Continuous batching: requests join a running batch between decoder steps.
//!
//! The queue is the same as for static batches (levels, capacity, expiry, cancellation,
//! drain); what differs is who takes from it. A [`Driver`] thread owns a [`Stepper`] (the
//! engine plugs in the planner's running batch) and loops: take what may join (up to
//! `max_batch_size` live sequences), let it join (vision + prefill), run one step, answer
//! the sequences that finished, and withdraw live ones whose client went away (cancelled) or
//! whose deadline came (expired, answered DEADLINE_EXCEEDED). A request never waits for a
//! whole batch: it waits at most for the step in progress.
//!
//! When nothing is live the rules of the static batcher apply, so a lone request starts at
//! once ([`super::BatcherConfig::eager`]) and the queue delay is only spent while a fuller first
//! batch can still form; while sequences are live, queued requests join at the next step.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use tokio::sync::{oneshot, watch};

use super::{Done, Shared, oldest, prune, shed_doubtful, take, wake_time};
use crate::error::{Error, Result};

/// The running batch a [`Driver`] schedules. Jobs are named by the driver's ids; every call
/// returns the jobs that left the batch with their results (finished, failed, or lost with a
/// failed batch), each exactly once.
pub trait Stepper<J, R> {
    /// Jobs join the batch (their first step comes at the next [`step`](Self::step)).
    fn join(&mut self, jobs: Vec<(u64, J)>) -> Vec<(u64, R)>;
    /// One decoder step for every live job.
    fn step(&mut self) -> Vec<(u64, R)>;
    /// Withdraws jobs without a result for them.
    fn remove(&mut self, ids: &[u64]) -> Vec<(u64, R)>;
    /// Live jobs.
    fn live(&self) -> usize;
    /// Tokens the live jobs hold in their caches (for [`super::BatcherConfig::max_batch_tokens`]).
    fn cached_tokens(&self) -> usize {
        0
    }
}

/// Where a [`Driver`] runs a busy stretch (see [`Driver::run_in`]).
pub type Enter<'a> = &'a dyn Fn(&mut (dyn FnMut() + Send));

/// A job in the running batch.
struct Live<R> {
    reply: oneshot::Sender<Result<Done<R>>>,
    deadline: Option<Instant>,
    queue_wait: Duration,
    joined: Instant,
    /// Live sequences right after it joined.
    batch_size: usize,
}

/// Runs the continuous-batching loop on the thread [`super::Batcher::spawn_continuous`] gave
/// it (see the module docs).
pub struct Driver<J, R> {
    pub(super) shared: Arc<Shared<J, R>>,
    pub(super) idle: watch::Sender<bool>,
}

impl<J: Send, R: Send> Driver<J, R> {
    /// Schedules `st` until every [`super::Batcher`] handle is gone and nothing is live.
    pub fn run(self, st: &mut (dyn Stepper<J, R> + Send)) {
        self.run_in(st, &|busy| busy())
    }

    /// [`run`](Self::run), with each busy stretch (from the first join until nothing is
    /// live) run by `enter`; the idle waits stay on the scheduler's thread. The engine
    /// enters its compute pool there, so the steps of a stretch run on the pool's threads
    /// without a hand-off between threads per step (about 5 % of a lone plan on the
    /// embedded model, `cargo bench --bench vlm_batch`).
    pub fn run_in(self, st: &mut (dyn Stepper<J, R> + Send), enter: Enter<'_>) {
        let sh = &self.shared;
        let mut live: HashMap<u64, Live<R>> = HashMap::new();
        let mut next_id = 0u64;
        loop {
            let notified = sh.notify.notified();
            let (joining, wake_at) = self.joiners(st);
            if joining.is_empty() && st.live() == 0 {
                // Nothing running (the queue may hold requests waiting for a fuller batch).
                self.idle.send_if_modified(|v| !std::mem::replace(v, true));
                if wake_at.is_none() && Arc::strong_count(sh) == 1 {
                    return; // every Batcher handle is gone
                }
                let until = wake_at.unwrap_or_else(|| Instant::now() + Duration::from_millis(250));
                wait_notified(notified, until);
                continue;
            }
            self.idle.send_if_modified(|v| std::mem::replace(v, false));
            drop(notified);
            let mut first = Some(joining);
            let (live, next_id, st) = (&mut live, &mut next_id, &mut *st);
            enter(&mut || {
                loop {
                    let joining = match first.take() {
                        Some(j) => j,
                        None => self.joiners(st).0,
                    };
                    if joining.is_empty() && st.live() == 0 {
                        return;
                    }
                    self.turn(st, live, next_id, joining);
                }
            });
        }
    }

    /// Under the queue's lock: expires and sheds, and takes the requests that may join now;
    /// or, when nothing is live and a fuller first batch can still form, when to look again.
    fn joiners(&self, st: &dyn Stepper<J, R>) -> (Vec<super::Entry<J, R>>, Option<Instant>) {
        let sh = &self.shared;
        let cfg = &sh.cfg;
        let mut q = sh.queue.lock().expect("queue lock");
        let now = Instant::now();
        let need = sh.budget_needed(0);
        prune(&mut q, &sh.metrics, now, need);
        let running = st.live();
        let mut free = cfg.max_batch_size.saturating_sub(running);
        // The token budget: nobody joins a batch whose caches already hold it (a sequence
        // that joins may still grow past it, by at most one plan).
        if cfg.max_batch_tokens > 0 && running > 0 && st.cached_tokens() >= cfg.max_batch_tokens {
            free = 0;
        }
        let mut wake_at = None;
        let mut joining = Vec::new();
        if let (true, Some(t0)) = (free > 0, oldest(&q)) {
            let due = t0 + cfg.max_queue_delay;
            let nothing_coming = cfg.eager && sh.incoming.load(Ordering::Acquire) == 0;
            if running > 0 || q.len >= free || due <= now || q.closed || nothing_coming {
                let high = sh.service_time_high() + cfg.deadline_margin;
                shed_doubtful(&mut q, &sh.metrics, now, high, free);
                joining = take(&mut q, free);
            } else {
                wake_at = Some(wake_time(&q, due, need));
            }
        }
        sh.metrics.queue_depth.set(q.len as i64);
        (joining, wake_at)
    }

    /// One scheduling turn while busy: `joining` joins, one step runs, the finished are
    /// answered and the cancelled or expired withdrawn.
    fn turn(
        &self,
        st: &mut dyn Stepper<J, R>,
        live: &mut HashMap<u64, Live<R>>,
        next_id: &mut u64,
        joining: Vec<super::Entry<J, R>>,
    ) {
        let sh = &self.shared;
        if !joining.is_empty() {
            let now = Instant::now();
            let mut jobs = Vec::with_capacity(joining.len());
            for e in joining {
                let id = *next_id;
                *next_id += 1;
                let wait = now - e.enqueued;
                sh.metrics.queue_wait.observe(wait.as_secs_f64());
                live.insert(
                    id,
                    Live {
                        reply: e.reply,
                        deadline: e.deadline,
                        queue_wait: wait,
                        joined: now,
                        batch_size: 0,
                    },
                );
                jobs.push((id, e.job));
            }
            let ids: Vec<u64> = jobs.iter().map(|j| j.0).collect();
            let answered = guarded(st, live, |st| st.join(jobs));
            let size = st.live();
            sh.metrics.live_sequences.set(size as i64);
            for id in ids {
                if let Some(l) = live.get_mut(&id) {
                    l.batch_size = size;
                }
            }
            self.answer(live, answered);
        }
        if st.live() > 0 {
            sh.metrics.batch_size.observe(st.live() as f64);
            let answered = guarded(st, live, |st| st.step());
            // The gauge is right before anyone hears of the step's results.
            sh.metrics.live_sequences.set(st.live() as i64);
            self.answer(live, answered);
        }
        self.withdraw(st, live);
    }

    fn answer(&self, live: &mut HashMap<u64, Live<R>>, answered: Vec<(u64, R)>) {
        for (id, result) in answered {
            let Some(l) = live.remove(&id) else {
                tracing::error!(id, "the running batch answered an unknown job");
                continue;
            };
            self.shared.record_service_time(l.joined.elapsed());
            let _ = l.reply.send(Ok(Done {
                result,
                queue_wait: l.queue_wait,
                batch_size: l.batch_size.max(1),
            }));
        }
    }

    /// Withdraws live jobs whose deadline came (answered, counted as expired) or whose
    /// client went away (counted as cancelled).
    fn withdraw(&self, st: &mut dyn Stepper<J, R>, live: &mut HashMap<u64, Live<R>>) {
        let now = Instant::now();
        let margin = self.shared.cfg.deadline_margin;
        let expired = |l: &Live<R>| l.deadline.is_some_and(|d| d <= now + margin);
        let gone: Vec<u64> = live
            .iter()
            .filter(|(_, l)| expired(l) || l.reply.is_closed())
            .map(|(&id, _)| id)
            .collect();
        if gone.is_empty() {
            return;
        }
        for id in &gone {
            let l = live.remove(id).expect("listed above");
            let reason = if expired(&l) { "expired" } else { "cancelled" };
            self.shared
                .metrics
                .withdrawn
                .with_label_values(&[reason])
                .inc();
            if reason == "expired" {
                let _ = l.reply.send(Err(Error::DeadlineExceeded(
                    "the deadline passed while the plan was being generated".into(),
                )));
            }
        }
        let answered = guarded(st, live, |st| st.remove(&gone));
        self.shared.metrics.live_sequences.set(st.live() as i64);
        self.answer(live, answered);
    }
}

/// Waits on this (plain, non-runtime) thread until `notified` fires or `until` passes: the
/// future is polled with a waker that unparks the thread, so no tokio runtime is needed (the
/// scheduler may outlive the runtime that started it, e.g. at process exit).
fn wait_notified(notified: tokio::sync::futures::Notified<'_>, until: Instant) {
    struct Unpark(std::thread::Thread);
    impl std::task::Wake for Unpark {
        fn wake(self: Arc<Self>) {
            self.0.unpark();
        }
    }
    let waker = std::task::Waker::from(Arc::new(Unpark(std::thread::current())));
    let mut cx = std::task::Context::from_waker(&waker);
    let mut fut = std::pin::pin!(notified);
    loop {
        if std::future::Future::poll(fut.as_mut(), &mut cx).is_ready() {
            return;
        }
        let now = Instant::now();
        if now >= until {
            return;
        }
        std::thread::park_timeout(until - now);
    }
}

/// Runs one stepper call; if it panics, every live job is answered INTERNAL (and the stepper
/// is asked to drop them), so nothing accepted is silently lost.
fn guarded<J, R>(
    st: &mut dyn Stepper<J, R>,
    live: &mut HashMap<u64, Live<R>>,
    f: impl FnOnce(&mut dyn Stepper<J, R>) -> Vec<(u64, R)>,
) -> Vec<(u64, R)> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(&mut *st))) {
        Ok(answered) => answered,
        Err(_) => {
            tracing::error!(live = live.len(), "the running batch panicked");
            let ids: Vec<u64> = live.keys().copied().collect();
            let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| st.remove(&ids)));
            for (_, l) in live.drain() {
                let _ = l
                    .reply
                    .send(Err(Error::Internal("the running batch panicked".into())));
            }
            Vec::new()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::{Batcher, BatcherConfig, Priority};
    use super::*;
    use crate::metrics::Metrics;
    use std::sync::Mutex;

    /// A job is the number of steps it needs; its result is the list of step numbers it was
    /// live in. Each step takes `step_ms`; a job of 999 steps panics at its first step.
    struct Counting {
        live: Vec<(u64, u32, Vec<u32>)>,
        steps: u32,
        step_ms: u64,
        log: Arc<Mutex<Vec<String>>>,
    }

    impl Stepper<u32, Vec<u32>> for Counting {
        fn join(&mut self, jobs: Vec<(u64, u32)>) -> Vec<(u64, Vec<u32>)> {
            for (id, n) in jobs {
                self.log
                    .lock()
                    .unwrap()
                    .push(format!("join {n} at {}", self.steps));
                self.live.push((id, n, Vec::new()));
            }
            Vec::new()
        }

        fn step(&mut self) -> Vec<(u64, Vec<u32>)> {
            std::thread::sleep(Duration::from_millis(self.step_ms));
            if self.live.iter().any(|l| l.1 == 999) {
                panic!("a deliberate planner fault");
            }
            self.steps += 1;
            let s = self.steps;
            for l in &mut self.live {
                l.2.push(s);
            }
            let (done, live): (Vec<_>, Vec<_>) = std::mem::take(&mut self.live)
                .into_iter()
                .partition(|l| l.2.len() as u32 >= l.1);
            self.live = live;
            done.into_iter().map(|(id, _, r)| (id, r)).collect()
        }

        fn remove(&mut self, ids: &[u64]) -> Vec<(u64, Vec<u32>)> {
            self.live.retain(|l| !ids.contains(&l.0));
            Vec::new()
        }

        fn live(&self) -> usize {
            self.live.len()
        }

        /// Ten prompt tokens plus one per step taken.
        fn cached_tokens(&self) -> usize {
            self.live.iter().map(|l| 10 + l.2.len()).sum()
        }
    }

    fn start(max_batch: usize, step_ms: u64) -> (Batcher<u32, Vec<u32>>, Arc<Metrics>) {
        start_with(max_batch, 0, step_ms)
    }

    fn start_with(
        max_batch: usize,
        max_tokens: usize,
        step_ms: u64,
    ) -> (Batcher<u32, Vec<u32>>, Arc<Metrics>) {
        let metrics = Arc::new(Metrics::new());
        let cfg = BatcherConfig {
            max_batch_size: max_batch,
            max_queue_delay: Duration::from_millis(50),
            queue_capacity: 16,
            deadline_margin: Duration::from_millis(2),
            eager: true,
            continuous: true,
            max_batch_tokens: max_tokens,
        };
        let log = Arc::new(Mutex::new(Vec::new()));
        let b = Batcher::spawn_continuous(cfg, metrics.clone(), move |driver| {
            let mut st = Counting {
                live: Vec::new(),
                steps: 0,
                step_ms,
                log,
            };
            driver.run(&mut st);
        });
        (b, metrics)
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_request_joins_the_running_batch_and_leaves_before_it() {
        let (b, _m) = start(4, 5);
        let long = b.enqueue(40, Priority::Normal, None, None).unwrap();
        tokio::time::sleep(Duration::from_millis(30)).await;
        let t = Instant::now();
        let short = b.enqueue(3, Priority::Normal, None, None).unwrap();
        let short = short.wait().await.unwrap();
        // It joined within a step or two of arriving, not after the long one's 40 steps.
        assert!(
            t.elapsed() < Duration::from_millis(150),
            "{:?}",
            t.elapsed()
        );
        assert_eq!(short.result.len(), 3);
        assert_eq!(short.batch_size, 2);
        let long = long.wait().await.unwrap();
        assert_eq!(long.result.len(), 40);
        // The short one's steps are consecutive steps of the long one's.
        let first = short.result[0];
        assert!(long.result.contains(&first) && first > 1);
        assert_eq!(short.result, vec![first, first + 1, first + 2]);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_lone_request_starts_at_once_and_the_batch_limit_holds() {
        let (b, m) = start(2, 2);
        let t = Instant::now();
        let r = b
            .enqueue(1, Priority::Normal, None, None)
            .unwrap()
            .wait()
            .await
            .unwrap();
        // Eager: no 50 ms queue delay for a request nothing else is coming for.
        assert!(t.elapsed() < Duration::from_millis(40), "{:?}", t.elapsed());
        assert_eq!(r.result.len(), 1);
        let pending: Vec<_> = (0..5)
            .map(|_| b.enqueue(10, Priority::Normal, None, None).unwrap())
            .collect();
        for p in pending {
            let d = p.wait().await.unwrap();
            assert!(d.batch_size <= 2, "batch {}", d.batch_size);
        }
        let h = m.batch_size.get_sample_sum() / m.batch_size.get_sample_count() as f64;
        assert!(h <= 2.0, "mean live sequences per step {h}");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_token_budget_holds_back_joiners_until_it_frees() {
        // The first job holds 10 + its steps; with a budget of 15 the second may join only
        // while the first holds fewer than 15 tokens, i.e. during its first 5 steps.
        let (b, _m) = start_with(8, 15, 2);
        let first = b.enqueue(30, Priority::Normal, None, None).unwrap();
        tokio::time::sleep(Duration::from_millis(40)).await;
        let second = b.enqueue(3, Priority::Normal, None, None).unwrap();
        let first = first.wait().await.unwrap();
        let second = second.wait().await.unwrap();
        // It ran after the first finished, alone.
        assert_eq!(second.batch_size, 1);
        assert!(second.result[0] > *first.result.last().unwrap());
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn cancelled_and_expired_sequences_leave_the_running_batch() {
        let (b, m) = start(4, 5);
        let keep = b.enqueue(30, Priority::Normal, None, None).unwrap();
        let gone = b.enqueue(1000, Priority::Normal, None, None).unwrap();
        let deadline = Instant::now() + Duration::from_millis(60);
        let late = b
            .enqueue(1000, Priority::Normal, Some(deadline), None)
            .unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
        drop(gone);
        let e = late.wait().await.unwrap_err();
        assert!(matches!(e, Error::DeadlineExceeded(_)), "{e}");
        assert!(Instant::now() < deadline + Duration::from_millis(30));
        assert_eq!(keep.wait().await.unwrap().result.len(), 30);
        let w = |r: &str| m.withdrawn.with_label_values(&[r]).get();
        assert_eq!((w("expired"), w("cancelled")), (1, 1));
        // Nothing is left running: the batcher drains.
        b.close();
        tokio::time::timeout(Duration::from_secs(2), b.drained())
            .await
            .expect("drained");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_panicking_batch_fails_its_requests_and_the_next_ones_are_served() {
        let (b, _m) = start(4, 1);
        let a = b.enqueue(999, Priority::Normal, None, None).unwrap();
        let e = a.wait().await.unwrap_err();
        assert!(matches!(e, Error::Internal(_)), "{e}");
        let ok = b.enqueue(2, Priority::Normal, None, None).unwrap();
        assert_eq!(ok.wait().await.unwrap().result.len(), 2);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn close_finishes_the_running_batch_and_refuses_new_work() {
        let (b, _m) = start(4, 2);
        let running = b.enqueue(20, Priority::Normal, None, None).unwrap();
        tokio::time::sleep(Duration::from_millis(10)).await;
        b.close();
        assert!(b.enqueue(1, Priority::Normal, None, None).is_err());
        assert_eq!(running.wait().await.unwrap().result.len(), 20);
        tokio::time::timeout(Duration::from_secs(2), b.drained())
            .await
            .expect("drained");
    }
}
