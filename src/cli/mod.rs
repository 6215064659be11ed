//! The command line: one binary, one subcommand per job. Every setting has a flag and, for the
//! server, an environment variable (12-factor); `--help` lists them with defaults.

mod client;
mod config_file;
mod eval;
pub mod export;
mod loadtest;
mod offline;
mod serve;

use std::process::ExitCode;

use clap::{CommandFactory, Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "bevvlm",
    version,
    about = "BEV-VLM trajectory planning service"
)]
struct Cli {
    /// Log format: human or json.
    #[arg(
        long,
        global = true,
        env = "BEVVLM_LOG_FORMAT",
        default_value = "human"
    )]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum LogFormat {
    Human,
    Json,
}

#[derive(Subcommand)]
enum Command {
    /// Run the gRPC server.
    Serve(serve::ServeArgs),
    /// Start a server on loopback, plan synthetic scenes through it, print and draw the results.
    Demo(serve::DemoArgs),
    /// Send one scene to a server and print the waypoints.
    Plan(client::PlanArgs),
    /// Render a scene's BEV-HD map to PNG, offline (no server, no model).
    Render(offline::RenderArgs),
    /// Write a synthetic dataset.
    Synth(offline::SynthArgs),
    /// Fit a frozen PCA basis over a dataset.
    FitPca(offline::FitPcaArgs),
    /// Export scenes as a multimodal SFT set (BEV-HD map PNGs + sharegpt JSONL).
    ExportSft(export::ExportSftArgs),
    /// Load-test a server: closed-loop concurrency sweep and/or open-loop Poisson rates, with
    /// latency percentiles, status codes and the server's queue / batch metrics per level.
    Loadtest(loadtest::LoadtestArgs),
    /// Evaluate a planner on a dataset: L2 and collision rate (ST-P3 and UniAD conventions),
    /// against the baselines on the same scenes.
    Eval(eval::EvalArgs),
    /// Run a Qwen2.5-VL checkpoint on one image and prompt (greedy), e.g. to check parity.
    Generate(crate::runtime::cli::GenerateArgs),
    /// Quantize a checkpoint's language model to int8 (or int4) once and save the blocks
    /// beside it (`bevvlm-int8.safetensors`, `bevvlm-int4.safetensors`): later `--weights
    /// int8` (`int4`) loads map them instead of quantizing (seconds instead of tens of
    /// seconds at 3B).
    Quantize(crate::runtime::cli::QuantizeArgs),
}

/// Logs go to stderr; `RUST_LOG` overrides `default_level`.
fn init_tracing(format: LogFormat, default_level: &str) {
    use tracing_subscriber::EnvFilter;
    let filter =
        EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default_level));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Human => builder.try_init(),
        LogFormat::Json => builder.json().try_init(),
    };
}

/// Entry point of the binary.
pub fn main() -> ExitCode {
    let argv = match config_file::merge(&Cli::command(), std::env::args_os().collect()) {
        Ok(a) => a,
        Err(e) => {
            eprintln!("error: {e:#}");
            return ExitCode::from(2);
        }
    };
    let cli = Cli::parse_from(argv);
    // The demo prints its own results; the server's per-request logs would drown them.
    let level = match cli.command {
        Command::Demo(_) | Command::Eval(_) => "warn",
        _ => "info",
    };
    init_tracing(cli.log_format, level);
    let res = match cli.command {
        Command::Serve(a) => serve::serve(a),
        Command::Demo(a) => serve::demo(a),
        Command::Plan(a) => client::plan(a),
        Command::Render(a) => offline::render(a),
        Command::Synth(a) => offline::synth(a),
        Command::FitPca(a) => offline::fit_pca(a),
        Command::ExportSft(a) => export::export_sft(a),
        Command::Loadtest(a) => loadtest::loadtest(a),
        Command::Eval(a) => eval::eval(a),
        Command::Generate(a) => crate::runtime::cli::run_generate(a),
        Command::Quantize(a) => crate::runtime::cli::run_quantize(a),
    };
    match res {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Where a command takes its scene from: a record file or a freshly generated synthetic scene.
#[derive(clap::Args, Clone, Debug)]
pub struct SceneSource {
    /// A scene record (`<id>.pb` from `bevvlm synth`).
    #[arg(long, conflicts_with = "synth")]
    pub scene: Option<std::path::PathBuf>,
    /// Generate a synthetic scene instead: KIND[:SEED], e.g. `turn_left:7`.
    #[arg(long)]
    pub synth: Option<String>,
    /// Channels of a generated scene's BEV tensor.
    #[arg(long, default_value_t = 64)]
    pub channels: usize,
}

impl SceneSource {
    pub fn load(&self) -> anyhow::Result<crate::proto::SceneRecord> {
        use anyhow::Context;
        match (&self.scene, &self.synth) {
            (Some(p), _) => Ok(crate::synth::dataset::read_record(p)?),
            (None, spec) => {
                let spec = spec.as_deref().unwrap_or("straight");
                let (kind, seed) = match spec.split_once(':') {
                    Some((k, s)) => (k, s.parse::<u64>().context("seed after ':'")?),
                    None => (spec, 0),
                };
                let kind: crate::synth::ScenarioKind =
                    kind.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
                let cfg = crate::synth::SynthConfig {
                    channels: self.channels,
                    ..Default::default()
                };
                cfg.validate()?;
                Ok(crate::synth::generate(kind, seed, &cfg))
            }
        }
    }
}
