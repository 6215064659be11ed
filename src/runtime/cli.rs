//! `generate`: one image + one prompt through the model's chat template, greedy by default.

use std::path::PathBuf;

use anyhow::Context;

use super::{GenerateOptions, Generation, Qwen25VL, Sampling, parse_device, parse_dtype};

/// Arguments of the `generate` subcommand.
#[derive(Debug, Clone, clap::Args)]
pub struct GenerateArgs {
    /// Checkpoint directory (config.json, safetensors, tokenizer.json, ...).
    #[arg(long, value_name = "DIR")]
    pub model: PathBuf,
    /// Input image (PNG).
    #[arg(long, value_name = "FILE")]
    pub image: PathBuf,
    /// User prompt (the chat template adds the system turn and the image).
    #[arg(long)]
    pub prompt: String,
    /// Maximum number of generated tokens.
    #[arg(long, default_value_t = 64)]
    pub max_new_tokens: usize,
    /// Print one JSON object (token_ids, text, prompt_token_ids, first_logits, timings).
    #[arg(long)]
    pub json: bool,
    /// Activation and dense-weight dtype: f32, or bf16 / f16 on a GPU (refused on the CPU,
    /// where candle's half-precision ops are slow; see --weights bf16).
    #[arg(long, default_value = "f32")]
    pub dtype: String,
    /// Weights: dense (as --dtype), int8 / int4 (language model quantized at load) or bf16
    /// (held as stored, f32 arithmetic); int8, int4 and bf16 need the CPU and --dtype f32.
    #[arg(long, value_enum, default_value = "dense")]
    pub weights: super::WeightFormat,
    /// Device: cpu, or cuda / cuda:N with the `cuda` feature.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Sampling temperature; 0 (the default) is greedy.
    #[arg(long, default_value_t = 0.0)]
    pub temperature: f32,
    /// Nucleus size for sampling.
    #[arg(long, default_value_t = 1.0)]
    pub top_p: f32,
    /// Seed for sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Do not stop at the end-of-turn tokens (always generate max_new_tokens).
    #[arg(long)]
    pub ignore_eos: bool,
}

/// The `--json` output: token_ids, text, prompt_token_ids (after image-pad expansion),
/// first_logits, stopped, timings.
pub fn generation_json(g: &Generation) -> serde_json::Value {
    serde_json::json!({
        "token_ids": g.token_ids,
        "text": g.text,
        "prompt_token_ids": g.prompt_token_ids,
        "first_logits": g.first_logits,
        "stopped": g.stopped,
        "timings": {
            "vision_ms": g.timings.vision_ms,
            "prefill_ms": g.timings.prefill_ms,
            "decode_ms": g.timings.decode_ms,
            "tokenize_ms": g.timings.tokenize_ms,
        },
    })
}

/// Arguments of the `quantize` subcommand.
#[derive(Debug, Clone, clap::Args)]
pub struct QuantizeArgs {
    /// Checkpoint directory; the file (`bevvlm-int8.safetensors` or
    /// `bevvlm-int4.safetensors`) is written into it.
    #[arg(long, value_name = "DIR")]
    pub model: PathBuf,
    /// Which blocks to save: int8 or int4 (what `--weights` of that name then loads; the
    /// other formats are refused).
    #[arg(long, value_enum, default_value = "int8")]
    pub weights: super::WeightFormat,
}

/// Runs the `quantize` subcommand.
pub fn run_quantize(args: QuantizeArgs) -> anyhow::Result<()> {
    let t = std::time::Instant::now();
    let (path, bytes, n) = Qwen25VL::save_quantized(&args.model, args.weights)
        .with_context(|| format!("quantizing {}", args.model.display()))?;
    println!(
        "{}: {n} {} matrices, {:.2} GiB, in {:.1} s",
        path.display(),
        args.weights.name(),
        bytes as f64 / (1u64 << 30) as f64,
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Runs the `generate` subcommand.
pub fn run_generate(args: GenerateArgs) -> anyhow::Result<()> {
    let dtype = parse_dtype(&args.dtype)?;
    let device = parse_device(&args.device)?;
    super::check_cli_dtype(dtype, &device)?;
    let t_load = std::time::Instant::now();
    let model = Qwen25VL::load_with(&args.model, dtype, &device, args.weights)
        .with_context(|| format!("loading the model from {}", args.model.display()))?;
    let load_s = t_load.elapsed().as_secs_f64();
    let image = image::open(&args.image)
        .with_context(|| format!("reading {}", args.image.display()))?
        .to_rgb8();
    let sampling = if args.temperature > 0.0 {
        Sampling::Sample {
            temperature: args.temperature,
            top_p: args.top_p,
            seed: args.seed,
        }
    } else {
        Sampling::Greedy
    };
    let opts = GenerateOptions {
        max_new_tokens: args.max_new_tokens,
        sampling,
        stop_tokens: if args.ignore_eos { Some(vec![]) } else { None },
        return_step_logits: false,
        // No logits processor here, so nothing is ever forced.
        jump_forward: false,
        prefill_chunk: 0,
    };
    let g = model.generate(&image, &args.prompt, &opts)?;
    if args.json {
        println!("{}", generation_json(&g));
    } else {
        println!("{}", g.text);
        eprintln!(
            "loaded in {load_s:.1} s; {} prompt tokens, {} generated; vision {:.1} ms, prefill \
             {:.1} ms, decode {:.1} ms",
            g.prompt_token_ids.len(),
            g.token_ids.len(),
            g.timings.vision_ms,
            g.timings.prefill_ms,
            g.timings.decode_ms
        );
    }
    Ok(())
}
