//! Prometheus metrics of the service, and the `/metrics` HTTP endpoint.
//!
//! Histograms, not summaries, so that they aggregate across replicas. Names and units are listed
//! in the README; every metric has the `bevvlm_` prefix.

use prometheus::{
    Encoder, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge,
    IntGaugeVec, Opts, Registry, TextEncoder,
};

/// Latency buckets (seconds): 0.5 ms .. 60 s.
const LATENCY_BUCKETS: &[f64] = &[
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
    60.0,
];

/// All metrics, registered in one registry owned by the server.
pub struct Metrics {
    pub registry: Registry,
    /// `bevvlm_requests_total{method, code}`: finished gRPC calls by status code name.
    pub requests: IntCounterVec,
    /// `bevvlm_request_duration_seconds{method}`: time to the response headers.
    pub request_duration: HistogramVec,
    /// `bevvlm_stage_duration_seconds{stage}`: decode, pca, render, queue, vision, prefill,
    /// decode_tokens, plan.
    pub stage_duration: HistogramVec,
    /// `bevvlm_fallback_total{reason}`: plans where a baseline replaced the model's output.
    pub fallbacks: IntCounterVec,
    /// `bevvlm_generated_tokens_total`.
    pub generated_tokens: IntCounter,
    /// `bevvlm_decode_steps_total`: decoder forwards after the prefill; generated tokens per
    /// step above 1 is what jump-forward decoding saves.
    pub decode_steps: IntCounter,
    /// `bevvlm_time_to_first_token_seconds`: receipt of a planned request to its first
    /// generated token (preparation, queue, its batch's vision and prefill).
    pub time_to_first_token: Histogram,
    /// `bevvlm_model_info{model_id, planner}` = 1 for the loaded planner.
    pub model_info: IntGaugeVec,
    /// `bevvlm_ready`: 1 once the planner is loaded and warmed up, 0 while starting or draining.
    pub ready: IntGauge,
    /// `bevvlm_queue_depth`: requests waiting for the planner.
    pub queue_depth: IntGauge,
    /// `bevvlm_queue_capacity`: configured queue bound (for saturation alerts).
    pub queue_capacity: IntGauge,
    /// `bevvlm_queue_wait_seconds`: time from admission to the start of the request's batch.
    pub queue_wait: Histogram,
    /// `bevvlm_batch_size`: requests per planner batch (continuous batching: live sequences
    /// per decoder step).
    pub batch_size: Histogram,
    /// `bevvlm_live_sequences`: sequences in the running batch (continuous batching).
    pub live_sequences: IntGauge,
    /// `bevvlm_step_tokens`: tokens one decoder step ran through the model (one per live
    /// sequence, more with jump-forward).
    pub step_tokens: Histogram,
    /// `bevvlm_request_decode_steps`: decoder forwards one planned request took part in.
    pub request_decode_steps: Histogram,
    /// `bevvlm_withdrawn_total{reason}`: sequences taken out of the running batch before they
    /// finished (`expired`: answered DEADLINE_EXCEEDED; `cancelled`: the client went away).
    pub withdrawn: IntCounterVec,
    /// `bevvlm_rejected_total{reason}`: refused at admission (queue_full, deadline, unavailable).
    pub rejected: IntCounterVec,
    /// `bevvlm_expired_total`: deadline passed while queued (answered, never computed).
    pub expired: IntCounter,
    /// `bevvlm_deadline_cut_total`: calls answered DEADLINE_EXCEEDED by the deadline layer
    /// because the client's deadline passed mid-call (upload, preparation or compute).
    pub deadline_cut: IntCounter,
    /// `bevvlm_upload_timeouts_total`: calls whose request body did not arrive within the
    /// upload timeout (stalled or too slow uploads), answered DEADLINE_EXCEEDED.
    pub upload_timeouts: IntCounter,
    /// `bevvlm_uploads_in_progress`: admitted unary calls whose request body is still arriving.
    pub uploads_in_progress: IntGauge,
    /// `bevvlm_cancelled_total`: client went away before its batch started.
    pub cancelled: IntCounter,
    /// `bevvlm_refusal_duration_seconds{code}`: receipt to the answer of a Plan call refused at
    /// the door: RESOURCE_EXHAUSTED and UNAVAILABLE (admission, before the body is read) and
    /// DEADLINE_EXCEEDED decided before preparation. Sub-millisecond buckets: these must be
    /// fast. Requests that expire later are counted by `bevvlm_expired_total`.
    pub refusal_duration: HistogramVec,
}

impl Metrics {
    pub fn new() -> Self {
        let registry = Registry::new();
        let requests = IntCounterVec::new(
            Opts::new(
                "bevvlm_requests_total",
                "Finished gRPC calls by method and status code",
            ),
            &["method", "code"],
        )
        .expect("valid metric");
        let request_duration = HistogramVec::new(
            HistogramOpts::new(
                "bevvlm_request_duration_seconds",
                "gRPC call latency until the response headers, seconds",
            )
            .buckets(LATENCY_BUCKETS.to_vec()),
            &["method"],
        )
        .expect("valid metric");
        let stage_duration = HistogramVec::new(
            HistogramOpts::new(
                "bevvlm_stage_duration_seconds",
                "Time per pipeline stage of a request, seconds",
            )
            .buckets(LATENCY_BUCKETS.to_vec()),
            &["stage"],
        )
        .expect("valid metric");
        let fallbacks = IntCounterVec::new(
            Opts::new(
                "bevvlm_fallback_total",
                "Plans where the baseline replaced the model output, by reason",
            ),
            &["reason"],
        )
        .expect("valid metric");
        let generated_tokens = IntCounter::new(
            "bevvlm_generated_tokens_total",
            "Tokens generated by the VLM",
        )
        .expect("valid metric");
        let decode_steps = IntCounter::new(
            "bevvlm_decode_steps_total",
            "Decoder forwards after the prefill (tokens the grammar forces ride along)",
        )
        .expect("valid metric");
        let time_to_first_token = Histogram::with_opts(
            HistogramOpts::new(
                "bevvlm_time_to_first_token_seconds",
                "Receipt of a planned request to its first generated token, seconds",
            )
            .buckets(LATENCY_BUCKETS.to_vec()),
        )
        .expect("valid metric");
        let model_info = IntGaugeVec::new(
            Opts::new(
                "bevvlm_model_info",
                "The loaded planner (value is always 1)",
            ),
            &["model_id", "planner"],
        )
        .expect("valid metric");
        let ready = IntGauge::new("bevvlm_ready", "1 when the planner is loaded and warmed up")
            .expect("valid metric");
        let queue_depth = IntGauge::new("bevvlm_queue_depth", "Requests waiting for the planner")
            .expect("valid metric");
        let queue_capacity = IntGauge::new(
            "bevvlm_queue_capacity",
            "Configured bound of the request queue",
        )
        .expect("valid metric");
        let queue_wait = Histogram::with_opts(
            HistogramOpts::new(
                "bevvlm_queue_wait_seconds",
                "Time from admission to the start of the request's batch, seconds",
            )
            .buckets(LATENCY_BUCKETS.to_vec()),
        )
        .expect("valid metric");
        let batch_size = Histogram::with_opts(
            HistogramOpts::new("bevvlm_batch_size", "Requests per planner batch").buckets(vec![
                1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0, 64.0,
            ]),
        )
        .expect("valid metric");
        let live_sequences = IntGauge::new(
            "bevvlm_live_sequences",
            "Sequences in the running decode batch",
        )
        .expect("valid metric");
        let step_tokens = Histogram::with_opts(
            HistogramOpts::new(
                "bevvlm_step_tokens",
                "Tokens one decoder step ran through the model",
            )
            .buckets(vec![
                1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0, 64.0,
            ]),
        )
        .expect("valid metric");
        let request_decode_steps = Histogram::with_opts(
            HistogramOpts::new(
                "bevvlm_request_decode_steps",
                "Decoder forwards per planned request",
            )
            .buckets(vec![
                1.0, 2.0, 4.0, 8.0, 16.0, 24.0, 32.0, 48.0, 64.0, 96.0, 128.0, 256.0,
            ]),
        )
        .expect("valid metric");
        let withdrawn = IntCounterVec::new(
            Opts::new(
                "bevvlm_withdrawn_total",
                "Sequences taken out of the running batch before they finished, by reason (expired, cancelled)",
            ),
            &["reason"],
        )
        .expect("valid metric");
        let rejected = IntCounterVec::new(
            Opts::new(
                "bevvlm_rejected_total",
                "Requests refused at admission, by reason (queue_full, connection_uploads, deadline, unavailable)",
            ),
            &["reason"],
        )
        .expect("valid metric");
        let refusal_duration = HistogramVec::new(
            HistogramOpts::new(
                "bevvlm_refusal_duration_seconds",
                "Receipt to the answer of a refused Plan call, by status code, seconds",
            )
            .buckets(vec![
                0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0,
                5.0,
            ]),
            &["code"],
        )
        .expect("valid metric");
        let expired = IntCounter::new(
            "bevvlm_expired_total",
            "Requests whose deadline passed while queued (never computed)",
        )
        .expect("valid metric");
        let cancelled = IntCounter::new(
            "bevvlm_cancelled_total",
            "Requests whose client went away before their batch started",
        )
        .expect("valid metric");
        let deadline_cut = IntCounter::new(
            "bevvlm_deadline_cut_total",
            "Calls answered DEADLINE_EXCEEDED because the client's deadline passed mid-call",
        )
        .expect("valid metric");
        let upload_timeouts = IntCounter::new(
            "bevvlm_upload_timeouts_total",
            "Calls whose request body did not arrive within the upload timeout",
        )
        .expect("valid metric");
        let uploads_in_progress = IntGauge::new(
            "bevvlm_uploads_in_progress",
            "Admitted unary calls whose request body is still arriving",
        )
        .expect("valid metric");
        for c in [
            Box::new(requests.clone()) as Box<dyn prometheus::core::Collector>,
            Box::new(request_duration.clone()),
            Box::new(stage_duration.clone()),
            Box::new(fallbacks.clone()),
            Box::new(generated_tokens.clone()),
            Box::new(decode_steps.clone()),
            Box::new(time_to_first_token.clone()),
            Box::new(model_info.clone()),
            Box::new(ready.clone()),
            Box::new(queue_depth.clone()),
            Box::new(queue_capacity.clone()),
            Box::new(queue_wait.clone()),
            Box::new(batch_size.clone()),
            Box::new(live_sequences.clone()),
            Box::new(step_tokens.clone()),
            Box::new(request_decode_steps.clone()),
            Box::new(withdrawn.clone()),
            Box::new(rejected.clone()),
            Box::new(expired.clone()),
            Box::new(cancelled.clone()),
            Box::new(refusal_duration.clone()),
            Box::new(deadline_cut.clone()),
            Box::new(upload_timeouts.clone()),
            Box::new(uploads_in_progress.clone()),
        ] {
            registry.register(c).expect("unique metric names");
        }
        Metrics {
            registry,
            requests,
            request_duration,
            stage_duration,
            fallbacks,
            generated_tokens,
            decode_steps,
            time_to_first_token,
            model_info,
            ready,
            queue_depth,
            queue_capacity,
            queue_wait,
            batch_size,
            live_sequences,
            step_tokens,
            request_decode_steps,
            withdrawn,
            rejected,
            expired,
            deadline_cut,
            upload_timeouts,
            uploads_in_progress,
            cancelled,
            refusal_duration,
        }
    }

    /// Records one stage's duration given in milliseconds.
    pub fn stage(&self, stage: &str, ms: f64) {
        self.stage_duration
            .with_label_values(&[stage])
            .observe(ms / 1000.0);
    }

    /// The registry in Prometheus text format.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        TextEncoder::new()
            .encode(&self.registry.gather(), &mut buf)
            .expect("text encoding never fails");
        String::from_utf8(buf).expect("prometheus text is UTF-8")
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

/// Serves `GET /metrics` (Prometheus text), `GET /readyz` (200 once warmed up, 503 while
/// starting or draining) and `GET /healthz` (200 while the process serves HTTP) on `listener`
/// until `shutdown` resolves. The plaintext probes are for deployments whose gRPC port uses TLS,
/// which the kubelet's native gRPC probe cannot speak.
pub async fn serve_http(
    listener: tokio::net::TcpListener,
    metrics: std::sync::Arc<Metrics>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    use axum::http::StatusCode;
    use axum::routing::get;
    let m = metrics.clone();
    let app = axum::Router::new()
        .route(
            "/metrics",
            get(move || {
                let m = m.clone();
                async move {
                    (
                        [(
                            axum::http::header::CONTENT_TYPE,
                            "text/plain; version=0.0.4; charset=utf-8",
                        )],
                        m.render(),
                    )
                }
            }),
        )
        .route(
            "/readyz",
            get(move || {
                let ready = metrics.ready.get() == 1;
                async move {
                    if ready {
                        (StatusCode::OK, "ready\n")
                    } else {
                        (StatusCode::SERVICE_UNAVAILABLE, "not ready\n")
                    }
                }
            }),
        )
        .route("/healthz", get(|| async { "ok\n" }));
    axum::serve(listener, app)
        .with_graceful_shutdown(shutdown)
        .await
}
