//! The load generator against the real server on loopback: every request is accounted for, an
//! overloaded queue shows up as RESOURCE_EXHAUSTED / DEADLINE_EXCEEDED, and the `/metrics`
//! deltas agree with what the client counted.

mod common;

use std::sync::Arc;
use std::time::Duration;

use bevvlm::loadtest::{self, LevelConfig, LoadMode, SceneConfig, Target};
use bevvlm::planner::baseline::LaneFollow;
use bevvlm::planner::{PlanInput, PlanOutput, Planner, PlannerInfo};
use bevvlm::server::ServerHandle;

/// The lane-follow baseline plus a fixed sleep per planner call, so that a small queue really
/// fills up under load (the baseline alone takes microseconds).
struct SlowLaneFollow {
    per_call: Duration,
}

impl Planner for SlowLaneFollow {
    fn info(&self) -> PlannerInfo {
        LaneFollow.info()
    }
    fn plan(&self, input: &PlanInput<'_>) -> bevvlm::Result<PlanOutput> {
        std::thread::sleep(self.per_call);
        LaneFollow.plan(input)
    }
    fn plan_batch(&self, inputs: &[PlanInput<'_>]) -> Vec<bevvlm::Result<PlanOutput>> {
        std::thread::sleep(self.per_call);
        inputs.iter().map(|i| LaneFollow.plan(i)).collect()
    }
}

async fn start(queue_capacity: usize, max_batch_size: usize, per_call: Duration) -> ServerHandle {
    let mut cfg = common::loopback_config();
    // A small image and grid keep the per-request CPU work (PCA, render) far below the
    // planner's simulated cost, so the queue and not the CPU is what saturates.
    cfg.render.image_size = 112;
    cfg.batching.queue_capacity = queue_capacity;
    cfg.batching.max_batch_size = max_batch_size;
    common::start_ready(cfg, Arc::new(SlowLaneFollow { per_call })).await
}

async fn target(h: &ServerHandle, connections: usize) -> Target {
    let metrics = format!(
        "http://{}/metrics",
        h.metrics_addr.expect("metrics address")
    );
    Target::connect(
        &format!("http://{}", h.grpc_addr),
        connections,
        Some(metrics),
    )
    .await
    .expect("connect")
}

fn scenes() -> Arc<[bevvlm::proto::PlanRequest]> {
    loadtest::generate_scenes(&SceneConfig {
        count: 4,
        channels: 64,
        grid: 32,
        seed: 1,
    })
    .expect("scenes")
}

/// The two tests overload a server each; run them one at a time so that they do not compete
/// for the CPU.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

fn assert_accounted(r: &loadtest::LevelReport) {
    let server_codes: u64 = r.codes.values().sum();
    let transport: u64 = r.transport_errors.values().sum();
    assert!(r.sent > 0, "nothing sent");
    assert_eq!(r.recorded(), r.sent, "one outcome per request sent");
    assert_eq!(
        server_codes + r.client_timeouts() + transport,
        r.sent,
        "ok + each error code + client timeouts + transport errors == sent: {r:?}"
    );
    assert_eq!(r.ok + r.errors, r.sent);
    assert_eq!(r.codes.get("OK").copied().unwrap_or(0), r.ok);
    assert_eq!(r.latency_all.count, r.sent);
    assert_eq!(r.latency_ok.count, r.ok);
    for s in [&r.latency_ok, &r.latency_all] {
        if s.count > 0 {
            let v = [s.min_ms, s.p50_ms, s.p90_ms, s.p99_ms, s.max_ms].map(Option::unwrap);
            assert!(
                v.windows(2).all(|w| w[0] <= w[1]),
                "ordered percentiles {v:?}"
            );
        }
    }
    let by_outcome: u64 = r.latency_by_outcome.values().map(|s| s.count).sum();
    assert_eq!(
        by_outcome, r.sent,
        "per-outcome latencies cover every request"
    );
    let hist: u64 = r.latency_hist_all.iter().map(|b| b.count).sum();
    assert_eq!(hist, r.sent);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closed_loop_over_a_small_queue_counts_every_rejection() {
    let _serial = SERIAL.lock().await;
    let per_call = Duration::from_millis(15);
    let h = start(2, 1, per_call).await;
    let t = target(&h, 2).await;
    let mut level = LevelConfig::new(LoadMode::Closed { concurrency: 16 }, 2.0);
    level.warmup_s = 0.3;
    level.request_limit_s = 10.0;
    level.max_requests = 20_000;
    let r = tokio::time::timeout(
        Duration::from_secs(20),
        loadtest::run_level(&t, &scenes(), &level, 1, None),
    )
    .await
    .expect("level finishes in time")
    .expect("level runs");

    assert_accounted(&r);
    assert!(r.warmup_sent > 0, "a warm-up ran");
    let rejected = r.codes.get("RESOURCE_EXHAUSTED").copied().unwrap_or(0);
    assert!(
        rejected > 0,
        "16 concurrent requests over a queue of 2 must be rejected: {:?}",
        r.codes
    );
    assert!(r.ok > 0, "some requests succeed: {:?}", r.codes);
    assert_eq!(r.client_timeouts(), 0);
    assert_eq!(r.client_limit, 0, "nothing hangs");
    assert!(r.transport_errors.is_empty(), "{:?}", r.transport_errors);
    assert!(r.latency_ok.p50_ms.unwrap() >= per_call.as_secs_f64() * 1e3);
    assert!(r.achieved_all_rps > r.achieved_ok_rps);

    let d = r.server.as_ref().expect("server metrics were read");
    assert_eq!(r.server_error, None);
    assert_eq!(d.plan_requests_total, r.sent as f64, "requests_total delta");
    for (code, n) in &r.codes {
        assert_eq!(d.plan_requests.get(code), Some(&(*n as f64)), "{code}");
    }
    assert_eq!(d.plan_requests.len(), r.codes.len());
    assert_eq!(d.rejected.get("queue_full"), Some(&(rejected as f64)));
    assert_eq!(d.expired, 0.0);
    assert_eq!(d.cancelled, 0.0);
    // max_batch_size = 1: one planner call per OK request, all of size 1.
    assert_eq!(d.batches, r.ok as f64);
    assert_eq!(d.queue_wait_count, r.ok as f64);
    assert_eq!(d.batch_size.len(), 1, "{:?}", d.batch_size);
    assert_eq!(d.batch_size[0].sizes, "1");
    assert_eq!(d.batch_size[0].batches, r.ok as f64);
    assert_eq!(d.batch_size_mean, Some(1.0));
    assert!(d.plan_mean_ms.unwrap() >= per_call.as_secs_f64() * 1e3);
    assert!(d.queue_wait_mean_ms.is_some());
    assert_eq!(d.queue_capacity, Some(2.0));
    assert!(d.queue_depth_max_sampled.unwrap() <= 2.0);
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn open_loop_overload_with_deadlines_answers_every_request() {
    let _serial = SERIAL.lock().await;
    // Capacity: one request per 50 ms (20/s); offered 60/s with a 300 ms budget and a deep
    // queue, so the queue grows and requests miss their deadline.
    let per_call = Duration::from_millis(50);
    let h = start(64, 1, per_call).await;
    let t = target(&h, 1).await;
    let mut level = LevelConfig::new(LoadMode::Open { rate: 60.0 }, 1.5);
    level.warmup_s = 0.2;
    level.timeout_ms = Some(300);
    level.request_limit_s = 5.0;
    level.max_requests = 10_000;
    level.seed = 3;
    let r = tokio::time::timeout(
        Duration::from_secs(20),
        loadtest::run_level(&t, &scenes(), &level, 1, None),
    )
    .await
    .expect("level finishes in time")
    .expect("level runs");

    assert_accounted(&r);
    // Poisson arrivals at 60/s for 1.5 s: 90 expected (sd 9.5).
    assert!((60..=125).contains(&r.sent), "sent {}", r.sent);
    assert_eq!(r.offered_rps, 60.0);
    assert!(r.max_send_lag_ms.is_some());
    // Missed deadlines come back as the server's DEADLINE_EXCEEDED (or, when tonic's own
    // timers win the race, as CANCELLED from the server or a client-side timeout): counted,
    // never lost.
    let missed = ["DEADLINE_EXCEEDED", "CANCELLED"]
        .iter()
        .map(|c| r.codes.get(*c).copied().unwrap_or(0))
        .sum::<u64>()
        + r.client_timeouts();
    assert!(
        missed > 0,
        "3x overload with a 300 ms budget misses deadlines: {:?}",
        r.codes
    );
    assert!(
        r.codes.get("DEADLINE_EXCEEDED").copied().unwrap_or(0) > 0,
        "the server answers DEADLINE_EXCEEDED itself: {:?} client timeouts {}",
        r.codes,
        r.client_timeouts()
    );
    assert!(
        r.ok > 0,
        "{:?} client timeouts {}",
        r.codes,
        r.client_timeouts()
    );
    assert!(r.transport_errors.is_empty(), "{:?}", r.transport_errors);
    // Every answer within the budget plus scheduling slack: nothing hangs.
    assert!(
        r.latency_all.max_ms.unwrap() < 2000.0,
        "{:?}",
        r.latency_all
    );
    assert_eq!(r.client_limit, 0, "nothing hangs");
    let d = r.server.as_ref().expect("server metrics were read");
    // A call the client abandoned may or may not reach the server's counters.
    assert!(d.plan_requests_total <= r.sent as f64);
    assert!(d.plan_requests_total >= (r.sent - r.client_timeouts()) as f64);
    assert!(d.batch_size_mean.unwrap() >= 1.0);
    h.shutdown().await.unwrap();
}
