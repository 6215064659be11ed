//! Deadlines (`grpc-timeout`) answered as DEADLINE_EXCEEDED, as a tower layer.
//!
//! tonic's own timeout sits outside every user layer and answers an expired call with
//! CANCELLED "Timeout expired"; the gRPC spec (and our contract) says DEADLINE_EXCEEDED. This
//! layer, inside the metrics layer so the code is counted as sent, answers first: a budget no
//! larger than [`ANSWER_MARGIN`] at once, without calling the service (nothing can be done in
//! it), any other at `received + timeout - ANSWER_MARGIN`, dropping the service's future
//! (which releases its admission permit and leaves the batcher's queue). tonic's timer then
//! never fires: it polls this layer first, and ours expires a margin earlier.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use http::{Request, Response};
use tower::{Layer, Service};

use crate::engine::{Engine, Refusal};

/// How long before the client's deadline the answer is sent. tokio timers tick in whole
/// milliseconds; two keep ours strictly ahead of tonic's timer set from the same header.
pub const ANSWER_MARGIN: Duration = Duration::from_millis(2);

/// Parses a `grpc-timeout` header value ("<= 8 digits><H|M|S|m|u|n>").
pub fn parse_grpc_timeout(v: &str) -> Option<Duration> {
    if v.len() < 2 || v.len() > 9 {
        return None;
    }
    let (digits, unit) = v.split_at(v.len() - 1);
    if !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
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

/// The client's deadline of a call (its `grpc-timeout` from the call's receipt), put into the
/// request's extensions by [`DeadlineLayer`] so the handler needs no second reading of the
/// header and counts the upload time too.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClientDeadline(pub Instant);

/// The client's timeout of a request, from its `grpc-timeout` header.
fn request_timeout<B>(req: &Request<B>) -> Option<Duration> {
    req.headers()
        .get("grpc-timeout")
        .and_then(|v| v.to_str().ok())
        .and_then(parse_grpc_timeout)
}

/// See the module docs.
#[derive(Clone)]
pub struct DeadlineLayer {
    engine: Arc<Engine>,
}

impl DeadlineLayer {
    pub fn new(engine: Arc<Engine>) -> Self {
        DeadlineLayer { engine }
    }
}

impl<S> Layer<S> for DeadlineLayer {
    type Service = Deadline<S>;
    fn layer(&self, inner: S) -> Self::Service {
        Deadline {
            inner,
            engine: self.engine.clone(),
        }
    }
}

#[derive(Clone)]
pub struct Deadline<S> {
    inner: S,
    engine: Arc<Engine>,
}

type BoxFut<T, E> = Pin<Box<dyn Future<Output = Result<T, E>> + Send>>;

fn exceeded<B: Default>(msg: &str) -> Response<B> {
    tonic::Status::deadline_exceeded(msg).into_http::<B>()
}

impl<S, ReqBody, ResBody> Service<Request<ReqBody>> for Deadline<S>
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
        let received = Instant::now();
        let Some(timeout) = request_timeout(&req) else {
            return Box::pin(self.inner.call(req));
        };
        if timeout <= ANSWER_MARGIN {
            let e = self.engine.admission().refuse(Refusal::DeadlineTooShort);
            let resp = tonic::Status::from(e).into_http::<ResBody>();
            return Box::pin(async move { Ok(resp) });
        }
        req.extensions_mut()
            .insert(ClientDeadline(received + timeout));
        let answer_by = received + (timeout - ANSWER_MARGIN);
        let fut = self.inner.call(req);
        let metrics = self.engine.metrics().clone();
        Box::pin(async move {
            match tokio::time::timeout_at(answer_by.into(), fut).await {
                Ok(r) => r,
                Err(_) => {
                    metrics.deadline_cut.inc();
                    Ok(exceeded("the deadline passed before the call finished"))
                }
            }
        })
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
        assert_eq!(parse_grpc_timeout("1n"), Some(Duration::from_nanos(1)));
        assert_eq!(parse_grpc_timeout("m"), None);
        assert_eq!(parse_grpc_timeout("123456789m"), None);
        assert_eq!(parse_grpc_timeout("10x"), None);
        assert_eq!(parse_grpc_timeout("+5m"), None);
    }
}
