//! Overload and soak checks against the real binary (`bevvlm serve --planner lane-follow`) on
//! loopback ports. A plain binary (no criterion): it prints its numbers and exits non-zero when a
//! check fails.
//!
//! ```sh
//! cargo bench --bench soak                              # overload, then soak
//! cargo bench --bench soak -- overload --duration-s 20 --factor 4
//! cargo bench --bench soak -- soak --requests 10000 [--warmup 1000]
//! ```
//!
//! **overload**: a server with a small queue (`--queue-capacity 2 --max-batch-size 1`); the
//! sustainable rate R is measured closed-loop (4 in flight), then requests arrive open-loop
//! (Poisson) at `factor x R` for `duration` seconds, each with a deadline (grpc-timeout,
//! `--deadline-ms`) and a client-side hang bound. Checks: every call is answered OK,
//! RESOURCE_EXHAUSTED or DEADLINE_EXCEEDED (none hangs, none lost, no other code), and health
//! is still SERVING afterwards (and a Plan succeeds). Prints counts by code, OK and rejection
//! latency percentiles, and the server's own rejection counters from `/metrics`.
//!
//! **soak**: `requests` mixed calls (valid; bad dtype; a NaN; short data; a non-unit quaternion;
//! over `--max-message-bytes`) from 4 concurrent clients on 2 connections. Checks: each kind
//! gets its expected code (OK / INVALID_ARGUMENT / RESOURCE_EXHAUSTED), none hangs, and the
//! server's VmRSS, read while idle at the end, is within 10 % of its idle VmRSS after warm-up
//! (the first 10 %; the load pauses there for the reading). It runs twice, on fresh servers:
//! first with glibc's default malloc settings (`BEVVLM_MALLOC_TUNE=off`, the baseline: RSS
//! creeps as the dynamic mmap threshold moves request buffers into fragmenting heap arenas),
//! then with the server's own settings (`src/server/memory.rs`), which is what is checked.
//! `--tuned-only` skips the baseline.
//!
//! Overload options: `--grid N --channels N` (frame size), `--planner NAME` (the server's
//! planner, e.g. `vlm` for the embedded model), `--pin` (server on CPU 0, this client on CPU 1,
//! so the client's own work does not queue behind the server's).
//!
//! Requests are 100 x 100 x 64 f16 synthetic frames (1.3 MB) so that the soak finishes in a few
//! minutes on 2 cores; `overload --grid N --channels N` changes the overload's frames (small
//! ones separate the server's refusal time from the client's own encode and upload time).

use std::collections::BTreeMap;
use std::net::TcpListener;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use bevvlm::proto::planner_client::PlannerClient;
use bevvlm::proto::{self, PlanRequest};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::Mutex;
use tonic::Code;
use tonic::transport::{Channel, Endpoint};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

// ---- options ---------------------------------------------------------------------------------

#[derive(Debug, Clone)]
struct Opts {
    overload: bool,
    soak: bool,
    duration_s: f64,
    factor: f64,
    deadline_ms: u64,
    queue_capacity: usize,
    requests: usize,
    /// Soak requests before the "after warm-up" RSS reading (default: 10 % of `requests`).
    warmup: Option<usize>,
    concurrency: usize,
    seed: u64,
    /// Skip the glibc-default baseline soak.
    tuned_only: bool,
    /// Overload frames: BEV grid side and channel count.
    grid: usize,
    channels: usize,
    /// Overload with the server pinned to CPU 0 and this client to CPU 1.
    pin: bool,
    /// Planner of the overload's server (`serve --planner`; default lane-follow).
    planner: String,
}

fn parse_opts() -> Opts {
    let mut o = Opts {
        overload: false,
        soak: false,
        duration_s: 20.0,
        factor: 4.0,
        deadline_ms: 1000,
        queue_capacity: 2,
        requests: 10_000,
        warmup: None,
        concurrency: 4,
        seed: 1,
        tuned_only: false,
        grid: 100,
        channels: 64,
        pin: false,
        planner: "lane-follow".into(),
    };
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut num = |name: &str| -> f64 {
            args.next()
                .and_then(|v| v.parse().ok())
                .unwrap_or_else(|| panic!("{name} needs a number"))
        };
        match a.as_str() {
            "overload" => o.overload = true,
            "soak" => o.soak = true,
            "--duration-s" => o.duration_s = num(&a),
            "--factor" => o.factor = num(&a),
            "--deadline-ms" => o.deadline_ms = num(&a) as u64,
            "--queue-capacity" => o.queue_capacity = num(&a) as usize,
            "--requests" => o.requests = num(&a) as usize,
            "--warmup" => o.warmup = Some(num(&a) as usize),
            "--concurrency" => o.concurrency = (num(&a) as usize).max(1),
            "--seed" => o.seed = num(&a) as u64,
            "--tuned-only" => o.tuned_only = true,
            "--pin" => o.pin = true,
            "--planner" => o.planner = args.next().expect("--planner NAME"),
            "--grid" => o.grid = (num(&a) as usize).max(8),
            "--channels" => o.channels = (num(&a) as usize).max(1),
            // cargo bench passes --bench; libtest-style filters are ignored.
            "--bench" => {}
            other if other.starts_with('-') => panic!("unknown option {other}"),
            _ => {}
        }
    }
    if !o.overload && !o.soak {
        o.overload = true;
        o.soak = true;
    }
    o
}

// ---- the server ------------------------------------------------------------------------------

/// Pins thread `tid` (0 = the calling thread, and the threads it creates later) to one CPU.
fn pin_to_tid(tid: libc::pid_t, cpu: usize) -> std::io::Result<()> {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET writes inside it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        if libc::sched_setaffinity(tid, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

/// Pins every thread of this process (the client's runtime) to one CPU.
fn pin_process_to(cpu: usize) -> std::io::Result<()> {
    for t in std::fs::read_dir("/proc/self/task")? {
        let tid: libc::pid_t = t?.file_name().to_string_lossy().parse().unwrap_or(0);
        pin_to_tid(tid, cpu)?;
    }
    Ok(())
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The `bevvlm serve` child; killed on drop if still running.
struct Server {
    child: Child,
    grpc_port: u16,
    metrics_port: u16,
    log: std::path::PathBuf,
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

impl Server {
    fn spawn_env(extra: &[&str], env: &[(&str, &str)]) -> Server {
        Self::spawn_on(extra, env, None)
    }

    /// `cpu`: pin the server (all its threads) to that CPU.
    fn spawn_on(extra: &[&str], env: &[(&str, &str)], cpu: Option<usize>) -> Server {
        let grpc_port = free_port();
        let metrics_port = free_port();
        let log = std::env::temp_dir().join(format!(
            "bevvlm-soak-{}-{grpc_port}.log",
            std::process::id()
        ));
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_bevvlm"));
        if let Some(c) = cpu {
            use std::os::unix::process::CommandExt;
            // SAFETY: only async-signal-safe calls between fork and exec (sched_setaffinity).
            unsafe {
                cmd.pre_exec(move || pin_to_tid(0, c));
            }
        }
        let child = cmd
            .args(["serve", "--drain-timeout-s", "10"])
            .args(if extra.contains(&"--planner") {
                &[][..]
            } else {
                &["--planner", "lane-follow"][..]
            })
            .arg("--grpc-addr")
            .arg(format!("127.0.0.1:{grpc_port}"))
            .arg("--metrics-addr")
            .arg(format!("127.0.0.1:{metrics_port}"))
            .args(extra)
            .envs(env.iter().copied())
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .expect("spawn bevvlm serve");
        Server {
            child,
            grpc_port,
            metrics_port,
            log,
        }
    }

    fn endpoint(&self) -> Endpoint {
        Endpoint::from_shared(format!("http://127.0.0.1:{}", self.grpc_port))
            .unwrap()
            .connect_timeout(Duration::from_secs(2))
    }

    async fn wait_serving(&mut self) {
        let t = Instant::now();
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                panic!(
                    "server exited early ({st}); log:\n{}",
                    std::fs::read_to_string(&self.log).unwrap_or_default()
                );
            }
            if let Ok(ch) = self.endpoint().connect().await
                && health(ch).await == Some(ServingStatus::Serving as i32)
            {
                return;
            }
            assert!(t.elapsed() < Duration::from_secs(60), "not SERVING in 60 s");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// (VmRSS, VmHWM) in KiB.
    fn rss_kib(&self) -> (u64, u64) {
        let s = std::fs::read_to_string(format!("/proc/{}/status", self.child.id()))
            .unwrap_or_default();
        let field = |name: &str| {
            s.lines()
                .find(|l| l.starts_with(name))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse().ok())
                .unwrap_or(0)
        };
        (field("VmRSS:"), field("VmHWM:"))
    }

    /// The `/metrics` lines starting with one of `prefixes`.
    async fn metrics(&self, prefixes: &[&str]) -> Vec<String> {
        let Ok(Ok(mut s)) = tokio::time::timeout(
            Duration::from_secs(2),
            tokio::net::TcpStream::connect(("127.0.0.1", self.metrics_port)),
        )
        .await
        else {
            return vec!["(metrics unreachable)".into()];
        };
        let _ = s
            .write_all(b"GET /metrics HTTP/1.0\r\nHost: localhost\r\n\r\n")
            .await;
        let mut body = String::new();
        let _ = tokio::time::timeout(Duration::from_secs(2), s.read_to_string(&mut body)).await;
        body.lines()
            .filter(|l| prefixes.iter().any(|p| l.starts_with(p)))
            .map(str::to_owned)
            .collect()
    }

    /// SIGTERM and a bounded wait; true if it exited 0.
    fn stop(mut self) -> bool {
        let _ = Command::new("kill")
            .arg("-TERM")
            .arg(self.child.id().to_string())
            .status();
        for _ in 0..300 {
            if let Ok(Some(st)) = self.child.try_wait() {
                let _ = std::fs::remove_file(&self.log);
                return st.success();
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        false
    }
}

async fn health(ch: Channel) -> Option<i32> {
    let mut h = HealthClient::new(ch);
    let mut req = tonic::Request::new(HealthCheckRequest {
        service: "bevvlm.v1.Planner".into(),
    });
    req.set_timeout(Duration::from_secs(2));
    match tokio::time::timeout(Duration::from_secs(3), h.check(req)).await {
        Ok(Ok(r)) => Some(r.into_inner().status),
        _ => None,
    }
}

// ---- requests --------------------------------------------------------------------------------

fn frame(seed: u64, channels: usize) -> PlanRequest {
    frame_sized(seed, 100, channels)
}

fn frame_sized(seed: u64, grid: usize, channels: usize) -> PlanRequest {
    let cfg = bevvlm::synth::SynthConfig {
        channels,
        grid,
        cell_m: 1.0,
        ..Default::default()
    };
    let kinds = bevvlm::synth::ScenarioKind::ALL;
    bevvlm::synth::generate(kinds[seed as usize % kinds.len()], seed, &cfg)
        .request
        .unwrap()
}

fn client(ch: Channel) -> PlannerClient<Channel> {
    PlannerClient::new(ch)
        .max_encoding_message_size(64 << 20)
        .max_decoding_message_size(16 << 20)
}

/// One call's result: `Ok(code)` or `Err(())` if it hung past `bound`.
async fn call(
    c: &mut PlannerClient<Channel>,
    req: PlanRequest,
    deadline: Duration,
    bound: Duration,
) -> Result<Code, ()> {
    let mut r = tonic::Request::new(req);
    r.set_timeout(deadline);
    match tokio::time::timeout(bound, c.plan(r)).await {
        Err(_) => Err(()),
        Ok(Ok(resp)) => {
            if resp.into_inner().waypoints.len() == 6 {
                Ok(Code::Ok)
            } else {
                Ok(Code::DataLoss)
            }
        }
        Ok(Err(s)) => {
            note_message(&s);
            Ok(s.code())
        }
    }
}

/// The first message seen per status code (printed with the counts).
static MESSAGES: std::sync::Mutex<BTreeMap<String, String>> =
    std::sync::Mutex::new(BTreeMap::new());

fn note_message(s: &tonic::Status) {
    let mut m = MESSAGES.lock().unwrap_or_else(|p| p.into_inner());
    m.entry(format!("{:?}", s.code()))
        .or_insert_with(|| s.message().chars().take(160).collect());
}

fn messages() -> String {
    let m = MESSAGES.lock().unwrap_or_else(|p| p.into_inner());
    m.iter()
        .map(|(k, v)| format!("{k}: {v:?}"))
        .collect::<Vec<_>>()
        .join("; ")
}

fn pct(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn summary(v: &mut [f64]) -> String {
    format!(
        "n {} p50 {:.1} p90 {:.1} p99 {:.1} max {:.1} ms",
        v.len(),
        pct(v, 0.5),
        pct(v, 0.9),
        pct(v, 0.99),
        pct(v, 1.0)
    )
}

// ---- overload --------------------------------------------------------------------------------

async fn overload(o: &Opts) -> bool {
    let qcap = o.queue_capacity.to_string();
    if o.pin {
        println!("overload: server pinned to CPU 0, client to CPU 1");
    }
    println!("overload: server planner {}", o.planner);
    let mut srv = Server::spawn_on(
        &[
            "--max-batch-size",
            "1",
            "--max-queue-delay-ms",
            "0",
            "--queue-capacity",
            &qcap,
            "--max-message-bytes",
            "8388608",
            "--planner",
            &o.planner,
        ],
        &[],
        o.pin.then_some(0),
    );
    if o.pin {
        pin_process_to(1).expect("pin the client to CPU 1");
    }
    srv.wait_serving().await;
    let reqs: Arc<Vec<PlanRequest>> = Arc::new(
        (0..8)
            .map(|i| frame_sized(o.seed + i, o.grid, o.channels))
            .collect(),
    );
    let channels: Vec<Channel> = (0..4).map(|_| srv.endpoint().connect_lazy()).collect();

    // Sustainable rate: closed loop, 4 in flight, 1 s warm-up then 4 s measured.
    let measure = |secs: f64| {
        let reqs = reqs.clone();
        let channels = channels.clone();
        async move {
            let ok = Arc::new(AtomicU64::new(0));
            let t0 = Instant::now();
            let mut tasks = Vec::new();
            for (i, ch) in channels.iter().enumerate() {
                let (reqs, ok, mut c) = (reqs.clone(), ok.clone(), client(ch.clone()));
                tasks.push(tokio::spawn(async move {
                    let mut k = i;
                    while t0.elapsed().as_secs_f64() < secs {
                        let r = reqs[k % reqs.len()].clone();
                        k += 1;
                        if call(&mut c, r, Duration::from_secs(30), Duration::from_secs(60)).await
                            == Ok(Code::Ok)
                        {
                            ok.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                }));
            }
            for t in tasks {
                let _ = t.await;
            }
            ok.load(Ordering::Relaxed) as f64 / t0.elapsed().as_secs_f64()
        }
    };
    measure(1.0).await;
    let sustainable = measure(4.0).await;
    let rate = sustainable * o.factor;
    println!(
        "overload: sustainable {sustainable:.1} req/s (closed loop, 4 in flight); offering \
         {rate:.1} req/s (x{}) open loop for {} s, deadline {} ms, queue capacity {}",
        o.factor, o.duration_s, o.deadline_ms, o.queue_capacity
    );

    // Open loop (Poisson arrivals, seeded).
    let deadline = Duration::from_millis(o.deadline_ms);
    let bound = deadline + Duration::from_secs(10);
    let codes: Arc<Mutex<BTreeMap<String, u64>>> = Arc::default();
    let lat: Arc<Mutex<BTreeMap<String, Vec<f64>>>> = Arc::default();
    let hung = Arc::new(AtomicU64::new(0));
    let in_flight = Arc::new(AtomicUsize::new(0));
    let max_in_flight = 4096usize;
    let mut not_sent = 0u64;
    let mut sent = 0u64;
    let mut rng = o.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut exp = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        let u = ((rng >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
        -u.ln()
    };
    let t0 = tokio::time::Instant::now();
    let mut next = t0;
    let mut tasks = Vec::new();
    while next.duration_since(t0).as_secs_f64() < o.duration_s {
        tokio::time::sleep_until(next).await;
        next += Duration::from_secs_f64(exp() / rate);
        if in_flight.load(Ordering::Relaxed) >= max_in_flight {
            not_sent += 1;
            continue;
        }
        let r = reqs[sent as usize % reqs.len()].clone();
        let mut c = client(channels[sent as usize % channels.len()].clone());
        sent += 1;
        let (codes, lat, hung, in_flight) =
            (codes.clone(), lat.clone(), hung.clone(), in_flight.clone());
        in_flight.fetch_add(1, Ordering::Relaxed);
        tasks.push(tokio::spawn(async move {
            let t = Instant::now();
            let res = call(&mut c, r, deadline, bound).await;
            let ms = t.elapsed().as_secs_f64() * 1e3;
            in_flight.fetch_sub(1, Ordering::Relaxed);
            match res {
                Err(()) => {
                    hung.fetch_add(1, Ordering::Relaxed);
                }
                Ok(code) => {
                    let k = format!("{code:?}");
                    *codes.lock().await.entry(k.clone()).or_default() += 1;
                    lat.lock().await.entry(k).or_default().push(ms);
                }
            }
        }));
    }
    let offered_s = t0.elapsed().as_secs_f64();
    let mut lost = 0u64;
    for t in tasks {
        if tokio::time::timeout(bound + Duration::from_secs(5), t)
            .await
            .is_err()
        {
            lost += 1;
        }
    }
    let drained_s = t0.elapsed().as_secs_f64();

    let codes = codes.lock().await.clone();
    let mut lat = lat.lock().await.clone();
    let answered: u64 = codes.values().sum();
    let allowed = ["Ok", "ResourceExhausted", "DeadlineExceeded"];
    let other: u64 = codes
        .iter()
        .filter(|(k, _)| !allowed.contains(&k.as_str()))
        .map(|(_, v)| v)
        .sum();
    let mut rejections: Vec<f64> = ["ResourceExhausted", "DeadlineExceeded"]
        .iter()
        .flat_map(|k| lat.get(*k).cloned().unwrap_or_default())
        .collect();
    println!(
        "overload: sent {sent} in {offered_s:.1} s ({:.1} req/s), not sent (client cap \
         {max_in_flight} in flight) {not_sent}, answered {answered}, hung {}, lost {lost}; all \
         answered after {drained_s:.1} s",
        sent as f64 / offered_s,
        hung.load(Ordering::Relaxed)
    );
    println!("overload: codes {codes:?}");
    println!("overload: first message per code: {}", messages());
    for (k, v) in lat.iter_mut() {
        println!("overload: latency {k}: {}", summary(v));
    }
    println!(
        "overload: rejection latency (RESOURCE_EXHAUSTED + DEADLINE_EXCEEDED): {}",
        summary(&mut rejections)
    );
    for l in srv
        .metrics(&[
            "bevvlm_rejected_total",
            "bevvlm_expired_total",
            "bevvlm_cancelled_total",
            "bevvlm_requests_total{code",
            "bevvlm_requests_total{method=\"Plan\"",
        ])
        .await
    {
        println!("overload: server {l}");
    }
    // Server-side time to each refusal (receipt to answer), from its histogram.
    let lines = srv.metrics(&["bevvlm_refusal_duration_seconds"]).await;
    if let Ok(e) = bevvlm::loadtest::prom::Exposition::parse(&lines.join("\n")) {
        for code in e
            .by_label("bevvlm_refusal_duration_seconds_count", "code", &[])
            .keys()
        {
            if let Some(h) = e.histogram("bevvlm_refusal_duration_seconds", &[("code", code)]) {
                let q = |p: f64| {
                    h.quantile(p)
                        .map_or("-".into(), |v| format!("{:.3}", v * 1e3))
                };
                println!(
                    "overload: server-side refusal time {code}: n {} p50 {} p99 {} ms (receipt to answer)",
                    h.count,
                    q(0.5),
                    q(0.99)
                );
            }
        }
    }

    // Still SERVING, and serving.
    let st = health(srv.endpoint().connect_lazy()).await;
    let mut c = client(srv.endpoint().connect_lazy());
    let after = call(
        &mut c,
        reqs[0].clone(),
        Duration::from_secs(30),
        Duration::from_secs(60),
    )
    .await;
    let serving = st == Some(ServingStatus::Serving as i32);
    println!(
        "overload: health after {} ; Plan after {after:?}",
        match st {
            Some(1) => "SERVING".to_string(),
            other => format!("{other:?}"),
        }
    );
    let exited_ok = srv.stop();
    let pass = hung.load(Ordering::Relaxed) == 0
        && lost == 0
        && other == 0
        && answered == sent
        && serving
        && after == Ok(Code::Ok)
        && exited_ok;
    println!(
        "overload: {} (hung 0, lost 0, only OK / RESOURCE_EXHAUSTED / DEADLINE_EXCEEDED, SERVING \
         after, clean exit {exited_ok})",
        if pass { "PASS" } else { "FAIL" }
    );
    pass
}

// ---- soak ------------------------------------------------------------------------------------

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Kind {
    Valid,
    BadDtype,
    NaN,
    ShortData,
    BadQuaternion,
    Oversize,
}

impl Kind {
    /// 20-slot cycle: 11 valid, 2 of each invalid kind, 1 oversize.
    fn of(i: usize) -> Kind {
        match i % 20 {
            0..=10 => Kind::Valid,
            11 | 12 => Kind::BadDtype,
            13 | 14 => Kind::NaN,
            15 | 16 => Kind::ShortData,
            17 | 18 => Kind::BadQuaternion,
            _ => Kind::Oversize,
        }
    }

    fn expected(self) -> Code {
        match self {
            Kind::Valid => Code::Ok,
            Kind::Oversize => Code::ResourceExhausted,
            _ => Code::InvalidArgument,
        }
    }
}

fn soak_request(kind: Kind, i: usize, valid: &[PlanRequest], big: &PlanRequest) -> PlanRequest {
    let mut r = if kind == Kind::Oversize {
        big.clone()
    } else {
        valid[i % valid.len()].clone()
    };
    r.request_id = format!("soak-{i}");
    let bev = r.bev.as_mut().unwrap();
    match kind {
        Kind::Valid | Kind::Oversize => {}
        Kind::BadDtype => bev.dtype = [0, 7, -1][i % 3],
        Kind::NaN => {
            // f16 quiet NaN somewhere in the tensor (found only by the full value scan).
            let n = bev.data.len() / 2;
            let k = (i * 7919) % n;
            let mut data = bev.data.to_vec();
            data[2 * k..2 * k + 2].copy_from_slice(&0x7e00u16.to_le_bytes());
            bev.data = data.into();
        }
        Kind::ShortData => {
            let cut = 1 + i % 1000;
            bev.data.truncate(bev.data.len() - cut);
        }
        Kind::BadQuaternion => {
            r.ego_pose = Some(proto::Pose {
                translation: Some(proto::Vec3::default()),
                rotation: Some(proto::Quaternion {
                    w: 1.0,
                    x: 0.5,
                    y: 0.0,
                    z: 0.0,
                }),
            });
        }
    }
    r
}

/// Outcome counts of a run of soak requests.
type Results = BTreeMap<(Kind, String), u64>;

/// Runs soak requests `range` with `concurrency` clients over `channels`, sampling the server's
/// RSS every `sample_every` completed requests into `samples`.
async fn soak_phase(
    srv: &Server,
    o: &Opts,
    channels: &[Channel],
    range: std::ops::Range<usize>,
    sample_every: usize,
    samples: &mut Vec<(usize, u64)>,
) -> (Results, u64) {
    let valid: Arc<Vec<PlanRequest>> = Arc::new((0..8).map(|i| frame(o.seed + i, 64)).collect());
    let big = Arc::new(frame(o.seed, 256));
    let end = range.end;
    let next = Arc::new(AtomicUsize::new(range.start));
    let done = Arc::new(AtomicUsize::new(range.start));
    let results: Arc<Mutex<Results>> = Arc::default();
    let hung = Arc::new(AtomicU64::new(0));
    let mut tasks = Vec::new();
    for w in 0..o.concurrency {
        let mut c = client(channels[w % channels.len()].clone());
        let (valid, big, next, done, results, hung) = (
            valid.clone(),
            big.clone(),
            next.clone(),
            done.clone(),
            results.clone(),
            hung.clone(),
        );
        tasks.push(tokio::spawn(async move {
            loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= end {
                    break;
                }
                let kind = Kind::of(i);
                let r = soak_request(kind, i, &valid, &big);
                let res = call(&mut c, r, Duration::from_secs(30), Duration::from_secs(60)).await;
                match res {
                    Err(()) => {
                        hung.fetch_add(1, Ordering::Relaxed);
                    }
                    Ok(code) => {
                        *results
                            .lock()
                            .await
                            .entry((kind, format!("{code:?}")))
                            .or_default() += 1;
                    }
                }
                done.fetch_add(1, Ordering::Relaxed);
            }
        }));
    }
    let t0 = Instant::now();
    let mut next_sample = range.start + sample_every;
    while done.load(Ordering::Relaxed) < end && t0.elapsed() < Duration::from_secs(3600) {
        let d = done.load(Ordering::Relaxed);
        if d >= next_sample {
            samples.push((d, srv.rss_kib().0));
            next_sample += sample_every;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    for t in tasks {
        let _ = t.await;
    }
    let results = results.lock().await.clone();
    (results, hung.load(Ordering::Relaxed))
}

/// The server's RSS once it is idle (no request in flight), KiB: readings taken between phases
/// compare like with like, while samples during load depend on what is in flight.
async fn idle_rss(srv: &Server) -> u64 {
    tokio::time::sleep(Duration::from_millis(500)).await;
    srv.rss_kib().0
}

struct SoakRun {
    pass: bool,
    ratio: f64,
    warm: u64,
    end: u64,
    hwm: u64,
}

/// One soak against a fresh server; `tuned` = false starts it with glibc's default malloc
/// settings (`BEVVLM_MALLOC_TUNE=off`), the baseline.
async fn soak_once(o: &Opts, tuned: bool) -> SoakRun {
    let label = if tuned { "tuned" } else { "glibc default" };
    // 4 MiB message limit: the valid frames are 1.3 MB, the oversize ones (256 channels) 5.1 MB.
    let mut srv = Server::spawn_env(
        &[
            "--max-message-bytes",
            "4194304",
            "--queue-capacity",
            "64",
            "--max-batch-size",
            "4",
        ],
        &[("BEVVLM_MALLOC_TUNE", if tuned { "on" } else { "off" })],
    );
    srv.wait_serving().await;
    MESSAGES.lock().unwrap_or_else(|p| p.into_inner()).clear();
    let n = o.requests;
    let warmup = o.warmup.unwrap_or(n / 10).clamp(1, n.max(1));
    let channels: Vec<Channel> = (0..2).map(|_| srv.endpoint().connect_lazy()).collect();
    let t0 = Instant::now();
    let mut samples: Vec<(usize, u64)> = Vec::new();
    let (mut results, mut hung) =
        soak_phase(&srv, o, &channels, 0..warmup, usize::MAX, &mut samples).await;
    let warm = idle_rss(&srv).await;
    samples.push((warmup, warm));
    let (r2, h2) = soak_phase(&srv, o, &channels, warmup..n, (n / 10).max(1), &mut samples).await;
    for (k, v) in r2 {
        *results.entry(k).or_default() += v;
    }
    hung += h2;
    let secs = t0.elapsed().as_secs_f64();
    let end_rss = idle_rss(&srv).await;
    let hwm = srv.rss_kib().1;
    samples.push((n, end_rss));
    let mut mismatched = 0u64;
    let total: u64 = results.values().sum();
    println!(
        "soak [{label}]: {total} requests in {secs:.1} s ({:.1} req/s), {} clients on 2 connections",
        total as f64 / secs,
        o.concurrency
    );
    for ((kind, code), count) in &results {
        let ok = format!("{:?}", kind.expected()) == *code;
        if !ok {
            mismatched += count;
        }
        println!(
            "soak [{label}]: {kind:?} -> {code}: {count}{}",
            if ok { "" } else { "  (UNEXPECTED)" }
        );
    }
    println!("soak [{label}]: first message per code: {}", messages());
    let ratio = end_rss as f64 / warm.max(1) as f64;
    println!(
        "soak [{label}]: server VmRSS idle after warm-up ({warmup} requests) {warm} KiB, idle at \
         the end {end_rss} KiB, ratio {ratio:.3}; VmHWM {hwm} KiB; samples under load (done, \
         KiB) {samples:?}"
    );
    for l in srv
        .metrics(&[
            "bevvlm_requests_total{code",
            "bevvlm_requests_total{method=\"Plan\"",
        ])
        .await
    {
        println!("soak [{label}]: server {l}");
    }
    let exited_ok = srv.stop();
    let pass = mismatched == 0 && hung == 0 && exited_ok && (!tuned || ratio <= 1.10);
    println!(
        "soak [{label}]: {} (unexpected codes {mismatched}, hung {hung}, RSS ratio {ratio:.3}{}, \
         clean exit {exited_ok})",
        if pass { "PASS" } else { "FAIL" },
        if tuned {
            " <= 1.10"
        } else {
            ", baseline: not checked"
        }
    );
    SoakRun {
        pass,
        ratio,
        warm,
        end: end_rss,
        hwm,
    }
}

/// The soak with the server's malloc tuning (checked) and, unless `--tuned-only`, the same
/// soak with glibc's defaults first (the baseline, in the same run).
async fn soak(o: &Opts) -> bool {
    let base = if o.tuned_only {
        None
    } else {
        Some(soak_once(o, false).await)
    };
    let tuned = soak_once(o, true).await;
    if let Some(b) = &base {
        println!(
            "soak summary: idle VmRSS end / after warm-up: tuned {:.3} ({} -> {} KiB, HWM {} KiB) vs glibc default {:.3} ({} -> {} KiB, HWM {} KiB)",
            tuned.ratio, tuned.warm, tuned.end, tuned.hwm, b.ratio, b.warm, b.end, b.hwm
        );
    }
    tuned.pass && base.is_none_or(|b| b.pass)
}

fn main() {
    let o = parse_opts();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let mut pass = true;
    rt.block_on(async {
        if o.overload {
            pass &= overload(&o).await;
        }
        if o.soak {
            pass &= soak(&o).await;
        }
    });
    if !pass {
        std::process::exit(1);
    }
}
