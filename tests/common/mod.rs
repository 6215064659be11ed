//! Helpers shared by the integration tests: the real `bevvlm serve` binary on loopback (ports
//! chosen by the server itself, read back from its log: no port race with other tests), an
//! in-process server, synthetic requests, and raw HTTP/2 gRPC calls for what a well-behaved
//! client library cannot send (custom `grpc-timeout` values, stalled uploads).
#![allow(dead_code)]

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use bevvlm::proto::PlanRequest;
use bytes::Bytes;
use prost::Message;

/// An in-process server's settings: loopback, port 0 (gRPC and metrics), 8 MiB messages.
pub fn loopback_config() -> bevvlm::server::ServerConfig {
    let mut cfg = bevvlm::server::ServerConfig {
        grpc_addr: ([127, 0, 0, 1], 0).into(),
        metrics_addr: Some(([127, 0, 0, 1], 0).into()),
        warmup_channels: 64,
        ..Default::default()
    };
    cfg.limits.max_message_bytes = 8 * 1024 * 1024;
    cfg
}

/// Starts an in-process server and waits (up to a minute) until it is warmed up and SERVING.
pub async fn start_ready(
    cfg: bevvlm::server::ServerConfig,
    planner: std::sync::Arc<dyn bevvlm::planner::Planner>,
) -> bevvlm::server::ServerHandle {
    let h = bevvlm::server::start(cfg, planner)
        .await
        .expect("server starts");
    tokio::time::timeout(Duration::from_secs(60), h.wait_ready())
        .await
        .expect("ready in time")
        .expect("ready");
    h
}

/// A synthetic frame (`grid` x `grid` x `channels`) of scenario `seed % ALL.len()`.
pub fn synth_request(seed: u64, grid: usize, channels: usize) -> PlanRequest {
    let cfg = bevvlm::synth::SynthConfig {
        channels,
        grid,
        cell_m: 100.0 / grid as f64,
        ..Default::default()
    };
    let kind =
        bevvlm::synth::ScenarioKind::ALL[seed as usize % bevvlm::synth::ScenarioKind::ALL.len()];
    bevvlm::synth::generate(kind, seed, &cfg).request.unwrap()
}

/// `bevvlm serve` as a child process on loopback; killed when dropped.
pub struct ServerProcess {
    pub child: Child,
    pub grpc: SocketAddr,
    pub metrics: SocketAddr,
    pub log: PathBuf,
}

fn strip_ansi(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.chars().peekable();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            // CSI: ESC [ ... final byte in @..~
            if chars.peek() == Some(&'[') {
                chars.next();
                for d in chars.by_ref() {
                    if ('@'..='~').contains(&d) {
                        break;
                    }
                }
            }
            continue;
        }
        out.push(c);
    }
    out
}

/// The value of `key=` in a log line (up to the next space).
fn field<'a>(line: &'a str, key: &str) -> Option<&'a str> {
    let i = line.find(key)? + key.len();
    let rest = &line[i..];
    Some(rest.split(' ').next().unwrap_or(rest))
}

impl ServerProcess {
    /// Starts `bevvlm serve ARGS` with the gRPC and metrics listeners on `127.0.0.1:0` and
    /// waits (bounded) until its log names the bound addresses. `rust_log` must let the
    /// `bevvlm` info line through (e.g. `"warn,bevvlm=info"`).
    pub fn spawn(args: &[&str], rust_log: &str) -> ServerProcess {
        static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let log = std::env::temp_dir().join(format!(
            "bevvlm-test-{}-{}.log",
            std::process::id(),
            N.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
        ));
        let child = Command::new(env!("CARGO_BIN_EXE_bevvlm"))
            .arg("serve")
            .args(args)
            .args([
                "--grpc-addr",
                "127.0.0.1:0",
                "--metrics-addr",
                "127.0.0.1:0",
            ])
            .env("RUST_LOG", rust_log)
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .expect("spawn bevvlm serve");
        let mut p = ServerProcess {
            child,
            grpc: ([0, 0, 0, 0], 0).into(),
            metrics: ([0, 0, 0, 0], 0).into(),
            log,
        };
        let t = Instant::now();
        loop {
            let text = p.log_text();
            if let Some(line) = text.lines().find(|l| l.contains("listening")) {
                let grpc = field(line, "grpc=").and_then(|v| v.parse().ok());
                let metrics = field(line, "metrics=Some(")
                    .map(|v| v.trim_end_matches(')'))
                    .and_then(|v| v.parse().ok());
                if let (Some(g), Some(m)) = (grpc, metrics) {
                    p.grpc = g;
                    p.metrics = m;
                    return p;
                }
                panic!("cannot read the addresses from {line:?}");
            }
            if let Ok(Some(st)) = p.child.try_wait() {
                panic!("server exited early ({st}); log:\n{text}");
            }
            assert!(
                t.elapsed() < Duration::from_secs(120),
                "no listening line in 120 s; log:\n{text}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The server's log so far (ANSI colours removed).
    pub fn log_text(&self) -> String {
        strip_ansi(&std::fs::read_to_string(&self.log).unwrap_or_default())
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Waits (bounded) until health reports SERVING.
    pub async fn wait_serving(&mut self) {
        let ep = tonic::transport::Endpoint::from_shared(format!("http://{}", self.grpc))
            .unwrap()
            .connect_timeout(Duration::from_secs(1));
        let t = Instant::now();
        loop {
            if let Ok(ch) = ep.connect().await {
                let mut h = tonic_health::pb::health_client::HealthClient::new(ch);
                let req = tonic_health::pb::HealthCheckRequest {
                    service: "bevvlm.v1.Planner".into(),
                };
                if let Ok(r) = h.check(req).await
                    && r.into_inner().status
                        == tonic_health::pb::health_check_response::ServingStatus::Serving as i32
                {
                    return;
                }
            }
            if let Ok(Some(st)) = self.child.try_wait() {
                panic!("server exited ({st}); log:\n{}", self.log_text());
            }
            assert!(
                t.elapsed() < Duration::from_secs(120),
                "not SERVING in 120 s"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
        let _ = std::fs::remove_file(&self.log);
    }
}

/// A plain GET over HTTP/1.0 (the metrics endpoint); the whole response.
pub async fn http_get(addr: SocketAddr, path: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(format!("GET {path} HTTP/1.0\r\nHost: x\r\n\r\n").as_bytes())
        .await
        .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    out
}

/// The value of one Prometheus sample (`name{labels}` exactly as exported), 0 if absent.
pub fn metric(text: &str, series: &str) -> f64 {
    text.lines()
        .find_map(|l| {
            l.strip_prefix(series)
                .and_then(|rest| rest.strip_prefix(' '))
                .and_then(|v| v.trim().parse().ok())
        })
        .unwrap_or(0.0)
}

/// Raw HTTP/2 gRPC.
pub mod raw {
    use super::*;

    /// An HTTP/2 connection without any gRPC client logic.
    pub struct Conn {
        pub send: h2::client::SendRequest<Bytes>,
        pub addr: SocketAddr,
    }

    /// Connects (TCP_NODELAY, 8 MiB windows like the crate's clients).
    pub async fn connect(addr: SocketAddr) -> Conn {
        let tcp = tokio::net::TcpStream::connect(addr).await.expect("connect");
        tcp.set_nodelay(true).unwrap();
        let (send, conn) = h2::client::Builder::new()
            .initial_window_size(8 << 20)
            .initial_connection_window_size(32 << 20)
            .handshake(tcp)
            .await
            .expect("h2 handshake");
        tokio::spawn(async move {
            let _ = conn.await;
        });
        Conn { send, addr }
    }

    /// A gRPC message frame: flag 0, 4-byte big-endian length, payload.
    pub fn frame(msg: &[u8]) -> Bytes {
        let mut v = Vec::with_capacity(5 + msg.len());
        v.push(0);
        v.extend_from_slice(&(msg.len() as u32).to_be_bytes());
        v.extend_from_slice(msg);
        v.into()
    }

    /// The final gRPC status of a call: `(grpc-status, grpc-message)`, from the headers of a
    /// trailers-only response or from the trailers.
    #[derive(Debug, Clone, PartialEq)]
    pub struct Outcome {
        pub code: i32,
        pub message: String,
    }

    fn outcome_of(h: &http::HeaderMap) -> Option<Outcome> {
        let code = h.get("grpc-status")?.to_str().ok()?.parse().ok()?;
        let message = h
            .get("grpc-message")
            .and_then(|v| v.to_str().ok())
            .map(percent_decode)
            .unwrap_or_default();
        Some(Outcome { code, message })
    }

    fn percent_decode(s: &str) -> String {
        let hex = |c: u8| (c as char).to_digit(16).map(|d| d as u8);
        let b = s.as_bytes();
        let mut out = Vec::new();
        let mut i = 0;
        while i < b.len() {
            if b[i] == b'%'
                && i + 2 < b.len()
                && let (Some(h), Some(l)) = (hex(b[i + 1]), hex(b[i + 2]))
            {
                out.push(h * 16 + l);
                i += 3;
                continue;
            }
            out.push(b[i]);
            i += 1;
        }
        String::from_utf8_lossy(&out).into_owned()
    }

    /// An open call: its response and the stream to send on.
    pub struct Call {
        pub response: h2::client::ResponseFuture,
        pub body: h2::SendStream<Bytes>,
    }

    impl Conn {
        /// Opens a gRPC call to `path` with extra headers; nothing of the body is sent yet.
        pub async fn open(&mut self, path: &str, headers: &[(&str, &str)]) -> Call {
            let mut b = http::Request::builder()
                .method("POST")
                .uri(format!("http://{}{path}", self.addr))
                .header("content-type", "application/grpc")
                .header("te", "trailers");
            for (k, v) in headers {
                b = b.header(*k, *v);
            }
            let req = b.body(()).unwrap();
            let mut send = self.send.clone().ready().await.expect("h2 ready");
            let (response, body) = send.send_request(req, false).expect("send_request");
            self.send = send;
            Call { response, body }
        }

        /// A whole unary call: headers, `msg` framed, end of stream; waits for the status.
        pub async fn unary(
            &mut self,
            path: &str,
            headers: &[(&str, &str)],
            msg: &impl Message,
        ) -> Outcome {
            let mut call = self.open(path, headers).await;
            // The server may answer (and close the stream) before the body is sent, e.g. an
            // expired deadline: then sending fails and the answer is what counts.
            let _ = call.body.send_data(frame(&msg.encode_to_vec()), true);
            call.finish().await
        }
    }

    impl Call {
        /// Sends bytes without ending the stream (a stalled or slow upload); false when the
        /// server already closed the stream (answered it).
        pub fn send_partial(&mut self, data: &[u8]) -> bool {
            self.body
                .send_data(Bytes::copy_from_slice(data), false)
                .is_ok()
        }

        /// Waits for the response and its final status.
        pub async fn finish(self) -> Outcome {
            let resp = match self.response.await {
                Ok(r) => r,
                Err(e) => {
                    return Outcome {
                        code: -1,
                        message: format!("h2 error: {e}"),
                    };
                }
            };
            if let Some(o) = outcome_of(resp.headers()) {
                return o;
            }
            let mut body = resp.into_body();
            while let Some(chunk) = body.data().await {
                match chunk {
                    Ok(c) => {
                        let _ = body.flow_control().release_capacity(c.len());
                    }
                    Err(e) => {
                        return Outcome {
                            code: -1,
                            message: format!("h2 body error: {e}"),
                        };
                    }
                }
            }
            match body.trailers().await {
                Ok(Some(t)) => outcome_of(&t).unwrap_or(Outcome {
                    code: -1,
                    message: "trailers without grpc-status".into(),
                }),
                Ok(None) => Outcome {
                    code: -1,
                    message: "no trailers".into(),
                },
                Err(e) => Outcome {
                    code: -1,
                    message: format!("h2 trailers error: {e}"),
                },
            }
        }
    }

    /// The prefix of a stalled upload: a gRPC frame header announcing a 1 MiB message,
    /// followed by 100 bytes of it (the adversarial probe of the hardening issue).
    pub fn stalled_prefix() -> Vec<u8> {
        let mut v = vec![0x00, 0x00, 0x10, 0x00, 0x00];
        v.extend(std::iter::repeat_n(0x0a, 100));
        v
    }
}
