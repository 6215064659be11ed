//! Qwen2.5-VL in candle: the network only (as candle-transformers' `models/qwen2.rs`):
//! configuration, the vision tower, the M-RoPE language model and their layers, each a plain
//! `forward` returning [`candle_core::Result`]. Struct and field names follow the checkpoint's
//! tensor names (`visual.blocks.N.attn.qkv`, `model.layers.N.self_attn.o_proj`, ...; `qkv` /
//! `gate_up` of the language model are the stacked `q_proj|k_proj|v_proj` / `gate_proj|up_proj`).
//!
//! Everything around the network (image processor, checkpoint loader, tokenizer, chat template,
//! the generation loop, the `generate` subcommand) is the [`crate::runtime`]; the hand-written
//! CPU kernels the layers call are in [`crate::kernels`]. Parity with Hugging Face
//! `transformers` is checked by `tests/qwen_parity.rs` on tiny random checkpoints made by
//! `tools/qwen/make_fixtures.py`.
//!
//! - [`config`]: `config.json` (all three layouts);
//! - [`vision`]: the vision tower (window / full attention per segment, merger);
//! - [`text`]: the language model, `get_rope_index`, the attention mask, KV cache;
//! - [`nn`]: linear (mat-vec / AMX fast paths), RMSNorm, activations, attention.

#![deny(unsafe_code)]

pub mod config;
pub mod nn;
pub mod text;
pub mod vision;

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

pub use config::{Config, TextConfig, VisionConfig};
pub use nn::{Gelu, InPlace, Load, WeightFormat};
pub use text::{KvCache, RopeIndex, RopeTables, SeqCache, TextModel};
pub use vision::VisionModel;

/// Qwen2.5-VL (transformers' `Qwen2_5_VLForConditionalGeneration`): the vision tower and the
/// language model with its LM head.
pub struct Qwen25VLModel {
    /// `visual.*` (or `model.visual.*`).
    pub visual: VisionModel,
    /// `model.*` (or `model.language_model.*`) and `lm_head.*`.
    pub language_model: TextModel,
    config: Config,
}

impl Qwen25VLModel {
    /// Builds the network from the vision tower's root `visual`, the language model's root
    /// `text` and the LM head `lm_head` (`None`: tied to the embeddings).
    pub fn load(
        visual: VarBuilder,
        text: VarBuilder,
        lm_head: Option<VarBuilder>,
        config: &Config,
    ) -> Result<Self> {
        Self::load_with(visual, text, lm_head, config, Load::DENSE)
    }

    /// [`Self::load`] with the language model's weights held as `how` says (the vision
    /// tower's linears too for bf16; int8 holds the tower as stored, see
    /// [`VisionModel::load_with`]).
    pub fn load_with(
        visual: VarBuilder,
        text: VarBuilder,
        lm_head: Option<VarBuilder>,
        config: &Config,
        how: Load,
    ) -> Result<Self> {
        Ok(Qwen25VLModel {
            visual: VisionModel::load_with(visual, &config.vision, how)?,
            language_model: TextModel::load_with(text, lm_head, &config.text, how)?,
            config: config.clone(),
        })
    }

    /// Bytes of every weight matrix held (vision tower and language model): what the process
    /// must keep resident, norms and biases aside.
    pub fn weight_bytes(&self) -> usize {
        self.visual.weight_bytes() + self.language_model.weight_bytes()
    }

    /// Of [`Self::weight_bytes`], those used in place from a mapped file (the checkpoint's
    /// bf16 matrices, saved int8 blocks).
    pub fn mapped_weight_bytes(&self) -> usize {
        self.visual.mapped_weight_bytes() + self.language_model.mapped_weight_bytes()
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The vision tower over the patch rows of several images (`[sum patches, patch_dim]`, one
    /// `grid_thw` each) in one pass; returns `[sum merged tokens, hidden]`.
    pub fn encode_images(
        &self,
        pixel_values: &Tensor,
        grids: &[[usize; 3]],
        gelu: Gelu,
    ) -> Result<Tensor> {
        self.visual.forward_with(pixel_values, grids, gelu)
    }

    /// transformers' `get_rope_index` for `ids` with the images' grids.
    pub fn rope_index(&self, ids: &[u32], grids: &[[usize; 3]]) -> Result<RopeIndex> {
        text::get_rope_index(ids, grids, &self.config)
    }

    /// Token embeddings of `ids` (`[len, hidden]`) with the image embeddings scattered into the
    /// image-pad rows, in order.
    pub fn input_embeddings(&self, ids: &[u32], image_embeds: &Tensor) -> Result<Tensor> {
        let image_token = self.config.image_token_id;
        let n_img = image_embeds.dim(0)?;
        let text = self.language_model.embed(ids)?;
        let pads = ids.iter().filter(|&&t| t == image_token).count();
        if pads != n_img {
            candle_core::bail!("{pads} image tokens but {n_img} image embeddings");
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
                if t == image_token {
                    k += 1;
                    s + k - 1
                } else {
                    i as u32
                }
            })
            .collect();
        let img = image_embeds.to_dtype(text.dtype())?;
        let all = Tensor::cat(&[&text, &img], 0)?;
        all.index_select(&Tensor::new(idx.as_slice(), text.device())?, 0)
    }

    /// An empty KV cache with room for `capacity` tokens per sequence.
    pub fn new_cache(&self, capacity: usize) -> KvCache {
        KvCache::new(self.config.text.num_hidden_layers, capacity)
    }

    /// The language model on input embeddings `[b, len, hidden]` (see [`TextModel::forward`]);
    /// returns the final hidden states.
    pub fn forward(
        &self,
        inputs_embeds: &Tensor,
        rope: &RopeTables,
        mask: Option<&Tensor>,
        cache: &mut KvCache,
    ) -> Result<Tensor> {
        self.language_model
            .forward(inputs_embeds, rope, mask, cache)
    }

    /// LM-head logits (f32) of hidden states `[.., hidden]`.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        self.language_model.logits(hidden)
    }
}
