//! The transport-free core every request goes through: prepare (validate, decode, PCA,
//! render), admission, the batching queue, the planner.
//!
//! - [`Pipeline`]: the two steps of a request without any serving machinery (prepare, plan),
//!   used as is by `eval`, `export-sft`, `render` and `plan`.
//! - [`Engine`]: a [`Pipeline`] behind [`admission`] and the [`crate::batcher`], with the
//!   thread pools; the gRPC service ([`crate::server`]) only moves requests into it and
//!   answers out of it.
//!
//! The engine speaks domain types and [`crate::Error`]; the server maps errors to gRPC codes
//! and builds the responses ([`crate::api::response`]).

pub mod admission;
pub mod prepare;

use std::collections::HashMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::batcher::{Batcher, BatcherConfig, Incoming, Refused, Stepper};
use crate::error::{Error, Result};
use crate::metrics::Metrics;
use crate::planner::pool::ComputePool;
use crate::planner::{PlanInput, PlanOutput, PlanSession, Planner, PlannerInfo};
use crate::proto;
use crate::scene::Scene;

pub use admission::{Admission, Refusal};
pub use prepare::{Prepared, Preparer};

/// A planner with the preparation it needs: the request path without a server.
pub struct Pipeline {
    planner: Arc<dyn Planner>,
    info: PlannerInfo,
    preparer: Preparer,
}

impl Pipeline {
    pub fn new(planner: Arc<dyn Planner>, preparer: Preparer) -> Self {
        let info = planner.info();
        Pipeline {
            planner,
            info,
            preparer,
        }
    }

    pub fn info(&self) -> &PlannerInfo {
        &self.info
    }

    pub fn planner(&self) -> &dyn Planner {
        self.planner.as_ref()
    }

    pub fn preparer(&self) -> &Preparer {
        &self.preparer
    }

    /// Validate + decode, PCA, render (CPU-bound).
    pub fn prepare(&self, req: &proto::PlanRequest) -> Result<Prepared> {
        self.preparer.prepare(req)
    }

    /// Plans one prepared request.
    pub fn plan(&self, p: &Prepared) -> Result<PlanOutput> {
        self.planner.plan(&input(p))
    }

    /// Plans a validated scene with the image [`Preparer::render`] made of it.
    pub fn plan_rendered(&self, scene: &Scene, image: &image::RgbImage) -> Result<PlanOutput> {
        self.planner.plan(&PlanInput { scene, image })
    }

    /// Plans prepared requests together (one forward pass for batching planners); one result
    /// per request, in order.
    pub fn plan_batch(&self, batch: &[Prepared]) -> Vec<Result<PlanOutput>> {
        let inputs: Vec<PlanInput<'_>> = batch.iter().map(input).collect();
        let mut out = self.planner.plan_batch(&inputs);
        if out.len() != batch.len() {
            let msg = format!(
                "the planner returned {} results for {} requests",
                out.len(),
                batch.len()
            );
            out = (0..batch.len())
                .map(|_| Err(Error::Planner(msg.clone())))
                .collect();
        }
        out
    }
}

fn input(p: &Prepared) -> PlanInput<'_> {
    PlanInput {
        scene: &p.scene,
        image: &p.rendered.image,
    }
}

/// The thread pools of an engine.
pub struct Pools {
    /// Where batches (and the warm-up) run: below the network threads' priority.
    pub compute: Arc<ComputePool>,
    /// Where requests are prepared (decode, PCA, render): one thread per core, between the
    /// network threads and the model in priority, so refusals are never queued behind it.
    pub prepare: Arc<ComputePool>,
}

/// A prepared request after its batch ran.
pub struct Planned {
    pub prepared: Prepared,
    pub output: Result<PlanOutput>,
    /// Compute time of the batch it ran in, milliseconds.
    pub plan_ms: f64,
}

/// A planned request, as the transport answers it.
pub struct PlanResult {
    pub prepared: Prepared,
    pub output: PlanOutput,
    /// Compute time of the batch it ran in, milliseconds.
    pub plan_ms: f64,
    /// Time it waited in the queue, milliseconds.
    pub queue_ms: f64,
}

/// An admitted request: it holds one admission permit until it is answered, and counts as on
/// its way to the queue (so an eager batcher waits for it) until it is queued.
pub struct Ticket {
    _permit: tokio::sync::OwnedSemaphorePermit,
    incoming: Option<Incoming<Prepared, Planned>>,
    deadline: Option<Instant>,
    received: Instant,
}

/// See the module docs.
pub struct Engine {
    pipeline: Arc<Pipeline>,
    admission: Admission,
    batcher: Batcher<Prepared, Planned>,
    pools: Pools,
    metrics: Arc<Metrics>,
    deadline_margin: Duration,
}

impl Engine {
    /// Builds the engine and spawns its batcher (needs a tokio runtime). Nothing is admitted
    /// until [`warm_up`](Self::warm_up) succeeded.
    pub fn new(
        pipeline: Pipeline,
        batching: BatcherConfig,
        pools: Pools,
        metrics: Arc<Metrics>,
    ) -> Self {
        let pipeline = Arc::new(pipeline);
        // Requests admitted at once: the queue plus one running batch.
        let admitted = batching.queue_capacity + batching.max_batch_size;
        let deadline_margin = batching.deadline_margin;
        let continuous = batching.continuous && pipeline.planner().session().is_some();
        let batcher = {
            let pipeline = pipeline.clone();
            let metrics = metrics.clone();
            let compute = pools.compute.clone();
            if continuous {
                Batcher::spawn_continuous(batching, metrics.clone(), move |driver| {
                    let Some(session) = pipeline.planner().session() else {
                        return;
                    };
                    let mut st = SessionStepper {
                        session,
                        prepared: HashMap::new(),
                        metrics: &metrics,
                    };
                    driver.run_in(&mut st, &|busy| compute.install(busy));
                })
            } else {
                Batcher::spawn(batching, metrics.clone(), move |batch| {
                    run_batch(&pipeline, &compute, &metrics, batch)
                })
            }
        };
        Engine {
            admission: Admission::new(admitted, metrics.clone()),
            pipeline,
            batcher,
            pools,
            metrics,
            deadline_margin,
        }
    }

    pub fn info(&self) -> &PlannerInfo {
        self.pipeline.info()
    }

    pub fn preparer(&self) -> &Preparer {
        self.pipeline.preparer()
    }

    pub fn metrics(&self) -> &Arc<Metrics> {
        &self.metrics
    }

    pub fn admission(&self) -> &Admission {
        &self.admission
    }

    /// Plans one representative request on the compute pool, so that the first real one is
    /// not slow, and seeds the service-time estimate with it; then admits requests.
    pub async fn warm_up(&self, req: proto::PlanRequest) -> Result<Duration> {
        let pipeline = self.pipeline.clone();
        let compute = self.pools.compute.clone();
        let took = tokio::task::spawn_blocking(move || -> Result<Duration> {
            let p = pipeline.prepare(&req)?;
            let t = Instant::now();
            compute.install(|| pipeline.planner().warm_up(&input(&p)))?;
            Ok(t.elapsed())
        })
        .await
        .map_err(|e| Error::Internal(format!("warm-up panicked: {e}")))??;
        self.batcher.set_expected_service_time(took);
        self.admission.set_accepting(true);
        Ok(took)
    }

    /// Admits one request that has fully arrived (see [`admission`]); `received` is when the
    /// call arrived, `deadline` the client's.
    pub fn admit(&self, deadline: Option<Instant>, received: Instant) -> Result<Ticket> {
        let permit = self.admission.enter()?;
        self.admission
            .check_deadline(deadline, self.batcher.expected_latency(), Some(received))?;
        Ok(Ticket {
            _permit: permit,
            incoming: Some(self.batcher.incoming()),
            deadline,
            received,
        })
    }

    /// Admits one `Render` request (prepared only, never queued for the planner).
    pub fn admit_render(&self) -> Result<Ticket> {
        Ok(Ticket {
            _permit: self.admission.enter()?,
            incoming: None,
            deadline: None,
            received: Instant::now(),
        })
    }

    /// Prepares an admitted request on the prepare pool (in parallel with the model working
    /// on earlier batches), queues it and waits for its batch. With a deadline, the answer
    /// comes `deadline_margin` before it at the latest (DEADLINE_EXCEEDED, the request
    /// withdrawn from the queue), so the client sees ours rather than its own timer.
    pub async fn plan(&self, ticket: Ticket, req: proto::PlanRequest) -> Result<PlanResult> {
        let deadline = ticket.deadline;
        let work = self.plan_admitted(ticket, req);
        match deadline {
            Some(d) => {
                let answer_by = d.checked_sub(self.deadline_margin).unwrap_or(d);
                tokio::time::timeout_at(answer_by.into(), work)
                    .await
                    .unwrap_or_else(|_| {
                        Err(Error::DeadlineExceeded(
                            "the deadline passed before the plan was ready".into(),
                        ))
                    })
            }
            None => work.await,
        }
    }

    async fn plan_admitted(&self, ticket: Ticket, req: proto::PlanRequest) -> Result<PlanResult> {
        let Ticket {
            _permit,
            incoming,
            deadline,
            received,
        } = ticket;
        let priority = crate::api::priority(req.priority)?;
        let prepared = self.prepare(req).await?;
        // The queue may have grown while this one was prepared.
        self.admission
            .check_deadline(deadline, self.batcher.budget_needed(), None)?;
        let pending = self
            .batcher
            .enqueue(prepared, priority, deadline, incoming)
            .map_err(|r| {
                self.admission.refuse(match r {
                    Refused::Closed => Refusal::NotAccepting,
                    Refused::Full { .. } => Refusal::QueueFull,
                })
            })?;
        let done = pending.wait().await?;
        let queue_ms = done.queue_wait.as_secs_f64() * 1e3;
        self.metrics.stage("queue", queue_ms);
        let Planned {
            prepared,
            output,
            plan_ms,
        } = done.result;
        let output = output?;
        self.record_plan(&output, received);
        Ok(PlanResult {
            prepared,
            output,
            plan_ms,
            queue_ms,
        })
    }

    /// Prepares an admitted request (for `Render`): the image the planner would see.
    pub async fn render(&self, _ticket: Ticket, req: proto::PlanRequest) -> Result<Prepared> {
        self.prepare(req).await
    }

    /// Runs the preparation on the prepare pool and records its stages; a panic there becomes
    /// INTERNAL.
    async fn prepare(&self, req: proto::PlanRequest) -> Result<Prepared> {
        let pipeline = self.pipeline.clone();
        let (tx, rx) = tokio::sync::oneshot::channel();
        self.pools.prepare.spawn(move || {
            let r =
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| pipeline.prepare(&req)))
                    .unwrap_or_else(|_| {
                        Err(Error::Internal("request preparation panicked".into()))
                    });
            let _ = tx.send(r);
        });
        let p = rx
            .await
            .map_err(|_| Error::Internal("the prepare pool dropped a request".into()))??;
        self.metrics.stage("decode", p.decode_ms);
        self.metrics.stage("pca", p.rendered.pca_ms);
        self.metrics.stage("render", p.rendered.render_ms);
        Ok(p)
    }

    fn record_plan(&self, out: &PlanOutput, received: Instant) {
        let m = &self.metrics;
        if out.timings.vision_ms > 0.0 {
            m.stage("vision", out.timings.vision_ms);
            m.stage("prefill", out.timings.prefill_ms);
            m.stage("decode_tokens", out.timings.decode_ms);
        }
        if out.timings.generated_tokens > 0 {
            // Static batches: the first token came when the batch's decode began.
            let ttft = received.elapsed().as_secs_f64() - out.timings.decode_ms / 1e3;
            m.time_to_first_token.observe(ttft.max(0.0));
        }
        m.generated_tokens
            .inc_by(out.timings.generated_tokens as u64);
        m.decode_steps.inc_by(out.timings.decode_steps as u64);
        if out.timings.generated_tokens > 0 {
            m.request_decode_steps
                .observe(out.timings.decode_steps as f64);
        }
        if let Some(reason) = &out.fallback {
            // Reason label: the text before the first ':' keeps the cardinality bounded.
            let label = reason.split(':').next().unwrap_or("other");
            m.fallbacks.with_label_values(&[label]).inc();
        }
    }

    /// Stops admitting (new requests: UNAVAILABLE) and resolves once every admitted request
    /// has been answered; then closes the queue, so nothing can be queued after the drain.
    pub async fn drain(&self) {
        self.admission.set_accepting(false);
        self.admission.all_answered().await;
        self.batcher.close();
        self.batcher.drained().await;
    }
}

/// Runs one batch through the planner (called on the blocking pool; computes in the compute
/// pool).
fn run_batch(
    pipeline: &Pipeline,
    pool: &ComputePool,
    metrics: &Metrics,
    batch: Vec<Prepared>,
) -> Vec<Planned> {
    let t = Instant::now();
    let outputs = pool.install(|| pipeline.plan_batch(&batch));
    let plan_ms = t.elapsed().as_secs_f64() * 1e3;
    metrics.stage("plan", plan_ms);
    batch
        .into_iter()
        .zip(outputs)
        .map(|(prepared, output)| Planned {
            prepared,
            output,
            plan_ms,
        })
        .collect()
}

/// The planner's running batch as the continuous batcher drives it: keeps each request's
/// prepared frame until it is answered. Its calls come from inside the compute pool (the
/// driver runs every busy stretch there, [`Driver::run_in`](crate::batcher::continuous::Driver::run_in)).
struct SessionStepper<'p> {
    session: Box<dyn PlanSession + 'p>,
    prepared: HashMap<u64, Prepared>,
    metrics: &'p Metrics,
}

impl SessionStepper<'_> {
    fn planned(&mut self, answered: Vec<(u64, Result<PlanOutput>)>) -> Vec<(u64, Planned)> {
        answered
            .into_iter()
            .filter_map(|(id, output)| {
                let prepared = self.prepared.remove(&id)?;
                let plan_ms = output.as_ref().map_or(0.0, |o| {
                    o.timings.vision_ms + o.timings.prefill_ms + o.timings.decode_ms
                });
                if output.is_ok() {
                    self.metrics.stage("plan", plan_ms);
                }
                Some((
                    id,
                    Planned {
                        prepared,
                        output,
                        plan_ms,
                    },
                ))
            })
            .collect()
    }
}

impl Stepper<Prepared, Planned> for SessionStepper<'_> {
    fn join(&mut self, jobs: Vec<(u64, Prepared)>) -> Vec<(u64, Planned)> {
        let ids: Vec<u64> = jobs.iter().map(|j| j.0).collect();
        self.prepared.extend(jobs);
        let frames = ids
            .iter()
            .map(|id| (*id, input(&self.prepared[id])))
            .collect();
        let answered = self.session.join(frames);
        self.planned(answered)
    }

    fn step(&mut self) -> Vec<(u64, Planned)> {
        let answered = self.session.step();
        let tokens = self.session.last_step_tokens();
        if tokens > 0 {
            self.metrics.step_tokens.observe(tokens as f64);
        }
        self.planned(answered)
    }

    fn remove(&mut self, ids: &[u64]) -> Vec<(u64, Planned)> {
        let answered = self.session.remove(ids);
        for id in ids {
            self.prepared.remove(id);
        }
        self.planned(answered)
    }

    fn live(&self) -> usize {
        self.session.live()
    }

    fn cached_tokens(&self) -> usize {
        self.session.cached_tokens()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::Limits;
    use crate::planner::baseline::ConstantVelocity;
    use crate::scene::render::RenderConfig;

    /// The constant-velocity baseline, taking `ms` per batch.
    struct Slow(u64);

    impl Planner for Slow {
        fn info(&self) -> PlannerInfo {
            ConstantVelocity.info()
        }
        fn plan(&self, input: &PlanInput<'_>) -> Result<PlanOutput> {
            std::thread::sleep(Duration::from_millis(self.0));
            ConstantVelocity.plan(input)
        }
        fn plan_batch(&self, inputs: &[PlanInput<'_>]) -> Vec<Result<PlanOutput>> {
            std::thread::sleep(Duration::from_millis(self.0));
            inputs.iter().map(|i| ConstantVelocity.plan(i)).collect()
        }
    }

    /// One small synthetic frame (40 x 40 cells: prepared in far less time than a batch
    /// takes), generated once.
    fn request() -> proto::PlanRequest {
        static REQ: std::sync::OnceLock<proto::PlanRequest> = std::sync::OnceLock::new();
        REQ.get_or_init(|| {
            let cfg = crate::synth::SynthConfig {
                grid: 40,
                ..Default::default()
            };
            crate::synth::generate(crate::synth::ScenarioKind::Straight, 0, &cfg)
                .request
                .unwrap()
        })
        .clone()
    }

    async fn engine(batch_ms: u64, batching: BatcherConfig) -> Arc<Engine> {
        let render = RenderConfig {
            image_size: 112,
            ..Default::default()
        };
        let preparer = Preparer::new(Limits::default(), None, render).unwrap();
        let pools = Pools {
            compute: Arc::new(ComputePool::new(1, 0).unwrap()),
            prepare: Arc::new(ComputePool::named("prepare", 1, 0).unwrap()),
        };
        let e = Arc::new(Engine::new(
            Pipeline::new(Arc::new(Slow(batch_ms)), preparer),
            batching,
            pools,
            Arc::new(Metrics::new()),
        ));
        e.warm_up(request()).await.unwrap();
        e
    }

    fn one_at_a_time() -> BatcherConfig {
        BatcherConfig {
            max_batch_size: 1,
            max_queue_delay: Duration::ZERO,
            queue_capacity: 8,
            ..Default::default()
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_deadline_behind_a_long_queue_is_refused_before_any_work() {
        // One batch (of one) takes 200 ms; with three queued ahead a 500 ms budget cannot be
        // met (4 x 200 ms), while an idle engine admits it.
        let e = engine(200, one_at_a_time()).await;
        e.batcher
            .set_expected_service_time(Duration::from_millis(200));
        let now = Instant::now();
        let t = e.admit(Some(now + Duration::from_millis(500)), now);
        drop(t.expect("an idle engine admits it"));
        let mut held = Vec::new();
        for _ in 0..4 {
            let t = e.admit(None, Instant::now()).unwrap();
            let e = e.clone();
            held.push(tokio::spawn(async move { e.plan(t, request()).await }));
        }
        let t0 = Instant::now();
        while e.batcher.queue_len() < 3 && t0.elapsed() < Duration::from_secs(10) {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        assert!(
            e.batcher.queue_len() >= 3,
            "queue {}",
            e.batcher.queue_len()
        );
        let now = Instant::now();
        let err = e
            .admit(Some(now + Duration::from_millis(500)), now)
            .err()
            .expect("refused");
        assert!(matches!(err, Error::DeadlineExceeded(_)), "{err}");
        assert!(now.elapsed() < Duration::from_millis(50), "not at once");
        let m = e.metrics();
        assert_eq!(m.rejected.with_label_values(&["deadline"]).get(), 1);
        assert_eq!(
            m.refusal_duration
                .with_label_values(&["DEADLINE_EXCEEDED"])
                .get_sample_count(),
            1
        );
        for h in held {
            h.await.unwrap().expect("the queued requests are planned");
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_request_that_cannot_finish_in_time_is_answered_before_its_deadline() {
        // Admitted (an idle engine would make it: 400 ms of a 500 ms budget), but a batch
        // already running keeps it queued past what its budget allows.
        let e = engine(400, one_at_a_time()).await;
        let blocker = {
            let t = e.admit(None, Instant::now()).unwrap();
            let e = e.clone();
            tokio::spawn(async move { e.plan(t, request()).await })
        };
        tokio::time::sleep(Duration::from_millis(50)).await;
        let now = Instant::now();
        let t = e
            .admit(Some(now + Duration::from_millis(500)), now)
            .unwrap();
        let err = e.plan(t, request()).await.err().expect("expired");
        assert!(matches!(err, Error::DeadlineExceeded(_)), "{err}");
        let took = now.elapsed();
        assert!(took < Duration::from_millis(500), "answered after {took:?}");
        blocker.await.unwrap().unwrap();
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn drain_answers_every_admitted_request_then_refuses() {
        let e = engine(100, one_at_a_time()).await;
        let mut admitted = Vec::new();
        for _ in 0..3 {
            let t = e.admit(None, Instant::now()).unwrap();
            let e = e.clone();
            admitted.push(tokio::spawn(async move { e.plan(t, request()).await }));
        }
        let drain = {
            let e = e.clone();
            tokio::spawn(async move { e.drain().await })
        };
        tokio::time::sleep(Duration::from_millis(20)).await;
        let err = e.admit(None, Instant::now()).err().expect("refused");
        assert!(matches!(err, Error::Unavailable(_)), "{err}");
        for h in admitted {
            let r = h.await.unwrap().expect("every admitted request is planned");
            assert_eq!(r.output.trajectory.len(), crate::scene::NUM_WAYPOINTS);
        }
        tokio::time::timeout(Duration::from_secs(5), drain)
            .await
            .expect("the drain ends once they are answered")
            .unwrap();
        assert_eq!(
            e.metrics()
                .rejected
                .with_label_values(&["unavailable"])
                .get(),
            1
        );
    }
}
