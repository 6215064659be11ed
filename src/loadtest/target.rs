//! The server under test: `connections` HTTP/2 channels, used round-robin.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use anyhow::Context;
use tonic::transport::Channel;

use crate::proto;
use crate::proto::planner_client::PlannerClient;

pub type Client = PlannerClient<Channel>;

/// `connections` HTTP/2 channels to one server; requests use them round-robin. Cheap to clone.
#[derive(Clone)]
pub struct Target {
    clients: Arc<Vec<Client>>,
    next: Arc<AtomicUsize>,
    /// Where the server's Prometheus metrics are read; `None` = no server-side numbers.
    pub metrics_url: Option<String>,
}

impl Target {
    /// Opens `connections` (at least 1) separate connections to `addr` (`http://host:port`).
    pub async fn connect(
        addr: &str,
        connections: usize,
        metrics_url: Option<String>,
    ) -> anyhow::Result<Target> {
        let mut clients = Vec::new();
        for _ in 0..connections.max(1) {
            // One `Endpoint::connect` is one HTTP/2 connection.
            let ch = tonic::transport::Endpoint::from_shared(addr.to_string())
                .with_context(|| format!("bad address {addr}"))?
                .connect_timeout(Duration::from_secs(5))
                .tcp_nodelay(true)
                .initial_stream_window_size(crate::proto::STREAM_WINDOW)
                .initial_connection_window_size(crate::proto::CONNECTION_WINDOW)
                .connect()
                .await
                .with_context(|| format!("connecting to {addr}"))?;
            clients.push(
                PlannerClient::new(ch)
                    .max_decoding_message_size(256 << 20)
                    .max_encoding_message_size(256 << 20),
            );
        }
        Ok(Target {
            clients: Arc::new(clients),
            next: Arc::new(AtomicUsize::new(0)),
            metrics_url,
        })
    }

    /// The same connections, with server metrics read from `url`.
    pub fn with_metrics_url(self, url: Option<String>) -> Target {
        Target {
            metrics_url: url,
            ..self
        }
    }

    pub fn connections(&self) -> usize {
        self.clients.len()
    }

    /// The next channel, round-robin.
    pub fn client(&self) -> Client {
        let i = self.next.fetch_add(1, Ordering::Relaxed) % self.clients.len();
        self.clients[i].clone()
    }

    pub async fn model_info(&self) -> anyhow::Result<proto::ModelInfo> {
        Ok(self
            .client()
            .get_model_info(proto::GetModelInfoRequest {})
            .await
            .context("GetModelInfo")?
            .into_inner())
    }
}

/// The default metrics URL for a gRPC address: `http://HOST:9090/metrics`.
pub fn default_metrics_url(grpc_addr: &str) -> Option<String> {
    let rest = grpc_addr
        .strip_prefix("http://")
        .or_else(|| grpc_addr.strip_prefix("https://"))
        .unwrap_or(grpc_addr);
    let authority = rest.split('/').next()?;
    let host = match authority.strip_prefix('[') {
        Some(v6) => format!("[{}]", v6.split(']').next()?),
        None => authority
            .rsplit_once(':')
            .map_or(authority, |(h, _)| h)
            .to_string(),
    };
    (!host.is_empty()).then(|| format!("http://{host}:9090/metrics"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_metrics_url_keeps_the_host() {
        assert_eq!(
            default_metrics_url("http://127.0.0.1:50071").as_deref(),
            Some("http://127.0.0.1:9090/metrics")
        );
        assert_eq!(
            default_metrics_url("http://planner.svc:50051/").as_deref(),
            Some("http://planner.svc:9090/metrics")
        );
        assert_eq!(
            default_metrics_url("http://[::1]:50051").as_deref(),
            Some("http://[::1]:9090/metrics")
        );
    }
}
