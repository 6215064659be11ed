//! Load shedding and upload policing at the door, as a tower layer in front of tonic.
//!
//! A unary `Plan` or `Render` call is checked **before tonic reads and decodes its body**: a BEV
//! tensor is megabytes, and decoding it only to answer RESOURCE_EXHAUSTED would spend the CPU
//! the model needs and make rejections slow exactly when the server is overloaded. Refusals
//! are trailers-only responses built here: UNAVAILABLE while starting up or draining,
//! RESOURCE_EXHAUSTED when the admission budget (queue capacity + one batch) is spent or the
//! call's connection already has [`UploadPolicy::max_per_connection`] bodies arriving.
//!
//! An upload is not admission: a call holds an admission permit only once its whole body has
//! arrived (the handler takes it, [`Engine::admit`]). While the body arrives the call holds
//! an *upload slot* of its connection and must finish within [`UploadPolicy::timeout`], else
//! it is answered DEADLINE_EXCEEDED and counted (`bevvlm_upload_timeouts_total`). So a slow or
//! stalled vehicle link (or a client that announces a message and never sends it) occupies a
//! bounded number of slots of its own connection for a bounded time, and never the queue that
//! everyone else needs.

use std::collections::HashMap;
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use bytes::Bytes;
use http::{Request, Response};
use http_body::{Body as HttpBody, Frame, SizeHint};
use tonic::Status;
use tonic::body::Body;
use tonic::transport::server::{TcpConnectInfo, TlsConnectInfo};
use tower::{Layer, Service};

use crate::engine::{Engine, Refusal};
use crate::error::Error;
use crate::metrics::Metrics;

/// Unary methods checked here; `PlanStream` admits each message in its handler.
const ADMITTED_METHODS: &[&str] = &["/bevvlm.v1.Planner/Plan", "/bevvlm.v1.Planner/Render"];

/// How request bodies of admitted unary calls must arrive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UploadPolicy {
    /// The whole body (message and end of stream) must arrive within this time of the call's
    /// headers.
    pub timeout: Duration,
    /// Calls of one connection whose bodies may be arriving at once; more are refused at once.
    pub max_per_connection: usize,
}

impl Default for UploadPolicy {
    /// 10 s fits the largest accepted message (100 MB) at 80 Mbit/s; 32 bodies at once per
    /// connection is more than a client multiplexing Plan calls over one channel has arriving
    /// at once (bodies on one connection share its bandwidth, so more would each be slower).
    fn default() -> Self {
        UploadPolicy {
            timeout: Duration::from_secs(10),
            max_per_connection: 32,
        }
    }
}

/// Bodies arriving per connection.
struct Uploads {
    per_conn: Mutex<HashMap<SocketAddr, usize>>,
    policy: UploadPolicy,
    metrics: Arc<Metrics>,
}

impl Uploads {
    /// Takes an upload slot of `conn`, or `None` when the connection has used all of its own.
    fn begin(self: &Arc<Self>, conn: Option<SocketAddr>) -> Option<UploadSlot> {
        if let Some(addr) = conn {
            let mut map = self.per_conn.lock().unwrap_or_else(|p| p.into_inner());
            let n = map.entry(addr).or_insert(0);
            if *n >= self.policy.max_per_connection {
                return None;
            }
            *n += 1;
        }
        self.metrics.uploads_in_progress.inc();
        Some(UploadSlot {
            uploads: self.clone(),
            conn,
        })
    }
}

/// One body arriving; released when it has arrived, failed, timed out, or the call was dropped.
struct UploadSlot {
    uploads: Arc<Uploads>,
    conn: Option<SocketAddr>,
}

impl Drop for UploadSlot {
    fn drop(&mut self) {
        self.uploads.metrics.uploads_in_progress.dec();
        if let Some(addr) = self.conn {
            let mut map = self
                .uploads
                .per_conn
                .lock()
                .unwrap_or_else(|p| p.into_inner());
            if let Some(n) = map.get_mut(&addr) {
                *n -= 1;
                if *n == 0 {
                    map.remove(&addr);
                }
            }
        }
    }
}

/// The peer address identifying a call's connection (plaintext or TLS).
fn connection_of<B>(req: &Request<B>) -> Option<SocketAddr> {
    let ext = req.extensions();
    ext.get::<TcpConnectInfo>()
        .and_then(|c| c.remote_addr())
        .or_else(|| {
            ext.get::<TlsConnectInfo<TcpConnectInfo>>()
                .and_then(|c| c.get_ref().remote_addr())
        })
}

/// A request body held to the upload policy (see the module docs).
struct UploadBody {
    inner: Body,
    /// `None` once the body has arrived, failed or timed out.
    slot: Option<UploadSlot>,
    deadline: Pin<Box<tokio::time::Sleep>>,
}

impl HttpBody for UploadBody {
    type Data = Bytes;
    type Error = Status;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Status>>> {
        let this = self.get_mut();
        let Some(slot) = &this.slot else {
            // Arrived (or failed) already.
            return Pin::new(&mut this.inner).poll_frame(cx);
        };
        match Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Ready(frame) => {
                let done = match &frame {
                    None | Some(Err(_)) => true,
                    Some(Ok(f)) => f.is_trailers() || this.inner.is_end_stream(),
                };
                if done {
                    this.slot = None;
                }
                Poll::Ready(frame)
            }
            Poll::Pending => {
                if this.deadline.as_mut().poll(cx).is_pending() {
                    return Poll::Pending;
                }
                let uploads = &slot.uploads;
                uploads.metrics.upload_timeouts.inc();
                let status = Status::deadline_exceeded(format!(
                    "the request body did not arrive within the upload timeout ({} ms): \
                     the upload stalled or is too slow",
                    uploads.policy.timeout.as_millis()
                ));
                this.slot = None;
                Poll::Ready(Some(Err(status)))
            }
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// See the module docs.
#[derive(Clone)]
pub struct AdmissionLayer {
    engine: Arc<Engine>,
    uploads: Arc<Uploads>,
}

impl AdmissionLayer {
    pub fn new(engine: Arc<Engine>, policy: UploadPolicy) -> Self {
        let uploads = Arc::new(Uploads {
            per_conn: Mutex::new(HashMap::new()),
            policy,
            metrics: engine.metrics().clone(),
        });
        AdmissionLayer { engine, uploads }
    }
}

impl<S> Layer<S> for AdmissionLayer {
    type Service = Admission<S>;
    fn layer(&self, inner: S) -> Self::Service {
        Admission {
            inner,
            engine: self.engine.clone(),
            uploads: self.uploads.clone(),
        }
    }
}

#[derive(Clone)]
pub struct Admission<S> {
    inner: S,
    engine: Arc<Engine>,
    uploads: Arc<Uploads>,
}

type BoxFut<T, E> = Pin<Box<dyn Future<Output = Result<T, E>> + Send>>;

impl<S, ResBody> Service<Request<Body>> for Admission<S>
where
    S: Service<Request<Body>, Response = Response<ResBody>> + Send + 'static,
    S::Future: Send + 'static,
    ResBody: Default + Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = BoxFut<S::Response, S::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: Request<Body>) -> Self::Future {
        if ADMITTED_METHODS.contains(&req.uri().path()) {
            let refuse = |e: Error| -> Self::Future {
                let resp = Status::from(e).into_http::<ResBody>();
                Box::pin(async move { Ok(resp) })
            };
            if let Err(e) = self.engine.admission().door() {
                return refuse(e);
            }
            let conn = connection_of(&req);
            let Some(slot) = self.uploads.begin(conn) else {
                return refuse(self.engine.admission().refuse(Refusal::ConnectionUploads {
                    limit: self.uploads.policy.max_per_connection,
                }));
            };
            let body = std::mem::take(req.body_mut());
            *req.body_mut() = Body::new(UploadBody {
                inner: body,
                slot: Some(slot),
                deadline: Box::pin(tokio::time::sleep(self.uploads.policy.timeout)),
            });
        }
        Box::pin(self.inner.call(req))
    }
}
