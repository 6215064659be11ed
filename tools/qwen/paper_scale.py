#!/usr/bin/env python3
"""Paper-scale Qwen2.5-VL (3B / 7B architecture, random weights): the checkpoint and the
PyTorch side of `benches/paper_scale.rs` (run both with `tools/qwen/paper_scale.sh`).

    paper_scale.py make DIR [--arch 3b|7b]
    paper_scale.py run DIR --plan PLAN.json [--dtype bf16|f32] [--repeats N]

`make` writes, with `transformers` (weights N(0, 0.02) as its own init, stored bf16, sharded):
the exact Qwen2.5-VL-3B-Instruct architecture (text 2048 x 36 layers, 16 / 2 heads,
intermediate 11008, vocab 151936, tied; vision 1280 x 32 blocks, 16 heads, intermediate 3420,
window 112, full attention in blocks 7 / 15 / 23 / 31) or the 7B one (text 3584 x 28, 28 / 4
heads, intermediate 18944, vocab 152064, untied; the same vision tower, out 3584); a byte-level
BPE tokenizer with Qwen2.5's special tokens at their real ids, the full vocabulary (filler
tokens above the trained merges) and a pre-tokenizer that splits every digit as Qwen2's does
(`tools/train/build_tokenizer.py`); the chat template, image processor and `bevvlm.json` /
PCA basis of `models/default` with a 448 x 448 BEV image (256 image tokens), so the planner
serves it. Its plans are noise; its cost is a real 3B / 7B model's.

`run` is the PyTorch side of one whole plan: the image and the planner's prompt text written
by the Rust bench (`PLAN.json`: image path, user prompt, number of generated tokens), the same
chat template, greedy decoding of exactly that many tokens (no grammar, no early stop).
Stages as the Rust side reports them: vision = preprocessing + tower, prefill = the prompt up
to the first token, decode per token; load = process start to model ready; peak RSS.
"""

import argparse
import json
import resource
import shutil
import statistics
import sys
import time
from pathlib import Path

T_START = time.perf_counter()

import torch  # noqa: E402
from PIL import Image  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools" / "train"))
sys.path.insert(0, str(ROOT / "tools" / "qwen"))

ARCH = {
    "3b": dict(
        text=dict(vocab_size=151936, hidden_size=2048, intermediate_size=11008, num_hidden_layers=36,
                  num_attention_heads=16, num_key_value_heads=2, tie_word_embeddings=True,
                  max_position_embeddings=128000),
        vision_out=2048,
    ),
    "7b": dict(
        text=dict(vocab_size=152064, hidden_size=3584, intermediate_size=18944, num_hidden_layers=28,
                  num_attention_heads=28, num_key_value_heads=4, tie_word_embeddings=False,
                  max_position_embeddings=128000),
        vision_out=3584,
    ),
}
IMAGE = 448


def config(arch: str, ids: dict):
    from transformers import Qwen2_5_VLConfig

    a = ARCH[arch]
    text = dict(
        **a["text"],
        hidden_act="silu",
        rms_norm_eps=1e-6,
        rope_theta=1000000.0,
        rope_scaling={"type": "mrope", "mrope_section": [16, 24, 24]},
        initializer_range=0.02,
        use_sliding_window=False,
        sliding_window=32768,
        max_window_layers=70,
        bos_token_id=ids["bos_token_id"],
        eos_token_id=ids["eos_token_id"],
        pad_token_id=ids["pad_token_id"],
    )
    vision = dict(
        depth=32, hidden_size=1280, hidden_act="silu", intermediate_size=3420, num_heads=16,
        in_channels=3, patch_size=14, spatial_merge_size=2, temporal_patch_size=2,
        window_size=112, out_hidden_size=a["vision_out"], fullatt_block_indexes=[7, 15, 23, 31],
        tokens_per_second=2, initializer_range=0.02,
    )
    return Qwen2_5_VLConfig(
        text_config=text,
        vision_config=vision,
        image_token_id=ids["image_token_id"],
        video_token_id=ids["video_token_id"],
        vision_start_token_id=ids["vision_start_token_id"],
        vision_end_token_id=ids["vision_end_token_id"],
        **text,
    )


def make(out: Path, arch: str) -> None:
    import build_tokenizer as bt
    import train as tr
    from transformers import Qwen2_5_VLForConditionalGeneration

    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    bevvlm = json.loads((ROOT / "models/default/bevvlm.json").read_text())
    templates = [bt.DEFAULT_PROMPT, bt.SHORT_PROMPT, bevvlm["prompt_template"]] + bt.EXTRA
    import tempfile

    tok_path = Path(tempfile.mkdtemp()) / "tokenizer.json"
    vocab = ARCH[arch]["text"]["vocab_size"]
    ids = bt.build(tok_path, templates, vocab_size=vocab, special_base=151643)
    tokenizer, ids = tr.make_tokenizer(str(tok_path))
    torch.manual_seed(0)
    t = time.perf_counter()
    torch.set_default_dtype(torch.bfloat16)  # never an f32 copy of 3-8 B parameters
    model = Qwen2_5_VLForConditionalGeneration(config(arch, ids)).eval()
    torch.set_default_dtype(torch.float32)
    n = sum(p.numel() for p in model.parameters())
    print(f"{arch}: {n / 1e9:.3f} B parameters, initialised in {time.perf_counter() - t:.0f} s", flush=True)
    args = argparse.Namespace(save_dtype="bfloat16", bevvlm_json=str(ROOT / "models/default/bevvlm.json"),
                              model_id=f"bench/qwen2.5-vl-{arch}-random")
    t = time.perf_counter()
    tr.save_model_dir(model, tokenizer, tr.make_image_processor(IMAGE), ids, args, out)
    shutil.rmtree(tok_path.parent)
    bj = json.loads((out / "bevvlm.json").read_text())
    bj["image_size"] = IMAGE
    (out / "bevvlm.json").write_text(json.dumps(bj, indent=2) + "\n")
    print(f"wrote {out} in {time.perf_counter() - t:.0f} s", flush=True)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run(model_dir: Path, plan: dict, dtype_name: str, repeats: int) -> dict:
    from bench_torch import timed_generation
    from transformers import Qwen2_5_VLForConditionalGeneration, Qwen2_5_VLProcessor, Qwen2VLImageProcessor

    dtype = {"f32": torch.float32, "bf16": torch.bfloat16}[dtype_name]
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(model_dir, dtype=dtype, attn_implementation="sdpa").eval()
    processor = Qwen2_5_VLProcessor.from_pretrained(model_dir)
    processor.image_processor = Qwen2VLImageProcessor.from_pretrained(model_dir)
    load_s = time.perf_counter() - T_START
    img = Image.open(plan["image"]).convert("RGB")
    n_new = int(plan["generated_tokens"])
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": plan["prompt"]}]}]
    text = processor.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    runs = [timed_generation(model, processor, text, img, dtype, n_new) for _ in range(max(1, repeats))]
    return {
        "impl": f"pytorch-{dtype_name}",
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "load_s": load_s,
        "generated_tokens": n_new,
        "prompt_tokens": runs[0]["prompt_tokens"],
        **{k: statistics.median(r[k] for r in runs) for k in ["vision_s", "prefill_s", "decode_per_token_s", "e2e_s"]},
        "runs": [{k: v for k, v in r.items() if k != "tokens"} for r in runs],
        "peak_rss_mb": peak_rss_mb(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make")
    m.add_argument("dir")
    m.add_argument("--arch", default="3b", choices=sorted(ARCH))
    r = sub.add_parser("run")
    r.add_argument("dir")
    r.add_argument("--plan", required=True, help="PLAN.json written by benches/paper_scale.rs")
    r.add_argument("--dtype", default="bf16", choices=["bf16", "f32"])
    r.add_argument("--repeats", type=int, default=1)
    a = ap.parse_args()
    if a.cmd == "make":
        make(Path(a.dir), a.arch)
    else:
        print(json.dumps(run(Path(a.dir), json.loads(Path(a.plan).read_text()), a.dtype, a.repeats)))


if __name__ == "__main__":
    main()
