//! The Qwen2 language model with multimodal (3-D) rotary position embeddings.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::config::{Config, TextConfig};
use super::nn::{
    Linear, Load, Matrix, RmsNorm, WeightFormat, attend, gated, head_logits, load_stacked,
};
use super::vision::apply_rope;
use crate::kernels::ragged::{self, Heads, HostKv};

/// 3-D (t, h, w) positions of a prompt, and the offset that decode steps add.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RopeIndex {
    /// `positions[axis][i]` for axis t, h, w.
    pub positions: [Vec<i64>; 3],
    /// `max(position) + 1 - seq_len`; a decode token at cache length `p` sits at `p + delta`.
    pub delta: i64,
}

impl RopeIndex {
    /// Plain 1-D positions `offset..offset + len` on all three axes.
    pub fn one_d(len: usize, offset: i64) -> Self {
        let p: Vec<i64> = (0..len as i64).map(|i| i + offset).collect();
        RopeIndex {
            positions: [p.clone(), p.clone(), p],
            delta: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.positions[0].len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// transformers' `get_rope_index` for one sequence with images (no video): text tokens count up
/// on all axes; an image block starting at `base` gets `(base, base + y, base + x)` over its
/// merged grid; text after it continues at `max + 1`.
pub fn get_rope_index(ids: &[u32], grids: &[[usize; 3]], cfg: &Config) -> Result<RopeIndex> {
    let m = cfg.vision.spatial_merge_size;
    let img = cfg.image_token_id;
    let n_images = ids
        .windows(2)
        .filter(|w| w[0] == cfg.vision_start_token_id && w[1] == img)
        .count();
    if ids
        .windows(2)
        .any(|w| w[0] == cfg.vision_start_token_id && w[1] == cfg.video_token_id)
    {
        candle_core::bail!("video inputs are not supported");
    }
    if n_images == 0 {
        return Ok(RopeIndex::one_d(ids.len(), 0));
    }
    if grids.len() < n_images {
        candle_core::bail!("{n_images} images in the prompt but {} grids", grids.len());
    }
    let mut pos: [Vec<i64>; 3] = [Vec::with_capacity(ids.len()), Vec::new(), Vec::new()];
    pos[1].reserve(ids.len());
    pos[2].reserve(ids.len());
    let mut st = 0usize;
    let mut next = 0i64; // max position so far + 1
    for &[t, h, w] in grids.iter().take(n_images) {
        let ed = match ids[st..].iter().position(|&x| x == img) {
            Some(i) => st + i,
            None => candle_core::bail!("fewer image tokens than images"),
        };
        for i in 0..(ed - st) as i64 {
            for p in pos.iter_mut() {
                p.push(next + i);
            }
        }
        let base = next + (ed - st) as i64;
        let (lh, lw) = (h / m, w / m);
        let mut max = base - 1;
        for _ti in 0..t {
            // Still images: the temporal index is 0 (second_per_grid_t = 0).
            for y in 0..lh as i64 {
                for x in 0..lw as i64 {
                    pos[0].push(base);
                    pos[1].push(base + y);
                    pos[2].push(base + x);
                    max = max.max(base + y.max(x));
                }
            }
        }
        next = max + 1;
        st = ed + t * lh * lw;
        if st > ids.len() {
            candle_core::bail!("image grid larger than its run of image tokens");
        }
    }
    for i in 0..(ids.len() - st) as i64 {
        for p in pos.iter_mut() {
            p.push(next + i);
        }
    }
    let max = pos
        .iter()
        .flat_map(|p| p.iter().copied())
        .max()
        .unwrap_or(-1);
    let delta = max + 1 - ids.len() as i64;
    Ok(RopeIndex {
        positions: pos,
        delta,
    })
}

struct Attention {
    /// q, k and v projections stacked: `[(heads + 2 kv_heads) * head_dim, hidden]`.
    qkv: Linear,
    o_proj: Linear,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

struct Mlp {
    /// gate and up projections stacked: `[2 * intermediate, hidden]`.
    gate_up: Linear,
    down_proj: Linear,
    intermediate: usize,
    act: String,
}

struct DecoderLayer {
    input_layernorm: RmsNorm,
    post_attention_layernorm: RmsNorm,
    self_attn: Attention,
    mlp: Mlp,
}

/// Per-sequence key/value cache of all layers.
#[derive(Debug, Clone)]
pub struct KvCache {
    layers: Vec<candle_nn::kv_cache::KvCache>,
    len: usize,
}

impl KvCache {
    /// An empty cache with room for `capacity` tokens (it grows when needed).
    pub fn new(num_layers: usize, capacity: usize) -> Self {
        KvCache {
            layers: (0..num_layers)
                .map(|_| candle_nn::kv_cache::KvCache::new(2, capacity.max(1)))
                .collect(),
            len: 0,
        }
    }

    /// Tokens cached so far.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// One sequence's key/value cache of all layers for ragged decoding
/// ([`TextModel::forward_ragged`]): no padding, its own length, nothing shared with the other
/// sequences of a running batch. Host buffers for the CPU f32 kernel
/// ([`crate::kernels::ragged`]), else candle tensors `[1, kv_heads, len, head_dim]`.
#[derive(Debug, Clone)]
pub struct SeqCache {
    layers: Vec<LayerKv>,
}

#[derive(Debug, Clone)]
enum LayerKv {
    Host(HostKv),
    Device(candle_nn::kv_cache::KvCache),
}

impl SeqCache {
    /// Row `row` of a batched (prefill) cache without its first `pad` (left padding)
    /// positions, with room for `room` more.
    pub fn from_batch_row(cache: &KvCache, row: usize, pad: usize, room: usize) -> Result<Self> {
        let len = cache.len().saturating_sub(pad);
        let mut layers = Vec::with_capacity(cache.layers.len());
        for layer in &cache.layers {
            let (Some(k), Some(v)) = (layer.k()?, layer.v()?) else {
                candle_core::bail!("splitting an empty cache");
            };
            let k = k.narrow(0, row, 1)?.narrow(2, pad, len)?.contiguous()?;
            let v = v.narrow(0, row, 1)?.narrow(2, pad, len)?.contiguous()?;
            let (_, kvh, _, d) = k.dims4()?;
            let host = crate::kernels::cpu::cpu_kernels_apply(k.device().location(), k.dtype());
            layers.push(if host {
                let kf = k.flatten_all()?.to_vec1::<f32>()?;
                let vf = v.flatten_all()?.to_vec1::<f32>()?;
                LayerKv::Host(HostKv::from_heads(&kf, &vf, kvh, len, d, room))
            } else {
                let mut c = candle_nn::kv_cache::KvCache::new(2, (len + room).max(1));
                c.append(&k, &v)?;
                LayerKv::Device(c)
            });
        }
        Ok(SeqCache { layers })
    }

    /// An empty cache of `layers` layers with room for `room` positions: host buffers where
    /// the CPU f32 kernel applies (`host`), else candle caches.
    fn empty(layers: usize, kv_heads: usize, head_dim: usize, host: bool, room: usize) -> Self {
        let layer = || {
            if host {
                LayerKv::Host(HostKv::from_heads(&[], &[], kv_heads, 0, head_dim, room))
            } else {
                LayerKv::Device(candle_nn::kv_cache::KvCache::new(2, room.max(1)))
            }
        };
        SeqCache {
            layers: (0..layers).map(|_| layer()).collect(),
        }
    }

    /// Positions cached (the sequence's tokens so far).
    pub fn len(&self) -> usize {
        match self.layers.first() {
            Some(LayerKv::Host(h)) => h.len(),
            Some(LayerKv::Device(c)) => c.current_seq_len(),
            None => 0,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// `cos` / `sin` tables `[len, head_dim / 2]` (f32) of a run of tokens.
#[derive(Debug, Clone)]
pub struct RopeTables {
    pub cos: Tensor,
    pub sin: Tensor,
}

/// The language model.
pub struct TextModel {
    cfg: TextConfig,
    embed_tokens: Matrix,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    /// The LM head; with a tied head the same matrix as `embed_tokens` (shared, not copied).
    lm_head: Matrix,
    tied: bool,
    weights: WeightFormat,
    inv_freq: Vec<f32>,
    device: Device,
    dtype: DType,
}

impl TextModel {
    /// `vb` points at the text model's root (`model` or `model.language_model`); `lm_head` is
    /// `None` for a tied head.
    pub fn load(vb: VarBuilder, lm_head: Option<VarBuilder>, cfg: &TextConfig) -> Result<Self> {
        Self::load_with(vb, lm_head, cfg, Load::DENSE)
    }

    /// [`Self::load`] with the decoder's linears, the LM head and the token embedding held as
    /// `how` says (int8: each quantized as it is read, its dense copy dropped at once; bf16:
    /// each used in place or read as stored and kept so).
    pub fn load_with(
        vb: VarBuilder,
        lm_head: Option<VarBuilder>,
        cfg: &TextConfig,
        how: Load,
    ) -> Result<Self> {
        let (hs, hd) = (cfg.hidden_size, cfg.head_dim);
        let embed_tokens = load_stacked(&[(vb.pp("embed_tokens"), cfg.vocab_size)], hs, how)?;
        let mut layers = Vec::with_capacity(cfg.num_hidden_layers);
        for i in 0..cfg.num_hidden_layers {
            let l = vb.pp("layers").pp(i);
            let a = l.pp("self_attn");
            let m = l.pp("mlp");
            layers.push(DecoderLayer {
                input_layernorm: RmsNorm::load(&l.pp("input_layernorm"), hs, cfg.rms_norm_eps)?,
                post_attention_layernorm: RmsNorm::load(
                    &l.pp("post_attention_layernorm"),
                    hs,
                    cfg.rms_norm_eps,
                )?,
                self_attn: Attention {
                    qkv: Linear::load_fused_as(
                        &[
                            (a.pp("q_proj"), cfg.num_attention_heads * hd),
                            (a.pp("k_proj"), cfg.num_key_value_heads * hd),
                            (a.pp("v_proj"), cfg.num_key_value_heads * hd),
                        ],
                        hs,
                        true,
                        how,
                    )?,
                    o_proj: Linear::load_as(
                        &a.pp("o_proj"),
                        cfg.num_attention_heads * hd,
                        hs,
                        false,
                        how,
                    )?,
                    heads: cfg.num_attention_heads,
                    kv_heads: cfg.num_key_value_heads,
                    head_dim: hd,
                },
                mlp: Mlp {
                    gate_up: Linear::load_fused_as(
                        &[
                            (m.pp("gate_proj"), cfg.intermediate_size),
                            (m.pp("up_proj"), cfg.intermediate_size),
                        ],
                        hs,
                        false,
                        how,
                    )?,
                    down_proj: Linear::load_as(
                        &m.pp("down_proj"),
                        cfg.intermediate_size,
                        hs,
                        false,
                        how,
                    )?,
                    intermediate: cfg.intermediate_size,
                    act: cfg.hidden_act.clone(),
                },
            });
        }
        let norm = RmsNorm::load(&vb.pp("norm"), hs, cfg.rms_norm_eps)?;
        let (lm_head, tied) = match lm_head {
            Some(h) => (load_stacked(&[(h, cfg.vocab_size)], hs, how)?, false),
            None => (embed_tokens.clone(), true),
        };
        // Default RoPE: inv_freq_j = theta^(-2j / head_dim), computed in f32 as transformers.
        let inv_freq = (0..hd / 2)
            .map(|j| 1.0f32 / (cfg.rope_theta as f32).powf((2 * j) as f32 / hd as f32))
            .collect();
        Ok(TextModel {
            cfg: cfg.clone(),
            embed_tokens,
            layers,
            norm,
            lm_head,
            tied,
            weights: how.format,
            inv_freq,
            device: vb.device().clone(),
            dtype: vb.dtype(),
        })
    }

    pub fn config(&self) -> &TextConfig {
        &self.cfg
    }

    /// Whether the LM head is the transposed embedding matrix.
    pub fn is_tied(&self) -> bool {
        self.tied
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// How the decoder's linears, LM head and embedding are held.
    pub fn weight_format(&self) -> WeightFormat {
        self.weights
    }

    /// Bytes of all weight matrices held: the decode step's plus the embedding when it is not
    /// the (tied) head.
    pub fn weight_bytes(&self) -> usize {
        self.matrix_bytes(Matrix::bytes)
    }

    /// Of [`Self::weight_bytes`], those used in place from a mapped file (bf16 checkpoint,
    /// saved int8 blocks).
    pub fn mapped_weight_bytes(&self) -> usize {
        self.matrix_bytes(Matrix::mapped_bytes)
    }

    /// `bytes` summed over every matrix held once (a tied embedding is the head).
    fn matrix_bytes(&self, bytes: fn(&Matrix) -> usize) -> usize {
        let embed = if self.tied {
            0
        } else {
            bytes(&self.embed_tokens)
        };
        self.decode_matrix_bytes(bytes) + embed
    }

    /// Bytes of weights one decode step reads: every decoder linear and the LM head (norms,
    /// biases and the one embedding row are left out).
    pub fn decode_weight_bytes(&self) -> usize {
        self.decode_matrix_bytes(Matrix::bytes)
    }

    fn decode_matrix_bytes(&self, bytes: fn(&Matrix) -> usize) -> usize {
        let layers: usize = self
            .layers
            .iter()
            .map(|l| {
                [
                    &l.self_attn.qkv,
                    &l.self_attn.o_proj,
                    &l.mlp.gate_up,
                    &l.mlp.down_proj,
                ]
                .iter()
                .map(|lin| bytes(lin.weight()))
                .sum::<usize>()
            })
            .sum();
        layers + bytes(&self.lm_head)
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Token embeddings `[len, hidden]`.
    pub fn embed(&self, ids: &[u32]) -> Result<Tensor> {
        self.embed_tokens.rows(ids, &self.device)
    }

    /// M-RoPE tables for explicit 3-D positions: frequency `j` takes its position from axis t
    /// for `j < s0`, h for `j < s0 + s1`, else w (`mrope_section = [s0, s1, s2]`).
    pub fn rope_tables(&self, positions: &[Vec<i64>; 3]) -> Result<RopeTables> {
        let len = positions[0].len();
        let half = self.inv_freq.len();
        let [s0, s1, _] = self.cfg.mrope_section;
        let mut cos = Vec::with_capacity(len * half);
        let mut sin = Vec::with_capacity(len * half);
        #[allow(clippy::needless_range_loop)]
        for i in 0..len {
            for (j, &f) in self.inv_freq.iter().enumerate() {
                let axis = if j < s0 {
                    0
                } else if j < s0 + s1 {
                    1
                } else {
                    2
                };
                let a = positions[axis][i] as f32 * f;
                cos.push(a.cos());
                sin.push(a.sin());
            }
        }
        Ok(RopeTables {
            cos: Tensor::from_vec(cos, (len, half), &self.device)?,
            sin: Tensor::from_vec(sin, (len, half), &self.device)?,
        })
    }

    /// Query heads per key/value head.
    pub fn kv_groups(&self) -> usize {
        self.cfg.num_attention_heads / self.cfg.num_key_value_heads
    }

    /// The additive f32 attention mask of `len` new tokens per sequence after `past` cached
    /// ones, for left-padded sequences with `pads[s]` padding tokens each:
    /// `[b, 1, g * len, past + len]` (`g` = [`kv_groups`](Self::kv_groups); row `r` is query
    /// `r % len`). A real token at absolute position `a` sees `pads[s]..=a` (causal, padding
    /// hidden); a padding token sees `0..=a` (never an all-`-inf` row). `None` when nothing
    /// needs masking: one new token per sequence and no padding.
    pub fn attention_mask(
        &self,
        pads: &[usize],
        len: usize,
        past: usize,
    ) -> Result<Option<Tensor>> {
        attention_mask(pads, len, past, self.kv_groups(), &self.device)
    }

    /// The decoder: `x` is `[b, len, hidden]` (sequences padded to one length), `rope` holds
    /// `b * len` rows (sequence after sequence), `mask` is [`attention_mask`](Self::attention_mask)'s
    /// (`None`: every new token sees the whole cache and itself). Appends to `cache` (of batch
    /// `b`) and returns the final-norm hidden states `[b, len, hidden]`.
    pub fn forward(
        &self,
        x: &Tensor,
        rope: &RopeTables,
        mask: Option<&Tensor>,
        cache: &mut KvCache,
    ) -> Result<Tensor> {
        let (_b, len, _) = x.dims3()?;
        let mut x = x.to_dtype(self.dtype)?;
        for (layer, kv) in self.layers.iter().zip(cache.layers.iter_mut()) {
            let h = layer.input_layernorm.forward(&x)?;
            let a = layer.self_attn.forward(&h, rope, kv, mask)?;
            x = (x + a)?;
            let h = layer.post_attention_layernorm.forward(&x)?;
            x = (x + layer.mlp.forward(&h)?)?;
        }
        cache.len += len;
        self.norm.forward(&x)
    }

    /// The decoder over a ragged batch: `x` `[T, hidden]` holds the new tokens of every
    /// sequence, sequence after sequence (`segs[s]` each), `rope` their `T` rows of
    /// positions; each token sees its own sequence's cache and the new tokens before it.
    /// Appends to `caches` (one per sequence) and returns the final-norm hidden states
    /// `[T, hidden]`. Nothing is padded and no two sequences share a tensor row.
    pub fn forward_ragged(
        &self,
        x: &Tensor,
        rope: &RopeTables,
        segs: &[usize],
        caches: &mut [&mut SeqCache],
    ) -> Result<Tensor> {
        if caches.len() != segs.len() {
            candle_core::bail!("{} caches for {} sequences", caches.len(), segs.len());
        }
        let mut x = x.to_dtype(self.dtype)?;
        for (li, layer) in self.layers.iter().enumerate() {
            let h = layer.input_layernorm.forward(&x)?;
            let mut kvs: Vec<&mut LayerKv> = caches.iter_mut().map(|c| &mut c.layers[li]).collect();
            let a = layer.self_attn.forward_ragged(&h, rope, segs, &mut kvs)?;
            x = (x + a)?;
            let h = layer.post_attention_layernorm.forward(&x)?;
            x = (x + layer.mlp.forward(&h)?)?;
        }
        self.norm.forward(&x)
    }

    /// An empty cache for one sequence of [`Self::forward_ragged`], with room for `room`
    /// positions (it grows past them).
    pub fn new_seq_cache(&self, room: usize) -> SeqCache {
        let host = crate::kernels::cpu::cpu_kernels_apply(self.device.location(), self.dtype);
        SeqCache::empty(
            self.cfg.num_hidden_layers,
            self.cfg.num_key_value_heads,
            self.cfg.head_dim,
            host,
            room,
        )
    }

    /// LM-head logits (f32) of hidden states `[.., hidden]`.
    pub fn logits(&self, h: &Tensor) -> Result<Tensor> {
        let dims = h.dims().to_vec();
        let hs = dims[dims.len() - 1];
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let h2 = h.contiguous()?.reshape((rows, hs))?;
        let l = head_logits(&self.lm_head, &h2)?;
        let mut out = dims[..dims.len() - 1].to_vec();
        out.push(self.cfg.vocab_size);
        l.reshape(out)
    }
}

impl Mlp {
    fn forward(&self, h: &Tensor) -> Result<Tensor> {
        let gu = self.gate_up.forward(h)?;
        self.down_proj
            .forward(&gated(&self.act, &gu, self.intermediate)?)
    }
}

impl Attention {
    /// `x` `[b, len, hidden]`; `rope` holds `b * len` rows (per-sequence positions).
    fn forward(
        &self,
        x: &Tensor,
        rope: &RopeTables,
        cache: &mut candle_nn::kv_cache::KvCache,
        mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (b, len, _) = x.dims3()?;
        let (h, kvh, d) = (self.heads, self.kv_heads, self.head_dim);
        let qkv = self.qkv.forward(x)?.reshape((b, len, h + 2 * kvh, d))?;
        let q = qkv.narrow(2, 0, h)?.transpose(1, 2)?.contiguous()?;
        let k = qkv.narrow(2, h, kvh)?.transpose(1, 2)?.contiguous()?;
        let v = qkv.narrow(2, h + kvh, kvh)?.transpose(1, 2)?.contiguous()?;
        let q = rope_flat(&q, rope)?;
        let k = rope_flat(&k, rope)?;
        let (k, v) = cache.append(&k, &v)?;
        // GQA without copies: q heads [kv0: h0..h(g-1), kv1: ...] -> [b, kvh, g * len, d].
        let g = h / kvh;
        let q = q.reshape((b, kvh, g * len, d))?;
        let scale = 1.0 / (d as f64).sqrt();
        let o = attend(&q, &k.transpose(2, 3)?, &v, scale, mask)?; // [b, kvh, g * len, d]
        let o = o
            .reshape((b, h, len, d))?
            .transpose(1, 2)?
            .reshape((b, len, h * d))?;
        self.o_proj.forward(&o)
    }
}

impl Attention {
    /// [`TextModel::forward_ragged`]'s attention: `x` `[T, hidden]`, one cache per sequence.
    fn forward_ragged(
        &self,
        x: &Tensor,
        rope: &RopeTables,
        segs: &[usize],
        kvs: &mut [&mut LayerKv],
    ) -> Result<Tensor> {
        let (h, kvh, d) = (self.heads, self.kv_heads, self.head_dim);
        let total = x.dim(0)?;
        let qkv = self.qkv.forward(x)?;
        let scale = 1.0 / (d as f64).sqrt();
        let mut host: Vec<&mut HostKv> = Vec::with_capacity(kvs.len());
        for kv in kvs.iter_mut() {
            if let LayerKv::Host(hk) = &mut **kv {
                host.push(hk);
            }
        }
        let cpu =
            |t: &Tensor| crate::kernels::cpu::cpu_kernels_apply(t.device().location(), t.dtype());
        if host.len() == segs.len() && cpu(&qkv) && cpu(&rope.cos) {
            let heads = Heads {
                heads: h,
                kv_heads: kvh,
                head_dim: d,
                scale: scale as f32,
            };
            let cos = rope.cos.contiguous()?;
            let sin = rope.sin.contiguous()?;
            let out = crate::kernels::cpu::cpu_f32_slice(&qkv, |q| {
                crate::kernels::cpu::cpu_f32_slice(&cos, |c| {
                    crate::kernels::cpu::cpu_f32_slice(&sin, |s| {
                        ragged::attend(q, c, s, segs, &mut host, heads)
                    })
                })
            })
            .flatten()
            .flatten();
            if let Some(o) = out {
                let o = Tensor::from_vec(o, (total, h * d), x.device())?;
                return self.o_proj.forward(&o);
            }
            candle_core::bail!("ragged attention: non-contiguous inputs");
        }
        drop(host);
        // Any other device or dtype: the same computation with candle ops, sequence by
        // sequence.
        let g = h / kvh;
        let mut outs = Vec::with_capacity(segs.len());
        let mut off = 0;
        for (kv, &n) in kvs.iter_mut().zip(segs) {
            let LayerKv::Device(cache) = &mut **kv else {
                candle_core::bail!("a host cache on the device path");
            };
            let part = qkv.narrow(0, off, n)?.reshape((1, n, h + 2 * kvh, d))?;
            let q = part.narrow(2, 0, h)?.transpose(1, 2)?.contiguous()?;
            let k = part.narrow(2, h, kvh)?.transpose(1, 2)?.contiguous()?;
            let v = part
                .narrow(2, h + kvh, kvh)?
                .transpose(1, 2)?
                .contiguous()?;
            let tables = RopeTables {
                cos: rope.cos.narrow(0, off, n)?,
                sin: rope.sin.narrow(0, off, n)?,
            };
            let q = rope_flat(&q, &tables)?;
            let k = rope_flat(&k, &tables)?;
            let (k, v) = cache.append(&k, &v)?;
            let past = k.dim(2)? - n;
            let mask = attention_mask(&[0], n, past, g, x.device())?;
            let q = q.reshape((1, kvh, g * n, d))?;
            let o = attend(&q, &k.transpose(2, 3)?, &v, scale, mask.as_ref())?;
            outs.push(
                o.reshape((1, h, n, d))?
                    .transpose(1, 2)?
                    .reshape((n, h * d))?,
            );
            off += n;
        }
        let o = Tensor::cat(&outs, 0)?;
        self.o_proj.forward(&o)
    }
}

/// [`TextModel::attention_mask`] for `g` query heads per key/value head on `device`.
pub fn attention_mask(
    pads: &[usize],
    len: usize,
    past: usize,
    g: usize,
    device: &Device,
) -> Result<Option<Tensor>> {
    let b = pads.len();
    let total = past + len;
    if len == 1 && pads.iter().all(|&p| p == 0) {
        return Ok(None);
    }
    let fill = |row: &mut [f32], s: usize, i: usize| {
        let a = past + i;
        for (j, v) in row.iter_mut().enumerate() {
            let visible = j <= a && (a < pads[s] || j >= pads[s]);
            if !visible {
                *v = f32::NEG_INFINITY;
            }
        }
    };
    if len == 1 {
        // A decode step: the `g` rows of a sequence are built on the host (tiny).
        let mut m = vec![0f32; b * g * total];
        for (k, row) in m.chunks_exact_mut(total).enumerate() {
            fill(row, k / g, 0);
        }
        return Ok(Some(Tensor::from_vec(m, (b, 1, g, total), device)?));
    }
    // A prefill: built once per sequence on the host and repeated for the `g` query heads
    // of a KV head on the device (the upload is `g` times smaller than the mask).
    let mut m = vec![0f32; b * len * total];
    for (k, row) in m.chunks_exact_mut(total).enumerate() {
        fill(row, k / len, k % len);
    }
    Tensor::from_vec(m, (b, 1, 1, len, total), device)?
        .broadcast_as((b, 1, g, len, total))?
        .contiguous()?
        .reshape((b, 1, g * len, total))
        .map(Some)
}

/// Rotary embedding of `x` `[b, heads, len, d]` with `b * len` rows of tables: the batch is
/// folded into the time axis (`[1, heads, b * len, d]`).
fn rope_flat(x: &Tensor, rope: &RopeTables) -> Result<Tensor> {
    let (b, h, len, d) = x.dims4()?;
    if b == 1 {
        return apply_rope(x, &rope.cos, &rope.sin);
    }
    let xf = x
        .transpose(0, 1)?
        .contiguous()?
        .reshape((1, h, b * len, d))?;
    let y = apply_rope(&xf, &rope.cos, &rope.sin)?;
    y.reshape((h, b, len, d))?.transpose(0, 1)?.contiguous()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(m: &Tensor) -> Vec<Vec<f32>> {
        let (b, _, r, t) = m.dims4().unwrap();
        m.reshape((b * r, t)).unwrap().to_vec2().unwrap()
    }

    #[test]
    fn masks_are_causal_and_hide_padding() {
        let dev = Device::Cpu;
        let inf = f32::NEG_INFINITY;
        // One new token per sequence without padding: nothing to mask (every decode step of a
        // batch of one).
        assert!(attention_mask(&[0], 1, 7, 2, &dev).unwrap().is_none());
        assert!(attention_mask(&[0, 0], 1, 7, 2, &dev).unwrap().is_none());
        // A prefill of 3 for sequences padded by 0 and 1, two query heads per kv head.
        let m = attention_mask(&[0, 1], 3, 0, 2, &dev).unwrap().unwrap();
        assert_eq!(m.dims4().unwrap(), (2, 1, 6, 3));
        let r = rows(&m);
        let causal = [
            vec![0.0, inf, inf],
            vec![0.0, 0.0, inf],
            vec![0.0, 0.0, 0.0],
        ];
        assert_eq!(r[..3], causal);
        assert_eq!(r[3..6], causal, "the second query head repeats the first");
        // The padding row sees itself; real rows do not see the padding.
        let padded = [
            vec![0.0, inf, inf],
            vec![inf, 0.0, inf],
            vec![inf, 0.0, 0.0],
        ];
        assert_eq!(r[6..9], padded);
        // A decode step after 3 cached tokens: only the padding is hidden.
        let m = attention_mask(&[0, 1], 1, 3, 2, &dev).unwrap().unwrap();
        assert_eq!(m.dims4().unwrap(), (2, 1, 2, 4));
        let r = rows(&m);
        assert_eq!(r[0], vec![0.0; 4]);
        assert_eq!(r[2], vec![inf, 0.0, 0.0, 0.0]);
        assert_eq!(r[3], vec![inf, 0.0, 0.0, 0.0]);
    }
}
