//! Load shedding at the door, as a tower layer in front of tonic.
//!
//! A unary `Plan` or `Render` call is admitted (one permit of [`AppState::admission`]) or
//! refused **before tonic reads and decodes its body**: a BEV tensor is megabytes, and decoding
//! it only to answer RESOURCE_EXHAUSTED would spend the CPU the model needs and make rejections
//! slow exactly when the server is overloaded. Refusals are trailers-only responses built here:
//! UNAVAILABLE while starting up or draining, RESOURCE_EXHAUSTED when the admission budget
//! (queue capacity + one batch) is spent. The permit travels to the handler in the request's
//! extensions and is held until the handler returns.

use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};

use http::{Request, Response};
use tokio::sync::OwnedSemaphorePermit;
use tower::{Layer, Service};

use super::state::AppState;

/// Unary methods admitted here; `PlanStream` admits each message in its handler.
const ADMITTED_METHODS: &[&str] = &["/bevvlm.v1.Planner/Plan", "/bevvlm.v1.Planner/Render"];

/// An admission permit handed from the layer to the handler (extensions must be `Clone`, so the
/// permit sits in a take-once slot).
#[derive(Clone)]
pub struct Admitted(Arc<Mutex<Option<OwnedSemaphorePermit>>>);

impl Admitted {
    /// Takes the permit out of a request's extensions (once).
    pub fn take(ext: &http::Extensions) -> Option<OwnedSemaphorePermit> {
        ext.get::<Admitted>()
            .and_then(|a| a.0.lock().ok().and_then(|mut p| p.take()))
    }
}

/// See the module docs.
#[derive(Clone)]
pub struct AdmissionLayer {
    state: Arc<AppState>,
}

impl AdmissionLayer {
    pub fn new(state: Arc<AppState>) -> Self {
        AdmissionLayer { state }
    }
}

impl<S> Layer<S> for AdmissionLayer {
    type Service = Admission<S>;
    fn layer(&self, inner: S) -> Self::Service {
        Admission {
            inner,
            state: self.state.clone(),
        }
    }
}

#[derive(Clone)]
pub struct Admission<S> {
    inner: S,
    state: Arc<AppState>,
}

type BoxFut<T, E> = Pin<Box<dyn Future<Output = Result<T, E>> + Send>>;

impl<S, ReqBody, ResBody> Service<Request<ReqBody>> for Admission<S>
where
    S: Service<Request<ReqBody>, Response = Response<ResBody>> + Send + 'static,
    S::Future: Send + 'static,
    ResBody: Default + Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = BoxFut<S::Response, S::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: Request<ReqBody>) -> Self::Future {
        if ADMITTED_METHODS.contains(&req.uri().path()) {
            match self.state.enter(None) {
                Ok(permit) => {
                    req.extensions_mut()
                        .insert(Admitted(Arc::new(Mutex::new(Some(permit)))));
                }
                Err(e) => {
                    let resp = tonic::Status::from(e).into_http::<ResBody>();
                    return Box::pin(async move { Ok(resp) });
                }
            }
        }
        Box::pin(self.inner.call(req))
    }
}
