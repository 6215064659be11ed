//! What a request needs from the server: limits, the PCA basis, render settings, the planner and
//! the metrics; plus the two steps every request takes (prepare, plan).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crate::api::{self, Limits};
use crate::batcher::{Batcher, BatcherConfig, Priority};
use crate::error::{Error, Result};
use crate::planner::pool::ComputePool;
use crate::planner::{PlanInput, PlanOutput, Planner, PlannerInfo};
use crate::proto;
use crate::scene::Scene;
use crate::scene::pca::PcaBasis;
use crate::scene::render::{self, RenderConfig, Rendered};

use crate::metrics::Metrics;

/// The small parts of a request the response needs (the tensor is not kept around).
#[derive(Debug, Clone, Default)]
pub struct RequestMeta {
    pub request_id: String,
    pub return_global: bool,
}

impl RequestMeta {
    pub fn of(req: &proto::PlanRequest) -> Self {
        RequestMeta {
            request_id: req.request_id.clone(),
            return_global: req.return_global,
        }
    }
}

/// A validated request with its rendered BEV-HD map.
pub struct Prepared {
    pub scene: Scene,
    pub rendered: Rendered,
    pub decode_ms: f64,
}

impl Prepared {
    pub fn pca_proto(&self) -> proto::PcaInfo {
        proto::PcaInfo {
            explained_variance: self.rendered.explained_variance.to_vec(),
            frozen_basis: self.rendered.frozen_pca,
        }
    }
}

/// A prepared request after its batch ran.
pub struct Planned {
    pub prepared: Prepared,
    pub output: Result<PlanOutput>,
    /// Compute time of the batch it ran in, milliseconds.
    pub plan_ms: f64,
}

/// Shared, immutable-after-start server state.
pub struct AppState {
    pub planner: Arc<dyn Planner>,
    pub info: PlannerInfo,
    pub basis: Option<PcaBasis>,
    pub render: RenderConfig,
    pub limits: Limits,
    pub metrics: Arc<Metrics>,
    pub batcher: Batcher<Prepared, Planned>,
    /// Bounds the requests admitted at once (being prepared, queued or planned) to the queue
    /// capacity plus one batch, so that overload is refused at the door with
    /// RESOURCE_EXHAUSTED before any decode / PCA / render work is spent on it.
    pub admission: Arc<tokio::sync::Semaphore>,
    pub pools: Pools,
    accepting: AtomicBool,
}

/// The thread pools of a server.
pub struct Pools {
    /// Where batches (and the warm-up) run: below the network threads' priority.
    pub compute: Arc<ComputePool>,
    /// Where requests are prepared (decode, PCA, render): one thread per core, between the
    /// network threads and the model in priority, so refusals are never queued behind it.
    pub prepare: Arc<ComputePool>,
}

/// Runs one batch through the planner (called on the blocking pool; computes in the compute pool).
fn run_batch(
    planner: &dyn Planner,
    pool: &ComputePool,
    metrics: &Metrics,
    batch: Vec<Prepared>,
) -> Vec<Planned> {
    let t = Instant::now();
    let outputs = pool.install(|| {
        let inputs: Vec<PlanInput<'_>> = batch
            .iter()
            .map(|p| PlanInput {
                scene: &p.scene,
                image: &p.rendered.image,
            })
            .collect();
        planner.plan_batch(&inputs)
    });
    let plan_ms = t.elapsed().as_secs_f64() * 1e3;
    metrics.stage("plan", plan_ms);
    let mut outputs = outputs.into_iter();
    batch
        .into_iter()
        .map(|prepared| Planned {
            prepared,
            output: outputs
                .next()
                .unwrap_or_else(|| Err(Error::Internal("planner returned too few results".into()))),
            plan_ms,
        })
        .collect()
}

impl AppState {
    /// Builds the state and spawns the batcher (needs a tokio runtime).
    pub fn new(
        planner: Arc<dyn Planner>,
        basis: Option<PcaBasis>,
        render: RenderConfig,
        limits: Limits,
        batching: BatcherConfig,
        pools: Pools,
        metrics: Arc<Metrics>,
    ) -> Self {
        let info = planner.info();
        let admitted = batching.queue_capacity + batching.max_batch_size;
        let batcher = {
            let planner = planner.clone();
            let metrics = metrics.clone();
            let compute = pools.compute.clone();
            Batcher::spawn(batching, metrics.clone(), move |batch| {
                run_batch(planner.as_ref(), &compute, &metrics, batch)
            })
        };
        let admission = Arc::new(tokio::sync::Semaphore::new(admitted));
        AppState {
            admission,
            pools,
            planner,
            info,
            basis,
            render,
            limits,
            metrics,
            batcher,
            accepting: AtomicBool::new(false),
        }
    }

    /// Whether new requests are taken (false before warm-up and while draining).
    pub fn accepting(&self) -> bool {
        self.accepting.load(Ordering::Acquire)
    }

    pub fn set_accepting(&self, on: bool) {
        self.accepting.store(on, Ordering::Release);
    }

    /// Admits one request without waiting, or RESOURCE_EXHAUSTED.
    pub fn admit(&self) -> Result<tokio::sync::OwnedSemaphorePermit> {
        self.admission
            .clone()
            .try_acquire_owned()
            .map_err(|_| self.queue_full())
    }

    /// The refusal when the admission budget is spent (counted).
    fn queue_full(&self) -> Error {
        self.metrics
            .rejected
            .with_label_values(&["queue_full"])
            .inc();
        Error::ResourceExhausted(
            "too many requests in flight; retry later or on another replica".into(),
        )
    }

    /// The admission of one call whose request has fully arrived: UNAVAILABLE unless the
    /// server takes requests, then [`admit`](Self::admit).
    pub fn enter(&self) -> Result<tokio::sync::OwnedSemaphorePermit> {
        self.check_accepting()?;
        self.admit()
    }

    /// The door check of the admission layer, before a call's body is read: UNAVAILABLE
    /// unless the server takes requests, RESOURCE_EXHAUSTED when no admission permit is free
    /// (taking none: the permit is taken by [`enter`](Self::enter) once the body arrived).
    pub fn check_capacity(&self) -> Result<()> {
        self.check_accepting()?;
        if self.admission.available_permits() == 0 {
            return Err(self.queue_full());
        }
        Ok(())
    }

    /// Fails with UNAVAILABLE unless the server takes requests.
    pub fn check_accepting(&self) -> Result<()> {
        if self.accepting() {
            Ok(())
        } else {
            Err(Error::Unavailable(
                "the planner is starting up or the server is draining".into(),
            ))
        }
    }

    /// Runs `f` on the prepare pool and waits for it; a panic there becomes INTERNAL.
    pub async fn on_prepare_pool<T: Send + 'static>(
        &self,
        f: impl FnOnce() -> Result<T> + Send + 'static,
    ) -> Result<T> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        self.pools.prepare.spawn(move || {
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f))
                .unwrap_or_else(|_| Err(Error::Internal("request preparation panicked".into())));
            let _ = tx.send(r);
        });
        rx.await
            .map_err(|_| Error::Internal("the prepare pool dropped a request".into()))?
    }

    /// Decode + validate, PCA, render (CPU-bound: call from the prepare pool).
    pub fn prepare(&self, req: &proto::PlanRequest) -> Result<Prepared> {
        let t = Instant::now();
        let scene = api::scene_from_request(req, &self.limits)?;
        let decode_ms = t.elapsed().as_secs_f64() * 1e3;
        let rendered = render::render_bev_hd(&scene, self.basis.as_ref(), &self.render)?;
        self.metrics.stage("decode", decode_ms);
        self.metrics.stage("pca", rendered.pca_ms);
        self.metrics.stage("render", rendered.render_ms);
        Ok(Prepared {
            scene,
            rendered,
            decode_ms,
        })
    }

    /// Queues a prepared request for the planner and waits for its batch; `incoming` is the
    /// announcement taken when the request was admitted (see [`crate::batcher::Incoming`]).
    pub async fn plan(
        &self,
        p: Prepared,
        priority: Priority,
        deadline: Option<Instant>,
        incoming: crate::batcher::Incoming<Prepared, Planned>,
    ) -> Result<(Prepared, PlanOutput, f64, Duration)> {
        let done = self
            .batcher
            .submit_incoming(p, priority, deadline, incoming)
            .await?;
        let Planned {
            prepared,
            output,
            plan_ms,
        } = done.result;
        self.metrics
            .stage("queue", done.queue_wait.as_secs_f64() * 1e3);
        let out = output?;
        self.record_plan(&out);
        Ok((prepared, out, plan_ms, done.queue_wait))
    }

    fn record_plan(&self, out: &PlanOutput) {
        let m = &self.metrics;
        if out.timings.vision_ms > 0.0 {
            m.stage("vision", out.timings.vision_ms);
            m.stage("prefill", out.timings.prefill_ms);
            m.stage("decode_tokens", out.timings.decode_ms);
        }
        m.generated_tokens
            .inc_by(out.timings.generated_tokens as u64);
        if let Some(reason) = &out.fallback {
            // Reason label: the text before the first ':' keeps the cardinality bounded.
            let label = reason.split(':').next().unwrap_or("other");
            m.fallbacks.with_label_values(&[label]).inc();
        }
    }

    /// Builds the response for a planned request.
    pub fn response(
        &self,
        req: &RequestMeta,
        p: &Prepared,
        out: PlanOutput,
        plan_ms: f64,
        queue_ms: f64,
        started: Instant,
    ) -> proto::PlanResponse {
        let waypoints_global = match (&p.scene.pose, req.return_global) {
            (Some(pose), true) => api::trajectory_to_global(&out.trajectory, pose),
            _ => Vec::new(),
        };
        proto::PlanResponse {
            request_id: req.request_id.clone(),
            waypoints: api::trajectory_to_proto(&out.trajectory),
            waypoints_global,
            model_id: self.info.model_id.clone(),
            generated_text: out.text.unwrap_or_default(),
            fallback: out.fallback.is_some(),
            fallback_reason: out.fallback.unwrap_or_default(),
            timings: Some(proto::StageTimings {
                decode_ms: p.decode_ms,
                pca_ms: p.rendered.pca_ms,
                render_ms: p.rendered.render_ms,
                queue_ms,
                vision_ms: out.timings.vision_ms,
                prefill_ms: out.timings.prefill_ms,
                decode_tokens_ms: out.timings.decode_ms,
                plan_ms,
                total_ms: started.elapsed().as_secs_f64() * 1e3,
            }),
            pca: Some(p.pca_proto()),
        }
    }

    /// `GetModelInfo`.
    pub fn model_info(&self) -> proto::ModelInfo {
        proto::ModelInfo {
            model_id: self.info.model_id.clone(),
            planner: self.info.kind.clone(),
            image_size: self.render.image_size,
            image_extent: Some(api::extent_to_proto(&self.render.extent)),
            expected_channels: self.basis.as_ref().map_or(0, |b| b.channels() as u32),
            num_waypoints: crate::scene::NUM_WAYPOINTS as u32,
            waypoint_dt: crate::scene::WAYPOINT_DT,
            waypoint_format: self.info.waypoint_format.clone(),
            limits: Some(self.limits.to_proto()),
            frozen_pca: self.basis.is_some(),
        }
    }
}
