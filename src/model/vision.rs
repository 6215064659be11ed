//! The Qwen2.5-VL vision tower: patch embedding, 2-D rotary, window / full attention blocks
//! and the 2x2 patch merger.
//!
//! Attention is computed per segment (a window, or a whole frame in the full-attention blocks):
//! consecutive segments of equal length are batched into one matmul, so there is never an
//! `N x N` mask.

use candle_core::{DType, Device, IndexOp, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::config::VisionConfig;
use super::nn::{Gelu, Linear, Load, Matrix, RmsNorm, WeightFormat, gated, sdpa_bidirectional};
use crate::kernels::attn;
use crate::kernels::cpu::cpu_f32_slice;

/// Applies rotate-half rotary embeddings in f32 to `x` of shape `[b, heads, len, head_dim]`.
pub(crate) fn apply_rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    if x.dtype() == DType::F32 {
        let x = if x.is_contiguous() {
            x.clone()
        } else {
            x.contiguous()?
        };
        candle_nn::rotary_emb::rope(&x, cos, sin)
    } else {
        let xf = x.to_dtype(DType::F32)?.contiguous()?;
        candle_nn::rotary_emb::rope(&xf, cos, sin)?.to_dtype(x.dtype())
    }
}

/// Per-call geometry of the vision input: window order, segments and rotary tables.
#[derive(Debug, Clone, PartialEq)]
pub struct VisionLayout {
    /// Merged-token index of each window-ordered merged token (transformers' `window_index`).
    pub window_index: Vec<usize>,
    /// `cu_window_seqlens` (patch rows), empty windows removed.
    pub cu_window_seqlens: Vec<usize>,
    /// `cu_seqlens` of the full-attention blocks: one segment per frame.
    pub cu_seqlens: Vec<usize>,
    /// `(h, w)` patch coordinates of every row, in the processor's (merge) order.
    pub pos_hw: Vec<(usize, usize)>,
}

impl VisionLayout {
    /// Computes the layout for images of `grids` (`[t, h, w]` in patches each).
    pub fn new(cfg: &VisionConfig, grids: &[[usize; 3]]) -> Result<Self> {
        let m = cfg.spatial_merge_size;
        let ws = cfg.window_size / m / cfg.patch_size;
        let mut window_index = Vec::new();
        let mut cu_window_seqlens = vec![0usize];
        let mut cu_seqlens = vec![0usize];
        let mut pos_hw = Vec::new();
        let mut offset = 0usize;
        let unit = m * m;
        for &[t, h, w] in grids {
            if h % m != 0 || w % m != 0 || t == 0 {
                candle_core::bail!("grid {t}x{h}x{w} is not a multiple of the merge size {m}");
            }
            let (lh, lw) = (h / m, w / m);
            for _ in 0..t {
                for bh in 0..lh {
                    for bw in 0..lw {
                        for mh in 0..m {
                            for mw in 0..m {
                                pos_hw.push((bh * m + mh, bw * m + mw));
                            }
                        }
                    }
                }
                let last = *cu_seqlens.last().unwrap();
                cu_seqlens.push(last + h * w);
            }
            let (nwh, nww) = (lh.div_ceil(ws), lw.div_ceil(ws));
            for ti in 0..t {
                for wh in 0..nwh {
                    for ww in 0..nww {
                        let mut count = 0;
                        for i in wh * ws..((wh + 1) * ws).min(lh) {
                            for j in ww * ws..((ww + 1) * ws).min(lw) {
                                window_index.push(offset + ti * lh * lw + i * lw + j);
                                count += 1;
                            }
                        }
                        if count > 0 {
                            let last = *cu_window_seqlens.last().unwrap();
                            cu_window_seqlens.push(last + count * unit);
                        }
                    }
                }
            }
            offset += t * lh * lw;
        }
        Ok(VisionLayout {
            window_index,
            cu_window_seqlens,
            cu_seqlens,
            pos_hw,
        })
    }

    /// Number of patch rows.
    pub fn num_patches(&self) -> usize {
        self.pos_hw.len()
    }

    /// Inverse permutation of `window_index` (transformers' `argsort(window_index)`).
    pub fn reverse_index(&self) -> Vec<usize> {
        let mut rev = vec![0usize; self.window_index.len()];
        for (i, &w) in self.window_index.iter().enumerate() {
            rev[w] = i;
        }
        rev
    }
}

struct VisionAttention {
    qkv: Linear,
    proj: Linear,
    num_heads: usize,
    head_dim: usize,
}

struct VisionMlp {
    /// gate and up stacked: `[2 * intermediate, hidden]`.
    gate_up: Linear,
    down_proj: Linear,
    intermediate: usize,
    act: String,
}

struct VisionBlock {
    norm1: RmsNorm,
    norm2: RmsNorm,
    attn: VisionAttention,
    mlp: VisionMlp,
}

struct Merger {
    ln_q: RmsNorm,
    fc1: Linear,
    fc2: Linear,
    unit: usize,
}

/// The vision tower.
pub struct VisionModel {
    cfg: VisionConfig,
    /// `patch_embed.proj.weight` as a `[hidden, patch_dim]` matrix (the Conv3d kernel
    /// flattened).
    patch_embed: Tensor,
    blocks: Vec<VisionBlock>,
    merger: Merger,
    inv_freq: Vec<f32>,
    dtype: DType,
    device: Device,
}

/// Contiguous runs of equal-length segments: `(start, len, count)`.
fn runs(cu: &[usize]) -> Vec<(usize, usize, usize)> {
    let mut out: Vec<(usize, usize, usize)> = Vec::new();
    for w in cu.windows(2) {
        let (s, len) = (w[0], w[1] - w[0]);
        if len == 0 {
            continue;
        }
        match out.last_mut() {
            Some((rs, rl, rc)) if *rl == len && *rs + *rl * *rc == s => *rc += 1,
            _ => out.push((s, len, 1)),
        }
    }
    out
}

impl VisionAttention {
    /// `x`: `[N, hidden]`; cos/sin: `[N, head_dim/2]` in f32.
    fn forward(&self, x: &Tensor, cos: &Tensor, sin: &Tensor, cu: &[usize]) -> Result<Tensor> {
        let n = x.dim(0)?;
        let (h, d) = (self.num_heads, self.head_dim);
        let qkv = self.qkv.forward(x)?;
        let scale = 1.0 / (d as f64).sqrt();
        // On the host in f32: one fused pass (kernels::attn), no score tensors.
        let host = cpu_f32_slice(&qkv, |qs| {
            cpu_f32_slice(cos, |c| {
                cpu_f32_slice(sin, |s| {
                    attn::segment_attention(qs, n, h, d, c, s, cu, scale as f32)
                })
            })
        })
        .flatten()
        .flatten();
        if let Some(o) = host {
            return self
                .proj
                .forward(&Tensor::from_vec(o, (n, h * d), x.device())?);
        }
        let qkv = qkv
            .reshape((n, 3, h, d))?
            .permute((1, 2, 0, 3))?
            .contiguous()?;
        let q = apply_rope(&qkv.i(0)?.unsqueeze(0)?, cos, sin)?.squeeze(0)?; // [h, N, d]
        let k = apply_rope(&qkv.i(1)?.unsqueeze(0)?, cos, sin)?.squeeze(0)?;
        let v = qkv.i(2)?;
        let mut outs = Vec::new();
        for (start, len, count) in runs(cu) {
            let take = |t: &Tensor| -> Result<Tensor> {
                let t = if start == 0 && len * count == n {
                    t.clone()
                } else {
                    t.narrow(1, start, len * count)?
                };
                t.reshape((h * count, len, d))
            };
            let o = sdpa_bidirectional(&take(&q)?, &take(&k)?, &take(&v)?, scale)?;
            outs.push(o.reshape((h, count * len, d))?);
        }
        let o = if outs.len() == 1 {
            outs.pop().unwrap()
        } else {
            Tensor::cat(&outs, 1)?
        };
        let o = o.transpose(0, 1)?.reshape((n, h * d))?;
        self.proj.forward(&o)
    }
}

impl VisionModel {
    /// Bytes of the tower's weight matrices (linears and the patch embedding; norms and biases
    /// left out).
    pub fn weight_bytes(&self) -> usize {
        let patch = self.patch_embed.elem_count() * self.patch_embed.dtype().size_in_bytes();
        self.linear_bytes(Matrix::bytes) + patch
    }

    /// Of [`Self::weight_bytes`], those used in place from the mapped checkpoint (bf16).
    pub fn mapped_weight_bytes(&self) -> usize {
        self.linear_bytes(Matrix::mapped_bytes)
    }

    /// `bytes` summed over every linear's weight.
    fn linear_bytes(&self, bytes: fn(&Matrix) -> usize) -> usize {
        let lin = |l: &Linear| bytes(l.weight());
        let blocks: usize = self
            .blocks
            .iter()
            .map(|b| {
                lin(&b.attn.qkv) + lin(&b.attn.proj) + lin(&b.mlp.gate_up) + lin(&b.mlp.down_proj)
            })
            .sum();
        blocks + lin(&self.merger.fc1) + lin(&self.merger.fc2)
    }

    pub fn load(vb: VarBuilder, cfg: &VisionConfig) -> Result<Self> {
        Self::load_with(vb, cfg, Load::DENSE)
    }

    /// [`Self::load`] with the blocks' and merger's linears in `how`'s format where that
    /// applies to the vision tower: bf16 (used in place or held as stored, computed in f32).
    /// Int8 and int4 are decode formats: the tower is not quantized but held as the checkpoint stores
    /// it (each matrix stored in bf16 as bf16, in place: the same values, computed in f32, at
    /// half the memory; one stored in f32 dense, never rounded). The patch embedding and the
    /// norms stay dense.
    pub fn load_with(vb: VarBuilder, cfg: &VisionConfig, how: Load) -> Result<Self> {
        let f = match how.format {
            WeightFormat::Int8 | WeightFormat::Int4 => Load {
                format: WeightFormat::Bf16,
                round: false,
                ..how
            },
            _ => how,
        };
        let hs = cfg.hidden_size;
        let pd = cfg.patch_dim();
        let pw = vb.pp("patch_embed").pp("proj");
        let w = pw.get_unchecked("weight")?;
        let patch_w = match w.dims() {
            [o, c, t, p, q] if *o == hs && c * t * p * q == pd => w.reshape((hs, pd))?,
            // MLX-style channels-last Conv3d kernels: [out, t, p, q, c].
            [o, t, p, q, c] if *o == hs && *c == cfg.in_channels && c * t * p * q == pd => w
                .permute((0, 4, 1, 2, 3))?
                .contiguous()?
                .reshape((hs, pd))?,
            [o, k] if *o == hs && *k == pd => w,
            other => candle_core::bail!("unexpected patch_embed.proj.weight shape {other:?}"),
        };
        let patch_w = patch_w.to_dtype(vb.dtype())?;
        let mut blocks = Vec::with_capacity(cfg.depth);
        for i in 0..cfg.depth {
            let b = vb.pp("blocks").pp(i);
            let a = b.pp("attn");
            let m = b.pp("mlp");
            blocks.push(VisionBlock {
                norm1: RmsNorm::load(&b.pp("norm1"), hs, 1e-6)?,
                norm2: RmsNorm::load(&b.pp("norm2"), hs, 1e-6)?,
                attn: VisionAttention {
                    qkv: Linear::load_as(&a.pp("qkv"), hs, 3 * hs, true, f)?,
                    proj: Linear::load_as(&a.pp("proj"), hs, hs, true, f)?,
                    num_heads: cfg.num_heads,
                    head_dim: cfg.head_dim(),
                },
                mlp: VisionMlp {
                    gate_up: Linear::load_fused_as(
                        &[
                            (m.pp("gate_proj"), cfg.intermediate_size),
                            (m.pp("up_proj"), cfg.intermediate_size),
                        ],
                        hs,
                        true,
                        f,
                    )?,
                    down_proj: Linear::load_as(
                        &m.pp("down_proj"),
                        cfg.intermediate_size,
                        hs,
                        true,
                        f,
                    )?,
                    intermediate: cfg.intermediate_size,
                    act: cfg.hidden_act.clone(),
                },
            });
        }
        let unit = cfg.spatial_merge_size * cfg.spatial_merge_size;
        let mg = vb.pp("merger");
        let merger = Merger {
            ln_q: RmsNorm::load(&mg.pp("ln_q"), hs, 1e-6)?,
            fc1: Linear::load_as(&mg.pp("mlp").pp(0), hs * unit, hs * unit, true, f)?,
            fc2: Linear::load_as(&mg.pp("mlp").pp(2), hs * unit, cfg.out_hidden_size, true, f)?,
            unit,
        };
        // Qwen2_5_VisionRotaryEmbedding(head_dim / 2): inv_freq_i = 10000^(-2i / dim), in f32.
        let dim = cfg.head_dim() / 2;
        let inv_freq = (0..dim / 2)
            .map(|i| 1.0f32 / 10000f32.powf((2 * i) as f32 / dim as f32))
            .collect();
        Ok(VisionModel {
            cfg: cfg.clone(),
            patch_embed: patch_w,
            blocks,
            merger,
            inv_freq,
            dtype: vb.dtype(),
            device: vb.device().clone(),
        })
    }

    pub fn config(&self) -> &VisionConfig {
        &self.cfg
    }

    /// Runs the tower on `pixel_values` (`[N, patch_dim]`, rows of all images concatenated in
    /// order) and returns the merged embeddings `[N / 4, out_hidden]` in the original order.
    pub fn forward(&self, pixel_values: &Tensor, grids: &[[usize; 3]]) -> Result<Tensor> {
        self.forward_with(pixel_values, grids, Gelu::Erf)
    }

    #[doc(hidden)]
    pub fn forward_with(
        &self,
        pixel_values: &Tensor,
        grids: &[[usize; 3]],
        gelu: Gelu,
    ) -> Result<Tensor> {
        let layout = VisionLayout::new(&self.cfg, grids)?;
        let n = layout.num_patches();
        let (rows, pd) = pixel_values.dims2()?;
        if rows != n || pd != self.cfg.patch_dim() {
            candle_core::bail!(
                "pixel_values {rows}x{pd} do not match the grids ({n} x {})",
                self.cfg.patch_dim()
            );
        }
        let hs = self.cfg.hidden_size;
        let unit = self.merger.unit;
        let x = pixel_values
            .to_dtype(self.dtype)?
            .matmul(&self.patch_embed.t()?)?;
        // Window reordering of the rows, in groups of `unit` (one merged token).
        let widx: Vec<u32> = layout.window_index.iter().map(|&i| i as u32).collect();
        let widx_t = Tensor::new(widx.as_slice(), &self.device)?;
        let mut x = x
            .reshape((n / unit, unit * hs))?
            .index_select(&widx_t, 0)?
            .reshape((n, hs))?;
        // Rotary tables in window order: row angles [h * inv_freq, w * inv_freq].
        let half = self.inv_freq.len();
        let mut cos = Vec::with_capacity(n * 2 * half);
        let mut sin = Vec::with_capacity(n * 2 * half);
        for &wi in &layout.window_index {
            for u in 0..unit {
                let (ph, pw) = layout.pos_hw[wi * unit + u];
                for p in [ph, pw] {
                    for &f in &self.inv_freq {
                        let a = p as f32 * f;
                        cos.push(a.cos());
                        sin.push(a.sin());
                    }
                }
            }
        }
        let cos = Tensor::from_vec(cos, (n, 2 * half), &self.device)?;
        let sin = Tensor::from_vec(sin, (n, 2 * half), &self.device)?;
        for (i, blk) in self.blocks.iter().enumerate() {
            let cu = if self.cfg.fullatt_block_indexes.contains(&i) {
                &layout.cu_seqlens
            } else {
                &layout.cu_window_seqlens
            };
            let h = blk.norm1.forward(&x)?;
            x = (x + blk.attn.forward(&h, &cos, &sin, cu)?)?;
            let h = blk.norm2.forward(&x)?;
            let gu = blk.mlp.gate_up.forward(&h)?;
            let g = gated(&blk.mlp.act, &gu, blk.mlp.intermediate)?;
            x = (x + blk.mlp.down_proj.forward(&g)?)?;
        }
        let h = self
            .merger
            .ln_q
            .forward(&x)?
            .reshape((n / unit, unit * hs))?;
        let h = gelu.apply(&self.merger.fc1.forward(&h)?)?;
        let h = self.merger.fc2.forward(&h)?;
        let rev: Vec<u32> = layout.reverse_index().iter().map(|&i| i as u32).collect();
        h.index_select(&Tensor::new(rev.as_slice(), &self.device)?, 0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> VisionConfig {
        VisionConfig {
            depth: 4,
            hidden_size: 32,
            hidden_act: "silu".into(),
            intermediate_size: 64,
            num_heads: 2,
            in_channels: 3,
            patch_size: 14,
            spatial_merge_size: 2,
            temporal_patch_size: 2,
            window_size: 112,
            out_hidden_size: 64,
            fullatt_block_indexes: vec![1, 3],
        }
    }

    #[test]
    fn window_index_partial_windows() {
        // 168x224 image: grid 12x16, merged 6x8, windows 4x4 -> sizes 16, 16, 8, 8 merged tokens.
        let l = VisionLayout::new(&cfg(), &[[1, 12, 16]]).unwrap();
        assert_eq!(l.cu_window_seqlens, vec![0, 64, 128, 160, 192]);
        assert_eq!(l.cu_seqlens, vec![0, 192]);
        assert_eq!(&l.window_index[..5], &[0, 1, 2, 3, 8]);
        assert_eq!(l.window_index[16], 4);
        assert_eq!(l.window_index[32], 32);
        let rev = l.reverse_index();
        for (i, &w) in l.window_index.iter().enumerate() {
            assert_eq!(rev[w], i);
        }
    }

    #[test]
    fn runs_group_equal_segments() {
        assert_eq!(
            runs(&[0, 64, 128, 160, 192]),
            vec![(0, 64, 2), (128, 32, 2)]
        );
        assert_eq!(runs(&[0, 10, 10, 20]), vec![(0, 10, 2)]);
    }
}
