//! The `bevvlm.v1.Planner` gRPC service. Handlers only move data between tokio and the blocking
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

use super::state::AppState;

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

/// Runs CPU-bound work on tokio's blocking pool; a panic there becomes INTERNAL, never a crash.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> Result<T> + Send + 'static) -> Result<T> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| Error::Internal(format!("worker task failed: {e}")))?
}

/// One Plan request end to end (shared by `Plan` and `PlanStream`).
async fn plan_one(state: Arc<AppState>, req: proto::PlanRequest) -> Result<proto::PlanResponse> {
    let started = Instant::now();
    state.check_accepting()?;
    let span = tracing::info_span!("plan", request_id = %req.request_id);
    async move {
        let st = state.clone();
        let res = blocking(move || {
            let prepared = st.prepare(&req)?;
            let (out, plan_ms) = st.plan(&prepared)?;
            // No queue yet: requests go straight to the planner.
            Ok(st.response(&req, &prepared, out, plan_ms, 0.0, started))
        })
        .await;
        match &res {
            Ok(r) => tracing::info!(
                total_ms = r.timings.as_ref().map_or(0.0, |t| t.total_ms),
                fallback = r.fallback,
                "planned"
            ),
            Err(e) => tracing::warn!(error = %e, "plan failed"),
        }
        res
    }
    .instrument(span)
    .await
}

type PlanStreamOut = Pin<Box<dyn Stream<Item = std::result::Result<proto::PlanResponse, Status>> + Send>>;

#[tonic::async_trait]
impl PlannerApi for PlannerService {
    async fn plan(
        &self,
        request: Request<proto::PlanRequest>,
    ) -> std::result::Result<Response<proto::PlanResponse>, Status> {
        Ok(Response::new(
            plan_one(self.state.clone(), request.into_inner()).await?,
        ))
    }

    async fn render(
        &self,
        request: Request<proto::PlanRequest>,
    ) -> std::result::Result<Response<proto::RenderResponse>, Status> {
        let started = Instant::now();
        self.state.check_accepting()?;
        let req = request.into_inner();
        let span = tracing::info_span!("render", request_id = %req.request_id);
        let st = self.state.clone();
        let resp = blocking(move || {
            let p = st.prepare(&req)?;
            let png = render::encode_png(&p.rendered.image)?;
            let frame = crate::scene::geometry::ImageFrame::new(st.render.image_size, st.render.extent);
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
                    Ok(req) => plan_one(state.clone(), req).await.map_err(Status::from),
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
