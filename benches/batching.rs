//! Batching settings through the real server and the real gRPC client path: continuous
//! batching (requests join the running decode batch, `max_batch_size` 8), static batches (8,
//! with and without the eager dispatch) and batching off (1), at closed-loop concurrency 1 and 8, plus an open-loop overload level
//! at 4x the sustainable rate.
//!
//!     cargo bench --bench batching [-- OPTIONS]
//!
//! By default the planner is [`SimulatedVlmCost`]: the real `LaneFollow` baseline behind a
//! **cost model** of a VLM forward pass (a fixed cost per planner call plus a cost per item of
//! the batch, spent sleeping), so that batching has something to amortise on any machine. It is
//! not the model and says nothing about the model's speed; it shows what the queue and batcher do
//! with a VLM-shaped cost. `--model DIR` runs the real Qwen2.5-VL planner instead (as `serve
//! --planner vlm` loads it; `--dtype`, `--device cpu|cuda`), with the model's image size and PCA
//! basis, and the requests' channel count taken from that basis.
//!
//! `--medium-random DIR` writes (once) and serves a random-weight checkpoint of the medium
//! configuration used for the Qwen2.5-VL speed check (text 1024 x 8, vision 512 x 8) with the
//! embedded model's tokenizer and prompt: the alternative to the default model, a size
//! where decoding reads hundreds of MB of weights per step and batching can amortise it.
//!
//! Options (defaults in brackets): `--forward-ms` [200] and `--item-ms` [20] (the cost model),
//! `--level-s` [5] and `--warmup-s` [1] (per closed-loop level), `--overload-s` [4],
//! `--timeout-ms` [2000] (grpc-timeout of the overload requests), `--queue-capacity` [64],
//! `--max-queue-delay-ms` [5], `--grid` [100], `--channels` [64], `--scenes` [16],
//! `--json-out FILE`, `--only continuous,static,...` (a subset of the settings), `--amx` (vision and prefill matmuls in bf16, on AMX tiles or AVX512-BF16, as `serve
//! --cpu-matmul bf16`), `--prefill-chunk-tokens N` [the serve default] (continuous
//! batching's chunked prefill, as `serve --prefill-chunk-tokens`; 0 = a joiner's prompt at
//! once).
//!
//! Printed: per setting and concurrency, throughput (OK/s), p50 and p99 latency of OK
//! responses, mean batch size and the server's mean queue wait and planner-call time (from its
//! `/metrics`); the ratios thr@8 / thr@1 and p99@8 / p50@1; and for the overload level the count
//! of every outcome (OK / RESOURCE_EXHAUSTED / DEADLINE_EXCEEDED / other codes / calls the client
//! cut off at their grpc-timeout / hung calls / transport errors: the last two should be 0) with
//! the p99 latency of each. The client runs in the same process as the server, on the same cores.

#[path = "common/medium_random.rs"]
mod medium_random;
use medium_random::make_medium_random;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use bevvlm::batcher::BatcherConfig;
use bevvlm::loadtest::{self, LevelConfig, LevelReport, LoadMode, SceneConfig, Target, report};
use bevvlm::planner::baseline::LaneFollow;
use bevvlm::planner::{PlanInput, PlanOutput, Planner, PlannerInfo};
use bevvlm::scene::render::RenderConfig;
use bevvlm::server::{self, ServerConfig};

/// A cost model of a VLM planner, **not a model**: every planner call sleeps
/// `per_forward + batch_size * per_item` (a forward pass has a large fixed cost, weights read
/// once per decode step, and a smaller per-sequence cost), then the real [`LaneFollow`]
/// baseline produces the waypoints. Sleeping uses no CPU, so the numbers isolate what queueing
/// and batching do with such a cost.
struct SimulatedVlmCost {
    inner: LaneFollow,
    per_forward: Duration,
    per_item: Duration,
}

impl SimulatedVlmCost {
    fn cost(&self, n: usize) -> Duration {
        self.per_forward + self.per_item * n as u32
    }
}

impl Planner for SimulatedVlmCost {
    fn info(&self) -> PlannerInfo {
        PlannerInfo {
            model_id: format!(
                "simulated-vlm-cost({}ms+{}ms/item)/{}",
                self.per_forward.as_millis(),
                self.per_item.as_millis(),
                LaneFollow::MODEL_ID
            ),
            kind: "simulated_vlm_cost".into(),
            waypoint_format: String::new(),
        }
    }

    fn plan(&self, input: &PlanInput<'_>) -> bevvlm::Result<PlanOutput> {
        std::thread::sleep(self.cost(1));
        self.inner.plan(input)
    }

    fn plan_batch(&self, inputs: &[PlanInput<'_>]) -> Vec<bevvlm::Result<PlanOutput>> {
        std::thread::sleep(self.cost(inputs.len()));
        inputs.iter().map(|i| self.inner.plan(i)).collect()
    }
}

struct Args {
    model: Option<PathBuf>,
    dtype: String,
    device: String,
    forward_ms: u64,
    item_ms: u64,
    level_s: f64,
    warmup_s: f64,
    overload_s: f64,
    timeout_ms: u64,
    queue_capacity: usize,
    max_queue_delay_ms: u64,
    grid: usize,
    channels: usize,
    scenes: usize,
    json_out: Option<PathBuf>,
    /// Settings to run (all when empty).
    only: Vec<String>,
    /// Chunked prefill of the VLM planner's running batch (tokens per step, 0 = off).
    prefill_chunk: usize,
}

fn parse_args() -> anyhow::Result<Args> {
    let mut a = Args {
        model: None,
        dtype: "f32".into(),
        device: "cpu".into(),
        forward_ms: 200,
        item_ms: 20,
        level_s: 5.0,
        warmup_s: 1.0,
        overload_s: 4.0,
        timeout_ms: 2000,
        queue_capacity: 64,
        max_queue_delay_ms: 5,
        grid: 100,
        channels: 64,
        scenes: 16,
        json_out: None,
        only: Vec::new(),
        prefill_chunk: bevvlm::planner::vlm::DEFAULT_PREFILL_CHUNK,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        if flag == "--bench" {
            continue; // passed by `cargo bench`
        }
        let mut val = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--model" => a.model = Some(val()?.into()),
            "--medium-random" => {
                let dir = PathBuf::from(val()?);
                make_medium_random(&dir)?;
                a.model = Some(dir);
            }
            "--dtype" => a.dtype = val()?,
            "--device" => a.device = val()?,
            "--forward-ms" => a.forward_ms = val()?.parse()?,
            "--item-ms" => a.item_ms = val()?.parse()?,
            "--level-s" => a.level_s = val()?.parse()?,
            "--warmup-s" => a.warmup_s = val()?.parse()?,
            "--overload-s" => a.overload_s = val()?.parse()?,
            "--timeout-ms" => a.timeout_ms = val()?.parse()?,
            "--queue-capacity" => a.queue_capacity = val()?.parse()?,
            "--max-queue-delay-ms" => a.max_queue_delay_ms = val()?.parse()?,
            "--amx" => bevvlm::kernels::amx::set_enabled(true).map_err(anyhow::Error::msg)?,
            "--grid" => a.grid = val()?.parse()?,
            "--channels" => a.channels = val()?.parse()?,
            "--scenes" => a.scenes = val()?.parse()?,
            "--json-out" => a.json_out = Some(val()?.into()),
            "--only" => a.only = val()?.split(',').map(|s| s.trim().to_string()).collect(),
            "--prefill-chunk-tokens" => a.prefill_chunk = val()?.parse()?,
            other => {
                anyhow::bail!("unknown option {other} (see the header of benches/batching.rs)")
            }
        }
    }
    Ok(a)
}

/// The planner under test, with the render settings and PCA basis it needs.
fn planner(a: &Args) -> anyhow::Result<(Arc<dyn Planner>, RenderConfig, Option<PathBuf>)> {
    match &a.model {
        None => Ok((
            Arc::new(SimulatedVlmCost {
                inner: LaneFollow,
                per_forward: Duration::from_millis(a.forward_ms),
                per_item: Duration::from_millis(a.item_ms),
            }),
            RenderConfig::default(),
            None,
        )),
        Some(dir) => {
            let dtype = bevvlm::runtime::parse_dtype(&a.dtype)?;
            let device = bevvlm::runtime::parse_device(&a.device)?;
            let mut vlm = bevvlm::planner::vlm::VlmPlanner::load(dir, dtype, &device)
                .with_context(|| format!("loading {}", dir.display()))?;
            vlm.set_prefill_chunk(a.prefill_chunk);
            let render = vlm.render_config();
            let basis = vlm.pca_basis_path();
            Ok((Arc::new(vlm), render, basis))
        }
    }
}

struct Setting {
    name: &'static str,
    max_batch_size: usize,
    c1: LevelReport,
    c8: LevelReport,
    overload: LevelReport,
}

fn ms(v: Option<f64>) -> String {
    report::fmt_ms(v)
}

fn ratio(a: f64, b: Option<f64>) -> String {
    match b {
        Some(b) if b > 0.0 && a.is_finite() => format!("{:.2}x", a / b),
        _ => "-".into(),
    }
}

fn main() -> anyhow::Result<()> {
    let a = parse_args()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(run(a))
}

async fn run(a: Args) -> anyhow::Result<()> {
    let (planner, render, basis) = planner(&a)?;
    let channels = match &basis {
        Some(p) => bevvlm::scene::pca::PcaBasis::load(p)?.channels(),
        None => a.channels,
    };
    let scenes = loadtest::generate_scenes(&SceneConfig {
        count: a.scenes,
        channels,
        grid: a.grid,
        seed: 0,
    })?;
    let env = loadtest::Environment::detect();
    let info = planner.info();
    println!("batching bench: planner {} ({})", info.model_id, info.kind);
    if a.model.is_none() {
        println!(
            "  SimulatedVlmCost is a cost model, not the model: each planner call sleeps {} ms + {} ms per item, LaneFollow gives the waypoints",
            a.forward_ms, a.item_ms
        );
    }
    println!(
        "  requests {g}x{g}x{channels} f16 ({} distinct), image {} px, queue capacity {}, max_queue_delay {} ms",
        a.scenes,
        render.image_size,
        a.queue_capacity,
        a.max_queue_delay_ms,
        g = a.grid,
    );
    if a.model.is_some() {
        println!(
            "  continuous batching prefill chunk {} tokens per step (0 = whole prompt at join)",
            a.prefill_chunk
        );
    }
    println!(
        "  closed loop {} s per level after {} s warm-up; client and server in one process; nproc {}; commit {}",
        report::fmt_num(a.level_s),
        report::fmt_num(a.warmup_s),
        env.nproc,
        env.git_commit.as_deref().unwrap_or("unknown"),
    );

    let mut settings = Vec::new();
    // "continuous": requests join the running decode batch between steps (the default where
    // the planner decodes step by step; the simulated cost model only has whole batches, so
    // there it is the static batcher). "static": Triton-style batches that run to the end
    // with the eager dispatch. "always-wait": static without the eager dispatch (a partial
    // batch waits the queue delay even when nothing else is coming), an older default.
    for (name, max_batch_size, eager, continuous) in [
        ("continuous", 8, true, true),
        ("static", 8, true, false),
        ("always-wait", 8, false, false),
        ("batching off", 1, true, false),
    ] {
        if !a.only.is_empty() && !a.only.iter().any(|o| o == name) {
            continue;
        }
        let cfg = ServerConfig {
            grpc_addr: ([127, 0, 0, 1], 0).into(),
            metrics_addr: Some(([127, 0, 0, 1], 0).into()),
            render,
            pca_basis: basis.clone(),
            warmup_channels: channels,
            batching: BatcherConfig {
                max_batch_size,
                max_queue_delay: Duration::from_millis(a.max_queue_delay_ms),
                queue_capacity: a.queue_capacity,
                eager,
                continuous,
                ..Default::default()
            },
            ..Default::default()
        };
        let h = server::start(cfg, planner.clone()).await?;
        tokio::time::timeout(Duration::from_secs(600), h.wait_ready())
            .await
            .context("server warm-up took over 10 minutes")??;
        let metrics = h.metrics_addr.map(|m| format!("http://{m}/metrics"));
        let target = Target::connect(&format!("http://{}", h.grpc_addr), 1, metrics).await?;

        let closed = |c: usize| {
            let mut l = LevelConfig::new(LoadMode::Closed { concurrency: c }, a.level_s);
            l.warmup_s = a.warmup_s;
            l.request_limit_s = 120.0;
            l.max_requests = 100_000;
            l
        };
        eprintln!("[{name}] c=1 ...");
        let c1 = loadtest::run_level(&target, &scenes, &closed(1), 1, None).await?;
        eprintln!("[{name}] c=8 ...");
        let c8 = loadtest::run_level(&target, &scenes, &closed(8), 2, None).await?;

        // Open-loop overload at 4x what this setting sustained at c=8.
        let sustainable = c8.achieved_ok_rps.max(c1.achieved_ok_rps).max(0.1);
        let mut ol = LevelConfig::new(
            LoadMode::Open {
                rate: 4.0 * sustainable,
            },
            a.overload_s,
        );
        ol.timeout_ms = Some(a.timeout_ms);
        ol.request_limit_s = a.timeout_ms as f64 / 1e3 + 10.0;
        ol.max_requests = 100_000;
        ol.seed = 42;
        eprintln!("[{name}] overload r={:.1}/s ...", 4.0 * sustainable);
        let overload = loadtest::run_level(&target, &scenes, &ol, 3, None).await?;
        h.shutdown().await?;
        settings.push(Setting {
            name,
            max_batch_size,
            c1,
            c8,
            overload,
        });
    }

    println!();
    println!(
        "{:<13} {:>4} {:>8} {:>8} {:>8} {:>8} {:>9} {:>9} {:>9}",
        "setting", "conc", "OK/s", "p50 ms", "p99 ms", "samples", "mean bs", "queue ms", "plan ms"
    );
    for s in &settings {
        for (c, l) in [(1, &s.c1), (8, &s.c8)] {
            let d = l.server.as_ref();
            println!(
                "{:<13} {:>4} {:>8.2} {:>8} {:>8} {:>8} {:>9} {:>9} {:>9}",
                s.name,
                c,
                l.achieved_ok_rps,
                ms(l.latency_ok.p50_ms),
                ms(l.latency_ok.p99_ms),
                l.ok,
                d.and_then(|d| d.batch_size_mean)
                    .map_or("-".into(), |m| format!("{m:.2}")),
                ms(d.and_then(|d| d.queue_wait_mean_ms)),
                ms(d.and_then(|d| d.plan_mean_ms)),
            );
        }
    }
    println!();
    println!(
        "{:<13} {:>14} {:>14}   (max_batch_size)",
        "ratios", "thr@8 / thr@1", "p99@8 / p50@1"
    );
    for s in &settings {
        println!(
            "{:<13} {:>14} {:>14}   ({})",
            s.name,
            ratio(s.c8.achieved_ok_rps, Some(s.c1.achieved_ok_rps)),
            ratio(
                s.c8.latency_ok.p99_ms.unwrap_or(f64::NAN),
                s.c1.latency_ok.p50_ms
            ),
            s.max_batch_size,
        );
    }
    let c1_p50 = |name: &str| {
        settings
            .iter()
            .find(|s| s.name == name)
            .and_then(|s| s.c1.latency_ok.p50_ms)
    };
    if let (Some(cont), Some(stat), Some(wait), Some(off)) = (
        c1_p50("continuous"),
        c1_p50("static"),
        c1_p50("always-wait"),
        c1_p50("batching off"),
    ) {
        println!(
            "c=1 p50 vs batching off: continuous {:.2}x, static {:.2}x, always-wait {:.2}x (a \
             lone request's cost of batching)",
            cont / off,
            stat / off,
            wait / off
        );
    }

    println!();
    println!(
        "overload: open loop (Poisson) at 4x the rate sustained at c=8, {} s, grpc-timeout {} ms, queue capacity {}",
        report::fmt_num(a.overload_s),
        a.timeout_ms,
        a.queue_capacity
    );
    println!(
        "{:<13} {:>7} {:>5} {:>5} {:>5} {:>5} {:>5} {:>6} {:>4} {:>5} {:>8} {:>8} {:>8} {:>8} {:>8}  server",
        "setting",
        "rate/s",
        "sent",
        "OK",
        "RE",
        "DE",
        "other",
        "cli-dl",
        "hung",
        "trans",
        "p99 OK",
        "p99 RE",
        "p99 DE",
        "p99 cdl",
        "max all",
    );
    for s in &settings {
        let o = &s.overload;
        let code = |c: &str| o.codes.get(c).copied().unwrap_or(0);
        let main = ["OK", "RESOURCE_EXHAUSTED", "DEADLINE_EXCEEDED"];
        let other: u64 = o
            .codes
            .iter()
            .filter(|(k, _)| !main.contains(&k.as_str()))
            .map(|(_, v)| v)
            .sum();
        let transport = o.transport_errors.values().sum::<u64>();
        let p99 = |c: &str| ms(o.latency_by_outcome.get(c).and_then(|s| s.p99_ms));
        let server = o.server.as_ref().map_or("-".to_string(), |d| {
            let mut parts: Vec<String> = d
                .rejected
                .iter()
                .map(|(k, v)| format!("rejected[{k}]={}", report::fmt_num(*v)))
                .collect();
            parts.push(format!("expired={}", report::fmt_num(d.expired)));
            parts.push(format!("cancelled={}", report::fmt_num(d.cancelled)));
            for (reason, n) in &d.withdrawn {
                parts.push(format!("withdrawn[{reason}]={}", report::fmt_num(*n)));
            }
            for (code, ms) in &d.refusal_p99_ms {
                parts.push(format!("server-p99[{code}]={ms:.2}ms"));
            }
            parts.join(" ")
        });
        println!(
            "{:<13} {:>7.1} {:>5} {:>5} {:>5} {:>5} {:>5} {:>6} {:>4} {:>5} {:>8} {:>8} {:>8} {:>8} {:>8}  {}",
            s.name,
            o.offered_rps,
            o.sent,
            code("OK"),
            code("RESOURCE_EXHAUSTED"),
            code("DEADLINE_EXCEEDED"),
            other,
            o.client_deadline,
            o.client_limit,
            transport,
            p99("OK"),
            p99("RESOURCE_EXHAUSTED"),
            p99("DEADLINE_EXCEEDED"),
            p99("client_deadline"),
            ms(o.latency_all.max_ms),
            server,
        );
        let answered: u64 = o.codes.values().sum();
        let accounted = answered + o.client_deadline + o.client_limit + transport;
        println!(
            "{:<13} all {} accounted for: {}; hung: {}; answered by the server: {} ({} cut off by the client at their deadline)",
            "",
            o.sent,
            if accounted == o.sent { "yes" } else { "NO" },
            o.client_limit,
            answered,
            o.client_deadline,
        );
    }
    println!(
        "  RE = RESOURCE_EXHAUSTED, DE = DEADLINE_EXCEEDED (from the server); cli-dl = the grpc-timeout passed on the client first"
    );
    println!(
        "  (tonic enforces it client-side: CANCELLED \"Timeout expired\"); hung = no answer within timeout + 10 s; trans = transport errors."
    );
    println!(
        "  Latencies are from the scheduled send time (open loop), so they include any client lag; p99 of few samples is the max."
    );

    if let Some(p) = &a.json_out {
        let levels: BTreeMap<String, Vec<&LevelReport>> = settings
            .iter()
            .map(|s| (s.name.to_string(), vec![&s.c1, &s.c8, &s.overload]))
            .collect();
        let json = serde_json::json!({
            "environment": env,
            "planner": {"model_id": info.model_id, "kind": info.kind},
            "cost_model": a.model.is_none().then(|| serde_json::json!({
                "per_forward_ms": a.forward_ms, "per_item_ms": a.item_ms})),
            "levels": levels,
        });
        std::fs::write(p, serde_json::to_string_pretty(&json)? + "\n")?;
        println!("wrote {}", p.display());
    }
    Ok(())
}
