//! Request batching in front of one compute resource: a bounded, priority-levelled queue
//! (FIFO within a level) drained either by static batches (this file, Triton semantics) or by
//! the continuous-batching scheduler ([`continuous`]: requests join a running decode batch
//! between steps), which shares the queue, its expiry and its service-time estimate.
//!
//! Static batches: one background task owns the queue. It sends a
//! batch at once when `max_batch_size` requests are waiting, otherwise when the **oldest** has
//! waited `max_queue_delay` — or, with [`BatcherConfig::eager`], at once when no request is on
//! its way ([`Batcher::incoming`]: admitted and being prepared), since waiting then only delays
//! a batch that cannot grow. Queueing never waits: a full or closed queue refuses
//! ([`Refused`]); who may come this far (capacity, state, deadline) is decided before, by the
//! engine's admission ([`crate::engine::admission`]). Before each batch the task drops entries
//! whose client went away (counted as cancelled) and entries whose deadline passed or will
//! pass before one batch could finish (answered `DEADLINE_EXCEEDED`, counted as expired): an
//! expired request is never computed.
//!
//! The batcher is generic over the job and result types; the engine plugs in "prepared frame ->
//! planner output" and runs [`crate::planner::Planner::plan_batch`] on the blocking pool (or the
//! planner's [`crate::planner::PlanSession`] on the scheduler thread). It also estimates the
//! service time (an EWMA of batch compute times; continuous: of a request's join-to-finish
//! time) that admission uses.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{Notify, oneshot, watch};

use crate::error::{Error, Result};
use crate::metrics::Metrics;

pub mod continuous;
pub use continuous::{Driver, Stepper};

/// Queue and batch settings.
#[derive(Debug, Clone, PartialEq)]
pub struct BatcherConfig {
    /// Largest batch sent to the planner.
    pub max_batch_size: usize,
    /// Longest the oldest queued request waits for a fuller batch.
    pub max_queue_delay: Duration,
    /// Requests that may wait at once; more are rejected with RESOURCE_EXHAUSTED.
    pub queue_capacity: usize,
    /// Answer a request this long before its deadline, so the client sees our
    /// DEADLINE_EXCEEDED rather than its own timer or tonic's CANCELLED (covers the response's
    /// trip back and the client's scheduling jitter).
    pub deadline_margin: Duration,
    /// Send a partial batch at once when no request is on its way ([`Batcher::incoming`]):
    /// the queue delay is only spent while a fuller batch can still form, so a lone request
    /// never waits for it.
    pub eager: bool,
    /// Continuous batching where the planner supports it ([`continuous`]): requests join
    /// the running batch between decoder steps instead of waiting for it to finish.
    pub continuous: bool,
    /// Continuous batching: no new sequence joins while the live ones hold this many tokens
    /// in their KV caches (0 = no limit; `max_batch_size` still bounds the sequences).
    pub max_batch_tokens: usize,
}

impl Default for BatcherConfig {
    fn default() -> Self {
        BatcherConfig {
            max_batch_size: 8,
            max_queue_delay: Duration::from_millis(5),
            queue_capacity: 64,
            deadline_margin: Duration::from_millis(25),
            eager: true,
            continuous: true,
            max_batch_tokens: 0,
        }
    }
}

/// Scheduling priority; higher levels are always served first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Priority {
    Low = 0,
    Normal = 1,
    High = 2,
}

const LEVELS: usize = 3;

/// What a finished request gets back.
#[derive(Debug)]
pub struct Done<R> {
    pub result: R,
    /// Time spent waiting in the queue.
    pub queue_wait: Duration,
    /// Size of the batch it ran in.
    pub batch_size: usize,
}

struct Entry<J, R> {
    job: J,
    enqueued: Instant,
    deadline: Option<Instant>,
    reply: oneshot::Sender<Result<Done<R>>>,
}

struct Queue<J, R> {
    levels: [VecDeque<Entry<J, R>>; LEVELS],
    len: usize,
    closed: bool,
}

struct Shared<J, R> {
    queue: Mutex<Queue<J, R>>,
    notify: Notify,
    cfg: BatcherConfig,
    metrics: Arc<Metrics>,
    /// EWMA of batch compute time, seconds, as f64 bits (0 = not measured yet).
    service_time: AtomicU64,
    /// EWMA of the service time's absolute deviation from `service_time` (RFC 6298's
    /// RTTVAR), seconds, as f64 bits.
    service_dev: AtomicU64,
    /// Requests on their way ([`Incoming`] guards alive).
    incoming: AtomicUsize,
}

impl<J, R> Shared<J, R> {
    fn service_time(&self) -> Duration {
        Duration::from_secs_f64(f64::from_bits(self.service_time.load(Ordering::Relaxed)))
    }

    fn expected_latency(&self, queued: usize) -> Duration {
        let ahead = queued / self.cfg.max_batch_size.max(1);
        self.service_time() * (ahead as u32 + 1)
    }

    /// The budget a request needs behind `queued` others to be answered in time.
    fn budget_needed(&self, queued: usize) -> Duration {
        self.expected_latency(queued) + self.cfg.deadline_margin
    }

    /// A service time few requests exceed: the mean plus [`DEVIATIONS`] mean deviations (the
    /// form of TCP's retransmission timeout, RFC 6298).
    fn service_time_high(&self) -> Duration {
        let dev = f64::from_bits(self.service_dev.load(Ordering::Relaxed));
        self.service_time() + Duration::from_secs_f64(DEVIATIONS * dev)
    }

    fn record_service_time(&self, d: Duration) {
        let d = d.as_secs_f64();
        let old = f64::from_bits(self.service_time.load(Ordering::Relaxed));
        let (new, dev) = if old == 0.0 {
            (d, 0.0)
        } else {
            let dev = f64::from_bits(self.service_dev.load(Ordering::Relaxed));
            (0.8 * old + 0.2 * d, 0.75 * dev + 0.25 * (d - old).abs())
        };
        self.service_time.store(new.to_bits(), Ordering::Relaxed);
        self.service_dev.store(dev.to_bits(), Ordering::Relaxed);
    }
}

/// Why the queue did not take a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refused {
    /// [`Batcher::close`] was called (draining).
    Closed,
    /// `queue_capacity` jobs are waiting.
    Full { waiting: usize },
}

#[cfg(test)]
impl From<Refused> for Error {
    fn from(r: Refused) -> Self {
        match r {
            Refused::Closed => Error::Unavailable("the server is draining".into()),
            Refused::Full { waiting } => Error::ResourceExhausted(format!(
                "queue full ({waiting} waiting); retry later or on another replica"
            )),
        }
    }
}

/// A queued job's answer, once its batch ran (or it expired in the queue). Dropping it
/// withdraws the job: the queue discards it uncomputed (counted as cancelled).
pub struct Pending<R> {
    rx: oneshot::Receiver<Result<Done<R>>>,
}

impl<R> Pending<R> {
    pub async fn wait(self) -> Result<Done<R>> {
        self.rx
            .await
            .unwrap_or_else(|_| Err(Error::Internal("the batcher stopped".into())))
    }
}

/// A request on its way to the batcher (admitted, being prepared): while any is alive an
/// eager batcher waits (up to the queue delay) for it to fill the batch. Dropped, or handed to
/// [`Batcher::enqueue`], it no longer counts.
pub struct Incoming<J, R> {
    shared: Arc<Shared<J, R>>,
}

impl<J, R> Drop for Incoming<J, R> {
    fn drop(&mut self) {
        self.shared.incoming.fetch_sub(1, Ordering::AcqRel);
        // The queue task may be waiting for this request; let it re-decide.
        self.shared.notify.notify_one();
    }
}

/// Handle to a running batcher; cheap to clone.
pub struct Batcher<J, R> {
    shared: Arc<Shared<J, R>>,
    idle: watch::Receiver<bool>,
}

impl<J, R> Clone for Batcher<J, R> {
    fn clone(&self) -> Self {
        Batcher {
            shared: self.shared.clone(),
            idle: self.idle.clone(),
        }
    }
}

impl<J: Send + 'static, R: Send + 'static> Batcher<J, R> {
    /// Spawns the queue task. `run` computes one batch (on the blocking pool) and must return
    /// one result per job, in order.
    pub fn spawn<F>(cfg: BatcherConfig, metrics: Arc<Metrics>, run: F) -> Self
    where
        F: Fn(Vec<J>) -> Vec<R> + Send + Sync + 'static,
    {
        let (batcher, shared, idle_tx) = Self::new(cfg, metrics);
        tokio::spawn(run_queue(shared, Arc::new(run), idle_tx));
        batcher
    }

    /// Spawns a continuous-batching scheduler instead ([`continuous`]): `run` is called on a
    /// thread of its own with the [`Driver`], builds the running batch and hands it to
    /// [`Driver::run`], which returns once every handle is gone. The scheduler thread needs
    /// no tokio runtime.
    pub fn spawn_continuous<F>(cfg: BatcherConfig, metrics: Arc<Metrics>, run: F) -> Self
    where
        F: FnOnce(Driver<J, R>) + Send + 'static,
    {
        let (batcher, shared, idle) = Self::new(cfg, metrics);
        let driver = Driver { shared, idle };
        std::thread::Builder::new()
            .name("bevvlm-scheduler".into())
            .spawn(move || run(driver))
            .expect("spawn the scheduler thread");
        batcher
    }

    fn new(
        cfg: BatcherConfig,
        metrics: Arc<Metrics>,
    ) -> (Self, Arc<Shared<J, R>>, watch::Sender<bool>) {
        assert!(cfg.max_batch_size > 0 && cfg.queue_capacity > 0);
        metrics.queue_capacity.set(cfg.queue_capacity as i64);
        let shared = Arc::new(Shared {
            queue: Mutex::new(Queue {
                levels: std::array::from_fn(|_| VecDeque::new()),
                len: 0,
                closed: false,
            }),
            notify: Notify::new(),
            cfg,
            metrics,
            service_time: AtomicU64::new(0),
            service_dev: AtomicU64::new(0),
            incoming: AtomicUsize::new(0),
        });
        let (idle_tx, idle_rx) = watch::channel(true);
        let batcher = Batcher {
            shared: shared.clone(),
            idle: idle_rx,
        };
        (batcher, shared, idle_tx)
    }

    /// Seeds the expected service time (e.g. from warm-up) used for up-front deadline checks.
    pub fn set_expected_service_time(&self, d: Duration) {
        self.shared.record_service_time(d);
    }

    /// How long before a deadline requests are answered.
    pub fn deadline_margin(&self) -> Duration {
        self.shared.cfg.deadline_margin
    }

    /// Current expected time to compute one batch.
    pub fn expected_service_time(&self) -> Duration {
        self.shared.service_time()
    }

    /// Expected time from submitting a request now to its result: its own batch plus the full
    /// batches already queued ahead of it (a running batch's remainder is not counted, so the
    /// estimate errs on the side of admitting).
    pub fn expected_latency(&self) -> Duration {
        self.shared.expected_latency(self.queue_len())
    }

    /// Requests waiting now.
    pub fn queue_len(&self) -> usize {
        self.shared.queue.lock().expect("queue lock").len
    }

    /// Announces a request that will be submitted soon (see [`Incoming`]).
    pub fn incoming(&self) -> Incoming<J, R> {
        self.shared.incoming.fetch_add(1, Ordering::AcqRel);
        Incoming {
            shared: self.shared.clone(),
        }
    }

    /// The budget a request queued now needs to be answered in time: the expected wait and
    /// service time plus the answer margin.
    pub fn budget_needed(&self) -> Duration {
        self.shared.budget_needed(self.queue_len())
    }

    /// Queues a job without waiting; `incoming` (its announcement, if any) stops counting once
    /// the job is queued or refused. The queue only refuses when it is closed or full: whether
    /// a request may come this far at all (capacity, deadline) is decided by the caller's
    /// admission ([`crate::engine::admission`]).
    pub fn enqueue(
        &self,
        job: J,
        priority: Priority,
        deadline: Option<Instant>,
        incoming: Option<Incoming<J, R>>,
    ) -> std::result::Result<Pending<R>, Refused> {
        let sh = &self.shared;
        let (tx, rx) = oneshot::channel();
        {
            let mut q = sh.queue.lock().expect("queue lock");
            if q.closed {
                return Err(Refused::Closed);
            }
            if q.len >= sh.cfg.queue_capacity {
                return Err(Refused::Full { waiting: q.len });
            }
            q.levels[priority as usize].push_back(Entry {
                job,
                enqueued: Instant::now(),
                deadline,
                reply: tx,
            });
            q.len += 1;
            sh.metrics.queue_depth.set(q.len as i64);
            // Queued: no longer on its way (counted down under the lock, so the queue task
            // never sees the request both queued and still coming).
            drop(incoming);
        }
        sh.notify.notify_one();
        Ok(Pending { rx })
    }

    /// [`enqueue`](Self::enqueue) and wait, a refusal as its error; with a deadline the wait
    /// ends `deadline_margin` before it (DEADLINE_EXCEEDED, the job withdrawn). For the tests:
    /// the engine keeps one timer over the whole request instead.
    #[cfg(test)]
    pub async fn submit(
        &self,
        job: J,
        priority: Priority,
        deadline: Option<Instant>,
    ) -> Result<Done<R>> {
        let pending = self.enqueue(job, priority, deadline, None)?;
        match deadline {
            Some(d) => {
                let answer_by = d.checked_sub(self.shared.cfg.deadline_margin).unwrap_or(d);
                tokio::time::timeout_at(answer_by.into(), pending.wait())
                    .await
                    .unwrap_or_else(|_| {
                        Err(Error::DeadlineExceeded(
                            "the deadline passed while the request was queued or running".into(),
                        ))
                    })
            }
            None => pending.wait().await,
        }
    }

    /// Stops admission (new submits get UNAVAILABLE); queued work still runs.
    pub fn close(&self) {
        self.shared.queue.lock().expect("queue lock").closed = true;
        self.shared.notify.notify_one();
    }

    /// Resolves once the queue is empty and no batch is running.
    pub async fn drained(&self) {
        let mut idle = self.idle.clone();
        loop {
            if *idle.borrow_and_update() && self.queue_len() == 0 {
                return;
            }
            if idle.changed().await.is_err() {
                return;
            }
        }
    }
}

/// Removes cancelled and expired entries, answering the expired ones.
///
/// An entry counts as expired once its deadline is nearer than `need` (one batch's expected
/// service time plus the answer margin): computing it would only produce a late answer, at
/// the expense of the requests behind it.
fn prune<J, R>(q: &mut Queue<J, R>, metrics: &Metrics, now: Instant, need: Duration) {
    for level in q.levels.iter_mut() {
        let before = level.len();
        let mut kept = VecDeque::with_capacity(before);
        for e in level.drain(..) {
            let expired = e.deadline.is_some_and(|d| d <= now + need);
            if expired {
                metrics.expired.inc();
                let _ = e.reply.send(Err(Error::DeadlineExceeded(
                    "the deadline passed while the request was queued".into(),
                )));
            } else if e.reply.is_closed() {
                metrics.cancelled.inc();
            } else {
                kept.push_back(e);
            }
        }
        q.len -= before - kept.len();
        *level = kept;
    }
    metrics.queue_depth.set(q.len as i64);
}

/// Mean deviations above the mean service time that [`Shared::service_time_high`] allows.
const DEVIATIONS: f64 = 2.0;

/// When more requests wait than `slots` can take, expires (answered DEADLINE_EXCEEDED, counted
/// as expired) the queued requests that would likely miss their deadline if they started now
/// (deadline within `need`, a high service-time estimate), lowest priority first, until no
/// more wait than fit: the slots go to requests that can still make it. A plan that is
/// computed and then withdrawn at its deadline is capacity lost for everyone (goodput under
/// overload); a doubtful request is only shed for one that can take its slot, never to leave
/// a slot empty.
fn shed_doubtful<J, R>(
    q: &mut Queue<J, R>,
    metrics: &Metrics,
    now: Instant,
    need: Duration,
    slots: usize,
) {
    let Queue { levels, len, .. } = q;
    for level in levels.iter_mut() {
        if *len <= slots {
            break;
        }
        let mut kept = VecDeque::with_capacity(level.len());
        for e in level.drain(..) {
            if *len > slots && e.deadline.is_some_and(|d| d <= now + need) {
                *len -= 1;
                metrics.expired.inc();
                let _ = e.reply.send(Err(Error::DeadlineExceeded(
                    "at the current load the plan would not be ready before the deadline".into(),
                )));
            } else {
                kept.push_back(e);
            }
        }
        *level = kept;
    }
}

fn oldest<J, R>(q: &Queue<J, R>) -> Option<Instant> {
    q.levels
        .iter()
        .filter_map(|l| l.front().map(|e| e.enqueued))
        .min()
}

/// When a queue task waiting for a fuller batch must look again: when the batch is `due`, or
/// earlier when a queued request becomes doomed (its deadline nearer than `need`), so that
/// expiries are answered promptly.
fn wake_time<J, R>(q: &Queue<J, R>, due: Instant, need: Duration) -> Instant {
    let first_deadline = q
        .levels
        .iter()
        .flat_map(|l| l.iter().filter_map(|e| e.deadline))
        .min();
    let first_doomed = first_deadline.map(|d| d.checked_sub(need).unwrap_or(d));
    first_doomed.map_or(due, |d| d.min(due))
}

/// Takes up to `n` entries, highest priority first, FIFO within a level.
fn take<J, R>(q: &mut Queue<J, R>, n: usize) -> Vec<Entry<J, R>> {
    let mut out = Vec::with_capacity(n.min(q.len));
    for level in q.levels.iter_mut().rev() {
        while out.len() < n {
            match level.pop_front() {
                Some(e) => out.push(e),
                None => break,
            }
        }
    }
    q.len -= out.len();
    out
}

async fn run_queue<J, R, F>(shared: Arc<Shared<J, R>>, run: Arc<F>, idle: watch::Sender<bool>)
where
    J: Send + 'static,
    R: Send + 'static,
    F: Fn(Vec<J>) -> Vec<R> + Send + Sync + 'static,
{
    let cfg = shared.cfg.clone();
    loop {
        // Wait for a batch to be due.
        let batch = loop {
            let notified = shared.notify.notified();
            let wake_at = {
                let mut q = shared.queue.lock().expect("queue lock");
                let now = Instant::now();
                let need = shared.budget_needed(0);
                prune(&mut q, &shared.metrics, now, need);
                match oldest(&q) {
                    None if q.closed => {
                        let _ = idle.send(true);
                        // Keep answering (nothing) until every handle is gone.
                        None
                    }
                    None => None,
                    Some(t0) => {
                        let due = t0 + cfg.max_queue_delay;
                        let nothing_coming =
                            cfg.eager && shared.incoming.load(Ordering::Acquire) == 0;
                        if q.len >= cfg.max_batch_size || due <= now || q.closed || nothing_coming {
                            let high = shared.service_time_high() + cfg.deadline_margin;
                            shed_doubtful(&mut q, &shared.metrics, now, high, cfg.max_batch_size);
                            let b = take(&mut q, cfg.max_batch_size);
                            shared.metrics.queue_depth.set(q.len as i64);
                            break b;
                        }
                        Some(wake_time(&q, due, need))
                    }
                }
            };
            match wake_at {
                Some(t) => {
                    tokio::select! {
                        _ = notified => {},
                        _ = tokio::time::sleep_until(t.into()) => {},
                    }
                }
                None => {
                    if Arc::strong_count(&shared) == 1 {
                        return; // every Batcher handle is gone
                    }
                    tokio::select! {
                        _ = notified => {},
                        // Re-check periodically so a dropped handle ends the task.
                        _ = tokio::time::sleep(Duration::from_millis(250)) => {},
                    }
                }
            }
        };
        let _ = idle.send(false);
        let now = Instant::now();
        let n = batch.len();
        let mut jobs = Vec::with_capacity(n);
        let mut replies = Vec::with_capacity(n);
        for e in batch {
            let wait = now - e.enqueued;
            shared.metrics.queue_wait.observe(wait.as_secs_f64());
            jobs.push(e.job);
            replies.push((e.reply, wait));
        }
        shared.metrics.batch_size.observe(n as f64);
        let run = run.clone();
        let t = Instant::now();
        let results = tokio::task::spawn_blocking(move || run(jobs)).await;
        shared.record_service_time(t.elapsed());
        match results {
            Ok(results) if results.len() == n => {
                for ((reply, queue_wait), result) in replies.into_iter().zip(results) {
                    let _ = reply.send(Ok(Done {
                        result,
                        queue_wait,
                        batch_size: n,
                    }));
                }
            }
            Ok(results) => {
                let msg = format!("planner returned {} results for {n} jobs", results.len());
                for (reply, _) in replies {
                    let _ = reply.send(Err(Error::Internal(msg.clone())));
                }
            }
            Err(e) => {
                for (reply, _) in replies {
                    let _ = reply.send(Err(Error::Internal(format!("batch panicked: {e}"))));
                }
            }
        }
        let empty = shared.queue.lock().expect("queue lock").len == 0;
        if empty {
            let _ = idle.send(true);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    fn cfg(max_batch: usize, delay_ms: u64, cap: usize) -> BatcherConfig {
        BatcherConfig {
            max_batch_size: max_batch,
            max_queue_delay: Duration::from_millis(delay_ms),
            queue_capacity: cap,
            deadline_margin: Duration::from_millis(2),
            eager: false,
            continuous: false,
            max_batch_tokens: 0,
        }
    }

    /// Under contention the requests whose deadline is too near for a high service-time
    /// estimate are shed, lowest priority first, but only as many as keep the slots full;
    /// without contention nothing is shed.
    #[test]
    fn doubtful_requests_are_shed_only_for_requests_that_take_their_slot() {
        let metrics = Metrics::new();
        let now = Instant::now();
        let mut q: Queue<u32, u32> = Queue {
            levels: Default::default(),
            len: 0,
            closed: false,
        };
        let push = |q: &mut Queue<u32, u32>, job: u32, p: Priority, ms: Option<u64>| {
            let (tx, rx) = oneshot::channel();
            q.levels[p as usize].push_back(Entry {
                job,
                enqueued: now,
                deadline: ms.map(|ms| now + Duration::from_millis(ms)),
                reply: tx,
            });
            q.len += 1;
            (job, rx)
        };
        let replies = vec![
            push(&mut q, 1, Priority::Normal, Some(10)), // doubtful
            push(&mut q, 2, Priority::Normal, None),
            push(&mut q, 3, Priority::High, Some(10)), // doubtful, high priority
            push(&mut q, 4, Priority::Low, Some(10)),  // doubtful, low priority
            push(&mut q, 5, Priority::Normal, Some(1000)),
        ];
        let need = Duration::from_millis(50);
        // 5 waiting for 3 slots: the low-priority doubtful one goes first, then job 1; job 3
        // stays (the slots are full without shedding it).
        shed_doubtful(&mut q, &metrics, now, need, 3);
        let left: Vec<u32> = take(&mut q, 10).iter().map(|e| e.job).collect();
        assert_eq!(left, vec![3, 2, 5]);
        assert_eq!(metrics.expired.get(), 2);
        for (job, mut rx) in replies {
            match rx.try_recv() {
                Ok(Err(Error::DeadlineExceeded(_))) => assert!(job == 1 || job == 4, "{job}"),
                Err(_) => assert!([2, 3, 5].contains(&job), "{job}"),
                Ok(other) => panic!("job {job}: {other:?}"),
            }
        }
        // No contention: a doubtful request keeps its chance.
        let _kept = push(&mut q, 6, Priority::Normal, Some(10));
        shed_doubtful(&mut q, &metrics, now, need, 1);
        assert_eq!(q.len, 1);
        assert_eq!(metrics.expired.get(), 2);
    }

    /// The high service-time estimate is the mean when every sample is the same, and rises
    /// above it by the spread of the samples.
    #[test]
    fn the_high_service_time_follows_the_spread() {
        let (_b, sh, _idle) = Batcher::<u32, u32>::new(cfg(4, 5, 8), Arc::new(Metrics::new()));
        for _ in 0..20 {
            sh.record_service_time(Duration::from_millis(100));
        }
        assert_eq!(sh.service_time_high(), sh.service_time());
        for i in 0..40 {
            sh.record_service_time(Duration::from_millis(if i % 2 == 0 { 50 } else { 150 }));
        }
        let (mean, high) = (sh.service_time(), sh.service_time_high());
        assert!(high > mean + Duration::from_millis(50), "{mean:?} {high:?}");
        assert!(
            high < mean + Duration::from_millis(250),
            "{mean:?} {high:?}"
        );
    }

    /// Doubles each job after `ms` milliseconds; records batch sizes.
    fn slow_double(ms: u64, sizes: Arc<Mutex<Vec<usize>>>) -> impl Fn(Vec<u32>) -> Vec<u32> {
        move |jobs| {
            sizes.lock().unwrap().push(jobs.len());
            std::thread::sleep(Duration::from_millis(ms));
            jobs.into_iter().map(|j| j * 2).collect()
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn full_batch_goes_at_once_and_results_match_jobs() {
        let sizes = Arc::new(Mutex::new(Vec::new()));
        let b = Batcher::spawn(
            cfg(4, 10_000, 16),
            Arc::new(Metrics::new()),
            slow_double(1, sizes.clone()),
        );
        let t = Instant::now();
        let futs: Vec<_> = (0..4u32)
            .map(|i| {
                let b = b.clone();
                tokio::spawn(async move { b.submit(i, Priority::Normal, None).await })
            })
            .collect();
        for (i, f) in futs.into_iter().enumerate() {
            let d = f.await.unwrap().unwrap();
            assert_eq!(d.result, 2 * i as u32);
            assert_eq!(d.batch_size, 4);
        }
        // Did not wait for the 10 s queue delay.
        assert!(t.elapsed() < Duration::from_secs(5));
        assert_eq!(*sizes.lock().unwrap(), vec![4]);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn partial_batch_goes_after_the_queue_delay() {
        let sizes = Arc::new(Mutex::new(Vec::new()));
        let b = Batcher::spawn(
            cfg(8, 50, 16),
            Arc::new(Metrics::new()),
            slow_double(0, sizes.clone()),
        );
        let t = Instant::now();
        let d = b.submit(21, Priority::Normal, None).await.unwrap();
        assert_eq!(d.result, 42);
        assert!(t.elapsed() >= Duration::from_millis(50));
        assert!(d.queue_wait >= Duration::from_millis(45));
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn eager_batcher_sends_a_lone_request_at_once() {
        let sizes = Arc::new(Mutex::new(Vec::new()));
        let b = Batcher::spawn(
            BatcherConfig {
                eager: true,
                ..cfg(8, 300, 16)
            },
            Arc::new(Metrics::new()),
            slow_double(0, sizes.clone()),
        );
        let t = Instant::now();
        let d = b.submit(21, Priority::Normal, None).await.unwrap();
        assert_eq!(d.result, 42);
        assert!(
            t.elapsed() < Duration::from_millis(150),
            "{:?}",
            t.elapsed()
        );
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn eager_batcher_waits_for_requests_on_their_way() {
        let sizes = Arc::new(Mutex::new(Vec::new()));
        let b = Batcher::spawn(
            BatcherConfig {
                eager: true,
                ..cfg(8, 2_000, 16)
            },
            Arc::new(Metrics::new()),
            slow_double(0, sizes.clone()),
        );
        let (ia, ib) = (b.incoming(), b.incoming());
        let t = Instant::now();
        let first = {
            let b = b.clone();
            tokio::spawn(async move {
                b.enqueue(1, Priority::Normal, None, Some(ia))
                    .unwrap()
                    .wait()
                    .await
            })
        };
        // The second is still being prepared: the first waits for it ...
        tokio::time::sleep(Duration::from_millis(100)).await;
        assert!(!first.is_finished(), "sent while a request was on its way");
        let second = b
            .enqueue(2, Priority::Normal, None, Some(ib))
            .unwrap()
            .wait()
            .await
            .unwrap();
        // ... and both go together as soon as nothing more is coming, not after 2 s.
        let first = first.await.unwrap().unwrap();
        assert_eq!((first.batch_size, second.batch_size), (2, 2));
        assert!(
            t.elapsed() < Duration::from_millis(1_000),
            "{:?}",
            t.elapsed()
        );
        assert_eq!(*sizes.lock().unwrap(), vec![2]);
        // A request that is announced and then abandoned (failed preparation) stops counting.
        let gone = b.incoming();
        let lone = {
            let b = b.clone();
            tokio::spawn(async move { b.submit(3, Priority::Normal, None).await })
        };
        tokio::time::sleep(Duration::from_millis(50)).await;
        drop(gone);
        let t = Instant::now();
        assert_eq!(lone.await.unwrap().unwrap().batch_size, 1);
        assert!(
            t.elapsed() < Duration::from_millis(500),
            "{:?}",
            t.elapsed()
        );
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn full_queue_is_rejected_at_once() {
        let sizes = Arc::new(Mutex::new(Vec::new()));
        let m = Arc::new(Metrics::new());
        let b = Batcher::spawn(cfg(1, 0, 2), m.clone(), slow_double(300, sizes));
        // One running, two queued: the queue (capacity 2) is full.
        let mut held = Vec::new();
        for i in 0..3u32 {
            let b = b.clone();
            held.push(tokio::spawn(async move {
                b.submit(i, Priority::Normal, None).await
            }));
            tokio::time::sleep(Duration::from_millis(30)).await;
        }
        let t = Instant::now();
        let err = b.submit(9, Priority::Normal, None).await.unwrap_err();
        assert!(matches!(err, Error::ResourceExhausted(_)), "{err}");
        assert!(t.elapsed() < Duration::from_millis(50));
        // Refusals are counted by the engine's admission, not here.
        assert_eq!(m.rejected.with_label_values(&["queue_full"]).get(), 0);
        for h in held {
            h.await.unwrap().unwrap();
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn expired_requests_are_answered_and_never_computed() {
        let computed = Arc::new(AtomicUsize::new(0));
        let c2 = computed.clone();
        let m = Arc::new(Metrics::new());
        let b = Batcher::spawn(cfg(1, 0, 8), m.clone(), move |jobs: Vec<u32>| {
            c2.fetch_add(jobs.len(), Ordering::SeqCst);
            std::thread::sleep(Duration::from_millis(200));
            jobs
        });
        let blocker = {
            let b = b.clone();
            tokio::spawn(async move { b.submit(0, Priority::Normal, None).await })
        };
        tokio::time::sleep(Duration::from_millis(20)).await;
        let t = Instant::now();
        let err = b
            .submit(
                1,
                Priority::Normal,
                Some(Instant::now() + Duration::from_millis(60)),
            )
            .await
            .unwrap_err();
        assert!(matches!(err, Error::DeadlineExceeded(_)), "{err}");
        assert!(t.elapsed() < Duration::from_millis(150));
        blocker.await.unwrap().unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert_eq!(computed.load(Ordering::SeqCst), 1, "the expired job ran");
        assert_eq!(m.expired.get() + m.cancelled.get(), 1);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn cancelled_requests_are_dropped_before_batching() {
        let computed = Arc::new(Mutex::new(Vec::new()));
        let c2 = computed.clone();
        let m = Arc::new(Metrics::new());
        let b = Batcher::spawn(cfg(1, 0, 8), m.clone(), move |jobs: Vec<u32>| {
            c2.lock().unwrap().extend(jobs.iter().copied());
            std::thread::sleep(Duration::from_millis(150));
            jobs
        });
        let blocker = {
            let b = b.clone();
            tokio::spawn(async move { b.submit(0, Priority::Normal, None).await })
        };
        tokio::time::sleep(Duration::from_millis(20)).await;
        let gone = {
            let b = b.clone();
            tokio::spawn(async move { b.submit(7, Priority::Normal, None).await })
        };
        tokio::time::sleep(Duration::from_millis(20)).await;
        gone.abort(); // the client went away
        blocker.await.unwrap().unwrap();
        b.submit(8, Priority::Normal, None).await.unwrap();
        assert_eq!(*computed.lock().unwrap(), vec![0, 8]);
        assert_eq!(m.cancelled.get(), 1);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn higher_priority_goes_first() {
        let order = Arc::new(Mutex::new(Vec::new()));
        let o2 = order.clone();
        let b = Batcher::spawn(
            cfg(1, 0, 8),
            Arc::new(Metrics::new()),
            move |jobs: Vec<u32>| {
                o2.lock().unwrap().extend(jobs.iter().copied());
                std::thread::sleep(Duration::from_millis(80));
                jobs
            },
        );
        let mut hs = Vec::new();
        for (i, p) in [
            (0, Priority::Normal),
            (1, Priority::Low),
            (2, Priority::Normal),
            (3, Priority::High),
        ] {
            let b = b.clone();
            hs.push(tokio::spawn(async move { b.submit(i, p, None).await }));
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        for h in hs {
            h.await.unwrap().unwrap();
        }
        assert_eq!(*order.lock().unwrap(), vec![0, 3, 2, 1]);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn close_refuses_new_work_and_drains_queued_work() {
        let b = Batcher::spawn(cfg(1, 0, 8), Arc::new(Metrics::new()), |j: Vec<u32>| {
            std::thread::sleep(Duration::from_millis(50));
            j
        });
        let hs: Vec<_> = (0..3u32)
            .map(|i| {
                let b = b.clone();
                tokio::spawn(async move { b.submit(i, Priority::Normal, None).await })
            })
            .collect();
        tokio::time::sleep(Duration::from_millis(10)).await;
        b.close();
        let err = b.submit(5, Priority::Normal, None).await.unwrap_err();
        assert!(matches!(err, Error::Unavailable(_)));
        b.drained().await;
        for h in hs {
            assert!(h.await.unwrap().is_ok(), "accepted work is never lost");
        }
    }
}
