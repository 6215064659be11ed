"""Shared pieces of the BEV-VLM training tools: the SFT export reader, image patching that is
bit-compatible with transformers' `Qwen2VLImageProcessor` for sizes that need no resize, the
chat-template tokenisation the Rust planner uses, the waypoint parser (a port of
`src/planner/vlm/format.rs::parse_waypoints`) and the L2 metrics in both conventions."""

import gzip
import json
import math
from pathlib import Path

import numpy as np
import torch
from PIL import Image

# CLIP normalisation (Qwen2.5-VL's preprocessor_config.json).
IMAGE_MEAN = [0.48145466, 0.4578275, 0.40821073]
IMAGE_STD = [0.26862954, 0.26130258, 0.27577711]
PATCH, TEMPORAL, MERGE = 14, 2, 2
NUM_WAYPOINTS = 6


def read_jsonl(path: Path):
    """One JSON value per non-empty line; `.gz` files are read through gzip."""
    op = gzip.open if str(path).endswith(".gz") else open
    with op(path, "rt") as f:
        return [json.loads(l) for l in f if l.strip()]


def load_export(dir_: Path, limit: int = 0):
    """Reads `export-sft` output: train.jsonl, meta.jsonl (same order) and image paths."""
    dir_ = Path(dir_)
    lines = read_jsonl(dir_ / "train.jsonl")
    meta_path = dir_ / "meta.jsonl"
    metas = read_jsonl(meta_path) if meta_path.exists() else [None] * len(lines)
    assert len(metas) == len(lines), "train.jsonl and meta.jsonl differ in length"
    if limit:
        lines, metas = lines[:limit], metas[:limit]
    out = []
    for l, m in zip(lines, metas):
        user, asst = l["messages"]
        assert user["role"] == "user" and asst["role"] == "assistant"
        assert user["content"].startswith("<image>"), "user turn must start with <image>"
        assert m is None or m["scene_id"] == l["scene_id"]
        out.append(
            dict(
                scene_id=l["scene_id"],
                scenario=l.get("scenario", ""),
                image=str(dir_ / l["images"][0]),
                prompt=user["content"][len("<image>"):],
                target=asst["content"],
                meta=m,
            )
        )
    return out


def load_images_u8(paths, size: int) -> np.ndarray:
    """[N, size, size, 3] uint8."""
    arr = np.empty((len(paths), size, size, 3), dtype=np.uint8)
    for i, p in enumerate(paths):
        im = Image.open(p).convert("RGB")
        assert im.size == (size, size), f"{p}: {im.size}, expected {size}x{size}"
        arr[i] = np.asarray(im)
    return arr


def patchify(imgs: torch.Tensor, mean=IMAGE_MEAN, std=IMAGE_STD) -> torch.Tensor:
    """uint8 [B, H, W, 3] (H, W multiples of 28) -> pixel_values [B * gh * gw, 3 * 2 * 14 * 14]
    exactly as Qwen2VLImageProcessor (rescale 1/255, normalise, repeat to 2 frames, patch rows in
    2 x 2 merge order, each row [channel][time][y][x])."""
    b, h, w, c = imgs.shape
    x = imgs.permute(0, 3, 1, 2).to(torch.float32) * (1.0 / 255.0)
    m = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)
    x = (x - m) / s
    gh, gw = h // PATCH, w // PATCH
    x = x.unsqueeze(1).expand(b, TEMPORAL, c, h, w)
    x = x.reshape(b, 1, TEMPORAL, c, gh // MERGE, MERGE, PATCH, gw // MERGE, MERGE, PATCH)
    # -> b, t, gh/m, gw/m, m, m, c, T, p, p
    x = x.permute(0, 1, 4, 7, 5, 8, 3, 2, 6, 9)
    return x.reshape(b * gh * gw, c * TEMPORAL * PATCH * PATCH).contiguous()


def grid_thw(size: int):
    return [1, size // PATCH, size // PATCH]


def image_tokens(size: int) -> int:
    return (size // PATCH) ** 2 // (MERGE * MERGE)


def chat_prompt(tokenizer, prompt: str) -> str:
    """The rendered chat template for one user turn (image, then text) with the generation
    prompt, as the Rust planner renders it (one <|image_pad|>, expanded later)."""
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]}]
    return tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)


def prompt_ids(tokenizer, prompt: str, n_image_tokens: int):
    text = chat_prompt(tokenizer, prompt)
    assert text.count("<|image_pad|>") == 1, text
    text = text.replace("<|image_pad|>", "<|image_pad|>" * n_image_tokens, 1)
    return tokenizer(text, add_special_tokens=True)["input_ids"]


def parse_waypoints(text: str):
    """Port of the Rust parser: `[(x1,y1),...,(x6,y6)]`, whitespace tolerated, exactly six
    finite pairs. Returns a [6, 2] list or None."""
    t = "".join(ch for ch in text if not ch.isspace())
    if not (t.startswith("[") and t.endswith("]")):
        return None
    inner = t[1:-1]
    if not (inner.startswith("(") and inner.endswith(")")):
        return None
    pairs = inner[1:-1].split("),(")
    if len(pairs) != NUM_WAYPOINTS:
        return None
    out = []
    for p in pairs:
        if "," not in p:
            return None
        a, b = p.split(",", 1)
        try:
            x, y = float(a), float(b)
        except ValueError:
            return None
        if not (math.isfinite(x) and math.isfinite(y)):
            return None
        out.append([x, y])
    return out


def cv_baseline(meta):
    vx, vy = meta["velocity"]
    return [[vx * 0.5 * (k + 1), vy * 0.5 * (k + 1)] for k in range(NUM_WAYPOINTS)]


def brakes(meta, plan):
    """The braking decision of a plan (or of the ground truth) in a scene: True when it covers
    < 80 % of constant velocity's distance in the 3 s; None where the ego starts below 2 m/s
    (no decision to read). `tools/train/braking.py`, `probe.py`, `probe_cnn.py` and `BrakeAux`."""
    v = max(meta["velocity"][0], 0.0)
    if v < 2.0:
        return None
    return bool(np.hypot(*plan[-1]) < 0.8 * 3.0 * v)


def l2_metrics(preds, gts):
    """preds, gts: [N, 6, 2]. Both conventions (planning.md): UniAD at t, ST-P3 averaged."""
    p = np.asarray(preds, dtype=np.float64)
    g = np.asarray(gts, dtype=np.float64)
    e = np.linalg.norm(p - g, axis=-1).mean(axis=0)  # e-bar_t, t = 1..6
    uniad = [e[1], e[3], e[5]]
    stp3 = [e[:2].mean(), e[:4].mean(), e[:6].mean()]
    return {
        "stp3": [float(v) for v in stp3],
        "stp3_avg": float(np.mean(stp3)),
        "uniad": [float(v) for v in uniad],
        "uniad_avg": float(np.mean(uniad)),
        "per_step": [float(v) for v in e],
    }


def install_fast_vision_attention():
    """Training speed-up (same function, fewer kernels, compile-friendly): transformers'
    non-flash vision attention runs one SDPA call per window / image segment and reads the
    segment lengths back from a tensor. When all segments of a block have the same length
    (always, for square BEV images that tile into equal windows) the vision model's forward
    records that length (a Python int) on the block's attention module, and the attention runs
    all segments as one batched SDPA call. Anything else takes the original code."""
    import torch.nn.functional as F
    from transformers.models.qwen2_5_vl import modeling_qwen2_5_vl as mq

    attn_orig = mq.Qwen2_5_VLVisionAttention.forward

    def attn_forward(self, hidden_states, cu_seqlens, rotary_pos_emb=None, position_embeddings=None, **kwargs):
        seg = getattr(self, "_fast_seg", None)
        if seg is None or self.config._attn_implementation == "flash_attention_2":
            return attn_orig(self, hidden_states, cu_seqlens, rotary_pos_emb=rotary_pos_emb,
                             position_embeddings=position_embeddings, **kwargs)
        n = hidden_states.shape[0]
        q, k, v = self.qkv(hidden_states).reshape(n, 3, self.num_heads, -1).permute(1, 0, 2, 3).unbind(0)
        cos, sin = position_embeddings
        q, k = mq.apply_rotary_pos_emb_vision(q, k, cos, sin)

        def split(t):  # [n, heads, d] -> [segments, heads, seg, d]
            return t.reshape(n // seg, seg, self.num_heads, -1).transpose(1, 2)

        o = F.scaled_dot_product_attention(split(q), split(k), split(v), scale=self.scaling)
        return self.proj(o.transpose(1, 2).reshape(n, -1))

    vis_orig = mq.Qwen2_5_VisionTransformerPretrainedModel.forward

    def vis_forward(self, hidden_states, grid_thw, **kwargs):
        # Segment lengths as transformers computes them (full attention: one per image;
        # window attention: get_window_index's cumulative lengths without empty windows).
        _, cu_window = self.get_window_index(grid_thw)
        win = sorted(set(cu_window))
        win_lens = {b - a for a, b in zip(win[:-1], win[1:])}
        full_lens = {int(t * h * w) for t, h, w in grid_thw.tolist()}
        for i, blk in enumerate(self.blocks):
            lens = full_lens if i in self.fullatt_block_indexes else win_lens
            blk.attn._fast_seg = next(iter(lens)) if len(lens) == 1 else None
        try:
            return vis_orig(self, hidden_states, grid_thw, **kwargs)
        finally:
            for blk in self.blocks:
                blk.attn._fast_seg = None

    mq.Qwen2_5_VLVisionAttention.forward = attn_forward
    mq.Qwen2_5_VisionTransformerPretrainedModel.forward = vis_forward


def compile_blocks(model):
    """torch.compile each decoder layer and vision block (fuses the rotary / RMSNorm
    element-wise work, about 2x faster on CPU). Shapes should be static: pad batches to a fixed
    length."""
    inner = model.model
    for layer in inner.language_model.layers:
        layer.compile()
    for blk in inner.visual.blocks:
        blk.compile()
