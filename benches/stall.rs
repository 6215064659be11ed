//! Stalled uploads against the real binary: does a well-behaved client keep its service while
//! an attacker holds hundreds of Plan streams whose bodies never arrive?
//!
//! ```sh
//! cargo bench --bench stall                      # 500 stalled streams over 20 connections
//! cargo bench --bench stall -- --stalled 500 --connections 20 --phase-s 12 --rounds 2 \
//!     [--planner vlm] [--grid 100 --channels 64]
//! ```
//!
//! One server (`bevvlm serve`, default upload policy: 10 s upload timeout, 32 bodies per
//! connection), one well-behaved client on its own connection sending Plan calls back to back
//! (100 x 100 x 64 f16 frames, 1.3 MB). Phases alternate in rounds: **idle** (the client alone)
//! and **stalled** (an attacker keeps `--stalled` streams open over `--connections`
//! connections, each announcing a 1 MiB message, sending 100 bytes of it and never ending;
//! a stream that gets answered is re-opened after `--reopen-ms`). Each phase lasts `--phase-s`
//! seconds, longer than the upload timeout, so stalled streams time out and come back within
//! it. Prints per phase the client's OK count and latency percentiles, and the attacker's
//! outcomes by status; then the ratio of the stalled p99 to the idle p99 (medians over rounds).
//! Checks (exit 1 when one fails): every client call OK, stalled p99 < 2x idle p99.

#[path = "../tests/common/mod.rs"]
mod common;

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use bevvlm::proto::planner_client::PlannerClient;
use common::{ServerProcess, http_get, metric, raw};
use tokio::sync::Mutex;

struct Opts {
    stalled: usize,
    connections: usize,
    phase_s: f64,
    rounds: usize,
    reopen_ms: u64,
    planner: String,
    grid: usize,
    channels: usize,
}

fn opts() -> Opts {
    let mut o = Opts {
        stalled: 500,
        connections: 20,
        phase_s: 12.0,
        rounds: 2,
        reopen_ms: 1000,
        planner: "lane-follow".into(),
        grid: 100,
        channels: 64,
    };
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut val = || args.next().unwrap_or_else(|| panic!("{a} needs a value"));
        match a.as_str() {
            "--stalled" => o.stalled = val().parse().unwrap(),
            "--connections" => o.connections = val().parse().unwrap(),
            "--phase-s" => o.phase_s = val().parse().unwrap(),
            "--rounds" => o.rounds = val().parse().unwrap(),
            "--reopen-ms" => o.reopen_ms = val().parse().unwrap(),
            "--planner" => o.planner = val(),
            "--grid" => o.grid = val().parse().unwrap(),
            "--channels" => o.channels = val().parse().unwrap(),
            "--bench" => {}
            other => panic!("unknown option {other}"),
        }
    }
    o
}

fn pct(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((q * (sorted.len() - 1) as f64).round() as usize).min(sorted.len() - 1);
    sorted[i]
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    pct(&v, 0.5)
}

struct Phase {
    ok: usize,
    calls: usize,
    lat_ms: Vec<f64>,
    errors: BTreeMap<String, usize>,
}

/// The well-behaved client: Plan calls back to back for `secs`.
async fn client_phase(
    c: &mut PlannerClient<tonic::transport::Channel>,
    req: &bevvlm::proto::PlanRequest,
    secs: f64,
) -> Phase {
    let mut p = Phase {
        ok: 0,
        calls: 0,
        lat_ms: Vec::new(),
        errors: BTreeMap::new(),
    };
    let end = Instant::now() + Duration::from_secs_f64(secs);
    while Instant::now() < end {
        let t = Instant::now();
        let mut r = tonic::Request::new(req.clone());
        r.set_timeout(Duration::from_secs(30));
        let res = c.plan(r).await;
        p.calls += 1;
        match res {
            Ok(_) => {
                p.ok += 1;
                p.lat_ms.push(t.elapsed().as_secs_f64() * 1e3);
            }
            Err(s) => {
                *p.errors
                    .entry(format!("{:?}: {}", s.code(), s.message()))
                    .or_default() += 1
            }
        }
    }
    p.lat_ms.sort_by(f64::total_cmp);
    p
}

/// The attacker: `per_conn` stalled streams on one connection, each re-opened after
/// `reopen` once answered, until `stop`.
async fn attacker(
    addr: std::net::SocketAddr,
    per_conn: usize,
    reopen: Duration,
    stop: Arc<AtomicBool>,
    outcomes: Arc<Mutex<BTreeMap<String, usize>>>,
) {
    let conn = Arc::new(Mutex::new(raw::connect(addr).await));
    let mut tasks = Vec::new();
    for _ in 0..per_conn {
        let (conn, stop, outcomes) = (conn.clone(), stop.clone(), outcomes.clone());
        tasks.push(tokio::spawn(async move {
            while !stop.load(Ordering::Acquire) {
                let mut call = conn.lock().await.open("/bevvlm.v1.Planner/Plan", &[]).await;
                call.send_partial(&raw::stalled_prefix());
                // Keep the stream (and its body) open until answered or told to stop.
                let fin = call.finish();
                tokio::pin!(fin);
                let o = loop {
                    tokio::select! {
                        o = &mut fin => break Some(o),
                        _ = tokio::time::sleep(Duration::from_millis(50)) => {
                            if stop.load(Ordering::Acquire) { break None; }
                        }
                    }
                };
                let Some(o) = o else { break };
                let first = o.message.split(':').next().unwrap_or("").to_string();
                *outcomes
                    .lock()
                    .await
                    .entry(format!("{} {first}", o.code))
                    .or_default() += 1;
                tokio::time::sleep(reopen).await;
            }
        }));
    }
    for t in tasks {
        let _ = t.await;
    }
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let o = opts();
    let mut srv = ServerProcess::spawn(&["--planner", &o.planner], "warn,bevvlm=info");
    srv.wait_serving().await;
    let ch = tonic::transport::Endpoint::from_shared(format!("http://{}", srv.grpc))
        .unwrap()
        .initial_stream_window_size(8 << 20)
        .initial_connection_window_size(32 << 20)
        .tcp_nodelay(true)
        .connect()
        .await
        .unwrap();
    let mut c = PlannerClient::new(ch).max_encoding_message_size(64 << 20);
    let req = common::synth_request(3, o.grid, o.channels);
    // Warm-up.
    client_phase(&mut c, &req, 2.0).await;

    println!(
        "stall bench: planner {}, frame {}x{}x{} f16, {} stalled streams over {} connections, \
         phases of {} s, {} rounds",
        o.planner, o.grid, o.grid, o.channels, o.stalled, o.connections, o.phase_s, o.rounds
    );
    let mut idle_p99 = Vec::new();
    let mut stalled_p99 = Vec::new();
    let mut failed = false;
    for round in 0..o.rounds {
        for stalled in [false, true] {
            let stop = Arc::new(AtomicBool::new(false));
            let outcomes = Arc::new(Mutex::new(BTreeMap::new()));
            let mut attackers = Vec::new();
            let m0 = http_get(srv.metrics, "/metrics").await;
            if stalled {
                let per = o.stalled.div_ceil(o.connections);
                let mut left = o.stalled;
                for _ in 0..o.connections {
                    let n = per.min(left);
                    left -= n;
                    attackers.push(tokio::spawn(attacker(
                        srv.grpc,
                        n,
                        Duration::from_millis(o.reopen_ms),
                        stop.clone(),
                        outcomes.clone(),
                    )));
                }
                // Let every stream open before measuring.
                tokio::time::sleep(Duration::from_millis(500)).await;
            }
            let m_open = http_get(srv.metrics, "/metrics").await;
            let p = client_phase(&mut c, &req, o.phase_s).await;
            stop.store(true, Ordering::Release);
            for a in attackers {
                let _ = a.await;
            }
            let m1 = http_get(srv.metrics, "/metrics").await;
            let d = |name: &str| metric(&m1, name) - metric(&m0, name);
            let (p50, p99, max) = (
                pct(&p.lat_ms, 0.5),
                pct(&p.lat_ms, 0.99),
                pct(&p.lat_ms, 1.0),
            );
            println!(
                "round {round} {:<7}: client {}/{} OK, p50 {p50:.1} ms, p99 {p99:.1} ms, max {max:.1} ms{}",
                if stalled { "stalled" } else { "idle" },
                p.ok,
                p.calls,
                if p.errors.is_empty() {
                    String::new()
                } else {
                    format!(", errors {:?}", p.errors)
                },
            );
            if stalled {
                println!(
                    "  attacker outcomes {:?}; uploads in progress while measuring {}; server: \
                     upload timeouts +{}, refused per connection +{}",
                    outcomes.lock().await,
                    metric(&m_open, "bevvlm_uploads_in_progress"),
                    d("bevvlm_upload_timeouts_total"),
                    d("bevvlm_rejected_total{reason=\"connection_uploads\"}"),
                );
                stalled_p99.push(p99);
            } else {
                idle_p99.push(p99);
            }
            if p.ok != p.calls || p.calls == 0 {
                failed = true;
            }
        }
    }
    let (i, s) = (median(idle_p99), median(stalled_p99));
    let ratio = s / i;
    println!(
        "p99 stalled / idle (medians over rounds): {s:.1} / {i:.1} ms = {ratio:.2}x (target < 2x); \
         every client call OK: {}",
        !failed
    );
    let health = srv.child.try_wait().unwrap().is_none();
    if failed || ratio >= 2.0 || !health {
        println!("FAIL");
        std::process::exit(1);
    }
    println!("PASS");
}
