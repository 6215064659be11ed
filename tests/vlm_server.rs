//! The server with a real Qwen2.5-VL planner (a tiny random-weight checkpoint written by
//! `transformers`, see tools/qwen/make_fixtures.py): every answer is six waypoints, the
//! generated text always parses (grammar-constrained decoding), and a kinematically impossible
//! output falls back to the baseline with the reason.

mod common;

use std::path::Path;
use std::sync::Arc;

use bevvlm::planner::Planner;
use bevvlm::planner::vlm::VlmPlanner;
use bevvlm::planner::vlm::format::parse_waypoints;
use bevvlm::proto::planner_client::PlannerClient;

fn fixture() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/qwen/tied")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn vlm_planner_serves_grammar_valid_plans() {
    let planner = VlmPlanner::load(
        &fixture(),
        candle_core::DType::F32,
        &candle_core::Device::Cpu,
    )
    .expect("fixture loads");
    assert_eq!(planner.info().kind, "qwen2_5_vl");
    let mut cfg = common::loopback_config();
    cfg.render.image_size = planner.config().image_size;
    let h = common::start_ready(cfg, Arc::new(planner)).await;
    let mut c = PlannerClient::connect(format!("http://{}", h.grpc_addr))
        .await
        .unwrap()
        .max_encoding_message_size(64 << 20);
    let synth = bevvlm::synth::SynthConfig {
        grid: 100,
        cell_m: 1.0,
        ..Default::default()
    };
    for (i, kind) in bevvlm::synth::ScenarioKind::ALL.iter().take(3).enumerate() {
        let req = bevvlm::synth::generate(*kind, i as u64, &synth)
            .request
            .unwrap();
        let r = c.plan(req).await.expect("plan").into_inner();
        assert_eq!(r.waypoints.len(), 6);
        assert_eq!(r.model_id, "qwen2.5-vl");
        let parsed = parse_waypoints(&r.generated_text)
            .unwrap_or_else(|e| panic!("grammar let through {:?}: {e}", r.generated_text));
        if r.fallback {
            assert!(
                r.fallback_reason.starts_with("kinematics"),
                "{}",
                r.fallback_reason
            );
        } else {
            for (w, p) in r.waypoints.iter().zip(parsed.iter()) {
                assert!((w.x - p.x).abs() < 1e-9 && (w.y - p.y).abs() < 1e-9);
            }
        }
        let t = r.timings.unwrap();
        assert!(t.vision_ms > 0.0 && t.prefill_ms > 0.0, "{t:?}");
    }
    // Decode metrics: jump-forward makes fewer decoder forwards than tokens (the grammar
    // forces the punctuation), and every plan has a time to first token.
    let m = common::http_get(h.metrics_addr.unwrap(), "/metrics").await;
    let tokens = common::metric(&m, "bevvlm_generated_tokens_total");
    let steps = common::metric(&m, "bevvlm_decode_steps_total");
    assert!(
        steps > 0.0 && steps < tokens - 3.0,
        "{steps} steps for {tokens} tokens"
    );
    // The three plans (the warm-up is not a request).
    assert_eq!(
        common::metric(&m, "bevvlm_time_to_first_token_seconds_count"),
        3.0
    );
    h.shutdown().await.unwrap();
}

/// Continuous batching through the real server: concurrent requests share the running decode
/// batch (more than one live sequence per step) and each gets exactly the plan it gets alone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_requests_share_the_running_batch_and_plan_as_alone() {
    let planner = VlmPlanner::load(
        &fixture(),
        candle_core::DType::F32,
        &candle_core::Device::Cpu,
    )
    .expect("fixture loads");
    let mut cfg = common::loopback_config();
    cfg.render.image_size = planner.config().image_size;
    assert!(
        cfg.batching.continuous,
        "continuous batching is the default"
    );
    let h = common::start_ready(cfg, Arc::new(planner)).await;
    let connect = || async {
        PlannerClient::connect(format!("http://{}", h.grpc_addr))
            .await
            .unwrap()
            .max_encoding_message_size(64 << 20)
    };
    let synth = bevvlm::synth::SynthConfig {
        grid: 100,
        cell_m: 1.0,
        ..Default::default()
    };
    let requests: Vec<_> = (0..6u64)
        .map(|i| {
            let kind = bevvlm::synth::ScenarioKind::ALL[i as usize % 3];
            bevvlm::synth::generate(kind, 40 + i, &synth)
                .request
                .unwrap()
        })
        .collect();
    let mut alone = Vec::new();
    let mut c = connect().await;
    for r in &requests {
        alone.push(c.plan(r.clone()).await.expect("plan").into_inner());
    }
    let before = common::http_get(h.metrics_addr.unwrap(), "/metrics").await;
    let mut tasks = Vec::new();
    for (i, r) in requests.iter().enumerate() {
        let mut c = connect().await;
        let r = r.clone();
        tasks.push(tokio::spawn(async move {
            // Staggered: later ones join a batch that is already decoding.
            tokio::time::sleep(std::time::Duration::from_millis(3 * i as u64)).await;
            c.plan(r).await.expect("plan").into_inner()
        }));
    }
    for (i, t) in tasks.into_iter().enumerate() {
        let r = t.await.unwrap();
        assert_eq!(r.generated_text, alone[i].generated_text, "request {i}");
        assert_eq!(r.waypoints, alone[i].waypoints, "request {i}");
    }
    let after = common::http_get(h.metrics_addr.unwrap(), "/metrics").await;
    let steps = common::metric(&after, "bevvlm_batch_size_count")
        - common::metric(&before, "bevvlm_batch_size_count");
    let rows = common::metric(&after, "bevvlm_batch_size_sum")
        - common::metric(&before, "bevvlm_batch_size_sum");
    assert!(
        rows / steps > 1.2,
        "{rows} sequence-steps in {steps} steps: the requests did not share the batch"
    );
    assert_eq!(common::metric(&after, "bevvlm_live_sequences"), 0.0);
    h.shutdown().await.unwrap();
}
