//! The `bevvlm.v1.Planner` gRPC service: handlers move requests into the engine and its
//! answers (or errors, as gRPC statuses) back out; validation lives in [`crate::api`], the work
//! in [`crate::engine::Engine`].

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use crate::api::response::{self, RequestMeta};
use crate::engine::Engine;
use crate::error::Result;
use crate::logsafe::LogSafe;
use crate::proto;
use crate::proto::planner_server::Planner as PlannerApi;

/// Longest error message written to the log per failed request (messages can quote input).
const MAX_LOGGED_ERROR_BYTES: usize = 512;

/// The gRPC service; cheap to clone.
#[derive(Clone)]
pub struct PlannerService {
    engine: Arc<Engine>,
}

impl PlannerService {
    pub fn new(engine: Arc<Engine>) -> Self {
        PlannerService { engine }
    }
}

/// The client's deadline, as the deadline layer read it from `grpc-timeout` at receipt.
fn deadline<T>(req: &Request<T>) -> Option<Instant> {
    req.extensions()
        .get::<super::deadline::ClientDeadline>()
        .map(|d| d.0)
}

/// One Plan request end to end (shared by `Plan` and `PlanStream`).
async fn plan_one(
    engine: Arc<Engine>,
    req: proto::PlanRequest,
    deadline: Option<Instant>,
    received: Instant,
) -> Result<proto::PlanResponse> {
    let ticket = engine.admit(deadline, received)?;
    let meta = RequestMeta::of(&req);
    let span = tracing::info_span!("plan", request_id = %LogSafe::new(&meta.request_id));
    async move {
        let res = engine
            .plan(ticket, req)
            .await
            .map(|r| response::plan_response(&meta, &engine.info().model_id, r, received));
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
        let received = Instant::now();
        let deadline = deadline(&request);
        let resp = plan_one(
            self.engine.clone(),
            request.into_inner(),
            deadline,
            received,
        )
        .await?;
        Ok(Response::new(resp))
    }

    async fn render(
        &self,
        request: Request<proto::PlanRequest>,
    ) -> std::result::Result<Response<proto::RenderResponse>, Status> {
        let received = Instant::now();
        let ticket = self.engine.admit_render()?;
        let req = request.into_inner();
        let span = tracing::info_span!("render", request_id = %LogSafe::new(&req.request_id));
        let request_id = req.request_id.clone();
        let p = self.engine.render(ticket, req).instrument(span).await?;
        let resp = response::render_response(&request_id, self.engine.preparer(), &p, received)?;
        Ok(Response::new(resp))
    }

    async fn get_model_info(
        &self,
        _request: Request<proto::GetModelInfoRequest>,
    ) -> std::result::Result<Response<proto::ModelInfo>, Status> {
        Ok(Response::new(response::model_info(
            self.engine.info(),
            self.engine.preparer(),
        )))
    }

    type PlanStreamStream = PlanStreamOut;

    async fn plan_stream(
        &self,
        request: Request<Streaming<proto::PlanRequest>>,
    ) -> std::result::Result<Response<Self::PlanStreamStream>, Status> {
        let mut incoming = request.into_inner();
        let engine = self.engine.clone();
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tokio::spawn(async move {
            while let Some(msg) = incoming.next().await {
                let item = match msg {
                    Ok(req) => plan_one(engine.clone(), req, None, Instant::now())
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
