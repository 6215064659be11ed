//! Qwen2.5-VL in candle: image preprocessing, vision tower, Qwen2 decoder with M-RoPE, greedy
//! and sampled generation. Parity with Hugging Face `transformers` is checked by
//! `tests/qwen_parity.rs` on tiny random checkpoints made by `tools/qwen/make_fixtures.py`.
//!
//! Layout (as candle-transformers):
//! - [`config`]: `config.json` (all three layouts) and `preprocessor_config.json`;
//! - [`processor`]: smart_resize, PIL-exact bicubic resize, normalisation, patch rows;
//! - [`vision`]: the vision tower (window / full attention per segment, merger);
//! - [`text`]: the language model, `get_rope_index`, KV cache;
//! - [`loader`]: safetensors (sharded, memory-mapped, name variants), tokenizer, chat template;
//! - [`generation`]: options, sampling, the [`LogitsProcessor`] hook;
//! - [`cli`]: the `generate` subcommand.
//!
//! Batching: [`Qwen25VL::encode_images`] already runs any number of images in one vision pass
//! (one attention segment per window / frame). The decoder takes `[batch, len, hidden]`, and
//! [`text::RopeTables`] are per-token, so a padded batched prefill only needs per-sequence tables
//! and a padding mask (not implemented yet).

pub mod amx;
pub mod cli;
pub mod config;
pub mod cpu;
pub mod decode;
pub mod generation;
pub mod loader;
pub mod nn;
pub mod processor;
pub mod text;
pub mod vision;

use std::path::Path;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};

pub use config::{Config, PreprocessorConfig, TextConfig, VisionConfig};
pub use decode::PickPath;
pub use generation::{Allowed, GenerateOptions, Generation, LogitsProcessor, Sampling, Timings};
pub use processor::{ImageProcessor, ProcessedImage};
pub use text::{KvCache, RopeIndex};

use loader::{ChatTemplate, TensorPrefixes, cerr};
use nn::Gelu;
use text::TextModel;
use vision::VisionModel;

use crate::{Error, Result};

/// Parses a dtype name: `f32`, `bf16`, `f16` (also `float32`, `bfloat16`, `float16`).
pub fn parse_dtype(s: &str) -> Result<DType> {
    match s.to_ascii_lowercase().as_str() {
        "f32" | "float32" | "float" => Ok(DType::F32),
        "bf16" | "bfloat16" => Ok(DType::BF16),
        "f16" | "float16" | "half" => Ok(DType::F16),
        other => Err(Error::invalid(
            "dtype",
            format!("unknown dtype {other:?} (f32, bf16, f16)"),
        )),
    }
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
                .map_err(|_| Error::invalid("device", format!("bad ordinal in {s:?}")))?,
            None if rest.is_empty() => 0,
            None => return Err(Error::invalid("device", format!("unknown device {s:?}"))),
        };
        #[cfg(feature = "cuda")]
        {
            return Device::new_cuda(ordinal).map_err(cerr);
        }
        #[cfg(not(feature = "cuda"))]
        {
            let _ = ordinal;
            return Err(Error::invalid("device", "built without the `cuda` feature"));
        }
    }
    Err(Error::invalid(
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
}

/// Deliberate mistakes, only to show in tests that the tolerances catch them.
#[doc(hidden)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DebugFlags {
    /// Use plain 1-D positions instead of the 3-D M-RoPE index.
    pub one_d_positions: bool,
    /// Use the tanh GELU approximation in the merger.
    pub tanh_gelu: bool,
}

/// A loaded Qwen2.5-VL model. Thread-safe: `generate` takes `&self` and keeps its KV cache local.
pub struct Qwen25VL {
    config: Config,
    processor: ImageProcessor,
    vision: VisionModel,
    text: TextModel,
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
            return Err(Error::invalid(
                "preprocessor_config.json",
                "patch / merge / temporal sizes differ from config.json's vision_config",
            ));
        }
        let (vb, names) = loader::mmap_var_builder(dir, dtype, device)?;
        let prefixes = loader::detect_prefixes(&names)?;
        let vision = VisionModel::load(vb.pp(&prefixes.vision), &config.vision).map_err(cerr)?;
        let head = if config.text.tie_word_embeddings {
            None
        } else {
            match &prefixes.lm_head {
                Some(p) => Some(vb.pp(p)),
                None => {
                    return Err(Error::invalid(
                        "model",
                        "tie_word_embeddings is false but the checkpoint has no lm_head.weight",
                    ));
                }
            }
        };
        let text = TextModel::load(vb.pp(&prefixes.text), head, &config.text).map_err(cerr)?;
        let tokenizer = loader::load_tokenizer(dir)?;
        let (tpl, source) = loader::find_chat_template(dir)?;
        let template = ChatTemplate::new(tpl, source)?;
        let stop_tokens = loader::stop_tokens(dir, &config.eos_token_ids, &tokenizer)?;
        let image_token = tokenizer
            .id_to_token(config.image_token_id)
            .ok_or_else(|| Error::invalid("tokenizer.json", "has no token for image_token_id"))?;
        Ok(Qwen25VL {
            config,
            processor: ImageProcessor::new(pre),
            vision,
            text,
            tokenizer,
            template,
            stop_tokens,
            prefixes,
            image_token,
            device: device.clone(),
            dtype,
            pick_path: PickPath::for_location(device.location()),
        })
    }

    /// Where decode steps choose their tokens.
    pub fn pick_path(&self) -> PickPath {
        self.pick_path
    }

    /// Overrides [`pick_path`](Self::pick_path): tests run the device path on the CPU.
    #[doc(hidden)]
    pub fn set_pick_path(&mut self, path: PickPath) {
        self.pick_path = path;
    }

    pub fn config(&self) -> &Config {
        &self.config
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
        self.text.is_tied()
    }

    /// Renders the chat template for one user turn with one image and `prompt`.
    pub fn render_prompt(&self, prompt: &str) -> Result<String> {
        self.template.render_user_image(prompt)
    }

    /// Preprocesses the image, renders the template, expands the image pad and tokenises.
    pub fn prepare(&self, image: &image::RgbImage, prompt: &str) -> Result<PreparedPrompt> {
        let img = self.processor.preprocess(image)?;
        let text = self.render_prompt(prompt)?;
        let input_ids =
            self.tokenize_with_image(&text, img.num_tokens(self.config.vision.spatial_merge_size))?;
        Ok(PreparedPrompt {
            text,
            input_ids,
            image: img,
        })
    }

    /// Tokenises a rendered prompt, expanding its (single) image token to `n_image_tokens`.
    pub fn tokenize_with_image(&self, text: &str, n_image_tokens: usize) -> Result<Vec<u32>> {
        let count = text.matches(self.image_token.as_str()).count();
        if count != 1 {
            return Err(Error::invalid(
                "prompt",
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
            .map_err(|e| Error::Internal(format!("tokenizer: {e}")))?;
        let ids = enc.get_ids().to_vec();
        let n = ids
            .iter()
            .filter(|&&t| t == self.config.image_token_id)
            .count();
        if n != n_image_tokens {
            return Err(Error::Internal(format!(
                "tokenised prompt has {n} image tokens, expected {n_image_tokens}"
            )));
        }
        Ok(ids)
    }

    /// Runs the vision tower over several images in one pass; returns `[sum tokens, hidden]`.
    pub fn encode_images(&self, images: &[&ProcessedImage]) -> Result<Tensor> {
        self.encode_images_with(images, Gelu::Erf)
    }

    fn encode_images_with(&self, images: &[&ProcessedImage], gelu: Gelu) -> Result<Tensor> {
        let pd = self.config.vision.patch_dim();
        let mut data = Vec::new();
        let mut grids = Vec::new();
        for im in images {
            if im.patch_dim != pd {
                return Err(Error::Internal(format!(
                    "patch_dim {} != {pd}",
                    im.patch_dim
                )));
            }
            data.extend_from_slice(&im.pixel_values);
            grids.push(im.grid_thw);
        }
        let rows = data.len() / pd;
        let px = Tensor::from_vec(data, (rows, pd), &self.device).map_err(cerr)?;
        self.vision.forward_with(&px, &grids, gelu).map_err(cerr)
    }

    /// transformers' `get_rope_index` for `ids` with the images' grids.
    pub fn rope_index(&self, ids: &[u32], grids: &[[usize; 3]]) -> Result<RopeIndex> {
        text::get_rope_index(ids, grids, &self.config).map_err(cerr)
    }

    /// Token embeddings of `ids` with the image embeddings scattered into the image-pad rows.
    fn input_embeddings(&self, ids: &[u32], image_embeds: &Tensor) -> Result<Tensor> {
        let n_img = image_embeds.dim(0).map_err(cerr)?;
        let text = self.text.embed(ids).map_err(cerr)?;
        let pads = ids
            .iter()
            .filter(|&&t| t == self.config.image_token_id)
            .count();
        if pads != n_img {
            return Err(Error::Internal(format!(
                "{pads} image tokens but {n_img} image embeddings"
            )));
        }
        if n_img == 0 {
            return Ok(text);
        }
        let s = ids.len() as u32;
        let mut k = 0u32;
        let idx: Vec<u32> = ids
            .iter()
            .enumerate()
            .map(|(i, &t)| {
                if t == self.config.image_token_id {
                    k += 1;
                    s + k - 1
                } else {
                    i as u32
                }
            })
            .collect();
        let img = image_embeds.to_dtype(text.dtype()).map_err(cerr)?;
        let all = Tensor::cat(&[&text, &img], 0).map_err(cerr)?;
        all.index_select(&Tensor::new(idx.as_slice(), &self.device).map_err(cerr)?, 0)
            .map_err(cerr)
    }

    /// Prefill: runs the whole prompt, fills `cache`, returns the final hidden states
    /// `[1, len, hidden]` and the rope index.
    fn prefill(
        &self,
        ids: &[u32],
        image_embeds: &Tensor,
        grids: &[[usize; 3]],
        cache: &mut KvCache,
        one_d: bool,
    ) -> Result<(Tensor, RopeIndex)> {
        let x = self
            .input_embeddings(ids, image_embeds)?
            .unsqueeze(0)
            .map_err(cerr)?;
        let ri = if one_d {
            RopeIndex::one_d(ids.len(), 0)
        } else {
            self.rope_index(ids, grids)?
        };
        let tables = self.text.rope_tables(&ri.positions).map_err(cerr)?;
        let h = self.text.forward(&x, &tables, cache).map_err(cerr)?;
        Ok((h, ri))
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

    /// As [`generate`](Self::generate), with a per-step logits hook.
    pub fn generate_with(
        &self,
        image: &image::RgbImage,
        prompt: &str,
        opts: &GenerateOptions,
        logits_processor: Option<&mut dyn LogitsProcessor>,
    ) -> Result<Generation> {
        let t0 = Instant::now();
        let img = self.processor.preprocess(image)?;
        let t1 = Instant::now();
        let text = self.render_prompt(prompt)?;
        let input_ids =
            self.tokenize_with_image(&text, img.num_tokens(self.config.vision.spatial_merge_size))?;
        let tokenize_ms = t1.elapsed().as_secs_f64() * 1e3;
        let prepared = PreparedPrompt {
            text,
            input_ids,
            image: img,
        };
        let preprocess_ms = (t1 - t0).as_secs_f64() * 1e3;
        let mut g = self.generate_prepared(&prepared, opts, logits_processor)?;
        g.timings.vision_ms += preprocess_ms;
        g.timings.tokenize_ms = tokenize_ms;
        Ok(g)
    }

    /// Generates from an already prepared prompt.
    pub fn generate_prepared(
        &self,
        prepared: &PreparedPrompt,
        opts: &GenerateOptions,
        logits_processor: Option<&mut dyn LogitsProcessor>,
    ) -> Result<Generation> {
        let ids = &prepared.input_ids;
        let t0 = Instant::now();
        let image_embeds = self.encode_images(&[&prepared.image])?;
        let vision_ms = t0.elapsed().as_secs_f64() * 1e3;

        let t1 = Instant::now();
        let mut cache = KvCache::new(
            self.config.text.num_hidden_layers,
            ids.len() + opts.max_new_tokens + 1,
        );
        let (h, ri) = self.prefill(
            ids,
            &image_embeds,
            &[prepared.image.grid_thw],
            &mut cache,
            false,
        )?;
        let last = h.narrow(1, ids.len() - 1, 1).map_err(cerr)?;
        let mut logits = self
            .text
            .logits(&last)
            .map_err(cerr)?
            .reshape((1, self.config.text.vocab_size))
            .map_err(cerr)?;
        // The prompt's last row, once per request (not per step).
        let first_logits: Vec<f32> = logits.get(0).and_then(|l| l.to_vec1()).map_err(cerr)?;
        let prefill_ms = t1.elapsed().as_secs_f64() * 1e3;

        let t2 = Instant::now();
        let stops: &[u32] = opts.stop_tokens.as_deref().unwrap_or(&self.stop_tokens);
        let mut samplers = [generation::Sampler::new(&opts.sampling)];
        let mut processors = [logits_processor];
        let mut step_logits = [Vec::new()];
        let mut generated: [Vec<u32>; 1] = [Vec::new()];
        let mut stopped = false;
        for step in 0..opts.max_new_tokens {
            let tok = decode::pick_tokens(
                self.pick_path,
                &logits,
                &[0],
                &generated,
                &mut processors,
                &mut samplers,
                opts.return_step_logits.then_some(&mut step_logits[..]),
            )
            .map_err(cerr)?[0];
            generated[0].push(tok);
            if stops.contains(&tok) {
                stopped = true;
                break;
            }
            if step + 1 == opts.max_new_tokens {
                break;
            }
            let pos = cache.len() as i64 + ri.delta;
            let tables = self
                .text
                .rope_tables(&RopeIndex::one_d(1, pos).positions)
                .map_err(cerr)?;
            let x = self
                .text
                .embed(&[tok])
                .map_err(cerr)?
                .unsqueeze(0)
                .map_err(cerr)?;
            let h = self.text.forward(&x, &tables, &mut cache).map_err(cerr)?;
            logits = self
                .text
                .logits(&h)
                .map_err(cerr)?
                .reshape((1, self.config.text.vocab_size))
                .map_err(cerr)?;
        }
        let decode_ms = t2.elapsed().as_secs_f64() * 1e3;
        let [generated] = generated;
        let [step_logits] = step_logits;
        let text = self
            .tokenizer
            .decode(&generated, true)
            .map_err(|e| Error::Internal(format!("tokenizer decode: {e}")))?;
        Ok(Generation {
            token_ids: generated,
            text,
            prompt_token_ids: ids.clone(),
            first_logits,
            step_logits,
            stopped,
            timings: Timings {
                vision_ms,
                prefill_ms,
                decode_ms,
                tokenize_ms: 0.0,
            },
        })
    }

    /// Batched [`generate_prepared`](Self::generate_prepared): one vision pass over all images,
    /// one left-padded prefill (per-sequence M-RoPE positions, padding masked, causal within each
    /// sequence) and one decoder forward per step for the unfinished sequences, each with its own
    /// logits processor. A sequence that stops is retired at once: its rows leave the KV cache
    /// and the batch, so later steps cost only what is still generating. Nobody attends across
    /// sequences. `processors` is empty or one per prompt. Timings are those of the whole batch.
    pub fn generate_prepared_batch(
        &self,
        prompts: &[&PreparedPrompt],
        opts: &GenerateOptions,
        mut processors: Vec<Option<&mut dyn LogitsProcessor>>,
    ) -> Result<Vec<Generation>> {
        let b = prompts.len();
        if b == 0 {
            return Ok(Vec::new());
        }
        if processors.is_empty() {
            processors = (0..b).map(|_| None).collect();
        }
        if processors.len() != b {
            return Err(Error::Internal(format!(
                "{} logits processors for {b} prompts",
                processors.len()
            )));
        }
        let t0 = Instant::now();
        let images: Vec<&ProcessedImage> = prompts.iter().map(|p| &p.image).collect();
        let all_embeds = self.encode_images(&images)?;
        let vision_ms = t0.elapsed().as_secs_f64() * 1e3;

        let t1 = Instant::now();
        let m = self.config.vision.spatial_merge_size;
        let mut embeds = Vec::with_capacity(b);
        let mut ris = Vec::with_capacity(b);
        let mut off = 0usize;
        for p in prompts {
            let n = p.image.num_tokens(m);
            let img = all_embeds.narrow(0, off, n).map_err(cerr)?;
            off += n;
            embeds.push(self.input_embeddings(&p.input_ids, &img)?);
            ris.push(self.rope_index(&p.input_ids, &[p.image.grid_thw])?);
        }
        let lens: Vec<usize> = prompts.iter().map(|p| p.input_ids.len()).collect();
        let lmax = *lens.iter().max().unwrap_or(&1);
        let pads: Vec<usize> = lens.iter().map(|&l| lmax - l).collect();
        let hidden = self.config.text.hidden_size;
        let mut rows = Vec::with_capacity(b);
        let mut positions: [Vec<i64>; 3] = [Vec::new(), Vec::new(), Vec::new()];
        for s in 0..b {
            let e = if pads[s] > 0 {
                let z = Tensor::zeros((pads[s], hidden), embeds[s].dtype(), &self.device)
                    .map_err(cerr)?;
                Tensor::cat(&[&z, &embeds[s]], 0).map_err(cerr)?
            } else {
                embeds[s].clone()
            };
            rows.push(e);
            for (a, pa) in positions.iter_mut().enumerate() {
                pa.extend(std::iter::repeat_n(0i64, pads[s]));
                pa.extend_from_slice(&ris[s].positions[a]);
            }
        }
        let x = Tensor::stack(&rows, 0).map_err(cerr)?;
        let tables = self.text.rope_tables(&positions).map_err(cerr)?;
        let g = self.text.kv_groups();
        // Prefill mask: a real query i sees pad..=i, a padding query sees 0..=i (never NaN).
        // Built once per sequence on the host and repeated for the `g` query heads of a KV
        // head on the device (the upload is g times smaller than the mask).
        let mut mask = vec![0f32; b * lmax * lmax];
        for s in 0..b {
            for i in 0..lmax {
                let row = &mut mask[(s * lmax + i) * lmax..(s * lmax + i + 1) * lmax];
                for (j, v) in row.iter_mut().enumerate() {
                    let visible = j <= i && (i < pads[s] || j >= pads[s]);
                    if !visible {
                        *v = f32::NEG_INFINITY;
                    }
                }
            }
        }
        let mask = Tensor::from_vec(mask, (b, 1, 1, lmax, lmax), &self.device)
            .and_then(|m| m.broadcast_as((b, 1, g, lmax, lmax)))
            .and_then(|m| m.contiguous())
            .and_then(|m| m.reshape((b, 1, g * lmax, lmax)))
            .map_err(cerr)?;
        let mut cache = KvCache::new(
            self.config.text.num_hidden_layers,
            lmax + opts.max_new_tokens + 1,
        );
        let h = self
            .text
            .forward_batch(&x, &tables, &mask, &mut cache)
            .map_err(cerr)?;
        let last = h.narrow(1, lmax - 1, 1).map_err(cerr)?;
        let mut logits = self
            .text
            .logits(&last)
            .map_err(cerr)?
            .reshape((b, self.config.text.vocab_size))
            .map_err(cerr)?;
        // The prompts' last rows, once per batch (not per step).
        let first_logits: Vec<Vec<f32>> = logits.to_vec2().map_err(cerr)?;
        let prefill_ms = t1.elapsed().as_secs_f64() * 1e3;

        let t2 = Instant::now();
        let stops: &[u32] = opts.stop_tokens.as_deref().unwrap_or(&self.stop_tokens);
        let mut samplers: Vec<generation::Sampler> = (0..b)
            .map(|_| generation::Sampler::new(&opts.sampling))
            .collect();
        let mut step_logits: Vec<Vec<Vec<f32>>> = vec![Vec::new(); b];
        let mut generated: Vec<Vec<u32>> = vec![Vec::new(); b];
        let mut stopped = vec![false; b];
        let mut done = vec![opts.max_new_tokens == 0; b];
        // Batch row -> sequence index; rows of finished sequences are retired.
        let mut rows: Vec<usize> = (0..b).collect();
        // `rows` holds exactly the unfinished sequences (all of them unless max_new_tokens is 0).
        while !done.iter().all(|&d| d) {
            let toks = decode::pick_tokens(
                self.pick_path,
                &logits,
                &rows,
                &generated,
                &mut processors,
                &mut samplers,
                opts.return_step_logits
                    .then_some(step_logits.as_mut_slice()),
            )
            .map_err(cerr)?;
            for (&s, tok) in rows.iter().zip(toks) {
                generated[s].push(tok);
                if stops.contains(&tok) {
                    stopped[s] = true;
                    done[s] = true;
                } else if generated[s].len() >= opts.max_new_tokens {
                    done[s] = true;
                }
            }
            if done.iter().all(|&d| d) {
                break;
            }
            if rows.iter().any(|&s| done[s]) {
                let keep: Vec<usize> = (0..rows.len()).filter(|&ri| !done[rows[ri]]).collect();
                cache.retain_rows(&keep).map_err(cerr)?;
                rows = keep.iter().map(|&ri| rows[ri]).collect();
            }
            let n = rows.len();
            let past = cache.len();
            let total = past + 1;
            let toks: Vec<u32> = rows
                .iter()
                .map(|&s| generated[s].last().copied().unwrap_or(0))
                .collect();
            let pos: Vec<i64> = rows
                .iter()
                .map(|&s| (past - pads[s]) as i64 + ris[s].delta)
                .collect();
            let tables = self
                .text
                .rope_tables(&[pos.clone(), pos.clone(), pos])
                .map_err(cerr)?;
            let mut mask = vec![0f32; n * g * total];
            for (ri, &s) in rows.iter().enumerate() {
                for r in 0..g {
                    let row = &mut mask[(ri * g + r) * total..(ri * g + r + 1) * total];
                    row[..pads[s]].fill(f32::NEG_INFINITY);
                }
            }
            let mask = Tensor::from_vec(mask, (n, 1, g, total), &self.device).map_err(cerr)?;
            let x = self
                .text
                .embed(&toks)
                .map_err(cerr)?
                .unsqueeze(1)
                .map_err(cerr)?;
            let h = self
                .text
                .forward_batch(&x, &tables, &mask, &mut cache)
                .map_err(cerr)?;
            logits = self
                .text
                .logits(&h)
                .map_err(cerr)?
                .reshape((n, self.config.text.vocab_size))
                .map_err(cerr)?;
        }
        let decode_ms = t2.elapsed().as_secs_f64() * 1e3;
        let mut out = Vec::with_capacity(b);
        for (s, p) in prompts.iter().enumerate() {
            let text = self
                .tokenizer
                .decode(&generated[s], true)
                .map_err(|e| Error::Internal(format!("tokenizer decode: {e}")))?;
            out.push(Generation {
                token_ids: std::mem::take(&mut generated[s]),
                text,
                prompt_token_ids: p.input_ids.clone(),
                first_logits: first_logits[s].clone(),
                step_logits: std::mem::take(&mut step_logits[s]),
                stopped: stopped[s],
                timings: Timings {
                    vision_ms,
                    prefill_ms,
                    decode_ms,
                    tokenize_ms: 0.0,
                },
            });
        }
        Ok(out)
    }

    /// Vision-tower output of a prepared prompt, optionally with a deliberate mistake.
    #[doc(hidden)]
    pub fn debug_vision(&self, prepared: &PreparedPrompt, flags: DebugFlags) -> Result<Tensor> {
        let gelu = if flags.tanh_gelu {
            Gelu::Tanh
        } else {
            Gelu::Erf
        };
        self.encode_images_with(&[&prepared.image], gelu)
    }

    /// Prefill logits at prompt positions `rows`, optionally with deliberate mistakes.
    #[doc(hidden)]
    pub fn debug_prefill_logits(
        &self,
        prepared: &PreparedPrompt,
        rows: &[usize],
        flags: DebugFlags,
    ) -> Result<Vec<Vec<f32>>> {
        let emb = self.debug_vision(prepared, flags)?;
        let ids = &prepared.input_ids;
        let mut cache = KvCache::new(self.config.text.num_hidden_layers, ids.len());
        let (h, _) = self.prefill(
            ids,
            &emb,
            &[prepared.image.grid_thw],
            &mut cache,
            flags.one_d_positions,
        )?;
        let logits = self
            .text
            .logits(&h.squeeze(0).map_err(cerr)?)
            .map_err(cerr)?;
        rows.iter()
            .map(|&r| logits.get(r).and_then(|t| t.to_vec1::<f32>()).map_err(cerr))
            .collect()
    }
}
