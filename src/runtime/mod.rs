//! The Qwen2.5-VL runtime: everything around the network ([`crate::model`]) that turns an
//! image and a prompt into generated tokens.
//!
//! - [`loader`]: safetensors (sharded, memory-mapped, name variants), tokenizer, chat template,
//!   stop tokens;
//! - [`processor`]: `preprocessor_config.json`, smart_resize, PIL-exact bicubic resize,
//!   normalisation, patch rows;
//! - [`generation`]: options, sampling, the [`LogitsProcessor`] hook;
//! - [`decode`]: choosing each step's tokens, on the host or next to the logits on a GPU;
//! - `generate` (private): the one generation loop, [`Qwen25VL::generate_prepared_batch`]; a
//!   batch of one is the single case;
//! - [`heap`]: glibc settings that keep freed activations for reuse (CPU);
//! - [`cli`]: the `generate` subcommand;
//! - [`testing`]: hooks for tests only (deliberate mistakes, the device pick path on the CPU).
//!
//! Errors: an unusable checkpoint, config, tokenizer or chat template is [`Error::Config`];
//! a failure while running the network is [`Error::Planner`]. Neither is the client's fault.

#![deny(unsafe_code)] // but for the checkpoint's memory maps (`mmap`, `quant_file`)

pub mod cli;
pub mod decode;
mod generate;
pub mod generation;
#[allow(unsafe_code)]
pub mod heap;
pub mod loader;
#[allow(unsafe_code)]
pub mod mmap;
pub mod processor;
#[allow(unsafe_code)]
pub mod quant_file;
#[doc(hidden)]
pub mod testing;

use std::path::Path;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};

pub use decode::PickPath;
pub use generate::{Finished, Joining, RunningBatch};
pub use generation::{Allowed, GenerateOptions, Generation, LogitsProcessor, Sampling, Timings};
pub use processor::{ImageProcessor, PreprocessorConfig, ProcessedImage};

pub use crate::model::WeightFormat;
use crate::model::{Config, Gelu, Load, Qwen25VLModel, RopeIndex};
use crate::{Error, Result};
use loader::{ChatTemplate, TensorPrefixes, cerr, load_err};

/// Parses a dtype name: `f32`, `bf16`, `f16` (also `float32`, `bfloat16`, `float16`).
pub fn parse_dtype(s: &str) -> Result<DType> {
    match s.to_ascii_lowercase().as_str() {
        "f32" | "float32" | "float" => Ok(DType::F32),
        "bf16" | "bfloat16" => Ok(DType::BF16),
        "f16" | "float16" | "half" => Ok(DType::F16),
        other => Err(Error::config(
            "dtype",
            format!("unknown dtype {other:?} (f32, bf16, f16)"),
        )),
    }
}

/// Refuses, for the command line, half-precision activations on the CPU: candle's CPU bf16 /
/// f16 ops run 5-15x slower than f32 (issue 16: 7.3 s vs 0.48 s per decode token at 3B), so
/// nobody would serve that way; `--weights bf16` gives bf16 memory with f32 arithmetic. The
/// library still loads them (the parity tests check their numerics, as a GPU computes them).
pub fn check_cli_dtype(dtype: DType, device: &Device) -> Result<()> {
    if device.is_cpu() && dtype != DType::F32 {
        return Err(Error::config(
            "dtype",
            format!(
                "--dtype {} on the CPU runs candle's generic half-precision ops, 5-15x slower \
                 than f32; use --dtype f32 with --weights bf16 (the checkpoint's bf16 weights \
                 held as they are, f32 arithmetic) or --weights int8, or --dtype bf16 on a GPU",
                dtype.as_str()
            ),
        ));
    }
    Ok(())
}

/// Parses a device name: `cpu`, `cuda` / `cuda:N` (with the `cuda` feature).
pub fn parse_device(s: &str) -> Result<Device> {
    let s = s.to_ascii_lowercase();
    if s == "cpu" {
        return Ok(Device::Cpu);
    }
    if let Some(rest) = s.strip_prefix("cuda") {
        let ordinal = match rest.strip_prefix(':') {
            Some(n) => n
                .parse::<usize>()
                .map_err(|_| Error::config("device", format!("bad ordinal in {s:?}")))?,
            None if rest.is_empty() => 0,
            None => return Err(Error::config("device", format!("unknown device {s:?}"))),
        };
        #[cfg(feature = "cuda")]
        {
            return Device::new_cuda(ordinal).map_err(load_err("device"));
        }
        #[cfg(not(feature = "cuda"))]
        {
            let _ = ordinal;
            return Err(Error::config("device", "built without the `cuda` feature"));
        }
    }
    Err(Error::config(
        "device",
        format!("unknown device {s:?} (cpu, cuda, cuda:N)"),
    ))
}

/// A tokenised prompt with its image.
#[derive(Debug, Clone)]
pub struct PreparedPrompt {
    /// The rendered chat template (one `<|image_pad|>` per image, before expansion).
    pub text: String,
    /// Token ids after image-pad expansion.
    pub input_ids: Vec<u32>,
    /// The preprocessed image.
    pub image: ProcessedImage,
    /// Milliseconds [`Qwen25VL::prepare`] spent preprocessing the image.
    pub preprocess_ms: f64,
    /// Milliseconds it spent rendering the template and tokenising.
    pub tokenize_ms: f64,
}

impl PreparedPrompt {
    /// Adds the preparation to a generation's timings: preprocessing to `vision_ms`, the
    /// template and tokeniser to `tokenize_ms`.
    pub fn add_timings_to(&self, t: &mut Timings) {
        t.vision_ms += self.preprocess_ms;
        t.tokenize_ms += self.tokenize_ms;
    }
}

/// A loaded Qwen2.5-VL: the network with its processor, tokenizer and chat template.
/// Thread-safe: generation takes `&self` and keeps its KV cache local.
pub struct Qwen25VL {
    model: Qwen25VLModel,
    processor: ImageProcessor,
    tokenizer: tokenizers::Tokenizer,
    template: ChatTemplate,
    stop_tokens: Vec<u32>,
    prefixes: TensorPrefixes,
    image_token: String,
    device: Device,
    dtype: DType,
    /// Where decode steps choose their tokens ([`PickPath::for_location`] of `device`).
    pick_path: PickPath,
}

impl Qwen25VL {
    /// Loads a checkpoint directory (config.json, preprocessor_config.json, tokenizer.json,
    /// safetensors, chat template) with weights in `dtype` on `device`.
    pub fn load(dir: &Path, dtype: DType, device: &Device) -> Result<Self> {
        Self::load_with(dir, dtype, device, WeightFormat::Dense)
    }

    /// [`Self::load`] with the language model's linears, LM head and token embedding held in
    /// `weights` (`--weights`): int8 is quantized at load time from the checkpoint, bf16 uses
    /// the checkpoint's bf16 values in place (the vision tower's linears too); both need
    /// `device` cpu and `dtype` f32 (the activations' dtype).
    ///
    /// Int8 / int4 take the blocks saved by [`Self::save_quantized`] (`bevvlm quantize`) when
    /// the directory has them for these checkpoint files, and quantize otherwise.
    pub fn load_with(
        dir: &Path,
        dtype: DType,
        device: &Device,
        weights: WeightFormat,
    ) -> Result<Self> {
        let kind = quant_file::Kind::of(weights);
        Self::load_inner(dir, dtype, device, weights, |maps| match kind {
            Some(kind) => quant_file::attach(maps, dir, kind),
            None => Ok(maps),
        })
        .map(|(m, _)| m)
    }

    /// Quantizes `dir`'s language model as `--weights int8` / `int4` (`weights`) does at load
    /// and saves the blocks beside the checkpoint ([`quant_file::Kind::file_name`]), so that
    /// later loads in that format map them instead. Returns the file, its size and the number
    /// of matrices.
    pub fn save_quantized(
        dir: &Path,
        weights: WeightFormat,
    ) -> Result<(std::path::PathBuf, u64, usize)> {
        let Some(kind) = quant_file::Kind::of(weights) else {
            return Err(Error::config(
                "weights",
                format!(
                    "only int8 and int4 weights are saved, not {}",
                    weights.name()
                ),
            ));
        };
        let (_, maps) = Self::load_inner(dir, DType::F32, &Device::Cpu, weights, |maps| {
            Ok(maps.recording())
        })?;
        let recorded = maps.take_recorded();
        let source = quant_file::fingerprint(maps.files());
        let (path, size) = quant_file::write(dir, kind, &recorded, &source)?;
        Ok((path, size, recorded.len()))
    }

    /// [`Self::load_with`], the checkpoint's maps first given to `prepare` (to attach saved
    /// int8 blocks or record the quantized ones); returns them too.
    fn load_inner(
        dir: &Path,
        dtype: DType,
        device: &Device,
        weights: WeightFormat,
        prepare: impl FnOnce(mmap::MmapWeights) -> Result<mmap::MmapWeights>,
    ) -> Result<(Self, mmap::MmapWeights)> {
        if weights != WeightFormat::Dense && (!device.is_cpu() || dtype != DType::F32) {
            return Err(Error::config(
                "weights",
                format!(
                    "{} weights need --device cpu and --dtype f32 (f32 arithmetic on the CPU \
                     kernels; on a GPU use --weights dense with --dtype bf16)",
                    weights.name()
                ),
            ));
        }
        if device.is_cpu() {
            heap::keep_freed_memory();
        }
        let config = Config::from_file(&dir.join("config.json"))?;
        let pp = dir.join("preprocessor_config.json");
        let pre = if pp.exists() {
            PreprocessorConfig::from_file(&pp)?
        } else {
            PreprocessorConfig::default()
        };
        if pre.patch_size != config.vision.patch_size
            || pre.merge_size != config.vision.spatial_merge_size
            || pre.temporal_patch_size != config.vision.temporal_patch_size
        {
            return Err(Error::config(
                "preprocessor_config.json",
                "patch / merge / temporal sizes differ from config.json's vision_config",
            ));
        }
        let (vb, names, maps) = loader::mmap_var_builder(dir, dtype, device)?;
        let maps = prepare(maps)?;
        // The dtype the files store the matrices in (from the tensors themselves, not
        // config.json, whose `dtype` fields disagree between writers): int8 quantizes a bf16
        // checkpoint from its bf16 values; bf16 uses them in place.
        let how = Load {
            format: weights,
            stored: maps.matrix_dtype(),
            in_place: Some(&maps),
            round: true,
        };
        let prefixes = loader::detect_prefixes(&names)?;
        let head = if config.text.tie_word_embeddings {
            None
        } else {
            match &prefixes.lm_head {
                Some(p) => Some(vb.pp(p)),
                None => {
                    return Err(Error::config(
                        "model",
                        "tie_word_embeddings is false but the checkpoint has no lm_head.weight",
                    ));
                }
            }
        };
        let model = Qwen25VLModel::load_with(
            vb.pp(&prefixes.vision),
            vb.pp(&prefixes.text),
            head,
            &config,
            how,
        )
        .map_err(load_err(format!("model {}", dir.display())))?;
        let tokenizer = loader::load_tokenizer(dir)?;
        let (tpl, source) = loader::find_chat_template(dir)?;
        let template = ChatTemplate::new(tpl, source)?;
        let stop_tokens = loader::stop_tokens(dir, &config.eos_token_ids, &tokenizer)?;
        let image_token = tokenizer
            .id_to_token(config.image_token_id)
            .ok_or_else(|| Error::config("tokenizer.json", "has no token for image_token_id"))?;
        let vlm = Qwen25VL {
            model,
            processor: ImageProcessor::new(pre),
            tokenizer,
            template,
            stop_tokens,
            prefixes,
            image_token,
            device: device.clone(),
            dtype,
            pick_path: PickPath::for_location(device.location()),
        };
        Ok((vlm, maps))
    }

    /// The network.
    pub fn network(&self) -> &Qwen25VLModel {
        &self.model
    }

    /// Where decode steps choose their tokens.
    pub fn pick_path(&self) -> PickPath {
        self.pick_path
    }

    pub fn config(&self) -> &Config {
        self.model.config()
    }

    pub fn tokenizer(&self) -> &tokenizers::Tokenizer {
        &self.tokenizer
    }

    pub fn image_processor(&self) -> &ImageProcessor {
        &self.processor
    }

    /// The default stop tokens.
    pub fn stop_tokens(&self) -> &[u32] {
        &self.stop_tokens
    }

    /// The naming scheme found in the checkpoint.
    pub fn tensor_prefixes(&self) -> &TensorPrefixes {
        &self.prefixes
    }

    /// Where the chat template came from.
    pub fn template_source(&self) -> loader::TemplateSource {
        self.template.source
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Whether the LM head is tied to the embeddings.
    pub fn is_tied(&self) -> bool {
        self.model.language_model.is_tied()
    }

    /// Renders the chat template for one user turn with one image and `prompt`.
    pub fn render_prompt(&self, prompt: &str) -> Result<String> {
        self.template.render_user_image(prompt)
    }

    /// Preprocesses the image, renders the template, expands the image pad and tokenises.
    pub fn prepare(&self, image: &image::RgbImage, prompt: &str) -> Result<PreparedPrompt> {
        let t0 = Instant::now();
        let img = self.processor.preprocess(image)?;
        let t1 = Instant::now();
        let text = self.render_prompt(prompt)?;
        let input_ids = self.tokenize_with_image(
            &text,
            img.num_tokens(self.config().vision.spatial_merge_size),
        )?;
        Ok(PreparedPrompt {
            text,
            input_ids,
            image: img,
            preprocess_ms: (t1 - t0).as_secs_f64() * 1e3,
            tokenize_ms: t1.elapsed().as_secs_f64() * 1e3,
        })
    }

    /// Tokenises a rendered prompt, expanding its (single) image token to `n_image_tokens`.
    pub fn tokenize_with_image(&self, text: &str, n_image_tokens: usize) -> Result<Vec<u32>> {
        let count = text.matches(self.image_token.as_str()).count();
        if count != 1 {
            return Err(Error::config(
                "prompt template",
                format!("the rendered prompt holds {count} image tokens, expected 1"),
            ));
        }
        let expanded = text.replacen(
            self.image_token.as_str(),
            &self.image_token.repeat(n_image_tokens),
            1,
        );
        let enc = self
            .tokenizer
            .encode(expanded.as_str(), true)
            .map_err(|e| Error::Planner(format!("tokenizer: {e}")))?;
        let ids = enc.get_ids().to_vec();
        let image_token_id = self.config().image_token_id;
        let n = ids.iter().filter(|&&t| t == image_token_id).count();
        if n != n_image_tokens {
            return Err(Error::config(
                "tokenizer.json",
                format!("tokenised prompt has {n} image tokens, expected {n_image_tokens}"),
            ));
        }
        Ok(ids)
    }

    /// Runs the vision tower over several images in one pass; returns `[sum tokens, hidden]`.
    pub fn encode_images(&self, images: &[&ProcessedImage]) -> Result<Tensor> {
        self.encode_images_with(images, Gelu::Erf)
    }

    fn encode_images_with(&self, images: &[&ProcessedImage], gelu: Gelu) -> Result<Tensor> {
        let pd = self.config().vision.patch_dim();
        let mut data = Vec::new();
        let mut grids = Vec::new();
        for im in images {
            if im.patch_dim != pd {
                return Err(Error::Planner(format!(
                    "image: patch_dim {} != {pd}",
                    im.patch_dim
                )));
            }
            data.extend_from_slice(&im.pixel_values);
            grids.push(im.grid_thw);
        }
        let rows = data.len() / pd;
        let px = Tensor::from_vec(data, (rows, pd), &self.device).map_err(cerr)?;
        self.model.encode_images(&px, &grids, gelu).map_err(cerr)
    }

    /// transformers' `get_rope_index` for `ids` with the images' grids.
    pub fn rope_index(&self, ids: &[u32], grids: &[[usize; 3]]) -> Result<RopeIndex> {
        self.model.rope_index(ids, grids).map_err(cerr)
    }

    /// Generates an answer for one image and one prompt (chat template applied).
    pub fn generate(
        &self,
        image: &image::RgbImage,
        prompt: &str,
        opts: &GenerateOptions,
    ) -> Result<Generation> {
        self.generate_with(image, prompt, opts, None)
    }

    /// As [`generate`](Self::generate), with a per-step logits hook. The timings include the
    /// preparation ([`PreparedPrompt::add_timings_to`]).
    pub fn generate_with(
        &self,
        image: &image::RgbImage,
        prompt: &str,
        opts: &GenerateOptions,
        logits_processor: Option<&mut dyn LogitsProcessor>,
    ) -> Result<Generation> {
        let prepared = self.prepare(image, prompt)?;
        let mut g = self.generate_prepared(&prepared, opts, logits_processor)?;
        prepared.add_timings_to(&mut g.timings);
        Ok(g)
    }

    /// Generates from an already prepared prompt: [`generate_prepared_batch`] with a batch of
    /// one.
    ///
    /// [`generate_prepared_batch`]: Self::generate_prepared_batch
    pub fn generate_prepared(
        &self,
        prepared: &PreparedPrompt,
        opts: &GenerateOptions,
        logits_processor: Option<&mut dyn LogitsProcessor>,
    ) -> Result<Generation> {
        self.generate_prepared_batch(&[prepared], opts, vec![logits_processor])?
            .pop()
            .ok_or_else(|| Error::Planner("model: a batch of one generated nothing".into()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_precision_on_the_cpu_is_refused_with_the_alternative() {
        assert!(check_cli_dtype(DType::F32, &Device::Cpu).is_ok());
        for d in [DType::BF16, DType::F16] {
            let msg = check_cli_dtype(d, &Device::Cpu).unwrap_err().to_string();
            assert!(
                msg.contains("dtype") && msg.contains("--weights bf16"),
                "{msg}"
            );
        }
    }
}
