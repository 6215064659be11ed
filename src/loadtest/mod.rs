//! Load generator for `bevvlm.v1.Planner/Plan` (`bevvlm loadtest`), following the conventions
//! of ghz and Triton's perf_analyzer.
//!
//! - **Closed loop** ([`LoadMode::Closed`]): `concurrency` workers, each sending its next request
//!   as soon as the previous one is answered. Latency is measured from just before the call.
//! - **Open loop** ([`LoadMode::Open`]): Poisson arrivals (exponential inter-arrival times from a
//!   seeded generator) at a fixed rate, whatever the server does. Latency is measured from the
//!   *scheduled* send time, so a client that falls behind shows up as latency instead of quietly
//!   sending less (no coordinated omission); the largest scheduling lag is reported.
//!
//! Each level first runs a warm-up phase whose requests are excluded from the statistics (but
//! counted in the report), waits for it to drain, reads the server's `/metrics`, runs the
//! measured phase, waits for every measured request to finish, and reads `/metrics` again; the
//! server-side numbers are the differences of the two snapshots, so they cover exactly the
//! measured requests. Every request ends in exactly one [`stats::Outcome`] (a server status, a
//! client-side timeout or a transport error) and is counted; nothing is dropped from the error
//! counts. Requests go round-robin over `connections` HTTP/2 channels. Request payloads are
//! synthetic scenes generated before the first level ([`generate_scenes`]), so the generator's
//! own cost is not measured.
//!
//! Bounds: a level sends at most `max_requests` requests per phase and stops sending after its
//! duration; every call is cut off by the client after `request_limit_s` (counted as a client
//! timeout); the open loop keeps at most `max_in_flight` calls outstanding (arrivals beyond it are
//! reported as not sent).

pub mod delta;
pub mod plot;
pub mod prom;
pub mod report;
pub mod scenes;
pub mod stats;
pub mod target;

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Serialize;
use tonic::Code;

use crate::proto::{self, PlanRequest};

use stats::{LatencySummary, LevelStats, Outcome};

pub use delta::{BatchBucket, ServerDelta, server_delta};
pub use plot::latency_chart;
pub use scenes::{SceneConfig, generate_scenes};
pub use target::{Client, Target, default_metrics_url};

/// The gRPC method the load test drives, as labelled in `bevvlm_requests_total{method}`.
pub const PLAN_METHOD: &str = "bevvlm.v1.Planner/Plan";

/// How load is offered at one level.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LoadMode {
    /// `concurrency` workers, each with one request outstanding at a time.
    Closed { concurrency: usize },
    /// Poisson arrivals at `rate` requests per second.
    Open { rate: f64 },
}

impl LoadMode {
    /// Short label: `c=4` or `r=10/s`.
    pub fn label(&self) -> String {
        match self {
            LoadMode::Closed { concurrency } => format!("c={concurrency}"),
            LoadMode::Open { rate } => format!("r={}/s", report::fmt_num(*rate)),
        }
    }
}

/// Settings of one level.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LevelConfig {
    pub mode: LoadMode,
    /// Measured phase length, seconds (sending stops after it; answers are still awaited).
    pub duration_s: f64,
    /// Warm-up phase length, seconds (0 = none); its requests are not in the statistics.
    pub warmup_s: f64,
    /// Per-call deadline sent as `grpc-timeout` (`tonic::Request::set_timeout`); `None` = none.
    pub timeout_ms: Option<u64>,
    /// Hard client-side bound on one call, seconds (counted as a client timeout when hit).
    pub request_limit_s: f64,
    /// Most requests sent per phase.
    pub max_requests: u64,
    /// Open loop only: most calls outstanding at once.
    pub max_in_flight: usize,
    /// Seed of the open loop's arrival process (derived per level and phase).
    pub seed: u64,
}

impl LevelConfig {
    pub fn new(mode: LoadMode, duration_s: f64) -> Self {
        LevelConfig {
            mode,
            duration_s,
            warmup_s: 0.0,
            timeout_ms: None,
            request_limit_s: 60.0,
            max_requests: 1_000_000,
            max_in_flight: 4096,
            seed: 0,
        }
    }
}

/// Live counters of the running phase, for a progress display.
#[derive(Debug)]
pub struct Live {
    /// 1-based index of the running level, and the number of levels.
    pub level: AtomicUsize,
    pub levels: AtomicUsize,
    pub label: Mutex<String>,
    pub warmup: AtomicBool,
    pub phase_started: Mutex<Instant>,
    pub sent: AtomicU64,
    pub ok: AtomicU64,
    pub err: AtomicU64,
}

impl Default for Live {
    fn default() -> Self {
        Live {
            level: AtomicUsize::new(0),
            levels: AtomicUsize::new(0),
            label: Mutex::new(String::new()),
            warmup: AtomicBool::new(false),
            phase_started: Mutex::new(Instant::now()),
            sent: AtomicU64::new(0),
            ok: AtomicU64::new(0),
            err: AtomicU64::new(0),
        }
    }
}

impl Live {
    fn start_phase(&self, warmup: bool) {
        self.warmup.store(warmup, Ordering::Relaxed);
        *self.phase_started.lock().expect("live lock") = Instant::now();
        self.sent.store(0, Ordering::Relaxed);
        self.ok.store(0, Ordering::Relaxed);
        self.err.store(0, Ordering::Relaxed);
    }

    fn done(&self, o: Outcome) {
        if o.is_ok() {
            self.ok.fetch_add(1, Ordering::Relaxed);
        } else {
            self.err.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// One status line: `[level 3/5] c=4  12.3 s  ok=120 err=0`.
    pub fn status_line(&self) -> String {
        let secs = self
            .phase_started
            .lock()
            .expect("live lock")
            .elapsed()
            .as_secs_f64();
        format!(
            "[level {}/{}] {}  {}{:.1} s  sent={} ok={} err={}",
            self.level.load(Ordering::Relaxed),
            self.levels.load(Ordering::Relaxed),
            self.label.lock().expect("live lock"),
            if self.warmup.load(Ordering::Relaxed) {
                "warm-up "
            } else {
                ""
            },
            secs,
            self.sent.load(Ordering::Relaxed),
            self.ok.load(Ordering::Relaxed),
            self.err.load(Ordering::Relaxed),
        )
    }
}

/// Sends one Plan call and classifies how it ended.
async fn send(
    mut client: Client,
    req: PlanRequest,
    timeout: Option<Duration>,
    limit: Duration,
) -> Outcome {
    let mut r = tonic::Request::new(req);
    if let Some(t) = timeout {
        r.set_timeout(t);
    }
    match tokio::time::timeout(limit, client.plan(r)).await {
        Err(_) => Outcome::ClientLimit,
        Ok(Ok(_)) => Outcome::Server(Code::Ok),
        Ok(Err(status)) => stats::classify(&status),
    }
}

/// What one phase (warm-up or measured) produced.
#[derive(Debug, Default)]
struct Phase {
    stats: LevelStats,
    /// Calls started.
    sent: u64,
    /// Open-loop arrivals not sent because `max_in_flight` calls were outstanding.
    skipped: u64,
    /// Stopped early at `max_requests`.
    capped: bool,
    /// Time during which requests were being sent.
    send_window: Duration,
    /// From the phase start until the last answer.
    elapsed: Duration,
    /// Open loop: largest delay of a send behind its scheduled time.
    max_lag: Duration,
}

struct PhaseCtx<'a> {
    target: &'a Target,
    scenes: &'a Arc<[PlanRequest]>,
    cfg: &'a LevelConfig,
    live: Option<&'a Arc<Live>>,
}

impl PhaseCtx<'_> {
    fn timeout(&self) -> Option<Duration> {
        self.cfg.timeout_ms.map(Duration::from_millis)
    }

    fn limit(&self) -> Duration {
        Duration::from_secs_f64(self.cfg.request_limit_s.max(0.001))
    }

    async fn run(&self, duration: Duration, seed: u64) -> Phase {
        match self.cfg.mode {
            LoadMode::Closed { concurrency } => self.closed(concurrency.max(1), duration).await,
            LoadMode::Open { rate } => self.open(rate, duration, seed).await,
        }
    }

    async fn closed(&self, concurrency: usize, duration: Duration) -> Phase {
        let start = Instant::now();
        let end = start + duration;
        let tickets = Arc::new(AtomicU64::new(0));
        let sent = Arc::new(AtomicU64::new(0));
        let capped_at: Arc<Mutex<Option<Instant>>> = Arc::new(Mutex::new(None));
        let mut set = tokio::task::JoinSet::new();
        for _ in 0..concurrency {
            let (target, scenes) = (self.target.clone(), self.scenes.clone());
            let (tickets, sent, capped_at) = (tickets.clone(), sent.clone(), capped_at.clone());
            let live = self.live.cloned();
            let (timeout, limit, max) = (self.timeout(), self.limit(), self.cfg.max_requests);
            set.spawn(async move {
                let mut st = LevelStats::default();
                while Instant::now() < end {
                    let n = tickets.fetch_add(1, Ordering::Relaxed);
                    if n >= max {
                        capped_at
                            .lock()
                            .expect("cap lock")
                            .get_or_insert_with(Instant::now);
                        break;
                    }
                    let req = scenes[n as usize % scenes.len()].clone();
                    let client = target.client();
                    sent.fetch_add(1, Ordering::Relaxed);
                    if let Some(l) = &live {
                        l.sent.fetch_add(1, Ordering::Relaxed);
                    }
                    let t0 = Instant::now();
                    let o = send(client, req, timeout, limit).await;
                    st.record(o, t0.elapsed());
                    if let Some(l) = &live {
                        l.done(o);
                    }
                }
                st
            });
        }
        let mut stats = LevelStats::default();
        while let Some(r) = set.join_next().await {
            // A worker never panics; if one did, its requests would be missing from the counts
            // and the `sent == recorded` check in the report would show it.
            if let Ok(st) = r {
                stats.merge(st);
            }
        }
        let capped = *capped_at.lock().expect("cap lock");
        Phase {
            stats,
            sent: sent.load(Ordering::Relaxed),
            skipped: 0,
            capped: capped.is_some(),
            send_window: capped.map_or(duration, |t| t - start).min(duration),
            elapsed: start.elapsed(),
            max_lag: Duration::ZERO,
        }
    }

    async fn open(&self, rate: f64, duration: Duration, seed: u64) -> Phase {
        let mut rng = crate::rng::Rng::new(seed);
        let start = Instant::now();
        let horizon = duration.as_secs_f64();
        let in_flight = Arc::new(AtomicUsize::new(0));
        let mut set = tokio::task::JoinSet::new();
        let mut ph = Phase::default();
        let mut t = 0.0;
        let mut n: u64 = 0;
        let record = |ph: &mut Phase, r: Result<(Outcome, Duration), tokio::task::JoinError>| {
            // A request task cannot panic; should one, it is still counted (as INTERNAL).
            let (o, lat) = r.unwrap_or((Outcome::Transport(Code::Internal), Duration::ZERO));
            ph.stats.record(o, lat);
        };
        if rate > 0.0 && rate.is_finite() {
            loop {
                // Exponential inter-arrival time: -ln(U) / rate, U in (0, 1].
                t += -(1.0 - rng.f64()).ln() / rate;
                if t >= horizon {
                    break;
                }
                if n >= self.cfg.max_requests {
                    ph.capped = true;
                    break;
                }
                let at = start + Duration::from_secs_f64(t);
                let req = self.scenes[n as usize % self.scenes.len()].clone();
                let client = self.target.client();
                tokio::time::sleep_until(at.into()).await;
                ph.max_lag = ph.max_lag.max(at.elapsed());
                while let Some(r) = set.try_join_next() {
                    record(&mut ph, r);
                }
                if in_flight.load(Ordering::Relaxed) >= self.cfg.max_in_flight.max(1) {
                    ph.skipped += 1;
                    continue;
                }
                n += 1;
                ph.sent += 1;
                in_flight.fetch_add(1, Ordering::Relaxed);
                if let Some(l) = self.live {
                    l.sent.fetch_add(1, Ordering::Relaxed);
                }
                let (timeout, limit) = (self.timeout(), self.limit());
                let (in_flight, live) = (in_flight.clone(), self.live.cloned());
                set.spawn(async move {
                    let o = send(client, req, timeout, limit).await;
                    let lat = at.elapsed();
                    in_flight.fetch_sub(1, Ordering::Relaxed);
                    if let Some(l) = &live {
                        l.done(o);
                    }
                    (o, lat)
                });
            }
        }
        ph.send_window = if ph.capped {
            start.elapsed().min(duration)
        } else {
            duration
        };
        while let Some(r) = set.join_next().await {
            record(&mut ph, r);
        }
        ph.elapsed = start.elapsed();
        ph
    }
}

/// Everything measured at one level.
#[derive(Debug, Clone, Serialize)]
pub struct LevelReport {
    /// 1-based position in the sweep.
    pub index: usize,
    pub label: String,
    pub config: LevelConfig,
    /// Measured requests sent (each has exactly one outcome below).
    pub sent: u64,
    /// Open loop: arrivals not sent because `max_in_flight` calls were outstanding.
    pub not_sent_in_flight_cap: u64,
    /// The phase stopped at `max_requests` before its duration.
    pub capped_by_max_requests: bool,
    pub ok: u64,
    /// Every outcome other than OK (server errors, client timeouts, transport errors).
    pub errors: u64,
    /// Statuses the server sent, OK included, by code name.
    pub codes: BTreeMap<String, u64>,
    /// Calls cut off on the client when their grpc-timeout passed (tonic enforces the deadline
    /// it sends): bounded by the deadline, not lost.
    pub client_deadline: u64,
    /// Calls without an answer within `request_limit_s`: hung.
    pub client_limit: u64,
    /// Calls that ended without a status from the server, by the code tonic mapped them to.
    pub transport_errors: BTreeMap<String, u64>,
    pub warmup_sent: u64,
    pub warmup_ok: u64,
    /// Seconds during which requests were sent.
    pub send_window_s: f64,
    /// Seconds from the first send to the last answer.
    pub elapsed_s: f64,
    /// Open loop: the configured rate; closed loop: requests sent per second of the window.
    pub offered_rps: f64,
    /// Requests actually sent per second of the window.
    pub sent_rps: f64,
    /// OK answers per second of `elapsed_s`.
    pub achieved_ok_rps: f64,
    /// All answers per second of `elapsed_s`.
    pub achieved_all_rps: f64,
    /// Open loop: the largest delay of a send behind its scheduled time, ms.
    pub max_send_lag_ms: Option<f64>,
    pub latency_ok: LatencySummary,
    pub latency_all: LatencySummary,
    /// Latency per outcome: `"OK"`, each error code, `"client_timeout"`, `"transport:CODE"`.
    pub latency_by_outcome: BTreeMap<String, LatencySummary>,
    /// Non-cumulative latency histogram of all responses.
    pub latency_hist_all: Vec<stats::HistBucket>,
    pub server: Option<ServerDelta>,
    /// Why `server` is missing or incomplete, if it is.
    pub server_error: Option<String>,
    /// The raw samples.
    #[serde(skip)]
    pub stats: LevelStats,
}

impl LevelReport {
    /// Client-side timeouts of both kinds.
    pub fn client_timeouts(&self) -> u64 {
        self.client_deadline + self.client_limit
    }

    /// Outcomes recorded (equals `sent` unless the load generator itself failed).
    pub fn recorded(&self) -> u64 {
        self.stats.recorded()
    }
}

const SCRAPE_TIMEOUT: Duration = Duration::from_secs(5);

/// Runs one level (warm-up, drain, snapshot, measured phase, drain, snapshot).
pub async fn run_level(
    target: &Target,
    scenes: &Arc<[PlanRequest]>,
    cfg: &LevelConfig,
    index: usize,
    live: Option<&Arc<Live>>,
) -> anyhow::Result<LevelReport> {
    anyhow::ensure!(!scenes.is_empty(), "no scenes to send");
    anyhow::ensure!(
        cfg.duration_s.is_finite() && cfg.duration_s > 0.0,
        "duration must be positive"
    );
    let ctx = PhaseCtx {
        target,
        scenes,
        cfg,
        live,
    };
    let seed = crate::rng::derive(cfg.seed, index as u64);
    let mut warm = Phase::default();
    if cfg.warmup_s > 0.0 {
        if let Some(l) = live {
            l.start_phase(true);
        }
        warm = ctx
            .run(
                Duration::from_secs_f64(cfg.warmup_s),
                crate::rng::derive(seed, 1),
            )
            .await;
    }

    let mut server_error = None;
    let before = match &target.metrics_url {
        Some(url) => match prom::scrape(url, SCRAPE_TIMEOUT).await {
            Ok(e) => Some(e),
            Err(e) => {
                server_error = Some(format!("before the level: {e:#}"));
                None
            }
        },
        None => None,
    };

    // Poll the queue depth while the measured phase runs.
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let sampler = match (&target.metrics_url, &before) {
        (Some(url), Some(_)) => {
            let url = url.clone();
            let mut stop = stop_rx;
            let bound = Duration::from_secs_f64(cfg.duration_s + cfg.request_limit_s + 10.0);
            Some(tokio::spawn(async move {
                let t0 = Instant::now();
                let mut max: Option<f64> = None;
                while !*stop.borrow() && t0.elapsed() < bound {
                    if let Ok(e) = prom::scrape(&url, SCRAPE_TIMEOUT).await
                        && let Some(d) = e.value("bevvlm_queue_depth", &[])
                    {
                        max = Some(max.map_or(d, |m: f64| m.max(d)));
                    }
                    tokio::select! {
                        _ = stop.changed() => {},
                        _ = tokio::time::sleep(Duration::from_millis(500)) => {},
                    }
                }
                max
            }))
        }
        _ => None,
    };

    if let Some(l) = live {
        l.start_phase(false);
    }
    let ph = ctx
        .run(
            Duration::from_secs_f64(cfg.duration_s),
            crate::rng::derive(seed, 2),
        )
        .await;
    let _ = stop_tx.send(true);
    let depth_max = match sampler {
        Some(h) => h.await.ok().flatten(),
        None => None,
    };

    let server = match (&target.metrics_url, before) {
        (Some(url), Some(b)) => match prom::scrape(url, SCRAPE_TIMEOUT).await {
            Ok(a) => {
                let mut d = server_delta(&b, &a);
                d.queue_depth_max_sampled = depth_max;
                Some(d)
            }
            Err(e) => {
                server_error = Some(format!("after the level: {e:#}"));
                None
            }
        },
        _ => None,
    };

    let window = ph.send_window.as_secs_f64().max(1e-9);
    let elapsed = ph.elapsed.as_secs_f64().max(1e-9);
    let st = ph.stats;
    let offered_rps = match cfg.mode {
        LoadMode::Open { rate } => rate,
        LoadMode::Closed { .. } => ph.sent as f64 / window,
    };
    Ok(LevelReport {
        index,
        label: cfg.mode.label(),
        config: cfg.clone(),
        sent: ph.sent,
        not_sent_in_flight_cap: ph.skipped,
        capped_by_max_requests: ph.capped,
        ok: st.ok(),
        errors: st.errors(),
        codes: st
            .codes()
            .iter()
            .map(|(k, v)| (k.to_string(), *v))
            .collect(),
        client_deadline: st.client_deadlines(),
        client_limit: st.client_limits(),
        transport_errors: st
            .transport()
            .iter()
            .map(|(k, v)| (k.to_string(), *v))
            .collect(),
        warmup_sent: warm.sent,
        warmup_ok: warm.stats.ok(),
        send_window_s: window,
        elapsed_s: elapsed,
        offered_rps,
        sent_rps: ph.sent as f64 / window,
        achieved_ok_rps: st.ok() as f64 / elapsed,
        achieved_all_rps: st.recorded() as f64 / elapsed,
        max_send_lag_ms: matches!(cfg.mode, LoadMode::Open { .. })
            .then(|| ph.max_lag.as_secs_f64() * 1e3),
        latency_ok: st.ok_summary(),
        latency_all: st.all_summary(),
        latency_by_outcome: st.by_outcome(),
        latency_hist_all: st.all_histogram(),
        server,
        server_error,
        stats: st,
    })
}

/// A whole load test: one server, a list of levels with shared settings.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LoadTestConfig {
    pub addr: String,
    pub metrics_url: Option<String>,
    pub connections: usize,
    pub levels: Vec<LoadMode>,
    pub duration_s: f64,
    pub warmup_s: f64,
    pub timeout_ms: Option<u64>,
    pub request_limit_s: f64,
    pub max_requests: u64,
    pub max_in_flight: usize,
    pub seed: u64,
    pub scenes: SceneConfig,
}

impl LoadTestConfig {
    pub fn level(&self, mode: LoadMode) -> LevelConfig {
        LevelConfig {
            mode,
            duration_s: self.duration_s,
            warmup_s: self.warmup_s,
            timeout_ms: self.timeout_ms,
            request_limit_s: self.request_limit_s,
            max_requests: self.max_requests,
            max_in_flight: self.max_in_flight,
            seed: self.seed,
        }
    }
}

/// Where and against what a report was measured.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Environment {
    pub command_line: Vec<String>,
    pub git_commit: Option<String>,
    /// Uncommitted changes to tracked files when the test ran.
    pub git_dirty: Option<bool>,
    /// Logical CPUs of the load-generating machine (`nproc`).
    pub nproc: usize,
    pub cpu_model: Option<String>,
    pub os: String,
    pub arch: String,
    /// Seconds since the Unix epoch at the start.
    pub started_unix_s: u64,
}

impl Environment {
    /// Reads the command line, `git rev-parse HEAD` (if in a work tree) and the CPU.
    pub fn detect() -> Environment {
        let git = |args: &[&str]| {
            std::process::Command::new("git")
                .args(args)
                .stderr(std::process::Stdio::null())
                .output()
                .ok()
                .filter(|o| o.status.success())
                .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        };
        let cpu_model = std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        });
        Environment {
            command_line: std::env::args().collect(),
            git_commit: git(&["rev-parse", "HEAD"]),
            git_dirty: git(&["status", "--porcelain", "--untracked-files=no"])
                .map(|s| !s.is_empty()),
            nproc: std::thread::available_parallelism().map_or(1, |n| n.get()),
            cpu_model,
            os: std::env::consts::OS.into(),
            arch: std::env::consts::ARCH.into(),
            started_unix_s: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
        }
    }
}

/// The server's `GetModelInfo` answer, as reported.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ModelSummary {
    pub model_id: String,
    pub planner: String,
    pub image_size: u32,
    pub expected_channels: u32,
    pub frozen_pca: bool,
    pub max_message_bytes: u64,
}

impl From<&proto::ModelInfo> for ModelSummary {
    fn from(m: &proto::ModelInfo) -> Self {
        ModelSummary {
            model_id: m.model_id.clone(),
            planner: m.planner.clone(),
            image_size: m.image_size,
            expected_channels: m.expected_channels,
            frozen_pca: m.frozen_pca,
            max_message_bytes: m.limits.as_ref().map_or(0, |l| l.max_message_bytes),
        }
    }
}

/// A finished load test.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub environment: Environment,
    pub model: ModelSummary,
    pub config: LoadTestConfig,
    pub levels: Vec<LevelReport>,
}

/// Runs every level of `cfg` in order against an already connected `target`, calling
/// `on_level` after each.
pub async fn run(
    cfg: &LoadTestConfig,
    target: &Target,
    scenes: &Arc<[PlanRequest]>,
    live: Option<&Arc<Live>>,
    mut on_level: impl FnMut(&LevelReport),
) -> anyhow::Result<Vec<LevelReport>> {
    let mut out = Vec::with_capacity(cfg.levels.len());
    if let Some(l) = live {
        l.levels.store(cfg.levels.len(), Ordering::Relaxed);
    }
    for (i, mode) in cfg.levels.iter().enumerate() {
        if let Some(l) = live {
            l.level.store(i + 1, Ordering::Relaxed);
            *l.label.lock().expect("live lock") = mode.label();
        }
        let r = run_level(target, scenes, &cfg.level(*mode), i + 1, live).await?;
        on_level(&r);
        out.push(r);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn level_labels() {
        assert_eq!(LoadMode::Closed { concurrency: 4 }.label(), "c=4");
        assert_eq!(LoadMode::Open { rate: 2.5 }.label(), "r=2.5/s");
        assert_eq!(LoadMode::Open { rate: 10.0 }.label(), "r=10/s");
    }

    #[test]
    fn poisson_inter_arrivals_have_the_right_mean() {
        let mut rng = crate::rng::Rng::new(7);
        let rate = 20.0;
        let n = 20_000;
        let mean = (0..n).map(|_| -(1.0 - rng.f64()).ln() / rate).sum::<f64>() / n as f64;
        assert!((mean - 1.0 / rate).abs() < 0.05 / rate, "mean {mean}");
    }
}
