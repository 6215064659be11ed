//! Who gets in: the one place where a request is refused for capacity, state or time, and
//! where those refusals are counted (`bevvlm_rejected_total{reason}`).
//!
//! Three questions, asked in this order:
//! 1. **Is the server taking requests?** Not while warming up or draining: UNAVAILABLE.
//! 2. **Is there room?** Requests admitted at once (being prepared, queued or planned) are
//!    bounded by the queue capacity plus one batch: past that, RESOURCE_EXHAUSTED. The
//!    transport asks this at the door before a body is read ([`Admission::door`]) and takes
//!    the permit once the body has arrived ([`Admission::enter`]).
//! 3. **Can the deadline be met?** A request whose remaining budget cannot cover the expected
//!    queue wait and service time plus the answer margin is refused DEADLINE_EXCEEDED before
//!    any work is spent on it ([`Admission::check_deadline`]), again when it reaches the queue.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::error::Error;
use crate::metrics::Metrics;

/// Why a request was turned away before it was computed.
#[derive(Debug, Clone, PartialEq)]
pub enum Refusal {
    /// Starting up or draining.
    NotAccepting,
    /// Every admission permit is taken.
    QueueFull,
    /// The call's connection already has this many request bodies arriving.
    ConnectionUploads { limit: usize },
    /// The deadline is shorter than the transport's answer margin: nothing can be done.
    DeadlineTooShort,
    /// The remaining budget cannot cover the expected wait and service time.
    Deadline {
        remaining: Duration,
        needed: Duration,
    },
}

impl Refusal {
    /// The `reason` label of `bevvlm_rejected_total`.
    pub fn reason(&self) -> &'static str {
        match self {
            Refusal::NotAccepting => "unavailable",
            Refusal::QueueFull => "queue_full",
            Refusal::ConnectionUploads { .. } => "connection_uploads",
            Refusal::DeadlineTooShort | Refusal::Deadline { .. } => "deadline",
        }
    }

    fn into_error(self) -> Error {
        match self {
            Refusal::NotAccepting => {
                Error::Unavailable("the planner is starting up or the server is draining".into())
            }
            Refusal::QueueFull => Error::ResourceExhausted(
                "too many requests in flight; retry later or on another replica".into(),
            ),
            Refusal::ConnectionUploads { limit } => Error::ResourceExhausted(format!(
                "{limit} request bodies are already arriving on this connection (the limit per \
                 connection); wait for them or use another connection"
            )),
            Refusal::DeadlineTooShort => Error::DeadlineExceeded(
                "the deadline is too short to do anything (grpc-timeout <= 2 ms)".into(),
            ),
            Refusal::Deadline { remaining, needed } => Error::DeadlineExceeded(format!(
                "the remaining budget ({:.1} ms) cannot cover the expected queue wait and \
                 service time ({:.1} ms)",
                remaining.as_secs_f64() * 1e3,
                needed.as_secs_f64() * 1e3
            )),
        }
    }
}

/// The admission state of one engine.
pub struct Admission {
    permits: Arc<Semaphore>,
    total: usize,
    accepting: AtomicBool,
    metrics: Arc<Metrics>,
}

impl Admission {
    /// `total` requests may be admitted at once; nothing is accepted until
    /// [`set_accepting`](Self::set_accepting).
    pub fn new(total: usize, metrics: Arc<Metrics>) -> Self {
        Admission {
            permits: Arc::new(Semaphore::new(total)),
            total,
            accepting: AtomicBool::new(false),
            metrics,
        }
    }

    /// Counts the refusal and turns it into the error the caller answers with.
    pub fn refuse(&self, r: Refusal) -> Error {
        self.metrics.rejected.with_label_values(&[r.reason()]).inc();
        r.into_error()
    }

    /// Whether new requests are taken (false before warm-up and while draining).
    pub fn accepting(&self) -> bool {
        self.accepting.load(Ordering::Acquire)
    }

    pub fn set_accepting(&self, on: bool) {
        self.accepting.store(on, Ordering::Release);
    }

    fn check_accepting(&self) -> Result<(), Error> {
        if self.accepting() {
            Ok(())
        } else {
            Err(self.refuse(Refusal::NotAccepting))
        }
    }

    /// The door check before a call's body is read: UNAVAILABLE unless requests are taken,
    /// RESOURCE_EXHAUSTED when no permit is free. Takes nothing.
    pub fn door(&self) -> Result<(), Error> {
        self.check_accepting()?;
        if self.permits.available_permits() == 0 {
            return Err(self.refuse(Refusal::QueueFull));
        }
        Ok(())
    }

    /// Admits one request whose body has arrived, without waiting.
    pub fn enter(&self) -> Result<OwnedSemaphorePermit, Error> {
        self.check_accepting()?;
        self.permits
            .clone()
            .try_acquire_owned()
            .map_err(|_| self.refuse(Refusal::QueueFull))
    }

    /// DEADLINE_EXCEEDED when `deadline` leaves less than `needed` from now. `received`, when
    /// the call arrived, is given for the check before any work was spent (the refusal's time
    /// goes into `bevvlm_refusal_duration_seconds`).
    pub fn check_deadline(
        &self,
        deadline: Option<Instant>,
        needed: Duration,
        received: Option<Instant>,
    ) -> Result<(), Error> {
        let Some(d) = deadline else { return Ok(()) };
        let remaining = d.saturating_duration_since(Instant::now());
        if remaining >= needed {
            return Ok(());
        }
        if let Some(t) = received {
            self.metrics
                .refusal_duration
                .with_label_values(&["DEADLINE_EXCEEDED"])
                .observe(t.elapsed().as_secs_f64());
        }
        Err(self.refuse(Refusal::Deadline { remaining, needed }))
    }

    /// Resolves once every admitted request has been answered (all permits are back).
    pub async fn all_answered(&self) {
        if let Ok(p) = self.permits.acquire_many(self.total as u32).await {
            drop(p);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn admission(total: usize) -> Admission {
        let a = Admission::new(total, Arc::new(Metrics::new()));
        a.set_accepting(true);
        a
    }

    #[test]
    fn nothing_is_admitted_before_accepting() {
        let a = Admission::new(2, Arc::new(Metrics::new()));
        assert!(matches!(a.door(), Err(Error::Unavailable(_))));
        assert!(matches!(a.enter(), Err(Error::Unavailable(_))));
        assert_eq!(
            a.metrics.rejected.with_label_values(&["unavailable"]).get(),
            2
        );
    }

    #[test]
    fn permits_bound_the_requests_in_flight() {
        let a = admission(2);
        let p1 = a.enter().unwrap();
        let _p2 = a.enter().unwrap();
        assert!(matches!(a.door(), Err(Error::ResourceExhausted(_))));
        assert!(matches!(a.enter(), Err(Error::ResourceExhausted(_))));
        drop(p1);
        a.door().unwrap();
        assert!(a.enter().is_ok());
        assert_eq!(
            a.metrics.rejected.with_label_values(&["queue_full"]).get(),
            2
        );
    }

    #[test]
    fn a_deadline_that_cannot_be_met_is_refused_and_counted() {
        let a = admission(1);
        let now = Instant::now();
        let soon = Some(now + Duration::from_millis(5));
        let later = Some(now + Duration::from_secs(60));
        a.check_deadline(None, Duration::from_secs(1), Some(now))
            .unwrap();
        a.check_deadline(later, Duration::from_secs(1), Some(now))
            .unwrap();
        let e = a
            .check_deadline(soon, Duration::from_secs(1), Some(now))
            .unwrap_err();
        assert!(matches!(e, Error::DeadlineExceeded(_)), "{e}");
        assert!(e.to_string().contains("cannot cover"), "{e}");
        assert_eq!(a.metrics.rejected.with_label_values(&["deadline"]).get(), 1);
    }

    #[tokio::test]
    async fn all_answered_waits_for_every_permit() {
        let a = Arc::new(admission(2));
        let p = a.enter().unwrap();
        let waiter = {
            let a = a.clone();
            tokio::spawn(async move { a.all_answered().await })
        };
        tokio::time::sleep(Duration::from_millis(20)).await;
        assert!(!waiter.is_finished());
        drop(p);
        tokio::time::timeout(Duration::from_secs(5), waiter)
            .await
            .expect("resolves once the permit is back")
            .unwrap();
    }
}
