//! `loadtest`: closed-loop concurrency sweeps and open-loop Poisson rates against a running
//! server, with the server's own queue / compute / batch numbers read from its `/metrics`.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};

use crate::loadtest::{
    self, Environment, LoadMode, LoadTestConfig, ModelSummary, Report, SceneConfig, Target, report,
};

#[derive(clap::Args, Debug)]
pub struct LoadtestArgs {
    /// Server address.
    #[arg(long, env = "BEVVLM_ADDR", default_value = "http://127.0.0.1:50051")]
    pub addr: String,
    /// Closed-loop levels: requests kept in flight, comma-separated (default 1,2,4,8,16 unless
    /// --rate is given).
    #[arg(long, value_delimiter = ',')]
    pub concurrency: Vec<usize>,
    /// Open-loop levels: Poisson arrival rates in requests/s, comma-separated (run after the
    /// closed-loop levels).
    #[arg(long, value_delimiter = ',')]
    pub rate: Vec<f64>,
    /// HTTP/2 connections; requests are spread over them round-robin.
    #[arg(long, default_value_t = 1)]
    pub connections: usize,
    /// Measured seconds per level.
    #[arg(long, default_value_t = 10.0)]
    pub duration_s: f64,
    /// Warm-up seconds before each level (those requests are not in the statistics).
    #[arg(long, default_value_t = 2.0)]
    pub warmup_s: f64,
    /// Per-call deadline sent as grpc-timeout; none by default.
    #[arg(long)]
    pub timeout_ms: Option<u64>,
    /// Hard client-side limit on one call, seconds (counted as a client timeout).
    #[arg(long, default_value_t = 60.0)]
    pub request_limit_s: f64,
    /// Most requests sent per phase (warm-up or measured) of a level.
    #[arg(long, default_value_t = 100_000)]
    pub max_requests: u64,
    /// Open loop: most calls outstanding at once; later arrivals are reported as not sent.
    #[arg(long, default_value_t = 4096)]
    pub max_in_flight: usize,
    /// Distinct synthetic requests generated up front (scenario kinds alternate).
    #[arg(long, default_value_t = 16)]
    pub scenes: usize,
    /// BEV channels of the requests (default: what the server's PCA basis expects, else 64).
    #[arg(long)]
    pub channels: Option<usize>,
    /// BEV grid cells per side (covering +-50 m).
    #[arg(long, default_value_t = 200)]
    pub grid: usize,
    /// Seed of the scenes and of the open-loop arrival process.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The server's Prometheus endpoint (default http://HOST:9090/metrics, HOST from --addr).
    #[arg(long)]
    pub metrics_url: Option<String>,
    /// Do not read the server's metrics.
    #[arg(long, conflicts_with = "metrics_url")]
    pub no_metrics: bool,
    /// Write every number, the command line, commit, hardware and model as JSON.
    #[arg(long)]
    pub json_out: Option<PathBuf>,
    /// Write the latency-vs-throughput chart (PNG).
    #[arg(long)]
    pub plot_out: Option<PathBuf>,
    /// No live progress line on stderr.
    #[arg(long)]
    pub no_progress: bool,
}

impl LoadtestArgs {
    fn levels(&self) -> anyhow::Result<Vec<LoadMode>> {
        if let Some(c) = self.concurrency.iter().find(|c| **c == 0) {
            bail!("--concurrency values must be at least 1 (got {c})");
        }
        if let Some(r) = self.rate.iter().find(|r| !(r.is_finite() && **r > 0.0)) {
            bail!("--rate values must be positive (got {r})");
        }
        let mut c = self.concurrency.clone();
        if c.is_empty() && self.rate.is_empty() {
            c = vec![1, 2, 4, 8, 16];
        }
        Ok(c.into_iter()
            .map(|concurrency| LoadMode::Closed { concurrency })
            .chain(self.rate.iter().map(|&rate| LoadMode::Open { rate }))
            .collect())
    }

    fn validate(&self) -> anyhow::Result<()> {
        if !(self.duration_s.is_finite() && self.duration_s > 0.0) {
            bail!("--duration-s must be positive");
        }
        if !(self.warmup_s.is_finite() && self.warmup_s >= 0.0) {
            bail!("--warmup-s must be >= 0");
        }
        if !(self.request_limit_s.is_finite() && self.request_limit_s > 0.0) {
            bail!("--request-limit-s must be positive");
        }
        if self.connections == 0 || self.scenes == 0 || self.max_in_flight == 0 {
            bail!("--connections, --scenes and --max-in-flight must be at least 1");
        }
        if self.timeout_ms == Some(0) {
            bail!("--timeout-ms must be at least 1");
        }
        Ok(())
    }
}

/// Prints the live status line on stderr until `stop` is set.
fn spawn_progress(
    live: Arc<loadtest::Live>,
    stop: tokio::sync::watch::Receiver<bool>,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut stop = stop;
        while !*stop.borrow() {
            eprint!("\r{}\x1b[K", live.status_line());
            tokio::select! {
                _ = stop.changed() => {},
                _ = tokio::time::sleep(Duration::from_millis(250)) => {},
            }
        }
        eprint!("\r\x1b[K");
    })
}

pub fn loadtest(args: LoadtestArgs) -> anyhow::Result<()> {
    args.validate()?;
    let levels = args.levels()?;
    let env = Environment::detect();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")?;
    rt.block_on(async move {
        let target = Target::connect(&args.addr, args.connections, None).await?;
        let info = target.model_info().await?;
        let model = ModelSummary::from(&info);

        // Server metrics: an explicit URL must work; the default one is optional.
        let metrics_url = if args.no_metrics {
            None
        } else {
            let (url, explicit) = match &args.metrics_url {
                Some(u) => (Some(u.clone()), true),
                None => (loadtest::default_metrics_url(&args.addr), false),
            };
            match url {
                Some(u) => match loadtest::prom::scrape(&u, Duration::from_secs(5)).await {
                    Ok(_) => Some(u),
                    Err(e) if explicit => return Err(e.context(format!("reading {u}"))),
                    Err(e) => {
                        eprintln!(
                            "warning: no server metrics ({e:#}); pass --metrics-url to read them"
                        );
                        None
                    }
                },
                None => None,
            }
        };
        let target = target.with_metrics_url(metrics_url.clone());

        let scenes_cfg = SceneConfig {
            count: args.scenes,
            channels: args.channels.unwrap_or(match info.expected_channels {
                0 => 64,
                c => c as usize,
            }),
            grid: args.grid,
            seed: args.seed,
        };
        let t = Instant::now();
        eprintln!(
            "generating {} synthetic requests ({g} x {g} x {} f16) ...",
            scenes_cfg.count,
            scenes_cfg.channels,
            g = scenes_cfg.grid
        );
        let sc = scenes_cfg.clone();
        let scenes = tokio::task::spawn_blocking(move || loadtest::generate_scenes(&sc))
            .await
            .context("scene generation")??;
        let bytes = scenes
            .iter()
            .map(|r| r.bev.as_ref().map_or(0, |b| b.data.len()))
            .sum::<usize>()
            / scenes.len();
        eprintln!(
            "  done in {:.1} s ({:.1} MB of tensor per request)",
            t.elapsed().as_secs_f64(),
            bytes as f64 / 1e6
        );

        let cfg = LoadTestConfig {
            addr: args.addr.clone(),
            metrics_url,
            connections: target.connections(),
            levels,
            duration_s: args.duration_s,
            warmup_s: args.warmup_s,
            timeout_ms: args.timeout_ms,
            request_limit_s: args.request_limit_s,
            max_requests: args.max_requests,
            max_in_flight: args.max_in_flight,
            seed: args.seed,
            scenes: scenes_cfg,
        };
        let per_level = cfg.duration_s + cfg.warmup_s;
        eprintln!(
            "target {} ({} connection{}), model {} ({}), {} levels x {:.1} s",
            cfg.addr,
            cfg.connections,
            if cfg.connections == 1 { "" } else { "s" },
            model.model_id,
            model.planner,
            cfg.levels.len(),
            per_level
        );

        let live = Arc::new(loadtest::Live::default());
        let tty = std::io::stderr().is_terminal() && !args.no_progress;
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let progress = tty.then(|| spawn_progress(live.clone(), stop_rx));
        let res = loadtest::run(&cfg, &target, &scenes, Some(&live), |l| {
            eprintln!(
                "{}[level {}/{}] {:<9} sent={} ok={} err={}  ok/s={:.2}  p50={} p99={} ms (OK)",
                if tty { "\r\x1b[K" } else { "" },
                l.index,
                cfg.levels.len(),
                l.label,
                l.sent,
                l.ok,
                l.errors,
                l.achieved_ok_rps,
                report::fmt_ms(l.latency_ok.p50_ms),
                report::fmt_ms(l.latency_ok.p99_ms),
            );
        })
        .await;
        let _ = stop_tx.send(true);
        if let Some(p) = progress {
            let _ = p.await;
        }
        let levels = res?;

        println!();
        println!(
            "bevvlm loadtest: {}  model {} ({})  commit {}{}  nproc {}",
            cfg.addr,
            model.model_id,
            model.planner,
            env.git_commit.as_deref().map_or("unknown", |c| &c[..c.len().min(12)]),
            if env.git_dirty == Some(true) {
                " (dirty)"
            } else {
                ""
            },
            env.nproc,
        );
        println!(
            "{} x {} x {} f16 requests ({} distinct), {} connection(s), warm-up {} s, measured {} s per level, grpc-timeout {}",
            cfg.scenes.grid,
            cfg.scenes.grid,
            cfg.scenes.channels,
            cfg.scenes.count,
            cfg.connections,
            report::fmt_num(cfg.warmup_s),
            report::fmt_num(cfg.duration_s),
            cfg.timeout_ms.map_or("none".into(), |t| format!("{t} ms")),
        );
        println!("command: {}", env.command_line.join(" "));
        println!();
        print!("{}", report::client_table(&levels));
        if cfg.metrics_url.is_some() {
            println!();
            println!(
                "server side ({}): means in ms; plan = one planner call (a batch); prep = decode+pca+render; depth = max sampled queue depth",
                cfg.metrics_url.as_deref().unwrap_or("")
            );
            print!("{}", report::server_table(&levels));
        }
        for l in &levels {
            if l.recorded() != l.sent {
                eprintln!(
                    "warning: level {}: {} sent but {} outcomes recorded",
                    l.label,
                    l.sent,
                    l.recorded()
                );
            }
        }

        let subtitle = format!(
            "{} | {} conn | {}x{}x{} f16 | {} s/level | nproc {} | {}",
            model.model_id,
            cfg.connections,
            cfg.scenes.grid,
            cfg.scenes.grid,
            cfg.scenes.channels,
            report::fmt_num(cfg.duration_s),
            env.nproc,
            env.git_commit.as_deref().map_or("unknown", |c| &c[..c.len().min(10)]),
        );
        let report = Report {
            environment: env,
            model,
            config: cfg,
            levels,
        };
        if let Some(p) = &args.json_out {
            let json = serde_json::to_string_pretty(&report)?;
            std::fs::write(p, json + "\n").with_context(|| format!("writing {}", p.display()))?;
            println!("\nwrote {}", p.display());
        }
        if let Some(p) = &args.plot_out {
            loadtest::plot::save_png(&loadtest::latency_chart(&report.levels, &subtitle), p)?;
            println!("wrote {}", p.display());
        }
        Ok(())
    })
}
