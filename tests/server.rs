//! The real server on a loopback port, driven by real tonic clients.

mod common;

use std::sync::Arc;
use std::time::Duration;

use bevvlm::planner::baseline::LaneFollow;
use bevvlm::planner::{PlanInput, PlanOutput, Planner, PlannerInfo};
use bevvlm::proto::planner_client::PlannerClient;
use bevvlm::proto::{self, PlanRequest};
use bevvlm::server::{self, ServerHandle};
use common::{http_get, loopback_config};
use tonic::Code;
use tonic::transport::Channel;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

async fn start(planner: Arc<dyn Planner>) -> ServerHandle {
    common::start_ready(loopback_config(), planner).await
}

async fn channel(h: &ServerHandle) -> Channel {
    tonic::transport::Endpoint::from_shared(format!("http://{}", h.grpc_addr))
        .unwrap()
        .connect()
        .await
        .expect("connect")
}

async fn client(h: &ServerHandle) -> PlannerClient<Channel> {
    PlannerClient::new(channel(h).await)
        .max_encoding_message_size(64 << 20)
        .max_decoding_message_size(64 << 20)
}

/// A small but complete synthetic frame (100 x 100 x 64, f16, BEVFusion layout).
fn request(kind: bevvlm::synth::ScenarioKind, seed: u64) -> PlanRequest {
    let cfg = bevvlm::synth::SynthConfig {
        channels: 64,
        grid: 100,
        cell_m: 1.0,
        ..Default::default()
    };
    bevvlm::synth::generate(kind, seed, &cfg).request.unwrap()
}

fn straight() -> PlanRequest {
    request(bevvlm::synth::ScenarioKind::Straight, 3)
}

#[tokio::test]
async fn plan_returns_six_waypoints_in_order() {
    let h = start(Arc::new(LaneFollow)).await;
    let mut c = client(&h).await;
    let mut req = straight();
    req.request_id = "req-42".into();
    req.return_global = true;
    let resp = c.plan(req).await.expect("plan ok").into_inner();
    assert_eq!(resp.request_id, "req-42");
    assert_eq!(resp.waypoints.len(), 6);
    assert_eq!(resp.waypoints_global.len(), 6);
    for (i, w) in resp.waypoints.iter().enumerate() {
        assert!((w.t - 0.5 * (i + 1) as f64).abs() < 1e-9, "t = {}", w.t);
        assert!(w.x.is_finite() && w.y.is_finite());
    }
    assert_eq!(resp.model_id, LaneFollow::MODEL_ID);
    let pca = resp.pca.expect("pca info");
    assert_eq!(pca.explained_variance.len(), 3);
    assert!(!pca.frozen_basis);
    let t = resp.timings.expect("timings");
    assert!(t.total_ms > 0.0 && t.render_ms > 0.0);
    h.shutdown().await.unwrap();
}

#[tokio::test]
async fn render_returns_a_png_of_the_configured_size() {
    let h = start(Arc::new(LaneFollow)).await;
    let mut c = client(&h).await;
    let resp = c.render(straight()).await.unwrap().into_inner();
    assert_eq!((resp.width, resp.height), (448, 448));
    let img = image::load_from_memory_with_format(&resp.png, image::ImageFormat::Png)
        .expect("decodable PNG");
    assert_eq!((img.width(), img.height()), (448, 448));
    assert!((resp.metres_per_pixel - 100.0 / 448.0).abs() < 1e-9);
    let info = c
        .get_model_info(proto::GetModelInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.image_size, 448);
    assert_eq!(info.num_waypoints, 6);
    assert_eq!(info.limits.unwrap().max_message_bytes, 8 * 1024 * 1024);
    h.shutdown().await.unwrap();
}

/// A real baseline whose warm-up takes a while, to observe NOT_SERVING before SERVING.
struct SlowWarmUp(LaneFollow);

impl Planner for SlowWarmUp {
    fn info(&self) -> PlannerInfo {
        self.0.info()
    }
    fn plan(&self, input: &PlanInput<'_>) -> bevvlm::Result<PlanOutput> {
        self.0.plan(input)
    }
    fn warm_up(&self, input: &PlanInput<'_>) -> bevvlm::Result<()> {
        std::thread::sleep(Duration::from_millis(1500));
        self.0.plan(input).map(|_| ())
    }
}

#[tokio::test]
async fn health_turns_serving_after_warm_up() {
    let h = server::start(loopback_config(), Arc::new(SlowWarmUp(LaneFollow)))
        .await
        .unwrap();
    let mut health = HealthClient::new(channel(&h).await);
    let check = |s: &str| tonic_health::pb::HealthCheckRequest {
        service: s.to_string(),
    };
    for svc in ["", server::HEALTH_SERVICE] {
        let st = health.check(check(svc)).await.unwrap().into_inner().status;
        assert_eq!(st, ServingStatus::NotServing as i32, "service {svc:?}");
    }
    // Requests before warm-up are UNAVAILABLE, not queued forever.
    let err = client(&h).await.plan(straight()).await.unwrap_err();
    assert_eq!(err.code(), Code::Unavailable);
    h.wait_ready().await.unwrap();
    for svc in ["", server::HEALTH_SERVICE] {
        let st = health.check(check(svc)).await.unwrap().into_inner().status;
        assert_eq!(st, ServingStatus::Serving as i32, "service {svc:?}");
    }
    h.shutdown().await.unwrap();
}

#[tokio::test]
async fn reflection_lists_the_service_v1_and_v1alpha() {
    use tokio_stream::StreamExt;
    let h = start(Arc::new(LaneFollow)).await;
    {
        use tonic_reflection::pb::v1::ServerReflectionRequest;
        use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
        let mut c = ServerReflectionClient::new(channel(&h).await);
        let req = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut stream = c
            .server_reflection_info(tokio_stream::iter(vec![req]))
            .await
            .unwrap()
            .into_inner();
        let msg = stream.next().await.unwrap().unwrap();
        let Some(MessageResponse::ListServicesResponse(l)) = msg.message_response else {
            panic!("unexpected reflection answer");
        };
        let names: Vec<_> = l.service.iter().map(|s| s.name.as_str()).collect();
        assert!(names.contains(&"bevvlm.v1.Planner"), "{names:?}");
        assert!(names.contains(&"grpc.health.v1.Health"), "{names:?}");
    }
    {
        use tonic_reflection::pb::v1alpha::ServerReflectionRequest;
        use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse;
        let mut c = ServerReflectionClient::new(channel(&h).await);
        let req = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut stream = c
            .server_reflection_info(tokio_stream::iter(vec![req]))
            .await
            .unwrap()
            .into_inner();
        let msg = stream.next().await.unwrap().unwrap();
        let Some(MessageResponse::ListServicesResponse(l)) = msg.message_response else {
            panic!("unexpected reflection answer");
        };
        assert!(l.service.iter().any(|s| s.name == "bevvlm.v1.Planner"));
    }
    h.shutdown().await.unwrap();
}

#[tokio::test]
async fn metrics_expose_request_counts_and_stage_histograms() {
    let h = start(Arc::new(LaneFollow)).await;
    let mut c = client(&h).await;
    c.plan(straight()).await.unwrap();
    let mut bad = straight();
    bad.bev.as_mut().unwrap().dtype = 0;
    assert!(c.plan(bad).await.is_err());
    let body = http_get(h.metrics_addr.unwrap(), "/metrics").await;
    assert!(
        body.starts_with("HTTP/1.0 200") || body.starts_with("HTTP/1.1 200"),
        "{body}"
    );
    for needle in [
        "bevvlm_requests_total{code=\"OK\",method=\"bevvlm.v1.Planner/Plan\"} 1",
        "bevvlm_requests_total{code=\"INVALID_ARGUMENT\",method=\"bevvlm.v1.Planner/Plan\"} 1",
        "bevvlm_request_duration_seconds_bucket{method=\"bevvlm.v1.Planner/Plan\"",
        "bevvlm_stage_duration_seconds_bucket{stage=\"pca\"",
        "bevvlm_stage_duration_seconds_bucket{stage=\"render\"",
        "bevvlm_stage_duration_seconds_bucket{stage=\"plan\"",
        "bevvlm_ready 1",
        "bevvlm_model_info{model_id=\"baseline/lane-follow\",planner=\"lane_follow\"} 1",
    ] {
        assert!(body.contains(needle), "missing {needle}\n{body}");
    }
    h.shutdown().await.unwrap();
}

#[tokio::test]
async fn plan_stream_answers_each_frame_in_order() {
    use tokio_stream::StreamExt;
    let h = start(Arc::new(LaneFollow)).await;
    let mut c = client(&h).await;
    let frames: Vec<_> = (0..3)
        .map(|i| {
            let mut r = straight();
            r.request_id = format!("frame-{i}");
            r
        })
        .collect();
    let mut out = c
        .plan_stream(tokio_stream::iter(frames))
        .await
        .unwrap()
        .into_inner();
    for i in 0..3 {
        let r = out.next().await.unwrap().unwrap();
        assert_eq!(r.request_id, format!("frame-{i}"));
        assert_eq!(r.waypoints.len(), 6);
    }
    assert!(out.next().await.is_none());
    h.shutdown().await.unwrap();
}

/// Each bad request is INVALID_ARGUMENT naming the field, and the server keeps serving.
#[tokio::test]
async fn bad_input_is_invalid_argument_naming_the_field() {
    let h = start(Arc::new(LaneFollow)).await;
    let mut c = client(&h).await;
    type Mutate = Box<dyn Fn(&mut PlanRequest)>;
    let cases: Vec<(&str, Mutate)> = vec![
        (
            "bev.data",
            Box::new(|r| {
                let data = &mut r.bev.as_mut().unwrap().data;
                data.truncate(data.len() - 1);
            }),
        ),
        (
            "bev.data",
            Box::new(|r| {
                // First value -> NaN (f16 0x7e00, little-endian).
                let bev = r.bev.as_mut().unwrap();
                let mut d = bev.data.to_vec();
                d[0] = 0x00;
                d[1] = 0x7e;
                bev.data = d.into();
            }),
        ),
        (
            "bev.data",
            Box::new(|r| {
                // Last value -> +Inf (f16 0x7c00).
                let bev = r.bev.as_mut().unwrap();
                let mut d = bev.data.to_vec();
                let n = d.len();
                d[n - 2] = 0x00;
                d[n - 1] = 0x7c;
                bev.data = d.into();
            }),
        ),
        (
            "bev.shape",
            Box::new(|r| {
                r.bev.as_mut().unwrap().shape.pop();
            }),
        ),
        (
            "bev.shape[1]",
            Box::new(|r| {
                r.bev.as_mut().unwrap().shape[1] = 0;
            }),
        ),
        (
            "bev.shape[2]",
            Box::new(|r| {
                r.bev.as_mut().unwrap().shape[2] = 1_000_000;
            }),
        ),
        (
            "bev.dtype",
            Box::new(|r| {
                r.bev.as_mut().unwrap().dtype = 17;
            }),
        ),
        (
            "bev.dtype",
            Box::new(|r| {
                r.bev.as_mut().unwrap().dtype = 0;
            }),
        ),
        (
            "bev.layout",
            Box::new(|r| {
                r.bev.as_mut().unwrap().layout = 9;
            }),
        ),
        (
            "bev.row_direction",
            Box::new(|r| {
                r.bev.as_mut().unwrap().row_direction = 0;
            }),
        ),
        (
            "bev.col_direction",
            Box::new(|r| {
                let b = r.bev.as_mut().unwrap();
                b.col_direction = b.row_direction;
            }),
        ),
        (
            "bev",
            Box::new(|r| {
                r.bev = None;
            }),
        ),
        (
            "map_elements[0].points",
            Box::new(|r| {
                r.map_elements[0].points.truncate(1);
            }),
        ),
        (
            "map_elements[1].points[0].y",
            Box::new(|r| {
                r.map_elements[1].points[0].y = f64::INFINITY;
            }),
        ),
        (
            "map_elements[0].points[1].x",
            Box::new(|r| {
                r.map_elements[0].points[1].x = f64::NAN;
            }),
        ),
        (
            "map_elements[0].map_class",
            Box::new(|r| {
                r.map_elements[0].map_class = 99;
            }),
        ),
        (
            "map_elements[0].frame",
            Box::new(|r| {
                r.map_elements[0].frame = 0;
            }),
        ),
        (
            "ego_pose.rotation",
            Box::new(|r| {
                r.ego_pose.as_mut().unwrap().rotation.as_mut().unwrap().w *= 2.0;
            }),
        ),
        (
            "ego_pose.rotation",
            Box::new(|r| {
                r.ego_pose.as_mut().unwrap().rotation = Some(proto::Quaternion::default());
            }),
        ),
        (
            "ego_pose",
            Box::new(|r| {
                r.ego_pose = None;
            }),
        ),
        (
            "ego_status.velocity_x",
            Box::new(|r| {
                r.ego_status.as_mut().unwrap().velocity_x = f64::NAN;
            }),
        ),
        (
            "ego_status.yaw_rate",
            Box::new(|r| {
                r.ego_status.as_mut().unwrap().yaw_rate = 1e9;
            }),
        ),
        (
            "map_elements[0].points[0]",
            Box::new(|r| {
                r.map_elements[0].points[0].x = 1e300;
            }),
        ),
        (
            "command",
            Box::new(|r| {
                r.command = 12;
            }),
        ),
    ];
    for (field, mutate) in &cases {
        let mut req = straight();
        mutate(&mut req);
        let err = c.plan(req.clone()).await.expect_err(field);
        assert_eq!(err.code(), Code::InvalidArgument, "{field}: {err:?}");
        assert!(
            err.message().contains(&format!("`{field}`")),
            "message should name `{field}`: {}",
            err.message()
        );
        // Render validates the same way.
        let err = c.render(req).await.expect_err(field);
        assert_eq!(err.code(), Code::InvalidArgument, "render {field}");
        // ... and the server keeps serving.
        c.plan(straight()).await.expect("still serving");
    }
    h.shutdown().await.unwrap();
}

#[tokio::test]
async fn oversize_message_is_resource_exhausted() {
    let h = start(Arc::new(LaneFollow)).await;
    let mut c = client(&h).await;
    // 8 MiB limit in loopback_config; this tensor is 9.6 MB.
    let mut req = straight();
    let bev = req.bev.as_mut().unwrap();
    bev.shape = vec![300, 100, 160];
    bev.data = vec![0; 300 * 100 * 160 * 2].into();
    let err = c.plan(req).await.unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
    c.plan(straight()).await.expect("still serving");
    h.shutdown().await.unwrap();
}

#[tokio::test]
async fn requests_after_shutdown_are_refused() {
    let h = start(Arc::new(LaneFollow)).await;
    let mut c = client(&h).await;
    c.plan(straight()).await.unwrap();
    let addr = h.grpc_addr;
    h.shutdown().await.unwrap();
    // The listener is gone: a new connection fails (UNAVAILABLE for a client).
    let r = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await;
    assert!(r.is_err());
}
