//! The adversarial client's findings (hardening issue), each sent to the real server on
//! loopback: stalled uploads, raw `grpc-timeout` values, log injection and amplification,
//! unknown priorities, per-frame PCA order, the reported limits.

mod common;

use std::sync::Arc;
use std::time::{Duration, Instant};

use bevvlm::planner::baseline::LaneFollow;
use bevvlm::planner::{PlanInput, PlanOutput, Planner, PlannerInfo};
use bevvlm::proto::planner_client::PlannerClient;
use bevvlm::proto::{self, PlanRequest};
use bevvlm::server::admission::UploadPolicy;
use bevvlm::server::{ServerConfig, ServerHandle};
use common::{ServerProcess, http_get, metric, raw, synth_request};
use tonic::Code;
use tonic::transport::Channel;

const PLAN: &str = "/bevvlm.v1.Planner/Plan";

fn config() -> ServerConfig {
    common::loopback_config()
}

async fn start(cfg: ServerConfig, planner: Arc<dyn Planner>) -> ServerHandle {
    common::start_ready(cfg, planner).await
}

async fn client(addr: std::net::SocketAddr) -> PlannerClient<Channel> {
    let ch = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .expect("connect");
    PlannerClient::new(ch)
        .max_encoding_message_size(64 << 20)
        .max_decoding_message_size(64 << 20)
}

async fn metrics_text(h: &ServerHandle) -> String {
    http_get(h.metrics_addr.unwrap(), "/metrics").await
}

fn small() -> PlanRequest {
    synth_request(3, 100, 64)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stalled_uploads_are_bounded_per_connection_timed_out_and_lock_nobody_out() {
    let mut cfg = config();
    // An admission budget of 9 (queue 8 + batch 1): fewer than the 18 stalled streams below,
    // which took every permit (and locked everyone out) when uploads held admission.
    cfg.batching.queue_capacity = 8;
    cfg.batching.max_batch_size = 1;
    cfg.uploads = UploadPolicy {
        timeout: Duration::from_millis(1500),
        max_per_connection: 4,
    };
    let h = start(cfg, Arc::new(LaneFollow)).await;

    // 3 connections x 6 streams, each announcing a 1 MiB message, sending 100 bytes of it and
    // never ending.
    let mut conns = Vec::new();
    let mut calls = Vec::new();
    for _ in 0..3 {
        let mut c = raw::connect(h.grpc_addr).await;
        for _ in 0..6 {
            let mut call = c.open(PLAN, &[]).await;
            call.send_partial(&raw::stalled_prefix());
            calls.push((Instant::now(), call));
        }
        conns.push(c);
    }
    let outcomes = tokio::spawn(async move {
        let mut out = Vec::new();
        for (t0, call) in calls {
            let o = call.finish().await;
            out.push((o, t0.elapsed()));
        }
        out
    });

    // Meanwhile a well-behaved client on its own connection is served.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut c = client(h.grpc_addr).await;
    for i in 0..5 {
        let r = c.plan(small()).await;
        assert!(r.is_ok(), "call {i} while 18 uploads stall: {r:?}");
    }

    let outcomes = tokio::time::timeout(Duration::from_secs(10), outcomes)
        .await
        .expect("every stalled stream is answered")
        .unwrap();
    let refused: Vec<_> = outcomes
        .iter()
        .filter(|(o, _)| o.code == Code::ResourceExhausted as i32)
        .collect();
    let timed_out: Vec<_> = outcomes
        .iter()
        .filter(|(o, _)| o.code == Code::DeadlineExceeded as i32)
        .collect();
    assert_eq!(
        refused.len(),
        6,
        "2 per connection over the limit: {outcomes:?}"
    );
    assert_eq!(timed_out.len(), 12, "4 per connection: {outcomes:?}");
    for (o, _) in &refused {
        assert!(o.message.contains("this connection"), "{o:?}");
    }
    for (o, took) in &timed_out {
        assert!(o.message.contains("upload timeout"), "{o:?}");
        assert!(
            *took >= Duration::from_millis(1400) && *took < Duration::from_secs(6),
            "answered after {took:?}"
        );
    }

    let m = metrics_text(&h).await;
    assert_eq!(metric(&m, "bevvlm_upload_timeouts_total"), 12.0, "{m}");
    assert_eq!(
        metric(&m, "bevvlm_rejected_total{reason=\"connection_uploads\"}"),
        6.0
    );
    assert_eq!(metric(&m, "bevvlm_uploads_in_progress"), 0.0);
    assert_eq!(
        metric(
            &m,
            "bevvlm_requests_total{code=\"DEADLINE_EXCEEDED\",method=\"bevvlm.v1.Planner/Plan\"}"
        ),
        12.0,
        "{m}"
    );
    assert_eq!(
        metric(
            &m,
            "bevvlm_requests_total{code=\"UNKNOWN\",method=\"bevvlm.v1.Planner/Plan\"}"
        ),
        0.0
    );
    drop(conns);
    h.shutdown().await.unwrap();
}

/// A baseline whose plans take a while (its warm-up is fast, so the server expects fast plans
/// and admits short deadlines, which then pass during the computation).
struct SlowPlans(LaneFollow, Duration);

impl Planner for SlowPlans {
    fn info(&self) -> PlannerInfo {
        self.0.info()
    }
    fn plan(&self, input: &PlanInput<'_>) -> bevvlm::Result<PlanOutput> {
        std::thread::sleep(self.1);
        self.0.plan(input)
    }
    fn warm_up(&self, input: &PlanInput<'_>) -> bevvlm::Result<()> {
        self.0.plan(input).map(|_| ())
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_expired_or_unmeetable_deadline_is_deadline_exceeded() {
    let h = start(config(), Arc::new(LaneFollow)).await;
    let req = small();
    let mut c = raw::connect(h.grpc_addr).await;
    let mut exceeded = 0;
    for round in 0..3 {
        for t in ["1n", "1u", "999u", "1m", "2m", "10m", "20m", "50m"] {
            let o = c.unary(PLAN, &[("grpc-timeout", t)], &req).await;
            let short = matches!(t, "1n" | "1u" | "999u" | "1m" | "2m");
            if short || o.code != 0 {
                assert_eq!(
                    o.code,
                    Code::DeadlineExceeded as i32,
                    "grpc-timeout {t} (round {round}): {o:?}"
                );
                exceeded += 1;
            }
        }
    }
    // The deadline passes while the body is still arriving.
    let t0 = Instant::now();
    let mut call = c.open(PLAN, &[("grpc-timeout", "300m")]).await;
    call.send_partial(&raw::stalled_prefix());
    let o = call.finish().await;
    assert_eq!(o.code, Code::DeadlineExceeded as i32, "{o:?}");
    assert!(
        t0.elapsed() < Duration::from_millis(1500),
        "{:?}",
        t0.elapsed()
    );
    exceeded += 1;

    let m = metrics_text(&h).await;
    let series = |code: &str| {
        metric(
            &m,
            &format!("bevvlm_requests_total{{code=\"{code}\",method=\"bevvlm.v1.Planner/Plan\"}}"),
        )
    };
    assert_eq!(series("CANCELLED"), 0.0, "{m}");
    assert_eq!(series("DEADLINE_EXCEEDED"), exceeded as f64, "{m}");
    h.shutdown().await.unwrap();

    // The deadline passes during the computation.
    let h = start(
        config(),
        Arc::new(SlowPlans(LaneFollow, Duration::from_millis(800))),
    )
    .await;
    let mut c = raw::connect(h.grpc_addr).await;
    for t in ["100m", "300m"] {
        let t0 = Instant::now();
        let o = c.unary(PLAN, &[("grpc-timeout", t)], &req).await;
        assert_eq!(o.code, Code::DeadlineExceeded as i32, "{t}: {o:?}");
        assert!(
            t0.elapsed() < Duration::from_millis(700),
            "{:?}",
            t0.elapsed()
        );
    }
    let m = metrics_text(&h).await;
    assert_eq!(
        metric(
            &m,
            "bevvlm_requests_total{code=\"CANCELLED\",method=\"bevvlm.v1.Planner/Plan\"}"
        ),
        0.0,
        "{m}"
    );
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_strings_cannot_forge_or_flood_log_lines() {
    let mut s = ServerProcess::spawn(
        &["--planner", "lane-follow", "--log-format", "human"],
        "info",
    );
    s.wait_serving().await;
    let mut c = client(s.grpc).await;
    let before = s.log_text().len();

    let mut ok = small();
    ok.request_id = "vehicle-7/frame-42".into();
    c.plan(ok).await.expect("a plain request_id is served");

    for id in [
        "inj\nFORGED-LOG-LINE admin=true\r\nFORGED-2".to_string(),
        "tab\there".to_string(),
        "bidi\u{202E}FORGED".to_string(),
        "x".repeat(4 << 20),
    ] {
        let mut req = small();
        req.request_id = id.clone();
        let e = c.plan(req).await.expect_err("refused");
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        assert!(e.message().contains("`request_id`"), "{}", e.message());
        assert!(e.message().len() < 512, "the answer does not echo the id");
    }
    // A stream message goes through the same validation (and the same logging).
    let mut req = small();
    req.request_id = "stream\nFORGED-3".into();
    let mut st = c
        .plan_stream(tokio_stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner();
    let e = st.message().await.expect_err("refused");
    assert_eq!(e.code(), Code::InvalidArgument);

    tokio::time::sleep(Duration::from_millis(300)).await;
    let log = s.log_text();
    let new = &log[before..];
    for line in new.lines() {
        assert!(
            !line.trim_start().starts_with("FORGED"),
            "a forged line reached the log: {line:?}\n{new}"
        );
    }
    assert!(new.contains("vehicle-7/frame-42"), "{new}");
    assert!(
        new.contains("inj\\nFORGED-LOG-LINE admin=true\\r\\nFORGED-2"),
        "the id is logged escaped: {new}"
    );
    assert!(
        new.len() < 16 * 1024,
        "{} bytes of log for 6 requests (a 4 MiB id among them)",
        new.len()
    );
}

#[tokio::test]
async fn unknown_priorities_are_invalid_argument() {
    let h = start(config(), Arc::new(LaneFollow)).await;
    let mut c = client(h.grpc_addr).await;
    for p in [99, -1, 3] {
        let mut req = small();
        req.priority = p;
        let e = c.plan(req).await.expect_err("refused");
        assert_eq!(e.code(), Code::InvalidArgument, "{p}: {e:?}");
        assert!(e.message().contains("`priority`"), "{}", e.message());
        let mut req = small();
        req.priority = p;
        let e = c.render(req).await.expect_err("refused");
        assert_eq!(e.code(), Code::InvalidArgument, "render {p}: {e:?}");
    }
    for p in [
        proto::Priority::Normal,
        proto::Priority::High,
        proto::Priority::Low,
    ] {
        let mut req = small();
        req.priority = p as i32;
        c.plan(req).await.expect("a known priority is served");
    }
    h.shutdown().await.unwrap();
}

/// A `rows x cols x c` f32 HWC tensor of independent N(0, sd_k) channels (deterministic).
fn gaussian_request(rows: u32, cols: u32, sd: &[f32], seed: u64) -> PlanRequest {
    let mut req = synth_request(seed, 100, 64);
    let bev = req.bev.as_mut().unwrap();
    let c = sd.len();
    let mut rng = bevvlm::rng::SplitMix64::new(seed);
    // In (0, 1): never 0, so ln is finite.
    let mut uniform = || 1.0 - rng.next_f64();
    let mut data = Vec::with_capacity(rows as usize * cols as usize * c * 4);
    for _ in 0..rows as usize * cols as usize {
        for s in sd {
            let (u1, u2) = (uniform(), uniform());
            let g = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
            data.extend_from_slice(&((g as f32) * s).to_le_bytes());
        }
    }
    bev.data = data.into();
    bev.dtype = proto::DType::DtypeF32 as i32;
    bev.layout = proto::Layout::Hwc as i32;
    bev.shape = vec![rows, cols, c as u32];
    bev.row_direction = proto::AxisDirection::Backward as i32;
    bev.col_direction = proto::AxisDirection::Right as i32;
    req
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn per_frame_pca_explained_variance_is_descending() {
    let mut cfg = config();
    cfg.limits.max_message_bytes = 16 << 20;
    let h = start(cfg, Arc::new(LaneFollow)).await;
    let mut c = client(h.grpc_addr).await;
    let mut eight = vec![1.0f32; 8];
    eight[5] = 5.0;
    for (name, sd) in [
        ("16 equal channels", vec![1.0f32; 16]),
        ("8, one x5", eight),
    ] {
        for seed in 1..=3 {
            let r = c
                .plan(gaussian_request(200, 200, &sd, seed))
                .await
                .expect("served")
                .into_inner();
            let pca = r.pca.unwrap();
            assert!(!pca.frozen_basis);
            let ev = pca.explained_variance;
            assert_eq!(ev.len(), 3);
            assert!(
                ev[0] >= ev[1] && ev[1] >= ev[2],
                "{name}, seed {seed}: not descending: {ev:?}"
            );
            // The top component of independent channels of equal variance explains about
            // 1/C of it (a little more: the largest sample eigenvalue); one x5 channel most.
            if sd.len() == 8 {
                assert!(ev[0] > 0.7 && ev[1] < 0.05, "{ev:?}");
            } else {
                assert!(ev[0] > 1.0 / 16.0 && ev[0] < 0.08, "{ev:?}");
            }
        }
    }
    h.shutdown().await.unwrap();
}

#[tokio::test]
async fn model_info_reports_every_enforced_limit() {
    let h = start(config(), Arc::new(LaneFollow)).await;
    let mut c = client(h.grpc_addr).await;
    let l = c
        .get_model_info(proto::GetModelInfoRequest {})
        .await
        .unwrap()
        .into_inner()
        .limits
        .unwrap();
    let d = bevvlm::api::Limits {
        max_message_bytes: 8 * 1024 * 1024,
        ..Default::default()
    };
    assert_eq!(l, d.to_proto());
    assert_eq!(l.max_total_points, 200_000);
    assert_eq!(l.max_tensor_values, 200 * 200 * 1024);
    assert_eq!(l.max_request_id_bytes, 256);
    assert_eq!(l.max_message_bytes, 8 * 1024 * 1024);
    assert!(l.max_speed_mps > 0.0 && l.max_coordinate_m > 0.0);

    // The reported limits are the enforced ones: one point over the total is refused.
    let mut req = small();
    let per = l.max_points_per_element as usize;
    let elements = l.max_total_points as usize / per + 1;
    let pts: Vec<proto::Point2> = (0..per)
        .map(|i| proto::Point2 {
            x: i as f64 * 0.01,
            y: 0.0,
        })
        .collect();
    req.map_elements = (0..elements)
        .map(|_| proto::MapElement {
            map_class: proto::MapClass::LaneDivider as i32,
            frame: proto::Frame::Ego as i32,
            points: pts.clone(),
        })
        .collect();
    let e = c.plan(req).await.expect_err("over the total");
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("points in all"), "{}", e.message());
    h.shutdown().await.unwrap();
}
