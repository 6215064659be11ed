//! Tower middleware around the gRPC services: request metrics by status code, and the mapping of
//! tonic's over-size error onto `RESOURCE_EXHAUSTED`.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Instant;

use http::{HeaderValue, Request, Response};
use tower::{Layer, Service};

use crate::metrics::Metrics;
use crate::proto::code_name;

/// Methods counted under their own label; anything else is `other` (bounded cardinality).
const KNOWN_METHODS: &[&str] = &[
    "/bevvlm.v1.Planner/Plan",
    "/bevvlm.v1.Planner/Render",
    "/bevvlm.v1.Planner/GetModelInfo",
    "/bevvlm.v1.Planner/PlanStream",
    "/grpc.health.v1.Health/Check",
    "/grpc.health.v1.Health/Watch",
];

/// Counts every call by method and final status code and times it.
///
/// The code is read from the `grpc-status` response header: tonic answers errors as
/// trailers-only responses (status in the headers), while a response without it is OK (its
/// status follows in the trailers).
#[derive(Clone)]
pub struct GrpcMetricsLayer {
    metrics: Arc<Metrics>,
}

impl GrpcMetricsLayer {
    pub fn new(metrics: Arc<Metrics>) -> Self {
        GrpcMetricsLayer { metrics }
    }
}

impl<S> Layer<S> for GrpcMetricsLayer {
    type Service = GrpcMetrics<S>;
    fn layer(&self, inner: S) -> Self::Service {
        GrpcMetrics {
            inner,
            metrics: self.metrics.clone(),
        }
    }
}

#[derive(Clone)]
pub struct GrpcMetrics<S> {
    inner: S,
    metrics: Arc<Metrics>,
}

type BoxFut<T, E> = Pin<Box<dyn Future<Output = Result<T, E>> + Send>>;

/// tonic answers a request over `max_decoding_message_size` with OUT_OF_RANGE; the gRPC
/// convention (and our documented contract) for an over-size message is RESOURCE_EXHAUSTED.
const OVERSIZE_MARKER: &str = "message length too large";

fn rewrite_oversize<B>(resp: &mut Response<B>) {
    let h = resp.headers();
    let is_out_of_range = h.get("grpc-status").and_then(|v| v.to_str().ok()) == Some("11");
    let oversize = h
        .get("grpc-message")
        .and_then(|v| v.to_str().ok())
        .is_some_and(|m| percent_decode(m).contains(OVERSIZE_MARKER));
    if is_out_of_range && oversize {
        resp.headers_mut()
            .insert("grpc-status", HeaderValue::from_static("8"));
    }
}

/// Minimal percent-decoding of `grpc-message` (spaces are sent as `%20`).
fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%'
            && i + 2 < b.len()
            && let Some(v) = std::str::from_utf8(&b[i + 1..i + 3])
                .ok()
                .and_then(|h| u8::from_str_radix(h, 16).ok())
        {
            out.push(v);
            i += 3;
            continue;
        }
        out.push(b[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

impl<S, ReqBody, ResBody> Service<Request<ReqBody>> for GrpcMetrics<S>
where
    S: Service<Request<ReqBody>, Response = Response<ResBody>> + Send + 'static,
    S::Future: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = BoxFut<S::Response, S::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: Request<ReqBody>) -> Self::Future {
        let path = req.uri().path();
        let method = KNOWN_METHODS
            .iter()
            .find(|m| **m == path)
            .map(|m| &m[1..])
            .unwrap_or("other");
        let start = Instant::now();
        let mut guard = Unfinished {
            metrics: self.metrics.clone(),
            method,
            start,
            done: false,
        };
        let fut = self.inner.call(req);
        Box::pin(async move {
            let mut resp = fut.await?;
            rewrite_oversize(&mut resp);
            let code = resp
                .headers()
                .get("grpc-status")
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.parse::<i32>().ok())
                .map(tonic::Code::from_i32)
                .unwrap_or(tonic::Code::Ok);
            guard.finish(code_name(code));
            Ok(resp)
        })
    }
}

/// Records a call once: with its status when it completes, or as CANCELLED when the client
/// goes away first (the handler future is dropped), so the server's error rate does not miss
/// abandoned calls.
struct Unfinished {
    metrics: Arc<Metrics>,
    method: &'static str,
    start: Instant,
    done: bool,
}

impl Unfinished {
    fn finish(&mut self, code: &str) {
        if self.done {
            return;
        }
        self.done = true;
        self.metrics
            .requests
            .with_label_values(&[self.method, code])
            .inc();
        let secs = self.start.elapsed().as_secs_f64();
        self.metrics
            .request_duration
            .with_label_values(&[self.method])
            .observe(secs);
        if self.method == "bevvlm.v1.Planner/Plan"
            && matches!(code, "RESOURCE_EXHAUSTED" | "UNAVAILABLE")
        {
            self.metrics
                .refusal_duration
                .with_label_values(&[code])
                .observe(secs);
        }
    }
}

impl Drop for Unfinished {
    fn drop(&mut self) {
        self.finish("CANCELLED");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percent_decoding() {
        assert_eq!(percent_decode("a%20b%2Cc"), "a b,c");
        assert_eq!(percent_decode("100%"), "100%");
        assert_eq!(percent_decode("%2"), "%2");
    }
}
