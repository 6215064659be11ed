//! The gRPC server: `bevvlm.v1.Planner`, `grpc.health.v1.Health`, reflection (v1 and v1alpha),
//! and Prometheus metrics over HTTP.
//!
//! Start-up: listeners bind first (so a port of 0 works and the address is known), health is
//! NOT_SERVING while the planner warms up on a synthetic frame, then SERVING. Shutdown: health
//! NOT_SERVING, new calls UNAVAILABLE, in-flight calls finish (bounded by the drain timeout),
//! then the listeners close.

pub mod admission;
pub mod deadline;
pub mod layers;
pub mod memory;
pub mod service;
pub mod status;
pub mod tls;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::watch;
use tonic_health::ServingStatus;

use crate::api::Limits;
use crate::batcher::BatcherConfig;
use crate::engine::{Engine, Pipeline, Pools, Preparer};
use crate::error::{Error, Result};
use crate::planner::Planner;
use crate::planner::pool::ComputePool;
use crate::proto::planner_server::PlannerServer;
use crate::scene::pca::PcaBasis;
use crate::scene::render::RenderConfig;

pub use crate::metrics::Metrics;
pub use service::PlannerService;
pub use status::grpc_code;
pub use tls::TlsConfig;

/// The health-check service name clients probe (besides the whole-server name "").
pub const HEALTH_SERVICE: &str = "bevvlm.v1.Planner";

/// HTTP/2 flow-control windows (shared with the clients: [`crate::proto`]).
pub use crate::proto::{CONNECTION_WINDOW, STREAM_WINDOW};

/// Everything the server needs besides the planner.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub grpc_addr: SocketAddr,
    /// `None` disables the HTTP metrics endpoint.
    pub metrics_addr: Option<SocketAddr>,
    pub limits: Limits,
    pub render: RenderConfig,
    /// Frozen PCA basis (safetensors from `fit-pca`); `None` = per-frame PCA.
    pub pca_basis: Option<PathBuf>,
    /// Upper bound on finishing in-flight requests after a shutdown signal.
    pub drain_timeout: Duration,
    /// BEV channels of the synthetic warm-up frame when no basis fixes them.
    pub warmup_channels: usize,
    pub batching: BatcherConfig,
    /// TLS on the gRPC listener (mTLS when it has a client CA); `None` = plaintext.
    pub tls: Option<TlsConfig>,
    /// Threads of the model's compute pool and of the request-preparation pool (0 = one per
    /// core).
    pub compute_threads: usize,
    /// `nice` value of the compute threads (0-19; 0 = same priority as the network path),
    /// so that admission, rejections and health checks stay fast while a batch runs. The
    /// preparation threads (decode, PCA, render) run at half of it.
    pub compute_nice: i32,
    /// How request bodies must arrive (upload timeout, bodies per connection).
    pub uploads: admission::UploadPolicy,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            grpc_addr: ([0, 0, 0, 0], 50051).into(),
            metrics_addr: Some(([0, 0, 0, 0], 9090).into()),
            limits: Limits::default(),
            render: RenderConfig::default(),
            pca_basis: None,
            drain_timeout: Duration::from_secs(20),
            warmup_channels: 64,
            batching: BatcherConfig::default(),
            tls: None,
            compute_threads: 0,
            compute_nice: 10,
            uploads: admission::UploadPolicy::default(),
        }
    }
}

/// A running server.
pub struct ServerHandle {
    pub grpc_addr: SocketAddr,
    pub metrics_addr: Option<SocketAddr>,
    pub engine: Arc<Engine>,
    shutdown: watch::Sender<bool>,
    ready: watch::Receiver<bool>,
    join: tokio::task::JoinHandle<Result<()>>,
}

impl ServerHandle {
    /// Starts the drain (as SIGTERM does); returns at once.
    pub fn trigger_shutdown(&self) {
        let _ = self.shutdown.send(true);
    }

    /// Resolves once the planner is warmed up and health is SERVING.
    pub async fn wait_ready(&self) -> Result<()> {
        let mut rx = self.ready.clone();
        rx.wait_for(|r| *r)
            .await
            .map(|_| ())
            .map_err(|_| Error::Internal("server stopped before it was ready".into()))
    }

    /// Waits until the server has stopped (after a shutdown or a fatal error).
    pub async fn wait(self) -> Result<()> {
        self.join
            .await
            .map_err(|e| Error::Internal(format!("server task failed: {e}")))?
    }

    /// Triggers shutdown and waits for the drain to finish.
    pub async fn shutdown(self) -> Result<()> {
        self.trigger_shutdown();
        self.wait().await
    }
}

async fn bind(addr: SocketAddr) -> Result<tokio::net::TcpListener> {
    tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| Error::io(format!("binding {addr}"), e))
}

/// Sets the whole server's ("") and the planner service's health.
async fn set_health(health: &tonic_health::server::HealthReporter, status: ServingStatus) {
    for name in ["", HEALTH_SERVICE] {
        health.set_service_status(name, status).await;
    }
}

/// A representative frame used to warm the planner up before reporting SERVING.
fn warmup_request(cfg: &ServerConfig, basis: Option<&PcaBasis>) -> crate::proto::PlanRequest {
    let synth = crate::synth::SynthConfig {
        channels: basis.map_or(cfg.warmup_channels, |b| b.channels()),
        ..Default::default()
    };
    let mut rec = crate::synth::generate(crate::synth::ScenarioKind::Straight, 0, &synth);
    rec.request.take().unwrap_or_default()
}

/// Binds, spawns the server, and warms the planner up in the background.
pub async fn start(cfg: ServerConfig, planner: Arc<dyn Planner>) -> Result<ServerHandle> {
    let basis = cfg.pca_basis.as_deref().map(PcaBasis::load).transpose()?;
    let preparer = Preparer::new(cfg.limits.clone(), basis, cfg.render)?;
    let metrics = Arc::new(Metrics::new());
    let engine = Arc::new(Engine::new(
        Pipeline::new(planner, preparer),
        cfg.batching.clone(),
        Pools {
            compute: Arc::new(ComputePool::new(cfg.compute_threads, cfg.compute_nice)?),
            prepare: Arc::new(ComputePool::named(
                "prepare",
                cfg.compute_threads,
                cfg.compute_nice / 2,
            )?),
        },
        metrics.clone(),
    ));
    let info = engine.info().clone();
    metrics
        .model_info
        .with_label_values(&[&info.model_id, &info.kind])
        .set(1);

    // TLS is configured before binding so bad key material fails `start`, not the first call.
    let builder = tonic::transport::Server::builder()
        .initial_stream_window_size(STREAM_WINDOW)
        .initial_connection_window_size(CONNECTION_WINDOW);
    let grpc_builder = match &cfg.tls {
        Some(tls) => tls.apply(builder)?,
        None => builder,
    };

    let grpc_listener = bind(cfg.grpc_addr).await?;
    let grpc_addr = grpc_listener
        .local_addr()
        .map_err(|e| Error::io("reading the gRPC address", e))?;
    let metrics_listener = match cfg.metrics_addr {
        Some(a) => Some(bind(a).await?),
        None => None,
    };
    let metrics_addr = metrics_listener.as_ref().and_then(|l| l.local_addr().ok());
    if let Some(tls) = &cfg.tls {
        tracing::info!(%grpc_addr, mtls = tls.mtls(), "gRPC over TLS");
    }

    let (health, health_svc) = tonic_health::server::health_reporter();
    set_health(&health, ServingStatus::NotServing).await;

    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(crate::proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| Error::Internal(format!("reflection: {e}")))?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(crate::proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()
        .map_err(|e| Error::Internal(format!("reflection: {e}")))?;

    let planner_svc = PlannerServer::new(PlannerService::new(engine.clone()))
        .max_decoding_message_size(cfg.limits.max_message_bytes)
        .max_encoding_message_size(cfg.limits.max_message_bytes);

    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let (ready_tx, ready_rx) = watch::channel(false);

    // Warm-up, then SERVING.
    {
        let engine = engine.clone();
        let health = health.clone();
        let req = warmup_request(&cfg, engine.preparer().basis());
        let shutdown_rx = shutdown_rx.clone();
        tokio::spawn(async move {
            if *shutdown_rx.borrow() {
                return;
            }
            match engine.warm_up(req).await {
                Ok(_) if *shutdown_rx.borrow() => engine.admission().set_accepting(false),
                Ok(_) => {
                    engine.metrics().ready.set(1);
                    set_health(&health, ServingStatus::Serving).await;
                    let _ = ready_tx.send(true);
                    tracing::info!(model_id = %engine.info().model_id, "planner warmed up: SERVING");
                }
                Err(e) => tracing::error!(error = %e, "warm-up failed: staying NOT_SERVING"),
            }
        });
    }

    let drain_timeout = cfg.drain_timeout;
    let handle_engine = engine.clone();
    let join = tokio::spawn(async move {
        let mut sd = shutdown_rx.clone();
        let grpc_shutdown = {
            let engine = engine.clone();
            let health = health.clone();
            async move {
                let _ = sd.wait_for(|s| *s).await;
                tracing::info!("shutdown requested: NOT_SERVING, draining");
                engine.admission().set_accepting(false);
                engine.metrics().ready.set(0);
                set_health(&health, ServingStatus::NotServing).await;
                // Everything accepted is answered: new calls get UNAVAILABLE from here on,
                // and the engine resolves once every admitted request (preparing, queued or
                // planned) has been answered; tonic's graceful shutdown then waits for the
                // handlers to send those answers. Bounded by the drain timeout below.
                engine.drain().await;
            }
        };
        let metrics_task = metrics_listener.map(|l| {
            let mut sd = shutdown_rx.clone();
            tokio::spawn(crate::metrics::serve_http(l, metrics.clone(), async move {
                let _ = sd.wait_for(|s| *s).await;
            }))
        });
        // TCP_NODELAY on every accepted connection (tonic sets it only on listeners it binds
        // itself): with Nagle on, a small answer (a refusal, trailers-only) written while an
        // earlier segment is unacknowledged waits for the peer's delayed ACK, tens of ms.
        let incoming = tokio_stream::StreamExt::map(
            tokio_stream::wrappers::TcpListenerStream::new(grpc_listener),
            |conn| {
                if let Ok(c) = &conn
                    && let Err(e) = c.set_nodelay(true)
                {
                    tracing::warn!(error = %e, "cannot set TCP_NODELAY");
                }
                conn
            },
        );
        let server = grpc_builder
            .layer(layers::GrpcMetricsLayer::new(metrics.clone()))
            .layer(deadline::DeadlineLayer::new(engine.clone()))
            .layer(admission::AdmissionLayer::new(engine.clone(), cfg.uploads))
            .add_service(health_svc)
            .add_service(reflection_v1)
            .add_service(reflection_v1alpha)
            .add_service(planner_svc)
            .serve_with_incoming_shutdown(incoming, grpc_shutdown);
        let mut sd = shutdown_rx.clone();
        tokio::pin!(server);
        let res = tokio::select! {
            r = &mut server => r.map_err(|e| Error::Internal(format!("gRPC server: {e}"))),
            _ = async {
                let _ = sd.wait_for(|s| *s).await;
                tokio::time::sleep(drain_timeout).await;
            } => {
                tracing::warn!(?drain_timeout, "drain timeout reached: closing with requests in flight");
                Ok(())
            }
        };
        if let Some(t) = metrics_task {
            let _ = t.await;
        }
        tracing::info!("server stopped");
        res
    });

    Ok(ServerHandle {
        grpc_addr,
        metrics_addr,
        engine: handle_engine,
        shutdown: shutdown_tx,
        ready: ready_rx,
        join,
    })
}
