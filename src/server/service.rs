//! The `bevvlm.v1.Planner` gRPC service. Handlers only move data between tokio and the prepare
//! pool; validation lives in [`crate::api`], the work in [`super::state::AppState`].

use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::OwnedSemaphorePermit;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use crate::error::{Error, Result};
use crate::proto;
use crate::proto::planner_server::Planner as PlannerApi;
use crate::scene::render;

use crate::batcher::Priority;

use super::admission::Admitted;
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

/// Parses a `grpc-timeout` header value ("<= 8 digits><H|M|S|m|u|n>").
pub fn parse_grpc_timeout(v: &str) -> Option<Duration> {
    if v.len() < 2 || v.len() > 9 {
        return None;
    }
    let (digits, unit) = v.split_at(v.len() - 1);
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// The client's deadline, from `grpc-timeout`.
fn deadline<T>(req: &Request<T>, received: Instant) -> Option<Instant> {
    req.metadata()
        .get("grpc-timeout")
        .and_then(|v| v.to_str().ok())
        .and_then(parse_grpc_timeout)
        .map(|d| received + d)
}

fn priority(raw: i32) -> Priority {
    match proto::Priority::try_from(raw) {
        Ok(proto::Priority::High) => Priority::High,
        Ok(proto::Priority::Low) => Priority::Low,
        _ => Priority::Normal,
    }
}

/// One Plan request end to end (shared by `Plan` and `PlanStream`): prepare on the prepare pool
/// (in parallel with the model working on earlier batches), then queue for the planner.
async fn plan_one(
    state: Arc<AppState>,
    req: proto::PlanRequest,
    deadline: Option<Instant>,
    started: Instant,
    permit: Option<OwnedSemaphorePermit>,
) -> Result<proto::PlanResponse> {
    let _permit = state.enter(permit)?;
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
    let span = tracing::info_span!("plan", request_id = %meta.request_id);
    async move {
        let st = state.clone();
        let res = async {
            let prio = priority(req.priority);
            let prepared = state.on_prepare_pool(move || st.prepare(&req)).await?;
            let (prepared, out, plan_ms, queue_wait) = state.plan(prepared, prio, deadline).await?;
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
            Err(e) => tracing::warn!(error = %e, "plan failed"),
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
        let deadline = deadline(&request, started);
        let permit = Admitted::take(request.extensions());
        let work = plan_one(
            self.state.clone(),
            request.into_inner(),
            deadline,
            started,
            permit,
        );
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
        let _permit = self.state.enter(Admitted::take(request.extensions()))?;
        let req = request.into_inner();
        let span = tracing::info_span!("render", request_id = %req.request_id);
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
                    Ok(req) => plan_one(state.clone(), req, None, Instant::now(), None)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeout_units() {
        assert_eq!(parse_grpc_timeout("100m"), Some(Duration::from_millis(100)));
        assert_eq!(parse_grpc_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_grpc_timeout("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse_grpc_timeout("5u"), Some(Duration::from_micros(5)));
        assert_eq!(parse_grpc_timeout("m"), None);
        assert_eq!(parse_grpc_timeout("123456789m"), None);
        assert_eq!(parse_grpc_timeout("10x"), None);
    }
}
