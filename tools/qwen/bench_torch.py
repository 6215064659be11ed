#!/usr/bin/env python3
"""PyTorch side of the Qwen2.5-VL speed benchmark (see tools/qwen/bench.sh).

    bench_torch.py make DIR            # writes the random-weight medium checkpoint
    bench_torch.py run DIR --dtype f32 # prints one JSON line of timings

Medium config: text hidden 1024, 8 layers, 16 heads / 2 kv heads (head_dim 64), intermediate
2816, vocab 151936 (tied, like 3B); vision depth 8, hidden 512, 8 heads, intermediate 1376,
full attention in blocks 3 and 7. One 448x448 image (256 image tokens), ~290 prompt tokens,
17 generated tokens (greedy, no early stop).

Stages are timed the way the Rust side reports them: vision = preprocessing + vision tower;
prefill = the prompt forward up to the first token's logits (image embeddings given); decode =
the 16 single-token steps after it. `generate_s` is transformers' own `generate()` end to end.
"""

import argparse
import json
import resource
import shutil
import statistics
import sys
import time
from pathlib import Path

import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
import make_fixtures as mf  # noqa: E402

from transformers import (  # noqa: E402
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    Qwen2_5_VLProcessor,
    Qwen2VLImageProcessor,
)

PROMPT = "Plan the ego trajectory for the next three seconds as six waypoints [(x, y), ...] in meters."
NEW_TOKENS = 17
IMAGE = 448


def medium_config() -> Qwen2_5_VLConfig:
    text = dict(
        vocab_size=151936,
        hidden_size=1024,
        intermediate_size=2816,
        num_hidden_layers=8,
        num_attention_heads=16,
        num_key_value_heads=2,
        hidden_act="silu",
        max_position_embeddings=32768,
        rms_norm_eps=1e-6,
        rope_theta=1000000.0,
        rope_scaling={"type": "mrope", "mrope_section": [8, 12, 12]},
        tie_word_embeddings=True,
        initializer_range=0.02,
        use_sliding_window=False,
    )
    vision = dict(
        depth=8,
        hidden_size=512,
        hidden_act="silu",
        intermediate_size=1376,
        num_heads=8,
        in_channels=3,
        patch_size=14,
        spatial_merge_size=2,
        temporal_patch_size=2,
        window_size=112,
        out_hidden_size=1024,
        fullatt_block_indexes=[3, 7],
        initializer_range=0.02,
    )
    cfg = Qwen2_5_VLConfig(
        text_config=text,
        vision_config=vision,
        image_token_id=mf.IMAGE_ID,
        video_token_id=mf.VIDEO_ID,
        vision_start_token_id=mf.VSTART_ID,
        vision_end_token_id=mf.VEND_ID,
        **text,
    )
    return cfg


def make(out: Path) -> None:
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    tok = out / "_tok"
    tok.mkdir()
    mf.build_tokenizer(tok / "tokenizer.json")
    processor = mf.make_processor(tok)
    torch.manual_seed(0)
    model = Qwen2_5_VLForConditionalGeneration(medium_config()).eval()
    model.generation_config.eos_token_id = mf.EOS_IDS
    model.save_pretrained(out, safe_serialization=True)
    processor.save_pretrained(out)
    shutil.rmtree(tok)
    mf.draw_image(IMAGE, IMAGE, 5).save(out / "bench.png")
    (out / "bench_prompt.txt").write_text(PROMPT)
    for f in ["vocab.json", "merges.txt"]:
        (out / f).unlink(missing_ok=True)
    print(f"wrote {out}")


def timed_generation(model, processor, text: str, img, dtype, n_new: int) -> dict:
    """One image + chat-templated `text` through `model`, greedy, exactly `n_new` tokens (no
    early stop), timed the way the Rust side reports its stages: vision = preprocessing + tower,
    prefill = the prompt up to the first token, decode = the `n_new - 1` steps after it."""
    inner = model.model
    t0 = time.perf_counter()
    inputs = processor(text=[text], images=[img], return_tensors="pt")
    ids = inputs["input_ids"]
    grid = inputs["image_grid_thw"]
    with torch.inference_mode():
        img_emb = inner.visual(inputs["pixel_values"].to(dtype), grid_thw=grid)
        t1 = time.perf_counter()
        emb = inner.get_input_embeddings()(ids)
        mask = (ids == model.config.image_token_id).unsqueeze(-1).expand_as(emb)
        emb = emb.masked_scatter(mask, img_emb.to(emb.dtype))
        pos, delta = inner.get_rope_index(ids, grid, None, attention_mask=inputs["attention_mask"])
        out = model(
            inputs_embeds=emb,
            position_ids=pos,
            attention_mask=inputs["attention_mask"],
            use_cache=True,
            logits_to_keep=1,
        )
        tok = out.logits[:, -1, :].argmax(-1, keepdim=True)
        t2 = time.perf_counter()
        pkv = out.past_key_values
        tokens = [int(tok)]
        seq = ids.shape[1]
        mask_all = inputs["attention_mask"]
        for _ in range(n_new - 1):
            p = torch.full((3, 1, 1), seq, dtype=torch.long) + delta.reshape(1, 1, 1)
            mask_all = torch.cat([mask_all, torch.ones((1, 1), dtype=mask_all.dtype)], dim=1)
            out = model(
                input_ids=tok,
                position_ids=p,
                past_key_values=pkv,
                attention_mask=mask_all,
                cache_position=torch.tensor([seq]),
                use_cache=True,
            )
            pkv = out.past_key_values
            tok = out.logits[:, -1, :].argmax(-1, keepdim=True)
            tokens.append(int(tok))
            seq += 1
        t3 = time.perf_counter()
    return {
        "vision_s": t1 - t0,
        "prefill_s": t2 - t1,
        "decode_s": t3 - t2,
        "decode_per_token_s": (t3 - t2) / max(1, n_new - 1),
        "e2e_s": t3 - t0,
        "prompt_tokens": int(ids.shape[1]),
        "tokens": tokens,
    }


def run(model_dir: Path, dtype_name: str, repeats: int, attn: str) -> dict:
    dtype = {"f32": torch.float32, "bf16": torch.bfloat16}[dtype_name]
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        model_dir, dtype=dtype, attn_implementation=attn
    ).eval()
    processor = Qwen2_5_VLProcessor.from_pretrained(model_dir)
    processor.image_processor = Qwen2VLImageProcessor.from_pretrained(model_dir)
    img = Image.open(model_dir / "bench.png").convert("RGB")
    prompt = (model_dir / "bench_prompt.txt").read_text()
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]}]
    text = processor.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)

    def once() -> dict:
        return timed_generation(model, processor, text, img, dtype, NEW_TOKENS)

    def generate_once() -> float:
        t0 = time.perf_counter()
        inputs = processor(text=[text], images=[img], return_tensors="pt")
        inputs["pixel_values"] = inputs["pixel_values"].to(dtype)
        with torch.inference_mode():
            model.generate(
                **inputs, max_new_tokens=NEW_TOKENS, min_new_tokens=NEW_TOKENS, do_sample=False,
                eos_token_id=None,
            )
        return time.perf_counter() - t0

    once()  # warm-up
    runs = [once() for _ in range(repeats)]
    gen = [generate_once() for _ in range(max(1, repeats // 2))]
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0] if k.endswith("_s")}
    res = {
        "impl": f"pytorch-{dtype_name}",
        "attn": attn,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "prompt_tokens": runs[0]["prompt_tokens"],
        "new_tokens": NEW_TOKENS,
        **med,
        "generate_s": statistics.median(gen),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "tokens": runs[0]["tokens"],
    }
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make")
    m.add_argument("dir")
    r = sub.add_parser("run")
    r.add_argument("dir")
    r.add_argument("--dtype", default="f32", choices=["f32", "bf16"])
    r.add_argument("--repeats", type=int, default=3)
    r.add_argument("--attn", default="sdpa", choices=["sdpa", "eager"])
    a = ap.parse_args()
    if a.cmd == "make":
        make(Path(a.dir))
    else:
        print(json.dumps(run(Path(a.dir), a.dtype, a.repeats, a.attn)))


if __name__ == "__main__":
    main()
