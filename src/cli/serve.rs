//! `serve` and `demo`.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;

use crate::api::Limits;
use crate::batcher::BatcherConfig;
use crate::planner::Planner;
use crate::planner::baseline::{ConstantVelocity, LaneFollow};
use crate::planner::vlm::VlmPlanner;
use crate::scene::Extent;
use crate::scene::render::RenderConfig;
use crate::server::{self, ServerConfig};

/// Which planner the server runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum PlannerKind {
    /// The Qwen2.5-VL planner from `--model` (or the embedded default model) if one is found,
    /// else the lane-follow baseline (with a warning).
    Auto,
    /// The Qwen2.5-VL planner from `--model` (or the embedded default model).
    Vlm,
    /// Baseline: follow the nearest lane centerline at the current speed.
    LaneFollow,
    /// Baseline: extrapolate the ego velocity.
    ConstantVelocity,
}

/// How the VLM's many-row CPU matmuls (vision tower, prefill) run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum CpuMatmul {
    /// bf16 where the CPU has AMX (Sapphire Rapids or later) or AVX512-BF16 (Zen 4 / 5,
    /// Cooper Lake), f32 elsewhere.
    Auto,
    /// f32 throughout (matches the `transformers` reference to 1e-4).
    F32,
    /// bf16 inputs with f32 accumulation, on AMX tiles or else AVX512-BF16 dot products;
    /// decode steps stay f32. An error on CPUs with neither. (`amx-bf16` is the older name.)
    #[value(alias = "amx-bf16")]
    Bf16,
}

/// The model directory shipped in the repository (the embedded default model).
pub const EMBEDDED_MODEL_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/models/default");

/// A loaded planner with the render settings and PCA basis it needs.
pub struct LoadedPlanner {
    pub planner: Arc<dyn Planner>,
    pub render: Option<RenderConfig>,
    pub pca_basis: Option<PathBuf>,
}

/// Server settings shared by `serve` and `demo`.
#[derive(clap::Args, Clone, Debug)]
pub struct PlannerArgs {
    /// TOML file of settings: keys are these flags' long names (`max-batch-size = 4`).
    /// Precedence: flag, then environment variable, then this file, then the default.
    #[arg(long, env = "BEVVLM_CONFIG", value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Planner to serve.
    #[arg(long, env = "BEVVLM_PLANNER", value_enum, default_value = "auto")]
    pub planner: PlannerKind,
    /// Qwen2.5-VL model directory (Hugging Face checkpoint + bevvlm.json). Default: the
    /// embedded model shipped in the repository (models/default).
    #[arg(long, env = "BEVVLM_MODEL")]
    pub model: Option<PathBuf>,
    /// Activation and dense-weight dtype for the VLM: f32, or bf16 / f16 on a GPU (refused on
    /// the CPU, where candle's half-precision ops are 5-15x slower; see --weights bf16).
    #[arg(long, env = "BEVVLM_DTYPE", default_value = "f32")]
    pub dtype: String,
    /// Device for the VLM: cpu, or cuda / cuda:N (needs a build with `--features cuda`).
    #[arg(long, env = "BEVVLM_DEVICE", default_value = "cpu")]
    pub device: String,
    /// Frozen PCA basis (safetensors written by `fit-pca`); default: the model's own basis;
    /// without any, PCA is fitted per frame (flagged in responses).
    #[arg(long, env = "BEVVLM_PCA_BASIS")]
    pub pca_basis: Option<PathBuf>,
    /// Side of the BEV-HD map image in pixels (a multiple of 28; 448 = 256 image tokens).
    /// Default: the model's `image_size`, or 448 for baselines.
    #[arg(long, env = "BEVVLM_IMAGE_SIZE")]
    pub image_size: Option<u32>,
    /// Half-extent of the image around the ego, metres. Default: the model's, or 50.
    #[arg(long, env = "BEVVLM_EXTENT_M")]
    pub extent_m: Option<f64>,
    /// Largest accepted request message, bytes (default fits a 200x200x512 f32 tensor).
    #[arg(long, env = "BEVVLM_MAX_MESSAGE_BYTES", default_value_t = 100 * 1024 * 1024)]
    pub max_message_bytes: usize,
    /// Largest accepted BEV grid side (rows or cols).
    #[arg(long, env = "BEVVLM_MAX_GRID_DIM", default_value_t = 1024)]
    pub max_grid_dim: usize,
    /// Largest accepted BEV channel count.
    #[arg(long, env = "BEVVLM_MAX_CHANNELS", default_value_t = 1024)]
    pub max_channels: usize,
    /// Largest accepted number of map elements.
    #[arg(long, env = "BEVVLM_MAX_MAP_ELEMENTS", default_value_t = 2000)]
    pub max_map_elements: usize,
    /// Largest batch the planner runs in one forward pass (1 = no batching).
    #[arg(long, env = "BEVVLM_MAX_BATCH_SIZE", default_value_t = 8)]
    pub max_batch_size: usize,
    /// Static batches (Triton semantics: a batch runs to its end while new requests wait)
    /// instead of continuous batching (requests join the running decode batch between
    /// steps); planners without step-wise decoding always run static batches.
    #[arg(long, env = "BEVVLM_STATIC_BATCHING")]
    pub static_batching: bool,
    /// Continuous batching: no new request joins while the running sequences hold this many
    /// tokens in their KV caches (0 = no limit; `--max-batch-size` bounds the sequences).
    #[arg(long, env = "BEVVLM_MAX_BATCH_TOKENS", default_value_t = 0)]
    pub max_batch_tokens: usize,
    /// Continuous batching: prompt tokens of joining requests fed per decoder step while
    /// others decode (chunked prefill; a lone request's prompt still goes in one forward).
    /// Bounds how long a join holds up the running batch; 0 prefills a joiner at once.
    #[arg(long, env = "BEVVLM_PREFILL_CHUNK_TOKENS",
          default_value_t = crate::planner::vlm::DEFAULT_PREFILL_CHUNK)]
    pub prefill_chunk_tokens: usize,
    /// Longest the oldest queued request waits for a fuller batch, milliseconds.
    #[arg(long, env = "BEVVLM_MAX_QUEUE_DELAY_MS", default_value_t = 5)]
    pub max_queue_delay_ms: u64,
    /// Requests that may wait at once; more get RESOURCE_EXHAUSTED immediately.
    #[arg(long, env = "BEVVLM_QUEUE_CAPACITY", default_value_t = 64)]
    pub queue_capacity: usize,
    /// Threads of the model's compute pool (0 = one per core).
    #[arg(long, env = "BEVVLM_COMPUTE_THREADS", default_value_t = 0)]
    pub compute_threads: usize,
    /// OS `nice` value of the compute threads (0-19). Above 0 the network path preempts model
    /// compute, so rejections and health checks stay fast under load; 0 disables.
    #[arg(long, env = "BEVVLM_COMPUTE_NICE", default_value_t = 10)]
    pub compute_nice: i32,
    /// Longest a Plan / Render request body may take to arrive after its headers,
    /// milliseconds; a slower or stalled upload is answered DEADLINE_EXCEEDED and counted
    /// (`bevvlm_upload_timeouts_total`).
    #[arg(long, env = "BEVVLM_UPLOAD_TIMEOUT_MS", default_value_t = 10_000)]
    pub upload_timeout_ms: u64,
    /// Plan / Render request bodies one connection may have arriving at once; more are
    /// refused with RESOURCE_EXHAUSTED (so stalled uploads cannot hold the server).
    #[arg(long, env = "BEVVLM_MAX_UPLOADS_PER_CONNECTION", default_value_t = 32)]
    pub max_uploads_per_connection: usize,
    /// Vision-tower and prefill matmuls on CPU: auto (bf16 on AMX or AVX512-BF16 where the
    /// CPU has either, else f32), f32, or bf16 (an error with neither).
    #[arg(long, env = "BEVVLM_CPU_MATMUL", value_enum, default_value = "auto")]
    pub cpu_matmul: CpuMatmul,
    /// Weights: dense (as --dtype); int8 (the language model in Q8_0-like blocks quantized at
    /// load, ~4x fewer bytes per decode step and in memory); int4 (Q4_0-like 4-bit blocks,
    /// ~7x fewer, with ~16x int8's rounding error); bf16 (the checkpoint's bf16 values held as
    /// they are, vision tower included, f32 arithmetic: half of f32's memory and decode
    /// bytes). int8, int4 and bf16: CPU and --dtype f32 only.
    #[arg(long, env = "BEVVLM_WEIGHTS", value_enum, default_value = "dense")]
    pub weights: crate::runtime::WeightFormat,
    /// Prefill with --weights int8 / int4.
    #[arg(long, env = "BEVVLM_INT8_PREFILL", value_enum, default_value = "int8")]
    pub int8_prefill: crate::kernels::q8::Int8Prefill,
}

impl PlannerArgs {
    /// The model directory to use: `--model`, else the embedded one if it exists.
    fn model_dir(&self) -> Option<PathBuf> {
        self.model.clone().or_else(|| {
            let d = PathBuf::from(EMBEDDED_MODEL_DIR);
            d.join("config.json").exists().then_some(d)
        })
    }

    /// Loads the selected planner (the VLM takes a while: weights, tokenizer, grammar index).
    pub fn load(&self) -> anyhow::Result<LoadedPlanner> {
        let baseline = |p: Arc<dyn Planner>| LoadedPlanner {
            planner: p,
            render: None,
            pca_basis: None,
        };
        let kind = match (self.planner, self.model_dir()) {
            (PlannerKind::Auto, None) => {
                tracing::warn!(
                    "no model directory (--model) and no embedded model at {EMBEDDED_MODEL_DIR}: \
                     serving the lane-follow baseline"
                );
                PlannerKind::LaneFollow
            }
            (PlannerKind::Auto, Some(_)) => PlannerKind::Vlm,
            (k, _) => k,
        };
        Ok(match kind {
            PlannerKind::LaneFollow => baseline(Arc::new(LaneFollow)),
            PlannerKind::ConstantVelocity => baseline(Arc::new(ConstantVelocity)),
            PlannerKind::Vlm | PlannerKind::Auto => {
                let dir = self
                    .model_dir()
                    .context("--planner vlm needs --model DIR (no embedded model found)")?;
                let dtype = crate::runtime::parse_dtype(&self.dtype)?;
                let device = crate::runtime::parse_device(&self.device)?;
                crate::runtime::check_cli_dtype(dtype, &device)?;
                let backend = crate::kernels::amx::configure(match self.cpu_matmul {
                    CpuMatmul::Auto => None,
                    CpuMatmul::F32 => Some(false),
                    CpuMatmul::Bf16 => Some(true),
                })
                .map_err(anyhow::Error::msg)
                .context("--cpu-matmul bf16")?;
                tracing::info!(
                    cpu_matmul = backend.map_or("f32", |b| b.name()),
                    "vision and prefill matmuls"
                );
                crate::kernels::q8::set_int8_prefill(self.int8_prefill);
                if matches!(
                    self.weights,
                    crate::runtime::WeightFormat::Int8 | crate::runtime::WeightFormat::Int4
                ) {
                    let vnni = self.int8_prefill == crate::kernels::q8::Int8Prefill::Int8
                        && crate::kernels::q8mm::available();
                    tracing::info!(
                        int8_prefill = if vnni {
                            "int8 x int8 (avx512-vnni)"
                        } else {
                            "dequantized"
                        },
                        "int8 prefill"
                    );
                }
                let t = std::time::Instant::now();
                let mut vlm = VlmPlanner::load_with(&dir, dtype, &device, self.weights)
                    .with_context(|| format!("loading the model from {}", dir.display()))?;
                vlm.set_prefill_chunk(self.prefill_chunk_tokens);
                let cfg = vlm.config().clone();
                tracing::info!(model = %dir.display(), model_id = %cfg.model_id,
                    weights = ?self.weights, secs = t.elapsed().as_secs_f64(), "model loaded");
                LoadedPlanner {
                    pca_basis: vlm.pca_basis_path(),
                    render: Some(vlm.render_config()),
                    planner: Arc::new(vlm),
                }
            }
        })
    }

    /// Server settings for a loaded planner: a model's own image size, extent and PCA basis
    /// apply unless overridden by flags.
    pub fn config(
        &self,
        loaded: &LoadedPlanner,
        grpc_addr: SocketAddr,
        metrics_addr: Option<SocketAddr>,
    ) -> ServerConfig {
        let model_render = loaded.render.unwrap_or_default();
        let mut limits = Limits {
            max_message_bytes: self.max_message_bytes,
            max_map_elements: self.max_map_elements,
            ..Default::default()
        };
        limits.tensor.max_dim = self.max_grid_dim;
        limits.tensor.max_channels = self.max_channels;
        ServerConfig {
            grpc_addr,
            metrics_addr,
            limits,
            render: RenderConfig {
                image_size: self.image_size.unwrap_or(model_render.image_size),
                extent: self
                    .extent_m
                    .map(Extent::square)
                    .unwrap_or(model_render.extent),
            },
            pca_basis: self.pca_basis.clone().or_else(|| loaded.pca_basis.clone()),
            batching: BatcherConfig {
                max_batch_size: self.max_batch_size.max(1),
                max_queue_delay: Duration::from_millis(self.max_queue_delay_ms),
                queue_capacity: self.queue_capacity.max(1),
                continuous: !self.static_batching,
                max_batch_tokens: self.max_batch_tokens,
                ..Default::default()
            },
            compute_threads: self.compute_threads,
            compute_nice: self.compute_nice,
            uploads: crate::server::admission::UploadPolicy {
                timeout: Duration::from_millis(self.upload_timeout_ms.max(1)),
                max_per_connection: self.max_uploads_per_connection.max(1),
            },
            ..Default::default()
        }
    }
}

#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    /// gRPC listen address.
    #[arg(long, env = "BEVVLM_GRPC_ADDR", default_value = "0.0.0.0:50051")]
    pub grpc_addr: SocketAddr,
    /// Prometheus `/metrics` HTTP listen address.
    #[arg(long, env = "BEVVLM_METRICS_ADDR", default_value = "0.0.0.0:9090")]
    pub metrics_addr: SocketAddr,
    /// Seconds to finish in-flight requests after SIGTERM / SIGINT.
    #[arg(long, env = "BEVVLM_DRAIN_TIMEOUT_S", default_value_t = 20)]
    pub drain_timeout_s: u64,
    /// PEM certificate chain (leaf first): serve gRPC over TLS. Needs --tls-key. The metrics
    /// endpoint stays plaintext.
    #[arg(long, env = "BEVVLM_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert (PKCS#8, PKCS#1 or SEC1).
    #[arg(long, env = "BEVVLM_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA bundle: require client certificates signed by it (mTLS). Needs --tls-cert.
    #[arg(long, env = "BEVVLM_TLS_CLIENT_CA", requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
    #[command(flatten)]
    pub planner: PlannerArgs,
}

impl ServeArgs {
    /// The TLS settings from --tls-cert / --tls-key / --tls-client-ca (read and checked now).
    pub fn tls(&self) -> anyhow::Result<Option<server::TlsConfig>> {
        match (&self.tls_cert, &self.tls_key) {
            (None, None) => Ok(None),
            (Some(cert), Some(key)) => Ok(Some(server::TlsConfig::from_files(
                cert,
                key,
                self.tls_client_ca.as_deref(),
            )?)),
            _ => anyhow::bail!("--tls-cert and --tls-key go together"),
        }
    }
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    server::memory::tune_allocator();
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")
}

/// Resolves on SIGTERM or SIGINT.
async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        let mut term = signal(SignalKind::terminate()).expect("SIGTERM handler");
        tokio::select! {
            _ = term.recv() => {},
            _ = tokio::signal::ctrl_c() => {},
        }
    }
    #[cfg(not(unix))]
    let _ = tokio::signal::ctrl_c().await;
}

pub fn serve(args: ServeArgs) -> anyhow::Result<()> {
    // TLS files are read before the (possibly slow) model load so a typo fails at once.
    let tls = args.tls()?;
    runtime()?.block_on(async {
        let loaded = args.planner.load()?;
        let mut cfg = args
            .planner
            .config(&loaded, args.grpc_addr, Some(args.metrics_addr));
        cfg.drain_timeout = Duration::from_secs(args.drain_timeout_s);
        cfg.tls = tls;
        let handle = server::start(cfg, loaded.planner).await?;
        tracing::info!(
            grpc = %handle.grpc_addr,
            metrics = ?handle.metrics_addr,
            model_id = %handle.engine.info().model_id,
            "listening (NOT_SERVING until warmed up)"
        );
        shutdown_signal().await;
        handle.shutdown().await?;
        Ok(())
    })
}

#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// Directory for the PNGs (predicted trajectory green, ground truth orange).
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Seed of the synthetic scenes (one per scenario type).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Channels of the synthetic BEV tensors.
    #[arg(long, default_value_t = 64)]
    pub channels: usize,
    #[command(flatten)]
    pub planner: PlannerArgs,
}

pub fn demo(args: DemoArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let loaded = args.planner.load()?;
        let cfg = args.planner.config(
            &loaded,
            ([127, 0, 0, 1], 0).into(),
            Some(([127, 0, 0, 1], 0).into()),
        );
        let handle = server::start(cfg, loaded.planner).await?;
        handle.wait_ready().await?;
        let addr = format!("http://{}", handle.grpc_addr);
        println!(
            "server on {} (metrics http://{}/metrics), planner {}",
            addr,
            handle
                .metrics_addr
                .map(|a| a.to_string())
                .unwrap_or_default(),
            handle.engine.info().model_id
        );
        std::fs::create_dir_all(&args.out)
            .with_context(|| format!("creating {}", args.out.display()))?;
        let mut client = super::client::connect(&addr).await?;
        let info = client
            .get_model_info(crate::proto::GetModelInfoRequest {})
            .await?
            .into_inner();
        let synth = crate::synth::SynthConfig {
            channels: args.channels,
            ..Default::default()
        };
        synth.validate()?;
        for (i, kind) in crate::synth::ScenarioKind::ALL.iter().enumerate() {
            let rec = crate::synth::generate(*kind, args.seed + i as u64, &synth);
            let png = args.out.join(format!("{}.png", rec.scene_id));
            let resp = super::client::plan_and_draw(&mut client, &info, &rec, Some(&png)).await?;
            super::client::print_plan(&rec, &resp);
            println!("  -> {}", png.display());
        }
        handle.shutdown().await?;
        Ok(())
    })
}
