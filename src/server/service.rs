//! The `bevvlm.v1.Planner` gRPC service. Handlers only move data between tokio and the prepare
//! pool; validation lives in [`crate::api`], the work in [`super::state::AppState`].

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use crate::error::{Error, Result};
use crate::proto;
use crate::proto::planner_server::Planner as PlannerApi;
use crate::scene::render;

use crate::logsafe::LogSafe;

/// Longest error message written to the log per failed request (messages can quote input).
const MAX_LOGGED_ERROR_BYTES: usize = 512;

use super::state::{AppState, RequestMeta};

/// The gRPC service; cheap to clone.
#[derive(Clone)]
pub struct PlannerService {
    state: Arc<AppState>,
}

impl PlannerService {
    pub fn new(state: Arc<AppState>) -> Self {
        PlannerService { state }
    }
}

/// The client's deadline, as the deadline layer read it from `grpc-timeout` at receipt.
fn deadline<T>(req: &Request<T>) -> Option<Instant> {
    req.extensions()
        .get::<super::deadline::ClientDeadline>()
        .map(|d| d.0)
}

/// One Plan request end to end (shared by `Plan` and `PlanStream`): prepare on the prepare pool
/// (in parallel with the model working on earlier batches), then queue for the planner.
async fn plan_one(
    state: Arc<AppState>,
    req: proto::PlanRequest,
    deadline: Option<Instant>,
    started: Instant,
) -> Result<proto::PlanResponse> {
    let _permit = state.enter()?;
    if let Some(d) = deadline
        && d <= Instant::now() + state.batcher.expected_latency()
    {
        state
            .metrics
            .rejected
            .with_label_values(&["deadline"])
            .inc();
        state
            .metrics
            .refusal_duration
            .with_label_values(&["DEADLINE_EXCEEDED"])
            .observe(started.elapsed().as_secs_f64());
        return Err(Error::DeadlineExceeded(
            "the remaining budget cannot cover the expected queue wait and service time".into(),
        ));
    }
    let meta = RequestMeta::of(&req);
    let span = tracing::info_span!("plan", request_id = %LogSafe::new(&meta.request_id));
    async move {
        let st = state.clone();
        let res: Result<proto::PlanResponse> = async {
            let prio = crate::api::priority(req.priority)?;
            // On its way to the batcher: an eager batcher waits for it rather than sending a
            // partial batch that it could still join.
            let incoming = state.batcher.incoming();
            let prepared = state.on_prepare_pool(move || st.prepare(&req)).await?;
            let (prepared, out, plan_ms, queue_wait) =
                state.plan(prepared, prio, deadline, incoming).await?;
            Ok(state.response(
                &meta,
                &prepared,
                out,
                plan_ms,
                queue_wait.as_secs_f64() * 1e3,
                started,
            ))
        }
        .await;
        match &res {
            Ok(r) => tracing::info!(
                total_ms = r.timings.as_ref().map_or(0.0, |t| t.total_ms),
                fallback = r.fallback,
                "planned"
            ),
            Err(e) => {
                let e = e.to_string();
                tracing::warn!(error = %LogSafe::capped(&e, MAX_LOGGED_ERROR_BYTES), "plan failed")
            }
        }
        res
    }
    .instrument(span)
    .await
}

type PlanStreamOut =
    Pin<Box<dyn Stream<Item = std::result::Result<proto::PlanResponse, Status>> + Send>>;

#[tonic::async_trait]
impl PlannerApi for PlannerService {
    async fn plan(
        &self,
        request: Request<proto::PlanRequest>,
    ) -> std::result::Result<Response<proto::PlanResponse>, Status> {
        let started = Instant::now();
        let deadline = deadline(&request);
        let work = plan_one(self.state.clone(), request.into_inner(), deadline, started);
        // Answer DEADLINE_EXCEEDED ourselves (a margin before the client's timer and tonic's
        // CANCELLED), also when the time runs out during preparation, not only in the queue.
        let resp = match deadline {
            Some(d) => {
                let margin = self.state.batcher.deadline_margin();
                let answer_by = d.checked_sub(margin).unwrap_or(d);
                tokio::time::timeout_at(answer_by.into(), work)
                    .await
                    .unwrap_or_else(|_| {
                        Err(Error::DeadlineExceeded(
                            "the deadline passed before the plan was ready".into(),
                        ))
                    })?
            }
            None => work.await?,
        };
        Ok(Response::new(resp))
    }

    async fn render(
        &self,
        request: Request<proto::PlanRequest>,
    ) -> std::result::Result<Response<proto::RenderResponse>, Status> {
        let started = Instant::now();
        let _permit = self.state.enter()?;
        let req = request.into_inner();
        let span = tracing::info_span!("render", request_id = %LogSafe::new(&req.request_id));
        let st = self.state.clone();
        let resp = self
            .state
            .on_prepare_pool(move || {
                let p = st.prepare(&req)?;
                let png = render::encode_png(&p.rendered.image)?;
                let frame =
                    crate::scene::geometry::ImageFrame::new(st.render.image_size, st.render.extent);
                Ok(proto::RenderResponse {
                    request_id: req.request_id.clone(),
                    png,
                    width: p.rendered.image.width(),
                    height: p.rendered.image.height(),
                    metres_per_pixel: frame.metres_per_pixel(),
                    pca: Some(p.pca_proto()),
                    timings: Some(proto::StageTimings {
                        decode_ms: p.decode_ms,
                        pca_ms: p.rendered.pca_ms,
                        render_ms: p.rendered.render_ms,
                        total_ms: started.elapsed().as_secs_f64() * 1e3,
                        ..Default::default()
                    }),
                })
            })
            .instrument(span)
            .await?;
        Ok(Response::new(resp))
    }

    async fn get_model_info(
        &self,
        _request: Request<proto::GetModelInfoRequest>,
    ) -> std::result::Result<Response<proto::ModelInfo>, Status> {
        Ok(Response::new(self.state.model_info()))
    }

    type PlanStreamStream = PlanStreamOut;

    async fn plan_stream(
        &self,
        request: Request<Streaming<proto::PlanRequest>>,
    ) -> std::result::Result<Response<Self::PlanStreamStream>, Status> {
        let mut incoming = request.into_inner();
        let state = self.state.clone();
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tokio::spawn(async move {
            while let Some(msg) = incoming.next().await {
                let item = match msg {
                    Ok(req) => plan_one(state.clone(), req, None, Instant::now())
                        .await
                        .map_err(Status::from),
                    Err(status) => Err(status),
                };
                let stop = item.is_err();
                if tx.send(item).await.is_err() || stop {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }
}
